//! The condensed Koopman MPC in Δu, solved by clarabel.
//!
//! Augmented state `z̄ = [z; u_prev]`, `Ā = [[A, B], [0, I]]`, `B̄ = [B; I]`,
//! decision `Δ = [Δu_0 … Δu_{Nh−1}]`. Predicted speeds over the horizon are
//! affine in Δ: `v̂ = f + S Δ` with `f = Φ z_0 + g u_prev`, `S = Γ L`, where
//! `Φ_j = C A^{j+1}`, `Γ_{ji} = C A^{j−i} B` (i ≤ j) and `L` the lower
//! triangle of ones (so `u = u_prev 1 + L Δ`). The cost
//! `Σ_j w_j (v̂_j − r_j)² + R ‖Δ‖²` gives `½ Δᵀ P Δ + qᵀ Δ` with
//! `P = 2 (Sᵀ W S + R I)` and `q = 2 Sᵀ W (f − r)`. `P` and the constraint
//! matrix depend only on the model and the settings, so the solver is built
//! once per model and each step overwrites `q` and `b`.
//!
//! Inequalities, all in clarabel's `A x + s = b, s ≥ 0` form:
//! `Δu_j ≤ Δ⁺_j`, `−Δu_j ≤ −Δ⁻_j`, `(LΔ)_j ≤ u_max − u_prev`,
//! `−(LΔ)_j ≤ u_prev − u_min`, and with output bounds a slack ε ≥ 0:
//! `SΔ − ε ≤ v_max − f`, `−SΔ − ε ≤ f − v_min`, penalised by
//! `ρ₁ ε + ρ₂ ε²`. The ℓ1 term makes the bound exact once ρ₁ exceeds the
//! sum of the hard problem's output multipliers; a step whose answer has a
//! slack raises ρ₁ past the multipliers it shows and solves again, so a
//! plan crosses a bound only where no plan can meet it.
//!
//! The bounds are on `s` and `Δs`; the model input is `u = map(s)`. For the
//! `identity` map they are the same bounds. For `signed-square` the first
//! move's bounds are exact (`u_0 ∈ [map(lo), map(hi)]` with `[lo, hi]` the
//! admissible interval after `s_prev`), and later moves' rate bounds are taken
//! around the shifted previous plan. Whatever the solver returns, the command
//! is finally clamped into the admissible interval, so it always meets both
//! bounds.

#![allow(clippy::needless_range_loop)] // index loops mirror the maths

use auvtwin_koopman::{InputMap, KoopmanModel};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus,
};
use nalgebra::{DMatrix, DVector};

use crate::settings::{MpcSettings, SettingsError};

/// How a command was produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The unconstrained optimum was feasible, hence optimal.
    Unconstrained,
    /// The bounds pin every move at 0 (e.g. at s_max with no room to slow
    /// down): holding is the only admissible plan, hence optimal. Such a
    /// feasible set has no interior, which interior-point and active-set
    /// solvers alike can fail on.
    Pinned,
    /// The dense active-set method solved the QP and its answer passed the
    /// KKT certificate.
    ActiveSet,
    /// clarabel solved the QP.
    Solved,
    /// clarabel failed; the shifted previous plan (clamped) was sent.
    Fallback,
}

/// The result of one MPC step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MpcCommand {
    /// Propeller speed to apply (always admissible).
    pub s: f64,
    /// `s − s_prev`.
    pub ds: f64,
    pub outcome: Outcome,
    /// Interior-point iterations (0 for the shortcut and the fallback).
    pub iterations: u32,
    /// Whether the final safety clamp changed the optimiser's answer by more
    /// than 1e-6 (on a fallback step: the shifted plan's). Counted before
    /// the clamp hides it: `qp_clamped` in the reports.
    pub clamped: bool,
    /// A solver said this step's QP has no feasible point (it always has
    /// one by construction — the reachable input box, soft output bounds —
    /// so this is a numerical verdict): counted apart from certificate
    /// failures.
    pub infeasible: bool,
}

/// The optimiser [`Mpc::resolve`] asks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QpPath {
    /// The certified dense active-set path.
    ActiveSet,
    /// clarabel.
    Clarabel,
    /// clarabel, then its answer made exact on the active set it found
    /// (rows whose multiplier exceeds their slack): the KKT system of that
    /// set solved directly, the set corrected until the answer is certified
    /// as the active-set path's answers are ([`crate::DenseQp::crossover`]). Interior-point answers are accurate in the objective but, along
    /// a QP's flat directions, not in the moves; this is the reference the
    /// agreement checks use.
    ClarabelPolished,
}

/// One optimiser's answer to a step's QP, from [`Mpc::resolve`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QpAnswer {
    /// The first move Δu₀ (model-input units).
    pub first_move: f64,
    /// The MPC's cost at the answer: `½ xᵀ P x + qᵀ x + c₀` with `c₀ =
    /// Σ w_j (f_j − r_j)²` the tracking cost of moving nothing, i.e.
    /// `Σ w_j (v̂_j − r_j)² + R_u ‖Δ‖²` plus the slack's penalty (≥ 0).
    pub objective: f64,
    /// Active-set changes or interior-point iterations.
    pub iterations: u32,
    /// The answer's KKT residuals, where it comes from the dense solver
    /// (the active-set path, or clarabel's polished answer).
    pub kkt: Option<crate::qp::Kkt>,
}

