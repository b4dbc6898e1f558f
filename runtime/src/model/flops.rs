//! How much arithmetic one sampling call is: the multiply-adds of the inverse pass as the fast paths
//! compute it (each multiply-add two flops), for `nina bench`'s achieved GFLOP/s and its roofline.
//! Counted from the model's own layer shapes. Per observation: `cond_proj` and the conditioning term
//! of every coupling (the MLP's first layers' conditioning columns; the Transformer's cross-attention,
//! which onto its one condition token folds to `cond_dim x H` per sub-block). Per sample: the
//! couplings' products, the attention's scores and weighted sums, and the PLU matrices. Elementwise
//! work (LayerNorm, GELU, tanh, exp, the coupling itself) is left out: it is a few percent of the
//! products at the paper's sizes.

use super::flow::Coupling;
use super::{Linear, NinaModel};

fn macs(l: &Linear) -> f64 {
    (l.in_dim * l.out_dim) as f64
}

impl NinaModel {
    /// Flops (2 x multiply-adds) of one inverse call on `n_obs` observations x `n_samples` samples.
    pub fn sampling_flops(&self, n_obs: usize, n_samples: usize) -> f64 {
        let c = &self.config;
        let (half, tokens) = (c.half_dim(), c.half_tokens() as f64);
        let mut per_obs = macs(&self.cond_proj);
        let mut per_sample = 0.0;
        for st in &self.steps {
            if let Some(p) = &st.plu {
                per_sample += (p.dim * p.dim) as f64;
            }
            match &st.coupling {
                Coupling::Mlp(m) => {
                    for net in [&m.scale_net, &m.shift_net] {
                        let h = net.l0.out_dim as f64;
                        per_obs += h * (net.l0.in_dim - half) as f64;
                        per_sample += h * half as f64 + macs(&net.l3) + macs(&net.l6);
                    }
                }
                Coupling::Trans(t) => {
                    let h = c.affine_dim as f64;
                    per_sample += tokens * macs(&t.input_proj);
                    for sb in &t.subblocks {
                        per_obs += (c.cond_dim * c.affine_dim) as f64;
                        // Q, K, V; scores and the weighted sum over the tokens; out_proj.
                        per_sample += tokens * 3.0 * h * h
                            + 2.0 * tokens * tokens * h
                            + tokens * macs(&sb.self_attn.out_proj);
                    }
                    for head in [&t.ff_mult, &t.ff_shift] {
                        per_sample += tokens * (macs(&head.l0) + macs(&head.l3));
                    }
                }
            }
        }
        2.0 * (n_obs as f64 * per_obs + (n_obs * n_samples) as f64 * per_sample)
    }
}

#[cfg(test)]
mod tests {
    use crate::model::NinaModel;

    /// The paper's sizes: NinA-MLP about 1.2 MFLOP per sample, NinA-Transformer about 0.19 GFLOP (issue
    /// 30's figure), and the per-observation part paid once however many samples.
    #[test]
    fn paper_sizes_count_what_the_paths_compute() {
        let mlp = NinaModel::preset("nina-mlp", 0).unwrap().unwrap();
        let trans = NinaModel::preset("nina-transformer", 0).unwrap().unwrap();
        let per_sample = |m: &NinaModel| m.sampling_flops(1, 65) - m.sampling_flops(1, 64);
        let (fm, ft) = (per_sample(&mlp), per_sample(&trans));
        assert!(
            (1.0e6..1.5e6).contains(&fm),
            "NinA-MLP {fm} flops per sample"
        );
        assert!(
            (0.15e9..0.25e9).contains(&ft),
            "NinA-Transformer {ft} flops per sample"
        );
        let once = mlp.sampling_flops(1, 1) - fm;
        assert!(
            once > 0.0 && (mlp.sampling_flops(2, 1) - 2.0 * mlp.sampling_flops(1, 1)).abs() < 1.0
        );
    }
}
