//! The twin of one vehicle as a sans-IO state machine
//! ([`auvtwin_wire::VehicleCore`]): commands in, states out, and every rule
//! of the clock inside — the lockstep rule (a command that answers the
//! current state steps the plant), the step limit, the failsafe deadline,
//! the realtime ticks with their phase. Time comes in as an argument;
//! output goes out through [`TwinCore::poll_output`].

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use auvtwin_wire::{
    DecodeError, EventMsg, Histogram, Kind, Rejections, RpmMsg, StateMsg, VehicleCore, SCHEMA,
};
use serde::{Deserialize, Serialize};
use tracing::{debug, info};

use crate::config::PlantConfig;
use crate::plant::Plant;

/// How the twin keeps time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Clock {
    /// Step k advances when the command for k arrives (or the timeout fires the failsafe).
    Lockstep,
    /// A timer at Ts; the latest command holds.
    Realtime,
}

/// A name that is not a clock.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown clock {0:?} (expected \"lockstep\" or \"realtime\")")]
pub struct UnknownClock(pub String);

impl std::str::FromStr for Clock {
    type Err = UnknownClock;
    fn from_str(s: &str) -> Result<Self, UnknownClock> {
        match s {
            "lockstep" => Ok(Clock::Lockstep),
            "realtime" => Ok(Clock::Realtime),
            other => Err(UnknownClock(other.to_string())),
        }
    }
}

/// How every vehicle core of a twin keeps time (one set for the fleet).
#[derive(Debug, Clone, PartialEq)]
pub struct ClockSettings {
    pub clock: Clock,
    /// With no command for this long the failsafe ramps s to 0 within the
    /// Δs limit: in lockstep per step, in realtime since the last command.
    pub command_timeout: Duration,
    /// Realtime: the wall time between two ticks (the plant's dt divided by
    /// the speedup).
    pub period: Duration,
    /// Number the steps from this one (t = first_step·dt).
    pub first_step: u64,
    /// Steps to run (None: until the driver stops).
    pub steps: Option<u64>,
    /// Keep the per-step log (for the report or the log file).
    pub keep_log: bool,
}

impl ClockSettings {
    /// Lockstep, 500 ms command timeout, no step limit, a log kept.
    pub fn lockstep(dt: f64) -> Self {
        ClockSettings {
            clock: Clock::Lockstep,
            command_timeout: Duration::from_millis(500),
            period: Duration::from_secs_f64(dt),
            first_step: 0,
            steps: None,
            keep_log: true,
        }
    }
}

/// One step of the twin's log.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct TwinRow {
    pub k: u64,
    pub t: f64,
    pub v: f64,
    pub v_true: f64,
    /// Input applied over [k, k+1].
    pub s: f64,
    pub failsafe: bool,
}

/// What a twin core is told.
#[derive(Debug, Clone)]
pub enum TwinInput {
    /// The mission starts: lockstep publishes the first state at once,
    /// realtime starts its ticks (the first one publishes without stepping).
    Start,
    /// A command on the vehicle's key.
    Command(RpmMsg),
    /// A payload on the command key that did not decode.
    Rejected(DecodeError),
}

/// What a twin core asks its driver to do.
#[derive(Debug, Clone)]
pub enum TwinOutput {
    /// Publish this state.
    State(StateMsg),
    /// The vehicle has run every step it was given.
    Finished,
}

/// What became of a command.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Answer {
    /// It answers the current state: apply `s` (lockstep: step now).
    Current(f64),
    /// It answers the step before the current one (it came after its
    /// tick): realtime holds it for the next tick if nothing newer comes;
    /// lockstep ignores it. Not counted stale.
    Previous,
    /// It answers an older step of this run (a burst after a stall), or
    /// belongs to another run of the twin: never applied.
    Stale,
}

/// Commands remembered per step to tell sources apart.
const ANSWERS: usize = 8;

/// Late steps remembered per vehicle (the count goes on past it).
pub const LATE_STEPS_KEPT: usize = 1000;

