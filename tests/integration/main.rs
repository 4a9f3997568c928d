//! Integration tests over real Zenoh sessions: in one process on separate
//! sessions, and as separate OS processes of the built binary.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use auvtwin::demo::{self, settled_after, DemoOptions};
use auvtwin_controller::{ControllerService, MpcSettings, Reference};
use auvtwin_identifier::{IdentConfig, IdentifierService};
use auvtwin_tests::{connector, endpoint, free_port, listener, within};
use auvtwin_twin::{PlantConfig, Preset, TwinService};

/// The tests measure tracking and timing on a 2-core machine: every test in
/// this binary takes this lock first, so that none (a CPU-bound `fit` or
/// `bench` included) starves a realtime one into failsafe steps.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

mod faults;
mod fleet;
mod headline;
mod model_file;
mod netns;
mod security;
mod wire_tools;

fn paper_reference() -> Reference {
    Reference {
        period: Some(8.0),
        ..Reference::paper()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn in_process_loop_from_excitation_to_tracking() {
    let _serial = SERIAL.lock().await;
    let port = free_port();
    let twin_s = listener(port).await;
    let ident_s = connector(port).await;
    let ctl_s = connector(port).await;
    let mut opts = DemoOptions::paper();
    opts.duration_s = 40.0;
    let run = within(
        60.0,
        "in-process loop",
        demo::run_on(&opts, [&twin_s, &ident_s, &ctl_s]),
    )
    .await
    .expect("demo run");
    let r = &run.report;
    assert_eq!(r.steps, 4000);
    assert!(
        run.controller.excite_steps > 0,
        "the loop must start by exciting"
    );
    assert!(r.model_versions >= 1, "no model was published");
    let first = r.first_mpc_step.expect("the MPC never ran");
    assert!(
        first >= opts.ident.first_fit,
        "MPC before the first fit could exist"
    );
    assert!(r.rmse_settled <= 0.02, "rmse_settled {}", r.rmse_settled);
    assert_eq!((r.qp_clamped, r.fallbacks, r.violations), (0, 0, 0));
    // Models arrive in increasing versions.
    let versions: Vec<u64> = run.identifier.per_vehicle[0]
        .published
        .iter()
        .map(|p| p.version)
        .collect();
    assert!(versions.windows(2).all(|w| w[1] > w[0]), "{versions:?}");
    for s in [twin_s, ident_s, ctl_s] {
        within(5.0, "session close", async { s.close().await })
            .await
            .expect("close");
    }
}

type Task<T> = tokio::task::JoinHandle<anyhow::Result<T>>;

/// An identifier with default settings on `session`, and what stops it.
fn start_identifier(
    session: &zenoh::Session,
) -> (
    demo::Trigger,
    Task<auvtwin_identifier::IdentifierFleetReport>,
) {
    let (stop, sd) = demo::shutdown_pair();
    let s = session.clone();
    let task = tokio::spawn(async move {
        let cfg = IdentifierService::new("auv1", IdentConfig::default());
        auvtwin_identifier::run(cfg, &s, sd.wait()).await
    });
    (stop, task)
}

/// The paper's controller (default settings, the paper's reference) on
/// `session`, and what stops it.
fn start_controller(
    session: &zenoh::Session,
) -> (
    demo::Trigger,
    Task<auvtwin_controller::ControllerFleetReport>,
) {
    let (stop, sd) = demo::shutdown_pair();
    let s = session.clone();
    let task = tokio::spawn(async move {
        let cfg = ControllerService::new("auv1", MpcSettings::default(), paper_reference());
        auvtwin_controller::run(cfg, &s, sd.wait()).await
    });
    (stop, task)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn late_controller_gets_the_current_model_by_query_and_tracks() {
    let _serial = SERIAL.lock().await;
    let port = free_port();
    let ident_s = listener(port).await;
    let twin_s = connector(port).await;
    let ctl_s = connector(port).await;
    let (stop_ident, ident) = start_identifier(&ident_s);

    // Phase 1: a controller excites until the identifier has published.
    let (stop1, ctl1) = start_controller(&ctl_s);
    let mut twin = TwinService::new(PlantConfig::preset(Preset::Paper), "auv1");
    twin.steps = Some(1600);
    twin.run_id = Some("phase1".into());
    within(
        60.0,
        "phase 1",
        auvtwin_twin::run(twin, &twin_s, std::future::pending()),
    )
    .await
    .unwrap();
    stop1.fire();
    let r1 = within(5.0, "controller 1 stop", ctl1)
        .await
        .unwrap()
        .unwrap();
    assert!(r1.mpc_steps > 0, "phase 1 never reached the MPC");

    // Let the first controller's liveliness token disappear everywhere, so the
    // twin waits for the second one.
    tokio::time::sleep(Duration::from_millis(300)).await;

    // Phase 2: a new controller joins after the model was published.
    let (stop2, ctl2) = start_controller(&ctl_s);
    let mut twin = TwinService::new(PlantConfig::preset(Preset::Paper), "auv1");
    twin.steps = Some(1600);
    twin.run_id = Some("phase2".into());
    let tr = within(
        60.0,
        "phase 2",
        auvtwin_twin::run(twin, &twin_s, std::future::pending()),
    )
    .await
    .unwrap();
    stop2.fire();
    let r2 = within(5.0, "controller 2 stop", ctl2)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(
        r2.per_vehicle[0].first_mpc_step,
        Some(0),
        "the late controller should have the model before its first step"
    );
    assert_eq!(r2.excite_steps, 0);
    assert_eq!(r2.per_vehicle[0].model_swaps.first().map(|m| m.0), Some(0));
    let rows: Vec<(f64, f64)> = tr.log().iter().map(|r| (r.t, r.v)).collect();
    let rmse = settled_after(&paper_reference(), &rows, 0.0);
    assert!(rmse <= 0.02, "rmse_settled {rmse}");

    stop_ident.fire();
    let ir = within(5.0, "identifier stop", ident)
        .await
        .unwrap()
        .unwrap();
    assert!(ir.queries_answered >= 1);
    // At most 2 × 1600 samples: never a pair across the run change. (A state
    // in flight when a run ends may be lost at teardown; the exact pairing
    // rule is tested on the pure policy in crates/identifier/tests.)
    assert!(
        (3190..=3200).contains(&ir.samples),
        "samples {}",
        ir.samples
    );
}

fn binary() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_auvtwin"))
}

/// Runs the binary to completion and parses the JSON it prints; panics with
/// its stderr if it fails.
fn cli_json(args: &[&str]) -> serde_json::Value {
    let out = Command::new(binary())
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run auvtwin");
    assert!(
        out.status.success(),
        "auvtwin {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("a JSON report")
}

fn spawn(args: &[&str]) -> Child {
    spawn_in(&std::env::current_dir().expect("current dir"), args)
}

/// Runs the binary in `dir` (stdout piped, stderr inherited).
fn spawn_in(dir: &std::path::Path, args: &[&str]) -> Child {
    Command::new(binary())
        .current_dir(dir)
        .args(args)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn auvtwin")
}

/// Sends SIGINT and waits for the exit; returns (status code, seconds taken).
fn interrupt(child: &mut Child) -> (Option<i32>, f64) {
    let t0 = Instant::now();
    let ok = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .expect("kill")
        .success();
    assert!(ok, "kill -INT failed");
    loop {
        if let Some(st) = child.try_wait().expect("wait") {
            return (st.code(), t0.elapsed().as_secs_f64());
        }
        if t0.elapsed() > Duration::from_secs(10) {
            let _ = child.kill();
            panic!("process {} did not exit within 10 s of SIGINT", child.id());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The rows of a twin's `--log-out` CSV
/// (episode,vehicle,k,t,v,v_true,s,failsafe) for one vehicle.
fn twin_csv_of(path: &std::path::Path, vehicle: &str) -> Vec<auvtwin_twin::TwinRow> {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("twin log {}: {e}", path.display()));
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some(auvtwin_twin::LOG_HEADER));
    lines
        .map(|l| l.split(',').collect::<Vec<&str>>())
        .filter(|f| f[1] == vehicle)
        .map(|f| auvtwin_twin::TwinRow {
            k: f[2].parse().unwrap(),
            t: f[3].parse().unwrap(),
            v: f[4].parse().unwrap(),
            v_true: f[5].parse().unwrap(),
            s: f[6].parse().unwrap(),
            failsafe: f[7] == "true",
        })
        .collect()
}

/// The rows of `auv1` in a twin's `--log-out` CSV.
fn twin_csv(path: &std::path::Path) -> Vec<auvtwin_twin::TwinRow> {
    twin_csv_of(path, "auv1")
}

/// (t, v) of a twin's log, for the tracking metrics.
fn speeds(rows: &[auvtwin_twin::TwinRow]) -> Vec<(f64, f64)> {
    rows.iter().map(|r| (r.t, r.v)).collect()
}

/// The JSON report a finished child printed on stdout.
fn json_of(child: Child) -> serde_json::Value {
    let out = child.wait_with_output().unwrap();
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "JSON report: {e}: {:?}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

fn wait_exit(child: &mut Child, secs: f64) -> Option<i32> {
    let t0 = Instant::now();
    loop {
        if let Some(st) = child.try_wait().expect("wait") {
            return st.code();
        }
        if t0.elapsed().as_secs_f64() > secs {
            let _ = child.kill();
            panic!("process did not finish within {secs} s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn separate_processes_track_and_shut_down_cleanly() {
    let _serial = SERIAL.blocking_lock();
    let port = free_port();
    let ep = endpoint(port);
    let dir = std::env::temp_dir().join(format!("auvtwin-proc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("twin.csv");
    let common = ["--no-multicast-scouting", "--mode", "peer"];
    let mut twin = spawn(
        &[
            &[
                "twin",
                "-l",
                &ep,
                "--steps",
                "3500",
                "--log-out",
                log.to_str().unwrap(),
            ][..],
            &common[..],
        ]
        .concat(),
    );
    std::thread::sleep(Duration::from_millis(300));
    let mut ident = spawn(&[&["identifier", "-e", &ep][..], &common[..]].concat());
    std::thread::sleep(Duration::from_millis(200));
    let mut ctl = spawn(&[&["controller", "-e", &ep, "--json"][..], &common[..]].concat());

    assert_eq!(wait_exit(&mut twin, 120.0), Some(0), "twin exit status");
    std::thread::sleep(Duration::from_millis(100));
    let (code, secs) = interrupt(&mut ctl);
    assert_eq!(code, Some(0), "controller exit status");
    assert!(secs <= 2.0, "controller took {secs} s to exit");
    let out = ctl.wait_with_output().unwrap();
    let report: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("controller JSON report");
    let (code, secs) = interrupt(&mut ident);
    assert_eq!(code, Some(0), "identifier exit status");
    assert!(secs <= 2.0, "identifier took {secs} s to exit");

    assert_eq!(
        (report["qp_clamped"].as_u64(), report["fallbacks"].as_u64()),
        (Some(0), Some(0))
    );
    let first = report["per_vehicle"][0]["first_mpc_step"]
        .as_u64()
        .expect("the MPC ran");
    let rows = speeds(&twin_csv(&log));
    assert_eq!(rows.len(), 3500);
    let rmse = settled_after(&paper_reference(), &rows, first as f64 * 0.01);
    assert!(rmse <= 0.02, "rmse_settled across processes {rmse}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_running_twin_and_controller_exit_within_two_seconds_of_sigint() {
    let _serial = SERIAL.blocking_lock();
    let port = free_port();
    let ep = endpoint(port);
    let common = ["--no-multicast-scouting"];
    let mut twin = spawn(&[&["twin", "-l", &ep, "--clock", "realtime"][..], &common[..]].concat());
    std::thread::sleep(Duration::from_millis(200));
    let mut ctl = spawn(&[&["controller", "-e", &ep][..], &common[..]].concat());
    std::thread::sleep(Duration::from_millis(1500));
    assert!(
        twin.try_wait().unwrap().is_none(),
        "twin should still be running"
    );
    let (code, secs) = interrupt(&mut twin);
    assert_eq!(code, Some(0));
    assert!(secs <= 2.0, "twin took {secs} s");
    let (code, secs) = interrupt(&mut ctl);
    assert_eq!(code, Some(0));
    assert!(secs <= 2.0, "controller took {secs} s");
}

/// `rerun` from rerun-sdk 0.36.3, if installed; CI must have it.
fn rerun_cli() -> Option<PathBuf> {
    let found = Command::new("rerun")
        .arg("--version")
        .output()
        .ok()
        .filter(|o| o.status.success() && String::from_utf8_lossy(&o.stdout).contains("0.36"));
    if found.is_some() {
        return Some(PathBuf::from("rerun"));
    }
    skipped(
        "the .rrd checks",
        "rerun 0.36 is not on the PATH (.ci/run installs it: pip install rerun-sdk==0.36.3)",
    );
    None
}

/// A check that cannot run here: under CI (`CI` set) that is a failure;
/// elsewhere a "SKIPPED" line goes straight to the terminal, past the test
/// harness's output capture, so a passing run still shows what it left out.
fn skipped(what: &str, why: &str) {
    assert!(
        std::env::var_os("CI").is_none(),
        "{what} cannot run under CI: {why}"
    );
    use std::io::Write;
    let _ = writeln!(std::io::stderr().lock(), "SKIPPED {what}: {why}");
}

/// Data rows (scalars and text logs, not static styles) per entity path in a
/// recording, read back with `rerun rrd print`.
fn rrd_rows(rerun: &PathBuf, path: &std::path::Path) -> std::collections::BTreeMap<String, u64> {
    let verify = Command::new(rerun)
        .args(["rrd", "verify"])
        .arg(path)
        .output()
        .expect("rerun rrd verify");
    assert!(
        verify.status.success(),
        "rerun rrd verify failed: {}",
        String::from_utf8_lossy(&verify.stderr)
    );
    let out = Command::new(rerun)
        .args(["rrd", "print"])
        .arg(path)
        .output()
        .expect("rerun rrd print");
    assert!(out.status.success());
    let mut rows = std::collections::BTreeMap::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        // Chunk(…) with 500 rows (9.5 KiB) - /vehicles/auv1/speed/actual - data columns: […]
        let Some(rest) = line.strip_prefix("Chunk(") else {
            continue;
        };
        let Some((_, after)) = rest.split_once(" with ") else {
            continue;
        };
        let Some((n, after)) = after.split_once(" rows") else {
            continue;
        };
        let Some(entity) = after.split(" - ").nth(1) else {
            continue;
        };
        if !(after.contains("Scalars:scalars") || after.contains("TextLog:text")) {
            continue;
        }
        *rows.entry(entity.trim().to_string()).or_insert(0) += n.trim().parse::<u64>().unwrap_or(0);
    }
    rows
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn demo_recording_verifies_and_holds_every_speed_sample() {
    let _serial = SERIAL.lock().await;
    let dir = std::env::temp_dir().join(format!("auvtwin-rrd-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("demo.rrd");
    let mut opts = DemoOptions::paper();
    opts.duration_s = 20.0;
    opts.sinks.save = Some(file.clone());
    let session = demo::loopback_session().await.unwrap();
    let run = within(60.0, "demo with visualizer", demo::run(&opts, &session))
        .await
        .unwrap();
    within(5.0, "close", async { session.close().await })
        .await
        .unwrap();
    let steps = run.report.steps;
    assert_eq!(steps, 2000);
    // States 0..=steps were published and logged.
    assert_eq!(run.report.visualized_speed_samples, Some(steps + 1));
    let Some(rerun) = rerun_cli() else { return };
    let rows = rrd_rows(&rerun, &file);
    assert_eq!(
        rows.get("/vehicles/auv1/speed/actual"),
        Some(&(steps + 1)),
        "{rows:?}"
    );
    for entity in [
        "/vehicles/auv1/speed/reference",
        "/vehicles/auv1/speed/predicted",
        "/vehicles/auv1/command/s",
        "/vehicles/auv1/command/s_max",
        "/vehicles/auv1/rate/ds",
        "/vehicles/auv1/model/error",
        "/vehicles/auv1/model/version",
        "/vehicles/auv1/mpc/solve_us",
        "/vehicles/auv1/log",
    ] {
        assert!(
            rows.get(entity).is_some_and(|n| *n > 0),
            "missing {entity} in {rows:?}"
        );
    }
    // The controller answers every state, the last one included.
    assert_eq!(rows.get("/vehicles/auv1/command/s"), Some(&(steps + 1)));
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn visualizer_survives_a_twin_restart_and_a_new_vehicle() {
    let _serial = SERIAL.lock().await;
    use auvtwin_visualizer::{Sinks, VisualizerService};
    let dir = std::env::temp_dir().join(format!("auvtwin-viz-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("viz.rrd");
    let session = demo::loopback_session().await.unwrap();
    let (stop, sd) = demo::shutdown_pair();
    let viz = tokio::spawn({
        let s = session.clone();
        let mut cfg = VisualizerService::new(
            auvtwin_protocol::Vehicles::Alive,
            Sinks {
                save: Some(file.clone()),
                ..Sinks::default()
            },
        );
        cfg.focus = Some("auv1".into());
        cfg.status_period = Duration::from_millis(50);
        async move { auvtwin_visualizer::run(cfg, &s, sd.wait()).await }
    });
    // The visualizer's own status, per vehicle it logs.
    let statuses = std::sync::Arc::new(std::sync::Mutex::new(std::collections::BTreeMap::<
        String,
        auvtwin_protocol::StatusMsg,
    >::new()));
    let _status_sub = session
        .declare_subscriber("auv/*/status/visualizer")
        .callback({
            let statuses = statuses.clone();
            move |sample| {
                let key = sample.key_expr().as_str().to_string();
                if let Ok(st) = auvtwin_protocol::decode::<auvtwin_protocol::StatusMsg>(
                    &sample.payload().to_bytes(),
                ) {
                    statuses.lock().unwrap().insert(key, st);
                }
            }
        })
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;
    // Twins with no controller run on the failsafe; 1 ms timeout per step.
    let twin = |vehicle: &str, run: &str, steps: u64| {
        let mut t = TwinService::new(PlantConfig::preset(Preset::Paper), vehicle);
        t.steps = Some(steps);
        t.run_id = Some(run.into());
        t.wait_for_controller = None;
        t.command_timeout = Duration::from_millis(1);
        t
    };
    let r1 = auvtwin_twin::run(twin("auv1", "first", 300), &session, std::future::pending());
    within(30.0, "first run", r1).await.unwrap();
    // The twin restarts, and a second vehicle appears while it runs.
    let r2 = auvtwin_twin::run(
        twin("auv1", "second", 300),
        &session,
        std::future::pending(),
    );
    let r3 = auvtwin_twin::run(twin("auv2", "other", 200), &session, std::future::pending());
    let (a, b) = within(30.0, "second run and new vehicle", async {
        tokio::join!(r2, r3)
    })
    .await;
    a.unwrap();
    b.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    stop.fire();
    let report = within(10.0, "visualizer stop", viz).await.unwrap().unwrap();
    assert_eq!(report.counts.vehicles, 2);
    // Its status carries real counters, for each vehicle it logs.
    let st = statuses.lock().unwrap().clone();
    let auv1 = &st
        .get("auv/auv1/status/visualizer")
        .unwrap_or_else(|| panic!("no status for auv1: {st:?}"))
        .counters;
    assert!(auv1.get("states").is_some_and(|&n| n >= 500.0), "{auv1:?}");
    assert_eq!(auv1.get("vehicles"), Some(&2.0), "{auv1:?}");
    assert_eq!(auv1.get("dropped_samples"), Some(&0.0), "{auv1:?}");
    assert!(st.contains_key("auv/auv2/status/visualizer"), "{st:?}");
    assert_eq!((report.dropped_samples, report.dropped_vehicles), (0, 0));
    assert_eq!(report.counts.states, 301 + 301 + 201);
    assert_eq!(report.speed_samples, 602);
    within(5.0, "close", async { session.close().await })
        .await
        .unwrap();
    let Some(rerun) = rerun_cli() else { return };
    let rows = rrd_rows(&rerun, &file);
    assert_eq!(
        rows.get("/vehicles/auv1/speed/actual"),
        Some(&602),
        "{rows:?}"
    );
    assert_eq!(
        rows.get("/vehicles/auv2/speed/actual"),
        Some(&201),
        "{rows:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

fn drift_options(frozen: bool) -> DemoOptions {
    let sc = auvtwin::scenario::Scenario::load("drift").unwrap();
    let mut opts = DemoOptions::from_scenario(&sc);
    opts.freeze_after_first = frozen;
    opts
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drift_scenario_reidentifies_and_recovers_in_process() {
    let _serial = SERIAL.lock().await;
    let session = demo::loopback_session().await.unwrap();
    let live = within(60.0, "drift", demo::run(&drift_options(false), &session))
        .await
        .unwrap();
    let frozen = within(
        60.0,
        "drift frozen",
        demo::run(&drift_options(true), &session),
    )
    .await
    .unwrap();
    within(5.0, "close", async { session.close().await })
        .await
        .unwrap();
    let r = &live.report;
    let (before, after) = (
        r.rmse_settled_before.unwrap(),
        r.rmse_settled_after.unwrap(),
    );
    let after_frozen = frozen.report.rmse_settled_after.unwrap();
    // The README's headline (0.00227 / 0.00486 = 0.47, 0.307, 2.0 s), with
    // margins that a regression of 1.5x would cross.
    assert!(after <= 0.7 * before, "after {after} vs before {before}");
    assert!(
        after <= 0.5 * after_frozen,
        "re-identified {after} vs frozen {after_frozen}"
    );
    let recovery = r.recovery_s.expect("recovered");
    assert!(recovery <= 4.0, "recovery {recovery} s");
    assert_eq!((r.qp_clamped, r.fallbacks, r.violations), (0, 0, 0));
    assert_eq!(
        (
            frozen.report.qp_clamped,
            frozen.report.fallbacks,
            frozen.report.violations
        ),
        (0, 0, 0)
    );
    // Models were published after the event, and the frozen run used one only.
    assert!(live.identifier.per_vehicle[0]
        .published
        .iter()
        .any(|p| p.k as f64 * 0.01 > 30.0));
    assert_eq!(frozen.controller.per_vehicle[0].model_swaps.len(), 1);
}

/// Runs the drift scenario as three processes; returns (metrics, controller report).
fn drift_processes(frozen: bool) -> (demo::DriftMetrics, serde_json::Value) {
    let port = free_port();
    let ep = endpoint(port);
    let dir = std::env::temp_dir().join(format!("auvtwin-drift-{}-{frozen}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("twin.csv");
    let common = [
        "--no-multicast-scouting",
        "--mode",
        "peer",
        "--scenario",
        "drift",
    ];
    let mut twin = spawn(
        &[
            &[
                "twin",
                "-l",
                &ep,
                "--steps",
                "9000",
                "--log-out",
                log.to_str().unwrap(),
            ][..],
            &common[..],
        ]
        .concat(),
    );
    std::thread::sleep(Duration::from_millis(300));
    let mut ident_args = vec!["identifier", "-e", &ep];
    if frozen {
        ident_args.push("--freeze-after-first");
    }
    let mut ident = spawn(&[&ident_args[..], &common[..]].concat());
    std::thread::sleep(Duration::from_millis(200));
    let mut ctl = spawn(&[&["controller", "-e", &ep, "--json"][..], &common[..]].concat());
    assert_eq!(wait_exit(&mut twin, 120.0), Some(0));
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(interrupt(&mut ctl).0, Some(0));
    let out = ctl.wait_with_output().unwrap();
    assert_eq!(interrupt(&mut ident).0, Some(0));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("controller report");
    let rows = speeds(&twin_csv(&log));
    let _ = std::fs::remove_dir_all(&dir);
    let first = report["per_vehicle"][0]["first_mpc_step"]
        .as_u64()
        .expect("MPC ran") as f64
        * 0.01;
    let sc = auvtwin::scenario::Scenario::load("drift").unwrap();
    (
        demo::drift_metrics(sc.reference.as_ref().unwrap(), &rows, first, 30.0, 20.0),
        report,
    )
}

#[test]
fn drift_scenario_reidentifies_and_recovers_across_processes() {
    let _serial = SERIAL.blocking_lock();
    let (live, report) = drift_processes(false);
    let (frozen, frozen_report) = drift_processes(true);
    eprintln!(
        "across processes: before {:.5}, after {:.5}, frozen after {:.5} (ratio {:.3}), recovery {:?} s",
        live.before,
        live.after,
        frozen.after,
        live.after / frozen.after,
        live.recovery_s
    );
    // The frozen run used exactly one model.
    assert_eq!(
        frozen_report["per_vehicle"][0]["model_swaps"]
            .as_array()
            .map(Vec::len),
        Some(1)
    );
    // The README's headline across processes (after/before 0.47, ratio
    // 0.307, recovery 2.0 s), with the same margins as in one process.
    assert!(
        live.after <= 0.7 * live.before,
        "after {} vs before {}",
        live.after,
        live.before
    );
    assert!(
        live.after <= 0.5 * frozen.after,
        "re-identified {} vs frozen {}",
        live.after,
        frozen.after
    );
    assert!(
        live.recovery_s.is_some_and(|r| r <= 4.0),
        "recovery {:?}",
        live.recovery_s
    );
    assert_eq!(
        (report["qp_clamped"].as_u64(), report["fallbacks"].as_u64()),
        (Some(0), Some(0))
    );
    assert_eq!(
        (
            frozen_report["qp_clamped"].as_u64(),
            frozen_report["fallbacks"].as_u64()
        ),
        (Some(0), Some(0))
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_payloads_on_every_key_are_rejected_counted_and_change_nothing() {
    let _serial = SERIAL.lock().await;
    let port = free_port();
    let twin_s = listener(port).await;
    let ident_s = connector(port).await;
    let ctl_s = connector(port).await;
    let intruder = connector(port).await;
    let mut opts = DemoOptions::paper();
    // Long enough in wall time that models arrive after the controller has
    // worked through the garbage (decoding a 6 MB model takes a while).
    opts.duration_s = 300.0;
    let garbage = async {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let centers = vec!["[0.5]"; 1_000_000].join(",");
        let huge_model = format!(
            r#"{{"schema":1,"model":{{"version":99,"dt":0.01,"lifting":{{"state_dim":1,"centers":[{centers}],"sigma":1.0}},"input_map":"identity","a":[[1.0]],"b":[[0.1]],"c":[[1.0]],"provenance":{{"samples":1,"alpha":0.0}}}}}}"#
        );
        let wrong_dims = r#"{"schema":1,"model":{"version":98,"dt":0.01,"lifting":{"state_dim":1,"centers":[[0.5]],"sigma":1.0},"input_map":"identity","a":[[1.0]],"b":[[0.1]],"c":[[1.0]],"provenance":{"samples":1,"alpha":0.0}}}"#;
        // The small ones first, then the large ones, to every key in turn.
        let payloads: Vec<Vec<u8>> = vec![
            b"{not json".to_vec(),
            b"{\"schema\":2,\"k\":1}".to_vec(),
            b"{\"schema\":1,\"run_id\":\"x\",\"k\":1,\"t\":0.0,\"dt\":0.01,\"v\":null,\"s\":0.0}"
                .to_vec(),
            b"{\"schema\":1,\"run_id\":\"x\",\"k\":1,\"t\":0.0,\"dt\":0.01,\"v\":1e999,\"s\":0.0}"
                .to_vec(),
            wrong_dims.as_bytes().to_vec(),
            huge_model.into_bytes(),
            vec![b' '; 10 * 1024 * 1024],
        ];
        let mut sent = 0u64;
        for p in &payloads {
            for key in [
                "auv/auv1/rpm",
                "auv/auv1/state",
                "auv/auv1/model",
                "auv/auv1/reference",
            ] {
                // Blocking congestion control: nothing of the garbage is dropped on the way.
                intruder
                    .put(key, p.clone())
                    .congestion_control(zenoh::qos::CongestionControl::Block)
                    .await
                    .unwrap();
                sent += 1;
            }
        }
        sent
    };
    let (run, sent) = within(120.0, "loop under garbage", async {
        tokio::join!(demo::run_on(&opts, [&twin_s, &ident_s, &ctl_s]), garbage)
    })
    .await;
    let run = run.expect("the loop survives");
    assert_eq!(sent, 28);
    // Every service kept running and counted what it rejected.
    assert!(
        run.twin.rejected >= 5,
        "twin rejected {}",
        run.twin.rejected
    );
    assert!(
        run.controller.rejected >= 5,
        "controller rejected {}",
        run.controller.rejected
    );
    assert!(
        run.identifier.rejected >= 5,
        "identifier rejected {}",
        run.identifier.rejected
    );
    // Nothing was applied: the only models used are the identifier's, and the loop tracks.
    let published: Vec<u64> = run.identifier.per_vehicle[0]
        .published
        .iter()
        .map(|p| p.version)
        .collect();
    assert!(run.controller.per_vehicle[0]
        .model_swaps
        .iter()
        .all(|(_, v)| published.contains(v)));
    assert!(!published.contains(&98) && !published.contains(&99));
    assert_eq!(
        (
            run.report.qp_clamped,
            run.report.fallbacks,
            run.report.violations
        ),
        (0, 0, 0)
    );
    assert!(
        run.report.rmse_settled <= 0.02,
        "rmse_settled {}",
        run.report.rmse_settled
    );
    for s in [twin_s, ident_s, ctl_s, intruder] {
        within(5.0, "close", async { s.close().await })
            .await
            .unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn controller_loss_fires_the_failsafe_ramp_and_a_restarted_controller_resumes() {
    let _serial = SERIAL.lock().await;
    let port = free_port();
    let twin_s = listener(port).await;
    let ident_s = connector(port).await;
    let ctl_s = connector(port).await;
    let (stop_ident, ident) = start_identifier(&ident_s);
    let (stop_a, ctl_a) = start_controller(&ctl_s);
    let mut twin = TwinService::new(PlantConfig::preset(Preset::Paper), "auv1");
    twin.steps = Some(8000);
    twin.command_timeout = Duration::from_millis(10);
    let twin_task = tokio::spawn({
        let s = twin_s.clone();
        async move { auvtwin_twin::run(twin, &s, std::future::pending()).await }
    });
    // Let the loop reach tracking (step 3000), then lose the controller.
    let watch = ident_s.declare_subscriber("auv/auv1/state").await.unwrap();
    within(60.0, "step 3000", async {
        while let Ok(sample) = watch.recv_async().await {
            let st: auvtwin_protocol::StateMsg =
                auvtwin_protocol::decode(&sample.payload().to_bytes()).unwrap();
            if st.k >= 3000 {
                break;
            }
        }
    })
    .await;
    stop_a.fire();
    let ra = within(5.0, "controller A stop", ctl_a)
        .await
        .unwrap()
        .unwrap();
    assert!(ra.mpc_steps > 0, "controller A never reached the MPC");
    tokio::time::sleep(Duration::from_millis(500)).await;
    // A new controller: it asks for the current model and takes over.
    let (stop_b, ctl_b) = start_controller(&ctl_s);
    let tr = within(120.0, "twin run", twin_task).await.unwrap().unwrap();
    stop_b.fire();
    let rb = within(5.0, "controller B stop", ctl_b)
        .await
        .unwrap()
        .unwrap();
    stop_ident.fire();
    within(5.0, "identifier stop", ident)
        .await
        .unwrap()
        .unwrap();

    // The failsafe held s within the rate limit and brought it to 0.
    let limits = auvtwin_protocol::Limits::PAPER;
    let rows = tr.log();
    let first_fs = rows
        .iter()
        .position(|r| r.failsafe)
        .expect("failsafe steps");
    let mut prev = rows[first_fs.saturating_sub(1)].s;
    let mut reached_zero = false;
    for r in rows[first_fs..].iter().take_while(|r| r.failsafe) {
        assert!(
            limits.admits(r.s, prev),
            "failsafe step {} -> {} breaks the limits",
            prev,
            r.s
        );
        assert!(
            r.s.abs() <= prev.abs() + 1e-12,
            "failsafe must not speed the propeller up"
        );
        reached_zero |= r.s == 0.0;
        prev = r.s;
    }
    assert!(reached_zero, "the failsafe ramp did not reach s = 0");
    assert!(tr.failsafe_steps >= 10);
    // Controller B started from the published model and tracked to the end.
    assert!(rb.per_vehicle[0]
        .model_swaps
        .first()
        .is_some_and(|m| m.1 >= 1));
    assert_eq!(rb.excite_steps, 0);
    let tail: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r.t >= 64.0)
        .map(|r| (r.t, r.v))
        .collect();
    let rmse = settled_after(&paper_reference(), &tail, 64.0);
    assert!(
        rmse <= 0.02,
        "tracking after the restart: rmse_settled {rmse}"
    );
    assert_eq!(
        ra.qp_clamped + rb.qp_clamped + ra.fallbacks + rb.fallbacks,
        0
    );
}
