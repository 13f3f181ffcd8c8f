//! Fault injection: the random faults of a profile and the commands of a run, shared between a
//! device and whoever holds its [`FaultHandle`].

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use ratebench_core::ConfigError;
use ratebench_core::config::Checker;
use serde::Deserialize;

use crate::DeviceError;

/// Random faults, drawn for every frame a device sends (seeded: the same profile and seed give
/// the same faults on the same frames). Key by key, in a profile's `faults` table:
///
/// ```toml
/// drop_probability = 0.0     # probability that a frame is not sent, 0..=1
/// corrupt_probability = 0.0  # probability that a frame is damaged, 0..=1 (KVH: bad CRC;
///                            # CAN nodes: the data one byte short, so its decoder refuses it)
/// garbage_probability = 0.0  # probability that garbage bytes go before a frame, 0..=1
///                            # (byte streams only: the KVH pty and the slcan pty)
/// garbage_bytes = 16         # bytes of one garbage burst, 1..=64
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FaultSettings {
    /// Probability that a frame is dropped, 0..=1.
    pub drop_probability: f64,
    /// Probability that a frame is corrupted, 0..=1.
    pub corrupt_probability: f64,
    /// Probability that a burst of garbage precedes a frame, 0..=1.
    pub garbage_probability: f64,
    /// Bytes per garbage burst, 1..=64.
    pub garbage_bytes: u16,
}

impl Default for FaultSettings {
    fn default() -> Self {
        FaultSettings {
            drop_probability: 0.0,
            corrupt_probability: 0.0,
            garbage_probability: 0.0,
            garbage_bytes: 16,
        }
    }
}

/// The longest garbage burst (an slcan line of garbage stays within one line).
pub const MAX_GARBAGE_BYTES: u16 = 64;

impl FaultSettings {
    /// Checks every value; `prefix` is the table's dotted key (`imu.faults`).
    pub fn validate(&self, file: &str, prefix: &str) -> Result<(), ConfigError> {
        let c = Checker::new(file, prefix);
        for (key, p) in [
            ("drop_probability", self.drop_probability),
            ("corrupt_probability", self.corrupt_probability),
            ("garbage_probability", self.garbage_probability),
        ] {
            c.check((0.0..=1.0).contains(&p), key, p, "a probability in 0..=1")?;
        }
        c.check(
            (1..=MAX_GARBAGE_BYTES).contains(&self.garbage_bytes),
            "garbage_bytes",
            self.garbage_bytes,
            "1..=64 bytes",
        )
    }
}

/// What a device has injected so far (and what it lost for other reasons), so a test can
/// compare a decoder's counters with what was done to the stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[non_exhaustive]
pub struct InjectedCounts {
    /// Frames sent whole and intact.
    pub frames_sent: u64,
    /// Frames dropped (random or commanded).
    pub dropped: u64,
    /// Frames sent damaged (KVH: bad CRC; CAN: data one byte short).
    pub corrupted: u64,
    /// Garbage bursts inserted.
    pub garbage_bursts: u64,
    /// Garbage bytes inserted.
    pub garbage_bytes: u64,
    /// Frames not sent because the device was stalled.
    pub stalled: u64,
    /// Frames not sent because the device had vanished.
    pub vanished: u64,
    /// Times the device vanished.
    pub vanishes: u64,
    /// Frames (or slcan lines) lost because the peer did not read them: the pty buffer was
    /// full, so the device discarded what it held, as a UART overrun does.
    pub overruns: u64,
    /// Device faults raised (CAN nodes; the drive enters its CiA 402 fault).
    pub faults_raised: u64,
    /// EMCY messages sent (faults and their resets).
    pub emcy_sent: u64,
    /// Boot-ups after a vanish or an NMT reset.
    pub reboots: u64,
}

/// Which faults a device can take.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Caps {
    pub(crate) garbage: bool,
    pub(crate) device_fault: bool,
}

