//! The msgpack request and reply frames of `nina serve` (docs/protocol.md). Parsing never panics: every
//! problem becomes an error message naming the field. Parsing only reads the frame into the runtime's
//! request form; every size, length and finiteness rule is the policy layer's (`Rules::prepare`).
//! About 575 lines, half of them the frame tests below: one file, so each frame's parser sits beside
//! the reply it answers with and the tests that hold both to docs/protocol.md.

use nina_runtime::policy::{InputNames, Noise, Observation, Request, Work};
use rmpv::Value;

/// One parsed frame: work for the policy (already in the runtime's request form, validated there),
/// or a connection-level request.
#[derive(Debug, Clone)]
pub enum Frame {
    Work(Request<'static>),
    Reset { seed: u64 },
    Metadata,
}

/// How a reply carries float arrays.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Floats {
    /// `bin` of little-endian f32 with `shape` beside it (protocol 2, the default): 4 bytes a value.
    Bin,
    /// msgpack arrays of f32 (protocol 1, what clients before protocol 2 decode): 5 bytes a value.
    Arrays,
}

pub type Map = Vec<(Value, Value)>;

fn field<'a>(m: &'a Map, key: &str) -> Option<&'a Value> {
    m.iter()
        .find(|(k, _)| k.as_str() == Some(key))
        .map(|(_, v)| v)
}

/// Floats as a msgpack array of numbers or as `bin` holding little-endian f32.
fn floats(v: &Value, name: &str) -> Result<Vec<f32>, String> {
    match v {
        Value::Binary(b) => {
            if b.len() % 4 != 0 {
                return Err(format!(
                    "field `{name}`: {} bytes is not a whole number of f32",
                    b.len()
                ));
            }
            Ok(b.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect())
        }
        Value::Array(a) => a
            .iter()
            .enumerate()
            .map(|(i, x)| match x {
                Value::F32(f) => Ok(*f),
                Value::F64(f) => Ok(*f as f32),
                Value::Integer(n) => n
                    .as_f64()
                    .map(|f| f as f32)
                    .ok_or_else(|| format!("field `{name}`[{i}]: bad integer")),
                Value::Array(_) => Err(format!(
                    "field `{name}`: send a flat array (with `batch`), not nested arrays"
                )),
                other => Err(format!(
                    "field `{name}`[{i}]: expected a number, got {}",
                    kind(other)
                )),
            })
            .collect(),
        other => Err(format!(
            "field `{name}`: expected an array of numbers or f32 bytes, got {}",
            kind(other)
        )),
    }
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "a boolean",
        Value::Integer(_) => "an integer",
        Value::F32(_) | Value::F64(_) => "a float",
        Value::String(_) => "a string",
        Value::Binary(_) => "bytes",
        Value::Array(_) => "an array",
        Value::Map(_) => "a map",
        Value::Ext(..) => "an extension",
    }
}

fn uint(m: &Map, key: &str, default: usize, max: usize) -> Result<usize, String> {
    match field(m, key) {
        None | Some(Value::Nil) => Ok(default),
        Some(Value::Integer(n)) => match n.as_u64().and_then(|v| usize::try_from(v).ok()) {
            Some(v) if v >= 1 && v <= max => Ok(v),
            _ if max == usize::MAX => Err(format!("field `{key}`: must be a positive integer")),
            _ => Err(format!("field `{key}`: must be an integer in 1..={max}")),
        },
        Some(other) => Err(format!(
            "field `{key}`: expected an integer, got {}",
            kind(other)
        )),
    }
}

fn boolean(m: &Map, key: &str, default: bool) -> Result<bool, String> {
    match field(m, key) {
        None | Some(Value::Nil) => Ok(default),
        Some(Value::Boolean(b)) => Ok(*b),
        Some(other) => Err(format!(
            "field `{key}`: expected a boolean, got {}",
            kind(other)
        )),
    }
}

