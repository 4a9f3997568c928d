//! The twin's Zenoh driver: one per process, for every vehicle it hosts.
//! It subscribes to `auv/*/rpm`, routes each command to its vehicle's
//! [`TwinCore`] and publishes the states the cores produce, through one
//! publisher per vehicle; a clock thread runs the failsafe (lockstep) or the
//! ticks (realtime).

use std::collections::HashMap;
use std::future::Future;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use auvtwin_node::dispatch::{self, deliver, frame};
use auvtwin_node::{fleet, NodeError};
use auvtwin_wire::{decode_for, encode, keys, Histogram, RpmMsg};
use serde::Serialize;
use tracing::{error, info, warn};
use zenoh::Wait;

use crate::config::{ConfigError, PlantConfig};
use crate::core::{Command, TwinCore, TwinRow, VehicleReport};

/// What stops the twin, naming the setting, the file or the Zenoh call.
#[derive(Debug, thiserror::Error)]
pub enum TwinError {
    #[error(transparent)]
    Node(#[from] NodeError),
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("twin: {0}")]
    Vehicle(#[from] auvtwin_wire::VehicleError),
    #[error("twin: no vehicle to host")]
    NoVehicle,
    #[error("twin: vehicle {0:?} listed twice")]
    Duplicate(String),
    #[error("twin: speedup = {0} must be finite, > 0 and <= 10000")]
    Speedup(f64),
    #[error("twin: the command timeout must be > 0")]
    CommandTimeout,
    #[error("twin log {}", path.display())]
    Log {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("starting the twin's clock thread")]
    ClockThread(#[source] std::io::Error),
    #[error("the twin's clock thread panicked")]
    ClockPanicked,
}

/// How the twin keeps time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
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

/// Settings of the twin service.
#[derive(Debug, Clone)]
pub struct TwinService {
    pub plant: PlantConfig,
    /// The vehicles this twin hosts (each gets its own plant).
    pub vehicles: Vec<String>,
    /// Each vehicle's drag, thrust and mass scaled by factors drawn from the
    /// seed and its id, uniform in `[1 − spread, 1 + spread]` (0: identical).
    pub spread: f64,
    pub clock: Clock,
    /// Steps to run per vehicle (None: until shutdown).
    pub steps: Option<u64>,
    /// Number the steps from this one (t = first_step·dt): a twin restarted
    /// mid-mission continues the clock; `steps` are run from here.
    pub first_step: u64,
    /// With no command for this long the failsafe ramps s to 0 within the Δs
    /// limit: in lockstep per step, in realtime since the last command.
    pub command_timeout: Duration,
    /// Wall-clock period of the status messages.
    pub status_period: Duration,
    /// Run id (None: derived from the seed and the wall clock).
    pub run_id: Option<String>,
    /// Keep the per-step log in the report.
    pub keep_log: bool,
    /// Write the per-step log to this CSV as the run goes (appended, flushed
    /// every second; see [`LogFile`]) instead of keeping it in the report.
    pub log_out: Option<std::path::PathBuf>,
    /// Before the first step, wait up to this long for the liveliness tokens
    /// of the services in `wait_for`, for every vehicle (so lockstep does not
    /// start on the failsafe).
    pub wait_for_controller: Option<Duration>,
    /// Services to wait for (default: the controller).
    pub wait_for: Vec<String>,
    /// Realtime: simulated seconds per wall second (1 = real time; 10 runs
    /// the 100 Hz loop at 1 kHz of wall clock). Ignored in lockstep.
    pub speedup: f64,
    /// Realtime: the wall-clock spacing of the phase groups a fleet's ticks
    /// are spread over (a period of 100 ms at 0.5 ms: 200 groups). Finer
    /// costs wake-ups; coarser leaves more states per group and a batch a
    /// router holds waits longer for the next group to push it out.
    pub group_spacing: Duration,
    /// Lockstep: before each step, wait until the identifier and controller
    /// workers of this process have handled what the states so far caused
    /// (models fitted, built and offered), so that a run of every service in
    /// one process is the same each time. No effect on services elsewhere.
    pub settle: bool,
    /// Counts every vehicle's steps as they run (a progress bar reads it).
    pub progress: Option<Arc<std::sync::atomic::AtomicU64>>,
}

/// The default [`TwinService::group_spacing`]. Measured against 1 ms with
/// twin and controller handed over (`--handover`), 1000 vehicles at 10 Hz,
/// one day: p50 0.28–0.30 against 0.39–0.41 ms, p99 1.26–1.70 against
/// 1.46–2.26 ms, a fifth to a third more CPU; 0.25 ms cost more again and
/// gained nothing (README, "A fleet").
pub const DEFAULT_GROUP_SPACING: Duration = Duration::from_micros(500);

impl TwinService {
    /// Defaults: lockstep, 500 ms command timeout, status every second.
    pub fn new(plant: PlantConfig, vehicle: &str) -> Self {
        Self::fleet(plant, vec![vehicle.to_string()])
    }

    /// As [`TwinService::new`], for several vehicles.
    pub fn fleet(plant: PlantConfig, vehicles: Vec<String>) -> Self {
        TwinService {
            plant,
            vehicles,
            spread: 0.0,
            clock: Clock::Lockstep,
            steps: None,
            first_step: 0,
            command_timeout: Duration::from_millis(500),
            status_period: Duration::from_secs(1),
            run_id: None,
            keep_log: true,
            log_out: None,
            wait_for_controller: Some(Duration::from_secs(10)),
            wait_for: vec!["controller".into()],
            speedup: 1.0,
            group_spacing: DEFAULT_GROUP_SPACING,
            settle: false,
            progress: None,
        }
    }
}

/// What a twin run did: fleet totals and each vehicle's figures.
#[derive(Debug, Clone, Serialize)]
pub struct TwinReport {
    pub run_id: String,
    pub vehicles: usize,
    /// Steps per vehicle (the most any vehicle ran).
    pub steps: u64,
    /// Steps of every vehicle together.
    pub total_steps: u64,
    pub wall_s: f64,
    pub clamped: u64,
    pub failsafe_steps: u64,
    pub failsafe_after_model: u64,
    pub late_commands: u64,
    /// Of `late_commands`: those whose command came during the next step.
    pub late_arrived: u64,
    pub conflicts: u64,
    pub stale_commands: u64,
    pub rejected: u64,
    /// Of `rejected`: commands naming another vehicle than their key's.
    pub misrouted: u64,
    /// Lockstep with `settle`: steps taken although this process's workers
    /// had not settled within a second.
    pub unsettled: u64,
    /// Over every vehicle's state→command latency (µs).
    pub latency_us_p50: f64,
    pub latency_us_p90: f64,
    pub latency_us_p99: f64,
    pub latency_us_p999: f64,
    pub latency_us_max: f64,
    #[serde(skip)]
    pub latency: Histogram,
    /// Realtime: how late the twin's own ticks fired (µs), p99 and max. A
    /// late command during a late tick comes from this host's scheduling.
    pub tick_lag_us_p99: f64,
    pub tick_lag_us_max: f64,
    /// Wall clock (ms since the Unix epoch) when the mission's first step
    /// went out: aligns `late_by_second` with other clocks of the host.
    pub started_unix_ms: u64,
    /// The seconds of the mission (simulated time from its start) in which
    /// states whose command was late went out, with how many; from each
    /// vehicle's first [`LATE_STEPS_KEPT`](crate::core::LATE_STEPS_KEPT).
    pub late_by_second: Vec<LateSecond>,
    pub per_vehicle: Vec<VehicleReport>,
}

/// The late commands of one second of a mission.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct LateSecond {
    /// Whole seconds of simulated time from the mission's start.
    pub t_s: u64,
    pub late: u64,
    /// Realtime: the twin's worst tick lag in that second (µs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tick_lag_us_max: Option<f64>,
}

/// Late commands by second of the mission, from the steps each vehicle
/// counted late, with the twin's worst tick lag of each second (realtime).
fn late_by_second(per_vehicle: &[VehicleReport], dt: f64, lag: &[f64]) -> Vec<LateSecond> {
    let mut by = std::collections::BTreeMap::<u64, u64>::new();
    for k in per_vehicle.iter().flat_map(|r| &r.late_steps) {
        *by.entry((*k as f64 * dt).floor() as u64).or_default() += 1;
    }
    by.into_iter()
        .map(|(t_s, late)| LateSecond {
            t_s,
            late,
            tick_lag_us_max: lag.get(t_s as usize).copied(),
        })
        .collect()
}

/// How late a realtime twin's ticks fired: over the run, and the worst of
/// each second of the mission.
#[derive(Debug, Default)]
struct TickLag {
    all: Histogram,
    max_by_second: Vec<f64>,
}

impl TickLag {
    fn record(&mut self, t_s: f64, lag_us: f64) {
        self.all.record(lag_us);
        let s = t_s.max(0.0) as usize;
        if self.max_by_second.len() <= s {
            self.max_by_second.resize(s + 1, 0.0);
        }
        self.max_by_second[s] = self.max_by_second[s].max(lag_us);
    }
}

impl TwinReport {
    /// The figures of one vehicle.
    pub fn vehicle(&self, v: &str) -> Option<&VehicleReport> {
        self.per_vehicle.iter().find(|r| r.vehicle == v)
    }

