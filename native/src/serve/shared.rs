//! What every connection shares: the options and access rules, the policy's rules and description,
//! the queue and budgets, and the description a client is sent (native metadata and openpi's first
//! message).

use super::protocol::{self, Floats};
use super::{net, openpi, worker};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use nina_runtime::policy::{PolicyInfo, Rules};
use rmpv::Value;
use std::collections::HashMap;
use std::sync::atomic::AtomicU64;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::Semaphore;

/// The longest `id` (msgpack-encoded) a server echoes back.
pub const MAX_ID_BYTES: usize = 256;

/// The options the connections read.
pub struct Opts {
    pub(super) idle: Duration,
    pub(super) max_in_flight: usize,
    pub(super) max_compute: Duration,
    pub(super) floats: Floats,
}

/// Who may connect.
pub struct Access {
    pub(super) origins: Vec<String>,
    /// `*` was given with --allow-unsafe-origin.
    pub(super) any_origin: bool,
    pub(super) hosts: Vec<String>,
    pub(super) token: Option<String>,
}

impl Access {
    pub fn check(
        &self,
        headers: &HeaderMap,
        query: &HashMap<String, String>,
    ) -> Result<(), Response> {
        if let Some(host) = headers.get("host") {
            let h = host.to_str().unwrap_or("");
            if !self.host_ok(h) {
                let msg = format!(
                    "host `{h}` is not a name this server answers to (loopback names and IP addresses are; add others with --allow-host)"
                );
                return Err((StatusCode::FORBIDDEN, msg).into_response());
            }
        }
        if let Some(origin) = headers.get("origin") {
            let o = origin.to_str().unwrap_or("").trim_end_matches('/');
            if !self.any_origin
                && !self
                    .origins
                    .iter()
                    .any(|a| a.trim_end_matches('/').eq_ignore_ascii_case(o))
            {
                let msg = format!(
                    "origin `{o}` is not allowed: a web page may connect only from an origin given with --allow-origin"
                );
                return Err((StatusCode::FORBIDDEN, msg).into_response());
            }
        }
        if let Some(want) = &self.token {
            // RFC 7235: the scheme is case-insensitive. `Api-Key` is openpi's client's scheme.
            let bearer = headers
                .get("authorization")
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.trim().split_once(' '))
                .filter(|(scheme, _)| {
                    scheme.eq_ignore_ascii_case("bearer") || scheme.eq_ignore_ascii_case("api-key")
                })
                .map(|(_, t)| t.trim());
            let given = bearer.or(query.get("token").map(String::as_str));
            let ok = given.is_some_and(|g| {
                use subtle::ConstantTimeEq;
                g.len() == want.len() && bool::from(g.as_bytes().ct_eq(want.as_bytes()))
            });
            if !ok {
                let msg = if given.is_some() {
                    "wrong token"
                } else {
                    "this server needs a token: send `Authorization: Bearer TOKEN` (openpi's client: `Api-Key TOKEN`; or `?token=TOKEN`)"
                };
                return Err((StatusCode::UNAUTHORIZED, msg).into_response());
            }
        }
        Ok(())
    }

    /// IP literals (a rebinding attack needs a name), loopback names, and --allow-host names.
    fn host_ok(&self, host: &str) -> bool {
        let name = match host.strip_prefix('[') {
            Some(rest) => {
                return rest
                    .split(']')
                    .next()
                    .is_some_and(|ip| ip.parse::<std::net::Ipv6Addr>().is_ok())
            }
            None => host.rsplit_once(':').map_or(host, |(n, port)| {
                if port.chars().all(|c| c.is_ascii_digit()) {
                    n
                } else {
                    host
                }
            }),
        };
        let name = name.trim_end_matches('.');
        name.parse::<std::net::Ipv4Addr>().is_ok()
            || name.eq_ignore_ascii_case("localhost")
            || name.to_ascii_lowercase().ends_with(".localhost")
            || self
                .hosts
                .iter()
                .any(|a| a.trim_end_matches('.').eq_ignore_ascii_case(name))
    }
}

