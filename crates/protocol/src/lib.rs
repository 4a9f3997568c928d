//! The wire shared by every auvtwin service, and the types all of them agree on.
//!
//! - [`limits`]: actuator bounds on `s` and `Δs`, shared by twin and controller.

mod limits;

pub use limits::{Limits, LimitsError};
