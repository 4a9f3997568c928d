//! `auvtwin demo`: every service in one process over one loopback Zenoh peer.

use std::sync::atomic::AtomicU64;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use auvtwin_controller::{ControllerFleetReport, ControllerService, MpcSettings};
use auvtwin_domain::Reference;
use auvtwin_identifier::{IdentConfig, IdentifierFleetReport, IdentifierService};
use auvtwin_node::ZenohArgs;
use auvtwin_twin::{Clock, PlantConfig, TwinReport, TwinService};
use auvtwin_visualizer::{Sinks, VisualizerReport, VisualizerService};
use auvtwin_wire::Vehicles;
use serde::Serialize;

use crate::closed_loop::{is_settled, tracking};
use crate::scenario::{default_reference, Scenario};

/// A shutdown signal that many services can wait on.
#[derive(Debug, Clone)]
pub struct Shutdown(tokio::sync::watch::Receiver<bool>);

/// Triggers a [`Shutdown`].
#[derive(Debug)]
pub struct Trigger(tokio::sync::watch::Sender<bool>);

/// A trigger and the signal it fires.
pub fn shutdown_pair() -> (Trigger, Shutdown) {
    let (tx, rx) = tokio::sync::watch::channel(false);
    (Trigger(tx), Shutdown(rx))
}

impl Trigger {
    pub fn fire(&self) {
        let _ = self.0.send(true);
    }
}

impl Shutdown {
    /// Resolves once the trigger fires (or is dropped).
    pub async fn wait(mut self) {
        while !*self.0.borrow() {
            if self.0.changed().await.is_err() {
                return;
            }
        }
    }
}

/// What the demo runs.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    pub plant: PlantConfig,
    pub duration_s: f64,
    pub clock: Clock,
    pub reference: Reference,
    pub preview: bool,
    /// The fleet: one plant, controller and identifier core per vehicle.
    pub vehicles: Vec<String>,
    /// Each vehicle's drag, thrust and mass scaled by factors in [1 − spread, 1 + spread].
    pub spread: f64,
    pub ident: IdentConfig,
    pub freeze_after_first: bool,
    /// Where the visualizer sends the recording (empty: no visualizer).
    pub sinks: Sinks,
    /// Dither on MPC commands (units of s).
    pub dither: f64,
    /// The MPC (its limits are the plant's).
    pub mpc: MpcSettings,
    /// Scenario name, for the report.
    pub scenario: Option<String>,
    /// Lockstep: the twin waits for this process's workers before each step
    /// (same seed, same run). Off: the loop runs as fast as it can and the
    /// step a model reaches the controller depends on scheduling.
    pub settle: bool,
    /// A progress bar on stderr (when it is a terminal).
    pub progress: bool,
}

/// Fleet ids `auv1` … `auv{n}`.
pub fn fleet_ids(n: usize) -> Vec<String> {
    (1..=n).map(|i| format!("auv{i}")).collect()
}

impl DemoOptions {
    /// The paper's plant, 60 s, lockstep, the paper's reference repeated every 8 s.
    pub fn paper() -> Self {
        let plant = PlantConfig::preset(auvtwin_twin::Preset::Paper);
        DemoOptions {
            plant,
            duration_s: 60.0,
            clock: Clock::Lockstep,
            reference: Reference {
                period: Some(8.0),
                ..Reference::paper()
            },
            preview: false,
            vehicles: vec!["auv1".into()],
            spread: 0.0,
            ident: IdentConfig::default(),
            freeze_after_first: false,
            sinks: Sinks::default(),
            dither: 0.0,
            mpc: MpcSettings::default(),
            scenario: None,
            settle: true,
            progress: false,
        }
    }

