//! `bench fleet`: a fleet of vehicles on one machine, an auvtwin router on
//! loopback and the services as client processes of this binary, with
//! what the host did while it ran; the old deployment (three processes per
//! vehicle) as the baseline.

use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use auvtwin_services::controller::ControllerReport;
use auvtwin_services::identifier::IdentifierReport;
use auvtwin_services::twin::{LateSecond, TwinReport};
use auvtwin_twin::{Clock, PlantConfig, Preset};
use serde::{Deserialize, Serialize};

use crate::{host, Guard};

/// A service's report as its process prints it: the report and its CPU.
#[derive(Debug, Deserialize)]
struct Printed<R> {
    #[serde(flatten)]
    report: R,
    #[serde(default)]
    cpu_s: Option<f64>,
}

/// What `record --json` prints.
#[derive(Debug, Deserialize)]
struct Recorded {
    messages: u64,
    per_key: std::collections::BTreeMap<String, u64>,
}

/// User + system CPU seconds a process has used so far (from /proc; NaN
/// where it cannot be read).
pub fn cpu_seconds(pid: u32) -> f64 {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return f64::NAN;
    };
    // The command name in parentheses may hold spaces: fields start after it.
    let Some((_, rest)) = stat.rsplit_once(')') else {
        return f64::NAN;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let (Some(ut), Some(st)) = (f.get(11), f.get(12)) else {
        return f64::NAN;
    };
    let (Ok(ut), Ok(st)) = (ut.parse::<f64>(), st.parse::<f64>()) else {
        return f64::NAN;
    };
    host::clock_ticks_per_s().map_or(f64::NAN, |hz| (ut + st) / hz)
}

/// What `bench fleet` runs.
#[derive(Debug, Clone)]
pub struct FleetBench {
    pub vehicles: usize,
    pub preset: Preset,
    pub clock: Clock,
    /// Simulated seconds per vehicle.
    pub duration_s: f64,
    pub spread: f64,
    /// Also run `auvtwin record` on the fleet (a fourth client process).
    pub record: bool,
    /// Run the twin and the controller with `--handover` (realtime only).
    pub handover: bool,
    /// Realtime: the twin's phase-group spacing (µs).
    pub group_spacing_us: u64,
    /// Run the identifier's change detector and health fit (against the
    /// preset's plant); false: `--no-drift`.
    pub drift: bool,
}

impl FleetBench {
    /// The preset's name on the command line.
    fn preset_name(&self) -> &'static str {
        match self.preset {
            Preset::Paper => "paper",
            Preset::Lrauv => "lrauv",
        }
    }
}

/// Figures of a fleet run.
#[derive(Debug, Clone, Serialize)]
pub struct FleetFigures {
    pub setup: String,
    pub vehicles: usize,
    /// The twin and the controller ran with `--handover`.
    pub handover: bool,
    /// Realtime: the twin's phase groups were this many µs apart.
    pub group_spacing_us: Option<u64>,
    pub processes: usize,
    /// Steps per vehicle.
    pub steps: u64,
    pub total_steps: u64,
    pub wall_s: f64,
    /// Fleet steps per wall second.
    pub steps_per_s: f64,
    pub late_commands: u64,
    /// Of `late_commands`: those whose command came during the next step
    /// (the rest were lost, or later still).
    pub late_arrived: u64,
    /// Commands that came two or more steps late (never applied).
    pub stale_commands: u64,
    pub failsafe_steps: u64,
    pub failsafe_after_model: u64,
    pub conflicts: u64,
    pub clamped: u64,
    pub latency_us_p50: f64,
    pub latency_us_p90: f64,
    pub latency_us_p99: f64,
    pub latency_us_p999: f64,
    pub latency_us_max: f64,
    pub tick_lag_us_p99: f64,
    /// The twin's worst tick lag (µs): a burst of late commands while the
    /// twin's own tick was as late is the whole host stalling.
    pub tick_lag_us_max: f64,
    /// The host over the mission (realtime): CPU time the hypervisor took
    /// from this machine (ms, every CPU together), its worst second, and
    /// the worst wake-up lag of a bench thread sleeping 10 ms at a time.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub host_steal_ms: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub host_steal_ms_max_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub host_probe_lag_us_max: Option<f64>,
    /// The host over the mission (realtime): CPU seconds the whole
    /// machine was busy (every process, every network namespace), over
    /// the mission's seconds, and that as cores.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub host_busy_cpu_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub host_busy_cores: Option<f64>,
    /// The seconds of the mission with late commands: how many, the twin's
    /// worst tick lag, and (realtime) what the host did in that second.
    pub late_by_second: Vec<LateSecondFigures>,
    /// Models the identifier(s) published.
    pub models: u64,
    /// Vehicles that reached the MPC.
    pub vehicles_on_mpc: u64,
    /// User + system CPU seconds of each process kind over the run.
    pub cpu_s: std::collections::BTreeMap<String, f64>,
    /// Twin, controller and identifier together.
    pub cpu_s_services: f64,
    /// With `--record`: states the twin published (k = 0..=steps of every
    /// vehicle), and what the recorder wrote.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub published_states: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recorded_states: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recorded_messages: Option<u64>,
    /// The recorder's CPU over the services' CPU.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recorder_cpu_vs_services: Option<f64>,
    /// The services' CPU in this run over theirs in the same fleet's run
    /// without the recorder, measured just before.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub services_cpu_vs_unrecorded: Option<f64>,
    /// The identifier ran its change detector and health fit.
    pub drift: bool,
    /// With `--drift-cost` (on each run with them): the identifier's CPU
    /// with change detection and health over its CPU in the run without
    /// them that ran beside it, at the same time.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub identifier_cpu_vs_no_drift: Option<f64>,
}

