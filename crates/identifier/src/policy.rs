//! The identification policy, pure: pairing, held-out data, fitting, the gate.

use std::collections::VecDeque;

use auvtwin_koopman::{
    multistep_rel_rmse, GramAccumulator, InputMap, KoopmanModel, Lifting, ResidualScale, ScaleSums,
    Window,
};

use crate::drift::DriftSettings;
use serde::{Deserialize, Serialize};

/// How the identifier fits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IdentSettings {
    pub input_map: InputMap,
    /// Gaussian RBFs K (N = 1 + K).
    pub rbf: usize,
    pub sigma: f64,
    /// Seed of the RBF centres.
    pub seed: u64,
    /// Tikhonov weight.
    pub alpha: f64,
    /// Samples in the fit before the first model.
    pub first_fit: u64,
    /// New samples between refits.
    pub refit_every: u64,
    /// Newest samples held out of the fit to validate candidates.
    pub holdout: usize,
    /// Steps of each multi-step validation window.
    pub val_horizon: usize,
    /// Exponential forgetting per sample (1 = none).
    pub forgetting: f64,
    /// Sliding window of about this many samples (None: all, or as weighted
    /// by `forgetting`). Kept as ⌊window / refit_every⌋ whole blocks of
    /// `refit_every` samples plus the block being filled, so a fit holds
    /// between that many blocks' worth and `refit_every − 1` samples more,
    /// and the window moves in whole blocks.
    #[serde(default)]
    pub window: Option<u64>,
    /// A candidate replaces the current model only if its held-out error is
    /// below (1 − margin) times the current model's.
    pub margin: f64,
    /// Publish only the first model (for comparisons).
    #[serde(default)]
    pub freeze_after_first: bool,
    /// The change detector and the health fit.
    #[serde(default)]
    pub drift: DriftSettings,
}

impl Default for IdentSettings {
    fn default() -> Self {
        IdentSettings {
            input_map: InputMap::Identity,
            rbf: 4,
            sigma: 1.0,
            seed: 1,
            alpha: 1e-6,
            first_fit: 1000,
            refit_every: 500,
            holdout: 300,
            val_horizon: 100,
            forgetting: 1.0,
            window: None,
            margin: 0.05,
            freeze_after_first: false,
            drift: DriftSettings::default(),
        }
    }
}

impl IdentSettings {
    /// Rejects settings the policy cannot run with, naming the field and
    /// its value.
    pub fn validate(&self) -> Result<(), IdentSettingsError> {
        let bad = |field: &'static str, value: String, why: String| {
            Err(IdentSettingsError::Invalid { field, value, why })
        };
        if self.rbf + 1 > auvtwin_koopman::MAX_LIFTED_DIM {
            return bad(
                "rbf",
                self.rbf.to_string(),
                format!("at most {}", auvtwin_koopman::MAX_LIFTED_DIM - 1),
            );
        }
        if !(self.sigma.is_finite() && self.sigma > 0.0) {
            return bad("sigma", self.sigma.to_string(), "must be > 0".into());
        }
        if !(self.alpha.is_finite() && self.alpha >= 0.0) {
            return bad("alpha", self.alpha.to_string(), "must be >= 0".into());
        }
        if !(self.forgetting.is_finite() && self.forgetting > 0.0 && self.forgetting <= 1.0) {
            return bad(
                "forgetting",
                self.forgetting.to_string(),
                "must be in (0, 1]".into(),
            );
        }
        if !(self.margin.is_finite() && (0.0..1.0).contains(&self.margin)) {
            return bad(
                "margin",
                self.margin.to_string(),
                "must be in [0, 1)".into(),
            );
        }
        if self.val_horizon == 0 || self.holdout < self.val_horizon {
            return bad(
                "holdout",
                self.holdout.to_string(),
                format!(
                    "must hold at least one validation window (val_horizon = {})",
                    self.val_horizon
                ),
            );
        }
        if self.refit_every == 0 {
            return bad("refit_every", "0".into(), "must be >= 1".into());
        }
        if let Some((field, value, why)) = self.drift.invalid() {
            return bad(field, value, why.into());
        }
        if let Some(w) = self.window {
            if w < self.refit_every || w < self.first_fit {
                return bad(
                    "window",
                    w.to_string(),
                    format!(
                        "must hold at least refit_every ({}) and first_fit ({}) samples",
                        self.refit_every, self.first_fit
                    ),
                );
            }
            if self.forgetting < 1.0 {
                return bad(
                    "window",
                    w.to_string(),
                    format!(
                        "use either a window or forgetting (= {}), not both",
                        self.forgetting
                    ),
                );
            }
        }
        Ok(())
    }
}

