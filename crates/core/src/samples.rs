//! The samples CSV: one row per sample tick, one column per channel.
//!
//! Columns (any order, each at most once, a header row first):
//! - `t`: time in s, strictly increasing (required);
//! - `gyro`: the gyro's output, in the unit the bench config gives;
//! - `accel_tangential`, `accel_centripetal`: accelerometer outputs in g;
//! - `encoder`: the encoder's angle in rad as the encoder reports it (may wrap at 2π);
//! - `omega_true`: the true rate in rad/s (simulations only);
//! - `encoder_time_u`: the encoder sample's own standard uncertainty of its time stamp, s, in
//!   place of the channel's `time_jitter_s` ([`SampleRow::encoder_time_u`]; a finite number
//!   >= 0, empty where the row has none).
//!
//! A channel's column may be absent; an empty field means that channel gave no sample at that
//! tick. Every value must be a finite number: NaN, infinity, a malformed number, time that does
//! not increase or an unknown column is an error naming the file, line and column.

use std::fs::File;
use std::io::Read;
use std::path::Path;

use crate::Channel;

mod fast;
mod write;

pub use write::SamplesWriter;

/// One row of the samples CSV.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SampleRow {
    /// Time of the tick, s.
    pub t: f64,
    /// Gyro output in the configured unit, if the gyro gave a sample.
    pub gyro: Option<f64>,
    /// Tangential accelerometer, g.
    pub accel_tangential: Option<f64>,
    /// Centripetal accelerometer, g.
    pub accel_centripetal: Option<f64>,
    /// Encoder angle, rad (may wrap at 2π).
    pub encoder: Option<f64>,
    /// True rate, rad/s (simulated data only).
    pub omega_true: Option<f64>,
    /// The encoder sample's own time uncertainty, s: the whole standard uncertainty of its
    /// time stamp, that its source gave this sample (e.g. from its TPDO's round trip), in
    /// place of the channel's `time_jitter_s`. `None`: the channel's `time_jitter_s`.
    pub encoder_time_u: Option<f64>,
}

impl SampleRow {
    /// The raw value of `channel` in this row, if it has one.
    pub fn get(&self, channel: Channel) -> Option<f64> {
        match channel {
            Channel::Gyro => self.gyro,
            Channel::Tangential => self.accel_tangential,
            Channel::Centripetal => self.accel_centripetal,
            Channel::Encoder => self.encoder,
        }
    }

    /// Sets the raw value of `channel`.
    pub fn set(&mut self, channel: Channel, value: Option<f64>) {
        match channel {
            Channel::Gyro => self.gyro = value,
            Channel::Tangential => self.accel_tangential = value,
            Channel::Centripetal => self.accel_centripetal = value,
            Channel::Encoder => self.encoder = value,
        }
    }
}

/// A column of the samples CSV.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Column {
    /// `t`
    Time,
    /// A channel's raw output.
    Channel(Channel),
    /// `omega_true`
    OmegaTrue,
    /// `encoder_time_u`: the encoder sample's own time uncertainty, s (>= 0).
    EncoderTimeU,
}

impl Column {
    /// Every column, in the order the writer puts them.
    pub const ALL: [Column; 7] = [
        Column::Time,
        Column::Channel(Channel::Gyro),
        Column::Channel(Channel::Tangential),
        Column::Channel(Channel::Centripetal),
        Column::Channel(Channel::Encoder),
        Column::OmegaTrue,
        Column::EncoderTimeU,
    ];

    /// The column's header name.
    pub fn name(self) -> &'static str {
        match self {
            Column::Time => "t",
            Column::Channel(c) => c.sample_column(),
            Column::OmegaTrue => "omega_true",
            Column::EncoderTimeU => "encoder_time_u",
        }
    }

    fn from_name(name: &str) -> Option<Column> {
        Column::ALL.into_iter().find(|c| c.name() == name)
    }
}

/// What was wrong with a samples file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SamplesErrorKind {
    /// The file could not be read or written.
    #[error("{0}")]
    Io(String),
    /// The CSV structure is broken (e.g. a row with more fields than the header).
    #[error("malformed CSV: {0}")]
    Csv(String),
    /// A header names a column that is not part of the format.
    #[error(
        "unknown column `{0}`: expected t, gyro, accel_tangential, accel_centripetal, encoder, omega_true, encoder_time_u"
    )]
    UnknownColumn(String),
    /// A column appears twice in the header.
    #[error("column `{0}` appears twice")]
    DuplicateColumn(String),
    /// There is no `t` column.
    #[error("no `t` column")]
    MissingTime,
    /// The file has no header row.
    #[error("empty file: expected a header row")]
    Empty,
    /// A field is not a number.
    #[error("`{value}` is not a number")]
    NotANumber {
        /// The field as written.
        value: String,
    },
    /// A field is NaN or infinite.
    #[error("`{value}` is not finite: expected a finite number")]
    NotFinite {
        /// The field as written.
        value: String,
    },
    /// A time uncertainty (`encoder_time_u`) is negative.
    #[error("`{value}` is negative: expected a time uncertainty >= 0 s")]
    NegativeUncertainty {
        /// The field as written.
        value: String,
    },
    /// The `t` field is empty.
    #[error("empty time: every row needs `t`")]
    EmptyTime,
    /// Time does not increase strictly.
    #[error("time {t} s does not increase (previous row: {previous} s)")]
    TimeNotIncreasing {
        /// This row's time.
        t: f64,
        /// The previous row's time.
        previous: f64,
    },
}

/// An error in a samples file, with where it is.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{file}:{}{}: {kind}", line.map(|l| l.to_string()).unwrap_or_else(|| "-".into()), column.as_ref().map(|c| format!(", column {c}")).unwrap_or_default())]
pub struct SamplesError {
    /// The file (or stream name) read.
    pub file: String,
    /// The 1-based line, where known.
    pub line: Option<u64>,
    /// The column (1-based index and name), where it applies.
    pub column: Option<String>,
    /// What was wrong.
    pub kind: SamplesErrorKind,
}

/// Parses one field: ASCII whitespace trimmed, empty is `None` (no sample), else a finite
/// number.
///
/// The number is parsed with `fast-float2` (Eisel–Lemire with an exact fallback, correctly
/// rounded like `str::parse::<f64>`, so the same bits: tested on the repository's CSV files
/// and on awkward values). Where it refuses a field, `str::parse` decides, so a field is
/// accepted exactly when `str::parse` accepts it.
#[inline]
fn parse_field(raw: &[u8]) -> Result<Option<f64>, SamplesErrorKind> {
    let field = raw.trim_ascii();
    if field.is_empty() {
        return Ok(None);
    }
    let v = match fast_float2::parse::<f64, _>(field) {
        Ok(v) => v,
        Err(_) => std::str::from_utf8(field)
            .ok()
            .and_then(|f| f.parse::<f64>().ok())
            .ok_or_else(|| SamplesErrorKind::NotANumber {
                value: String::from_utf8_lossy(field).into_owned(),
            })?,
    };
    if v.is_finite() {
        Ok(Some(v))
    } else {
        Err(SamplesErrorKind::NotFinite {
            value: String::from_utf8_lossy(field).into_owned(),
        })
    }
}

