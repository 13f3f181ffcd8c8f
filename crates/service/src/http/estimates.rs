//! `GET /estimates?after=<seq>&max=<k>`: the certified windows numbered after `seq` (all kept
//! without `after`), oldest first, at most `k` (default and bound: the ring's page,
//! [`MAX_PAGE`]), from the ring the estimator fills (`runtime/history.rs`). The answer says how
//! many windows after `seq` were overwritten before the query (`missed`), and whether more wait
//! (`more`: ask again after the last one). `now_us` is the service's clock at the answer, on
//! the windows' time base (µs since the service's epoch), for a client to place them on its own.

use axum::extract::{RawQuery, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use super::{Api, refuse};
use crate::runtime::history::{MAX_PAGE, Page};
use crate::runtime::shared::lock;

/// The body of the answer.
#[derive(Serialize)]
struct Answer {
    now_us: u64,
    #[serde(flatten)]
    page: Page,
}

/// The query's `after` and `max`, or the message naming what is wrong.
fn parse(query: Option<&str>) -> Result<(u64, usize), String> {
    let (mut after, mut max) = (0u64, MAX_PAGE);
    for pair in query.unwrap_or("").split('&').filter(|p| !p.is_empty()) {
        let (k, v) = pair.split_once('=').unwrap_or((pair, ""));
        match k {
            "after" => {
                after = v.parse().map_err(|_| {
                    format!(
                        "GET /estimates: after = {v:?}: must be a window number, an integer \
                         0..={}",
                        u64::MAX
                    )
                })?;
            }
            "max" => {
                max = v
                    .parse::<usize>()
                    .ok()
                    .filter(|m| (1..=MAX_PAGE).contains(m))
                    .ok_or_else(|| {
                        format!("GET /estimates: max = {v:?}: must be an integer 1..={MAX_PAGE}")
                    })?;
            }
            other => {
                return Err(format!(
                    "GET /estimates: unknown parameter {other:?} (allowed: after, max)"
                ));
            }
        }
    }
    Ok((after, max))
}

/// `GET /estimates`.
pub(super) async fn get(State(api): State<Api>, RawQuery(query): RawQuery) -> Response {
    let (after, max) = match parse(query.as_deref()) {
        Ok(q) => q,
        Err(m) => return refuse(&api, StatusCode::BAD_REQUEST, "bad_request", m),
    };
    // At most MAX_PAGE windows copied under the lock; serialised after it is released.
    let page = lock(&api.shared.history).after(after, max);
    let now_us = api.shared.now_us();
    axum::Json(Answer { now_us, page }).into_response()
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use axum::body::Body;
    use axum::http::Request;
    use prometheus::Registry;
    use ratebench_canopen::heartbeat::HeartbeatConsumer;
    use ratebench_core::profile::Profile;
    use ratebench_estimator::Fused;
    use tower::ServiceExt as _;

    use super::*;
    use crate::metrics::Metrics;
    use crate::runtime::shared::{Live, Shared};
    use crate::safety::ChannelState;
    use crate::samples::SampleStore;

    fn shared() -> Arc<Shared> {
        let registry = Registry::new();
        let metrics = Metrics::new(&registry, &[], &[]).unwrap();
        let (requests, _) = std::sync::mpsc::channel();
        Arc::new(Shared::new(
            SampleStore::new([50_000; 4], 1_000_000),
            Live::new(HeartbeatConsumer::new(), Profile::hold()),
            metrics,
            registry,
            None,
            requests,
        ))
    }

    async fn get(
        router: &axum::Router,
        uri: &str,
        token: Option<&str>,
    ) -> (StatusCode, serde_json::Value, String) {
        let mut req = Request::get(uri).header("host", "localhost");
        if let Some(t) = token {
            req = req.header("authorization", format!("Bearer {t}"));
        }
        let resp = router
            .clone()
            .oneshot(req.body(Body::empty()).unwrap())
            .await
            .unwrap();
        let code = resp.status();
        let bytes = axum::body::to_bytes(resp.into_body(), 1 << 24)
            .await
            .unwrap();
        let text = String::from_utf8_lossy(&bytes).into_owned();
        (
            code,
            serde_json::from_str(&text).unwrap_or(serde_json::Value::Null),
            text,
        )
    }

    fn rejected(s: &Shared, reason: &str) -> u64 {
        s.metrics.http_rejected.with_label_values(&[reason]).get()
    }

    /// Over HTTP: every window once when read page by page from 0, `missed` after the ring
    /// dropped some, a bad parameter refused naming it, and the token rule of every endpoint.
    #[tokio::test]
    async fn estimates_are_served_page_by_page_with_the_missed_ones_counted() {
        let s = shared();
        let n = MAX_PAGE as u64 + 500;
        {
            let mut h = lock(&s.history);
            for i in 0..n {
                let f = Fused {
                    omega: i as f64 * 1e-3,
                    u: 1e-5,
                };
                h.push(i * 10_000, (i + 1) * 10_000, &f, [ChannelState::Ok; 4]);
            }
        }
        let router = crate::http::router(s.clone(), crate::http::Access::default());
        let (code, v, text) = get(&router, "/estimates", None).await;
        assert_eq!(code, StatusCode::OK, "{text}");
        assert_eq!(v["windows"].as_array().unwrap().len(), MAX_PAGE);
        assert_eq!(v["more"], true);
        assert_eq!(v["missed"], 0);
        assert_eq!(v["oldest_seq"], 1);
        assert_eq!(v["newest_seq"], n);
        assert!(v["now_us"].is_u64(), "{v}");
        let w = &v["windows"][0];
        assert_eq!(w["seq"], 1);
        assert_eq!(w["t_end_us"], 10_000);
        assert_eq!(w["channels"]["gyro"], "ok", "{w}");
        let last = v["windows"][MAX_PAGE - 1]["seq"].as_u64().unwrap();
        let (_, v, _) = get(&router, &format!("/estimates?after={last}"), None).await;
        let seqs: Vec<u64> = v["windows"]
            .as_array()
            .unwrap()
            .iter()
            .map(|w| w["seq"].as_u64().unwrap())
            .collect();
        assert_eq!(seqs, (last + 1..=n).collect::<Vec<_>>());
        assert_eq!(v["more"], false);
        let (_, v, _) = get(&router, "/estimates?after=10&max=3", None).await;
        assert_eq!(v["windows"].as_array().unwrap().len(), 3);
        assert_eq!(v["windows"][0]["seq"], 11);

        // 70 s more of windows: the ring keeps 60 s; a client that read up to `n` missed some
        {
            let mut h = lock(&s.history);
            for i in n..n + 7_000 {
                let f = Fused {
                    omega: 0.0,
                    u: 1e-5,
                };
                h.push(i * 10_000, (i + 1) * 10_000, &f, [ChannelState::Ok; 4]);
            }
        }
        let (_, v, _) = get(&router, &format!("/estimates?after={n}"), None).await;
        let oldest = v["oldest_seq"].as_u64().unwrap();
        assert_eq!(
            v["missed"].as_u64().unwrap(),
            oldest - n - 1,
            "{}",
            v["missed"]
        );
        assert!(v["missed"].as_u64().unwrap() >= 900);
        assert_eq!(v["windows"][0]["seq"], oldest);

        for (q, needle) in [
            ("after=-1", "after = \"-1\""),
            ("after=abc", "after = \"abc\""),
            ("max=0", "max = \"0\""),
            ("max=100000", "max = \"100000\""),
            ("since=3", "unknown parameter \"since\""),
        ] {
            let before = rejected(&s, "bad_request");
            let (code, _, text) = get(&router, &format!("/estimates?{q}"), None).await;
            assert_eq!(code, StatusCode::BAD_REQUEST, "{q}: {text}");
            assert!(text.contains(needle), "{q}: {text}");
            assert_eq!(rejected(&s, "bad_request"), before + 1);
        }

        // with a token, as every endpoint: refused without it, served with it
        let access = crate::http::Access {
            token: Some("s3cret".into()),
            ..crate::http::Access::default()
        };
        let router = crate::http::router(s.clone(), access);
        let (code, _, _) = get(&router, "/estimates", None).await;
        assert_eq!(code, StatusCode::UNAUTHORIZED);
        let (code, _, _) = get(&router, "/estimates", Some("wrong")).await;
        assert_eq!(code, StatusCode::UNAUTHORIZED);
        let (code, v, _) = get(&router, "/estimates?max=1", Some("s3cret")).await;
        assert_eq!(code, StatusCode::OK);
        assert_eq!(v["windows"].as_array().unwrap().len(), 1);
    }
}
