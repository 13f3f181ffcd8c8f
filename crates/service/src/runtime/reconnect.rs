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

#[cfg(test)]
mod tests {
    use std::sync::{Arc, Mutex};

    use prometheus::Registry;
    use tokio::time::Instant;

    use super::*;

    /// Records each connection (its number, whether a reopening, when); the link then ends at
    /// once.
    struct Recording(Vec<(u32, bool, Duration)>, Instant);

    impl Session for Recording {
        type Conn = u32;

        async fn run(&mut self, conn: u32, reopened: bool, _cancel: &CancellationToken) {
            self.0.push((conn, reopened, self.1.elapsed()));
        }
    }

    #[tokio::test(start_paused = true)]
    async fn backs_off_while_opening_fails_reopens_and_ends_at_cancel() {
        let metrics = Metrics::new(&Registry::new(), &["kvh"], &[]).unwrap();
        let cancel = CancellationToken::new();
        let t0 = Instant::now();
        let attempts = Arc::new(Mutex::new(Vec::new()));
        let mut session = Recording(Vec::new(), t0);
        let stopper = {
            let cancel = cancel.clone();
            tokio::spawn(async move {
                tokio::time::sleep(Duration::from_millis(230)).await;
                cancel.cancel();
            })
        };
        let log = attempts.clone();
        reconnecting(
            "kvh",
            "a test port",
            &metrics,
            &cancel,
            || {
                let mut log = log.lock().unwrap();
                let n = log.len() as u32;
                log.push(t0.elapsed());
                // The first two attempts fail.
                std::future::ready(if n < 2 { Err("no such port") } else { Ok(n) })
            },
            &mut session,
        )
        .await;
        stopper.await.unwrap();
        let ms = Duration::from_millis;
        // 50 ms, then 100 ms after the failures; after an open the delay is back to 50 ms.
        assert_eq!(
            *attempts.lock().unwrap(),
            vec![ms(0), ms(50), ms(150), ms(200)]
        );
        assert_eq!(session.0, vec![(2, false, ms(150)), (3, true, ms(200))]);
        assert_eq!(
            metrics.link_reconnects.with_label_values(&["kvh"]).get(),
            1,
            "only the reopening is counted"
        );
        // Cancelled during the back-off after the second connection, at 230 ms.
        assert_eq!(t0.elapsed(), ms(230));
    }
}
