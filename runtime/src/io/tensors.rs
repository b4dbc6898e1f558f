//! A safetensors file opened for typed, checked reads: every accessor names the tensor and the file in
//! its error, converts f16/bf16/f64 to f32, and records which tensors were used so a loader can report
//! the rest.

use crate::error::{NinaError, Result};
use safetensors::{Dtype, SafeTensors};
use std::cell::RefCell;
use std::collections::{BTreeSet, HashMap};
use std::path::Path;

/// Where one tensor lives in the buffer.
struct Entry {
    dtype: Dtype,
    shape: Vec<usize>,
    start: usize,
    end: usize,
}

/// An owned safetensors buffer with its header parsed once into an index.
pub struct TensorFile {
    label: String,
    bytes: Vec<u8>,
    index: HashMap<String, Entry>,
    metadata: HashMap<String, String>,
    used: RefCell<BTreeSet<String>>,
}

fn malformed(label: &str, e: impl std::fmt::Display) -> NinaError {
    NinaError::Malformed {
        path: label.to_string(),
        reason: e.to_string(),
    }
}

impl TensorFile {
    /// Reads a safetensors file: a regular file of at most [`super::MAX_MODEL_FILE_BYTES`] (a FIFO,
    /// a device, a directory or a larger file is refused before it is read).
    pub fn open(path: &Path) -> Result<Self> {
        let bytes = super::read_bounded(path, super::MAX_MODEL_FILE_BYTES)?;
        Self::from_bytes(path.display().to_string(), bytes)
    }

    /// Parses a buffer; `label` is how errors name it (a path, or e.g. `"<uploaded model>"`).
    pub fn from_bytes(label: impl Into<String>, bytes: Vec<u8>) -> Result<Self> {
        let label = label.into();
        let st = SafeTensors::deserialize(&bytes).map_err(|e| malformed(&label, e))?;
        // deserialize() validates offsets against the buffer; also insist on a tensor at all.
        if st.len() == 0 {
            return Err(malformed(&label, "the file holds no tensors"));
        }
        let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| malformed(&label, e))?;
        let metadata = meta.metadata().clone().unwrap_or_default();
        let base = bytes.as_ptr() as usize;
        let index = st
            .iter()
            .map(|(name, t)| {
                let start = t.data().as_ptr() as usize - base;
                let entry = Entry {
                    dtype: t.dtype(),
                    shape: t.shape().to_vec(),
                    start,
                    end: start + t.data().len(),
                };
                (name.to_string(), entry)
            })
            .collect();
        Ok(TensorFile {
            label,
            bytes,
            index,
            metadata,
            used: RefCell::new(BTreeSet::new()),
        })
    }

    /// How errors name this file: its path, or the label given to [`TensorFile::from_bytes`].
    pub fn label(&self) -> &str {
        &self.label
    }

    /// The header's `__metadata__` string map (empty if the file has none).
    pub fn metadata(&self) -> &HashMap<String, String> {
        &self.metadata
    }

    /// All tensor names, sorted.
    pub fn names(&self) -> Vec<String> {
        let mut v: Vec<String> = self.index.keys().cloned().collect();
        v.sort();
        v
    }

    /// Whether the file holds a tensor named `name`.
    pub fn contains(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }

    /// The stored shape of tensor `name`, or `None` if absent (does not mark it used).
    pub fn shape(&self, name: &str) -> Option<Vec<usize>> {
        self.index.get(name).map(|e| e.shape.clone())
    }

    /// Names never read through `f32`/`i64`.
    pub fn unused(&self) -> Vec<String> {
        let used = self.used.borrow();
        self.names()
            .into_iter()
            .filter(|n| !used.contains(n))
            .collect()
    }

    fn view(&self, name: &str, expected: &[usize]) -> Result<(Dtype, &[u8])> {
        let t = self
            .index
            .get(name)
            .ok_or_else(|| NinaError::MissingTensor {
                file: self.label.clone(),
                name: name.to_string(),
            })?;
        if t.shape != expected {
            return Err(NinaError::Shape {
                file: self.label.clone(),
                name: name.to_string(),
                expected: expected.to_vec(),
                found: t.shape.clone(),
            });
        }
        self.used.borrow_mut().insert(name.to_string());
        Ok((t.dtype, &self.bytes[t.start..t.end]))
    }

    /// Reads a float tensor of exactly `expected` shape as f32, rejecting NaN and infinity.
    pub fn f32(&self, name: &str, expected: &[usize]) -> Result<Vec<f32>> {
        let (dtype, data) = self.view(name, expected)?;
        let values: Vec<f32> = match dtype {
            Dtype::F32 => data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            Dtype::F64 => data
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().unwrap()) as f32)
                .collect(),
            Dtype::F16 => data
                .chunks_exact(2)
                .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            Dtype::BF16 => data
                .chunks_exact(2)
                .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            other => {
                return Err(NinaError::DType {
                    file: self.label.clone(),
                    name: name.to_string(),
                    expected: "a float type (f32, f64, f16, bf16)",
                    found: format!("{other:?}"),
                })
            }
        };
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(NinaError::NonFiniteWeight {
                file: self.label.clone(),
                name: name.to_string(),
                index: i,
                value: values[i],
            });
        }
        Ok(values)
    }

    /// Reads a float tensor as f64 (the fixtures' expected outputs are f64).
    pub fn f64(&self, name: &str, expected: &[usize]) -> Result<Vec<f64>> {
        let (dtype, data) = self.view(name, expected)?;
        match dtype {
            Dtype::F64 => Ok(data
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
                .collect()),
            _ => Ok(self
                .f32(name, expected)?
                .into_iter()
                .map(f64::from)
                .collect()),
        }
    }

    /// Reads an integer tensor (i64, or i32) of exactly `expected` shape.
    pub fn i64(&self, name: &str, expected: &[usize]) -> Result<Vec<i64>> {
        let (dtype, data) = self.view(name, expected)?;
        match dtype {
            Dtype::I64 => Ok(data
                .chunks_exact(8)
                .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
                .collect()),
            Dtype::I32 => Ok(data
                .chunks_exact(4)
                .map(|b| i32::from_le_bytes(b.try_into().unwrap()) as i64)
                .collect()),
            other => Err(NinaError::DType {
                file: self.label.clone(),
                name: name.to_string(),
                expected: "i64",
                found: format!("{other:?}"),
            }),
        }
    }

    /// A float tensor whose shape is read from the file, checked only for rank.
    pub fn f32_any(&self, name: &str, rank: usize) -> Result<(Vec<f32>, Vec<usize>)> {
        let shape = self.shape(name).ok_or_else(|| NinaError::MissingTensor {
            file: self.label.clone(),
            name: name.to_string(),
        })?;
        if shape.len() != rank {
            return Err(NinaError::Model {
                file: self.label.clone(),
                reason: format!(
                    "tensor `{name}` has rank {} (shape {shape:?}), expected rank {rank}",
                    shape.len()
                ),
            });
        }
        Ok((self.f32(name, &shape)?, shape))
    }
}

