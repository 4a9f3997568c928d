//! The offline loop (DESIGN §4): the cores of the twin, the controller and
//! the identifier wired to each other in a plain loop, with no Zenoh, no
//! runtime and no global state, and the figures every run is judged by.
//!
//! - [`closed_loop`]: `auvtwin sim`, one vehicle's twin and controller
//!   given a model.
//! - [`mission`]: the lockstep demo, each vehicle's twin, controller and
//!   identifier; the same seed gives the same run, bit for bit.
//! - [`figures`]: the demo's report from each vehicle's core reports
//!   (whether the cores ran here or as services over Zenoh).
//! - [`metrics`]: tracking RMSE, settled RMSE, drift and recovery.
//! - [`identify`]: the identification experiment of `fit` (generated data,
//!   a CSV log or a ROS 2 bag), fitted and validated.

pub mod closed_loop;
pub mod figures;
pub mod identify;
pub mod metrics;
pub mod mission;

pub use closed_loop::{LoopOptions, SimError, SimReport, SimRow};
pub use figures::{DemoReport, VehicleFigures};
pub use metrics::{drift_metrics, settled_after, tracking, DriftMetrics, Tracking};
pub use mission::{Mission, MissionError, MissionSettings};
