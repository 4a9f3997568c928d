//! MPC settings with validation.

use auvtwin_domain::Limits;
use serde::{Deserialize, Serialize};

/// Interior-point tuning handed to clarabel.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SolverTuning {
    /// Gap and feasibility tolerances.
    pub tol: f64,
    pub max_iter: u32,
    pub equilibrate: bool,
    pub iterative_refinement: bool,
}

impl Default for SolverTuning {
    /// Tuned for the small dense condensed QP: tolerances 1e-8, equilibration
    /// and iterative refinement off (both cost more than they give here; the
    /// KKT tests hold at these settings).
    fn default() -> Self {
        SolverTuning {
            tol: 1e-8,
            max_iter: 50,
            equilibrate: false,
            iterative_refinement: false,
        }
    }
}

/// Everything the MPC needs besides the model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MpcSettings {
    /// Prediction horizon Nh (steps).
    pub horizon: usize,
    /// Stage weight Q on (v̂ − r)².
    pub q: f64,
    /// Terminal weight Q_N.
    pub q_terminal: f64,
    /// Weight R on Δs² (for `signed-square` it is applied to Δu = Δ(|s|s)
    /// measured in units of s at full scale: `R (s_max / u(s_max))² Δu²`).
    pub r: f64,
    /// Actuator bounds on s and Δs.
    pub limits: Limits,
    /// Optional soft bounds `[v_min, v_max]` on the predicted speed.
    pub output_bounds: Option<(f64, f64)>,
    /// Linear (exact) penalty on the output-bound slack.
    pub slack_linear: f64,
    /// Quadratic penalty on the output-bound slack.
    pub slack_quadratic: f64,
    /// Offset-free correction: gain (0 = off, 1 = unfiltered) of the filter
    /// on the lifted one-step prediction error, which the predictions then
    /// carry as a constant disturbance over the horizon.
    pub disturbance_gain: f64,
    /// Skip the interior-point solve when the unconstrained optimum is feasible
    /// (it is then the exact solution of the QP).
    pub unconstrained_shortcut: bool,
    /// Solve constrained steps with the dense active-set method first, using
    /// its answer only when it passes the KKT certificate (else clarabel).
    #[serde(default = "yes")]
    pub active_set: bool,
    /// Start the active-set path from the last solve's working set (its
    /// factors reused) instead of the unconstrained minimum; a warm answer
    /// that fails the certificate is solved again cold before clarabel.
    #[serde(default = "yes")]
    pub warm_start: bool,
    pub solver: SolverTuning,
}

fn yes() -> bool {
    true
}

impl Default for MpcSettings {
    /// The paper: Nh = 10, Q = Q_N = 2000, R = 0.01, s ∈ [−50, 50], Δs ∈ [−20, 20].
    fn default() -> Self {
        MpcSettings {
            horizon: 10,
            q: 2000.0,
            q_terminal: 2000.0,
            r: 0.01,
            limits: Limits::PAPER,
            output_bounds: None,
            slack_linear: 1e5,
            slack_quadratic: 1.0,
            disturbance_gain: 0.5,
            unconstrained_shortcut: true,
            active_set: true,
            warm_start: true,
            solver: SolverTuning::default(),
        }
    }
}

/// Settings that make no sense, naming the field and the value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SettingsError {
    #[error("mpc setting `{field}` = {value}: {why}")]
    Invalid {
        field: &'static str,
        value: String,
        why: &'static str,
    },
    #[error("mpc: model does not fit: {0}")]
    Model(String),
}

/// Longest horizon accepted.
pub const MAX_HORIZON: usize = 1000;

impl MpcSettings {
    /// Rejects nonsense before anything is built.
    pub fn validate(&self) -> Result<(), SettingsError> {
        let bad = |field: &'static str, value: String, why: &'static str| {
            Err(SettingsError::Invalid { field, value, why })
        };
        if self.horizon == 0 || self.horizon > MAX_HORIZON {
            return bad("horizon", self.horizon.to_string(), "must be in 1..=1000");
        }
        for (field, v) in [
            ("q", self.q),
            ("q_terminal", self.q_terminal),
            ("r", self.r),
            ("slack_linear", self.slack_linear),
            ("slack_quadratic", self.slack_quadratic),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(field, v.to_string(), "must be finite and >= 0");
            }
        }
        // The slack's quadratic weight is the Hessian's only entry on it: 0
        // makes the soft-bound QP singular (the dense path's factor is
        // infinite and every soft step would fall to clarabel).
        if self.slack_quadratic <= 0.0 {
            return bad(
                "slack_quadratic",
                self.slack_quadratic.to_string(),
                "must be > 0 (the slack's Hessian entry)",
            );
        }
        if !(self.disturbance_gain.is_finite() && (0.0..=1.0).contains(&self.disturbance_gain)) {
            return bad(
                "disturbance_gain",
                self.disturbance_gain.to_string(),
                "must be in [0, 1]",
            );
        }
        if self.r <= 0.0 && self.q == 0.0 && self.q_terminal == 0.0 {
            return bad("r", self.r.to_string(), "all weights are zero");
        }
        if let Err(e) = self.limits.validate() {
            return Err(SettingsError::Invalid {
                field: e.field,
                value: e.value.to_string(),
                why: e.why,
            });
        }
        if let Some((lo, hi)) = self.output_bounds {
            if !(lo.is_finite() && hi.is_finite()) || lo > hi {
                return bad(
                    "output_bounds",
                    format!("[{lo}, {hi}]"),
                    "must be finite with min <= max",
                );
            }
        }
        let t = &self.solver;
        if !(t.tol.is_finite() && t.tol > 0.0 && t.tol < 1.0) {
            return bad("solver.tol", t.tol.to_string(), "must be in (0, 1)");
        }
        if t.max_iter == 0 {
            return bad("solver.max_iter", t.max_iter.to_string(), "must be >= 1");
        }
        Ok(())
    }
}