/// A constrained MPC for one model; rebuild it when the model changes.
pub struct Mpc {
    settings: MpcSettings,
    model: KoopmanModel,
    nh: usize,
    /// Decision size (Nh, plus one slack with output bounds).
    nx: usize,
    /// 2 Sᵀ W Φ (Nh × N), 2 Sᵀ W g (Nh), 2 Sᵀ W (Nh × Nh).
    q_z: DMatrix<f64>,
    q_u: DVector<f64>,
    /// 2 SᵀW and S row-major, for the per-step products.
    q_r_rm: Vec<f64>,
    s_rm: Vec<f64>,
    /// The reference preview padded to Nh.
    r_buf: Vec<f64>,
    /// The last step's cost of zero moves (the QP's constant term).
    c0: f64,
    /// Φ (Nh × N), g (Nh), S (Nh × Nh).
    phi: DMatrix<f64>,
    g: DVector<f64>,
    s_mat: DMatrix<f64>,
    /// Ψ (Nh × N): `Ψ_j = C Σ_{i<j+1} A^i`, the response of v̂ to a constant
    /// lifted disturbance; and 2 Sᵀ W Ψ.
    psi: DMatrix<f64>,
    q_d: DMatrix<f64>,
    /// L⁻¹ (row-major) of the decision block's Cholesky factor `P = L Lᵀ`,
    /// for the unconstrained minimum `−P⁻¹ q = −L⁻ᵀ L⁻¹ q`.
    p_inv_factor: Vec<f64>,
    /// P of the decision block (Nh × Nh), for objective values.
    p_dec: DMatrix<f64>,
    /// The weight on Δu² in model-input units (from the configured limits;
    /// kept when [`Mpc::set_limits`] narrows the bounds).
    r_u: f64,
    /// The dense active-set path (its factor of the whole decision, slack
    /// included, gives its starting point).
    fast: Option<crate::qp::DenseQp>,
    x0: Vec<f64>,
    /// Steps the active-set answer failed its certificate or did not finish
    /// (clarabel was asked next).
    certificate_failures: u64,
    /// Steps a solver called the QP infeasible, and whether this one did.
    infeasible: u64,
    step_infeasible: bool,
    solver: DefaultSolver<f64>,
    // Per-step buffers, allocated once.
    z0: Vec<f64>,
    /// φ(v) of the previous step, and the lifted disturbance estimate.
    z_last: Vec<f64>,
    dz: Vec<f64>,
    have_last: bool,
    q: Vec<f64>,
    b: Vec<f64>,
    f: Vec<f64>,
    delta: Vec<f64>,
    /// The moves of a solve kept while the slack's penalty is raised.
    delta_kept: Vec<f64>,
    plan_u: Vec<f64>,
    plan_valid: bool,
    predicted: Vec<f64>,
    u_min: f64,
    u_max: f64,
    failures: u64,
}

impl std::fmt::Debug for Mpc {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Mpc")
            .field("horizon", &self.nh)
            .field("model_version", &self.model.version)
            .field("failures", &self.failures)
            .finish_non_exhaustive()
    }
}

impl Mpc {
    /// Builds the QP for `model` under `settings` (both validated here).
    pub fn new(model: KoopmanModel, settings: MpcSettings) -> Result<Self, SettingsError> {
        settings.validate()?;
        model
            .validate()
            .map_err(|e| SettingsError::Model(e.to_string()))?;
        if model.state_dim() != 1 {
            return Err(SettingsError::Model(format!(
                "the speed MPC needs a scalar-state model, got state dimension {}",
                model.state_dim()
            )));
        }
        let nh = settings.horizon;
        let big_n = model.lifted_dim();
        let a = &model.a;
        let bcol = model.b.column(0).into_owned();
        let c = model.c.row(0).into_owned();

        // Markov parameters h_k = C A^k B (k = 0..Nh−1), and Φ rows C A^{j+1}.
        let mut phi = DMatrix::zeros(nh, big_n);
        let mut markov = vec![0.0; nh];
        let mut ca = c.clone(); // C A^k as a row
        for k in 0..nh {
            markov[k] = (&ca * &bcol)[(0, 0)];
            ca = &ca * a;
            phi.row_mut(k).copy_from(&ca);
        }
        // Ψ_j = C (I + A + … + A^j).
        let mut psi = DMatrix::zeros(nh, big_n);
        let mut acc_row = c.clone();
        let mut pow_row = c.clone();
        for j in 0..nh {
            psi.row_mut(j).copy_from(&acc_row);
            pow_row = &pow_row * a;
            acc_row += &pow_row;
        }
        // Γ_{ji} = h_{j−i}; S = Γ L: S_{jl} = Σ_{i=l}^{j} h_{j−i} = Σ_{k=0}^{j−l} h_k.
        let mut cum = vec![0.0; nh];
        let mut acc = 0.0;
        for k in 0..nh {
            acc += markov[k];
            cum[k] = acc;
        }
        let s_mat = DMatrix::from_fn(nh, nh, |j, l| if l <= j { cum[j - l] } else { 0.0 });
        let g = DVector::from_fn(nh, |j, _| cum[j]);
        // Sᵀ W, formed directly (W is diagonal).
        let w = weights(&settings);
        let swt = DMatrix::from_fn(nh, nh, |l, j| s_mat[(j, l)] * w[j]);
        let r_u = input_weight(&settings, model.input_map);
        let p_dec = hessian(&s_mat, &settings, r_u);
        let q_z = &swt * &phi * 2.0;
        let q_u = &swt * &g * 2.0;
        let q_r = &swt * 2.0;
        let q_d = &swt * &psi * 2.0;
        check_matrices(&[
            ("Φ", &phi),
            ("Ψ", &psi),
            ("S", &s_mat),
            ("P", &p_dec),
            ("2SᵀWΦ", &q_z),
            ("2SᵀWΨ", &q_d),
        ])?;
        let p_inv_factor = check_conditioning(&p_dec)?;

        let soft = settings.output_bounds.is_some();
        let nx = nh + usize::from(soft);
        let p = build_p(&p_dec, &settings, nx);
        let a_con = build_a(&s_mat, nh, soft);
        let m = a_con.m;
        // The dense path, for horizons where its n × n workspace is small.
        let fast = if settings.active_set && nx <= MAX_DENSE {
            let p_full = csc_to_dense_sym(&p);
            let a_full = csc_to_dense(&a_con);
            // G = blockdiag(P_dec, 2ρ₂): its factor's inverse from P_dec's.
            let mut l_inv = vec![0.0; nx * nx];
            for i in 0..nh {
                l_inv[i * nx..i * nx + nh].copy_from_slice(&p_inv_factor[i * nh..(i + 1) * nh]);
            }
            if soft {
                l_inv[nh * nx + nh] = 1.0 / p_full[(nh, nh)].sqrt();
            }
            crate::qp::DenseQp::with_factor(&p_full, &a_full, l_inv)
        } else {
            None
        };

        let t = &settings.solver;
        let cl_settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .presolve_enable(false)
            .input_sparse_dropzeros(false)
            .equilibrate_enable(t.equilibrate)
            .iterative_refinement_enable(t.iterative_refinement)
            .tol_gap_abs(t.tol)
            .tol_gap_rel(t.tol)
            .tol_feas(t.tol)
            .tol_ktratio(t.tol.sqrt().min(1e-4))
            // The QP is feasible and bounded by construction (every move is
            // boxed, the output bounds are soft): an infeasibility verdict
            // can only be a false one, which badly scaled data (a large
            // exact penalty on the slack against a small P) used to give
            // after one iteration. Ask for a near-exact certificate.
            .tol_infeas_abs(1e-14)
            .tol_infeas_rel(1e-14)
            .max_iter(t.max_iter)
            .build()
            .map_err(|e| SettingsError::Model(format!("solver settings: {e:?}")))?;
        let q0 = vec![0.0; nx];
        let b0 = vec![1.0; m];
        let cones = [NonnegativeConeT(m)];
        let solver = DefaultSolver::new(&p, &q0, &a_con, &b0, &cones, cl_settings)
            .map_err(|e| SettingsError::Model(format!("solver set-up: {e}")))?;

        let (u_min, u_max) = (
            model.input_map.apply(settings.limits.s_min),
            model.input_map.apply(settings.limits.s_max),
        );
        Ok(Mpc {
            q_r_rm: crate::qp::row_major(&q_r),
            s_rm: crate::qp::row_major(&s_mat),
            r_buf: vec![0.0; nh],
            c0: 0.0,
            nh,
            nx,
            q_z,
            q_u,
            phi,
            g,
            s_mat,
            psi,
            q_d,
            p_inv_factor,
            p_dec,
            r_u,
            fast,
            x0: vec![0.0; nx],
            certificate_failures: 0,
            infeasible: 0,
            step_infeasible: false,
            solver,
            z0: vec![0.0; big_n],
            z_last: vec![0.0; big_n],
            dz: vec![0.0; big_n],
            have_last: false,
            q: q0,
            b: b0,
            f: vec![0.0; nh],
            delta: vec![0.0; nh],
            delta_kept: vec![0.0; nh],
            plan_u: vec![0.0; nh],
            plan_valid: false,
            predicted: vec![0.0; nh],
            u_min,
            u_max,
            failures: 0,
            settings,
            model,
        })
    }

