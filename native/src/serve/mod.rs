//! `nina serve`: a policy server for robot and simulator clients. WebSocket with msgpack frames
//! (docs/protocol.md) at /ws, a JSON health endpoint at /health. One model thread serves every
//! connection; requests arriving together are batched (worker.rs). Bad input gets an error reply and
//! the connection stays open.
//!
//! Who may connect: a request with a browser `Origin` is refused unless the origin was allowed
//! (`--allow-origin`), a request naming a `Host` the server does not answer to is refused (DNS
//! rebinding), and with a token set (`--token` or `NINA_TOKEN`) every request must carry it.
//!
//! No client can make another's request fail or wait past its own cost: one memory budget for the
//! whole server (net.rs: partial frames, decoded and prepared requests, replies not yet written),
//! requests taken from connections in turn into batches predicted to fit the compute limit, and
//! work of peers that left dropped unrun (worker.rs, conn.rs). A call that still runs past
//! `--max-compute-ms` turns `/health` to 503; `/health` answers past the connection limit, and on
//! `--health-addr` whatever the main address is doing.

mod conn;
mod net;
mod openpi;
mod protocol;
mod shared;
mod worker;

use shared::{Access, Opts, Shared};

use anyhow::{Context, Result};
use axum::extract::ws::WebSocketUpgrade;
use axum::extract::{Query, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Extension, Json, Router};
use nina_runtime::policy::Limits;
use protocol::Floats;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::Semaphore;

use crate::flags::{count, int, seconds};

/// The longest merged call the batcher plans (a single request may be longer, up to
/// `--max-compute-ms`).
const MERGE_BUDGET: Duration = Duration::from_millis(200);
/// A request predicted within this is small: it gets every other turn, in batches of small requests
/// predicted within twice this (worker.rs).
const SMALL_JOB: Duration = Duration::from_millis(20);

