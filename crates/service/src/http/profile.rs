//! The requests that change the motion (`POST /profile`, `/stop`, `/reset`) and `GET /profile`.

use std::net::SocketAddr;

use axum::body::Bytes;
use axum::extract::{ConnectInfo, FromRequest, Query, Request, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use ratebench_core::profile::Profile;
use serde::Deserialize;

use super::{Api, refuse};
use crate::runtime::shared::{ControlRequest, ProfileDoc, Unanswered, segment_kind};

/// How long a handler waits for the control loop's answer (it answers within a cycle, or
/// within the fault reset's second).
const ANSWER_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// The client's address, as the listener saw it.
fn client(req: &Request) -> String {
    req.extensions()
        .get::<ConnectInfo<SocketAddr>>()
        .map_or_else(|| "(unknown)".to_string(), |c| c.0.to_string())
}

fn bad_request(api: &Api, message: String) -> Response {
    refuse(api, StatusCode::BAD_REQUEST, "bad_request", message)
}

/// `GET /profile`: the bytes serialised when the profile was posted (no copy, no lock the
/// control loop holds).
pub(super) async fn get(State(api): State<Api>) -> Response {
    let doc = api.shared.profile();
    (
        [
            (header::CONTENT_TYPE, "application/json".to_string()),
            (header::ETAG, etag(&doc)),
        ],
        doc.json.clone(),
    )
        .into_response()
}

/// The `ETag` of a profile: its SHA-256 (of the bytes `GET /profile` serves), quoted.
fn etag(doc: &ProfileDoc) -> String {
    format!("\"{}\"", doc.sha256)
}

/// A posted profile that passed every check, ready for the control loop.
struct Checked {
    doc: ProfileDoc,
}

/// Parses and checks a posted body: `Err((status, reason, message))` for the refusal.
fn check(api: &Api, body: &[u8]) -> Result<Checked, (StatusCode, &'static str, String)> {
    let bad = |m: String| (StatusCode::BAD_REQUEST, "bad_request", m);
    let p: Profile =
        serde_json::from_slice(body).map_err(|e| bad(format!("POST /profile: {e}")))?;
    if p.segments.len() > api.max_segments {
        return Err((
            StatusCode::PAYLOAD_TOO_LARGE,
            "too_large",
            format!(
                "POST /profile: {} segments, above service.max_profile_segments = {}",
                p.segments.len(),
                api.max_segments
            ),
        ));
    }
    let p = p
        .validate("POST /profile")
        .map_err(|e| bad(e.to_string()))?;
    crate::controller::check_limits(&api.control, &p).map_err(|e| {
        (
            StatusCode::BAD_REQUEST,
            "limit",
            format!("POST /profile: {e}"),
        )
    })?;
    Ok(Checked {
        doc: ProfileDoc::new(p),
    })
}

/// `POST /profile`.
pub(super) async fn post(State(api): State<Api>, req: Request) -> Response {
    let who = client(&req);
    let body = match tokio::time::timeout(api.read_timeout, Bytes::from_request(req, &api)).await {
        Ok(Ok(b)) => b,
        Ok(Err(e)) if e.status() == StatusCode::PAYLOAD_TOO_LARGE => {
            return refuse(
                &api,
                StatusCode::PAYLOAD_TOO_LARGE,
                "too_large",
                format!(
                    "POST /profile: the body is larger than service.max_profile_bytes = {} bytes",
                    api.max_bytes
                ),
            );
        }
        Ok(Err(e)) => return bad_request(&api, format!("POST /profile: {e}")),
        Err(_) => {
            return refuse(
                &api,
                StatusCode::REQUEST_TIMEOUT,
                "timeout",
                format!(
                    "POST /profile: the body did not arrive within service.http_read_timeout_ms = {}",
                    api.read_timeout.as_millis()
                ),
            );
        }
    };
    // Parsing, validating and serialising a profile at the size limit takes tens of ms (more
    // in a debug build): not on a worker of the runtime that carries the links.
    let api2 = api.clone();
    let checked = match tokio::task::spawn_blocking(move || check(&api2, &body)).await {
        Ok(Ok(c)) => c,
        Ok(Err((code, reason, message))) => return refuse(&api, code, reason, message),
        Err(e) => {
            return (
                StatusCode::INTERNAL_SERVER_ERROR,
                format!("POST /profile: checking the profile failed: {e}\n"),
            )
                .into_response();
        }
    };
    let doc = std::sync::Arc::new(checked.doc);
    let summary = summary(&doc);
    if let Err(r) = ask(&api, ControlRequest::Profile(doc.clone())).await {
        return r;
    }
    tracing::info!(client = %who, "profile changed by POST /profile: {summary}");
    accepted(&doc)
}

/// The answer to an accepted `POST /profile`: 202 with the profile's SHA-256 (the one
/// `GET /profile` sends as its `ETag` and `/status` in its summary: [`ProfileDoc::new`]
/// computes it once) as `ETag` and in a JSON body, with its segments and size, so that a
/// client knows which profile is its own without guessing.
fn accepted(doc: &ProfileDoc) -> Response {
    let body = serde_json::json!({
        "accepted": true,
        "sha256": &*doc.sha256,
        "segments": doc.profile.segments.len(),
        "bytes": doc.json.len(),
    });
    (
        StatusCode::ACCEPTED,
        [(header::ETAG, etag(doc))],
        axum::Json(body),
    )
        .into_response()
}

/// A profile in a few words, for the log.
fn summary(doc: &ProfileDoc) -> String {
    let p = &doc.profile;
    let first = p.segments.first().map_or("none", segment_kind);
    format!(
        "{} segment(s), first {first}{}, {} bytes, sha256 {}",
        p.segments.len(),
        if p.repeat { ", repeating" } else { "" },
        doc.json.len(),
        doc.sha256.get(..16).unwrap_or(&doc.sha256)
    )
}

/// Sends `r` to the control loop and waits for its answer: `Err` is the response to give
/// (409 with the reason when it is refused or the service is stopping, 503 when the loop did
/// not answer).
async fn ask(api: &Api, r: ControlRequest) -> Result<(), Response> {
    match api.shared.submit(r, ANSWER_TIMEOUT).await {
        Ok(()) => Ok(()),
        Err(Unanswered::Refused(why)) => Err(refuse(
            api,
            StatusCode::CONFLICT,
            "conflict",
            why.to_string(),
        )),
        Err(e @ Unanswered::Timeout(_)) => {
            Err((StatusCode::SERVICE_UNAVAILABLE, format!("{e}\n")).into_response())
        }
    }
}

/// `POST /reset`: clears a latched quick stop once no trigger holds and the table is at rest
/// (409 naming what still holds otherwise), after the drive's fault reset when it is in
/// fault; the hold profile then runs.
pub(super) async fn reset(State(api): State<Api>, req: Request) -> Response {
    let who = client(&req);
    if let Err(r) = ask(&api, ControlRequest::Reset).await {
        return r;
    }
    tracing::info!(client = %who, "POST /reset taken: no quick stop latched, holding");
    (StatusCode::ACCEPTED, "no quick stop latched: holding\n").into_response()
}

#[derive(Deserialize)]
pub(super) struct StopQuery {
    #[serde(default)]
    quick: bool,
}

/// `POST /stop[?quick=true]`.
pub(super) async fn stop(
    State(api): State<Api>,
    Query(q): Query<StopQuery>,
    req: Request,
) -> Response {
    let who = client(&req);
    let quick = q.quick;
    if let Err(r) = ask(&api, ControlRequest::Stop { quick }).await {
        return r;
    }
    let what = if quick {
        "quick stop commanded\n"
    } else {
        "stopping at the acceleration limit\n"
    };
    tracing::info!(client = %who, quick, "POST /stop taken: {}", what.trim_end());
    (StatusCode::ACCEPTED, what).into_response()
}