    /// The model this MPC was built for.
    pub fn model(&self) -> &KoopmanModel {
        &self.model
    }

    /// The settings in force.
    pub fn settings(&self) -> &MpcSettings {
        &self.settings
    }

    /// Horizon Nh.
    pub fn horizon(&self) -> usize {
        self.nh
    }

    /// Solver failures so far (each answered by the fallback).
    pub fn failures(&self) -> u64 {
        self.failures
    }

    /// Constrained steps whose active-set answer failed the KKT certificate
    /// (or did not finish) and went to clarabel. An infeasibility verdict is
    /// not one: see [`Mpc::infeasible_steps`].
    pub fn certificate_failures(&self) -> u64 {
        self.certificate_failures
    }

    /// Steps a solver (the active set, or clarabel) called the QP infeasible.
    pub fn infeasible_steps(&self) -> u64 {
        self.infeasible
    }

    /// Whether the dense active-set path is set up.
    pub fn has_active_set(&self) -> bool {
        self.fast.is_some()
    }

    /// The lifted disturbance estimate (constant over the horizon).
    pub fn disturbance(&self) -> &[f64] {
        &self.dz
    }

    /// Predicted speeds `v̂_1 … v̂_Nh` of the last plan.
    pub fn predicted(&self) -> &[f64] {
        &self.predicted
    }

    /// Narrows the bounds on s and Δs (the cost and the QP's matrices do not
    /// change): the controller uses its own limits intersected with those
    /// the twin advertises. `limits` must be valid.
    pub fn set_limits(&mut self, limits: auvtwin_domain::Limits) {
        self.settings.limits = limits;
        self.u_min = self.model.input_map.apply(limits.s_min);
        self.u_max = self.model.input_map.apply(limits.s_max);
    }

    /// A state is missing before the next one: the lifted one-step error
    /// cannot be formed across the gap, so the next step does not update the
    /// disturbance estimate (it keeps its value).
    pub fn skip_estimate(&mut self) {
        self.have_last = false;
    }

    /// Forgets the previous plan (after a plant restart, say).
    pub fn reset(&mut self) {
        self.plan_valid = false;
        self.have_last = false;
        self.dz.fill(0.0);
    }

    /// One MPC step from measured speed `v`, previously applied `s_prev`, and
    /// the reference preview `r` (`r[j]` is the setpoint at step `j + 1`;
    /// shorter previews repeat their last value, an empty one holds `v`).
    /// Never allocates; the returned command always satisfies the bounds.
    ///
    /// The phases, in order: lift the state; update the disturbance
    /// estimate; the free response `f`; the QP's linear cost `q`; its
    /// bounds `b`; solve (pinned, unconstrained shortcut, active set,
    /// clarabel); the new plan (or the shifted old one); its predicted
    /// speeds; the command, snapped and clamped onto the limits.
    pub fn step(&mut self, v: f64, s_prev: f64, r: &[f64]) -> MpcCommand {
        if !v.is_finite() || !s_prev.is_finite() {
            return self.refuse(s_prev);
        }
        let u_prev = self.model.input_map.apply(s_prev);
        self.model.lifting.lift_into(&[v], &mut self.z0);
        self.estimate_disturbance(u_prev);
        self.free_response(u_prev);
        self.linear_cost(v, u_prev, r);
        let first = self.settings.limits.interval(s_prev);
        self.bounds(s_prev, u_prev, first);
        let (solved, iterations) = self.solve();
        let outcome = self.replan(solved, u_prev);
        self.predict();
        self.command(outcome, iterations, s_prev, first)
    }

