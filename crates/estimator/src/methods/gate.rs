//! The gates between the channels' rates and their fusion: a usable variance, and the
//! consistency of the channels with each other (module docs of [`super`]).

use ratebench_core::Channel;

use super::per_channel::Channels;
use super::{FusionEstimator, Method};
use crate::ChannelStatus;
use crate::channels::RateEst;

impl FusionEstimator {
    /// Leaves out every used channel whose variance is not finite and positive.
    pub(super) fn reject_unusable(&self, ch: &mut Channels) {
        for c in Channel::ALL {
            if let Some(e) = ch.ests[c.index()] {
                let v = e.total_variance(&self.bias_var);
                if !(v.is_finite() && v > 0.0) {
                    ch.leave_out(
                        c,
                        ChannelStatus::Rejected(format!("variance {v} is not usable")),
                    );
                }
            }
        }
    }

    /// Consistency (ml, ivw), see [`inconsistent`]: with three or more channels, the one whose
    /// leaving out makes the rest agree is left out. Two that disagree are both left out:
    /// which one is wrong cannot be told, and their fusion would be wrong with an uncertainty
    /// that does not show it; the window then has no fused rate (the last one stays in force,
    /// and the safety's estimate timeout bounds how long).
    pub(super) fn reject_inconsistent(&mut self, ch: &mut Channels) {
        let gate = self.settings.consistency_gate_chi2;
        if !(matches!(self.method, Method::Ml | Method::Ivw) && gate > 0.0) {
            return;
        }
        let bias_var = self.bias_var;
        while let Some((c, z2, others, u_others)) = inconsistent(&ch.ests, &bias_var, gate) {
            let pair = ch.ests.iter().flatten().count() == 2;
            // The threshold that was passed: the gate, raised for a heavy-tailed rate.
            let scale = if pair {
                ch.ests
                    .iter()
                    .flatten()
                    .map(|e| e.gate_scale.max(1e-3))
                    .fold(0.0, f64::max)
            } else {
                ch.ests[c.index()].map_or(1.0, |e| e.gate_scale.max(1e-3))
            };
            let limit = gate * scale;
            let why = |omega: f64, others: f64, u_others: f64| {
                ChannelStatus::Rejected(format!(
                    "inconsistent with the other {}: {omega:.3e} rad/s against {others:.3e} ± {u_others:.3e} (normalised squared difference {z2:.1} > {limit:.1})",
                    if pair { "channel" } else { "channels" }
                ))
            };
            if pair {
                let used: Vec<(Channel, RateEst)> = Channel::ALL
                    .into_iter()
                    .filter_map(|c| ch.ests[c.index()].map(|e| (c, e)))
                    .collect();
                for (i, (c, e)) in used.iter().enumerate() {
                    let (_, eo) = used[1 - i];
                    let st = why(e.omega, eo.omega, eo.total_variance(&bias_var).sqrt());
                    ch.leave_out(*c, st);
                    self.rejections.inconsistent[c.index()] += 1;
                }
                break;
            }
            let omega = ch.out[c.index()].as_ref().map_or(0.0, |r| r.omega);
            ch.leave_out(c, why(omega, others, u_others));
            self.rejections.inconsistent[c.index()] += 1;
        }
    }
}

/// The channel to leave out for inconsistency, if one can be told: `(channel, z², the
/// others' rate, its standard uncertainty)`, `z²` a channel's squared difference from the
/// inverse-variance fusion of the others over the sum of the two variances.
///
/// - Two channels: the pair, when they disagree beyond `gate` (the first is returned; `z²` is
///   the same for both, and the caller leaves both out).
/// - Three or more: the one channel, among those beyond `gate`, whose leaving out makes the rest
///   agree (every one of them within `gate` of the others), the most precise included: two or
///   more channels that agree against one outweigh its precision (a single bad sample can make
///   any channel look the most precise, such as a huge centripetal value). Each channel's
///   threshold is `gate` times its [`RateEst::gate_scale`] (raised for a heavy-tailed rate,
///   the encoder's on few readings); a pair is held to the larger of the two. When several would (two precise
///   channels that disagree, the rest too coarse to side with either) or none would (more than
///   one fault), nothing can be told and `None` is returned: the window fuses as it is.
pub(super) fn inconsistent(
    ests: &[Option<RateEst>; 4],
    bias_var: &[f64; 3],
    gate: f64,
) -> Option<(Channel, f64, f64, f64)> {
    let used: Vec<(Channel, f64, f64)> = Channel::ALL
        .into_iter()
        .filter_map(|c| ests[c.index()].map(|e| (c, e.omega, e.total_variance(bias_var))))
        .collect();
    // Each channel's own threshold: the gate raised for a heavy-tailed rate (`gate_scale`).
    let limit = |c: Channel| gate * ests[c.index()].map_or(1.0, |e| e.gate_scale.max(1e-3));
    // Each channel of `set` against the fusion of the rest of `set`.
    let scores = |set: &[(Channel, f64, f64)]| -> Vec<(Channel, f64, f64, f64)> {
        set.iter()
            .map(|&(c, omega, v)| {
                let (sp, spw) = set
                    .iter()
                    .filter(|o| o.0 != c)
                    .fold((0.0, 0.0), |(sp, spw), &(_, w, vo)| {
                        (sp + 1.0 / vo, spw + w / vo)
                    });
                let others = spw / sp;
                (
                    c,
                    (omega - others).powi(2) / (v + 1.0 / sp),
                    others,
                    (1.0 / sp).sqrt(),
                )
            })
            .collect()
    };
    if used.len() < 2 {
        return None;
    }
    let all = scores(&used);
    if used.len() == 2 {
        let pair = limit(used[0].0).max(limit(used[1].0));
        return all.first().copied().filter(|s| s.1 > pair);
    }
    let mut found = None;
    for s in all.iter().filter(|s| s.1 > limit(s.0)) {
        let rest: Vec<_> = used.iter().copied().filter(|u| u.0 != s.0).collect();
        if scores(&rest).iter().all(|r| r.1 <= limit(r.0)) {
            if found.is_some() {
                return None;
            }
            found = Some(*s);
        }
    }
    found
}
