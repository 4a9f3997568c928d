//! The twin: a simulated AUV surge-speed plant (DESIGN §1).
//!
//! - [`config`]: presets `paper` and `lrauv`, TOML overrides, validation.
//! - [`plant`]: the force balance, RK4, scenario events, noise, disturbance.
//! - [`dataset`]: random identification trajectories as in the paper.

mod config;
mod dataset;
mod plant;

pub use config::{
    ConfigError, Disturbance, Event, EventParameter, Noise, PlantConfig, Preset, Vehicle,
};
pub use dataset::{random_episodes, simulate, RandomDesign};
pub use plant::{event_step, rk4, steady_speed, vdot, FiredEvent, Plant, Scales, StepReport};
