//! The controller: a constrained Koopman MPC on clarabel (DESIGN §3).
//!
//! - [`settings`]: weights, horizon, bounds and solver tuning, validated.
//! - [`mpc`]: the condensed Δu QP, built once per model, updated per step.
//! - [`excite`]: bounded, seeded excitation used until a model arrives.
//! - [`reference`]: piecewise-constant setpoint schedules and their preview.
//! - [`service`]: the controller as a Zenoh service.

mod excite;
mod mpc;
mod reference;
mod service;
mod settings;

pub use excite::{Excitation, ExcitationConfig};
pub use mpc::{Command, Mpc, Outcome};
pub use reference::{Reference, ReferenceError};
pub use service::{run, ControllerReport, ControllerService};
pub use settings::{MpcSettings, SettingsError, SolverTuning, MAX_HORIZON};
