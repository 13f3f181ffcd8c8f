//! The open / back-off / reopen loop every link runs.

use std::fmt::Display;
use std::future::Future;
use std::time::Duration;

use ratebench_link::Backoff;
use tokio_util::sync::CancellationToken;

use crate::metrics::Metrics;

/// The first delay before reopening a link that failed; it doubles on each failed attempt.
const BACKOFF_INITIAL: Duration = Duration::from_millis(50);
/// The longest delay between attempts.
const BACKOFF_MAX: Duration = Duration::from_secs(2);

/// What runs on one connection of a link, and keeps its state (a decoder, a dispatcher) across
/// reopenings.
pub(super) trait Session {
    /// A connection: what opening the link gives.
    type Conn;
    /// Runs on `conn` until the link fails or ends, or `cancel`; `reopened` on every
    /// connection after the first.
    fn run(
        &mut self,
        conn: Self::Conn,
        reopened: bool,
        cancel: &CancellationToken,
    ) -> impl Future<Output = ()> + Send;
}

/// Opens a link with `open`, runs `session` on it until the link fails or ends, and reopens
/// it after an exponential back-off (50 ms doubling to 2 s, reset by each successful open),
/// until `cancel` is cancelled. `session` gets the connection and whether it is a reopening;
/// each reopening is counted in `ratebench_link_reconnects_total{link = name}`.
/// `describe` says how the link is reached, for the log line of the first open.
pub(super) async fn reconnecting<S, E, F>(
    name: &str,
    describe: &str,
    metrics: &Metrics,
    cancel: &CancellationToken,
    mut open: impl FnMut() -> F,
    session: &mut S,
) where
    S: Session,
    E: Display,
    F: Future<Output = Result<S::Conn, E>>,
{
    let mut backoff = Backoff::new(BACKOFF_INITIAL, BACKOFF_MAX);
    let mut opened_before = false;
    loop {
        let opened = tokio::select! {
            r = open() => r,
            () = cancel.cancelled() => return,
        };
        let conn = match opened {
            Ok(c) => c,
            Err(e) => {
                let d = backoff.next_delay();
                tracing::warn!(link = %name, "cannot open: {e}; retrying in {d:?}");
                if sleep_or_cancel(d, cancel).await {
                    return;
                }
                continue;
            }
        };
        if opened_before {
            metrics.link_reconnects.with_label_values(&[name]).inc();
            tracing::info!(link = %name, "link reopened");
        } else {
            tracing::info!(link = %name, how = %describe, "link opened");
        }
        backoff.reset();
        session.run(conn, opened_before, cancel).await;
        opened_before = true;
        if cancel.is_cancelled() || sleep_or_cancel(backoff.next_delay(), cancel).await {
            return;
        }
    }
}

/// Sleeps `d`; `true` when `cancel` was cancelled first.
async fn sleep_or_cancel(d: Duration, cancel: &CancellationToken) -> bool {
    tokio::select! {
        () = tokio::time::sleep(d) => false,
        () = cancel.cancelled() => true,
    }
}
