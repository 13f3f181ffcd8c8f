//! The command table, the handler seam and the interpreter that runs program messages.

use std::sync::Arc;

use crate::args::{Args, mnemonic_matches};
use crate::error::{Code, Error};
use crate::parse::{Header, Unit, units};
use crate::response::Response;
use crate::status::{Status, esr};

/// The SCPI version `SYSTem:VERSion?` reports.
pub const SCPI_VERSION: &str = "1999.0";

/// What a device does beyond its command table: identity, reset, authentication, status.
pub trait Handler {
    /// The four `*IDN?` fields. Commas, semicolons and newlines in them are sent as spaces.
    fn identity(&self) -> Identity<'_>;

    /// `*RST`: back to the device's reset state. Status registers and the error queue are
    /// not affected (IEEE 488.2 §10.32).
    fn reset(&mut self) -> Result<(), Error> {
        Ok(())
    }

    /// `SYSTem:AUTHenticate "<token>"`: whether `token` opens the protected commands. The
    /// default refuses every token.
    fn authenticate(&mut self, token: &str) -> bool {
        let _ = token;
        false
    }

    /// The device's Status Byte summary bits ([`crate::status::stb::QUES`],
    /// [`crate::status::stb::OPER`], bits 0 and 1); others are ignored.
    fn status_bits(&self) -> u8 {
        0
    }

    /// `*TST?`: 0 when the self-test passes.
    fn self_test(&mut self) -> i32 {
        0
    }
}

/// `*IDN?`'s fields.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Identity<'a> {
    /// Manufacturer.
    pub manufacturer: &'a str,
    /// Model.
    pub model: &'a str,
    /// Serial number (`0` when there is none).
    pub serial: &'a str,
    /// Firmware or software version.
    pub firmware: &'a str,
}

/// A command's set form: checks and applies its parameters.
pub type SetFn<H> = fn(&mut H, &Args<'_, '_>) -> Result<(), Error>;
/// A command's query form: writes the response.
pub type QueryFn<H> = fn(&mut H, &Args<'_, '_>, &mut Response) -> Result<(), Error>;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Builtin {
    ErrorNext,
    ErrorCount,
    ErrorAll,
    Version,
    Authenticate,
}

/// One node of a header pattern.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Seg {
    spec: &'static str,
    optional: bool,
    suffix: bool,
}

/// A bad header pattern given to [`Table::add`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PatternError {
    /// The pattern.
    pub pattern: &'static str,
    /// What is wrong.
    pub reason: &'static str,
}

impl core::fmt::Display for PatternError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "SCPI header pattern {:?}: {}", self.pattern, self.reason)
    }
}

impl std::error::Error for PatternError {}

fn parse_pattern(pattern: &'static str) -> Result<Vec<Seg>, PatternError> {
    let bad = |reason| PatternError { pattern, reason };
    let mut segs = Vec::new();
    let mut rest = pattern;
    while !rest.is_empty() {
        let optional = rest.starts_with('[');
        let body;
        if optional {
            let end = rest.find(']').ok_or(bad("'[' without ']'"))?;
            body = rest.get(1..end).ok_or(bad("bad brackets"))?;
            rest = rest.get(end + 1..).unwrap_or("");
        } else {
            let end = rest
                .get(1..)
                .and_then(|r| r.find([':', '[']))
                .map_or(rest.len(), |p| p + 1);
            body = rest.get(..end).ok_or(bad("bad node"))?;
            rest = rest.get(end..).unwrap_or("");
        }
        let body = body.strip_prefix(':').unwrap_or(body);
        let (spec, suffix) = match body.strip_suffix('#') {
            Some(s) => (s, true),
            None => (body, false),
        };
        if spec.is_empty()
            || !spec.starts_with(|c: char| c.is_ascii_alphabetic())
            || !spec.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
        {
            return Err(bad(
                "a node is a mnemonic (a letter, then letters, digits, '_'), '#' for a numeric suffix, [..] if optional",
            ));
        }
        if spec.len() > crate::parse::MAX_MNEMONIC {
            return Err(bad("a mnemonic has at most 12 characters"));
        }
        segs.push(Seg {
            spec,
            optional,
            suffix,
        });
    }
    if segs.iter().all(|s| s.optional) {
        return Err(bad("a pattern needs a node that is not optional"));
    }
    Ok(segs)
}

