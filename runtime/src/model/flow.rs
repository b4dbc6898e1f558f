//! The flow's structs: a step is (Permutation, affine coupling, PLU), the coupling's conditioner an MLP
//! pair or a Transformer. Each `new` gives the shape from the config, each `walk` names its tensors.

use super::layers::{LayerNorm, Linear, Mha};
use super::walk::{Init, Walker};
use crate::config::{Backbone, FlowConfig};
use crate::error::{NinaError, Result};
use crate::io::names;
use crate::io::names::join;
use crate::linalg;
use rand::RngExt;

/// The MLP conditioner net: Linear -> LayerNorm -> GELU -> Linear -> LayerNorm -> GELU -> Linear.
#[derive(Clone, Debug, PartialEq)]
pub struct MlpNet {
    /// `net.0`: `Linear(half + cond_dim -> h)`, input concat(x1, c).
    pub l0: Linear,
    /// `net.1`: LayerNorm(h) after the first Linear.
    pub n1: LayerNorm,
    /// `net.3`: `Linear(h -> h)`.
    pub l3: Linear,
    /// `net.4`: LayerNorm(h) after the second Linear.
    pub n4: LayerNorm,
    /// `net.6`: `Linear(h -> half)`, the raw scale or shift for x2.
    pub l6: Linear,
}

impl MlpNet {
    /// The net's shape (`inp` inputs, hidden width `h`, `out` outputs), its values filled by a walk.
    pub fn new(inp: usize, h: usize, out: usize) -> Self {
        MlpNet {
            l0: Linear::new(h, inp, true),
            n1: LayerNorm::new(h),
            l3: Linear::new(h, h, true),
            n4: LayerNorm::new(h),
            l6: Linear::new(out, h, true),
        }
    }

    /// `{prefix}.net.{0,1,3,4,6}` in order.
    pub fn walk(&mut self, w: &mut dyn Walker, prefix: &str) -> Result<()> {
        let [a, b, c] = names::MLP_LINEAR_IDX;
        let [n1, n4] = names::MLP_NORM_IDX;
        self.l0.walk(w, &names::mlp_layer(prefix, a))?;
        self.n1.walk(w, &names::mlp_layer(prefix, n1))?;
        self.l3.walk(w, &names::mlp_layer(prefix, b))?;
        self.n4.walk(w, &names::mlp_layer(prefix, n4))?;
        self.l6.walk(w, &names::mlp_layer(prefix, c))
    }
}

/// The MLP backbone's affine coupling: two separate nets on concat(x1, c), s = tanh(scale_net), t = shift_net.
#[derive(Clone, Debug, PartialEq)]
pub struct MlpCoupling {
    /// Produces the raw log-scale for x2 (tanh-bounded to (-1, 1) when applied).
    pub scale_net: MlpNet,
    /// Produces the shift t for x2.
    pub shift_net: MlpNet,
}

/// One pre-LN Transformer sub-block: self-attention, then cross-attention onto the projected condition.
#[derive(Clone, Debug, PartialEq)]
pub struct SubBlock {
    /// Self-attention over the x1 tokens (no mask, no positional information).
    pub self_attn: Mha,
    /// Cross-attention from the tokens to the single projected condition token.
    pub cross_attn: Mha,
    /// Pre-LN before the self-attention.
    pub norm1: LayerNorm,
    /// Pre-LN before the cross-attention.
    pub norm2: LayerNorm,
    /// Linear(cond_dim -> h): the single key/value token.
    pub cond_proj: Linear,
}

impl SubBlock {
    /// The sub-block's shape for width `h` and conditioning width `c`, its values filled by a walk.
    pub fn new(h: usize, c: usize) -> Self {
        SubBlock {
            self_attn: Mha::new(h),
            cross_attn: Mha::new(h),
            norm1: LayerNorm::new(h),
            norm2: LayerNorm::new(h),
            cond_proj: Linear::new(h, c, true),
        }
    }

    /// `self_attn`, `cross_attn`, `norm1`, `norm2`, `cond_proj` under `prefix`, in that order.
    pub fn walk(&mut self, w: &mut dyn Walker, prefix: &str) -> Result<()> {
        self.self_attn.walk(w, &join(prefix, names::SELF_ATTN))?;
        self.cross_attn.walk(w, &join(prefix, names::CROSS_ATTN))?;
        self.norm1.walk(w, &join(prefix, names::NORM1))?;
        self.norm2.walk(w, &join(prefix, names::NORM2))?;
        self.cond_proj.walk(w, &join(prefix, names::SUB_COND_PROJ))
    }
}

/// `Linear(h, 2h) -> GELU -> Dropout -> Linear(2h, D)` (`ff_mult` / `ff_shift`).
#[derive(Clone, Debug, PartialEq)]
pub struct TransHead {
    /// Index 0: `Linear(h -> 2h)`.
    pub l0: Linear,
    /// Index 3: `Linear(2h -> D)`, one value per action dimension of each x2 token.
    pub l3: Linear,
}

