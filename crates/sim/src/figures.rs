//! The demo's report: each vehicle's tracking, its recovery after a plant
//! change, the safety counts, from the cores' own reports (whether they ran
//! in the offline loop or as services over Zenoh).

use auvtwin_controller::ControllerVehicleReport;
use auvtwin_identifier::{AlarmRecord, IdentifierVehicleReport};
use auvtwin_twin::TwinVehicleReport;
use auvtwin_wire::HealthMsg;
use auvtwin_wire::Histogram;
use serde::Serialize;

use crate::metrics::{drift_metrics, settled_after, worst, worst_opt};
use crate::mission::MissionSettings;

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
    /// The identifier's drift alarms.
    pub alarms: Vec<AlarmRecord>,
    /// Alarms before the plant's first event (all of them without one).
    pub false_alarms: u64,
    /// From the event to the first alarm after it, and that alarm's change
    /// point minus the event (s).
    pub alarm_delay_s: Option<f64>,
    pub change_point_error_s: Option<f64>,
    /// From the event to the publication of the first model after it (s).
    pub model_after_event_s: Option<f64>,
    /// The newest health fit.
    pub health: Option<HealthMsg>,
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
    /// Drift alarms before the event (all of them without one), over the fleet.
    pub false_alarms: u64,
    /// The worst vehicle's delay from the event to its first alarm, and
    /// the worst |change point − event| (s).
    pub alarm_delay_s: Option<f64>,
    pub change_point_error_s: Option<f64>,
    /// The worst vehicle's delay from the event to its first new model (s).
    pub model_after_event_s: Option<f64>,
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