/// Matches typed mnemonics against pattern nodes; the numeric suffixes of `#` nodes.
fn match_segs(segs: &[Seg], typed: &[&str], suffixes: &mut Vec<u32>) -> bool {
    let Some((seg, rest)) = segs.split_first() else {
        return typed.is_empty();
    };
    let mark = suffixes.len();
    if let Some((t, trest)) = typed.split_first() {
        let (name, n) = if seg.suffix {
            let digits = t.len() - t.trim_end_matches(|c: char| c.is_ascii_digit()).len();
            let (name, d) = t.split_at(t.len() - digits);
            match d {
                "" => (name, Some(1)),
                d => (name, d.parse::<u32>().ok().filter(|&n| n >= 1)),
            }
        } else {
            (*t, None)
        };
        let ok = !seg.suffix || n.is_some();
        if ok && mnemonic_matches(seg.spec, name) {
            if let Some(n) = n {
                suffixes.push(n);
            }
            if match_segs(rest, trest, suffixes) {
                return true;
            }
            suffixes.truncate(mark);
        }
    }
    if seg.optional {
        if seg.suffix {
            suffixes.push(1);
        }
        if match_segs(rest, typed, suffixes) {
            return true;
        }
        suffixes.truncate(mark);
    }
    false
}

/// One entry of a [`Table`]: a header pattern and its set and/or query forms.
///
/// A pattern is SCPI's notation: nodes separated by `:`, the short form in upper case
/// (`SOURce`), optional nodes in brackets (`[SOURce]:RATE`, `SYSTem:ERRor[:NEXT]`), and `#`
/// after a node that takes a numeric suffix (`OUTPut#`).
pub struct Command<H> {
    pattern: &'static str,
    segs: Vec<Seg>,
    set: Option<SetFn<H>>,
    query: Option<QueryFn<H>>,
    protected: bool,
    builtin: Option<Builtin>,
}

impl<H> core::fmt::Debug for Command<H> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Command")
            .field("pattern", &self.pattern)
            .field("set", &self.set.is_some())
            .field("query", &self.query.is_some())
            .field("protected", &self.protected)
            .finish()
    }
}

impl<H> Command<H> {
    /// A command with neither form yet.
    pub fn new(pattern: &'static str) -> Self {
        Command {
            pattern,
            segs: Vec::new(),
            set: None,
            query: None,
            protected: false,
            builtin: None,
        }
    }

    /// Its set form (`HEADer <params>`).
    pub fn set(mut self, f: SetFn<H>) -> Self {
        self.set = Some(f);
        self
    }

    /// Its query form (`HEADer? [<params>]`).
    pub fn query(mut self, f: QueryFn<H>) -> Self {
        self.query = Some(f);
        self
    }

    /// Its set form changes the device's state: when the session requires authentication,
    /// it is refused with -203 "Command protected" until `SYSTem:AUTHenticate` succeeds.
    /// Queries are never protected.
    pub fn protected(mut self) -> Self {
        self.protected = true;
        self
    }

    fn builtin(pattern: &'static str, b: Builtin) -> Self {
        Command {
            builtin: Some(b),
            ..Command::new(pattern)
        }
    }
}

/// The command table: SCPI's `SYSTem` built-ins and the device's commands, which the device
/// adds with [`Table::add`]. The first pattern that matches a header wins.
#[derive(Debug)]
pub struct Table<H> {
    commands: Vec<Command<H>>,
}

impl<H> Default for Table<H> {
    fn default() -> Self {
        Self::new()
    }
}

/// What [`Table::entries`] lists: a pattern and its forms.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Entry {
    /// The pattern.
    pub pattern: &'static str,
    /// It has a set form.
    pub set: bool,
    /// It has a query form.
    pub query: bool,
    /// Its set form is protected.
    pub protected: bool,
}

