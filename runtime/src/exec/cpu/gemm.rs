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

use super::fastmath::madd;
use super::team::Team;

/// Output widths are padded to this in the weight layout.
pub const PAD: usize = 16;

pub fn padded(out: usize) -> usize {
    out.div_ceil(PAD) * PAD
}

/// Index of W[i, o] in the panel layout of an `inp`-input matrix.
#[inline(always)]
pub fn panel_index(inp: usize, i: usize, o: usize) -> usize {
    (o / PAD) * inp * PAD + i * PAD + o % PAD
}

/// A row-major [inp][ws] matrix in the panel layout.
pub fn to_panels(row_major: &[f32], inp: usize, ws: usize) -> Vec<f32> {
    assert!(ws % PAD == 0 && row_major.len() == inp * ws);
    let mut w = vec![0.0; inp * ws];
    for i in 0..inp {
        for o in 0..ws {
            w[panel_index(inp, i, o)] = row_major[i * ws + o];
        }
    }
    w
}

/// A matrix operand in the panel layout: W[i, o] at `w[panel_index(inp, i, o)]`, `i < inp`,
/// `o < ws` (columns `out..ws` are zero).
#[derive(Clone, Copy)]
pub struct Weights<'a> {
    pub w: &'a [f32],
    pub ws: usize,
    pub inp: usize,
    pub out: usize,
}

/// One product's operands as raw pointers, so that two threads can each compute a disjoint range of
/// output columns of the same `y` (`super::team`). Built only by `gemm_on` after its bounds checks.
#[derive(Clone, Copy)]
pub(crate) struct RawGemm {
    x: *const f32,
    xs: usize,
    rows: usize,
    w: *const f32,
    ws: usize,
    inp: usize,
    out: usize,
    /// Null: no bias.
    bias: *const f32,
    y: *mut f32,
    ys: usize,
    accumulate: bool,
}

// SAFETY: a RawGemm is only handed to the team's helper while the thread that built it waits for the
// helper to finish (`Team::split`), and the two threads write disjoint column ranges of `y`.
unsafe impl Send for RawGemm {}

impl RawGemm {
    /// Multiply-adds of the whole product (what decides whether splitting it pays).
    fn macs(&self) -> usize {
        self.rows * self.inp * self.ws
    }
}

/// One portable tile: rows r0..r0+R, the panel at output o0 (16 accumulators per row, fixed sizes
/// so the compiler keeps them in vector registers).
///
/// # Safety
/// As `panels_portable`, for rows r0..r0+R and columns o0..o0+16.
#[inline(always)]
unsafe fn portable_tile<const FMA: bool, const R: usize>(g: &RawGemm, r0: usize, o0: usize) {
    let n = g.out.saturating_sub(o0).min(PAD);
    let panel = g.w.add(o0 * g.inp);
    let mut acc = [[0.0f32; PAD]; R];
    for (r, a) in acc.iter_mut().enumerate() {
        if g.accumulate {
            std::ptr::copy_nonoverlapping(g.y.add((r0 + r) * g.ys + o0), a.as_mut_ptr(), n);
        } else if !g.bias.is_null() {
            // The bias has ws entries, so a whole panel's worth is in bounds.
            std::ptr::copy_nonoverlapping(g.bias.add(o0), a.as_mut_ptr(), PAD);
        }
    }
    for i in 0..g.inp {
        let w = &*(panel.add(i * PAD) as *const [f32; PAD]);
        for (r, a) in acc.iter_mut().enumerate() {
            let xi = *g.x.add((r0 + r) * g.xs + i);
            for k in 0..PAD {
                a[k] = madd::<FMA>(xi, w[k], a[k]);
            }
        }
    }
    for (r, a) in acc.iter().enumerate() {
        std::ptr::copy_nonoverlapping(a.as_ptr(), g.y.add((r0 + r) * g.ys + o0), n);
    }
}

/// The portable form (any target; auto-vectorised, e.g. to simd128 on wasm32): per panel, tiles of
/// 4 rows, then single rows (3- and 2-row tiles compiled to spilling code in measurements: kept
/// out). Output columns `c0..c1` (`c0` a multiple of `PAD`).
///
/// # Safety
/// `g` was built by `gemm_on` (pointers valid for its extents), `c0 <= c1 <= ws`, and no other
/// thread touches columns `c0..c1` of `y` meanwhile.
#[inline(always)]
unsafe fn panels_portable<const FMA: bool>(g: &RawGemm, c0: usize, c1: usize) {
    let end = c1.min(g.out);
    let mut o0 = c0;
    while o0 < end {
        let mut r0 = 0;
        while r0 + 4 <= g.rows {
            portable_tile::<FMA, 4>(g, r0, o0);
            r0 += 4;
        }
        while r0 < g.rows {
            portable_tile::<FMA, 1>(g, r0, o0);
            r0 += 1;
        }
        o0 += PAD;
    }
}

