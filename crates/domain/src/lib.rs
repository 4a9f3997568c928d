//! The few domain types that the pure cores and the wire agree on, with no
//! dependency beyond serde: the actuator [`Limits`] and the setpoint
//! [`Reference`] schedule, the per-vehicle seeds, and the wall clock.

pub mod fault;
mod limits;
mod physics;
mod reference;
mod vehicle;

pub use limits::{Limits, LimitsError};
pub use physics::Vehicle;
pub use reference::{Reference, ReferenceError};
pub use vehicle::{vehicle_hash, vehicle_seed};

/// Wall-clock nanoseconds since the Unix epoch (0 for a clock set before it).
pub fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// Wall-clock seconds since the Unix epoch (0 for a clock set before it).
pub fn unix_secs() -> u64 {
    unix_ns() / 1_000_000_000
}
