//! One WebSocket connection: frames are parsed and prepared (validated, encoded, noise drawn from the
//! connection's own stream) in arrival order, up to `--max-in-flight` of them are at the model thread
//! at once, and replies go back in request order. An idle connection is closed; a protocol violation
//! closes it with 1002, an oversized frame with 1009, an exhausted partial-frame budget with 1013.

use super::protocol::{self, Floats, Frame};
use super::{net, worker, Shared};
use axum::extract::ws::{CloseFrame, Message, WebSocket};
use futures_util::stream::FuturesOrdered;
use futures_util::{SinkExt, StreamExt};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rmpv::Value;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::oneshot;

type Reply = Pin<Box<dyn Future<Output = Vec<u8>> + Send>>;

pub async fn run(socket: WebSocket, s: Arc<Shared>, conn: net::Conn) {
    let (mut tx, mut rx) = socket.split();
    // The connection's own noise stream; `reset` restarts it.
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut inflight: FuturesOrdered<Reply> = FuturesOrdered::new();
    let idle = s.opts.idle;
    let close = |code: u16, reason: String| {
        Message::Close(Some(CloseFrame {
            code,
            reason: reason.chars().take(120).collect::<String>().into(),
        }))
    };
    loop {
        tokio::select! {
            biased;
            Some(reply) = inflight.next(), if !inflight.is_empty() => {
                s.served.fetch_add(1, Ordering::Relaxed);
                // A peer that stops reading is dropped once its replies cannot go out.
                match tokio::time::timeout(SEND_TIMEOUT, tx.send(Message::Binary(reply.into()))).await {
                    Ok(Ok(())) => {}
                    _ => return,
                }
            }
            msg = tokio::time::timeout(idle, rx.next()), if inflight.len() < s.opts.max_in_flight => {
                let msg = match msg {
                    Err(_) if inflight.is_empty() => {
                        let why = format!("idle for {} s (--idle-timeout)", idle.as_secs());
                        let _ = tx.send(close(1000, why)).await;
                        return;
                    }
                    Err(_) => continue,
                    Ok(None) => break,
                    Ok(Some(m)) => m,
                };
                conn.share.release();
                match msg {
                    Ok(Message::Binary(b)) => {
                        let t0 = Instant::now();
                        let p = protocol::parse(&b, s.rules.limits.max_obs, s.opts.floats);
                        drop(b);
                        let reply = match p.frame {
                            Ok(Frame::Work(req)) if large(&s, &req) => {
                                // Drawing noise for a large request is CPU work: off the async
                                // threads, still in arrival order (this loop waits for it).
                                let (s2, id, floats) = (s.clone(), p.id, p.floats);
                                let mut r = rng.clone();
                                let done = tokio::task::spawn_blocking(move || {
                                    let reply = handle(&s2, id, floats, Frame::Work(req), &mut r, t0);
                                    (reply, r)
                                })
                                .await;
                                match done {
                                    Ok((reply, r)) => {
                                        rng = r;
                                        reply
                                    }
                                    Err(_) => ready(protocol::error(Value::Nil, "preparing the request failed")),
                                }
                            }
                            Ok(f) => handle(&s, p.id, p.floats, f, &mut rng, t0),
                            Err(e) => ready(protocol::error(p.id, &e)),
                        };
                        inflight.push_back(reply);
                    }
                    Ok(Message::Text(_)) => inflight.push_back(ready(protocol::error(
                        Value::Nil,
                        "text frames are not accepted: send msgpack in binary frames",
                    ))),
                    Ok(Message::Close(_)) => break,
                    Ok(_) => {}
                    Err(e) => {
                        let text = format!("{e}");
                        let code = if text.contains("server busy") {
                            1013
                        } else if text.contains("too long") || text.contains("Space limit") {
                            1009
                        } else {
                            1002
                        };
                        let _ = tx.send(close(code, text)).await;
                        return;
                    }
                }
            }
        }
    }
    // The peer closed: finish what it asked for (it may still read), then end.
    while let Some(reply) = inflight.next().await {
        if tx.send(Message::Binary(reply.into())).await.is_err() {
            return;
        }
    }
}

/// Values a request makes the server draw or send: past this much, its CPU work runs on a blocking
/// thread so the async threads keep answering everyone else.
const LARGE: usize = 1 << 16;

