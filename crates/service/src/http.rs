//! The HTTP API, on the same listener as `/metrics` (axum):
//!
//! - `GET /metrics`: the registry in the Prometheus text format;
//! - `GET /status`: JSON: rate, uncertainty, reference, channels, drive state, profile, quick stop;
//! - `POST /profile`: a profile as JSON (the structure of core's profile files), validated, then
//!   run from the current rate; refused with 409 and the reason during shutdown and while a
//!   quick stop is latched;
//! - `POST /stop`: ramps to rate 0 under the acceleration limit (`?quick=true`: quick stop);
//! - `POST /reset`: clears a latched quick stop when no trigger holds and the table is at rest,
//!   then holds; else 409 naming the triggers that still hold.
//!
//! Every state-changing request is answered by the control loop itself (within a cycle), so a
//! 202 means the loop took it. A refusal is counted with `reason="conflict"`.
//!
//! Access: loopback only by default. When a token is configured, every request must carry
//! `Authorization: Bearer <token>`; the service refuses to listen on a non-loopback address
//! without one. A refused request gets 401 and is counted in
//! `ratebench_http_requests_rejected_total{reason="unauthorized"}`; a malformed body gets 400,
//! counted with `reason="bad_request"`.

use std::sync::Arc;

use axum::Router;
use axum::body::Bytes;
use axum::extract::{Query, Request, State};
use axum::http::{StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use ratebench_core::profile::Profile;
use serde::Deserialize;

use crate::runtime::shared::{ControlRequest, Refusal, Shared};

#[derive(Clone)]
struct Api {
    shared: Arc<Shared>,
    token: Option<Arc<str>>,
}

/// The router of the API.
pub(crate) fn router(shared: Arc<Shared>, token: Option<String>) -> Router {
    let api = Api {
        shared,
        token: token.map(Into::into),
    };
    Router::new()
        .route("/metrics", get(metrics))
        .route("/status", get(status))
        .route("/profile", post(profile))
        .route("/stop", post(stop))
        .route("/reset", post(reset))
        .layer(middleware::from_fn_with_state(api.clone(), auth))
        .with_state(api)
}

async fn auth(State(api): State<Api>, req: Request, next: Next) -> Response {
    if let Some(token) = &api.token {
        let ok = req
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .is_some_and(|t| constant_time_eq(t.as_bytes(), token.as_bytes()));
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

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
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
    axum::Json(s).into_response()
}

fn bad_request(api: &Api, message: String) -> Response {
    api.shared
        .metrics
        .http_rejected
        .with_label_values(&["bad_request"])
        .inc();
    (StatusCode::BAD_REQUEST, format!("{message}\n")).into_response()
}

async fn profile(State(api): State<Api>, body: Bytes) -> Response {
    let p: Profile = match serde_json::from_slice(&body) {
        Ok(p) => p,
        Err(e) => return bad_request(&api, format!("POST /profile: {e}")),
    };
    let p = match p.validate("POST /profile") {
        Ok(p) => p,
        Err(e) => return bad_request(&api, e.to_string()),
    };
    if let Err(r) = ask(&api, ControlRequest::Profile(Box::new(p))).await {
        return r;
    }
    (StatusCode::ACCEPTED, "profile accepted\n").into_response()
}

/// How long a handler waits for the control loop's answer (it answers within a cycle).
const ANSWER_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// Sends `r` to the control loop and waits for its answer: `Err` is the response to give
/// (409 with the reason when it is refused or the service is stopping).
async fn ask(api: &Api, r: ControlRequest) -> Result<(), Response> {
    let conflict = |why: String| {
        api.shared
            .metrics
            .http_rejected
            .with_label_values(&["conflict"])
            .inc();
        Err((StatusCode::CONFLICT, format!("{why}\n")).into_response())
    };
    let Ok(answer) = api.shared.request(r) else {
        return conflict(Refusal::Stopping.to_string());
    };
    match tokio::time::timeout(ANSWER_TIMEOUT, answer).await {
        Ok(Ok(Ok(()))) => Ok(()),
        Ok(Ok(Err(refused))) => conflict(refused.to_string()),
        // The control loop ended without taking it.
        Ok(Err(_)) => conflict(Refusal::Stopping.to_string()),
        Err(_) => Err((
            StatusCode::SERVICE_UNAVAILABLE,
            format!(
                "the control loop did not answer within {} s\n",
                ANSWER_TIMEOUT.as_secs()
            ),
        )
            .into_response()),
    }
}

/// `POST /reset`: clears a latched quick stop once no trigger holds and the table is at rest
/// (409 naming what still holds otherwise); the hold profile then runs.
async fn reset(State(api): State<Api>) -> Response {
    if let Err(r) = ask(&api, ControlRequest::Reset).await {
        return r;
    }
    (StatusCode::ACCEPTED, "no quick stop latched: holding\n").into_response()
}

#[derive(Deserialize)]
struct StopQuery {
    #[serde(default)]
    quick: bool,
}

async fn stop(State(api): State<Api>, Query(q): Query<StopQuery>) -> Response {
    let quick = q.quick;
    if let Err(r) = ask(&api, ControlRequest::Stop { quick }).await {
        return r;
    }
    let what = if quick {
        "quick stop commanded\n"
    } else {
        "stopping at the acceleration limit\n"
    };
    (StatusCode::ACCEPTED, what).into_response()
}