    /// Nothing sensible to optimise (a non-finite speed or command): hold
    /// (or move toward) `s_prev` within bounds.
    fn refuse(&mut self, s_prev: f64) -> MpcCommand {
        let hold = if s_prev.is_finite() { s_prev } else { 0.0 };
        let (s, _) = self.settings.limits.clamp(hold, hold);
        self.failures += 1;
        self.plan_valid = false;
        self.have_last = false;
        MpcCommand {
            s,
            ds: s - hold,
            outcome: Outcome::Fallback,
            iterations: 0,
            clamped: true,
            infeasible: false,
        }
    }

    /// Offset-free correction: the lifted one-step prediction error
    /// d = φ(v_k) − (A φ(v_{k−1}) + B u_{k−1}), low-pass filtered, is
    /// assumed constant over the horizon.
    fn estimate_disturbance(&mut self, u_prev: f64) {
        let gain = self.settings.disturbance_gain;
        if gain > 0.0 && self.have_last {
            let bn = self.z0.len();
            for i in 0..bn {
                let mut pred = self.model.b[(i, 0)] * u_prev;
                for (j, zl) in self.z_last.iter().enumerate() {
                    pred += self.model.a[(i, j)] * zl;
                }
                let d = self.z0[i] - pred;
                self.dz[i] += gain * (d - self.dz[i]);
            }
        }
        self.z_last.copy_from_slice(&self.z0);
        self.have_last = true;
    }

    /// f = Φ z0 + g u_prev (+ Ψ d).
    fn free_response(&mut self, u_prev: f64) {
        for j in 0..self.nh {
            let mut acc = self.g[j] * u_prev;
            for (i, z) in self.z0.iter().enumerate() {
                acc += self.phi[(j, i)] * z;
            }
            for (i, d) in self.dz.iter().enumerate() {
                acc += self.psi[(j, i)] * d;
            }
            self.f[j] = acc;
        }
    }

    /// q = 2SᵀW(Φ z0 + g u_prev) − 2SᵀW r, the slack's exact penalty, and
    /// the cost of moving nothing.
    fn linear_cost(&mut self, v: f64, u_prev: f64, r: &[f64]) {
        let nh = self.nh;
        for j in 0..nh {
            self.r_buf[j] = match r.len() {
                0 => v,
                n => r[j.min(n - 1)],
            };
        }
        for l in 0..nh {
            let mut acc = self.q_u[l] * u_prev;
            for (i, z) in self.z0.iter().enumerate() {
                acc += self.q_z[(l, i)] * z;
            }
            for (i, d) in self.dz.iter().enumerate() {
                acc += self.q_d[(l, i)] * d;
            }
            // Sᵀ is upper triangular: (SᵀW)_{lj} = 0 for j < l.
            acc -= crate::qp::dot(&self.q_r_rm[l * nh + l..(l + 1) * nh], &self.r_buf[l..]);
            self.q[l] = acc;
        }
        if let Some((vlo, vhi)) = self.settings.output_bounds {
            // The ℓ1 penalty is exact while it exceeds the sum of the
            // output-bound multipliers, which the tracking cost's gradient
            // bounds: Σ_j 2 w_j |v̂_j − r_j| with v̂_j on a bound.
            let mut sum = 0.0;
            for j in 0..nh {
                let w = stage_weight(&self.settings, j);
                let rj = self.r_buf[j];
                sum += 2.0 * w * (rj - vlo).abs().max((rj - vhi).abs());
            }
            self.q[nh] = self.settings.slack_linear.max(EXACT_PENALTY_FACTOR * sum);
        }
        // The cost of moving nothing, Σ_j w_j (f_j − r_j)²: the QP's
        // objective plus this is the MPC's cost.
        let mut c0 = 0.0;
        for j in 0..nh {
            c0 += stage_weight(&self.settings, j) * (self.f[j] - self.r_buf[j]).powi(2);
        }
        self.c0 = c0;
    }

    /// The QP's bounds: on each move (the first one's from `first`, the
    /// interval the limits allow from `s_prev`), on the input, and on the
    /// predicted speeds.
    ///
    /// The input rows are the reachable box: `(LΔ)_j ≤ max(u_max − u_prev,
    /// Σ_{l≤j} Δ⁻_l)` and its mirror `−(LΔ)_j ≤ max(u_prev − u_min,
    /// −Σ_{l≤j} Δ⁺_l)`. Inside the range they are the plain bounds; when
    /// `s_prev` lies further outside than the rate can close in j + 1 moves
    /// (limits narrowed by a twin or a bridge), they ask only for the
    /// fastest way back, so the QP stays feasible instead of falling back.
    fn bounds(&mut self, s_prev: f64, u_prev: f64, (lo0, hi0): (f64, f64)) {
        let (limits, map, nh) = (self.settings.limits, self.model.input_map, self.nh);
        let (mut lo_sum, mut hi_sum) = (0.0, 0.0);
        for j in 0..nh {
            let (dlo, dhi) = if j == 0 {
                (map.apply(lo0) - u_prev, map.apply(hi0) - u_prev)
            } else {
                match map {
                    InputMap::Identity => (limits.ds_min, limits.ds_max),
                    InputMap::SignedSquare => {
                        let sbar = if self.plan_valid {
                            map.invert(self.plan_u[j.min(nh - 1)])
                        } else {
                            s_prev
                        }
                        .clamp(limits.s_min, limits.s_max);
                        let u_bar = map.apply(sbar);
                        (
                            (map.apply(sbar + limits.ds_min) - u_bar).min(0.0),
                            (map.apply(sbar + limits.ds_max) - u_bar).max(0.0),
                        )
                    }
                }
            };
            self.b[j] = dhi;
            self.b[nh + j] = -dlo;
            lo_sum += dlo;
            hi_sum += dhi;
            self.b[2 * nh + j] = (self.u_max - u_prev).max(lo_sum);
            self.b[3 * nh + j] = (u_prev - self.u_min).max(-hi_sum);
        }
        if let Some((vlo, vhi)) = self.settings.output_bounds {
            for j in 0..nh {
                self.b[4 * nh + j] = vhi - self.f[j];
                self.b[5 * nh + j] = self.f[j] - vlo;
            }
            self.b[6 * nh] = 0.0;
        }
    }

