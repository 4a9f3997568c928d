//! The bridge core: one vehicle that speaks ROS 2, standing where the twin
//! stands for a simulated one.
//!
//! - **States on the vehicle's clock.** Each speed message is stamped by
//!   its `header.stamp` (simulated time under Gazebo; the arrival time
//!   where a message has no header). The first message is step 0; a
//!   message is step `k = ⌊(τ − τ₀) / dt + 1/4⌋` (up to a quarter period
//!   early for its step: jitter), and a state goes out for each new step
//!   only (faster odometry is decimated; skipped periods are
//!   counted). Its `s` is the command last sent to the vehicle. A run
//!   faster than real time (a real-time factor of 4) runs the loop four
//!   times faster in wall time.
//! - **Commands to the vehicle.** A command answering the newest state is
//!   clamped into the limits (counted when that changes it) and goes out
//!   as `s · command_scale` with its rmw_zenoh sequence number. A command
//!   for an older step, another run, or a step not yet published is
//!   counted and dropped; a second answer to a step is a duplicate (from
//!   the same controller) or a conflict (from another).
//! - **Failsafe.** Without a command for the newest state within
//!   `command_timeout_periods` of the vehicle's period (measured in wall
//!   time, so it follows the real-time factor), the failsafe command — a
//!   ramp towards 0 within the rate limit — goes out instead. Without
//!   odometry for `odometry_timeout_periods`, the vehicle is lost: the
//!   failsafe goes out every period until odometry comes back.
//! - **Refusals.** Speed that is not finite, a sample whose key names
//!   another type, CDR that does not decode, duplicate and out-of-order
//!   stamps are counted and dropped, each named in the log (the first of
//!   each, then every 1000th) and in the status. Stamps that go back by
//!   more than [`RESTART_PERIODS`] are the vehicle restarting: a new run.
//!
//! # Calling order
//!
//! That of every core ([`auvtwin_wire::core`]).

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use auvtwin_domain::Limits;
use auvtwin_wire::{
    DecodeError, Histogram, Kind, Rejections, RpmMsg, StateMsg, VehicleCore, SCHEMA,
};
use serde::Serialize;
use tracing::{info, warn};

/// A message this early (in periods) for the start of a step counts as
/// that step's: stamps jitter around the period's boundaries.
pub const EARLY: f64 = 0.25;

/// Stamps that go back by more than this many periods start a new run.
pub const RESTART_PERIODS: f64 = 10.0;

/// How the bridge runs one vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct BridgeSettings {
    pub vehicle: String,
    /// This bridge run's id (a restarted vehicle gets `<run_id>.<n>`).
    pub run_id: String,
    /// The control period, in seconds of the vehicle's clock.
    pub dt: f64,
    /// The vehicle's actuator limits (commands are clamped into them).
    pub limits: Limits,
    /// What the command topic carries per unit of s (rad/s against rpm, …).
    pub command_scale: f64,
    /// The failsafe after this many periods without a command.
    pub command_timeout_periods: f64,
    /// The vehicle is lost after this many periods without odometry.
    pub odometry_timeout_periods: f64,
}

impl BridgeSettings {
    /// A vehicle of period `dt` and `limits`; commands as they are,
    /// failsafe after 2 periods without a command, lost after 5 without
    /// odometry.
    pub fn new(vehicle: &str, run_id: &str, dt: f64, limits: Limits) -> Self {
        BridgeSettings {
            vehicle: vehicle.to_string(),
            run_id: run_id.to_string(),
            dt,
            limits,
            command_scale: 1.0,
            command_timeout_periods: 2.0,
            odometry_timeout_periods: 5.0,
        }
    }

