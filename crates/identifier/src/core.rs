//! The identifier of one vehicle as a sans-IO state machine
//! ([`auvtwin_wire::VehicleCore`]): states in, models to publish out. The
//! policy ([`Identifier`]) pairs and fits; this adds the vehicle's
//! counters, serving or standing by, and the rule for models found at
//! start or seen elsewhere.

use std::collections::VecDeque;
use std::time::Instant;

use auvtwin_domain::Vehicle;
use auvtwin_koopman::KoopmanModel;
use auvtwin_wire::{
    DecodeError, DriftMsg, HealthMsg, Kind, Rejections, StateMsg, VehicleCore, SCHEMA,
};
use serde::Serialize;
use tracing::{debug, info, warn};

use crate::drift::{Detector, ScaleSource};
use crate::health::HealthFit;
use crate::policy::{FitOutcome, Gate, IdentSettings, Identifier};

/// A change the detector saw, as the report keeps it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct AlarmRecord {
    /// Step and time of the alarm.
    pub k: u64,
    pub t: f64,
    /// The estimated change point, and its time.
    pub change_k: u64,
    pub change_t: f64,
    /// The model that no longer fitted.
    pub model_version: u64,
}

/// A model the identifier published.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct Published {
    pub version: u64,
    /// Step of the newest state when it was published.
    pub k: u64,
    pub holdout_rel_rmse: f64,
}

/// What an identifier core is told.
#[derive(Debug, Clone)]
pub enum IdentifierInput {
    /// The vehicle's state: paired, and fitted on when a refit is due
    /// (only while serving; a standby keeps the data).
    State(StateMsg),
    /// A model found at start (the history, a held model): numbering
    /// continues after it and it is the current model.
    Resume(KoopmanModel),
    /// A model seen on the wire (another identifier's, or this one's own).
    /// One more than [`MAX_VERSION_JUMP`] versions past this identifier's
    /// numbering is refused once it has a model: an outside put cannot drag
    /// the numbering towards the end of the range.
    Seen(KoopmanModel),
    /// A model (at start or on the wire) that this identifier did not sign:
    /// never taken, followed or re-served.
    Untrusted { why: String },
    /// A payload of `kind` that did not decode.
    Rejected(Kind, DecodeError),
    /// The identifier now serves the vehicle (at start or taking it over).
    Activate,
}

/// How far past its own numbering a model seen on the wire may be for the
/// identifier to follow it (once it has a model): a standby or a second
/// identifier of the vehicle stays within it, an outside put of version
/// 900 001 does not.
pub const MAX_VERSION_JUMP: u64 = 1000;

/// What an identifier core asks its driver to do.
#[derive(Debug, Clone)]
pub enum IdentifierOutput {
    /// Record and publish this model.
    Publish(KoopmanModel),
    /// Publish the change detector's state (`auv/{v}/drift`).
    Drift(DriftMsg),
    /// Publish the health fit (`auv/{v}/health`).
    Health(HealthMsg),
}

auvtwin_wire::stats! {
    /// What one vehicle's identifier counted.
    pub struct IdentifierStats {
        /// Samples paired from consecutive states.
        samples,
        /// Models published.
        models,
        /// Candidates the held-out gate refused.
        rejected_candidates,
        failed_fits,
        /// Replies to model queries.
        queries_answered,
        /// Models in the history at start, and files there that did not read.
        history_models,
        history_unreadable,
        /// Models that could not be written to the history.
        history_errors,
        /// Twin runs seen (a change of run id is a twin restart: never paired across).
        runs_seen,
        /// Models from the history or the wire refused for their dimensions.
        models_refused,
        /// Models refused because this identifier did not sign them
        /// (signing on: unsigned, another key, a bad signature).
        models_untrusted,
        /// Models seen on the wire more than [`MAX_VERSION_JUMP`] versions
        /// past this identifier's numbering, not followed.
        version_jumps_refused,
        /// Changes the detector saw (the model in use stopped fitting).
        drift_alarms,
        /// Models published that were fitted after a detected change.
        models_after_change,
    }
}

