//! One module per subcommand: its flags (`Args`) and `run`.

pub mod allan;
pub mod calibrate;
pub mod compare;
pub mod estimate;
pub mod replay;
pub mod run;
pub mod sequence;
pub mod simulate;
pub mod virtual_bench;
