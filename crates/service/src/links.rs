//! The links: how they are opened (and reopened), and how their frames become samples.
//!
//! The decoding half is pure and shared with `replay`: `KvhSamples` turns the bytes of a
//! serial read into samples, `CanDispatch` sorts CAN frames into samples, drive feedback,
//! heartbeats and EMCYs. The opening half is a pair of small traits, [`SerialOpener`] and
//! [`CanOpener`], so the service runs on real ports, on ptys and on an in-memory bus alike.

use std::future::Future;
use std::pin::Pin;

use ratebench_canopen::accel::AccelConfig;
use ratebench_canopen::cia402::DriveFeedback;
use ratebench_canopen::cia406::{Encoder, EncoderConfig, position_to_angle};
use ratebench_canopen::emcy::{EMCY_BASE, Emcy};
use ratebench_canopen::heartbeat::{HEARTBEAT_BASE, Heartbeat};
use ratebench_canopen::pdo::{PdoId, PdoMapping};
use ratebench_canopen::{NodeId, standard_data_id};
use ratebench_core::Channel;
use ratebench_core::config::RateUnit;
use ratebench_kvh::{ChannelMap, Decoder, DecoderStats, Formats, StreamDecoder};
use ratebench_link::{CanLinkConfig, CanRx, CanTx, LinkError, MemoryBus};
use socketcan::CanFrame;
use tokio::io::{AsyncRead, AsyncWrite};

use crate::config::EncoderTimeU;
use crate::config::{AngleUnit, GyroOutput, KvhFormat, SerialConfig, Settings};
use crate::samples::latch::LatchPrior;
use crate::samples::{
    CanStamp, ROUND_TRIP_SHIFT, ROUND_TRIP_U, Sample, Stamp, SyncClock, SyncStamping,
};

/// A boxed future, for the object-safe opener traits.
pub type BoxFuture<'a, T> = Pin<Box<dyn Future<Output = T> + Send + 'a>>;

/// What a serial link is: bytes both ways (the start check writes commands).
pub trait SerialIo: AsyncRead + AsyncWrite + Send + Unpin {}
impl<T: AsyncRead + AsyncWrite + Send + Unpin> SerialIo for T {}

/// A byte stream from a serial port, pty or test pipe.
pub type SerialStream = Box<dyn SerialIo>;

/// Opens (and, after it vanished, reopens) a serial link.
pub trait SerialOpener: Send + Sync + 'static {
    /// Opens the link.
    fn open(&self) -> BoxFuture<'_, Result<SerialStream, LinkError>>;
    /// How it is reached, for the start-up log line.
    fn describe(&self) -> String;
}

/// Opens (and reopens) a CAN link.
pub trait CanOpener: Send + Sync + 'static {
    /// Opens the link: its sending and receiving halves.
    fn open(&self) -> BoxFuture<'_, Result<(CanTx, CanRx), LinkError>>;
    /// How it is reached, for the start-up log line.
    fn describe(&self) -> String;
}

/// A serial port by path and baud rate, through tokio-serial on a thread of its own.
#[derive(Debug, Clone)]
pub(crate) struct SerialPort {
    /// Device path.
    pub path: String,
    /// Baud rate.
    pub baud: u32,
}

impl SerialOpener for SerialPort {
    fn open(&self) -> BoxFuture<'_, Result<SerialStream, LinkError>> {
        Box::pin(async move {
            // Read and written on a thread of its own: a tty can hold the thread that reads
            // or polls it in the kernel, and the runtime's other tasks must go on meanwhile.
            let s = ratebench_link::open_serial_thread(&self.path, self.baud).await?;
            Ok(Box::new(s) as SerialStream)
        })
    }
    fn describe(&self) -> String {
        format!("serial {} @ {} baud", self.path, self.baud)
    }
}

/// A CAN bus from its config (SocketCAN or slcan), through `ratebench-link`.
#[derive(Debug, Clone)]
pub(crate) struct CanByConfig(pub CanLinkConfig);

