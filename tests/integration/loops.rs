//! Loops over real Zenoh sessions in one process: from excitation to tracking, a late controller, bad payloads, a lost controller.

use super::support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn in_process_loop_from_excitation_to_tracking() {
    let _serial = SERIAL.lock().await;
    let port = free_port();
    let twin_s = listener(port).await;
    let ident_s = connector(port).await;
    let ctl_s = connector(port).await;
    let mut opts = paper_demo();
    opts.mission.duration_s = 40.0;
    let run = within(
        60.0,
        "in-process loop",
        demo::on_sessions(&opts, [&twin_s, &ident_s, &ctl_s]),
    )
    .await
    .expect("demo run");
    let r = &run.report;
    assert_eq!(r.steps, 4000);
    assert!(
        run.controller.totals.excite_steps > 0,
        "the loop must start by exciting"
    );
    assert!(r.model_versions >= 1, "no model was published");
    let first = r.first_mpc_step.expect("the MPC never ran");
    assert!(
        first >= opts.mission.ident.first_fit,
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
    let mut twin = TwinSettings::new(PlantConfig::preset(Preset::Paper), "auv1");
    twin.steps = Some(1600);
    twin.run_id = Some("phase1".into());
    within(
        60.0,
        "phase 1",
        auvtwin_services::twin::run(twin, &twin_s, std::future::pending()),
    )
    .await
    .unwrap();
    stop1.fire();
    let r1 = within(5.0, "controller 1 stop", ctl1)
        .await
        .unwrap()
        .unwrap();
    assert!(r1.totals.mpc_steps > 0, "phase 1 never reached the MPC");

    // Let the first controller's liveliness token disappear everywhere, so the
    // twin waits for the second one.
    tokio::time::sleep(Duration::from_millis(300)).await;

    // Phase 2: a new controller joins after the model was published.
    let (stop2, ctl2) = start_controller(&ctl_s);
    let mut twin = TwinSettings::new(PlantConfig::preset(Preset::Paper), "auv1");
    twin.steps = Some(1600);
    twin.run_id = Some("phase2".into());
    let tr = within(
        60.0,
        "phase 2",
        auvtwin_services::twin::run(twin, &twin_s, std::future::pending()),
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
    assert_eq!(r2.totals.excite_steps, 0);
    assert_eq!(r2.per_vehicle[0].model_swaps.first().map(|m| m.0), Some(0));
    let rows: Vec<(f64, f64)> = tr.log().iter().map(|r| (r.t, r.v)).collect();
    let rmse = settled_after(&paper_reference(), &rows, 0.0);
    assert!(rmse <= 0.02, "rmse_settled {rmse}");

    stop_ident.fire();
    let ir = within(5.0, "identifier stop", ident)
        .await
        .unwrap()
        .unwrap();
    assert!(ir.totals.queries_answered >= 1);
    // At most 2 × 1600 samples: never a pair across the run change. (A state
    // in flight when a run ends may be lost at teardown; the exact pairing
    // rule is tested on the pure policy in crates/identifier/tests.)
    assert!(
        (3190..=3200).contains(&ir.totals.samples),
        "samples {}",
        ir.totals.samples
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
    let mut opts = paper_demo();
    // Long enough in wall time that models arrive after the controller has
    // worked through the garbage (decoding a 6 MB model takes a while).
    opts.mission.duration_s = 300.0;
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
            b"{\"schema\":1,\"vehicle\":\"auv1\",\"run_id\":\"x\",\"k\":1,\"t\":0.0,\"dt\":0.01,\"v\":null,\"s\":0.0}"
                .to_vec(),
            b"{\"schema\":1,\"vehicle\":\"auv1\",\"run_id\":\"x\",\"k\":1,\"t\":0.0,\"dt\":0.01,\"v\":1e999,\"s\":0.0}"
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
        tokio::join!(
            demo::on_sessions(&opts, [&twin_s, &ident_s, &ctl_s]),
            garbage
        )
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
    let mut twin = TwinSettings::new(PlantConfig::preset(Preset::Paper), "auv1");
    twin.steps = Some(8000);
    twin.command_timeout = Duration::from_millis(10);
    let twin_task = tokio::spawn({
        let s = twin_s.clone();
        async move { auvtwin_services::twin::run(twin, &s, std::future::pending()).await }
    });
    // Let the loop reach tracking (step 3000), then lose the controller.
    let watch = ident_s.declare_subscriber("auv/auv1/state").await.unwrap();
    within(60.0, "step 3000", async {
        while let Ok(sample) = watch.recv_async().await {
            let st: auvtwin_wire::StateMsg =
                auvtwin_wire::decode(&sample.payload().to_bytes()).unwrap();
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
    assert!(
        ra.totals.mpc_steps > 0,
        "controller A never reached the MPC"
    );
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

    // Every failsafe run held s within the rate limit and never sped the
    // propeller up; the run that covers the controller's loss (the longest:
    // a loaded machine may add a short one where one command came late)
    // brought s to 0.
    let limits = auvtwin_domain::Limits::PAPER;
    let rows = tr.log();
    let mut runs: Vec<std::ops::Range<usize>> = Vec::new();
    for (i, r) in rows.iter().enumerate() {
        match runs.last_mut() {
            Some(run) if r.failsafe && run.end == i => run.end = i + 1,
            _ if r.failsafe => runs.push(i..i + 1),
            _ => {}
        }
    }
    for run in &runs {
        let mut prev = rows[run.start.saturating_sub(1)].s;
        for r in &rows[run.clone()] {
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
            prev = r.s;
        }
    }
    let outage = runs
        .iter()
        .max_by_key(|run| run.len())
        .expect("failsafe steps");
    assert!(
        rows[outage.clone()].iter().any(|r| r.s == 0.0),
        "the failsafe ramp did not reach s = 0 in steps {outage:?}"
    );
    assert!(tr.totals.failsafe_steps >= 10);
    // Controller B started from the published model and tracked to the end.
    assert!(rb.per_vehicle[0]
        .model_swaps
        .first()
        .is_some_and(|m| m.1 >= 1));
    assert_eq!(rb.totals.excite_steps, 0);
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
        ra.totals.qp_clamped + rb.totals.qp_clamped + ra.totals.fallbacks + rb.totals.fallbacks,
        0
    );
}
