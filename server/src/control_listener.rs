//! The operator's TCP listener, with the limits a listener reachable on a hospital network
//! needs before any request is read: TLS 1.3 only, a handshake deadline, and caps on open
//! connections in all and per peer address, so that idle or half-open connections cannot use
//! up the server's file descriptors and lock the operator out (or make its saves fail).
//!
//! Each accepted connection holds its place in both caps until it closes; a connection over a
//! cap is closed at once, with a log line naming the peer. The handshakes run off the accept
//! loop, so a slow peer never delays the next one.

use std::collections::HashMap;
use std::io;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::{Arc, Mutex, PoisonError};
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;
use tokio_rustls::TlsAcceptor;
use tokio_rustls::server::TlsStream;
use tonic::transport::server::{Connected, TcpConnectInfo};
use tracing::{debug, warn};

/// Limits of the operator's listener.
#[derive(Debug, Clone, Copy)]
pub struct ListenerLimits {
    /// Connections open at once, all peers together.
    pub max_connections: usize,
    /// Connections open at once from one address.
    pub max_connections_per_address: usize,
    /// A TCP connection that has not finished its TLS handshake by then is closed.
    pub handshake_timeout: Duration,
}

impl Default for ListenerLimits {
    fn default() -> Self {
        Self {
            // An operating room has one console, a lab a handful, plus watches: far below the
            // 1024 file descriptors a default process may open.
            max_connections: 64,
            max_connections_per_address: 16,
            handshake_timeout: Duration::from_secs(5),
        }
    }
}

/// The places connections hold in the caps.
#[derive(Debug, Default)]
struct Census {
    total: usize,
    per_address: HashMap<IpAddr, usize>,
}

/// A connection's place in the caps, given back when the connection closes.
#[derive(Debug)]
struct Place {
    census: Arc<Mutex<Census>>,
    address: IpAddr,
}

impl Place {
    fn take(
        census: &Arc<Mutex<Census>>,
        address: IpAddr,
        limits: &ListenerLimits,
    ) -> Result<Self, String> {
        let mut counts = census.lock().unwrap_or_else(PoisonError::into_inner);
        if counts.total >= limits.max_connections {
            return Err(format!(
                "{} connections open, the most the server takes",
                counts.total
            ));
        }
        let from_address = counts.per_address.get(&address).copied().unwrap_or(0);
        if from_address >= limits.max_connections_per_address {
            return Err(format!(
                "{from_address} connections open from {address}, the most one address may hold"
            ));
        }
        counts.total += 1;
        *counts.per_address.entry(address).or_insert(0) += 1;
        Ok(Self {
            census: Arc::clone(census),
            address,
        })
    }
}

impl Drop for Place {
    fn drop(&mut self) {
        let mut counts = self.census.lock().unwrap_or_else(PoisonError::into_inner);
        counts.total = counts.total.saturating_sub(1);
        if let Some(n) = counts.per_address.get_mut(&self.address) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                counts.per_address.remove(&self.address);
            }
        }
    }
}

/// An accepted, handshaken operator connection, holding its place in the caps.
pub struct OperatorConnection {
    stream: TlsStream<TcpStream>,
    _place: Place,
}

impl Connected for OperatorConnection {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.stream.get_ref().0.connect_info()
    }
}

impl AsyncRead for OperatorConnection {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_read(cx, buf)
    }
}

impl AsyncWrite for OperatorConnection {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }
}

/// Accepts on `listener` for as long as the returned receiver is held: every connection within
/// the caps that completes a TLS 1.3 handshake (with `tls`) by the deadline comes out of it.
pub fn accept(
    listener: TcpListener,
    tls: Arc<rustls::ServerConfig>,
    limits: ListenerLimits,
) -> mpsc::Receiver<io::Result<OperatorConnection>> {
    let (connections, accepted) = mpsc::channel(limits.max_connections.max(1));
    let acceptor = TlsAcceptor::from(tls);
    let census = Arc::new(Mutex::new(Census::default()));
    tokio::spawn(async move {
        loop {
            let (tcp, peer) = tokio::select! {
                accepted = listener.accept() => match accepted {
                    Ok(accepted) => accepted,
                    Err(e) => {
                        // Out of descriptors or a peer gone before its accept: the listener
                        // stays; back off a moment so a storm does not spin the loop.
                        warn!("operator listener: accepting a connection failed: {e}");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                        continue;
                    }
                },
                () = connections.closed() => return,
            };
            let place = match Place::take(&census, peer.ip(), &limits) {
                Ok(place) => place,
                Err(why) => {
                    warn!(%peer, "operator connection refused: {why}");
                    drop(tcp);
                    continue;
                }
            };
            let _ = tcp.set_nodelay(true);
            let acceptor = acceptor.clone();
            let connections = connections.clone();
            tokio::spawn(async move {
                match handshake(&acceptor, tcp, peer, limits.handshake_timeout).await {
                    Ok(stream) => {
                        let _ = connections
                            .send(Ok(OperatorConnection {
                                stream,
                                _place: place,
                            }))
                            .await;
                    }
                    Err(why) => debug!(%peer, "operator connection closed: {why}"),
                }
            });
        }
    });
    accepted
}

async fn handshake(
    acceptor: &TlsAcceptor,
    tcp: TcpStream,
    peer: SocketAddr,
    timeout: Duration,
) -> Result<TlsStream<TcpStream>, String> {
    match tokio::time::timeout(timeout, acceptor.accept(tcp)).await {
        Ok(Ok(stream)) => Ok(stream),
        Ok(Err(e)) => Err(format!("TLS handshake with {peer} failed: {e}")),
        Err(_) => Err(format!("no TLS handshake from {peer} within {timeout:?}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn places_are_capped_in_all_and_per_address_and_given_back_on_close() {
        let limits = ListenerLimits {
            max_connections: 3,
            max_connections_per_address: 2,
            handshake_timeout: Duration::from_secs(1),
        };
        let census = Arc::new(Mutex::new(Census::default()));
        let a: IpAddr = "10.0.0.1".parse().unwrap();
        let b: IpAddr = "10.0.0.2".parse().unwrap();
        let first = Place::take(&census, a, &limits).unwrap();
        let _second = Place::take(&census, a, &limits).unwrap();
        let per_address = Place::take(&census, a, &limits).unwrap_err();
        assert!(per_address.contains("from 10.0.0.1"), "{per_address}");
        let _third = Place::take(&census, b, &limits).unwrap();
        let total = Place::take(&census, b, &limits).unwrap_err();
        assert!(total.contains("3 connections open"), "{total}");
        drop(first);
        Place::take(&census, a, &limits).unwrap();
    }
}
