//! The offline closed loop of `auvtwin sim`: one vehicle's twin core and
//! controller core, the controller given a model, wired in a plain loop.

use std::time::{Duration, Instant};

use auvtwin_controller::{
    ControllerCore, ControllerInput, ControllerOutput, ControllerSettings, ExcitationConfig, Mpc,
    MpcSettings, Outcome, SettingsError,
};
use auvtwin_domain::Reference;
use auvtwin_koopman::KoopmanModel;
use auvtwin_twin::{Clock, ClockSettings, PlantConfig, TwinCore, TwinInput, TwinOutput};
use auvtwin_wire::{RpmMsg, StateMsg, VehicleCore};
use serde::Serialize;

use crate::metrics::{percentile, tracking};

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
    /// The controller core's time per command (µs).
    pub solve_us_p50: f64,
    pub solve_us_p99: f64,
    /// Percentiles over the constrained steps (shortcut steps excluded).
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
    /// Steps a solver called the QP infeasible (apart from the above).
    pub infeasible_steps: u64,
    pub model_input_map: String,
    pub model_lifted_dim: usize,
    /// Models the controller refused (a sample time more than
    /// [`auvtwin_controller::DT_TOLERANCE`] off the plant's, say).
    pub models_rejected: u64,
    /// How far the model's sample time is from the plant's, relatively.
    pub model_dt_relative: Option<f64>,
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

/// A loop that cannot run.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("building the MPC")]
    Mpc(#[from] SettingsError),
    #[error("the controller's settings")]
    Settings(#[from] auvtwin_controller::ControllerSettingsError),
    #[error("the twin stopped answering at step {0}")]
    Stalled(u64),
}

/// The controller core's settings for a loop given a model.
pub fn controller_settings(
    settings: MpcSettings,
    reference: &Reference,
    options: LoopOptions,
) -> ControllerSettings {
    ControllerSettings {
        mpc: settings,
        excitation: ExcitationConfig {
            seed: options.seed,
            ..ExcitationConfig::default()
        },
        reference: reference.clone(),
        preview: options.preview,
        freeze_after_first: false,
        dither: options.dither,
        source: "sim".into(),
        model_queries: None,
    }
}

/// The state a twin core has to send, if any.
pub(crate) fn next_state(twin: &mut TwinCore) -> Option<StateMsg> {
    let mut state = None;
    while let Some(out) = twin.poll_output() {
        if let TwinOutput::State(s) = out {
            state = Some(s);
        }
    }
    state
}

/// The command a controller core answers a state with, if any.
pub(crate) fn next_command(ctl: &mut ControllerCore) -> Option<RpmMsg> {
    let mut cmd = None;
    while let Some(out) = ctl.poll_output() {
        if let ControllerOutput::Command(c) = out {
            cmd = Some(c);
        }
    }
    cmd
}

/// Runs the loop for `steps` steps from the plant's initial state.
pub fn run(
    plant_cfg: &PlantConfig,
    model: KoopmanModel,
    settings: MpcSettings,
    reference: &Reference,
    steps: u64,
    options: LoopOptions,
) -> Result<(SimReport, Vec<SimRow>), SimError> {
    let map = model.input_map;
    let dim = model.lifted_dim();
    let core_settings = controller_settings(settings.clone(), reference, options);
    core_settings.validate()?;
    let mpc = Mpc::new(model, settings)?;
    let mut ctl = ControllerCore::with_model("auv1", core_settings, Box::new(mpc));
    let clock = ClockSettings {
        clock: Clock::Lockstep,
        command_timeout: Duration::from_secs(3600),
        steps: Some(steps),
        ..ClockSettings::lockstep(plant_cfg.dt)
    };
    let mut twin = TwinCore::new("auv1", plant_cfg.clone(), "sim", clock, Duration::ZERO);
    let t_start = Instant::now();
    twin.handle_input(TwinInput::Start, t_start);
    let mut rows = Vec::with_capacity(steps as usize + 1);
    let (mut times, mut qp_times) = (Vec::with_capacity(steps as usize), Vec::new());
    let (mut max_u, mut max_du) = (0.0f64, 0.0f64);
    let mut st = next_state(&mut twin).ok_or(SimError::Stalled(0))?;
    for _ in 0..steps {
        let t0 = Instant::now();
        ctl.handle_input(ControllerInput::State(st.clone()), t0);
        let cmd = next_command(&mut ctl).ok_or(SimError::Stalled(st.k))?;
        let us = t0.elapsed().as_secs_f64() * 1e6;
        times.push(us);
        if matches!(
            ctl.last_outcome(),
            Some(Outcome::ActiveSet | Outcome::Solved)
        ) {
            qp_times.push(us);
        }
        max_u = max_u.max(cmd.s.abs());
        max_du = max_du.max(cmd.ds.abs());
        rows.push(SimRow {
            k: st.k,
            t: st.t,
            v: st.v,
            r: reference.at(st.t),
            s: cmd.s,
            ds: cmd.ds,
            solve_us: us,
        });
        twin.handle_input(TwinInput::Command(cmd), Instant::now());
        st = next_state(&mut twin).ok_or(SimError::Stalled(st.k))?;
    }
    // The final state, for the metrics.
    rows.push(SimRow {
        k: st.k,
        t: st.t,
        v: st.v,
        r: reference.at(st.t),
        s: st.s,
        ds: 0.0,
        solve_us: 0.0,
    });
    let tr = tracking(reference, rows.iter().skip(1).map(|r| (r.t, r.v)));
    times.sort_by(f64::total_cmp);
    qp_times.sort_by(f64::total_cmp);
    let c = *ctl.stats();
    let (failures, cert) = ctl
        .mpc()
        .map_or((0, 0), |m| (m.failures(), m.certificate_failures()));
    let report = SimReport {
        steps,
        rmse: tr.rmse,
        rmse_settled: tr.rmse_settled,
        max_abs_u: max_u,
        max_abs_du: max_du,
        qp_clamped: c.qp_clamped,
        fallbacks: c.fallbacks,
        solve_us_p50: percentile(&times, 50.0),
        solve_us_p99: percentile(&times, 99.0),
        qp_solve_us_p50: percentile(&qp_times, 50.0),
        qp_solve_us_p99: percentile(&qp_times, 99.0),
        solver_failures: failures,
        unconstrained_steps: c.unconstrained_steps,
        qp_steps: c.active_set_steps + c.clarabel_steps,
        active_set_steps: c.active_set_steps,
        clarabel_steps: c.clarabel_steps,
        certificate_failures: cert,
        infeasible_steps: c.infeasible_steps,
        model_input_map: map.name().to_string(),
        model_lifted_dim: dim,
        models_rejected: c.models_rejected,
        model_dt_relative: ctl.report().model_dt_relative,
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
