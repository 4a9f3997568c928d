//! The twin of one vehicle as a pure state machine: the plant, the commands
//! it takes, the failsafe, its counters. No Zenoh, no tokio, no clock: time
//! comes in as an argument, output goes out as return values.

use std::time::{Duration, Instant};

use auvtwin_wire::{status_msg, Counters, EventMsg, Histogram, RpmMsg, StateMsg, SCHEMA};
use serde::Serialize;
use tracing::{debug, info};

use crate::config::PlantConfig;
use crate::plant::Plant;

/// One step of the twin's log.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct TwinRow {
    pub k: u64,
    pub t: f64,
    pub v: f64,
    pub v_true: f64,
    /// Input applied over [k, k+1].
    pub s: f64,
    pub failsafe: bool,
}

/// What became of a command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// It answers the current state: apply `s` (lockstep: step now).
    Current(f64),
    /// It answers the step before the current one (it came after its
    /// tick): realtime holds it for the next tick if nothing newer comes;
    /// lockstep ignores it. Not counted stale.
    Previous,
    /// It answers an older step of this run (a burst after a stall): never
    /// applied, counted in `stale_commands`.
    Stale,
    /// It belongs to another run of the twin.
    OtherRun,
}

/// Commands remembered per step to tell sources apart.
const ANSWERS: usize = 8;

/// Late steps remembered per vehicle (the count goes on past it).
pub const LATE_STEPS_KEPT: usize = 1000;

/// What one vehicle's twin did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct VehicleReport {
    pub vehicle: String,
    pub steps: u64,
    /// Commands outside the actuator limits (clamped before use).
    pub clamped: u64,
    /// Steps run on the failsafe.
    pub failsafe_steps: u64,
    /// Failsafe steps after the first command made with a model.
    pub failsafe_after_model: u64,
    /// Realtime: ticks at which the command for the previous state had not
    /// arrived. Lockstep: steps whose command timed out.
    pub late_commands: u64,
    /// Of `late_commands`: those whose command still came, during the next
    /// step (too late for its tick). The rest never came, or came later
    /// still (`stale_commands`): lost on the way, not only slow.
    pub late_arrived: u64,
    /// The first [`LATE_STEPS_KEPT`] steps (counted from the run's first)
    /// whose command was late: when in the run the late commands came.
    #[serde(skip)]
    pub late_steps: Vec<u64>,
    /// Steps answered by more than one command source (two controllers).
    pub conflicts: u64,
    /// Commands older than the previous step, or of another run: never applied.
    pub stale_commands: u64,
    pub rejected: u64,
    /// Of `rejected`: commands that name another vehicle than their key's
    /// (misrouted on the wire, or forged); never applied.
    pub misrouted: u64,
    pub latency_us_p50: f64,
    pub latency_us_p99: f64,
    pub latency_us_max: f64,
    /// Latency from publishing a state to receiving its command (µs).
    #[serde(skip)]
    pub latency: Histogram,
    #[serde(skip)]
    pub log: Vec<TwinRow>,
}

/// The twin of one vehicle between steps.
#[derive(Debug)]
pub struct TwinCore {
    vehicle: String,
    plant: Plant,
    /// The step the run started at (0 unless restarted mid-mission).
    first_step: u64,
    run_id: String,
    keep_log: bool,
    counters: Counters,
    log: Vec<TwinRow>,
    clamped: u64,
    failsafe_steps: u64,
    failsafe_after_model: u64,
    late: u64,
    late_arrived: u64,
    late_steps: Vec<u64>,
    /// The previous step was late and its command has not come yet.
    late_open: bool,
    conflicts: u64,
    stale: u64,
    model_seen: bool,
    latency: Histogram,
    /// Events of the step that led to the current state, and whether it ran
    /// on the failsafe (both go out with the next state).
    events: Vec<EventMsg>,
    failsafe: bool,
    /// When the current state was published.
    published: Option<Instant>,
    /// Realtime: the newest command of this run that answered the current
    /// or the previous step when it arrived (step, s, arrival), held until
    /// the timeout; and whether one answering the current state has arrived.
    latest: Option<(u64, f64, Instant)>,
    answered: bool,
    /// (step, hash of the source, conflict counted) of the newest answers.
    answers: [(u64, u64, bool); ANSWERS],
}

impl TwinCore {
    /// A vehicle at step 0 (the config is assumed validated).
    pub fn new(vehicle: &str, plant: PlantConfig, run_id: &str, keep_log: bool) -> Self {
        TwinCore::starting_at(vehicle, plant, run_id, keep_log, 0)
    }