impl<H> Table<H> {
    /// The built-ins only: `SYSTem:ERRor[:NEXT]?`, `SYSTem:ERRor:COUNt?`,
    /// `SYSTem:ERRor:ALL?`, `SYSTem:VERSion?`, `SYSTem:AUTHenticate "<token>"`.
    pub fn new() -> Self {
        let builtins = [
            ("SYSTem:ERRor:COUNt", Builtin::ErrorCount),
            ("SYSTem:ERRor:ALL", Builtin::ErrorAll),
            ("SYSTem:ERRor[:NEXT]", Builtin::ErrorNext),
            ("SYSTem:VERSion", Builtin::Version),
            ("SYSTem:AUTHenticate", Builtin::Authenticate),
        ];
        let commands = builtins
            .into_iter()
            .map(|(p, b)| Command {
                segs: parse_pattern(p).unwrap_or_default(),
                ..Command::builtin(p, b)
            })
            .collect();
        Table { commands }
    }

    /// Adds a command. Errors on a bad pattern, a command with no form, or a pattern
    /// already in the table.
    pub fn add(&mut self, mut command: Command<H>) -> Result<&mut Self, PatternError> {
        command.segs = parse_pattern(command.pattern)?;
        if command.set.is_none() && command.query.is_none() {
            return Err(PatternError {
                pattern: command.pattern,
                reason: "a command needs a set or a query form",
            });
        }
        if self
            .commands
            .iter()
            .any(|c| c.pattern.eq_ignore_ascii_case(command.pattern))
        {
            return Err(PatternError {
                pattern: command.pattern,
                reason: "already in the table",
            });
        }
        self.commands.push(command);
        Ok(self)
    }

    /// Every command, built-ins first, in the order they were added.
    pub fn entries(&self) -> impl Iterator<Item = Entry> + '_ {
        self.commands.iter().map(|c| Entry {
            pattern: c.pattern,
            set: c.set.is_some() || c.builtin == Some(Builtin::Authenticate),
            query: c.query.is_some() || matches!(c.builtin, Some(b) if b != Builtin::Authenticate),
            protected: c.protected,
        })
    }

    fn resolve(&self, typed: &[&str]) -> Option<(&Command<H>, Vec<u32>)> {
        let mut suffixes = Vec::new();
        for c in &self.commands {
            suffixes.clear();
            if match_segs(&c.segs, typed, &mut suffixes) {
                return Some((c, suffixes));
            }
        }
        None
    }
}

/// One SCPI session (one client connection): a device handler, its command table, status
/// registers and error queue, and whether protected commands are open.
///
/// [`Interpreter::execute`] takes what the client sent and returns what to send back. Each
/// program message (ended by a newline) is run unit by unit: a unit's error goes into the
/// queue, and a command error (-100..-199) also discards the rest of its message (IEEE 488.2
/// §6.1.6). The responses of a message's queries are joined by `;` and end with a newline.
pub struct Interpreter<H> {
    table: Arc<Table<H>>,
    handler: H,
    status: Status,
    auth_required: bool,
    authenticated: bool,
    path: Vec<String>,
}

impl<H: core::fmt::Debug> core::fmt::Debug for Interpreter<H> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Interpreter")
            .field("handler", &self.handler)
            .field("status", &self.status)
            .field("auth_required", &self.auth_required)
            .field("authenticated", &self.authenticated)
            .finish()
    }
}

fn field(s: &str) -> String {
    s.chars()
        .map(|c| {
            if matches!(c, ',' | ';' | '\n') {
                ' '
            } else {
                c
            }
        })
        .collect()
}

impl<H: Handler> Interpreter<H> {
    /// A session on `table` driving `handler`; protected commands are open (a loopback
    /// session) until [`Interpreter::require_authentication`].
    pub fn new(table: Arc<Table<H>>, handler: H) -> Self {
        Interpreter {
            table,
            handler,
            status: Status::default(),
            auth_required: false,
            authenticated: false,
            path: Vec::new(),
        }
    }

