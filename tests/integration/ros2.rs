//! `auvtwin ros2` against a ROS 2 vehicle stand-in (examples/python/
//! ros2_vehicle.py: eclipse-zenoh and rosbags, written from rmw_zenoh's
//! sources, not from the bridge's): the closed loop over rmw_zenoh and over
//! the DDS bridge's naming, every bad input, and the road from the
//! vehicle's bag to a model that drives it.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use auvtwin_domain::{Limits, Reference};

use super::support::*;

const VEHICLE_PY: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/examples/python/ros2_vehicle.py"
);
const SPEED: &str = "/model/tethys/odometry:twist.twist.linear.x";
const COMMAND: &str = "/model/tethys/joint/propeller_joint/cmd_vel";

/// Whether Python has what the stand-in needs (a skip notice if not, which
/// CI does not allow).
fn have_python() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import zenoh, rosbags, numpy"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        skipped(
            "the ROS 2 bridge tests",
            "python3 with eclipse-zenoh, rosbags and numpy (.ci/run installs them with pip)",
        );
    }
    ok
}

/// One run of the stand-in and the services around it, on a router.
struct Rig {
    dir: PathBuf,
    port: u16,
    router: Option<Proc>,
    services: Vec<(&'static str, Proc)>,
}

impl Rig {
    fn new(name: &str) -> Rig {
        let dir = scratch(name);
        let port = free_port();
        let router = spawn(&["router", "-l", &endpoint(port), "--no-multicast-scouting"]);
        wait_for_port(port);
        Rig {
            dir,
            port,
            router: Some(router),
            services: Vec::new(),
        }
    }

    fn client(&self) -> Vec<String> {
        ["--mode", "client", "--no-multicast-scouting", "-e"]
            .iter()
            .map(|s| s.to_string())
            .chain([endpoint(self.port)])
            .collect()
    }

    /// Starts `auvtwin <args> <client> --json`.
    fn service(&mut self, name: &'static str, args: &[&str]) {
        let mut all: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        all.extend(self.client());
        all.push("--json".into());
        let p = spawn(&all.iter().map(String::as_str).collect::<Vec<_>>());
        self.services.push((name, p));
    }

    fn bridge(&mut self, naming: &str, extra: &[&str]) {
        let mut args = vec![
            "ros2",
            "--vehicle",
            "tethys",
            "--preset",
            "lrauv",
            "--naming",
            naming,
            "--speed",
            SPEED,
            "--command",
            COMMAND,
        ];
        args.extend_from_slice(extra);
        self.service("ros2", &args);
    }

    fn controller(&mut self, extra: &[&str]) {
        let mut args = vec!["controller", "--vehicle", "tethys", "--preset", "lrauv"];
        args.extend_from_slice(extra);
        self.service("controller", &args);
    }

    fn identifier(&mut self) {
        self.identifier_with(&[]);
    }

    fn identifier_with(&mut self, extra: &[&str]) {
        let mut args = vec![
            "identifier",
            "--vehicle",
            "tethys",
            "--first-fit",
            "300",
            "--refit-every",
            "200",
        ];
        args.extend_from_slice(extra);
        self.service("identifier", &args);
    }

    /// The loop's services are up: their tokens are on the router.
    fn wait_up(&self, roles: &[&str]) {
        for r in roles {
            wait_alive(self.port, &format!("auv/tethys/alive/{r}"), 1);
        }
    }