/// The demo's report from each vehicle's reports (in the order of
/// `settings.vehicles`), the run's wall time, and the twin's.
pub fn figures(
    settings: &MissionSettings,
    scenario: Option<String>,
    twin: &[TwinVehicleReport],
    controller: &[ControllerVehicleReport],
    identifier: &[IdentifierVehicleReport],
    wall_s: f64,
) -> DemoReport {
    let dt = settings.plant.dt;
    let find = |v: &str| {
        (
            twin.iter().find(|r| r.vehicle == v),
            controller.iter().find(|r| r.vehicle == v),
            identifier.iter().find(|r| r.vehicle == v),
        )
    };
    let mut per_vehicle = Vec::with_capacity(settings.vehicles.len());
    for v in &settings.vehicles {
        let (Some(tw), Some(c), id) = find(v) else {
            continue;
        };
        let rows: Vec<(f64, f64)> = tw.log.iter().map(|r| (r.t, r.v)).collect();
        let plant = settings.plant.for_vehicle(v, settings.spread);
        // An event the run does not reach has no before and after.
        let event_t = plant
            .events
            .iter()
            .map(|e| e.at)
            .filter(|&at| at < settings.duration_s)
            .min_by(f64::total_cmp);
        let rmse_settled = match c.first_mpc_step {
            Some(k) => settled_after(&settings.reference, &rows, k as f64 * dt),
            None => f64::NAN,
        };
        let drift = match (event_t, c.first_mpc_step) {
            (Some(ev), Some(k)) => Some(drift_metrics(
                &settings.reference,
                &rows,
                k as f64 * dt,
                ev,
                20.0,
            )),
            _ => None,
        };
        let alarms = id.map_or(Vec::new(), |r| r.alarms.clone());
        let first_after = event_t.and_then(|ev| alarms.iter().find(|a| a.t >= ev).map(|a| (ev, a)));
        let model_after_event_s = event_t.and_then(|ev| {
            id.and_then(|r| {
                r.published
                    .iter()
                    .map(|p| p.k as f64 * dt)
                    .find(|&t| t > ev)
                    .map(|t| t - ev)
            })
        });
        per_vehicle.push(VehicleFigures {
            false_alarms: alarms
                .iter()
                .filter(|a| event_t.is_none_or(|ev| a.t < ev))
                .count() as u64,
            alarm_delay_s: first_after.map(|(ev, a)| a.t - ev),
            change_point_error_s: first_after.map(|(ev, a)| a.change_t - ev),
            model_after_event_s,
            health: id.and_then(|r| r.health.clone()),
            alarms,
            vehicle: v.clone(),
            model_versions: id.map_or(0, |r| r.published.len()),
            first_mpc_step: c.first_mpc_step,
            rmse_settled,
            rmse_settled_before: drift.map(|d| d.before),
            rmse_settled_after: drift.map(|d| d.after),
            recovery_s: drift.and_then(|d| d.recovery_s),
            rmse_settled_after_frozen: None,
            after_vs_frozen: None,
            qp_clamped: c.stats.qp_clamped,
            fallbacks: c.stats.fallbacks,
            violations: tw.stats.clamped,
            late_commands: tw.stats.late_commands,
            failsafe_steps: tw.stats.failsafe_steps,
        });
    }
    let event_t = settings
        .plant
        .events
        .iter()
        .map(|e| e.at)
        .filter(|&at| at < settings.duration_s)
        .min_by(f64::total_cmp);
    let any_drift = per_vehicle.iter().any(|v| v.rmse_settled_before.is_some());
    let recovery_s = if per_vehicle.iter().all(|v| v.recovery_s.is_some()) {
        worst_opt(per_vehicle.iter().map(|v| v.recovery_s))
    } else {
        None
    };
    let (mut latency, mut solve) = (Histogram::default(), Histogram::default());
    for r in twin {
        latency.merge(&r.latency);
    }
    for r in controller {
        solve.merge(&r.solve_us);
    }
    let steps = twin.iter().map(|r| r.stats.steps).max().unwrap_or(0);
    let total_steps: u64 = twin.iter().map(|r| r.stats.steps).sum();
    DemoReport {
        vehicles: settings.vehicles.len(),
        spread: settings.spread,
        steps,
        simulated_s: steps as f64 * dt,
        wall_s,
        steps_per_s: total_steps as f64 / wall_s.max(1e-9),
        model_versions: identifier.iter().map(|r| r.published.len()).sum(),
        first_mpc_step: per_vehicle
            .iter()
            .map(|v| v.first_mpc_step)
            .collect::<Option<Vec<u64>>>()
            .and_then(|v| v.into_iter().max()),
        rmse_settled: worst(per_vehicle.iter().map(|v| v.rmse_settled)),
        qp_clamped: per_vehicle.iter().map(|v| v.qp_clamped).sum(),
        fallbacks: per_vehicle.iter().map(|v| v.fallbacks).sum(),
        violations: per_vehicle.iter().map(|v| v.violations).sum(),
        late_commands: per_vehicle.iter().map(|v| v.late_commands).sum(),
        failsafe_steps: per_vehicle.iter().map(|v| v.failsafe_steps).sum(),
        latency_us_p50: latency.percentile(50.0),
        latency_us_p99: latency.percentile(99.0),
        solve_us_p50: solve.percentile(50.0),
        solve_us_p99: solve.percentile(99.0),
        recording: None,
        mcap: None,
        mcap_messages: None,
        visualized_speed_samples: None,
        scenario,
        event_t: event_t.filter(|_| any_drift),
        rmse_settled_before: worst_opt(per_vehicle.iter().map(|v| v.rmse_settled_before)),
        rmse_settled_after: worst_opt(per_vehicle.iter().map(|v| v.rmse_settled_after)),
        recovery_s,
        rmse_settled_after_frozen: None,
        after_vs_frozen: None,
        false_alarms: per_vehicle.iter().map(|v| v.false_alarms).sum(),
        alarm_delay_s: all_worst(per_vehicle.iter().map(|v| v.alarm_delay_s)),
        change_point_error_s: all_worst(
            per_vehicle
                .iter()
                .map(|v| v.change_point_error_s.map(f64::abs)),
        ),
        model_after_event_s: all_worst(per_vehicle.iter().map(|v| v.model_after_event_s)),
        per_vehicle,
    }
}

/// The worst (largest) of figures every vehicle has; None if one lacks it.
fn all_worst(it: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let all: Option<Vec<f64>> = it.collect();
    all.filter(|v| !v.is_empty())
        .and_then(|v| v.into_iter().max_by(f64::total_cmp))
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
        if r.event_t.is_some() || r.false_alarms > 0 || r.alarm_delay_s.is_some() {
            let secs = |x: Option<f64>| x.map_or("(none)".to_string(), |x| format!("{x:.2} s"));
            writeln!(
                f,
                "drift         alarm {} after the change (change point off by {}), first model after it {}; false alarms {}",
                secs(r.alarm_delay_s),
                secs(r.change_point_error_s),
                secs(r.model_after_event_s),
                r.false_alarms
            )?;
        }
        if let Some(h) = r.per_vehicle.first().and_then(|v| v.health.as_ref()) {
            let who = if r.vehicles > 1 {
                format!("{} ", h.vehicle)
            } else {
                String::new()
            };
            writeln!(f, "health        {who}{h}")?;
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