impl CanOpener for CanByConfig {
    fn open(&self) -> BoxFuture<'_, Result<(CanTx, CanRx), LinkError>> {
        Box::pin(ratebench_link::open_can(&self.0))
    }
    fn describe(&self) -> String {
        self.0.describe()
    }
}

/// A port on an in-memory bus (the in-process virtual bench, tests).
#[derive(Debug, Clone)]
pub struct CanMemory(pub MemoryBus);

impl CanOpener for CanMemory {
    fn open(&self) -> BoxFuture<'_, Result<(CanTx, CanRx), LinkError>> {
        let ports = self.0.open();
        Box::pin(async move { Ok(ports) })
    }
    fn describe(&self) -> String {
        "in-memory CAN bus".to_string()
    }
}

/// A serial link: its config entry and how to open it.
pub struct SerialLink {
    /// The `[[service.serial]]` entry.
    pub config: SerialConfig,
    /// How to open it.
    pub opener: Box<dyn SerialOpener>,
}

/// Every link the service reads.
#[derive(Default)]
pub struct Links {
    /// KVH IMUs.
    pub serial: Vec<SerialLink>,
    /// The CAN bus (needed for the drive).
    pub can: Option<Box<dyn CanOpener>>,
    /// The virtual bench's truth (`run --virtual` only): `/status` shows it and a recording
    /// gets `truth.csv` ([`crate::truth`]).
    pub truth: Option<crate::truth::TruthFn>,
    /// A tap on the CAN link for a device under test ([`crate::dut_tap`]).
    pub can_tap: Option<crate::dut_tap::CanTap>,
}

impl Links {
    /// The links the configuration names, opened by path / interface. A CAN section without
    /// `link` gives no CAN opener here (the caller supplies one, e.g. a memory bus).
    pub fn from_settings(settings: &Settings) -> Links {
        let serial = settings
            .service
            .serial
            .iter()
            .map(|c| SerialLink {
                config: c.clone(),
                opener: Box::new(SerialPort {
                    path: c.path.clone(),
                    baud: c.baud,
                }) as Box<dyn SerialOpener>,
            })
            .collect();
        let can = settings
            .service
            .can
            .as_ref()
            .and_then(|c| c.link.clone())
            .map(|l| Box::new(CanByConfig(l)) as Box<dyn CanOpener>);
        Links {
            serial,
            can,
            truth: None,
            can_tap: None,
        }
    }
}

/// Turns a KVH link's bytes into samples (live, in replay, and in the measurement tests that
/// stamp a recording again).
#[derive(Debug, Clone)]
pub struct KvhSamples {
    decoder: StreamDecoder,
    map: ChannelMap,
    gyro_to_bench: f64,
}

impl KvhSamples {
    /// A decoder for the link `config`, giving gyro values in `gyro_unit` (the bench's).
    pub fn new(config: &SerialConfig, gyro_unit: RateUnit) -> Self {
        let formats = match config.format {
            KvhFormat::A => Formats::OnlyA,
            KvhFormat::B => Formats::OnlyB,
            KvhFormat::Any => Formats::Both,
        };
        let angle = match config.gyro_angle_unit {
            AngleUnit::Rad => 1.0,
            AngleUnit::Deg => std::f64::consts::PI / 180.0,
        };
        let per_s = match config.gyro_output {
            GyroOutput::Rate => 1.0,
            GyroOutput::DeltaAngle => config.sample_rate_hz,
        };
        KvhSamples {
            decoder: StreamDecoder::new(Decoder::with_formats(formats)),
            map: config.channels,
            gyro_to_bench: angle * per_s / gyro_unit.to_rad_per_s(),
        }
    }