fn input(m: &Map, batch: usize) -> Result<Observation<'static>, String> {
    match (field(m, "h"), field(m, "obs")) {
        (Some(h), None) => Ok(Observation::H(floats(h, "h")?.into())),
        (None, Some(o)) => {
            let states = floats(o, "obs")?;
            let tasks = match field(m, "task") {
                None | Some(Value::Nil) => vec![0; batch],
                Some(Value::Integer(n)) => vec![
                    n.as_u64()
                        .ok_or("field `task`: must be a non-negative integer")?
                        as usize;
                    batch
                ],
                Some(Value::Array(a)) => a
                    .iter()
                    .map(|t| {
                        t.as_u64().map(|v| v as usize).ok_or_else(|| {
                            "field `task`: must hold non-negative integers".to_string()
                        })
                    })
                    .collect::<Result<_, _>>()?,
                Some(other) => {
                    return Err(format!(
                        "field `task`: expected an integer or a list, got {}",
                        kind(other)
                    ))
                }
            };
            if tasks.len() != batch {
                return Err(format!(
                    "field `task`: {} ids for batch {batch}",
                    tasks.len()
                ));
            }
            Ok(Observation::State {
                states: states.into(),
                tasks: tasks.into(),
            })
        }
        (Some(_), Some(_)) => Err("give either `h` or `obs`, not both".into()),
        (None, None) => {
            Err("missing field `h` (or `obs` for models with an observation encoder)".into())
        }
    }
}

/// Parses one frame into (id, request).
/// One parsed frame: the id to echo, the reply form it asked for (`protocol`: 1 arrays, 2 bin; else
/// the server's default), and the request or what is wrong with it.
pub struct Parsed {
    pub id: Value,
    pub floats: Floats,
    pub frame: Result<Frame, String>,
}

pub fn parse(bytes: &[u8], max_obs: usize, default: Floats) -> Parsed {
    let bad = |e: String| Parsed {
        id: Value::Nil,
        floats: default,
        frame: Err(e),
    };
    let value = match rmpv::decode::read_value(&mut &bytes[..]) {
        Ok(v) => v,
        Err(e) => return bad(format!("malformed msgpack: {e}")),
    };
    let Value::Map(m) = value else {
        return bad(format!(
            "a request must be a msgpack map, got {}",
            kind(&value)
        ));
    };
    let id = field(&m, "id").cloned().unwrap_or(Value::Nil);
    let form = match field(&m, "protocol") {
        None | Some(Value::Nil) => Ok(default),
        Some(v) => match v.as_u64() {
            Some(1) => Ok(Floats::Arrays),
            Some(2) => Ok(Floats::Bin),
            _ => Err(format!("field `protocol`: {v} is not a protocol this server speaks (1: float arrays, 2: f32 bytes)")),
        },
    };
    let form = match form {
        Ok(f) => f,
        Err(e) => {
            return Parsed {
                id,
                floats: default,
                frame: Err(e),
            }
        }
    };
    let req = (|| -> Result<Frame, String> {
        let ty = field(&m, "type")
            .and_then(Value::as_str)
            .ok_or("missing field `type` (a string)")?;
        match ty {
            "infer" => {
                let batch = uint(&m, "batch", 1, max_obs)?;
                let temperature = match field(&m, "temperature") {
                    None | Some(Value::Nil) => 1.0,
                    Some(v) => v.as_f64().ok_or("field `temperature`: expected a number")? as f32,
                };
                let seed = match field(&m, "seed") {
                    None | Some(Value::Nil) => None,
                    Some(v) => Some(
                        v.as_u64()
                            .ok_or("field `seed`: expected a non-negative integer")?,
                    ),
                };
                let noise = match field(&m, "noise").filter(|v| !v.is_nil()) {
                    Some(v) => Noise::Given(floats(v, "noise")?.into()),
                    None => seed.map_or(Noise::Stream, Noise::Seed),
                };
                Ok(Frame::Work(Request {
                    obs: input(&m, batch)?,
                    n_obs: batch,
                    n_samples: Some(uint(&m, "num_samples", 1, usize::MAX)?),
                    work: Work::Sample {
                        noise,
                        temperature,
                        clamp: boolean(&m, "clamp", true)?,
                        log_prob: boolean(&m, "return_log_prob", false)?,
                    },
                    names: InputNames::SERVER,
                }))
            }
            "log_prob" => {
                let batch = uint(&m, "batch", 1, max_obs)?;
                Ok(Frame::Work(Request {
                    obs: input(&m, batch)?,
                    n_obs: batch,
                    n_samples: Some(uint(&m, "num_samples", 1, usize::MAX)?),
                    work: Work::LogProb {
                        actions: floats(
                            field(&m, "actions").ok_or("missing field `actions`")?,
                            "actions",
                        )?
                        .into(),
                    },
                    names: InputNames::SERVER,
                }))
            }
            "reset" => Ok(Frame::Reset {
                seed: field(&m, "seed")
                    .and_then(Value::as_u64)
                    .ok_or("field `seed`: expected a non-negative integer")?,
            }),
            "metadata" => Ok(Frame::Metadata),
            other => Err(format!(
                "unknown request type `{other}` (infer, log_prob, reset, metadata)"
            )),
        }
    })();
    Parsed {
        id,
        floats: form,
        frame: req,
    }
}