fn large(s: &Shared, req: &nina_runtime::policy::Request<'_>) -> bool {
    req.n_obs
        .saturating_mul(req.n_samples)
        .saturating_mul(s.rules.flat_dim())
        > LARGE
}

fn ready(bytes: Vec<u8>) -> Reply {
    Box::pin(std::future::ready(bytes))
}

/// Prepares one request now (in arrival order, so the connection's noise stream is drawn in order)
/// and returns the future of its reply.
fn handle(
    s: &Arc<Shared>,
    id: Value,
    floats: Floats,
    frame: Frame,
    rng: &mut ChaCha8Rng,
    t0: Instant,
) -> Reply {
    match frame {
        Frame::Metadata => ready(super::metadata(s, &id)),
        Frame::Reset { seed } => {
            *rng = ChaCha8Rng::seed_from_u64(seed);
            ready(protocol::encode(vec![
                ("type", Value::from("reset")),
                ("id", id),
                ("ok", Value::Boolean(true)),
            ]))
        }
        Frame::Work(req) => {
            let infer = matches!(req.work, nina_runtime::policy::Work::Sample { .. });
            // A stuck model thread: refuse at once rather than queue behind it.
            if let Some(b) = s.state.busy_for().filter(|b| *b > s.opts.max_compute) {
                return ready(protocol::error(
                    id,
                    &format!(
                        "the model thread has been busy on one call for {:.1} s, past the compute limit of {} ms (--max-compute-ms); /health reports it",
                        b.as_secs_f64(),
                        s.opts.max_compute.as_millis()
                    ),
                ));
            }
            // Every rule and limit, before any work: the policy layer's.
            let prepared = match s.rules.prepare(req, rng) {
                Ok(p) => p,
                Err(e) => return ready(protocol::error(id, &e.to_string())),
            };
            let s = s.clone();
            Box::pin(async move {
                let (tx, rx) = oneshot::channel();
                let job = worker::Job {
                    prepared,
                    enqueued: Instant::now(),
                    reply: tx,
                };
                match submit(&s, job, rx).await {
                    Ok(done) if done.out.values.len() > LARGE => {
                        let s2 = s.clone();
                        let id2 = id.clone();
                        tokio::task::spawn_blocking(move || {
                            reply(&s2, id2, floats, infer, t0, &done)
                        })
                        .await
                        .unwrap_or_else(|_| protocol::error(id, "encoding the reply failed"))
                    }
                    Ok(done) => reply(&s, id, floats, infer, t0, &done),
                    Err(e) => protocol::error(id, &e),
                }
            })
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
    let limit = s.opts.max_compute;
    match tokio::time::timeout(limit, rx).await {
        Ok(r) => r.map_err(|_| "the model thread dropped the request".to_string())?,
        Err(_) => Err(format!(
            "the request did not finish within the compute limit of {} ms (--max-compute-ms){}",
            limit.as_millis(),
            match s.state.busy_for() {
                Some(b) => format!(
                    "; the model thread has been on its current call for {:.1} s",
                    b.as_secs_f64()
                ),
                None => String::new(),
            }
        )),
    }
}

fn reply(
    s: &Shared,
    id: Value,
    floats: Floats,
    infer: bool,
    t0: Instant,
    done: &worker::Done,
) -> Vec<u8> {
    let o = &done.out;
    let cfg = &s.rules.shape;
    let kind = if infer { "infer" } else { "log_prob" };
    let mut m = vec![("type", Value::from(kind)), ("id", id)];
    if infer {
        m.push(("actions", protocol::f32s(&o.values, floats)));
        m.push((
            "shape",
            protocol::shape(&[o.n_obs, o.n_samples, cfg.act_window_size, cfg.action_dim]),
        ));
        if let Some(lp) = &o.log_prob {
            m.push(("log_prob", protocol::f32s(lp, floats)));
        }
        m.push(("batched_with", Value::from(done.batched_with as u64)));
    } else {
        let lp = o.log_prob.as_deref().unwrap_or_default();
        m.push(("log_prob", protocol::f32s(lp, floats)));
        m.push(("shape", protocol::shape(&[o.n_obs, o.n_samples])));
    }
    m.push(("timing_ms", timing(t0, done)));
    m.push(("backend", Value::from(o.backend.to_string())));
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

/// The WebSocket's own time limit for sends, so a peer that stops reading cannot hold replies.
pub const SEND_TIMEOUT: Duration = Duration::from_secs(30);