    /// Decodes one read received at `t_us`, appending its samples to `out`.
    pub fn feed(&mut self, bytes: &[u8], t_us: u64, out: &mut Vec<Sample>) {
        let map = self.map;
        let k = self.gyro_to_bench;
        self.decoder.feed(bytes, |frame| {
            let s = map.sample(&frame);
            let device_us = frame.timestamp_us.map(u64::from);
            let mut push = |channel, v: Option<f32>, scale: f64| {
                if let Some(v) = v {
                    out.push(Sample {
                        channel,
                        t_us,
                        device_us,
                        value: f64::from(v) * scale,
                        time_u_s: None,
                    });
                }
            };
            push(Channel::Gyro, s.gyro, k);
            push(Channel::Tangential, s.tangential, 1.0);
            push(Channel::Centripetal, s.centripetal, 1.0);
        });
    }

    /// The link was reopened: a frame cut by the break is dropped, sequence tracking restarts.
    pub fn reopened(&mut self) {
        self.decoder.finish();
        self.decoder.decoder_mut().reset_sequence();
    }

    /// The decoder's counters.
    pub fn stats(&self) -> &DecoderStats {
        self.decoder.stats()
    }
}

/// What one CAN frame meant.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum CanMessage {
    /// Samples (encoder angle, accelerometers).
    Samples(Vec<Sample>),
    /// The drive's TPDO updated its feedback.
    Drive,
    /// A heartbeat.
    Heartbeat(Heartbeat),
    /// An emergency message.
    Emcy(Emcy),
    /// A frame the service does not use (SYNC, other nodes' PDOs, ...).
    Other,
    /// A frame for the service that does not decode: what was wrong.
    Bad(String),
}

/// Stamps the samples `msg` of a frame received at `t_rx_us` (its receipt time as the store
/// took it, strictly after `cut_us`, the end of the latest window cut) by the SYNC it answers
/// ([`SyncClock::stamp`]). Returns the stamp; on [`Stamp::Late`] and
/// [`Stamp::SlowRoundTrip`] the samples are removed. The same function stamps live and in
/// replay.
pub(crate) fn stamp_samples(
    clock: &mut SyncClock,
    frame: &CanFrame,
    (t_rx_us, cut_us): (u64, u64),
    msg: &mut CanMessage,
) -> Option<Stamp> {
    let CanMessage::Samples(samples) = msg else {
        return None;
    };
    let cob = standard_data_id(frame)?;
    let stamp = clock.stamp(cob, t_rx_us, cut_us);
    let Some(t) = stamp.time_us() else {
        samples.clear();
        return Some(stamp);
    };
    let angle = samples
        .iter()
        .find(|s| s.channel == Channel::Encoder)
        .map(|s| s.value);
    let (t, time_u_s) = match stamp {
        Stamp::Sync { excess_us, .. } => match clock.encoder_time(cob, t, excess_us, angle) {
            Some((shift_us, u_s)) => (t + shift_us, Some(u_s)),
            None => (t, None),
        },
        _ => (t, None),
    };
    for s in samples.iter_mut() {
        s.t_us = t;
        s.time_u_s = time_u_s;
    }
    Some(stamp)
}

/// The bench's encoder channel's `time_jitter_s`, s (0 without one).
fn encoder_jitter_s(settings: &Settings) -> f64 {
    settings
        .bench
        .channels
        .encoder
        .as_ref()
        .map_or(0.0, |m| m.time_jitter_s)
}

/// The learned latch-time law's prior: the round-trip model's constants ([`ROUND_TRIP_SHIFT`],
/// [`ROUND_TRIP_U`]) and the encoder channel's `time_jitter_s`, with its angles' random error
/// (quantisation included); `None` without an encoder channel whose sigma is known (the
/// configuration's check refuses `"learned"` then).
pub fn latch_prior(settings: &Settings) -> Option<LatchPrior> {
    let m = settings.bench.channels.encoder.as_ref()?;
    let sigma_rad =
        ratebench_estimator::channels::EncoderChannel::from_model(m, None)?.random_sigma()?;
    Some(LatchPrior {
        shift: ROUND_TRIP_SHIFT.0 as f64 / ROUND_TRIP_SHIFT.1 as f64,
        jitter_us: m.time_jitter_s * 1e6,
        spread: ROUND_TRIP_U,
        sigma_rad,
    })
}