impl std::fmt::Display for FleetFigures {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "{}", self.setup)?;
        writeln!(
            f,
            "  {} vehicles, {} processes: {} steps per vehicle ({} in all) in {:.1} s wall, {:.0} fleet steps/s",
            self.vehicles, self.processes, self.steps, self.total_steps, self.wall_s, self.steps_per_s
        )?;
        writeln!(
            f,
            "  late commands {} ({} came during the next step, {} stale commands later still), failsafe steps {} ({} after the first model), conflicts {}, clamped {}",
            self.late_commands, self.late_arrived, self.stale_commands, self.failsafe_steps, self.failsafe_after_model, self.conflicts, self.clamped
        )?;
        write!(
            f,
            "  state -> command p50 {:.0} us, p90 {:.0} us, p99 {:.0} us, p99.9 {:.0} us, max {:.0} us",
            self.latency_us_p50,
            self.latency_us_p90,
            self.latency_us_p99,
            self.latency_us_p999,
            self.latency_us_max
        )?;
        // Lockstep has no ticks to be late.
        if self.tick_lag_us_p99.is_finite() {
            write!(
                f,
                "; twin tick lag p99 {:.0} us, max {:.0} us",
                self.tick_lag_us_p99, self.tick_lag_us_max
            )?;
        }
        writeln!(f)?;
        if let (Some(steal), Some(lag)) = (self.host_steal_ms, self.host_probe_lag_us_max) {
            writeln!(
                f,
                "  host: {steal:.0} ms stolen by the hypervisor ({:.0} ms in the worst second); a 10 ms sleep woke up to {:.1} ms late",
                self.host_steal_ms_max_s.unwrap_or(0.0),
                lag / 1e3
            )?;
        }
        if let (Some(busy), Some(cores)) = (self.host_busy_cpu_s, self.host_busy_cores) {
            writeln!(
                f,
                "  the machine over the mission: {busy:.1} cpu_s busy, {cores:.2} cores"
            )?;
        }
        for s in self.late_by_second.iter().take(LATE_SECONDS_SHOWN) {
            write!(f, "  late at {} s: {}", s.twin.t_s, s.twin.late)?;
            if let Some(l) = s.twin.tick_lag_us_max {
                write!(f, "; twin tick lag {:.1} ms", l / 1e3)?;
            }
            if let Some(h) = s.host {
                if let Some(st) = h.steal_ms {
                    write!(f, ", steal {st:.0} ms")?;
                }
                write!(f, ", probe lag {:.1} ms", h.probe_lag_us_max / 1e3)?;
            }
            writeln!(f)?;
        }
        if self.late_by_second.len() > LATE_SECONDS_SHOWN {
            writeln!(
                f,
                "  … late commands in {} seconds in all (--json lists each)",
                self.late_by_second.len()
            )?;
        }
        writeln!(
            f,
            "  models {}, vehicles on the MPC {}/{}",
            self.models, self.vehicles_on_mpc, self.vehicles
        )?;
        let cpu: Vec<String> = self
            .cpu_s
            .iter()
            .map(|(k, v)| format!("{k} {v:.1}"))
            .collect();
        write!(
            f,
            "  cpu_s {} (services together {:.1} over {:.1} s)",
            cpu.join(", "),
            self.cpu_s_services,
            self.wall_s
        )?;
        if let (Some(p), Some(r), Some(m), Some(c)) = (
            self.published_states,
            self.recorded_states,
            self.recorded_messages,
            self.recorder_cpu_vs_services,
        ) {
            write!(
                f,
                "\n  recorder: {r} of {p} states on disk ({} dropped), {m} messages in all; its CPU {:.1} % of the services'",
                p.saturating_sub(r),
                100.0 * c
            )?;
        }
        if let Some(x) = self.services_cpu_vs_unrecorded {
            write!(
                f,
                "\n  the services' CPU with the recorder: {x:.3}x the run without it"
            )?;
        }
        if let Some(x) = self.identifier_cpu_vs_no_drift {
            write!(
                f,
                "\n  the identifier's CPU with change detection and health: {x:.3}x the run without them beside it"
            )?;
        }
        Ok(())
    }
}

