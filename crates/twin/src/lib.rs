//! The twin: simulated AUV surge-speed plants (DESIGN §1), one per vehicle,
//! as pure, synchronous code (no Zenoh, no runtime, no clock).
//!
//! - [`config`]: presets `paper` and `lrauv`, TOML overrides, validation,
//!   each vehicle's plant of a fleet (seed, spread, events).
//! - [`plant`]: the force balance, RK4, scenario events, noise, disturbance.
//! - [`dataset`]: random identification trajectories as in the paper.
//! - [`core`]: one vehicle's twin as a sans-IO state machine (commands in,
//!   states out; the lockstep rule, the step limit, the failsafe deadline
//!   and the realtime ticks inside).

mod config;
mod core;
mod dataset;
mod plant;

pub use crate::core::{
    Clock, ClockSettings, TickLag, TwinCore, TwinInput, TwinOutput, TwinRow, TwinStats,
    TwinVehicleReport, UnknownClock, LATE_STEPS_KEPT,
};
pub use config::{
    ConfigError, Disturbance, Event, EventParameter, Noise, PlantConfig, Preset, UnknownPreset,
    Vehicle, MAX_SPREAD,
};
pub use dataset::{random_episodes, simulate, RandomDesign};
pub use plant::{event_step, rk4, steady_speed, vdot, FiredEvent, Plant, Scales, StepReport};
