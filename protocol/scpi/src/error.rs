//! SCPI error codes and the error queue's entries.

use core::fmt;

/// A SCPI error or event number with its standard message (SCPI-99, volume 2, chapter 21).
///
/// Negative numbers are SCPI's; 0 is "No error"; positive numbers are the device's own.
/// The class of a negative number sets a bit of the Standard Event Status Register when the
/// error is queued: -100..=-199 command errors (CME), -200..=-299 execution errors (EXE),
/// -300..=-399 device-specific errors (DDE), -400..=-499 query errors (QYE); positive numbers
/// set DDE.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Code {
    /// The number, as `SYSTem:ERRor?` reports it.
    pub number: i16,
    /// The standard message.
    pub message: &'static str,
}

macro_rules! codes {
    ($($(#[$doc:meta])* $name:ident = $n:literal, $msg:literal;)*) => {
        impl Code {
            $($(#[$doc])* pub const $name: Code = Code { number: $n, message: $msg };)*

            /// Every code this crate knows.
            pub const ALL: &'static [Code] = &[$(Code::$name),*];
        }
    };
}

codes! {
    /// 0: the queue is empty.
    NO_ERROR = 0, "No error";
    /// -100: a command error this list has no better number for.
    COMMAND_ERROR = -100, "Command error";
    /// -101: a character that has no place in a program message (outside a string).
    INVALID_CHARACTER = -101, "Invalid character";
    /// -102: the message does not follow the grammar.
    SYNTAX_ERROR = -102, "Syntax error";
    /// -103: a separator was expected (a comma between parameters, a space after a header).
    INVALID_SEPARATOR = -103, "Invalid separator";
    /// -104: a parameter of the wrong kind (a string where a number is expected, ...).
    DATA_TYPE_ERROR = -104, "Data type error";
    /// -108: more parameters than the header takes.
    PARAMETER_NOT_ALLOWED = -108, "Parameter not allowed";
    /// -109: fewer parameters than the header needs.
    MISSING_PARAMETER = -109, "Missing parameter";
    /// -112: a header mnemonic longer than twelve characters.
    MNEMONIC_TOO_LONG = -112, "Program mnemonic too long";
    /// -113: a header the device does not have (or not in this form: set or query).
    UNDEFINED_HEADER = -113, "Undefined header";
    /// -121: a character that has no place in a number.
    INVALID_CHARACTER_IN_NUMBER = -121, "Invalid character in number";
    /// -123: an exponent beyond what the device can represent.
    EXPONENT_TOO_LARGE = -123, "Exponent too large";
    /// -131: a unit suffix the parameter does not take.
    INVALID_SUFFIX = -131, "Invalid suffix";
    /// -134: a unit suffix longer than twelve characters.
    SUFFIX_TOO_LONG = -134, "Suffix too long";
    /// -138: a unit suffix on a parameter that takes none.
    SUFFIX_NOT_ALLOWED = -138, "Suffix not allowed";
    /// -141: character data that is not one of the parameter's choices' spelling.
    INVALID_CHARACTER_DATA = -141, "Invalid character data";
    /// -144: character data longer than twelve characters.
    CHARACTER_DATA_TOO_LONG = -144, "Character data too long";
    /// -151: a string without its closing quote.
    INVALID_STRING_DATA = -151, "Invalid string data";
    /// -168: block data (`#<n><len>...`), which no command here takes.
    BLOCK_DATA_NOT_ALLOWED = -168, "Block data not allowed";
    /// -200: an execution error this list has no better number for.
    EXECUTION_ERROR = -200, "Execution error";
    /// -213: a start request ignored because a run of the same kind is already in progress
    /// (SCPI's "a measurement initiation was ignored as another measurement was already in
    /// progress"): a second `SEQuence:RUN` while one runs.
    INIT_IGNORED = -213, "Init ignored";
    /// -203: a command that changes state, before `SYSTem:AUTHenticate` (or a bad token).
    COMMAND_PROTECTED = -203, "Command protected";
    /// -221: valid on its own, but not in the device's present state.
    SETTINGS_CONFLICT = -221, "Settings conflict";
    /// -222: a value outside the allowed range.
    DATA_OUT_OF_RANGE = -222, "Data out of range";
    /// -223: more data than the device takes (e.g. more profile steps than its limit).
    TOO_MUCH_DATA = -223, "Too much data";
    /// -224: a value that is not one of the allowed ones.
    ILLEGAL_PARAMETER_VALUE = -224, "Illegal parameter value";
    /// -256: a file named by a parameter does not exist (or cannot be read).
    FILE_NAME_NOT_FOUND = -256, "File name not found";
    /// -257: a file name that is not allowed (an absolute path or `..` where only names
    /// under a configured root are taken, a folder that is not empty, ...).
    FILE_NAME_ERROR = -257, "File name error";
    /// -300: a device-specific error this list has no better number for.
    DEVICE_SPECIFIC_ERROR = -300, "Device-specific error";
    /// -363: a program message longer than the input buffer (the server's line limit); it
    /// was discarded up to its newline.
    INPUT_BUFFER_OVERRUN = -363, "Input buffer overrun";
    /// -350: more errors than the queue holds; the newest were discarded.
    QUEUE_OVERFLOW = -350, "Queue overflow";
    /// -400: a query error this list has no better number for.
    QUERY_ERROR = -400, "Query error";
    /// -410: a new message arrived before the response to a query was read.
    QUERY_INTERRUPTED = -410, "Query INTERRUPTED";
    /// -420: a read with no query pending.
    QUERY_UNTERMINATED = -420, "Query UNTERMINATED";
}

impl Code {
    /// The Standard Event Status Register bit this code's class sets (0 for "No error").
    pub fn esr_bit(self) -> u8 {
        use crate::status::esr;
        match self.number {
            0 => 0,
            -199..=-100 => esr::CME,
            -299..=-200 => esr::EXE,
            -499..=-400 => esr::QYE,
            _ => esr::DDE,
        }
    }
}

/// An error as it goes into the queue: a [`Code`] and optional detail, which
/// `SYSTem:ERRor?` appends to the message after a `;` (SCPI-99's device-dependent info).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Error {
    /// The number and standard message.
    pub code: Code,
    /// What exactly was wrong: the header, the parameter, the allowed range.
    pub info: String,
}

impl Error {
    /// An error with detail.
    pub fn new(code: Code, info: impl Into<String>) -> Self {
        Error {
            code,
            info: info.into(),
        }
    }

    /// An error without detail.
    pub fn bare(code: Code) -> Self {
        Error {
            code,
            info: String::new(),
        }
    }

    /// The `SYSTem:ERRor?` response: `<number>,"<message>[;<info>]"`, quotes doubled.
    pub fn response(&self) -> String {
        let mut text = String::from(self.code.message);
        if !self.info.is_empty() {
            text.push(';');
            text.push_str(&self.info);
        }
        let mut out = self.code.number.to_string();
        out.push(',');
        crate::response::push_string(&mut out, &text);
        out
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} {}", self.code.number, self.code.message)?;
        if !self.info.is_empty() {
            write!(f, ": {}", self.info)?;
        }
        Ok(())
    }
}

impl std::error::Error for Error {}
