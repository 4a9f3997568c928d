//! The controller service: every vehicle's [`ControllerCore`] on the
//! generic driver. A state (`auv/{v}/state`) is answered in the callback
//! that delivers it; models and references go to the worker thread, which
//! decodes, checks the signature and builds the MPC off the state path
//! and hands the result to the core, which swaps it in between two steps.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::report::FleetReport;
use auvtwin_controller::{
    ControllerCore, ControllerInput, ControllerOutput, ControllerSettings, ControllerSettingsError,
    ControllerVehicleReport, Mpc, Refusal, SettingsError,
};
use auvtwin_koopman::KoopmanModel;
use auvtwin_node::fleet::{ModelSource, Traffic};
use auvtwin_node::{
    DriverSettings, Emit, Hear, HostSettings, Made, NodeError, Sample, Say, Service, Vehicle,
};
use auvtwin_wire::{
    decode, decode_for, keys, status_of, Histogram, Kind, ModelView, ReferenceMsg, Role, StateMsg,
    StatusMsg, Vehicles,
};
use serde::Serialize;
use tracing::warn;

/// What stops the controller, naming the setting or the Zenoh call.
#[derive(Debug, thiserror::Error)]
pub enum ControllerError {
    #[error(transparent)]
    Node(#[from] NodeError),
    #[error(transparent)]
    Settings(#[from] ControllerSettingsError),
    #[error("controller: {0}")]
    Vehicle(#[from] auvtwin_wire::VehicleError),
    #[error("the model given at start")]
    StartModel(#[source] SettingsError),
    #[error("the model given at start")]
    EncodeStartModel(#[source] auvtwin_wire::EncodeError),
    #[error(transparent)]
    Floor(#[from] FloorError),
}

/// A model floor file that cannot be used.
#[derive(Debug, thiserror::Error)]
#[error("the model floor {file}: {why}")]
pub struct FloorError {
    pub file: String,
    pub why: String,
}

/// What a floor file holds: the highest model version a controller took
/// for the vehicle.
#[derive(Debug, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct FloorFile {
    vehicle: String,
    version: u64,
}

/// `DIR/{vehicle}.floor` (a vehicle id is a safe file name: letters,
/// digits, `_`, `-`).
fn floor_path(dir: &Path, vehicle: &str) -> PathBuf {
    dir.join(format!("{vehicle}.floor"))
}

/// The floor kept for `vehicle` in `dir` (0 if none is kept yet).
pub fn read_floor(dir: &Path, vehicle: &str) -> Result<u64, FloorError> {
    let path = floor_path(dir, vehicle);
    let err = |why: String| FloorError {
        file: path.display().to_string(),
        why,
    };
    let bytes = match std::fs::read(&path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(err(e.to_string())),
    };
    let f: FloorFile = serde_json::from_slice(&bytes).map_err(|e| {
        err(format!(
            "not a floor file ({e}); remove it to start from no floor"
        ))
    })?;
    if f.vehicle != vehicle {
        return Err(err(format!(
            "it is vehicle {:?}'s, not {vehicle:?}'s",
            f.vehicle
        )));
    }
    if f.version > auvtwin_wire::MAX_WIRE_INT {
        return Err(err(format!("version {} exceeds 2^53", f.version)));
    }
    Ok(f.version)
}

/// Keeps `version` as `vehicle`'s floor in `dir` (temporary file, fsync,
/// rename, then the folder synced).
pub fn write_floor(dir: &Path, vehicle: &str, version: u64) -> std::io::Result<()> {
    let bytes = serde_json::to_vec(&FloorFile {
        vehicle: vehicle.to_string(),
        version,
    })
    .map_err(std::io::Error::other)?;
    auvtwin_wire::write_atomically(&floor_path(dir, vehicle), &bytes)
}

/// Settings of the controller service.
#[derive(Debug, Clone)]
pub struct ControllerServiceSettings {
    /// The vehicles served: a list, or every live vehicle (of a prefix).
    pub vehicles: Vehicles,
    /// How each vehicle's controller behaves.
    pub core: ControllerSettings,
    /// A model to start every vehicle from (else: the latest by query, else excitation).
    pub model: Option<KoopmanModel>,
    /// Serve a vehicle only when no active controller does (see
    /// [`auvtwin_node::host`]), after this settle time.
    pub standby: Option<Duration>,
    pub status_period: Duration,
    /// Take only models signed by one of these keys for the vehicle (see
    /// [`auvtwin_node::signing`]).
    pub trust_model_keys: Vec<auvtwin_node::signing::TrustedKey>,
    /// Keep each vehicle's highest model version taken in
    /// `DIR/{vehicle}.floor`: a restarted controller takes no model at or
    /// below it (a router replaying an old signed model cannot roll the
    /// vehicle back). A model whose version cannot be written is refused.
    pub model_floor: Option<PathBuf>,
    /// How a command is put when the link's queue is full: `Block` (never
    /// lost; the default), or `Drop` (a command late by a full queue is
    /// worth nothing to a realtime twin, whose failsafe counts the step).
    /// `Drop` is what a process whose Zenoh runtimes are handed over to rx
    /// needs: there a blocked put holds the very thread that would drain
    /// the queue (see `auvtwin controller --handover`).
    pub command_congestion: zenoh::qos::CongestionControl,
}

/// The default standby settle time: a standby started with the active
/// controller serves nothing it has not seen unserved this long.
pub const DEFAULT_STANDBY_SETTLE: Duration = Duration::from_secs(3);

impl ControllerServiceSettings {
    pub fn new(vehicle: &str, core: ControllerSettings) -> Self {
        Self::fleet(Vehicles::List(vec![vehicle.to_string()]), core)
    }

    pub fn fleet(vehicles: Vehicles, core: ControllerSettings) -> Self {
        ControllerServiceSettings {
            vehicles,
            core,
            model: None,
            standby: None,
            status_period: Duration::from_secs(1),
            trust_model_keys: Vec::new(),
            model_floor: None,
            command_congestion: zenoh::qos::CongestionControl::Block,
        }
    }

    pub fn validate(&self) -> Result<(), ControllerError> {
        self.core.validate()?;
        self.vehicles.check()?;
        if let Some(m) = &self.model {
            Mpc::new(m.clone(), self.core.mpc.clone()).map_err(ControllerError::StartModel)?;
        }
        Ok(())
    }
}

/// Fault injection: with this variable set to N, building the MPC for each
/// model received pauses N ms, off the state path (see
/// [`auvtwin_domain::fault`]).
pub const MODEL_BUILD_PAUSE: &str = "AUVTWIN_FAULT_MODEL_BUILD_PAUSE_MS";

/// What a controller run did: fleet totals and each vehicle's figures.
#[derive(Debug, Clone, Default, Serialize, serde::Deserialize)]
pub struct ControllerReport {
    #[serde(flatten)]
    pub fleet: FleetReport<ControllerVehicleReport>,
    pub model_queries_answered: u64,
    /// Every command's compute time (µs).
    #[serde(skip)]
    pub solve_us: Histogram,
}

impl std::ops::Deref for ControllerReport {
    type Target = FleetReport<ControllerVehicleReport>;
    fn deref(&self) -> &Self::Target {
        &self.fleet
    }
}

impl ControllerReport {
    /// The fleet's totals from each vehicle's report.
    pub fn of(fleet: FleetReport<ControllerVehicleReport>) -> Self {
        let mut solve_us = Histogram::default();
        for r in &fleet.per_vehicle {
            solve_us.merge(&r.solve_us);
        }
        ControllerReport {
            fleet,
            model_queries_answered: 0,
            solve_us,
        }
    }
}

/// Ports: what a sample is, by the subscription it came on.
const STATE: u8 = 0;
const MODEL: u8 = 1;
const REFERENCE: u8 = 2;

/// The controller as a [`Service`] of the generic driver.
struct Controller {
    cfg: ControllerServiceSettings,
    core: ControllerSettings,
    /// The start model's payload, for query replies.
    start_payload: Option<Vec<u8>>,
}

impl Controller {
    /// Decodes, checks and builds a model payload (no lock held meanwhile
    /// but the core's, briefly, to ask whether it wants the version).
    fn model(&self, v: &Vehicle<Self>, payload: &[u8]) -> Option<ControllerInput> {
        // The envelope only: the signature is checked over the model's
        // bytes as received before they are parsed or validated.
        let view = match ModelView::read_for(payload, &v.id) {
            Ok(m) => m,
            Err(e) => return Some(ControllerInput::Rejected(Kind::Model, e)),
        };
        if !self.cfg.trust_model_keys.is_empty() {
            let checked =
                auvtwin_node::signing::verify_any(&self.cfg.trust_model_keys, &v.id, &view);
            if let Err(e) = checked {
                warn!(vehicle = %v.id, error = %e, "model refused");
                return Some(ControllerInput::Refused(Refusal::Signature));
            }
        }
        if view.expired(auvtwin_domain::unix_secs()) {
            warn!(vehicle = %v.id, not_after = view.not_after, "model refused: its life has ended");
            return Some(ControllerInput::Refused(Refusal::Expired));
        }
        let msg = match view.decode() {
            Ok(m) => m,
            Err(e) => return Some(ControllerInput::Rejected(Kind::Model, e)),
        };
        let version = msg.model.version;
        if !v.core().wants(version) {
            return None;
        }
        // Fault injection: a slow build (no lock is held here).
        auvtwin_domain::fault::pause(MODEL_BUILD_PAUSE);
        match Mpc::new(msg.model, self.core.mpc.clone()) {
            Ok(mpc) => {
                if let Some(dir) = &self.cfg.model_floor {
                    if let Err(e) = write_floor(dir, &v.id, version) {
                        warn!(vehicle = %v.id, version, dir = %dir.display(), error = %e,
                            "model refused: its version could not be kept as the floor");
                        return Some(ControllerInput::Refused(Refusal::Floor));
                    }
                }
                v.hold(payload.to_vec());
                Some(ControllerInput::Model(Box::new(mpc)))
            }
            Err(e) => {
                warn!(vehicle = %v.id, version, error = %e, "model rejected");
                Some(ControllerInput::Refused(Refusal::Unusable))
            }
        }
    }
}

impl Service for Controller {
    type Core = ControllerCore;
    type Extra = ();

    fn role(&self) -> Role {
        Role::Controller
    }

    fn hears(&self, _vehicle: &str) -> Vec<Hear> {
        vec![
            Hear::inline(STATE, Kind::State).answering(),
            Hear::worker(MODEL, Kind::Model),
            Hear::worker(REFERENCE, Kind::Reference),
        ]
    }

    fn says(&self, vehicle: &str) -> Vec<Say> {
        vec![Say::json(
            keys::rpm(vehicle),
            Traffic::Loop,
            self.cfg.command_congestion,
        )]
    }

    fn make(&self, vehicle: &str) -> Result<Made<Self>, NodeError> {
        let core = match &self.cfg.model {
            Some(m) => {
                let mpc =
                    Mpc::new(m.clone(), self.core.mpc.clone()).map_err(|e| NodeError::Vehicle {
                        role: Role::Controller,
                        vehicle: vehicle.to_string(),
                        source: Box::new(e),
                    })?;
                ControllerCore::with_model(vehicle, self.core.clone(), Box::new(mpc))
            }
            None => ControllerCore::new(vehicle, self.core.clone()),
        };
        let mut core = core;
        if let Some(dir) = &self.cfg.model_floor {
            core.set_floor(read_floor(dir, vehicle).map_err(|e| NodeError::Vehicle {
                role: Role::Controller,
                vehicle: vehicle.to_string(),
                source: Box::new(e),
            })?);
        }
        Ok(Made {
            core,
            extra: (),
            held: self.start_payload.clone(),
        })
    }

    fn input(&self, v: &Vehicle<Self>, port: u8, s: Sample<'_>) -> Option<ControllerInput> {
        Some(match port {
            STATE => match decode_for::<StateMsg>(s.payload, &v.id) {
                Ok(st) => ControllerInput::State(st),
                Err(e) => ControllerInput::Rejected(Kind::State, e),
            },
            MODEL => return self.model(v, s.payload),
            REFERENCE => match decode::<ReferenceMsg>(s.payload) {
                // decode checked the schedule (Reference::check).
                Ok(m) => ControllerInput::Reference(m.into()),
                Err(e) => ControllerInput::Rejected(Kind::Reference, e),
            },
            _ => return None,
        })
    }

    fn output(
        &self,
        v: &Vehicle<Self>,
        core: &mut ControllerCore,
        out: ControllerOutput,
        since: Instant,
    ) -> Vec<Emit> {
        match out {
            ControllerOutput::Command(mut m) => {
                let us = since.elapsed().as_secs_f64() * 1e6;
                m.solve_us = us;
                core.record_solve(us);
                // Not sent, the twin's failsafe takes over.
                Emit::encoded(0, &v.id, &m).into_iter().collect()
            }
            ControllerOutput::AskModel => vec![Emit::AskModel],
        }
    }

    fn activate(&self) -> Option<ControllerInput> {
        Some(ControllerInput::Activate)
    }

    fn status(&self, core: &ControllerCore, state: &str, uptime_s: f64) -> StatusMsg {
        status_of(
            Role::Controller,
            state,
            uptime_s,
            core.stats(),
            core.rejections(),
            &[("model_version", core.newest_version() as f64)],
        )
    }

    fn models(&self) -> Option<ModelSource> {
        Some(ModelSource::Held)
    }

    fn model_reply_port(&self) -> Option<u8> {
        Some(MODEL)
    }

    fn asks_at_join(&self) -> bool {
        self.core.model_queries.is_some() && self.cfg.model.is_none()
    }

    fn has_model(&self, core: &ControllerCore) -> bool {
        core.newest_version() > 0
    }
}

/// Runs the controller until `shutdown` resolves.
pub async fn run(
    cfg: ControllerServiceSettings,
    session: &zenoh::Session,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<ControllerReport, ControllerError> {
    cfg.validate()?;
    if let Some(dir) = &cfg.model_floor {
        std::fs::create_dir_all(dir).map_err(|e| FloorError {
            file: dir.display().to_string(),
            why: format!("cannot make the folder: {e}"),
        })?;
    }
    let mut core = cfg.core.clone();
    core.source = session.zid().to_string();
    if cfg.model.is_some() {
        core.model_queries = None;
    }
    let start_payload = match &cfg.model {
        Some(m) => Some(
            auvtwin_wire::encode_model("", m, None, |_| None)
                .map_err(ControllerError::EncodeStartModel)?,
        ),
        None => None,
    };
    let settings = DriverSettings {
        host: HostSettings::new(cfg.vehicles.clone(), cfg.standby),
        status_period: cfg.status_period,
    };
    let svc = Controller {
        cfg,
        core,
        start_payload,
    };
    let outcome = auvtwin_node::driver::run(svc, settings, session, shutdown).await?;
    let per_vehicle = outcome.vehicles.iter().map(|v| v.core().report()).collect();
    Ok(ControllerReport {
        model_queries_answered: outcome.queries_answered,
        ..ControllerReport::of(FleetReport::of_run(per_vehicle, &outcome))
    })
}
