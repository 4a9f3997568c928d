//! The identifier: online Koopman EDMD from the twin's state stream (DESIGN §4).
//!
//! - [`policy`]: pairing (never across a gap or a restart), held-out
//!   validation data, refit schedule, forgetting, the acceptance gate. Pure.
//! - [`history`]: every published model on disk; a restart starts from the newest.
//! - [`service`]: the Zenoh service around it (subscriber, publisher, queryable).

mod history;
mod policy;
mod service;

pub use history::{ModelHistory, Scan};
pub use policy::{FitOutcome, IdentConfig, Identifier};
pub use service::{run, IdentifierReport, IdentifierService, Published};
