//! Connection accounting: the connection limits (closing idle connections to make room for new
//! ones) and the server-wide bound on bytes read from clients and not yet answered.

use std::collections::{BTreeMap, HashMap};
use std::io;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{ready, Context, Poll};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::sync::Notify;

use crate::{ServerConfig, HEALTHZ_SLOTS};

/// Why a read was refused: the server-wide `max_buffered_bytes` would be exceeded. Carried
/// inside the `io::Error` the connection's read fails with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BufferFull {
    pub max: usize,
}

impl std::fmt::Display for BufferFull {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "server buffer limit reached: unanswered client data across connections would \
             exceed {} bytes (--max-buffered-bytes); try again later",
            self.max
        )
    }
}

impl std::error::Error for BufferFull {}

/// The `BufferFull` inside `e` (an error chain of hyper / tungstenite / io errors), if any.
pub fn buffer_full(e: &(dyn std::error::Error + 'static)) -> Option<BufferFull> {
    let mut src: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(s) = src {
        if let Some(b) = s.downcast_ref::<BufferFull>() {
            return Some(b.clone());
        }
        if let Some(b) = s
            .downcast_ref::<io::Error>()
            .and_then(|io| io.get_ref())
            .and_then(|inner| inner.downcast_ref::<BufferFull>())
        {
            return Some(b.clone());
        }
        if let Some(tungstenite::Error::Io(io)) = s.downcast_ref::<tungstenite::Error>() {
            if let Some(b) = io.get_ref().and_then(|i| i.downcast_ref::<BufferFull>()) {
                return Some(b.clone());
            }
        }
        src = s.source();
    }
    None
}

/// The server-wide count of buffered bytes.
pub struct ByteBudget {
    used: AtomicUsize,
    max: usize,
    /// Reads refused so far.
    pub refusals: AtomicU64,
}

impl ByteBudget {
    pub fn new(max: usize) -> Arc<Self> {
        Arc::new(Self {
            used: AtomicUsize::new(0),
            max,
            refusals: AtomicU64::new(0),
        })
    }

    /// Bytes counted now.
    pub fn used(&self) -> usize {
        self.used.load(Ordering::Relaxed)
    }
}

/// One connection's share of the [`ByteBudget`]: bytes it read that are not answered yet.
/// Released by an answer (HTTP: any write; a websocket: [`ConnBytes::release`] once a message
/// is served, since pongs are written while a fragmented message is still buffered) and when
/// the connection ends.
pub struct ConnBytes {
    budget: Arc<ByteBudget>,
    held: AtomicUsize,
    release_on_write: AtomicBool,
}

impl ConnBytes {
    pub fn new(budget: Arc<ByteBudget>) -> Arc<Self> {
        Arc::new(Self {
            budget,
            held: AtomicUsize::new(0),
            release_on_write: AtomicBool::new(true),
        })
    }

    /// Counts `n` more bytes, or refuses them (nothing counted) beyond the budget.
    pub fn charge(&self, n: usize) -> Result<(), BufferFull> {
        let b = &self.budget;
        let prev = b.used.fetch_add(n, Ordering::AcqRel);
        if prev.saturating_add(n) > b.max {
            b.used.fetch_sub(n, Ordering::AcqRel);
            b.refusals.fetch_add(1, Ordering::Relaxed);
            return Err(BufferFull { max: b.max });
        }
        self.held.fetch_add(n, Ordering::AcqRel);
        Ok(())
    }

    /// Gives back everything this connection holds.
    pub fn release(&self) {
        let h = self.held.swap(0, Ordering::AcqRel);
        if h > 0 {
            self.budget.used.fetch_sub(h, Ordering::AcqRel);
        }
    }

    /// From now on only [`Self::release`] gives bytes back (the connection became a
    /// websocket).
    pub fn release_explicitly(&self) {
        self.release_on_write.store(false, Ordering::Release);
    }

    #[cfg(test)]
    pub fn held(&self) -> usize {
        self.held.load(Ordering::Relaxed)
    }
}

impl Drop for ConnBytes {
    fn drop(&mut self) {
        self.release();
    }
}

/// A stream whose reads are counted against a [`ConnBytes`]: a read beyond the budget fails
/// with an `io::Error` carrying [`BufferFull`].
pub struct Metered<S> {
    inner: S,
    bytes: Arc<ConnBytes>,
}

impl<S> Metered<S> {
    pub fn new(inner: S, bytes: Arc<ConnBytes>) -> Self {
        Self { inner, bytes }
    }

    fn wrote(&self, n: usize) {
        if n > 0 && self.bytes.release_on_write.load(Ordering::Acquire) {
            self.bytes.release();
        }
    }
}

impl<S: AsyncRead + Unpin> AsyncRead for Metered<S> {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        let before = buf.filled().len();
        ready!(Pin::new(&mut this.inner).poll_read(cx, buf))?;
        let n = buf.filled().len() - before;
        Poll::Ready(match this.bytes.charge(n) {
            Ok(()) => Ok(()),
            Err(full) => {
                tracing::warn!("{full}: refusing a read of {n} bytes, closing the connection");
                Err(io::Error::other(full))
            }
        })
    }
}

