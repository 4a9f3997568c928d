//! The visualizer's settings and report; its driver is [`crate::driver`]
//! (with rerun), or the refusal below (without).

use std::time::Duration;

use auvtwin_wire::Vehicles;

use crate::sinks::Sinks;

#[cfg(feature = "rerun")]
pub use crate::driver::run;

auvtwin_wire::stats! {
    /// What the visualizer received and logged (of one vehicle, or of the
    /// fleet), for statuses, reports and tests.
    pub struct LogCounts {
        states,
        commands,
        models,
        /// Drift and health messages plotted.
        drifts,
        healths,
        texts,
        /// Speed samples plotted.
        speed_samples,
        /// Vehicles logged.
        vehicles,
    }
}

/// Settings of the visualizer service.
#[derive(Debug, Clone)]
pub struct VisualizerSettings {
    /// The vehicles logged: a list, or every vehicle on the wire (`'*'`).
    pub vehicles: Vehicles,
    /// The vehicle whose detail the layout shows (default: the first listed,
    /// or with `'*'` the first to appear).
    pub focus: Option<String>,
    pub sinks: Sinks,
    pub status_period: Duration,
}

impl VisualizerSettings {
    pub fn new(vehicles: Vehicles, sinks: Sinks) -> Self {
        VisualizerSettings {
            vehicles,
            focus: None,
            sinks,
            status_period: Duration::from_secs(1),
        }
    }

    /// Rejects settings the visualizer cannot run with, naming them.
    pub fn validate(&self) -> Result<(), VisualizerError> {
        if self.sinks.is_empty() {
            return Err(VisualizerError::NoSink);
        }
        self.vehicles.check().map_err(VisualizerError::Vehicles)?;
        if let Some(f) = &self.focus {
            auvtwin_wire::keys::check_vehicle(f).map_err(VisualizerError::Focus)?;
            if !self.vehicles.contains(f) {
                return Err(VisualizerError::FocusNotServed {
                    focus: f.clone(),
                    vehicles: self.vehicles.to_string(),
                });
            }
        }
        Ok(())
    }
}

/// What a visualizer run logged.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct VisualizerReport {
    pub counts: LogCounts,
    pub rejected: u64,
    /// Speed samples logged for the focus vehicle.
    pub speed_samples: u64,
    /// The vehicle the layout shows in detail.
    pub focus: Option<String>,
    /// Samples dropped because the logger's queue was full, and samples of
    /// vehicles past the driver's `MAX_VEHICLES`.
    pub dropped_samples: u64,
    pub dropped_vehicles: u64,
}

/// A rerun error, kept as the cause of a [`VisualizerError`] (boxed: the
/// type exists only in builds with rerun).
pub type RerunError = Box<dyn std::error::Error + Send + Sync>;

/// What stops the visualizer, naming the option, the sink or the call.
#[derive(Debug, thiserror::Error)]
pub enum VisualizerError {
    #[error(transparent)]
    Node(#[from] auvtwin_node::NodeError),
    #[error("visualizer: no sink (a viewer to spawn, a viewer to connect to, or an .rrd file)")]
    NoSink,
    #[error("visualizer: the focus vehicle")]
    Focus(#[source] auvtwin_wire::VehicleError),
    #[error("visualizer: the vehicles")]
    Vehicles(#[source] auvtwin_wire::VehicleError),
    #[error(
        "visualizer: the focus vehicle {focus:?} is not among the vehicles served ({vehicles})"
    )]
    FocusNotServed { focus: String, vehicles: String },
    #[error("{sinks}: this build has no rerun; rebuild with the default `viewer` feature to plot or record")]
    NoRerun { sinks: String },
    /// Opening a sink or the recording: `what` names it.
    #[error("{what}")]
    Sink {
        what: String,
        #[source]
        source: RerunError,
    },
    #[error("logging to rerun")]
    Log(#[source] RerunError),
    #[error("the visualizer's worker stopped before opening the recording")]
    WorkerStopped,
    #[error("the visualizer's worker panicked")]
    WorkerPanicked,
}

/// A build without rerun (the `rerun` feature, on by default; the `auvtwin`
/// binary's `viewer` feature) cannot plot or record: it says so.
#[cfg(not(feature = "rerun"))]
pub async fn run(
    cfg: VisualizerSettings,
    _session: &zenoh::Session,
    _shutdown: impl std::future::Future<Output = ()>,
) -> Result<VisualizerReport, VisualizerError> {
    Err(VisualizerError::NoRerun {
        sinks: cfg.sinks.to_string(),
    })
}

/// Without rerun the offline visualizer cannot open: it says so.
#[cfg(not(feature = "rerun"))]
#[derive(Debug)]
pub struct OfflineVisualizer(());

#[cfg(not(feature = "rerun"))]
impl OfflineVisualizer {
    pub fn open(cfg: &VisualizerSettings) -> Result<Self, VisualizerError> {
        Err(VisualizerError::NoRerun {
            sinks: cfg.sinks.to_string(),
        })
    }

    pub fn push(&self, _key: &str, _payload: &[u8]) {}

    pub fn finish(self) -> Result<VisualizerReport, VisualizerError> {
        Ok(VisualizerReport::default())
    }
}
