//! Typed access to a command's parameters, with SCPI's error codes for what does not fit.

use core::ops::RangeInclusive;

use crate::error::{Code, Error};
use crate::parse::Param;

/// The unit suffixes a numeric parameter takes: each with its factor to the base unit, which
/// a number without a suffix is in. Matched without regard to case.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Units {
    /// The base unit's name, for error details (`""` for a plain number).
    pub base: &'static str,
    /// Suffix (upper case) and factor: `value_in_base = value * factor`.
    pub table: &'static [(&'static str, f64)],
}

impl Units {
    /// A plain number: no suffix allowed.
    pub const NONE: Units = Units {
        base: "",
        table: &[],
    };
    /// An angular rate in °/s: `DEG/S` (default), `MDEG/S`, `DEG/H`, `RAD/S`, `MRAD/S`, `RPM`.
    pub const RATE: Units = Units {
        base: "DEG/S",
        table: &[
            ("DEG/S", 1.0),
            ("MDEG/S", 1e-3),
            ("DEG/H", 1.0 / 3600.0),
            ("RAD/S", 180.0 / core::f64::consts::PI),
            ("MRAD/S", 0.18 / core::f64::consts::PI),
            ("RPM", 6.0),
        ],
    };
    /// An angle in °: `DEG` (default), `MDEG`, `RAD`, `MRAD`, `REV`.
    pub const ANGLE: Units = Units {
        base: "DEG",
        table: &[
            ("DEG", 1.0),
            ("MDEG", 1e-3),
            ("RAD", 180.0 / core::f64::consts::PI),
            ("MRAD", 0.18 / core::f64::consts::PI),
            ("REV", 360.0),
        ],
    };
    /// A time in s: `S` (default), `MS`, `US`, `MIN`.
    pub const TIME: Units = Units {
        base: "S",
        table: &[("S", 1.0), ("MS", 1e-3), ("US", 1e-6), ("MIN", 60.0)],
    };
    /// An angular acceleration in °/s²: `DEG/S2` (default), `RAD/S2`.
    pub const ACCELERATION: Units = Units {
        base: "DEG/S2",
        table: &[("DEG/S2", 1.0), ("RAD/S2", 180.0 / core::f64::consts::PI)],
    };

    fn factor(&self, suffix: &str) -> Option<f64> {
        self.table
            .iter()
            .find(|(s, _)| s.eq_ignore_ascii_case(suffix))
            .map(|&(_, f)| f)
    }

    fn names(&self) -> String {
        let v: Vec<&str> = self.table.iter().map(|(s, _)| *s).collect();
        v.join(", ")
    }
}

/// A numeric parameter: a value, or one of SCPI's numeric keywords.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Numeric {
    /// A number, in the base unit.
    Value(f64),
    /// `MINimum`.
    Min,
    /// `MAXimum`.
    Max,
    /// `DEFault`.
    Default,
}

/// Whether `typed` is `spec`'s short or long form, case-insensitively. The short form is the
/// upper-case part of `spec` as SCPI writes it (`MEASure` → `MEAS`), with any trailing digits.
pub fn mnemonic_matches(spec: &str, typed: &str) -> bool {
    if typed.eq_ignore_ascii_case(spec) {
        return true;
    }
    let short = spec
        .bytes()
        .filter(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || *c == b'_');
    typed.len() < spec.len() && short.clone().count() == typed.len() && {
        short
            .zip(typed.bytes())
            .all(|(s, t)| s == t.to_ascii_uppercase())
    }
}

/// A command's parameters, as its handler gets them.
#[derive(Debug, Clone, Copy)]
pub struct Args<'u, 'a> {
    params: &'u [Param<'a>],
    header: &'u str,
    suffixes: &'u [u32],
}