/// Sorts CAN frames by COB-ID and decodes them.
#[derive(Debug, Clone)]
pub(crate) struct CanDispatch {
    encoder: Option<(Encoder, EncoderConfig)>,
    accel: Option<AccelConfig>,
    drive_tpdo: [(u16, PdoMapping); 2],
    /// The drive's latest feedback.
    pub feedback: Option<DriveFeedback>,
    /// How the samples are stamped (the SYNC clock's configuration).
    pub stamping: SyncStamping,
}

impl CanDispatch {
    /// A dispatcher for the nodes of the configuration.
    pub fn new(
        encoder: Option<EncoderConfig>,
        accel: Option<AccelConfig>,
        drive: NodeId,
        tpdo1: PdoMapping,
        tpdo2: PdoMapping,
    ) -> Result<Self, ratebench_canopen::Error> {
        let encoder = match encoder {
            Some(c) => Some((Encoder::new(c.clone())?, c)),
            None => None,
        };
        Ok(CanDispatch {
            encoder,
            accel,
            drive_tpdo: [
                (PdoId::tpdo(1, drive)?.cob_id(), tpdo1),
                (PdoId::tpdo(2, drive)?.cob_id(), tpdo2),
            ],
            feedback: None,
            stamping: SyncStamping::default(),
        })
    }

    /// The dispatcher of the nodes `settings` configures, stamping as it says
    /// (`[service.can] stamp`, `sync_counter`, `tpdo_sync`, `sync_rate_hz`).
    pub fn from_settings(settings: &Settings) -> Result<Self, ratebench_canopen::Error> {
        let can = settings.service.can.as_ref();
        let mut d = CanDispatch::new(
            can.and_then(|c| c.encoder.clone()),
            can.and_then(|c| c.accelerometer),
            settings.drive_node,
            settings.drive_pdos[2].clone(),
            settings.drive_pdos[3].clone(),
        )?;
        if let Some(c) = can {
            d.stamping = SyncStamping {
                mode: c.stamp,
                counter_overflow: c.sync_counter,
                tpdos: c.tpdo_sync.clone(),
                period_us: (1e6 / c.sync_rate_hz).round() as u64,
                latency_us: (c.latency_s * 1e6).round() as u64,
                round_trip_margin_us: c.round_trip_margin_us(),
                tpdo_margins_us: c.tpdo_round_trip_margins_us(),
                time_u_cob_id: c.time_u_cob_id(),
                time_jitter_s: encoder_jitter_s(settings),
                learn: (c.encoder_time_u == EncoderTimeU::Learned)
                    .then(|| latch_prior(settings))
                    .flatten(),
            };
        }
        Ok(d)
    }

    /// The same, stamping in `mode` (a recording's `can_stamps`).
    pub fn with_mode(mut self, mode: CanStamp) -> Self {
        self.stamping.mode = mode;
        self
    }

    /// The same, with the round-trip margin `margin_us` (a recording's
    /// `round_trip_margin_us`; `None`, no round-trip check, the per-TPDO margins of the
    /// configuration dropped too: recordings made before the check).
    pub fn with_round_trip_margin(mut self, margin_us: Option<u64>) -> Self {
        self.stamping.round_trip_margin_us = margin_us;
        if margin_us.is_none() {
            self.stamping.tpdo_margins_us.clear();
        }
        self
    }

    /// The same, with the encoder's samples given a time uncertainty as `time_u` says (a
    /// recording's `encoder_time_u`; `"off"` for recordings made before it), the learned
    /// law's prior from `settings`.
    pub fn with_time_u(mut self, time_u: EncoderTimeU, settings: &Settings) -> Self {
        self.stamping.time_u_cob_id = match (time_u, &self.encoder) {
            (EncoderTimeU::Off, _) | (_, None) => None,
            (_, Some((enc, _))) => Some(enc.cob_id()),
        };
        self.stamping.learn = match time_u {
            EncoderTimeU::Learned => latch_prior(settings),
            _ => None,
        };
        self
    }

