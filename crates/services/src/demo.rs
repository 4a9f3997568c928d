//! The demo: every service of one mission in one process. In lockstep the
//! cores run in the offline loop ([`auvtwin_sim::mission`]); in realtime the
//! services run on Zenoh sessions, as they would apart. Either way the
//! visualizer plots the same messages and the report comes from the same
//! per-vehicle reports ([`auvtwin_sim::figures`]).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64};
use std::sync::Arc;
use std::time::{Duration, Instant};

use auvtwin_bag::Recorder;
use auvtwin_node::shutdown_pair;
use auvtwin_sim::figures::{figures, DemoReport};
use auvtwin_sim::MissionSettings;
use auvtwin_twin::Clock;
use auvtwin_visualizer::{
    OfflineVisualizer, Sinks, VisualizerError, VisualizerReport, VisualizerSettings,
};
use auvtwin_wire::{Role, Vehicles};
use tracing::info;

use crate::controller::{ControllerError, ControllerReport, ControllerServiceSettings};
use crate::identifier::{IdentifierError, IdentifierReport, IdentifierServiceSettings};
use crate::mission::{schema_for, MissionError};
use crate::report::FleetReport;
use crate::twin::{TwinError, TwinReport, TwinSettings};

/// What the demo runs.
#[derive(Debug, Clone)]
pub struct DemoSettings {
    pub mission: MissionSettings,
    pub clock: Clock,
    /// Where the visualizer sends the recording (empty: no visualizer).
    pub sinks: Sinks,
    /// Record every message to this MCAP file.
    pub mcap: Option<PathBuf>,
    /// Scenario name, for the report.
    pub scenario: Option<String>,
    /// Counts every vehicle's steps as they run (a progress bar reads it).
    pub progress: Option<Arc<AtomicU64>>,
    /// Set: the lockstep demo stops before its next step, finishing its
    /// recordings with what ran ([`DemoRun::stopped_at`]).
    pub stop: Option<Arc<AtomicBool>>,
}

