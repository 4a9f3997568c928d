//! The few domain types that the pure cores and the wire agree on, with no
//! dependency beyond serde: the actuator [`Limits`] and the setpoint
//! [`Reference`] schedule, and the per-vehicle seeds.

mod limits;
mod reference;
mod vehicle;

pub use limits::{Limits, LimitsError};
pub use reference::{Reference, ReferenceError};
pub use vehicle::{vehicle_hash, vehicle_seed};
