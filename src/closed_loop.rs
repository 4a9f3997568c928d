//! The offline closed loop of `auvtwin sim`: the true plant driven by the MPC.

use std::time::Instant;

use anyhow::{Context, Result};
use auvtwin_controller::{Dither, Mpc, MpcSettings, Outcome};
use auvtwin_domain::Reference;
use auvtwin_koopman::KoopmanModel;
use auvtwin_twin::{Plant, PlantConfig};
use serde::Serialize;

/// One row of the closed-loop log.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct SimRow {
    pub k: u64,
    pub t: f64,
    pub v: f64,
    pub r: f64,
    pub s: f64,
    pub ds: f64,
    pub solve_us: f64,
}

/// The figures `sim` prints.
#[derive(Debug, Clone, Serialize)]
pub struct SimReport {
    pub steps: u64,
    pub rmse: f64,
    /// RMSE over the second half of each reference segment.
    pub rmse_settled: f64,
    pub max_abs_u: f64,
    pub max_abs_du: f64,
    /// Commands where the optimiser's answer (shortcut, active set or
    /// clarabel), before the MPC's final clamp, broke a bound on s or Δs by
    /// more than 1e-6.
    pub qp_clamped: u64,
    /// Steps that sent the shifted previous plan (the optimiser failed).
    pub fallbacks: u64,
    pub solve_us_p50: f64,
    pub solve_us_p99: f64,
    /// Percentiles over the steps clarabel solved (shortcut steps excluded).
    pub qp_solve_us_p50: f64,
    pub qp_solve_us_p99: f64,
    pub solver_failures: u64,
    /// Steps answered without a QP (the unconstrained shortcut, or bounds
    /// that pin every move so that holding is the only plan); constrained steps
    /// (`qp_steps`), answered by the certified active-set path or by clarabel.
    pub unconstrained_steps: u64,
    pub qp_steps: u64,
    pub active_set_steps: u64,
    pub clarabel_steps: u64,
    /// Active-set answers that failed the KKT certificate (clarabel solved them).
    pub certificate_failures: u64,
    pub model_input_map: String,
    pub model_lifted_dim: usize,
}

/// Tracking metrics over a log, shared with the services' reports.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Tracking {
    pub rmse: f64,
    pub rmse_settled: f64,
    pub settled_samples: u64,
}

/// Whether time `t` lies in the second half of its reference segment (a
/// segment still running at `t_end` ends there).
pub fn is_settled(reference: &Reference, t: f64, t_end: f64) -> bool {
    let (_, start, end) = reference.segment(t);
    let end = end.min(t_end);
    t >= start + 0.5 * (end - start)
}

/// RMSE, and RMSE over the second half of each reference segment (the
/// segment of the last sample ends at the last sample).
pub fn tracking(reference: &Reference, rows: impl Iterator<Item = (f64, f64)> + Clone) -> Tracking {
    let t_end = rows
        .clone()
        .map(|(t, _)| t)
        .fold(f64::NEG_INFINITY, f64::max);
    let (mut se, mut n, mut ss, mut ns) = (0.0, 0u64, 0.0, 0u64);
    for (t, v) in rows {
        let e = v - reference.at(t);
        se += e * e;
        n += 1;
        if is_settled(reference, t, t_end) {
            ss += e * e;
            ns += 1;
        }
    }
    Tracking {
        rmse: if n > 0 {
            (se / n as f64).sqrt()
        } else {
            f64::NAN
        },
        rmse_settled: if ns > 0 {
            (ss / ns as f64).sqrt()
        } else {
            f64::NAN
        },
        settled_samples: ns,
    }
}

/// p-th percentile (0–100) by nearest rank; NaN for no data.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// How the offline loop feeds the MPC: the reference over the horizon
/// (`preview`) or the current setpoint held; a uniform dither of amplitude
/// `dither` (units of s, inside the bounds, drawn from `seed`) on its
/// commands.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LoopOptions {
    pub preview: bool,
    pub dither: f64,
    pub seed: u64,
}

