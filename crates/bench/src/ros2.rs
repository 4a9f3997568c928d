//! `bench ros2`: N ROS 2 vehicles at 10 Hz, each publishing
//! `nav_msgs/msg/Odometry` and taking `std_msgs/msg/Float64` commands on
//! rmw_zenoh's keys with its attachments, stand-ins in this process on one
//! Zenoh session; one `auvtwin ros2` bridge serving all of them, a
//! controller and an identifier as usual, every process a client of an
//! auvtwin router on loopback (rmw_zenoh's own deployment: a router per
//! host). What the stand-ins see is the figure: odometry → command latency,
//! the odometry no command answered, and the bridge's CPU.
//!
//! The stand-ins' vehicles are the lrauv plant (its RK4 at 10 Hz) and run in
//! real time, spread evenly over the period as independent simulators are.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use auvtwin_ros2::{Attachment, Naming, TopicKey};
use auvtwin_services::ros2::Ros2Report;
use auvtwin_twin::{Plant, PlantConfig, Preset};
use serde::Serialize;
use zenoh::Wait;

use crate::fleet::{cpu_seconds, spawn_proc, spawn_proc_with, Proc};

/// `ZENOH_RUNTIME` for a process of the bench: Zenoh's rx runtime on
/// `rx` threads, and with the handover its tx, acc and app runtimes on
/// them (as `--handover` sets it).
pub fn zenoh_runtime(rx: usize, handover: bool) -> String {
    match handover {
        true => format!(
            "(rx: (worker_threads: {rx}), tx: (handover: rx), acc: (handover: rx), app: (handover: rx))"
        ),
        false => format!("(rx: (worker_threads: {rx}))"),
    }
}

const ODOMETRY: &str = "nav_msgs/msg/Odometry";
const FLOAT64: &str = "std_msgs/msg/Float64";

/// What `bench ros2` runs.
#[derive(Debug, Clone)]
pub struct Ros2Bench {
    pub vehicles: usize,
    /// Seconds measured, after the warm-up.
    pub duration_s: f64,
    /// Seconds before the measurement: the services take every vehicle,
    /// the first commands come.
    pub warmup_s: f64,
    /// The instants of the period the vehicles publish at: 1 is one
    /// simulator stepping every vehicle together (one Gazebo world), N is
    /// a simulator per vehicle, each at its own phase.
    pub phases: usize,
    /// The bridge and the controller with `--handover`.
    pub handover: bool,
    /// Every session a peer that finds the others through the router and
    /// connects to them directly (rmw_zenoh's default deployment), instead
    /// of a client whose every message goes through the router.
    pub peers: bool,
    /// Zenoh's rx threads in the bridge, the controller and the
    /// identifier (None: Zenoh's default, 2). The bench's own process
    /// takes `ZENOH_RUNTIME` from its start (`auvtwin bench ros2` sets it).
    pub rx_threads: Option<usize>,
}

/// What `bench ros2` measured.
#[derive(Debug, Clone, Serialize)]
pub struct Ros2Figures {
    pub vehicles: usize,
    pub duration_s: f64,
    pub phases: usize,
    pub peers: bool,
    pub rx_threads: Option<usize>,
    /// Odometry messages the stand-ins sent in the measured seconds.
    pub odometry_sent: u64,
    /// Commands the stand-ins received for them.
    pub commands_received: u64,
    /// Odometry messages that no command answered before the vehicle's
    /// next one.
    pub lost_commands: u64,
    /// Commands that were not the first answer to their odometry.
    pub extra_commands: u64,
    /// Attachments that were not rmw_zenoh's or whose sequence did not
    /// increase.
    pub bad_attachments: u64,
    /// Odometry → command, as the stand-ins see it (ms).
    pub latency_ms_p50: f64,
    pub latency_ms_p99: f64,
    pub latency_ms_max: f64,
    /// CPU seconds each process used in the measured seconds.
    pub cpu_s: BTreeMap<String, f64>,
    /// The bridge's CPU over the measured seconds, in cores.
    pub bridge_cores: f64,
    /// What the bridge itself counted over the whole run.
    pub bridge: Ros2Report,
}