    /// Solves for the moves in `delta` ([`Mpc::solve_once`]), and makes the
    /// soft output bound exact.
    ///
    /// The ℓ1 penalty ρ₁ on the slack is exact when it exceeds the sum of
    /// the hard problem's output-bound multipliers, which no a-priori bound
    /// gives for every model (the R term, growing Markov parameters). So
    /// the answer is checked: a slack above rounding means either that no
    /// plan meets the bounds or that ρ₁ was too small. At the soft optimum
    /// the output multipliers sum to ρ₁ + 2ρ₂ε; the penalty is raised to
    /// ten times that and the QP solved again, until the slack is 0 or
    /// stops falling (the least violation any plan reaches). The raised ρ₁
    /// stays in `q` for [`Mpc::resolve`].
    fn solve(&mut self) -> (Option<Outcome>, u32) {
        let (mut outcome, mut iterations) = self.solve_once();
        let Some((vlo, vhi)) = self.settings.output_bounds else {
            return (outcome, iterations);
        };
        let tol = 1e-9 * vlo.abs().max(vhi.abs()).max(1.0);
        let mut eps = self.slack(outcome);
        for _ in 0..MAX_PENALTY_RAISES {
            if eps <= tol {
                break;
            }
            let kept = (outcome, iterations, self.q[self.nh]);
            self.delta_kept.copy_from_slice(&self.delta);
            self.q[self.nh] = PENALTY_RAISE * (kept.2 + 2.0 * self.settings.slack_quadratic * eps);
            let (o, it) = self.solve_once();
            let e = self.slack(o);
            if o.is_none() || !e.is_finite() {
                // Keep the answer that solved.
                (outcome, iterations) = (kept.0, kept.1);
                self.q[self.nh] = kept.2;
                self.delta.copy_from_slice(&self.delta_kept);
                break;
            }
            let falling = e < eps - tol;
            (outcome, iterations, eps) = (o, iterations + it, e);
            if !falling {
                break;
            }
        }
        (outcome, iterations)
    }

    /// The slack of the answer `outcome` came from (0 for the closed-form
    /// paths, which meet the bounds with none).
    fn slack(&self, outcome: Option<Outcome>) -> f64 {
        match outcome {
            Some(Outcome::ActiveSet) => self.fast.as_ref().map_or(0.0, |qp| qp.x()[self.nh]),
            Some(Outcome::Solved) => self.solver.solution.x[self.nh],
            _ => 0.0,
        }
    }

    /// Solves for the moves in `delta`: pinned by its bounds, else the
    /// unconstrained optimum if it is feasible, else the active set, else
    /// clarabel. None: every way failed (or gave a non-finite answer).
    fn solve_once(&mut self) -> (Option<Outcome>, u32) {
        let nh = self.nh;
        let mut outcome = None;
        let mut iterations = 0;
        self.step_infeasible = false;
        if self.pinned() {
            self.delta.fill(0.0);
            outcome = Some(Outcome::Pinned);
        }
        if outcome.is_none() && self.settings.unconstrained_shortcut {
            crate::qp::unconstrained(&self.p_inv_factor, nh, &self.q, &mut self.delta);
            if self.feasible() {
                outcome = Some(Outcome::Unconstrained);
            }
        }
        if outcome.is_none() && self.fast.is_some() {
            match self.solve_active_set() {
                Ok(it) => {
                    self.delta
                        .copy_from_slice(&self.fast.as_ref().expect("checked").x()[..nh]);
                    iterations = it;
                    outcome = Some(Outcome::ActiveSet);
                }
                Err(Some(crate::qp::QpFailure::Infeasible)) => self.step_infeasible = true,
                Err(_) => self.certificate_failures += 1,
            }
        }
        if outcome.is_none() {
            let (solved, it) = self.solve_clarabel();
            iterations = it;
            if solved {
                self.delta.copy_from_slice(&self.solver.solution.x[..nh]);
                outcome = Some(Outcome::Solved);
            }
        }
        if outcome.is_some() && !self.delta.iter().all(|d| d.is_finite()) {
            outcome = None;
        }
        if self.step_infeasible {
            self.infeasible += 1;
        }
        (outcome, iterations)
    }

    /// The new plan u_j = u_prev + Σ_{l≤j} Δ_l, or, with no solution, the
    /// previous plan shifted by a step (or a hold), counted as a failure.
    fn replan(&mut self, solved: Option<Outcome>, u_prev: f64) -> Outcome {
        let nh = self.nh;
        if let Some(o) = solved {
            let mut u = u_prev;
            for j in 0..nh {
                u += self.delta[j];
                self.plan_u[j] = u;
            }
            self.plan_valid = true;
            return o;
        }
        self.failures += 1;
        let next = if self.plan_valid {
            self.plan_u[1.min(nh - 1)]
        } else {
            u_prev
        };
        self.plan_u.copy_within(1.., 0);
        self.plan_u[0] = next;
        let mut prev = u_prev;
        for j in 0..nh {
            self.delta[j] = self.plan_u[j] - prev;
            prev = self.plan_u[j];
        }
        Outcome::Fallback
    }

    /// Predicted speeds of the plan.
    fn predict(&mut self) {
        let nh = self.nh;
        for j in 0..nh {
            self.predicted[j] =
                self.f[j] + crate::qp::dot(&self.s_rm[j * nh..j * nh + j + 1], &self.delta);
        }
    }

    /// The plan's first move as a command within the limits.
    fn command(
        &mut self,
        outcome: Outcome,
        iterations: u32,
        s_prev: f64,
        (lo0, hi0): (f64, f64),
    ) -> MpcCommand {
        let (limits, map) = (self.settings.limits, self.model.input_map);
        if outcome != Outcome::Fallback {
            // The optimiser meets the first move's bounds (exact, in model
            // input units) within its feasibility tolerance; snap an answer
            // within that tolerance onto the bound, so that the inverse map
            // (a square root for signed-square, steep near 0) does not turn
            // 1e-9 in u into 3e-5 in s. A larger miss is left for the final
            // clamp, and counted.
            let (ulo, uhi) = (map.apply(lo0), map.apply(hi0));
            let tol = 1e-9 * ulo.abs().max(uhi.abs()).max(1.0);
            let u0 = self.plan_u[0];
            if u0 < ulo && u0 >= ulo - tol {
                self.plan_u[0] = ulo;
            } else if u0 > uhi && u0 <= uhi + tol {
                self.plan_u[0] = uhi;
            }
        }
        let s_raw = map.invert(self.plan_u[0]);
        let (s, changed) = if s_raw.is_finite() {
            limits.clamp(s_raw, s_prev)
        } else {
            (limits.clamp(s_prev, s_prev).0, true)
        };
        let clamped = changed && ((s - s_raw).abs() > 1e-6 || s_raw.is_nan());
        if clamped || outcome == Outcome::Fallback {
            // Keep the plan consistent with what is actually sent.
            self.plan_u[0] = map.apply(s);
        }
        MpcCommand {
            s,
            ds: s - s_prev,
            outcome,
            iterations,
            clamped,
            infeasible: self.step_infeasible,
        }
    }

