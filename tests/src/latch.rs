//! The virtual devices' latch trace: each node traces, under [`LATCH_TARGET`], the instant it
//! latched its readings (as `behind_ns` before the event) with the truth they were made from.
//! [`LatchLayer`] is a tracing layer that hands each such event, as a [`LatchEvent`], to a
//! closure of the test's; the measurement tests (`system_encoder_time`, `system_tangential`)
//! build their own latch records from it.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tracing_subscriber::Layer;
use tracing_subscriber::layer::SubscriberExt as _;
use tracing_subscriber::util::SubscriberInitExt as _;

/// The devices' latch trace target.
pub const LATCH_TARGET: &str = "ratebench_devices::latch";

/// One traced latch.
#[derive(Debug, Clone, Default)]
pub struct LatchEvent {
    /// The latch instant: when the event was seen, less its `behind_ns` (`None` without one,
    /// or before the clock's origin).
    pub at: Option<Instant>,
    ints: HashMap<&'static str, u64>,
    floats: HashMap<&'static str, f64>,
}

impl LatchEvent {
    /// The integer field `name` (a signed one as its bits).
    pub fn int(&self, name: &str) -> Option<u64> {
        self.ints.get(name).copied()
    }

    /// The floating-point field `name`.
    pub fn float(&self, name: &str) -> Option<f64> {
        self.floats.get(name).copied()
    }
}

impl tracing_subscriber::field::Visit for LatchEvent {
    fn record_u64(&mut self, field: &tracing::field::Field, value: u64) {
        self.ints.insert(field.name(), value);
    }
    fn record_i64(&mut self, field: &tracing::field::Field, value: i64) {
        self.record_u64(field, value as u64);
    }
    fn record_f64(&mut self, field: &tracing::field::Field, value: f64) {
        self.floats.insert(field.name(), value);
    }
    fn record_debug(&mut self, _: &tracing::field::Field, _: &dyn std::fmt::Debug) {}
}

/// A layer that passes every event of [`LATCH_TARGET`] to its closure.
pub struct LatchLayer<F>(pub F);

impl<S, F> Layer<S> for LatchLayer<F>
where
    S: tracing::Subscriber,
    F: Fn(LatchEvent) + Send + Sync + 'static,
{
    fn enabled(
        &self,
        metadata: &tracing::Metadata<'_>,
        _: tracing_subscriber::layer::Context<'_, S>,
    ) -> bool {
        metadata.target() == LATCH_TARGET
    }

    fn on_event(&self, event: &tracing::Event<'_>, _: tracing_subscriber::layer::Context<'_, S>) {
        let now = Instant::now();
        let mut e = LatchEvent::default();
        event.record(&mut e);
        e.at = e
            .int("behind_ns")
            .and_then(|b| now.checked_sub(Duration::from_nanos(b)));
        (self.0)(e);
    }
}

/// Installs a global subscriber with a [`LatchLayer`] that keeps, in trace order, the records
/// `of` makes of the latch events (`None`: another node's, left out); returns where they
/// gather. When a global subscriber is already set (another test of the process), none is
/// added and the list stays empty.
pub fn collect_latches<T: Send + 'static>(of: fn(&LatchEvent) -> Option<T>) -> Arc<Mutex<Vec<T>>> {
    let latches = Arc::new(Mutex::new(Vec::new()));
    let sink = latches.clone();
    let _ = tracing_subscriber::registry()
        .with(LatchLayer(move |e: LatchEvent| {
            if let Some(l) = of(&e) {
                sink.lock().unwrap_or_else(|e| e.into_inner()).push(l);
            }
        }))
        .try_init();
    latches
}
