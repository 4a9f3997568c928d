//! The visualizer on the generic driver: one [`VehicleLog`] per vehicle
//! served, fed on an idle-priority worker thread (the callbacks only copy
//! the samples), all logging to one recording.

use std::convert::Infallible;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::time::Instant;

use auvtwin_node::dispatch::{set_thread_priority, Priority};
use auvtwin_node::{
    DriverSettings, Emit, Hear, HostSettings, Made, NodeError, Sample, Say, Service, Vehicle,
};
use auvtwin_wire::{
    decode_for, status_of, Kind, ModelMsg, Rejections, Role, RpmMsg, StateMsg, Stats, StatusMsg,
    VehicleCore,
};

use crate::blueprint::TimeWindow;
use crate::logger::{VehicleLog, VisualizerInput};
use crate::ranking::SharedRanking;
use crate::service::{LogCounts, VisualizerError, VisualizerReport, VisualizerSettings};

/// Vehicles logged at most; samples of further vehicles are dropped and
/// counted (`dropped_vehicles`).
pub const MAX_VEHICLES: usize = 4096;

/// One vehicle's core: its plots, or nothing past [`MAX_VEHICLES`].
#[derive(Debug)]
pub struct VisualizerCore {
    log: Option<VehicleLog>,
    dropped: u64,
}

impl VehicleCore for VisualizerCore {
    type Input = VisualizerInput;
    type Output = Infallible;

    fn handle_input(&mut self, input: VisualizerInput, _now: Instant) {
        match self.log.as_mut() {
            Some(l) => l.take(input),
            None => self.dropped += 1,
        }
    }

    fn handle_timeout(&mut self, _now: Instant) {}

    fn poll_output(&mut self) -> Option<Infallible> {
        None
    }

    fn poll_timeout(&self) -> Option<Instant> {
        None
    }
}

/// A payload of `kind` for `vehicle` as the plots take it (None: a kind
/// they do not plot).
pub fn decode_input(kind: Kind, vehicle: &str, payload: &[u8]) -> Option<VisualizerInput> {
    let decoded = match kind {
        Kind::State => decode_for::<StateMsg>(payload, vehicle).map(VisualizerInput::State),
        Kind::Rpm => decode_for::<RpmMsg>(payload, vehicle).map(VisualizerInput::Command),
        Kind::Model => {
            decode_for::<ModelMsg>(payload, vehicle).map(|m| VisualizerInput::Model(Box::new(m)))
        }
        Kind::Drift => {
            decode_for::<auvtwin_wire::DriftMsg>(payload, vehicle).map(VisualizerInput::Drift)
        }
        Kind::Health => {
            decode_for::<auvtwin_wire::HealthMsg>(payload, vehicle).map(VisualizerInput::Health)
        }
        _ => return None,
    };
    Some(decoded.unwrap_or_else(|e| VisualizerInput::Rejected(kind, e)))
}

const STATE: u8 = 0;
const RPM: u8 = 1;
const MODEL: u8 = 2;
const DRIFT: u8 = 3;
const HEALTH: u8 = 4;

struct Visualizer {
    rec: rerun::RecordingStream,
    fleet_layout: bool,
    window: TimeWindow,
    /// The layout is sent once the focus vehicle is known.
    layout_sent: AtomicBool,
    made: AtomicUsize,
    dropped_vehicles: AtomicU64,
    /// The fleet's health ranking, fed by every vehicle's log.
    ranking: SharedRanking,
}

impl Service for Visualizer {
    type Core = VisualizerCore;
    type Extra = ();

    fn role(&self) -> Role {
        Role::Visualizer
    }

    fn hears(&self, _vehicle: &str) -> Vec<Hear> {
        vec![
            Hear::worker(STATE, Kind::State),
            Hear::worker(RPM, Kind::Rpm),
            Hear::worker(MODEL, Kind::Model),
            Hear::worker(DRIFT, Kind::Drift),
            Hear::worker(HEALTH, Kind::Health),
        ]
    }

    fn says(&self, _vehicle: &str) -> Vec<Say> {
        Vec::new()
    }

    fn make(&self, vehicle: &str) -> Result<Made<Self>, NodeError> {
        let index = self.made.fetch_add(1, Ordering::AcqRel);
        if index >= MAX_VEHICLES {
            self.dropped_vehicles.fetch_add(1, Ordering::Relaxed);
            return Ok(Made {
                core: VisualizerCore {
                    log: None,
                    dropped: 0,
                },
                extra: (),
                held: None,
            });
        }
        if !self.layout_sent.swap(true, Ordering::AcqRel) {
            let layout = crate::blueprint::blueprint(vehicle, self.fleet_layout, self.window);
            if let Err(e) = layout.send(&self.rec, true) {
                tracing::warn!(error = %e, "sending the layout");
            }
        }
        let log = VehicleLog::new(self.rec.clone(), vehicle, index)
            .map_err(|e| NodeError::Vehicle {
                role: Role::Visualizer,
                vehicle: vehicle.to_string(),
                source: Box::new(e),
            })?
            .with_ranking(self.ranking.clone());
        Ok(Made {
            core: VisualizerCore {
                log: Some(log),
                dropped: 0,
            },
            extra: (),
            held: None,
        })
    }

    fn input(&self, v: &Vehicle<Self>, port: u8, s: Sample<'_>) -> Option<VisualizerInput> {
        let kind = match port {
            STATE => Kind::State,
            RPM => Kind::Rpm,
            MODEL => Kind::Model,
            DRIFT => Kind::Drift,
            HEALTH => Kind::Health,
            _ => return None,
        };
        decode_input(kind, &v.id, s.payload)
    }