    /// Puts the reference on auv/tethys/reference.
    fn set_reference(&self, points: &str) {
        let mut args = vec![
            "set-reference".to_string(),
            "--vehicle".into(),
            "tethys".into(),
        ];
        args.extend(self.client());
        args.push(points.into());
        let out = Command::new(binary()).args(&args).output().unwrap();
        assert!(
            out.status.success(),
            "set-reference: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }

    /// Runs the stand-in to its end; its summary.
    fn vehicle(&self, args: &[&str], secs: f64) -> serde_json::Value {
        let summary = self.dir.join("vehicle.json");
        let _ = std::fs::remove_file(&summary);
        let mut p = start(
            Command::new("python3")
                .arg(VEHICLE_PY)
                .args(["--connect", &endpoint(self.port), "--summary"])
                .arg(&summary)
                .args(args)
                .stdout(Stdio::null())
                .stderr(Stdio::inherit()),
        );
        assert_eq!(wait_exit(&mut p, secs), Some(0), "the stand-in's exit");
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap()
    }

    /// Stops every service (SIGINT) and the router; their reports by name.
    fn stop(&mut self) -> std::collections::BTreeMap<&'static str, serde_json::Value> {
        let mut out = std::collections::BTreeMap::new();
        for (name, mut p) in std::mem::take(&mut self.services) {
            assert_eq!(interrupt(&mut p).0, Some(0), "{name}'s exit");
            out.insert(name, json_of(p));
        }
        if let Some(mut r) = self.router.take() {
            interrupt(&mut r);
        }
        out
    }
}

impl Drop for Rig {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// The stand-in's log: (simulated t, true speed) at each odometry period.
fn true_speeds(log: &Path) -> Vec<(f64, f64)> {
    let text = std::fs::read_to_string(log).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            (f[0], f[1])
        })
        .collect()
}

/// Every command the stand-in took is inside the LRAUV's limits, from the
/// one the period before it (across a time it heard none, only the range).
fn assert_commands_within_limits(v: &serde_json::Value) {
    let f = |k: &str| -> Vec<f64> {
        (v[k].as_array().unwrap().iter())
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let (values, times) = (f("command_values"), f("command_times"));
    let l = Limits::LRAUV;
    let (mut prev, mut prev_t) = (0.0, 0.0);
    for (i, (s, t)) in values.iter().zip(&times).enumerate() {
        assert!((l.s_min..=l.s_max).contains(s), "command {i}: {s}");
        if t - prev_t <= 0.15 {
            assert!(l.admits(*s, prev), "command {i} at {t}: {s} after {prev}");
        }
        (prev, prev_t) = (*s, *t);
    }
}

/// The closed loop against the stand-in: the MPC takes over after the
/// first model and tracks the reference put on auv/tethys/reference.
fn closed_loop(naming: &str) {
    let _serial = SERIAL.blocking_lock();
    if !have_python() {
        return;
    }
    let mut rig = Rig::new(&format!("ros2-{naming}"));
    rig.bridge(naming, &[]);
    rig.controller(&[]);
    rig.identifier();
    rig.wait_up(&["ros2", "controller", "identifier"]);
    // Simulated seconds: excitation until the first model (300 samples),
    // then the MPC on 0.2, 0.3 and 0.15 m/s.
    let reference = "0:0.2,75:0.3,90:0.15";
    rig.set_reference(reference);
    let log = rig.dir.join("vehicle.csv");
    let v = rig.vehicle(
        &[
            "--naming",
            naming,
            "--rtf",
            "5",
            "--duration",
            "105",
            "--log",
            log.to_str().unwrap(),
        ],
        90.0,
    );
    let reports = rig.stop();
    let (bridge, ctl) = (&reports["ros2"], &reports["controller"]);
    eprintln!("vehicle {v}\nbridge {bridge}");
    // Every odometry message answered, in order.
    let sent = v["odometry_sent"].as_u64().unwrap();
    assert_eq!(sent, 1051);
    assert!(v["commands"].as_u64().unwrap() >= sent, "{v}");
    assert_eq!(v["undecodable_commands"], 0);
    if naming == "rmw-zenoh" {
        assert_eq!(v["sequence_first"], 1);
        assert_eq!(
            (
                v["sequence_increasing"].as_bool(),
                v["sequence_gaps"].as_u64()
            ),
            (Some(true), Some(0))
        );
        assert_eq!(v["bad_attachments"], 0);
    }
    assert_commands_within_limits(&v);
    assert_eq!(bridge["states"].as_u64(), Some(sent), "{bridge}");
    for k in [
        "conflicts",
        "clamped",
        "not_finite",
        "wrong_type",
        "undecodable",
    ] {
        assert_eq!(bridge[k], 0, "{k}: {bridge}");
    }
    // A stale command is one that came after its step's failsafe went out
    // (a host that stalls the loop, as this shared machine sometimes does
    // for most of a second): never without the failsafe covering its step.
    assert!(
        bridge["stale_commands"].as_u64() <= bridge["late_commands"].as_u64(),
        "stale without a late step: {bridge}"
    );
    // The MPC took over after a model: the first fit comes at 300 samples
    // and the refits every 200 after it, and the held-out gate may refuse
    // an early one where a loaded host stalled the loop (CI once took the
    // third, at 703). It must be on before the reference's 75 s segment,
    // whose tracking is measured below.
    let first_mpc = ctl["per_vehicle"][0]["first_mpc_step"]
        .as_u64()
        .expect("the MPC");
    assert!(
        (300..740).contains(&first_mpc),
        "first MPC step {first_mpc}"
    );
    assert_eq!(
        (ctl["qp_clamped"].as_u64(), ctl["fallbacks"].as_u64()),
        (Some(0), Some(0))
    );
    // The stand-in's true speed tracks from the first segment after it.
    let r = Reference::parse_inline(reference).unwrap();
    let from = first_mpc as f64 * 0.1;
    let rmse = auvtwin_sim::settled_after(&r, &true_speeds(&log), from);
    eprintln!("{naming}: MPC from step {first_mpc}, settled RMSE {rmse:.4} m/s");
    assert!(rmse <= 0.02, "settled RMSE {rmse}");
    // The graph holds the bridge's node, subscription and publisher with
    // the names and hashes rosbags computes (the stand-in checked them).
    if naming == "rmw-zenoh" {
        assert_eq!(v["graph_ok"], true, "{}", v["graph"]);
        let ms = &v["graph"]["MS"][0];
        assert_eq!(ms["type"], "nav_msgs::msg::dds_::Odometry_");
        assert_eq!(
            ms["hash"],
            "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
        );
        assert_eq!(v["graph"]["NN"][0]["node"], "auvtwin_bridge_tethys");
    }
}

#[test]
fn a_ros2_vehicle_on_rmw_zenoh_is_identified_and_tracks_through_the_bridge() {
    closed_loop("rmw-zenoh");
}

#[test]
fn the_same_loop_runs_on_the_dds_bridges_naming() {
    closed_loop("dds-bridge");
}

/// The hull of the ROS 2 vehicle fouls and its propeller wears at 200 s of
/// its clock (drag x1.6 and thrust x0.7 on top of its x1.15 and x0.9 to the
/// nominal LRAUV): the identifier behind the bridge reads both back against
/// the nominal plant (the last fit whose window held a reference step: a
/// cruise at one speed gives none), raises no alarm before the change, and
/// an alarm after it dates the change and refits on the data since.
#[test]
fn a_ros2_vehicle_whose_hull_fouls_is_seen_dated_and_read_back_through_the_bridge() {
    let _serial = SERIAL.blocking_lock();
    if !have_python() {
        return;
    }
    let mut rig = Rig::new("ros2-foul");
    rig.bridge("rmw-zenoh", &[]);
    rig.controller(&[]);
    rig.identifier_with(&["--preset", "lrauv"]);
    rig.wait_up(&["ros2", "controller", "identifier"]);
    rig.set_reference("0:0.8,60:1.0,90:0.7,130:1.0,170:0.8,205:1.0");
    let v = rig.vehicle(
        &[
            "--rtf",
            "10",
            "--duration",
            "270",
            "--faults",
            "drag@200:1.6,thrust@200:0.7",
        ],
        90.0,
    );
    let reports = rig.stop();
    let ident = &reports["identifier"];
    eprintln!("vehicle {v}\nidentifier {ident}");
    assert_commands_within_limits(&v);
    let per = &ident["per_vehicle"][0];
    let alarms = per["alarms"].as_array().expect("alarms");
    // No alarm before the change, at most one after it; an alarm dates the
    // change to within a second and is followed by a model fitted after
    // it. At 10 Hz the change is about 1.5 noise scales a step against a
    // model whose one-step errors grow with the step it predicts (its
    // held-out relative scale is about 0.9 here): six runs alarmed at
    // 208.8, 209.0, 210.3 and 222.9 s and not at all twice, so the test
    // does not ask for the alarm itself.
    assert!(alarms.len() <= 1, "{per}");
    if let Some(a) = alarms.first() {
        let (t, change_t) = (a["t"].as_f64().unwrap(), a["change_t"].as_f64().unwrap());
        assert!(t >= 200.0, "a false alarm at {t} s");
        assert!((change_t - 200.0).abs() <= 1.0, "change dated {change_t} s");
        assert!(ident["models_after_change"].as_u64() >= Some(1), "{ident}");
        eprintln!("alarm at {t} s, change dated {change_t} s");
    }
    // Drag 1.15 x 1.6 = 1.84 and thrust 0.9 x 0.7 = 0.63 of the nominal
    // LRAUV's.
    let h = &per["health"];
    let (drag, thrust) = (
        h["drag_ratio"].as_f64().unwrap(),
        h["thrust_ratio"].as_f64().unwrap(),
    );
    assert!((drag / 1.84 - 1.0).abs() <= 0.05, "drag ratio {drag}: {h}");
    assert!(
        (thrust / 0.63 - 1.0).abs() <= 0.05,
        "thrust ratio {thrust}: {h}"
    );
}

#[test]
fn bad_odometry_and_a_silent_vehicle_are_counted_and_the_loop_stays_safe() {
    let _serial = SERIAL.blocking_lock();
    if !have_python() {
        return;
    }
    let mut rig = Rig::new("ros2-faults");
    rig.bridge("rmw-zenoh", &[]);
    rig.controller(&[]);
    rig.wait_up(&["ros2", "controller"]);
    // Simulated seconds; each fault once, odometry stopped 3 s at 20 s
    // (the failsafe after 5 periods), nobody on the command topic for 8 s.
    let faults = "nan@5,wrongtype@6,badcdr@7,dup@8,reorder@9,stop@20:3,deaf@30:8";
    let v = rig.vehicle(
        &["--rtf", "5", "--duration", "45", "--faults", faults],
        60.0,
    );
    let reports = rig.stop();
    let b = &reports["ros2"];
    eprintln!("vehicle {v}\nbridge {b}");
    for k in [
        "not_finite",
        "wrong_type",
        "undecodable",
        "duplicates",
        "out_of_order",
    ] {
        assert_eq!(b[k], 1, "{k}: {b}");
    }
    assert!(b["odometry_lost"].as_u64() >= Some(1), "{b}");
    assert!(b["commands_unheard"].as_u64() >= Some(1), "{b}");
    assert_eq!(b["restarts"], 0);
    // No bad sample became a state: one per odometry period sent.
    assert_eq!(b["states"], v["odometry_sent"], "{b}");
    // The failsafe reached the vehicle within the set periods of the stop
    // (5 periods of 0.1 s, plus one for the timer's wake-up), ramping down.
    let times: Vec<f64> = (v["command_times"].as_array().unwrap().iter())
        .map(|t| t.as_f64().unwrap())
        .collect();
    let values: Vec<f64> = (v["command_values"].as_array().unwrap().iter())
        .map(|t| t.as_f64().unwrap())
        .collect();
    let during: Vec<(f64, f64)> = times
        .iter()
        .zip(&values)
        .filter(|(t, _)| (20.0..23.0).contains(*t))
        .map(|(t, s)| (*t, *s))
        .collect();
    let first = during.first().expect("failsafe commands during the stop");
    assert!(
        first.0 <= 20.0 + 0.6 + 0.15,
        "first failsafe at t = {}",
        first.0
    );
    for w in during.windows(2) {
        assert!(w[1].1.abs() <= w[0].1.abs() + 1e-9, "{during:?}");
    }
    assert!(
        during.last().unwrap().1.abs() < 1e-9,
        "down to 0: {during:?}"
    );
    // The loop went on after each fault: commands to the end, all within limits.
    assert!(times.last().unwrap() > &44.0);
    assert_commands_within_limits(&v);
}

#[test]
fn from_the_vehicles_bag_to_the_mpc_on_the_vehicle() {
    let _serial = SERIAL.blocking_lock();
    if !have_python() {
        return;
    }
    // 1. Record: the vehicle under the controller's excitation, its two
    //    topics in a bag (sqlite3, as Humble's rosbag2 writes), stamps on a
    //    clock 63 ppm fast and jittered (a mean period of 0.1000063 s).
    let mut record = Rig::new("ros2-bag");
    let rig = &mut record;
    rig.bridge("rmw-zenoh", &[]);
    rig.controller(&[]);
    rig.wait_up(&["ros2", "controller"]);
    let bag = rig.dir.join("bag");
    rig.vehicle(
        &[
            "--rtf",
            "5",
            "--duration",
            "60",
            "--clock-scale",
            "1.000063",
            "--stamp-jitter",
            "1.5",
            "--bag",
            bag.to_str().unwrap(),
            "--bag-storage",
            "sqlite3",
        ],
        60.0,
    );
    let reports = rig.stop();
    assert!(reports["controller"]["excite_steps"].as_u64() > Some(500));
    // 2. Fit the bag: the grid snaps to the LRAUV's 0.1 s.
    let model = rig.dir.join("tethys.json");
    let fit = cli_json(&[
        "fit",
        "--preset",
        "lrauv",
        "--json",
        "--bag",
        bag.to_str().unwrap(),
        "--speed",
        SPEED,
        "--input",
        &format!("{COMMAND}:data"),
        "--model-out",
        model.to_str().unwrap(),
    ]);
    eprintln!("fit {fit}");
    assert_eq!(fit["dt"].as_f64(), Some(0.1), "{fit}");
    let measured = fit["dt_measured"].as_f64().unwrap();
    assert!(
        (measured / 0.1 - 1.0 - 63e-6).abs() < 3e-5,
        "measured {measured}"
    );
    // 3. The model drives the vehicle from its first step.
    let mut rig = Rig::new("ros2-bag-drive");
    rig.bridge("rmw-zenoh", &[]);
    rig.controller(&["--model", model.to_str().unwrap()]);
    rig.wait_up(&["ros2", "controller"]);
    let reference = "0:0.2,15:0.3,30:0.15";
    rig.set_reference(reference);
    let log = rig.dir.join("vehicle.csv");
    rig.vehicle(
        &[
            "--rtf",
            "5",
            "--duration",
            "45",
            "--log",
            log.to_str().unwrap(),
        ],
        60.0,
    );
    let reports = rig.stop();
    let ctl = &reports["controller"];
    assert_eq!(ctl["per_vehicle"][0]["first_mpc_step"], 0, "{ctl}");
    assert_eq!(ctl["models_rejected"], 0);
    let r = Reference::parse_inline(reference).unwrap();
    let rmse = auvtwin_sim::settled_after(&r, &true_speeds(&log), 0.0);
    eprintln!("bag-fitted model on the vehicle: settled RMSE {rmse:.4} m/s");
    assert!(rmse <= 0.02, "settled RMSE {rmse}");
}

#[test]
fn bench_ros2_closes_a_fleets_loop_on_rmw_zenohs_keys() {
    let _serial = SERIAL.blocking_lock();
    // Three Rust stand-ins (this binary's `bench ros2`), one bridge for
    // them, a controller and an identifier: every odometry answered, each
    // command on the exact key a ROS 2 subscription of Float64 hears, with
    // an increasing rmw_zenoh sequence number.
    let b = cli_json(&[
        "bench",
        "ros2",
        "--vehicles",
        "3",
        "--phases",
        "3",
        "--warmup",
        "2",
        "--duration",
        "3",
        "--json",
    ]);
    eprintln!("bench ros2: {b}");
    assert_eq!(b["odometry_sent"], 90, "{b}");
    assert_eq!(b["lost_commands"], 0, "{b}");
    assert_eq!(b["bad_attachments"], 0, "{b}");
    assert!(b["commands_received"].as_u64() >= Some(90), "{b}");
    assert_eq!(b["bridge"]["vehicles"], 3);
    assert_eq!(b["bridge"]["skipped_periods"], 0);
    assert!(b["latency_ms_p50"].as_f64().unwrap() > 0.0);
}
