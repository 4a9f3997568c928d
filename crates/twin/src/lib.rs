//! The twin: a simulated AUV surge-speed plant (DESIGN §1).
//!
//! - [`config`]: presets `paper` and `lrauv`, TOML overrides, validation.
//! - [`plant`]: the force balance, RK4, scenario events, noise, disturbance.
//! - [`dataset`]: random identification trajectories as in the paper.
//! - [`service`]: the twin as a Zenoh service (lockstep or realtime clock).

mod config;
mod dataset;
mod plant;
mod service;

pub use config::{
    ConfigError, Disturbance, Event, EventParameter, Noise, PlantConfig, Preset, Vehicle,
};
pub use dataset::{random_episodes, simulate, RandomDesign};
pub use plant::{event_step, rk4, steady_speed, vdot, FiredEvent, Plant, Scales, StepReport};
pub use service::{run, Clock, TwinReport, TwinRow, TwinService};
