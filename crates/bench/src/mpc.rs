//! `bench mpc`: the MPC's step on the paper's closed loop, the optimiser
//! alone (no controller core around it): every step timed, and every
//! constrained step's QP solved again by clarabel (and OSQP, with the
//! `osqp` feature) and by the exact reference, in the same run.

use std::time::Instant;

use anyhow::{Context, Result};
use auvtwin_controller::{Mpc, MpcSettings, Outcome};
use auvtwin_domain::Reference;
use auvtwin_koopman::KoopmanModel;
use auvtwin_sim::metrics::{percentile, tracking};
use auvtwin_sim::SimReport;
use auvtwin_twin::{Plant, PlantConfig, Preset};
use serde::Serialize;

use crate::paper_model;

/// The paper's closed loop with the MPC alone: the true plant, the
/// reference held over the horizon, each `Mpc::step` timed; `on_qp` after
/// every constrained step, outside the timing (the benchmark records that
/// step's QP there for the other optimisers).
pub fn mpc_loop(
    plant_cfg: &PlantConfig,
    model: KoopmanModel,
    settings: MpcSettings,
    reference: &Reference,
    steps: u64,
    mut on_qp: impl FnMut(&mut Mpc),
) -> Result<SimReport> {
    let (map, dim) = (model.input_map, model.lifted_dim());
    let mut mpc = Mpc::new(model, settings).context("building the MPC")?;
    let mut plant = Plant::new(plant_cfg.clone());
    let mut preview = vec![0.0; mpc.horizon()];
    let (mut times, mut qp_times) = (Vec::with_capacity(steps as usize), Vec::new());
    let mut rows = Vec::with_capacity(steps as usize);
    let (mut counts, mut clamped, mut max_u, mut max_du) = ([0u64; 5], 0, 0.0f64, 0.0f64);
    let mut s_prev = plant.s_applied();
    for _ in 0..steps {
        preview.fill(reference.at(plant.t()));
        let t0 = Instant::now();
        let cmd = mpc.step(plant.v_measured(), s_prev, &preview);
        let us = t0.elapsed().as_secs_f64() * 1e6;
        times.push(us);
        let slot = match cmd.outcome {
            Outcome::Unconstrained | Outcome::Pinned => 0,
            Outcome::ActiveSet => 1,
            Outcome::Solved => 2,
            Outcome::Fallback => 3,
        };
        counts[slot] += 1;
        if matches!(cmd.outcome, Outcome::ActiveSet | Outcome::Solved) {
            qp_times.push(us);
            on_qp(&mut mpc);
        }
        clamped += u64::from(cmd.clamped && cmd.outcome != Outcome::Fallback);
        max_u = max_u.max(cmd.s.abs());
        max_du = max_du.max((cmd.s - s_prev).abs());
        plant.step(cmd.s);
        s_prev = cmd.s;
        rows.push((plant.t(), plant.v_measured()));
    }
    let tr = tracking(reference, rows.iter().copied());
    times.sort_by(f64::total_cmp);
    qp_times.sort_by(f64::total_cmp);
    Ok(SimReport {
        steps,
        rmse: tr.rmse,
        rmse_settled: tr.rmse_settled,
        max_abs_u: max_u,
        max_abs_du: max_du,
        qp_clamped: clamped,
        fallbacks: counts[3],
        solve_us_p50: percentile(&times, 50.0),
        solve_us_p99: percentile(&times, 99.0),
        qp_solve_us_p50: percentile(&qp_times, 50.0),
        qp_solve_us_p99: percentile(&qp_times, 99.0),
        solver_failures: mpc.failures(),
        unconstrained_steps: counts[0],
        qp_steps: counts[1] + counts[2],
        active_set_steps: counts[1],
        clarabel_steps: counts[2],
        certificate_failures: mpc.certificate_failures(),
        infeasible_steps: mpc.infeasible_steps(),
        model_input_map: map.name().to_string(),
        model_lifted_dim: dim,
        models_rejected: 0,
        model_dt_relative: None,
    })
}

/// Per-step MPC timing in the paper's closed loop on the true plant.
#[derive(Debug, Clone, Serialize)]
pub struct MpcFigures {
    /// The default: the shortcut, then the certified active-set path, then clarabel.
    pub with_shortcut: SimReport,
    /// The shortcut, then clarabel on every constrained step.
    pub shortcut_and_clarabel: SimReport,
    /// clarabel on every step.
    pub always_clarabel: SimReport,
}