const MIB: usize = 1 << 20;
const GIB: usize = 1 << 30;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    m: crate::load::ModelFlags,
    #[command(flatten)]
    run: crate::load::BackendFlags,
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// 0 picks a free port (printed on stdout).
    #[arg(long, default_value_t = 8765)]
    port: u16,
    /// A web origin allowed to connect (e.g. http://localhost:8780); repeatable. Requests with any
    /// other browser `Origin` are refused (403); clients that send no Origin (robots, Python) are not
    /// affected. `null` and `*` are refused here: see --allow-unsafe-origin.
    #[arg(long = "allow-origin")]
    allow_origins: Vec<String>,
    /// `null` (every sandboxed iframe and file:// page, whatever its site) or `*` (every site):
    /// admitted only when spelled out here, with a warning at start.
    #[arg(long = "allow-unsafe-origin", value_parser = ["null", "*"])]
    unsafe_origins: Vec<String>,
    /// A host name the server answers to besides loopback names and IP addresses (the `Host`
    /// header is checked, so a DNS-rebinding page gets nothing); repeatable.
    #[arg(long = "allow-host")]
    allow_hosts: Vec<String>,
    /// A shared secret every request must carry (`Authorization: Bearer TOKEN`, or `?token=TOKEN`
    /// where a browser cannot set headers). Prefer the NINA_TOKEN environment variable, which stays
    /// out of process lists. An empty token is refused.
    #[arg(long, env = "NINA_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Largest accepted WebSocket frame; larger ones close the connection (code 1009).
    #[arg(long, default_value_t = 8 << 20, allow_negative_numbers = true, value_parser = count(1024, GIB))]
    max_frame_bytes: usize,
    /// Most open connections (idle TCP sockets included); past it a connection gets a 503.
    #[arg(long, default_value_t = 256, allow_negative_numbers = true, value_parser = count(1, 65536))]
    max_connections: usize,
    /// Seconds a peer has to send its HTTP request (the WebSocket handshake) after connecting.
    #[arg(long, default_value_t = 10.0, allow_negative_numbers = true, value_parser = seconds(0.01, 3600.0))]
    handshake_timeout: f64,
    /// Seconds without a message after which a WebSocket is closed (code 1000).
    #[arg(long, default_value_t = 300.0, allow_negative_numbers = true, value_parser = seconds(0.01, 604800.0))]
    idle_timeout: f64,
    /// Requests one connection may have at the model thread at once (more are read as replies go out).
    #[arg(long, default_value_t = 8, allow_negative_numbers = true, value_parser = count(1, 1024))]
    max_in_flight: usize,
    /// The server's memory budget: bytes all connections together may make it hold (partially
    /// received frames, requests from their complete frame until their reply is written). A request
    /// past it gets an error reply naming it; one connection may hold a quarter of it, and a small
    /// reserve on top keeps small requests served while large ones fill it.
    #[arg(long, default_value_t = 512 << 20, allow_negative_numbers = true, value_parser = count(16 * MIB, 1 << 40))]
    max_memory_bytes: usize,
    /// Bytes all connections together may hold in partially received frames (part of
    /// --max-memory-bytes, and at most that; at least --max-frame-bytes); a read past it closes that
    /// connection (code 1013).
    #[arg(long, default_value_t = 64 << 20, allow_negative_numbers = true, value_parser = count(1024, 1 << 40))]
    max_pending_bytes: usize,
    /// Milliseconds one executor call may take. A request predicted to take longer is refused up
    /// front; batches are merged only while predicted to take a quarter of it; a call that runs
    /// past it anyway fails its requests and turns /health to 503 while it runs on.
    #[arg(long, default_value_t = 10_000, allow_negative_numbers = true, value_parser = int(1u64, 3_600_000))]
    max_compute_ms: u64,
    /// The predicted cost of one chunk, in microseconds; by default measured at start-up on this
    /// model and backend and kept up to date from every call.
    #[arg(long, allow_negative_numbers = true, value_parser = seconds(1e-6, 1e6))]
    row_cost_us: Option<f64>,
    /// Most requests run in one executor call.
    #[arg(long, default_value_t = 64, allow_negative_numbers = true, value_parser = count(1, 4096))]
    max_batch: usize,
    /// Most chunks (observations x samples) one request may ask for.
    #[arg(long, default_value_t = Limits::default().max_rows, allow_negative_numbers = true, value_parser = count(1, 1 << 32))]
    max_rows: usize,
    /// Largest result of one request, in bytes of f32 (actions plus log p); the default keeps a
    /// reply well under the default frame limit.
    #[arg(long, default_value_t = Limits::default().max_result_bytes, allow_negative_numbers = true, value_parser = count(1024, GIB))]
    max_result_bytes: usize,
    /// How replies carry float arrays unless a request says (`protocol`: 1 or 2): `bin` (f32 bytes
    /// with a shape, protocol 2) or `arrays` (msgpack arrays, protocol 1, for clients before 2).
    #[arg(long, default_value = "bin", value_parser = ["bin", "arrays"])]
    reply_floats: String,
    /// The slice budget in milliseconds (0: off): no executor call is planned past it. Batches grow
    /// only within it, and a request predicted past it runs as slices of rows predicted within it
    /// with the waiting requests' batches between them, so a small request waits for at most one
    /// slice of a neighbour's large one (not its whole call); the results are the same bits. A
    /// slice is at least one chunk, and the budget at least the predicted time of 8 units (four
    /// one-chunk requests, so a slow model still merges them). The default, 2, kept 8 clients' p99 beside `loadtest.py
    /// --hostile` within twice their p99 alone plus 2 ms in 10 runs of 10 here (5 did not:
    /// docs/protocol.md). In [0, 10000].
    #[arg(long, default_value_t = 2.0, allow_negative_numbers = true, value_parser = crate::flags::float(0.0, 10_000.0))]
    slice_ms: f64,
    /// Microseconds to wait for more requests after the first of a batch (0: only what is queued).
    #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = int(0u64, 100_000))]
    batch_window_us: u64,
    /// openpi dialect (the path `/`): the observation keys holding the state, first present wins
    /// (repeatable; default `state` and `observation/state`).
    #[arg(long = "obs-key-state", value_parser = crate::flags::name(256))]
    obs_key_state: Vec<String>,
    /// openpi dialect: the key holding the conditioning vector, for models without an encoder.
    #[arg(long, default_value = "h", value_parser = crate::flags::name(256))]
    obs_key_h: String,
    /// openpi dialect: the key holding the task index (an integer, or one per observation).
    #[arg(long, default_value = "task", value_parser = crate::flags::name(256))]
    obs_key_task: String,
    /// openpi dialect: the key holding a seed (noise from a fresh stream for it; without it, the
    /// connection's own stream).
    #[arg(long, default_value = "seed", value_parser = crate::flags::name(256))]
    obs_key_seed: String,
    /// A second address (HOST:PORT) that serves only /health, with its own connection slots, so
    /// monitoring reaches the server whatever the peers of the main address are doing.
    #[arg(long)]
    health_addr: Option<std::net::SocketAddr>,
}

