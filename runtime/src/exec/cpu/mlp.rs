//! NinA-MLP on the CPU. Precomputed at load: transposed weights, the scale and shift nets' first
//! layers fused into one [half -> 2h] matrix, W and W^-1 of every PLU. Per observation (see
//! `exec::pack::ContextPack`): c = cond_proj(h) and each coupling's conditioning term W0[:, half:] c + b0.

use super::kernels::{ensure, gelu_rows, tanh_all, Dense, Norm};
use super::step::{Scratch, StepFrame};
use crate::model::{Coupling, FlowStep, MlpNet};

/// The two hidden layers and the output layer of one conditioner net.
struct NetTail {
    n1: Norm,
    l3: Dense,
    n4: Norm,
    l6: Dense,
}

pub(super) struct MlpStep {
    frame: StepFrame,
    /// [half -> 2h]: the x1 part of both nets' first layer (scale first), no bias; the conditioning
    /// part with the biases is in the per-observation context (`ContextPack`).
    first_x: Dense,
    nets: [NetTail; 2],
    h: usize,
    half: usize,
}

fn tail(n: &MlpNet) -> NetTail {
    NetTail {
        n1: Norm::from(&n.n1),
        l3: Dense::from_linear(&n.l3),
        n4: Norm::from(&n.n4),
        l6: Dense::from_linear(&n.l6),
    }
}

impl MlpStep {
    /// f32 values of scratch one row needs in a call (`conditioner`'s a, b, s, t and the frame's
    /// tmp of `fdim`): what `CpuExec::working_bytes` counts.
    pub(super) fn scratch_per_row(&self, fdim: usize) -> usize {
        2 * (2 * self.h) + 2 * self.half + fdim
    }

    pub(super) fn new(st: &FlowStep, half: usize, h: usize) -> Self {
        let Coupling::Mlp(m) = &st.coupling else {
            unreachable!("MLP step built from a non-MLP coupling")
        };
        let first_x = Dense::concat_outputs(&[
            Dense::from_linear_cols(&m.scale_net.l0, 0, half, false),
            Dense::from_linear_cols(&m.shift_net.l0, 0, half, false),
        ]);
        MlpStep {
            frame: StepFrame::new(st, 1, half),
            first_x,
            nets: [tail(&m.scale_net), tail(&m.shift_net)],
            h,
            half,
        }
    }

    /// s = tanh(scale_net(x1, c)) into `s` and t = shift_net(x1, c) into `t`, [rows, half] each.
    #[inline(always)]
    fn conditioner<const FMA: bool>(
        &self,
        x: &[f32],
        fdim: usize,
        rows: usize,
        ctx: &[f32],
        sc: &mut Scratch,
    ) {
        let (h, half) = (self.h, self.half);
        ensure(&mut sc.a, rows * 2 * h);
        ensure(&mut sc.b, rows * 2 * h);
        ensure(&mut sc.s, rows * half);
        ensure(&mut sc.t, rows * half);
        // First layer: x1 W0x^T + (W0c c + b0).
        self.first_x.apply::<FMA>(x, fdim, rows, &mut sc.a, 2 * h);
        for r in 0..rows {
            for (v, cv) in sc.a[r * 2 * h..(r + 1) * 2 * h].iter_mut().zip(ctx) {
                *v += cv;
            }
        }
        for (j, net) in self.nets.iter().enumerate() {
            let a = &mut sc.a[j * h..];
            net.n1.apply(a, 2 * h, rows);
            gelu_rows::<FMA>(a, 2 * h, rows, h);
            let b = &mut sc.b[j * h..];
            net.l3.apply::<FMA>(a, 2 * h, rows, b, 2 * h);
            net.n4.apply(b, 2 * h, rows);
            gelu_rows::<FMA>(b, 2 * h, rows, h);
            let dst = if j == 0 { &mut sc.s } else { &mut sc.t };
            net.l6.apply::<FMA>(b, 2 * h, rows, dst, half);
        }
        tanh_all::<FMA>(&mut sc.s[..rows * half]);
    }

    /// One step of the inverse on `rows` rows of `x` ([rows, F]); adds the step's log-det to `ld`.
    #[inline(always)]
    pub(super) fn inverse<const FMA: bool>(
        &self,
        x: &mut [f32],
        fdim: usize,
        rows: usize,
        ctx: &[f32],
        ld: &mut [f64],
        sc: &mut Scratch,
    ) {
        self.frame.inverse::<FMA>(x, fdim, rows, ld, sc, |x, sc| {
            self.conditioner::<FMA>(x, fdim, rows, ctx, sc)
        });
    }

    /// One step of the forward (density) direction.
    #[inline(always)]
    pub(super) fn forward<const FMA: bool>(
        &self,
        x: &mut [f32],
        fdim: usize,
        rows: usize,
        ctx: &[f32],
        ld: &mut [f64],
        sc: &mut Scratch,
    ) {
        self.frame.forward::<FMA>(x, fdim, rows, ld, sc, |x, sc| {
            self.conditioner::<FMA>(x, fdim, rows, ctx, sc)
        });
    }
}
