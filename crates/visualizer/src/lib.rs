//! The visualizer: live rerun plots and `.rrd` recordings of the running twin
//! (DESIGN §5).
//!
//! - [`sinks`]: spawn a viewer, connect to one, save a file, in any combination.
//! - [`logger`]: per-vehicle series on the `sim_time` timeline, sent in columns.
//! - [`blueprint`]: the layout the viewer opens on.
//! - `ranking`: the fleet ranked by drag ratio, one table for all vehicles.
//! - `service`: its settings and report; `driver`: the service on the
//!   generic driver of `auvtwin-node`, one [`VehicleLog`] per vehicle.

//!
//! rerun is behind the `rerun` feature (on by default): without it the
//! service and its report still exist, and `run` refuses with a clear error,
//! so a vehicle computer builds the other services without rerun.

#[cfg(feature = "rerun")]
mod blueprint;
#[cfg(feature = "rerun")]
mod driver;
#[cfg(feature = "rerun")]
mod logger;
#[cfg(feature = "rerun")]
mod offline;
#[cfg(feature = "rerun")]
mod ranking;
mod service;
mod sinks;

#[cfg(feature = "rerun")]
pub use blueprint::{blueprint, Layout, TimeWindow};
#[cfg(feature = "rerun")]
pub use driver::{VisualizerCore, MAX_VEHICLES};
#[cfg(feature = "rerun")]
pub use logger::{fleet_path, path, LogError, VehicleLog, VisualizerInput};
#[cfg(feature = "rerun")]
pub use offline::OfflineVisualizer;
#[cfg(feature = "rerun")]
pub use ranking::{Ranking, SharedRanking};
#[cfg(not(feature = "rerun"))]
pub use service::OfflineVisualizer;
pub use service::{
    run, LogCounts, RerunError, VisualizerError, VisualizerReport, VisualizerSettings,
};
pub use sinks::Sinks;
