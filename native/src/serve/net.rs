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

/// Bytes read from peers but not yet part of a finished message, over all connections.
pub struct Budget {
    pub limit: usize,
    held: AtomicUsize,
}

impl Budget {
    pub fn new(limit: usize) -> Arc<Self> {
        Arc::new(Budget {
            limit,
            held: AtomicUsize::new(0),
        })
    }

    pub fn held(&self) -> usize {
        self.held.load(Ordering::Relaxed)
    }
}

/// One connection's share of the budget: what it has read since its last complete message.
#[derive(Clone)]
pub struct Share {
    budget: Arc<Budget>,
    mine: Arc<AtomicUsize>,
}

impl Share {
    /// A message completed: what it held is released.
    pub fn release(&self) {
        let n = self.mine.swap(0, Ordering::Relaxed);
        self.budget.held.fetch_sub(n, Ordering::Relaxed);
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
            let total = s.budget.held.fetch_add(n, Ordering::Relaxed) + n;
            if total > s.budget.limit {
                return Poll::Ready(Err(io::Error::other(format!(
                    "server busy: partially received frames hold {total} bytes, over the budget of {} (--max-pending-bytes)",
                    s.budget.limit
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
        let share = Share {
            budget: limits.budget.clone(),
            mine: Arc::new(AtomicUsize::new(0)),
        };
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
