//! Mapping a frame's fields to ratebench's channels.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::Error;
use crate::frame::{Axis, Frame};

/// One of a frame's six measurements. In config files it is written in snake case:
/// `"gyro_x"`, `"gyro_y"`, `"gyro_z"`, `"accel_x"`, `"accel_y"`, `"accel_z"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Field {
    /// Gyro X.
    GyroX,
    /// Gyro Y.
    GyroY,
    /// Gyro Z.
    GyroZ,
    /// Accelerometer X, g.
    AccelX,
    /// Accelerometer Y, g.
    AccelY,
    /// Accelerometer Z, g.
    AccelZ,
}

impl Field {
    /// All six, gyros first.
    pub const ALL: [Field; 6] = [
        Field::GyroX,
        Field::GyroY,
        Field::GyroZ,
        Field::AccelX,
        Field::AccelY,
        Field::AccelZ,
    ];

    /// Whether it is a gyro field (else an accelerometer field).
    pub const fn is_gyro(self) -> bool {
        matches!(self, Field::GyroX | Field::GyroY | Field::GyroZ)
    }

    /// Its axis.
    pub const fn axis(self) -> Axis {
        match self {
            Field::GyroX | Field::AccelX => Axis::X,
            Field::GyroY | Field::AccelY => Axis::Y,
            Field::GyroZ | Field::AccelZ => Axis::Z,
        }
    }

    /// The name used in config files, e.g. `"gyro_z"`.
    pub const fn name(self) -> &'static str {
        match self {
            Field::GyroX => "gyro_x",
            Field::GyroY => "gyro_y",
            Field::GyroZ => "gyro_z",
            Field::AccelX => "accel_x",
            Field::AccelY => "accel_y",
            Field::AccelZ => "accel_z",
        }
    }
}

impl fmt::Display for Field {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Field {
    type Err = Error;
    /// Parses a config-file name such as `"gyro_z"`.
    fn from_str(s: &str) -> Result<Self, Error> {
        Field::ALL
            .into_iter()
            .find(|f| f.name() == s)
            .ok_or_else(|| Error::UnknownField { name: s.to_owned() })
    }
}

/// Which frame field feeds each ratebench channel.
///
/// - `gyro`: the gyro channel (default `gyro_z`, the axis of a table-mounted IMU that is
///   parallel to the table's axis). Must be a gyro field. Its unit is whatever the device is
///   configured to output (rate or delta angle, rad or deg): the consumer converts.
/// - `tangential`, `centripetal`: the accelerometer channels, for an IMU mounted at radius `r`
///   from the table axis (then typically `accel_x` and `accel_y`, see
///   [`ChannelMap::imu_at_radius`]). Default: not mapped. Must be accelerometer fields, and
///   different ones. Values are in g, with the sign of the device's axis: if the axis points
///   the other way than the channel's convention, the consumer flips it.
///
/// Deserialising checks the rules above and rejects unknown keys, e.g. from TOML:
///
/// ```
/// let map: ratebench_kvh::ChannelMap =
///     toml::from_str("gyro = \"gyro_z\"\ntangential = \"accel_x\"\ncentripetal = \"accel_y\"")
///         .unwrap();
/// assert_eq!(map, ratebench_kvh::ChannelMap::imu_at_radius());
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "RawChannelMap")]
pub struct ChannelMap {
    /// Field of the gyro channel.
    pub gyro: Field,
    /// Field of the tangential accelerometer channel, if any.
    pub tangential: Option<Field>,
    /// Field of the centripetal accelerometer channel, if any.
    pub centripetal: Option<Field>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawChannelMap {
    #[serde(default = "default_gyro")]
    gyro: Field,
    #[serde(default)]
    tangential: Option<Field>,
    #[serde(default)]
    centripetal: Option<Field>,
}

fn default_gyro() -> Field {
    Field::GyroZ
}

impl TryFrom<RawChannelMap> for ChannelMap {
    type Error = Error;
    fn try_from(raw: RawChannelMap) -> Result<Self, Error> {
        ChannelMap::new(raw.gyro, raw.tangential, raw.centripetal)
    }
}

impl Default for ChannelMap {
    /// Gyro from `gyro_z`, no accelerometer channel.
    fn default() -> Self {
        ChannelMap {
            gyro: Field::GyroZ,
            tangential: None,
            centripetal: None,
        }
    }
}

/// One frame's values on ratebench's channels. `None`: the channel is not mapped, or its
/// field's status bit says invalid (or the value is not finite).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ChannelSample {
    /// Gyro channel, in the device's configured unit.
    pub gyro: Option<f32>,
    /// Tangential accelerometer, g.
    pub tangential: Option<f32>,
    /// Centripetal accelerometer, g.
    pub centripetal: Option<f32>,
}

impl ChannelMap {
    /// A checked map: `gyro` a gyro field, `tangential` and `centripetal` different
    /// accelerometer fields.
    pub fn new(
        gyro: Field,
        tangential: Option<Field>,
        centripetal: Option<Field>,
    ) -> Result<ChannelMap, Error> {
        let map = ChannelMap {
            gyro,
            tangential,
            centripetal,
        };
        map.validate()?;
        Ok(map)
    }

    /// Gyro Z to the gyro channel, accel X to tangential and accel Y to centripetal: an IMU
    /// mounted at radius `r` with X along the direction of motion and Y along the radius.
    pub const fn imu_at_radius() -> ChannelMap {
        ChannelMap {
            gyro: Field::GyroZ,
            tangential: Some(Field::AccelX),
            centripetal: Some(Field::AccelY),
        }
    }

    /// Checks the rules of [`ChannelMap::new`] (for a map built field by field).
    pub fn validate(&self) -> Result<(), Error> {
        if !self.gyro.is_gyro() {
            return Err(Error::ChannelKind {
                channel: "gyro",
                field: self.gyro,
                allowed: "one of gyro_x, gyro_y, gyro_z",
            });
        }
        for (channel, field) in [
            ("tangential", self.tangential),
            ("centripetal", self.centripetal),
        ] {
            if let Some(field) = field.filter(|f| f.is_gyro()) {
                return Err(Error::ChannelKind {
                    channel,
                    field,
                    allowed: "one of accel_x, accel_y, accel_z",
                });
            }
        }
        if let (Some(t), Some(c)) = (self.tangential, self.centripetal)
            && t == c
        {
            return Err(Error::DuplicateChannel(t));
        }
        Ok(())
    }

    /// The frame's values on the channels.
    pub fn sample(&self, frame: &Frame) -> ChannelSample {
        ChannelSample {
            gyro: frame.field(self.gyro),
            tangential: self.tangential.and_then(|f| frame.field(f)),
            centripetal: self.centripetal.and_then(|f| frame.field(f)),
        }
    }
}
