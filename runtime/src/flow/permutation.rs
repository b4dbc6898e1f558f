//! `Permutation(dim)`: x <- x[:, perm] (forward), y[:, inv_perm] (inverse); log-det 0. The indices are
//! read from the model file, never regenerated. `group` scalars move together: 1 for the MLP's flat
//! permutation, D for the Transformer's token permutation.

use super::convert::int1;
use burn::prelude::*;

/// A stored permutation over groups of `group` scalars (never trained).
#[derive(Module, Debug)]
pub struct Permutation<B: Backend> {
    /// Forward gather indices on the device, `[F / group]`.
    pub perm: Tensor<B, 1, Int>,
    /// Inverse gather indices on the device, `[F / group]`.
    pub inv_perm: Tensor<B, 1, Int>,
    /// `perm` kept on the host, for exporting back to a plain model.
    #[module(skip)]
    pub perm_host: Vec<usize>,
    /// `inv_perm` kept on the host, for exporting back to a plain model.
    #[module(skip)]
    pub inv_perm_host: Vec<usize>,
    /// Scalars moved together per index: 1 (MLP, flat) or D (Transformer, tokens).
    pub group: usize,
}

impl<B: Backend> Permutation<B> {
    /// Uploads `perm` and `inv_perm` (each a permutation of `0..F / group`) to `device`.
    pub fn new(perm: &[usize], inv_perm: &[usize], group: usize, device: &B::Device) -> Self {
        Permutation {
            perm: int1(perm, device),
            inv_perm: int1(inv_perm, device),
            perm_host: perm.to_vec(),
            inv_perm_host: inv_perm.to_vec(),
            group,
        }
    }

    fn apply(&self, x: Tensor<B, 2>, idx: Tensor<B, 1, Int>) -> Tensor<B, 2> {
        let [b, f] = x.dims();
        if self.group == 1 {
            x.select(1, idx)
        } else {
            x.reshape([b, f / self.group, self.group])
                .select(1, idx)
                .reshape([b, f])
        }
    }

    /// x: [B, F] flat chunks.
    pub fn forward(&self, x: Tensor<B, 2>) -> Tensor<B, 2> {
        self.apply(x, self.perm.clone())
    }

    /// x: `[B, F]` flat chunks, gathered by `inv_perm` (undoes [`Permutation::forward`]).
    pub fn inverse(&self, x: Tensor<B, 2>) -> Tensor<B, 2> {
        self.apply(x, self.inv_perm.clone())
    }
}
