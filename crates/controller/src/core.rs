//! The controller of one vehicle as a pure state machine: a state in, a
//! command out; models (already built into an [`Mpc`]) and references offered
//! between steps. No Zenoh, no tokio.

use auvtwin_koopman::KoopmanModel;
use auvtwin_wire::{status_msg, CommandMode, Counters, RpmMsg, StateMsg, SCHEMA};
use serde::Serialize;
use tracing::{info, warn};

use crate::excite::{Dither, Excitation, ExcitationConfig};
use crate::mpc::{Mpc, Outcome};
use crate::settings::MpcSettings;
use auvtwin_domain::Reference;

/// How one vehicle's controller behaves (shared by the vehicles of a service).
#[derive(Debug, Clone)]
pub struct CoreConfig {
    pub settings: MpcSettings,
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
}

/// What one vehicle's controller did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ControllerReport {
    pub vehicle: String,
    pub commands: u64,
    pub mpc_steps: u64,
    /// MPC steps answered without a QP (the unconstrained shortcut, or the
    /// bounds pinning every move so that holding is the only plan), by the
    /// certified active-set path, and by clarabel.
    pub unconstrained_steps: u64,
    pub active_set_steps: u64,
    pub clarabel_steps: u64,
    /// Constrained steps whose active-set answer failed its KKT certificate
    /// (clarabel solved them).
    pub certificate_failures: u64,
    pub excite_steps: u64,
    /// Steps that sent the shifted previous plan (the optimiser failed).
    pub fallbacks: u64,
    /// Commands where the optimiser's answer (shortcut, active set or
    /// clarabel), before the final clamp, broke a bound on s or Δs by more
    /// than 1e-6. The clamp makes every command admissible; this counts
    /// whether the MPC needed it.
    pub qp_clamped: u64,
    /// Times the limits the twin advertises differed from the controller's
    /// own (the intersection is used).
    pub limits_narrowed: u64,
    /// (step, version) at each model swap.
    pub model_swaps: Vec<(u64, u64)>,
    /// Step of the first MPC command.
    pub first_mpc_step: Option<u64>,
    pub models_rejected: u64,
    /// Models refused for their signature (unsigned, another key, another
    /// vehicle's, altered) with `--trust-model-key`.
    pub signatures_rejected: u64,
    pub rejected: u64,
    pub restarts_seen: u64,
    /// States older than one already answered (duplicates, reordering).
    pub stale_states: u64,
    /// Time to compute each command (µs).
    #[serde(skip)]
    pub solve_us: auvtwin_wire::Histogram,
}

/// The controller of one vehicle between steps.
#[derive(Debug)]
pub struct ControllerCore {
    vehicle: String,
    cfg: CoreConfig,
    mpc: Option<Mpc>,
    /// A model built off the state path, taken at the next state.
    pending: Option<Box<Mpc>>,
    excite: Excitation,
    reference: Reference,
    preview: Vec<f64>,
    run_id: String,
    last_k: Option<u64>,
    /// The limits the twin advertised last, and the ones in force (the
    /// controller's own intersected with the twin's).
    twin_limits: Option<auvtwin_domain::Limits>,
    limits: auvtwin_domain::Limits,
    report: ControllerReport,
    counters: Counters,
    dither: Dither,
}

impl ControllerCore {
    /// A vehicle's controller with no model yet (it will excite). Its
    /// excitation and dither draw from seeds mixed with the vehicle id.
    pub fn new(vehicle: &str, cfg: CoreConfig) -> Self {
        use auvtwin_domain::vehicle_seed;
        let excitation = ExcitationConfig {
            seed: vehicle_seed(cfg.excitation.seed, vehicle),
            ..cfg.excitation
        };
        ControllerCore {
            vehicle: vehicle.to_string(),
            mpc: None,
            pending: None,
            excite: Excitation::new(excitation),
            reference: cfg.reference.clone(),
            preview: vec![0.0; cfg.settings.horizon],
            run_id: String::new(),
            last_k: None,
            twin_limits: None,
            limits: cfg.settings.limits,
            report: ControllerReport {
                vehicle: vehicle.to_string(),
                ..ControllerReport::default()
            },
            counters: Counters::default(),
            dither: Dither::new(
                cfg.dither,
                vehicle_seed(cfg.excitation.seed ^ 0xd17e, vehicle),
            ),
            cfg,
        }
    }

