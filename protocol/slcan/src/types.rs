//! Small value types of the protocol: bit rates, time stamps, status flags, bus state.

/// A CAN bit rate selectable with `S0`..`S8`.
///
/// `S7` is 800 kbit/s, as in the Lawicel CANUSB manual and the Linux slcan driver (python-can
/// maps `S7` to 750 kbit/s; that is python-can's choice, not the protocol's).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Bitrate {
    /// `S0`: 10 kbit/s.
    K10,
    /// `S1`: 20 kbit/s.
    K20,
    /// `S2`: 50 kbit/s.
    K50,
    /// `S3`: 100 kbit/s.
    K100,
    /// `S4`: 125 kbit/s.
    K125,
    /// `S5`: 250 kbit/s.
    K250,
    /// `S6`: 500 kbit/s.
    K500,
    /// `S7`: 800 kbit/s.
    K800,
    /// `S8`: 1 Mbit/s.
    M1,
}

impl Bitrate {
    /// All bit rates, in code order (`ALL[n]` is `Sn`).
    pub const ALL: [Bitrate; 9] = [
        Bitrate::K10,
        Bitrate::K20,
        Bitrate::K50,
        Bitrate::K100,
        Bitrate::K125,
        Bitrate::K250,
        Bitrate::K500,
        Bitrate::K800,
        Bitrate::M1,
    ];

    /// The digit after `S` (0..=8).
    pub fn code(self) -> u8 {
        match self {
            Bitrate::K10 => 0,
            Bitrate::K20 => 1,
            Bitrate::K50 => 2,
            Bitrate::K100 => 3,
            Bitrate::K125 => 4,
            Bitrate::K250 => 5,
            Bitrate::K500 => 6,
            Bitrate::K800 => 7,
            Bitrate::M1 => 8,
        }
    }

    /// The bit rate for the digit after `S`, or `None` above 8.
    pub fn from_code(code: u8) -> Option<Bitrate> {
        Bitrate::ALL.get(usize::from(code)).copied()
    }

    /// Bits per second.
    pub fn bits_per_second(self) -> u32 {
        match self {
            Bitrate::K10 => 10_000,
            Bitrate::K20 => 20_000,
            Bitrate::K50 => 50_000,
            Bitrate::K100 => 100_000,
            Bitrate::K125 => 125_000,
            Bitrate::K250 => 250_000,
            Bitrate::K500 => 500_000,
            Bitrate::K800 => 800_000,
            Bitrate::M1 => 1_000_000,
        }
    }

    /// The bit rate with exactly this many bits per second, if slcan has a code for it.
    pub fn from_bits_per_second(bps: u32) -> Option<Bitrate> {
        Bitrate::ALL
            .iter()
            .copied()
            .find(|b| b.bits_per_second() == bps)
    }
}

/// A frame time stamp: milliseconds, rolling over at 60000 (`0xEA60`), sent as 4 hex digits
/// after the data when time stamps are on (`Z1`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Timestamp(u16);

impl Timestamp {
    /// The roll-over point: time stamps are `0..PERIOD_MS`.
    pub const PERIOD_MS: u16 = 60_000;

    /// A time stamp, or `None` if `ms` is 60000 or more.
    pub fn new(ms: u16) -> Option<Timestamp> {
        (ms < Self::PERIOD_MS).then_some(Timestamp(ms))
    }

    /// The time stamp of a running millisecond clock (taken modulo 60000).
    pub fn from_millis(ms: u64) -> Timestamp {
        // The remainder is below 60000 and so fits a u16.
        Timestamp((ms % u64::from(Self::PERIOD_MS)) as u16)
    }

    /// Milliseconds, `0..60000`.
    pub fn millis(self) -> u16 {
        self.0
    }

    /// Milliseconds from `earlier` to `self`, assuming less than one period passed.
    pub fn since(self, earlier: Timestamp) -> u16 {
        if self.0 >= earlier.0 {
            self.0 - earlier.0
        } else {
            Self::PERIOD_MS - earlier.0 + self.0
        }
    }
}

/// The reply to `F`: the adapter's status flags (two hex digits, Lawicel CANUSB meaning).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct StatusFlags(pub u8);

impl StatusFlags {
    /// Bit 0: receive FIFO full.
    pub const RX_FIFO_FULL: u8 = 0x01;
    /// Bit 1: transmit FIFO full.
    pub const TX_FIFO_FULL: u8 = 0x02;
    /// Bit 2: error warning.
    pub const ERROR_WARNING: u8 = 0x04;
    /// Bit 3: data overrun.
    pub const DATA_OVERRUN: u8 = 0x08;
    /// Bit 5: error passive.
    pub const ERROR_PASSIVE: u8 = 0x20;
    /// Bit 6: arbitration lost.
    pub const ARBITRATION_LOST: u8 = 0x40;
    /// Bit 7: bus error.
    pub const BUS_ERROR: u8 = 0x80;

    /// Whether every bit of `mask` is set.
    pub fn contains(self, mask: u8) -> bool {
        self.0 & mask == mask
    }
}

/// The controller state in a state report (`sa`, `sw`, `sp`, `sb`; Linux slcan extension).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BusState {
    /// `a`: error active.
    ErrorActive,
    /// `w`: error warning.
    ErrorWarning,
    /// `p`: error passive.
    ErrorPassive,
    /// `b`: bus off.
    BusOff,
}

impl BusState {
    pub(crate) fn letter(self) -> u8 {
        match self {
            BusState::ErrorActive => b'a',
            BusState::ErrorWarning => b'w',
            BusState::ErrorPassive => b'p',
            BusState::BusOff => b'b',
        }
    }

    pub(crate) fn from_letter(b: u8) -> Option<BusState> {
        Some(match b {
            b'a' => BusState::ErrorActive,
            b'w' => BusState::ErrorWarning,
            b'p' => BusState::ErrorPassive,
            b'b' => BusState::BusOff,
            _ => return None,
        })
    }
}

/// One cause in a bus error report (`e<n><causes>`; Linux slcan extension).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BusErrorKind {
    /// `a`: no acknowledgement.
    Ack,
    /// `b`: bit 0 error (the controller could not send a dominant bit).
    Bit0,
    /// `B`: bit 1 error (the controller could not send a recessive bit).
    Bit1,
    /// `c`: CRC error.
    Crc,
    /// `f`: form error.
    Form,
    /// `o`: receive overrun.
    RxOverrun,
    /// `O`: transmit overrun.
    TxOverrun,
    /// `s`: stuff error.
    Stuff,
}

impl BusErrorKind {
    pub(crate) fn letter(self) -> u8 {
        match self {
            BusErrorKind::Ack => b'a',
            BusErrorKind::Bit0 => b'b',
            BusErrorKind::Bit1 => b'B',
            BusErrorKind::Crc => b'c',
            BusErrorKind::Form => b'f',
            BusErrorKind::RxOverrun => b'o',
            BusErrorKind::TxOverrun => b'O',
            BusErrorKind::Stuff => b's',
        }
    }

    pub(crate) fn from_letter(b: u8) -> Option<BusErrorKind> {
        Some(match b {
            b'a' => BusErrorKind::Ack,
            b'b' => BusErrorKind::Bit0,
            b'B' => BusErrorKind::Bit1,
            b'c' => BusErrorKind::Crc,
            b'f' => BusErrorKind::Form,
            b'o' => BusErrorKind::RxOverrun,
            b'O' => BusErrorKind::TxOverrun,
            b's' => BusErrorKind::Stuff,
            _ => return None,
        })
    }
}
