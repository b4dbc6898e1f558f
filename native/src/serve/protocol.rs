//! The msgpack request and reply frames of `nina serve` (docs/protocol.md). Parsing never panics: every
//! problem becomes an error message naming the field. Parsing only reads the frame into the runtime's
//! request form; every size, length and finiteness rule is the policy layer's (`Rules::prepare`).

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
                    n_samples: uint(&m, "num_samples", 1, usize::MAX)?,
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
                    n_samples: uint(&m, "num_samples", 1, usize::MAX)?,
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