/// Settings the identification policy cannot run with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IdentSettingsError {
    #[error("identifier setting `{field}` = {value}: {why}")]
    Invalid {
        field: &'static str,
        value: String,
        why: String,
    },
}

/// A model the policy cannot continue from.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ResumeError {
    #[error("model version {version} has state dimension {state} and {inputs} inputs; the speed loop's are 1 and 1")]
    Dimensions {
        version: u64,
        state: usize,
        inputs: usize,
    },
}

/// One sample: speed, the propeller speed over the step, the next speed, and
/// whether it continues the previous sample without a gap.
#[derive(Debug, Clone, Copy)]
struct Sample {
    /// Step of `v_next`.
    k: u64,
    v: f64,
    s: f64,
    v_next: f64,
    continues: bool,
}

/// The first model is accepted only if its held-out multi-step relative
/// RMSE is finite, at most this, and below the persistence predictor's by
/// the margin; otherwise the controller keeps exciting.
pub const FIRST_MODEL_MAX_REL_RMSE: f64 = 0.5;

/// The figures a gate decision rests on: held-out multi-step relative RMSEs
/// over the same windows.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Gate {
    /// The candidate's.
    pub candidate: f64,
    /// The model it is compared with: the model in use, or, when the model
    /// in use cannot be scored (its error is not finite), the newest model
    /// that could (None: there is none, the first-model rule applies).
    pub reference: Option<f64>,
    /// The persistence predictor's (v_{k+j} = v_k over each window): doing
    /// nothing. A candidate must beat it.
    pub persistence: f64,
    /// Windows scored (they tolerate missing states: see
    /// [`Identifier::holdout_windows`]).
    pub windows: usize,
}

impl Gate {
    /// Whether the candidate replaces the reference: finite, below the
    /// persistence predictor, and below the reference by `margin` (the
    /// first model: below persistence by the margin and at most
    /// [`FIRST_MODEL_MAX_REL_RMSE`]).
    pub fn accepts(&self, margin: f64) -> bool {
        let c = self.candidate;
        if !(c.is_finite() && self.persistence.is_finite()) {
            return false;
        }
        match self.reference {
            Some(r) => c < (1.0 - margin) * r && c < self.persistence,
            None => c <= FIRST_MODEL_MAX_REL_RMSE && c < (1.0 - margin) * self.persistence,
        }
    }
}

impl Gate {
    /// The gate right after a detected change: the model in use is known
    /// not to fit, so a candidate that beats it by the margin (and is at
    /// most [`FIRST_MODEL_MAX_REL_RMSE`]) replaces it even where doing
    /// nothing scores better on the short held-out window (a steady speed
    /// after the change: the persistence predictor's best case). The
    /// usual gate decides every refit after it.
    pub fn accepts_after_change(&self, margin: f64) -> bool {
        let c = self.candidate;
        c.is_finite()
            && c <= FIRST_MODEL_MAX_REL_RMSE
            && self.reference.is_none_or(|r| c < (1.0 - margin) * r)
            && (self.reference.is_some() || c < (1.0 - margin) * self.persistence)
    }
}

/// What happened to a candidate.
#[derive(Debug, Clone, PartialEq)]
pub enum FitOutcome {
    /// Not yet time to fit.
    Waiting,
    /// A new model to publish, and the figures that let it through.
    Accepted(Gate),
    /// The candidate did not beat the reference by the margin, or doing
    /// nothing.
    Rejected(Gate),
    /// The fit failed (too few or degenerate samples).
    Failed(String),
}

