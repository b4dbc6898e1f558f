//! The server's own accept loop under axum, so that hostile or idle peers cannot exhaust it:
//!
//! - a connection limit counted at TCP accept (idle sockets included); past it a connection is served
//!   by an overflow path that answers `/health` (so monitoring sees the server even when idle peers
//!   fill every slot) and a `503` naming the limit for anything else, with a one-second handshake;
//!   past a second, smaller allowance a connection gets a bare `503` and is closed at once;
//! - a handshake timeout: a peer that does not finish its HTTP request in time is dropped;
//! - a global budget for bytes held in partially received frames, shared by every connection: a
//!   read that would take the total past it fails that connection (it is closed with 1008), so many
//!   half-sent maximum-size frames cannot add up to connections x frame limit.

use axum::Router;
use hyper::server::conn::http1;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// The server's one memory budget, shared by every connection: bytes read from peers but not yet
/// part of a finished message (`pending`, with its own sub-limit), and everything a request makes the
/// server hold from the moment its frame is complete until its reply is written (the frame, its
/// decoded form, the prepared inputs, the result and the encoded reply; see `Charge`).
///
/// A small part (`RESERVE`) is kept for small requests from connections that hold little, so that
/// peers filling the budget with large work cannot make a well-behaved client's small request fail.
pub struct Budget {
    /// Bytes all requests and partial frames together may hold (`--max-memory-bytes`).
    pub limit: usize,
    /// Bytes partial frames may hold (`--max-pending-bytes`), within `limit`.
    pub pending_limit: usize,
    /// Bytes one connection's requests may hold (a quarter of `limit`).
    pub per_connection: usize,
    held: AtomicUsize,
    pending: AtomicUsize,
    /// Requests refused for the budget, for `/health`.
    pub refused: AtomicUsize,
    /// Bytes held for the executor's working memory from start-up on (`with_working`).
    pub working: usize,
}

/// A request at most this large may use the reserve.
pub const SMALL: usize = 256 << 10;
/// What one connection may hold in the reserve.
pub const SMALL_PER_CONNECTION: usize = 4 * SMALL;

impl Budget {
    pub fn new(limit: usize, pending_limit: usize) -> Arc<Self> {
        Arc::new(Budget {
            limit,
            pending_limit: pending_limit.min(limit),
            per_connection: (limit / 4).max(SMALL),
            held: AtomicUsize::new(0),
            pending: AtomicUsize::new(0),
            refused: AtomicUsize::new(0),
            working: 0,
        })
    }

    /// A budget of `limit` bytes of which `working` are held from the start, for good: the
    /// executor's working memory for the largest call the model thread makes (its buffers grow to
    /// that and are kept), so requests share what is left. Fails, naming the flag, when that
    /// leaves less than half the budget.
    pub fn with_working(
        limit: usize,
        pending_limit: usize,
        working: usize,
    ) -> Result<Arc<Self>, String> {
        if working > limit / 2 {
            return Err(format!(
                "the executor's working memory for one call ({working} bytes) would take more than half of the memory budget of {limit} bytes (--max-memory-bytes); raise --max-memory-bytes"
            ));
        }
        let mut b = Budget::new(limit, pending_limit);
        let m = Arc::get_mut(&mut b).expect("a new budget has one owner");
        m.working = working;
        *m.held.get_mut() = working;
        Ok(b)
    }

    /// The reserve for small requests, on top of `limit`.
    pub fn reserve(&self) -> usize {
        (self.limit / 8).max(SMALL_PER_CONNECTION)
    }

    /// Bytes held now (requests and partial frames).
    pub fn held(&self) -> usize {
        self.held.load(Ordering::Relaxed)
    }

    /// Bytes held in partial frames now.
    pub fn pending(&self) -> usize {
        self.pending.load(Ordering::Relaxed)
    }

