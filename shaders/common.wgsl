// common.wgsl: the prelude prepended to every kernel in shaders/ (WGSL has no #include).
// Bindings: none. Workgroup layout: none. Functions only.
// CPU references: runtime/src/exec/cpu/kernels.rs (gelu uses libm erff there; here a rational
// approximation with |error| < 1.5e-7, well inside the parity tolerances).

// tanh that stays finite for any input: some implementations compute (e^2x - 1)/(e^2x + 1) and
// return NaN once e^2x overflows. For |x| > 9, tanh(x) rounds to +-1 in f32 anyway. `select` does
// not propagate a NaN from the branch it does not pick.
fn safe_tanh(x: f32) -> f32 {
    return select(tanh(x), sign(x), abs(x) > 9.0);
}

// exp with the argument clamped so it can never overflow to infinity (|s| < 1 in the couplings, so
// the clamp never binds for a valid model; it guards hostile weights).
fn safe_exp(x: f32) -> f32 {
    return exp(clamp(x, -80.0, 80.0));
}

// erf by Abramowitz & Stegun 7.1.26 (max abs error 1.5e-7).
fn erf_approx(x: f32) -> f32 {
    let a = abs(x);
    let t = 1.0 / (1.0 + 0.3275911 * a);
    let poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))));
    let y = 1.0 - poly * exp(-a * a);
    return select(y, -y, x < 0.0);
}

// Exact-form GELU: x * (1 + erf(x / sqrt 2)) / 2 (PyTorch nn.GELU()).
fn gelu(x: f32) -> f32 {
    return 0.5 * x * (1.0 + erf_approx(x * 0.70710678118654752));
}