/// Late seconds the printed report lists.
const LATE_SECONDS_SHOWN: usize = 10;

/// The late commands of one second of a fleet's mission, beside the host.
#[derive(Debug, Clone, Serialize)]
pub struct LateSecondFigures {
    /// The twin's figures of the second.
    #[serde(flatten)]
    pub twin: LateSecond,
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub host: Option<host::HostSecond>,
}

/// The host figures of a realtime mission of `seconds` from `start_ms`:
/// steal over it, its worst second, the probe's worst lag; and each of the
/// twin's late seconds beside the host in it. Without samples (lockstep:
/// simulated seconds are not the host's), the late seconds alone.
fn host_figures(
    samples: Option<&[host::Sample]>,
    start_ms: u64,
    seconds: u64,
    late: Vec<LateSecond>,
) -> (
    Option<host::HostSecond>,
    Option<f64>,
    Vec<LateSecondFigures>,
) {
    let over = |from_s: u64, to_s: u64| {
        samples.and_then(|s| host::over(s, start_ms + 1000 * from_s, start_ms + 1000 * to_s))
    };
    let by_second: Vec<Option<host::HostSecond>> = (0..seconds).map(|t| over(t, t + 1)).collect();
    let worst = by_second
        .iter()
        .filter_map(|h| h.and_then(|h| h.steal_ms))
        .reduce(f64::max);
    let late = late
        .into_iter()
        .map(|twin| LateSecondFigures {
            host: match by_second.get(twin.t_s as usize) {
                Some(h) => *h,
                None => over(twin.t_s, twin.t_s + 1),
            },
            twin,
        })
        .collect();
    (over(0, seconds), worst, late)
}

/// A child process of this binary, and its role.
pub(crate) struct Proc {
    pub(crate) role: &'static str,
    pub(crate) child: Guard,
}

pub(crate) fn spawn_proc(role: &'static str, args: &[String]) -> Result<Proc> {
    spawn_proc_with(role, args, &[])
}

/// A network-namespace host to run processes on: host `.1` of `.0`.
pub(crate) type OnHost<'a> = Option<(&'a crate::netns::Hosts, usize)>;

/// [`spawn_proc`] with these variables set in the child's environment.
pub(crate) fn spawn_proc_with(
    role: &'static str,
    args: &[String],
    env: &[(&str, String)],
) -> Result<Proc> {
    spawn_proc_on(None, role, args, env)
}