    /// The log of the first vehicle (the only one of a one-vehicle twin).
    pub fn log(&self) -> &[TwinRow] {
        self.per_vehicle.first().map_or(&[], |r| &r.log)
    }
}

/// The twin's per-step log as a CSV that `fit --csv` takes as it is:
/// `episode,vehicle,k,t,v,v_true,s,failsafe`, with `episode` =
/// `{vehicle}/{run_id}` (a restarted twin appends a new episode; samples are
/// never paired across runs) and `s` the speed applied from the row to the
/// next. Every second the new rows of every vehicle go out in one write of
/// whole lines, so a killed twin loses at most the last second. A kill in
/// the middle of that write can still leave a part of a line at the end:
/// the next twin that opens the log cuts it off before it appends, and
/// `fit --csv` drops it (and says so).
pub struct LogFile {
    path: std::path::PathBuf,
    file: std::fs::File,
    /// The lines of one write, kept to reuse its allocation.
    text: String,
    run_id: String,
}

impl std::fmt::Debug for LogFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LogFile").field("path", &self.path).finish()
    }
}

/// The log's header.
pub const LOG_HEADER: &str = "episode,vehicle,k,t,v,v_true,s,failsafe";

impl LogFile {
    /// Opens `path` for appending: the header first if it is new or empty,
    /// and a part of a line left at its end by a killed twin cut off.
    pub fn open(path: &std::path::Path, run_id: &str) -> Result<Self, TwinError> {
        use std::io::Write;
        let failed = |source| TwinError::Log {
            path: path.to_owned(),
            source,
        };
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .read(true)
            .append(true)
            .open(path)
            .map_err(failed)?;
        let (kept, dropped) = cut_partial_line(&mut file).map_err(failed)?;
        if dropped > 0 {
            warn!(
                path = %path.display(),
                bytes = dropped,
                "twin log: cut off a part of a line at its end (a twin stopped while writing it)"
            );
        }
        if kept == 0 {
            file.write_all(format!("{LOG_HEADER}\n").as_bytes())
                .map_err(failed)?;
        }
        Ok(LogFile {
            path: path.to_owned(),
            file,
            text: String::new(),
            run_id: run_id.to_string(),
        })
    }