    fn output(
        &self,
        _v: &Vehicle<Self>,
        _core: &mut VisualizerCore,
        out: Infallible,
        _since: Instant,
    ) -> Vec<Emit> {
        match out {}
    }

    fn status(&self, core: &VisualizerCore, state: &str, uptime_s: f64) -> StatusMsg {
        let none = Rejections::default();
        let (counts, rejected) = match &core.log {
            Some(l) => (*l.counts(), l.rejections()),
            None => (LogCounts::default(), &none),
        };
        status_of(
            Role::Visualizer,
            state,
            uptime_s,
            &counts,
            rejected,
            &[
                ("dropped_samples", core.dropped as f64),
                // The vehicles this visualizer logs, not only this one.
                (
                    "vehicles",
                    self.made.load(Ordering::Acquire).min(MAX_VEHICLES) as f64,
                ),
            ],
        )
    }

    fn worker_priority(&self) -> Priority {
        Priority::Idle
    }
}

/// A recording opened for the settings: its layout, focus and window.
pub(crate) struct Opened {
    pub rec: rerun::RecordingStream,
    pub fleet_layout: bool,
    pub focus: Option<String>,
    pub window: TimeWindow,
}

/// Validates the settings and opens their recording.
pub(crate) fn open(cfg: &VisualizerSettings) -> Result<Opened, VisualizerError> {
    cfg.validate()?;
    let fleet_layout = cfg.vehicles.list().is_none_or(|l| l.len() > 1);
    let focus = cfg
        .focus
        .clone()
        .or_else(|| cfg.vehicles.first().map(str::to_string));
    let window = match cfg.sinks.is_live() {
        true => TimeWindow::LIVE,
        false => TimeWindow::WholeRun,
    };
    let rec = open_recording(cfg, focus.as_deref(), fleet_layout, window)?;
    Ok(Opened {
        rec,
        fleet_layout,
        focus,
        window,
    })
}

/// Opens the sinks on a thread at idle priority, so that rerun's own
/// threads (batcher, sinks), which inherit it, never take CPU from the loop.
fn open_recording(
    cfg: &VisualizerSettings,
    focus: Option<&str>,
    fleet_layout: bool,
    window: TimeWindow,
) -> Result<rerun::RecordingStream, VisualizerError> {
    let sinks = cfg.sinks.clone();
    let layout = focus.map(|f| crate::blueprint::blueprint(f, fleet_layout, window));
    std::thread::Builder::new()
        .name("auvtwin-visualizer-open".into())
        .spawn(move || {
            set_thread_priority(Priority::Idle);
            sinks.open("auvtwin", layout)
        })
        .map_err(|source| NodeError::Thread {
            name: "auvtwin-visualizer-open".into(),
            source,
        })?
        .join()
        .map_err(|_| VisualizerError::WorkerPanicked)?
}

/// Runs until `shutdown` resolves, then drains what was received, flushes
/// every sink and returns. Nothing is dropped below the worker's queue
/// bound ([`auvtwin_node::driver::MAX_QUEUED_BYTES`]).
pub async fn run(
    cfg: VisualizerSettings,
    session: &zenoh::Session,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<VisualizerReport, VisualizerError> {
    let Opened {
        rec,
        fleet_layout,
        focus,
        window,
    } = open(&cfg)?;
    let svc = Visualizer {
        rec: rec.clone(),
        fleet_layout,
        window,
        layout_sent: AtomicBool::new(focus.is_some()),
        made: AtomicUsize::new(0),
        dropped_vehicles: AtomicU64::new(0),
        ranking: SharedRanking::default(),
    };
    let settings = DriverSettings {
        host: HostSettings::active(cfg.vehicles.clone()),
        status_period: cfg.status_period,
    };
    let outcome = auvtwin_node::driver::run(svc, settings, session, shutdown).await?;
    let mut report = VisualizerReport {
        dropped_vehicles: outcome.service.dropped_vehicles.load(Ordering::Relaxed),
        dropped_samples: outcome.dropped_samples,
        ..VisualizerReport::default()
    };
    let mut first = None;
    for v in &outcome.vehicles {
        let mut core = v.core();
        let Some(log) = core.log.as_mut() else {
            continue;
        };
        log.flush_series()
            .map_err(|e| VisualizerError::Log(Box::new(e)))?;
        report.counts.merge(log.counts());
        report.rejected += log.rejections().total();
        if focus.as_deref() == Some(v.id.as_str()) || (focus.is_none() && first.is_none()) {
            report.speed_samples = log.counts().speed_samples;
            first = Some(v.id.clone());
        }
    }
    report.focus = focus.or(first);
    rec.flush_blocking()
        .map_err(|e| VisualizerError::Log(Box::new(e)))?;
    tracing::info!(states = report.counts.states, "visualizer stopped");
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use auvtwin_wire::{encode, keys};

    #[test]
    fn another_vehicles_state_on_a_key_is_refused_not_logged() {
        let (rec, _storage) = rerun::RecordingStreamBuilder::new("test")
            .memory()
            .expect("an in-memory recording");
        let mut log = VehicleLog::new(rec, "v0", 0).unwrap();
        let mut m = crate::logger::tests::state("r", 1);
        m.vehicle = "v1".into();
        let bytes = encode(&m).unwrap();
        let e = decode_for::<StateMsg>(&bytes, "v0").unwrap_err();
        log.take(VisualizerInput::Rejected(Kind::State, e));
        assert_eq!(log.counts().states, 0);
        assert_eq!(log.rejections().misrouted(), 1);
        assert_eq!(keys::state("v0"), "auv/v0/state");
    }
}