/// Runs the loop for `steps` steps from the plant's initial state, calling
/// `on_qp(mpc, cmd)` after every constrained step (answered by the
/// active-set path or clarabel), outside the step's timing: the benchmark
/// records that step's QP there for the other optimisers.
pub fn run(
    plant_cfg: &PlantConfig,
    model: KoopmanModel,
    settings: MpcSettings,
    reference: &Reference,
    steps: u64,
    options: LoopOptions,
    mut on_qp: impl FnMut(&mut Mpc, &auvtwin_controller::Command),
) -> Result<(SimReport, Vec<SimRow>)> {
    let map = model.input_map;
    let dim = model.lifted_dim();
    let mut mpc = Mpc::new(model, settings).context("building the MPC")?;
    let mut plant = Plant::new(plant_cfg.clone());
    let dt = plant_cfg.dt;
    let mut preview = vec![0.0; mpc.horizon()];
    let mut rows = Vec::with_capacity(steps as usize + 1);
    let mut times = Vec::with_capacity(steps as usize);
    let mut qp_times = Vec::new();
    let (mut qp_clamped, mut fallbacks) = (0u64, 0u64);
    let (mut unconstrained, mut qp) = (0u64, 0u64);
    let (mut dense, mut clarabel) = (0u64, 0u64);
    let (mut max_u, mut max_du) = (0.0f64, 0.0f64);
    let mut s_prev = plant.s_applied();
    let limits = plant_cfg.limits;
    let mut dither = Dither::new(options.dither, options.seed);
    for _ in 0..steps {
        let k = plant.k();
        let t = plant.t();
        let v = plant.v_measured();
        if options.preview {
            reference.preview(t, dt, &mut preview);
        } else {
            preview.fill(reference.at(t));
        }
        let t0 = Instant::now();
        let cmd = mpc.step(v, s_prev, &preview);
        let us = t0.elapsed().as_secs_f64() * 1e6;
        times.push(us);
        match cmd.outcome {
            Outcome::Unconstrained | Outcome::Pinned => unconstrained += 1,
            Outcome::ActiveSet => {
                qp += 1;
                dense += 1;
                qp_times.push(us);
            }
            Outcome::Solved => {
                qp += 1;
                clarabel += 1;
                qp_times.push(us);
            }
            Outcome::Fallback => fallbacks += 1,
        }
        if matches!(cmd.outcome, Outcome::ActiveSet | Outcome::Solved) {
            on_qp(&mut mpc, &cmd);
        }
        if cmd.clamped && cmd.outcome != Outcome::Fallback {
            qp_clamped += 1;
        }
        let s = match cmd.outcome {
            Outcome::Fallback => cmd.s,
            _ => dither.apply(cmd.s, s_prev, &limits),
        };
        max_u = max_u.max(s.abs());
        max_du = max_du.max((s - s_prev).abs());
        rows.push(SimRow {
            k,
            t,
            v,
            r: reference.at(t),
            s,
            ds: s - s_prev,
            solve_us: us,
        });
        plant.step(s);
        s_prev = s;
    }
    // The final state, for the metrics.
    rows.push(SimRow {
        k: plant.k(),
        t: plant.t(),
        v: plant.v_measured(),
        r: reference.at(plant.t()),
        s: s_prev,
        ds: 0.0,
        solve_us: 0.0,
    });
    let tr = tracking(reference, rows.iter().skip(1).map(|r| (r.t, r.v)));
    times.sort_by(f64::total_cmp);
    qp_times.sort_by(f64::total_cmp);
    let report = SimReport {
        steps,
        rmse: tr.rmse,
        rmse_settled: tr.rmse_settled,
        max_abs_u: max_u,
        max_abs_du: max_du,
        qp_clamped,
        fallbacks,
        solve_us_p50: percentile(&times, 50.0),
        solve_us_p99: percentile(&times, 99.0),
        qp_solve_us_p50: percentile(&qp_times, 50.0),
        qp_solve_us_p99: percentile(&qp_times, 99.0),
        solver_failures: mpc.failures(),
        unconstrained_steps: unconstrained,
        qp_steps: qp,
        active_set_steps: dense,
        clarabel_steps: clarabel,
        certificate_failures: mpc.certificate_failures(),
        model_input_map: map.name().to_string(),
        model_lifted_dim: dim,
    };
    Ok((report, rows))
}

impl std::fmt::Display for SimReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let r = self;
        writeln!(f, "steps         {}", r.steps)?;
        writeln!(
            f,
            "rmse          {:.5} m/s (settled {:.5})",
            r.rmse, r.rmse_settled
        )?;
        writeln!(
            f,
            "max |s|       {:.3}  max |ds| {:.3}  qp_clamped {}  fallbacks {}",
            r.max_abs_u, r.max_abs_du, r.qp_clamped, r.fallbacks
        )?;
        writeln!(
            f,
            "solve         p50 {:.1} us, p99 {:.1} us; {} unconstrained, {} QP ({} active set, {} clarabel, {} certificate failures), {} failures",
            r.solve_us_p50,
            r.solve_us_p99,
            r.unconstrained_steps,
            r.qp_steps,
            r.active_set_steps,
            r.clarabel_steps,
            r.certificate_failures,
            r.solver_failures
        )
    }
}
