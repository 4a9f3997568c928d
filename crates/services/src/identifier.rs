//! The identifier service: every vehicle's [`IdentifierCore`] on the
//! generic driver. States and models go to its worker thread (the
//! callbacks only copy them), which pairs, fits, writes the history and
//! publishes, so nothing of it is on the loop's path.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::report::FleetReport;
use auvtwin_identifier::{
    HistoryError, IdentSettings, IdentSettingsError, IdentifierCore, IdentifierInput,
    IdentifierOutput, IdentifierVehicleReport, ModelHistory,
};
use auvtwin_koopman::KoopmanModel;
use auvtwin_node::fleet::{ModelSource, Traffic};
use auvtwin_node::{
    DriverSettings, Emit, Hear, HostSettings, Made, NodeError, Sample, Say, Service, Vehicle,
};
use auvtwin_wire::{
    decode_for, keys, status_of, Kind, ModelView, Role, StateMsg, StatusMsg, VehicleCore, Vehicles,
};
use tracing::{info, warn};
use zenoh::qos::CongestionControl;

/// What stops the identifier, naming the setting, the history or the Zenoh call.
#[derive(Debug, thiserror::Error)]
pub enum IdentifierError {
    #[error(transparent)]
    Node(#[from] NodeError),
    #[error(transparent)]
    Settings(#[from] IdentSettingsError),
    #[error(transparent)]
    History(#[from] HistoryError),
    #[error("identifier: {0}")]
    Vehicle(#[from] auvtwin_wire::VehicleError),
    #[error(transparent)]
    Signing(#[from] auvtwin_node::signing::SigningError),
    #[error("encoding {vehicle}'s model")]
    Encode {
        vehicle: String,
        #[source]
        source: auvtwin_wire::EncodeError,
    },
}

/// Settings of the identifier service.
#[derive(Debug, Clone)]
pub struct IdentifierServiceSettings {
    /// The vehicles served: a list, or every live vehicle (of a prefix).
    pub vehicles: Vehicles,
    pub ident: IdentSettings,
    /// Ask for the latest model at start, to continue its version numbers.
    pub query_model: bool,
    pub status_period: Duration,
    /// Keep every published model in `DIR/{vehicle}/` and start from the newest.
    pub history: Option<PathBuf>,
    /// Publish for no vehicle while another identifier serves it (keep its
    /// data warm), after this settle time; take over when it leaves.
    pub standby: Option<Duration>,
    /// Sign every model payload with this Ed25519 key (see
    /// [`auvtwin_node::signing`]).
    pub sign_key: Option<Arc<auvtwin_node::signing::SigningKey>>,
    /// Every model's life (wall clock, from its publication): its payload
    /// carries `not_after`, in the signed bytes.
    pub model_lifetime: Option<Duration>,
    /// The vehicles' nominal plant, which the health fit gives ratios to
    /// (None: no health is published).
    pub nominal: Option<auvtwin_domain::Vehicle>,
}

impl IdentifierServiceSettings {
    pub fn new(vehicle: &str, ident: IdentSettings) -> Self {
        Self::fleet(Vehicles::List(vec![vehicle.to_string()]), ident)
    }

    pub fn fleet(vehicles: Vehicles, ident: IdentSettings) -> Self {
        IdentifierServiceSettings {
            vehicles,
            ident,
            query_model: true,
            status_period: Duration::from_secs(1),
            history: None,
            sign_key: None,
            model_lifetime: None,
            standby: None,
            nominal: None,
        }
    }

    pub fn validate(&self) -> Result<(), IdentifierError> {
        self.ident.validate()?;
        self.vehicles.check()?;
        Ok(())
    }
}

/// What an identifier run did: fleet totals and each vehicle's figures.
pub type IdentifierReport = FleetReport<IdentifierVehicleReport>;

/// Ports: live models on the vehicle's key, and replies at start.
const STATE: u8 = 0;
const MODEL: u8 = 1;
const HELD: u8 = 2;

/// The identifier as a [`Service`] of the generic driver.
struct Identifier {
    cfg: IdentifierServiceSettings,
}

impl Identifier {
    /// A model's wire payload for `vehicle`, signed when the identifier has a key.
    fn payload(&self, vehicle: &str, model: KoopmanModel) -> Result<Vec<u8>, IdentifierError> {
        let not_after = self
            .cfg
            .model_lifetime
            .map(|l| auvtwin_domain::unix_secs() + l.as_secs());
        auvtwin_node::signing::signed_payload(
            self.cfg.sign_key.as_deref(),
            vehicle,
            &model,
            not_after,
        )
        .map_err(|source| IdentifierError::Encode {
            vehicle: vehicle.to_string(),
            source,
        })
    }

    fn make_vehicle(&self, vehicle: &str) -> Result<Made<Self>, IdentifierError> {
        let mut core = IdentifierCore::new(vehicle, self.cfg.ident.clone());
        if let Some(nominal) = self.cfg.nominal {
            core.set_nominal(nominal);
        }
        let mut held = None;
        let history = match &self.cfg.history {
            Some(dir) => {
                let h = ModelHistory::open(dir.join(vehicle))?;
                let scan = h.scan()?;
                core.history_found(scan.models, scan.unreadable.len());
                if let Some(m) = scan.newest {
                    let bytes = self.payload(vehicle, m.clone())?;
                    let version = m.version;
                    core.handle_input(IdentifierInput::Resume(m), Instant::now());
                    if core.current().is_some_and(|c| c.version == version) {
                        info!(vehicle = %vehicle, version, dir = %h.dir().display(), "starting from the model history");
                        held = Some(bytes);
                    }
                }
                Some(h)
            }
            None => None,
        };
        Ok(Made {
            core,
            extra: history,
            held,
        })
    }
}

impl Service for Identifier {
    type Core = IdentifierCore;
    type Extra = Option<ModelHistory>;

    fn role(&self) -> Role {
        Role::Identifier
    }

    fn hears(&self, _vehicle: &str) -> Vec<Hear> {
        vec![
            Hear::worker(STATE, Kind::State),
            Hear::worker(MODEL, Kind::Model),
        ]
    }

    fn says(&self, vehicle: &str) -> Vec<Say> {
        vec![
            Say::json(
                keys::model(vehicle),
                Traffic::Model,
                CongestionControl::Block,
            ),
            Say::json(
                keys::drift(vehicle),
                Traffic::Status,
                CongestionControl::Drop,
            ),
            Say::json(
                keys::health(vehicle),
                Traffic::Status,
                CongestionControl::Drop,
            ),
        ]
    }

    fn make(&self, vehicle: &str) -> Result<Made<Self>, NodeError> {
        self.make_vehicle(vehicle).map_err(|e| NodeError::Vehicle {
            role: Role::Identifier,
            vehicle: vehicle.to_string(),
            source: Box::new(e),
        })
    }

    fn input(&self, v: &Vehicle<Self>, port: u8, s: Sample<'_>) -> Option<IdentifierInput> {
        Some(match port {
            STATE => match decode_for::<StateMsg>(s.payload, &v.id) {
                Ok(st) => IdentifierInput::State(st),
                Err(e) => IdentifierInput::Rejected(Kind::State, e),
            },
            MODEL | HELD => {
                let view = match ModelView::read_for(s.payload, &v.id) {
                    Ok(view) => view,
                    Err(e) => return Some(IdentifierInput::Rejected(Kind::Model, e)),
                };
                // Signing on: only what this identifier signed is taken,
                // followed or re-served, its signature checked over the
                // bytes received before they are parsed.
                if let Some(key) = &self.cfg.sign_key {
                    let own = key.verifying_key();
                    if let Err(e) = auvtwin_node::signing::verify(&own, &v.id, &view) {
                        return Some(IdentifierInput::Untrusted { why: e.to_string() });
                    }
                }
                let m = match view.decode() {
                    Ok(m) => m,
                    Err(e) => return Some(IdentifierInput::Rejected(Kind::Model, e)),
                };
                if port == HELD {
                    let taken = v
                        .core()
                        .current()
                        .is_none_or(|c| m.model.version > c.version);
                    // Re-served only if it is this identifier's own
                    // signed payload (unsigned: nothing proves it is).
                    if taken && self.cfg.sign_key.is_some() {
                        v.hold(s.payload.to_vec());
                    }
                    IdentifierInput::Resume(m.model)
                } else {
                    IdentifierInput::Seen(m.model)
                }
            }
            _ => return None,
        })
    }

    fn output(
        &self,
        v: &Vehicle<Self>,
        core: &mut IdentifierCore,
        out: IdentifierOutput,
        since: Instant,
    ) -> Vec<Emit> {
        let mut m = match out {
            IdentifierOutput::Publish(m) => m,
            IdentifierOutput::Drift(msg) => {
                return Emit::encoded(1, &v.id, &msg).into_iter().collect()
            }
            IdentifierOutput::Health(msg) => {
                return Emit::encoded(2, &v.id, &msg).into_iter().collect()
            }
        };
        m.provenance.fit_ms = since.elapsed().as_secs_f64() * 1e3;
        if let Some(h) = &v.extra {
            // A model that is not on disk is not published: a restarted
            // identifier would number its next one the same.
            if let Err(e) = h.record(&m) {
                core.history_error();
                warn!(vehicle = %v.id, version = m.version, error = %auvtwin_node::chain(&e), "model not published: the history write failed");
                return Vec::new();
            }
        }
        match self.payload(&v.id, m) {
            Ok(bytes) => vec![Emit::Hold(bytes.clone()), Emit::put(0, bytes)],
            Err(e) => {
                warn!(vehicle = %v.id, error = %auvtwin_node::chain(&e), "model not published");
                Vec::new()
            }
        }
    }

    fn activate(&self) -> Option<IdentifierInput> {
        Some(IdentifierInput::Activate)
    }

    fn status(&self, core: &IdentifierCore, state: &str, uptime_s: f64) -> StatusMsg {
        let mut extra = vec![(
            "model_version",
            core.current().map_or(0.0, |m| m.version as f64),
        )];
        // The last gate decision's figures (finite ones: a status carries
        // no NaN).
        if let Some(g) = core.last_gate() {
            let figures = [
                ("gate_candidate", Some(g.candidate)),
                ("gate_reference", g.reference),
                ("gate_persistence", Some(g.persistence)),
                ("gate_windows", Some(g.windows as f64)),
            ];
            extra.extend(
                figures
                    .into_iter()
                    .filter_map(|(k, v)| v.filter(|v| v.is_finite()).map(|v| (k, v))),
            );
        }
        // The change detector and the health fit (the status table lists them).
        if let Some(d) = core.drift() {
            extra.push(("drift_alarm", if d.alarm { 1.0 } else { 0.0 }));
            extra.push(("drift_statistic", d.statistic));
            extra.push(("drift_threshold", d.threshold));
        }
        if let Some(h) = core.health() {
            extra.push(("drag_ratio", h.drag_ratio));
            extra.push(("thrust_ratio", h.thrust_ratio));
            extra.push(("mass_ratio", h.mass_ratio));
        }
        status_of(
            Role::Identifier,
            state,
            uptime_s,
            &core.stats(),
            core.rejections(),
            &extra,
        )
    }

    fn models(&self) -> Option<ModelSource> {
        Some(ModelSource::Identifier)
    }

    fn model_reply_port(&self) -> Option<u8> {
        Some(HELD)
    }

    fn asks_at_join(&self) -> bool {
        self.cfg.query_model
    }

    fn has_model(&self, core: &IdentifierCore) -> bool {
        core.current().is_some()
    }
}

/// Runs the identifier until `shutdown` resolves.
pub async fn run(
    cfg: IdentifierServiceSettings,
    session: &zenoh::Session,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<IdentifierReport, IdentifierError> {
    cfg.validate()?;
    let settings = DriverSettings {
        host: HostSettings::new(cfg.vehicles.clone(), cfg.standby),
        status_period: cfg.status_period,
    };
    let outcome =
        auvtwin_node::driver::run(Identifier { cfg }, settings, session, shutdown).await?;
    let per_vehicle = outcome
        .vehicles
        .iter()
        .map(|v| {
            let mut r = v.core().report();
            r.stats.queries_answered = v.queries_answered();
            r
        })
        .collect();
    let report = IdentifierReport::of_run(per_vehicle, &outcome);
    info!(
        samples = report.totals.samples,
        models = report.totals.models,
        "identifier stopped"
    );
    Ok(report)
}
