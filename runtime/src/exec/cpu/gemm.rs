//! The CPU path's one matrix kernel: Y = B + X W (or Y += X W) with W stored [in][out] and `out`
//! padded to a multiple of 16. Register-blocked tiles keep the accumulators in registers across the
//! whole reduction, so each FMA costs one broadcast or one weight load and no store (the axpy form
//! it replaced loaded and stored Y for every input: measured in docs/performance.md).
//! Tiles (AVX2 + FMA): 4 rows x 16 outputs when there are 4+ rows, 1 row x 64 outputs for
//! matrix-vector work; elsewhere (wasm32, other CPUs) an auto-vectorised axpy form.

use super::fastmath::madd;

/// Output widths are padded to this in the weight layout.
pub const PAD: usize = 16;

pub fn padded(out: usize) -> usize {
    out.div_ceil(PAD) * PAD
}

/// A matrix operand: `w[i * ws + o]`, `i < inp`, `o < ws` (columns `out..ws` are zero).
#[derive(Clone, Copy)]
pub struct Weights<'a> {
    pub w: &'a [f32],
    pub ws: usize,
    pub inp: usize,
    pub out: usize,
}

/// The portable form (any target; auto-vectorised, e.g. to simd128 on wasm32): axpy over output
/// rows, row tiles of 8 so each weight row is loaded once per tile.
#[inline(always)]
fn gemm_axpy<const FMA: bool>(
    x: &[f32],
    xs: usize,
    rows: usize,
    m: Weights,
    bias: Option<&[f32]>,
    y: &mut [f32],
    ys: usize,
    accumulate: bool,
) {
    let out = m.out;
    let mut r0 = 0;
    while r0 < rows {
        let r1 = (r0 + 8).min(rows);
        if !accumulate {
            for r in r0..r1 {
                match bias {
                    Some(b) => y[r * ys..r * ys + out].copy_from_slice(&b[..out]),
                    None => y[r * ys..r * ys + out].fill(0.0),
                }
            }
        }
        for i in 0..m.inp {
            let w = &m.w[i * m.ws..i * m.ws + out];
            for r in r0..r1 {
                let xi = x[r * xs + i];
                for (yo, wo) in y[r * ys..r * ys + out].iter_mut().zip(w) {
                    *yo = madd::<FMA>(xi, *wo, *yo);
                }
            }
        }
        r0 = r1;
    }
}

/// AVX2 + FMA register-blocked tiles (x86_64; called only when the CPU has both).
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::Weights;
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

    /// Rows r0..r0+R (R <= 4), outputs o0..o0+8*V (V <= 8, R * V <= 8 accumulator registers used
    /// per group of 8 lanes).
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn tile<const R: usize, const V: usize>(
        x: &[f32],
        xs: usize,
        r0: usize,
        m: Weights,
        o0: usize,
        bias: Option<&[f32]>,
        y: &mut [f32],
        ys: usize,
        accumulate: bool,
    ) {
        debug_assert!(o0 + 8 * V <= m.ws && (r0 + R - 1) * xs + m.inp <= x.len());
        let mut acc = [[_mm256_setzero_ps(); V]; R];
        for (r, row) in acc.iter_mut().enumerate() {
            for (v, a) in row.iter_mut().enumerate() {
                let o = o0 + 8 * v;
                let n = m.out.saturating_sub(o).min(8);
                let src = if accumulate {
                    Some(y.as_ptr().add((r0 + r) * ys + o))
                } else {
                    bias.map(|b| b.as_ptr().add(o))
                };
                // The bias has ws entries, so a full load is always in bounds.
                *a = init(src, if accumulate { n } else { 8 });
            }
        }
        let w = m.w.as_ptr();
        let xp = x.as_ptr();
        for i in 0..m.inp {
            let wr = w.add(i * m.ws + o0);
            let mut wv = [_mm256_setzero_ps(); V];
            for (v, slot) in wv.iter_mut().enumerate() {
                *slot = _mm256_loadu_ps(wr.add(8 * v));
            }
            for (r, row) in acc.iter_mut().enumerate() {
                let a = _mm256_set1_ps(*xp.add((r0 + r) * xs + i));
                for (v, slot) in row.iter_mut().enumerate() {
                    *slot = _mm256_fmadd_ps(a, wv[v], *slot);
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            for (v, a) in row.iter().enumerate() {
                let o = o0 + 8 * v;
                store(
                    y.as_mut_ptr().add((r0 + r) * ys + o),
                    *a,
                    m.out.saturating_sub(o).min(8),
                );
            }
        }
    }
}

/// y[r, 0..out] = bias + x[r, 0..inp] W (or += x W when `accumulate`), rows at strides xs / ys.
/// `bias`, when given, has `ws` entries.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub fn gemm<const FMA: bool>(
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
    #[cfg(target_arch = "x86_64")]
    if FMA {
        // SAFETY: FMA = true is only instantiated inside CpuExec::run_avx2_fma, entered after
        // detecting AVX2 and FMA; the asserts above bound every pointer the tiles touch.
        unsafe {
            let mut r0 = 0;
            while r0 + 4 <= rows {
                let mut o0 = 0;
                while o0 < m.out {
                    avx2::tile::<4, 2>(x, xs, r0, m, o0, bias, y, ys, accumulate);
                    o0 += 16;
                }
                r0 += 4;
            }
            while r0 < rows {
                let mut o0 = 0;
                while o0 + 64 <= m.ws {
                    avx2::tile::<1, 8>(x, xs, r0, m, o0, bias, y, ys, accumulate);
                    o0 += 64;
                }
                while o0 < m.out {
                    avx2::tile::<1, 2>(x, xs, r0, m, o0, bias, y, ys, accumulate);
                    o0 += 16;
                }
                r0 += 1;
            }
        }
        return;
    }
    gemm_axpy::<FMA>(x, xs, rows, m, bias, y, ys, accumulate);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gemm_matches_the_naive_product_for_every_tail() {
        for &(rows, inp, out) in &[
            (1, 3, 1),
            (1, 291, 128),
            (3, 35, 35),
            (4, 64, 64),
            (7, 17, 70),
            (9, 256, 768),
            (64, 64, 35),
        ] {
            let ws = padded(out);
            let x: Vec<f32> = (0..rows * inp)
                .map(|i| ((i * 37 % 23) as f32 - 11.0) / 7.0)
                .collect();
            let mut w = vec![0.0f32; inp * ws];
            for i in 0..inp {
                for o in 0..out {
                    w[i * ws + o] = ((i * 13 + o * 7) % 19) as f32 / 19.0 - 0.5;
                }
            }
            let bias: Vec<f32> = (0..ws)
                .map(|o| if o < out { o as f32 / 10.0 } else { 0.0 })
                .collect();
            let m = Weights {
                w: &w,
                ws,
                inp,
                out,
            };
            let mut y = vec![0.0f32; rows * out];
            gemm::<false>(&x, inp, rows, m, Some(&bias), &mut y, out, false);
            let mut y2 = y.clone();
            gemm::<false>(&x, inp, rows, m, None, &mut y2, out, true);
            #[cfg(target_arch = "x86_64")]
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                let mut yf = vec![0.0f32; rows * out];
                gemm::<true>(&x, inp, rows, m, Some(&bias), &mut yf, out, false);
                let mut yf2 = yf.clone();
                gemm::<true>(&x, inp, rows, m, None, &mut yf2, out, true);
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
}