#[derive(Debug)]
struct State {
    settings: FaultSettings,
    drop_next: u64,
    corrupt_next: u64,
    garbage_next: VecDeque<u16>,
    stall_until: Option<Instant>,
    vanish: Option<Duration>,
    vanished: bool,
    faults: VecDeque<DeviceFault>,
    counts: InjectedCounts,
}

/// A device fault command (CAN nodes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum DeviceFault {
    /// Raise a fault with this EMCY error code.
    Raise(u16),
    /// The fault condition is gone.
    Clear,
}

#[derive(Debug)]
struct Inner {
    device: String,
    caps: Caps,
    state: Mutex<State>,
    wake: tokio::sync::Notify,
}

/// The run-time fault controls of one device. Cheap to clone; every clone controls the same
/// device. Commands take effect on the device's next frame (or next loop turn, for stall,
/// vanish and device faults).
#[derive(Debug, Clone)]
pub struct FaultHandle {
    inner: Arc<Inner>,
}

/// What to do with one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Fate {
    /// Send it; `garbage` bytes first if `Some`, damaged if `corrupt`.
    Send {
        /// Garbage burst length before the frame.
        garbage: Option<u16>,
        /// Damage the frame.
        corrupt: bool,
    },
    /// Do not send it.
    Drop,
    /// Do not send it: the device is stalled.
    Stalled,
}

impl FaultHandle {
    pub(crate) fn new(device: &str, settings: FaultSettings, caps: Caps) -> Self {
        FaultHandle {
            inner: Arc::new(Inner {
                device: device.to_string(),
                caps,
                state: Mutex::new(State {
                    settings,
                    drop_next: 0,
                    corrupt_next: 0,
                    garbage_next: VecDeque::new(),
                    stall_until: None,
                    vanish: None,
                    vanished: false,
                    faults: VecDeque::new(),
                    counts: InjectedCounts::default(),
                }),
                wake: tokio::sync::Notify::new(),
            }),
        }
    }