/// A demo that could not run, naming the service.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    #[error("the mission")]
    Mission(#[from] auvtwin_sim::MissionError),
    #[error("the twin")]
    Twin(#[from] TwinError),
    #[error("the controller")]
    Controller(#[from] ControllerError),
    #[error("the identifier")]
    Identifier(#[from] IdentifierError),
    #[error("the visualizer")]
    Visualizer(#[from] VisualizerError),
    #[error("the MCAP recording")]
    Record(#[from] auvtwin_bag::RecordError),
    #[error("the MCAP recording")]
    Recording(#[from] MissionError),
}

/// Everything a demo run produced.
#[derive(Debug)]
pub struct DemoRun {
    /// The step at which [`DemoSettings::stop`] stopped the run.
    pub stopped_at: Option<u64>,
    pub report: DemoReport,
    pub twin: TwinReport,
    pub controller: ControllerReport,
    pub identifier: IdentifierReport,
    pub visualizer: Option<VisualizerReport>,
}

impl DemoSettings {
    fn visualizer(&self) -> VisualizerSettings {
        VisualizerSettings::new(
            Vehicles::List(self.mission.vehicles.clone()),
            self.sinks.clone(),
        )
    }

    /// The run's report from the services' or the cores' reports.
    fn finish(
        &self,
        wall_s: f64,
        twin: TwinReport,
        controller: ControllerReport,
        identifier: IdentifierReport,
        visualizer: Option<VisualizerReport>,
    ) -> DemoRun {
        let mut report = figures(
            &self.mission,
            self.scenario.clone(),
            &twin.per_vehicle,
            &controller.per_vehicle,
            &identifier.per_vehicle,
            wall_s,
        );
        report.recording = self.sinks.save.as_ref().map(|p| p.display().to_string());
        report.visualized_speed_samples = visualizer.as_ref().map(|v| v.speed_samples);
        DemoRun {
            stopped_at: None,
            report,
            twin,
            controller,
            identifier,
            visualizer,
        }
    }
}

/// Runs the demo in lockstep in this thread: the offline loop, with the
/// visualizer and the MCAP recording fed each message.
pub fn offline(cfg: &DemoSettings) -> Result<DemoRun, DemoError> {
    let viz = match cfg.sinks.is_empty() {
        true => None,
        false => Some(OfflineVisualizer::open(&cfg.visualizer())?),
    };
    let mut mcap = cfg
        .mcap
        .as_deref()
        .map(|p| Recorder::create(p, schema_for))
        .transpose()?;
    let mut failed = None;
    let mut observe = |key: &str, payload: &[u8]| {
        if let Some(v) = &viz {
            v.push(key, payload);
        }
        if let Some(r) = mcap.as_mut().filter(|_| failed.is_none()) {
            if let Err(e) = r.write(key, payload, auvtwin_domain::unix_ns()) {
                failed = Some(e);
            }
        }
    };
    let observer: Option<auvtwin_sim::mission::Observer<'_>> =
        match viz.is_some() || cfg.mcap.is_some() {
            true => Some(&mut observe),
            false => None,
        };
    info!(
        vehicles = cfg.mission.vehicles.len(),
        clock = "lockstep",
        "mission started"
    );
    let watch = auvtwin_sim::mission::Watch {
        progress: cfg.progress.as_deref(),
        stop: cfg.stop.as_deref(),
    };
    let run = auvtwin_sim::mission::run(&cfg.mission, observer, watch)?;
    if let Some(e) = failed {
        return Err(e.into());
    }
    let visualizer = viz.map(OfflineVisualizer::finish).transpose()?;
    let summary = mcap.map(Recorder::finish).transpose()?;
    let twin = TwinReport::of(
        cfg.mission.run_id.clone(),
        run.wall_s,
        cfg.mission.plant.dt,
        run.twin,
    );
    let mut out = cfg.finish(
        run.wall_s,
        twin,
        ControllerReport::of(FleetReport::of(run.controller)),
        IdentifierReport::of(run.identifier),
        visualizer,
    );
    out.stopped_at = run.stopped_at;
    if let Some(s) = summary {
        out.report.mcap = Some(s.file);
        out.report.mcap_messages = Some(s.messages);
    }
    Ok(out)
}

/// Runs the demo's services on `sessions` (`[twin, identifier,
/// controller]`; the visualizer and the recording on the first), with the
/// mission's clock, until the twin is done.
pub async fn on_sessions(
    cfg: &DemoSettings,
    sessions: [&zenoh::Session; 3],
) -> Result<DemoRun, DemoError> {
    let [twin_s, ident_s, ctl_s] = sessions;
    let m = &cfg.mission;
    let (trigger, shutdown) = shutdown_pair();
    let vehicles = Vehicles::List(m.vehicles.clone());
    let mut ctl = ControllerServiceSettings::fleet(vehicles.clone(), m.controller());
    ctl.core.model_queries = Some(Default::default());
    let ident = IdentifierServiceSettings::fleet(vehicles.clone(), m.ident.clone());
    let mut twin = TwinSettings::fleet(m.plant.clone(), m.vehicles.clone());
    twin.spread = m.spread;
    twin.clock = cfg.clock;
    twin.steps = Some(m.steps());
    twin.run_id = Some(m.run_id.clone());
    if !cfg.sinks.is_empty() {
        twin.wait_for.push(Role::Visualizer);
    }
    let recording = match &cfg.mcap {
        Some(p) => Some(crate::mission::start_recording(twin_s, p, &vehicles).await?),
        None => None,
    };
    let started = Instant::now();
    let ident_task = crate::identifier::run(ident, ident_s, shutdown.clone().wait());
    let ctl_task = crate::controller::run(ctl, ctl_s, shutdown.clone().wait());
    let viz_task = async {
        match cfg.sinks.is_empty() {
            true => None,
            false => Some(
                auvtwin_visualizer::run(cfg.visualizer(), twin_s, shutdown.clone().wait()).await,
            ),
        }
    };
    let twin_task = async {
        let r = crate::twin::run(twin, twin_s, shutdown.clone().wait()).await;
        // Let the last command and model settle, then stop the others.
        tokio::time::sleep(Duration::from_millis(50)).await;
        trigger.fire();
        r
    };
    let (twin_r, ident_r, ctl_r, viz_r) = tokio::join!(twin_task, ident_task, ctl_task, viz_task);
    let wall_s = started.elapsed().as_secs_f64();
    let (twin_r, ident_r, ctl_r) = (twin_r?, ident_r?, ctl_r?);
    let viz_r = viz_r.transpose()?;
    let summary = match recording {
        Some(r) => Some(r.finish().await?),
        None => None,
    };
    let mut out = cfg.finish(wall_s, twin_r, ctl_r, ident_r, viz_r);
    out.report.steps_per_s = out.twin.totals.steps as f64 / out.twin.wall_s.max(1e-9);
    if let Some(s) = summary {
        out.report.mcap = Some(s.file);
        out.report.mcap_messages = Some(s.messages);
    }
    Ok(out)
}

/// The in-process session: a peer on loopback only, multicast scouting off.
pub async fn loopback_session() -> Result<zenoh::Session, auvtwin_node::NodeError> {
    auvtwin_node::ZenohArgs::loopback(vec!["tcp/127.0.0.1:0".into()], vec![])
        .open()
        .await
}