/// [`spawn_proc_with`], on a network-namespace host (`ip netns exec`,
/// which execs the binary: the child's pid is the service's, for its CPU).
pub(crate) fn spawn_proc_on(
    on: OnHost,
    role: &'static str,
    args: &[String],
    env: &[(&str, String)],
) -> Result<Proc> {
    let exe = std::env::current_exe().context("locating the auvtwin binary")?;
    let mut command = match on {
        Some((hosts, i)) => hosts.command(i, exe),
        None => Command::new(exe),
    };
    let child = command
        .args(args)
        .envs(env.iter().map(|(k, v)| (*k, v.as_str())))
        .env(
            "RUST_LOG",
            std::env::var("RUST_LOG").unwrap_or_else(|_| "warn".into()),
        )
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("spawning the {role} process"))?;
    Ok(Proc {
        role,
        child: Guard::new(child),
    })
}

fn interrupt(p: &mut Proc) {
    p.child.interrupt();
}

/// The arguments every service of the bench takes.
fn fleet_args(opts: &FleetBench, ep: &str) -> Vec<String> {
    let mut a: Vec<String> = ["--mode", "client", "--no-multicast-scouting", "-e", ep]
        .iter()
        .map(|s| s.to_string())
        .collect();
    // The network-namespace LAN is beyond loopback: its processes run
    // --insecure (the services' own test of an endpoint).
    if !auvtwin_node::net::listen_is_safe(ep) {
        a.push("--insecure".into());
    }
    if opts.preset == Preset::Lrauv {
        // The lrauv scenario: its plant, a 20 s reference and an
        // identification policy scaled to 10 Hz.
        a.extend(["--scenario".into(), "lrauv-wear".into()]);
    }
    a
}

fn steps_of(opts: &FleetBench) -> u64 {
    let dt = PlantConfig::preset(opts.preset).dt;
    (opts.duration_s / dt).round() as u64
}

fn clock_name(c: Clock) -> &'static str {
    match c {
        Clock::Lockstep => "lockstep",
        Clock::Realtime => "realtime",
    }
}

/// An auvtwin router listening on `ep`, connected to `peers` (a mesh),
/// counting the puts of `stats_keys` on each session.
pub(crate) fn router(
    on: OnHost,
    ep: &str,
    peers: &[String],
    stats_keys: &[String],
) -> Result<Proc> {
    let mut args: Vec<String> = ["router", "-l", ep, "--no-multicast-scouting"]
        .map(String::from)
        .to_vec();
    for p in peers {
        args.extend(["-e".to_string(), p.clone()]);
    }
    for k in stats_keys {
        args.extend(["--stats-key".to_string(), k.clone()]);
    }
    // The network-namespace LAN is beyond loopback: its processes run
    // --insecure (the services' own test of an endpoint).
    if !auvtwin_node::net::listen_is_safe(ep) {
        args.push("--insecure".into());
    }
    spawn_proc_on(on, "router", &args, &[])
}

/// Waits for a process's JSON report on stdout, as its own type.
pub(crate) fn json_report<T: serde::de::DeserializeOwned>(p: Proc) -> Result<T> {
    let role = p.role;
    let out = p
        .child
        .wait_with_output()
        .with_context(|| format!("waiting for the {role}"))?;
    if !out.status.success() {
        bail!("{role} process failed: {}", out.status);
    }
    crate::parse(&out.stdout, &format!("the {role}'s report"))
}

/// The fleet as one twin, one controller and one identifier process, all
/// clients of an auvtwin router on loopback.
pub fn fleet(opts: &FleetBench) -> Result<FleetFigures> {
    check(opts)?;
    let ep = free_endpoint()?;
    let mut router = router(None, &ep, &[], &[])?;
    std::thread::sleep(Duration::from_millis(300));
    let fig = trio(
        None,
        opts,
        &ep,
        &format!("auv{{1..{}}}", opts.vehicles),
        opts.vehicles,
        None,
    );
    let cpu_router = cpu_seconds(router.child.id());
    interrupt(&mut router);
    let mut fig = fig?;
    fig.cpu_s.insert("router".to_string(), cpu_router);
    Ok(fig)
}

/// The options a fleet run cannot take.
pub(crate) fn check(opts: &FleetBench) -> Result<()> {
    if opts.vehicles == 0 {
        bail!("bench fleet: --vehicles must be >= 1");
    }
    if opts.handover && opts.clock != Clock::Realtime {
        bail!("bench fleet: the runtime handover is for the realtime clock only");
    }
    Ok(())
}

