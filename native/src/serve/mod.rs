//! `nina serve`: a policy server for robot and simulator clients. WebSocket with msgpack frames
//! (docs/protocol.md) at /ws, a JSON health endpoint at /health. One model thread serves every
//! connection; requests arriving together are batched (worker.rs). Bad input gets an error reply and
//! the connection stays open; an oversized frame closes that connection only.

mod protocol;
mod worker;

use anyhow::{Context, Result};
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use nina_runtime::policy::{Limits, PolicyInfo, Rules};
use protocol::Frame;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rmpv::Value;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, oneshot};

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
    /// Largest accepted WebSocket frame; larger ones close the connection (code 1009).
    #[arg(long, default_value_t = 8 << 20)]
    max_frame_bytes: usize,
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
    /// Microseconds to wait for more requests after the first of a batch (0: only what is queued).
    #[arg(long, default_value_t = 0)]
    batch_window_us: u64,
}

struct Shared {
    rules: Arc<Rules>,
    info: PolicyInfo,
    name: String,
    backend: String,
    adapter: Option<String>,
    jobs: mpsc::Sender<worker::Job>,
    max_frame: usize,
    started: Instant,
    served: AtomicU64,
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
    let (tx, rx) = mpsc::channel(1024);
    let opt = worker::Options {
        max_batch: a.max_batch.max(1),
        window: Duration::from_micros(a.batch_window_us),
    };
    let worker = std::thread::Builder::new()
        .name("nina-model".into())
        .spawn(move || worker::run(policy, rx, opt))
        .context("starting the model thread")?;
    let shared = Arc::new(Shared {
        name: a.model.clone(),
        backend: info.to_string(),
        adapter: info.adapter.as_ref().map(|x| x.to_string()),
        rules,
        info: about,
        jobs: tx,
        max_frame: a.max_frame_bytes,
        started: Instant::now(),
        served: AtomicU64::new(0),
    });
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
        // One line a launcher can parse for the address; a closed stdout must not stop the server.
        use std::io::Write;
        let mut out = std::io::stdout();
        let _ = writeln!(out, "nina serve: listening on ws://{addr}/ws (health: http://{addr}/health); model {} on {}", shared.name, shared.backend);
        let _ = out.flush();
        axum::serve(listener, app)
            .with_graceful_shutdown(async {
                let _ = tokio::signal::ctrl_c().await;
            })
            .await
            .context("serving")
    })?;
    drop(worker);
    Ok(())
}

async fn health(State(s): State<Arc<Shared>>) -> Json<serde_json::Value> {
    Json(serde_json::json!({
        "status": "ok",
        "model": s.name,
        "kind": s.info.kind.as_str(),
        "backend": s.backend,
        "uptime_s": s.started.elapsed().as_secs_f64(),
        "requests": s.served.load(Ordering::Relaxed),
    }))
}

async fn ws(upgrade: WebSocketUpgrade, State(s): State<Arc<Shared>>) -> Response {
    upgrade
        .max_frame_size(s.max_frame)
        .max_message_size(s.max_frame)
        .on_upgrade(move |socket| connection(socket, s))
        .into_response()
}

async fn connection(mut socket: WebSocket, s: Arc<Shared>) {
    // The connection's own noise stream; `reset` restarts it.
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    while let Some(msg) = socket.recv().await {
        let reply = match msg {
            Ok(Message::Binary(b)) => {
                let t0 = Instant::now();
                let (id, req) = protocol::parse(&b, s.rules.limits.max_obs);
                match req {
                    Ok(r) => handle(&s, id, r, &mut rng, t0).await,
                    Err(e) => protocol::error(id, &e),
                }
            }
            Ok(Message::Text(_)) => protocol::error(
                Value::Nil,
                "text frames are not accepted: send msgpack in binary frames",
            ),
            Ok(Message::Close(_)) => break,
            Ok(_) => continue,
            Err(e) => {
                // Oversized frames and protocol violations end this connection only.
                let _ = socket
                    .send(Message::Close(Some(CloseFrame {
                        code: 1009,
                        reason: format!("{e}").chars().take(100).collect::<String>().into(),
                    })))
                    .await;
                break;
            }
        };
        s.served.fetch_add(1, Ordering::Relaxed);
        if socket.send(Message::Binary(reply.into())).await.is_err() {
            break;
        }
    }
}

async fn submit(
    s: &Shared,
    job: worker::Job,
    rx: oneshot::Receiver<Result<worker::Done, String>>,
) -> Result<worker::Done, String> {
    s.jobs
        .send(job)
        .await
        .map_err(|_| "the model thread has stopped".to_string())?;
    rx.await
        .map_err(|_| "the model thread dropped the request".to_string())?
}

async fn handle(s: &Shared, id: Value, frame: Frame, rng: &mut ChaCha8Rng, t0: Instant) -> Vec<u8> {
    let result: Result<Vec<u8>, String> = async {
        match frame {
            Frame::Metadata => Ok(metadata(s, &id)),
            Frame::Reset { seed } => {
                *rng = ChaCha8Rng::seed_from_u64(seed);
                Ok(protocol::encode(vec![
                    ("type", Value::from("reset")),
                    ("id", id.clone()),
                    ("ok", Value::Boolean(true)),
                ]))
            }
            Frame::Work(req) => {
                let kind = match req.work {
                    nina_runtime::policy::Work::Sample { .. } => "infer",
                    _ => "log_prob",
                };
                // Every rule and limit, before any work: the policy layer's.
                let prepared = s.rules.prepare(req, rng).map_err(|e| e.to_string())?;
                let (tx, rx) = oneshot::channel();
                let job = worker::Job {
                    prepared,
                    enqueued: Instant::now(),
                    reply: tx,
                };
                let done = submit(s, job, rx).await?;
                let o = &done.out;
                let mut m = vec![("type", Value::from(kind)), ("id", id.clone())];
                if kind == "infer" {
                    let cfg = &s.rules.shape;
                    m.push(("actions", protocol::f32s(&o.values)));
                    m.push((
                        "shape",
                        protocol::shape(&[
                            o.n_obs,
                            o.n_samples,
                            cfg.act_window_size,
                            cfg.action_dim,
                        ]),
                    ));
                    if let Some(lp) = &o.log_prob {
                        m.push(("log_prob", protocol::f32s(lp)));
                    }
                    m.push(("timing_ms", timing(t0, &done)));
                    m.push(("batched_with", Value::from(done.batched_with as u64)));
                } else {
                    m.push((
                        "log_prob",
                        protocol::f32s(o.log_prob.as_deref().unwrap_or_default()),
                    ));
                    m.push(("shape", protocol::shape(&[o.n_obs, o.n_samples])));
                    m.push(("timing_ms", timing(t0, &done)));
                }
                Ok(protocol::encode(m))
            }
        }
    }
    .await;
    result.unwrap_or_else(|e| protocol::error(id, &e))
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
                   "max_rows": s.rules.limits.max_rows, "max_result_bytes": s.rules.limits.max_result_bytes},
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
                _ => continue,
            };
            m.push((key, v));
        }
    }
    protocol::encode(m)
}

fn timing(t0: Instant, d: &worker::Done) -> Value {
    Value::Map(vec![
        (
            Value::from("server"),
            Value::F64(t0.elapsed().as_secs_f64() * 1e3),
        ),
        (Value::from("compute"), Value::F64(d.compute_ms)),
        (Value::from("queue"), Value::F64(d.queue_ms)),
    ])
}