    /// The dense active-set solve of the current `q`, `b` from the
    /// unconstrained minimum, polished once if needed: Ok(iterations) when
    /// its answer (in the solver's `x`) passed the KKT certificate, else the
    /// cold solve's failure (None: it finished and failed the certificate).
    fn solve_active_set(&mut self) -> Result<u32, Option<crate::qp::QpFailure>> {
        let warm = self.settings.warm_start;
        let Some(qp) = self.fast.as_mut() else {
            return Err(None);
        };
        let (q, b) = (&self.q, &self.b);
        // A far start (a nearly uncontrollable model far from its
        // reference) leaves rounding the certificate rejects: polish the
        // working set once and certify again.
        let certified =
            |qp: &mut crate::qp::DenseQp| qp.certify(q, b) || (qp.polish(q, b) && qp.certify(q, b));
        if warm && qp.solve_warm(q, b).is_ok() && certified(qp) {
            return Ok(qp.iterations());
        }
        // Cold: from the unconstrained minimum (only computed here).
        qp.unconstrained(q, &mut self.x0);
        qp.solve(q, b, &self.x0).map_err(Some)?;
        match certified(qp) {
            true => Ok(qp.iterations()),
            false => Err(None),
        }
    }

    /// clarabel's solve of the current `q`, `b`: (solved with a finite
    /// answer, in the solver's solution; iterations).
    fn solve_clarabel(&mut self) -> (bool, u32) {
        let ok = self.solver.update_q(&self.q).is_ok() && self.solver.update_b(&self.b).is_ok();
        if ok {
            self.solver.solve();
        }
        let x = &self.solver.solution.x;
        let status = self.solver.solution.status;
        if ok
            && matches!(
                status,
                SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible
            )
        {
            self.step_infeasible = true;
        }
        let solved =
            ok && status == SolverStatus::Solved && x[..self.nh].iter().all(|d| d.is_finite());
        (solved, self.solver.info.iterations)
    }

    /// Solves the last step's QP again with `path`, for benchmarks and
    /// agreement checks: the plan, the estimate and the counters are left as
    /// they are. None if that optimiser is not set up, fails, or (active
    /// set) its answer fails the certificate. Never allocates.
    pub fn resolve(&mut self, path: QpPath) -> Option<QpAnswer> {
        let nh = self.nh;
        let (x, iterations, kkt): (&[f64], u32, _) = match path {
            QpPath::ActiveSet => {
                let it = self.solve_active_set().ok()?;
                let qp = self.fast.as_ref()?;
                (qp.x(), it, Some(qp.kkt(&self.q, &self.b)))
            }
            QpPath::Clarabel => match self.solve_clarabel() {
                (true, it) => (&self.solver.solution.x[..], it, None),
                _ => return None,
            },
            QpPath::ClarabelPolished => {
                let (true, it) = self.solve_clarabel() else {
                    return None;
                };
                let sol = &self.solver.solution;
                let qp = self.fast.as_mut()?;
                let rows = (0..sol.z.len()).filter(|&i| sol.z[i] > sol.s[i]);
                if !qp.crossover(rows, &self.q, &self.b, 50) {
                    return None;
                }
                (qp.x(), it, Some(qp.kkt(&self.q, &self.b)))
            }
        };
        // ½ xᵀ P x + qᵀ x + c₀ with P's block structure: the decision block,
        // then the slack's own diagonal entry.
        let mut obj = self.c0;
        for i in 0..nh {
            let mut px = 0.0;
            for j in 0..nh {
                px += self.p_dec[(i, j)] * x[j];
            }
            obj += 0.5 * x[i] * px + self.q[i] * x[i];
        }
        if self.nx > nh {
            let e = x[nh];
            obj += self.settings.slack_quadratic * e * e + self.q[nh] * e;
        }
        Some(QpAnswer {
            first_move: x[0],
            objective: obj,
            iterations,
            kkt,
        })
    }

    /// Sets the QP's linear term `q`, bounds `b` and constant (as
    /// [`Mpc::last_qp_vectors`] gives them, possibly from another MPC built
    /// for the same model and settings), for [`Mpc::resolve`] on a recorded
    /// QP. Refuses vectors of the wrong length or with a NaN.
    pub fn load_qp(&mut self, q: &[f64], b: &[f64], constant: f64) -> Result<(), SettingsError> {
        if q.len() != self.q.len() || b.len() != self.b.len() {
            return Err(SettingsError::Model(format!(
                "a recorded QP has {} linear terms and {} bounds, this MPC {} and {}",
                q.len(),
                b.len(),
                self.q.len(),
                self.b.len()
            )));
        }
        if let Some(bad) = q.iter().chain(b).chain([&constant]).find(|v| v.is_nan()) {
            return Err(SettingsError::Model(format!(
                "a recorded QP has a non-number entry ({bad})"
            )));
        }
        self.q.copy_from_slice(q);
        self.b.copy_from_slice(b);
        self.c0 = constant;
        Ok(())
    }

    /// The last step's linear term `q`, bounds `b` (of `A x ≤ b`; the
    /// matrices are in [`Mpc::last_qp`]) and constant term `c₀`.
    pub fn last_qp_vectors(&self) -> (&[f64], &[f64], f64) {
        (&self.q, &self.b, self.c0)
    }

