//! The API's listener: one task per connection, HTTP/1.1 (hyper), each request carrying the
//! client's address (`ConnectInfo`) for the log of what it changed.
//!
//! The API runs on its own thread and runtime ([`spawn`]): its load (hundreds of clients, a
//! profile of megabytes) cannot delay the tasks on the service's runtime (the CAN reader, the
//! master's heartbeat, the estimator), which the drive's heartbeat consumer and the safety
//! supervisor watch.
//!
//! A request's header must arrive within `service.http_read_timeout_ms` of its first byte
//! (hyper's header read timeout: a connection that sends half a header, one byte at a time
//! or not at all is closed); the body then has as long again (`POST /profile`). Each closed
//! connection is counted in `ratebench_http_requests_rejected_total{reason="timeout"}`.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::body::Body;
use axum::extract::ConnectInfo;
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tower::ServiceExt as _;

use crate::runtime::shared::Shared;

/// Starts [`serve`] on a thread of its own (`ratebench-http`), with a runtime of its own; the
/// receiver completes when it has ended.
pub(crate) fn spawn(
    listener: TcpListener,
    router: Router,
    shared: Arc<Shared>,
    read_timeout: Duration,
    done: CancellationToken,
) -> std::io::Result<tokio::sync::oneshot::Receiver<()>> {
    // Moved to the new runtime's reactor (tokio leaves it non-blocking).
    let listener = listener.into_std()?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let (ended, ended_rx) = tokio::sync::oneshot::channel();
    std::thread::Builder::new()
        .name("ratebench-http".into())
        .spawn(move || {
            runtime.block_on(async move {
                match TcpListener::from_std(listener) {
                    Ok(l) => serve(l, router, shared, read_timeout, done).await,
                    Err(e) => tracing::error!("HTTP API: cannot take the listener: {e}"),
                }
            });
            let _ = ended.send(());
        })?;
    Ok(ended_rx)
}

/// Serves `router` on `listener` until `done` is cancelled, then lets the open connections
/// finish their request (the caller bounds how long it waits).
async fn serve(
    listener: TcpListener,
    router: Router,
    shared: Arc<Shared>,
    read_timeout: Duration,
    done: CancellationToken,
) {
    let mut conns = tokio::task::JoinSet::new();
    loop {
        let (stream, remote) = tokio::select! {
            () = done.cancelled() => break,
            r = listener.accept() => match r {
                Ok(c) => c,
                Err(e) => {
                    // Out of file descriptors, for one: wait, rather than spin.
                    tracing::warn!("HTTP: accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
        };
        let service = router
            .clone()
            .map_request(move |mut req: axum::http::Request<Incoming>| {
                req.extensions_mut().insert(ConnectInfo(remote));
                req.map(Body::new)
            });
        conns.spawn(connection(
            stream,
            remote,
            TowerToHyperService::new(service),
            shared.clone(),
            read_timeout,
            done.clone(),
        ));
        while conns.try_join_next().is_some() {}
    }
    while conns.join_next().await.is_some() {}
}

/// One connection, until the client closes it, a read times out or the service stops.
async fn connection<S>(
    stream: tokio::net::TcpStream,
    remote: SocketAddr,
    service: S,
    shared: Arc<Shared>,
    read_timeout: Duration,
    done: CancellationToken,
) where
    S: hyper::service::Service<
            axum::http::Request<Incoming>,
            Response = axum::response::Response,
            Error = std::convert::Infallible,
        >,
    S::Future: Send + 'static,
{
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder
        .timer(TokioTimer::new())
        .header_read_timeout(read_timeout);
    let conn = builder.serve_connection(TokioIo::new(stream), service);
    tokio::pin!(conn);
    let result = tokio::select! {
        r = conn.as_mut() => r,
        () = done.cancelled() => {
            conn.as_mut().graceful_shutdown();
            conn.await
        }
    };
    match result {
        Err(e) if e.is_timeout() => {
            shared
                .metrics
                .http_rejected
                .with_label_values(&["timeout"])
                .inc();
            tracing::warn!(
                client = %remote,
                timeout_ms = read_timeout.as_millis() as u64,
                "HTTP connection closed: no complete request header within \
                 service.http_read_timeout_ms"
            );
        }
        Err(e) => tracing::debug!(client = %remote, "HTTP connection ended: {e}"),
        Ok(()) => {}
    }
}