    pub fn validate(&self) -> Result<(), BridgeSettingsError> {
        let bad = |name: &'static str, value: f64, why: &'static str| {
            Err(BridgeSettingsError { name, value, why })
        };
        if !(self.dt.is_finite() && self.dt > 0.0) {
            return bad("dt", self.dt, "must be finite and > 0");
        }
        if !(self.command_scale.is_finite() && self.command_scale != 0.0) {
            return bad(
                "command_scale",
                self.command_scale,
                "must be finite and non-zero",
            );
        }
        for (name, v) in [
            ("command_timeout_periods", self.command_timeout_periods),
            ("odometry_timeout_periods", self.odometry_timeout_periods),
        ] {
            if !(v.is_finite() && (1.0..=1000.0).contains(&v)) {
                return bad(name, v, "must be in [1, 1000]");
            }
        }
        if self.limits.validate().is_err() {
            return bad(
                "limits.s_max",
                self.limits.s_max,
                "the limits are not valid",
            );
        }
        Ok(())
    }
}

/// A bridge setting out of its range, named with its value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("bridge setting `{name}` = {value}: {why}")]
pub struct BridgeSettingsError {
    pub name: &'static str,
    pub value: f64,
    pub why: &'static str,
}

/// A speed sample refused before it reached the core's rules.
#[derive(Debug, Clone, PartialEq)]
pub enum OdometryRefusal {
    /// Its key names another type than the one configured.
    WrongType { got: String, want: String },
    /// Its CDR does not decode as the configured type.
    Undecodable(String),
}

/// What the bridge core is told.
#[derive(Debug)]
pub enum BridgeInput {
    /// A speed message: the speed, the vehicle's time of it (its
    /// `header.stamp`, s) if it has one, and when it arrived (Unix s).
    Odometry {
        speed: f64,
        stamp: Option<f64>,
        arrived: f64,
    },
    Refused(OdometryRefusal),
    Command(RpmMsg),
    Rejected(Kind, DecodeError),
    /// Whether anyone subscribes the vehicle's command topic now.
    Listeners(bool),
}

/// What the bridge core asks its driver to send.
#[derive(Debug, Clone, PartialEq)]
pub enum BridgeOutput {
    State(StateMsg),
    /// `value` (= `s · command_scale`) on the vehicle's command topic, with
    /// rmw_zenoh's `sequence` number.
    Command {
        value: f64,
        s: f64,
        sequence: i64,
        failsafe: bool,
    },
}

auvtwin_wire::stats! {
    /// What one vehicle's bridge counted.
    pub struct BridgeStats {
        /// Speed messages taken.
        odometry,
        /// States published (one per control period).
        states,
        /// Messages within a period already published (faster odometry).
        decimated,
        /// Periods with no message (a gap in the odometry).
        skipped_periods,
        /// Messages with the stamp of the one before, and with an earlier one.
        duplicates,
        out_of_order,
        /// Stamps that went back by more than RESTART_PERIODS: a new run.
        restarts,
        /// Refused speed messages: not finite, another type, bad CDR.
        not_finite,
        wrong_type,
        undecodable,
        /// Commands sent to the vehicle from the controller.
        commands,
        /// Of those: changed by the clamp into the limits.
        clamped,
        /// Commands for an older step or run, a duplicate answer, an answer
        /// from a second controller, a step not published yet.
        stale_commands,
        duplicate_commands,
        conflicts,
        future_commands,
        /// States not answered within the command timeout.
        late_commands,
        /// Failsafe commands sent (controller silent, or odometry lost).
        failsafe_commands,
        /// Times the odometry stopped for longer than its timeout.
        odometry_lost,
        /// Commands sent while nobody subscribed the command topic.
        commands_unheard,
    }
}

/// What one vehicle's bridge did.
#[derive(Debug, Clone, Default, Serialize, serde::Deserialize)]
pub struct BridgeVehicleReport {
    pub vehicle: String,
    pub run_id: String,
    #[serde(flatten)]
    pub stats: BridgeStats,
    pub rejected: u64,
    pub misrouted: u64,
    #[serde(deserialize_with = "auvtwin_wire::figure")]
    pub latency_us_p50: f64,
    #[serde(deserialize_with = "auvtwin_wire::figure")]
    pub latency_us_p99: f64,
    #[serde(deserialize_with = "auvtwin_wire::figure")]
    pub latency_us_max: f64,
    /// State published → its command sent (µs, wall clock).
    #[serde(skip)]
    pub latency: Histogram,
}