/// Runs the paper's tracking run `repeats` times over (reference repeated).
pub fn mpc(repeats: u32) -> Result<MpcFigures> {
    let plant = PlantConfig::preset(Preset::Paper);
    let model = paper_model(&plant)?;
    let reference = Reference {
        period: Some(8.0),
        ..Reference::paper()
    };
    let steps = 800 * repeats as u64;
    let run = |shortcut: bool, active_set: bool| {
        let settings = MpcSettings {
            unconstrained_shortcut: shortcut,
            active_set,
            ..MpcSettings::default()
        };
        mpc_loop(&plant, model.clone(), settings, &reference, steps, |_| {})
    };
    Ok(MpcFigures {
        with_shortcut: run(true, true)?,
        shortcut_and_clarabel: run(true, false)?,
        always_clarabel: run(false, false)?,
    })
}

/// The MPC at one horizon in the paper's closed loop: the default path
/// (shortcut, certified active set, clarabel) timed per step, and every
/// constrained step's QP solved again by clarabel (and OSQP, with the
/// `osqp` feature) in the same run.
#[derive(Debug, Clone, Serialize)]
pub struct HorizonFigures {
    pub nh: usize,
    pub steps: u64,
    /// Constrained steps (a bound active), and how they were answered.
    pub qp_steps: u64,
    pub active_set_steps: u64,
    pub clarabel_steps: u64,
    /// The default path's step time on constrained steps (µs).
    pub qp_us_p50: f64,
    pub qp_us_p99: f64,
    /// The same loop with the active-set path started cold (from the
    /// unconstrained minimum) on every constrained step (µs).
    pub cold_qp_us_p50: f64,
    pub cold_qp_us_p99: f64,
    /// clarabel on the same QPs (µs, `update_q` + `update_b` + solve).
    pub clarabel_qp_us_p50: f64,
    pub clarabel_qp_us_p99: f64,
    /// Largest |Δu₀ (default path) − Δu₀ (reference)| over the constrained
    /// steps; the reference is clarabel's answer made exact on its active
    /// set (`QpPath::ClarabelPolished`).
    pub max_abs_diff_first_move: f64,
    /// Largest |f − f_ref| / max(1, |f|, |f_ref|) of the MPC's cost.
    pub max_rel_diff_objective: f64,
    /// Largest |Δu₀ (clarabel as the controller runs it) − Δu₀ (reference)|:
    /// the interior-point answer's own error along flat directions.
    pub clarabel_max_abs_diff_first_move: f64,
    /// Largest relative difference of the MPC's cost between the default
    /// path's answer and clarabel's own (unpolished, independent of the
    /// dense code): the interior point is accurate in the cost if not in
    /// the moves.
    pub clarabel_max_rel_diff_objective: f64,
    /// Constrained steps with no reference answer to compare with.
    pub reference_failures: u64,
    pub certificate_failures: u64,
    /// Building the MPC for a new model (`Mpc::new`), median of 5 (ms).
    pub setup_ms: f64,
    pub rmse_settled: f64,
    pub qp_clamped: u64,
    pub fallbacks: u64,
    /// OSQP 0.6 (its default tolerances 1e-3, warm-started) on the same QPs,
    /// where the binary was built with `--features osqp`, and its first
    /// move's largest distance from the reference.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub osqp_qp_us_p50: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub osqp_qp_us_p99: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub osqp_max_abs_diff_first_move: Option<f64>,
}

/// `bench mpc --json`: one object per horizon, and the three solver modes
/// at the paper's horizon.
#[derive(Debug, Clone, Serialize)]
pub struct MpcBench {
    pub horizons: Vec<HorizonFigures>,
    pub modes: MpcFigures,
}

/// Runs [`mpc`] and one [`HorizonFigures`] per horizon.
pub fn mpc_bench(horizons: &[usize], repeats: u32) -> Result<MpcBench> {
    let plant = PlantConfig::preset(Preset::Paper);
    let model = paper_model(&plant)?;
    let mut out = Vec::with_capacity(horizons.len());
    for &nh in horizons {
        out.push(mpc_horizon(&plant, &model, nh, repeats)?);
    }
    Ok(MpcBench {
        horizons: out,
        modes: mpc(repeats)?,
    })
}

