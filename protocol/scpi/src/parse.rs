//! The program message parser (IEEE 488.2 §7, as SCPI-99 uses it): a message is program
//! message units separated by `;`, each a header and its parameters. See `docs/scpi.md` for
//! the grammar.

use std::borrow::Cow;

use crate::error::{Code, Error};

/// The longest mnemonic, character data or suffix (IEEE 488.2 §7.6.1.2: 12 characters).
pub const MAX_MNEMONIC: usize = 12;

/// One program message unit.
#[derive(Debug, Clone, PartialEq)]
pub struct Unit<'a> {
    /// The header.
    pub header: Header<'a>,
    /// The parameters, in order.
    pub params: Vec<Param<'a>>,
    /// The unit's text, for error details.
    pub text: &'a str,
}

/// A program header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Header<'a> {
    /// A common command, `*IDN?`: the mnemonic without the `*`.
    Common {
        /// The mnemonic as sent (any case).
        mnemonic: &'a str,
        /// Whether it ends with `?`.
        query: bool,
    },
    /// A compound (or simple) header, `:SYSTem:ERRor?`.
    Compound {
        /// Whether it starts with `:` (from the root, not from the current path).
        absolute: bool,
        /// The mnemonics as sent (any case, numeric suffixes included).
        mnemonics: Vec<&'a str>,
        /// Whether it ends with `?`.
        query: bool,
    },
}

impl Header<'_> {
    /// Whether this is a query.
    pub fn is_query(&self) -> bool {
        match self {
            Header::Common { query, .. } | Header::Compound { query, .. } => *query,
        }
    }
}

/// One parameter (program data).
#[derive(Debug, Clone, PartialEq)]
pub enum Param<'a> {
    /// Decimal (`-1.5E3`) or non-decimal (`#HFF`, `#Q17`, `#B101`) numeric data, with its unit
    /// suffix if any (`10 DEG/S`, `5ms`).
    Number {
        /// The value.
        value: f64,
        /// The suffix as sent.
        suffix: Option<&'a str>,
        /// The number's text.
        text: &'a str,
    },
    /// Character data: a mnemonic such as `ON`, `MAXimum`, `QUICk`.
    Chars(&'a str),
    /// String data, quotes removed and doubled quotes undone.
    Str(Cow<'a, str>),
}

impl Param<'_> {
    /// What kind of data this is, for error details.
    pub fn kind(&self) -> &'static str {
        match self {
            Param::Number { .. } => "numeric",
            Param::Chars(_) => "character",
            Param::Str(_) => "string",
        }
    }
}

/// Parses `message` (one program message; it ends at its first newline) unit by unit.
///
/// Yields each unit as it is parsed, so that a caller can execute the units before an error;
/// after the first error it yields nothing more (IEEE 488.2 §6.1.6: the rest of the message
/// is discarded). Never panics, on any input.
pub fn units(message: &str) -> Units<'_> {
    Units {
        s: message,
        i: 0,
        done: false,
    }
}

/// The iterator of [`units`].
#[derive(Debug, Clone)]
pub struct Units<'a> {
    s: &'a str,
    i: usize,
    done: bool,
}

/// IEEE 488.2 white space: the control characters and space, but not the newline.
fn is_ws(c: u8) -> bool {
    c <= b' ' && c != b'\n'
}

fn err(code: Code, info: impl Into<String>) -> Error {
    Error::new(code, info)
}

impl<'a> Units<'a> {
    fn peek(&self) -> Option<u8> {
        self.s
            .as_bytes()
            .get(self.i)
            .copied()
            .filter(|&c| c != b'\n')
    }

    fn at_end(&self) -> bool {
        self.peek().is_none()
    }

    fn skip_ws(&mut self) {
        while let Some(c) = self.peek()
            && is_ws(c)
        {
            self.i += 1;
        }
    }

    fn eat(&mut self, c: u8) -> bool {
        if self.peek() == Some(c) {
            self.i += 1;
            true
        } else {
            false
        }
    }