    pub fn vehicle(&self) -> &str {
        &self.vehicle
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

    /// Whether a model offered now with `version` would be taken.
    pub fn wants(&self, version: u64) -> bool {
        !(self.cfg.freeze_after_first && (self.mpc.is_some() || self.pending.is_some()))
            && version > self.newest_version()
    }

    /// Offers an MPC built for a new model; it is taken at the next state
    /// (between two steps), unless it is not newer than what is held.
    pub fn offer(&mut self, mpc: Box<Mpc>) -> bool {
        let version = mpc.model().version;
        if self.cfg.freeze_after_first && (self.mpc.is_some() || self.pending.is_some()) {
            self.counters.inc("models_ignored_frozen");
            false
        } else if version <= self.newest_version() {
            self.counters.inc("models_stale");
            false
        } else {
            self.pending = Some(mpc);
            true
        }
    }

    /// Starts from this model (given at start, whatever its version).
    pub fn start_with(&mut self, mpc: Box<Mpc>) {
        self.pending = Some(mpc);
    }

    /// A model that could not be built or checked.
    pub fn model_rejected(&mut self) {
        self.report.models_rejected += 1;
    }

    /// A model refused for its signature.
    pub fn signature_rejected(&mut self) {
        self.report.signatures_rejected += 1;
    }

    /// A payload that did not decode.
    pub fn reject(&mut self, key: &str, err: &auvtwin_wire::DecodeError) {
        self.counters.reject(key, err);
    }

    /// A new setpoint schedule, used from the next state on.
    pub fn set_reference(&mut self, r: Reference) {
        self.reference = r;
        self.counters.inc("references");
    }

    /// Forgets the twin's run: the next state starts afresh (a takeover).
    pub fn forget_run(&mut self) {
        self.run_id.clear();
        self.last_k = None;
        if let Some(m) = self.mpc.as_mut() {
            m.reset();
        }
    }

    /// Records how long a command took (µs), measured by the driver.
    pub fn record_solve(&mut self, us: f64, msg: &mut RpmMsg) {
        msg.solve_us = us;
        self.report.solve_us.record(us);
    }

    /// One step: swaps in a pending model, then commands. None for a state
    /// older than one already answered.
    pub fn on_state(&mut self, st: &StateMsg) -> Option<RpmMsg> {
        if st.run_id != self.run_id {
            if !self.run_id.is_empty() {
                info!(vehicle = %self.vehicle, old = %self.run_id, new = %st.run_id, "twin restarted");
                self.report.restarts_seen += 1;
            }
            self.run_id = st.run_id.clone();
            self.last_k = None;
            if let Some(m) = self.mpc.as_mut() {
                m.reset();
            }
        }
        if self.last_k.is_some_and(|k| st.k <= k) {
            self.report.stale_states += 1;
            self.counters.inc("stale_states");
            return None;
        }
        // A state missing before this one: no disturbance update across it.
        let gap = self.last_k.is_some_and(|k| k.checked_add(1) != Some(st.k));
        self.last_k = Some(st.k);
        if let Some(tl) = st.limits {
            self.take_twin_limits(tl);
        }
        // Swap models only here, between two steps; a model fitted on the
        // data up to this very state is used from the next one (whether it
        // is here already depends only on how fast the identifier was).
        let fitted_here = self
            .pending
            .as_deref()
            .is_some_and(|m| m.model().provenance.last_step == Some(st.k));
        if let Some(mpc) = self.pending.take_if(|_| !fitted_here) {
            let model = mpc.model();
            if (model.dt - st.dt).abs() > 1e-9 * st.dt {
                warn!(
                    vehicle = %self.vehicle,
                    model_dt = model.dt,
                    plant_dt = st.dt,
                    "model rejected: sample time differs"
                );
                self.report.models_rejected += 1;
            } else {
                info!(vehicle = %self.vehicle, version = model.version, k = st.k, "model in use");
                self.report.model_swaps.push((st.k, model.version));
                let mut mpc = *mpc;
                mpc.set_limits(self.limits);
                self.mpc = Some(mpc);
            }
        }
        if gap {
            if let Some(m) = self.mpc.as_mut() {
                m.skip_estimate();
            }
        }
        let limits = self.limits;
        let setpoint = self.reference.at(st.t);
        let (s, mode, version) = match self.mpc.as_mut() {
            Some(m) => {
                if self.cfg.preview {
                    self.reference.preview(st.t, st.dt, &mut self.preview);
                } else {
                    self.preview.fill(setpoint);
                }
                let c = m.step(st.v, st.s, &self.preview);
                let r = &mut self.report;
                if c.clamped && c.outcome != Outcome::Fallback {
                    r.qp_clamped += 1;
                }
                match c.outcome {
                    Outcome::Unconstrained | Outcome::Pinned => r.unconstrained_steps += 1,
                    Outcome::ActiveSet => r.active_set_steps += 1,
                    Outcome::Solved => {
                        r.clarabel_steps += 1;
                        if m.has_active_set() {
                            r.certificate_failures += 1;
                        }
                    }
                    Outcome::Fallback => {}
                }
                let mode = if c.outcome == Outcome::Fallback {
                    CommandMode::Fallback
                } else {
                    CommandMode::Mpc
                };
                let s = if mode == CommandMode::Mpc {
                    self.dither.apply(c.s, st.s, &limits)
                } else {
                    c.s
                };
                (s, mode, m.model().version)
            }
            None => (self.excite.next(&limits, st.s), CommandMode::Excite, 0),
        };
        let r = &mut self.report;
        match mode {
            CommandMode::Mpc => {
                if r.first_mpc_step.is_none() {
                    info!(vehicle = %self.vehicle, k = st.k, "MPC in control");
                }
                r.mpc_steps += 1;
                r.first_mpc_step.get_or_insert(st.k);
            }
            CommandMode::Fallback => r.fallbacks += 1,
            CommandMode::Excite => r.excite_steps += 1,
        }
        r.commands += 1;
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

    /// The limits the twin advertises: the controller's own intersected with
    /// them are used from this step on (logged when they differ).
    fn take_twin_limits(&mut self, tl: auvtwin_domain::Limits) {
        if self.twin_limits == Some(tl) {
            return;
        }
        self.twin_limits = Some(tl);
        let own = self.cfg.settings.limits;
        let limits = own.intersect(&tl);
        if limits != own {
            warn!(
                vehicle = %self.vehicle,
                own = ?own,
                twin = ?tl,
                used = ?limits,
                "the twin's limits differ from the controller's: using their intersection"
            );
            self.report.limits_narrowed += 1;
            self.counters.inc("limits_narrowed");
        }
        if limits != self.limits {
            self.limits = limits;
            for m in self.mpc.iter_mut().chain(self.pending.as_deref_mut()) {
                m.set_limits(limits);
            }
        }
    }

    /// The MPC in use, if any.
    pub fn mpc(&self) -> Option<&Mpc> {
        self.mpc.as_ref()
    }

    /// The limits in force (the controller's own, narrowed by the twin's).
    pub fn limits(&self) -> auvtwin_domain::Limits {
        self.limits
    }

    /// The status message of this vehicle's controller.
    pub fn status(&mut self, state: &str, uptime_s: f64) -> auvtwin_wire::StatusMsg {
        let (n, ver) = (self.report.commands, self.newest_version());
        self.counters.set("commands", n as f64);
        self.counters.set("model_version", ver as f64);
        self.counters.set(
            "signatures_rejected",
            self.report.signatures_rejected as f64,
        );
        let r = &self.report;
        let (qc, fb) = (r.qp_clamped, r.fallbacks);
        self.counters.set("qp_clamped", qc as f64);
        self.counters.set("fallbacks", fb as f64);
        let (a, c, f) = (r.active_set_steps, r.clarabel_steps, r.certificate_failures);
        self.counters.set("active_set_steps", a as f64);
        self.counters.set("clarabel_steps", c as f64);
        self.counters.set("certificate_failures", f as f64);
        status_msg("controller", state, uptime_s, &self.counters)
    }

    /// The figures so far.
    pub fn report(&mut self) -> ControllerReport {
        self.report.rejected = self.counters.get("rejected") as u64;
        self.report.clone()
    }
}
