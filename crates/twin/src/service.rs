//! The twin as a Zenoh service: publishes state, applies commands, keeps the clock.

use std::future::Future;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use auvtwin_protocol::{
    decode, keys, put, status_msg, Counters, EventMsg, RpmMsg, StateMsg, SCHEMA,
};
use serde::Serialize;
use tracing::{debug, info, warn};
use zenoh::Wait;

use crate::config::PlantConfig;
use crate::plant::Plant;

/// How the twin keeps time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Clock {
    /// Step k advances when the command for k arrives (or the timeout fires the failsafe).
    Lockstep,
    /// A timer at Ts; the latest command holds.
    Realtime,
}

/// Settings of the twin service.
#[derive(Debug, Clone)]
pub struct TwinService {
    pub plant: PlantConfig,
    pub vehicle: String,
    pub clock: Clock,
    /// Steps to run (None: until shutdown).
    pub steps: Option<u64>,
    /// With no command for this long the failsafe ramps s to 0 within the Δs
    /// limit: in lockstep per step, in realtime since the last command.
    pub command_timeout: Duration,
    /// Wall-clock period of the status message.
    pub status_period: Duration,
    /// Run id (None: derived from the seed and the wall clock).
    pub run_id: Option<String>,
    /// Keep the per-step log in the report.
    pub keep_log: bool,
    /// Before the first step, wait up to this long for the liveliness tokens
    /// of the services in `wait_for` (so lockstep does not start on the failsafe).
    pub wait_for_controller: Option<Duration>,
    /// Services to wait for (default: the controller).
    pub wait_for: Vec<String>,
    /// Lockstep: answer each command inside Zenoh's subscriber callback
    /// (lowest latency when the controller is on another session). Must be
    /// off when the controller shares this session.
    pub answer_in_callback: bool,
    /// Realtime: simulated seconds per wall second (1 = real time; 10 runs
    /// the 100 Hz loop at 1 kHz of wall clock). Ignored in lockstep.
    pub speedup: f64,
}

impl TwinService {
    /// Defaults: lockstep, 500 ms command timeout, status every second.
    pub fn new(plant: PlantConfig, vehicle: &str) -> Self {
        TwinService {
            plant,
            vehicle: vehicle.to_string(),
            clock: Clock::Lockstep,
            steps: None,
            command_timeout: Duration::from_millis(500),
            status_period: Duration::from_secs(1),
            run_id: None,
            keep_log: true,
            wait_for_controller: Some(Duration::from_secs(10)),
            wait_for: vec!["controller".into()],
            answer_in_callback: true,
            speedup: 1.0,
        }
    }
}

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

/// What a twin run did.
#[derive(Debug, Clone, Serialize)]
pub struct TwinReport {
    pub run_id: String,
    pub steps: u64,
    pub wall_s: f64,
    /// Commands outside the actuator limits (clamped before use).
    pub clamped: u64,
    /// Steps run on the failsafe.
    pub failsafe_steps: u64,
    /// Realtime: steps at whose tick the command for the previous state had
    /// not arrived. Lockstep: steps whose command timed out.
    pub late_commands: u64,
    /// Latency from publishing a state to receiving its command (µs).
    #[serde(skip)]
    pub latency: auvtwin_protocol::Histogram,
    pub latency_us_p50: f64,
    pub latency_us_p99: f64,
    pub latency_us_max: f64,
    /// Realtime: how late the twin's own ticks fired (µs), p99 and max. A
    /// late command during a late tick comes from this host's scheduling.
    pub tick_lag_us_p99: f64,
    pub tick_lag_us_max: f64,
    pub rejected: u64,
    #[serde(skip)]
    pub log: Vec<TwinRow>,
}

/// The twin's state between steps, shared by its drivers.
struct Core {
    plant: Plant,
    run_id: String,
    keep_log: bool,
    counters: Counters,
    log: Vec<TwinRow>,
    clamped: u64,
    failsafe_steps: u64,
    late: u64,
    latency: auvtwin_protocol::Histogram,
    /// Events of the step that led to the current state, and whether it ran
    /// on the failsafe (both go out with the next state).
    events: Vec<EventMsg>,
    failsafe: bool,
    /// When the current state was published.
    published: Instant,
    /// Realtime: the newest command of this run and when it arrived, and
    /// whether one answering the current state has arrived.
    latest: Option<(f64, Instant)>,
    answered: bool,
}

