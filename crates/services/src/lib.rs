//! The services of auvtwin on Zenoh (DESIGN §4): each is its settings,
//! decode → core → encode on the generic driver of [`auvtwin_node`], and
//! its report.
//!
//! - [`twin`]: the simulated vehicles, their clock, their log.
//! - [`demo`]: every service of a mission in one process (the offline
//!   loop in lockstep, the services on Zenoh in realtime).
//! - [`controller`]: the MPC of every vehicle served.
//! - [`identifier`]: the online Koopman fit of every vehicle served.
//! - [`mission`]: `record` (every sample to MCAP) and `replay`.
//! - [`ros2`]: the bridge to a vehicle that speaks ROS 2 (rmw_zenoh or
//!   the DDS bridge): it stands where the twin stands.
//! - [`report`]: the fleet report every vehicle service gives.
//! - [`tools`]: `echo`, `status` and `set-reference` on a running system.

pub mod controller;
pub mod demo;
pub mod identifier;
pub mod mission;
pub mod report;
pub mod ros2;
pub mod tools;
pub mod twin;

/// 64 random bits of the OS (the keys std's hash maps are seeded with), for
/// run ids: two runs started in the same nanosecond, or on a host whose
/// clock is unset, still differ. Never a simulation's draw (those come from
/// the seed).
pub(crate) fn random_bits() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u64(auvtwin_domain::unix_ns());
    h.finish()
}
