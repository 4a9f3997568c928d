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

fn paper_reference() -> Reference {
    Reference {
        period: Some(8.0),
        ..Reference::paper()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn in_process_loop_from_excitation_to_tracking() {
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
    assert_eq!(r.violations, 0);
    // Models arrive in increasing versions.
    let versions: Vec<u64> = run.identifier.published.iter().map(|p| p.version).collect();
    assert!(versions.windows(2).all(|w| w[1] > w[0]), "{versions:?}");
    for s in [twin_s, ident_s, ctl_s] {
        within(5.0, "session close", async { s.close().await })
            .await
            .expect("close");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn late_controller_gets_the_current_model_by_query_and_tracks() {
    let port = free_port();
    let ident_s = listener(port).await;
    let twin_s = connector(port).await;
    let ctl_s = connector(port).await;
    let (stop_ident, ident_shutdown) = demo::shutdown_pair();
    let ident = tokio::spawn({
        let s = ident_s.clone();
        async move {
            auvtwin_identifier::run(
                IdentifierService::new("auv1", IdentConfig::default()),
                &s,
                ident_shutdown.wait(),
            )
            .await
        }
    });

    // Phase 1: a controller excites until the identifier has published.
    let settings = MpcSettings::default();
    let (stop1, sd1) = demo::shutdown_pair();
    let ctl1 = tokio::spawn({
        let s = ctl_s.clone();
        let cfg = ControllerService::new("auv1", settings.clone(), paper_reference());
        async move { auvtwin_controller::run(cfg, &s, sd1.wait()).await }
    });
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
    let (stop2, sd2) = demo::shutdown_pair();
    let ctl2 = tokio::spawn({
        let s = ctl_s.clone();
        let cfg = ControllerService::new("auv1", settings, paper_reference());
        async move { auvtwin_controller::run(cfg, &s, sd2.wait()).await }
    });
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
        r2.first_mpc_step,
        Some(0),
        "the late controller should have the model before its first step"
    );
    assert_eq!(r2.excite_steps, 0);
    assert_eq!(r2.model_swaps.first().map(|m| m.0), Some(0));
    let rows: Vec<(f64, f64)> = tr.log.iter().map(|r| (r.t, r.v)).collect();
    let rmse = settled_after(&paper_reference(), &rows, 0.0);
    assert!(rmse <= 0.02, "rmse_settled {rmse}");

    stop_ident.fire();
    let ir = within(5.0, "identifier stop", ident)
        .await
        .unwrap()
        .unwrap();
    assert!(ir.queries_answered >= 1);
    // The identifier never paired across the run change: it saw exactly 2 × 1600 samples.
    assert_eq!(ir.samples, 3200);
}

fn binary() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_auvtwin"))
}

fn spawn(args: &[&str]) -> Child {
    Command::new(binary())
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

    assert_eq!(report["violations"], 0);
    let first = report["first_mpc_step"].as_u64().expect("the MPC ran");
    let text = std::fs::read_to_string(&log).unwrap();
    let rows: Vec<(f64, f64)> = text
        .lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[1].parse().unwrap(), f[2].parse().unwrap())
        })
        .collect();
    assert_eq!(rows.len(), 3500);
    let rmse = settled_after(&paper_reference(), &rows, first as f64 * 0.01);
    assert!(rmse <= 0.02, "rmse_settled across processes {rmse}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_running_twin_and_controller_exit_within_two_seconds_of_sigint() {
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