/// Most nesting a request may have (a request is a map of flat fields: 2 levels are used).
const MAX_DEPTH: usize = 16;

/// The bytes decoding `bytes` into a value tree will allocate (each value's node, strings and bytes,
/// with a quarter more for the request built from it), counted by walking the msgpack markers
/// without allocating anything: what the server charges to its memory budget before decoding. Fails
/// on a truncated frame, a length that claims more than the frame holds, or too deep nesting.
pub fn decoded_size(bytes: &[u8]) -> Result<usize, String> {
    struct Walk<'a> {
        b: &'a [u8],
        at: usize,
        nodes: usize,
        payload: usize,
    }
    impl Walk<'_> {
        fn take(&mut self, n: usize) -> Result<&[u8], String> {
            let end = self.at.checked_add(n).filter(|&e| e <= self.b.len()).ok_or_else(|| {
                format!(
                    "malformed msgpack: a length at byte {} claims {n} bytes, past the end of the {}-byte frame",
                    self.at,
                    self.b.len()
                )
            })?;
            let s = &self.b[self.at..end];
            self.at = end;
            Ok(s)
        }
        fn uint(&mut self, n: usize) -> Result<usize, String> {
            let s = self.take(n)?;
            Ok(s.iter().fold(0usize, |a, &x| {
                a.saturating_mul(256).saturating_add(x as usize)
            }))
        }
        fn bytes(&mut self, n: usize) -> Result<(), String> {
            self.take(n)?;
            self.payload = self.payload.saturating_add(n);
            Ok(())
        }
        fn items(&mut self, n: usize, depth: usize) -> Result<(), String> {
            // Every item takes at least one byte: a count past what is left is a lie.
            if n > self.b.len() - self.at {
                return Err(format!(
                    "malformed msgpack: a container at byte {} claims {n} items, more than the {} bytes left",
                    self.at,
                    self.b.len() - self.at
                ));
            }
            for _ in 0..n {
                self.value(depth + 1)?;
            }
            Ok(())
        }
        fn value(&mut self, depth: usize) -> Result<(), String> {
            if depth > MAX_DEPTH {
                return Err(format!(
                    "malformed request: nested deeper than {MAX_DEPTH} levels"
                ));
            }
            self.nodes += 1;
            let m = self.take(1)?[0];
            match m {
                0x00..=0x7f | 0xe0..=0xff | 0xc0 | 0xc2 | 0xc3 => Ok(()),
                0x80..=0x8f => self.items(2 * (m & 0x0f) as usize, depth),
                0x90..=0x9f => self.items((m & 0x0f) as usize, depth),
                0xa0..=0xbf => self.bytes((m & 0x1f) as usize),
                0xc4 | 0xd9 => {
                    let n = self.uint(1)?;
                    self.bytes(n)
                }
                0xc5 | 0xda => {
                    let n = self.uint(2)?;
                    self.bytes(n)
                }
                0xc6 | 0xdb => {
                    let n = self.uint(4)?;
                    self.bytes(n)
                }
                0xc7..=0xc9 => {
                    let n = self.uint(1 << (m - 0xc7))?;
                    self.bytes(n.saturating_add(1))
                }
                0xca | 0xcb => self.take(4 << (m - 0xca)).map(drop),
                0xcc..=0xcf => self.take(1 << (m - 0xcc)).map(drop),
                0xd0..=0xd3 => self.take(1 << (m - 0xd0)).map(drop),
                0xd4..=0xd8 => self.bytes((1usize << (m - 0xd4)) + 1),
                0xdc | 0xdd => {
                    let n = self.uint(2 << (m - 0xdc))?;
                    self.items(n, depth)
                }
                0xde | 0xdf => {
                    let n = self.uint(2 << (m - 0xde))?;
                    self.items(n.saturating_mul(2), depth)
                }
                0xc1 => Err(format!(
                    "malformed msgpack: reserved byte 0xc1 at byte {}",
                    self.at - 1
                )),
            }
        }
    }
    let mut w = Walk {
        b: bytes,
        at: 0,
        nodes: 0,
        payload: 0,
    };
    w.value(0)?;
    let tree = w
        .nodes
        .saturating_mul(std::mem::size_of::<Value>())
        .saturating_add(w.payload);
    Ok(tree.saturating_add(tree / 4))
}