impl<S: AsyncWrite + Unpin> AsyncWrite for Metered<S> {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        let n = ready!(Pin::new(&mut this.inner).poll_write(cx, buf))?;
        this.wrote(n);
        Poll::Ready(Ok(n))
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        let n = ready!(Pin::new(&mut this.inner).poll_write_vectored(cx, bufs))?;
        this.wrote(n);
        Poll::Ready(Ok(n))
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_shutdown(cx)
    }
}

/// One open connection, as the limits see it.
pub struct ConnInfo {
    id: u64,
    ip: IpAddr,
    healthz_only: bool,
    /// Requests being handled now; a websocket holds one for its lifetime.
    busy: AtomicUsize,
    /// Told to close, to make room for a new connection.
    pub evict: Notify,
}

impl ConnInfo {
    fn idle(&self) -> bool {
        self.busy.load(Ordering::Acquire) == 0
    }

    /// Marks the connection busy (not to be closed for room) while the guard lives.
    pub fn busy(self: &Arc<Self>) -> BusyGuard {
        self.busy.fetch_add(1, Ordering::AcqRel);
        BusyGuard(self.clone())
    }
}

pub struct BusyGuard(Arc<ConnInfo>);

impl Drop for BusyGuard {
    fn drop(&mut self) {
        self.0.busy.fetch_sub(1, Ordering::AcqRel);
    }
}

#[derive(Default)]
struct Table {
    next_id: u64,
    /// Open connections by id, i.e. oldest first.
    live: BTreeMap<u64, Arc<ConnInfo>>,
    per_peer: HashMap<IpAddr, usize>,
    normal: usize,
    healthz: usize,
}

impl Table {
    fn remove(&mut self, id: u64) {
        if let Some(c) = self.live.remove(&id) {
            if let Some(n) = self.per_peer.get_mut(&c.ip) {
                *n -= 1;
                if *n == 0 {
                    self.per_peer.remove(&c.ip);
                }
            }
            if c.healthz_only {
                self.healthz -= 1;
            } else {
                self.normal -= 1;
            }
        }
    }

    /// Closes the oldest idle connection that `pick` accepts; whether there was one.
    fn evict_oldest(&mut self, pick: impl Fn(&ConnInfo) -> bool) -> bool {
        let Some(c) = self.live.values().find(|c| c.idle() && pick(c)).cloned() else {
            return false;
        };
        self.remove(c.id);
        c.evict.notify_one();
        true
    }
}

/// Every open connection (websockets included), for `max_connections`,
/// `max_connections_per_peer` and the [`HEALTHZ_SLOTS`].
#[derive(Default)]
pub struct Conns {
    table: Mutex<Table>,
    /// Idle connections closed to make room so far.
    pub evictions: AtomicU64,
}

/// One accepted connection's place in the limits: freed when the connection, and the
/// websocket it became if any, ends, or when it is closed to make room.
pub struct ConnSlot {
    pub info: Arc<ConnInfo>,
    pub bytes: Arc<ConnBytes>,
    conns: Arc<Conns>,
}

impl Drop for ConnSlot {
    fn drop(&mut self) {
        let mut t = self.conns.table.lock().unwrap_or_else(|p| p.into_inner());
        t.remove(self.info.id);
    }
}

impl Conns {
    /// A slot for a new connection from `peer`, or `None` (logged) when it is to be closed.
    /// At a limit the oldest idle connection (no request in progress, not a websocket) of that
    /// limit is closed to make room, so idle or slow sockets cannot lock out clients; only
    /// when there is none the new connection gets a `/healthz`-only slot (beyond
    /// `max_connections`) or is refused.
    pub fn admit(
        self: &Arc<Self>,
        cfg: &ServerConfig,
        budget: &Arc<ByteBudget>,
        peer: SocketAddr,
    ) -> Option<ConnSlot> {
        let ip = peer.ip();
        let mut t = self.table.lock().unwrap_or_else(|p| p.into_inner());
        let mut evicted = 0;
        if t.per_peer.get(&ip).copied().unwrap_or(0) >= cfg.max_connections_per_peer {
            if !t.evict_oldest(|c| c.ip == ip) {
                tracing::warn!(
                    %peer,
                    "per-peer connection limit {} reached, dropping a connection",
                    cfg.max_connections_per_peer
                );
                return None;
            }
            evicted += 1;
        }
        let healthz_only = if t.normal < cfg.max_connections {
            false
        } else if t.evict_oldest(|c| !c.healthz_only) {
            evicted += 1;
            false
        } else if t.healthz < HEALTHZ_SLOTS || t.evict_oldest(|c| c.healthz_only) {
            tracing::warn!(
                %peer,
                "connection limit {} reached (all busy), serving /healthz only",
                cfg.max_connections
            );
            true
        } else {
            tracing::warn!(
                %peer,
                "connection limit {} reached (all busy), dropping a connection",
                cfg.max_connections
            );
            return None;
        };
        if evicted > 0 {
            self.evictions.fetch_add(evicted, Ordering::Relaxed);
            tracing::debug!(%peer, "closed {evicted} idle connection(s) to make room");
        }
        let id = t.next_id;
        t.next_id += 1;
        let info = Arc::new(ConnInfo {
            id,
            ip,
            healthz_only,
            busy: AtomicUsize::new(0),
            evict: Notify::new(),
        });
        t.live.insert(id, info.clone());
        *t.per_peer.entry(ip).or_insert(0) += 1;
        if healthz_only {
            t.healthz += 1;
        } else {
            t.normal += 1;
        }
        drop(t);
        Some(ConnSlot {
            info,
            bytes: ConnBytes::new(budget.clone()),
            conns: self.clone(),
        })
    }
}