/// One horizon of [`mpc_bench`].
pub fn mpc_horizon(
    plant: &PlantConfig,
    model: &auvtwin_koopman::KoopmanModel,
    nh: usize,
    repeats: u32,
) -> Result<HorizonFigures> {
    use auvtwin_controller::QpPath;
    let settings = MpcSettings {
        horizon: nh,
        ..MpcSettings::default()
    };
    let mut setups = Vec::new();
    for _ in 0..5 {
        let t0 = Instant::now();
        let m = Mpc::new(model.clone(), settings.clone())
            .with_context(|| format!("building the MPC at Nh = {nh}"))?;
        setups.push(t0.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(m);
    }
    setups.sort_by(f64::total_cmp);
    let reference = Reference {
        period: Some(8.0),
        ..Reference::paper()
    };
    // The constrained steps' QPs and the default path's first moves; the
    // other optimisers solve them after the loop, on an MPC built the same
    // way, so that their work does not evict the loop's data from the caches
    // between steps (a controller runs no second solver).
    let mut recorded: Vec<(Vec<f64>, Vec<f64>, f64, f64)> = Vec::new();
    let report = mpc_loop(
        plant,
        model.clone(),
        settings.clone(),
        &reference,
        800 * repeats as u64,
        |mpc| {
            let (q, b, c) = mpc.last_qp_vectors();
            recorded.push((q.to_vec(), b.to_vec(), c, mpc.last_delta()[0]));
        },
    )?;
    let cold = mpc_loop(
        plant,
        model.clone(),
        MpcSettings {
            warm_start: false,
            ..settings.clone()
        },
        &reference,
        800 * repeats as u64,
        |_| {},
    )?;
    let mut mpc = Mpc::new(model.clone(), settings)?;
    let mut clarabel_us = Vec::with_capacity(recorded.len());
    let (mut max_diff, mut max_obj, mut max_raw) = (0.0f64, 0.0f64, 0.0f64);
    let mut max_raw_obj = 0.0f64;
    let mut reference_failures = 0u64;
    #[cfg(feature = "osqp")]
    let mut osqp = osqp_ref::Reference::default();
    for (q, b, c, mine) in &recorded {
        mpc.load_qp(q, b, *c)?;
        // The default path's cost (where its answer was the step's).
        let own = mpc
            .resolve(QpPath::ActiveSet)
            .filter(|a| a.first_move == *mine);
        let t0 = Instant::now();
        let raw = mpc.resolve(QpPath::Clarabel);
        clarabel_us.push(t0.elapsed().as_secs_f64() * 1e6);
        if let (Some(a), Some(raw)) = (&own, &raw) {
            let rel = (a.objective - raw.objective).abs()
                / a.objective.abs().max(raw.objective.abs()).max(1.0);
            max_raw_obj = max_raw_obj.max(rel);
        }
        match mpc.resolve(QpPath::ClarabelPolished) {
            Some(r) => {
                max_diff = max_diff.max((r.first_move - mine).abs());
                if let Some(a) = own {
                    let rel = (a.objective - r.objective).abs()
                        / a.objective.abs().max(r.objective.abs()).max(1.0);
                    max_obj = max_obj.max(rel);
                }
                if let Some(raw) = raw {
                    max_raw = max_raw.max((raw.first_move - r.first_move).abs());
                }
            }
            None => reference_failures += 1,
        }
        #[cfg(feature = "osqp")]
        osqp.solve(&mpc, *mine);
    }
    clarabel_us.sort_by(f64::total_cmp);
    #[cfg(feature = "osqp")]
    let (osqp_p50, osqp_p99, osqp_diff) = osqp.figures();
    #[cfg(not(feature = "osqp"))]
    let (osqp_p50, osqp_p99, osqp_diff) = (None, None, None);
    Ok(HorizonFigures {
        nh,
        steps: report.steps,
        qp_steps: report.qp_steps,
        active_set_steps: report.active_set_steps,
        clarabel_steps: report.clarabel_steps,
        qp_us_p50: report.qp_solve_us_p50,
        qp_us_p99: report.qp_solve_us_p99,
        cold_qp_us_p50: cold.qp_solve_us_p50,
        cold_qp_us_p99: cold.qp_solve_us_p99,
        clarabel_qp_us_p50: percentile(&clarabel_us, 50.0),
        clarabel_qp_us_p99: percentile(&clarabel_us, 99.0),
        max_abs_diff_first_move: max_diff,
        max_rel_diff_objective: max_obj,
        clarabel_max_abs_diff_first_move: max_raw,
        clarabel_max_rel_diff_objective: max_raw_obj,
        reference_failures,
        certificate_failures: report.certificate_failures,
        setup_ms: setups[setups.len() / 2],
        rmse_settled: report.rmse_settled,
        qp_clamped: report.qp_clamped,
        fallbacks: report.fallbacks,
        osqp_qp_us_p50: osqp_p50,
        osqp_qp_us_p99: osqp_p99,
        osqp_max_abs_diff_first_move: osqp_diff,
    })
}

/// OSQP as the outside reference on the benchmark's QPs.
#[cfg(feature = "osqp")]
mod osqp_ref {
    use auvtwin_controller::Mpc;
    use osqp::{CscMatrix, Problem, Settings};
    use std::borrow::Cow;
    use std::time::Instant;

    /// One OSQP problem per horizon, built at the first constrained step
    /// (P and A do not change over a run), warm-started from step to step.
    #[derive(Default)]
    pub struct Reference {
        problem: Option<Problem>,
        us: Vec<f64>,
        max_diff: f64,
    }

    impl std::fmt::Debug for Reference {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.debug_struct("Reference")
                .field("solves", &self.us.len())
                .finish()
        }
    }

    fn csc(d: &nalgebra::DMatrix<f64>, upper: bool) -> CscMatrix<'static> {
        let (mut indptr, mut indices, mut data) = (vec![0], Vec::new(), Vec::new());
        for j in 0..d.ncols() {
            for i in 0..d.nrows() {
                if d[(i, j)] != 0.0 && (!upper || i <= j) {
                    indices.push(i);
                    data.push(d[(i, j)]);
                }
            }
            indptr.push(indices.len());
        }
        CscMatrix {
            nrows: d.nrows(),
            ncols: d.ncols(),
            indptr: Cow::Owned(indptr),
            indices: Cow::Owned(indices),
            data: Cow::Owned(data),
        }
    }

    impl Reference {
        /// Solves the last step's QP, timing the updates and the solve, and
        /// compares the first move with `mine`.
        pub fn solve(&mut self, mpc: &Mpc, mine: f64) {
            if self.problem.is_none() {
                let (p, q, a, b) = mpc.last_qp();
                // OSQP as it is usually run (its default tolerances 1e-3,
                // no polishing), warm-started from the previous answer.
                let settings = Settings::default().verbose(false).warm_start(true);
                let l = vec![-f64::INFINITY; b.len()];
                match Problem::new(
                    csc(&p, true),
                    q.as_slice(),
                    csc(&a, false),
                    &l,
                    b.as_slice(),
                    &settings,
                ) {
                    Ok(pr) => self.problem = Some(pr),
                    Err(_) => return,
                }
            }
            let Some(pr) = self.problem.as_mut() else {
                return;
            };
            let (q, b, _) = mpc.last_qp_vectors();
            let t0 = Instant::now();
            pr.update_lin_cost(q);
            pr.update_upper_bound(b);
            let first = pr.solve().x().map(|x| x[0]);
            self.us.push(t0.elapsed().as_secs_f64() * 1e6);
            match first {
                Some(x0) => self.max_diff = self.max_diff.max((x0 - mine).abs()),
                None => self.max_diff = f64::INFINITY,
            }
        }

        pub fn figures(mut self) -> (Option<f64>, Option<f64>, Option<f64>) {
            if self.us.is_empty() {
                return (None, None, None);
            }
            self.us.sort_by(f64::total_cmp);
            (
                Some(auvtwin_sim::metrics::percentile(&self.us, 50.0)),
                Some(auvtwin_sim::metrics::percentile(&self.us, 99.0)),
                Some(self.max_diff),
            )
        }
    }
}

