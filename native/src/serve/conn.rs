//! One WebSocket connection: frames are parsed and prepared (validated, encoded, noise drawn from the
//! connection's own stream) in arrival order, up to `--max-in-flight` of them are at the model thread
//! at once, and replies go back in request order. An idle connection is closed; a protocol violation
//! closes it with 1002, an oversized frame with 1009, an exhausted partial-frame budget with 1013.
//!
//! What a request may cost others is bounded before it is decoded or run:
//! - **memory**: a complete frame is charged to the server's budget (net.rs) with what decoding it
//!   will allocate (`protocol::decoded_size`) before it is decoded, then with what its prepared inputs,
//!   result and encoded reply will hold before it is prepared; the charge is given back once its
//!   reply is written. A request that does not fit gets an error reply naming the budget (the
//!   executor's working memory for the largest call is held in it from start-up: mod.rs);
//! - **time**: a request predicted to run past `--max-compute-ms` on its own is refused naming its
//!   predicted time; a request only fails for the compute limit if the model thread is stuck;
//! - **cancelled work**: when the peer goes (close, end of stream, error), its queued requests are
//!   dropped unrun (the model thread skips jobs whose reply channel is closed).

use super::protocol::{self, Floats, Frame, Parsed};
use super::shared::{self, Shared, MAX_ID_BYTES};
use super::{net, openpi, worker};
use axum::extract::ws::{CloseFrame, Message, WebSocket};
use futures_util::stream::FuturesOrdered;
use futures_util::{SinkExt, StreamExt};
use nina_runtime::policy::Work;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rmpv::Value;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::oneshot;

/// Which protocol a connection speaks: nina's own (`/ws`) or openpi's (`/`, openpi.rs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dialect {
    Native,
    Openpi,
}

/// A reply: a binary frame, or (openpi's errors) a text frame.
pub enum Out {
    Bin(Vec<u8>),
    Text(String),
}

impl Out {
    fn message(self) -> Message {
        match self {
            Out::Bin(b) => Message::Binary(b.into()),
            Out::Text(t) => Message::Text(t.into()),
        }
    }
}

/// A reply and the budget it holds until it is written.
type Reply = Pin<Box<dyn Future<Output = (Out, Option<net::Charge>)> + Send>>;

/// How the reply to a request is written.
#[derive(Clone, Copy)]
enum Form {
    Native(Floats),
    Openpi(openpi::Shape),
}

impl Form {
    fn error(self, id: Value, msg: &str) -> Out {
        match self {
            Form::Native(_) => Out::Bin(protocol::error(id, msg)),
            Form::Openpi(_) => Out::Text(msg.to_string()),
        }
    }
}

/// Connection ids for the model thread's turns.
static NEXT_CONN: AtomicU64 = AtomicU64::new(1);

/// Frames larger than this are decoded on a blocking thread, so the async threads keep answering.
const LARGE_FRAME: usize = 64 << 10;

