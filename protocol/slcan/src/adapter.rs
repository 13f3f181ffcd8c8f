//! The adapter's channel state: what a Lawicel-style adapter answers to each command.

use embedded_can::Frame;

use crate::command::Command;
use crate::message::Message;
use crate::types::{Bitrate, StatusFlags, Timestamp};

/// How the channel is open.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OpenMode {
    /// `O`: normal (acknowledges and transmits).
    Normal,
    /// `L`: listen-only (neither acknowledges nor transmits).
    ListenOnly,
}

/// What the adapter does about one command: the reply to send the host, and a frame to put
/// on the bus, if any.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Reaction<F> {
    /// The reply line.
    pub reply: Message<F>,
    /// A frame to transmit on the bus (only for an accepted [`Command::Transmit`]).
    pub transmit: Option<F>,
}

/// The state of an slcan adapter's channel, following the Lawicel CANUSB rules:
///
/// - `O` / `L` need a bit rate (`Sn` or `sxxyy`) and a closed channel, else BEL;
/// - `C` needs an open channel, else BEL;
/// - `Sn`, `sxxyy`, `Z0`/`Z1` need a closed channel, else BEL;
/// - a frame is transmitted only when open in normal mode (reply `z` / `Z`), else BEL;
/// - `V`, `N`, `F` are answered in any state; `F` clears the flags it reports;
/// - a bare CR is answered with CR.
///
/// ```
/// use ratebench_slcan::{Adapter, Bitrate, Command, Message};
/// use socketcan::CanFrame;
///
/// let mut a = Adapter::new("1013", "RB01");
/// assert_eq!(a.handle(Command::<CanFrame>::Open).reply, Message::Nack); // no bit rate yet
/// assert_eq!(a.handle(Command::<CanFrame>::SetBitrate(Bitrate::K500)).reply, Message::Ack);
/// assert_eq!(a.handle(Command::<CanFrame>::Open).reply, Message::Ack);
/// ```
#[derive(Debug, Clone)]
pub struct Adapter {
    open: Option<OpenMode>,
    bitrate: Option<Bitrate>,
    btr: Option<(u8, u8)>,
    timestamps: bool,
    version: String,
    serial: String,
    status: StatusFlags,
}

impl Adapter {
    /// A closed adapter with no bit rate, time stamps off, answering `V` and `N` with these
    /// texts (1..=16 ASCII letters or digits each; others make those replies fail to encode).
    pub fn new(version: &str, serial: &str) -> Adapter {
        Adapter {
            open: None,
            bitrate: None,
            btr: None,
            timestamps: false,
            version: version.to_owned(),
            serial: serial.to_owned(),
            status: StatusFlags::default(),
        }
    }

    /// The same adapter with a bit rate already selected, as an adapter that remembers its
    /// last setting is (so a host that only sends `O`, like `slcand -o` without `-s`, can
    /// open it).
    pub fn with_bitrate(mut self, bitrate: Bitrate) -> Adapter {
        self.bitrate = Some(bitrate);
        self
    }

    /// How the channel is open, or `None` when closed.
    pub fn open_mode(&self) -> Option<OpenMode> {
        self.open
    }

    /// The standard bit rate last selected with `Sn` (`None` if none, or after `sxxyy`).
    pub fn bitrate(&self) -> Option<Bitrate> {
        self.bitrate
    }

    /// The BTR0/BTR1 values last set with `sxxyy` (`None` if none, or after `Sn`).
    pub fn btr(&self) -> Option<(u8, u8)> {
        self.btr
    }

    /// Whether received frames carry time stamps (`Z1`).
    pub fn timestamps(&self) -> bool {
        self.timestamps
    }

    /// Sets status flags (as the bus emulation sees overruns or errors); `F` reports and
    /// clears them.
    pub fn raise_status(&mut self, flags: u8) {
        self.status.0 |= flags;
    }

    /// Applies one command and returns the reply (and the frame to transmit, if any).
    pub fn handle<F: Frame>(&mut self, cmd: Command<F>) -> Reaction<F> {
        let closed = self.open.is_none();
        let ok = |b: bool| if b { Message::Ack } else { Message::Nack };
        let reply = match cmd {
            Command::Empty => Message::Ack,
            Command::Open | Command::ListenOnly => {
                let can = closed && (self.bitrate.is_some() || self.btr.is_some());
                if can {
                    self.open = Some(if matches!(cmd, Command::Open) {
                        OpenMode::Normal
                    } else {
                        OpenMode::ListenOnly
                    });
                }
                ok(can)
            }
            Command::Close => {
                let can = !closed;
                self.open = None;
                ok(can)
            }
            Command::SetBitrate(b) => {
                if closed {
                    self.bitrate = Some(b);
                    self.btr = None;
                }
                ok(closed)
            }
            Command::SetBtr { btr0, btr1 } => {
                if closed {
                    self.btr = Some((btr0, btr1));
                    self.bitrate = None;
                }
                ok(closed)
            }
            Command::Timestamps(on) => {
                if closed {
                    self.timestamps = on;
                }
                ok(closed)
            }
            Command::ReadVersion => Message::Version(self.version.clone()),
            Command::ReadSerial => Message::Serial(self.serial.clone()),
            Command::ReadStatus => {
                let s = self.status;
                self.status = StatusFlags::default();
                Message::Status(s)
            }
            Command::Transmit(frame) => {
                if self.open == Some(OpenMode::Normal) {
                    let extended = frame.is_extended();
                    return Reaction {
                        reply: Message::TransmitAck { extended },
                        transmit: Some(frame),
                    };
                }
                Message::Nack
            }
        };
        Reaction {
            reply,
            transmit: None,
        }
    }

    /// The line to send the host for a frame seen on the bus at `now_ms` (any running
    /// millisecond clock), or `None` while the channel is closed.
    pub fn received<F: Frame>(&self, frame: F, now_ms: u64) -> Option<Message<F>> {
        self.open?;
        Some(Message::Frame {
            frame,
            timestamp: self.timestamps.then(|| Timestamp::from_millis(now_ms)),
        })
    }
}