    /// A vehicle whose steps are numbered from `first_step` (see
    /// [`Plant::starting_at`]).
    pub fn starting_at(
        vehicle: &str,
        plant: PlantConfig,
        run_id: &str,
        keep_log: bool,
        first_step: u64,
    ) -> Self {
        TwinCore {
            vehicle: vehicle.to_string(),
            plant: Plant::starting_at(plant, first_step),
            first_step,
            run_id: run_id.to_string(),
            keep_log,
            counters: Counters::default(),
            log: Vec::new(),
            clamped: 0,
            failsafe_steps: 0,
            failsafe_after_model: 0,
            late: 0,
            late_arrived: 0,
            late_steps: Vec::new(),
            late_open: false,
            conflicts: 0,
            stale: 0,
            model_seen: false,
            latency: Histogram::default(),
            events: Vec::new(),
            failsafe: false,
            published: None,
            latest: None,
            answered: false,
            answers: [(u64::MAX, 0, false); ANSWERS],
        }
    }

    pub fn vehicle(&self) -> &str {
        &self.vehicle
    }

    /// Current step.
    pub fn k(&self) -> u64 {
        self.plant.k()
    }

    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// The current state, to publish now (its latency is measured from `now`).
    pub fn state(&mut self, now: Instant) -> StateMsg {
        let plant = &self.plant;
        let msg = StateMsg {
            schema: SCHEMA,
            vehicle: self.vehicle.clone(),
            run_id: self.run_id.clone(),
            k: plant.k(),
            t: plant.t(),
            dt: plant.config().dt,
            v: plant.v_measured(),
            s: plant.s_applied(),
            events: std::mem::take(&mut self.events),
            failsafe: self.failsafe,
            limits: plant
                .k()
                .is_multiple_of(100)
                .then_some(plant.config().limits),
        };
        self.published = Some(now);
        msg
    }

    /// Takes a command that arrived at `now`: whether it answers the current
    /// state. Counts latency, stale commands, commands of other runs, and
    /// steps answered by more than one source. In realtime the newest
    /// command of this run is kept for the next tick.
    pub fn on_command(&mut self, m: &RpmMsg, now: Instant) -> Command {
        if m.run_id != self.run_id {
            self.counters.inc("stale_commands");
            self.stale += 1;
            debug!(vehicle = %self.vehicle, run_id = %m.run_id, "command of another run");
            return Command::OtherRun;
        }
        self.note_source(m.k, &m.source);
        if m.model_version > 0 {
            self.model_seen = true;
        }
        let k = self.plant.k();
        let newer = self.latest.is_none_or(|(lk, _, _)| m.k >= lk);
        if m.k == k {
            if let Some(p) = self.published {
                self.latency
                    .record(now.saturating_duration_since(p).as_secs_f64() * 1e6);
            }
            self.answered = true;
            self.latest = Some((m.k, m.s, now));
            Command::Current(m.s)
        } else if m.k.checked_add(1) == Some(k) {
            if newer {
                self.latest = Some((m.k, m.s, now));
            }
            self.counters.inc("previous_step_commands");
            if std::mem::take(&mut self.late_open) {
                self.late_arrived += 1;
            }
            Command::Previous
        } else {
            self.counters.inc("stale_commands");
            self.stale += 1;
            debug!(vehicle = %self.vehicle, k = m.k, expected = self.plant.k(), "stale command");
            Command::Stale
        }
    }

    /// Counts a conflict the first time a step is answered by a second source.
    fn note_source(&mut self, k: u64, source: &str) {
        let h = auvtwin_domain::vehicle_hash(source);
        if let Some(a) = self.answers.iter_mut().find(|a| a.0 == k) {
            if a.1 != h && !a.2 {
                a.2 = true;
                self.conflicts += 1;
                self.counters.inc("conflicts");
                tracing::warn!(vehicle = %self.vehicle, k, "step answered by two command sources");
            }
            return;
        }
        let slot = (k % ANSWERS as u64) as usize;
        self.answers[slot] = (k, h, false);
    }

    /// A payload on the rpm key that did not decode.
    pub fn reject(&mut self, key: &str, err: &auvtwin_wire::DecodeError) {
        self.counters.reject(key, err);
    }

    /// Lockstep: whether the current state has waited `timeout` for its command.
    pub fn due(&self, now: Instant, timeout: Duration) -> bool {
        self.published
            .is_some_and(|p| now.saturating_duration_since(p) >= timeout)
    }

