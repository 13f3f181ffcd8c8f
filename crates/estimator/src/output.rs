//! The estimates CSV.
//!
//! Columns: `t_start,t_end,omega,u_omega`, then for every channel in use, in the order gyro,
//! tangential, centripetal, encoder, `omega_<ch>,u_<ch>,weight_<ch>`. Rates in rad/s, `u` one
//! standard uncertainty, the used channels' weights sum to 1. A window without an estimate has
//! empty `omega,u_omega`; a channel left out of a window (missing, rejected, or not selected)
//! has empty fields. Numbers use Rust's shortest round-trip formatting.
//!
//! Written with [`EstimatesWriter::with_rejections`], each row ends with `rejected_<ch>` for
//! every channel in use: the samples of the window the estimator refused in that channel
//! (out of range, stuck, spikes; see [`crate::screen`]) plus 1 when the channel was left out
//! of the window for a suspect edge sample or by the consistency gate. A caller that refuses
//! samples before the estimator sees them adds its own count ([`EstimatesWriter::write_totals`]:
//! the service adds the TPDOs it rejected for a slow SYNC round trip).
//!
//! Every row ends (after the `rejected_<ch>` columns, when written) with the uncertainties'
//! split ([`crate::Splits`]): `ur_omega,us_omega`, then `ur_<ch>,us_<ch>` for every channel in
//! use. `ur` is the random part (what scatters from window to window: the noise), `us` the
//! systematic part (constant over a run: the per-run biases, `d_res/√3` each, through the
//! rate's sensitivity to them), with `u² = ur² + us²` (to rounding). Empty where the fused
//! rate or the channel is empty, and for a method that does not split its `u` (`kalman`).
//! These columns come last so that a reader of the older layout, which stopped before them,
//! reads the same columns as before.

use std::io::Write;

use ratebench_core::Channel;

use crate::{ChannelStatus, Rejections, WindowEstimate};

/// Writes estimates CSV rows for the channels `channels` (those in use).
pub struct EstimatesWriter<W: Write> {
    out: W,
    channels: Vec<Channel>,
    line: String,
    rejections: bool,
}

impl<W: Write> EstimatesWriter<W> {
    /// Writes the header. `channels` are put in the fixed order whatever order they come in.
    pub fn new(out: W, channels: &[Channel]) -> std::io::Result<Self> {
        Self::create(out, channels, false)
    }

    /// As [`new`](Self::new), with the `rejected_<ch>` columns: rows are written with
    /// [`write_counted`](Self::write_counted).
    pub fn with_rejections(out: W, channels: &[Channel]) -> std::io::Result<Self> {
        Self::create(out, channels, true)
    }

    fn create(mut out: W, channels: &[Channel], rejections: bool) -> std::io::Result<Self> {
        let channels: Vec<Channel> = Channel::ALL
            .into_iter()
            .filter(|c| channels.contains(c))
            .collect();
        let mut header = String::from("t_start,t_end,omega,u_omega");
        for c in &channels {
            let n = c.name();
            header.push_str(&format!(",omega_{n},u_{n},weight_{n}"));
        }
        if rejections {
            for c in &channels {
                header.push_str(&format!(",rejected_{}", c.name()));
            }
        }
        header.push_str(",ur_omega,us_omega");
        for c in &channels {
            let n = c.name();
            header.push_str(&format!(",ur_{n},us_{n}"));
        }
        writeln!(out, "{header}")?;
        Ok(EstimatesWriter {
            out,
            channels,
            line: String::new(),
            rejections,
        })
    }

    /// The channels in the header, in order.
    pub fn channels(&self) -> &[Channel] {
        &self.channels
    }

    /// Writes one window (without rejection counts: zeros in the `rejected_<ch>` columns).
    pub fn write(&mut self, e: &WindowEstimate) -> std::io::Result<()> {
        self.write_counted(e, &Rejections::default())
    }

    /// Writes one window with what was refused in it (the estimator's
    /// [`rejections`](crate::RateEstimator::rejections) after the window less before it).
    pub fn write_counted(&mut self, e: &WindowEstimate, rej: &Rejections) -> std::io::Result<()> {
        self.write_totals(e, &Channel::ALL.map(|c| rej.total(c)))
    }

    /// Writes one window with, per channel (indexed by [`Channel::index`]), how many of its
    /// samples and channel-windows were refused: [`Rejections::total`] of the estimator's
    /// refusals, plus whatever its caller refused before the estimator saw the samples (the
    /// service's store: TPDOs with a slow SYNC round trip). The same row as
    /// [`write_counted`](Self::write_counted) otherwise; without the `rejected_<ch>` columns
    /// ([`new`](Self::new)) the counts are not written.
    pub fn write_totals(&mut self, e: &WindowEstimate, rejected: &[u64; 4]) -> std::io::Result<()> {
        use std::fmt::Write as _;
        self.line.clear();
        let _ = write!(self.line, "{:?},{:?},", e.t_start, e.t_end);
        if let Some(f) = e.fused {
            let _ = write!(self.line, "{:?},{:?}", f.omega, f.u);
        } else {
            self.line.push(',');
        }
        for c in &self.channels {
            match e.channel(*c) {
                Some(r) if r.status == ChannelStatus::Used => {
                    let _ = write!(self.line, ",{:?},{:?},{:?}", r.omega, r.u, r.weight);
                }
                _ => self.line.push_str(",,,"),
            }
        }
        if self.rejections {
            for c in &self.channels {
                let _ = write!(self.line, ",{}", rejected[c.index()]);
            }
        }
        let mut split = |s: Option<crate::Split>| match s {
            Some(s) => {
                let _ = write!(self.line, ",{:?},{:?}", s.random, s.systematic);
            }
            None => self.line.push_str(",,"),
        };
        split(e.fused.and(e.split.fused));
        for c in &self.channels {
            let used = e
                .channel(*c)
                .is_some_and(|r| r.status == ChannelStatus::Used);
            split(e.split.channel(*c).filter(|_| used));
        }
        self.line.push('\n');
        self.out.write_all(self.line.as_bytes())
    }

    /// Flushes and returns the writer.
    pub fn finish(mut self) -> std::io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}
