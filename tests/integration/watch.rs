//! The identifier as the vehicle's twin (issue 30): change detection on the
//! model in use, an immediate refit after the change, and the physics
//! fitted back as ratios, on the lockstep mission (the demo's own cores).

use auvtwin_identifier::AlarmRecord;
use auvtwin_sim::mission::{self, Mission, MissionSettings, Watch};
use auvtwin_wire::{decode, DriftMsg, HealthMsg};

use super::support::*;

/// A mission's run, with every drift and health message it published.
struct Watched {
    run: Mission,
    drift: Vec<DriftMsg>,
    health: Vec<HealthMsg>,
}

fn watched(settings: &MissionSettings) -> Watched {
    let (mut drift, mut health) = (Vec::new(), Vec::new());
    let mut observe = |key: &str, bytes: &[u8]| {
        if key.ends_with("/drift") {
            drift.push(decode::<DriftMsg>(bytes).expect("a drift message that decodes"));
        } else if key.ends_with("/health") {
            health.push(decode::<HealthMsg>(bytes).expect("a health message that decodes"));
        }
    };
    let run = mission::run(settings, Some(&mut observe), Watch::default()).expect("the mission");
    Watched { run, drift, health }
}

fn scenario(args: &[&str]) -> MissionSettings {
    let mut all = vec!["demo", "--no-rrd"];
    all.extend_from_slice(args);
    demo_args(&all).mission
}

fn alarms(w: &Watched) -> &[AlarmRecord] {
    &w.run.identifier[0].alarms
}

/// The first health message at or after `t`.
fn health_at(w: &Watched, t: f64) -> &HealthMsg {
    w.health
        .iter()
        .find(|h| h.t >= t)
        .unwrap_or_else(|| panic!("no health message after {t} s"))
}

/// Settled RMSE over [from, to] of the twin's log.
fn settled_between(settings: &MissionSettings, w: &Watched, from: f64, to: f64) -> f64 {
    let rows: Vec<(f64, f64)> = w.run.twin[0]
        .log
        .iter()
        .filter(|r| r.t <= to)
        .map(|r| (r.t, r.v))
        .collect();
    auvtwin_sim::settled_after(&settings.reference, &rows, from)
}

#[test]
fn the_drift_demo_alarms_at_the_change_refits_at_once_and_reads_drag_and_thrust_back() {
    let _serial = SERIAL.blocking_lock();
    let settings = scenario(&[]);
    let w = watched(&settings);
    let alarms = alarms(&w);
    // No alarm before the change at 30 s; the first after it within the
    // target (README: 0.47 s, change point 30.01 s).
    assert!(alarms.iter().all(|a| a.t >= 30.0), "{alarms:?}");
    let first = alarms.first().expect("an alarm after the change");
    assert!(
        first.t - 30.0 <= 0.5,
        "alarm {} s after the change",
        first.t - 30.0
    );
    assert!(
        (first.change_t - 30.0).abs() <= 0.2,
        "change point {}",
        first.change_t
    );
    assert!(w.run.identifier[0].stats.drift_alarms >= 1);
    // The first model fitted after the change is published within 1 s
    // (README: 0.76 s; about 2 s on the schedule alone).
    let id = &w.run.identifier[0];
    let after = id
        .published
        .iter()
        .map(|p| p.k as f64 * 0.01)
        .find(|&t| t > 30.0)
        .expect("a model after the change");
    assert!(
        after - 30.0 <= 1.0,
        "first model {} s after the change",
        after - 30.0
    );
    assert!(id.stats.models_after_change >= 1);
    // While alarmed, a drift message every step, naming the change point;
    // otherwise one a second.
    let episode: Vec<&DriftMsg> = w
        .drift
        .iter()
        .filter(|d| d.alarm && d.change_k == Some(first.change_k))
        .collect();
    assert_eq!(episode.first().map(|d| d.k), Some(first.k), "{episode:?}");
    assert!(episode.len() >= 10, "{} alarmed messages", episode.len());
    assert!(
        episode.windows(2).all(|p| p[1].k == p[0].k + 1),
        "{episode:?}"
    );
    let quiet_before: Vec<&DriftMsg> = w.drift.iter().filter(|d| d.t < 30.0).collect();
    assert!(quiet_before
        .windows(2)
        .all(|p| p[1].t - p[0].t >= 0.999 && !p[1].alarm));
    // 10 s after the change the health fit reads drag x1.6 and thrust x0.7
    // within 5 %, as drag and thrust (not mass), and the truth is inside
    // its intervals or within 5 % of them.
    let h = health_at(&w, 40.0);
    assert!((h.drag_ratio / 1.6 - 1.0).abs() <= 0.05, "{h:?}");
    assert!((h.thrust_ratio / 0.7 - 1.0).abs() <= 0.05, "{h:?}");
    assert_eq!(h.explanation, "drag_thrust", "{h:?}");
    assert!(h.in_family, "{h:?}");
    assert!(
        h.ci95.thrust[0] <= 0.7 * 1.05 && 0.7 * 0.95 <= h.ci95.thrust[1],
        "{h:?}"
    );
    // Before the change it reads the nominal plant.
    let h0 = health_at(&w, 25.0);
    assert!(
        (h0.drag_ratio - 1.0).abs() <= 0.1 && (h0.thrust_ratio - 1.0).abs() <= 0.05,
        "{h0:?}"
    );
    // Tracking over 30–40 s no worse than the schedule alone gives.
    let mut schedule = settings.clone();
    schedule.ident.drift.enabled = false;
    let s = watched(&schedule);
    assert!(s.drift.is_empty() && s.health.is_empty());
    let (with, without) = (
        settled_between(&settings, &w, 30.0, 40.0),
        settled_between(&schedule, &s, 30.0, 40.0),
    );
    eprintln!(
        "drift demo: alarm {:.2} s after the change, change point {:.2} s, first model {:.2} s after; \
         at {:.1} s drag x{:.3} thrust x{:.3}; 30-40 s settled RMSE {with:.5} (schedule alone {without:.5})",
        first.t - 30.0,
        first.change_t,
        after - 30.0,
        h.t,
        h.drag_ratio,
        h.thrust_ratio
    );
    assert!(
        with <= 1.05 * without,
        "30–40 s settled RMSE {with} against {without} on the schedule"
    );
}