/// The access rules the flags ask for, or what is wrong with them.
fn access(a: &Args) -> Result<Access> {
    let env_empty = std::env::var_os("NINA_TOKEN").is_some_and(|v| v.is_empty());
    anyhow::ensure!(
        !(env_empty && a.token.is_none()) && a.token.as_deref() != Some(""),
        "--token / NINA_TOKEN: the token is empty, which would run an open server; give a secret, or unset NINA_TOKEN for a server without one"
    );
    for o in &a.allow_origins {
        let t = o.trim();
        anyhow::ensure!(
            t != "*" && !t.eq_ignore_ascii_case("null"),
            "--allow-origin {t}: `{t}` admits {}; if that is meant, say --allow-unsafe-origin '{t}'",
            if t == "*" { "every web site" } else { "every sandboxed iframe and file:// page, of any site" }
        );
    }
    for o in &a.unsafe_origins {
        eprintln!(
            "warning: --allow-unsafe-origin {o}: {} may connect",
            if o == "*" {
                "every web site"
            } else {
                "every sandboxed iframe and file:// page (origin `null`), of any site"
            }
        );
    }
    let mut origins = a.allow_origins.clone();
    origins.extend(a.unsafe_origins.iter().filter(|o| *o == "null").cloned());
    Ok(Access {
        origins,
        any_origin: a.unsafe_origins.iter().any(|o| o == "*"),
        hosts: a.allow_hosts.clone(),
        token: a.token.clone(),
    })
}

