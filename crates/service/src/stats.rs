//! Exact-enough loop statistics for the run report: 1 µs bins up to 100 ms, so quantiles are
//! read to the microsecond (the Prometheus histograms' doubling buckets are for dashboards).

/// A histogram of durations with 1 µs bins.
#[derive(Debug, Clone, PartialEq)]
pub struct FineHistogram {
    bins: Vec<u64>,
    overflow: u64,
    count: u64,
    max_s: f64,
    sum_s: f64,
    sum_sq_s: f64,
}

const BINS: usize = 100_000;

impl Default for FineHistogram {
    fn default() -> Self {
        FineHistogram {
            bins: vec![0; BINS],
            overflow: 0,
            count: 0,
            max_s: 0.0,
            sum_s: 0.0,
            sum_sq_s: 0.0,
        }
    }
}

impl FineHistogram {
    /// Adds a duration in s (negative and NaN values are ignored).
    pub fn observe(&mut self, s: f64) {
        if s.is_nan() || s < 0.0 {
            return;
        }
        let us = (s * 1e6) as usize;
        match self.bins.get_mut(us) {
            Some(b) => *b += 1,
            None => self.overflow += 1,
        }
        self.count += 1;
        self.max_s = self.max_s.max(s);
        self.sum_s += s;
        self.sum_sq_s += s * s;
    }

    /// Observations.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The `q` quantile (0..=1), s, to the µs (the upper edge of its bin); `None` when empty.
    pub fn quantile(&self, q: f64) -> Option<f64> {
        if self.count == 0 {
            return None;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, b) in self.bins.iter().enumerate() {
            seen += b;
            if seen >= rank {
                return Some((i + 1) as f64 / 1e6);
            }
        }
        Some(self.max_s)
    }

    /// The largest observation, s.
    pub fn max(&self) -> f64 {
        self.max_s
    }

    /// The mean, s.
    pub fn mean(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum_s / self.count as f64)
    }

    /// The standard deviation, s.
    pub fn std_dev(&self) -> Option<f64> {
        let m = self.mean()?;
        Some((self.sum_sq_s / self.count as f64 - m * m).max(0.0).sqrt())
    }
}

/// The control loop's timing over a run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LoopStats {
    /// The nominal period, s.
    pub period_s: f64,
    /// Start-to-start periods.
    pub period: FineHistogram,
    /// Compute time of a cycle.
    pub compute: FineHistogram,
    /// From the receipt of the newest frame an estimate used to the first command after it.
    pub frame_to_command: FineHistogram,
    /// Cycles that started more than a period late.
    pub deadline_misses: u64,
}

impl std::fmt::Display for LoopStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let us = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.0}", v * 1e6));
        let line = |f: &mut std::fmt::Formatter<'_>, name: &str, h: &FineHistogram| {
            writeln!(
                f,
                "{name:<18} n={:<8} p50={:>6} µs  p99={:>6} µs  max={:>6} µs",
                h.count(),
                us(h.quantile(0.5)),
                us(h.quantile(0.99)),
                us(Some(h.max()))
            )
        };
        line(f, "compute", &self.compute)?;
        line(f, "period", &self.period)?;
        writeln!(
            f,
            "{:<18} std={} µs around the nominal {} µs; p1={} µs",
            "period jitter",
            us(self.period.std_dev()),
            us(Some(self.period_s)),
            us(self.period.quantile(0.01))
        )?;
        line(f, "frame-to-command", &self.frame_to_command)?;
        write!(f, "{:<18} {}", "deadline misses", self.deadline_misses)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_to_the_microsecond() {
        let mut h = FineHistogram::default();
        for i in 0..1000 {
            h.observe(i as f64 * 1e-6 + 0.5e-6);
        }
        h.observe(1.0); // overflow
        assert_eq!(h.count(), 1001);
        assert_eq!(h.quantile(0.5), Some(501e-6));
        assert_eq!(h.quantile(0.99), Some(991e-6));
        assert_eq!(h.max(), 1.0);
        h.observe(f64::NAN);
        assert_eq!(h.count(), 1001);
        assert!(FineHistogram::default().quantile(0.5).is_none());
    }
}