/// Checks one field as [`parse_field`] would, without computing its value: `Ok(whether it
/// holds a value)` exactly when [`parse_field`] gives `Ok`, else the same error.
///
/// A field of the plain decimal form `[+-]? digits [. digits] [(e|E) [+-]? digits]` (at least
/// one mantissa digit, at most 40 mantissa characters, an exponent of at most 3 digits below
/// 250) is a finite number that `str::parse` accepts (below 10^40 · 10^250); anything else is
/// decided by [`parse_field`] itself.
#[inline]
fn check_field(raw: &[u8]) -> Result<bool, SamplesErrorKind> {
    let field = raw.trim_ascii();
    if field.is_empty() {
        return Ok(false);
    }
    if fast::plain_len(field) == Some(field.len()) {
        return Ok(true);
    }
    parse_field(field).map(|v| v.is_some())
}

/// The number of ASCII digits `f` starts with, eight bytes at a time.
#[inline]
fn digit_run(f: &[u8]) -> usize {
    const THREES: u64 = 0x3030_3030_3030_3030;
    const HIGH: u64 = 0xF0F0_F0F0_F0F0_F0F0;
    let mut i = 0;
    while let Some(chunk) = f.get(i..i + 8) {
        let x = u64::from_le_bytes(chunk.try_into().unwrap_or([0; 8]));
        // A byte is a digit iff its high nibble is 3 and adding 6 keeps it 3. The sum's
        // carries run from a non-digit byte upwards only, so every byte below the first
        // non-digit one is judged right: the first nonzero byte of `other` is that one.
        let other =
            ((x & HIGH) ^ THREES) | ((x.wrapping_add(0x0606_0606_0606_0606) & HIGH) ^ THREES);
        if other != 0 {
            return i + (other.trailing_zeros() / 8) as usize;
        }
        i += 8;
    }
    while i < f.len() && f[i].is_ascii_digit() {
        i += 1;
    }
    i
}

/// The value columns of [`SampleColumns`], by index.
const VALUE_COLUMNS: [Column; 6] = [
    Column::Channel(Channel::Gyro),
    Column::Channel(Channel::Tangential),
    Column::Channel(Channel::Centripetal),
    Column::Channel(Channel::Encoder),
    Column::OmegaTrue,
    Column::EncoderTimeU,
];

/// The index of `encoder_time_u` in [`VALUE_COLUMNS`]: its values must not be negative.
const TIME_U_INDEX: usize = 5;

/// A field of `encoder_time_u` (already parsed to `v`, written as `raw`): refused when
/// negative (−0 is 0).
#[inline]
fn check_time_u(raw: &[u8], v: Option<f64>) -> Result<Option<f64>, SamplesErrorKind> {
    match v {
        Some(x) if x < 0.0 => Err(SamplesErrorKind::NegativeUncertainty {
            value: String::from_utf8_lossy(raw.trim_ascii()).into_owned(),
        }),
        v => Ok(v),
    }
}

fn value_index(column: Column) -> Option<usize> {
    VALUE_COLUMNS.iter().position(|c| *c == column)
}

/// A samples CSV as column vectors: `t`, and the value columns that were asked for and are in
/// the file, one value a row. A row whose field is empty (that channel gave no sample at the
/// tick) holds NaN, which the reader never produces for a written value (it refuses NaN), so
/// NaN means "missing" and nothing else.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SampleColumns {
    /// Time of each row, s, strictly increasing.
    pub t: Vec<f64>,
    values: [Option<Vec<f64>>; 6],
    /// Of the value columns in the file but not read, those with a value in some row.
    unkept_values: [bool; 6],
}

impl SampleColumns {
    /// The number of rows.
    pub fn len(&self) -> usize {
        self.t.len()
    }

    /// Whether there is no row.
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    /// The column's values (NaN where missing), if it was read; `t` for [`Column::Time`].
    pub fn column(&self, column: Column) -> Option<&[f64]> {
        match value_index(column) {
            Some(i) => self.values[i].as_deref(),
            None => Some(&self.t),
        }
    }

    /// Whether the column has a value in some row: read or not (the reader checks every
    /// field), a column not in the file has none. `t` always has.
    pub fn has_values(&self, column: Column) -> bool {
        match value_index(column) {
            Some(i) => {
                self.unkept_values[i]
                    || self.values[i]
                        .as_ref()
                        .is_some_and(|v| v.iter().any(|x| !x.is_nan()))
            }
            None => !self.t.is_empty(),
        }
    }

    /// The channel's values (NaN where missing), if its column was read.
    pub fn channel(&self, channel: Channel) -> Option<&[f64]> {
        self.column(Column::Channel(channel))
    }

    /// Takes a value column out (freeing it here); `None` if not read, or for `t`.
    pub fn take(&mut self, column: Column) -> Option<Vec<f64>> {
        value_index(column).and_then(|i| self.values[i].take())
    }

    /// Sets a value column (NaN where missing); `values` must have one value a row.
    ///
    /// # Errors
    /// A length other than [`Self::len`], or `t` as the column, is refused (naming both).
    pub fn set(&mut self, column: Column, values: Vec<f64>) -> Result<(), String> {
        let Some(i) = value_index(column) else {
            return Err(format!("column `{}` is not a value column", column.name()));
        };
        if values.len() != self.t.len() {
            return Err(format!(
                "column `{}`: {} values for {} rows",
                column.name(),
                values.len(),
                self.t.len()
            ));
        }
        self.values[i] = Some(values);
        Ok(())
    }

    /// Row `i` with the columns read (the others `None`).
    ///
    /// # Panics
    /// If `i >= self.len()`.
    pub fn row(&self, i: usize) -> SampleRow {
        let get = |k: usize| {
            self.values[k]
                .as_ref()
                .map(|v| v[i])
                .filter(|v| !v.is_nan())
        };
        SampleRow {
            t: self.t[i],
            gyro: get(0),
            accel_tangential: get(1),
            accel_centripetal: get(2),
            encoder: get(3),
            omega_true: get(4),
            encoder_time_u: get(5),
        }
    }

    /// Every row, as [`SampleRow`]s.
    pub fn to_rows(&self) -> Vec<SampleRow> {
        (0..self.len()).map(|i| self.row(i)).collect()
    }

    /// The columns of `rows` (every value column; those with no value at all are left out).
    pub fn from_rows(rows: &[SampleRow]) -> SampleColumns {
        let mut out = SampleColumns {
            t: rows.iter().map(|r| r.t).collect(),
            values: Default::default(),
            unkept_values: [false; 6],
        };
        for (k, c) in VALUE_COLUMNS.into_iter().enumerate() {
            let get = |r: &SampleRow| match c {
                Column::Channel(ch) => r.get(ch),
                Column::EncoderTimeU => r.encoder_time_u,
                _ => r.omega_true,
            };
            if rows.iter().any(|r| get(r).is_some()) {
                out.values[k] = Some(rows.iter().map(|r| get(r).unwrap_or(f64::NAN)).collect());
            }
        }
        out
    }
}

