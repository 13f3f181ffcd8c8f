//! The HTTP API, on the same listener as `/metrics` (axum):
//!
//! - `GET /metrics`: the registry in the Prometheus text format;
//! - `GET /status`: JSON: rate, uncertainty, reference, channels, drive state, quick stop, and
//!   a summary of the profile (segments, bytes, SHA-256, the running segment, its kind and
//!   time left): the status the control loop publishes each cycle, a few hundred bytes
//!   whatever the profile;
//! - `GET /profile`: the profile in force as JSON, serialised once when it was posted (its
//!   SHA-256 is the summary's and the `ETag`);
//! - `POST /profile`: a profile as JSON (the structure of core's profile files), validated, then
//!   run from the current rate, answered 202 with the accepted profile's SHA-256 (the
//!   summary's and `GET /profile`'s) as `ETag` and in a JSON body (`accepted`, `sha256`,
//!   `segments`, `bytes`); refused with 409 and the reason during shutdown, while a
//!   quick stop is latched and while the drive is in fault (naming its error);
//! - `POST /stop`: ramps to rate 0 under the acceleration limit (`?quick=true`: quick stop);
//! - `POST /reset`: clears a latched quick stop when no trigger holds and the table is at rest,
//!   then holds; else 409 naming the triggers that still hold. With the drive in fault (and
//!   the table at rest) it first sends the CiA 402 fault reset and answers once the drive has
//!   left fault (then as above) or stayed in it for 1 s (409 naming its error).
//!
//! Every state-changing request is answered by the control loop itself (within a cycle), so a
//! 202 means the loop took it; each one taken is logged at info with the client's address. A
//! refusal is counted with `reason="conflict"`. Parsing, checking and serialising a posted
//! profile happen on a blocking thread, never on the runtime's workers (which carry the
//! links) nor on the control loop.
//!
//! The API's own thread and the timeouts: see [`spawn`]; a body that does not arrive within `service.http_read_timeout_ms`
//! gets 408, counted with `reason="timeout"`.
//!
//! Access: loopback only by default. When a token is configured, every request must carry
//! `Authorization: Bearer <token>`; the service refuses to listen on a non-loopback address
//! without one. A refused request gets 401 and is counted in
//! `ratebench_http_requests_rejected_total{reason="unauthorized"}`; a malformed body gets 400,
//! counted with `reason="bad_request"`.

mod profile;
mod serve;