impl TransHead {
    /// The head's shape for width `h` and action dimension `d`, its values filled by a walk.
    pub fn new(h: usize, d: usize) -> Self {
        TransHead {
            l0: Linear::new(2 * h, h, true),
            l3: Linear::new(d, 2 * h, true),
        }
    }

    /// `{prefix}.0` and `{prefix}.3`.
    pub fn walk(&mut self, w: &mut dyn Walker, prefix: &str) -> Result<()> {
        let [a, b] = names::TRANS_HEAD_LINEAR_IDX;
        self.l0.walk(w, &format!("{prefix}.{a}"))?;
        self.l3.walk(w, &format!("{prefix}.{b}"))
    }
}

/// The Transformer backbone's affine coupling (`TransformerBlock`): the T/2 x1 tokens drive the T/2 x2 tokens.
#[derive(Clone, Debug, PartialEq)]
pub struct TransCoupling {
    /// Per-token `Linear(D -> h)`.
    pub input_proj: Linear,
    /// The N sub-blocks (`block_depth`), in order.
    pub subblocks: Vec<SubBlock>,
    /// LayerNorm(h) before the two heads.
    pub norm3: LayerNorm,
    /// Head giving the raw log-scale s (tanh-bounded when applied), `[T/2, D]`.
    pub ff_mult: TransHead,
    /// Head giving the shift t, `[T/2, D]`.
    pub ff_shift: TransHead,
    /// `TransformerBlock.cond_proj`: constructed by the reference, never used; kept for round trips.
    pub unused_cond_proj: Linear,
}

impl TransCoupling {
    /// The coupling's shape from `cfg` (h, c, D, N), its values filled by a walk.
    pub fn new(cfg: &FlowConfig) -> Self {
        let (h, c, d) = (cfg.affine_dim, cfg.cond_dim, cfg.action_dim);
        TransCoupling {
            input_proj: Linear::new(h, d, true),
            subblocks: (0..cfg.block_depth).map(|_| SubBlock::new(h, c)).collect(),
            norm3: LayerNorm::new(h),
            ff_mult: TransHead::new(h, d),
            ff_shift: TransHead::new(h, d),
            unused_cond_proj: Linear::new(h, c, true),
        }
    }

    /// In the order the seeded initialisation has always drawn: the sub-blocks, the two heads, then
    /// `input_proj` and the unused `cond_proj`.
    pub fn walk(&mut self, w: &mut dyn Walker, net: &str) -> Result<()> {
        for (j, sb) in self.subblocks.iter_mut().enumerate() {
            sb.walk(w, &names::subblock(net, j))?;
        }
        let [mult, shift] = names::TRANS_HEADS;
        self.ff_mult.walk(w, &join(net, mult))?;
        self.ff_shift.walk(w, &join(net, shift))?;
        self.input_proj.walk(w, &join(net, names::INPUT_PROJ))?;
        self.norm3.walk(w, &join(net, names::NORM3))?;
        self.unused_cond_proj
            .walk(w, &join(net, names::SUB_COND_PROJ))
    }
}

/// A flow step's affine coupling, by backbone.
#[derive(Clone, Debug, PartialEq)]
pub enum Coupling {
    /// MLP conditioner on the flat F-vector (`backbone = mlp`).
    Mlp(MlpCoupling),
    /// Transformer conditioner on the T tokens (`backbone = trans`).
    Trans(TransCoupling),
}

/// `InvertiblePLU(F)`: W = P (strict_lower(L) + I) (strict_upper(U) + diag(s)), F x F row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Plu {
    /// `[F]` diagonal of the upper factor (raw, nonzero; log-det = sum log|s|).
    pub s: Vec<f32>,
    /// `[F, F]` lower factor as stored; only the strict lower triangle is used.
    pub l: Vec<f32>,
    /// `[F, F]` upper factor as stored; only the strict upper triangle is used.
    pub u: Vec<f32>,
    /// `[F, F]` frozen permutation matrix P.
    pub p: Vec<f32>,
    /// `[F, F]` frozen inverse permutation matrix (checked to equal P transposed on load).
    pub p_inv: Vec<f32>,
    /// F, the side of the square matrices.
    pub dim: usize,
}

impl Plu {
    /// The layer's shape for F = `dim`, its values filled by a walk.
    pub fn new(dim: usize) -> Self {
        Plu {
            s: Vec::new(),
            l: Vec::new(),
            u: Vec::new(),
            p: Vec::new(),
            p_inv: Vec::new(),
            dim,
        }
    }