/// The identifier's state: pairs samples from the state stream and refits.
#[derive(Debug)]
pub struct Identifier {
    cfg: IdentSettings,
    dt: Option<f64>,
    /// The sums being filled (the newest block when windowed).
    acc: GramAccumulator,
    /// Full blocks of the sliding window, oldest first.
    blocks: VecDeque<GramAccumulator>,
    holdout: VecDeque<Sample>,
    last: Option<(String, u64, f64)>,
    /// A gap since the newest held-out sample.
    gap: bool,
    since_fit: u64,
    /// Samples the refits after the first one are shifted by (see
    /// [`Identifier::set_refit_phase`]).
    refit_phase: u64,
    samples_seen: u64,
    runs_seen: u64,
    current: Option<KoopmanModel>,
    /// The newest model whose held-out error was finite when scored: what a
    /// candidate is compared with while the current one cannot be scored
    /// (a model put on the wire whose predictions overflow).
    scored: Option<KoopmanModel>,
    next_version: u64,
    /// Held-out samples kept (the setting, or fewer while it grows back
    /// after a change).
    holdout_cap: usize,
    /// The data before a detected change, down-weighted: it keeps the fit
    /// sane where the new data have not been yet, until the new data alone
    /// are enough.
    prior: Option<GramAccumulator>,
    /// A change was detected and no model fitted after it has been accepted.
    post_change: bool,
}

/// A sample as paired: step `k` of `v_next`, the speed before, the
/// propeller speed over the step, and whether it follows the previous
/// sample without a gap.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Paired {
    pub k: u64,
    pub v: f64,
    pub s: f64,
    pub v_next: f64,
    pub continues: bool,
}

/// Weight of the data before a detected change in the fits after it.
pub const PRIOR_WEIGHT: f64 = 0.3;

impl Identifier {
    pub fn new(cfg: IdentSettings) -> Self {
        let lifting = Lifting::random(1, cfg.rbf, cfg.sigma, cfg.seed);
        let cfg_holdout = cfg.holdout;
        Identifier {
            acc: GramAccumulator::new(lifting, cfg.input_map),
            blocks: VecDeque::new(),
            cfg,
            dt: None,
            holdout: VecDeque::new(),
            last: None,
            gap: false,
            since_fit: 0,
            refit_phase: 0,
            samples_seen: 0,
            runs_seen: 0,
            current: None,
            scored: None,
            next_version: 1,
            holdout_cap: cfg_holdout,
            prior: None,
            post_change: false,
        }
    }

    /// Shifts the refit schedule by `phase` samples (taken modulo
    /// `refit_every`): the refits after the first fit come `refit_every −
    /// phase` samples after it, then every `refit_every`. Vehicles of a fleet
    /// given different phases do not all refit on the same step.
    pub fn set_refit_phase(&mut self, phase: u64) {
        self.refit_phase = phase % self.cfg.refit_every.max(1);
    }

    /// Continue numbering after `model.version` (a model found at start or
    /// seen on the wire); the newest model found becomes the current one.
    /// A model this identifier cannot validate against (another state or
    /// input dimension) is refused, naming the dimension.
    pub fn resume_after(&mut self, model: KoopmanModel) -> Result<(), ResumeError> {
        let (n, m) = (model.state_dim(), model.b.ncols());
        if n != 1 || m != 1 {
            return Err(ResumeError::Dimensions {
                version: model.version,
                state: n,
                inputs: m,
            });
        }
        self.next_version = self.next_version.max(model.version.saturating_add(1));
        if self
            .current
            .as_ref()
            .is_none_or(|c| model.version > c.version)
        {
            self.current = Some(model);
        }
        Ok(())
    }

    pub fn current(&self) -> Option<&KoopmanModel> {
        self.current.as_ref()
    }

    /// The version the next accepted model gets.
    pub fn next_version(&self) -> u64 {
        self.next_version
    }

    pub fn samples_seen(&self) -> u64 {
        self.samples_seen
    }

    /// Twin runs seen (each change of run id is a restart).
    pub fn runs_seen(&self) -> u64 {
        self.runs_seen
    }

    /// The newest sample, as paired (None before the first).
    pub fn last_paired(&self) -> Option<Paired> {
        self.holdout.back().map(|s| Paired {
            k: s.k,
            v: s.v,
            s: s.s,
            v_next: s.v_next,
            continues: s.continues,
        })
    }

    /// Whether the policy waits for its first model after a detected change.
    pub fn after_change(&self) -> bool {
        self.post_change
    }

    /// A change was detected at step `change_k`: the data before it leave
    /// the fit (kept at [`PRIOR_WEIGHT`] until the new data alone are
    /// enough) and the held-out data, which shrink to half a validation
    /// window and grow back one sample in two; a fit is due as soon as a
    /// quarter window of new data is in the fit.
    pub fn restart_at(&mut self, change_k: u64) {
        let mut prior = self.fit_sums();
        prior.scale(PRIOR_WEIGHT);
        if prior.is_finite() && prior.samples() > 0 {
            self.prior = Some(prior);
        }
        self.acc.clear();
        self.blocks.clear();
        self.holdout.retain(|s| s.k > change_k);
        if let Some(f) = self.holdout.front_mut() {
            f.continues = false;
        }
        self.holdout_cap = self.post_holdout().min(self.cfg.holdout);
        self.post_change = true;
        self.since_fit = u64::MAX / 2;
    }