auvtwin_wire::stats! {
    /// What one vehicle's twin counted.
    pub struct TwinStats {
        /// Steps run.
        steps,
        /// Commands received for the vehicle (whatever became of them).
        commands,
        /// Commands outside the actuator limits (clamped before use).
        clamped,
        /// Steps run on the failsafe.
        failsafe_steps,
        /// Failsafe steps after the first command made with a model.
        failsafe_after_model,
        /// Realtime: ticks at which the command for the previous state had
        /// not arrived. Lockstep: steps whose command timed out.
        late_commands,
        /// Of `late_commands`: those whose command still came, during the
        /// next step (too late for its tick). The rest never came, or came
        /// later still (`stale_commands`): lost on the way, not only slow.
        late_arrived,
        /// Steps answered by more than one command source (two controllers).
        conflicts,
        /// Commands older than the previous step, or of another run: never applied.
        stale_commands,
        /// Commands for the step before the current one (after their tick).
        previous_step_commands,
    }
}

/// How late a realtime twin's ticks fired: over the run, and the worst of
/// each second of the mission.
#[derive(Debug, Clone, Default)]
pub struct TickLag {
    pub all: Histogram,
    pub max_by_second: Vec<f64>,
}

impl TickLag {
    pub fn record(&mut self, t_s: f64, lag_us: f64) {
        self.all.record(lag_us);
        let s = t_s.max(0.0) as usize;
        if self.max_by_second.len() <= s {
            self.max_by_second.resize(s + 1, 0.0);
        }
        self.max_by_second[s] = self.max_by_second[s].max(lag_us);
    }

    pub fn merge(&mut self, other: &TickLag) {
        self.all.merge(&other.all);
        if self.max_by_second.len() < other.max_by_second.len() {
            self.max_by_second.resize(other.max_by_second.len(), 0.0);
        }
        for (a, b) in self.max_by_second.iter_mut().zip(&other.max_by_second) {
            *a = a.max(*b);
        }
    }
}

/// What one vehicle's twin did.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct TwinVehicleReport {
    pub vehicle: String,
    #[serde(flatten)]
    pub stats: TwinStats,
    pub rejected: u64,
    /// Of `rejected`: commands that name another vehicle than their key's
    /// (misrouted on the wire, or forged); never applied.
    pub misrouted: u64,
    #[serde(deserialize_with = "auvtwin_wire::figure")]
    pub latency_us_p50: f64,
    #[serde(deserialize_with = "auvtwin_wire::figure")]
    pub latency_us_p99: f64,
    #[serde(deserialize_with = "auvtwin_wire::figure")]
    pub latency_us_max: f64,
    /// Latency from publishing a state to receiving its command (µs).
    #[serde(skip)]
    pub latency: Histogram,
    /// The first [`LATE_STEPS_KEPT`] steps (counted from the run's first)
    /// whose command was late: when in the run the late commands came.
    #[serde(skip)]
    pub late_steps: Vec<u64>,
    #[serde(skip)]
    pub tick_lag: TickLag,
    #[serde(skip)]
    pub log: Vec<TwinRow>,
}

/// The twin of one vehicle.
#[derive(Debug)]
pub struct TwinCore {
    vehicle: String,
    plant: Plant,
    clock: ClockSettings,
    /// Realtime: the offset of this vehicle's ticks within a period.
    phase: Duration,
    run_id: String,
    stats: TwinStats,
    rejected: Rejections,
    log: Vec<TwinRow>,
    late_steps: Vec<u64>,
    /// The previous step was late and its command has not come yet.
    late_open: bool,
    model_seen: bool,
    latency: Histogram,
    tick_lag: TickLag,
    /// Events of the step that led to the current state, and whether it ran
    /// on the failsafe (both go out with the next state).
    events: Vec<EventMsg>,
    failsafe: bool,
    /// When the current state was published.
    published: Option<Instant>,
    /// Realtime: the instant of tick 0 and the ticks fired so far.
    started: Option<Instant>,
    ticks: u64,
    /// Realtime: the newest command of this run that answered the current
    /// or the previous step when it arrived (step, s, arrival), held until
    /// the timeout; and whether one answering the current state has arrived.
    latest: Option<(u64, f64, Instant)>,
    answered: bool,
    /// (step, hash of the source, conflict counted) of the newest answers.
    answers: [(u64, u64, bool); ANSWERS],
    finished: bool,
    out: VecDeque<TwinOutput>,
}