/// A loopback endpoint on a port free now.
pub(crate) fn free_endpoint() -> Result<String> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    Ok(format!("tcp/127.0.0.1:{port}"))
}

/// Trios run at once as partitions of one fleet: each twin's mission
/// starts when every partition's services and twin are up, and no trio
/// stops its services before every twin has finished. One partition's
/// start-up or shut-down (thousands of declarations the router matches
/// against the fleet's) is not the others' steady state.
pub(crate) struct Together {
    /// The whole fleet (`a{1..500},b{1..500}`).
    pub fleet: String,
    trios: usize,
    finished: std::sync::Mutex<usize>,
    all_finished: std::sync::Condvar,
}

impl Together {
    pub fn new(fleet: String, trios: usize) -> Self {
        Together {
            fleet,
            trios,
            finished: std::sync::Mutex::new(0),
            all_finished: std::sync::Condvar::new(),
        }
    }

    /// This trio's twin has finished: waits for the others' (a minute at
    /// most, so a trio that failed before its twin ran holds no one up).
    fn finish(&self) {
        let mut n = self.finished.lock().unwrap_or_else(|p| p.into_inner());
        *n += 1;
        self.all_finished.notify_all();
        let _ = self
            .all_finished
            .wait_timeout_while(n, Duration::from_secs(60), |n| *n < self.trios);
    }
}

