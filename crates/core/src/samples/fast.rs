//! The fast path of [`super::read_columns`]: quote-free numeric rows read straight from the
//! file's bytes, one pass a row that splits the fields and parses (or checks) them at once.
//!
//! The `csv` crate stays the parser of record: it reads the header (the plan here is made from
//! the columns it found), and it reads the whole file again whenever the fast path meets a row
//! it does not accept. The fast path accepts only what the `csv` path reads to the same result,
//! bit for bit, and gives up (`None`) on anything else, without an error of its own:
//! - records end at any run of `\r` and `\n` (the `csv` crate's CRLF terminator: `\r`, `\n` or
//!   `\r\n`, and an empty line is no record); a missing last line end is accepted at the end
//!   of the file;
//! - a field is blanks (space, tab), then nothing or one number, then blanks; anything else
//!   (a quote, another byte, a field count other than the header's) gives up;
//! - a number kept is `fast-float2`'s `parse_partial`, which is its `parse` of the bytes it
//!   consumed, so exactly the value [`super::parse_field`] gives the field (the field ends
//!   there, or the path gives up); a NaN or infinite value gives up;
//! - a number checked but not kept is a plain decimal ([`plain_len`], the rule of
//!   `super::check_field`) or else a finite `parse_partial`;
//! - `t` must be present and increase strictly, else the path gives up;
//! - an `encoder_time_u` field (kept or checked) is parsed, and a negative one gives up.
//!
//! Giving up is never an error: the `csv` path reads the file and gives the result, or the
//! error with its line and column.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use super::{Column, SampleColumns, TIME_U_INDEX, digit_run, value_index};

/// The read buffer of one region, bytes; a line longer than this gives up.
const BUFFER_BYTES: usize = 1 << 18;

/// What the fast path does with one field of a row.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Field {
    /// `t`: parsed, required, increasing.
    Time,
    /// A kept value column: parsed into the `k`-th kept column.
    Keep(usize),
    /// A column checked, not kept: its value column (to note that it has values), if any.
    Check(Option<usize>),
}

/// The fields of a row, in file order, and the value column of each kept column.
#[derive(Debug, Clone)]
pub(super) struct Plan {
    fields: Vec<Field>,
    kept: Vec<usize>,
}

impl Plan {
    /// The plan for a file with the header `columns`, keeping the value columns in `wanted`
    /// (as `SamplesReader::read_columns` does).
    pub(super) fn new(columns: &[Column], wanted: &[Column]) -> Plan {
        let mut kept = Vec::new();
        let fields = columns
            .iter()
            .map(|c| match (c, value_index(*c)) {
                (Column::Time, _) => Field::Time,
                (_, Some(k)) if wanted.contains(c) => {
                    kept.push(k);
                    Field::Keep(kept.len() - 1)
                }
                (_, k) => Field::Check(k),
            })
            .collect();
        Plan { fields, kept }
    }
}

/// The rows of one region of the file, as columns.
#[derive(Debug, Default)]
struct Part {
    t: Vec<f64>,
    kept: Vec<Vec<f64>>,
    unkept_values: [bool; 6],
}

/// Whether `b` ends a field: a comma or a record terminator.
#[inline]
fn ends_field(b: Option<&u8>) -> bool {
    matches!(b, None | Some(b',' | b'\r' | b'\n'))
}

/// `p` moved past blanks (space, tab).
#[inline]
fn skip_blanks(buf: &[u8], mut p: usize) -> usize {
    while matches!(buf.get(p), Some(b' ' | b'\t')) {
        p += 1;
    }
    p
}

/// `p` moved past record terminators.
#[inline]
fn skip_terminators(buf: &[u8], mut p: usize) -> usize {
    while matches!(buf.get(p), Some(b'\r' | b'\n')) {
        p += 1;
    }
    p
}