    /// Held-out samples right after a change: one short window.
    fn post_holdout(&self) -> usize {
        (self.cfg.val_horizon / 2).max(2)
    }

    /// New samples in the fit before a fit after a change, and between its
    /// retries.
    fn post_fit(&self) -> u64 {
        (self.cfg.val_horizon as u64 / 4).max(4)
    }

    /// Samples in the fit (after forgetting, the effective count is lower).
    pub fn samples_in_fit(&self) -> u64 {
        self.acc.samples()
            + self
                .blocks
                .iter()
                .map(GramAccumulator::samples)
                .sum::<u64>()
    }

    /// The sums to fit: everything, or the window's blocks plus the newest.
    fn fit_sums(&self) -> GramAccumulator {
        let mut sums = self.acc.clone();
        for b in &self.blocks {
            sums.merge(b);
        }
        if let Some(p) = &self.prior {
            sums.merge(p);
        }
        sums
    }

    /// Feeds one state `(run_id, k, dt, v, s_applied)`. A sample is formed only
    /// from two consecutive steps of the same run; anything else is a gap.
    /// Returns whether a sample was formed.
    pub fn observe(&mut self, run_id: &str, k: u64, dt: f64, v: f64, s: f64) -> bool {
        let mut formed = false;
        if self.dt.is_some_and(|d| (d - dt).abs() > 1e-9 * d) {
            // A different sample time: start over, sums and pairing both
            // (the previous state was sampled at the old rate).
            self.holdout.clear();
            self.acc.clear();
            self.blocks.clear();
            self.current = None;
            self.scored = None;
            self.last = None;
            self.gap = false;
            self.since_fit = 0;
            self.prior = None;
            self.post_change = false;
            self.holdout_cap = self.cfg.holdout;
        }
        self.dt = Some(dt);
        if self.last.as_ref().is_none_or(|(rid, _, _)| rid != run_id) {
            self.runs_seen += 1;
        }
        if let Some((rid, k0, v0)) = &self.last {
            if rid == run_id && k0.checked_add(1) == Some(k) {
                let continues = !self.gap && self.holdout.back().is_some();
                self.gap = false;
                self.holdout.push_back(Sample {
                    k,
                    v: *v0,
                    s,
                    v_next: v,
                    continues,
                });
                self.samples_seen += 1;
                self.since_fit = self.since_fit.saturating_add(1);
                if !self.post_change
                    && self.holdout_cap < self.cfg.holdout
                    && self.samples_seen.is_multiple_of(2)
                {
                    self.holdout_cap += 1;
                }
                formed = true;
            } else {
                // Gap or restart: the next sample starts a new segment.
                self.gap = true;
            }
        }
        self.last = Some((run_id.to_string(), k, v));
        // Samples leaving the held-out window enter the fit.
        while self.holdout.len() > self.holdout_cap {
            let smp = self.holdout.pop_front().expect("non-empty");
            if self.cfg.forgetting < 1.0 {
                self.acc.scale(self.cfg.forgetting);
            }
            let _ = self.acc.push(&[smp.v], smp.s, &[smp.v_next]);
            if let Some(w) = self.cfg.window {
                if self.acc.samples() >= self.cfg.refit_every {
                    let fresh =
                        GramAccumulator::new(self.acc.lifting().clone(), self.cfg.input_map);
                    let full = std::mem::replace(&mut self.acc, fresh);
                    self.blocks.push_back(full);
                    let max_blocks = (w / self.cfg.refit_every).max(1) as usize;
                    while self.blocks.len() > max_blocks {
                        self.blocks.pop_front();
                    }
                }
            }
            if let Some(f) = self.holdout.front_mut() {
                // The window's first sample has no predecessor inside it.
                f.continues = false;
            }
        }
        formed
    }

