//! `echo`, `status` and `set-reference` against a running loop of separate
//! processes: no Python needed to watch or drive a vehicle.

use std::process::Command;

use super::support::free_port;
use super::support::{binary, interrupt, spawn, SERIAL};

/// Runs a wire tool against `ep`; (success, stdout, stderr).
fn tool(ep: &str, args: &[&str]) -> (bool, String, String) {
    let out = Command::new(binary())
        .args(args)
        .args(["-e", ep, "--no-multicast-scouting", "--mode", "peer"])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The loop's processes, stopped however the test ends.
/// The processes of one loop (each killed when dropped, see `Proc`).
struct Loop(Vec<super::support::Proc>);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn echo_status_and_set_reference_work_on_a_running_loop() {
    let _serial = SERIAL.lock().await;
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let peer = ["--no-multicast-scouting", "--mode", "peer"];
    // Lockstep: the loop runs as fast as it goes, so the first model comes
    // within a second; the twin is stopped at the end.
    let twin = spawn(&[&["twin", "-l", &ep, "--steps", "100000000"][..], &peer[..]].concat());
    super::support::wait_for_port(port);
    let ctl = spawn(&[&["controller", "-e", &ep][..], &peer[..]].concat());
    let ident = spawn(&[&["identifier", "-e", &ep][..], &peer[..]].concat());
    let mut procs = Loop(vec![ctl, ident, twin]);

    // echo: decoded lines, one per sample, until --count.
    let (ok, out, err) = tool(&ep, &["echo", "auv/auv1/state", "--count", "3"]);
    assert!(ok, "{err}");
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), 3, "{out}");
    assert!(
        lines
            .iter()
            .all(|l| l.starts_with("auv/auv1/state run ") && l.contains(" k ")),
        "{out}"
    );
    let (ok, out, err) = tool(&ep, &["echo", "auv/auv1/rpm", "--count", "1", "--json"]);
    assert!(ok, "{err}");
    let payload = out.trim().strip_prefix("auv/auv1/rpm ").expect("key first");
    let v: serde_json::Value = serde_json::from_str(payload).expect("--json prints the payload");
    assert!(v["s"].is_number(), "{v}");

    // status: every service of the vehicle, from their status messages.
    let (ok, out, err) = tool(&ep, &["status", "--json"]);
    assert!(ok, "{err}");
    let doc: serde_json::Value = serde_json::from_str(&out).unwrap();
    for service in ["twin", "controller", "identifier"] {
        assert_eq!(doc["auv1"][service]["state"], "running", "{service}: {doc}");
    }

    // set-reference: the controller tracks the new setpoint (the rpm it
    // sends carries it) once it has a model.
    let (ok, _, err) = tool(
        &ep,
        &["set-reference", "--vehicle", "auv1", "--from-now", "0:0.35"],
    );
    assert!(ok, "{err}");
    assert!(err.contains("auv/auv1/reference"), "{err}");
    let (ok, out, err) = tool(
        &ep,
        &[
            "echo",
            "auv/auv1/rpm",
            "--duration",
            "10",
            "--count",
            "5000",
        ],
    );
    assert!(ok, "{err}");
    assert!(
        out.lines().any(|l| l.contains(" r 0.350")),
        "no command tracks 0.35: {out}"
    );
    // Bad input is refused by name, nothing is sent.
    let (ok, _, err) = tool(&ep, &["set-reference", "--vehicle", "auv1", "0:0.3,0:0.4"]);
    assert!(!ok && err.contains("set-reference"), "{err}");
    let (ok, _, err) = tool(
        &ep,
        &[
            "set-reference",
            "--vehicle",
            "nobody",
            "--wait",
            "0.5",
            "0:0.3",
        ],
    );
    assert!(!ok && err.contains("no controller serves nobody"), "{err}");

    // The services still stop cleanly on SIGINT.
    for child in &mut procs.0[..2] {
        assert_eq!(interrupt(child).0, Some(0));
    }
}

