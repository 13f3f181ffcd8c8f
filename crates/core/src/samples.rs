//! The samples CSV: one row per sample tick, one column per channel.
//!
//! Columns (any order, each at most once, a header row first):
//! - `t`: time in s, strictly increasing (required);
//! - `gyro`: the gyro's output, in the unit the bench config gives;
//! - `accel_tangential`, `accel_centripetal`: accelerometer outputs in g;
//! - `encoder`: the encoder's angle in rad as the encoder reports it (may wrap at 2π);
//! - `omega_true`: the true rate in rad/s (simulations only).
//!
//! A channel's column may be absent; an empty field means that channel gave no sample at that
//! tick. Every value must be a finite number: NaN, infinity, a malformed number, time that does
//! not increase or an unknown column is an error naming the file, line and column.

use std::fs::File;
use std::io::{Read, Write};
use std::path::Path;

use crate::Channel;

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
}

impl Column {
    /// Every column, in the order the writer puts them.
    pub const ALL: [Column; 6] = [
        Column::Time,
        Column::Channel(Channel::Gyro),
        Column::Channel(Channel::Tangential),
        Column::Channel(Channel::Centripetal),
        Column::Channel(Channel::Encoder),
        Column::OmegaTrue,
    ];

    /// The column's header name.
    pub fn name(self) -> &'static str {
        match self {
            Column::Time => "t",
            Column::Channel(c) => c.sample_column(),
            Column::OmegaTrue => "omega_true",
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
        "unknown column `{0}`: expected t, gyro, accel_tangential, accel_centripetal, encoder, omega_true"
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

/// Reads a samples CSV row by row, checking every field.
pub struct SamplesReader<R: Read> {
    file: String,
    records: csv::StringRecordsIntoIter<R>,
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
            .trim(csv::Trim::All)
            .flexible(true)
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
            records: csv.into_records(),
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

    fn parse_row(&mut self, record: &csv::StringRecord) -> Result<SampleRow, SamplesError> {
        let line = record.position().map(|p| p.line());
        if record.len() != self.columns.len() {
            return Err(self.error(
                line,
                None,
                SamplesErrorKind::Csv(format!(
                    "{} fields, expected {} as in the header",
                    record.len(),
                    self.columns.len()
                )),
            ));
        }
        let mut row = SampleRow::default();
        let mut t = None;
        for (i, field) in record.iter().enumerate() {
            let value = if field.is_empty() {
                None
            } else {
                let v: f64 = field.parse().map_err(|_| {
                    self.error(
                        line,
                        Some(i),
                        SamplesErrorKind::NotANumber {
                            value: field.into(),
                        },
                    )
                })?;
                if !v.is_finite() {
                    return Err(self.error(
                        line,
                        Some(i),
                        SamplesErrorKind::NotFinite {
                            value: field.into(),
                        },
                    ));
                }
                Some(v)
            };
            match self.columns[i] {
                Column::Time => {
                    t =
                        Some(value.ok_or_else(|| {
                            self.error(line, Some(i), SamplesErrorKind::EmptyTime)
                        })?)
                }
                Column::Channel(c) => row.set(c, value),
                Column::OmegaTrue => row.omega_true = value,
            }
        }
        let t = t.ok_or_else(|| self.error(line, None, SamplesErrorKind::MissingTime))?;
        if let Some(previous) = self.previous_t
            && t <= previous
        {
            let col = self.columns.iter().position(|c| *c == Column::Time);
            return Err(self.error(
                line,
                col,
                SamplesErrorKind::TimeNotIncreasing { t, previous },
            ));
        }
        self.previous_t = Some(t);
        row.t = t;
        Ok(row)
    }
}

impl<R: Read> Iterator for SamplesReader<R> {
    type Item = Result<SampleRow, SamplesError>;

    fn next(&mut self) -> Option<Self::Item> {
        let record = match self.records.next()? {
            Ok(r) => r,
            Err(e) => {
                let line = e.position().map(|p| p.line());
                return Some(Err(self.error(
                    line,
                    None,
                    SamplesErrorKind::Csv(e.to_string()),
                )));
            }
        };
        Some(self.parse_row(&record))
    }
}

/// Reads a whole samples CSV file.
pub fn read_samples(path: &Path) -> Result<Vec<SampleRow>, SamplesError> {
    SamplesReader::open(path)?.collect()
}

/// Writes the samples CSV. Numbers are written with Rust's shortest round-trip formatting, so a
/// file read back gives the same `f64`s bit for bit.
pub struct SamplesWriter<W: Write> {
    out: W,
    columns: Vec<Column>,
    line: String,
}

impl<W: Write> SamplesWriter<W> {
    /// Starts a file with the given columns (`t` is always written first and need not be listed).
    pub fn new(mut out: W, columns: &[Column]) -> std::io::Result<Self> {
        let mut cols = vec![Column::Time];
        cols.extend(
            Column::ALL
                .into_iter()
                .filter(|c| *c != Column::Time && columns.contains(c)),
        );
        let header: Vec<&str> = cols.iter().map(|c| c.name()).collect();
        writeln!(out, "{}", header.join(","))?;
        Ok(SamplesWriter {
            out,
            columns: cols,
            line: String::new(),
        })
    }

    /// Writes one row; values of columns not in the header are ignored.
    ///
    /// A NaN or infinite value is refused (`InvalidInput`, naming the column and the row's
    /// time) and nothing of the row is written: the reader would refuse the file.
    pub fn write(&mut self, row: &SampleRow) -> std::io::Result<()> {
        use std::fmt::Write as _;
        self.line.clear();
        for (i, c) in self.columns.iter().enumerate() {
            if i > 0 {
                self.line.push(',');
            }
            let v = match c {
                Column::Time => Some(row.t),
                Column::Channel(ch) => row.get(*ch),
                Column::OmegaTrue => row.omega_true,
            };
            if let Some(v) = v {
                if !v.is_finite() {
                    return Err(std::io::Error::new(
                        std::io::ErrorKind::InvalidInput,
                        format!(
                            "samples row at t = {} s: column `{}` is {v}, expected a finite number",
                            row.t,
                            c.name()
                        ),
                    ));
                }
                let _ = write!(self.line, "{v:?}");
            }
        }
        self.line.push('\n');
        self.out.write_all(self.line.as_bytes())
    }

    /// Flushes and returns the writer.
    pub fn finish(mut self) -> std::io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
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

    #[test]
    fn error_message_is_readable() {
        let e = read("t,gyro\n0.1,x\n").unwrap_err();
        assert_eq!(
            e.to_string(),
            "test.csv:2, column 2 (`gyro`): `x` is not a number"
        );
    }
}