    /// Fits when due and gates the candidate on the held-out data.
    pub fn maybe_fit(&mut self) -> (FitOutcome, Option<KoopmanModel>) {
        // Never fit on less data than the first fit had (capped by the
        // window): a model resumed after a restart is not refitted from a
        // handful of new samples.
        let enough = self.cfg.first_fit.min(self.cfg.window.unwrap_or(u64::MAX));
        if self.prior.is_some() && self.samples_in_fit() >= enough {
            // The data after the change are enough on their own.
            self.prior = None;
        }
        let due = if self.post_change {
            self.samples_in_fit() >= self.post_fit()
                && self.holdout.len() >= self.post_holdout().min(self.cfg.holdout)
                && self.since_fit >= self.post_fit()
        } else {
            self.samples_in_fit() >= enough
                && (self.current.is_none() || self.since_fit >= self.cfg.refit_every)
        };
        let Some(dt) = self.dt else {
            return (FitOutcome::Waiting, None);
        };
        if !due {
            return (FitOutcome::Waiting, None);
        }
        // The first fit starts the shifted schedule; later ones keep it.
        self.since_fit = if self.current.is_none() && !self.post_change {
            self.refit_phase
        } else {
            0
        };
        let mut sums = self.fit_sums();
        if !sums.is_finite() {
            // A sample overflowed the sums: start them afresh rather than
            // fail every later fit.
            self.acc.clear();
            self.blocks.clear();
            return (
                FitOutcome::Failed("the sums are not finite; they were reset".into()),
                None,
            );
        }
        let mut model = match KoopmanModel::fit(&mut sums, self.cfg.alpha, dt) {
            Ok(m) => m,
            Err(e) => return (FitOutcome::Failed(e.to_string()), None),
        };
        if let Err(e) = model.validate() {
            return (FitOutcome::Failed(e.to_string()), None);
        }
        let gate = self.gate(&model);
        let accepted = if self.post_change {
            gate.accepts_after_change(self.cfg.margin)
        } else {
            gate.accepts(self.cfg.margin)
        };
        if !accepted {
            return (FitOutcome::Rejected(gate), None);
        }
        let candidate = gate.candidate;
        model.provenance.residual_scale = self.residual_scale(&model);
        let after_change = std::mem::take(&mut self.post_change);
        model.version = self.next_version;
        self.next_version = self.next_version.saturating_add(1);
        model.provenance.validation_rel_rmse = Some(candidate);
        model.provenance.source = format!(
            "online: {} samples, holdout {}, {}{}",
            sums.samples(),
            self.holdout.len(),
            match self.cfg.window {
                Some(w) => format!("sliding window of {w}"),
                None if self.cfg.forgetting < 1.0 => format!("forgetting {}", self.cfg.forgetting),
                None => "all data".to_string(),
            },
            match (&self.prior, after_change) {
                (Some(_), true) => format!(
                    ", the first fit after a detected change (the data before it weighted {PRIOR_WEIGHT})"
                ),
                (Some(_), false) => format!(", the data before a detected change weighted {PRIOR_WEIGHT}"),
                (None, _) => String::new(),
            }
        );
        self.current = Some(model.clone());
        self.scored = Some(model.clone());
        (FitOutcome::Accepted(gate), Some(model))
    }

    /// Scores `candidate`, the reference and the persistence predictor on
    /// the held-out windows. The reference is the current model while its
    /// error is finite (it then becomes the scored one), else the newest
    /// model that scored finite.
    fn gate(&mut self, candidate: &KoopmanModel) -> Gate {
        let held = Held::of(&self.holdout, self.holdout_windows());
        let current = self.current.as_ref().map(|c| (c, held.error(c)));
        let reference = match current {
            Some((c, e)) if e.is_finite() => {
                if self.scored.as_ref().is_none_or(|s| s.version != c.version) {
                    self.scored = Some(c.clone());
                }
                Some(e)
            }
            _ => self
                .scored
                .as_ref()
                .map(|s| held.error(s))
                .filter(|e| e.is_finite()),
        };
        Gate {
            candidate: held.error(candidate),
            reference,
            persistence: held.persistence(),
            windows: held.windows.len(),
        }
    }