    /// s, U, L (trained) and P, P_inv (frozen). A random init is joint: an orthogonal matrix's LU.
    /// Loaded values are checked: s has no zero, P is a permutation matrix and P_inv its inverse.
    pub fn walk(&mut self, w: &mut dyn Walker, prefix: &str) -> Result<()> {
        let n = self.dim;
        if let Some(rng) = w.rng() {
            *self = Plu::random(rng, n);
        }
        let sq = [n, n];
        w.floats(&join(prefix, names::PLU_S), &[n], Init::Joint, &mut self.s)?;
        w.floats(&join(prefix, names::PLU_U), &sq, Init::Joint, &mut self.u)?;
        w.floats(&join(prefix, names::PLU_L), &sq, Init::Joint, &mut self.l)?;
        w.frozen(&join(prefix, names::PLU_P), &sq, &mut self.p)?;
        w.frozen(&join(prefix, names::PLU_P_INV), &sq, &mut self.p_inv)?;
        if w.loading() {
            self.check(w.label(), prefix)?;
        }
        Ok(())
    }

    /// Invertibility and the permutation buffers, naming the tensor at fault.
    pub fn check(&self, file: &str, prefix: &str) -> Result<()> {
        if let Some(i) = self.s.iter().position(|&v| v == 0.0) {
            return Err(NinaError::Model {
                file: file.to_string(),
                reason: format!(
                    "tensor `{prefix}.{}` has a zero at {i}: the PLU layer is not invertible",
                    names::PLU_S
                ),
            });
        }
        let n = self.dim;
        let perm_err = |name: &str, reason: String| NinaError::Permutation {
            file: file.to_string(),
            name: join(prefix, name),
            reason,
        };
        // P: entries 0 or 1, exactly one 1 in every row and column.
        for (name, m) in [(names::PLU_P, &self.p), (names::PLU_P_INV, &self.p_inv)] {
            if let Some(i) = m.iter().position(|&v| v != 0.0 && v != 1.0) {
                return Err(perm_err(
                    name,
                    format!(
                        "not a permutation matrix: entry ({}, {}) is {}",
                        i / n,
                        i % n,
                        m[i]
                    ),
                ));
            }
            for r in 0..n {
                let ones = m[r * n..(r + 1) * n].iter().filter(|&&v| v == 1.0).count();
                if ones != 1 {
                    return Err(perm_err(
                        name,
                        format!("not a permutation matrix: row {r} holds {ones} ones"),
                    ));
                }
            }
            for c in 0..n {
                let ones = (0..n).filter(|&r| m[r * n + c] == 1.0).count();
                if ones != 1 {
                    return Err(perm_err(
                        name,
                        format!("not a permutation matrix: column {c} holds {ones} ones"),
                    ));
                }
            }
        }
        for r in 0..n {
            for c in 0..n {
                if self.p_inv[r * n + c] != self.p[c * n + r] {
                    return Err(perm_err(
                        names::PLU_P_INV,
                        format!("is not the inverse of `{}` (P_inv must equal P transposed; they differ at ({r}, {c}))", names::PLU_P),
                    ));
                }
            }
        }
        Ok(())
    }

    fn lower_f64(&self) -> Vec<f64> {
        let n = self.dim;
        let mut m = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..i {
                m[i * n + j] = self.l[i * n + j] as f64;
            }
            m[i * n + i] = 1.0;
        }
        m
    }

    fn upper_f64(&self) -> Vec<f64> {
        let n = self.dim;
        let mut m = vec![0.0; n * n];
        for i in 0..n {
            m[i * n + i] = self.s[i] as f64;
            for j in (i + 1)..n {
                m[i * n + j] = self.u[i * n + j] as f64;
            }
        }
        m
    }

    /// W (forward: z = x W), in f64.
    pub fn weight_f64(&self) -> Vec<f64> {
        let n = self.dim;
        let p: Vec<f64> = self.p.iter().map(|&v| v as f64).collect();
        linalg::matmul(
            &p,
            &linalg::matmul(&self.lower_f64(), &self.upper_f64(), n),
            n,
        )
    }

    /// W^-1 = U~^-1 L~^-1 P_inv (inverse: x = z W^-1), in f64, exactly the reference's formula.
    pub fn inverse_f64(&self) -> Vec<f64> {
        let n = self.dim;
        let p_inv: Vec<f64> = self.p_inv.iter().map(|&v| v as f64).collect();
        let u_inv = linalg::invert_upper(&self.upper_f64(), n);
        let l_inv = linalg::invert_lower(&self.lower_f64(), n);
        linalg::matmul(&u_inv, &linalg::matmul(&l_inv, &p_inv, n), n)
    }

    /// sum log|s|: the log-determinant of the forward map, the same for every input.
    pub fn log_det(&self) -> f64 {
        self.s.iter().map(|&v| (v as f64).abs().ln()).sum()
    }

    fn random(rng: &mut rand_chacha::ChaCha8Rng, n: usize) -> Self {
        let g: Vec<f64> = (0..n * n).map(|_| gaussian(rng)).collect();
        let w0 = linalg::orthogonalize(g, n);
        let (p, l, u) = linalg::lu(&w0, n);
        let s: Vec<f32> = (0..n).map(|i| u[i * n + i] as f32).collect();
        let mut u_strict: Vec<f32> = u.iter().map(|&v| v as f32).collect();
        for i in 0..n {
            u_strict[i * n + i] = 0.0;
        }
        let p_inv = linalg::transpose(&p, n, n);
        Plu {
            s,
            l: l.iter().map(|&v| v as f32).collect(),
            u: u_strict,
            p: p.iter().map(|&v| v as f32).collect(),
            p_inv: p_inv.iter().map(|&v| v as f32).collect(),
            dim: n,
        }
    }
}