impl std::fmt::Display for Ros2Figures {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "bench ros2: {} vehicles at 10 Hz in {} phases through one bridge, {:.0} s measured, {}",
            self.vehicles,
            self.phases,
            self.duration_s,
            match self.peers {
                true => "peers connected directly",
                false => "clients of one router",
            }
        )?;
        writeln!(
            f,
            "  odometry {} sent, commands {} received, lost {}, extra {}, bad attachments {}",
            self.odometry_sent,
            self.commands_received,
            self.lost_commands,
            self.extra_commands,
            self.bad_attachments
        )?;
        writeln!(
            f,
            "  odometry -> command p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
            self.latency_ms_p50, self.latency_ms_p99, self.latency_ms_max
        )?;
        let cpu: Vec<String> = self
            .cpu_s
            .iter()
            .map(|(k, v)| format!("{k} {v:.2}"))
            .collect();
        writeln!(
            f,
            "  cpu_s {}; the bridge {:.3} cores",
            cpu.join(", "),
            self.bridge_cores
        )?;
        writeln!(
            f,
            "  the bridge: states {}, commands {}, clamped {}, late {}, failsafe {}, stale {}",
            self.bridge.totals.states,
            self.bridge.totals.commands,
            self.bridge.totals.clamped,
            self.bridge.totals.late_commands,
            self.bridge.totals.failsafe_commands,
            self.bridge.totals.stale_commands
        )
    }
}

/// One stand-in vehicle: what its command callback and its ticks share.
struct Vehicle {
    /// ns since the bench's epoch of the odometry last sent; 0 before.
    sent_ns: AtomicU64,
    /// Whether a command answered it.
    answered: AtomicBool,
    /// The command in force (f64 bits).
    command: AtomicU64,
    last_sequence: Mutex<i64>,
}

/// What the command callbacks count while measuring.
#[derive(Default)]
struct Heard {
    latencies_us: Vec<f64>,
    received: u64,
    extra: u64,
    bad_attachments: u64,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    match sorted.len() {
        0 => f64::NAN,
        n => sorted[((p / 100.0 * (n - 1) as f64).round() as usize).min(n - 1)],
    }
}

/// An Odometry message of speed `v` stamped `t`: the bag crate's CDR
/// writer, then the stamp (the message's first field: `int32 sec`,
/// `uint32 nanosec` after the 4-byte encapsulation header).
fn odometry(
    defs: &auvtwin_bag::ros2msg::MsgDefs,
    path: &auvtwin_bag::ros2msg::FieldPath,
    t: f64,
    v: f64,
) -> Vec<u8> {
    let mut cdr = defs.write(path, v);
    let ns = (t * 1e9).round() as i64;
    cdr[4..8].copy_from_slice(&((ns / 1_000_000_000) as i32).to_le_bytes());
    cdr[8..12].copy_from_slice(&((ns % 1_000_000_000) as u32).to_le_bytes());
    cdr
}

fn args(head: &[&str], ep: &str, mode: &str) -> Vec<String> {
    head.iter()
        .copied()
        .chain(["--mode", mode, "--no-multicast-scouting", "-e", ep])
        .map(String::from)
        .collect()
}