    /// Whether the bounds admit only Δ = 0: with every earlier move at 0,
    /// move j is bounded above by min(Δ⁺_j, u_max − u_prev) and below by
    /// −min(−Δ⁻_j, u_prev − u_min); both 0 for every j pins the plan.
    /// Room below 1e-9 of the input range counts as none (a sliver of a
    /// feasible set is as hard for the solvers as a point).
    fn pinned(&self) -> bool {
        let (nh, b) = (self.nh, &self.b);
        let tol = 1e-9 * (self.u_max - self.u_min).abs().max(1.0);
        (0..nh).all(|j| b[j].min(b[2 * nh + j]) <= tol && b[nh + j].min(b[3 * nh + j]) <= tol)
    }

    /// Whether `self.delta` (with slack 0) satisfies every row `A x ≤ b`.
    fn feasible(&self) -> bool {
        let nh = self.nh;
        let mut cum = 0.0;
        for j in 0..nh {
            let d = self.delta[j];
            cum += d;
            // Written so that a NaN fails every row.
            if !(d <= self.b[j]
                && -d <= self.b[nh + j]
                && cum <= self.b[2 * nh + j]
                && -cum <= self.b[3 * nh + j])
            {
                return false;
            }
        }
        if self.settings.output_bounds.is_some() {
            for j in 0..nh {
                let sd = crate::qp::dot(&self.s_rm[j * nh..j * nh + j + 1], &self.delta);
                if !(sd <= self.b[4 * nh + j] && -sd <= self.b[5 * nh + j]) {
                    return false;
                }
            }
        }
        true
    }

    /// The condensed QP of the last step, for tests and diagnostics:
    /// `(P, q, A, b)` dense, with `½xᵀPx + qᵀx` s.t. `Ax ≤ b`.
    pub fn last_qp(&self) -> (DMatrix<f64>, DVector<f64>, DMatrix<f64>, DVector<f64>) {
        let p = csc_to_dense_sym(&build_p(
            &hessian(&self.s_mat, &self.settings, self.r_u),
            &self.settings,
            self.nx,
        ));
        let a = csc_to_dense(&build_a(&self.s_mat, self.nh, self.nx > self.nh));
        (
            p,
            DVector::from_column_slice(&self.q),
            a,
            DVector::from_column_slice(&self.b),
        )
    }

    /// Decision of the last step (Δ, without slack).
    pub fn last_delta(&self) -> &[f64] {
        &self.delta
    }
}

/// Largest decision size for the dense active-set path (its workspace is
/// a few n × n matrices).
pub const MAX_DENSE: usize = 201;

/// Stage weight `w_j`: Q, and Q_N for the last step of the horizon.
fn stage_weight(st: &MpcSettings, j: usize) -> f64 {
    if j + 1 == st.horizon {
        st.q_terminal
    } else {
        st.q
    }
}

/// Stage weights `w_j` (Q, …, Q, Q_N).
fn weights(st: &MpcSettings) -> DVector<f64> {
    DVector::from_fn(st.horizon, |j, _| stage_weight(st, j))
}

/// The weight on Δu² in model-input units: `R` is given for Δs, and Δu is
/// measured in units of s at full scale, `R_u = R (s_max / u(s_max))²` (1 for
/// `identity`, 1/s_max² for `signed-square`).
pub(crate) fn input_weight(st: &MpcSettings, map: InputMap) -> f64 {
    let s_scale = st.limits.s_max.abs().max(st.limits.s_min.abs());
    let u_scale = map.apply(s_scale).abs();
    if s_scale > 0.0 && u_scale > 0.0 {
        st.r * (s_scale / u_scale).powi(2)
    } else {
        st.r
    }
}

/// Multiple of the multipliers' bound used as the exact ℓ1 slack penalty.
const EXACT_PENALTY_FACTOR: f64 = 2.0;

/// How far the slack's penalty is raised past the multipliers a soft
/// optimum shows, and how many times at most in a step.
const PENALTY_RAISE: f64 = 10.0;
const MAX_PENALTY_RAISES: usize = 6;

/// Largest condition number (estimated from the Cholesky factor) of the
/// decision Hessian a model may give.
pub const MAX_CONDITION: f64 = 1e13;

/// Every built matrix must be finite (a model with huge entries overflows).
fn check_matrices(mats: &[(&str, &DMatrix<f64>)]) -> Result<(), SettingsError> {
    for (name, m) in mats {
        if let Some(bad) = m.iter().find(|x| !x.is_finite()) {
            return Err(SettingsError::Model(format!(
                "the MPC matrix {name} has a non-finite entry ({bad}): the model's entries are too large"
            )));
        }
        let big = m.iter().fold(0.0f64, |a, x| a.max(x.abs()));
        if big > 1e100 {
            return Err(SettingsError::Model(format!(
                "the MPC matrix {name} has an entry of magnitude {big:e}: the model's entries are too large"
            )));
        }
    }
    Ok(())
}

/// The decision Hessian must be positive definite and reasonably
/// conditioned; returns L⁻¹ (row-major) of its Cholesky factor.
fn check_conditioning(p: &DMatrix<f64>) -> Result<Vec<f64>, SettingsError> {
    let n = p.nrows();
    let rm: Vec<f64> = (0..n * n).map(|i| p[(i / n, i % n)]).collect();
    let Some((inv, lo, hi)) = crate::qp::cholesky_inverse(&rm, n) else {
        return Err(SettingsError::Model(
            "the MPC Hessian is not positive definite".into(),
        ));
    };
    let cond = (hi / lo).powi(2);
    if !(cond.is_finite() && cond <= MAX_CONDITION) {
        return Err(SettingsError::Model(format!(
            "the MPC Hessian's condition number (about {cond:e}) exceeds {MAX_CONDITION:e}"
        )));
    }
    Ok(inv)
}

