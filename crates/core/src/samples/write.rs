//! The samples CSV writer.

use std::io::Write;

use super::{Column, SampleRow};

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
    /// A NaN or infinite value, or a negative `encoder_time_u`, is refused (`InvalidInput`,
    /// naming the column and the row's time) and nothing of the row is written: the reader
    /// would refuse the file.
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
                Column::EncoderTimeU => row.encoder_time_u,
            };
            if let Some(v) = v {
                if !v.is_finite() || (*c == Column::EncoderTimeU && v < 0.0) {
                    return Err(std::io::Error::new(
                        std::io::ErrorKind::InvalidInput,
                        format!(
                            "samples row at t = {} s: column `{}` is {v}, expected a finite \
                             number{}",
                            row.t,
                            c.name(),
                            if *c == Column::EncoderTimeU {
                                " >= 0"
                            } else {
                                ""
                            }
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