/// Reads a samples CSV row by row, checking every field.
///
/// One [`csv::ByteRecord`] is reused for every row, and fields are parsed from its bytes
/// (ASCII whitespace trimmed, `fast-float2`, `str::parse` deciding what it refuses): no
/// allocation a row.
pub struct SamplesReader<R: Read> {
    file: String,
    csv: csv::Reader<R>,
    record: csv::ByteRecord,
    columns: Vec<Column>,
    previous_t: Option<f64>,
}

impl SamplesReader<File> {
    /// Opens the samples CSV at `path`.
    pub fn open(path: &Path) -> Result<Self, SamplesError> {
        let file = File::open(path).map_err(|e| SamplesError {
            file: path.display().to_string(),
            line: None,
            column: None,
            kind: SamplesErrorKind::Io(e.to_string()),
        })?;
        SamplesReader::new(file, &path.display().to_string())
    }
}

impl<R: Read> SamplesReader<R> {
    /// Reads samples from `reader`; `name` names it in error messages.
    pub fn new(reader: R, name: &str) -> Result<Self, SamplesError> {
        let mut csv = csv::ReaderBuilder::new()
            .has_headers(false)
            .flexible(true)
            .buffer_capacity(1 << 16)
            .from_reader(reader);
        let err = |line, column, kind| SamplesError {
            file: name.to_string(),
            line,
            column,
            kind,
        };
        let mut first = csv::StringRecord::new();
        let got = csv
            .read_record(&mut first)
            .map_err(|e| err(Some(1), None, SamplesErrorKind::Csv(e.to_string())))?;
        if !got {
            return Err(err(None, None, SamplesErrorKind::Empty));
        }
        let mut columns = Vec::with_capacity(first.len());
        for (i, name) in first.iter().enumerate() {
            let name = name.trim();
            let where_ = Some(format!("{} (`{name}`)", i + 1));
            let column = Column::from_name(name).ok_or_else(|| {
                err(
                    Some(1),
                    where_.clone(),
                    SamplesErrorKind::UnknownColumn(name.into()),
                )
            })?;
            if columns.contains(&column) {
                return Err(err(
                    Some(1),
                    where_,
                    SamplesErrorKind::DuplicateColumn(name.into()),
                ));
            }
            columns.push(column);
        }
        if !columns.contains(&Column::Time) {
            return Err(err(Some(1), None, SamplesErrorKind::MissingTime));
        }
        Ok(SamplesReader {
            file: name.to_string(),
            csv,
            record: csv::ByteRecord::new(),
            columns,
            previous_t: None,
        })
    }

    /// The columns the header declared, in file order.
    pub fn columns(&self) -> &[Column] {
        &self.columns
    }

    fn error(
        &self,
        line: Option<u64>,
        column: Option<usize>,
        kind: SamplesErrorKind,
    ) -> SamplesError {
        SamplesError {
            file: self.file.clone(),
            line,
            column: column.map(|i| format!("{} (`{}`)", i + 1, self.columns[i].name())),
            kind,
        }
    }

    /// Reads the next record into `self.record`: `Ok(false)` at the end; checks its number of
    /// fields.
    fn read_next(&mut self) -> Result<bool, SamplesError> {
        match self.csv.read_byte_record(&mut self.record) {
            Ok(false) => Ok(false),
            Ok(true) => {
                if self.record.len() != self.columns.len() {
                    let line = self.record.position().map(|p| p.line());
                    return Err(self.error(
                        line,
                        None,
                        SamplesErrorKind::Csv(format!(
                            "{} fields, expected {} as in the header",
                            self.record.len(),
                            self.columns.len()
                        )),
                    ));
                }
                Ok(true)
            }
            Err(e) => {
                let line = e.position().map(|p| p.line());
                Err(self.error(line, None, SamplesErrorKind::Csv(e.to_string())))
            }
        }
    }

    /// Parses field `i` of the current record.
    #[inline]
    fn field(&self, i: usize) -> Result<Option<f64>, SamplesError> {
        parse_field(&self.record[i]).map_err(|kind| {
            let line = self.record.position().map(|p| p.line());
            self.error(line, Some(i), kind)
        })
    }

    /// Field `i` of the current record, `value` as parsed, as a time uncertainty: refused
    /// when negative.
    #[inline]
    fn time_u(&self, i: usize, value: Option<f64>) -> Result<Option<f64>, SamplesError> {
        check_time_u(&self.record[i], value).map_err(|kind| {
            let line = self.record.position().map(|p| p.line());
            self.error(line, Some(i), kind)
        })
    }

    /// Checks the current record's time `t` (field `i`) against the previous row's.
    fn check_time(&mut self, t: Option<f64>, i: usize) -> Result<f64, SamplesError> {
        let line = || self.record.position().map(|p| p.line());
        let t = t.ok_or_else(|| self.error(line(), Some(i), SamplesErrorKind::EmptyTime))?;
        if let Some(previous) = self.previous_t
            && t <= previous
        {
            return Err(self.error(
                line(),
                Some(i),
                SamplesErrorKind::TimeNotIncreasing { t, previous },
            ));
        }
        self.previous_t = Some(t);
        Ok(t)
    }

    fn parse_row(&mut self) -> Result<SampleRow, SamplesError> {
        let mut row = SampleRow::default();
        let mut t = None;
        let mut time_at = 0;
        for i in 0..self.columns.len() {
            let value = self.field(i)?;
            match self.columns[i] {
                Column::Time => {
                    if value.is_none() {
                        let line = self.record.position().map(|p| p.line());
                        return Err(self.error(line, Some(i), SamplesErrorKind::EmptyTime));
                    }
                    t = value;
                    time_at = i;
                }
                Column::Channel(c) => row.set(c, value),
                Column::OmegaTrue => row.omega_true = value,
                Column::EncoderTimeU => row.encoder_time_u = self.time_u(i, value)?,
            }
        }
        row.t = self.check_time(t, time_at)?;
        Ok(row)
    }

    /// Reads the rest of the file as column vectors: `t`, and of `wanted` the value columns
    /// the file has (a column not in the file is not in the result; `t` need not be listed).
    /// Every field of every column is still checked as [`SamplesReader`] does row by row; only
    /// the wanted columns are parsed to values and kept (the others are checked by
    /// a checker that does not compute the value, and accepts and refuses exactly what the parser does).
    pub fn read_columns(mut self, wanted: &[Column]) -> Result<SampleColumns, SamplesError> {
        let mut out = SampleColumns::default();
        self.read_columns_into(wanted, &mut out)?;
        Ok(out)
    }

