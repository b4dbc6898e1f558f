//! `nina serve`: a policy server for robot and simulator clients. WebSocket with msgpack frames
//! (docs/protocol.md) at /ws, a JSON health endpoint at /health. One model thread serves every
//! connection; requests arriving together are batched (worker.rs). Bad input gets an error reply and
//! the connection stays open.
//!
//! Who may connect: a request with a browser `Origin` is refused unless the origin was allowed
//! (`--allow-origin`), and with a token set (`--token` or `NINA_TOKEN`) every request must carry it.
//! What one peer may hold is bounded (net.rs: connections, handshake time, partially received bytes;
//! conn.rs: idle time, requests in flight); a call that runs past `--max-compute-ms` gets an error
//! reply and turns `/health` to 503.

mod conn;
mod net;
mod protocol;
mod worker;

use anyhow::{Context, Result};
use axum::extract::ws::WebSocketUpgrade;
use axum::extract::{Query, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Extension, Json, Router};
use nina_runtime::policy::{Limits, PolicyInfo, Rules};
use protocol::Floats;
use rmpv::Value;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, Semaphore};

#[derive(clap::Args)]
pub struct Args {
    /// Model file, or a preset name.
    #[arg(long)]
    model: String,
    #[arg(long)]
    config: Option<PathBuf>,
    /// Execution path: auto, cpu, wgpu, burn-ndarray, burn-wgpu.
    #[arg(long, default_value = "auto")]
    backend: String,
    #[arg(long)]
    adapter: Option<String>,
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// 0 picks a free port (printed on stdout).
    #[arg(long, default_value_t = 8765)]
    port: u16,
    /// A web origin allowed to connect (e.g. http://localhost:8780); repeatable. Requests with any
    /// other browser `Origin` are refused (403); clients that send no Origin (robots, Python) are not
    /// affected.
    #[arg(long = "allow-origin")]
    allow_origins: Vec<String>,
    /// A shared secret every request must carry (`Authorization: Bearer TOKEN`, or `?token=TOKEN`
    /// where a browser cannot set headers). Prefer the NINA_TOKEN environment variable, which stays
    /// out of process lists.
    #[arg(long, env = "NINA_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Largest accepted WebSocket frame; larger ones close the connection (code 1009).
    #[arg(long, default_value_t = 8 << 20)]
    max_frame_bytes: usize,
    /// Most open connections (idle TCP sockets included); past it a connection gets a 503.
    #[arg(long, default_value_t = 256)]
    max_connections: usize,
    /// Seconds a peer has to send its HTTP request (the WebSocket handshake) after connecting.
    #[arg(long, default_value_t = 10.0)]
    handshake_timeout: f64,
    /// Seconds without a message after which a WebSocket is closed (code 1000).
    #[arg(long, default_value_t = 300.0)]
    idle_timeout: f64,
    /// Requests one connection may have at the model thread at once (more are read as replies go out).
    #[arg(long, default_value_t = 8)]
    max_in_flight: usize,
    /// Bytes all connections together may hold in partially received frames; a read past it closes
    /// that connection (code 1013).
    #[arg(long, default_value_t = 64 << 20)]
    max_pending_bytes: usize,
    /// Milliseconds a request may wait for its executor call; past it the request gets an error
    /// reply and, while the call runs on, /health answers 503.
    #[arg(long, default_value_t = 10_000)]
    max_compute_ms: u64,
    /// Most requests run in one executor call.
    #[arg(long, default_value_t = 64)]
    max_batch: usize,
    /// Most chunks (observations x samples) one request may ask for.
    #[arg(long, default_value_t = Limits::default().max_rows)]
    max_rows: usize,
    /// Largest result of one request, in bytes of f32 (actions plus log p); the default keeps a
    /// reply well under the default frame limit.
    #[arg(long, default_value_t = Limits::default().max_result_bytes)]
    max_result_bytes: usize,
    /// How replies carry float arrays unless a request says (`protocol`: 1 or 2): `bin` (f32 bytes
    /// with a shape, protocol 2) or `arrays` (msgpack arrays, protocol 1, for clients before 2).
    #[arg(long, default_value = "bin", value_parser = ["bin", "arrays"])]
    reply_floats: String,
    /// Microseconds to wait for more requests after the first of a batch (0: only what is queued).
    #[arg(long, default_value_t = 0)]
    batch_window_us: u64,
}

/// The options the connections read.
pub struct Opts {
    idle: Duration,
    max_in_flight: usize,
    max_compute: Duration,
    floats: Floats,
}

/// Who may connect.
struct Access {
    origins: Vec<String>,
    token: Option<String>,
}