pub fn run(a: Args) -> Result<()> {
    let access = access(&a)?;
    let mut policy = crate::load::policy_of(&a.m, &a.run)?;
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
    // The most rows one executor call may have for its working memory (`Policy::working_bytes`,
    // which grows with rows) to fit a quarter of the memory budget; no call, the measuring one
    // included, is larger.
    let quarter = a.max_memory_bytes / 4;
    let fit = if policy.working_bytes(a.max_rows) <= quarter {
        a.max_rows
    } else {
        let (mut lo, mut hi) = (0usize, a.max_rows);
        while lo + 1 < hi {
            let mid = lo + (hi - lo) / 2;
            if policy.working_bytes(mid) <= quarter {
                lo = mid
            } else {
                hi = mid
            }
        }
        lo
    };
    anyhow::ensure!(
        fit >= 1,
        "the executor's working memory for a call of one chunk ({} bytes) passes a quarter of the memory budget of {} bytes (--max-memory-bytes); raise it",
        policy.working_bytes(1),
        a.max_memory_bytes
    );
    // The cost model: given, or measured here on this model and backend (64 chunks or what fits,
    // best of 3).
    let per_unit = match a.row_cost_us {
        Some(us) => us,
        None => worker::measure(&mut policy, 64.min(fit))
            .context("measuring the cost of a call (pass --row-cost-us to skip)")?,
    };
    let cost = worker::Cost::new(per_unit, a.row_cost_us.is_some());
    let state = worker::State::new();
    let queue = worker::Queue::new();
    let max_compute = Duration::from_millis(a.max_compute_ms);
    // Merged calls stay short (merging large requests gains little, and every request in the call
    // waits for all of it); small requests get every other turn within a short budget of their own.
    let batch_budget = (max_compute / 4).min(MERGE_BUDGET);
    // The slice budget, never below the predicted time of 8 units (four one-chunk requests), so a
    // model slow on this machine still merges small requests.
    let slice_ms = if a.slice_ms > 0.0 {
        a.slice_ms.max(cost.predict_ms(8))
    } else {
        0.0
    };
    // The largest executor call, whose working memory is held in the memory budget from the start:
    // with slices, four slices' rows at the measured cost (calls stay within it if the machine
    // turns out faster), at least 64; without, a whole request of --max-rows; never more than fits
    // a quarter of the budget (slices of fewer rows then, or, without slices, requests of more
    // rows refused, naming it).
    let wanted = if slice_ms > 0.0 {
        ((slice_ms * 1e3 / per_unit.max(1e-6)).ceil() as usize)
            .saturating_mul(4)
            .max(64)
    } else {
        a.max_rows
    };
    let max_call_rows = wanted.min(fit);
    // The measuring call's rows too (at most 64, within `fit`): the executor keeps its buffers.
    let working = policy.working_bytes(max_call_rows.max(64.min(fit)));
    let budget = net::Budget::with_working(
        a.max_memory_bytes,
        a.max_pending_bytes.max(a.max_frame_bytes),
        working,
    )
    .map_err(anyhow::Error::msg)?;
    let opt = worker::Options {
        max_call_rows,
        max_batch: a.max_batch,
        window: Duration::from_micros(a.batch_window_us),
        batch_budget,
        small: SMALL_JOB.min(batch_budget),
        small_batch: (2 * SMALL_JOB).min(batch_budget),
        slice: Duration::from_secs_f64(slice_ms / 1e3),
    };
    let (worker_state, worker_queue, worker_cost) = (state.clone(), queue.clone(), cost.clone());
    let worker = std::thread::Builder::new()
        .name("nina-model".into())
        .spawn(move || worker::run(policy, worker_queue, opt, worker_state, worker_cost))
        .context("starting the model thread")?;
    let slots = Arc::new(Semaphore::new(a.max_connections));
    let shared = Arc::new(Shared {
        name: std::path::Path::new(&a.m.model)
            .file_name()
            .map_or_else(|| a.m.model.clone(), |n| n.to_string_lossy().into_owned()),
        backend: info.to_string(),
        adapter: info.adapter.as_ref().map(|x| x.to_string()),
        rules,
        info: about,
        queue,
        cost,
        openpi_keys: openpi::Keys {
            state: if a.obs_key_state.is_empty() {
                vec!["state".into(), "observation/state".into()]
            } else {
                a.obs_key_state.clone()
            },
            h: a.obs_key_h.clone(),
            task: a.obs_key_task.clone(),
            seed: a.obs_key_seed.clone(),
        },
        batch_budget: if slice_ms > 0.0 {
            batch_budget.min(Duration::from_secs_f64(slice_ms / 1e3))
        } else {
            batch_budget
        },
        slice_ms,
        max_call_rows,
        max_frame: a.max_frame_bytes,
        served: AtomicU64::new(0),
        state,
        opts: Opts {
            idle: Duration::from_secs_f64(a.idle_timeout),
            max_in_flight: a.max_in_flight,
            max_compute,
            floats: if a.reply_floats == "arrays" {
                Floats::Arrays
            } else {
                Floats::Bin
            },
        },
        access,
        counters: Arc::new(net::Counters::default()),
        budget: budget.clone(),
        slots: slots.clone(),
        max_connections: a.max_connections,
    });
    let handshake = Duration::from_secs_f64(a.handshake_timeout);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .worker_threads(2)
        .build()
        .context("starting the async runtime")?;
    rt.block_on(async move {
        let app = Router::new()
            .route("/ws", get(ws))
            .route("/", get(ws))
            .route("/health", get(health))
            .route("/healthz", get(health))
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
        let health_only = |what: &'static str| {
            Router::new()
                .route("/health", get(health))
                .fallback(move || async move { (StatusCode::NOT_FOUND, what) })
                .with_state(shared.clone())
        };
        let health_listener = match a.health_addr {
            Some(h) => Some(
                tokio::net::TcpListener::bind(h)
                    .await
                    .with_context(|| format!("binding --health-addr {h}"))?,
            ),
            None => None,
        };
        // One line a launcher can parse for the address; a closed stdout must not stop the server.
        use std::io::Write;
        let mut out = std::io::stdout();
        let health_at = match &health_listener {
            Some(l) => format!(", and http://{}/health", l.local_addr()?),
            None => String::new(),
        };
        let _ = writeln!(out, "nina serve: listening on ws://{addr}/ws (openpi: ws://{addr}/; health: http://{addr}/health{health_at}); model {} on {}; {:.2} us a chunk", shared.name, shared.backend, per_unit);
        let _ = out.flush();
        if let Some(l) = health_listener {
            // Its own slots and budget: the main address's peers cannot fill them.
            let limits = net::Limits {
                max_connections: 32,
                handshake: handshake.min(Duration::from_secs(2)),
                budget: net::Budget::new(16 << 20, 1 << 20),
            };
            let app = health_only("this address serves only /health");
            tokio::spawn(net::serve(l, app.clone(), app, limits, Arc::new(net::Counters::default()), Arc::new(Semaphore::new(32)), std::future::pending()));
        }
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
/// limit or gone; with the budgets' use.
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
            "queued": s.queue.len(),
            "cancelled": s.state.cancelled.load(Ordering::Relaxed),
            "slices": s.state.slices.load(Ordering::Relaxed),
            "cancelled_slices": s.state.cancelled_slices.load(Ordering::Relaxed),
            "slice_ms": s.slice_ms,
            "max_call_rows": s.max_call_rows,
            "chunk_cost_us": s.cost.per_unit_us(),
            "batch_budget_ms": s.batch_budget.as_millis() as u64,
        },
        "memory": {
            "held_bytes": s.budget.held(),
            "working_bytes": s.budget.working,
            "budget_bytes": s.budget.limit,
            "reserve_bytes": s.budget.reserve(),
            "per_connection_bytes": s.budget.per_connection,
            "refused_requests": s.budget.refused.load(Ordering::Relaxed),
        },
        "connections": {
            "open": s.max_connections - s.slots.available_permits(),
            "limit": s.max_connections,
            "refused": s.counters.refused_connections.load(Ordering::Relaxed),
            "pending_frame_bytes": s.budget.pending(),
            "pending_frame_budget": s.budget.pending_limit,
        },
    });
    (code, Json(body)).into_response()
}

/// `/ws` (nina's protocol) and `/` (the openpi dialect, openpi.rs), with the same access rules,
/// limits and budgets.
async fn ws(
    upgrade: WebSocketUpgrade,
    uri: axum::http::Uri,
    headers: HeaderMap,
    Query(q): Query<HashMap<String, String>>,
    Extension(conn): Extension<net::Conn>,
    State(s): State<Arc<Shared>>,
) -> Response {
    let dialect = if uri.path() == "/" {
        conn::Dialect::Openpi
    } else {
        conn::Dialect::Native
    };
    open(upgrade, &headers, &q, conn, s, dialect)
}

/// The access rules, then the WebSocket in `dialect`.
fn open(
    upgrade: WebSocketUpgrade,
    headers: &HeaderMap,
    q: &HashMap<String, String>,
    conn: net::Conn,
    s: Arc<Shared>,
    dialect: conn::Dialect,
) -> Response {
    if let Err(r) = s.access.check(headers, q) {
        return r;
    }
    upgrade
        .max_frame_size(s.max_frame)
        .max_message_size(s.max_frame)
        .on_upgrade(move |socket| conn::run(socket, s, conn, dialect))
        .into_response()
}
