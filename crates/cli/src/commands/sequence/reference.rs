//! The table's reference for a sequence: every fused window the service published, read
//! from `GET /estimates` page by page, placed on the run's clock through the answer with the
//! shortest round trip, with what the reading met (windows missed, gaps, failures).

use super::client::{Api, EstimatesPage};
use super::run::Clock;

/// A fused window, placed on the run's clock.
#[derive(Debug, Clone, Copy)]
pub(super) struct Window {
    pub(super) t: f64,
    pub(super) window_s: f64,
    pub(super) rate: f64,
    pub(super) u: f64,
}

/// How reading the table's windows went (`run.json`).
#[derive(Debug, Default, Clone, Copy)]
pub(super) struct ReferenceStats {
    /// Windows the service dropped before they were read.
    pub(super) missed: u64,
    /// The round trip of the answer the clock offset came from, s.
    pub(super) round_trip_s: Option<f64>,
    /// `GET /estimates` that failed (the next one reads from where the last ended).
    pub(super) failures: u64,
    /// Breaks between consecutive windows longer than 1.5 estimation windows (windows
    /// without a fused rate, a stalled estimator, or missed ones), and their total, s.
    pub(super) gaps: u64,
    pub(super) gap_s: f64,
}

/// The breaks between consecutive windows longer than 1.5 windows of `window_s`: how many,
/// and their total length, s.
pub(super) fn gaps(windows: &[Window], window_s: f64) -> (u64, f64) {
    let (mut n, mut total) = (0, 0.0);
    for w in windows.windows(2) {
        let gap = (w[1].t - w[1].window_s) - w[0].t;
        if gap > 0.5 * window_s {
            n += 1;
            total += gap;
        }
    }
    (n, total)
}

/// The most pages of `GET /estimates` read in one poll (each up to 2000 windows).
const MAX_PAGES: usize = 16;

/// The table's fused windows, every one, read from `GET /estimates` from where the last read
/// ended, kept on the service's clock and placed on the run's at the end.
#[derive(Debug, Default)]
pub(super) struct Reference {
    /// The number of the last window read (0: none yet).
    after: u64,
    /// `(seq, start µs, end µs, rate, u)` on the service's clock.
    windows: Vec<(u64, u64, u64, f64, f64)>,
    /// `(round trip s, offset s)`: the run's clock less the service's, from the answer with
    /// the shortest round trip.
    offset: Option<(f64, f64)>,
    pub(super) stats: ReferenceStats,
}

impl Reference {
    /// Reads the windows since the last read (page after page while more wait).
    pub(super) async fn poll(&mut self, api: &Api, clock: Clock) {
        for _ in 0..MAX_PAGES {
            let sent = clock.s();
            match api.estimates(self.after).await {
                Ok(p) => {
                    let more = p.more;
                    self.take(p, sent, clock.s());
                    if !more {
                        return;
                    }
                }
                Err(e) => {
                    self.stats.failures += 1;
                    tracing::debug!("GET /estimates: {e:#}");
                    return;
                }
            }
        }
    }

    /// Takes an answer sent at `sent` and received at `received` (s on the run's clock).
    pub(super) fn take(&mut self, p: EstimatesPage, sent: f64, received: f64) {
        let rtt = received - sent;
        if self.offset.is_none_or(|(r, _)| rtt < r) {
            self.offset = Some((rtt, 0.5 * (sent + received) - p.now_us as f64 * 1e-6));
            self.stats.round_trip_s = Some(rtt);
        }
        // Before the first read nothing was expected: windows dropped before it are not missed.
        if self.after > 0 && p.missed > 0 {
            self.stats.missed += p.missed;
            eprintln!(
                "warning: {} of the table's windows were dropped by the service before they \
                 were read (after window {}): the dwells they fall in are flagged",
                p.missed, self.after
            );
        }
        for w in p.windows {
            if w.seq > self.after && w.t_end_us > w.t_start_us {
                self.after = w.seq;
                self.windows.push((
                    w.seq,
                    w.t_start_us,
                    w.t_end_us,
                    w.rate_rad_s,
                    w.uncertainty_rad_s,
                ));
            }
        }
    }

    /// The windows placed on the run's clock (end of window, length).
    pub(super) fn placed(&self) -> Vec<Window> {
        let offset = self.offset.map_or(0.0, |o| o.1);
        self.windows
            .iter()
            .map(|&(_, start, end, rate, u)| Window {
                t: end as f64 * 1e-6 + offset,
                window_s: (end - start) as f64 * 1e-6,
                rate,
                u,
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn page(now_us: u64, missed: u64, seqs: std::ops::RangeInclusive<u64>) -> EstimatesPage {
        EstimatesPage {
            now_us,
            missed,
            more: false,
            windows: seqs
                .map(|k| super::super::client::EstimateView {
                    seq: k,
                    t_start_us: k * 10_000,
                    t_end_us: (k + 1) * 10_000,
                    rate_rad_s: k as f64,
                    uncertainty_rad_s: 1e-5,
                })
                .collect(),
        }
    }

    /// Every window once, in order, whatever the answers repeat; the ones the service
    /// dropped after the first read counted (not those before it); the clock offset from the
    /// answer with the shortest round trip.
    #[test]
    fn every_window_is_kept_once_and_the_missed_ones_counted() {
        let mut r = Reference::default();
        // The first read: the service dropped 40 before it, which the run never expected.
        r.take(page(1_000_000, 40, 41..=50), 5.000, 5.010);
        assert_eq!(r.stats.missed, 0);
        // The same windows again (an answer repeated), then the next ones.
        r.take(page(1_050_000, 0, 45..=55), 5.050, 5.052);
        // Ten windows dropped before the next read: 56..=65 are missed.
        r.take(page(1_200_000, 10, 66..=70), 5.200, 5.206);
        let seqs: Vec<u64> = r.windows.iter().map(|w| w.0).collect();
        let want: Vec<u64> = (41..=55).chain(66..=70).collect();
        assert_eq!(seqs, want);
        assert_eq!(r.stats.missed, 10);
        // The offset of the 2 ms round trip: 5.051 s on the run's clock at 1.05 s on the
        // service's.
        let (rtt, off) = r.offset.unwrap();
        assert!(
            (rtt - 0.002).abs() < 1e-9 && (off - 4.001).abs() < 1e-9,
            "{rtt} {off}"
        );
        let w = r.placed();
        assert_eq!(w.len(), 20);
        // window 41 ends at 0.42 s on the service's clock
        assert!((w[0].t - (0.42 + 4.001)).abs() < 1e-9, "{}", w[0].t);
        assert!((w[0].window_s - 0.01).abs() < 1e-12);
        assert_eq!(w[0].rate, 41.0);
        // the missed windows are one break of 10 windows
        let (n, total) = gaps(&w, 0.01);
        assert_eq!(n, 1);
        assert!((total - 0.10).abs() < 1e-9, "{total}");
    }
}
