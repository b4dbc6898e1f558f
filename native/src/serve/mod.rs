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
use nina_runtime::baseline::BaselineFile;
use nina_runtime::encoder::ObsEncoder;
use nina_runtime::exec::check_io;
use nina_runtime::policy::gaussian_noise;
use nina_runtime::FlowConfig;
use protocol::{Input, Request};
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
    /// Microseconds to wait for more requests after the first of a batch (0: only what is queued).
    #[arg(long, default_value_t = 0)]
    batch_window_us: u64,
}

/// What the server tells clients about the model it serves (a NinA flow or a trained baseline).
struct Served {
    /// `nina`, `flower` or `mse`.
    kind: &'static str,
    config: FlowConfig,
    encoder: Option<ObsEncoder>,
    params: usize,
    format: String,
    action_stats: Option<serde_json::Value>,
    model_card: Option<serde_json::Value>,
}

/// Loads `--model` (a NinA model, a preset, or a baseline written by nina-train) and its executor.
fn load(a: &Args) -> Result<(Served, Box<dyn nina_runtime::Executor>)> {
    let path = std::path::Path::new(&a.model);
    if path.is_file() {
        if let Some(b) =
            BaselineFile::open(path).with_context(|| format!("loading model {}", a.model))?
        {
            let exec = b
                .executor(&a.backend, a.adapter.as_deref())
                .with_context(|| {
                    format!(
                        "starting backend {} for the {} policy",
                        a.backend,
                        b.kind.as_str()
                    )
                })?;
            let served = Served {
                kind: b.kind.as_str(),
                config: b.shape.clone(),
                params: b.head_params(),
                format: "nina/1".into(),
                encoder: b.encoder,
                action_stats: b.action_stats,
                model_card: b.model_card,
            };
            return Ok((served, exec));
        }
    }
    let model = crate::load::model(&a.model, a.config.as_deref(), 0)?;
    let exec = crate::load::executor(&model, &a.backend, a.adapter.as_deref())?;
    let served = Served {
        kind: "nina",
        params: model.param_counts().0,
        format: model.meta.format.as_str().to_string(),
        config: model.config.clone(),
        action_stats: model.meta.action_stats.clone(),
        model_card: model.meta.model_card.clone(),
        encoder: model.encoder,
    };
    Ok((served, exec))
}

struct Shared {
    model: Served,
    name: String,
    backend: String,
    adapter: Option<String>,
    jobs: mpsc::Sender<worker::Job>,
    max_frame: usize,
    started: Instant,
    served: AtomicU64,
}