    /// Adds a vehicle's rows to the next write.
    fn push(&mut self, vehicle: &str, rows: &[TwinRow]) {
        use std::fmt::Write;
        for r in rows {
            // Writing to a String cannot fail.
            let _ = writeln!(
                self.text,
                "{vehicle}/{},{vehicle},{},{},{},{},{},{}",
                self.run_id, r.k, r.t, r.v, r.v_true, r.s, r.failsafe
            );
        }
    }

    /// Writes every slot's new rows, whole lines in one write.
    fn drain(&mut self, slots: &[Arc<Slot>]) -> Result<(), TwinError> {
        use std::io::Write;
        self.text.clear();
        for slot in slots {
            let rows = slot.lock().drain_log();
            self.push(&slot.vehicle, &rows);
        }
        self.file
            .write_all(self.text.as_bytes())
            .map_err(|source| TwinError::Log {
                path: self.path.clone(),
                source,
            })
    }
}

/// Cuts `file` back to the end of its last whole line; returns the bytes
/// kept and the bytes cut (0 when it is empty or ends with a newline).
fn cut_partial_line(file: &mut std::fs::File) -> std::io::Result<(u64, u64)> {
    use std::io::{Read, Seek, SeekFrom};
    let len = file.metadata()?.len();
    // The tail is read back in blocks until a newline: a line of the log is
    // about 100 bytes.
    const BLOCK: u64 = 4096;
    let mut end = len;
    let mut block = Vec::new();
    while end > 0 {
        let start = end.saturating_sub(BLOCK);
        block.resize((end - start) as usize, 0);
        file.seek(SeekFrom::Start(start))?;
        file.read_exact(&mut block)?;
        if let Some(i) = block.iter().rposition(|&b| b == b'\n') {
            let keep = start + i as u64 + 1;
            if keep < len {
                file.set_len(keep)?;
            }
            return Ok((keep, len - keep));
        }
        end = start;
    }
    file.set_len(0)?;
    Ok((0, len))
}

