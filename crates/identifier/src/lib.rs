//! The identifier: online Koopman EDMD from the state stream (DESIGN §4),
//! for one vehicle, as pure synchronous code (no Zenoh, no runtime).
//!
//! - [`policy`]: pairing (never across a gap or a restart), held-out
//!   validation data, refit schedule, forgetting, the acceptance gate.
//! - [`core`]: one vehicle's identifier as a sans-IO state machine.
//! - [`history`]: every published model on disk; a restart starts from the newest.
//! - [`drift`]: change detection on the model in use (CUSUM), which makes
//!   the policy refit at once on the data after the change.
//! - [`health`]: the vehicle's physics fitted back, as ratios to its
//!   nominal plant.

mod core;
pub mod drift;
pub mod health;
mod history;
mod policy;

pub use crate::core::{
    AlarmRecord, IdentifierCore, IdentifierInput, IdentifierOutput, IdentifierStats,
    IdentifierVehicleReport, Published, MAX_VERSION_JUMP,
};
pub use drift::{Alarm, Detector, DriftSettings};
pub use health::HealthFit;
pub use history::{HistoryError, ModelHistory, Scan, WRITE_PAUSE};
pub use policy::{
    FitOutcome, Gate, IdentSettings, IdentSettingsError, Identifier, Paired, ResumeError,
    FIRST_MODEL_MAX_REL_RMSE, PRIOR_WEIGHT,
};
