//! Branch-free f32 approximations of erf, tanh and exp that the compiler can vectorise (libm's are
//! scalar calls: erff alone was most of a NinA-MLP sample's time). Accuracy is tested against f64
//! libm below; all are far inside the parity tolerances.

/// a * b + c, fused when the executor runs with FMA (`FMA = true` only inside an FMA-enabled
/// function: `f32::mul_add` without hardware FMA is a slow library call).
#[inline(always)]
pub fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// erf(x) as x P(x^2) / Q(x^2) on x clamped to [-4, 4] (erf rounds to +-1 in f32 beyond);
/// |error| < 1e-6 (measured below), rational minimax coefficients as used by Eigen's fast float erf.
#[inline(always)]
pub fn erf<const FMA: bool>(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let mut p = madd::<FMA>(x2, -2.726_142_3e-10, 2.770_681_4e-8);
    p = madd::<FMA>(p, x2, -2.101_024e-6);
    p = madd::<FMA>(p, x2, -5.692_506_4e-5);
    p = madd::<FMA>(p, x2, -7.349_906_3e-4);
    p = madd::<FMA>(p, x2, -2.954_600e-3);
    p = madd::<FMA>(p, x2, -1.609_603_3e-2);
    p *= x;
    let mut q = madd::<FMA>(x2, -1.456_607_2e-5, -2.133_740_6e-4);
    q = madd::<FMA>(q, x2, -1.682_827e-3);
    q = madd::<FMA>(q, x2, -7.373_329e-3);
    q = madd::<FMA>(q, x2, -1.426_474e-2);
    p / q
}

/// Exact-form GELU, x (1 + erf(x / sqrt 2)) / 2.
#[inline(always)]
pub fn gelu<const FMA: bool>(x: f32) -> f32 {
    let g = 0.5 * x * (1.0 + erf::<FMA>(x * std::f32::consts::FRAC_1_SQRT_2));
    // Below -9, GELU underflows to 0 in f32; the clamped erf would leave a tiny residue times a huge x.
    if x < -9.0 {
        0.0
    } else {
        g
    }
}

/// tanh(x) as a rational function on x clamped to [-9, 9] (tanh rounds to +-1 beyond);
/// |error| < 1e-6 (measured below).
#[inline(always)]
pub fn tanh<const FMA: bool>(x: f32) -> f32 {
    let x = x.clamp(-9.0, 9.0);
    let x2 = x * x;
    let mut p = madd::<FMA>(x2, -2.760_768_5e-16, 2.000_188e-13);
    p = madd::<FMA>(p, x2, -8.604_672e-11);
    p = madd::<FMA>(p, x2, 5.122_297e-8);
    p = madd::<FMA>(p, x2, 1.485_722_4e-5);
    p = madd::<FMA>(p, x2, 6.372_619_3e-4);
    p = madd::<FMA>(p, x2, 4.893_524_6e-3);
    p *= x;
    let mut q = madd::<FMA>(x2, 1.198_258_4e-6, 1.185_347e-4);
    q = madd::<FMA>(q, x2, 2.268_434_7e-3);
    q = madd::<FMA>(q, x2, 4.893_525e-3);
    p / q
}

/// exp(x) for |x| <= 1 (the coupling's log-scales are tanh-bounded): Taylor to degree 11 in Horner
/// form (truncation error 2.5e-8; f32 rounding brings it to < 4e-7 relative on [-1, 1]); the
/// argument is clamped there.
#[inline(always)]
pub fn exp_unit<const FMA: bool>(x: f32) -> f32 {
    let x = x.clamp(-1.0, 1.0);
    const C: [f32; 12] = [
        1.0,
        1.0,
        1.0 / 2.0,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
        1.0 / 5040.0,
        1.0 / 40320.0,
        1.0 / 362880.0,
        1.0 / 3628800.0,
        1.0 / 39916800.0,
    ];
    let mut p = C[11];
    for c in C[..11].iter().rev() {
        p = madd::<FMA>(p, x, *c);
    }
    p
}

/// Whether the AVX2/FMA kernels run. `NINA_CPU_PORTABLE=1` forces the portable kernels (the ones wasm
/// and other CPUs run), for measuring what the SIMD tiles buy.
pub(crate) fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::env::var_os("NINA_CPU_PORTABLE").is_none_or(|v| v != "1")
            && std::is_x86_feature_detected!("avx2")
            && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sweep(lo: f32, hi: f32, n: usize) -> impl Iterator<Item = f32> {
        (0..=n).map(move |i| lo + (hi - lo) * i as f32 / n as f32)
    }

    #[test]
    fn erf_gelu_tanh_exp_are_accurate() {
        let (mut e_erf, mut e_tanh, mut e_gelu) = (0.0f64, 0.0f64, 0.0f64);
        for x in sweep(-12.0, 12.0, 200_000) {
            let xd = x as f64;
            e_erf = e_erf.max((erf::<false>(x) as f64 - libm::erf(xd)).abs());
            e_tanh = e_tanh.max((tanh::<false>(x) as f64 - xd.tanh()).abs());
            let g = 0.5 * xd * (1.0 + libm::erf(xd / std::f64::consts::SQRT_2));
            e_gelu = e_gelu.max((gelu::<false>(x) as f64 - g).abs() / xd.abs().max(1.0));
        }
        let mut e_exp = 0.0f64;
        for x in sweep(-1.0, 1.0, 100_000) {
            e_exp = e_exp
                .max((exp_unit::<false>(x) as f64 - (x as f64).exp()).abs() / (x as f64).exp());
        }
        println!("max error: erf {e_erf:.2e}, tanh {e_tanh:.2e}, gelu (rel. to max(1,|x|)) {e_gelu:.2e}, exp on [-1,1] (rel.) {e_exp:.2e}");
        assert!(e_erf < 1e-6, "erf {e_erf:e}");
        assert!(e_tanh < 1e-6, "tanh {e_tanh:e}");
        assert!(e_gelu < 1e-6, "gelu {e_gelu:e}");
        assert!(e_exp < 4e-7, "exp {e_exp:e}");
        // Saturation and odd symmetry.
        assert_eq!(tanh::<false>(1e30), tanh::<false>(9.0));
        assert!(
            (tanh::<false>(20.0) - 1.0).abs() < 1e-6 && (erf::<false>(-20.0) + 1.0).abs() < 1e-6
        );
        assert_eq!(erf::<false>(0.3), -erf::<false>(-0.3));
        assert!(gelu::<false>(f32::MAX).is_finite() && gelu::<false>(-1e30) == 0.0);
    }
}