/// The length of the plain decimal `f` starts with, under `super::check_field`'s rule
/// (`[+-]? digits [. digits] [(e|E) [+-]? digits]`, at least one mantissa digit, at most 40
/// mantissa characters, an exponent of 1 to 3 digits below 250): where the field ends right
/// after it, the field is a finite number `str::parse` accepts. `None` where `f` does not
/// start with one.
#[inline]
pub(super) fn plain_len(f: &[u8]) -> Option<usize> {
    let mut i = usize::from(matches!(f.first(), Some(b'+' | b'-')));
    let mantissa_start = i;
    let mut digits = digit_run(&f[i..]);
    i += digits;
    if f.get(i) == Some(&b'.') {
        i += 1;
        let run = digit_run(&f[i..]);
        i += run;
        digits += run;
    }
    if digits == 0 || i - mantissa_start > 40 {
        return None;
    }
    if !matches!(f.get(i), Some(b'e' | b'E')) {
        return Some(i);
    }
    i += 1;
    if matches!(f.get(i), Some(b'+' | b'-')) {
        i += 1;
    }
    let exp_start = i;
    let mut exp = 0u32;
    while let Some(d) = f.get(i).filter(|d| d.is_ascii_digit()) {
        if i - exp_start == 3 {
            return None;
        }
        exp = exp * 10 + u32::from(d - b'0');
        i += 1;
    }
    (i > exp_start && exp < 250).then_some(i)
}

/// A finite number at the start of `f`: its value and length.
#[inline]
fn number(f: &[u8]) -> Option<(f64, usize)> {
    match fast_float2::parse_partial::<f64, _>(f) {
        Ok((v, n)) if v.is_finite() => Some((v, n)),
        _ => None,
    }
}

/// Reads the records of `buf` (whole records; the last one may lack its terminator only when
/// `at_end`) into `part`; `None` to give up.
fn read_rows(
    buf: &[u8],
    at_end: bool,
    plan: &Plan,
    part: &mut Part,
    previous_t: &mut Option<f64>,
) -> Option<()> {
    let last = plan.fields.len().checked_sub(1)?;
    let mut p = skip_terminators(buf, 0);
    while p < buf.len() {
        let mut t = None;
        for (i, field) in plan.fields.iter().enumerate() {
            p = skip_blanks(buf, p);
            let empty = ends_field(buf.get(p));
            match *field {
                Field::Time => {
                    let (v, n) = number(&buf[p..])?;
                    t = Some(v);
                    p += n;
                }
                Field::Keep(k) => {
                    let v = if empty {
                        f64::NAN
                    } else {
                        let (v, n) = number(&buf[p..])?;
                        if v < 0.0 && plan.kept[k] == TIME_U_INDEX {
                            return None;
                        }
                        p += n;
                        v
                    };
                    part.kept[k].push(v);
                }
                Field::Check(Some(TIME_U_INDEX)) => {
                    if !empty {
                        let (v, n) = number(&buf[p..])?;
                        if v < 0.0 {
                            return None;
                        }
                        p += n;
                        part.unkept_values[TIME_U_INDEX] = true;
                    }
                }
                Field::Check(k) => {
                    if !empty {
                        p += match plain_len(&buf[p..]) {
                            Some(n) => n,
                            None => number(&buf[p..])?.1,
                        };
                        if let Some(k) = k {
                            part.unkept_values[k] = true;
                        }
                    }
                }
            }
            p = skip_blanks(buf, p);
            match buf.get(p) {
                Some(b',') if i < last => p += 1,
                Some(b'\r' | b'\n') if i == last => {}
                None if i == last && at_end => {}
                _ => return None,
            }
        }
        let t = t?;
        if previous_t.is_some_and(|prev| t <= prev) {
            return None;
        }
        *previous_t = Some(t);
        part.t.push(t);
        p = skip_terminators(buf, p);
    }
    Some(())
}

/// Reads the records of the file from byte `from`, `len` bytes (to the end if `None`; a
/// region that stops short of the end must end with a terminator).
fn read_region(path: &Path, from: u64, len: Option<u64>, plan: &Plan) -> Option<Part> {
    let mut file = File::open(path).ok()?;
    file.seek(SeekFrom::Start(from)).ok()?;
    let mut input: Box<dyn Read + Send> = match len {
        Some(len) => Box::new(file.take(len)),
        None => Box::new(file),
    };
    let mut part = Part {
        kept: vec![Vec::new(); plan.kept.len()],
        ..Part::default()
    };
    let mut previous_t = None;
    let mut buf = vec![0u8; BUFFER_BYTES];
    let mut filled = 0;
    loop {
        let n = loop {
            match input.read(&mut buf[filled..]) {
                Ok(n) => break n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(_) => return None,
            }
        };
        filled += n;
        if n == 0 {
            let at_end = len.is_none();
            read_rows(&buf[..filled], at_end, plan, &mut part, &mut previous_t)?;
            return Some(part);
        }
        if filled < buf.len() {
            continue;
        }
        // A full buffer: read its whole records, keep the partial one for the next read.
        let cut = buf.iter().rposition(|&b| b == b'\n' || b == b'\r')? + 1;
        read_rows(&buf[..cut], false, plan, &mut part, &mut previous_t)?;
        buf.copy_within(cut..filled, 0);
        filled -= cut;
    }
}