/// What one vehicle's identifier did.
#[derive(Debug, Clone, Default, Serialize, serde::Deserialize)]
pub struct IdentifierVehicleReport {
    pub vehicle: String,
    #[serde(flatten)]
    pub stats: IdentifierStats,
    pub rejected: u64,
    pub misrouted: u64,
    pub published: Vec<Published>,
    /// Version of the model the run started from (history or query), if any.
    pub resumed_from: Option<u64>,
    /// The newest model (published or resumed from), for callers in-process.
    #[serde(skip)]
    pub model: Option<KoopmanModel>,
    /// Every change the detector saw.
    pub alarms: Vec<AlarmRecord>,
    /// The newest health fit (None: no nominal plant, or too little data).
    pub health: Option<HealthMsg>,
}

/// The identifier of one vehicle.
#[derive(Debug)]
pub struct IdentifierCore {
    vehicle: String,
    policy: Identifier,
    freeze_after_first: bool,
    /// Fitting and publishing (false: standby, another identifier serves).
    active: bool,
    stats: IdentifierStats,
    rejected: Rejections,
    published: Vec<Published>,
    resumed_from: Option<u64>,
    /// The last gate decision's figures.
    last_gate: Option<Gate>,
    detector: Option<Detector>,
    health: Option<HealthFit>,
    health_window: f64,
    /// Vehicle time of the last drift and health publications.
    drift_sent: Option<f64>,
    health_sent: Option<f64>,
    last_health: Option<HealthMsg>,
    last_drift: Option<DriftMsg>,
    alarms: Vec<AlarmRecord>,
    out: VecDeque<IdentifierOutput>,
}

/// Seconds of the vehicle's clock between drift publications while no
/// alarm is on, and between health publications.
pub const WATCH_PERIOD_S: f64 = 1.0;

impl IdentifierCore {
    /// A vehicle's identifier, standing by until [`IdentifierInput::Activate`].
    /// Its refits are shifted by a phase drawn from its id, so a fleet's
    /// refits (and the model builds they cause downstream) spread over the
    /// refit period instead of falling on one step.
    pub fn new(vehicle: &str, cfg: IdentSettings) -> Self {
        let freeze_after_first = cfg.freeze_after_first;
        let detector = cfg.drift.enabled.then(|| Detector::new(cfg.drift.clone()));
        let health_window = cfg.drift.health_window;
        let mut policy = Identifier::new(cfg);
        policy.set_refit_phase(auvtwin_domain::vehicle_hash(vehicle));
        IdentifierCore {
            vehicle: vehicle.to_string(),
            policy,
            freeze_after_first,
            active: false,
            stats: IdentifierStats::default(),
            rejected: Rejections::default(),
            published: Vec::new(),
            resumed_from: None,
            last_gate: None,
            detector,
            health: None,
            health_window,
            drift_sent: None,
            health_sent: None,
            last_health: None,
            last_drift: None,
            alarms: Vec::new(),
            out: VecDeque::new(),
        }
    }

    /// Fit the vehicle's physics back against this nominal plant (its
    /// health, as ratios); without one, no health is published.
    pub fn set_nominal(&mut self, nominal: Vehicle) {
        if self.detector.is_some() {
            self.health = Some(HealthFit::new(nominal, self.health_window));
        }
    }

    /// The newest drift message (None before a model is watched).
    pub fn drift(&self) -> Option<&DriftMsg> {
        self.last_drift.as_ref()
    }

    /// The newest health fit.
    pub fn health(&self) -> Option<&HealthMsg> {
        self.last_health.as_ref()
    }

    pub fn vehicle(&self) -> &str {
        &self.vehicle
    }

    /// The newest model (published here, resumed, or seen elsewhere).
    pub fn current(&self) -> Option<&KoopmanModel> {
        self.policy.current()
    }

    pub fn is_active(&self) -> bool {
        self.active
    }

    pub fn stats(&self) -> IdentifierStats {
        IdentifierStats {
            samples: self.policy.samples_seen(),
            runs_seen: self.policy.runs_seen(),
            ..self.stats
        }
    }

    /// The figures of the last gate decision (None before the first fit).
    pub fn last_gate(&self) -> Option<Gate> {
        self.last_gate
    }

    pub fn rejections(&self) -> &Rejections {
        &self.rejected
    }

