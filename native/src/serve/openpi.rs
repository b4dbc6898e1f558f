//! The openpi dialect of `nina serve` (docs/protocol.md, "openpi"): what openpi's
//! `WebsocketClientPolicy` speaks, on the path `/` beside the native `/ws`.
//!
//! - After the handshake the server sends its metadata (one msgpack map) before anything else.
//! - Each binary message is one observation dict packed with msgpack-numpy: arrays as maps
//!   `{b"__ndarray__": true, b"data": bytes, b"dtype": "<f4", b"shape": [..]}` (the keys are msgpack
//!   `bin`, as openpi's packer writes them; `str` keys are accepted too), numpy scalars as
//!   `{b"__npgeneric__": true, b"data": x, b"dtype": ..}`, plain numbers and lists as themselves.
//! - The reply is a dict with `actions` (float32 `[T, D]`; `[n, T, D]` when `num_samples` is given;
//!   a leading `[B]` for a batch of observations), `log_prob` (a float, or float32 `[n]` / `[B, n]`),
//!   `server_timing` and `backend`. An error is a text frame (the client raises it) and the
//!   connection stays open.
//!
//! The observation keys the policy reads come from flags (`--obs-key-state` and the others); every
//! other key (images, prompts) is ignored. Parsing builds the same `Request` as the native protocol,
//! so every rule, limit and budget applies unchanged, and error messages name the key as sent.

use super::protocol::Frame;
use nina_runtime::policy::{InputNames, Noise, Observation, Request, Work};
use rmpv::Value;

/// Which keys of the observation dict hold what.
#[derive(Clone, Debug)]
pub struct Keys {
    /// The robot state for models with an observation encoder (the first key present is used).
    pub state: Vec<String>,
    /// The conditioning vector for models without an encoder.
    pub h: String,
    pub task: String,
    pub seed: String,
}

/// Keys of the dict with a fixed meaning besides the configurable ones.
pub const NUM_SAMPLES: &str = "num_samples";
pub const TEMPERATURE: &str = "temperature";
/// Restart the connection's noise stream with this seed, then draw from it (as the native `reset`
/// followed by `infer`): what an episode loop sends with its first observation.
pub const RESET_SEED: &str = "reset_seed";

/// How the reply's arrays are shaped.
#[derive(Clone, Copy, Debug)]
pub struct Shape {
    /// The observation was `[B, S]` (else `[S]`): actions get a leading `B`.
    pub batched: bool,
    /// `num_samples` was given: actions get an `n` axis and log p is an array.
    pub samples: bool,
}

pub struct Parsed {
    pub shape: Shape,
    pub reset_first: Option<u64>,
    pub frame: Result<Frame, String>,
}

fn key_is(k: &Value, name: &str) -> bool {
    match k {
        Value::String(s) => s.as_str() == Some(name),
        Value::Binary(b) => b.as_slice() == name.as_bytes(),
        _ => false,
    }
}

fn field<'a>(m: &'a [(Value, Value)], name: &str) -> Option<&'a Value> {
    m.iter().find(|(k, _)| key_is(k, name)).map(|(_, v)| v)
}

/// An array as f32 values with its shape: a msgpack-numpy ndarray, a numpy scalar, a number or a flat
/// list of numbers.
fn array(v: &Value, name: &str) -> Result<(Vec<f32>, Vec<usize>), String> {
    match v {
        Value::Map(m) if field(m, "__ndarray__").is_some() => ndarray(m, name),
        Value::Map(m) if field(m, "__npgeneric__").is_some() => {
            let x = field(m, "data")
                .and_then(Value::as_f64)
                .ok_or_else(|| format!("key `{name}`: a numpy scalar without a numeric `data`"))?;
            Ok((vec![x as f32], vec![]))
        }
        Value::Array(a) => {
            let xs = a
                .iter()
                .enumerate()
                .map(|(i, x)| {
                    x.as_f64()
                        .map(|f| f as f32)
                        .ok_or_else(|| format!("key `{name}`[{i}]: expected a number"))
                })
                .collect::<Result<Vec<_>, _>>()?;
            let n = xs.len();
            Ok((xs, vec![n]))
        }
        v if v.as_f64().is_some() => Ok((vec![v.as_f64().unwrap_or(0.0) as f32], vec![])),
        _ => Err(format!(
            "key `{name}`: expected a numpy array (msgpack-numpy), a list of numbers or a number"
        )),
    }
}