impl<'u, 'a> Args<'u, 'a> {
    /// Parameters `params` of the header `header` (for error details), with the numeric
    /// suffixes of its `#` nodes.
    pub fn new(params: &'u [Param<'a>], header: &'u str, suffixes: &'u [u32]) -> Self {
        Args {
            params,
            header,
            suffixes,
        }
    }

    /// The number of parameters.
    pub fn len(&self) -> usize {
        self.params.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.params.is_empty()
    }

    /// The raw parameters.
    pub fn params(&self) -> &'u [Param<'a>] {
        self.params
    }

    /// The header as sent.
    pub fn header(&self) -> &'u str {
        self.header
    }

    /// The numeric suffix of the `k`-th `#` node of the pattern (1 when not sent).
    pub fn node_suffix(&self, k: usize) -> u32 {
        self.suffixes.get(k).copied().unwrap_or(1)
    }

    /// Checks the count: -109 "Missing parameter" below `min`, -108 "Parameter not allowed"
    /// above `max`.
    pub fn count(&self, min: usize, max: usize) -> Result<(), Error> {
        let n = self.params.len();
        if n < min {
            return Err(Error::new(
                Code::MISSING_PARAMETER,
                format!("{} takes {min} parameter(s), got {n}", self.header),
            ));
        }
        if n > max {
            return Err(Error::new(
                Code::PARAMETER_NOT_ALLOWED,
                format!("{} takes at most {max} parameter(s), got {n}", self.header),
            ));
        }
        Ok(())
    }

    fn get(&self, i: usize) -> Result<&'u Param<'a>, Error> {
        self.params.get(i).ok_or_else(|| {
            Error::new(
                Code::MISSING_PARAMETER,
                format!("{} needs parameter {}", self.header, i + 1),
            )
        })
    }

    /// Parameter `i` as a number or `MINimum`/`MAXimum`/`DEFault`, converted to `units`'s
    /// base unit. -104 for a string or other character data, -131 for a suffix `units` does
    /// not list, -138 for a suffix on a plain number.
    pub fn numeric(&self, i: usize, units: &Units) -> Result<Numeric, Error> {
        match self.get(i)? {
            Param::Number {
                value,
                suffix: None,
                ..
            } => Ok(Numeric::Value(*value)),
            Param::Number {
                value,
                suffix: Some(s),
                text,
            } => {
                if units.table.is_empty() {
                    return Err(Error::new(
                        Code::SUFFIX_NOT_ALLOWED,
                        format!(
                            "{} parameter {}: {text} {s} takes no unit",
                            self.header,
                            i + 1
                        ),
                    ));
                }
                match units.factor(s) {
                    Some(f) => Ok(Numeric::Value(value * f)),
                    None => Err(Error::new(
                        Code::INVALID_SUFFIX,
                        format!(
                            "{} parameter {}: unit {s}, allowed {}",
                            self.header,
                            i + 1,
                            units.names()
                        ),
                    )),
                }
            }
            Param::Chars(c) if mnemonic_matches("MINimum", c) => Ok(Numeric::Min),
            Param::Chars(c) if mnemonic_matches("MAXimum", c) => Ok(Numeric::Max),
            Param::Chars(c) if mnemonic_matches("DEFault", c) => Ok(Numeric::Default),
            other => Err(Error::new(
                Code::DATA_TYPE_ERROR,
                format!(
                    "{} parameter {}: expected a number, got {} data",
                    self.header,
                    i + 1,
                    other.kind()
                ),
            )),
        }
    }

    /// Parameter `i` as a number in `units`'s base unit (no keywords: -104).
    pub fn number(&self, i: usize, units: &Units) -> Result<f64, Error> {
        match self.numeric(i, units)? {
            Numeric::Value(v) => Ok(v),
            k => Err(Error::new(
                Code::DATA_TYPE_ERROR,
                format!(
                    "{} parameter {}: expected a number, got {k:?}",
                    self.header,
                    i + 1
                ),
            )),
        }
    }

    /// Parameter `i` as a number in `range` (in the base unit), else -222 "Data out of
    /// range" naming the value and the range. `MINimum` and `MAXimum` are the range's ends.
    pub fn number_in(
        &self,
        i: usize,
        units: &Units,
        range: RangeInclusive<f64>,
    ) -> Result<f64, Error> {
        let v = match self.numeric(i, units)? {
            Numeric::Value(v) => v,
            Numeric::Min => *range.start(),
            Numeric::Max => *range.end(),
            Numeric::Default => {
                return Err(Error::new(
                    Code::ILLEGAL_PARAMETER_VALUE,
                    format!("{} parameter {}: no default", self.header, i + 1),
                ));
            }
        };
        if !range.contains(&v) {
            return Err(Error::new(
                Code::DATA_OUT_OF_RANGE,
                format!(
                    "{} parameter {}: {v} {} outside {}..={} {}",
                    self.header,
                    i + 1,
                    units.base,
                    range.start(),
                    range.end(),
                    units.base
                ),
            ));
        }
        Ok(v)
    }

    /// Parameter `i` as an integer in `range` (a decimal number is rounded, IEEE 488.2
    /// §7.7.2.5), else -222.
    pub fn integer_in(&self, i: usize, range: RangeInclusive<i64>) -> Result<i64, Error> {
        let v = self.number(i, &Units::NONE)?.round();
        let (lo, hi) = (*range.start(), *range.end());
        if v < lo as f64 || v > hi as f64 {
            return Err(Error::new(
                Code::DATA_OUT_OF_RANGE,
                format!(
                    "{} parameter {}: {v} outside {lo}..={hi}",
                    self.header,
                    i + 1
                ),
            ));
        }
        Ok(v as i64)
    }

    /// Parameter `i` as a boolean: `ON`/`OFF`, or a number (0 is false, any other value
    /// rounding to non-zero is true). -224 for other character data, -104 for a string.
    pub fn boolean(&self, i: usize) -> Result<bool, Error> {
        match self.get(i)? {
            Param::Number {
                value,
                suffix: None,
                ..
            } => Ok(value.round() != 0.0),
            Param::Chars(c) if c.eq_ignore_ascii_case("ON") => Ok(true),
            Param::Chars(c) if c.eq_ignore_ascii_case("OFF") => Ok(false),
            Param::Chars(c) => Err(Error::new(
                Code::ILLEGAL_PARAMETER_VALUE,
                format!(
                    "{} parameter {}: {c}, expected ON, OFF, 1 or 0",
                    self.header,
                    i + 1
                ),
            )),
            other => Err(Error::new(
                Code::DATA_TYPE_ERROR,
                format!(
                    "{} parameter {}: expected a boolean, got {} data",
                    self.header,
                    i + 1,
                    other.kind()
                ),
            )),
        }
    }

    /// Parameter `i` as string data (quoted); -104 otherwise.
    pub fn string(&self, i: usize) -> Result<&'u str, Error> {
        match self.get(i)? {
            Param::Str(s) => Ok(s),
            other => Err(Error::new(
                Code::DATA_TYPE_ERROR,
                format!(
                    "{} parameter {}: expected a quoted string, got {} data",
                    self.header,
                    i + 1,
                    other.kind()
                ),
            )),
        }
    }

    /// Parameter `i` as one of `choices` (SCPI spellings such as `QUICk`; short or long
    /// form, any case): its index. -224 naming the choices otherwise.
    pub fn choice(&self, i: usize, choices: &[&str]) -> Result<usize, Error> {
        match self.get(i)? {
            Param::Chars(c) => choices
                .iter()
                .position(|spec| mnemonic_matches(spec, c))
                .ok_or_else(|| {
                    Error::new(
                        Code::ILLEGAL_PARAMETER_VALUE,
                        format!(
                            "{} parameter {}: {c}, expected one of {}",
                            self.header,
                            i + 1,
                            choices.join(", ")
                        ),
                    )
                }),
            other => Err(Error::new(
                Code::DATA_TYPE_ERROR,
                format!(
                    "{} parameter {}: expected one of {}, got {} data",
                    self.header,
                    i + 1,
                    choices.join(", "),
                    other.kind()
                ),
            )),
        }
    }
}
