//! The controller: a constrained Koopman MPC on clarabel (DESIGN §3), for
//! every vehicle of a fleet.
//!
//! - [`settings`]: weights, horizon, bounds and solver tuning, validated.
//! - [`mpc`]: the condensed Δu QP, built once per model, updated per step.
//! - [`qp`]: the dense active-set (Goldfarb–Idnani) solve of constrained
//!   steps, certified by its KKT conditions, clarabel as the fallback.
//! - [`excite`]: bounded, seeded excitation used until a model arrives.
//! - [`core`]: one vehicle's controller as a pure state machine.
//! - [`service`]: the Zenoh driver serving many vehicles (lists, `'*'`, standby).

mod core;
mod excite;
mod mpc;
mod qp;
mod service;
mod settings;

pub use crate::core::{ControllerCore, ControllerReport, CoreConfig};
pub use excite::{Dither, Excitation, ExcitationConfig};
pub use mpc::{Command, Mpc, Outcome, QpAnswer, QpPath, MAX_DENSE};
pub use qp::{DenseQp, Kkt, QpFailure};
pub use service::{
    run, ControllerError, ControllerFleetReport, ControllerService, Takeover, MODEL_BUILD_PAUSE,
};
pub use settings::{MpcSettings, SettingsError, SolverTuning, MAX_HORIZON};
