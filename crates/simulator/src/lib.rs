//! Physical simulation of a rate table and its sensors: pure, seeded, SI units.
//!
//! - [`Plant`]: the rigid platform `J·dω/dt = τ_motor − τ_friction(ω) − τ_ripple(θ) +
//!   τ_disturbance`, with viscous, Coulomb and static friction (stick-slip without chattering),
//!   torque ripple and cogging as harmonics of the angle, and a torque motor with a limit and a
//!   first-order bandwidth. Integrated by RK4 with `substeps` sub-steps per sample period.
//! - [`Simulator`]: the plant and the bench's four sensors with the paper's error laws (the
//!   truth is the bench config's channel models; see [`Simulator`] for the measurement
//!   equations). [`Simulator::step`] takes one torque command per sample period, so a controller
//!   (the service's, or a virtual drive's) closes the loop; the true state is readable.
//! - [`SimConfig`]: the `[simulation]` section of the bench config (plant, motor, disturbance,
//!   sensor extras, the built-in controller's gains), every key with its unit in [`config`].
//! - [`run_profile`]: follows a rate profile with a built-in rate loop on the TRUE state and
//!   writes the samples CSV; this is `ratebench simulate`.
//!
//! Randomness: one seed, ChaCha8, one stream per purpose (biases, each channel's noise, the
//! disturbance), so the same seed gives the same run bit for bit.
//!
//! No IO except writing the samples CSV to a caller's `Write`.

pub mod config;
pub mod control;
mod error;
pub mod plant;
mod simulator;

pub use config::SimConfig;
pub use control::{RateController, RunSummary, run_profile};
pub use error::SimError;
pub use plant::{EnergyLedger, Plant};
pub use simulator::{RunDraws, SensorBank, Simulator};
