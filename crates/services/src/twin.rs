//! The twin service: every vehicle's [`TwinCore`] on the generic driver.
//! It hears each vehicle's commands (`auv/{v}/rpm`, in the callback that
//! delivers them) and publishes its states; the cores' own deadlines are
//! its clock (the lockstep failsafe, the realtime ticks spread over phase
//! groups). It writes the per-step log that `fit --csv` takes.

use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use auvtwin_node::fleet::{self, Traffic};
use auvtwin_node::{
    DriverSettings, Emit, Hear, HostSettings, Made, NodeError, Sample, Say, Service, Vehicle,
};
use auvtwin_twin::{
    Clock, ClockSettings, ConfigError, PlantConfig, TickLag, TwinCore, TwinInput, TwinOutput,
    TwinRow, TwinStats, TwinVehicleReport,
};
use auvtwin_wire::{
    decode_for, keys, status_of, Histogram, Kind, Role, RpmMsg, Stats, StatusMsg, Vehicles,
};
use serde::{Deserialize, Serialize};
use tracing::{error, warn};
use zenoh::qos::CongestionControl;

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
    #[error("twin: the phase-group spacing {0:?} must be within 50 µs ..= 1 s")]
    GroupSpacing(Duration),
    #[error("twin log {}", path.display())]
    Log {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// Settings of the twin service.
#[derive(Debug, Clone)]
pub struct TwinSettings {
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
    /// Run id (None: random).
    pub run_id: Option<String>,
    /// Keep the per-step log in the report.
    pub keep_log: bool,
    /// Write the per-step log to this CSV as the run goes (appended, every
    /// second; see [`LogFile`]) instead of keeping it in the report.
    pub log_out: Option<std::path::PathBuf>,
    /// Before the first step, wait up to this long for the liveliness tokens
    /// of the services in `wait_for`, for every vehicle (so lockstep does not
    /// start on the failsafe).
    pub wait: Option<Duration>,
    /// Services to wait for (default: the controller).
    pub wait_for: Vec<Role>,
    /// The vehicles whose services `wait_for` waits for (None: this twin's
    /// own). A fleet split into partitions starts every partition's
    /// mission at once by naming the whole fleet (and `Role::Twin`).
    pub wait_vehicles: Option<Vec<String>>,
    /// Realtime: simulated seconds per wall second (1 = real time; 10 runs
    /// the 100 Hz loop at 1 kHz of wall clock). Ignored in lockstep.
    pub speedup: f64,
    /// Realtime: the wall-clock spacing of the phase groups a fleet's ticks
    /// are spread over (a period of 100 ms at 0.5 ms: 200 groups). Finer
    /// costs wake-ups; coarser leaves more states per group and a batch a
    /// router holds waits longer for the next group to push it out.
    pub group_spacing: Duration,
}

/// The default [`TwinSettings::group_spacing`]. Measured against 1 ms with
/// twin and controller handed over (`--handover`), 1000 vehicles at 10 Hz,
/// one day: p50 0.28–0.30 against 0.39–0.41 ms, p99 1.26–1.70 against
/// 1.46–2.26 ms, a fifth to a third more CPU (docs/PERFORMANCE.md).
pub const DEFAULT_GROUP_SPACING: Duration = Duration::from_micros(500);

impl TwinSettings {
    /// Defaults: lockstep, 500 ms command timeout, status every second.
    pub fn new(plant: PlantConfig, vehicle: &str) -> Self {
        Self::fleet(plant, vec![vehicle.to_string()])
    }

    /// As [`TwinSettings::new`], for several vehicles.
    pub fn fleet(plant: PlantConfig, vehicles: Vec<String>) -> Self {
        TwinSettings {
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
            wait: Some(Duration::from_secs(10)),
            wait_for: vec![Role::Controller],
            wait_vehicles: None,
            speedup: 1.0,
            group_spacing: DEFAULT_GROUP_SPACING,
        }
    }

    /// Rejects settings the twin cannot run with, naming them.
    pub fn validate(&self) -> Result<(), TwinError> {
        self.plant.validate("twin config")?;
        PlantConfig::check_spread(self.spread)?;
        if self.vehicles.is_empty() {
            return Err(TwinError::NoVehicle);
        }
        let mut seen = std::collections::HashSet::new();
        for v in &self.vehicles {
            keys::check_vehicle(v)?;
            if !seen.insert(v) {
                return Err(TwinError::Duplicate(v.clone()));
            }
        }
        if !(self.speedup.is_finite() && self.speedup > 0.0 && self.speedup <= 1e4) {
            return Err(TwinError::Speedup(self.speedup));
        }
        if self.command_timeout.is_zero() {
            return Err(TwinError::CommandTimeout);
        }
        let spacing = Duration::from_micros(50)..=Duration::from_secs(1);
        if !spacing.contains(&self.group_spacing) {
            return Err(TwinError::GroupSpacing(self.group_spacing));
        }
        Ok(())
    }

    /// The wall time between two realtime ticks.
    fn period(&self) -> Duration {
        Duration::from_secs_f64(self.plant.dt / self.speedup)
    }
}

/// How many phase groups `vehicles` are spread over: whole spacings in a
/// period, at least one, at most one group per vehicle.
pub fn phase_groups(period: Duration, spacing: Duration, vehicles: usize) -> usize {
    let spacing = spacing.max(Duration::from_micros(1));
    ((period.as_secs_f64() / spacing.as_secs_f64()).floor() as usize).clamp(1, vehicles.max(1))
}

/// What a twin run did: fleet totals and each vehicle's figures.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TwinReport {
    pub run_id: String,
    pub vehicles: usize,
    /// Steps per vehicle (the most any vehicle ran).
    pub steps_per_vehicle: u64,
    pub wall_s: f64,
    /// Every vehicle's counters summed: `steps` is the fleet's steps.
    #[serde(flatten)]
    pub totals: TwinStats,
    pub rejected: u64,
    /// Of `rejected`: commands naming another vehicle than their key's.
    pub misrouted: u64,
    /// Over every vehicle's state→command latency (µs).
    #[serde(deserialize_with = "auvtwin_wire::figure")]
    pub latency_us_p50: f64,
    #[serde(deserialize_with = "auvtwin_wire::figure")]
    pub latency_us_p90: f64,
    #[serde(deserialize_with = "auvtwin_wire::figure")]
    pub latency_us_p99: f64,
    #[serde(deserialize_with = "auvtwin_wire::figure")]
    pub latency_us_p999: f64,
    #[serde(deserialize_with = "auvtwin_wire::figure")]
    pub latency_us_max: f64,
    #[serde(skip)]
    pub latency: Histogram,
    /// Realtime: how late the twin's own ticks fired (µs), p99 and max (0
    /// in lockstep, which has no ticks). A late command during a late tick
    /// comes from this host's scheduling.
    #[serde(deserialize_with = "auvtwin_wire::figure")]
    pub tick_lag_us_p99: f64,
    #[serde(deserialize_with = "auvtwin_wire::figure")]
    pub tick_lag_us_max: f64,
    /// Wall clock (ms since the Unix epoch) when the mission's first step
    /// went out: aligns `late_by_second` with other clocks of the host.
    pub started_unix_ms: u64,
    /// The seconds of the mission (simulated time from its start) in which
    /// states whose command was late went out, with how many; from each
    /// vehicle's first [`LATE_STEPS_KEPT`](auvtwin_twin::LATE_STEPS_KEPT).
    pub late_by_second: Vec<LateSecond>,
    pub per_vehicle: Vec<TwinVehicleReport>,
}