    /// Whether protected commands need `SYSTem:AUTHenticate` first (a client off loopback).
    pub fn require_authentication(&mut self, on: bool) {
        self.auth_required = on;
        if on {
            self.authenticated = false;
        }
    }

    /// Whether protected commands are open now.
    pub fn may_change_state(&self) -> bool {
        !self.auth_required || self.authenticated
    }

    /// The handler.
    pub fn handler(&self) -> &H {
        &self.handler
    }

    /// The handler, mutably.
    pub fn handler_mut(&mut self) -> &mut H {
        &mut self.handler
    }

    /// The status registers and error queue.
    pub fn status(&self) -> &Status {
        &self.status
    }

    /// The status registers and error queue, mutably (to queue device errors or events).
    pub fn status_mut(&mut self) -> &mut Status {
        &mut self.status
    }

    /// Runs `input` (bytes as received; invalid UTF-8 is replaced by U+FFFD, which is -101
    /// "Invalid character" outside a string).
    pub fn execute_bytes(&mut self, input: &[u8]) -> String {
        self.execute(&String::from_utf8_lossy(input))
    }

    /// Runs `input`, one or more program messages each ended by a newline (the last one
    /// may lack it), and returns the response messages.
    pub fn execute(&mut self, input: &str) -> String {
        let mut out = String::new();
        for message in input.split_inclusive('\n') {
            self.message(message, &mut out);
        }
        out
    }

    fn message(&mut self, message: &str, out: &mut String) {
        self.path.clear();
        let mut responses: Vec<String> = Vec::new();
        for unit in units(message) {
            let result = unit.and_then(|u| self.unit(&u));
            match result {
                Ok(Some(r)) => responses.push(r),
                Ok(None) => {}
                Err(e) => {
                    let command_error = e.code.esr_bit() == esr::CME;
                    self.status.push_error(e);
                    if command_error {
                        break;
                    }
                }
            }
        }
        if !responses.is_empty() {
            out.push_str(&responses.join(";"));
            out.push('\n');
        }
    }

    fn protected_error(&self, header: &str) -> Error {
        Error::new(
            Code::COMMAND_PROTECTED,
            format!("{header} changes state: SYSTem:AUTHenticate first"),
        )
    }

    fn unit(&mut self, u: &Unit<'_>) -> Result<Option<String>, Error> {
        match &u.header {
            Header::Common { mnemonic, query } => self.common(u, mnemonic, *query),
            Header::Compound {
                absolute,
                mnemonics,
                query,
            } => {
                let full: Vec<&str> = if *absolute || self.path.is_empty() {
                    mnemonics.clone()
                } else {
                    self.path
                        .iter()
                        .map(String::as_str)
                        .chain(mnemonics.iter().copied())
                        .collect()
                };
                let header = u
                    .text
                    .split(|c: char| c <= ' ') // IEEE 488.2 white space
                    .next()
                    .unwrap_or("");
                let table = Arc::clone(&self.table);
                let Some((cmd, suffixes)) = table.resolve(&full) else {
                    return Err(Error::new(Code::UNDEFINED_HEADER, header));
                };
                // The current path: this header's nodes but the last (SCPI-99 §6.2.4).
                self.path = full
                    .get(..full.len().saturating_sub(1))
                    .unwrap_or(&[])
                    .iter()
                    .map(|s| s.to_string())
                    .collect();
                let args = Args::new(&u.params, header, &suffixes);
                if let Some(b) = cmd.builtin {
                    return self.builtin(b, *query, &args);
                }
                if *query {
                    let f = cmd.query.ok_or_else(|| {
                        Error::new(Code::UNDEFINED_HEADER, format!("{header}: no query form"))
                    })?;
                    let mut r = Response::new();
                    f(&mut self.handler, &args, &mut r)?;
                    Ok(Some(r.as_str().to_string()))
                } else {
                    let f = cmd.set.ok_or_else(|| {
                        Error::new(Code::UNDEFINED_HEADER, format!("{header}: a query only"))
                    })?;
                    if cmd.protected && !self.may_change_state() {
                        return Err(self.protected_error(header));
                    }
                    f(&mut self.handler, &args)?;
                    Ok(None)
                }
            }
        }
    }