    /// The paper's defaults with a scenario's settings over them: its
    /// plant and events, duration, reference (else the plant's default),
    /// identification policy, dither and correction gain.
    pub fn from_scenario(sc: &Scenario) -> Self {
        let mut opts = DemoOptions::paper();
        opts.reference = sc
            .reference
            .clone()
            .unwrap_or_else(|| default_reference(&sc.plant));
        opts.plant = sc.plant.clone();
        opts.duration_s = sc.duration_s.unwrap_or(opts.duration_s);
        opts.ident = sc.ident.clone();
        opts.dither = sc.dither.unwrap_or(opts.dither);
        opts.mpc.disturbance_gain = sc.disturbance_gain.unwrap_or(opts.mpc.disturbance_gain);
        opts.scenario = Some(sc.name.clone());
        opts
    }
}

/// One vehicle's figures in a demo.
#[derive(Debug, Clone, Serialize)]
pub struct VehicleFigures {
    pub vehicle: String,
    pub model_versions: usize,
    pub first_mpc_step: Option<u64>,
    pub rmse_settled: f64,
    pub rmse_settled_before: Option<f64>,
    pub rmse_settled_after: Option<f64>,
    pub recovery_s: Option<f64>,
    pub rmse_settled_after_frozen: Option<f64>,
    pub after_vs_frozen: Option<f64>,
    /// Commands the optimiser's answer needed the controller's final clamp for.
    pub qp_clamped: u64,
    /// Steps that sent the shifted previous plan.
    pub fallbacks: u64,
    /// Commands that arrived at the twin outside the limits (the twin's
    /// own observation, before its clamp).
    pub violations: u64,
    pub late_commands: u64,
    pub failsafe_steps: u64,
}

/// The demo's figures. For a fleet, the tracking figures are the worst over
/// the vehicles (a NaN if any vehicle has none), the counts are totals, and
/// `per_vehicle` has each vehicle's.
#[derive(Debug, Clone, Serialize)]
pub struct DemoReport {
    pub vehicles: usize,
    pub spread: f64,
    /// Steps per vehicle.
    pub steps: u64,
    /// Simulated seconds per vehicle.
    pub simulated_s: f64,
    pub wall_s: f64,
    pub steps_per_s: f64,
    /// Models the identifier published.
    pub model_versions: usize,
    /// Step of the first MPC command (after excitation and the first fit).
    pub first_mpc_step: Option<u64>,
    /// RMSE over the second half of each reference segment, from the first
    /// full segment under MPC to the end.
    pub rmse_settled: f64,
    /// Commands where the optimiser's answer, before the controller's final
    /// clamp, broke a bound on s or Δs by more than 1e-6.
    pub qp_clamped: u64,
    /// Steps that sent the shifted previous plan (the optimiser failed).
    pub fallbacks: u64,
    /// Commands that arrived at the twin outside the limits (what the twin
    /// saw, before its own clamp).
    pub violations: u64,
    pub late_commands: u64,
    pub failsafe_steps: u64,
    pub latency_us_p50: f64,
    pub latency_us_p99: f64,
    pub solve_us_p50: f64,
    pub solve_us_p99: f64,
    /// The saved recording, if any.
    pub recording: Option<String>,
    /// With `--mcap`: the MCAP recording and its message count.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mcap: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mcap_messages: Option<u64>,
    /// Speed samples the visualizer logged (states 0..=steps).
    pub visualized_speed_samples: Option<u64>,
    pub scenario: Option<String>,
    /// Time of the first plant event (s).
    pub event_t: Option<f64>,
    /// Settled RMSE under MPC before the event.
    pub rmse_settled_before: Option<f64>,
    /// Settled RMSE over the last 20 s.
    pub rmse_settled_after: Option<f64>,
    /// From the event until the rolling settled RMSE (over one reference
    /// segment) is back within 1.5× of `rmse_settled_before`.
    pub recovery_s: Option<f64>,
    /// `rmse_settled_after` of the same run with the identifier frozen after
    /// its first model (`--compare`).
    pub rmse_settled_after_frozen: Option<f64>,
    /// rmse_settled_after / rmse_settled_after_frozen.
    pub after_vs_frozen: Option<f64>,
    pub per_vehicle: Vec<VehicleFigures>,
}