/// One twin, one controller and one identifier process serving `spec`
/// (`vehicles` of them), clients of the router on `ep` (its CPU is the
/// caller's to measure).
pub(crate) fn trio(
    on: OnHost,
    opts: &FleetBench,
    ep: &str,
    spec: &str,
    vehicles: usize,
    together: Option<&Together>,
) -> Result<FleetFigures> {
    let spec = spec.to_string();
    let steps = steps_of(opts);
    let common = fleet_args(opts, ep);
    let with = |head: &[&str]| -> Vec<String> {
        head.iter()
            .map(|s| s.to_string())
            .chain(common.iter().cloned())
            .collect()
    };
    let mut twin_args = with(&[
        "twin",
        "--vehicles",
        &spec,
        "--clock",
        clock_name(opts.clock),
        "--steps",
        &steps.to_string(),
        "--spread",
        &opts.spread.to_string(),
        // The mission starts once every service serves every vehicle: a
        // fleet's start-up (declarations, first fits' buffers) is not the
        // loop's steady state.
        "--wait-for",
        "controller",
        "--wait-for",
        "identifier",
        // A thousand vehicles' services take some seconds to declare.
        "--wait-for-controller",
        "120",
        "--json",
    ]);
    if let Some(t) = together {
        twin_args.extend(["--wait-for", "twin", "--wait-vehicles", &t.fleet].map(String::from));
    }
    if opts.preset == Preset::Lrauv && opts.clock == Clock::Lockstep {
        twin_args.extend(["--timeout-ms".into(), "2000".into()]);
    }
    let mut ctl_args = with(&["controller", "--vehicles", &spec, "--json"]);
    if opts.clock == Clock::Realtime {
        twin_args.extend([
            "--group-spacing-us".into(),
            opts.group_spacing_us.to_string(),
        ]);
    }
    if opts.handover {
        twin_args.push("--handover".into());
        ctl_args.push("--handover".into());
    }
    let mcap =
        std::env::temp_dir().join(format!("auvtwin-bench-fleet-{}.mcap", std::process::id()));
    let mut recorder = match opts.record {
        true => {
            let p = spawn_proc_on(
                on,
                "recorder",
                &with(&["record", "--mcap", &mcap.display().to_string(), "--json"]),
                &[],
            )?;
            std::thread::sleep(Duration::from_millis(300));
            Some(p)
        }
        false => None,
    };
    let probe = (opts.clock == Clock::Realtime)
        .then(host::HostProbe::start)
        .transpose()
        .context("starting the host probe thread")?;
    let twin = spawn_proc_on(on, "twin", &twin_args, &[])?;
    std::thread::sleep(Duration::from_millis(300));
    let mut ident_args = with(&["identifier", "--vehicles", &spec, "--json"]);
    match opts.drift {
        true => ident_args.extend(["--preset".into(), opts.preset_name().into()]),
        false => ident_args.push("--no-drift".into()),
    }
    let mut ident = spawn_proc_on(on, "identifier", &ident_args, &[])?;
    let mut ctl = spawn_proc_on(on, "controller", &ctl_args, &[])?;
    let report = json_report::<Printed<TwinReport>>(twin);
    if let Some(t) = together {
        t.finish();
    }
    let samples = probe.map(host::HostProbe::stop);
    // CPU of the services still running, at the end of the run.
    let cpu_ctl = cpu_seconds(ctl.child.id());
    let cpu_ident = cpu_seconds(ident.child.id());
    interrupt(&mut ctl);
    interrupt(&mut ident);
    let ctl_r = json_report::<ControllerReport>(ctl);
    let ident_r = json_report::<IdentifierReport>(ident);
    let recorded = match recorder.take() {
        Some(mut p) => {
            // Let the last samples arrive, then stop it.
            std::thread::sleep(Duration::from_millis(500));
            let cpu = cpu_seconds(p.child.id());
            interrupt(&mut p);
            let r = json_report::<Recorded>(p);
            let _ = std::fs::remove_file(&mcap);
            Some((cpu, r?))
        }
        None => None,
    };
    let printed = report?;
    let r = &printed.report;
    let (ctl_r, ident_r) = (ctl_r?, ident_r?);
    let cpu_twin = printed.cpu_s.unwrap_or(f64::NAN);
    let mut cpu_s = std::collections::BTreeMap::new();
    cpu_s.insert("twin".to_string(), cpu_twin);
    cpu_s.insert("controller".to_string(), cpu_ctl);
    cpu_s.insert("identifier".to_string(), cpu_ident);
    let services = cpu_twin + cpu_ctl + cpu_ident;
    let (mut recorded_states, mut recorded_messages, mut recorder_cpu) = (None, None, None);
    if let Some((cpu, rec)) = &recorded {
        cpu_s.insert("recorder".to_string(), *cpu);
        recorder_cpu = Some(cpu / services);
        recorded_messages = Some(rec.messages);
        recorded_states = Some(
            rec.per_key
                .iter()
                .filter(|(k, _)| k.ends_with("/state"))
                .map(|(_, n)| n)
                .sum(),
        );
    }
    let on_mpc = ctl_r
        .per_vehicle
        .iter()
        .filter(|v| v.first_mpc_step.is_some())
        .count() as u64;
    let (whole, worst, late_by_second) = host_figures(
        samples.as_deref(),
        r.started_unix_ms,
        opts.duration_s.ceil() as u64,
        r.late_by_second.clone(),
    );
    Ok(FleetFigures {
        setup: format!(
            "fleet, {}, {:?} preset: one twin, one controller, one identifier process, clients of a router on {ep}{}",
            clock_name(opts.clock),
            opts.preset,
            if opts.handover { "; twin and controller with --handover" } else { "" }
        )
        .to_lowercase(),
        vehicles,
        handover: opts.handover,
        group_spacing_us: (opts.clock == Clock::Realtime).then_some(opts.group_spacing_us),
        processes: 3,
        steps: r.steps_per_vehicle,
        total_steps: r.totals.steps,
        wall_s: r.wall_s,
        steps_per_s: r.totals.steps as f64 / r.wall_s,
        late_commands: r.totals.late_commands,
        late_arrived: r.totals.late_arrived,
        stale_commands: r.totals.stale_commands,
        failsafe_steps: r.totals.failsafe_steps,
        failsafe_after_model: r.totals.failsafe_after_model,
        conflicts: r.totals.conflicts,
        clamped: r.totals.clamped,
        latency_us_p50: r.latency_us_p50,
        latency_us_p90: r.latency_us_p90,
        latency_us_p99: r.latency_us_p99,
        latency_us_p999: r.latency_us_p999,
        latency_us_max: r.latency_us_max,
        tick_lag_us_p99: r.tick_lag_us_p99,
        tick_lag_us_max: r.tick_lag_us_max,
        host_steal_ms: whole.and_then(|h| h.steal_ms),
        host_steal_ms_max_s: worst,
        host_probe_lag_us_max: whole.map(|h| h.probe_lag_us_max),
        host_busy_cpu_s: whole.and_then(|h| h.busy_ms).map(|ms| ms / 1e3),
        host_busy_cores: whole
            .and_then(|h| h.busy_ms)
            .map(|ms| ms / 1e3 / opts.duration_s.max(1e-9)),
        late_by_second,
        models: ident_r.totals.models,
        vehicles_on_mpc: on_mpc,
        cpu_s_services: services,
        cpu_s,
        published_states: recorded
            .as_ref()
            .map(|_| r.totals.steps + vehicles as u64),
        recorded_states,
        recorded_messages,
        recorder_cpu_vs_services: recorder_cpu,
        services_cpu_vs_unrecorded: None,
        drift: opts.drift,
        identifier_cpu_vs_no_drift: None,
    })
}