pub async fn run(socket: WebSocket, s: Arc<Shared>, conn: net::Conn, dialect: Dialect) {
    let id = NEXT_CONN.fetch_add(1, Ordering::Relaxed);
    let (mut tx, mut rx) = socket.split();
    if dialect == Dialect::Openpi {
        // openpi's client reads the server's metadata before anything else.
        let meta = Message::Binary(shared::openpi_metadata(&s).into());
        if !matches!(
            tokio::time::timeout(SEND_TIMEOUT, tx.send(meta)).await,
            Ok(Ok(()))
        ) {
            return;
        }
    }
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
            Some((reply, charge)) = inflight.next(), if !inflight.is_empty() => {
                s.served.fetch_add(1, Ordering::Relaxed);
                // A peer that stops reading is dropped once its replies cannot go out; until then it
                // is not read from (slowed), and what its replies hold stays charged to it.
                let sent = tokio::time::timeout(SEND_TIMEOUT, tx.send(reply.message())).await;
                drop(charge);
                if !matches!(sent, Ok(Ok(()))) {
                    return;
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
                    // The peer has gone: what it queued is dropped unrun (cancelled work).
                    Ok(None) => return,
                    Ok(Some(m)) => m,
                };
                match msg {
                    Ok(Message::Binary(b)) => {
                        conn.share.release();
                        let t0 = Instant::now();
                        let reply = if b.len() > LARGE_FRAME {
                            let (s2, share) = (s.clone(), conn.share.clone());
                            let r = rng.clone();
                            let done = tokio::task::spawn_blocking(move || {
                                let mut r = r;
                                let reply = accept(&s2, &share, id, dialect, &b, &mut r, t0);
                                (reply, r)
                            })
                            .await;
                            match done {
                                Ok((reply, r)) => {
                                    rng = r;
                                    reply
                                }
                                Err(_) => ready(Out::Bin(protocol::error(Value::Nil, "preparing the request failed"))),
                            }
                        } else {
                            accept(&s, &conn.share, id, dialect, &b, &mut rng, t0)
                        };
                        inflight.push_back(reply);
                    }
                    Ok(Message::Text(_)) => {
                        conn.share.release();
                        let why = "text frames are not accepted: send msgpack in binary frames";
                        inflight.push_back(ready(match dialect {
                            Dialect::Native => Out::Bin(protocol::error(Value::Nil, why)),
                            Dialect::Openpi => Out::Text(why.to_string()),
                        }))
                    }
                    Ok(Message::Ping(p)) | Ok(Message::Pong(p)) => conn.share.release_control(p.len()),
                    Ok(Message::Close(_)) => return,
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
}

/// Values a request makes the server draw or send: past this much, its CPU work runs on a blocking
/// thread so the async threads keep answering everyone else.
const LARGE: usize = 1 << 16;

fn ready(out: Out) -> Reply {
    Box::pin(std::future::ready((out, None)))
}

/// Charges, decodes, checks and prepares one complete frame (in arrival order, so the connection's
/// noise stream is drawn in order) and returns the future of its reply.
fn accept(
    s: &Arc<Shared>,
    share: &net::Share,
    conn: u64,
    dialect: Dialect,
    bytes: &[u8],
    rng: &mut ChaCha8Rng,
    t0: Instant,
) -> Reply {
    let first = match dialect {
        Dialect::Native => Form::Native(s.opts.floats),
        Dialect::Openpi => Form::Openpi(openpi::Shape {
            batched: false,
            samples: false,
        }),
    };
    // What decoding will allocate, counted without allocating; charged before decoding.
    let decoded = match protocol::decoded_size(bytes) {
        Ok(n) => n,
        Err(e) => return ready(first.error(Value::Nil, &e)),
    };
    let mut charge = match share.charge(bytes.len().saturating_add(decoded)) {
        Ok(c) => c,
        Err(e) => return ready(first.error(Value::Nil, &e)),
    };
    let (id, form, frame) = match dialect {
        Dialect::Native => {
            let Parsed { id, floats, frame } =
                protocol::parse(bytes, s.rules.limits.max_obs, s.opts.floats);
            (id, Form::Native(floats), frame)
        }
        Dialect::Openpi => {
            let p = openpi::parse(bytes, &s.openpi_keys, s.rules.encoder.is_some());
            if let (Some(seed), Ok(_)) = (p.reset_first, &p.frame) {
                *rng = ChaCha8Rng::seed_from_u64(seed);
            }
            (Value::Nil, Form::Openpi(p.shape), p.frame)
        }
    };
    if protocol::encoded_len(&id) > MAX_ID_BYTES {
        return ready(form.error(
            Value::Nil,
            &format!(
                "field `id`: at most {MAX_ID_BYTES} bytes (encoded) are echoed; send a shorter id"
            ),
        ));
    }
    let fail = |id: Value, e: &str| ready(form.error(id, e));
    match frame {
        Err(e) => fail(id, &e),
        Ok(Frame::Metadata) => ready(Out::Bin(shared::metadata(s, &id))),
        Ok(Frame::Reset { seed }) => {
            *rng = ChaCha8Rng::seed_from_u64(seed);
            ready(Out::Bin(protocol::encode(vec![
                ("type", Value::from("reset")),
                ("id", id),
                ("ok", Value::Boolean(true)),
            ])))
        }
        Ok(Frame::Work(req)) => {
            // A stuck model thread: refuse at once rather than queue behind it.
            if let Some(b) = s.state.busy_for().filter(|b| *b > s.opts.max_compute) {
                return fail(id, &stuck(s, b));
            }
            let f = s.rules.flat_dim();
            let n = req.names;
            // The limits first (they name the field), then the predicted time, then the memory.
            let rows = match s.rules.sample_count(&req).and_then(|n_samples| {
                s.rules
                    .limits
                    .check(req.n_obs, n_samples, f, n.batch, n.samples)
            }) {
                Ok(r) => r,
                Err(e) => return fail(id, &e.to_string()),
            };
            if s.slice_ms == 0.0 && rows > s.max_call_rows {
                return fail(
                    id,
                    &format!(
                        "this request ({rows} chunks) would run as one call whose working memory passes a quarter of the memory budget (calls of at most {} chunks fit; --max-memory-bytes); ask for fewer chunks per request, or serve with --slice-ms above 0 to run it in slices",
                        s.max_call_rows
                    ),
                );
            }
            let units = worker::Cost::units(req.n_obs, rows);
            let predicted = s.cost.predict_ms(units);
            let limit_ms = s.opts.max_compute.as_secs_f64() * 1e3;
            if predicted > limit_ms {
                return fail(
                    id,
                    &format!(
                        "this request ({rows} chunks for {} observations) is predicted to take {predicted:.0} ms (at {:.2} us a chunk, measured on this server), past the compute limit of {} ms (--max-compute-ms); ask for fewer chunks per request",
                        req.n_obs,
                        s.cost.per_unit_us(),
                        s.opts.max_compute.as_millis()
                    ),
                );
            }
            if let Err(e) = charge.resize(held_bytes(s, &req, rows)) {
                return fail(id, &e);
            }
            let infer = matches!(req.work, Work::Sample { .. });
            let big = rows.saturating_mul(f) > LARGE;
            // Every rule and limit, before any work: the policy layer's.
            let prepared = if big && tokio::runtime::Handle::try_current().is_ok() {
                // Drawing noise for a large request is CPU work: off the async threads.
                tokio::task::block_in_place(|| s.rules.prepare(req, rng))
            } else {
                s.rules.prepare(req, rng)
            };
            let prepared = match prepared {
                Ok(p) => p.into_owned(),
                Err(e) => return fail(id, &e.to_string()),
            };
            let s = s.clone();
            Box::pin(async move {
                let (tx, rx) = oneshot::channel();
                let job = worker::Job {
                    prepared,
                    units,
                    enqueued: Instant::now(),
                    reply: tx,
                };
                let out = match submit(&s, conn, job, rx).await {
                    Ok(done) if done.out.values.len() > LARGE => {
                        let s2 = s.clone();
                        let id2 = id.clone();
                        tokio::task::spawn_blocking(move || reply(&s2, id2, form, infer, t0, &done))
                            .await
                            .unwrap_or_else(|_| form.error(id, "encoding the reply failed"))
                    }
                    Ok(done) => reply(&s, id, form, infer, t0, &done),
                    Err(e) => form.error(id, &e),
                };
                (out, Some(charge))
            })
        }
    }
}

/// What a request of `rows` chunks holds from its preparation until its reply is written: its h and
/// inputs (twice: the connection's copy and the batch's merged copy), and its result four times (the
/// executor's, the split part, the finished output, the encoded reply), each at 4 bytes a value.
fn held_bytes(s: &Shared, req: &nina_runtime::policy::Request<'_>, rows: usize) -> usize {
    let f = s.rules.flat_dim();
    let h = req.n_obs.saturating_mul(s.rules.shape.vlm_dim);
    let input = rows.saturating_mul(f);
    let result = rows.saturating_mul(f.saturating_add(1));
    h.saturating_add(input)
        .saturating_mul(2)
        .saturating_add(result.saturating_mul(4))
        .saturating_mul(4)
        .saturating_add(1024)
}

fn stuck(s: &Shared, b: Duration) -> String {
    format!(
        "the model thread has been busy on one call for {:.1} s, past the compute limit of {} ms (--max-compute-ms); /health reports it",
        b.as_secs_f64(),
        s.opts.max_compute.as_millis()
    )
}

/// Queues a job in this connection's turn and waits for it. The wait has no deadline of its own (a
/// request waits its turn, however busy others keep the server): it fails only when the model thread
/// has been on one call past the compute limit, or has stopped.
async fn submit(
    s: &Shared,
    conn: u64,
    job: worker::Job,
    mut rx: oneshot::Receiver<Result<worker::Done, String>>,
) -> Result<worker::Done, String> {
    if !s.queue.push(conn, job) {
        return Err("the model thread has stopped".to_string());
    }
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    loop {
        tokio::select! {
            r = &mut rx => {
                return r.map_err(|_| "the model thread dropped the request".to_string())?;
            }
            _ = tick.tick() => {
                if let Some(b) = s.state.busy_for().filter(|b| *b > s.opts.max_compute) {
                    return Err(format!(
                        "the request did not finish within the compute limit of {} ms (--max-compute-ms): {}",
                        s.opts.max_compute.as_millis(),
                        stuck(s, b)
                    ));
                }
                if !s.state.alive() {
                    return Err("the model thread has stopped".to_string());
                }
            }
        }
    }
}

fn reply(s: &Shared, id: Value, form: Form, infer: bool, t0: Instant, done: &worker::Done) -> Out {
    let o = &done.out;
    let cfg = &s.rules.shape;
    let floats = match form {
        Form::Native(f) => f,
        Form::Openpi(shape) => return Out::Bin(openpi_reply(s, shape, t0, done)),
    };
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
    Out::Bin(protocol::encode(m))
}

/// openpi's reply: `actions` shaped as the observation and `num_samples` asked, `log_prob`,
/// `server_timing` (openpi's name, in ms) and the backend.
fn openpi_reply(s: &Shared, shape: openpi::Shape, t0: Instant, done: &worker::Done) -> Vec<u8> {
    let o = &done.out;
    let cfg = &s.rules.shape;
    let mut lead = Vec::new();
    if shape.batched {
        lead.push(o.n_obs);
    }
    if shape.samples {
        lead.push(o.n_samples);
    }
    let mut dims = lead.clone();
    dims.extend([cfg.act_window_size, cfg.action_dim]);
    let mut m = vec![("actions", openpi::ndarray_f32(&o.values, &dims))];
    if let Some(lp) = &o.log_prob {
        m.push((
            "log_prob",
            if lead.is_empty() {
                Value::F64(lp.first().copied().unwrap_or(f32::NAN) as f64)
            } else {
                openpi::ndarray_f32(lp, &lead)
            },
        ));
    }
    let ms = |x: f64| Value::F64(x);
    m.push((
        "server_timing",
        Value::Map(vec![
            (Value::from("infer_ms"), ms(done.compute_ms)),
            (Value::from("queue_ms"), ms(done.queue_ms)),
            (
                Value::from("server_ms"),
                ms(t0.elapsed().as_secs_f64() * 1e3),
            ),
        ]),
    ));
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