    /// Decodes `frame` received at `t_us`.
    pub fn dispatch(&mut self, frame: &CanFrame, t_us: u64) -> CanMessage {
        let Some(id) = standard_data_id(frame) else {
            return CanMessage::Other;
        };
        if let Some((enc, cfg)) = &self.encoder
            && id == enc.cob_id()
        {
            return match enc.decode(frame) {
                Ok(Some(r)) => CanMessage::Samples(vec![Sample {
                    channel: Channel::Encoder,
                    t_us,
                    device_us: None,
                    value: position_to_angle(r.position, cfg.units_per_revolution),
                    time_u_s: None,
                }]),
                Ok(None) => CanMessage::Other,
                Err(e) => CanMessage::Bad(format!("encoder TPDO {id:#05x}: {e}")),
            };
        }
        if let Some(acc) = &self.accel
            && id == acc.cob_id()
        {
            return match acc.decode(frame) {
                Ok(Some(r)) => CanMessage::Samples(vec![
                    Sample {
                        channel: Channel::Tangential,
                        t_us,
                        device_us: None,
                        value: r.tangential,
                        time_u_s: None,
                    },
                    Sample {
                        channel: Channel::Centripetal,
                        t_us,
                        device_us: None,
                        value: r.centripetal,
                        time_u_s: None,
                    },
                ]),
                Ok(None) => CanMessage::Other,
                Err(e) => CanMessage::Bad(format!("accelerometer TPDO {id:#05x}: {e}")),
            };
        }
        for (cob, mapping) in &self.drive_tpdo {
            if id == *cob {
                return match mapping.unpack(frame) {
                    Ok(values) => {
                        self.feedback
                            .get_or_insert_with(DriveFeedback::default)
                            .apply(mapping, &values);
                        CanMessage::Drive
                    }
                    Err(e) => CanMessage::Bad(format!("drive TPDO {id:#05x}: {e}")),
                };
            }
        }
        if id > HEARTBEAT_BASE && id <= HEARTBEAT_BASE + 127 {
            return match Heartbeat::decode(frame) {
                Ok(hb) => CanMessage::Heartbeat(hb),
                Err(e) => CanMessage::Bad(format!("heartbeat {id:#05x}: {e}")),
            };
        }
        if id > EMCY_BASE && id <= EMCY_BASE + 127 {
            return match Emcy::decode(frame) {
                Ok(e) => CanMessage::Emcy(e),
                Err(e) => CanMessage::Bad(format!("EMCY {id:#05x}: {e}")),
            };
        }
        CanMessage::Other
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratebench_kvh::{Frame, Sequence, Status};

    fn kvh_frame(gyro_z: f32, seq: u8, ts: Option<u32>) -> Vec<u8> {
        let f = Frame {
            gyro: [0.0, 0.0, gyro_z],
            accel: [0.01, 0.02, 1.0],
            status: Status::NORMAL,
            sequence: Sequence::wrapping(u64::from(seq)),
            temperature: 25,
            timestamp_us: ts,
        };
        let mut v = Vec::new();
        f.encode(&mut v);
        v
    }

    fn serial(output: &str, unit: &str) -> SerialConfig {
        toml::from_str(&format!(
            "path = \"/dev/x\"\ngyro_output = \"{output}\"\ngyro_angle_unit = \"{unit}\"\nsample_rate_hz = 500\nchannels = {{ gyro = \"gyro_z\", tangential = \"accel_x\", centripetal = \"accel_y\" }}"
        ))
        .unwrap()
    }

    #[test]
    fn kvh_bytes_become_samples_in_the_bench_unit() {
        let mut k = KvhSamples::new(&serial("delta-angle", "deg"), RateUnit::DegPerSecond);
        let mut bytes = kvh_frame(0.01, 0, Some(1234));
        bytes.extend([0xAA, 0x55]); // garbage between frames
        bytes.extend(kvh_frame(0.02, 1, Some(1234 + 2000)));
        let mut out = Vec::new();
        // Split mid-frame: the second half completes it.
        k.feed(&bytes[..50], 7, &mut out);
        k.feed(&bytes[50..], 9, &mut out);
        assert_eq!(out.len(), 6);
        // 0.01° per 1/500 s = 5 °/s.
        assert!((out[0].value - 5.0).abs() < 1e-4, "{:?}", out[0]);
        assert_eq!((out[0].t_us, out[0].device_us), (7, Some(1234)));
        assert_eq!(out[1].channel, Channel::Tangential);
        assert!((out[2].value - 0.02).abs() < 1e-7);
        assert_eq!(out[3].t_us, 9);
        assert_eq!(k.stats().bytes_skipped, 2);
        // A corrupted frame gives nothing and is counted.
        let mut bad = kvh_frame(0.03, 2, Some(0));
        bad[10] ^= 0xFF;
        out.clear();
        k.feed(&bad, 11, &mut out);
        assert!(out.is_empty());
        assert_eq!(k.stats().crc_errors, 1);
    }

    #[test]
    fn kvh_rate_in_rad_is_converted_to_deg_per_hour() {
        let mut k = KvhSamples::new(&serial("rate", "rad"), RateUnit::DegPerHour);
        let mut out = Vec::new();
        k.feed(&kvh_frame(1e-5, 0, None), 0, &mut out);
        let expect = 1e-5f32 as f64 / RateUnit::DegPerHour.to_rad_per_s();
        assert!((out[0].value - expect).abs() < 1e-9 * expect.abs());
        assert_eq!(out[0].device_us, None);
    }

    #[test]
    fn can_frames_are_sorted_by_cob_id() {
        use ratebench_canopen::cia402;
        use ratebench_canopen::cia406::EncoderReading;
        let node = |n| NodeId::new(n).unwrap();
        let enc_cfg = EncoderConfig::new(node(5));
        let enc = Encoder::new(enc_cfg.clone()).unwrap();
        let mut d = CanDispatch::new(
            Some(enc_cfg),
            None,
            node(1),
            PdoMapping::from_raw(&cia402::DEFAULT_TPDO1).unwrap(),
            PdoMapping::from_raw(&cia402::DEFAULT_TPDO2).unwrap(),
        )
        .unwrap();
        let f: CanFrame = enc
            .encode(&EncoderReading {
                position: 1 << 15,
                speed: None,
            })
            .unwrap();
        match d.dispatch(&f, 3) {
            CanMessage::Samples(s) => {
                assert!((s[0].value - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
            }
            other => panic!("{other:?}"),
        }
        let m = PdoMapping::from_raw(&cia402::DEFAULT_TPDO1).unwrap();
        let fb = DriveFeedback {
            statusword: 0x27,
            torque: -100,
            mode_display: 10,
            ..Default::default()
        };
        let f: CanFrame = m.pack_frame(0x181, &fb.raw_values(&m).unwrap()).unwrap();
        assert_eq!(d.dispatch(&f, 4), CanMessage::Drive);
        assert_eq!(d.feedback.unwrap().torque, -100);
        let short: CanFrame = ratebench_canopen::build_frame(0x181, &[0x27]).unwrap();
        assert!(matches!(d.dispatch(&short, 5), CanMessage::Bad(m) if m.contains("0x181")));
        let e = Emcy {
            node: node(1),
            error_code: 0x2310,
            error_register: 1,
            vendor: [0; 5],
        };
        let f: CanFrame = e.encode().unwrap();
        assert_eq!(d.dispatch(&f, 6), CanMessage::Emcy(e));
        let sync: CanFrame = ratebench_canopen::build_frame(0x080, &[]).unwrap();
        assert_eq!(d.dispatch(&sync, 7), CanMessage::Other);
    }
}