    /// Lockstep: the command timed out; the failsafe steps.
    pub fn time_out(&mut self) {
        self.count_late();
        self.step(None);
        self.late_open = true;
    }

    /// Realtime tick at `now`: counts a late command, applies the newest
    /// command taken (one that answered the current or the previous step
    /// when it arrived) if it came within `timeout`, else the failsafe;
    /// steps.
    pub fn tick(&mut self, now: Instant, timeout: Duration) {
        let late = self.plant.k() > 0 && !self.answered;
        if late {
            self.count_late();
        }
        self.answered = false;
        let command = self
            .latest
            .filter(|(_, _, at)| now.saturating_duration_since(*at) <= timeout)
            .map(|(_, s, _)| s);
        self.step(command);
        self.late_open = late;
    }

    /// Counts the current step's command as late.
    fn count_late(&mut self) {
        self.late += 1;
        if self.late_steps.len() < LATE_STEPS_KEPT {
            self.late_steps.push(self.plant.k() - self.first_step);
        }
        debug!(vehicle = %self.vehicle, k = self.plant.k(), "late command");
    }

    /// Applies `command` (clamped into the limits) or, with none, the
    /// failsafe ramp towards 0 within the rate limit; advances one step.
    pub fn step(&mut self, command: Option<f64>) {
        self.late_open = false;
        let limits = self.plant.config().limits;
        let s_prev = self.plant.s_applied();
        let (k, t, v) = (self.plant.k(), self.plant.t(), self.plant.v_measured());
        if command.is_none() && !self.failsafe {
            info!(vehicle = %self.vehicle, k, "failsafe: no command in time");
        } else if command.is_some() && self.failsafe {
            info!(vehicle = %self.vehicle, k, "commands resumed");
        }
        self.failsafe = command.is_none();
        let s = match command {
            Some(s) => {
                let (c, changed) = limits.clamp(s, s_prev);
                if changed && (c - s).abs() > 1e-9 {
                    self.clamped += 1;
                    self.counters.inc("clamped");
                }
                c
            }
            None => {
                self.failsafe_steps += 1;
                self.counters.inc("failsafe_steps");
                if self.model_seen {
                    self.failsafe_after_model += 1;
                }
                limits.clamp(0.0, s_prev).0
            }
        };
        let v_true = self.plant.v_true();
        let report = self.plant.step(s);
        self.events = report
            .events
            .iter()
            .map(|e| EventMsg {
                parameter: e.parameter.name().to_string(),
                scale: e.scale,
            })
            .collect();
        if !self.events.is_empty() {
            info!(vehicle = %self.vehicle, k = report.k, events = ?self.events, "plant event");
        }
        if self.keep_log {
            self.log.push(TwinRow {
                k,
                t,
                v,
                v_true,
                s,
                failsafe: self.failsafe,
            });
        }
    }

    /// The status message of this vehicle's twin.
    pub fn status(&mut self, state: &str, uptime_s: f64) -> auvtwin_wire::StatusMsg {
        let (k, late, conflicts) = (self.plant.k(), self.late, self.conflicts);
        self.counters.set("step", k as f64);
        self.counters.set("late_commands", late as f64);
        self.counters.set("conflicts", conflicts as f64);
        status_msg("twin", state, uptime_s, &self.counters)
    }

    /// The rows logged since the last call (the log moves out).
    pub fn drain_log(&mut self) -> Vec<TwinRow> {
        std::mem::take(&mut self.log)
    }

    /// The figures so far; the log moves out.
    pub fn report(&mut self) -> VehicleReport {
        let latency = std::mem::take(&mut self.latency);
        VehicleReport {
            vehicle: self.vehicle.clone(),
            steps: self.plant.k() - self.first_step,
            clamped: self.clamped,
            failsafe_steps: self.failsafe_steps,
            failsafe_after_model: self.failsafe_after_model,
            late_commands: self.late,
            late_arrived: self.late_arrived,
            late_steps: std::mem::take(&mut self.late_steps),
            conflicts: self.conflicts,
            stale_commands: self.stale,
            rejected: self.counters.get("rejected") as u64,
            misrouted: self.counters.get("misrouted") as u64,
            latency_us_p50: latency.percentile(50.0),
            latency_us_p99: latency.percentile(99.0),
            latency_us_max: latency.max(),
            latency,
            log: std::mem::take(&mut self.log),
        }
    }
}