impl Core {
    fn state_msg(&mut self) -> StateMsg {
        let plant = &self.plant;
        StateMsg {
            schema: SCHEMA,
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
        }
    }

    /// Applies `command` (clamped into the limits) or, with none, the
    /// failsafe ramp towards 0 within the rate limit; advances one step.
    fn step(&mut self, command: Option<f64>) {
        let limits = self.plant.config().limits;
        let s_prev = self.plant.s_applied();
        let (k, t, v) = (self.plant.k(), self.plant.t(), self.plant.v_measured());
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
            info!(k = report.k, events = ?self.events, "plant event");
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

    /// A command answering the current state, or None (counted) otherwise.
    fn accept(&mut self, key: &str, payload: &[u8]) -> Option<RpmMsg> {
        self.classify(key, payload)
            .and_then(|(m, current)| current.then_some(m))
    }

    /// Decodes a command of this run: (command, whether it answers the
    /// current state). Commands for another step are counted stale, other
    /// runs' are dropped, bad payloads rejected and counted.
    fn classify(&mut self, key: &str, payload: &[u8]) -> Option<(RpmMsg, bool)> {
        match decode::<RpmMsg>(payload) {
            Ok(m) if m.run_id == self.run_id => {
                let current = m.k == self.plant.k();
                if current {
                    self.latency
                        .record(self.published.elapsed().as_secs_f64() * 1e6);
                } else {
                    self.counters.inc("stale_commands");
                    debug!(k = m.k, expected = self.plant.k(), "stale command");
                }
                Some((m, current))
            }
            Ok(m) => {
                self.counters.inc("stale_commands");
                debug!(run_id = %m.run_id, "command of another run");
                None
            }
            Err(e) => {
                self.counters.reject(key, &e);
                None
            }
        }
    }

    fn status(&mut self, state: &str, started: Instant) -> auvtwin_protocol::StatusMsg {
        let (k, late) = (self.plant.k(), self.late);
        self.counters.set("step", k as f64);
        self.counters.set("late_commands", late as f64);
        status_msg(
            "twin",
            state,
            started.elapsed().as_secs_f64(),
            &self.counters,
        )
    }
}

fn lock(core: &std::sync::Mutex<Core>) -> std::sync::MutexGuard<'_, Core> {
    core.lock().unwrap_or_else(|p| p.into_inner())
}