    /// [`Self::read_columns`], appending to `out` (whose value columns must be those
    /// [`Self::kept_columns`] gives, or absent).
    fn read_columns_into(
        &mut self,
        wanted: &[Column],
        out: &mut SampleColumns,
    ) -> Result<(), SamplesError> {
        let time_at = self
            .columns
            .iter()
            .position(|c| *c == Column::Time)
            .unwrap_or(0);
        // Per field: the value column it fills, if wanted.
        let slots: Vec<Option<usize>> = self
            .columns
            .iter()
            .map(|c| {
                if wanted.contains(c) {
                    value_index(*c)
                } else {
                    None
                }
            })
            .collect();
        // Per field not kept: its value column, to note that it has values.
        let unkept: Vec<Option<usize>> = self
            .columns
            .iter()
            .zip(&slots)
            .map(|(c, slot)| {
                if slot.is_none() {
                    value_index(*c)
                } else {
                    None
                }
            })
            .collect();
        let mut kept: Vec<(usize, Vec<f64>)> = slots
            .iter()
            .enumerate()
            .filter_map(|(i, k)| k.map(|k| (i, out.values[k].take().unwrap_or_default())))
            .collect();
        let mut t_col = std::mem::take(&mut out.t);
        let result = (|| {
            while self.read_next()? {
                let mut t = None;
                let mut next_kept = 0;
                for (i, slot) in slots.iter().enumerate() {
                    if i == time_at {
                        t = self.field(i)?;
                        if t.is_none() {
                            let line = self.record.position().map(|p| p.line());
                            return Err(self.error(line, Some(i), SamplesErrorKind::EmptyTime));
                        }
                    } else if let Some(k) = *slot {
                        let mut value = self.field(i)?;
                        if k == TIME_U_INDEX {
                            value = self.time_u(i, value)?;
                        }
                        kept[next_kept].1.push(value.unwrap_or(f64::NAN));
                        next_kept += 1;
                    } else if unkept[i] == Some(TIME_U_INDEX) {
                        let value = self.field(i)?;
                        if self.time_u(i, value)?.is_some() {
                            out.unkept_values[TIME_U_INDEX] = true;
                        }
                    } else if self.check(i)?
                        && let Some(k) = unkept[i]
                    {
                        out.unkept_values[k] = true;
                    }
                }
                let t = self.check_time(t, time_at)?;
                t_col.push(t);
            }
            Ok(())
        })();
        out.t = t_col;
        for (i, col) in kept {
            if let Some(k) = slots[i] {
                out.values[k] = Some(col);
            }
        }
        result
    }

    /// Checks field `i` of the current record without keeping its value: whether it holds
    /// one.
    #[inline]
    fn check(&self, i: usize) -> Result<bool, SamplesError> {
        check_field(&self.record[i]).map_err(|kind| {
            let line = self.record.position().map(|p| p.line());
            self.error(line, Some(i), kind)
        })
    }
}

impl<R: Read> Iterator for SamplesReader<R> {
    type Item = Result<SampleRow, SamplesError>;

    fn next(&mut self) -> Option<Self::Item> {
        match self.read_next() {
            Ok(false) => None,
            Ok(true) => Some(self.parse_row()),
            Err(e) => Some(Err(e)),
        }
    }
}

/// Reads a whole samples CSV file.
pub fn read_samples(path: &Path) -> Result<Vec<SampleRow>, SamplesError> {
    SamplesReader::open(path)?.collect()
}

/// Reads `t` and the `wanted` value columns of a samples CSV file, checking every field (see
/// [`SamplesReader::read_columns`]).
///
/// The `csv` crate reads the header. The rows are first read by a fast path for quote-free
/// numeric rows (one pass a row over the file's bytes, splitting and parsing at once, in a
/// 256 KiB buffer), which gives up on any row it does not accept (a quote, a byte that is not
/// part of a number, a field count other than the header's, an empty or non-increasing `t`, a
/// value that is not a finite number); the `csv` path then reads the file, as below, and gives
/// the result or the error with its row and column. Both paths give the same columns, bit for
/// bit, where the fast path accepts a file.
///
/// A file of at least [`SPLIT_MIN_BYTES`] is read in two halves on two threads where the
/// machine has two cores (by either path): the second half starts after the first line end
/// past the middle. The result is that of reading the file in one pass, bit for bit: the
/// halves are joined only when both read without error, neither holds a quote (a quoted field
/// could hold a line end), and time increases across the join; otherwise the file is read
/// again in one pass, which gives the error with its line.
pub fn read_columns(path: &Path, wanted: &[Column]) -> Result<SampleColumns, SamplesError> {
    read_columns_split(path, wanted, SPLIT_MIN_BYTES)
}

/// The size from which [`read_columns`] reads a file in two halves, bytes.
pub const SPLIT_MIN_BYTES: u64 = 1 << 20;

fn read_columns_split(
    path: &Path,
    wanted: &[Column],
    min_bytes: u64,
) -> Result<SampleColumns, SamplesError> {
    let reader = SamplesReader::open(path)?;
    let two_cores = std::thread::available_parallelism().is_ok_and(|n| n.get() >= 2);
    let start = reader.csv.position().byte();
    let split = if two_cores {
        split_point(path, start, min_bytes)
    } else {
        None
    };
    let plan = fast::Plan::new(&reader.columns, wanted);
    if let Some(cols) = fast::read(path, start, split, &plan) {
        return Ok(cols);
    }
    if split.is_some()
        && let Some(cols) = read_halves(path, &reader, wanted, min_bytes)
    {
        return Ok(cols);
    }
    reader.read_columns(wanted)
}

/// Where the second half of the file's rows starts: after the first line end at or past the
/// middle of the rows from byte `start`; `None` for a file under `min_bytes` or without a line
/// end past the middle.
fn split_point(path: &Path, start: u64, min_bytes: u64) -> Option<u64> {
    use std::io::{Seek, SeekFrom};
    let size = std::fs::metadata(path).ok()?.len();
    if size < min_bytes || size <= start {
        return None;
    }
    let mid = start + (size - start) / 2;
    let mut probe = File::open(path).ok()?;
    probe.seek(SeekFrom::Start(mid)).ok()?;
    let mut buf = vec![0u8; 1 << 16];
    let mut at = mid;
    loop {
        let n = probe.read(&mut buf).ok()?;
        if n == 0 {
            return None;
        }
        if let Some(k) = buf[..n].iter().position(|&b| b == b'\n') {
            return Some(at + k as u64 + 1);
        }
        at += n as u64;
    }
}

/// A reader that notes whether a quote passed through it.
struct QuoteWatch<R> {
    inner: R,
    quote: bool,
}

impl<R: Read> Read for QuoteWatch<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.quote |= buf[..n].contains(&b'"');
        Ok(n)
    }
}