    /// The history at start held `models` models and `unreadable` files
    /// that did not read.
    pub fn history_found(&mut self, models: usize, unreadable: usize) {
        self.stats.history_models = models as u64;
        self.stats.history_unreadable = unreadable as u64;
    }

    /// A published model could not be written to the history.
    pub fn history_error(&mut self) {
        self.stats.history_errors += 1;
    }

    /// A model query was answered with this vehicle's model.
    pub fn query_answered(&mut self) {
        self.stats.queries_answered += 1;
    }

    pub fn report(&self) -> IdentifierVehicleReport {
        IdentifierVehicleReport {
            vehicle: self.vehicle.clone(),
            stats: self.stats(),
            rejected: self.rejected.total(),
            misrouted: self.rejected.misrouted(),
            published: self.published.clone(),
            resumed_from: self.resumed_from,
            model: self.policy.current().cloned(),
            alarms: self.alarms.clone(),
            health: self.last_health.clone(),
        }
    }

    /// Hands a model to the policy; refuses (counts, logs) one it cannot use.
    fn take(&mut self, model: KoopmanModel) -> bool {
        match self.policy.resume_after(model) {
            Ok(()) => true,
            Err(why) => {
                warn!(vehicle = %self.vehicle, error = %why, "model refused");
                self.stats.models_refused += 1;
                false
            }
        }
    }

    /// Feeds the newest sample to the detector and the health fit, acts
    /// on an alarm, and queues their messages when due.
    fn watch(&mut self, st: &StateMsg, formed: bool) {
        let Some(det) = &mut self.detector else {
            return;
        };
        if let Some(m) = self.policy.current() {
            if det.version() != Some(m.version) {
                if det.alarm().is_some() {
                    info!(vehicle = %self.vehicle, version = m.version, k = st.k, "drift alarm over: a new model in use");
                }
                det.watch(m);
                if det.scale_source() == Some(ScaleSource::Estimated) {
                    info!(vehicle = %self.vehicle, version = m.version,
                        "the model carries no held-out residual scale: measuring one on its first steps");
                }
            }
        }
        let paired = self.policy.last_paired().filter(|_| formed);
        if let Some(p) = paired {
            if let Some(a) = det.observe(p.k, p.v, p.s, p.v_next, p.continues) {
                let change_t = st.t - (st.k.saturating_sub(a.change_k)) as f64 * st.dt;
                info!(vehicle = %self.vehicle, k = a.k, t = st.t, change_k = a.change_k, change_t,
                    model_version = a.model_version, statistic = det.statistic(),
                    "drift alarm: the model in use no longer fits the vehicle; refitting on the data since the change");
                self.stats.drift_alarms += 1;
                self.alarms.push(AlarmRecord {
                    k: a.k,
                    t: st.t,
                    change_k: a.change_k,
                    change_t,
                    model_version: a.model_version,
                });
                self.policy.restart_at(a.change_k);
                if let Some(h) = &mut self.health {
                    h.restart_at(a.change_k);
                }
            }
            if let Some(h) = &mut self.health {
                h.observe(p.k, st.dt, p.v, p.s, p.v_next, p.continues);
            }
        }
        if let Some(version) = det.version() {
            let alarm = det.alarm();
            let due = alarm.is_some() && formed
                || self
                    .drift_sent
                    .is_none_or(|t0| st.t - t0 >= WATCH_PERIOD_S || st.t < t0);
            if due {
                let msg = DriftMsg {
                    schema: SCHEMA,
                    vehicle: self.vehicle.clone(),
                    k: st.k,
                    t: st.t,
                    statistic: det.statistic(),
                    threshold: det.threshold(),
                    alarm: alarm.is_some(),
                    change_k: alarm.map(|a| a.change_k),
                    model_version: version,
                    scale: det
                        .scale_source()
                        .unwrap_or(ScaleSource::Estimated)
                        .as_str()
                        .into(),
                };
                debug!(vehicle = %self.vehicle, k = st.k, statistic = msg.statistic,
                    threshold = msg.threshold, armed = det.armed(), scale = %msg.scale, "drift");
                self.drift_sent = Some(st.t);
                self.last_drift = Some(msg.clone());
                if self.active {
                    self.out.push_back(IdentifierOutput::Drift(msg));
                }
            }
        }
        let health_due = self
            .health_sent
            .is_none_or(|t0| st.t - t0 >= WATCH_PERIOD_S || st.t < t0);
        if let (Some(h), true) = (&self.health, health_due) {
            if let Some(msg) = h.estimate(&self.vehicle, st.k, st.t) {
                debug!(vehicle = %self.vehicle, k = st.k, health = %msg, "health");
                self.health_sent = Some(st.t);
                self.last_health = Some(msg.clone());
                if self.active {
                    self.out.push_back(IdentifierOutput::Health(msg));
                }
            }
        }
    }