/// The file's columns read by the fast path from byte `start` (the first record after the
/// header), in two regions on two threads when `split` gives where the second starts; `None`
/// where the `csv` path must read the file.
pub(super) fn read(
    path: &Path,
    start: u64,
    split: Option<u64>,
    plan: &Plan,
) -> Option<SampleColumns> {
    let (mut first, rest) = match split {
        Some(split) => {
            let (first, second) = std::thread::scope(|s| {
                let second = s.spawn(|| read_region(path, split, None, plan));
                let first = read_region(path, start, Some(split - start), plan);
                (first, second.join().ok().flatten())
            });
            (first?, Some(second?))
        }
        None => (read_region(path, start, None, plan)?, None),
    };
    if let Some(mut rest) = rest {
        if let (Some(last), Some(next)) = (first.t.last(), rest.t.first())
            && next <= last
        {
            return None;
        }
        // Column by column, each of the second region's freed once copied.
        first.t.extend_from_slice(&rest.t);
        drop(std::mem::take(&mut rest.t));
        for (a, b) in first.kept.iter_mut().zip(&mut rest.kept) {
            a.extend_from_slice(b);
            drop(std::mem::take(b));
        }
        for (a, b) in first.unkept_values.iter_mut().zip(rest.unkept_values) {
            *a |= b;
        }
    }
    let mut out = SampleColumns {
        t: first.t,
        values: Default::default(),
        unkept_values: first.unkept_values,
    };
    for (k, col) in plan.kept.iter().zip(first.kept) {
        out.values[*k] = Some(col);
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::super::tests::{AWKWARD, col_bits};
    use super::super::{SamplesError, SamplesReader, SamplesWriter, read_columns_split};
    use super::*;
    use crate::{Channel, SampleRow};

    const ALL_VALUES: [Column; 6] = [
        Column::Channel(Channel::Gyro),
        Column::Channel(Channel::Tangential),
        Column::Channel(Channel::Centripetal),
        Column::Channel(Channel::Encoder),
        Column::OmegaTrue,
        Column::EncoderTimeU,
    ];

    /// The `csv` path: the file read in one pass by the `csv` crate.
    fn by_csv(path: &Path, wanted: &[Column]) -> Result<SampleColumns, SamplesError> {
        SamplesReader::open(path)?.read_columns(wanted)
    }

    /// The fast path alone, in one region or split at byte `split`.
    fn by_fast(path: &Path, wanted: &[Column], split: Option<u64>) -> Option<SampleColumns> {
        let header = SamplesReader::open(path).ok()?;
        let plan = Plan::new(header.columns(), wanted);
        read(path, header.csv.position().byte(), split, &plan)
    }

    /// Bits of the columns and which columns have values, for exact comparison.
    fn bits(c: &SampleColumns) -> (Vec<Vec<u64>>, Vec<bool>) {
        let has = Column::ALL.iter().map(|k| c.has_values(*k)).collect();
        (col_bits(c), has)
    }

    /// The wanted sets tried on every file: every column, none (all checked), and mixed.
    fn wanted_sets() -> Vec<Vec<Column>> {
        vec![
            ALL_VALUES.to_vec(),
            vec![],
            vec![Column::Channel(Channel::Gyro), Column::OmegaTrue],
            vec![Column::Channel(Channel::Encoder), Column::Time],
        ]
    }

    /// Asserts that the fast path reads `path` (in one region, and split at every line start
    /// in `splits`) to what the `csv` path gives, bit for bit, for every wanted set; and that
    /// [`read_columns_split`] gives it too.
    fn assert_fast_agrees(path: &Path, splits: &[u64]) {
        for wanted in wanted_sets() {
            let expect = bits(&by_csv(path, &wanted).unwrap());
            let fast = by_fast(path, &wanted, None)
                .unwrap_or_else(|| panic!("{}: the fast path gave up", path.display()));
            assert_eq!(bits(&fast), expect, "{} {wanted:?}", path.display());
            for &split in splits {
                let fast = by_fast(path, &wanted, Some(split)).expect("split read");
                assert_eq!(bits(&fast), expect, "{} split at {split}", path.display());
            }
            let via = read_columns_split(path, &wanted, 0).unwrap();
            assert_eq!(bits(&via), expect, "{}", path.display());
        }
    }

    /// The byte offsets just after each line end of `text` past the header (where the second
    /// region may start).
    fn line_starts(text: &str) -> Vec<u64> {
        let header_end = text.find('\n').unwrap() + 1;
        text.bytes()
            .enumerate()
            .filter(|(i, b)| *b == b'\n' && *i + 1 > header_end)
            .map(|(i, _)| i as u64 + 1)
            .collect()
    }

    /// The repository's CSV files (encoder error tables: an increasing angle, an error), their
    /// values as written under a samples header, in both column orders, LF and CRLF.
    #[test]
    fn the_repository_csv_files_read_the_same_by_both_paths() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let dir = tempfile::tempdir().unwrap();
        let mut files = 0;
        for file in [
            "crates/simulator/examples/encoder_sys.csv",
            "devices/encoder_sys.csv",
        ] {
            let text = std::fs::read_to_string(root.join(file)).unwrap();
            let body: Vec<&str> = text.lines().skip(1).filter(|l| !l.is_empty()).collect();
            assert!(body.len() > 100, "{file}: {} rows", body.len());
            for (header, swap) in [("t,gyro", false), ("encoder,t", true)] {
                for end in ["\n", "\r\n"] {
                    let mut out = format!("{header}{end}");
                    for line in &body {
                        let (a, b) = line.split_once(',').unwrap();
                        let (a, b) = if swap { (b, a) } else { (a, b) };
                        out.push_str(&format!("{a},{b}{end}"));
                    }
                    let path = dir.path().join(format!("f{files}.csv"));
                    std::fs::write(&path, &out).unwrap();
                    let starts = line_starts(&out);
                    assert_fast_agrees(&path, &[starts[0], starts[starts.len() / 2]]);
                    files += 1;
                }
            }
        }
        assert_eq!(files, 8);
    }

    /// Files as the writer makes them (every column, values of every magnitude, missing
    /// values), larger than the read buffer, LF and CRLF, one region and two.
    #[test]
    fn written_files_read_the_same_by_both_paths() {
        let dir = tempfile::tempdir().unwrap();
        let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        let mut rows = Vec::new();
        for i in 0..30_000usize {
            let mut value = |k: usize| {
                let r = next();
                let v = match r % 6 {
                    0 => f64::from_bits(r >> 1),
                    1 => (r >> 11) as f64 / (1u64 << 53) as f64 - 0.5,
                    2 => [1e308, -0.0, 5e-324, 1.7976931348623157e308, 0.0][k],
                    _ => 3.6 + (r >> 11) as f64 * 1e-18,
                };
                (v.is_finite() && (i + k) % 11 != 4).then_some(v)
            };
            rows.push(SampleRow {
                t: i as f64 * 1e-3,
                gyro: value(0),
                accel_tangential: value(1),
                accel_centripetal: value(2),
                encoder: value(3),
                omega_true: value(4),
                encoder_time_u: value(3).map(f64::abs),
            });
        }
        let mut w = SamplesWriter::new(Vec::new(), &ALL_VALUES).unwrap();
        for r in &rows {
            w.write(r).unwrap();
        }
        let text = String::from_utf8(w.finish().unwrap()).unwrap();
        assert!(text.len() > 3 * BUFFER_BYTES, "{} bytes", text.len());
        for (name, text) in [
            ("lf.csv", text.clone()),
            ("crlf.csv", text.replace('\n', "\r\n")),
        ] {
            let path = dir.path().join(name);
            std::fs::write(&path, &text).unwrap();
            let starts = line_starts(&text);
            assert_fast_agrees(
                &path,
                &[starts[0], starts[starts.len() / 2], starts[20_000]],
            );
            let cols = by_fast(&path, &ALL_VALUES, None).unwrap();
            assert_eq!(cols.to_rows(), rows, "{name}: the rows written");
        }
    }

    /// Hostile files: those the fast path accepts read as the `csv` path reads them; the others
    /// it gives up on, and [`read_columns_split`] gives the `csv` path's result or error.
    #[test]
    fn hostile_files_read_as_the_csv_path_reads_them() {
        let dir = tempfile::tempdir().unwrap();
        let long = format!("0.{}1", "0".repeat(BUFFER_BYTES));
        let many: String = (1..2000).map(|i| format!("{i},{}.5\n", i % 7)).collect();
        let quote_in_one_row = format!("t,gyro\n{many}").replacen("1000,6.5", "1000,\"6.5\"", 1);
        let cases: Vec<(&str, String, bool)> = vec![
            ("crlf", "t,gyro\r\n0.1,1\r\n0.2,2\r\n".into(), true),
            ("bare cr", "t,gyro\r0.1,1\r0.2,2\r".into(), true),
            (
                "blank lines",
                "t,gyro\n\n0.1,1\n\r\n\n0.2,2\n\n".into(),
                true,
            ),
            (
                "empty fields",
                "t,gyro,encoder\n0.1,,\n0.2,2,\n0.3,,3\n".into(),
                true,
            ),
            (
                "blanks",
                "t,gyro,encoder\n 0.1 ,\t1\t, \n0.2,  ,2 \n".into(),
                true,
            ),
            ("no last line end", "t,gyro\n0.1,1\n0.2,2".into(), true),
            (
                "no last line end, empty",
                "t,gyro\n0.1,1\n0.2,".into(),
                true,
            ),
            (
                "huge",
                "t,gyro,encoder\n0.1,1e308,-1e308\n0.2,1.7976931348623157e308,5e-324\n".into(),
                true,
            ),
            ("header only", "t,gyro\n".into(), true),
            ("header only, no end", "encoder,t".into(), true),
            ("only t", "t\n1\n2\n3".into(), true),
            ("order", "omega_true,gyro,t\n1,2,3\n4,5,6\n".into(), true),
            ("quoted", "t,gyro\n0.1,\"1.5\"\n0.2,2\n".into(), false),
            (
                "quoted line end",
                "t,gyro\n0.1,\"1\n5\"\n0.2,2\n".into(),
                false,
            ),
            ("quoted time", "t,gyro\n\"0.1\",1\n".into(), false),
            ("quote in one row", quote_in_one_row, false),
            ("nan", "t,gyro\n0.1,NaN\n".into(), false),
            ("nan unkept", "t,gyro,encoder\n0.1,1,nan\n".into(), false),
            ("inf", "t,gyro,encoder\n0.1,inf,1\n".into(), false),
            ("1e309", "t,gyro,encoder\n0.1,1,1e309\n".into(), false),
            ("1e309 kept", "t,gyro\n0.1,1e309\n".into(), false),
            ("not a number", "t,gyro\n0.1,1.o\n".into(), false),
            (
                "not a number unkept",
                "t,gyro,encoder\n0.1,1,2.x\n".into(),
                false,
            ),
            ("two numbers", "t,gyro\n0.1,1 2\n".into(), false),
            ("form feed", "t,gyro\n0.1,\x0c1\n".into(), false),
            ("nul", "t,gyro\n0.1,1\x00\n".into(), false),
            ("utf-8", "t,gyro\n0.1,１\n".into(), false),
            ("too few", "t,gyro,encoder\n0.1,1\n".into(), false),
            ("too many", "t,gyro\n0.1,1,2\n".into(), false),
            ("too many, empty", "t,gyro\n0.1,1,\n".into(), false),
            ("empty time", "t,gyro\n,1\n".into(), false),
            ("blank time", "t,gyro\n  ,1\n".into(), false),
            ("time back", "t,gyro\n0.2,1\n0.1,1\n".into(), false),
            ("time same", "t,gyro\n0.2,1\n0.2,1\n".into(), false),
            (
                "longer than the buffer",
                format!("t,gyro\n0.1,{long}\n0.2,1\n"),
                false,
            ),
        ];
        for wanted in wanted_sets() {
            for (name, text, accepted) in &cases {
                let path = dir.path().join("hostile.csv");
                std::fs::write(&path, text).unwrap();
                let expect = by_csv(&path, &wanted).map(|c| bits(&c));
                let fast = by_fast(&path, &wanted, None);
                assert_eq!(fast.is_some(), *accepted, "{name}: {expect:?}");
                if let Some(fast) = &fast {
                    assert_eq!(Ok(bits(fast)), expect, "{name}");
                }
                let via = read_columns_split(&path, &wanted, 0).map(|c| bits(&c));
                assert_eq!(via, expect, "{name}");
            }
        }
        // Where the `csv` path refuses, it names the row and column.
        let path = dir.path().join("bad.csv");
        std::fs::write(&path, "t,gyro,encoder\n0.1,1,2\n0.2,1,2.x\n").unwrap();
        let e = read_columns_split(&path, &[Column::Channel(Channel::Gyro)], 0).unwrap_err();
        assert_eq!(e.line, Some(3));
        assert_eq!(e.column.as_deref(), Some("3 (`encoder`)"));
    }

    /// Field by field (the awkward values and random decimals, kept and checked, with and
    /// without blanks): where the fast path accepts a field it gives the `csv` path's bits, and
    /// where the `csv` path refuses one the fast path gives up.
    #[test]
    fn fields_read_the_same_by_both_paths() {
        let mut fields: Vec<String> = AWKWARD.iter().map(|s| s.to_string()).collect();
        let mut x: u64 = 0x2545_F491_4F6C_DD1D;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        for _ in 0..3000 {
            let r = next();
            let v = f64::from_bits(r);
            fields.push(format!("{v:?}"));
            fields.push(format!("{v:e}"));
            let digits = 1 + (r % 45) as usize;
            let mut s: String = (0..digits)
                .map(|_| char::from(b'0' + (next() % 10) as u8))
                .collect();
            s.insert((r >> 8) as usize % (digits + 1), '.');
            if r & (1 << 20) != 0 {
                s.push_str(&format!("E{:+}", (next() % 801) as i64 - 400));
            }
            fields.push(s);
        }
        for extra in [
            "1e249", "1e250", "1e0249", "1e+999", "1e-1000", "+.5e-0", "5.e3",
        ] {
            fields.push(extra.into());
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("field.csv");
        let wanted = [Column::Channel(Channel::Gyro)];
        let (mut accepted, mut refused) = (0, 0);
        for f in &fields {
            for padded in [f.clone(), format!(" {f}\t")] {
                let text = format!("t,gyro,encoder\n0.5,{padded},{padded}\n0.6,1,{padded}\n");
                std::fs::write(&path, &text).unwrap();
                let expect = by_csv(&path, &wanted).map(|c| bits(&c));
                match by_fast(&path, &wanted, None) {
                    Some(fast) => {
                        assert_eq!(Ok(bits(&fast)), expect, "`{padded}`");
                        accepted += 1;
                    }
                    None => refused += usize::from(expect.is_err()),
                }
            }
        }
        // Most fields are numbers the fast path reads; the awkward refusals are refused.
        assert!(accepted > 15_000, "{accepted}");
        assert!(refused > 40, "{refused}");
    }

    /// The eight-at-a-time digit count is the byte loop's, for every byte value at every
    /// position after a run of digits, and on random mixes of digits and other bytes.
    #[test]
    fn digit_runs_count_as_a_byte_loop() {
        let naive = |f: &[u8]| f.iter().take_while(|b| b.is_ascii_digit()).count();
        let mut cases: Vec<Vec<u8>> = Vec::new();
        for run in 0..20 {
            for b in 0..=255u8 {
                let mut f = vec![b'7'; run];
                f.push(b);
                f.extend_from_slice(b"\xff\xfa12345678");
                cases.push(f);
            }
        }
        let mut x: u64 = 0x1234_5678_9ABC_DEF1;
        for _ in 0..20_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let len = (x % 30) as usize;
            let f: Vec<u8> = (0..len)
                .map(|k| {
                    let r = (x >> (k % 8 * 8)) as u8;
                    if r.is_multiple_of(5) {
                        r
                    } else {
                        b'0' + r % 10
                    }
                })
                .collect();
            cases.push(f);
        }
        let mut longest = 0;
        for f in &cases {
            assert_eq!(digit_run(f), naive(f), "{f:?}");
            longest = longest.max(naive(f));
        }
        assert!(longest >= 19, "{longest}");
    }

    #[test]
    fn plain_decimals_are_measured_as_the_checker_decides() {
        for (f, len) in [
            ("1.5,", Some(3)),
            ("-.5e-3\n", Some(6)),
            ("5.", Some(2)),
            ("1e249", Some(5)),
            ("1e250", None),
            ("1e0249", None),
            ("1e", None),
            (".", None),
            ("+", None),
            ("", None),
            ("12345678901234567890123456789012345678901", None),
            ("1234567890123456789012345678901234567890,", Some(40)),
            ("1.5x", Some(3)),
        ] {
            assert_eq!(plain_len(f.as_bytes()), len, "`{f}`");
        }
    }
}
