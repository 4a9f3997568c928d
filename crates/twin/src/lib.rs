//! The twin: simulated AUV surge-speed plants (DESIGN §1), one per vehicle.
//!
//! - [`config`]: presets `paper` and `lrauv`, TOML overrides, validation,
//!   each vehicle's plant of a fleet (seed, spread, events).
//! - [`plant`]: the force balance, RK4, scenario events, noise, disturbance.
//! - [`dataset`]: random identification trajectories as in the paper.
//! - [`core`]: one vehicle's twin as a pure state machine (commands in,
//!   states out, the failsafe, counters).
//! - [`service`]: the Zenoh driver hosting many vehicles (lockstep or realtime clock).

mod config;
mod core;
mod dataset;
mod plant;
mod service;

pub use crate::core::{Command, TwinCore, TwinRow, VehicleReport, LATE_STEPS_KEPT};
pub use config::{
    ConfigError, Disturbance, Event, EventParameter, Noise, PlantConfig, Preset, UnknownPreset,
    Vehicle, MAX_SPREAD,
};
pub use dataset::{random_episodes, simulate, RandomDesign};
pub use plant::{event_step, rk4, steady_speed, vdot, FiredEvent, Plant, Scales, StepReport};
pub use service::{
    run, Clock, LateSecond, LogFile, TwinReport, TwinService, UnknownClock, DEFAULT_GROUP_SPACING,
    LOG_HEADER,
};