impl Access {
    fn check(&self, headers: &HeaderMap, query: &HashMap<String, String>) -> Result<(), Response> {
        if let Some(origin) = headers.get("origin") {
            let o = origin.to_str().unwrap_or("").trim_end_matches('/');
            if !self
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
            let bearer = headers
                .get("authorization")
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.strip_prefix("Bearer "));
            let given = bearer.or(query.get("token").map(String::as_str));
            let ok = given.is_some_and(|g| {
                use subtle::ConstantTimeEq;
                g.len() == want.len() && bool::from(g.as_bytes().ct_eq(want.as_bytes()))
            });
            if !ok {
                let msg = if given.is_some() {
                    "wrong token"
                } else {
                    "this server needs a token: send `Authorization: Bearer TOKEN` (or `?token=TOKEN`)"
                };
                return Err((StatusCode::UNAUTHORIZED, msg).into_response());
            }
        }
        Ok(())
    }
}

pub struct Shared {
    rules: Arc<Rules>,
    info: PolicyInfo,
    /// The model file's name (not its path: that stays on this machine).
    name: String,
    backend: String,
    adapter: Option<String>,
    jobs: mpsc::Sender<worker::Job>,
    max_frame: usize,
    served: AtomicU64,
    state: Arc<worker::State>,
    opts: Opts,
    access: Access,
    counters: Arc<net::Counters>,
    budget: Arc<net::Budget>,
    slots: Arc<Semaphore>,
    max_connections: usize,
}

pub fn run(a: Args) -> Result<()> {
    let backend = crate::load::backend(&a.backend)?;
    let mut policy =
        crate::load::policy(&a.model, a.config.as_deref(), backend, a.adapter.as_deref())?;
    policy.set_limits(
        Limits {
            max_rows: a.max_rows,
            max_result_bytes: a.max_result_bytes,
            ..Limits::default()
        }
        .raised_by("`nina serve --max-rows / --max-result-bytes`"),
    );
    let info = policy.backend().clone();
    let rules = policy.rules().clone();
    let about = policy.info().clone();
    let state = worker::State::new();
    let (tx, rx) = mpsc::channel(1024);
    let opt = worker::Options {
        max_batch: a.max_batch.max(1),
        window: Duration::from_micros(a.batch_window_us),
    };
    let worker_state = state.clone();
    let worker = std::thread::Builder::new()
        .name("nina-model".into())
        .spawn(move || worker::run(policy, rx, opt, worker_state))
        .context("starting the model thread")?;
    let secs = |v: f64, flag: &str| -> Result<Duration> {
        anyhow::ensure!(
            v.is_finite() && v > 0.0,
            "{flag}: must be a positive number of seconds, got {v}"
        );
        Ok(Duration::from_secs_f64(v))
    };
    let budget = net::Budget::new(a.max_pending_bytes.max(a.max_frame_bytes));
    let slots = Arc::new(Semaphore::new(a.max_connections.max(1)));
    let shared = Arc::new(Shared {
        name: std::path::Path::new(&a.model)
            .file_name()
            .map_or_else(|| a.model.clone(), |n| n.to_string_lossy().into_owned()),
        backend: info.to_string(),
        adapter: info.adapter.as_ref().map(|x| x.to_string()),
        rules,
        info: about,
        jobs: tx,
        max_frame: a.max_frame_bytes,
        served: AtomicU64::new(0),
        state,
        opts: Opts {
            idle: secs(a.idle_timeout, "--idle-timeout")?,
            max_in_flight: a.max_in_flight.max(1),
            max_compute: Duration::from_millis(a.max_compute_ms.max(1)),
            floats: if a.reply_floats == "arrays" {
                Floats::Arrays
            } else {
                Floats::Bin
            },
        },
        access: Access {
            origins: a.allow_origins.clone(),
            token: a.token.clone().filter(|t| !t.is_empty()),
        },
        counters: Arc::new(net::Counters::default()),
        budget: budget.clone(),
        slots: slots.clone(),
        max_connections: a.max_connections.max(1),
    });
    let handshake = secs(a.handshake_timeout, "--handshake-timeout")?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .worker_threads(2)
        .build()
        .context("starting the async runtime")?;
    rt.block_on(async move {
        let app = Router::new()
            .route("/ws", get(ws))
            .route("/health", get(health))
            .with_state(shared.clone());
        let listener = tokio::net::TcpListener::bind((a.host.as_str(), a.port))
            .await
            .with_context(|| format!("binding {}:{}", a.host, a.port))?;
        let addr = listener.local_addr()?;
        if !addr.ip().is_loopback() && shared.access.token.is_none() {
            eprintln!(
                "warning: nina serve listens on {addr}, beyond this machine, with no token: anyone who can reach it can drive the policy; set NINA_TOKEN (or --token)"
            );
        }
        // One line a launcher can parse for the address; a closed stdout must not stop the server.
        use std::io::Write;
        let mut out = std::io::stdout();
        let _ = writeln!(out, "nina serve: listening on ws://{addr}/ws (health: http://{addr}/health); model {} on {}", shared.name, shared.backend);
        let _ = out.flush();
        let limits = net::Limits {
            max_connections: shared.max_connections,
            handshake,
            budget,
        };
        // Past the connection limit: /health still answers, anything else is a 503 naming the limit.
        let limit = shared.max_connections;
        let overflow_app = Router::new()
            .route("/health", get(health))
            .fallback(move || async move {
                (
                    StatusCode::SERVICE_UNAVAILABLE,
                    format!("too many connections: the server holds its limit of {limit} (--max-connections); retry later"),
                )
            })
            .with_state(shared.clone());
        net::serve(listener, app, overflow_app, limits, shared.counters.clone(), slots, async {
            let _ = tokio::signal::ctrl_c().await;
        })
        .await;
        Ok::<(), anyhow::Error>(())
    })?;
    drop(worker);
    Ok(())
}

