//! SCPI / IEEE 488.2 command layer, without IO: what a SCPI socket server (port 5025 by
//! convention) runs on the text a client sends.
//!
//! - [`parse`]: program messages (`;`-separated units, `:`-separated headers, short and long
//!   forms, numeric data with unit suffixes, strings, character data, queries).
//! - [`Interpreter`]: runs messages against a [`Table`] of commands and a [`Handler`], with
//!   the IEEE 488.2 common commands (`*IDN?`, `*RST`, `*CLS`, `*OPC`, `*OPC?`, `*ESR?`,
//!   `*ESE`, `*ESE?`, `*SRE`, `*SRE?`, `*STB?`, `*TST?`, `*WAI`), the status model
//!   ([`Status`]) and SCPI's error queue (`SYSTem:ERRor[:NEXT]?`, [`Code`]).
//! - [`Args`]: typed parameters (numbers in a unit, booleans, strings, choices), each misfit
//!   a standard error naming the header, the parameter and what was allowed.
//! - [`example`]: a documented example table of a rate table's commands.
//!
//! ```
//! use std::sync::Arc;
//! use ratebench_scpi::{Interpreter, example};
//!
//! let mut scpi = Interpreter::new(Arc::new(example::table()), example::Bench::default());
//! assert_eq!(scpi.execute("*IDN?\n"), "ratebench,example table,0,0.1.0\n");
//! assert_eq!(scpi.execute("SOUR:RATE 10 DEG/S;RATE?\n"), "1E1,1E-3\n");
//! assert_eq!(scpi.execute("rate 5000\n"), "");
//! assert_eq!(
//!     scpi.execute("SYST:ERR?\n"),
//!     "-222,\"Data out of range;rate parameter 1: 5000 DEG/S outside -1000..=1000 DEG/S\"\n"
//! );
//! assert_eq!(scpi.execute("SYST:ERR?\n"), "0,\"No error\"\n");
//! ```
//!
//! The grammar is described in `docs/scpi.md`.
#![deny(missing_docs)]

pub mod args;
pub mod error;
pub mod example;
pub mod interp;
pub mod parse;
pub mod response;
pub mod status;

pub use args::{Args, Numeric, Units};
pub use error::{Code, Error};
pub use interp::{Command, Handler, Identity, Interpreter, PatternError, Table};
pub use response::Response;
pub use status::Status;