impl DemoReport {
    /// Takes the frozen run's figures (`--compare`): each vehicle's ratio,
    /// and the worst of them.
    pub fn compare_with(&mut self, frozen: &DemoReport) {
        for v in &mut self.per_vehicle {
            let f = frozen
                .per_vehicle
                .iter()
                .find(|f| f.vehicle == v.vehicle)
                .and_then(|f| f.rmse_settled_after);
            v.rmse_settled_after_frozen = f;
            v.after_vs_frozen = match (v.rmse_settled_after, f) {
                (Some(x), Some(y)) if y > 0.0 => Some(x / y),
                _ => None,
            };
        }
        self.rmse_settled_after_frozen =
            worst_opt(self.per_vehicle.iter().map(|v| v.rmse_settled_after_frozen));
        self.after_vs_frozen = worst_opt(self.per_vehicle.iter().map(|v| v.after_vs_frozen));
    }
}

/// The largest value, NaN if any is NaN.
fn worst(values: impl Iterator<Item = f64>) -> f64 {
    values.fold(f64::NEG_INFINITY, |a, b| {
        if a.is_nan() || b.is_nan() {
            f64::NAN
        } else {
            a.max(b)
        }
    })
}

/// The largest value, None if any is None (or none at all).
fn worst_opt(values: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let v: Option<Vec<f64>> = values.collect();
    v.filter(|v| !v.is_empty()).map(|v| worst(v.into_iter()))
}

/// Before/after/recovery figures of a run with a plant event.
#[derive(Debug, Clone, Copy)]
pub struct DriftMetrics {
    pub before: f64,
    pub after: f64,
    pub recovery_s: Option<f64>,
}

/// Settled RMSE before `event_t` (from the first full segment after
/// `from_t`), over the last `tail_s` seconds, and the recovery time: the
/// first end τ ≥ event + W of a window (τ − W, τ] of one mean segment length
/// W whose settled RMSE is within 1.5× of before.
pub fn drift_metrics(
    reference: &Reference,
    rows: &[(f64, f64)],
    from_t: f64,
    event_t: f64,
    tail_s: f64,
) -> DriftMetrics {
    let t_end = rows.last().map_or(0.0, |r| r.0);
    let before_rows: Vec<(f64, f64)> = rows.iter().copied().filter(|(t, _)| *t < event_t).collect();
    let before = settled_after(reference, &before_rows, from_t);
    let rmse_where = |lo: f64, hi: f64| -> f64 {
        let (mut se, mut n) = (0.0, 0u64);
        for &(t, v) in rows.iter().filter(|(t, _)| *t > lo && *t <= hi) {
            if is_settled(reference, t, t_end) {
                let e = v - reference.at(t);
                se += e * e;
                n += 1;
            }
        }
        if n > 0 {
            (se / n as f64).sqrt()
        } else {
            f64::NAN
        }
    };
    let after = rmse_where(t_end - tail_s, t_end);
    let span = reference
        .period
        .unwrap_or_else(|| reference.points.last().map_or(1.0, |p| p.0.max(1.0)));
    let w = span / reference.points.len() as f64;
    let recovery_s = rows
        .iter()
        .map(|r| r.0)
        .filter(|t| *t >= event_t + w)
        .find(|&tau| rmse_where(tau - w, tau) <= 1.5 * before)
        .map(|tau| tau - event_t);
    DriftMetrics {
        before,
        after,
        recovery_s,
    }
}

/// Everything a demo run produced.
#[derive(Debug)]
pub struct DemoRun {
    pub report: DemoReport,
    pub twin: TwinReport,
    pub controller: ControllerFleetReport,
    pub identifier: IdentifierFleetReport,
    pub visualizer: Option<VisualizerReport>,
}

