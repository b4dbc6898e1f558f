//! The panel layout of the CPU path's weights and the raw kernels over it (see `gemm.rs`, the safe
//! entry point, for the design): the tiles that compute a range of output columns of one product from
//! raw pointers, so that the team's helper thread (`team.rs`) can run half of a product that `gemm.rs`
//! split. Below both: neither imports the other through here.

use super::fastmath::madd;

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

/// One product's operands as raw pointers, so that two threads can each compute a disjoint range of
/// output columns of the same `y` (`super::team`). Built only by `gemm_on` after its bounds checks.
#[derive(Clone, Copy)]
pub(crate) struct RawGemm {
    pub x: *const f32,
    pub xs: usize,
    pub rows: usize,
    pub w: *const f32,
    pub ws: usize,
    pub inp: usize,
    pub out: usize,
    /// Null: no bias.
    pub bias: *const f32,
    pub y: *mut f32,
    pub ys: usize,
    pub accumulate: bool,
}

// SAFETY: a RawGemm is only handed to the team's helper while the thread that built it waits for the
// helper to finish (`Team::split`), and the two threads write disjoint column ranges of `y`.
unsafe impl Send for RawGemm {}

impl RawGemm {
    /// Multiply-adds of the whole product (what decides whether splitting it pays).
    pub fn macs(&self) -> usize {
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
            tile::<FMA, 4>(g, r0, o0);
            r0 += 4;
        }
        while r0 < g.rows {
            tile::<FMA, 1>(g, r0, o0);
            r0 += 1;
        }
        o0 += PAD;
    }
}

/// The portable tile, or in a wasm build with simd128 the explicit form of its 4-row tiles (the same
/// arithmetic in the same order, so the same bits; `simd128` below). Single rows stay portable: the
/// explicit 1-row form measured slower (NinA-MLP batch 1 in Chromium 0.36-0.40 ms against 0.28).
#[inline(always)]
unsafe fn tile<const FMA: bool, const R: usize>(g: &RawGemm, r0: usize, o0: usize) {
    #[cfg(all(target_arch = "wasm32", target_feature = "simd128"))]
    if R == 4 {
        simd128::tile::<R>(g, r0, o0, 0);
        simd128::tile::<R>(g, r0, o0, 8);
        return;
    }
    portable_tile::<FMA, R>(g, r0, o0);
}

/// The browser's tile: wasm simd128, R rows x 8 columns (half a panel) in 2R vectors, so the
/// accumulators, the two weight vectors and the splat fit x86's 16 vector registers when the browser
/// compiles it (the portable 4 x 16 tile, auto-vectorised, does not). Multiply, then add, in the
/// portable tile's order: the same bits as `portable_tile::<false, R>`.
#[cfg(all(target_arch = "wasm32", target_feature = "simd128"))]
mod simd128 {
    use super::{RawGemm, PAD};
    use core::arch::wasm32::*;
    use core::ptr::{read_unaligned, write_unaligned};

