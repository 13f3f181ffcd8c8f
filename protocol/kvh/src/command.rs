//! The KVH 1775's ASCII commands and its BIT message (technical manual §7, §8 and §5.3), both
//! sides, without IO.
//!
//! - Commands are ASCII lines ending in CR, LF or both; case-insensitive; `=` commands, `?`
//!   queries, parameters after commas. [`Command::parse`] reads one line; [`Command::line`]
//!   writes one (upper case, `\r\n`).
//! - Replies ([`Reply`]): a command is answered by itself without the `=` (`=DR,500` →
//!   `DR,500`), a query by its text without the `?` and the answer (`?DR` → `DR,1000`). In
//!   configuration mode an unknown command, or a known one with a parameter out of range, is
//!   answered `INVALID,` and the line received.
//! - `?BIT` is answered by the binary BIT message ([`BitMessage`]): header `FE 81 00 AA`, six
//!   test-result bytes (1 = pass; bit 7 of each is reserved, 0: `7F` is all passed), and a
//!   checksum, the sum of the ten bytes before it modulo 256 (the manual's all-pass example,
//!   `FE 81 00 AA 7F 7F 7F 7F 7F 7F 23`, checks out this way).
//!
//! Modes: in normal mode the device sends binary frames and acts on `=CONFIG,1` and `?BIT`
//! only (other input is ignored); in configuration mode (`=CONFIG,1`) the binary output stops
//! and every command is answered; `=CONFIG,0` returns to normal mode, at the data rate set.

use crate::Error;

/// Header of the BIT message (`?BIT`).
pub const BIT_HEADER: u32 = 0xFE81_00AA;
/// Length of the BIT message: header, 6 bytes, checksum.
pub const BIT_LEN: usize = 11;
/// The data rates `=DR` accepts, Hz.
pub const DATA_RATES: [u16; 12] = [1, 5, 10, 25, 50, 100, 250, 500, 750, 1000, 3600, 5000];
/// The baud rates `=BAUD` accepts.
pub const BAUD_RATES: [u32; 9] = [
    9600, 19200, 38400, 57600, 115_200, 460_800, 576_000, 921_600, 4_147_200,
];

/// One command or query.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Command {
    /// `=CONFIG,1` (enter configuration mode) or `=CONFIG,0` (leave it).
    Config(bool),
    /// `?CONFIG`.
    QueryConfig,
    /// `?BIT`: the BIT message.
    Bit,
    /// `=DR,<rate>`, Hz (one of [`DATA_RATES`]).
    SetDataRate(u16),
    /// `?DR`.
    QueryDataRate,
    /// `=BAUD,<rate>` (one of [`BAUD_RATES`]).
    SetBaud(u32),
    /// `?BAUD`.
    QueryBaud,
    /// `?TEMP`: the temperature, °C.
    QueryTemp,
}

/// Why a line is not a command the device accepts.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CommandError {
    /// Not a command of this device.
    Unknown(String),
    /// A known command with a parameter it does not accept.
    BadParameter {
        /// The command, upper case, without prefix.
        command: &'static str,
        /// The parameter received.
        value: String,
        /// What is allowed.
        allowed: String,
    },
}

impl core::fmt::Display for CommandError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Unknown(l) => write!(f, "unknown command {l:?}"),
            Self::BadParameter {
                command,
                value,
                allowed,
            } => write!(
                f,
                "{command}: parameter {value:?} not accepted, allowed {allowed}"
            ),
        }
    }
}

fn list<T: core::fmt::Display>(v: &[T]) -> String {
    v.iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join("|")
}