/// An owned tensor to be written.
pub struct OutTensor {
    /// The element type written to the header.
    pub dtype: Dtype,
    /// The tensor's shape.
    pub shape: Vec<usize>,
    /// The raw little-endian element bytes, row-major.
    pub data: Vec<u8>,
}

impl OutTensor {
    /// An f32 tensor of `shape` from row-major `values` (whose length must be the shape's product).
    pub fn f32(shape: &[usize], values: &[f32]) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), values.len());
        OutTensor {
            dtype: Dtype::F32,
            shape: shape.to_vec(),
            data: bytemuck::cast_slice(values).to_vec(),
        }
    }

    /// An i64 tensor (e.g. a `perm` buffer) of `shape` from row-major `values`.
    pub fn i64(shape: &[usize], values: &[i64]) -> Self {
        OutTensor {
            dtype: Dtype::I64,
            shape: shape.to_vec(),
            data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }
}

impl safetensors::View for &OutTensor {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        std::borrow::Cow::Borrowed(&self.data)
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

/// Serialises named tensors with string metadata into safetensors bytes.
pub fn serialize(
    tensors: &[(String, OutTensor)],
    metadata: HashMap<String, String>,
) -> Result<Vec<u8>> {
    let items = tensors.iter().map(|(n, t)| (n.as_str(), t));
    let meta = if metadata.is_empty() {
        None
    } else {
        Some(metadata)
    };
    let bytes = safetensors::serialize(items, meta).map_err(|e| NinaError::Malformed {
        path: "<output>".into(),
        reason: e.to_string(),
    })?;
    Ok(canonical_header(bytes))
}

/// The same file with its JSON header's keys in sorted order (metadata and tensor entries): safetensors
/// writes them in a `HashMap`'s order, which differs from process to process, so the same model saved
/// twice gave different bytes. Offsets are relative to the data, so only the length prefix changes;
/// the header is padded with spaces to a multiple of 8 bytes, as safetensors pads it.
fn canonical_header(bytes: Vec<u8>) -> Vec<u8> {
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    let header: serde_json::Value =
        serde_json::from_slice(&bytes[8..8 + n]).expect("safetensors writes a JSON header");
    let mut text = serde_json::to_vec(&header).expect("a JSON value serialises");
    while (8 + text.len()) % 8 != 0 {
        text.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - 8 - n);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&bytes[8 + n..]);
    out
}

/// Writes bytes to a file, naming the path on failure.
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).map_err(|cause| NinaError::Write {
        path: path.to_path_buf(),
        cause,
    })
}