/// The same fleet the old way: a twin, a controller and an identifier
/// process per vehicle, all clients of one router.
pub fn fleet_baseline(opts: &FleetBench) -> Result<FleetFigures> {
    let ep = free_endpoint()?;
    let steps = steps_of(opts);
    let mut router = router(None, &ep, &[], &[])?;
    std::thread::sleep(Duration::from_millis(300));
    let common = fleet_args(opts, &ep);
    let mut twins = Vec::new();
    let mut others = Vec::new();
    for i in 1..=opts.vehicles {
        let v = format!("auv{i}");
        let with = |head: &[&str]| -> Vec<String> {
            head.iter()
                .map(|s| s.to_string())
                .chain(common.iter().cloned())
                .collect()
        };
        twins.push(spawn_proc(
            "twin",
            &with(&[
                "twin",
                "--vehicle",
                &v,
                "--clock",
                clock_name(opts.clock),
                "--steps",
                &steps.to_string(),
                "--json",
            ]),
        )?);
        others.push(spawn_proc(
            "identifier",
            &with(&["identifier", "--vehicle", &v, "--json"]),
        )?);
        others.push(spawn_proc(
            "controller",
            &with(&["controller", "--vehicle", &v, "--json"]),
        )?);
    }
    let reports: Vec<Result<Printed<TwinReport>>> = twins.into_iter().map(json_report).collect();
    let mut cpu_s = std::collections::BTreeMap::new();
    for p in &others {
        *cpu_s.entry(p.role.to_string()).or_insert(0.0) += cpu_seconds(p.child.id());
    }
    cpu_s.insert("router".into(), cpu_seconds(router.child.id()));
    let mut models = 0;
    let mut on_mpc = 0;
    for mut p in others {
        interrupt(&mut p);
        let role = p.role;
        match role {
            "identifier" => {
                if let Ok(r) = json_report::<IdentifierReport>(p) {
                    models += r.totals.models;
                }
            }
            _ => {
                if let Ok(r) = json_report::<ControllerReport>(p) {
                    on_mpc += r.per_vehicle.iter().any(|v| v.first_mpc_step.is_some()) as u64;
                }
            }
        }
    }
    interrupt(&mut router);
    let mut fig = FleetFigures {
        setup: format!(
            "baseline, {}: three processes per vehicle, clients of a router on tcp/127.0.0.1",
            clock_name(opts.clock)
        ),
        vehicles: opts.vehicles,
        handover: false,
        group_spacing_us: None,
        processes: 3 * opts.vehicles,
        steps: 0,
        total_steps: 0,
        wall_s: 0.0,
        steps_per_s: 0.0,
        late_commands: 0,
        late_arrived: 0,
        stale_commands: 0,
        failsafe_steps: 0,
        failsafe_after_model: 0,
        conflicts: 0,
        clamped: 0,
        latency_us_p50: 0.0,
        latency_us_p90: 0.0,
        latency_us_p99: 0.0,
        latency_us_p999: 0.0,
        latency_us_max: 0.0,
        tick_lag_us_p99: 0.0,
        tick_lag_us_max: 0.0,
        host_steal_ms: None,
        host_steal_ms_max_s: None,
        host_probe_lag_us_max: None,
        host_busy_cpu_s: None,
        host_busy_cores: None,
        late_by_second: Vec::new(),
        models,
        vehicles_on_mpc: on_mpc,
        cpu_s_services: 0.0,
        cpu_s,
        published_states: None,
        recorded_states: None,
        recorded_messages: None,
        recorder_cpu_vs_services: None,
        services_cpu_vs_unrecorded: None,
        drift: opts.drift,
        identifier_cpu_vs_no_drift: None,
    };
    let mut cpu_twins = 0.0;
    for printed in reports {
        let printed = printed?;
        let r = &printed.report;
        let t = &r.totals;
        fig.steps = fig.steps.max(r.steps_per_vehicle);
        fig.total_steps += r.totals.steps;
        fig.wall_s = fig.wall_s.max(r.wall_s);
        fig.late_commands += t.late_commands;
        fig.late_arrived += t.late_arrived;
        fig.stale_commands += t.stale_commands;
        fig.failsafe_steps += t.failsafe_steps;
        fig.failsafe_after_model += t.failsafe_after_model;
        fig.conflicts += t.conflicts;
        fig.clamped += t.clamped;
        // Per-twin percentiles: the worst twin's (no merged histogram across processes).
        fig.latency_us_p50 = fig.latency_us_p50.max(r.latency_us_p50);
        fig.latency_us_p90 = fig.latency_us_p90.max(r.latency_us_p90);
        fig.latency_us_p99 = fig.latency_us_p99.max(r.latency_us_p99);
        fig.latency_us_p999 = fig.latency_us_p999.max(r.latency_us_p999);
        fig.latency_us_max = fig.latency_us_max.max(r.latency_us_max);
        fig.tick_lag_us_p99 = fig.tick_lag_us_p99.max(r.tick_lag_us_p99);
        fig.tick_lag_us_max = fig.tick_lag_us_max.max(r.tick_lag_us_max);
        cpu_twins += printed.cpu_s.unwrap_or(f64::NAN);
    }
    fig.cpu_s.insert("twin".into(), cpu_twins);
    fig.cpu_s_services = cpu_twins
        + fig.cpu_s.get("controller").copied().unwrap_or(0.0)
        + fig.cpu_s.get("identifier").copied().unwrap_or(0.0);
    fig.steps_per_s = fig.total_steps as f64 / fig.wall_s;
    fig.setup
        .push_str(" (latency: the worst twin's percentiles)");
    Ok(fig)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_late_second_is_the_twins_figures_and_the_hosts_side_by_side() {
        let twin = LateSecond {
            t_s: 3,
            late: 7,
            tick_lag_us_max: Some(120.0),
        };
        let samples = [0u64, 2_500, 3_200, 3_990].map(|ms| host::Sample {
            unix_ms: 1_000_000 + ms,
            steal_ms: Some(ms as f64 / 100.0),
            busy_ms: Some(ms as f64 / 2.0),
            wake_lag_us: ms as f64,
        });
        let (whole, worst, late) = host_figures(Some(&samples), 1_000_000, 4, vec![twin.clone()]);
        assert_eq!(late[0].twin, twin);
        // Second 3: steal from the last sample before it (2 500 ms) to its last.
        let json = serde_json::to_value(&late[0]).unwrap();
        assert_eq!(json["t_s"], 3);
        assert_eq!(json["late"], 7);
        assert_eq!(json["tick_lag_us_max"], 120.0);
        assert_eq!(json["steal_ms"].as_f64(), Some(39.9 - 25.0));
        assert_eq!(json["probe_lag_us_max"], 3_990.0);
        assert_eq!(whole.and_then(|h| h.steal_ms), Some(39.9));
        // The machine's busy time over the mission, from its first sample.
        assert_eq!(whole.and_then(|h| h.busy_ms), Some(3_990.0 / 2.0));
        // The worst second is second 2: 0 → 25 ms.
        assert_eq!(worst, Some(25.0));
        // Lockstep: the twin's figures alone.
        let (whole, worst, late) = host_figures(None, 0, 4, vec![twin]);
        assert_eq!((whole, worst, late[0].host), (None, None, None));
        assert!(serde_json::to_value(&late[0])
            .unwrap()
            .get("steal_ms")
            .is_none());
    }
}