impl Command {
    /// Parses one line (its CR/LF already stripped or not).
    pub fn parse(line: &str) -> Result<Self, CommandError> {
        let l = line.trim_matches(|c| c == '\r' || c == '\n' || c == ' ');
        let up = l.to_ascii_uppercase();
        let mut parts = up.split(',');
        let head = parts.next().unwrap_or("");
        let args: Vec<&str> = parts.collect();
        let unknown = || CommandError::Unknown(l.to_string());
        let one = |command: &'static str, allowed: String| -> Result<&str, CommandError> {
            match args.as_slice() {
                [a] => Ok(*a),
                _ => Err(CommandError::BadParameter {
                    command,
                    value: args.join(","),
                    allowed,
                }),
            }
        };
        let bad =
            |command: &'static str, value: &str, allowed: String| CommandError::BadParameter {
                command,
                value: value.to_string(),
                allowed,
            };
        match head {
            "=CONFIG" => match one("CONFIG", "0|1".into())? {
                "0" => Ok(Self::Config(false)),
                "1" => Ok(Self::Config(true)),
                v => Err(bad("CONFIG", v, "0|1".into())),
            },
            "?CONFIG" if args.is_empty() => Ok(Self::QueryConfig),
            "?BIT" if args.is_empty() => Ok(Self::Bit),
            "=DR" => {
                let v = one("DR", list(&DATA_RATES))?;
                v.parse::<u16>()
                    .ok()
                    .filter(|r| DATA_RATES.contains(r))
                    .map(Self::SetDataRate)
                    .ok_or_else(|| bad("DR", v, list(&DATA_RATES)))
            }
            "?DR" if args.is_empty() => Ok(Self::QueryDataRate),
            "=BAUD" => {
                let v = one("BAUD", list(&BAUD_RATES))?;
                v.parse::<u32>()
                    .ok()
                    .filter(|r| BAUD_RATES.contains(r))
                    .map(Self::SetBaud)
                    .ok_or_else(|| bad("BAUD", v, list(&BAUD_RATES)))
            }
            "?BAUD" if args.is_empty() => Ok(Self::QueryBaud),
            "?TEMP" if args.is_empty() => Ok(Self::QueryTemp),
            _ => Err(unknown()),
        }
    }

    /// The command as a line a host sends (upper case, CR LF).
    pub fn line(&self) -> String {
        let s = match self {
            Self::Config(on) => format!("=CONFIG,{}", u8::from(*on)),
            Self::QueryConfig => "?CONFIG".into(),
            Self::Bit => "?BIT".into(),
            Self::SetDataRate(r) => format!("=DR,{r}"),
            Self::QueryDataRate => "?DR".into(),
            Self::SetBaud(b) => format!("=BAUD,{b}"),
            Self::QueryBaud => "?BAUD".into(),
            Self::QueryTemp => "?TEMP".into(),
        };
        s + "\r\n"
    }
}

/// A text reply of the device.
#[derive(Debug, Clone, PartialEq)]
pub enum Reply {
    /// `CONFIG,<0|1>`.
    Config(bool),
    /// `DR,<rate>`.
    DataRate(u16),
    /// `BAUD,<rate>`.
    Baud(u32),
    /// `TEMP,<°C>`.
    Temp(f32),
    /// `INVALID,<the line received>`.
    Invalid(String),
}

impl Reply {
    /// The reply line (CR LF terminated).
    pub fn line(&self) -> String {
        let s = match self {
            Self::Config(on) => format!("CONFIG,{}", u8::from(*on)),
            Self::DataRate(r) => format!("DR,{r}"),
            Self::Baud(b) => format!("BAUD,{b}"),
            Self::Temp(t) => format!("TEMP,{t:.2}"),
            Self::Invalid(l) => format!("INVALID,{l}"),
        };
        s + "\r\n"
    }

    /// Parses a reply line (the host side); `Err` names the line.
    pub fn parse(line: &str) -> Result<Self, Error> {
        let l = line.trim_matches(|c| c == '\r' || c == '\n' || c == ' ');
        let bad = || Error::Reply(l.to_string());
        let (head, arg) = l.split_once(',').ok_or_else(bad)?;
        Ok(match head {
            "CONFIG" => match arg {
                "0" => Self::Config(false),
                "1" => Self::Config(true),
                _ => return Err(bad()),
            },
            "DR" => Self::DataRate(arg.trim().parse().map_err(|_| bad())?),
            "BAUD" => Self::Baud(arg.trim().parse().map_err(|_| bad())?),
            "TEMP" => Self::Temp(arg.trim().parse().map_err(|_| bad())?),
            "INVALID" => Self::Invalid(arg.to_string()),
            _ => return Err(bad()),
        })
    }
}