/// The encoded size of a value (for the bound on echoed ids).
pub fn encoded_len(v: &Value) -> usize {
    let mut out = Vec::new();
    let _ = rmpv::encode::write_value(&mut out, v);
    out.len()
}

/// A float array in the reply form asked for.
pub fn f32s(v: &[f32], form: Floats) -> Value {
    match form {
        Floats::Bin => Value::Binary(bytemuck_le(v)),
        Floats::Arrays => Value::Array(v.iter().map(|&x| Value::F32(x)).collect()),
    }
}

fn bytemuck_le(v: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(v.len() * 4);
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out
}

pub fn shape(dims: &[usize]) -> Value {
    Value::Array(dims.iter().map(|&d| Value::from(d as u64)).collect())
}

pub fn encode(map: Vec<(&str, Value)>) -> Vec<u8> {
    let v = Value::Map(map.into_iter().map(|(k, v)| (Value::from(k), v)).collect());
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, &v).expect("writing to a Vec cannot fail");
    out
}

pub fn error(id: Value, msg: &str) -> Vec<u8> {
    encode(vec![
        ("type", Value::from("error")),
        ("id", id),
        ("error", Value::from(msg)),
    ])
}

/// JSON to msgpack, for metadata replies.
pub fn from_json(j: &serde_json::Value) -> Value {
    match j {
        serde_json::Value::Null => Value::Nil,
        serde_json::Value::Bool(b) => Value::Boolean(*b),
        serde_json::Value::Number(n) => {
            if let Some(u) = n.as_u64() {
                Value::from(u)
            } else if let Some(i) = n.as_i64() {
                Value::from(i)
            } else {
                Value::F64(n.as_f64().unwrap_or(f64::NAN))
            }
        }
        serde_json::Value::String(s) => Value::from(s.as_str()),
        serde_json::Value::Array(a) => Value::Array(a.iter().map(from_json).collect()),
        serde_json::Value::Object(o) => Value::Map(
            o.iter()
                .map(|(k, v)| (Value::from(k.as_str()), from_json(v)))
                .collect(),
        ),
    }
}