    /// The model's prediction errors on the held-out samples, RMS: one step
    /// ahead over every sample, and the drift horizon ahead over
    /// consecutive windows that do not overlap (None with fewer than two
    /// such windows, or a prediction that is not finite).
    pub fn residual_scale(&self, model: &KoopmanModel) -> Option<ResidualScale> {
        let h = self.cfg.drift.horizon;
        let n = model.lifted_dim();
        let (mut z, mut next) = (vec![0.0; n], vec![0.0; n]);
        let (mut one, mut long) = (ScaleSums::default(), ScaleSums::default());
        let (mut steps, mut v_start) = (0, 0.0);
        for smp in &self.holdout {
            let z0 = model.lifting.lift(&[smp.v]);
            model.step_into(&z0, smp.s, &mut next);
            let pred = model.output0(&next);
            one.push(smp.v_next - pred, pred - smp.v);
            if !smp.continues || steps == 0 {
                z.copy_from_slice(&z0);
                v_start = smp.v;
                steps = 0;
            }
            model.step_into(&z, smp.s, &mut next);
            std::mem::swap(&mut z, &mut next);
            steps += 1;
            if steps == h {
                let pred = model.output0(&z);
                long.push(smp.v_next - pred, pred - v_start);
                steps = 0;
            }
        }
        let ((s1, g1), (sh, gh)) = (one.fit()?, long.fit()?);
        Some(ResidualScale {
            one_step: s1,
            one_step_rel: g1,
            horizon: sh,
            horizon_rel: gh,
            horizon_steps: h,
            samples: one.n,
        })
    }

    /// The held-out windows, as (first sample, length): each run of
    /// contiguous samples of at least `val_horizon / 2` (and 2) is cut into
    /// windows of `val_horizon` starting every `val_horizon / 4`, the last
    /// one ending with the run (a run shorter than `val_horizon` is one
    /// window). A lost state ends a run rather than every window across it,
    /// so one state lost in every hundred leaves windows to score.
    pub fn holdout_windows(&self) -> Vec<(usize, usize)> {
        let h = self.cfg.val_horizon.max(1);
        let (min_len, stride) = ((h / 2).max(2), (h / 4).max(1));
        let n = self.holdout.len();
        let mut out = Vec::new();
        let mut a = 0;
        while a < n {
            let mut b = a + 1;
            while b < n && self.holdout[b].continues {
                b += 1;
            }
            let len = b - a;
            if len >= min_len {
                if len <= h {
                    out.push((a, len));
                } else {
                    let mut start = a;
                    while start + h <= b {
                        out.push((start, h));
                        start += stride;
                    }
                    if out.last().is_some_and(|&(s, _)| s + h < b) {
                        out.push((b - h, h));
                    }
                }
            }
            a = b;
        }
        out
    }

    /// The validation metric of `model` over the held-out windows
    /// ([`Identifier::holdout_windows`]; ∞ without one).
    pub fn holdout_error(&self, model: &KoopmanModel) -> f64 {
        Held::of(&self.holdout, self.holdout_windows()).error(model)
    }

    /// The persistence predictor's error over the held-out windows.
    pub fn persistence_error_now(&self) -> f64 {
        Held::of(&self.holdout, self.holdout_windows()).persistence()
    }
}

/// The held-out samples as the series a score reads, and the windows over
/// them: gathered once for every model a gate decision scores.
struct Held {
    v: Vec<f64>,
    inputs: Vec<f64>,
    truth: Vec<f64>,
    /// (first sample, length).
    windows: Vec<(usize, usize)>,
}

impl Held {
    fn of(holdout: &VecDeque<Sample>, windows: Vec<(usize, usize)>) -> Self {
        Held {
            v: holdout.iter().map(|s| s.v).collect(),
            inputs: holdout.iter().map(|s| s.s).collect(),
            truth: holdout.iter().map(|s| s.v_next).collect(),
            windows,
        }
    }

    /// The validation metric ([`auvtwin_koopman::multistep_rel_rmse`]) of
    /// `model` over the windows (∞ without one).
    fn error(&self, model: &KoopmanModel) -> f64 {
        let windows = self.windows.iter().map(|&(i, len)| Window {
            v0: self.v[i],
            inputs: &self.inputs[i..i + len],
            truth: &self.truth[i..i + len],
        });
        multistep_rel_rmse(model, windows).unwrap_or(f64::INFINITY)
    }

    /// The persistence predictor's error (v held at each window's first
    /// speed) by the same metric (∞ without a window or with all speeds 0).
    fn persistence(&self) -> f64 {
        let (mut se, mut ss) = (0.0, 0.0);
        for &(i, len) in &self.windows {
            for t in &self.truth[i..i + len] {
                se += (t - self.v[i]).powi(2);
                ss += t * t;
            }
        }
        if ss > 0.0 {
            (se / ss).sqrt()
        } else {
            f64::INFINITY
        }
    }
}