impl std::fmt::Display for MpcBench {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for h in &self.horizons {
            let osqp = match (h.osqp_qp_us_p50, h.osqp_qp_us_p99) {
                (Some(a), Some(b)) => format!("; osqp p50 {a:.1} us, p99 {b:.1} us"),
                _ => String::new(),
            };
            writeln!(
                f,
                "Nh = {:<4} {} constrained of {} steps ({} active set, {} clarabel, {} certificate failures): p50 {:.1} us, p99 {:.1} us (cold start {:.1}, {:.1}); clarabel same QPs p50 {:.1} us, p99 {:.1} us{osqp}; vs the reference max |first move diff| {:.1e} (clarabel's own {:.1e}), cost rel diff {:.1e}, {} without reference; set-up {:.2} ms",
                h.nh, h.qp_steps, h.steps, h.active_set_steps, h.clarabel_steps, h.certificate_failures, h.qp_us_p50, h.qp_us_p99, h.cold_qp_us_p50, h.cold_qp_us_p99, h.clarabel_qp_us_p50, h.clarabel_qp_us_p99, h.max_abs_diff_first_move, h.clarabel_max_abs_diff_first_move, h.max_rel_diff_objective, h.reference_failures, h.setup_ms
            )?;
        }
        let m = &self.modes;
        for (name, r) in [
            ("shortcut + active set", &m.with_shortcut),
            ("shortcut + clarabel", &m.shortcut_and_clarabel),
            ("always clarabel", &m.always_clarabel),
        ] {
            writeln!(
                f,
                "{name:<22} {} steps: per step p50 {:.1} us, p99 {:.1} us; constrained steps ({}: {} active set, {} clarabel, {} certificate failures) p50 {:.1} us, p99 {:.1} us; rmse_settled {:.5}, qp_clamped {}, fallbacks {}",
                r.steps, r.solve_us_p50, r.solve_us_p99, r.qp_steps, r.active_set_steps, r.clarabel_steps, r.certificate_failures, r.qp_solve_us_p50, r.qp_solve_us_p99, r.rmse_settled, r.qp_clamped, r.fallbacks
            )?;
        }
        Ok(())
    }
}
