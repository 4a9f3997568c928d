//! The drift scenario: re-identification and recovery, in one process and across processes.

use super::support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drift_scenario_reidentifies_and_recovers_in_process() {
    let _serial = SERIAL.lock().await;
    let session = demo::loopback_session().await.unwrap();
    let live = within(60.0, "drift", offline(drift_options(false).clone()))
        .await
        .unwrap();
    let frozen = within(60.0, "drift frozen", offline(drift_options(true).clone()))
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
fn drift_processes(frozen: bool) -> (auvtwin_sim::DriftMetrics, serde_json::Value) {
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
    wait_for_port(port);
    let mut ident_args = vec!["identifier", "-e", &ep];
    if frozen {
        ident_args.push("--freeze-after-first");
    }
    let mut ident = spawn(&[&ident_args[..], &common[..]].concat());
    wait_alive(port, "auv/auv1/alive/identifier", 1);
    let mut ctl = spawn(&[&["controller", "-e", &ep, "--json"][..], &common[..]].concat());
    assert_eq!(wait_exit(&mut twin, 120.0), Some(0));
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
        auvtwin_sim::drift_metrics(sc.reference.as_ref().unwrap(), &rows, first, 30.0, 20.0),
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
