//! The CPU path's one matrix kernel: Y = B + X W (or Y += X W), `out` padded to a multiple of 16, W
//! stored in *panels* of 16 output columns: panel p holds W[0..inp, 16p..16p+16] contiguously, so a
//! tile walks its panel front to back and the hardware prefetcher streams it (row-major W made every
//! tile stride across rows, one cache line per input: 2.2x slower at batch 1 on the paper-size
//! Transformer, docs/performance.md). Register-blocked tiles keep the accumulators in registers
//! across the whole reduction, so each FMA costs one broadcast or one weight load and no store.
//! Tiles (AVX2 + FMA): up to 6 rows x 16 outputs (one panel; per panel, 6-row tiles while more than
//! 6 rows remain, so each panel is read from memory once per call), 1 row x 64 outputs
//! for matrix-vector work; elsewhere (wasm32, other CPUs) a portable form of the same panel loop.
//! Every output is summed over the inputs in order from its initial value, so every tile shape
//! gives the same bits for a row whatever the other rows are (the FMA tiles and the portable form
//! differ only by rounding: fused against separate multiply and add).

pub use super::panels::{padded, panel_index, to_panels, PAD};
use super::panels::{run_cols, RawGemm};
use super::team::Team;

/// A matrix operand in the panel layout: W[i, o] at `w[panel_index(inp, i, o)]`, `i < inp`,
/// `o < ws` (columns `out..ws` are zero).
#[derive(Clone, Copy)]
pub struct Weights<'a> {
    pub w: &'a [f32],
    pub ws: usize,
    pub inp: usize,
    pub out: usize,
}

/// Products at least this large (multiply-adds) are split across the team's two threads; below it
/// the hand-off costs more than half the product (docs/performance.md). 64k was measured on the
/// 2026-12-14 host; on the slower 2026-12-16 VM a hand-off costs more, and the small MetaWorld models
/// (largest product 82k) ran slower with the helper (NinA-Transformer server compute 0.65 against
/// 0.47 ms on one thread). 256k keeps every paper-size split (the smallest, NinA-MLP's 1 x 1024 x 256
/// cond_proj, is 262k).
pub(crate) const SPLIT_MACS: usize = 256 * 1024;