/// `P = 2 (Sᵀ W S + R_u I)`. `S` is lower triangular Toeplitz (`S_{jl} =
/// c_{j−l}`, the step response) and `W` is `Q` but for its last entry
/// `Q_N`, so `T = Sᵀ W S` follows its diagonals from the bottom right,
/// `T_{ab} = T_{a+1,b+1} + (Q − Q_N) c_{Nh−2−a} c_{Nh−2−b} + Q_N c_{Nh−1−a} c_{Nh−1−b}`
/// with `T_{Nh−1,b} = Q_N c_0 c_{Nh−1−b}`: O(Nh²), sums of the same terms as
/// the product.
fn hessian(s_mat: &DMatrix<f64>, st: &MpcSettings, r_u: f64) -> DMatrix<f64> {
    let nh = s_mat.nrows();
    let c: Vec<f64> = (0..nh).map(|j| s_mat[(j, 0)]).collect();
    let (q, qn) = (st.q, st.q_terminal);
    let mut t = DMatrix::zeros(nh, nh);
    for b in 0..nh {
        t[(nh - 1, b)] = qn * c[0] * c[nh - 1 - b];
    }
    for a in (0..nh.saturating_sub(1)).rev() {
        t[(a, nh - 1)] = qn * c[nh - 1 - a] * c[0];
        for b in (a..nh - 1).rev() {
            t[(a, b)] = t[(a + 1, b + 1)]
                + (q - qn) * c[nh - 2 - a] * c[nh - 2 - b]
                + qn * c[nh - 1 - a] * c[nh - 1 - b];
        }
    }
    let mut p = DMatrix::zeros(nh, nh);
    for a in 0..nh {
        for b in a..nh {
            let v = 2.0 * t[(a, b)];
            p[(a, b)] = v;
            p[(b, a)] = v;
        }
        p[(a, a)] += 2.0 * r_u;
    }
    p
}

/// `P` (upper triangle) for the decision `[Δ; ε]`.
fn build_p(p_dec: &DMatrix<f64>, st: &MpcSettings, nx: usize) -> CscMatrix<f64> {
    let nh = p_dec.nrows();
    let mut full = DMatrix::zeros(nx, nx);
    full.view_mut((0, 0), (nh, nh)).copy_from(p_dec);
    if nx > nh {
        full[(nh, nh)] = 2.0 * st.slack_quadratic;
    }
    dense_to_csc(&full.upper_triangle())
}

/// Constraint rows `[I; −I; L; −L]` (+ `[S −1; −S −1; 0 −1]`).
fn build_a(s_mat: &DMatrix<f64>, nh: usize, soft: bool) -> CscMatrix<f64> {
    dense_to_csc(&constraint_rows(s_mat, nh, soft))
}

/// [`build_a`]'s rows, dense.
pub(crate) fn constraint_rows(s_mat: &DMatrix<f64>, nh: usize, soft: bool) -> DMatrix<f64> {
    let nx = nh + usize::from(soft);
    let m = 4 * nh + if soft { 2 * nh + 1 } else { 0 };
    let mut a = DMatrix::zeros(m, nx);
    for j in 0..nh {
        a[(j, j)] = 1.0;
        a[(nh + j, j)] = -1.0;
        for l in 0..=j {
            a[(2 * nh + j, l)] = 1.0;
            a[(3 * nh + j, l)] = -1.0;
            if soft {
                a[(4 * nh + j, l)] = s_mat[(j, l)];
                a[(5 * nh + j, l)] = -s_mat[(j, l)];
            }
        }
    }
    if soft {
        for r in 4 * nh..6 * nh + 1 {
            a[(r, nh)] = -1.0;
        }
    }
    a
}

fn dense_to_csc(d: &DMatrix<f64>) -> CscMatrix<f64> {
    let mut colptr = vec![0];
    let mut rowval = Vec::new();
    let mut nzval = Vec::new();
    for j in 0..d.ncols() {
        for i in 0..d.nrows() {
            if d[(i, j)] != 0.0 {
                rowval.push(i);
                nzval.push(d[(i, j)]);
            }
        }
        colptr.push(rowval.len());
    }
    CscMatrix::new(d.nrows(), d.ncols(), colptr, rowval, nzval)
}

fn csc_to_dense(c: &CscMatrix<f64>) -> DMatrix<f64> {
    let mut d = DMatrix::zeros(c.m, c.n);
    for j in 0..c.n {
        for k in c.colptr[j]..c.colptr[j + 1] {
            d[(c.rowval[k], j)] = c.nzval[k];
        }
    }
    d
}

fn csc_to_dense_sym(c: &CscMatrix<f64>) -> DMatrix<f64> {
    let d = csc_to_dense(c);
    let mut s = d.clone();
    for i in 0..d.nrows() {
        for j in 0..d.ncols() {
            if d[(i, j)] != 0.0 {
                s[(j, i)] = d[(i, j)];
            }
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use auvtwin_koopman::{GramAccumulator, InputMap, Lifting};

    /// A first-order plant, v⁺ = 0.99 v + 0.001 s, fitted.
    fn model() -> KoopmanModel {
        let mut acc = GramAccumulator::new(Lifting::random(1, 4, 1.0, 1), InputMap::Identity);
        let mut v = 0.0;
        for k in 0..2000u64 {
            let s = ((k * 7919) % 101) as f64 - 50.0;
            let next = 0.99 * v + 0.001 * s;
            acc.push(&[v], s, &[next]).unwrap();
            v = next;
        }
        KoopmanModel::fit(&mut acc, 1e-6, 0.01).unwrap()
    }

    #[test]
    fn an_infeasible_verdict_is_counted_apart_from_certificate_failures() {
        let mut mpc = Mpc::new(model(), MpcSettings::default()).unwrap();
        let r = vec![1.5; mpc.horizon()];
        let c = mpc.step(0.0, 0.0, &r);
        assert!(!c.infeasible && c.outcome != Outcome::Fallback, "{c:?}");
        // The same QP with the last move's input rows contradicting each
        // other (Σ Δ ≤ −10 and −Σ Δ ≤ −10): no point satisfies them. Both
        // solvers say so; that is not a certificate failure.
        let nh = mpc.horizon();
        mpc.b[3 * nh - 1] = -10.0;
        mpc.b[4 * nh - 1] = -10.0;
        let (outcome, _) = mpc.solve();
        assert_eq!(outcome, None);
        assert!(mpc.step_infeasible);
        assert_eq!(mpc.infeasible_steps(), 1);
        assert_eq!(mpc.certificate_failures(), 0);
    }
}