impl TwinCore {
    /// A vehicle's twin (its plant already the vehicle's own, validated),
    /// `phase` into each realtime period.
    pub fn new(
        vehicle: &str,
        plant: PlantConfig,
        run_id: &str,
        clock: ClockSettings,
        phase: Duration,
    ) -> Self {
        TwinCore {
            vehicle: vehicle.to_string(),
            plant: Plant::starting_at(plant, clock.first_step),
            clock,
            phase,
            run_id: run_id.to_string(),
            stats: TwinStats::default(),
            rejected: Rejections::default(),
            log: Vec::new(),
            late_steps: Vec::new(),
            late_open: false,
            model_seen: false,
            latency: Histogram::default(),
            tick_lag: TickLag::default(),
            events: Vec::new(),
            failsafe: false,
            published: None,
            started: None,
            ticks: 0,
            latest: None,
            answered: false,
            answers: [(u64::MAX, 0, false); ANSWERS],
            finished: false,
            out: VecDeque::new(),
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

    pub fn stats(&self) -> &TwinStats {
        &self.stats
    }

    pub fn rejections(&self) -> &Rejections {
        &self.rejected
    }

    /// Whether the vehicle has run every step it was given.
    pub fn is_finished(&self) -> bool {
        self.finished
    }

    /// The rows logged since the last call (the log moves out).
    pub fn drain_log(&mut self) -> Vec<TwinRow> {
        std::mem::take(&mut self.log)
    }

    /// The figures so far; the log, the latency and the late steps move out.
    pub fn report(&mut self) -> TwinVehicleReport {
        let latency = std::mem::take(&mut self.latency);
        TwinVehicleReport {
            vehicle: self.vehicle.clone(),
            stats: self.stats,
            rejected: self.rejected.total(),
            misrouted: self.rejected.misrouted(),
            latency_us_p50: latency.percentile(50.0),
            latency_us_p99: latency.percentile(99.0),
            latency_us_max: latency.max(),
            latency,
            late_steps: std::mem::take(&mut self.late_steps),
            tick_lag: std::mem::take(&mut self.tick_lag),
            log: std::mem::take(&mut self.log),
        }
    }

    /// The step at which the vehicle is done.
    fn last_step(&self) -> Option<u64> {
        self.clock
            .steps
            .map(|n| self.clock.first_step.saturating_add(n))
    }

    fn done_stepping(&self) -> bool {
        self.last_step().is_some_and(|n| self.plant.k() >= n)
    }

    /// Publishes the current state (its latency is measured from `now`).
    fn emit_state(&mut self, now: Instant) {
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
        self.out.push_back(TwinOutput::State(msg));
    }

    /// After a step: the state goes out, and the end once every step ran.
    fn stepped(&mut self, now: Instant) {
        self.emit_state(now);
        self.check_done();
    }

    /// Says the vehicle is done once every step ran (once).
    fn check_done(&mut self) {
        if self.done_stepping() && !self.finished {
            self.finished = true;
            self.out.push_back(TwinOutput::Finished);
        }
    }

    /// Takes a command that arrived at `now`: whether it answers the current
    /// state. Counts latency, stale commands, commands of other runs, and
    /// steps answered by more than one source. The newest command of this
    /// run is kept for the next realtime tick.
    fn take_command(&mut self, m: &RpmMsg, now: Instant) -> Answer {
        if m.run_id != self.run_id {
            self.stats.stale_commands += 1;
            debug!(vehicle = %self.vehicle, run_id = %m.run_id, "command of another run");
            return Answer::Stale;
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
            Answer::Current(m.s)
        } else if m.k.checked_add(1) == Some(k) {
            if newer {
                self.latest = Some((m.k, m.s, now));
            }
            self.stats.previous_step_commands += 1;
            if std::mem::take(&mut self.late_open) {
                self.stats.late_arrived += 1;
            }
            Answer::Previous
        } else {
            self.stats.stale_commands += 1;
            debug!(vehicle = %self.vehicle, k = m.k, expected = k, "stale command");
            Answer::Stale
        }
    }

    /// Counts a conflict the first time a step is answered by a second source.
    fn note_source(&mut self, k: u64, source: &str) {
        let h = auvtwin_domain::vehicle_hash(source);
        if let Some(a) = self.answers.iter_mut().find(|a| a.0 == k) {
            if a.1 != h && !a.2 {
                a.2 = true;
                self.stats.conflicts += 1;
                tracing::warn!(vehicle = %self.vehicle, k, "step answered by two command sources");
            }
            return;
        }
        let slot = (k % ANSWERS as u64) as usize;
        self.answers[slot] = (k, h, false);
    }

    /// Counts the current step's command as late.
    fn count_late(&mut self) {
        self.stats.late_commands += 1;
        if self.late_steps.len() < LATE_STEPS_KEPT {
            self.late_steps.push(self.plant.k() - self.clock.first_step);
        }
        debug!(vehicle = %self.vehicle, k = self.plant.k(), "late command");
    }

    /// Lockstep: the command timed out; the failsafe steps.
    fn time_out(&mut self) {
        self.count_late();
        self.step(None);
        self.late_open = true;
    }

    /// A realtime tick at `now`: counts a late command, applies the newest
    /// command taken (one that answered the current or the previous step
    /// when it arrived) if it came within the timeout, else the failsafe.
    fn tick(&mut self, now: Instant) {
        let late = self.plant.k() > 0 && !self.answered;
        if late {
            self.count_late();
        }
        self.answered = false;
        let timeout = self.clock.command_timeout;
        let command = self
            .latest
            .filter(|(_, _, at)| now.saturating_duration_since(*at) <= timeout)
            .map(|(_, s, _)| s);
        self.step(command);
        self.late_open = late;
    }

    /// Applies `command` (clamped into the limits) or, with none, the
    /// failsafe ramp towards 0 within the rate limit; advances one step.
    fn step(&mut self, command: Option<f64>) {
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
                    self.stats.clamped += 1;
                }
                c
            }
            None => {
                self.stats.failsafe_steps += 1;
                if self.model_seen {
                    self.stats.failsafe_after_model += 1;
                }
                limits.clamp(0.0, s_prev).0
            }
        };
        let v_true = self.plant.v_true();
        let report = self.plant.step(s);
        self.stats.steps += 1;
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
        if self.clock.keep_log {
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

    /// Realtime: when tick `n` is due.
    fn tick_due(&self, started: Instant, n: u64) -> Instant {
        started + self.clock.period.mul_f64(n as f64) + self.phase
    }
}

impl VehicleCore for TwinCore {
    type Input = TwinInput;
    type Output = TwinOutput;

