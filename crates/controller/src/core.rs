//! The controller of one vehicle as a sans-IO state machine
//! ([`auvtwin_wire::VehicleCore`]): a state in, a command out; models
//! (already built into an [`Mpc`] off the state path) and references
//! offered between steps; the model-query back-off as its own deadline.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use auvtwin_domain::Reference;
use auvtwin_koopman::KoopmanModel;
use auvtwin_wire::{
    CommandMode, DecodeError, Histogram, Kind, Rejections, RpmMsg, StateMsg, VehicleCore, SCHEMA,
};
use serde::Serialize;
use tracing::{info, warn};

use crate::excite::{Dither, Excitation, ExcitationConfig};
use crate::mpc::{Mpc, Outcome};
use crate::settings::{MpcSettings, SettingsError};

/// A model's sample time may differ from the loop's by at most this,
/// relatively: a model fitted from a bag whose stamps jitter has a grid
/// step of, say, 0.1000063 s for a 0.1 s loop (6.3e-5 off).
pub const DT_TOLERANCE: f64 = 1e-3;

/// A vehicle's fixed place in [0, 1) (FNV-1a of its id, mixed by
/// splitmix64's finaliser so that `auv1` and `auv2` land far apart): the
/// same id, the same place, every run.
fn phase_of(vehicle: &str) -> f64 {
    let mut h = vehicle.bytes().fold(0xcbf2_9ce4_8422_2325_u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    });
    h = (h ^ (h >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h = (h ^ (h >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    h ^= h >> 31;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// When a controller without a model asks for one again: after `first`,
/// then after twice as long each time, up to `max`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QueryBackoff {
    pub first: Duration,
    pub max: Duration,
}

impl Default for QueryBackoff {
    /// 1 s, 2 s, 4 s … up to 30 s: a query for every vehicle's model makes
    /// a router match it against the whole fleet's keys, and once a second
    /// that was most of a 1000-vehicle fleet's state→command tail.
    fn default() -> Self {
        QueryBackoff {
            first: Duration::from_secs(1),
            max: Duration::from_secs(30),
        }
    }
}

/// How one vehicle's controller behaves (one set for the vehicles of a service).
#[derive(Debug, Clone)]
pub struct ControllerSettings {
    pub mpc: MpcSettings,
    pub excitation: ExcitationConfig,
    pub reference: Reference,
    /// Let the MPC see the schedule over its horizon (else hold the current setpoint).
    pub preview: bool,
    /// Ignore models after the first one (for comparisons).
    pub freeze_after_first: bool,
    /// Amplitude (units of s) of a uniform dither added to MPC commands, kept
    /// inside the bounds, so closed-loop data stays informative (0 = off).
    pub dither: f64,
    /// Who sends the commands (the `source` of every command).
    pub source: String,
    /// Ask for a model while there is none (None: never).
    pub model_queries: Option<QueryBackoff>,
}

/// Settings a controller cannot run with, naming the field and its value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControllerSettingsError {
    #[error(transparent)]
    Mpc(#[from] SettingsError),
    #[error("controller setting `dither` = {0}: must be finite and >= 0")]
    Dither(f64),
    #[error("controller setting `reference`: {0}")]
    Reference(#[from] auvtwin_domain::ReferenceError),
    #[error("controller setting `model_queries`: the first wait ({first:?}) must be > 0 and at most the longest ({max:?})")]
    Backoff { first: Duration, max: Duration },
}

impl ControllerSettings {
    /// The paper's MPC on `reference`, no dither, asking for models.
    pub fn new(mpc: MpcSettings, reference: Reference) -> Self {
        ControllerSettings {
            mpc,
            excitation: ExcitationConfig::default(),
            reference,
            preview: false,
            freeze_after_first: false,
            dither: 0.0,
            source: String::new(),
            model_queries: Some(QueryBackoff::default()),
        }
    }

    pub fn validate(&self) -> Result<(), ControllerSettingsError> {
        self.mpc.validate()?;
        self.reference.validate()?;
        if !(self.dither.is_finite() && self.dither >= 0.0) {
            return Err(ControllerSettingsError::Dither(self.dither));
        }
        if let Some(b) = self.model_queries {
            if b.first.is_zero() || b.first > b.max {
                return Err(ControllerSettingsError::Backoff {
                    first: b.first,
                    max: b.max,
                });
            }
        }
        Ok(())
    }
}

/// Why a model offered to the controller was not built or not trusted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// Its signature did not verify (unsigned, another key, another
    /// vehicle's, altered) with a trusted key set.
    Signature,
    /// It could not be built into an MPC (bad dimensions, conditioning).
    Unusable,
    /// Its `not_after` has passed (the identifier's `--model-lifetime`).
    Expired,
    /// Its version could not be written to the floor kept on disk (a
    /// model whose floor is not kept would let a restarted controller take
    /// an older one).
    Floor,
}

/// What a controller core is told.
#[derive(Debug)]
pub enum ControllerInput {
    /// The vehicle's state: answered with a command (when serving).
    State(StateMsg),
    /// An MPC built for a new model, taken at the next state.
    Model(Box<Mpc>),
    /// A new setpoint schedule, used from the next state on.
    Reference(Reference),
    /// A payload of `kind` that did not decode.
    Rejected(Kind, DecodeError),
    /// A model refused before it reached the core.
    Refused(Refusal),
    /// The controller now serves the vehicle (at start, or taking it over
    /// from another): the next state starts a run afresh.
    Activate,
}

/// What a controller core asks its driver to do.
#[derive(Debug, Clone)]
pub enum ControllerOutput {
    /// Send this command.
    Command(RpmMsg),
    /// Ask for the vehicle's latest model.
    AskModel,
}

auvtwin_wire::stats! {
    /// What one vehicle's controller counted.
    pub struct ControllerStats {
        commands,
        mpc_steps,
        /// MPC steps answered without a QP (the unconstrained shortcut, or
        /// the bounds pinning every move so that holding is the only plan),
        /// by the certified active-set path, and by clarabel.
        unconstrained_steps,
        active_set_steps,
        clarabel_steps,
        /// Constrained steps whose active-set answer failed its KKT
        /// certificate (clarabel solved them).
        certificate_failures,
        /// Steps a solver called the QP infeasible (it is feasible by
        /// construction: a numerical verdict), apart from certificate
        /// failures.
        infeasible_steps,
        excite_steps,
        /// Steps that sent the shifted previous plan (the optimiser failed).
        fallbacks,
        /// Commands where the optimiser's answer (shortcut, active set or
        /// clarabel), before the final clamp, broke a bound on s or Δs by
        /// more than 1e-6. The clamp makes every command admissible; this
        /// counts whether the MPC needed it.
        qp_clamped,
        /// Times the limits the twin advertises differed from the
        /// controller's own (the intersection is used).
        limits_narrowed,
        /// Models taken into use.
        models_taken,
        /// Models that could not be built, or whose sample time differs.
        models_rejected,
        /// Models refused for their signature.
        signatures_rejected,
        /// Models not newer than the one held, or not above the floor of
        /// versions a restarted controller keeps (`--model-floor`).
        models_stale,
        /// Models refused because their version could not be written to
        /// the floor file.
        floor_writes_failed,
        /// Models refused because their `not_after` had passed.
        models_expired,
        /// Models ignored after the first one (frozen).
        models_ignored_frozen,
        references,
        restarts_seen,
        /// States older than one already answered (duplicates, reordering).
        stale_states,
        /// Model queries asked while there was no model.
        model_queries,
    }
}

/// What one vehicle's controller did.
#[derive(Debug, Clone, Default, Serialize, serde::Deserialize)]
pub struct ControllerVehicleReport {
    pub vehicle: String,
    #[serde(flatten)]
    pub stats: ControllerStats,
    pub rejected: u64,
    pub misrouted: u64,
    /// (step, version) at each model swap.
    pub model_swaps: Vec<(u64, u64)>,
    /// Step of the first MPC command.
    pub first_mpc_step: Option<u64>,
    /// How far the sample time of the model in use is from the loop's,
    /// relatively (at most [`DT_TOLERANCE`]; 0 for a model of the loop's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_dt_relative: Option<f64>,
    /// Time to compute each command (µs).
    #[serde(skip)]
    pub solve_us: Histogram,
}

/// The controller of one vehicle between steps.
#[derive(Debug)]
pub struct ControllerCore {
    vehicle: String,
    cfg: ControllerSettings,
    mpc: Option<Mpc>,
    /// A model built off the state path, taken at the next state.
    pending: Option<Box<Mpc>>,
    /// No model at or below this version is taken (an earlier run's).
    floor: u64,
    model_dt_relative: Option<f64>,
    excite: Excitation,
    reference: Reference,
    preview: Vec<f64>,
    run_id: String,
    last_k: Option<u64>,
    /// The limits the twin advertised last, and the ones in force (the
    /// controller's own intersected with the twin's).
    twin_limits: Option<auvtwin_domain::Limits>,
    limits: auvtwin_domain::Limits,
    stats: ControllerStats,
    rejected: Rejections,
    model_swaps: Vec<(u64, u64)>,
    first_mpc_step: Option<u64>,
    solve_us: Histogram,
    dither: Dither,
    /// The outcome of the newest MPC step (for the offline loop's hooks).
    last_outcome: Option<Outcome>,
    /// The next model query, and the wait after it.
    next_query: Option<Instant>,
    query_wait: Duration,
    /// Where in each back-off wait this vehicle's query falls, in [0, 1):
    /// a fleet's vehicles, activated together, ask at their own instants
    /// (together, a burst of hundreds of queries stalled the loop's
    /// traffic through the router for seconds).
    query_phase: f64,
    out: VecDeque<ControllerOutput>,
}

impl ControllerCore {
    /// A vehicle's controller with no model yet (it will excite). Its
    /// excitation and dither draw from seeds mixed with the vehicle id.
    pub fn new(vehicle: &str, cfg: ControllerSettings) -> Self {
        use auvtwin_domain::vehicle_seed;
        let excitation = ExcitationConfig {
            seed: vehicle_seed(cfg.excitation.seed, vehicle),
            ..cfg.excitation
        };
        ControllerCore {
            vehicle: vehicle.to_string(),
            mpc: None,
            pending: None,
            floor: 0,
            model_dt_relative: None,
            excite: Excitation::new(excitation),
            reference: cfg.reference.clone(),
            preview: vec![0.0; cfg.mpc.horizon],
            run_id: String::new(),
            last_k: None,
            twin_limits: None,
            limits: cfg.mpc.limits,
            stats: ControllerStats::default(),
            rejected: Rejections::default(),
            model_swaps: Vec::new(),
            first_mpc_step: None,
            solve_us: Histogram::default(),
            dither: Dither::new(
                cfg.dither,
                vehicle_seed(cfg.excitation.seed ^ 0xd17e, vehicle),
            ),
            last_outcome: None,
            next_query: None,
            query_wait: cfg.model_queries.map_or(Duration::ZERO, |b| b.first),
            query_phase: phase_of(vehicle),
            out: VecDeque::new(),
            cfg,
        }
    }

    /// A controller starting from `mpc` (a model given at start, whatever
    /// its version).
    pub fn with_model(vehicle: &str, cfg: ControllerSettings, mpc: Box<Mpc>) -> Self {
        let mut c = ControllerCore::new(vehicle, cfg);
        c.pending = Some(mpc);
        c
    }

    pub fn vehicle(&self) -> &str {
        &self.vehicle
    }

    pub fn stats(&self) -> &ControllerStats {
        &self.stats
    }

    pub fn rejections(&self) -> &Rejections {
        &self.rejected
    }

    /// Version of the newest model held (pending or in use; 0 if none).
    pub fn newest_version(&self) -> u64 {
        self.newest_model().map_or(0, |m| m.version)
    }

    /// The newest model held (pending or in use).
    pub fn newest_model(&self) -> Option<&KoopmanModel> {
        self.pending
            .as_deref()
            .map(Mpc::model)
            .or(self.mpc.as_ref().map(Mpc::model))
    }

    /// Whether a model offered now with `version` would be taken: the
    /// driver asks before it builds one.
    pub fn wants(&self, version: u64) -> bool {
        !(self.cfg.freeze_after_first && (self.mpc.is_some() || self.pending.is_some()))
            && version > self.newest_version().max(self.floor)
    }

    /// Takes no model at or below `floor` from now on: the highest version
    /// an earlier run of this controller took (kept on disk by the driver),
    /// so that a model replayed after a restart cannot roll it back.
    pub fn set_floor(&mut self, floor: u64) {
        self.floor = floor;
    }

    /// The version below which no model is taken.
    pub fn floor(&self) -> u64 {
        self.floor.max(self.newest_version())
    }

    /// The MPC in use, if any.
    pub fn mpc(&self) -> Option<&Mpc> {
        self.mpc.as_ref()
    }

    /// The MPC in use, for the offline loop's benchmark hooks (it records
    /// the QP of a constrained step).
    pub fn mpc_mut(&mut self) -> Option<&mut Mpc> {
        self.mpc.as_mut()
    }

    /// The outcome of the newest MPC step (None: it excited).
    pub fn last_outcome(&self) -> Option<Outcome> {
        self.last_outcome
    }

    /// The limits in force (the controller's own, narrowed by the twin's).
    pub fn limits(&self) -> auvtwin_domain::Limits {
        self.limits
    }

    /// Records how long the newest command took (µs), measured by the
    /// driver around the state's input and its output.
    pub fn record_solve(&mut self, us: f64) {
        self.solve_us.record(us);
    }

    /// The figures so far.
    pub fn report(&self) -> ControllerVehicleReport {
        ControllerVehicleReport {
            vehicle: self.vehicle.clone(),
            stats: self.stats,
            rejected: self.rejected.total(),
            misrouted: self.rejected.misrouted(),
            model_swaps: self.model_swaps.clone(),
            first_mpc_step: self.first_mpc_step,
            model_dt_relative: self.model_dt_relative,
            solve_us: self.solve_us.clone(),
        }
    }

    /// Offers an MPC built for a new model; it is taken at the next state
    /// (between two steps), unless it is not newer than what is held.
    fn offer(&mut self, mpc: Box<Mpc>) {
        let version = mpc.model().version;
        if self.cfg.freeze_after_first && (self.mpc.is_some() || self.pending.is_some()) {
            self.stats.models_ignored_frozen += 1;
        } else if version <= self.newest_version().max(self.floor) {
            self.stats.models_stale += 1;
        } else {
            info!(vehicle = %self.vehicle, version, "model received");
            self.pending = Some(mpc);
            self.next_query = None;
        }
    }

    /// Forgets the twin's run: the next state starts afresh.
    fn forget_run(&mut self) {
        self.run_id.clear();
        self.last_k = None;
        if let Some(m) = self.mpc.as_mut() {
            m.reset();
        }
    }

    /// Swaps in a pending model, between two steps: a model fitted on the
    /// data up to this very state is used from the next one (whether it is
    /// here already depends only on how fast the identifier was).
    fn swap_model(&mut self, st: &StateMsg) {
        let fitted_here = self
            .pending
            .as_deref()
            .is_some_and(|m| m.model().provenance.last_step == Some(st.k));
        let Some(mpc) = self.pending.take_if(|_| !fitted_here) else {
            return;
        };
        let model = mpc.model();
        let off = (model.dt - st.dt).abs() / st.dt;
        if off > DT_TOLERANCE {
            warn!(
                vehicle = %self.vehicle,
                model_dt = model.dt,
                plant_dt = st.dt,
                relative = off,
                tolerance = DT_TOLERANCE,
                "model rejected: its sample time differs from the loop's"
            );
            self.stats.models_rejected += 1;
            return;
        }
        if off > 1e-9 {
            info!(
                vehicle = %self.vehicle,
                model_dt = model.dt,
                plant_dt = st.dt,
                relative = off,
                "model's sample time within the tolerance of the loop's"
            );
        }
        info!(vehicle = %self.vehicle, version = model.version, k = st.k, "model in use");
        self.model_swaps.push((st.k, model.version));
        self.model_dt_relative = Some(off);
        self.stats.models_taken += 1;
        let mut mpc = *mpc;
        mpc.set_limits(self.limits);
        self.mpc = Some(mpc);
    }

    /// One step: a command for `st` (none for a state older than one
    /// already answered).
    fn on_state(&mut self, st: &StateMsg) -> Option<RpmMsg> {
        if st.run_id != self.run_id {
            if !self.run_id.is_empty() {
                info!(vehicle = %self.vehicle, old = %self.run_id, new = %st.run_id, "twin restarted");
                self.stats.restarts_seen += 1;
            }
            self.run_id = st.run_id.clone();
            self.last_k = None;
            if let Some(m) = self.mpc.as_mut() {
                m.reset();
            }
        }
        if self.last_k.is_some_and(|k| st.k <= k) {
            self.stats.stale_states += 1;
            return None;
        }
        // A state missing before this one: no disturbance update across it.
        let gap = self.last_k.is_some_and(|k| k.checked_add(1) != Some(st.k));
        self.last_k = Some(st.k);
        if let Some(tl) = st.limits {
            self.take_twin_limits(tl);
        }
        self.swap_model(st);
        if gap {
            if let Some(m) = self.mpc.as_mut() {
                m.skip_estimate();
            }
        }
        let setpoint = self.reference.at(st.t);
        let (s, mode, version) = match self.mpc.is_some() {
            true => self.mpc_command(st, setpoint),
            false => {
                self.last_outcome = None;
                let s = self.excite.next(&self.limits, st.s);
                (s, CommandMode::Excite, 0)
            }
        };
        self.count(mode, st.k);
        let predicted = match (&self.mpc, mode) {
            (Some(m), CommandMode::Mpc) if m.predicted().iter().all(|p| p.is_finite()) => {
                m.predicted().to_vec()
            }
            _ => Vec::new(),
        };
        Some(RpmMsg {
            schema: SCHEMA,
            vehicle: self.vehicle.clone(),
            run_id: st.run_id.clone(),
            k: st.k,
            s,
            ds: s - st.s,
            solve_us: 0.0,
            model_version: version,
            mode,
            r: (mode != CommandMode::Excite).then_some(setpoint),
            predicted,
            source: self.cfg.source.clone(),
        })
    }

    /// The MPC's command for `st` (with the dither), counted by outcome.
    fn mpc_command(&mut self, st: &StateMsg, setpoint: f64) -> (f64, CommandMode, u64) {
        let limits = self.limits;
        let m = self.mpc.as_mut().expect("an MPC");
        if self.cfg.preview {
            self.reference.preview(st.t, st.dt, &mut self.preview);
        } else {
            self.preview.fill(setpoint);
        }
        let c = m.step(st.v, st.s, &self.preview);
        let r = &mut self.stats;
        if c.clamped && c.outcome != Outcome::Fallback {
            r.qp_clamped += 1;
        }
        match c.outcome {
            Outcome::Unconstrained | Outcome::Pinned => r.unconstrained_steps += 1,
            Outcome::ActiveSet => r.active_set_steps += 1,
            Outcome::Solved => {
                r.clarabel_steps += 1;
                if m.has_active_set() && !c.infeasible {
                    r.certificate_failures += 1;
                }
            }
            Outcome::Fallback => {}
        }
        if c.infeasible {
            r.infeasible_steps += 1;
        }
        self.last_outcome = Some(c.outcome);
        let version = m.model().version;
        if c.outcome == Outcome::Fallback {
            (c.s, CommandMode::Fallback, version)
        } else {
            (
                self.dither.apply(c.s, st.s, &limits),
                CommandMode::Mpc,
                version,
            )
        }
    }

    fn count(&mut self, mode: CommandMode, k: u64) {
        match mode {
            CommandMode::Mpc => {
                if self.first_mpc_step.is_none() {
                    info!(vehicle = %self.vehicle, k, "MPC in control");
                    self.first_mpc_step = Some(k);
                }
                self.stats.mpc_steps += 1;
            }
            CommandMode::Fallback => self.stats.fallbacks += 1,
            CommandMode::Excite => self.stats.excite_steps += 1,
        }
        self.stats.commands += 1;
    }

    /// The limits the twin advertises: the controller's own intersected with
    /// them are used from this step on (logged when they differ).
    fn take_twin_limits(&mut self, tl: auvtwin_domain::Limits) {
        if self.twin_limits == Some(tl) {
            return;
        }
        self.twin_limits = Some(tl);
        let own = self.cfg.mpc.limits;
        let limits = own.intersect(&tl);
        if limits != own {
            warn!(
                vehicle = %self.vehicle,
                own = ?own,
                twin = ?tl,
                used = ?limits,
                "the twin's limits differ from the controller's: using their intersection"
            );
            self.stats.limits_narrowed += 1;
        }
        if limits != self.limits {
            self.limits = limits;
            for m in self.mpc.iter_mut().chain(self.pending.as_deref_mut()) {
                m.set_limits(limits);
            }
        }
    }
}

impl VehicleCore for ControllerCore {
    type Input = ControllerInput;
    type Output = ControllerOutput;

    fn handle_input(&mut self, input: ControllerInput, now: Instant) {
        match input {
            ControllerInput::State(st) => {
                if let Some(cmd) = self.on_state(&st) {
                    self.out.push_back(ControllerOutput::Command(cmd));
                }
            }
            ControllerInput::Model(mpc) => self.offer(mpc),
            ControllerInput::Reference(r) => {
                info!(vehicle = %self.vehicle, "new reference");
                self.reference = r;
                self.stats.references += 1;
            }
            ControllerInput::Rejected(kind, e) => self.rejected.count(&self.vehicle, kind, &e),
            ControllerInput::Refused(Refusal::Signature) => self.stats.signatures_rejected += 1,
            ControllerInput::Refused(Refusal::Unusable) => self.stats.models_rejected += 1,
            ControllerInput::Refused(Refusal::Floor) => self.stats.floor_writes_failed += 1,
            ControllerInput::Refused(Refusal::Expired) => self.stats.models_expired += 1,
            ControllerInput::Activate => {
                self.forget_run();
                if let Some(b) = self.cfg.model_queries {
                    if self.newest_version() == 0 {
                        self.query_wait = b.first;
                        self.next_query = Some(now + b.first.mul_f64(1.0 + self.query_phase));
                    }
                }
            }
        }
    }

    fn handle_timeout(&mut self, now: Instant) {
        let (Some(due), Some(b)) = (self.next_query, self.cfg.model_queries) else {
            return;
        };
        if now < due {
            return;
        }
        if self.newest_version() > 0 {
            self.next_query = None;
            return;
        }
        self.stats.model_queries += 1;
        self.out.push_back(ControllerOutput::AskModel);
        self.query_wait = (self.query_wait * 2).min(b.max);
        self.next_query = Some(now + self.query_wait.mul_f64(0.5 + self.query_phase));
    }

    fn poll_output(&mut self) -> Option<ControllerOutput> {
        self.out.pop_front()
    }

    fn poll_timeout(&self) -> Option<Instant> {
        self.next_query
    }
}