/// A service alone logs its lifecycle at info by default; `-q` silences it;
/// Ctrl-C stops a twin still waiting for its controller.
#[test]
fn a_service_logs_its_lifecycle_by_default_and_quiet_silences_it() {
    let _serial = super::support::SERIAL.blocking_lock();
    for quiet in [false, true] {
        let port = free_port();
        let ep = format!("tcp/127.0.0.1:{port}");
        let mut cmd = Command::new(binary());
        if quiet {
            cmd.arg("-q");
        }
        let mut child = cmd
            .args([
                "twin",
                "-l",
                &ep,
                "--no-multicast-scouting",
                "--clock",
                "realtime",
            ])
            .env_remove("RUST_LOG")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .map(super::support::Proc::new)
            .unwrap();
        // SIGINT while the twin waits for a controller (its token is out)
        // ends it at once (it used to sit out the whole 10 s wait).
        super::support::wait_alive(port, "auv/auv1/alive/twin", 1);
        let (code, secs) = interrupt(&mut child);
        assert_eq!(code, Some(0));
        assert!(secs < 5.0, "{secs} s to stop");
        let mut err = String::new();
        std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
        if quiet {
            assert!(!err.contains("INFO") && !err.contains("WARN"), "-q: {err}");
        } else {
            assert!(
                err.contains("twin started") && err.contains("twin stopped"),
                "{err}"
            );
            // Zenoh's own info lines stay out of it.
            assert!(!err.contains("Using ZID"), "{err}");
        }
    }
}

/// The twin's `--log-out` is written as the run goes and `fit --csv` takes
/// it as it is: a killed twin leaves its rows up to the last second, and a
/// model fitted on the loop's own log predicts the plant.
#[test]
fn the_twins_streamed_log_survives_a_kill_and_fits_a_model() {
    let _serial = SERIAL.blocking_lock();
    let dir = std::env::temp_dir().join(format!("auvtwin-twin-log-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("twin.csv");
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let peer = ["--no-multicast-scouting", "--mode", "peer"];
    let twin = spawn(
        &[
            &["twin", "-l", &ep, "--clock", "realtime", "--speedup", "10"][..],
            &["--log-out", log.to_str().unwrap()][..],
            &peer[..],
        ]
        .concat(),
    );
    super::support::wait_for_port(port);
    let ctl = spawn(&[&["controller", "-e", &ep][..], &peer[..]].concat());
    let ident = spawn(&[&["identifier", "-e", &ep][..], &peer[..]].concat());
    let mut procs = Loop(vec![twin, ctl, ident]);
    // About 4 s of wall clock at 1 kHz (step 4000), then SIGKILL: no exit
    // path runs.
    super::support::wait_state(port, "auv1", 4000);
    procs.0[0].kill().unwrap();
    procs.0[0].wait().unwrap();
    let rows = super::support::twin_csv(&log);
    // At least 2 s of the run's 4 (1 s start-up, 1 s unflushed at most).
    assert!(rows.len() >= 2000, "{} rows survived the kill", rows.len());
    assert!(
        rows.windows(2).all(|w| w[1].k == w[0].k + 1),
        "rows out of order"
    );
    // The kill may land in the middle of the twin's write of a second's
    // rows and leave a part of a line; whether it did or not, the log here
    // ends as such a kill leaves it: its whole lines, then a part of one.
    let text = std::fs::read_to_string(&log).unwrap();
    let whole = &text[..text.rfind('\n').unwrap() + 1];
    std::fs::write(&log, format!("{whole}auv1/cut,auv1,99")).unwrap();
    let lines = whole.lines().count() as u64 + 1;
    let r = super::support::cli_json(&[
        "fit",
        "--json",
        "--csv",
        log.to_str().unwrap(),
        "--preset",
        "paper",
    ]);
    assert_eq!(r["partial_last_line"].as_u64(), Some(lines), "{r}");
    assert_eq!(r["episodes"].as_u64(), Some(1), "{r}");
    assert_eq!(r["samples"].as_u64(), Some(rows.len() as u64 - 1), "{r}");
    // README: 0.17. The loop's own data (excitation, then the MPC) gives a model that
    // predicts fresh random trajectories of the plant.
    let e = r["random_rel_rmse_median"].as_f64().unwrap();
    assert!(
        e <= 0.25,
        "random_rel_rmse_median {e} of a model fitted on the twin's log"
    );
    drop(procs);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Ctrl-C ends an unfinished demo with exit code 130 (a service's Ctrl-C is
/// its normal stop, exit 0: above).
#[test]
fn an_interrupted_demo_exits_with_130() {
    let _serial = SERIAL.blocking_lock();
    let mut demo = Command::new(binary())
        .args([
            "-v",
            "demo",
            "--scenario",
            "none",
            "--duration",
            "100000",
            "--no-rrd",
        ])
        .env_remove("RUST_LOG")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .map(super::support::Proc::new)
        .unwrap();
    // Interrupted once its loop runs (the mission logs its start).
    super::support::wait_stderr(&mut demo, "mission started", 30.0);
    assert_eq!(interrupt(&mut demo).0, Some(130));
}