/// The bridge of one vehicle.
#[derive(Debug)]
pub struct BridgeCore {
    cfg: BridgeSettings,
    run_id: String,
    runs: u32,
    /// The first stamp of the run, the newest taken, the newest state's step.
    tau0: Option<f64>,
    last_tau: f64,
    k: u64,
    /// The newest state is answered (by a command or the failsafe), and by whom.
    answered: bool,
    answered_by: String,
    /// The command last sent, and whether it was the failsafe's.
    s_sent: f64,
    on_failsafe: bool,
    sequence: i64,
    /// Wall time of the newest state, and of a period (estimated).
    state_at: Option<Instant>,
    wall_period: Duration,
    command_deadline: Option<Instant>,
    odometry_deadline: Option<Instant>,
    lost: bool,
    listeners: Option<bool>,
    stats: BridgeStats,
    rejected: Rejections,
    latency: Histogram,
    out: VecDeque<BridgeOutput>,
}

impl BridgeCore {
    /// A bridge that waits for its first odometry (settings validated).
    pub fn new(cfg: BridgeSettings) -> Self {
        BridgeCore {
            run_id: cfg.run_id.clone(),
            wall_period: Duration::from_secs_f64(cfg.dt),
            cfg,
            runs: 0,
            tau0: None,
            last_tau: f64::NEG_INFINITY,
            k: 0,
            answered: true,
            answered_by: String::new(),
            s_sent: 0.0,
            on_failsafe: false,
            sequence: 0,
            state_at: None,
            command_deadline: None,
            odometry_deadline: None,
            lost: false,
            listeners: None,
            stats: BridgeStats::default(),
            rejected: Rejections::default(),
            latency: Histogram::default(),
            out: VecDeque::new(),
        }
    }

    pub fn vehicle(&self) -> &str {
        &self.cfg.vehicle
    }

    pub fn settings(&self) -> &BridgeSettings {
        &self.cfg
    }

    pub fn stats(&self) -> &BridgeStats {
        &self.stats
    }

    pub fn rejections(&self) -> &Rejections {
        &self.rejected
    }

    /// The wall time of one of the vehicle's periods, as measured.
    pub fn wall_period(&self) -> Duration {
        self.wall_period
    }

    pub fn report(&self) -> BridgeVehicleReport {
        BridgeVehicleReport {
            vehicle: self.cfg.vehicle.clone(),
            run_id: self.run_id.clone(),
            stats: self.stats,
            rejected: self.rejected.total(),
            misrouted: self.rejected.misrouted(),
            latency_us_p50: self.latency.percentile(50.0),
            latency_us_p99: self.latency.percentile(99.0),
            latency_us_max: self.latency.max(),
            latency: self.latency.clone(),
        }
    }

    /// Logs a refusal: the first of its kind, then every 1000th.
    fn refuse(vehicle: &str, counter: &mut u64, what: &str, detail: &str) {
        *counter += 1;
        if *counter == 1 || counter.is_multiple_of(1000) {
            warn!(%vehicle, count = *counter, detail, "{what}");
        }
    }

