//! The lockstep mission of the demo without a network: each vehicle's twin,
//! controller and identifier cores wired to each other in a plain loop, in
//! the order in which the services, settled step by step, would see them — the
//! controller answers state k; the identifier takes state k and may
//! publish a model fitted on it; that model reaches the controller before
//! state k + 1. The same seed gives the same run, bit for bit, whatever the
//! host is doing: nothing here is scheduled or global.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use auvtwin_controller::{
    ControllerCore, ControllerInput, ControllerSettings, ControllerVehicleReport, Mpc, MpcSettings,
    Refusal,
};
use auvtwin_domain::Reference;
use auvtwin_identifier::{
    IdentSettings, IdentifierCore, IdentifierInput, IdentifierOutput, IdentifierVehicleReport,
};
use auvtwin_twin::{Clock, ClockSettings, PlantConfig, TwinCore, TwinInput, TwinVehicleReport};
use auvtwin_wire::{encode, keys, ModelMsg, VehicleCore, SCHEMA};

use crate::closed_loop::{next_command, next_state};

/// What a mission runs.
#[derive(Debug, Clone)]
pub struct MissionSettings {
    pub plant: PlantConfig,
    pub duration_s: f64,
    pub reference: Reference,
    /// Let the MPC see the schedule over its horizon (else hold the current setpoint).
    pub preview: bool,
    /// The fleet: one plant, controller and identifier core per vehicle.
    pub vehicles: Vec<String>,
    /// Each vehicle's drag, thrust and mass scaled by factors in [1 − spread, 1 + spread].
    pub spread: f64,
    pub ident: IdentSettings,
    /// Dither on MPC commands (units of s).
    pub dither: f64,
    /// The MPC (its limits are the plant's).
    pub mpc: MpcSettings,
    /// Seed of the controllers' excitation.
    pub excitation_seed: u64,
    pub run_id: String,
}

impl MissionSettings {
    /// Steps per vehicle.
    pub fn steps(&self) -> u64 {
        (self.duration_s / self.plant.dt).round() as u64
    }

    /// The controller core's settings (the MPC's limits are the plant's).
    pub fn controller(&self) -> ControllerSettings {
        let mut c = ControllerSettings::new(
            MpcSettings {
                limits: self.plant.limits,
                ..self.mpc.clone()
            },
            self.reference.clone(),
        );
        c.preview = self.preview;
        c.excitation.seed = self.excitation_seed;
        c.freeze_after_first = self.ident.freeze_after_first;
        c.dither = self.dither;
        c.source = "mission".into();
        c.model_queries = None;
        c
    }
}

/// Everything a mission produced, per vehicle, in order of the list.
#[derive(Debug)]
pub struct Mission {
    pub wall_s: f64,
    /// The step at which the caller stopped the mission (None: it ran to the end).
    pub stopped_at: Option<u64>,
    pub twin: Vec<TwinVehicleReport>,
    pub controller: Vec<ControllerVehicleReport>,
    pub identifier: Vec<IdentifierVehicleReport>,
}