/// One hosted vehicle: its core and its publishers.
struct Slot {
    vehicle: String,
    core: Mutex<TwinCore>,
    state_pub: zenoh::pubsub::Publisher<'static>,
    rpm_key: String,
    /// The command key, declared so its samples take a cached route.
    _rpm_ke: zenoh::key_expr::KeyExpr<'static>,
    finished: AtomicBool,
}

/// What every slot's handler needs.
struct Shared {
    clock: Clock,
    /// The step at which each vehicle is done (first_step + steps).
    steps: Option<u64>,
    settle: bool,
    /// Settles that timed out (a worker stuck for a second).
    unsettled: std::sync::atomic::AtomicU64,
    /// Vehicles that reached `steps`.
    finished: AtomicUsize,
    done: tokio::sync::Notify,
    stop: AtomicBool,
    progress: Option<Arc<std::sync::atomic::AtomicU64>>,
}

impl Slot {
    fn lock(&self) -> std::sync::MutexGuard<'_, TwinCore> {
        self.core.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn put(&self, bytes: Result<Vec<u8>, auvtwin_wire::DecodeError>) {
        match bytes {
            Ok(bytes) => {
                if let Err(e) = self.state_pub.put(bytes).wait() {
                    warn!(key = %self.state_pub.key_expr(), error = %e, "state put failed");
                }
            }
            Err(e) => error!(key = %self.state_pub.key_expr(), error = %e, "state not sent"),
        }
    }

    /// Marks the vehicle finished once it has run every step.
    fn check_finished(&self, core: &TwinCore, shared: &Shared) {
        if let Some(p) = &shared.progress {
            p.fetch_add(1, Ordering::Relaxed);
        }
        if shared.steps.is_some_and(|n| core.k() >= n)
            && !self.finished.swap(true, Ordering::SeqCst)
        {
            shared.finished.fetch_add(1, Ordering::SeqCst);
            shared.done.notify_one();
        }
    }

    /// A command for this vehicle. In lockstep, one that answers the current
    /// state steps the plant and publishes the next state, here.
    fn on_command(&self, payload: &[u8], shared: &Shared) {
        let now = Instant::now();
        let msg = decode_for::<RpmMsg>(payload, &self.vehicle);
        if shared.settle && !dispatch::settle(Duration::from_secs(1)) {
            shared.unsettled.fetch_add(1, Ordering::Relaxed);
        }
        let mut c = self.lock();
        let m = match msg {
            Ok(m) => m,
            Err(e) => {
                c.reject(&self.rpm_key, &e);
                return;
            }
        };
        let outcome = c.on_command(&m, now);
        if shared.clock != Clock::Lockstep || shared.stop.load(Ordering::Relaxed) {
            return;
        }
        let Command::Current(s) = outcome else {
            return;
        };
        if shared.steps.is_some_and(|n| c.k() >= n) {
            return;
        }
        c.step(Some(s));
        let bytes = encode(&c.state(Instant::now()));
        self.check_finished(&c, shared);
        drop(c);
        self.put(bytes);
    }

    /// Publishes the current state.
    fn publish(&self) {
        let bytes = encode(&self.lock().state(Instant::now()));
        self.put(bytes);
    }
}