/// Runs the twin until `steps` are done or `shutdown` resolves.
pub async fn run(
    cfg: TwinService,
    session: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<TwinReport> {
    cfg.plant
        .validate("twin config")
        .map_err(|e| anyhow!("{e}"))?;
    keys::check_vehicle(&cfg.vehicle).map_err(anyhow::Error::msg)?;
    if !(cfg.speedup.is_finite() && cfg.speedup > 0.0 && cfg.speedup <= 1e4) {
        return Err(anyhow!(
            "twin: speedup = {} must be finite, > 0 and <= 10000",
            cfg.speedup
        ));
    }
    let v = &cfg.vehicle;
    let run_id = cfg.run_id.clone().unwrap_or_else(|| {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        format!("{:x}-{:x}", cfg.plant.seed, nanos)
    });
    let state_key = keys::state(v);
    let rpm_key = keys::rpm(v);
    let status_key = keys::status(v, "twin");
    let zerr = |e: zenoh::Error| anyhow!("{e}");
    let _token = session
        .liveliness()
        .declare_token(keys::alive(v, "twin"))
        .await
        .map_err(zerr)?;
    let publisher = session
        .declare_publisher(state_key.clone())
        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
        // Express: sent at once, not batched (the loop waits on every message).
        .express(true)
        // Lockstep never drops a state (a lost one would stall the loop until
        // the failsafe); realtime prefers the freshest.
        .congestion_control(match cfg.clock {
            Clock::Lockstep => zenoh::qos::CongestionControl::Block,
            Clock::Realtime => zenoh::qos::CongestionControl::Drop,
        })
        .await
        .map_err(zerr)?;
    let core = std::sync::Arc::new(std::sync::Mutex::new(Core {
        plant: Plant::new(cfg.plant.clone()),
        run_id: run_id.clone(),
        keep_log: cfg.keep_log,
        counters: Counters::default(),
        log: Vec::new(),
        clamped: 0,
        failsafe_steps: 0,
        late: 0,
        latency: auvtwin_protocol::Histogram::default(),
        events: Vec::new(),
        failsafe: false,
        published: Instant::now(),
        latest: None,
        answered: false,
    }));
    let callback = cfg.clock == Clock::Lockstep && cfg.answer_in_callback;
    let finished = std::sync::Arc::new(tokio::sync::Notify::new());
    let publisher = std::sync::Arc::new(publisher);
    // Lockstep with the controller on another session: each command is
    // answered inside the subscriber callback (step, then put the next
    // state), with no task hand-off. Otherwise commands go through a channel.
    let (callback_sub, channel_sub) = if callback {
        let (core, publisher, finished, key, steps) = (
            core.clone(),
            publisher.clone(),
            finished.clone(),
            rpm_key.clone(),
            cfg.steps,
        );
        let sub = session
            .declare_subscriber(&rpm_key)
            .callback(move |sample| {
                let mut c = lock(&core);
                if steps.is_some_and(|n| c.plant.k() >= n) {
                    return;
                }
                let Some(m) = c.accept(&key, &sample.payload().to_bytes()) else {
                    return;
                };
                c.step(Some(m.s));
                let msg = c.state_msg();
                c.published = Instant::now();
                let done = steps.is_some_and(|n| c.plant.k() >= n);
                drop(c);
                if let Err(e) = publisher.put(auvtwin_protocol::encode(&msg)).wait() {
                    warn!(error = %e, "state put failed");
                }
                if done {
                    finished.notify_one();
                }
            })
            .await
            .map_err(zerr)?;
        (Some(sub), None)
    } else if cfg.clock == Clock::Realtime {
        // Realtime: the callback only notes the newest command and when it
        // came (so "late" is measured on arrival, not on when this task
        // wakes); the tick applies it. It never puts, so it is safe on a
        // session shared with the controller.
        let (core, key) = (core.clone(), rpm_key.clone());
        let sub = session
            .declare_subscriber(&rpm_key)
            .callback(move |sample| {
                let mut c = lock(&core);
                if let Some((m, current)) = c.classify(&key, &sample.payload().to_bytes()) {
                    c.answered |= current;
                    c.latest = Some((m.s, Instant::now()));
                }
            })
            .await
            .map_err(zerr)?;
        (Some(sub), None)
    } else {
        (
            None,
            Some(session.declare_subscriber(&rpm_key).await.map_err(zerr)?),
        )
    };
    if let Some(wait) = cfg.wait_for_controller {
        let until = Instant::now() + wait;
        for service in &cfg.wait_for {
            let key = keys::alive(v, service);
            'wait: while Instant::now() < until {
                if let Ok(replies) = session
                    .liveliness()
                    .get(&key)
                    .timeout(Duration::from_millis(200))
                    .await
                {
                    while let Ok(reply) = replies.recv_async().await {
                        if reply.result().is_ok() {
                            break 'wait;
                        }
                    }
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    }
    info!(run_id = %run_id, clock = ?cfg.clock, "twin started");

    let dt = cfg.plant.dt;
    let started = Instant::now();
    let mut last_status = Instant::now();
    tokio::pin!(shutdown);
    let mut tick_lag = auvtwin_protocol::Histogram::default();
    let publish = |core: &std::sync::Mutex<Core>| {
        let mut c = lock(core);
        let msg = c.state_msg();
        c.published = Instant::now();
        auvtwin_protocol::encode(&msg)
    };
    let done = |core: &std::sync::Mutex<Core>| cfg.steps.is_some_and(|n| lock(core).plant.k() >= n);

    match (cfg.clock, channel_sub) {
        (Clock::Lockstep, None) => {
            // Callback-driven: this task fires the failsafe and reports status.
            publisher.put(publish(&core)).await.map_err(zerr)?;
            let poll = (cfg.command_timeout / 4)
                .clamp(Duration::from_millis(1), Duration::from_millis(50));
            loop {
                if done(&core) {
                    break;
                }
                tokio::select! {
                    biased;
                    _ = &mut shutdown => break,
                    _ = finished.notified() => break,
                    _ = tokio::time::sleep(poll) => {}
                }
                let fire = {
                    let mut c = lock(&core);
                    let due = c.published.elapsed() >= cfg.command_timeout
                        && cfg.steps.is_none_or(|n| c.plant.k() < n);
                    if due {
                        c.late += 1;
                        c.step(None);
                        let msg = c.state_msg();
                        c.published = Instant::now();
                        Some(auvtwin_protocol::encode(&msg))
                    } else {
                        None
                    }
                };
                if let Some(bytes) = fire {
                    publisher.put(bytes).await.map_err(zerr)?;
                }
                if last_status.elapsed() >= cfg.status_period {
                    last_status = Instant::now();
                    let st = lock(&core).status("running", started);
                    put(session, &status_key, &st).await?;
                }
            }
        }
        (Clock::Lockstep, Some(sub)) => loop {
            publisher.put(publish(&core)).await.map_err(zerr)?;
            if done(&core) {
                break;
            }
            let deadline = tokio::time::sleep(cfg.command_timeout);
            tokio::pin!(deadline);
            let mut command = None;
            let mut stop = false;
            while command.is_none() {
                tokio::select! {
                    biased;
                    _ = &mut shutdown => { stop = true; break; }
                    r = sub.recv_async() => {
                        let Ok(sample) = r else { stop = true; break; };
                        command = lock(&core).accept(&rpm_key, &sample.payload().to_bytes()).map(|m| m.s);
                    }
                    _ = &mut deadline => { lock(&core).late += 1; break; }
                }
            }
            if stop {
                break;
            }
            lock(&core).step(command);
            if last_status.elapsed() >= cfg.status_period {
                last_status = Instant::now();
                let st = lock(&core).status("running", started);
                put(session, &status_key, &st).await?;
            }
        },
        (Clock::Realtime, _) => {
            let mut interval = tokio::time::interval(Duration::from_secs_f64(dt / cfg.speedup));
            let lag = &mut tick_lag;
            interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
            interval.tick().await;
            loop {
                publisher.put(publish(&core)).await.map_err(zerr)?;
                if done(&core) {
                    break;
                }
                tokio::select! {
                    biased;
                    _ = &mut shutdown => break,
                    due = interval.tick() => {
                        lag.record(due.elapsed().as_secs_f64() * 1e6);
                    }
                }
                {
                    let mut c = lock(&core);
                    if c.plant.k() > 0 && !c.answered {
                        c.late += 1;
                    }
                    c.answered = false;
                    let command = c
                        .latest
                        .filter(|(_, at)| at.elapsed() <= cfg.command_timeout)
                        .map(|(s, _)| s);
                    c.step(command);
                }
                if last_status.elapsed() >= cfg.status_period {
                    last_status = Instant::now();
                    let st = lock(&core).status("running", started);
                    put(session, &status_key, &st).await?;
                }
            }
        }
    }
    drop(callback_sub);
    let st = lock(&core).status("stopping", started);
    put(session, &status_key, &st).await?;
    let mut c = lock(&core);
    let latency = std::mem::take(&mut c.latency);
    let (latency_us_p50, latency_us_p99) = (latency.percentile(50.0), latency.percentile(99.0));
    let latency_us_max = latency.max();
    info!(steps = c.plant.k(), "twin stopped");
    Ok(TwinReport {
        run_id,
        steps: c.plant.k(),
        wall_s: started.elapsed().as_secs_f64(),
        clamped: c.clamped,
        failsafe_steps: c.failsafe_steps,
        late_commands: c.late,
        latency,
        latency_us_p50,
        latency_us_p99,
        latency_us_max,
        tick_lag_us_p99: tick_lag.percentile(99.0),
        tick_lag_us_max: tick_lag.max(),
        rejected: c.counters.get("rejected") as u64,
        log: std::mem::take(&mut c.log),
    })
}