use std::sync::Arc;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::extract::{Request, State};
use axum::http::{Method, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

pub(crate) use serve::spawn;

use crate::runtime::shared::Shared;

/// Who may use the API (see the module's docs).
#[derive(Debug, Clone, Default)]
pub(crate) struct Access {
    /// The bearer token, if any.
    pub(crate) token: Option<String>,
    /// Origins allowed to change state.
    pub(crate) allowed_origins: Vec<String>,
    /// Host names answered besides the listen address and `localhost`.
    pub(crate) allowed_hosts: Vec<String>,
    /// The address the API listens on.
    pub(crate) local_addr: Option<std::net::SocketAddr>,
    /// The control limits a profile must keep to.
    pub(crate) control: crate::config::ControlConfig,
    /// The most segments of a posted profile.
    pub(crate) max_segments: usize,
    /// The largest body of a posted profile, bytes.
    pub(crate) max_bytes: usize,
    /// How long a request's header, then its body, may take to arrive.
    pub(crate) read_timeout: std::time::Duration,
}

#[derive(Clone)]
pub(super) struct Api {
    shared: Arc<Shared>,
    /// SHA-256 of the token: compared to the digest of the one presented, in constant time.
    token_digest: Option<[u8; 32]>,
    origins: Arc<[String]>,
    hosts: Arc<[String]>,
    local_addr: Option<std::net::SocketAddr>,
    control: crate::config::ControlConfig,
    max_segments: usize,
    max_bytes: usize,
    read_timeout: std::time::Duration,
}

/// The router of the API.
pub(crate) fn router(shared: Arc<Shared>, access: Access) -> Router {
    let api = Api {
        shared,
        token_digest: access.token.as_deref().map(digest),
        origins: access.allowed_origins.into(),
        hosts: access
            .allowed_hosts
            .iter()
            .map(|h| h.to_ascii_lowercase())
            .collect(),
        local_addr: access.local_addr,
        control: access.control,
        max_segments: access.max_segments,
        max_bytes: access.max_bytes,
        read_timeout: access.read_timeout,
    };
    let body_limit = DefaultBodyLimit::max(access.max_bytes);
    Router::new()
        .route("/metrics", get(metrics))
        .route("/status", get(status))
        .route("/profile", post(profile::post).get(profile::get))
        .route("/stop", post(profile::stop))
        .route("/reset", post(profile::reset))
        .layer(body_limit)
        .layer(middleware::from_fn_with_state(api.clone(), auth))
        .layer(middleware::from_fn_with_state(api.clone(), browser_guard))
        .with_state(api)
}

fn digest(b: &str) -> [u8; 32] {
    Sha256::digest(b.as_bytes()).into()
}

/// A refused request: counted by `reason`, answered `code` with `message`.
pub(super) fn refuse(api: &Api, code: StatusCode, reason: &str, message: String) -> Response {
    api.shared
        .metrics
        .http_rejected
        .with_label_values(&[reason])
        .inc();
    tracing::warn!(reason, "HTTP request refused: {message}");
    (code, format!("{message}\n")).into_response()
}

/// What a browser could send on a hostile page's behalf is refused before anything else:
/// every preflight (`OPTIONS`), and on a state-changing request (any method but GET and
/// HEAD) a foreign `Host` (DNS rebinding), an `Origin` outside the allow-list, or a body type
/// other than JSON (which a page cannot send cross-origin without the refused preflight).
async fn browser_guard(State(api): State<Api>, req: Request, next: Next) -> Response {
    let method = req.method().clone();
    if method == Method::OPTIONS {
        return refuse(
            &api,
            StatusCode::FORBIDDEN,
            "preflight",
            "cross-origin requests are not allowed (OPTIONS preflight refused)".into(),
        );
    }
    if method == Method::GET || method == Method::HEAD {
        return next.run(req).await;
    }
    let h = req.headers();
    let host = h.get(header::HOST).and_then(|v| v.to_str().ok());
    if !host.is_some_and(|host| host_allowed(&api, host)) {
        return refuse(
            &api,
            StatusCode::FORBIDDEN,
            "host",
            format!(
                "Host {host:?} is not this service's address, localhost or a name in service.allowed_hosts"
            ),
        );
    }
    if let Some(origin) = h.get(header::ORIGIN) {
        let origin = origin.to_str().unwrap_or("(not text)");
        if !api.origins.iter().any(|o| o == origin) {
            return refuse(
                &api,
                StatusCode::FORBIDDEN,
                "origin",
                format!("Origin {origin:?} is not in service.allowed_origins"),
            );
        }
    }
    let ctype = h.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok());
    let json = ctype.is_some_and(|c| {
        c.split(';')
            .next()
            .is_some_and(|m| m.trim().eq_ignore_ascii_case("application/json"))
    });
    if !json {
        return refuse(
            &api,
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "content_type",
            format!(
                "{method} needs Content-Type: application/json (got {:?})",
                ctype.unwrap_or("none")
            ),
        );
    }
    next.run(req).await
}

/// Whether `host` (a `Host` header: name or IP, optional port) names this service: the
/// listen address (any address when it listens on all), a loopback address, `localhost`,
/// or a configured name. An IP literal cannot be rebound by DNS; a name can.
fn host_allowed(api: &Api, host: &str) -> bool {
    let host = host.trim().to_ascii_lowercase();
    if api.hosts.contains(&host) {
        return true;
    }
    let name = match host.strip_prefix('[') {
        Some(v6) => v6.split(']').next().unwrap_or(""),
        None => host.rsplit_once(':').map_or(host.as_str(), |(n, port)| {
            if port.chars().all(|c| c.is_ascii_digit()) {
                n
            } else {
                host.as_str()
            }
        }),
    };
    if name == "localhost" || api.hosts.iter().any(|h| h == name) {
        return true;
    }
    match name.parse::<std::net::IpAddr>() {
        Ok(ip) => {
            ip.is_loopback()
                || api
                    .local_addr
                    .is_some_and(|a| a.ip() == ip || a.ip().is_unspecified())
        }
        Err(_) => false,
    }
}

async fn auth(State(api): State<Api>, req: Request, next: Next) -> Response {
    if let Some(want) = &api.token_digest {
        // RFC 7235: the scheme is case-insensitive. The token's digest is compared, so the
        // time taken does not depend on where it differs nor on its length.
        let given = req
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.trim_start().split_once(' '))
            .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
            .map(|(_, t)| digest(t.trim()));
        let ok = given.is_some_and(|g| bool::from(g.ct_eq(want)));
        if !ok {
            api.shared
                .metrics
                .http_rejected
                .with_label_values(&["unauthorized"])
                .inc();
            return (
                StatusCode::UNAUTHORIZED,
                [(header::WWW_AUTHENTICATE, "Bearer")],
                "a bearer token is required\n",
            )
                .into_response();
        }
    }
    next.run(req).await
}

async fn metrics(State(api): State<Api>) -> Response {
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        crate::metrics::encode(&api.shared.registry),
    )
        .into_response()
}

async fn status(State(api): State<Api>) -> Response {
    let s = api.shared.status();
    axum::Json(s.as_ref()).into_response()
}
