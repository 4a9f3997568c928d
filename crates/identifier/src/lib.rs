//! The identifier: online Koopman EDMD from the state stream (DESIGN §4),
//! for one vehicle, as pure synchronous code (no Zenoh, no runtime).
//!
//! - [`policy`]: pairing (never across a gap or a restart), held-out
//!   validation data, refit schedule, forgetting, the acceptance gate.
//! - [`core`]: one vehicle's identifier as a sans-IO state machine.
//! - [`history`]: every published model on disk; a restart starts from the newest.

mod core;
mod history;
mod policy;

pub use crate::core::{
    IdentifierCore, IdentifierInput, IdentifierOutput, IdentifierStats, IdentifierVehicleReport,
    Published, MAX_VERSION_JUMP,
};
pub use history::{HistoryError, ModelHistory, Scan, WRITE_PAUSE};
pub use policy::{
    FitOutcome, Gate, IdentSettings, IdentSettingsError, Identifier, ResumeError,
    FIRST_MODEL_MAX_REL_RMSE,
};
