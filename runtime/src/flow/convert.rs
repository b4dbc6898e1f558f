//! Moving weights between the plain [`crate::model`] structs and burn modules. burn's `Linear` stores
//! its weight as [in, out]; the reference (and our structs) as [out, in].

use crate::model;
use burn::module::Param;
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::prelude::*;

/// A 1-D float tensor `[len]` from host values.
pub fn tensor1<B: Backend>(v: &[f32], device: &B::Device) -> Tensor<B, 1> {
    Tensor::from_data(TensorData::new(v.to_vec(), [v.len()]), device)
}

/// A 2-D float tensor `[rows, cols]` from row-major host values (`rows * cols` of them).
pub fn tensor2<B: Backend>(
    v: &[f32],
    rows: usize,
    cols: usize,
    device: &B::Device,
) -> Tensor<B, 2> {
    Tensor::from_data(TensorData::new(v.to_vec(), [rows, cols]), device)
}

/// A 1-D int tensor `[len]` from host indices (stored as i64).
pub fn int1<B: Backend>(v: &[usize], device: &B::Device) -> Tensor<B, 1, Int> {
    let data: Vec<i64> = v.iter().map(|&x| x as i64).collect();
    Tensor::from_data(TensorData::new(data, [v.len()]), device)
}

/// Reads a float tensor back to the host as f32, whatever the backend's element type.
pub fn to_vec<B: Backend, const D: usize>(t: Tensor<B, D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .into_vec::<f32>()
        .expect("converted to f32")
}

/// A burn `Linear` holding `l`'s weights (transposed to burn's `[in, out]`) and bias.
pub fn linear<B: Backend>(l: &model::Linear, device: &B::Device) -> Linear<B> {
    // Built directly rather than through LinearConfig::init, whose random initialisation would draw
    // from the backend's global RNG (and make seeded dropout depend on how many layers were built).
    // [out, in] -> [in, out] on the host, so the parameter is a contiguous tensor.
    let wt = crate::linalg::transpose(&l.weight, l.out_dim, l.in_dim);
    Linear {
        weight: Param::from_tensor(tensor2::<B>(&wt, l.in_dim, l.out_dim, device)),
        bias: l
            .bias
            .as_ref()
            .map(|b| Param::from_tensor(tensor1(b, device))),
    }
}

/// A burn `Linear` back to the reference's `[out, in]` layout.
pub fn linear_back<B: Backend>(l: &Linear<B>) -> model::Linear {
    let w = l.weight.val();
    let [inp, out] = w.dims();
    model::Linear {
        weight: to_vec(w.transpose()),
        bias: l.bias.as_ref().map(|b| to_vec(b.val())),
        out_dim: out,
        in_dim: inp,
    }
}

/// A burn `LayerNorm` (eps [`model::LN_EPS`]) holding `n`'s weight and bias.
pub fn layer_norm<B: Backend>(n: &model::LayerNorm, device: &B::Device) -> LayerNorm<B> {
    let mut out = LayerNormConfig::new(n.weight.len())
        .with_epsilon(model::LN_EPS as f64)
        .init(device);
    out.gamma = Param::from_tensor(tensor1(&n.weight, device));
    out.beta = Some(Param::from_tensor(tensor1(&n.bias, device)));
    out
}

/// A burn `LayerNorm` back to plain weights (a missing beta becomes zeros).
pub fn layer_norm_back<B: Backend>(n: &LayerNorm<B>) -> model::LayerNorm {
    let weight = to_vec(n.gamma.val());
    let bias = n
        .beta
        .as_ref()
        .map_or_else(|| vec![0.0; weight.len()], |b| to_vec(b.val()));
    model::LayerNorm { weight, bias }
}

/// Exact GELU, x * (1 + erf(x / sqrt 2)) / 2.
///
/// On burn-flex (with or without autodiff over it) this is the backend's own `gelu`: one pass
/// forward, and under autodiff one node whose backward is flex's exact
/// `0.5 (1 + erf(x / sqrt 2)) + x exp(-x^2 / 2) / sqrt(2 pi)`, instead of five differentiable
/// primitives. Other backends keep the composition of tensor ops, so that autodiff differentiates
/// erf exactly: their built-in `gelu` backward (burn-backend's default, which burn-ndarray and
/// cubecl keep) is the tanh approximation's derivative. Both give the same values; the gradients
/// agree to float rounding (`tests` in nina-train check them against each other).
pub fn gelu<B: Backend, const D: usize>(x: Tensor<B, D>) -> Tensor<B, D> {
    if has_exact_fused_gelu::<B>(&x.device()) {
        return burn::tensor::activation::gelu(x);
    }
    gelu_composed(x)
}

/// [`gelu`] as a composition of tensor ops, on every backend.
pub fn gelu_composed<B: Backend, const D: usize>(x: Tensor<B, D>) -> Tensor<B, D> {
    let e = (x.clone() * std::f64::consts::FRAC_1_SQRT_2).erf();
    x * (e + 1.0) * 0.5
}

/// Whether `B`'s own `gelu` is the exact erf GELU with an exact backward: burn-flex's, directly or
/// under burn-autodiff (by the names those backends give themselves).
pub fn has_exact_fused_gelu<B: Backend>(device: &B::Device) -> bool {
    matches!(B::name(device).as_str(), "flex" | "autodiff<flex>")
}