    fn builtin(
        &mut self,
        b: Builtin,
        query: bool,
        args: &Args<'_, '_>,
    ) -> Result<Option<String>, Error> {
        let header = args.header();
        match (b, query) {
            (Builtin::Authenticate, false) => {
                args.count(1, 1)?;
                let token = args.string(0)?;
                if self.handler.authenticate(token) {
                    self.authenticated = true;
                    Ok(None)
                } else {
                    Err(Error::new(Code::COMMAND_PROTECTED, "the token was refused"))
                }
            }
            (Builtin::Authenticate, true) => Err(Error::new(
                Code::UNDEFINED_HEADER,
                format!("{header}: no query form"),
            )),
            (_, false) => Err(Error::new(
                Code::UNDEFINED_HEADER,
                format!("{header}: a query only"),
            )),
            (Builtin::ErrorNext, true) => {
                args.count(0, 0)?;
                Ok(Some(self.status.pop_error().response()))
            }
            (Builtin::ErrorCount, true) => {
                args.count(0, 0)?;
                Ok(Some(self.status.error_count().to_string()))
            }
            (Builtin::ErrorAll, true) => {
                args.count(0, 0)?;
                let mut all = Vec::new();
                while self.status.error_count() > 0 {
                    all.push(self.status.pop_error().response());
                }
                if all.is_empty() {
                    all.push(Error::bare(Code::NO_ERROR).response());
                }
                Ok(Some(all.join(",")))
            }
            (Builtin::Version, true) => {
                args.count(0, 0)?;
                Ok(Some(SCPI_VERSION.to_string()))
            }
        }
    }

    fn common(
        &mut self,
        u: &Unit<'_>,
        mnemonic: &str,
        query: bool,
    ) -> Result<Option<String>, Error> {
        let name = mnemonic.to_ascii_uppercase();
        let header = format!("*{name}{}", if query { "?" } else { "" });
        let args = Args::new(&u.params, &header, &[]);
        let mut r = Response::new();
        match (name.as_str(), query) {
            ("IDN", true) => {
                args.count(0, 0)?;
                let id = self.handler.identity();
                let text = [id.manufacturer, id.model, id.serial, id.firmware]
                    .map(field)
                    .join(",");
                return Ok(Some(text));
            }
            ("RST", false) => {
                args.count(0, 0)?;
                if !self.may_change_state() {
                    return Err(self.protected_error(&header));
                }
                self.handler.reset()?;
            }
            ("CLS", false) => {
                args.count(0, 0)?;
                self.status.clear();
            }
            ("ESE", false) => {
                args.count(1, 1)?;
                self.status.set_ese(args.integer_in(0, 0..=255)? as u8);
            }
            ("ESE", true) => {
                args.count(0, 0)?;
                r.int(i64::from(self.status.ese()));
            }
            ("ESR", true) => {
                args.count(0, 0)?;
                r.int(i64::from(self.status.take_esr()));
            }
            ("SRE", false) => {
                args.count(1, 1)?;
                self.status.set_sre(args.integer_in(0, 0..=255)? as u8);
            }
            ("SRE", true) => {
                args.count(0, 0)?;
                r.int(i64::from(self.status.sre()));
            }
            ("STB", true) => {
                args.count(0, 0)?;
                let bits = self.handler.status_bits();
                r.int(i64::from(self.status.stb(bits)));
            }
            ("OPC", false) => {
                args.count(0, 0)?;
                // Commands complete before the next one is parsed: nothing is pending.
                self.status.set_event(esr::OPC);
            }
            ("OPC", true) => {
                args.count(0, 0)?;
                r.int(1);
            }
            ("WAI", false) => {
                args.count(0, 0)?;
            }
            ("TST", true) => {
                args.count(0, 0)?;
                let t = self.handler.self_test();
                r.int(i64::from(t));
            }
            _ => return Err(Error::new(Code::UNDEFINED_HEADER, header)),
        }
        Ok((!r.is_empty()).then(|| r.as_str().to_string()))
    }
}