    fn slice(&self, from: usize, to: usize) -> &'a str {
        self.s.get(from..to).unwrap_or("")
    }

    /// The text from `from` to the next `;` or the end, for error details.
    fn context(&self, from: usize) -> &'a str {
        let rest = self.s.get(from..).unwrap_or("");
        let end = rest.find([';', '\n']).unwrap_or(rest.len());
        rest.get(..end).unwrap_or("").trim()
    }

    fn unexpected(&self, what: &str) -> Error {
        match self.peek() {
            None => err(Code::SYNTAX_ERROR, format!("{what}, found the end")),
            Some(c) if !c.is_ascii() => err(
                Code::INVALID_CHARACTER,
                format!("{what}, found a non-ASCII character"),
            ),
            Some(c) if c.is_ascii_graphic() || c == b' ' => {
                err(Code::SYNTAX_ERROR, format!("{what}, found '{}'", c as char))
            }
            Some(c) => err(
                Code::INVALID_CHARACTER,
                format!("{what}, found byte {c:#04x}"),
            ),
        }
    }

    /// A mnemonic: a letter, then letters, digits and `_`, at most 12.
    fn mnemonic(&mut self, what: &str, too_long: Code) -> Result<&'a str, Error> {
        let start = self.i;
        if !self.peek().is_some_and(|c| c.is_ascii_alphabetic()) {
            return Err(self.unexpected(&format!("expected {what}")));
        }
        while let Some(c) = self.peek()
            && (c.is_ascii_alphanumeric() || c == b'_')
        {
            self.i += 1;
        }
        let m = self.slice(start, self.i);
        if m.len() > MAX_MNEMONIC {
            return Err(err(
                too_long,
                format!("{m} has {} characters, at most {MAX_MNEMONIC}", m.len()),
            ));
        }
        Ok(m)
    }

    fn header(&mut self) -> Result<Header<'a>, Error> {
        if self.eat(b'*') {
            let mnemonic = self.mnemonic(
                "a common command mnemonic after '*'",
                Code::MNEMONIC_TOO_LONG,
            )?;
            let query = self.eat(b'?');
            return Ok(Header::Common { mnemonic, query });
        }
        let absolute = self.eat(b':');
        let mut mnemonics = Vec::new();
        loop {
            mnemonics.push(self.mnemonic("a header mnemonic", Code::MNEMONIC_TOO_LONG)?);
            if !self.eat(b':') {
                break;
            }
        }
        let query = self.eat(b'?');
        Ok(Header::Compound {
            absolute,
            mnemonics,
            query,
        })
    }

    fn digits(&mut self) -> usize {
        let start = self.i;
        while self.peek().is_some_and(|c| c.is_ascii_digit()) {
            self.i += 1;
        }
        self.i - start
    }

    fn number(&mut self) -> Result<Param<'a>, Error> {
        let start = self.i;
        let _ = self.eat(b'+') || self.eat(b'-');
        let mut n = self.digits();
        if self.eat(b'.') {
            n += self.digits();
        }
        if n == 0 {
            return Err(err(
                Code::INVALID_CHARACTER_IN_NUMBER,
                format!("{:?} has no digits", self.context(start)),
            ));
        }
        // An exponent only if digits follow (`5E` alone would be a suffix).
        let b = self.s.as_bytes();
        if let Some(&e) = b.get(self.i)
            && (e == b'e' || e == b'E')
        {
            let mut j = self.i + 1;
            if matches!(b.get(j), Some(b'+' | b'-')) {
                j += 1;
            }
            if b.get(j).is_some_and(|c| c.is_ascii_digit()) {
                self.i = j;
                self.digits();
            }
        }
        let text = self.slice(start, self.i);
        if self.peek().is_some_and(|c| c.is_ascii_digit() || c == b'.') {
            return Err(err(
                Code::INVALID_CHARACTER_IN_NUMBER,
                format!("{:?}", self.context(start)),
            ));
        }
        let value: f64 = text.parse().map_err(|_| {
            err(
                Code::INVALID_CHARACTER_IN_NUMBER,
                format!("{text:?} is not a number"),
            )
        })?;
        if !value.is_finite() {
            return Err(err(
                Code::EXPONENT_TOO_LARGE,
                format!("{text} is beyond a double's range"),
            ));
        }
        // A suffix: after optional white space, a letter, then letters, digits, '/', '.'.
        let before = self.i;
        self.skip_ws();
        let mut suffix = None;
        if self.peek().is_some_and(|c| c.is_ascii_alphabetic()) {
            let s0 = self.i;
            while let Some(c) = self.peek()
                && (c.is_ascii_alphanumeric() || c == b'/' || c == b'.' || c == b'_')
            {
                self.i += 1;
            }
            let s = self.slice(s0, self.i);
            if s.len() > MAX_MNEMONIC {
                return Err(err(
                    Code::SUFFIX_TOO_LONG,
                    format!("{s} has {} characters, at most {MAX_MNEMONIC}", s.len()),
                ));
            }
            suffix = Some(s);
        } else {
            self.i = before;
        }
        Ok(Param::Number {
            value,
            suffix,
            text,
        })
    }

    fn non_decimal(&mut self) -> Result<Param<'a>, Error> {
        let start = self.i;
        self.i += 1; // '#'
        let radix = match self.peek() {
            Some(b'H' | b'h') => 16,
            Some(b'Q' | b'q') => 8,
            Some(b'B' | b'b') => 2,
            Some(c) if c.is_ascii_digit() => {
                return Err(err(
                    Code::BLOCK_DATA_NOT_ALLOWED,
                    "arbitrary block data (#<n><length><bytes>) is not taken here",
                ));
            }
            _ => return Err(self.unexpected("expected H, Q or B after '#'")),
        };
        self.i += 1;
        let d0 = self.i;
        while self.peek().is_some_and(|c| c.is_ascii_alphanumeric()) {
            self.i += 1;
        }
        let digits = self.slice(d0, self.i);
        let text = self.slice(start, self.i);
        let value = u64::from_str_radix(digits, radix).map_err(|_| {
            err(
                Code::INVALID_CHARACTER_IN_NUMBER,
                format!("{text:?} is not a base-{radix} number below 2^64"),
            )
        })?;
        Ok(Param::Number {
            value: value as f64,
            suffix: None,
            text,
        })
    }

    fn string(&mut self, quote: u8) -> Result<Param<'a>, Error> {
        let start = self.i;
        self.i += 1;
        let body = self.i;
        let b = self.s.as_bytes();
        let mut doubled = false;
        loop {
            match b.get(self.i) {
                None | Some(b'\n') => {
                    return Err(err(
                        Code::INVALID_STRING_DATA,
                        format!("{} has no closing quote", self.context(start)),
                    ));
                }
                Some(&c) if c == quote => {
                    if b.get(self.i + 1) == Some(&quote) {
                        doubled = true;
                        self.i += 2;
                    } else {
                        break;
                    }
                }
                Some(_) => self.i += 1,
            }
        }
        let text = self.slice(body, self.i);
        self.i += 1; // the closing quote
        Ok(Param::Str(if doubled {
            let q = quote as char;
            Cow::Owned(text.replace(&format!("{q}{q}"), &q.to_string()))
        } else {
            Cow::Borrowed(text)
        }))
    }

    fn param(&mut self) -> Result<Param<'a>, Error> {
        match self.peek() {
            Some(q @ (b'"' | b'\'')) => self.string(q),
            Some(b'#') => self.non_decimal(),
            Some(c) if c.is_ascii_digit() || c == b'+' || c == b'-' || c == b'.' => self.number(),
            Some(c) if c.is_ascii_alphabetic() => Ok(Param::Chars(
                self.mnemonic("character data", Code::CHARACTER_DATA_TOO_LONG)?,
            )),
            Some(b',' | b';') | None => Err(self.unexpected("expected a parameter")),
            Some(_) => Err(self.unexpected("expected a parameter")),
        }
    }

    fn unit(&mut self) -> Result<Unit<'a>, Error> {
        let start = self.i;
        if matches!(self.peek(), Some(b';')) {
            return Err(err(Code::SYNTAX_ERROR, "an empty program message unit"));
        }
        let header = self.header()?;
        let mut params = Vec::new();
        match self.peek() {
            None | Some(b';') => {}
            Some(c) if is_ws(c) => {
                self.skip_ws();
                if !matches!(self.peek(), None | Some(b';')) {
                    loop {
                        params.push(self.param()?);
                        self.skip_ws();
                        if self.eat(b',') {
                            self.skip_ws();
                            continue;
                        }
                        if !matches!(self.peek(), None | Some(b';')) {
                            return Err(match self.peek() {
                                Some(c) if c.is_ascii_graphic() => err(
                                    Code::INVALID_SEPARATOR,
                                    format!(
                                        "expected ',' between parameters in {:?}",
                                        self.context(start)
                                    ),
                                ),
                                _ => self.unexpected("expected ',', ';' or the end"),
                            });
                        }
                        break;
                    }
                }
            }
            Some(_) => {
                return Err(self.unexpected(&format!(
                    "expected white space, ';' or the end after the header {:?}",
                    self.slice(start, self.i)
                )));
            }
        }
        Ok(Unit {
            header,
            params,
            text: self.slice(start, self.i).trim(),
        })
    }
}

impl<'a> Iterator for Units<'a> {
    type Item = Result<Unit<'a>, Error>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        self.skip_ws();
        if self.at_end() {
            self.done = true;
            return None;
        }
        match self.unit() {
            Ok(u) => {
                self.skip_ws();
                // `unit` stops only at the end or at ';'.
                if !self.eat(b';') {
                    self.done = true;
                } else {
                    self.skip_ws();
                    if self.at_end() {
                        // A trailing ';' before the terminator is accepted.
                        self.done = true;
                    }
                }
                Some(Ok(u))
            }
            Err(e) => {
                self.done = true;
                Some(Err(e))
            }
        }
    }
}