pub fn run(a: Args) -> Result<()> {
    let (model, exec) = load(&a)?;
    let info = exec.info().clone();
    let (tx, rx) = mpsc::channel(1024);
    let opt = worker::Options {
        max_batch: a.max_batch.max(1),
        window: Duration::from_micros(a.batch_window_us),
    };
    let worker = std::thread::Builder::new()
        .name("nina-model".into())
        .spawn(move || worker::run(exec, rx, opt))
        .context("starting the model thread")?;
    let shared = Arc::new(Shared {
        name: a.model.clone(),
        backend: info.to_string(),
        adapter: info.adapter.as_ref().map(|x| x.to_string()),
        model,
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
        "kind": s.model.kind,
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
                let (id, req) = protocol::parse(&b);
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

/// h for the request's observations, from the embedding or through the model's encoder.
fn embeddings(s: &Shared, input: Input, batch: usize) -> Result<Vec<f32>, String> {
    match input {
        Input::H(h) => Ok(h),
        Input::Obs { states, tasks } => {
            let enc = s
                .model
                .encoder
                .as_ref()
                .ok_or("this model has no observation encoder: send `h` instead of `obs`")?;
            if states.len() != batch * enc.config.state_dim {
                return Err(format!(
                    "input `obs`: expected {batch} x {} values, got {}",
                    enc.config.state_dim,
                    states.len()
                ));
            }
            enc.encode(&states, &tasks).map_err(|e| e.to_string())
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

async fn handle(s: &Shared, id: Value, req: Request, rng: &mut ChaCha8Rng, t0: Instant) -> Vec<u8> {
    let cfg = &s.model.config;
    let chunk = [cfg.act_window_size, cfg.action_dim];
    let result: Result<Vec<u8>, String> = async {
        match req {
            Request::Metadata => {
                let meta = serde_json::json!({
                    "config": cfg,
                    "backend": s.backend,
                    "adapter": s.adapter,
                    "model": {"name": s.name, "kind": s.model.kind, "params": s.model.params, "format": s.model.format},
                    "encoder": s.model.encoder.as_ref().map(|e| &e.config),
                    "action_stats": s.model.action_stats,
                    "model_card": s.model.model_card,
                    "max_frame_bytes": s.max_frame,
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
                            _ => continue,
                        };
                        m.push((key, v));
                    }
                }
                Ok(protocol::encode(m))
            }
            Request::Reset { seed } => {
                *rng = ChaCha8Rng::seed_from_u64(seed);
                Ok(protocol::encode(vec![("type", Value::from("reset")), ("id", id.clone()), ("ok", Value::Boolean(true))]))
            }
            Request::Infer { input, batch, num_samples, temperature, seed, noise, return_log_prob, clamp } => {
                if return_log_prob && s.model.kind != "nina" {
                    return Err(format!("field `return_log_prob`: a `{}` policy has no exact log-likelihood (only NinA flows do)", s.model.kind));
                }
                let h = embeddings(s, input, batch)?;
                let rows = batch * num_samples;
                let z = match noise {
                    Some(z) => z,
                    None => {
                        if !(temperature.is_finite() && temperature >= 0.0) {
                            return Err(format!("field `temperature`: must be finite and non-negative, got {temperature}"));
                        }
                        let mut z = vec![0.0; rows * cfg.flat_dim()];
                        match seed {
                            Some(sd) => gaussian_noise(&mut ChaCha8Rng::seed_from_u64(sd), &mut z, temperature),
                            None => gaussian_noise(rng, &mut z, temperature),
                        }
                        z
                    }
                };
                check_io(cfg, &h, batch, "noise", &z, num_samples).map_err(|e| e.to_string())?;
                let (tx, rx) = oneshot::channel();
                let job = worker::Job { h, n_obs: batch, n_samples: num_samples, work: worker::Work::Inverse { z, clamp }, enqueued: Instant::now(), reply: tx };
                let done = submit(s, job, rx).await?;
                let mut m = vec![
                    ("type", Value::from("infer")),
                    ("id", id.clone()),
                    ("actions", protocol::f32s(&done.data)),
                    ("shape", protocol::shape(&[batch, num_samples, chunk[0], chunk[1]])),
                ];
                if return_log_prob {
                    m.push(("log_prob", protocol::f32s(&done.log_prob)));
                }
                m.push(("timing_ms", timing(t0, &done)));
                m.push(("batched_with", Value::from(done.batched_with as u64)));
                Ok(protocol::encode(m))
            }
            Request::LogProb { input, batch, num_samples, actions } => {
                let h = embeddings(s, input, batch)?;
                check_io(cfg, &h, batch, "actions", &actions, num_samples).map_err(|e| e.to_string())?;
                let (tx, rx) = oneshot::channel();
                let job = worker::Job { h, n_obs: batch, n_samples: num_samples, work: worker::Work::Forward { x: actions }, enqueued: Instant::now(), reply: tx };
                let done = submit(s, job, rx).await?;
                Ok(protocol::encode(vec![
                    ("type", Value::from("log_prob")),
                    ("id", id.clone()),
                    ("log_prob", protocol::f32s(&done.log_prob)),
                    ("shape", protocol::shape(&[batch, num_samples])),
                    ("timing_ms", timing(t0, &done)),
                ]))
            }
        }
    }
    .await;
    result.unwrap_or_else(|e| protocol::error(id, &e))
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