/// A mission that cannot run.
#[derive(Debug, thiserror::Error)]
pub enum MissionError {
    #[error(transparent)]
    Controller(#[from] auvtwin_controller::ControllerSettingsError),
    #[error(transparent)]
    Identifier(#[from] auvtwin_identifier::IdentSettingsError),
    #[error(transparent)]
    Plant(#[from] auvtwin_twin::ConfigError),
    #[error("vehicle {0}: the loop stopped at step {1}")]
    Stalled(String, u64),
}

/// One vehicle's three cores.
struct Loop {
    id: String,
    twin: TwinCore,
    ctl: ControllerCore,
    ident: IdentifierCore,
    state: Option<auvtwin_wire::StateMsg>,
}

/// What a mission hands an observer (a recording): each message as it
/// would go on the wire, on its key.
pub type Observer<'a> = &'a mut dyn FnMut(&str, &[u8]);

/// How a caller follows a mission and stops it.
#[derive(Debug, Default, Clone, Copy)]
pub struct Watch<'a> {
    /// Counts every vehicle's steps.
    pub progress: Option<&'a AtomicU64>,
    /// Set: the mission stops before its next step (what ran is reported).
    pub stop: Option<&'a AtomicBool>,
}

/// Runs the mission. `observe`, if given, receives every state, command
/// and model as its wire payload.
pub fn run(
    settings: &MissionSettings,
    mut observe: Option<Observer<'_>>,
    watch: Watch<'_>,
) -> Result<Mission, MissionError> {
    let ctl_settings = settings.controller();
    ctl_settings.validate()?;
    settings.ident.validate()?;
    settings.plant.validate("mission plant")?;
    PlantConfig::check_spread(settings.spread)?;
    let steps = settings.steps();
    let clock = ClockSettings {
        clock: Clock::Lockstep,
        command_timeout: Duration::from_secs(3600),
        steps: Some(steps),
        ..ClockSettings::lockstep(settings.plant.dt)
    };
    let started = Instant::now();
    let mut fleet: Vec<Loop> = settings
        .vehicles
        .iter()
        .map(|v| {
            let plant = settings.plant.for_vehicle(v, settings.spread);
            let mut ident = IdentifierCore::new(v, settings.ident.clone());
            ident.set_nominal(settings.plant.vehicle);
            let mut ctl = ControllerCore::new(v, ctl_settings.clone());
            let mut twin = TwinCore::new(v, plant, &settings.run_id, clock.clone(), Duration::ZERO);
            ident.handle_input(IdentifierInput::Activate, started);
            ctl.handle_input(ControllerInput::Activate, started);
            twin.handle_input(TwinInput::Start, started);
            let state = next_state(&mut twin);
            Loop {
                id: v.clone(),
                twin,
                ctl,
                ident,
                state,
            }
        })
        .collect();
    let mut stopped_at = None;
    for k in 0..=steps {
        if watch.stop.is_some_and(|s| s.load(Ordering::Relaxed)) {
            stopped_at = Some(k);
            break;
        }
        for l in &mut fleet {
            // The final state is answered and taken as the services take
            // it; the twin, done, steps no more.
            step(l, &ctl_settings.mpc, &mut observe, k == steps)?;
            if let Some(p) = watch.progress.filter(|_| k < steps) {
                p.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
    Ok(Mission {
        wall_s: started.elapsed().as_secs_f64(),
        stopped_at,
        twin: fleet.iter_mut().map(|l| l.twin.report()).collect(),
        controller: fleet.iter().map(|l| l.ctl.report()).collect(),
        identifier: fleet.iter().map(|l| l.ident.report()).collect(),
    })
}

/// One step of one vehicle.
fn step(
    l: &mut Loop,
    mpc: &MpcSettings,
    observe: &mut Option<Observer<'_>>,
    last: bool,
) -> Result<(), MissionError> {
    let stalled = |l: &Loop| MissionError::Stalled(l.id.clone(), l.twin.k());
    let st = l.state.take().ok_or_else(|| stalled(l))?;
    if let Some(obs) = observe.as_mut() {
        if let Ok(b) = encode(&st) {
            obs(&keys::state(&l.id), &b);
        }
    }
    let now = Instant::now();
    l.ctl.handle_input(ControllerInput::State(st.clone()), now);
    let mut cmd = next_command(&mut l.ctl).ok_or_else(|| stalled(l))?;
    // What the service measures around the same calls (it goes into no
    // figure of the loop: the run stays the same for the same seed).
    cmd.solve_us = now.elapsed().as_secs_f64() * 1e6;
    l.ctl.record_solve(cmd.solve_us);
    if let Some(obs) = observe.as_mut() {
        if let Ok(b) = encode(&cmd) {
            obs(&keys::rpm(&l.id), &b);
        }
    }
    l.ident.handle_input(IdentifierInput::State(st), now);
    while let Some(out) = l.ident.poll_output() {
        let model = match out {
            IdentifierOutput::Publish(model) => model,
            IdentifierOutput::Drift(msg) => {
                if let (Some(obs), Ok(b)) = (observe.as_mut(), encode(&msg)) {
                    obs(&keys::drift(&l.id), &b);
                }
                continue;
            }
            IdentifierOutput::Health(msg) => {
                if let (Some(obs), Ok(b)) = (observe.as_mut(), encode(&msg)) {
                    obs(&keys::health(&l.id), &b);
                }
                continue;
            }
        };
        if let Some(obs) = observe.as_mut() {
            let msg = ModelMsg {
                schema: SCHEMA,
                vehicle: l.id.clone(),
                model: model.clone(),
                signature: None,
                not_after: None,
            };
            if let Ok(b) = encode(&msg) {
                obs(&keys::model(&l.id), &b);
            }
        }
        if !l.ctl.wants(model.version) {
            continue;
        }
        let input = match Mpc::new(model, mpc.clone()) {
            Ok(m) => ControllerInput::Model(Box::new(m)),
            Err(e) => {
                tracing::warn!(vehicle = %l.id, error = %e, "model rejected");
                ControllerInput::Refused(Refusal::Unusable)
            }
        };
        l.ctl.handle_input(input, now);
    }
    if !last {
        l.twin.handle_input(TwinInput::Command(cmd), Instant::now());
        l.state = next_state(&mut l.twin);
    }
    Ok(())
}
