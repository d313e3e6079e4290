//! The accept loop: HTTP/1.1 connections served by hyper with a header read
//! timeout, at most `max_connections` open at once (WebSocket streams
//! included: an upgraded connection keeps its slot), each request tagged with
//! its peer address (for per-client rate limits) and its [`Slot`], and all of
//! them watched for a graceful drain at shutdown. HTTP/2 is not served: its
//! idle connections would escape the header timeout.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::ConnectInfo;
use hyper::body::Incoming;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto::Builder;
use hyper_util::server::graceful::GracefulShutdown;
use tokio::io::AsyncWriteExt;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tower::ServiceExt;

use super::AppState;

/// The body of the reply to a connection over the cap.
const OVER_CAP: &str = r#"{"error":{"code":"connection_limit","message":"the server holds its maximum of open connections; retry shortly"}}"#;

/// A connection's place under the cap, shared by its connection task and, for
/// a WebSocket, the stream that outlives the HTTP connection: the slot is
/// freed (and the open-connection gauge lowered) when the last holder drops.
#[derive(Clone)]
pub struct Slot(#[allow(dead_code)] Arc<SlotInner>);

struct SlotInner {
    _permit: OwnedSemaphorePermit,
    open: prometheus::IntGauge,
}

impl Drop for SlotInner {
    fn drop(&mut self) {
        self.open.dec();
    }
}

/// Accepts connections until `shutdown` resolves; returns the handle that
/// drains the ones still open.
pub(super) async fn accept(
    listener: TcpListener,
    state: AppState,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> GracefulShutdown {
    let router = super::app(state.clone());
    let cfg = state.config();
    let slots = Arc::new(Semaphore::new(cfg.max_connections.max(1)));
    let graceful = GracefulShutdown::new();
    let mut builder = Builder::new(TokioExecutor::new()).http1_only();
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(cfg.header_timeout);
    tokio::pin!(shutdown);
    loop {
        let (stream, peer) = tokio::select! {
            r = listener.accept() => match r {
                Ok(c) => c,
                Err(e) => {
                    // Out of file descriptors and the like: back off, keep serving.
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = &mut shutdown => break,
        };
        let Ok(permit) = slots.clone().try_acquire_owned() else {
            state.metrics().refused("connection_limit");
            tokio::spawn(refuse(stream));
            continue;
        };
        let _ = stream.set_nodelay(true);
        let open = state.metrics().connections.clone();
        open.inc();
        let slot = Slot(Arc::new(SlotInner {
            _permit: permit,
            open,
        }));
        let svc = router.clone();
        let conn_slot = slot.clone();
        let service = hyper::service::service_fn(move |mut req: hyper::Request<Incoming>| {
            req.extensions_mut().insert(ConnectInfo(peer));
            req.extensions_mut().insert(conn_slot.clone());
            svc.clone().oneshot(req)
        });
        let conn = builder
            .serve_connection_with_upgrades(TokioIo::new(stream), service)
            .into_owned();
        let conn = graceful.watch(conn);
        tokio::spawn(async move {
            if let Err(e) = conn.await {
                tracing::debug!(%peer, error = %e, "connection ended with an error");
            }
            drop(slot);
        });
    }
    graceful
}

/// Answers a connection over the cap with 503 and closes it, without reading
/// its request (bounded: a peer that does not read is dropped after 1 s).
async fn refuse(mut stream: TcpStream) {
    let reply = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\nretry-after: 1\r\nconnection: close\r\ncontent-length: {}\r\n\r\n{OVER_CAP}",
        OVER_CAP.len()
    );
    let _ = tokio::time::timeout(Duration::from_secs(1), async {
        let _ = stream.write_all(reply.as_bytes()).await;
        let _ = stream.shutdown().await;
    })
    .await;
}

/// The peer of a request, when it came through [`accept`].
pub(super) fn peer_ip(
    req: &axum::extract::Request,
    trusted: &[std::net::IpAddr],
) -> std::net::IpAddr {
    client_ip(
        req.extensions().get::<ConnectInfo<SocketAddr>>().cloned(),
        req.headers(),
        trusted,
    )
}

/// The client a request is from: the TCP peer, or, when the peer is one of
/// the `trusted` proxies (`--trusted-proxy`), the rightmost address in
/// `X-Forwarded-For` that is not itself a trusted proxy (each proxy appends
/// the address it saw; entries left of it are the client's word, not
/// trusted). A malformed header falls back to the peer.
pub(super) fn client_ip(
    peer: Option<ConnectInfo<SocketAddr>>,
    headers: &axum::http::HeaderMap,
    trusted: &[std::net::IpAddr],
) -> std::net::IpAddr {
    // An IPv4 peer on a dual-stack socket shows as ::ffff:a.b.c.d.
    let ip = ip_of(peer).to_canonical();
    if !trusted.contains(&ip) {
        return ip;
    }
    let forwarded = headers
        .get_all("x-forwarded-for")
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .map(str::trim)
        .collect::<Vec<_>>();
    for entry in forwarded.iter().rev() {
        match entry.parse::<std::net::IpAddr>().map(|a| a.to_canonical()) {
            Ok(a) if trusted.contains(&a) => continue,
            Ok(a) => return a,
            Err(_) => return ip,
        }
    }
    ip
}

/// The address of a peer; unspecified when the request did not come through
/// [`accept`] (one shared bucket then).
pub(super) fn ip_of(peer: Option<ConnectInfo<SocketAddr>>) -> std::net::IpAddr {
    peer.map(|c| c.0.ip())
        .unwrap_or(std::net::IpAddr::V4(std::net::Ipv4Addr::UNSPECIFIED))
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::{HeaderMap, HeaderValue};

    fn peer(ip: &str) -> Option<ConnectInfo<SocketAddr>> {
        Some(ConnectInfo(SocketAddr::new(ip.parse().expect("ip"), 5000)))
    }

    #[test]
    fn forwarded_for_counts_only_from_trusted_proxies() {
        let proxy: std::net::IpAddr = "10.0.0.2".parse().expect("ip");
        let mut h = HeaderMap::new();
        h.insert(
            "x-forwarded-for",
            HeaderValue::from_static("6.6.6.6, 192.168.1.7, 10.0.0.2"),
        );
        let ip =
            |p: &str, h: &HeaderMap, t: &[std::net::IpAddr]| client_ip(peer(p), h, t).to_string();
        // From the proxy: the rightmost untrusted entry (what the proxy saw),
        // not the spoofable leftmost one.
        assert_eq!(ip("10.0.0.2", &h, &[proxy]), "192.168.1.7");
        // From anyone else, or with no proxy trusted, the header is ignored.
        assert_eq!(ip("192.168.1.9", &h, &[proxy]), "192.168.1.9");
        assert_eq!(ip("10.0.0.2", &h, &[]), "10.0.0.2");
        let mut bad = HeaderMap::new();
        bad.insert("x-forwarded-for", HeaderValue::from_static("junk"));
        assert_eq!(ip("10.0.0.2", &bad, &[proxy]), "10.0.0.2");
        assert_eq!(ip("10.0.0.2", &HeaderMap::new(), &[proxy]), "10.0.0.2");
        // The proxy seen through a dual-stack socket is still the proxy.
        assert_eq!(ip("::ffff:10.0.0.2", &h, &[proxy]), "192.168.1.7");
    }
}