/// The BIT message: six test-result bytes (bit = 1: passed; bit 7 reserved).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct BitMessage {
    /// Test results, byte 0 first.
    pub results: [u8; 6],
}

/// The checksum of a BIT message: the sum of the bytes modulo 256.
pub fn bit_checksum(bytes: &[u8]) -> u8 {
    bytes.iter().fold(0u8, |s, b| s.wrapping_add(*b))
}

impl BitMessage {
    /// Every test passed.
    pub const ALL_PASSED: BitMessage = BitMessage { results: [0x7F; 6] };

    /// Whether every test passed (the 7 test bits of each byte set).
    pub fn passed(&self) -> bool {
        self.results.iter().all(|b| b & 0x7F == 0x7F)
    }

    /// The 11 bytes on the wire.
    pub fn encode(&self) -> [u8; BIT_LEN] {
        let mut out = [0u8; BIT_LEN];
        out[..4].copy_from_slice(&BIT_HEADER.to_be_bytes());
        out[4..10].copy_from_slice(&self.results);
        out[10] = bit_checksum(&out[..10]);
        out
    }

    /// Finds and decodes a BIT message in `bytes` (anything before its header is skipped):
    /// `Err` if there is none, it is cut short, or its checksum is wrong.
    pub fn find(bytes: &[u8]) -> Result<Self, Error> {
        let h = BIT_HEADER.to_be_bytes();
        let at = bytes
            .windows(4)
            .position(|w| w == h)
            .ok_or(Error::Bit("no BIT header FE 81 00 AA".into()))?;
        let m = bytes.get(at..at + BIT_LEN).ok_or(Error::Bit(format!(
            "{} bytes after the header, 7 needed",
            bytes.len() - at - 4
        )))?;
        let sum = bit_checksum(&m[..10]);
        if sum != m[10] {
            return Err(Error::Bit(format!(
                "checksum {:#04x}, the bytes sum to {sum:#04x}",
                m[10]
            )));
        }
        let mut results = [0u8; 6];
        results.copy_from_slice(&m[4..10]);
        Ok(Self { results })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_all_pass_bit_message_is_the_manuals() {
        let b = BitMessage::ALL_PASSED.encode();
        assert_eq!(
            b,
            [
                0xFE, 0x81, 0x00, 0xAA, 0x7F, 0x7F, 0x7F, 0x7F, 0x7F, 0x7F, 0x23
            ]
        );
        assert_eq!(BitMessage::find(&b).unwrap(), BitMessage::ALL_PASSED);
        let mut bad = b;
        bad[5] = 0x77;
        assert!(BitMessage::find(&bad).is_err());
        bad[10] = bit_checksum(&bad[..10]);
        let m = BitMessage::find(&[&[1, 2, 3][..], &bad[..]].concat()).unwrap();
        assert!(!m.passed());
    }

    #[test]
    fn commands_parse_case_insensitive_and_reject_bad_parameters() {
        assert_eq!(Command::parse("=config,1\r\n"), Ok(Command::Config(true)));
        assert_eq!(Command::parse("?Dr\n"), Ok(Command::QueryDataRate));
        assert_eq!(Command::parse("=dr,500"), Ok(Command::SetDataRate(500)));
        assert!(matches!(
            Command::parse("=dr,400"),
            Err(CommandError::BadParameter { command: "DR", .. })
        ));
        assert_eq!(
            Command::parse("=baud,921600"),
            Ok(Command::SetBaud(921_600))
        );
        assert_eq!(
            Command::parse("?foo"),
            Err(CommandError::Unknown("?foo".into()))
        );
        for c in [
            Command::Config(false),
            Command::Bit,
            Command::SetDataRate(5000),
            Command::QueryBaud,
            Command::QueryTemp,
        ] {
            assert_eq!(Command::parse(&c.line()), Ok(c));
        }
        assert_eq!(Reply::parse("DR,1000\r\n").unwrap(), Reply::DataRate(1000));
        assert_eq!(
            Reply::parse(&Reply::Invalid("?FOO".into()).line()).unwrap(),
            Reply::Invalid("?FOO".into())
        );
        assert!(Reply::parse("HELLO").is_err());
    }
}