/// y[r, 0..out] = bias + x[r, 0..inp] W (or += x W when `accumulate`), rows at strides xs / ys.
/// `bias`, when given, has `ws` entries. With a team, large products are split by output columns
/// between this thread and the team's helper.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub fn gemm_on<const FMA: bool>(
    team: Option<&Team>,
    x: &[f32],
    xs: usize,
    rows: usize,
    m: Weights,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ys: usize,
    accumulate: bool,
) {
    assert!(m.w.len() >= m.inp * m.ws && m.ws % PAD == 0 && m.out <= m.ws);
    assert!(
        rows == 0 || ((rows - 1) * xs + m.inp <= x.len() && (rows - 1) * ys + m.out <= y.len())
    );
    assert!(bias.is_none_or(|b| b.len() >= m.ws));
    let g = RawGemm {
        x: x.as_ptr(),
        xs,
        rows,
        w: m.w.as_ptr(),
        ws: m.ws,
        inp: m.inp,
        out: m.out,
        bias: bias.map_or(std::ptr::null(), |b| b.as_ptr()),
        y: y.as_mut_ptr(),
        ys,
        accumulate,
    };
    // Split point: half the columns, on a 64-column boundary (the one-row tile's width) when the
    // product is wide enough, else on a PAD boundary.
    let unit = if m.ws >= 256 { 64 } else { PAD };
    let mid = (m.ws / 2).div_ceil(unit) * unit;
    match team {
        Some(t) if g.macs() >= SPLIT_MACS && mid < m.out => {
            // SAFETY: the asserts above bound every pointer for columns 0..ws; this thread computes
            // 0..mid and the helper mid..ws, disjoint; `split` returns only after the helper is done.
            // FMA = true is only instantiated inside CpuExec's AVX2/FMA entry points.
            unsafe { t.split(g, mid, m.ws, || run_cols::<FMA>(&g, 0, mid)) }
        }
        // SAFETY: as above, all columns on this thread.
        _ => unsafe { run_cols::<FMA>(&g, 0, m.ws) },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic x [rows, inp], padded row-major W [inp, ws] and bias [ws] for a shape; returns
    /// ws too.
    fn operands(rows: usize, inp: usize, out: usize) -> (usize, Vec<f32>, Vec<f32>, Vec<f32>) {
        let ws = padded(out);
        let x = (0..rows * inp)
            .map(|i| ((i * 37 % 23) as f32 - 11.0) / 7.0)
            .collect();
        let mut w = vec![0.0f32; inp * ws];
        for i in 0..inp {
            for o in 0..out {
                w[i * ws + o] = ((i * 13 + o * 7) % 19) as f32 / 19.0 - 0.5;
            }
        }
        let bias = (0..ws)
            .map(|o| if o < out { o as f32 / 10.0 } else { 0.0 })
            .collect();
        (ws, x, w, bias)
    }

    fn panel_weights(panels: &[f32], ws: usize, inp: usize, out: usize) -> Weights<'_> {
        Weights {
            w: panels,
            ws,
            inp,
            out,
        }
    }

    #[test]
    fn gemm_matches_the_naive_product_for_every_tail() {
        for &(rows, inp, out) in &[
            (1, 3, 1),
            (1, 291, 128),
            (1, 64, 35),
            (1, 20, 100),
            (1, 20, 90),
            (1, 70, 80),
            (13, 20, 48),
            (2, 40, 100),
            (3, 35, 35),
            (4, 64, 64),
            (5, 256, 200),
            (6, 19, 64),
            (7, 17, 70),
            (9, 256, 768),
            (11, 30, 33),
            (64, 64, 35),
        ] {
            let (ws, x, w, bias) = operands(rows, inp, out);
            let panels = to_panels(&w, inp, ws);
            let m = panel_weights(&panels, ws, inp, out);
            let mut y = vec![0.0f32; rows * out];
            gemm_on::<false>(None, &x, inp, rows, m, Some(&bias), &mut y, out, false);
            let mut y2 = y.clone();
            gemm_on::<false>(None, &x, inp, rows, m, None, &mut y2, out, true);
            #[cfg(target_arch = "x86_64")]
            if super::super::fastmath::has_avx2_fma() {
                let mut yf = vec![0.0f32; rows * out];
                gemm_on::<true>(None, &x, inp, rows, m, Some(&bias), &mut yf, out, false);
                let mut yf2 = yf.clone();
                gemm_on::<true>(None, &x, inp, rows, m, None, &mut yf2, out, true);
                for (a, b) in yf.iter().zip(&y).chain(yf2.iter().zip(&y2)) {
                    assert!(
                        (a - b).abs() < 1e-4 * b.abs().max(1.0),
                        "fma tile {a} vs {b}"
                    );
                }
            }
            for r in 0..rows {
                for o in 0..out {
                    let want: f64 = bias[o] as f64
                        + (0..inp)
                            .map(|i| x[r * inp + i] as f64 * w[i * ws + o] as f64)
                            .sum::<f64>();
                    let got = y[r * out + o] as f64;
                    assert!(
                        (got - want).abs() < 1e-4 * want.abs().max(1.0),
                        "({rows},{inp},{out}) [{r},{o}]: {got} vs {want}"
                    );
                    let twice = y2[r * out + o] as f64;
                    assert!(
                        (twice - (2.0 * want - bias[o] as f64)).abs() < 2e-4 * want.abs().max(1.0)
                    );
                }
            }
        }
    }

    /// A row's result does not depend on how many rows share the call (which tile shape ran it).
    #[test]
    fn every_tile_shape_gives_a_row_the_same_bits() {
        let fma = super::super::fastmath::has_avx2_fma();
        let (inp, out) = (37, 150);
        let (ws, x, w, bias) = operands(13, inp, out);
        let panels = to_panels(&w, inp, ws);
        let m = panel_weights(&panels, ws, inp, out);
        let run = |rows: usize, x: &[f32], fused: bool| {
            let mut y = vec![0.0f32; rows * out];
            if fused {
                gemm_on::<true>(None, x, inp, rows, m, Some(&bias), &mut y, out, false);
            } else {
                gemm_on::<false>(None, x, inp, rows, m, Some(&bias), &mut y, out, false);
            }
            y
        };
        for fused in [false, fma] {
            let alone: Vec<Vec<f32>> = (0..13)
                .map(|r| run(1, &x[r * inp..(r + 1) * inp], fused))
                .collect();
            for rows in 1..=13 {
                let y = run(rows, &x, fused);
                for (r, want) in alone.iter().enumerate().take(rows) {
                    assert_eq!(&y[r * out..(r + 1) * out], &want[..], "row {r} of {rows}");
                }
            }
        }
    }

    /// Products split between two threads (`Team`) equal the one-thread product exactly (the same
    /// tiles run on each column), for shapes above the split threshold with ragged widths, one and
    /// several rows, with a bias and accumulating.
    #[test]
    fn a_team_split_matches_one_thread_exactly() {
        let fma = super::super::fastmath::has_avx2_fma();
        for &(rows, inp, out) in &[
            (1, 300, 1000),
            (5, 256, 768),
            (5, 256, 230),
            (3, 700, 130),
            (10, 256, 256),
        ] {
            let (ws, x, w, bias) = operands(rows, inp, out);
            let panels = to_panels(&w, inp, ws);
            let m = panel_weights(&panels, ws, inp, out);
            assert!(
                rows * inp * ws >= SPLIT_MACS,
                "shape below the split threshold"
            );
            let one = |acc: bool, y: &mut Vec<f32>| {
                if fma {
                    gemm_on::<true>(None, &x, inp, rows, m, Some(&bias), y, out, acc)
                } else {
                    gemm_on::<false>(None, &x, inp, rows, m, Some(&bias), y, out, acc)
                }
            };
            let mut want = vec![0.5f32; rows * out];
            one(false, &mut want);
            one(true, &mut want);
            let helper = super::super::team::Helper::spawn(fma).expect("a helper thread");
            let mut got = vec![0.5f32; rows * out];
            {
                let session = helper.session();
                let t = session.team();
                for acc in [false, true] {
                    if fma {
                        gemm_on::<true>(Some(t), &x, inp, rows, m, Some(&bias), &mut got, out, acc)
                    } else {
                        gemm_on::<false>(Some(t), &x, inp, rows, m, Some(&bias), &mut got, out, acc)
                    }
                }
            }
            assert_eq!(got, want, "({rows},{inp},{out})");
        }
    }
}
