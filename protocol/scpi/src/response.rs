//! Response data (IEEE 488.2 §8): what a query handler writes.

/// SCPI's spelling of not-a-number (SCPI-99 §7.2.1.5).
pub const NAN: f64 = 9.91e37;
/// SCPI's spelling of infinity; minus infinity is its negative.
pub const INFINITY: f64 = 9.9e37;

/// Appends `s` as string response data: in double quotes, inner quotes doubled.
pub(crate) fn push_string(out: &mut String, s: &str) {
    out.push('"');
    for c in s.chars() {
        if c == '"' {
            out.push('"');
        }
        match c {
            // A newline would end the response message.
            '\n' | '\r' => out.push(' '),
            c if c.is_ascii() => out.push(c),
            // String data is 7-bit ASCII (IEEE 488.2 §7.7.5): the units the messages use
            // spelled in it, anything else as '?'.
            '²' => out.push_str("^2"),
            '³' => out.push_str("^3"),
            '°' => out.push_str("deg"),
            'µ' | 'μ' => out.push('u'),
            '±' => out.push_str("+/-"),
            '−' | '–' | '—' => out.push('-'),
            '·' | '×' => out.push('*'),
            _ => out.push('?'),
        }
    }
    out.push('"');
}

#[cfg(test)]
mod tests {
    #[test]
    fn strings_go_out_in_ascii_on_one_line() {
        let mut out = String::new();
        super::push_string(&mut out, "a \"b\"\r\n2 rad/s² ± 1 µs, 3 °/s, 5 − 1 ✓");
        assert_eq!(out, "\"a \"\"b\"\"  2 rad/s^2 +/- 1 us, 3 deg/s, 5 - 1 ?\"");
        assert!(out.is_ascii());
    }
}

/// One query's response: data elements separated by commas.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Response {
    text: String,
    any: bool,
}

impl Response {
    /// An empty response.
    pub fn new() -> Self {
        Self::default()
    }

    fn sep(&mut self) -> &mut String {
        if self.any {
            self.text.push(',');
        }
        self.any = true;
        &mut self.text
    }

    /// An integer (NR1).
    pub fn int(&mut self, v: i64) -> &mut Self {
        let t = v.to_string();
        self.sep().push_str(&t);
        self
    }

    /// A real number (NR3, shortest spelling that reads back to the same `f64`, e.g.
    /// `1.5E1`); NaN and the infinities as SCPI spells them (9.91E37, ±9.9E37).
    pub fn float(&mut self, v: f64) -> &mut Self {
        let v = if v.is_nan() {
            NAN
        } else if v.is_infinite() {
            INFINITY.copysign(v)
        } else {
            v
        };
        let t = format!("{v:E}");
        self.sep().push_str(&t);
        self
    }

    /// A boolean: `1` or `0`.
    pub fn boolean(&mut self, v: bool) -> &mut Self {
        self.sep().push(if v { '1' } else { '0' });
        self
    }

    /// String data, quoted.
    pub fn string(&mut self, s: &str) -> &mut Self {
        push_string(self.sep(), s);
        self
    }

    /// Character response data (a mnemonic such as `IDLE`): letters, digits and `_` only;
    /// anything else is replaced by `_`.
    pub fn chars(&mut self, s: &str) -> &mut Self {
        let out = self.sep();
        out.extend(s.chars().map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' {
                c
            } else {
                '_'
            }
        }));
        self
    }

    /// The text so far.
    pub fn as_str(&self) -> &str {
        &self.text
    }

    /// Whether nothing was written.
    pub fn is_empty(&self) -> bool {
        !self.any
    }
}