    /// Takes `n` bytes for a connection that holds `mine` already, or says why not.
    fn take(&self, n: usize, mine: usize) -> Result<(), String> {
        let fits_own = mine.saturating_add(n) <= self.per_connection;
        let mut cur = self.held.load(Ordering::Relaxed);
        loop {
            let next = cur.saturating_add(n);
            let ok = (fits_own && next <= self.limit)
                || (n <= SMALL
                    && mine.saturating_add(n) <= SMALL_PER_CONNECTION
                    && next <= self.limit + self.reserve());
            if !ok {
                self.refused.fetch_add(1, Ordering::Relaxed);
                return Err(if fits_own {
                    format!(
                        "server busy: this request needs {n} bytes and the server's memory budget of {} bytes (--max-memory-bytes) holds {cur}; retry later",
                        self.limit
                    )
                } else {
                    format!(
                        "this request needs {n} bytes and this connection already holds {mine}, past its share of {} bytes (a quarter of --max-memory-bytes); read the replies of earlier requests first",
                        self.per_connection
                    )
                });
            }
            match self
                .held
                .compare_exchange_weak(cur, next, Ordering::Relaxed, Ordering::Relaxed)
            {
                Ok(_) => return Ok(()),
                Err(c) => cur = c,
            }
        }
    }

    fn give(&self, n: usize) {
        self.held.fetch_sub(n, Ordering::Relaxed);
    }
}

/// One connection's share of the budget: what it has read since its last complete message, and
/// what its requests hold.
#[derive(Clone)]
pub struct Share {
    budget: Arc<Budget>,
    mine: Arc<AtomicUsize>,
    requests: Arc<AtomicUsize>,
}

impl Share {
    pub fn new(budget: Arc<Budget>) -> Self {
        Share {
            budget,
            mine: Arc::new(AtomicUsize::new(0)),
            requests: Arc::new(AtomicUsize::new(0)),
        }
    }

    /// A data message completed: what its frames held is released (the message itself is charged
    /// next, through `charge`).
    pub fn release(&self) {
        let n = self.mine.swap(0, Ordering::Relaxed);
        self.budget.pending.fetch_sub(n, Ordering::Relaxed);
        self.budget.give(n);
    }

    /// A control frame (ping, pong) of `payload` bytes arrived: only its own bytes are released, so
    /// the fragments of a message it interrupts stay counted.
    pub fn release_control(&self, payload: usize) {
        // A client frame's header: 2 bytes, 4 of mask; control payloads are at most 125 bytes.
        let frame = payload + 6;
        let n = self
            .mine
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |m| {
                Some(m - m.min(frame))
            })
            .map_or(0, |m| m.min(frame));
        self.budget.pending.fetch_sub(n, Ordering::Relaxed);
        self.budget.give(n);
    }

    /// Charges `n` bytes to this connection's requests; released when the `Charge` drops.
    pub fn charge(&self, n: usize) -> Result<Charge, String> {
        self.budget.take(n, self.requests.load(Ordering::Relaxed))?;
        self.requests.fetch_add(n, Ordering::Relaxed);
        Ok(Charge {
            share: self.clone(),
            n,
        })
    }
}

/// Bytes a request holds against the budget, given back when it drops (after its reply is written,
/// or when the request is refused or cancelled).
pub struct Charge {
    share: Share,
    n: usize,
}

impl Charge {
    /// Changes the charge to `n` bytes (more: only if the budget allows).
    pub fn resize(&mut self, n: usize) -> Result<(), String> {
        if n > self.n {
            let more = self.share.charge(n - self.n)?;
            self.n += more.n;
            std::mem::forget(more);
        } else {
            let less = self.n - n;
            self.share.requests.fetch_sub(less, Ordering::Relaxed);
            self.share.budget.give(less);
            self.n = n;
        }
        Ok(())
    }
}

impl Drop for Charge {
    fn drop(&mut self) {
        self.share.requests.fetch_sub(self.n, Ordering::Relaxed);
        self.share.budget.give(self.n);
    }
}

/// A TCP stream whose reads are charged to the budget.
pub struct Budgeted {
    inner: TcpStream,
    share: Share,
}

impl AsyncRead for Budgeted {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let before = buf.filled().len();
        let r = Pin::new(&mut self.inner).poll_read(cx, buf);
        let n = buf.filled().len() - before;
        if n > 0 {
            let s = &self.share;
            s.mine.fetch_add(n, Ordering::Relaxed);
            let pending = s.budget.pending.fetch_add(n, Ordering::Relaxed) + n;
            let total = s.budget.held.fetch_add(n, Ordering::Relaxed) + n;
            if pending > s.budget.pending_limit || total > s.budget.limit + s.budget.reserve() {
                return Poll::Ready(Err(io::Error::other(format!(
                    "server busy: partially received frames hold {pending} bytes (budget {}, --max-pending-bytes) and the server {total} (budget {}, --max-memory-bytes)",
                    s.budget.pending_limit, s.budget.limit
                ))));
            }
        }
        r
    }
}

