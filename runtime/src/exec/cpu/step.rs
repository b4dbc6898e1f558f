//! What every CPU flow step shares: a PLU layer's matrices and the working memory a step writes into.

use super::kernels::Dense;
use crate::model::Plu;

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