    fn on_odometry(&mut self, speed: f64, stamp: Option<f64>, arrived: f64, now: Instant) {
        let v = self.cfg.vehicle.clone();
        if !speed.is_finite() {
            let d = format!("speed {speed}");
            return Self::refuse(
                &v,
                &mut self.stats.not_finite,
                "odometry refused: not finite",
                &d,
            );
        }
        let tau = stamp.unwrap_or(arrived);
        if !tau.is_finite() {
            let d = format!("stamp {tau}");
            return Self::refuse(
                &v,
                &mut self.stats.not_finite,
                "odometry refused: not finite",
                &d,
            );
        }
        self.stats.odometry += 1;
        self.odometry_deadline = Some(now + self.periods(self.cfg.odometry_timeout_periods));
        if self.lost {
            self.lost = false;
            info!(vehicle = %v, "odometry resumed");
        }
        let Some(tau0) = self.tau0 else {
            return self.start_run(tau, speed, now);
        };
        if tau == self.last_tau {
            let d = format!("stamp {tau} s again");
            return Self::refuse(
                &v,
                &mut self.stats.duplicates,
                "odometry dropped: duplicate",
                &d,
            );
        }
        if tau < self.last_tau {
            if self.last_tau - tau > RESTART_PERIODS * self.cfg.dt {
                info!(vehicle = %v, from = self.last_tau, to = tau, "the vehicle's clock went back: a new run");
                self.stats.restarts += 1;
                return self.start_run(tau, speed, now);
            }
            let d = format!("stamp {tau} s after {} s", self.last_tau);
            return Self::refuse(
                &v,
                &mut self.stats.out_of_order,
                "odometry dropped: out of order",
                &d,
            );
        }
        self.last_tau = tau;
        let k = ((tau - tau0) / self.cfg.dt + EARLY).floor().max(0.0) as u64;
        if k <= self.k {
            self.stats.decimated += 1;
            return;
        }
        self.stats.skipped_periods += k - self.k - 1;
        if let Some(at) = self.state_at {
            // The wall time of a period, smoothed: the real-time factor.
            let per = now.saturating_duration_since(at).as_secs_f64() / (k - self.k) as f64;
            let est = 0.8 * self.wall_period.as_secs_f64() + 0.2 * per;
            self.wall_period = Duration::from_secs_f64(est.clamp(1e-3, 10.0));
        }
        if !self.answered {
            // The controller let a period pass: the vehicle kept the last command.
            self.stats.late_commands += 1;
        }
        self.k = k;
        self.publish(speed, now);
    }

    /// Step 0 of a (new) run at stamp `tau`.
    fn start_run(&mut self, tau: f64, speed: f64, now: Instant) {
        if self.tau0.is_some() {
            self.runs += 1;
            self.run_id = format!("{}.{}", self.cfg.run_id, self.runs);
        }
        self.tau0 = Some(tau);
        self.last_tau = tau;
        self.k = 0;
        self.state_at = None;
        self.publish(speed, now);
    }

    fn publish(&mut self, speed: f64, now: Instant) {
        let k = self.k;
        self.stats.states += 1;
        self.out.push_back(BridgeOutput::State(StateMsg {
            schema: SCHEMA,
            vehicle: self.cfg.vehicle.clone(),
            run_id: self.run_id.clone(),
            k,
            t: k as f64 * self.cfg.dt,
            dt: self.cfg.dt,
            v: speed,
            s: self.s_sent,
            events: Vec::new(),
            failsafe: self.on_failsafe,
            limits: k.is_multiple_of(100).then_some(self.cfg.limits),
        }));
        self.on_failsafe = false;
        self.answered = false;
        self.answered_by.clear();
        self.state_at = Some(now);
        self.command_deadline = Some(now + self.periods(self.cfg.command_timeout_periods));
    }

    fn periods(&self, n: f64) -> Duration {
        self.wall_period.mul_f64(n)
    }

    fn on_command(&mut self, c: RpmMsg, now: Instant) {
        let v = self.cfg.vehicle.clone();
        tracing::debug!(vehicle = %v, k = c.k, current = self.k, since_state_us = self.state_at.map(|a| now.saturating_duration_since(a).as_micros() as u64), "command");
        if c.run_id != self.run_id || c.k < self.k || self.tau0.is_none() {
            let d = format!("step {} of run {}", c.k, c.run_id);
            return Self::refuse(
                &v,
                &mut self.stats.stale_commands,
                "command dropped: stale",
                &d,
            );
        }
        if c.k > self.k {
            let d = format!("step {} while the newest state is step {}", c.k, self.k);
            return Self::refuse(
                &v,
                &mut self.stats.future_commands,
                "command refused: a step not published",
                &d,
            );
        }
        if self.answered {
            let d = format!("step {} from {}", c.k, c.source);
            return match self.answered_by == c.source || self.answered_by.is_empty() {
                _ if self.on_failsafe => Self::refuse(
                    &v,
                    &mut self.stats.stale_commands,
                    "command dropped: after the failsafe",
                    &d,
                ),
                true => Self::refuse(
                    &v,
                    &mut self.stats.duplicate_commands,
                    "command dropped: duplicate",
                    &d,
                ),
                false => Self::refuse(
                    &v,
                    &mut self.stats.conflicts,
                    "command dropped: a second controller answered",
                    &d,
                ),
            };
        }
        let (s, changed) = self.cfg.limits.clamp(c.s, self.s_sent);
        if changed && (s - c.s).abs() > 1e-9 {
            self.stats.clamped += 1;
        }
        self.answered = true;
        self.answered_by = c.source;
        self.command_deadline = None;
        self.stats.commands += 1;
        if let Some(at) = self.state_at {
            self.latency
                .record(now.saturating_duration_since(at).as_secs_f64() * 1e6);
        }
        self.send(s, false);
    }