impl Drop for Budgeted {
    /// No more reads: whatever this connection still held goes back to the budget.
    fn drop(&mut self) {
        self.share.release();
    }
}

impl AsyncWrite for Budgeted {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

/// What each request of a connection carries (as an axum extension): its budget share and its slot
/// under the connection limit, held until the WebSocket ends.
#[derive(Clone)]
pub struct Conn {
    pub share: Share,
    /// The connection's place under --max-connections: held, never read, freed when the last request
    /// of the connection (the WebSocket included) ends.
    #[allow(dead_code)]
    pub slot: Arc<OwnedSemaphorePermit>,
}

pub struct Limits {
    pub max_connections: usize,
    pub handshake: Duration,
    pub budget: Arc<Budget>,
}

/// Connections served past the limit at once (each only for /health or a 503, one second at most).
pub const OVERFLOW: usize = 64;

/// Counters for `/health`.
#[derive(Default)]
pub struct Counters {
    pub refused_connections: AtomicUsize,
}

/// Accepts until `shutdown` resolves.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    overflow_app: Router,
    limits: Limits,
    counters: Arc<Counters>,
    slots: Arc<Semaphore>,
    shutdown: impl std::future::Future<Output = ()>,
) {
    tokio::pin!(shutdown);
    let overflow = Arc::new(Semaphore::new(OVERFLOW));
    loop {
        let (stream, _) = tokio::select! {
            _ = &mut shutdown => return,
            r = listener.accept() => match r {
                Ok(s) => s,
                // Out of file descriptors or a reset during accept: wait a moment, keep serving.
                Err(_) => { tokio::time::sleep(Duration::from_millis(20)).await; continue }
            },
        };
        let _ = stream.set_nodelay(true);
        let Ok(slot) = slots.clone().try_acquire_owned() else {
            counters.refused_connections.fetch_add(1, Ordering::Relaxed);
            let n = limits.max_connections;
            match overflow.clone().try_acquire_owned() {
                Ok(permit) => {
                    let svc = TowerToHyperService::new(overflow_app.clone());
                    let handshake = limits.handshake.min(Duration::from_secs(1));
                    tokio::spawn(async move {
                        let _permit = permit;
                        let conn = http1::Builder::new()
                            .timer(TokioTimer::new())
                            .header_read_timeout(handshake)
                            .keep_alive(false)
                            .serve_connection(TokioIo::new(stream), svc);
                        let _ = tokio::time::timeout(Duration::from_secs(2), conn).await;
                    });
                }
                Err(_) => {
                    tokio::spawn(refuse(stream, n));
                }
            }
            continue;
        };
        let share = Share::new(limits.budget.clone());
        let conn = Conn {
            share: share.clone(),
            slot: Arc::new(slot),
        };
        let io = TokioIo::new(Budgeted {
            inner: stream,
            share,
        });
        let svc = TowerToHyperService::new(app.clone().layer(axum::Extension(conn)));
        let handshake = limits.handshake;
        tokio::spawn(async move {
            let _ = http1::Builder::new()
                .timer(TokioTimer::new())
                .header_read_timeout(handshake)
                .keep_alive(false)
                .serve_connection(io, svc)
                .with_upgrades()
                .await;
        });
    }
}

/// Past the connection limit: a plain `503` naming the limit, then close.
async fn refuse(mut s: TcpStream, limit: usize) {
    let body = format!(
        "too many connections: the server holds its limit of {limit} (--max-connections); retry later\n"
    );
    let resp = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: text/plain\r\ncontent-length: {}\r\nconnection: close\r\nretry-after: 1\r\n\r\n{body}",
        body.len()
    );
    let _ = tokio::time::timeout(Duration::from_secs(2), async {
        let _ = s.write_all(resp.as_bytes()).await;
        let _ = s.shutdown().await;
    })
    .await;
}