/// AVX2 + FMA register-blocked tiles (x86_64; called only when the CPU has both).
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::RawGemm;
    use std::arch::x86_64::*;

    /// Loads 8 accumulators' initial values: y (accumulate), the bias, or zero.
    #[inline(always)]
    unsafe fn init(src: Option<*const f32>, n: usize) -> __m256 {
        match src {
            Some(p) if n >= 8 => _mm256_loadu_ps(p),
            Some(p) => {
                let mut t = [0.0f32; 8];
                std::ptr::copy_nonoverlapping(p, t.as_mut_ptr(), n);
                _mm256_loadu_ps(t.as_ptr())
            }
            None => _mm256_setzero_ps(),
        }
    }

    #[inline(always)]
    unsafe fn store(dst: *mut f32, v: __m256, n: usize) {
        if n >= 8 {
            _mm256_storeu_ps(dst, v);
        } else if n > 0 {
            let mut t = [0.0f32; 8];
            _mm256_storeu_ps(t.as_mut_ptr(), v);
            std::ptr::copy_nonoverlapping(t.as_ptr(), dst, n);
        }
    }

    /// Rows r0..r0+R, outputs o0..o0+8*V (o0 a multiple of 16, V even; R * V <= 12 accumulator
    /// registers).
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn tile<const R: usize, const V: usize>(g: &RawGemm, r0: usize, o0: usize) {
        debug_assert!(o0 + 8 * V <= g.ws && r0 + R <= g.rows);
        let mut acc = [[_mm256_setzero_ps(); V]; R];
        for (r, row) in acc.iter_mut().enumerate() {
            for (v, a) in row.iter_mut().enumerate() {
                let o = o0 + 8 * v;
                let n = g.out.saturating_sub(o).min(8);
                let src = if g.accumulate {
                    Some(g.y.add((r0 + r) * g.ys + o) as *const f32)
                } else if g.bias.is_null() {
                    None
                } else {
                    Some(g.bias.add(o))
                };
                // The bias has ws entries, so a full load is always in bounds.
                *a = init(src, if g.accumulate { n } else { 8 });
            }
        }
        // Vector v's weights: panel (o0 + 8v) / 16, lanes (o0 + 8v) % 16 of each input's 16.
        let mut wp = [g.w; V];
        for (v, p) in wp.iter_mut().enumerate() {
            let o = o0 + 8 * v;
            *p = g.w.add((o / 16) * g.inp * 16 + o % 16);
        }
        for i in 0..g.inp {
            let mut wv = [_mm256_setzero_ps(); V];
            for (v, slot) in wv.iter_mut().enumerate() {
                *slot = _mm256_loadu_ps(wp[v].add(i * 16));
            }
            for (r, row) in acc.iter_mut().enumerate() {
                let a = _mm256_set1_ps(*g.x.add((r0 + r) * g.xs + i));
                for (v, slot) in row.iter_mut().enumerate() {
                    *slot = _mm256_fmadd_ps(a, wv[v], *slot);
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            for (v, a) in row.iter().enumerate() {
                let o = o0 + 8 * v;
                store(
                    g.y.add((r0 + r) * g.ys + o),
                    *a,
                    g.out.saturating_sub(o).min(8),
                );
            }
        }
    }
}

/// Output columns `c0..c1` (multiples of `PAD`, `c1 <= ws`) of the product described by `g`.
///
/// # Safety
/// As `panels_portable`; with `FMA` the CPU has AVX2 and FMA.
#[inline(always)]
pub(crate) unsafe fn run_cols<const FMA: bool>(g: &RawGemm, c0: usize, c1: usize) {
    #[cfg(target_arch = "x86_64")]
    if FMA {
        let end = c1.min(g.out);
        if g.rows == 1 {
            let mut o0 = c0;
            while o0 + 64 <= c1 {
                avx2::tile::<1, 8>(g, 0, o0);
                o0 += 64;
            }
            // The last 1..=3 panels as one tile: one dependent FMA chain per accumulator, so a
            // panel at a time (2 chains) would wait on the FMA latency.
            match end.saturating_sub(o0).div_ceil(16) {
                0 => {}
                1 => avx2::tile::<1, 2>(g, 0, o0),
                2 => avx2::tile::<1, 4>(g, 0, o0),
                _ => avx2::tile::<1, 6>(g, 0, o0),
            }
            return;
        }
        // Panels outer, rows inner: a panel (inp x 16 floats) comes from memory once and every row
        // tile reuses it from L1/L2 (rows outer re-read all of W per row group: the paper
        // Transformer at batch 64 was bandwidth-bound on that). 6-row tiles while more than 6 rows
        // remain, then one tile for the last 1..=6 (4-row tiles keep only 8 FMAs in flight, at the
        // FMA latency x throughput limit: slower on small products, docs/performance.md).
        let mut o0 = c0;
        while o0 < end {
            let mut r0 = 0;
            while g.rows - r0 > 6 {
                avx2::tile::<6, 2>(g, r0, o0);
                r0 += 6;
            }
            match g.rows - r0 {
                0 => {}
                1 => avx2::tile::<1, 2>(g, r0, o0),
                2 => avx2::tile::<2, 2>(g, r0, o0),
                3 => avx2::tile::<3, 2>(g, r0, o0),
                4 => avx2::tile::<4, 2>(g, r0, o0),
                5 => avx2::tile::<5, 2>(g, r0, o0),
                _ => avx2::tile::<6, 2>(g, r0, o0),
            }
            o0 += 16;
        }
        return;
    }
    panels_portable::<FMA>(g, c0, c1)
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
            if super::super::has_avx2_fma() {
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
        let fma = super::super::has_avx2_fma();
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
        let fma = super::super::has_avx2_fma();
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
