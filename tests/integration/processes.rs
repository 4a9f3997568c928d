//! The services as separate OS processes of the built binary: tracking, and a clean stop on SIGINT.

use super::support::*;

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
    wait_for_port(port);
    let mut ident = spawn(&[&["identifier", "-e", &ep][..], &common[..]].concat());
    wait_alive(port, "auv/auv1/alive/identifier", 1);
    let mut ctl = spawn(&[&["controller", "-e", &ep, "--json"][..], &common[..]].concat());

    assert_eq!(wait_exit(&mut twin, 120.0), Some(0), "twin exit status");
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
    wait_for_port(port);
    let mut ctl = spawn(&[&["controller", "-e", &ep][..], &common[..]].concat());
    // A loop that runs: half a second of steps.
    wait_state(port, "auv1", 50);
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

#[test]
fn twin_wait_for_names_the_services_it_waits_for() {
    // Only an identifier is waited for, and none comes: the twin says so
    // after --wait-for-controller and runs (no word of a controller, which
    // it would wait for by default).
    let port = free_port();
    let out = Command::new(binary())
        .args([
            "twin",
            "--wait-for",
            "identifier",
            "--wait-for-controller",
            "0.5",
            "--steps",
            "5",
            "--timeout-ms",
            "20",
            "-l",
            &endpoint(port),
            "--no-multicast-scouting",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    assert!(
        err.contains("starting before every vehicle has its identifier"),
        "{err}"
    );
    assert!(!err.contains("has its controller"), "{err}");
}
