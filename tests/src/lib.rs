//! Whole-system tests of ratebench live in `tests/tests/`; this library holds their shared
//! helpers.
//!
//! The harness ([`System::start`]) runs the service the way `ratebench run --virtual` does
//! (`crates/cli/src/commands/run.rs`): the virtual bench of `ratebench-devices` started in this
//! process with [`ratebench_virtual::start_virtual`] (its KVH IMU on a pty, its
//! CANopen nodes behind the virtual slcan adapter on a pty, or on a SocketCAN interface), the
//! configured estimator built with [`ratebench_estimator::build`], and
//! [`ratebench_service::run`] with a fresh registry. The only differences from the command are
//! the listener (bound to port 0, so tests do not collide), the shutdown future (a channel
//! instead of SIGTERM) and the seed of the bench (set per test). Everything a test then looks
//! at comes from the outside: HTTP (`/metrics`, `/status`, `/profile`), the bench's truth and
//! its bus, and the recording folder.
//!
//! The bench profile (`devices/virtual-bench.toml`, `devices/bench.toml` and its encoder table)
//! is compiled into the test binaries ([`BENCH_FILES`]) and written to a temporary folder per
//! run, so a test binary needs no file of the source tree (the vcan VM runs it alone).
//!
//! Every run holds [`exclusive`]: the virtual bench runs in real time (a physics thread, the
//! IMU thread, the control thread), and two of them at once on a 2-core machine would test the
//! scheduler rather than ratebench.
//!
//! Tools: a test that needs an external tool ([`find_tool`]) prints `SKIPPED: ...` and returns
//! when it is missing, unless `RATEBENCH_REQUIRE_TOOLS=1`, which makes that a failure.
//!
//! The modules, by what they set up (everything is re-exported here):
//! - `system`: [`System`], the service on the virtual bench, and [`exclusive`];
//! - `observe`: the bench's truth ([`TruthLog`]) and its bus ([`BusLog`]) as the test saw them;
//! - `bench`: the profile files ([`BENCH_FILES`]), [`TEST_TIMEOUTS`], TOML merging;
//! - `http`: the HTTP client ([`http`]); `scrape`: `/metrics` parsing ([`Scrape`]);
//! - `recording`: the recording's CAN log and estimates CSV;
//! - `wire`: the drive's controlword on the bus; `stats`: numeric helpers;
//! - `process`: `ratebench` commands as processes of their own ([`Kill`], [`log_lines`]);
//! - `tools`: external tools and [`skip_or_fail`]; `command`: the `ratebench` executable;
//! - `error`: [`HarnessError`].

#![deny(missing_docs)]

mod bench;
mod command;
mod error;
mod http;
mod latch;
mod observe;
mod process;
mod recording;
pub mod scpi;
mod scrape;
pub mod sequence;
mod stats;
mod system;
mod tools;
mod wire;

pub use bench::{BENCH_FILES, TEST_TIMEOUTS, merge, service_section, write_bench_files};
pub use command::{free_port, ratebench_binary};
pub use error::HarnessError;
pub use http::{HttpResponse, http};
pub use latch::{LATCH_TARGET, LatchEvent, LatchLayer, TracedRun, collect_latches, epoch_from};
pub use observe::{BusFrame, BusLog, TruthLog, TruthSample};
pub use process::{
    Kill, LogLines, drain_for, field, log_lines, next_line_with, ramp_profile, spawn_logged,
    strip_ansi, wait_for,
};
pub use recording::{EstimateRow, LoggedFrame, read_can_log, read_estimates, recording_epoch_us};
pub use scrape::{MetricSample, Scrape};
pub use stats::{DEG_PER_S, fit_sinusoid, mean_rms, percentile, spread};
pub use system::{Stopped, System, SystemOptions, exclusive, init_logs, load_average};
pub use tools::{find_tool, python_with, skip_or_fail, tools_required};
pub use wire::{DRIVE_NODE, controlword, is_quick_stop, std_id};