    fn handle_input(&mut self, input: TwinInput, now: Instant) {
        match input {
            TwinInput::Start => match self.clock.clock {
                Clock::Lockstep if self.published.is_none() => {
                    self.emit_state(now);
                    self.check_done();
                }
                Clock::Realtime if self.started.is_none() => self.started = Some(now),
                _ => {}
            },
            TwinInput::Command(m) => {
                self.stats.commands += 1;
                let answer = self.take_command(&m, now);
                if self.clock.clock == Clock::Lockstep && !self.done_stepping() {
                    if let Answer::Current(s) = answer {
                        self.step(Some(s));
                        self.stepped(now);
                    }
                }
            }
            TwinInput::Rejected(e) => self.rejected.count(&self.vehicle, Kind::Rpm, &e),
        }
    }

    fn handle_timeout(&mut self, now: Instant) {
        let Some(due) = self.poll_timeout() else {
            return;
        };
        if now < due {
            return;
        }
        match self.clock.clock {
            Clock::Lockstep => {
                self.time_out();
                self.stepped(now);
            }
            Clock::Realtime => {
                // One tick per call: after a stall the driver calls again at
                // once for each tick that is overdue, as a clock catching up.
                let tick = self.ticks;
                self.ticks += 1;
                if tick == 0 {
                    self.emit_state(now);
                    self.check_done();
                    return;
                }
                let lag = now.saturating_duration_since(due).as_secs_f64() * 1e6;
                self.tick_lag
                    .record(tick as f64 * self.plant.config().dt, lag);
                self.tick(now);
                self.stepped(now);
            }
        }
    }

    fn poll_output(&mut self) -> Option<TwinOutput> {
        self.out.pop_front()
    }

    fn poll_timeout(&self) -> Option<Instant> {
        if self.finished {
            return None;
        }
        match self.clock.clock {
            Clock::Lockstep => self.published.map(|p| p + self.clock.command_timeout),
            Clock::Realtime => self.started.map(|s| self.tick_due(s, self.ticks)),
        }
    }
}