/// Runs the bench.
pub fn ros2(opts: &Ros2Bench) -> Result<Ros2Figures> {
    if opts.vehicles == 0 {
        bail!("bench ros2: --vehicles must be >= 1");
    }
    if opts.phases == 0 || opts.phases > opts.vehicles {
        bail!(
            "bench ros2: --phases must be in 1..={} (the vehicles), got {}",
            opts.vehicles,
            opts.phases
        );
    }
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let names: Vec<String> = (1..=opts.vehicles).map(|i| format!("lrauv{i}")).collect();
    let spec = format!("lrauv{{1..{}}}", opts.vehicles);
    let mode = match opts.peers {
        true => "peer",
        false => "client",
    };
    let mut procs: Vec<Proc> = vec![spawn_proc(
        "router",
        &["router", "-l", &ep, "--no-multicast-scouting"].map(String::from),
    )?];
    std::thread::sleep(Duration::from_millis(300));
    // A service of the loop: its arguments, the Zenoh block, `--handover`
    // (the bridge and the controller) and its ZENOH_RUNTIME.
    let service = |role: &'static str, head: &[&str], handover: bool| {
        let head: Vec<&str> = head
            .iter()
            .copied()
            .chain(handover.then_some("--handover"))
            .collect();
        let env: Vec<(&str, String)> = opts
            .rx_threads
            .map(|n| ("ZENOH_RUNTIME", zenoh_runtime(n, handover)))
            .into_iter()
            .collect();
        spawn_proc_with(role, &args(&head, &ep, mode), &env)
    };
    let bridge = service(
        "ros2",
        &[
            "ros2",
            "--vehicles",
            &spec,
            "--speed",
            "/model/{v}/odometry:twist.twist.linear.x",
            "--command",
            "/model/{v}/cmd",
            "--preset",
            "lrauv",
            "--json",
        ],
        opts.handover,
    )?;
    let controller = service(
        "controller",
        &["controller", "--vehicles", &spec, "--preset", "lrauv"],
        opts.handover,
    )?;
    let identifier = service(
        "identifier",
        &[
            "identifier",
            "--vehicles",
            &spec,
            "--scenario",
            "lrauv-wear",
        ],
        false,
    )?;

    let mut cfg = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v)
            .map_err(|e| anyhow::anyhow!("zenoh config {k}: {e}"))
    };
    set(&mut cfg, "mode", format!("\"{mode}\""))?;
    set(&mut cfg, "connect/endpoints", format!("[\"{ep}\"]"))?;
    set(&mut cfg, "scouting/multicast/enabled", "false".into())?;
    let session = zenoh::open(cfg)
        .wait()
        .map_err(|e| anyhow::anyhow!("the stand-ins' Zenoh session to {ep}: {e}"))?;

    let odom_defs = auvtwin_bag::builtin(ODOMETRY).expect("built in")?;
    let speed_path = odom_defs.path("twist.twist.linear.x")?;
    let f64_defs = auvtwin_bag::builtin(FLOAT64).expect("built in")?;
    let data_path = f64_defs.path("data")?;
    let (odom_hash, cmd_hash) = (odom_defs.rihs01(), f64_defs.rihs01());

    let epoch = Instant::now();
    let measuring = Arc::new(AtomicBool::new(false));
    let heard = Arc::new(Mutex::new(Heard::default()));
    let plant_cfg = PlantConfig::preset(Preset::Lrauv);
    let mut vehicles = Vec::new();
    let mut publishers = Vec::new();
    let mut subscribers = Vec::new();
    for (i, name) in names.iter().enumerate() {
        let veh = Arc::new(Vehicle {
            sent_ns: AtomicU64::new(0),
            answered: AtomicBool::new(true),
            command: AtomicU64::new(0f64.to_bits()),
            last_sequence: Mutex::new(0),
        });
        let odom = TopicKey::new(Naming::RmwZenoh, 0, &format!("/model/{name}/odometry"))?;
        let cmd = TopicKey::new(Naming::RmwZenoh, 0, &format!("/model/{name}/cmd"))?;
        let publisher = session
            .declare_publisher(odom.publish_key(ODOMETRY, &odom_hash))
            // The stand-ins' own queue never drops: what is lost is lost
            // on the way through the bridge.
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| anyhow::anyhow!("{name}'s odometry publisher: {e}"))?;
        let (v2, m2, h2, defs, path) = (
            veh.clone(),
            measuring.clone(),
            heard.clone(),
            f64_defs.clone(),
            data_path.clone(),
        );
        let want = cmd.publish_key(FLOAT64, &cmd_hash);
        // As a ROS 2 subscription of the command's type: its exact key.
        let subscriber = session
            .declare_subscriber(want.clone())
            .callback(move |s| {
                let now = epoch.elapsed().as_nanos() as u64;
                let Ok(value) = defs.read(&path, &s.payload().to_bytes()) else {
                    return;
                };
                v2.command.store(value.to_bits(), Ordering::Relaxed);
                let first = !v2.answered.swap(true, Ordering::AcqRel);
                if !m2.load(Ordering::Relaxed) {
                    return;
                }
                let good_key = s.key_expr().as_str() == want;
                let seq_ok = s
                    .attachment()
                    .and_then(|a| Attachment::decode(&a.to_bytes()).ok())
                    .is_some_and(|a| {
                        let mut last = v2.last_sequence.lock().unwrap();
                        let ok = a.sequence > *last;
                        *last = a.sequence;
                        ok
                    });
                let mut h = h2.lock().unwrap();
                h.received += 1;
                h.bad_attachments += u64::from(!seq_ok || !good_key);
                match first {
                    true => {
                        let sent = v2.sent_ns.load(Ordering::Acquire);
                        h.latencies_us.push(now.saturating_sub(sent) as f64 / 1e3);
                    }
                    false => h.extra += 1,
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("{name}'s command subscriber: {e}"))?;
        vehicles.push((veh, Plant::new(plant_cfg.clone()), i));
        publishers.push(publisher);
        subscribers.push(subscriber);
    }

    // Every vehicle served by the bridge, the controller and the
    // identifier before the clock starts.
    let until = Instant::now() + Duration::from_secs(30);
    for role in ["ros2", "controller", "identifier"] {
        loop {
            let alive = session
                .liveliness()
                .get(format!("auv/*/alive/{role}"))
                .timeout(Duration::from_secs(2))
                .wait()
                .map_err(|e| anyhow::anyhow!("liveliness query: {e}"))?
                .iter()
                .filter(|r| r.result().is_ok())
                .count();
            if alive >= opts.vehicles {
                break;
            }
            if Instant::now() > until {
                bail!(
                    "bench ros2: {alive} of {} vehicles have a {role} after 30 s",
                    opts.vehicles
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    let period = plant_cfg.dt;
    let total = opts.warmup_s + opts.duration_s;
    let periods = (total / period).round() as u64;
    let warm = (opts.warmup_s / period).round() as u64;
    let n = vehicles.len();
    let (mut sent, mut lost) = (0u64, 0u64);
    let mut cpu_at_start = BTreeMap::new();
    let start = Instant::now() + Duration::from_millis(100);
    'ticks: for k in 0..periods {
        if k == warm {
            measuring.store(true, Ordering::Release);
            for p in procs.iter().chain([&bridge, &controller, &identifier]) {
                cpu_at_start.insert(p.role, cpu_seconds(p.child.id()));
            }
        }
        for (veh, plant, i) in vehicles.iter_mut() {
            // Vehicles in P groups of consecutive ids, group g at g/P of
            // the period.
            let phase = (*i * opts.phases / n) as f64 / opts.phases as f64;
            let at = start + Duration::from_secs_f64((k as f64 + phase) * period);
            if let Some(wait) = at.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
            if k > warm && !veh.answered.load(Ordering::Acquire) {
                lost += 1;
            }
            let s = f64::from_bits(veh.command.load(Ordering::Relaxed));
            plant.step(s);
            let payload = odometry(&odom_defs, &speed_path, plant.t(), plant.v_measured());
            let attachment = Attachment {
                sequence: k as i64 + 1,
                source_timestamp_ns: auvtwin_domain::unix_ns() as i64,
                source_gid: [*i as u8; 16],
            };
            veh.answered.store(false, Ordering::Release);
            veh.sent_ns
                .store(epoch.elapsed().as_nanos() as u64, Ordering::Release);
            if publishers[*i]
                .put(payload)
                .attachment(attachment.encode())
                .wait()
                .is_err()
            {
                break 'ticks;
            }
            sent += u64::from(k >= warm);
        }
    }
    // The last answers.
    std::thread::sleep(Duration::from_millis(2 * (period * 1e3) as u64));
    lost += vehicles
        .iter()
        .filter(|(v, _, _)| !v.answered.load(Ordering::Acquire))
        .count() as u64;
    measuring.store(false, Ordering::Release);
    let mut cpu_s = BTreeMap::new();
    for p in procs.iter().chain([&bridge, &controller, &identifier]) {
        let before = cpu_at_start.get(p.role).copied().unwrap_or(f64::NAN);
        cpu_s.insert(p.role.to_string(), cpu_seconds(p.child.id()) - before);
    }
    drop(subscribers);
    drop(publishers);
    let _ = session.close().wait();
    let mut bridge = bridge;
    bridge.child.interrupt();
    let report: Ros2Report = crate::fleet::json_report(bridge)?;
    procs.push(controller);
    procs.push(identifier);
    for p in procs.iter_mut().rev() {
        p.child.interrupt();
    }
    let h = std::mem::take(&mut *heard.lock().unwrap());
    let mut lat = h.latencies_us;
    lat.sort_by(f64::total_cmp);
    let bridge_cores = cpu_s.get("ros2").copied().unwrap_or(f64::NAN) / opts.duration_s;
    Ok(Ros2Figures {
        vehicles: n,
        duration_s: opts.duration_s,
        phases: opts.phases,
        peers: opts.peers,
        rx_threads: opts.rx_threads,
        odometry_sent: sent,
        commands_received: h.received,
        lost_commands: lost,
        extra_commands: h.extra,
        bad_attachments: h.bad_attachments,
        latency_ms_p50: percentile(&lat, 50.0) / 1e3,
        latency_ms_p99: percentile(&lat, 99.0) / 1e3,
        latency_ms_max: lat.last().copied().unwrap_or(f64::NAN) / 1e3,
        cpu_s,
        bridge_cores,
        bridge: report,
    })
}
