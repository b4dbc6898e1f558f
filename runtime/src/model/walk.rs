//! One walk over a model's weights (as candle's `VarBuilder` makes each struct's constructor the only
//! place that names its weights): every struct has a `walk` that visits each of its tensors once,
//! by its reference name and shape, with the initialisation the reference gives it. Loading from a
//! file, seeded random initialisation, saving and parameter counting are four [`Walker`]s over that
//! one traversal, so a new layer is named in one place.

use crate::error::{NinaError, Result};
use crate::io::tensors::{OutTensor, TensorFile};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// How a tensor is initialised for random weights (PyTorch's defaults, as the reference builds them).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    /// U(-b, b).
    Uniform(f32),
    /// N(0, 1) (`nn.Embedding`).
    Normal,
    /// All zeros (biases of attention input projections, LayerNorm biases).
    Zeros,
    /// All ones (LayerNorm weights).
    Ones,
    /// Zeros, after drawing U(-b, b) values that are thrown away: `nn.MultiheadAttention` resets its
    /// `out_proj` bias to zero after `nn.Linear` drew it, and the seeded stream keeps that draw.
    DrawnThenZero(f32),
    /// Filled by the struct's own joint initialisation before the walk visits it (the orthogonal
    /// PLU, the shuffled permutations).
    Joint,
}

/// What a walk does at each tensor.
pub trait Walker {
    /// A float tensor of `shape` at `name`: read it into `data`, initialise it, record it or count it.
    fn floats(
        &mut self,
        name: &str,
        shape: &[usize],
        init: Init,
        data: &mut Vec<f32>,
    ) -> Result<()>;
    /// A frozen float buffer (the PLU's P and P_inv: saved and loaded, not trained).
    fn frozen(&mut self, name: &str, shape: &[usize], data: &mut Vec<f32>) -> Result<()> {
        self.floats(name, shape, Init::Joint, data)
    }
    /// An index tensor of `len` entries, each in 0..len (a permutation).
    fn indices(&mut self, name: &str, len: usize, data: &mut Vec<usize>) -> Result<()>;
    /// The generator of a random initialisation, for joint inits; `None` for the other walks.
    fn rng(&mut self) -> Option<&mut ChaCha8Rng> {
        None
    }
    /// Whether the values come from outside (a file), so the structs check what they hold.
    fn loading(&self) -> bool {
        false
    }
    /// How errors name the source.
    fn label(&self) -> &str {
        "<model>"
    }
}

fn numel(shape: &[usize]) -> usize {
    shape.iter().product()
}

/// Reads every tensor from a file by name and exact shape (NaN and infinity refused by the file's
/// typed reads).
pub struct Loader<'f> {
    /// The opened file the tensors are read from.
    pub file: &'f TensorFile,
}

impl Walker for Loader<'_> {
    fn floats(&mut self, name: &str, shape: &[usize], _: Init, data: &mut Vec<f32>) -> Result<()> {
        *data = self.file.f32(name, shape)?;
        Ok(())
    }

    fn indices(&mut self, name: &str, len: usize, data: &mut Vec<usize>) -> Result<()> {
        let v = self.file.i64(name, &[len])?;
        data.clear();
        for (i, &x) in v.iter().enumerate() {
            if x < 0 || x as u64 >= len as u64 {
                return Err(NinaError::Permutation {
                    file: self.file.label().to_string(),
                    name: name.to_string(),
                    reason: format!("entry {i} is {x}: not a permutation of 0..{len}"),
                });
            }
            data.push(x as usize);
        }
        Ok(())
    }

    fn loading(&self) -> bool {
        true
    }

    fn label(&self) -> &str {
        self.file.label()
    }
}

/// Seeded random weights in walk order.
pub struct Initializer<'r> {
    /// The seeded generator every value is drawn from, in walk order.
    pub rng: &'r mut ChaCha8Rng,
}

impl Walker for Initializer<'_> {
    fn floats(&mut self, _: &str, shape: &[usize], init: Init, data: &mut Vec<f32>) -> Result<()> {
        let n = numel(shape);
        let rng = &mut *self.rng;
        let mut uniform = |b: f32| -> Vec<f32> {
            (0..n)
                .map(|_| (rng.random::<f32>() * 2.0 - 1.0) * b)
                .collect()
        };
        match init {
            Init::Uniform(b) => *data = uniform(b),
            Init::DrawnThenZero(b) => {
                uniform(b);
                *data = vec![0.0; n];
            }
            Init::Normal => {
                *data = (0..n)
                    .map(|_| StandardNormal.sample(&mut *self.rng))
                    .collect()
            }
            Init::Zeros => *data = vec![0.0; n],
            Init::Ones => *data = vec![1.0; n],
            Init::Joint => debug_assert_eq!(data.len(), n, "joint init must fill the tensor"),
        }
        Ok(())
    }

    fn indices(&mut self, _: &str, len: usize, data: &mut Vec<usize>) -> Result<()> {
        debug_assert_eq!(data.len(), len, "permutations are initialised jointly");
        Ok(())
    }

    fn rng(&mut self) -> Option<&mut ChaCha8Rng> {
        Some(self.rng)
    }
}

/// Records every tensor for writing, under its reference name.
#[derive(Default)]
pub struct Saver {
    /// The recorded `(name, tensor)` pairs, in walk order.
    pub out: Vec<(String, OutTensor)>,
}

impl Walker for Saver {
    fn floats(&mut self, name: &str, shape: &[usize], _: Init, data: &mut Vec<f32>) -> Result<()> {
        self.out
            .push((name.to_string(), OutTensor::f32(shape, data)));
        Ok(())
    }

    fn indices(&mut self, name: &str, len: usize, data: &mut Vec<usize>) -> Result<()> {
        let v: Vec<i64> = data.iter().map(|&x| x as i64).collect();
        self.out
            .push((name.to_string(), OutTensor::i64(&[len], &v)));
        Ok(())
    }
}

/// Counts parameters from the shapes alone: all floats, and the frozen ones apart.
#[derive(Default)]
pub struct Counter {
    /// Every float parameter, frozen ones included (index buffers are not counted).
    pub all: usize,
    /// The frozen float parameters (the PLU's P and P_inv).
    pub frozen: usize,
    /// Number of tensors visited, index buffers included.
    pub tensors: usize,
}

impl Walker for Counter {
    fn floats(&mut self, _: &str, shape: &[usize], _: Init, _: &mut Vec<f32>) -> Result<()> {
        self.all += numel(shape);
        self.tensors += 1;
        Ok(())
    }

    fn frozen(&mut self, _: &str, shape: &[usize], _: &mut Vec<f32>) -> Result<()> {
        self.all += numel(shape);
        self.frozen += numel(shape);
        self.tensors += 1;
        Ok(())
    }

    fn indices(&mut self, _: &str, _: usize, _: &mut Vec<usize>) -> Result<()> {
        self.tensors += 1;
        Ok(())
    }
}