    fn state(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock cannot leave the state inconsistent (plain counters).
        self.inner
            .state
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    fn unsupported(&self, fault: &'static str, why: &'static str) -> DeviceError {
        DeviceError::Unsupported {
            device: self.inner.device.clone(),
            fault,
            why,
        }
    }

    /// The device's name (`imu`, `slcan`, `encoder`, `accelerometer`, `drive`).
    pub fn device(&self) -> &str {
        &self.inner.device
    }

    /// The random faults in force.
    pub fn settings(&self) -> FaultSettings {
        self.state().settings
    }

    /// Replaces the random faults; refused (with the key and value) if a value is out of range,
    /// or if garbage is asked of a device that sends no byte stream.
    pub fn set_settings(&self, settings: FaultSettings) -> Result<(), DeviceError> {
        settings.validate("run-time settings", &format!("{}.faults", self.device()))?;
        if settings.garbage_probability > 0.0 && !self.inner.caps.garbage {
            return Err(self.unsupported("garbage", "a CAN node sends frames, not bytes"));
        }
        self.state().settings = settings;
        Ok(())
    }

    /// Drops the next `n` frames.
    pub fn drop_next(&self, n: u64) {
        self.state().drop_next += n;
    }

    /// Damages the next `n` frames (KVH: bad CRC; CAN: data one byte short).
    pub fn corrupt_next(&self, n: u64) {
        self.state().corrupt_next += n;
    }

    /// Inserts a burst of `bytes` garbage bytes (1..=64) before the next frame; byte-stream
    /// devices only (the KVH pty, the slcan pty).
    pub fn insert_garbage(&self, bytes: u16) -> Result<(), DeviceError> {
        if !self.inner.caps.garbage {
            return Err(self.unsupported("garbage", "a CAN node sends frames, not bytes"));
        }
        if !(1..=MAX_GARBAGE_BYTES).contains(&bytes) {
            return Err(self.unsupported("garbage", "a burst is 1..=64 bytes"));
        }
        self.state().garbage_next.push_back(bytes);
        Ok(())
    }

    /// Stops sending for `duration` (the device keeps running: the KVH keeps counting its
    /// sequence numbers, a CAN node keeps receiving and acting on commands).
    pub fn stall(&self, duration: Duration) {
        self.state().stall_until = Some(Instant::now() + duration);
        self.inner.wake.notify_waiters();
    }

    /// Makes the device vanish for `duration` and come back: a pty is closed (its stable link
    /// removed) and re-created (the link re-pointed); a CAN node goes silent (no heartbeat, no
    /// PDO, no SDO; the drive applies no torque) and then boots again (boot-up message,
    /// pre-operational; the drive back in "switch on disabled").
    pub fn vanish(&self, duration: Duration) {
        self.state().vanish = Some(duration);
        self.inner.wake.notify_waiters();
    }

    /// Whether the device is vanished right now.
    pub fn is_vanished(&self) -> bool {
        self.state().vanished
    }

    /// Raises a device fault with EMCY error `code` (e.g. 0x2310, overcurrent): the node sends
    /// the EMCY and sets its error register; the drive enters "fault reaction active", then
    /// "fault", and applies no torque. CAN nodes only.
    pub fn raise_fault(&self, code: u16) -> Result<(), DeviceError> {
        if !self.inner.caps.device_fault {
            return Err(self.unsupported("fault", "only CAN nodes raise device faults"));
        }
        self.state().faults.push_back(DeviceFault::Raise(code));
        self.inner.wake.notify_waiters();
        Ok(())
    }

    /// Ends the fault condition: the node sends EMCY 0x0000 (error reset) and clears its error
    /// register; the drive then accepts a fault reset. CAN nodes only.
    pub fn clear_fault(&self) -> Result<(), DeviceError> {
        if !self.inner.caps.device_fault {
            return Err(self.unsupported("clear-fault", "only CAN nodes raise device faults"));
        }
        self.state().faults.push_back(DeviceFault::Clear);
        self.inner.wake.notify_waiters();
        Ok(())
    }

    /// What the device has injected (and lost) so far.
    pub fn counts(&self) -> InjectedCounts {
        self.state().counts
    }

    // ---- the device's side ----

    /// Decides the fate of the next frame.
    pub(crate) fn fate(&self, rng: &mut ChaCha8Rng) -> Fate {
        let mut s = self.state();
        if let Some(until) = s.stall_until {
            if Instant::now() < until {
                s.counts.stalled += 1;
                return Fate::Stalled;
            }
            s.stall_until = None;
        }
        // Always draw the same numbers per frame, so one fault does not shift the others.
        let (u_drop, u_corrupt, u_garbage): (f64, f64, f64) =
            (rng.random(), rng.random(), rng.random());
        if s.drop_next > 0 {
            s.drop_next -= 1;
            s.counts.dropped += 1;
            return Fate::Drop;
        }
        if u_drop < s.settings.drop_probability {
            s.counts.dropped += 1;
            return Fate::Drop;
        }
        let corrupt = if s.corrupt_next > 0 {
            s.corrupt_next -= 1;
            true
        } else {
            u_corrupt < s.settings.corrupt_probability
        };
        let garbage = match s.garbage_next.pop_front() {
            Some(n) => Some(n),
            None if self.inner.caps.garbage && u_garbage < s.settings.garbage_probability => {
                Some(s.settings.garbage_bytes)
            }
            None => None,
        };
        if let Some(n) = garbage {
            s.counts.garbage_bursts += 1;
            s.counts.garbage_bytes += u64::from(n);
        }
        if corrupt {
            s.counts.corrupted += 1;
        } else {
            s.counts.frames_sent += 1;
        }
        Fate::Send { garbage, corrupt }
    }

    /// A pending vanish command, if any (taken).
    pub(crate) fn take_vanish(&self) -> Option<Duration> {
        self.state().vanish.take()
    }

    pub(crate) fn set_vanished(&self, vanished: bool) {
        let mut s = self.state();
        s.vanished = vanished;
        if vanished {
            s.counts.vanishes += 1;
        }
    }

    /// A pending device fault command, if any (taken).
    pub(crate) fn take_fault(&self) -> Option<DeviceFault> {
        self.state().faults.pop_front()
    }

    /// Updates the counters.
    pub(crate) fn count(&self, f: impl FnOnce(&mut InjectedCounts)) {
        f(&mut self.state().counts);
    }

    /// Resolves when a stall, vanish or fault command arrives (for async devices).
    pub(crate) async fn commanded(&self) {
        self.inner.wake.notified().await;
    }
}

/// Random garbage for a byte stream that never contains `avoid` (so it cannot start a frame),
/// CR or BEL (so it stays one line in slcan).
pub(crate) fn garbage(rng: &mut ChaCha8Rng, n: u16, avoid: u8, out: &mut Vec<u8>) {
    for _ in 0..n {
        loop {
            let b: u8 = rng.random();
            if b != avoid && b != b'\r' && b != 0x07 {
                out.push(b);
                break;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn handle(caps: Caps) -> FaultHandle {
        FaultHandle::new("imu", FaultSettings::default(), caps)
    }

    #[test]
    fn commanded_faults_apply_to_the_next_frames_and_are_counted() {
        let h = handle(Caps {
            garbage: true,
            device_fault: false,
        });
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        h.drop_next(2);
        h.corrupt_next(1);
        h.insert_garbage(5).unwrap();
        let fates: Vec<Fate> = (0..4).map(|_| h.fate(&mut rng)).collect();
        assert_eq!(fates[0], Fate::Drop);
        assert_eq!(fates[1], Fate::Drop);
        assert_eq!(
            fates[2],
            Fate::Send {
                garbage: Some(5),
                corrupt: true
            }
        );
        assert_eq!(
            fates[3],
            Fate::Send {
                garbage: None,
                corrupt: false
            }
        );
        let c = h.counts();
        assert_eq!(
            (
                c.dropped,
                c.corrupted,
                c.garbage_bursts,
                c.garbage_bytes,
                c.frames_sent
            ),
            (2, 1, 1, 5, 1)
        );
        h.stall(Duration::from_secs(60));
        assert_eq!(h.fate(&mut rng), Fate::Stalled);
        assert_eq!(h.counts().stalled, 1);
    }

    #[test]
    fn random_drops_follow_the_probability() {
        let h = handle(Caps {
            garbage: true,
            device_fault: false,
        });
        h.set_settings(FaultSettings {
            drop_probability: 0.25,
            ..FaultSettings::default()
        })
        .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = 40_000;
        let dropped = (0..n).filter(|_| h.fate(&mut rng) == Fate::Drop).count() as f64;
        // Binomial: sd = sqrt(n p (1-p)) ≈ 87; allow 5 sd.
        assert!((dropped - 10_000.0).abs() < 5.0 * 87.0, "{dropped}");
    }

    #[test]
    fn bad_settings_and_unsupported_faults_are_refused_by_name() {
        let h = handle(Caps {
            garbage: false,
            device_fault: true,
        });
        let e = h
            .set_settings(FaultSettings {
                drop_probability: 1.5,
                ..FaultSettings::default()
            })
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("imu.faults.drop_probability") && e.contains("1.5"),
            "{e}"
        );
        let e = h.insert_garbage(3).unwrap_err().to_string();
        assert!(e.contains("garbage"), "{e}");
        let k = handle(Caps {
            garbage: true,
            device_fault: false,
        });
        assert!(k.raise_fault(0x2310).is_err());
        assert!(k.insert_garbage(0).is_err());
        assert!(k.insert_garbage(65).is_err());
    }

    #[test]
    fn garbage_avoids_the_frame_start_and_line_ends() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut out = Vec::new();
        garbage(&mut rng, 64, 0xFE, &mut out);
        for _ in 0..200 {
            garbage(&mut rng, 64, 0xFE, &mut out);
        }
        assert_eq!(out.len(), 64 * 201);
        assert!(!out.iter().any(|&b| b == 0xFE || b == b'\r' || b == 0x07));
    }
}
