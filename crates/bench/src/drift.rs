//! `bench drift`: what change detection and the health fit cost the
//! identifier's core, in this process, on the drift demo's stream: the
//! same states through a core without and with them, A-B-B-A.

use std::time::Instant;

use anyhow::{Context, Result};
use auvtwin_identifier::{IdentifierCore, IdentifierInput};
use auvtwin_wire::{StateMsg, VehicleCore};
use serde::Serialize;

/// The figures.
#[derive(Debug, Clone, Serialize)]
pub struct DriftCost {
    pub setup: String,
    /// States fed per run, runs of each kind.
    pub states: u64,
    pub runs: usize,
    /// Core time per state (ns): without and with.
    pub ns_per_state_without: f64,
    pub ns_per_state_with: f64,
    /// With over without.
    pub ratio: f64,
    /// Alarms of one run with them (the stream's change).
    pub alarms: usize,
}

impl std::fmt::Display for DriftCost {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "{}", self.setup)?;
        write!(
            f,
            "  {} states x {} runs each: {:.0} ns per state without, {:.0} ns with ({} alarms): {:.3}x",
            self.states,
            self.runs,
            self.ns_per_state_without,
            self.ns_per_state_with,
            self.alarms,
            self.ratio
        )
    }
}

/// Feeds `states` through one core; returns (seconds, alarms).
fn feed(states: &[StateMsg], settings: &auvtwin_sim::MissionSettings, drift: bool) -> (f64, usize) {
    let mut ident = settings.ident.clone();
    ident.drift.enabled = drift;
    let mut core = IdentifierCore::new("auv1", ident);
    if drift {
        core.set_nominal(settings.plant.vehicle);
    }
    let t0 = Instant::now();
    core.handle_input(IdentifierInput::Activate, t0);
    for st in states {
        core.handle_input(IdentifierInput::State(st.clone()), t0);
        while core.poll_output().is_some() {}
    }
    (t0.elapsed().as_secs_f64(), core.report().alarms.len())
}

/// Runs the comparison `rounds` times (each round A-B-B-A).
pub fn drift_cost(settings: &auvtwin_sim::MissionSettings, rounds: usize) -> Result<DriftCost> {
    let run = auvtwin_sim::mission::run(settings, None, auvtwin_sim::mission::Watch::default())
        .context("the mission whose stream is measured")?;
    let log = &run.twin.first().context("a vehicle")?.log;
    let dt = settings.plant.dt;
    // A state carries the input over the step that led to it.
    let states: Vec<StateMsg> = log
        .windows(2)
        .map(|p| StateMsg::plain("auv1", "bench", p[1].k, dt, p[1].v, p[0].s))
        .collect();
    let (mut without, mut with, mut alarms) = (0.0, 0.0, 0);
    for _ in 0..rounds.max(1) {
        for drift in [false, true, true, false] {
            let (s, a) = feed(&states, settings, drift);
            if drift {
                with += s;
                alarms = a;
            } else {
                without += s;
            }
        }
    }
    let per = |s: f64| s * 1e9 / (2 * rounds.max(1) * states.len()) as f64;
    Ok(DriftCost {
        setup: format!(
            "identifier core, in this process, the drift demo's {} s stream",
            settings.duration_s
        ),
        states: states.len() as u64,
        runs: 2 * rounds.max(1),
        ns_per_state_without: per(without),
        ns_per_state_with: per(with),
        ratio: with / without,
        alarms,
    })
}
