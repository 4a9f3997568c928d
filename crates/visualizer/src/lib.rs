//! The visualizer: live rerun plots and `.rrd` recordings of the running twin
//! (DESIGN §5).
//!
//! - [`sinks`]: spawn a viewer, connect to one, save a file, in any combination.
//! - [`logger`]: per-vehicle series on the `sim_time` timeline, sent in columns.
//! - [`blueprint`]: the layout the viewer opens on.
//! - [`service`]: the Zenoh service subscribing to `auv/**`.

mod blueprint;
mod logger;
mod service;
mod sinks;

pub use blueprint::blueprint;
pub use logger::{fleet_path, path, LogCounts, Logger};
pub use service::{run, VisualizerReport, VisualizerService};
pub use sinks::Sinks;