pub struct Shared {
    pub(super) rules: Arc<Rules>,
    pub(super) info: PolicyInfo,
    /// The model file's name (not its path: that stays on this machine).
    pub(super) name: String,
    pub(super) backend: String,
    pub(super) adapter: Option<String>,
    pub(super) queue: Arc<worker::Queue>,
    pub(super) cost: Arc<worker::Cost>,
    pub(super) openpi_keys: openpi::Keys,
    pub(super) batch_budget: Duration,
    /// `--slice-ms` (0: off).
    pub(super) slice_ms: f64,
    /// Most rows of one executor call (`worker::Options::max_call_rows`).
    pub(super) max_call_rows: usize,
    pub(super) max_frame: usize,
    pub(super) served: AtomicU64,
    pub(super) state: Arc<worker::State>,
    pub(super) opts: Opts,
    pub(super) access: Access,
    pub(super) counters: Arc<net::Counters>,
    pub(super) budget: Arc<net::Budget>,
    pub(super) slots: Arc<Semaphore>,
    pub(super) max_connections: usize,
}

/// What a client learns of the server: the model, its shapes, the backend and every limit.
pub fn description(s: &Shared) -> serde_json::Value {
    // The policy's own description (PolicyInfo::describe): its config, encoder, action statistics and
    // card at the top, the rest under `model` with the file's name.
    let mut model = s
        .info
        .describe(&s.rules.shape, s.rules.encoder.as_ref().map(|e| &e.config));
    let mut top = |key: &str| model.as_object_mut().and_then(|m| m.remove(key));
    let (config, encoder) = (top("config"), top("encoder"));
    let (action_stats, model_card) = (top("action_stats"), top("model_card"));
    model["name"] = s.name.clone().into();
    serde_json::json!({
        "config": config,
        "backend": s.backend,
        "adapter": s.adapter,
        "model": model,
        "encoder": encoder,
        "action_stats": action_stats,
        "model_card": model_card,
        "max_frame_bytes": s.max_frame,
        "limits": {"max_obs": s.rules.limits.max_obs, "max_samples": s.rules.limits.max_samples,
                   "max_rows": s.rules.limits.max_rows, "max_result_bytes": s.rules.limits.max_result_bytes,
                   "max_in_flight": s.opts.max_in_flight, "max_compute_ms": s.opts.max_compute.as_millis() as u64,
                   "max_memory_bytes": s.budget.limit, "max_id_bytes": MAX_ID_BYTES,
                   "chunk_cost_us": s.cost.per_unit_us()},
        "protocol": 2,
    })
}

pub fn metadata(s: &Shared, id: &Value) -> Vec<u8> {
    let mut m = vec![
        (Value::from("type"), Value::from("metadata")),
        (Value::from("id"), id.clone()),
    ];
    if let Value::Map(entries) = protocol::from_json(&description(s)) {
        m.extend(entries);
    }
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, &Value::Map(m)).expect("writing to a Vec cannot fail");
    out
}

/// The openpi dialect's first message: the native description plus what an openpi robot loop needs
/// (the chunk shape, the observation keys read, the fixed keys).
pub fn openpi_metadata(s: &Shared) -> Vec<u8> {
    let mut d = description(s);
    let k = &s.openpi_keys;
    d["openpi"] = serde_json::json!({
        "chunk_shape": [s.rules.shape.act_window_size, s.rules.shape.action_dim],
        "action_horizon": s.rules.shape.act_window_size,
        "action_dim": s.rules.shape.action_dim,
        "observation_keys": if s.rules.encoder.is_some() {
            serde_json::json!({"state": k.state, "task": k.task, "seed": k.seed})
        } else {
            serde_json::json!({"h": k.h, "seed": k.seed})
        },
        "optional_keys": [openpi::NUM_SAMPLES, openpi::TEMPERATURE, openpi::RESET_SEED],
        "reply_keys": ["actions", "log_prob", "server_timing", "backend"],
    });
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, &protocol::from_json(&d))
        .expect("writing to a Vec cannot fail");
    out
}
