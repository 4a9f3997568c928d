//! The identifier: online Koopman EDMD from the twin's state stream (DESIGN §4),
//! for every vehicle of a fleet.
//!
//! - [`policy`]: pairing (never across a gap or a restart), held-out
//!   validation data, refit schedule, forgetting, the acceptance gate. Pure.
//! - [`core`]: one vehicle's identifier (the policy, its report, models seen elsewhere). Pure.
//! - [`history`]: every published model on disk; a restart starts from the newest.
//! - [`service`]: the Zenoh driver serving many vehicles (lists, `'*'`, standby).

mod core;
mod history;
mod policy;
mod service;

pub use crate::core::{IdentifierCore, IdentifierReport, Published};
pub use history::{HistoryError, ModelHistory, Scan, WRITE_PAUSE};
pub use policy::{
    FitOutcome, IdentConfig, IdentConfigError, Identifier, ResumeError, FIRST_MODEL_MAX_REL_RMSE,
};
pub use service::{run, IdentifierError, IdentifierFleetReport, IdentifierService};