fn ndarray(m: &[(Value, Value)], name: &str) -> Result<(Vec<f32>, Vec<usize>), String> {
    let dtype = field(m, "dtype")
        .and_then(|d| match d {
            Value::String(s) => s.as_str().map(str::to_string),
            Value::Binary(b) => std::str::from_utf8(b).ok().map(str::to_string),
            _ => None,
        })
        .ok_or_else(|| format!("key `{name}`: an ndarray without a `dtype` string"))?;
    let shape: Vec<usize> = match field(m, "shape") {
        Some(Value::Array(a)) => a
            .iter()
            .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
            .collect::<Option<_>>()
            .ok_or_else(|| format!("key `{name}`: `shape` must hold non-negative integers"))?,
        _ => return Err(format!("key `{name}`: an ndarray without a `shape` list")),
    };
    let data = match field(m, "data") {
        Some(Value::Binary(b)) => b,
        _ => return Err(format!("key `{name}`: an ndarray without `data` bytes")),
    };
    let (size, conv): (usize, fn(&[u8]) -> f32) = match dtype.as_str() {
        "<f4" | "=f4" => (4, |c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
        "<f8" | "=f8" => (8, |c| {
            f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32
        }),
        "<i8" | "=i8" => (8, |c| {
            i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32
        }),
        "<i4" | "=i4" => (4, |c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32),
        "<u4" | "=u4" => (4, |c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32),
        "<i2" | "=i2" => (2, |c| i16::from_le_bytes([c[0], c[1]]) as f32),
        "<u2" | "=u2" => (2, |c| u16::from_le_bytes([c[0], c[1]]) as f32),
        "|i1" => (1, |c| c[0] as i8 as f32),
        "|u1" | "|b1" => (1, |c| c[0] as f32),
        other => {
            return Err(format!(
            "key `{name}`: dtype `{other}` is not read here (float32/64 or little-endian integers)"
        ))
        }
    };
    let count = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .filter(|n| n.checked_mul(size) == Some(data.len()))
        .ok_or_else(|| {
            format!(
                "key `{name}`: shape {shape:?} of {dtype} does not match its {} data bytes",
                data.len()
            )
        })?;
    let _ = count;
    Ok((data.chunks_exact(size).map(conv).collect(), shape))
}

fn integer(v: &Value, name: &str) -> Result<u64, String> {
    let bad = || format!("key `{name}`: expected a non-negative integer");
    match v {
        Value::Integer(n) => n.as_u64().ok_or_else(bad),
        Value::Map(m) if field(m, "__npgeneric__").is_some() => {
            field(m, "data").and_then(Value::as_u64).ok_or_else(bad)
        }
        _ => {
            // A one-element array: exact as f32 below 2^24.
            let (x, _) = array(v, name)?;
            match x.as_slice() {
                [x] if *x >= 0.0 && x.fract() == 0.0 && *x < 16_777_216.0 => Ok(*x as u64),
                _ => Err(format!(
                    "key `{name}`: expected a non-negative integer (as a plain integer past 2^24)"
                )),
            }
        }
    }
}

/// The names the policy layer's messages use for this dialect's inputs.
fn names(keys: &Keys, state: &str) -> InputNames {
    InputNames {
        h: leak(&keys.h),
        obs: leak(state),
        task: leak(&keys.task),
        batch: "the observation's first axis",
        samples: NUM_SAMPLES,
        temperature: TEMPERATURE,
        ..InputNames::SERVER
    }
}

/// The input names are `&'static str` (fixed per server): the few key names are interned once.
fn leak(s: &str) -> &'static str {
    use std::collections::HashSet;
    use std::sync::{Mutex, OnceLock};
    static NAMES: OnceLock<Mutex<HashSet<&'static str>>> = OnceLock::new();
    let mut set = NAMES
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|p| p.into_inner());
    if let Some(n) = set.get(s) {
        return n;
    }
    if set.len() >= 64 {
        return "an observation key";
    }
    let n: &'static str = Box::leak(s.to_string().into_boxed_str());
    set.insert(n);
    n
}