    /// Rows r0..r0+R, columns o0+h..o0+h+8 of the panel at o0 (h is 0 or 8).
    ///
    /// # Safety
    /// As `portable_tile`.
    #[inline(always)]
    pub unsafe fn tile<const R: usize>(g: &RawGemm, r0: usize, o0: usize, h: usize) {
        let n = g.out.saturating_sub(o0 + h).min(8);
        if n == 0 {
            return;
        }
        let panel = g.w.add(o0 * g.inp + h);
        let mut acc = [[f32x4_splat(0.0); 2]; R];
        for (r, a) in acc.iter_mut().enumerate() {
            let mut t = [0.0f32; 8];
            if g.accumulate {
                core::ptr::copy_nonoverlapping(
                    g.y.add((r0 + r) * g.ys + o0 + h),
                    t.as_mut_ptr(),
                    n,
                );
            } else if !g.bias.is_null() {
                // The bias has ws (a multiple of PAD) entries: this half panel is in bounds.
                core::ptr::copy_nonoverlapping(g.bias.add(o0 + h), t.as_mut_ptr(), 8);
            }
            *a = [
                read_unaligned(t.as_ptr() as *const v128),
                read_unaligned(t.as_ptr().add(4) as *const v128),
            ];
        }
        for i in 0..g.inp {
            let wp = panel.add(i * PAD);
            let w0 = read_unaligned(wp as *const v128);
            let w1 = read_unaligned(wp.add(4) as *const v128);
            for (r, a) in acc.iter_mut().enumerate() {
                let xi = f32x4_splat(*g.x.add((r0 + r) * g.xs + i));
                #[cfg(target_feature = "relaxed-simd")]
                {
                    a[0] = f32x4_relaxed_madd(xi, w0, a[0]);
                    a[1] = f32x4_relaxed_madd(xi, w1, a[1]);
                }
                #[cfg(not(target_feature = "relaxed-simd"))]
                {
                    a[0] = f32x4_add(f32x4_mul(xi, w0), a[0]);
                    a[1] = f32x4_add(f32x4_mul(xi, w1), a[1]);
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            let mut t = [0.0f32; 8];
            write_unaligned(t.as_mut_ptr() as *mut v128, a[0]);
            write_unaligned(t.as_mut_ptr().add(4) as *mut v128, a[1]);
            core::ptr::copy_nonoverlapping(t.as_ptr(), g.y.add((r0 + r) * g.ys + o0 + h), n);
        }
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

    /// Several rows, output columns `c0..end`: panels outer, rows inner. A panel (inp x 16 floats)
    /// comes from memory once and every row tile reuses it from L1/L2 (rows outer re-read all of W
    /// per row group: the paper Transformer at batch 64 was bandwidth-bound on that). 6-row tiles
    /// while more than 6 rows remain, then one tile for the last 1..=6 (4-row tiles keep only 8 FMAs
    /// in flight, at the FMA latency x throughput limit: slower on small products,
    /// docs/performance.md). With several row tiles, the next panel's cache lines (one per input)
    /// are prefetched a share before each, so it streams in while this panel's tiles run. Out of line with its own
    /// target features, so that `run_cols` stays small where it is inlined (a bigger `run_cols`
    /// once stopped the conditioners inlining into the AVX2/FMA entry point: libm `fmaf` calls).
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn panels(g: &RawGemm, c0: usize, end: usize) {
        if g.rows == 0 {
            return;
        }
        let share = g.inp.div_ceil(g.rows.div_ceil(6));
        let mut o0 = c0;
        while o0 < end {
            let next = g.w.add((o0 + 16) * g.inp);
            // Only with several row tiles per panel: with one (batch 1's 5 rows) the burst of
            // prefetches competes with the panel's own stream (NinA-Transformer b1 7.6-7.8 ->
            // 8.3-8.6 ms when it ran there too).
            let more = o0 + 16 < end && g.rows > 6;
            let mut line = 0;
            let mut prefetch = || {
                if more {
                    let to = (line + share).min(g.inp);
                    for l in line..to {
                        _mm_prefetch::<_MM_HINT_T0>(next.add(l * 16) as *const i8);
                    }
                    line = to;
                }
            };
            let mut r0 = 0;
            while g.rows - r0 > 6 {
                prefetch();
                tile::<6, 2>(g, r0, o0);
                r0 += 6;
            }
            prefetch();
            match g.rows - r0 {
                0 => {}
                1 => tile::<1, 2>(g, r0, o0),
                2 => tile::<2, 2>(g, r0, o0),
                3 => tile::<3, 2>(g, r0, o0),
                4 => tile::<4, 2>(g, r0, o0),
                5 => tile::<5, 2>(g, r0, o0),
                _ => tile::<6, 2>(g, r0, o0),
            }
            o0 += 16;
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
        avx2::panels(g, c0, end);
        return;
    }
    panels_portable::<FMA>(g, c0, c1)
}