/// The model thread's state: 200 while it answers, 503 when it is stuck on one call past the compute
/// limit or gone.
async fn health(
    headers: HeaderMap,
    Query(q): Query<HashMap<String, String>>,
    State(s): State<Arc<Shared>>,
) -> Response {
    if let Err(r) = s.access.check(&headers, &q) {
        return r;
    }
    let busy = s.state.busy_for();
    let status = if !s.state.alive() {
        "gone"
    } else if busy.is_some_and(|b| b > s.opts.max_compute) {
        "stuck"
    } else if busy.is_some() {
        "busy"
    } else {
        "ok"
    };
    let code = match status {
        "gone" | "stuck" => StatusCode::SERVICE_UNAVAILABLE,
        _ => StatusCode::OK,
    };
    let body = serde_json::json!({
        "status": status,
        "model": s.name,
        "kind": s.info.kind.as_str(),
        "backend": s.backend,
        "uptime_s": s.state.uptime().as_secs_f64(),
        "requests": s.served.load(Ordering::Relaxed),
        "model_thread": {
            "alive": s.state.alive(),
            "busy_for_s": busy.map(|b| b.as_secs_f64()),
            "last_success_s_ago": s.state.since_success().map(|d| d.as_secs_f64()),
            "calls": s.state.calls.load(Ordering::Relaxed),
            "compute_limit_ms": s.opts.max_compute.as_millis() as u64,
        },
        "connections": {
            "open": s.max_connections - s.slots.available_permits(),
            "limit": s.max_connections,
            "refused": s.counters.refused_connections.load(Ordering::Relaxed),
            "pending_frame_bytes": s.budget.held(),
            "pending_frame_budget": s.budget.limit,
        },
    });
    (code, Json(body)).into_response()
}

async fn ws(
    upgrade: WebSocketUpgrade,
    headers: HeaderMap,
    Query(q): Query<HashMap<String, String>>,
    Extension(conn): Extension<net::Conn>,
    State(s): State<Arc<Shared>>,
) -> Response {
    if let Err(r) = s.access.check(&headers, &q) {
        return r;
    }
    upgrade
        .max_frame_size(s.max_frame)
        .max_message_size(s.max_frame)
        .on_upgrade(move |socket| conn::run(socket, s, conn))
        .into_response()
}

fn metadata(s: &Shared, id: &Value) -> Vec<u8> {
    let meta = serde_json::json!({
        "config": s.rules.shape,
        "backend": s.backend,
        "adapter": s.adapter,
        "model": {"name": s.name, "kind": s.info.kind.as_str(), "params": s.info.params, "format": s.info.format},
        "encoder": s.rules.encoder.as_ref().map(|e| &e.config),
        "action_stats": s.info.action_stats,
        "model_card": s.info.model_card,
        "max_frame_bytes": s.max_frame,
        "limits": {"max_obs": s.rules.limits.max_obs, "max_samples": s.rules.limits.max_samples,
                   "max_rows": s.rules.limits.max_rows, "max_result_bytes": s.rules.limits.max_result_bytes,
                   "max_in_flight": s.opts.max_in_flight, "max_compute_ms": s.opts.max_compute.as_millis() as u64},
        "protocol": 2,
    });
    let mut m = vec![("type", Value::from("metadata")), ("id", id.clone())];
    if let Value::Map(entries) = protocol::from_json(&meta) {
        for (k, v) in entries {
            let key: &'static str = match k.as_str() {
                Some("config") => "config",
                Some("backend") => "backend",
                Some("adapter") => "adapter",
                Some("model") => "model",
                Some("encoder") => "encoder",
                Some("action_stats") => "action_stats",
                Some("model_card") => "model_card",
                Some("max_frame_bytes") => "max_frame_bytes",
                Some("limits") => "limits",
                Some("protocol") => "protocol",
                _ => continue,
            };
            m.push((key, v));
        }
    }
    protocol::encode(m)
}
