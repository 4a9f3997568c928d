//! The controller: a constrained Koopman MPC on clarabel (DESIGN §3), for
//! one vehicle, as pure synchronous code (no Zenoh, no runtime, no clock).
//!
//! - [`settings`]: weights, horizon, bounds and solver tuning, validated.
//! - [`mpc`]: the condensed Δu QP, built once per model, updated per step.
//! - [`qp`]: the dense active-set (Goldfarb–Idnani) solve of constrained
//!   steps, certified by its KKT conditions, clarabel as the fallback.
//! - [`excite`]: bounded, seeded excitation used until a model arrives.
//! - [`core`]: one vehicle's controller as a sans-IO state machine.

mod core;
mod excite;
mod mpc;
mod qp;
mod settings;

pub use crate::core::{
    ControllerCore, ControllerInput, ControllerOutput, ControllerSettings, ControllerSettingsError,
    ControllerStats, ControllerVehicleReport, QueryBackoff, Refusal, DT_TOLERANCE,
};
pub use excite::{Dither, Excitation, ExcitationConfig};
pub use mpc::{Mpc, MpcCommand, Outcome, QpAnswer, QpPath, MAX_DENSE};
pub use qp::{DenseQp, Kkt, QpFailure};
pub use settings::{MpcSettings, SettingsError, SolverTuning, MAX_HORIZON};