/// Settled RMSE from the first reference segment that starts after `from_t`.
pub fn settled_after(reference: &Reference, rows: &[(f64, f64)], from_t: f64) -> f64 {
    let (_, start, end) = reference.segment(from_t);
    let begin = if from_t <= start + 1e-12 { start } else { end };
    tracking(reference, rows.iter().copied().filter(|(t, _)| *t >= begin)).rmse_settled
}

/// Runs twin, identifier and controller on one session until the twin is done.
pub async fn run(opts: &DemoOptions, session: &zenoh::Session) -> Result<DemoRun> {
    run_on(opts, [session, session, session]).await
}

/// As [`run`], each service on its own session: `[twin, identifier, controller]`.
pub async fn run_on(opts: &DemoOptions, sessions: [&zenoh::Session; 3]) -> Result<DemoRun> {
    let [twin_s, ident_s, ctl_s] = sessions;
    let steps = (opts.duration_s / opts.plant.dt).round() as u64;
    let (trigger, shutdown) = shutdown_pair();
    let settings = MpcSettings {
        limits: opts.plant.limits,
        ..opts.mpc.clone()
    };
    let vehicles = Vehicles::List(opts.vehicles.clone());
    let mut ctl = ControllerService::fleet(vehicles.clone(), settings, opts.reference.clone());
    ctl.preview = opts.preview;
    ctl.excitation.seed = opts.plant.seed.wrapping_add(7);
    ctl.freeze_after_first = opts.freeze_after_first;
    ctl.dither = opts.dither;
    let mut idc = IdentifierService::fleet(vehicles.clone(), opts.ident.clone());
    idc.freeze_after_first = opts.freeze_after_first;
    let mut twin = TwinService::fleet(opts.plant.clone(), opts.vehicles.clone());
    twin.spread = opts.spread;
    let stepped = Arc::new(AtomicU64::new(0));
    twin.progress = Some(stepped.clone());
    let _bar = crate::progress::Follow::new(
        stepped,
        steps * opts.vehicles.len() as u64,
        opts.progress,
        match opts.freeze_after_first {
            true => "frozen",
            false => "demo",
        },
    );
    let visualize = !opts.sinks.is_empty();
    if visualize {
        twin.wait_for.push("visualizer".into());
    }
    twin.clock = opts.clock;
    // Every service in this process: in lockstep the twin waits for the
    // identifier's and controller's workers before each step, so the same
    // seed gives the same run.
    twin.settle = opts.settle;
    twin.steps = Some(steps);
    twin.run_id = Some(format!("demo-{}", opts.plant.seed));

    let started = Instant::now();
    let ident_task = {
        let s = shutdown.clone();
        auvtwin_identifier::run(idc, ident_s, s.wait())
    };
    let ctl_task = {
        let s = shutdown.clone();
        auvtwin_controller::run(ctl, ctl_s, s.wait())
    };
    let viz_task = async {
        if visualize {
            let cfg = VisualizerService::new(vehicles.clone(), opts.sinks.clone());
            Some(auvtwin_visualizer::run(cfg, ident_s, shutdown.clone().wait()).await)
        } else {
            None
        }
    };
    let twin_task = async {
        let r = auvtwin_twin::run(twin, twin_s, shutdown.clone().wait()).await;
        // Let the last command and model settle, then stop the others.
        tokio::time::sleep(Duration::from_millis(50)).await;
        trigger.fire();
        r
    };
    let (twin_r, ident_r, ctl_r, viz_r) = tokio::join!(twin_task, ident_task, ctl_task, viz_task);
    let wall_s = started.elapsed().as_secs_f64();
    let twin_r = twin_r.context("twin")?;
    let ident_r = ident_r.context("identifier")?;
    let ctl_r = ctl_r.context("controller")?;
    let viz_r = viz_r.transpose().context("visualizer")?;

    let dt = opts.plant.dt;
    let mut per_vehicle = Vec::with_capacity(opts.vehicles.len());
    for v in &opts.vehicles {
        let tw = twin_r.vehicle(v).context("the twin lost a vehicle")?;
        let c = ctl_r.vehicle(v).context("the controller lost a vehicle")?;
        let id = ident_r.vehicle(v);
        let rows: Vec<(f64, f64)> = tw.log.iter().map(|r| (r.t, r.v)).collect();
        let plant = opts.plant.for_vehicle(v, opts.spread);
        // An event the run does not reach has no before and after.
        let event_t = plant
            .events
            .iter()
            .map(|e| e.at)
            .filter(|&at| at < opts.duration_s)
            .min_by(f64::total_cmp);
        let rmse_settled = match c.first_mpc_step {
            Some(k) => settled_after(&opts.reference, &rows, k as f64 * dt),
            None => f64::NAN,
        };
        let drift = match (event_t, c.first_mpc_step) {
            (Some(ev), Some(k)) => Some(drift_metrics(
                &opts.reference,
                &rows,
                k as f64 * dt,
                ev,
                20.0,
            )),
            _ => None,
        };
        per_vehicle.push(VehicleFigures {
            vehicle: v.clone(),
            model_versions: id.map_or(0, |r| r.published.len()),
            first_mpc_step: c.first_mpc_step,
            rmse_settled,
            rmse_settled_before: drift.map(|d| d.before),
            rmse_settled_after: drift.map(|d| d.after),
            recovery_s: drift.and_then(|d| d.recovery_s),
            rmse_settled_after_frozen: None,
            after_vs_frozen: None,
            qp_clamped: c.qp_clamped,
            fallbacks: c.fallbacks,
            violations: tw.clamped,
            late_commands: tw.late_commands,
            failsafe_steps: tw.failsafe_steps,
        });
    }
    let event_t = opts
        .plant
        .events
        .iter()
        .map(|e| e.at)
        .filter(|&at| at < opts.duration_s)
        .min_by(f64::total_cmp);
    let any_drift = per_vehicle.iter().any(|v| v.rmse_settled_before.is_some());
    let recovery_s = if per_vehicle.iter().all(|v| v.recovery_s.is_some()) {
        worst_opt(per_vehicle.iter().map(|v| v.recovery_s))
    } else {
        None
    };
    let report = DemoReport {
        vehicles: opts.vehicles.len(),
        spread: opts.spread,
        steps: twin_r.steps,
        simulated_s: twin_r.steps as f64 * opts.plant.dt,
        wall_s,
        steps_per_s: twin_r.total_steps as f64 / twin_r.wall_s.max(1e-9),
        model_versions: ident_r.models,
        first_mpc_step: per_vehicle
            .iter()
            .map(|v| v.first_mpc_step)
            .collect::<Option<Vec<u64>>>()
            .and_then(|v| v.into_iter().max()),
        rmse_settled: worst(per_vehicle.iter().map(|v| v.rmse_settled)),
        qp_clamped: ctl_r.qp_clamped,
        fallbacks: ctl_r.fallbacks,
        violations: twin_r.clamped,
        late_commands: twin_r.late_commands,
        failsafe_steps: twin_r.failsafe_steps,
        latency_us_p50: twin_r.latency.percentile(50.0),
        latency_us_p99: twin_r.latency.percentile(99.0),
        solve_us_p50: ctl_r.solve_us.percentile(50.0),
        solve_us_p99: ctl_r.solve_us.percentile(99.0),
        recording: opts.sinks.save.as_ref().map(|p| p.display().to_string()),
        mcap: None,
        mcap_messages: None,
        visualized_speed_samples: viz_r.as_ref().map(|v| v.speed_samples),
        scenario: opts.scenario.clone(),
        event_t: event_t.filter(|_| any_drift),
        rmse_settled_before: worst_opt(per_vehicle.iter().map(|v| v.rmse_settled_before)),
        rmse_settled_after: worst_opt(per_vehicle.iter().map(|v| v.rmse_settled_after)),
        recovery_s,
        rmse_settled_after_frozen: None,
        after_vs_frozen: None,
        per_vehicle,
    };
    Ok(DemoRun {
        report,
        twin: twin_r,
        controller: ctl_r,
        identifier: ident_r,
        visualizer: viz_r,
    })
}