/// The late commands of one second of a mission.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
pub fn late_by_second(per_vehicle: &[TwinVehicleReport], dt: f64, lag: &[f64]) -> Vec<LateSecond> {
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

impl TwinReport {
    /// The figures of one vehicle.
    pub fn vehicle(&self, v: &str) -> Option<&TwinVehicleReport> {
        self.per_vehicle.iter().find(|r| r.vehicle == v)
    }

    /// The log of the first vehicle (the only one of a one-vehicle twin).
    pub fn log(&self) -> &[TwinRow] {
        self.per_vehicle.first().map_or(&[], |r| &r.log)
    }

    /// The fleet's report from each vehicle's.
    pub fn of(run_id: String, wall_s: f64, dt: f64, per_vehicle: Vec<TwinVehicleReport>) -> Self {
        let mut totals = TwinStats::default();
        let (mut latency, mut lag) = (Histogram::default(), TickLag::default());
        let (mut rejected, mut misrouted) = (0, 0);
        for r in &per_vehicle {
            totals.merge(&r.stats);
            latency.merge(&r.latency);
            lag.merge(&r.tick_lag);
            rejected += r.rejected;
            misrouted += r.misrouted;
        }
        TwinReport {
            run_id,
            vehicles: per_vehicle.len(),
            steps_per_vehicle: per_vehicle.iter().map(|r| r.stats.steps).max().unwrap_or(0),
            wall_s,
            totals,
            rejected,
            misrouted,
            latency_us_p50: latency.percentile(50.0),
            latency_us_p90: latency.percentile(90.0),
            latency_us_p99: latency.percentile(99.0),
            latency_us_p999: latency.percentile(99.9),
            latency_us_max: latency.max(),
            latency,
            tick_lag_us_p99: if lag.all.count() == 0 {
                0.0
            } else {
                lag.all.percentile(99.0)
            },
            tick_lag_us_max: if lag.all.count() == 0 {
                0.0
            } else {
                lag.all.max()
            },
            started_unix_ms: 0,
            late_by_second: late_by_second(&per_vehicle, dt, &lag.max_by_second),
            per_vehicle,
        }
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
/// `fit --csv` drops it (and says so). A write that fails (a full disk)
/// stops the log, logged once; the rows are not kept in memory.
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
    pub fn push(&mut self, vehicle: &str, rows: &[TwinRow]) {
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

    /// Writes what was pushed, whole lines in one write.
    pub fn write(&mut self) -> Result<(), TwinError> {
        use std::io::Write;
        let written = self.file.write_all(self.text.as_bytes());
        self.text.clear();
        written.map_err(|source| TwinError::Log {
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

/// The twin as a [`Service`] of the generic driver.
struct Twin {
    cfg: TwinSettings,
    run_id: String,
    clock: ClockSettings,
    groups: usize,
    log: Mutex<Option<LogFile>>,
    /// When the mission's first step went out (ms since the Unix epoch).
    started_unix_ms: std::sync::atomic::AtomicU64,
    /// The watches `--wait-for` waited on, kept to the end of the run.
    waited: Mutex<Vec<fleet::Alive>>,
}

impl Twin {
    /// The offset of `vehicle`'s realtime ticks: its phase group's.
    fn phase(&self, vehicle: &str) -> Duration {
        let i = self.cfg.vehicles.iter().position(|v| v == vehicle);
        let g = i.unwrap_or(0) % self.groups;
        self.clock.period.mul_f64(g as f64 / self.groups as f64)
    }

    /// Writes every vehicle's new rows in one write. After a write failed
    /// (a full or failing disk) the rows are still drained, and dropped:
    /// they must not pile up in memory for the rest of the mission.
    fn write_log(&self, vehicles: &[Arc<Vehicle<Self>>]) {
        let mut guard = self.log.lock().unwrap_or_else(|p| p.into_inner());
        let Some(log) = guard.as_mut() else {
            if self.cfg.log_out.is_some() {
                for v in vehicles {
                    drop(v.core().drain_log());
                }
            }
            return;
        };
        for v in vehicles {
            let rows = v.core().drain_log();
            log.push(&v.id, &rows);
        }
        if let Err(e) = log.write() {
            error!(error = %auvtwin_node::chain(&e), "twin log: writing stopped");
            *guard = None;
        }
    }
}

impl Service for Twin {
    type Core = TwinCore;
    type Extra = ();

    fn role(&self) -> Role {
        Role::Twin
    }

    fn hears(&self, _vehicle: &str) -> Vec<Hear> {
        vec![Hear::inline(0, Kind::Rpm)]
    }

    fn says(&self, vehicle: &str) -> Vec<Say> {
        // Lockstep never drops a state (a lost one would stall that
        // vehicle's loop until the failsafe); realtime prefers the freshest.
        let congestion = match self.cfg.clock {
            Clock::Lockstep => CongestionControl::Block,
            Clock::Realtime => CongestionControl::Drop,
        };
        vec![Say::json(keys::state(vehicle), Traffic::Loop, congestion)]
    }

    fn make(&self, vehicle: &str) -> Result<Made<Self>, NodeError> {
        let plant = self.cfg.plant.for_vehicle(vehicle, self.cfg.spread);
        let core = TwinCore::new(
            vehicle,
            plant,
            &self.run_id,
            self.clock.clone(),
            self.phase(vehicle),
        );
        Ok(Made {
            core,
            extra: (),
            held: None,
        })
    }

    fn input(&self, v: &Vehicle<Self>, _port: u8, s: Sample<'_>) -> Option<TwinInput> {
        Some(match decode_for::<RpmMsg>(s.payload, &v.id) {
            Ok(m) => TwinInput::Command(m),
            Err(e) => TwinInput::Rejected(e),
        })
    }

    fn output(
        &self,
        _v: &Vehicle<Self>,
        _core: &mut TwinCore,
        out: TwinOutput,
        _since: std::time::Instant,
    ) -> Vec<Emit> {
        match out {
            TwinOutput::State(st) => Emit::encoded(0, &st.vehicle, &st).into_iter().collect(),
            TwinOutput::Finished => vec![Emit::Finished],
        }
    }

    fn start(&self) -> Option<TwinInput> {
        Some(TwinInput::Start)
    }

    fn ready<'a>(
        &'a self,
        session: &'a zenoh::Session,
        vehicles: &'a [String],
    ) -> Pin<Box<dyn Future<Output = ()> + Send + 'a>> {
        Box::pin(async move {
            let Some(wait) = self.cfg.wait else { return };
            let vehicles = self.cfg.wait_vehicles.as_deref().unwrap_or(vehicles);
            for role in &self.cfg.wait_for {
                let found = fleet::wait_alive(session, *role, vehicles, wait).await;
                let missing = vehicles.iter().filter(|v| !found.contains(v)).count();
                if missing > 0 {
                    warn!(service = %role, missing, "starting before every vehicle has its {role}");
                }
                (self.waited.lock().unwrap_or_else(|p| p.into_inner())).push(found);
            }
            self.started_unix_ms.store(
                auvtwin_domain::unix_ns() / 1_000_000,
                std::sync::atomic::Ordering::Release,
            );
            tracing::info!(run_id = %self.run_id, clock = ?self.cfg.clock, vehicles = vehicles.len(), "mission started");
        })
    }

    fn status(&self, core: &TwinCore, state: &str, uptime_s: f64) -> StatusMsg {
        status_of(
            Role::Twin,
            state,
            uptime_s,
            core.stats(),
            core.rejections(),
            &[("step", core.k() as f64)],
        )
    }

    fn every_second(&self, vehicles: &[Arc<Vehicle<Self>>]) {
        self.write_log(vehicles);
    }

    fn stops_when_finished(&self) -> bool {
        self.cfg.steps.is_some()
    }
}

/// A random run id: the seed and [`crate::random_bits`].
fn random_run_id(seed: u64) -> String {
    format!("{seed:x}-{:016x}", crate::random_bits())
}

/// Runs the twin until every vehicle has run `steps` or `shutdown` resolves.
pub async fn run(
    cfg: TwinSettings,
    session: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<TwinReport, TwinError> {
    cfg.validate()?;
    let run_id = cfg
        .run_id
        .clone()
        .unwrap_or_else(|| random_run_id(cfg.plant.seed));
    let clock = ClockSettings {
        clock: cfg.clock,
        command_timeout: cfg.command_timeout,
        period: cfg.period(),
        first_step: cfg.first_step,
        steps: cfg.steps,
        keep_log: cfg.keep_log || cfg.log_out.is_some(),
    };
    let log = cfg
        .log_out
        .as_deref()
        .map(|p| LogFile::open(p, &run_id))
        .transpose()?;
    let groups = match cfg.clock {
        Clock::Realtime => phase_groups(clock.period, cfg.group_spacing, cfg.vehicles.len()),
        Clock::Lockstep => 1,
    };
    let (keep_log, dt) = (cfg.keep_log, cfg.plant.dt);
    let settings = DriverSettings {
        host: HostSettings::active(Vehicles::List(cfg.vehicles.clone())),
        status_period: cfg.status_period,
    };
    let twin = Twin {
        cfg,
        run_id: run_id.clone(),
        clock,
        groups,
        log: Mutex::new(log),
        started_unix_ms: std::sync::atomic::AtomicU64::new(auvtwin_domain::unix_ns() / 1_000_000),
        waited: Mutex::new(Vec::new()),
    };
    let outcome = auvtwin_node::driver::run(twin, settings, session, shutdown).await?;
    let started_unix_ms = outcome
        .service
        .started_unix_ms
        .load(std::sync::atomic::Ordering::Acquire);
    let per_vehicle: Vec<TwinVehicleReport> = outcome
        .vehicles
        .iter()
        .map(|v| {
            let mut r = v.core().report();
            if !keep_log {
                r.log.clear();
            }
            r
        })
        .collect();
    let mut report = TwinReport::of(run_id, outcome.wall_s, dt, per_vehicle);
    report.started_unix_ms = started_unix_ms;
    tracing::info!(steps = report.totals.steps, "twin stopped");
    Ok(report)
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
        log.write().unwrap();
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
        log.write().unwrap();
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
        let vehicle = |late_steps: Vec<u64>| TwinVehicleReport {
            late_steps,
            ..TwinVehicleReport::default()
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
        let mut other = TickLag::default();
        other.record(1.5, 7.0);
        lag.merge(&other);
        assert_eq!(lag.max_by_second, [80.0, 7.0, 30.0]);
        assert_eq!(lag.all.max(), 80.0);
        assert_eq!(lag.all.count(), 4);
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

    #[test]
    fn two_run_ids_of_one_seed_differ() {
        assert_ne!(random_run_id(1), random_run_id(1));
        assert!(random_run_id(255).starts_with("ff-"));
    }
}