/// Recorded frames of every request type (the seeds of the fuzz corpus, `fuzz/corpus/request`, and
/// of the stable fuzz test below).
#[allow(dead_code)]
pub fn sample_frames() -> Vec<Vec<u8>> {
    let f = |pairs: Vec<(&str, Value)>| encode(pairs);
    let bin = |n: usize| {
        Value::Binary(
            (0..n)
                .flat_map(|i| (i as f32 * 0.01).to_le_bytes())
                .collect(),
        )
    };
    vec![
        f(vec![
            ("type", "infer".into()),
            ("id", 1.into()),
            ("h", bin(16)),
            ("seed", 7.into()),
        ]),
        f(vec![
            ("type", "infer".into()),
            (
                "obs",
                Value::Array((0..4).map(|i| Value::F32(i as f32)).collect()),
            ),
            ("task", 2.into()),
            ("batch", 2.into()),
            ("num_samples", 3.into()),
            ("temperature", Value::F64(0.5)),
            ("return_log_prob", true.into()),
            ("clamp", false.into()),
            ("protocol", 1.into()),
        ]),
        f(vec![
            ("type", "infer".into()),
            ("h", bin(16)),
            ("noise", bin(20)),
        ]),
        f(vec![
            ("type", "log_prob".into()),
            ("h", bin(16)),
            ("actions", bin(20)),
            ("num_samples", 1.into()),
        ]),
        f(vec![("type", "reset".into()), ("seed", 3.into())]),
        f(vec![("type", "metadata".into()), ("id", "a".into())]),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use nina_runtime::{FlowConfig, PolicyKind, Rules};
    use rand::{RngExt, SeedableRng};

    /// The pre-decoding size count agrees with what decoding holds, and refuses lengths that lie.
    #[test]
    fn decoded_size_counts_without_decoding() {
        for f in sample_frames() {
            let n = decoded_size(&f).unwrap();
            assert!(n >= f.len(), "{n} < {}", f.len());
        }
        // 10000 fixints: 1 byte each on the wire, one value node each in the tree.
        let arr = encode(vec![(
            "obs",
            Value::Array((0..10000).map(|_| Value::from(1)).collect()),
        )]);
        let n = decoded_size(&arr).unwrap();
        assert!(n >= 10000 * std::mem::size_of::<Value>(), "{n}");
        // An array32 header claiming 4 billion items in a 10-byte frame.
        let lie = [0x81, 0xa1, b'h', 0xdd, 0xff, 0xff, 0xff, 0xff, 0x01, 0x02];
        assert!(decoded_size(&lie)
            .unwrap_err()
            .contains("claims 4294967295 items"));
        let bin = [0x81, 0xa1, b'h', 0xc6, 0x7f, 0xff, 0xff, 0xff];
        assert!(decoded_size(&bin).unwrap_err().contains("past the end"));
        let mut deep = vec![0x91u8; 40];
        deep.push(0xc0);
        assert!(decoded_size(&deep).unwrap_err().contains("nested deeper"));
    }

    /// A fixed-seed fuzzing pass over the parser and the policy layer's checks behind it (the
    /// coverage-guided one is fuzz/fuzz_targets/request.rs): mutated frames never panic.
    #[test]
    fn mutated_frames_never_panic() {
        let shape = FlowConfig {
            n_layers: 2,
            affine_dim: 8,
            act_window_size: 10,
            action_dim: 2,
            vlm_dim: 16,
            cond_dim: 8,
            ..FlowConfig::nina_mlp()
        };
        let rules = Rules::new(shape, None, PolicyKind::Nina);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let frames = sample_frames();
        let mut n = 0;
        for _ in 0..1000 {
            for base in &frames {
                let mut b = base.clone();
                for _ in 0..rng.random_range(1..4) {
                    let i = rng.random_range(0..b.len());
                    match rng.random_range(0..4u32) {
                        0 => b[i] ^= 1 << rng.random_range(0..8),
                        1 => {
                            b[i] =
                                [0x00, 0xff, 0xdd, 0xc5, 0xcf, 0xcb, 0x7f][rng.random_range(0..7)]
                        }
                        2 => b.truncate(i.max(1)),
                        _ => b.insert(i, rng.random()),
                    }
                }
                let p = parse(&b, 4096, Floats::Bin);
                if let Ok(Frame::Work(req)) = p.frame {
                    let _ = rules.prepare(req, &mut rand_chacha::ChaCha8Rng::seed_from_u64(0));
                }
                n += 1;
            }
        }
        assert!(n >= 6000);
    }
}