impl ConnSlot {
    /// Whether this connection only gets `/healthz`.
    pub fn healthz_only(&self) -> bool {
        self.info.healthz_only
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_budget_refuses_beyond_the_limit_and_releases() {
        let b = ByteBudget::new(100);
        let (x, y) = (ConnBytes::new(b.clone()), ConnBytes::new(b.clone()));
        x.charge(60).unwrap();
        let e = y.charge(50).unwrap_err();
        assert!(e.to_string().contains("--max-buffered-bytes"), "{e}");
        assert_eq!((b.used(), y.held()), (60, 0));
        y.charge(40).unwrap();
        x.release();
        assert_eq!(b.used(), 40);
        y.charge(60).unwrap();
        drop(y);
        assert_eq!(b.used(), 0);
        assert_eq!(b.refusals.load(Ordering::Relaxed), 1);
        // The error is found through an io::Error chain.
        let io = io::Error::other(BufferFull { max: 7 });
        assert_eq!(buffer_full(&io), Some(BufferFull { max: 7 }));
    }

    fn cfg(max: usize, per_peer: usize) -> ServerConfig {
        ServerConfig {
            max_connections: max,
            max_connections_per_peer: per_peer,
            ..ServerConfig::default()
        }
    }

    #[test]
    fn idle_connections_make_room_busy_ones_do_not() {
        let conns = Arc::new(Conns::default());
        let budget = ByteBudget::new(1 << 20);
        let a: SocketAddr = "10.0.0.1:1".parse().unwrap();
        let b: SocketAddr = "10.0.0.2:1".parse().unwrap();
        let cfg = cfg(2, 8);
        let s1 = conns.admit(&cfg, &budget, a).unwrap();
        let s2 = conns.admit(&cfg, &budget, a).unwrap();
        let _busy = s2.info.busy();
        // Full: the idle s1 is closed for the newcomer.
        let s3 = conns.admit(&cfg, &budget, b).unwrap();
        assert!(!s3.healthz_only());
        assert_eq!(conns.evictions.load(Ordering::Relaxed), 1);
        drop(s1); // its late drop must not free anyone else's place
        let _b3 = s3.info.busy();
        // All busy: /healthz-only slots, then refusal.
        let mut h = Vec::new();
        for _ in 0..HEALTHZ_SLOTS {
            let s = conns.admit(&cfg, &budget, b).unwrap();
            assert!(s.healthz_only());
            h.push((s.info.busy(), s));
        }
        assert!(conns.admit(&cfg, &budget, b).is_none());
        drop(h);
        assert!(conns.admit(&cfg, &budget, b).unwrap().healthz_only());
    }

    #[test]
    fn per_peer_limit_closes_that_peers_idle_connection() {
        let conns = Arc::new(Conns::default());
        let budget = ByteBudget::new(1 << 20);
        let a: SocketAddr = "10.0.0.1:1".parse().unwrap();
        let b: SocketAddr = "10.0.0.2:1".parse().unwrap();
        let cfg = cfg(16, 2);
        let other = conns.admit(&cfg, &budget, b).unwrap();
        let a1 = conns.admit(&cfg, &budget, a).unwrap();
        let _a2 = conns.admit(&cfg, &budget, a).unwrap();
        let _g = a1.info.busy();
        // a2 (idle) makes room; `other` (idle, another peer) is untouched.
        assert!(conns.admit(&cfg, &budget, a).is_some());
        assert_eq!(conns.evictions.load(Ordering::Relaxed), 1);
        let t = conns.table.lock().unwrap();
        assert!(t.live.contains_key(&other.info.id));
    }
}
