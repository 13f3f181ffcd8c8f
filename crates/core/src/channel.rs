//! The four measurement channels of a rate table.

use std::fmt;
use std::str::FromStr;

/// One of the bench's four sensors, each of which yields a rate estimate.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Channel {
    /// The angular rate sensor (gyro).
    Gyro,
    /// The tangential accelerometer at radius `r`.
    Tangential,
    /// The centripetal accelerometer at radius `r`.
    Centripetal,
    /// The optical angle encoder.
    Encoder,
}

impl Channel {
    /// All channels, in the fixed order used by arrays indexed with [`Channel::index`].
    pub const ALL: [Channel; 4] = [
        Channel::Gyro,
        Channel::Tangential,
        Channel::Centripetal,
        Channel::Encoder,
    ];

    /// The channel's name as used in file formats and metric labels.
    pub fn name(self) -> &'static str {
        match self {
            Channel::Gyro => "gyro",
            Channel::Tangential => "tangential",
            Channel::Centripetal => "centripetal",
            Channel::Encoder => "encoder",
        }
    }

    /// The channel's position in [`Channel::ALL`], for per-channel arrays.
    pub fn index(self) -> usize {
        self as usize
    }

    /// The column of the samples CSV that carries this channel's raw output.
    pub fn sample_column(self) -> &'static str {
        match self {
            Channel::Gyro => "gyro",
            Channel::Tangential => "accel_tangential",
            Channel::Centripetal => "accel_centripetal",
            Channel::Encoder => "encoder",
        }
    }
}

impl fmt::Display for Channel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown channel name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown channel `{0}`: expected one of gyro, tangential, centripetal, encoder")]
pub struct UnknownChannel(pub String);

impl FromStr for Channel {
    type Err = UnknownChannel;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Channel::ALL
            .into_iter()
            .find(|c| c.name() == s)
            .ok_or_else(|| UnknownChannel(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_index_matches_order() {
        for (i, c) in Channel::ALL.into_iter().enumerate() {
            assert_eq!(c.index(), i);
            assert_eq!(c.name().parse::<Channel>(), Ok(c));
        }
        assert!("gyroscope".parse::<Channel>().is_err());
    }
}
