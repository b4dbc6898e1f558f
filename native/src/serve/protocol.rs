//! The msgpack request and reply frames of `nina serve` (docs/protocol.md). Parsing never panics: every
//! problem becomes an error message naming the field.

use rmpv::Value;

/// What an observation is given as.
#[derive(Debug, Clone)]
pub enum Input {
    /// Embeddings h, [batch, vlm_dim] flattened.
    H(Vec<f32>),
    /// Raw states [batch, state_dim] and task ids, for models with an observation encoder.
    Obs { states: Vec<f32>, tasks: Vec<usize> },
}

#[derive(Debug, Clone)]
pub enum Request {
    Infer {
        input: Input,
        batch: usize,
        num_samples: usize,
        temperature: f32,
        seed: Option<u64>,
        noise: Option<Vec<f32>>,
        return_log_prob: bool,
        clamp: bool,
    },
    LogProb {
        input: Input,
        batch: usize,
        num_samples: usize,
        actions: Vec<f32>,
    },
    Reset {
        seed: u64,
    },
    Metadata,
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
        Some(Value::Integer(n)) => match n.as_u64() {
            Some(v) if v >= 1 && v as usize <= max => Ok(v as usize),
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

fn input(m: &Map, batch: usize) -> Result<Input, String> {
    match (field(m, "h"), field(m, "obs")) {
        (Some(h), None) => Ok(Input::H(floats(h, "h")?)),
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
            Ok(Input::Obs { states, tasks })
        }
        (Some(_), Some(_)) => Err("give either `h` or `obs`, not both".into()),
        (None, None) => {
            Err("missing field `h` (or `obs` for models with an observation encoder)".into())
        }
    }
}

/// Upper bounds that keep one request from asking for unbounded work.
pub const MAX_BATCH: usize = 4096;
pub const MAX_SAMPLES: usize = 4096;

/// Parses one frame into (id, request).
pub fn parse(bytes: &[u8]) -> (Value, Result<Request, String>) {
    let value = match rmpv::decode::read_value(&mut &bytes[..]) {
        Ok(v) => v,
        Err(e) => return (Value::Nil, Err(format!("malformed msgpack: {e}"))),
    };
    let Value::Map(m) = value else {
        return (
            Value::Nil,
            Err(format!(
                "a request must be a msgpack map, got {}",
                kind(&value)
            )),
        );
    };
    let id = field(&m, "id").cloned().unwrap_or(Value::Nil);
    let req = (|| -> Result<Request, String> {
        let ty = field(&m, "type")
            .and_then(Value::as_str)
            .ok_or("missing field `type` (a string)")?;
        match ty {
            "infer" => {
                let batch = uint(&m, "batch", 1, MAX_BATCH)?;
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
                Ok(Request::Infer {
                    input: input(&m, batch)?,
                    batch,
                    num_samples: uint(&m, "num_samples", 1, MAX_SAMPLES)?,
                    temperature,
                    seed,
                    noise: field(&m, "noise")
                        .filter(|v| !v.is_nil())
                        .map(|v| floats(v, "noise"))
                        .transpose()?,
                    return_log_prob: boolean(&m, "return_log_prob", false)?,
                    clamp: boolean(&m, "clamp", true)?,
                })
            }
            "log_prob" => {
                let batch = uint(&m, "batch", 1, MAX_BATCH)?;
                Ok(Request::LogProb {
                    input: input(&m, batch)?,
                    batch,
                    num_samples: uint(&m, "num_samples", 1, MAX_SAMPLES)?,
                    actions: floats(
                        field(&m, "actions").ok_or("missing field `actions`")?,
                        "actions",
                    )?,
                })
            }
            "reset" => Ok(Request::Reset {
                seed: field(&m, "seed")
                    .and_then(Value::as_u64)
                    .ok_or("field `seed`: expected a non-negative integer")?,
            }),
            "metadata" => Ok(Request::Metadata),
            other => Err(format!(
                "unknown request type `{other}` (infer, log_prob, reset, metadata)"
            )),
        }
    })();
    (id, req)
}

pub fn f32s(v: &[f32]) -> Value {
    Value::Array(v.iter().map(|&x| Value::F32(x)).collect())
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
