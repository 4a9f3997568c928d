//! The identifier of one vehicle as a pure state machine: states in, a model
//! to publish out. The policy ([`Identifier`]) pairs and fits; this adds the
//! vehicle's report, its counters and the rule for models seen elsewhere.

use auvtwin_koopman::KoopmanModel;
use auvtwin_wire::{status_msg, Counters, StateMsg};
use serde::Serialize;
use tracing::{debug, info, warn};

use crate::policy::{FitOutcome, IdentConfig, Identifier};

/// A model the identifier published.
#[derive(Debug, Clone, Serialize)]
pub struct Published {
    pub version: u64,
    /// Step of the newest state when it was published.
    pub k: u64,
    pub holdout_rel_rmse: f64,
}

/// What one vehicle's identifier did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct IdentifierReport {
    pub vehicle: String,
    pub samples: u64,
    pub published: Vec<Published>,
    pub rejected_candidates: u64,
    pub failed_fits: u64,
    pub queries_answered: u64,
    pub rejected: u64,
    /// Version of the model the run started from (history or query), if any.
    pub resumed_from: Option<u64>,
    /// Models in the history at start.
    pub history_models: usize,
    /// Models that could not be written to the history.
    pub history_errors: u64,
    /// Twin runs seen (a change of run id is a twin restart: never paired across).
    pub runs_seen: u64,
    /// Models from the history or the wire refused for their dimensions.
    pub models_refused: u64,
}

/// The identifier of one vehicle.
#[derive(Debug)]
pub struct IdentifierCore {
    vehicle: String,
    policy: Identifier,
    freeze_after_first: bool,
    report: IdentifierReport,
    counters: Counters,
}

impl IdentifierCore {
    /// A vehicle's identifier. Its refits are shifted by a phase drawn from
    /// its id, so a fleet's refits (and the model builds they cause
    /// downstream) spread over the refit period instead of falling on one step.
    pub fn new(vehicle: &str, cfg: IdentConfig, freeze_after_first: bool) -> Self {
        let mut policy = Identifier::new(cfg);
        policy.set_refit_phase(auvtwin_domain::vehicle_hash(vehicle));
        IdentifierCore {
            vehicle: vehicle.to_string(),
            policy,
            freeze_after_first,
            report: IdentifierReport {
                vehicle: vehicle.to_string(),
                ..IdentifierReport::default()
            },
            counters: Counters::default(),
        }
    }

    pub fn vehicle(&self) -> &str {
        &self.vehicle
    }

    /// The newest model (published here, resumed, or seen elsewhere).
    pub fn current(&self) -> Option<&KoopmanModel> {
        self.policy.current()
    }

    /// Starts from a model found at start (history or query): numbering
    /// continues after it.
    /// A model of the wrong dimensions is refused (counted, logged): false.
    pub fn resume(&mut self, model: KoopmanModel) -> bool {
        let v = model.version;
        if !self.take(model) {
            return false;
        }
        if self.report.resumed_from.is_none_or(|r| v > r) {
            self.report.resumed_from = Some(v);
        }
        true
    }

    /// Hands a model to the policy; refuses (counts, logs) one it cannot use.
    fn take(&mut self, model: KoopmanModel) -> bool {
        match self.policy.resume_after(model) {
            Ok(()) => true,
            Err(why) => {
                warn!(vehicle = %self.vehicle, error = %why, "model refused");
                self.report.models_refused += 1;
                self.counters.inc("models_refused");
                false
            }
        }
    }

    /// A model seen on the wire (another identifier's, or this one's own):
    /// versions here continue after the highest.
    /// Whether it was taken (newer than the current one, and usable).
    pub fn seen(&mut self, model: KoopmanModel) -> bool {
        if self
            .policy
            .current()
            .is_none_or(|c| model.version > c.version)
        {
            debug!(vehicle = %self.vehicle, version = model.version, "model seen elsewhere");
            self.take(model)
        } else {
            false
        }
    }

    /// The history at start held `n` models.
    pub fn history_found(&mut self, n: usize, unreadable: usize) {
        self.report.history_models = n;
        self.counters.set("history_unreadable", unreadable as f64);
    }

    pub fn history_error(&mut self) {
        self.report.history_errors += 1;
        self.counters.inc("history_errors");
    }

    pub fn query_answered(&mut self) {
        self.report.queries_answered += 1;
    }

    pub fn reject(&mut self, key: &str, err: &auvtwin_wire::DecodeError) {
        self.counters.reject(key, err);
    }

    /// One state: pairs it; when `fit` and a refit is due, fits and gates.
    /// Returns a model to publish. In standby (`fit` false) it only keeps
    /// the data.
    pub fn on_state(&mut self, st: &StateMsg, fit: bool) -> Option<KoopmanModel> {
        let runs = self.policy.runs_seen();
        self.policy.observe(&st.run_id, st.k, st.dt, st.v, st.s);
        if self.policy.runs_seen() != runs {
            info!(vehicle = %self.vehicle, run_id = %st.run_id, "twin run");
        }
        if !fit || (self.freeze_after_first && !self.report.published.is_empty()) {
            return None;
        }
        let (outcome, model) = self.policy.maybe_fit();
        match outcome {
            FitOutcome::Waiting => None,
            FitOutcome::Accepted { candidate, current } => {
                let mut m = model?;
                m.provenance.last_step = Some(st.k);
                info!(vehicle = %self.vehicle, version = m.version, k = st.k, candidate, ?current, "publishing model");
                self.report.published.push(Published {
                    version: m.version,
                    k: st.k,
                    holdout_rel_rmse: candidate,
                });
                Some(m)
            }
            FitOutcome::Rejected { candidate, current } => {
                self.report.rejected_candidates += 1;
                debug!(vehicle = %self.vehicle, candidate, current, "candidate rejected by the gate");
                None
            }
            FitOutcome::Failed(e) => {
                self.report.failed_fits += 1;
                warn!(vehicle = %self.vehicle, error = %e, "fit failed");
                None
            }
        }
    }

    pub fn status(&mut self, state: &str, uptime_s: f64) -> auvtwin_wire::StatusMsg {
        let (samples, models) = (self.policy.samples_seen(), self.report.published.len());
        self.counters.set("samples", samples as f64);
        self.counters.set("models", models as f64);
        status_msg("identifier", state, uptime_s, &self.counters)
    }

    pub fn report(&mut self) -> IdentifierReport {
        self.report.samples = self.policy.samples_seen();
        self.report.runs_seen = self.policy.runs_seen();
        self.report.rejected = self.counters.get("rejected") as u64;
        self.report.clone()
    }
}