/// Reads one observation dict into a request for a model with (`encoder`) or without an encoder.
pub fn parse(bytes: &[u8], keys: &Keys, encoder: bool) -> Parsed {
    let mut shape = Shape {
        batched: false,
        samples: false,
    };
    let mut reset_first = None;
    let frame = (|| -> Result<Frame, String> {
        let value = rmpv::decode::read_value(&mut &bytes[..])
            .map_err(|e| format!("malformed msgpack: {e}"))?;
        let Value::Map(m) = value else {
            return Err("an observation must be a dict (a msgpack map)".into());
        };
        let (obs_key, input) = if encoder {
            let k = keys
                .state
                .iter()
                .find(|k| field(&m, k).is_some())
                .ok_or_else(|| {
                    format!(
                        "the observation has no state: expected one of the keys {} (--obs-key-state)",
                        keys.state.iter().map(|k| format!("`{k}`")).collect::<Vec<_>>().join(", ")
                    )
                })?;
            (k.clone(), field(&m, k).expect("found"))
        } else {
            let v = field(&m, &keys.h).ok_or_else(|| {
                format!(
                    "the observation has no `{}` (the conditioning vector; --obs-key-h)",
                    keys.h
                )
            })?;
            (keys.h.clone(), v)
        };
        let (x, dims) = array(input, &obs_key)?;
        if dims.len() > 2 {
            return Err(format!(
                "key `{obs_key}`: shape {dims:?}; expected one observation [S] or a batch [B, S]"
            ));
        }
        shape.batched = dims.len() == 2;
        let n_obs = if shape.batched { dims[0] } else { 1 };
        let n_samples = match field(&m, NUM_SAMPLES) {
            None | Some(Value::Nil) => 1,
            Some(v) => {
                shape.samples = true;
                usize::try_from(integer(v, NUM_SAMPLES)?).unwrap_or(usize::MAX)
            }
        };
        let temperature = match field(&m, TEMPERATURE) {
            None | Some(Value::Nil) => 1.0,
            Some(v) => match array(v, TEMPERATURE)? {
                (t, s) if t.len() == 1 && s.len() <= 1 => t[0],
                _ => return Err(format!("key `{TEMPERATURE}`: expected a number")),
            },
        };
        let noise = match field(&m, &keys.seed) {
            None | Some(Value::Nil) => Noise::Stream,
            Some(v) => Noise::Seed(integer(v, &keys.seed)?),
        };
        if let Some(v) = field(&m, RESET_SEED).filter(|v| !v.is_nil()) {
            reset_first = Some(integer(v, RESET_SEED)?);
        }
        let names = names(keys, &obs_key);
        let obs = if encoder {
            let tasks = match field(&m, &keys.task) {
                None | Some(Value::Nil) => vec![0usize; n_obs],
                Some(v) => {
                    let (t, _) = array(v, &keys.task)?;
                    let ids = t
                        .iter()
                        .map(|&x| {
                            (x >= 0.0 && x.fract() == 0.0 && x < 1e9)
                                .then_some(x as usize)
                                .ok_or_else(|| {
                                    format!(
                                        "key `{}`: task ids are non-negative integers",
                                        keys.task
                                    )
                                })
                        })
                        .collect::<Result<Vec<_>, _>>()?;
                    match ids.len() {
                        1 => vec![ids[0]; n_obs],
                        n if n == n_obs => ids,
                        n => {
                            return Err(format!(
                                "key `{}`: {n} ids for {n_obs} observations",
                                keys.task
                            ))
                        }
                    }
                }
            };
            Observation::State {
                states: x.into(),
                tasks: tasks.into(),
            }
        } else {
            Observation::H(x.into())
        };
        Ok(Frame::Work(Request {
            obs,
            n_obs,
            n_samples: Some(n_samples),
            work: Work::Sample {
                noise,
                temperature,
                clamp: true,
                log_prob: true,
            },
            names,
        }))
    })();
    Parsed {
        shape,
        reset_first,
        frame,
    }
}

/// A msgpack-numpy float32 array (the keys as `bin`, as openpi's unpacker looks for them).
pub fn ndarray_f32(values: &[f32], shape: &[usize]) -> Value {
    let k = |s: &str| Value::Binary(s.as_bytes().to_vec());
    let mut data = Vec::with_capacity(values.len() * 4);
    for v in values {
        data.extend_from_slice(&v.to_le_bytes());
    }
    Value::Map(vec![
        (k("__ndarray__"), Value::Boolean(true)),
        (k("data"), Value::Binary(data)),
        (k("dtype"), Value::from("<f4")),
        (
            k("shape"),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys() -> Keys {
        Keys {
            state: vec!["state".into(), "observation/state".into()],
            h: "h".into(),
            task: "task".into(),
            seed: "seed".into(),
        }
    }

    fn pack(pairs: Vec<(&str, Value)>) -> Vec<u8> {
        let v = Value::Map(
            pairs
                .into_iter()
                .map(|(k, v)| (Value::from(k), v))
                .collect(),
        );
        let mut out = Vec::new();
        rmpv::encode::write_value(&mut out, &v).unwrap();
        out
    }

    #[test]
    fn reads_msgpack_numpy_observations() {
        let st = ndarray_f32(&[0.5, -0.25, 1.0], &[3]);
        let p = parse(
            &pack(vec![
                ("observation/state", st),
                ("task", Value::from(2)),
                ("num_samples", Value::from(4)),
            ]),
            &keys(),
            true,
        );
        let Ok(Frame::Work(r)) = p.frame else {
            panic!("{:?}", p.frame.err())
        };
        assert_eq!(
            (r.n_obs, r.n_samples, p.shape.batched, p.shape.samples),
            (1, Some(4), false, true)
        );
        match r.obs {
            Observation::State { states, tasks } => {
                assert_eq!(&*states, &[0.5, -0.25, 1.0]);
                assert_eq!(&*tasks, &[2]);
            }
            _ => panic!(),
        }
        assert_eq!(r.names.obs, "observation/state");
    }

    #[test]
    fn names_what_is_wrong_with_an_array() {
        let mut bad = ndarray_f32(&[0.5, 1.0], &[3]);
        let p = parse(&pack(vec![("state", bad.clone())]), &keys(), true);
        assert!(p
            .frame
            .unwrap_err()
            .contains("shape [3] of <f4 does not match its 8 data bytes"));
        if let Value::Map(m) = &mut bad {
            m[2].1 = Value::from(">f4");
        }
        let p = parse(&pack(vec![("state", bad)]), &keys(), true);
        assert!(p.frame.unwrap_err().contains("dtype `>f4`"));
        let p = parse(&pack(vec![("image", Value::from(1))]), &keys(), true);
        assert!(p
            .frame
            .unwrap_err()
            .contains("`state`, `observation/state`"));
    }
}