    fn send(&mut self, s: f64, failsafe: bool) {
        self.s_sent = s;
        self.sequence += 1;
        if self.listeners == Some(false) {
            self.stats.commands_unheard += 1;
        }
        self.out.push_back(BridgeOutput::Command {
            value: s * self.cfg.command_scale,
            s,
            sequence: self.sequence,
            failsafe,
        });
    }

    fn failsafe(&mut self) {
        let s = self.cfg.limits.clamp(0.0, self.s_sent).0;
        self.stats.failsafe_commands += 1;
        self.on_failsafe = true;
        self.send(s, true);
    }
}

impl VehicleCore for BridgeCore {
    type Input = BridgeInput;
    type Output = BridgeOutput;

    fn handle_input(&mut self, input: BridgeInput, now: Instant) {
        match input {
            BridgeInput::Odometry {
                speed,
                stamp,
                arrived,
            } => self.on_odometry(speed, stamp, arrived, now),
            BridgeInput::Refused(r) => {
                let v = self.cfg.vehicle.clone();
                match r {
                    OdometryRefusal::WrongType { got, want } => {
                        let d = format!("type {got}, configured {want}");
                        Self::refuse(
                            &v,
                            &mut self.stats.wrong_type,
                            "odometry refused: another type",
                            &d,
                        )
                    }
                    OdometryRefusal::Undecodable(why) => Self::refuse(
                        &v,
                        &mut self.stats.undecodable,
                        "odometry refused: CDR does not decode",
                        &why,
                    ),
                }
            }
            BridgeInput::Command(c) => self.on_command(c, now),
            BridgeInput::Rejected(kind, e) => self.rejected.count(&self.cfg.vehicle, kind, &e),
            BridgeInput::Listeners(any) => {
                if self.listeners != Some(any) {
                    match any {
                        true => {
                            info!(vehicle = %self.cfg.vehicle, "the command topic has a subscriber")
                        }
                        false => {
                            warn!(vehicle = %self.cfg.vehicle, "nobody subscribes the command topic: commands go unheard")
                        }
                    }
                }
                self.listeners = Some(any);
            }
        }
    }

    fn handle_timeout(&mut self, now: Instant) {
        if self.odometry_deadline.is_some_and(|d| d <= now) {
            if !self.lost {
                self.lost = true;
                self.stats.odometry_lost += 1;
                warn!(
                    vehicle = %self.cfg.vehicle,
                    periods = self.cfg.odometry_timeout_periods,
                    "odometry lost: the failsafe every period until it returns"
                );
            }
            self.command_deadline = None;
            self.answered = true;
            self.failsafe();
            self.odometry_deadline = Some(now + self.wall_period);
        }
        if self.command_deadline.is_some_and(|d| d <= now) && !self.answered {
            self.command_deadline = None;
            self.answered = true;
            self.stats.late_commands += 1;
            info!(vehicle = %self.cfg.vehicle, k = self.k, "failsafe: no command in time");
            self.failsafe();
        }
    }

    fn poll_output(&mut self) -> Option<BridgeOutput> {
        self.out.pop_front()
    }

    fn poll_timeout(&self) -> Option<Instant> {
        [self.command_deadline, self.odometry_deadline]
            .into_iter()
            .flatten()
            .min()
    }
}