fn gaussian(rng: &mut rand_chacha::ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// One flow step in density order: Permutation, affine coupling, then (with `use_plu`) PLU.
#[derive(Clone, Debug, PartialEq)]
pub struct FlowStep {
    /// Forward gather indices (`x <- x[perm]`), length `perm_dim` (F for MLP, T tokens for Transformer).
    pub perm: Vec<usize>,
    /// The inverse permutation (`argsort(perm)`), used when sampling.
    pub inv_perm: Vec<usize>,
    /// The step's affine coupling.
    pub coupling: Coupling,
    /// The step's PLU layer, `None` without `use_plu`.
    pub plu: Option<Plu>,
}

impl FlowStep {
    /// The step's shape from `cfg`, its values filled by a walk.
    pub fn new(cfg: &FlowConfig) -> Self {
        let (h, c, half) = (cfg.affine_dim, cfg.cond_dim, cfg.half_dim());
        FlowStep {
            perm: Vec::new(),
            inv_perm: Vec::new(),
            coupling: match cfg.backbone {
                Backbone::Mlp => Coupling::Mlp(MlpCoupling {
                    scale_net: MlpNet::new(half + c, h, half),
                    shift_net: MlpNet::new(half + c, h, half),
                }),
                Backbone::Trans => Coupling::Trans(TransCoupling::new(cfg)),
            },
            plu: cfg.use_plu.then(|| Plu::new(cfg.flat_dim())),
        }
    }

    /// Flow step `k`: its permutation (a random init shuffles it), coupling and PLU.
    pub fn walk(&mut self, w: &mut dyn Walker, cfg: &FlowConfig, k: usize) -> Result<()> {
        let n = cfg.perm_dim();
        if let Some(rng) = w.rng() {
            let mut perm: Vec<usize> = (0..n).collect();
            for i in (1..n).rev() {
                let j = rng.random_range(0..=i);
                perm.swap(i, j);
            }
            let mut inv = vec![0; n];
            for (i, &p) in perm.iter().enumerate() {
                inv[p] = i;
            }
            (self.perm, self.inv_perm) = (perm, inv);
        }
        let pp = names::perm_layer(cfg, k);
        w.indices(&join(&pp, names::PERM), n, &mut self.perm)?;
        w.indices(&join(&pp, names::INV_PERM), n, &mut self.inv_perm)?;
        if w.loading() {
            check_perms(w.label(), &pp, &self.perm, &self.inv_perm)?;
        }
        match &mut self.coupling {
            Coupling::Mlp(m) => {
                let cp = names::coupling_layer(cfg, k);
                let [scale, shift] = names::MLP_NETS;
                m.scale_net.walk(w, &join(&cp, scale))?;
                m.shift_net.walk(w, &join(&cp, shift))?;
            }
            Coupling::Trans(t) => t.walk(w, &names::trans_net(cfg, k))?,
        }
        if let Some(plu) = &mut self.plu {
            plu.walk(w, &names::plu_layer(cfg, k))?;
        }
        Ok(())
    }
}

/// `perm` is a permutation (entries in range were checked as they were read) and `inv_perm` its
/// inverse.
fn check_perms(file: &str, prefix: &str, perm: &[usize], inv: &[usize]) -> Result<()> {
    let n = perm.len();
    for (name, v) in [(names::PERM, perm), (names::INV_PERM, inv)] {
        let mut seen = vec![false; n];
        for (i, &x) in v.iter().enumerate() {
            if seen[x] {
                return Err(NinaError::Permutation {
                    file: file.to_string(),
                    name: join(prefix, name),
                    reason: format!("entry {i} is {x}: not a permutation of 0..{n}"),
                });
            }
            seen[x] = true;
        }
    }
    if let Some(i) = (0..n).find(|&i| inv[perm[i]] != i) {
        return Err(NinaError::Permutation {
            file: file.to_string(),
            name: join(prefix, names::INV_PERM),
            reason: format!("inv_perm is not the inverse of perm (at {i})"),
        });
    }
    Ok(())
}