    fn on_state(&mut self, st: &StateMsg) {
        let runs = self.policy.runs_seen();
        let formed = self.policy.observe(&st.run_id, st.k, st.dt, st.v, st.s);
        if self.policy.runs_seen() != runs {
            info!(vehicle = %self.vehicle, run_id = %st.run_id, "twin run");
        }
        self.watch(st, formed);
        if !self.active || (self.freeze_after_first && !self.published.is_empty()) {
            return;
        }
        let (outcome, model) = self.policy.maybe_fit();
        match outcome {
            FitOutcome::Waiting => {}
            FitOutcome::Accepted(gate) => {
                self.last_gate = Some(gate);
                let Some(mut m) = model else { return };
                m.provenance.last_step = Some(st.k);
                if m.provenance.source.contains("after a detected change") {
                    self.stats.models_after_change += 1;
                }
                info!(vehicle = %self.vehicle, version = m.version, k = st.k, candidate = gate.candidate,
                    reference = ?gate.reference, persistence = gate.persistence, windows = gate.windows,
                    residual_scale = ?m.provenance.residual_scale, "publishing model");
                self.published.push(Published {
                    version: m.version,
                    k: st.k,
                    holdout_rel_rmse: gate.candidate,
                });
                self.stats.models += 1;
                self.out.push_back(IdentifierOutput::Publish(m));
            }
            FitOutcome::Rejected(gate) => {
                self.last_gate = Some(gate);
                self.stats.rejected_candidates += 1;
                debug!(vehicle = %self.vehicle, k = st.k, candidate = gate.candidate,
                    reference = ?gate.reference, persistence = gate.persistence, windows = gate.windows,
                    "candidate rejected by the gate");
            }
            FitOutcome::Failed(e) => {
                self.stats.failed_fits += 1;
                warn!(vehicle = %self.vehicle, error = %e, "fit failed");
            }
        }
    }
}

impl VehicleCore for IdentifierCore {
    type Input = IdentifierInput;
    type Output = IdentifierOutput;

    fn handle_input(&mut self, input: IdentifierInput, _now: Instant) {
        match input {
            IdentifierInput::State(st) => self.on_state(&st),
            IdentifierInput::Resume(model) => {
                let v = model.version;
                if self.take(model) {
                    info!(vehicle = %self.vehicle, version = v, "continuing after an existing model");
                    if self.resumed_from.is_none_or(|r| v > r) {
                        self.resumed_from = Some(v);
                    }
                }
            }
            IdentifierInput::Seen(model) => {
                if let Some(current) = self.policy.current() {
                    if model.version <= current.version {
                        return;
                    }
                    let next = self.policy.next_version();
                    if model.version > next.saturating_add(MAX_VERSION_JUMP) {
                        self.stats.version_jumps_refused += 1;
                        warn!(vehicle = %self.vehicle, version = model.version, next,
                            "model seen with a version jump past {MAX_VERSION_JUMP}: not followed");
                        return;
                    }
                }
                debug!(vehicle = %self.vehicle, version = model.version, "model seen elsewhere");
                self.take(model);
            }
            IdentifierInput::Untrusted { why } => {
                self.stats.models_untrusted += 1;
                warn!(vehicle = %self.vehicle, why, "model refused: not signed by this identifier");
            }
            IdentifierInput::Rejected(kind, e) => self.rejected.count(&self.vehicle, kind, &e),
            IdentifierInput::Activate => self.active = true,
        }
    }

    fn handle_timeout(&mut self, _now: Instant) {}

    fn poll_output(&mut self) -> Option<IdentifierOutput> {
        self.out.pop_front()
    }

    fn poll_timeout(&self) -> Option<Instant> {
        None
    }
}