impl fleet::Served for Slot {
    fn vehicle(&self) -> &str {
        &self.vehicle
    }
    fn serving(&self) -> bool {
        true
    }
    fn status(&self, state: &str, uptime_s: f64) -> auvtwin_wire::StatusMsg {
        self.lock().status(state, uptime_s)
    }
}

/// Validates the settings before anything opens.
fn validate(cfg: &TwinService) -> Result<(), TwinError> {
    cfg.plant.validate("twin config")?;
    PlantConfig::check_spread(cfg.spread)?;
    if cfg.vehicles.is_empty() {
        return Err(TwinError::NoVehicle);
    }
    let mut seen = std::collections::HashSet::new();
    for v in &cfg.vehicles {
        keys::check_vehicle(v)?;
        if !seen.insert(v) {
            return Err(TwinError::Duplicate(v.clone()));
        }
    }
    if !(cfg.speedup.is_finite() && cfg.speedup > 0.0 && cfg.speedup <= 1e4) {
        return Err(TwinError::Speedup(cfg.speedup));
    }
    if cfg.command_timeout.is_zero() {
        return Err(TwinError::CommandTimeout);
    }
    Ok(())
}

/// Runs the twin until every vehicle has run `steps` or `shutdown` resolves.
pub async fn run(
    cfg: TwinService,
    session: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<TwinReport, TwinError> {
    validate(&cfg)?;
    let run_id = cfg
        .run_id
        .clone()
        .unwrap_or_else(|| format!("{:x}-{:x}", cfg.plant.seed, auvtwin_domain::unix_ns()));
    // Lockstep never drops a state (a lost one would stall that vehicle's
    // loop until the failsafe); realtime prefers the freshest.
    let congestion = match cfg.clock {
        Clock::Lockstep => zenoh::qos::CongestionControl::Block,
        Clock::Realtime => zenoh::qos::CongestionControl::Drop,
    };
    let mut slots: Vec<Arc<Slot>> = Vec::with_capacity(cfg.vehicles.len());
    for v in &cfg.vehicles {
        let plant = cfg.plant.for_vehicle(v, cfg.spread);
        slots.push(Arc::new(Slot {
            vehicle: v.clone(),
            core: Mutex::new(TwinCore::starting_at(
                v,
                plant,
                &run_id,
                cfg.keep_log || cfg.log_out.is_some(),
                cfg.first_step,
            )),
            state_pub: fleet::publisher(session, keys::state(v), fleet::Traffic::Loop, congestion)
                .await?,
            rpm_key: keys::rpm(v),
            _rpm_ke: fleet::declare_key(session, keys::rpm(v)).await?,
            finished: AtomicBool::new(false),
        }));
    }
    let by_vehicle: Arc<HashMap<String, Arc<Slot>>> = Arc::new(
        cfg.vehicles
            .iter()
            .cloned()
            .zip(slots.iter().cloned())
            .collect(),
    );
    let mut statuses = fleet::Statuses::new("twin");
    let mut tokens = fleet::Tokens::new("twin");
    for v in &cfg.vehicles {
        statuses.declare(session, v).await;
        tokens.declare(session, v).await?;
    }
    let shared = Arc::new(Shared {
        clock: cfg.clock,
        steps: cfg.steps.map(|n| cfg.first_step.saturating_add(n)),
        settle: cfg.settle && cfg.clock == Clock::Lockstep,
        unsettled: std::sync::atomic::AtomicU64::new(0),
        finished: AtomicUsize::new(0),
        done: tokio::sync::Notify::new(),
        stop: AtomicBool::new(false),
        progress: cfg.progress.clone(),
    });
    let rpm_sub = session
        .declare_subscriber(keys::every("rpm"))
        .callback({
            let (by_vehicle, shared) = (by_vehicle.clone(), shared.clone());
            move |sample| {
                let Some(k) = keys::parse(sample.key_expr().as_str()) else {
                    return;
                };
                // Another twin's vehicle.
                let Some(slot) = by_vehicle.get(k.vehicle).cloned() else {
                    return;
                };
                let shared = shared.clone();
                deliver(move || slot.on_command(&sample.payload().to_bytes(), &shared));
            }
        })
        .await
        .map_err(NodeError::zenoh("subscribing", keys::every("rpm")))?;
    // A shutdown during the wait for the other services ends the run at once.
    tokio::pin!(shutdown);
    let mut stopped = false;
    if let Some(wait) = cfg.wait_for_controller {
        for service in &cfg.wait_for {
            let found = tokio::select! {
                found = fleet::wait_alive(session, service, &cfg.vehicles, wait) => found,
                _ = &mut shutdown => {
                    stopped = true;
                    break;
                }
            };
            let missing = cfg.vehicles.iter().filter(|v| !found.contains(*v)).count();
            if missing > 0 {
                warn!(
                    service = %service,
                    missing,
                    "starting before every vehicle has its {service}"
                );
            }
        }
    }
    info!(run_id = %run_id, clock = ?cfg.clock, vehicles = cfg.vehicles.len(), "twin started");

    let started = Instant::now();
    let started_unix_ms = auvtwin_domain::unix_ns() / 1_000_000;
    let _settling = shared.settle.then(dispatch::settling);
    let clock = {
        let (slots, shared, cfg) = (slots.clone(), shared.clone(), cfg.clone());
        std::thread::Builder::new()
            .name("auvtwin-twin-clock".into())
            .spawn(move || match cfg.clock {
                Clock::Lockstep => {
                    lockstep_clock(&slots, &shared, &cfg);
                    TickLag::default()
                }
                Clock::Realtime => realtime_clock(&slots, &shared, &cfg),
            })
            .map_err(TwinError::ClockThread)?
    };
    let mut status_clock = fleet::StatusClock::new(cfg.status_period);
    let mut log = cfg
        .log_out
        .as_deref()
        .map(|p| LogFile::open(p, &run_id))
        .transpose()?;
    let mut log_clock = tokio::time::interval(Duration::from_secs(1));
    log_clock.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let n = slots.len();
    loop {
        if stopped || (cfg.steps.is_some() && shared.finished.load(Ordering::SeqCst) >= n) {
            break;
        }
        tokio::select! {
            biased;
            _ = &mut shutdown => break,
            _ = shared.done.notified() => {}
            due = status_clock.tick() => {
                statuses.put_due(session, &slots, Some(due), started.elapsed().as_secs_f64()).await;
            }
            _ = log_clock.tick(), if log.is_some() => {
                if let Some(l) = log.as_mut() {
                    if let Err(e) = l.drain(&slots) {
                        error!(error = %auvtwin_node::chain(&e), "twin log: writing stopped");
                        log = None;
                    }
                }
            }
        }
    }
    shared.stop.store(true, Ordering::SeqCst);
    let tick_lag = tokio::task::spawn_blocking(move || clock.join())
        .await
        .map_err(|_| TwinError::ClockPanicked)?
        .map_err(|_| TwinError::ClockPanicked)?;
    drop(rpm_sub);
    if let Some(l) = log.as_mut() {
        l.drain(&slots)?;
    }
    statuses
        .put_due(session, &slots, None, started.elapsed().as_secs_f64())
        .await;
    drop(tokens);
    let wall_s = started.elapsed().as_secs_f64();
    let per_vehicle: Vec<VehicleReport> = slots.iter().map(|s| s.lock().report()).collect();
    let mut latency = Histogram::default();
    for r in &per_vehicle {
        latency.merge(&r.latency);
    }
    let sum = |f: fn(&VehicleReport) -> u64| per_vehicle.iter().map(f).sum::<u64>();
    let report = TwinReport {
        run_id,
        vehicles: per_vehicle.len(),
        steps: per_vehicle.iter().map(|r| r.steps).max().unwrap_or(0),
        total_steps: sum(|r| r.steps),
        wall_s,
        clamped: sum(|r| r.clamped),
        failsafe_steps: sum(|r| r.failsafe_steps),
        failsafe_after_model: sum(|r| r.failsafe_after_model),
        late_commands: sum(|r| r.late_commands),
        late_arrived: sum(|r| r.late_arrived),
        conflicts: sum(|r| r.conflicts),
        stale_commands: sum(|r| r.stale_commands),
        rejected: sum(|r| r.rejected),
        misrouted: sum(|r| r.misrouted),
        unsettled: shared.unsettled.load(Ordering::Relaxed),
        latency_us_p50: latency.percentile(50.0),
        latency_us_p90: latency.percentile(90.0),
        latency_us_p99: latency.percentile(99.0),
        latency_us_p999: latency.percentile(99.9),
        latency_us_max: latency.max(),
        latency,
        tick_lag_us_p99: tick_lag.all.percentile(99.0),
        tick_lag_us_max: tick_lag.all.max(),
        started_unix_ms,
        late_by_second: late_by_second(&per_vehicle, cfg.plant.dt, &tick_lag.max_by_second),
        per_vehicle,
    };
    info!(steps = report.total_steps, "twin stopped");
    Ok(report)
}

/// Lockstep: publishes every vehicle's first state, then fires the failsafe
/// for each vehicle whose command is late. Commands advance the vehicles in
/// the subscriber's handler.
fn lockstep_clock(slots: &[Arc<Slot>], shared: &Shared, cfg: &TwinService) {
    // One handler for the whole kick-off: on a shared session the answers
    // it causes run after it, every vehicle's first state already out.
    frame(|| {
        for slot in slots {
            slot.publish();
        }
    });
    let poll = (cfg.command_timeout / 4).clamp(Duration::from_millis(1), Duration::from_millis(50));
    while !shared.stop.load(Ordering::SeqCst) {
        std::thread::sleep(poll);
        let now = Instant::now();
        frame(|| {
            for slot in slots {
                let mut c = slot.lock();
                if shared.steps.is_some_and(|n| c.k() >= n) || !c.due(now, cfg.command_timeout) {
                    continue;
                }
                c.time_out();
                let bytes = encode(&c.state(Instant::now()));
                slot.check_finished(&c, shared);
                drop(c);
                slot.put(bytes);
            }
        });
    }
}

/// How many phase groups `vehicles` are spread over: whole spacings in a
/// period, at least one, at most one group per vehicle.
fn phase_groups(period: Duration, spacing: Duration, vehicles: usize) -> usize {
    let spacing = spacing.max(Duration::from_micros(1));
    ((period.as_secs_f64() / spacing.as_secs_f64()).floor() as usize).clamp(1, vehicles.max(1))
}

/// Realtime: every vehicle ticks at Ts (of wall clock, divided by the
/// speedup). The fleet is spread over phase groups `group_spacing` apart, so a
/// tick publishes a few states rather than all of them at once — the first
/// states too (tick 0 publishes without stepping). Returns how late the
/// ticks fired.
fn realtime_clock(slots: &[Arc<Slot>], shared: &Shared, cfg: &TwinService) -> TickLag {
    let mut lag = TickLag::default();
    let period = Duration::from_secs_f64(cfg.plant.dt / cfg.speedup);
    let groups = phase_groups(period, cfg.group_spacing, slots.len());
    let start = Instant::now();
    let mut tick: u64 = 0;
    'ticks: loop {
        for g in 0..groups {
            if shared.stop.load(Ordering::SeqCst) {
                break 'ticks;
            }
            let due = start + period.mul_f64(tick as f64 + g as f64 / groups as f64);
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
            let now = Instant::now();
            if tick > 0 {
                lag.record(
                    tick as f64 * cfg.plant.dt,
                    now.saturating_duration_since(due).as_secs_f64() * 1e6,
                );
            }
            frame(|| {
                for slot in slots.iter().skip(g).step_by(groups) {
                    if tick == 0 {
                        slot.publish();
                        continue;
                    }
                    let mut c = slot.lock();
                    if shared.steps.is_some_and(|n| c.k() >= n) {
                        continue;
                    }
                    c.tick(now, cfg.command_timeout);
                    let bytes = encode(&c.state(Instant::now()));
                    slot.check_finished(&c, shared);
                    drop(c);
                    slot.put(bytes);
                }
            });
        }
        if cfg.steps.is_some_and(|n| tick >= n) {
            break;
        }
        tick += 1;
    }
    lag
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_log_left_with_a_part_of_a_line_is_cut_back_to_its_last_whole_line() {
        let dir = std::env::temp_dir().join(format!("auvtwin-log-cut-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("twin.csv");
        let row = |k: u64| TwinRow {
            k,
            t: k as f64 * 0.01,
            v: 0.5,
            v_true: 0.5,
            s: 3.0,
            failsafe: false,
        };
        let mut log = LogFile::open(&path, "r1").unwrap();
        log.push("auv1", &[row(0), row(1)]);
        std::io::Write::write_all(&mut log.file, log.text.as_bytes()).unwrap();
        drop(log);
        let whole = std::fs::read_to_string(&path).unwrap();
        assert_eq!(whole.lines().count(), 3, "{whole}");
        // A kill in the middle of a write: a part of the third row.
        let mut cut = whole.clone();
        cut.push_str("auv1/r1,auv1,2,0.0");
        std::fs::write(&path, &cut).unwrap();
        let mut log = LogFile::open(&path, "r2").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), whole);
        log.push("auv1", &[row(0)]);
        std::io::Write::write_all(&mut log.file, log.text.as_bytes()).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(
            text.ends_with("auv1/r2,auv1,0,0,0.5,0.5,3,false\n"),
            "{text}"
        );
        assert_eq!(text.lines().count(), 4, "{text}");
        // A file with no whole line at all starts again with the header.
        std::fs::write(&path, "episode,veh").unwrap();
        drop(LogFile::open(&path, "r3").unwrap());
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            format!("{LOG_HEADER}\n")
        );
        // A whole log is left as it is.
        std::fs::write(&path, &whole).unwrap();
        drop(LogFile::open(&path, "r4").unwrap());
        assert_eq!(std::fs::read_to_string(&path).unwrap(), whole);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn late_commands_are_grouped_by_the_second_their_state_went_out() {
        let vehicle = |late_steps: Vec<u64>| VehicleReport {
            late_steps,
            ..VehicleReport::default()
        };
        // 100 Hz: steps 0..=99 are the first second.
        let fleet = [vehicle(vec![5, 99, 250]), vehicle(vec![100, 251])];
        let lag = [10.0, 4100.0];
        let by = late_by_second(&fleet, 0.01, &lag);
        let got: Vec<(u64, u64, Option<f64>)> = by
            .iter()
            .map(|s| (s.t_s, s.late, s.tick_lag_us_max))
            .collect();
        assert_eq!(
            got,
            [(0, 2, Some(10.0)), (1, 1, Some(4100.0)), (2, 2, None)]
        );
        assert!(late_by_second(&[vehicle(vec![])], 0.01, &lag).is_empty());
    }

    #[test]
    fn the_tick_lag_keeps_the_worst_of_each_second() {
        let mut lag = TickLag::default();
        lag.record(0.5, 20.0);
        lag.record(0.9, 80.0);
        lag.record(2.0, 30.0);
        assert_eq!(lag.max_by_second, [80.0, 0.0, 30.0]);
        assert_eq!(lag.all.max(), 80.0);
    }

    #[test]
    fn a_fleet_is_spread_over_whole_spacings_of_a_period_and_never_more_groups_than_vehicles() {
        let ms = Duration::from_millis;
        // 1000 vehicles at 10 Hz, 0.5 ms apart: 200 groups of five.
        assert_eq!(phase_groups(ms(100), DEFAULT_GROUP_SPACING, 1000), 200);
        // 100 vehicles at 100 Hz: 20 groups of five; at 1 ms, ten of ten.
        assert_eq!(phase_groups(ms(10), DEFAULT_GROUP_SPACING, 100), 20);
        assert_eq!(phase_groups(ms(10), ms(1), 100), 10);
        // A part of a spacing left over makes no group of its own.
        assert_eq!(phase_groups(ms(10), Duration::from_micros(3000), 100), 3);
        // Fewer vehicles than spacings: one group each.
        assert_eq!(phase_groups(ms(10), DEFAULT_GROUP_SPACING, 3), 3);
        // A spacing beyond the period (or a fast speedup): all in one group.
        assert_eq!(phase_groups(ms(1), ms(2), 100), 1);
        assert_eq!(phase_groups(ms(10), DEFAULT_GROUP_SPACING, 0), 1);
        // A zero spacing cannot divide by zero: at most one group per vehicle.
        assert_eq!(phase_groups(ms(10), Duration::ZERO, 100), 100);
    }
}
