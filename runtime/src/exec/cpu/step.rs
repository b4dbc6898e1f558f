//! What every CPU flow step shares: the step's skeleton around its coupling's conditioner (the PLU
//! layer, the affine coupling, the permutation, in the reference's order for each direction), a PLU
//! layer's matrices, and the working memory a step writes into. A coupling type (mlp.rs, trans.rs)
//! brings only its conditioner.

use super::kernels::{couple_rows, ensure, matvec_rows, permute_rows, Dense};
use crate::model::{FlowStep, Plu};

/// The parts of a flow step that are the same for every coupling type.
pub(crate) struct StepFrame {
    perm: Vec<usize>,
    inv_perm: Vec<usize>,
    plu: Option<PluCpu>,
    /// Values per permuted unit: 1 (MLP: features) or D (Transformer: tokens of D actions).
    unit: usize,
    /// Values of x2 the coupling transforms with (s, t): F / 2, or half the tokens times D.
    coupled: usize,
}

impl StepFrame {
    pub fn new(st: &FlowStep, unit: usize, coupled: usize) -> Self {
        StepFrame {
            perm: st.perm.clone(),
            inv_perm: st.inv_perm.clone(),
            plu: st.plu.as_ref().map(PluCpu::new),
            unit,
            coupled,
        }
    }

    /// One step of the inverse on `rows` rows of `x` ([rows, F]): x = W^-1 x (PLU), s, t =
    /// `conditioner(x)` into `sc.s`, `sc.t`, x2 = (x2 - t) e^-s, x = x[inv_perm]; adds the log-det.
    #[inline(always)]
    pub fn inverse<const FMA: bool>(
        &self,
        x: &mut [f32],
        fdim: usize,
        rows: usize,
        ld: &mut [f64],
        sc: &mut Scratch,
        conditioner: impl FnOnce(&[f32], &mut Scratch),
    ) {
        ensure(&mut sc.tmp, rows * fdim);
        if let Some(p) = &self.plu {
            matvec_rows::<FMA>(x, &mut sc.tmp, &p.w_inv, fdim, rows);
        }
        conditioner(x, sc);
        let plu_ld = self.plu.as_ref().map_or(0.0, |p| p.log_det);
        couple_rows::<FMA>(x, fdim, self.coupled, rows, &sc.s, &sc.t, ld, plu_ld, true);
        permute_rows(x, &mut sc.tmp, &self.inv_perm, self.unit, rows);
    }

    /// One step of the forward (density) direction: the inverse's operations in reverse.
    #[inline(always)]
    pub fn forward<const FMA: bool>(
        &self,
        x: &mut [f32],
        fdim: usize,
        rows: usize,
        ld: &mut [f64],
        sc: &mut Scratch,
        conditioner: impl FnOnce(&[f32], &mut Scratch),
    ) {
        ensure(&mut sc.tmp, rows * fdim);
        permute_rows(x, &mut sc.tmp, &self.perm, self.unit, rows);
        conditioner(x, sc);
        let plu_ld = self.plu.as_ref().map_or(0.0, |p| p.log_det);
        couple_rows::<FMA>(x, fdim, self.coupled, rows, &sc.s, &sc.t, ld, plu_ld, false);
        if let Some(p) = &self.plu {
            matvec_rows::<FMA>(x, &mut sc.tmp, &p.w, fdim, rows);
        }
    }
}

/// A PLU layer's matrices in f32, computed once in f64.
pub(crate) struct PluCpu {
    pub w: Dense,
    pub w_inv: Dense,
    pub log_det: f64,
}

impl PluCpu {
    pub fn new(p: &Plu) -> Self {
        let f32s = |m: Vec<f64>| m.into_iter().map(|v| v as f32).collect::<Vec<_>>();
        PluCpu {
            w: Dense::from_cols(&f32s(p.weight_f64()), None, p.dim, p.dim),
            w_inv: Dense::from_cols(&f32s(p.inverse_f64()), None, p.dim, p.dim),
            log_det: p.log_det(),
        }
    }
}

/// Working memory, grown on demand and reused.
#[derive(Default)]
pub(crate) struct Scratch {
    pub a: Vec<f32>,
    pub b: Vec<f32>,
    pub e: Vec<f32>,
    pub s: Vec<f32>,
    pub t: Vec<f32>,
    pub x1: Vec<f32>,
    pub tmp: Vec<f32>,
    pub scores: Vec<f32>,
}