#[test]
fn a_stationary_vehicle_raises_no_alarm_for_an_hour() {
    let _serial = SERIAL.blocking_lock();
    // The drift scenario's vehicle and policy without its events, one
    // simulated hour in lockstep (the README's 10 h figure is `bench`'s).
    let mut settings = scenario(&["--duration", "3600"]);
    settings.plant.events.clear();
    let w = watched(&settings);
    assert_eq!(alarms(&w), &[][..], "false alarms on a stationary plant");
    assert!(w.drift.len() >= 3500, "{} drift messages", w.drift.len());
    let h = w.health.last().expect("health");
    assert!(
        (h.thrust_ratio - 1.0).abs() <= 0.02 && (h.drag_ratio - 1.0).abs() <= 0.1,
        "{h:?}"
    );
}

#[test]
fn a_payload_reads_as_mass_and_propeller_wear_as_thrust() {
    let _serial = SERIAL.blocking_lock();
    let w = watched(&scenario(&["--scenario", "payload"]));
    assert!(alarms(&w).iter().all(|a| a.t >= 30.0), "{:?}", alarms(&w));
    assert!(!alarms(&w).is_empty(), "no alarm after the payload change");
    let h = w.health.last().expect("health");
    assert!((h.mass_ratio / 1.3 - 1.0).abs() <= 0.05, "{h:?}");
    assert_eq!(h.explanation, "mass", "{h:?}");

    let w = watched(&scenario(&["--scenario", "lrauv-wear"]));
    let h = w.health.last().expect("health");
    assert!((h.thrust_ratio / 0.6 - 1.0).abs() <= 0.05, "{h:?}");
    assert_eq!(h.explanation, "thrust", "{h:?}");
}

#[test]
fn a_vehicle_outside_the_family_widens_its_intervals_and_says_so() {
    let _serial = SERIAL.blocking_lock();
    // A slow unmodelled force (a current, ±25 N over 10 s) on the
    // stationary plant: the residuals of the fit are correlated.
    let mut settings = scenario(&["--duration", "60"]);
    settings.plant.events.clear();
    let plain = watched(&settings);
    settings.plant.disturbance.amplitude = 25.0;
    settings.plant.disturbance.period = 10.0;
    let pushed = watched(&settings);
    let (a, b) = (plain.health.last().unwrap(), pushed.health.last().unwrap());
    assert!(a.in_family, "{a:?}");
    assert!(
        !b.in_family && b.note.contains("outside the grey-box family"),
        "{b:?}"
    );
    let width = |h: &HealthMsg| h.ci95.drag[1] - h.ci95.drag[0];
    assert!(width(b) > 2.0 * width(a), "{a:?} {b:?}");
}

#[test]
fn states_with_gaps_and_a_model_with_no_scale_are_watched_without_false_alarms() {
    let _serial = SERIAL.blocking_lock();
    use auvtwin_identifier::{IdentSettings, IdentifierCore, IdentifierInput, IdentifierOutput};
    use auvtwin_wire::{StateMsg, VehicleCore};
    use std::time::Instant;
    // The drift scenario's stream, every 37th state lost: gaps end the
    // detector's long windows and the health fit's intervals, they raise
    // nothing.
    let mut settings = scenario(&["--duration", "60"]);
    settings.plant.events.clear();
    let clean = watched(&settings);
    let rows = &clean.run.twin[0].log;
    // A state carries the input over the step that led to it; the log's
    // row, the input over the step after it.
    let mut states: Vec<StateMsg> = rows
        .windows(2)
        .map(|p| StateMsg::plain("auv1", "r1", p[1].k, 0.01, p[1].v, p[0].s))
        .collect();
    states.retain(|s| s.k % 37 != 0);
    let mut core = IdentifierCore::new("auv1", settings.ident.clone());
    core.set_nominal(settings.plant.vehicle);
    core.handle_input(IdentifierInput::Activate, Instant::now());
    // A model with no held-out residual scale in use from the start: the
    // detector measures one and says so.
    let mut bare = clean.run.identifier[0].model.clone().expect("a model");
    bare.provenance.residual_scale = None;
    bare.version = 1000;
    core.handle_input(IdentifierInput::Seen(bare), Instant::now());
    let mut scales = Vec::new();
    for st in states {
        core.handle_input(IdentifierInput::State(st), Instant::now());
        while let Some(out) = core.poll_output() {
            if let IdentifierOutput::Drift(d) = out {
                scales.push((d.model_version, d.scale));
            }
        }
    }
    let r = core.report();
    assert_eq!(r.alarms, vec![], "alarms from gaps");
    assert!(
        scales.iter().any(|(v, s)| *v == 1000 && s == "estimated"),
        "{scales:?}"
    );
    assert!(r.health.is_some());
    let _ = IdentSettings::default();
}