/// The in-process session: a peer on loopback only, multicast scouting off.
pub async fn loopback_session() -> Result<zenoh::Session> {
    Ok(ZenohArgs::loopback(vec!["tcp/127.0.0.1:0".into()], vec![])
        .open()
        .await?)
}

impl std::fmt::Display for DemoReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let r = self;
        if r.vehicles > 1 {
            writeln!(
                f,
                "fleet         {} vehicles, spread {}; tracking figures below are the worst vehicle's",
                r.vehicles, r.spread
            )?;
        }
        writeln!(
            f,
            "demo          {} steps ({:.1} s simulated) per vehicle in {:.2} s wall, {:.0} steps/s",
            r.steps, r.simulated_s, r.wall_s, r.steps_per_s
        )?;
        writeln!(
            f,
            "models        {} published; MPC from step {}",
            r.model_versions,
            r.first_mpc_step.map_or("-".into(), |k| k.to_string())
        )?;
        writeln!(f, "tracking      rmse_settled {:.5} m/s", r.rmse_settled)?;
        if let (Some(ev), Some(b), Some(af)) =
            (r.event_t, r.rmse_settled_before, r.rmse_settled_after)
        {
            writeln!(
                f,
                "plant change  at {ev} s: settled RMSE {b:.5} before, {af:.5} over the last 20 s; recovered in {}",
                r.recovery_s.map_or("(never)".to_string(), |x| format!("{x:.2} s"))
            )?;
        }
        if let (Some(fz), Some(ratio)) = (r.rmse_settled_after_frozen, r.after_vs_frozen) {
            writeln!(f, "frozen model  settled RMSE {fz:.5} over the last 20 s; re-identified / frozen = {ratio:.3}")?;
        }
        writeln!(
            f,
            "safety        qp_clamped {}, fallbacks {}, commands the twin clamped {}, late commands {}, failsafe steps {}",
            r.qp_clamped, r.fallbacks, r.violations, r.late_commands, r.failsafe_steps
        )?;
        writeln!(
            f,
            "latency       state -> command p50 {:.0} us, p99 {:.0} us; solve p50 {:.1} us, p99 {:.1} us",
            r.latency_us_p50, r.latency_us_p99, r.solve_us_p50, r.solve_us_p99
        )?;
        if let Some(p) = &r.recording {
            writeln!(
                f,
                "recording     {p} (view it: pip install rerun-sdk==0.36.3, then rerun {p})"
            )?;
        }
        if let (Some(p), Some(n)) = (&r.mcap, r.mcap_messages) {
            writeln!(
                f,
                "mcap          {p}: {n} messages (Foxglove, `auvtwin replay {p}`)"
            )?;
        }
        if r.vehicles > 1 {
            writeln!(
                f,
                "per vehicle   models  first MPC  rmse_settled  before    after     recovery_s"
            )?;
            let opt = |x: Option<f64>| x.map_or("-".to_string(), |x| format!("{x:.5}"));
            for v in &r.per_vehicle {
                writeln!(
                    f,
                    "  {:<10}  {:>6}  {:>9}  {:>12.5}  {:<8}  {:<8}  {}",
                    v.vehicle,
                    v.model_versions,
                    v.first_mpc_step.map_or("-".into(), |k| k.to_string()),
                    v.rmse_settled,
                    opt(v.rmse_settled_before),
                    opt(v.rmse_settled_after),
                    v.recovery_s.map_or("-".into(), |x| format!("{x:.2}"))
                )?;
            }
        }
        Ok(())
    }
}