/// The two halves of the file's rows, read in parallel and joined; `None` where the one-pass
/// read must decide (see [`read_columns`]).
fn read_halves(
    path: &Path,
    header: &SamplesReader<File>,
    wanted: &[Column],
    min_bytes: u64,
) -> Option<SampleColumns> {
    use std::io::{Seek, SeekFrom};
    let start = header.csv.position().byte();
    let split = split_point(path, start, min_bytes)?;
    let half = |from: u64, len: Option<u64>| -> Option<(SampleColumns, bool)> {
        let mut file = File::open(path).ok()?;
        file.seek(SeekFrom::Start(from)).ok()?;
        let inner: Box<dyn Read + Send> = match len {
            Some(len) => Box::new(file.take(len)),
            None => Box::new(file),
        };
        let csv = csv::ReaderBuilder::new()
            .has_headers(false)
            .flexible(true)
            .buffer_capacity(1 << 16)
            .from_reader(QuoteWatch {
                inner,
                quote: false,
            });
        let mut reader = SamplesReader {
            file: header.file.clone(),
            csv,
            record: csv::ByteRecord::new(),
            columns: header.columns.clone(),
            previous_t: None,
        };
        let mut out = SampleColumns::default();
        reader.read_columns_into(wanted, &mut out).ok()?;
        Some((out, reader.csv.get_ref().quote))
    };
    let (first, second) = std::thread::scope(|s| {
        let second = s.spawn(|| half(split, None));
        let first = half(start, Some(split - start));
        (first, second.join().ok().flatten())
    });
    let ((mut out, q1), (mut rest, q2)) = (first?, second?);
    if q1 || q2 {
        return None;
    }
    if let (Some(last), Some(next)) = (out.t.last(), rest.t.first())
        && next <= last
    {
        return None;
    }
    // Column by column, each half's column freed once copied: the peak is the file's columns
    // and one half column.
    out.t.extend_from_slice(&rest.t);
    drop(std::mem::take(&mut rest.t));
    for k in 0..VALUE_COLUMNS.len() {
        if let (Some(a), Some(b)) = (out.values[k].as_mut(), rest.values[k].take()) {
            a.extend_from_slice(&b);
        }
        out.unkept_values[k] |= rest.unkept_values[k];
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read(text: &str) -> Result<Vec<SampleRow>, SamplesError> {
        SamplesReader::new(text.as_bytes(), "test.csv")?.collect()
    }

    #[test]
    fn reads_columns_in_any_order_with_gaps() {
        let rows = read("encoder,t,gyro\n0.5,0.001,1e-3\n,0.002,\n").unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].encoder, Some(0.5));
        assert_eq!(rows[0].gyro, Some(1e-3));
        assert_eq!(rows[0].accel_tangential, None);
        assert_eq!(rows[1].t, 0.002);
        assert_eq!(rows[1].gyro, None);
    }

    #[test]
    fn write_then_read_is_bit_exact() {
        let rows = vec![
            SampleRow {
                t: 0.1,
                gyro: Some(0.1 + 0.2),
                encoder: Some(6.283185307179587),
                omega_true: Some(-1e-300),
                ..Default::default()
            },
            SampleRow {
                t: 0.2,
                gyro: None,
                encoder: Some(1.0 / 3.0),
                omega_true: Some(2.5),
                ..Default::default()
            },
        ];
        let mut w = SamplesWriter::new(
            Vec::new(),
            &[
                Column::Channel(Channel::Gyro),
                Column::Channel(Channel::Encoder),
                Column::OmegaTrue,
            ],
        )
        .unwrap();
        for r in &rows {
            w.write(r).unwrap();
        }
        let bytes = w.finish().unwrap();
        let text = String::from_utf8(bytes).unwrap();
        assert!(text.starts_with("t,gyro,encoder,omega_true\n"));
        assert_eq!(read(&text).unwrap(), rows);
    }

    #[test]
    fn writer_refuses_values_the_reader_would_refuse() {
        let mut w = SamplesWriter::new(Vec::new(), &[Column::Channel(Channel::Gyro)]).unwrap();
        w.write(&SampleRow {
            t: 0.1,
            gyro: Some(1.0),
            ..Default::default()
        })
        .unwrap();
        for (t, gyro) in [(0.2, f64::NAN), (0.2, f64::INFINITY), (f64::NAN, 1.0)] {
            let e = w
                .write(&SampleRow {
                    t,
                    gyro: Some(gyro),
                    ..Default::default()
                })
                .unwrap_err();
            assert_eq!(e.kind(), std::io::ErrorKind::InvalidInput);
            assert!(e.to_string().contains("expected a finite number"), "{e}");
        }
        let text = String::from_utf8(w.finish().unwrap()).unwrap();
        assert_eq!(text, "t,gyro\n0.1,1.0\n");
        assert_eq!(read(&text).unwrap().len(), 1);
    }

    /// `encoder_time_u` is written and read back bit for bit, by the row reader, the column
    /// reader (kept or only checked) and the fast path; an older file without it reads as
    /// before (no u); the writer refuses a negative or non-finite one.
    #[test]
    fn encoder_time_u_round_trips_and_older_files_read_as_before() {
        let rows = vec![
            SampleRow {
                t: 0.1,
                encoder: Some(1.25),
                encoder_time_u: Some(1.0 / 3.0 * 1e-4),
                ..Default::default()
            },
            SampleRow {
                t: 0.2,
                gyro: Some(0.5),
                ..Default::default()
            },
            SampleRow {
                t: 0.3,
                encoder: Some(1.5),
                encoder_time_u: Some(0.0),
                ..Default::default()
            },
        ];
        let mut w = SamplesWriter::new(
            Vec::new(),
            &[
                Column::EncoderTimeU,
                Column::Channel(Channel::Gyro),
                Column::Channel(Channel::Encoder),
            ],
        )
        .unwrap();
        for r in &rows {
            w.write(r).unwrap();
        }
        for bad in [-1e-6, f64::NAN, f64::INFINITY] {
            let e = w
                .write(&SampleRow {
                    t: 0.4,
                    encoder: Some(1.0),
                    encoder_time_u: Some(bad),
                    ..Default::default()
                })
                .unwrap_err();
            assert_eq!(e.kind(), std::io::ErrorKind::InvalidInput);
            assert!(e.to_string().contains("`encoder_time_u`"), "{e}");
            assert!(e.to_string().contains(">= 0"), "{e}");
        }
        let text = String::from_utf8(w.finish().unwrap()).unwrap();
        assert!(
            text.starts_with("t,gyro,encoder,encoder_time_u\n"),
            "{text}"
        );
        assert_eq!(read(&text).unwrap(), rows);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("u.csv");
        std::fs::write(&path, &text).unwrap();
        let cols = read_columns(
            &path,
            &[Column::Channel(Channel::Encoder), Column::EncoderTimeU],
        )
        .unwrap();
        let u = cols.column(Column::EncoderTimeU).unwrap();
        assert_eq!(u[0].to_bits(), (1.0f64 / 3.0 * 1e-4).to_bits());
        assert!(u[1].is_nan());
        assert_eq!(cols.row(2).encoder_time_u, Some(0.0));
        let cols = read_columns(&path, &[Column::Channel(Channel::Gyro)]).unwrap();
        assert!(cols.column(Column::EncoderTimeU).is_none());
        assert!(cols.has_values(Column::EncoderTimeU), "checked, not kept");
        assert_eq!(cols.row(0).encoder_time_u, None);
        // An older file, without the column: no u in any row.
        let old = "t,gyro,encoder\n0.1,,1.25\n0.2,0.5,\n";
        assert!(
            read(old)
                .unwrap()
                .iter()
                .all(|r| r.encoder_time_u.is_none())
        );
        std::fs::write(&path, old).unwrap();
        let cols = read_columns(&path, &[Column::EncoderTimeU]).unwrap();
        assert!(cols.column(Column::EncoderTimeU).is_none());
        assert!(!cols.has_values(Column::EncoderTimeU));
    }

    /// A negative or NaN `encoder_time_u` is refused with its line and column, by every
    /// reader, kept or only checked; −0 is 0.
    #[test]
    fn a_bad_encoder_time_u_is_refused_with_where_it_is() {
        let (line, col, k) = kind("t,encoder,encoder_time_u\n0.1,1,1e-4\n0.2,1,-2e-5\n");
        assert_eq!(
            (line, col.as_deref()),
            (Some(3), Some("3 (`encoder_time_u`)"))
        );
        assert_eq!(
            k,
            SamplesErrorKind::NegativeUncertainty {
                value: "-2e-5".into()
            }
        );
        assert!(
            k.to_string().contains("expected a time uncertainty >= 0 s"),
            "{k}"
        );
        let (_, col, k) = kind("t,encoder_time_u\n0.1,NaN\n");
        assert_eq!(col.as_deref(), Some("2 (`encoder_time_u`)"));
        assert!(matches!(k, SamplesErrorKind::NotFinite { .. }), "{k:?}");
        assert_eq!(
            read("t,encoder_time_u\n0.1,-0\n").unwrap()[0].encoder_time_u,
            Some(0.0)
        );
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.csv");
        for (text, negative) in [
            ("t,encoder,encoder_time_u\n0.1,1,1e-4\n0.2,1,-2e-5\n", true),
            ("t,encoder_time_u,encoder\n0.1,nan,1\n", false),
        ] {
            std::fs::write(&path, text).unwrap();
            for wanted in [
                vec![Column::EncoderTimeU],
                vec![Column::Channel(Channel::Encoder)],
                vec![],
            ] {
                for min_bytes in [0, SPLIT_MIN_BYTES] {
                    let e = read_columns_split(&path, &wanted, min_bytes).unwrap_err();
                    assert!(e.to_string().contains("`encoder_time_u`"), "{e}");
                    assert_eq!(
                        matches!(e.kind, SamplesErrorKind::NegativeUncertainty { .. }),
                        negative,
                        "{e}"
                    );
                }
            }
        }
        let ok = "t,encoder_time_u\n0.1,-0\n0.2,5e-5\n";
        std::fs::write(&path, ok).unwrap();
        let cols = read_columns_split(&path, &[Column::EncoderTimeU], 0).unwrap();
        assert_eq!(cols.column(Column::EncoderTimeU).unwrap(), &[0.0, 5e-5]);
    }

    fn kind(text: &str) -> (Option<u64>, Option<String>, SamplesErrorKind) {
        let e = read(text).unwrap_err();
        assert_eq!(e.file, "test.csv");
        (e.line, e.column, e.kind)
    }

    #[test]
    fn bad_input_names_line_and_column() {
        let (line, col, k) = kind("t,gyro\n0.1,1.0\n0.2,1.o\n");
        assert_eq!(line, Some(3));
        assert_eq!(col.as_deref(), Some("2 (`gyro`)"));
        assert_eq!(
            k,
            SamplesErrorKind::NotANumber {
                value: "1.o".into()
            }
        );

        let (line, col, k) = kind("t,gyro\n0.1,NaN\n");
        assert_eq!((line, col.as_deref()), (Some(2), Some("2 (`gyro`)")));
        assert!(matches!(k, SamplesErrorKind::NotFinite { .. }));
        assert!(matches!(
            kind("t,gyro\n0.1,inf\n").2,
            SamplesErrorKind::NotFinite { .. }
        ));

        let (line, _, k) = kind("t,gyro\n0.2,1\n0.1,1\n");
        assert_eq!(line, Some(3));
        assert_eq!(
            k,
            SamplesErrorKind::TimeNotIncreasing {
                t: 0.1,
                previous: 0.2
            }
        );
        assert!(matches!(
            kind("t,gyro\n0.2,1\n0.2,1\n").2,
            SamplesErrorKind::TimeNotIncreasing { .. }
        ));

        let (line, col, k) = kind("t,gyro,magnetometer\n");
        assert_eq!(
            (line, col.as_deref()),
            (Some(1), Some("3 (`magnetometer`)"))
        );
        assert_eq!(k, SamplesErrorKind::UnknownColumn("magnetometer".into()));

        assert_eq!(kind("gyro\n1\n").2, SamplesErrorKind::MissingTime);
        assert_eq!(kind("").2, SamplesErrorKind::Empty);
        assert_eq!(
            kind("t,t\n").2,
            SamplesErrorKind::DuplicateColumn("t".into())
        );
        assert_eq!(kind("t,gyro\n,1\n").2, SamplesErrorKind::EmptyTime);
        assert!(matches!(
            kind("t,gyro\n0.1,1,2\n").2,
            SamplesErrorKind::Csv(_)
        ));
    }

    /// What `str::parse::<f64>` makes of a field (ASCII whitespace trimmed): `Ok(None)` when
    /// empty, the bits of a finite number, or which error.
    fn reference(raw: &[u8]) -> Result<Option<u64>, &'static str> {
        let f = raw.trim_ascii();
        if f.is_empty() {
            return Ok(None);
        }
        match std::str::from_utf8(f)
            .ok()
            .and_then(|f| f.parse::<f64>().ok())
        {
            Some(v) if v.is_finite() => Ok(Some(v.to_bits())),
            Some(_) => Err("not finite"),
            None => Err("not a number"),
        }
    }

    fn ours(raw: &[u8]) -> Result<Option<u64>, &'static str> {
        match parse_field(raw) {
            Ok(v) => Ok(v.map(f64::to_bits)),
            Err(SamplesErrorKind::NotFinite { .. }) => Err("not finite"),
            Err(SamplesErrorKind::NotANumber { .. }) => Err("not a number"),
            Err(e) => panic!("unexpected {e}"),
        }
    }

    /// Awkward fields: signed zeros, subnormals and their rounding edges, the largest
    /// finite and just past it, 17 and 800 digits, halfway cases, exponent forms, and what
    /// `str::parse` refuses.
    pub(super) const AWKWARD: &[&str] = &[
        "0",
        "-0",
        "+0",
        "-0.0",
        "0e0",
        "-0e-5",
        "000001.000",
        "1e-308",
        "2.2250738585072011e-308",
        "2.2250738585072014e-308",
        "4.9e-324",
        "5e-324",
        "2.4703282292062327e-324",
        "2.4703282292062328e-324",
        "1e-400",
        "-1e-400",
        "1.7976931348623157e308",
        "1.7976931348623158e308",
        "1.7976931348623159e308",
        "1e309",
        "0.1",
        "0.30000000000000004",
        "0.1234567890123456789",
        "6.283185307179586",
        "9007199254740993",
        "9007199254740992.5",
        "123456789012345678901234567890",
        "-.5e-3",
        ".5",
        "5.",
        "1E+05",
        "1e+5",
        "1e-05",
        "1.5e0",
        "+1.5",
        " 1.5 ",
        "\t2\t",
        ".",
        "e5",
        "1e",
        "1e+",
        "1e-",
        "+",
        "-",
        "--1",
        "1_0",
        "0x10",
        "1,5",
        "1.2.3",
        "1e5e5",
        "inf",
        "-inf",
        "+inf",
        "Infinity",
        "-infinity",
        "INF",
        "NaN",
        "nan",
        "-nan",
        "+NaN",
        "snan",
        "1d5",
        "1.0f",
        "\u{a0}1",
        "１",
        "1e5000000000",
        "1e-5000000000",
        "0.000000000000000000000000000000000000000000001e45",
    ];

    #[test]
    fn fields_parse_bit_for_bit_as_str_parse() {
        let long = format!("0.{}", "1234567890".repeat(80));
        let mut cases: Vec<String> = AWKWARD.iter().map(|s| s.to_string()).collect();
        cases.push(long);
        // Every f64 bit pattern class: shortest round-trip, `{:e}`, and 17 significant
        // digits, of pseudo-random bits (subnormals and huge values included).
        let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        for _ in 0..20_000 {
            let v = f64::from_bits(next());
            cases.push(format!("{v:?}"));
            cases.push(format!("{v:e}"));
            cases.push(format!("{v:.16e}"));
        }
        // Random decimal strings: up to 25 digits, a point anywhere, an exponent to ±350.
        for _ in 0..60_000 {
            let r = next();
            let digits = 1 + (r % 25) as usize;
            let mut s = String::new();
            if r & (1 << 8) != 0 {
                s.push('-');
            }
            let point = (r >> 9) as usize % (digits + 2);
            for k in 0..digits {
                if k == point {
                    s.push('.');
                }
                s.push(char::from(b'0' + (next() % 10) as u8));
            }
            if r & (1 << 20) != 0 {
                s.push_str(&format!("e{}", (next() % 701) as i64 - 350));
            }
            cases.push(s);
        }
        // The checker's edges: mantissa length, exponent digits and size.
        for c in [
            "1e249",
            "1e250",
            "9.99e249",
            "-1e-249",
            "1e-250",
            "1e0249",
            "1e+99",
            "1e-",
            "1.e5",
            ".e5",
            "+.5",
            "-.",
            "0.1234567890123456789012345678901234567",
            "0.12345678901234567890123456789012345678",
            "1234567890123456789012345678901234567890e249",
            "12345678901234567890123456789012345678901e249",
            "99999999999999999999999999999999999999999e280",
            "12345678.12345678e12",
            "1234567:",
            "12345678:",
            "12345678/",
            "0.000000000000000000000000000000000000000000001e300",
        ] {
            cases.push(c.into());
        }
        cases.push(format!("{}e10", "9".repeat(300)));
        cases.push("9".repeat(309));
        let mut accepted = 0;
        for c in &cases {
            let (a, b) = (ours(c.as_bytes()), reference(c.as_bytes()));
            assert_eq!(a, b, "field `{c}`");
            assert_eq!(
                check_field(c.as_bytes()),
                parse_field(c.as_bytes()).map(|v| v.is_some()),
                "checking `{c}`"
            );
            accepted += usize::from(matches!(a, Ok(Some(_))));
        }
        // The test parses: most cases are numbers, the awkward refusals are refused.
        assert!(accepted > 100_000, "{accepted}");
        assert_eq!(ours(b"-0"), Ok(Some((-0.0f64).to_bits())));
        assert_eq!(ours(b"1e"), Err("not a number"));
        assert_eq!(ours(b"inf"), Err("not finite"));
        assert_eq!(ours(b"  "), Ok(None));
    }

    #[test]
    fn the_repository_csv_files_parse_bit_for_bit() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let mut fields = 0;
        for file in [
            "crates/simulator/examples/encoder_sys.csv",
            "devices/encoder_sys.csv",
        ] {
            let text = std::fs::read_to_string(root.join(file)).unwrap();
            for line in text.lines() {
                for f in line.split(',') {
                    assert_eq!(ours(f.as_bytes()), reference(f.as_bytes()), "{file}: `{f}`");
                    fields += 1;
                }
            }
        }
        assert!(fields > 100, "{fields}");
    }

    /// A file with the awkward values in every column, empty fields among them, read both
    /// ways: every value is `str::parse`'s bit for bit, an empty field stays missing (None in
    /// rows, NaN in columns), and the columns not asked for are not kept.
    #[test]
    fn a_file_of_awkward_values_reads_bit_for_bit_both_ways() {
        let good: Vec<&str> = AWKWARD
            .iter()
            .copied()
            .filter(|f| matches!(reference(f.as_bytes()), Ok(Some(_))))
            .collect();
        let mut text = String::from("t, gyro ,encoder,omega_true,accel_tangential\n");
        let mut expect: Vec<[Option<u64>; 4]> = Vec::new();
        for i in 0..300usize {
            let mut row = [None; 4];
            text.push_str(&format!("{}", 0.001 * (i + 1) as f64));
            for (k, slot) in row.iter_mut().enumerate() {
                text.push(',');
                if (i + k) % 7 != 3 {
                    let f = good[(i * 5 + k * 11) % good.len()];
                    text.push_str(f);
                    *slot = reference(f.as_bytes()).unwrap();
                }
            }
            text.push('\n');
            expect.push(row);
        }
        assert!(good.len() > 30);
        let rows = read(&text).unwrap();
        let cols = SamplesReader::new(text.as_bytes(), "test.csv")
            .unwrap()
            .read_columns(&[
                Column::Channel(Channel::Gyro),
                Column::Channel(Channel::Encoder),
                Column::OmegaTrue,
                Column::Channel(Channel::Centripetal),
            ])
            .unwrap();
        assert_eq!(rows.len(), 300);
        assert_eq!(cols.len(), 300);
        assert!(cols.channel(Channel::Tangential).is_none(), "not asked for");
        assert!(
            cols.channel(Channel::Centripetal).is_none(),
            "not in the file"
        );
        let bits = |v: Option<f64>| v.map(f64::to_bits);
        let col_bits = |c: Column, i: usize| {
            let v = cols.column(c).unwrap()[i];
            (!v.is_nan()).then_some(v.to_bits())
        };
        for (i, (r, e)) in rows.iter().zip(&expect).enumerate() {
            assert_eq!(r.t.to_bits(), cols.t[i].to_bits());
            assert_eq!(bits(r.gyro), e[0], "row {i}");
            assert_eq!(bits(r.encoder), e[1], "row {i}");
            assert_eq!(bits(r.omega_true), e[2], "row {i}");
            assert_eq!(bits(r.accel_tangential), e[3], "row {i}");
            assert_eq!(col_bits(Column::Channel(Channel::Gyro), i), e[0], "row {i}");
            assert_eq!(
                col_bits(Column::Channel(Channel::Encoder), i),
                e[1],
                "row {i}"
            );
            assert_eq!(col_bits(Column::OmegaTrue, i), e[2], "row {i}");
            let mut back = cols.row(i);
            back.accel_tangential = r.accel_tangential;
            assert_eq!(bits(back.gyro), bits(r.gyro));
            assert_eq!(back.t.to_bits(), r.t.to_bits());
        }
        // Missing values are there, as NaN in the columns.
        assert!(expect.iter().any(|e| e[0].is_none()));
        assert_eq!(SampleColumns::from_rows(&rows).to_rows(), rows);
    }

    #[test]
    fn columns_keep_the_row_reader_errors() {
        let cols = |text: &str| {
            SamplesReader::new(text.as_bytes(), "test.csv")
                .and_then(|r| r.read_columns(&[Column::Channel(Channel::Gyro)]))
        };
        for text in [
            "t,gyro,encoder\n0.1,1.0,2\n0.2,1.o,2\n",
            "t,gyro,encoder\n0.1,1.0,x\n",
            "t,gyro\n0.1,NaN\n",
            "t,gyro\n0.2,1\n0.1,1\n",
            "t,gyro\n,1\n",
            "t,gyro\n0.1,1,2\n",
        ] {
            assert_eq!(cols(text).unwrap_err(), read(text).unwrap_err(), "{text}");
        }
        let empty = cols("t,gyro,encoder\n0.1,1.0, \n0.2,2.0,\n").unwrap();
        assert!(!empty.has_values(Column::Channel(Channel::Encoder)));
        assert!(empty.has_values(Column::Channel(Channel::Gyro)));
        let one = cols("t,gyro,encoder\n0.1,,\n0.2,,-1e-3\n").unwrap();
        assert!(one.has_values(Column::Channel(Channel::Encoder)));
        assert!(!one.has_values(Column::Channel(Channel::Gyro)));
        assert!(!one.has_values(Column::OmegaTrue), "not in the file");
        let e = cols("t,gyro,encoder\n0.1,1.0,2\n0.2,1.0,2.x\n").unwrap_err();
        assert_eq!(
            e.to_string(),
            "test.csv:3, column 3 (`encoder`): `2.x` is not a number"
        );
    }

    /// The columns' bits (NaN for missing compares equal), for exact comparison.
    pub(super) fn col_bits(c: &SampleColumns) -> Vec<Vec<u64>> {
        let mut out = vec![c.t.iter().map(|v| v.to_bits()).collect()];
        for k in 0..VALUE_COLUMNS.len() {
            out.push(c.values[k].iter().flatten().map(|v| v.to_bits()).collect());
        }
        out
    }

    /// A file read in two halves on two threads is the file read in one pass, bit for bit,
    /// and where the halves cannot be joined (an error in either, a quote, time that does not
    /// increase across the join) the one-pass read decides, error line included.
    #[test]
    fn a_file_read_in_halves_is_the_file_read_in_one_pass() {
        let dir = tempfile::tempdir().unwrap();
        let wanted = [
            Column::Channel(Channel::Gyro),
            Column::OmegaTrue,
            Column::Channel(Channel::Encoder),
        ];
        let mut x: u64 = 0x2545_F491_4F6C_DD1D;
        let mut rows = Vec::new();
        for i in 0..4000usize {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let g = f64::from_bits(x) % 1e3;
            let g = if g.is_finite() { g } else { 0.5 };
            let gyro = if i % 13 == 5 {
                String::new()
            } else {
                format!("{g:?}")
            };
            rows.push(format!(
                "{:?},{gyro},{:e},{:?},{}",
                i as f64 * 1e-3,
                (x >> 11) as f64 / 3.0,
                (i as f64).sin(),
                if i % 3 == 0 { "0.0" } else { "" }
            ));
        }
        let header = "t,gyro,accel_tangential,encoder,omega_true";
        let file = |name: &str, rows: &[String], end: &str| {
            let path = dir.path().join(name);
            let mut text = format!("{header}{end}");
            for r in rows {
                text.push_str(r);
                text.push_str(end);
            }
            std::fs::write(&path, text).unwrap();
            path
        };
        let one_pass = |path: &Path| SamplesReader::open(path).unwrap().read_columns(&wanted);
        let halves = |path: &Path| {
            let header = SamplesReader::open(path).unwrap();
            read_halves(path, &header, &wanted, 0)
        };
        for (name, end) in [("lf.csv", "\n"), ("crlf.csv", "\r\n")] {
            let path = file(name, &rows, end);
            let joined = halves(&path).expect("joined");
            let seq = one_pass(&path).unwrap();
            assert_eq!(seq.len(), 4000);
            assert_eq!(col_bits(&joined), col_bits(&seq), "{name}");
            let via = read_columns_split(&path, &wanted, 0).unwrap();
            assert_eq!(col_bits(&via), col_bits(&seq), "{name}");
            assert!(via.channel(Channel::Tangential).is_none());
            for c in Column::ALL {
                let expect =
                    ![Column::Channel(Channel::Centripetal), Column::EncoderTimeU].contains(&c);
                assert_eq!(via.has_values(c), expect, "{c:?}");
                assert_eq!(seq.has_values(c), expect, "{c:?}");
            }
        }
        // An error in the second half, in a column not kept, and at the first half's end.
        for (at, bad) in [(3500, "1.o"), (2500, "x"), (100, "NaN"), (1999, "")] {
            let mut broken = rows.clone();
            let mut fields: Vec<&str> = broken[at].split(',').collect();
            let k = if bad.is_empty() { 0 } else { 2 };
            fields[k] = bad;
            broken[at] = fields.join(",");
            let path = file("broken.csv", &broken, "\n");
            assert!(halves(&path).is_none(), "{at}");
            let e = read_columns_split(&path, &wanted, 0).unwrap_err();
            assert_eq!(e, one_pass(&path).unwrap_err());
            assert_eq!(e.line, Some(at as u64 + 2), "{e}");
        }
        // Time that goes back across the join: each half alone is fine.
        let path = file("lf.csv", &rows, "\n");
        let size = std::fs::metadata(&path).unwrap().len();
        let text = std::fs::read_to_string(&path).unwrap();
        let mid = (header.len() as u64 + 1 + (size - header.len() as u64 - 1) / 2) as usize;
        let join = mid + text[mid..].find('\n').unwrap() + 1;
        let first_after: usize = text[..join].lines().count() - 1;
        let mut back = rows.clone();
        back[first_after] =
            back[first_after].replacen(&format!("{:?}", first_after as f64 * 1e-3), "0.0005", 1);
        let path = file("back.csv", &back, "\n");
        assert!(halves(&path).is_none());
        let e = read_columns_split(&path, &wanted, 0).unwrap_err();
        assert!(
            matches!(e.kind, SamplesErrorKind::TimeNotIncreasing { .. }),
            "{e}"
        );
        assert_eq!(e, one_pass(&path).unwrap_err());
        // A quoted field anywhere: the one pass reads it.
        let mut quoted = rows.clone();
        let mut fields: Vec<String> = quoted[10].split(',').map(String::from).collect();
        fields[1] = format!("\"{}\"", fields[1]);
        quoted[10] = fields.join(",");
        let path = file("quoted.csv", &quoted, "\n");
        assert!(halves(&path).is_none());
        let seq = one_pass(&path).unwrap();
        assert_eq!(
            col_bits(&read_columns_split(&path, &wanted, 0).unwrap()),
            col_bits(&seq)
        );
        let plain = one_pass(&file("plain.csv", &rows, "\n")).unwrap();
        assert_eq!(
            col_bits(&seq),
            col_bits(&plain),
            "the quotes are not part of the value"
        );
    }

    #[test]
    fn error_message_is_readable() {
        let e = read("t,gyro\n0.1,x\n").unwrap_err();
        assert_eq!(
            e.to_string(),
            "test.csv:2, column 2 (`gyro`): `x` is not a number"
        );
    }
}
