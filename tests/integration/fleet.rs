//! A fleet over real Zenoh sessions and processes: ten vehicles that differ,
//! vehicles joining and leaving a `'*'` controller, two controllers
//! splitting a fleet with a standby taking over a killed one, per-vehicle
//! model histories, and bad vehicle sets.

use std::collections::{BTreeMap, BTreeSet};

use auvtwin_wire::{decode, keys, ModelMsg, StateMsg, Vehicles};

use super::support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ten_vehicles_that_differ_each_get_a_model_track_and_recover_after_the_drift() {
    let _serial = SERIAL.lock().await;
    let dir = std::env::temp_dir().join(format!("auvtwin-fleet10-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("fleet.rrd");
    let mut opts = drift_options(false);
    opts.mission.vehicles = auvtwin::cli::demo::fleet_ids(10);
    opts.mission.spread = 0.2;
    opts.sinks.save = Some(file.clone());
    let run = within(120.0, "fleet of ten", offline(opts.clone()))
        .await
        .unwrap();
    let r = &run.report;
    assert_eq!(r.vehicles, 10);
    assert_eq!(run.twin.totals.steps, 10 * 9000);
    assert_eq!((r.qp_clamped, r.fallbacks, r.violations), (0, 0, 0));
    assert_eq!(run.twin.totals.conflicts, 0);
    for v in &r.per_vehicle {
        let (before, after) = (
            v.rmse_settled_before
                .expect("a settled RMSE before the event"),
            v.rmse_settled_after.expect("a settled RMSE after it"),
        );
        eprintln!(
            "{}: models {}, MPC from {:?}, before {before:.5}, after {after:.5}, recovery {:?}",
            v.vehicle, v.model_versions, v.first_mpc_step, v.recovery_s
        );
        assert!(
            v.model_versions >= 2,
            "{}: {} models",
            v.vehicle,
            v.model_versions
        );
        // Tracks (the whole run under the MPC, first models included), is at
        // the noise floor (σ = 0.002 m/s) after the refits, and recovered.
        assert!(
            v.rmse_settled <= 0.015,
            "{}: rmse_settled {}",
            v.vehicle,
            v.rmse_settled
        );
        assert!(after <= 0.005, "{}: after {after}", v.vehicle);
        assert!(
            after <= 1.5 * before,
            "{}: after {after} vs before {before}",
            v.vehicle
        );
        assert!(
            v.recovery_s.is_some_and(|r| r <= 4.0),
            "{}: recovery {:?}",
            v.vehicle,
            v.recovery_s
        );
    }
    // Each vehicle has its own model: the plants differ, so do the fits.
    let list: Vec<_> = (run.identifier.per_vehicle.iter())
        .filter_map(|v| v.model.as_ref())
        .collect();
    assert_eq!(list.len(), 10);
    for (i, a) in list.iter().enumerate() {
        for b in &list[i + 1..] {
            let diff = (&a.a - &b.a).abs().max() + (&a.b - &b.b).abs().max();
            assert!(diff > 1e-4, "two vehicles got the same model (diff {diff})");
        }
    }
    // The recording holds every vehicle in the fleet overview and its own tree.
    if let Some(rerun) = rerun_cli() {
        let rows = rrd_rows(&rerun, &file);
        for v in &opts.mission.vehicles {
            for entity in [
                format!("/fleet/tracking_error/{v}"),
                format!("/vehicles/{v}/speed/actual"),
            ] {
                assert!(
                    rows.get(&entity).is_some_and(|n| *n > 1000),
                    "{entity}: {:?}",
                    rows.get(&entity)
                );
            }
        }
        // The fleet ranked by drag ratio, a table about once a second once
        // the health fits come (and at each alarm).
        let ranked = rows.get("/fleet/health_ranking").copied().unwrap_or(0);
        assert!((60..=200).contains(&ranked), "{ranked} rankings: {rows:?}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn vehicles_join_and_leave_while_a_controller_serves_every_live_twin() {
    let _serial = SERIAL.lock().await;
    let port = free_port();
    let ctl_s = listener(port).await;
    let twin_s = connector(port).await;
    let watch_s = connector(port).await;
    let (stop, sd) = shutdown_pair();
    let ctl = tokio::spawn({
        let s = ctl_s.clone();
        async move {
            let cfg = ControllerServiceSettings::fleet(
                Vehicles::Alive(String::new()),
                paper_controller(),
            );
            auvtwin_services::controller::run(cfg, &s, sd.wait()).await
        }
    });
    tokio::time::sleep(Duration::from_millis(300)).await;
    let twin = |vehicles: &[&str], run: &str, steps: u64| {
        let mut t = TwinSettings::fleet(
            PlantConfig::preset(Preset::Paper),
            vehicles.iter().map(|v| v.to_string()).collect(),
        );
        t.steps = Some(steps);
        t.run_id = Some(run.into());
        t.command_timeout = Duration::from_millis(200);
        t
    };
    // Twin A hosts a1 and a2; while it runs, twin B brings b1; A ends first.
    let a = tokio::spawn({
        let (s, t) = (twin_s.clone(), twin(&["a1", "a2"], "A", 3000));
        async move { auvtwin_services::twin::run(t, &s, std::future::pending()).await }
    });
    tokio::time::sleep(Duration::from_millis(30)).await;
    let b = auvtwin_services::twin::run(twin(&["b1"], "B", 6000), &twin_s, std::future::pending());
    let (ra, rb) = within(60.0, "twins A and B", async { tokio::join!(a, b) }).await;
    let (ra, rb) = (ra.unwrap().unwrap(), rb.unwrap());
    let alive = |v: &'static str| {
        let s = watch_s.clone();
        async move {
            let replies = s
                .liveliness()
                .get(keys::alive(v, Role::Controller))
                .timeout(Duration::from_millis(300))
                .await
                .unwrap();
            let mut n = 0;
            while let Ok(r) = replies.recv_async().await {
                n += r.result().is_ok() as usize;
            }
            n > 0
        }
    };
    // Every vehicle was commanded from its first step, by the one controller.
    for (r, vs) in [(&ra, ["a1", "a2"].as_slice()), (&rb, ["b1"].as_slice())] {
        for v in vs {
            let f = r.vehicle(v).unwrap();
            assert_eq!(f.stats.failsafe_steps, 0, "{v} fell to the failsafe");
            assert!(
                f.latency.count() >= f.stats.steps,
                "{v}: {} answers",
                f.latency.count()
            );
        }
    }
    // With both twins gone, the controller has let go of their vehicles
    // (once they have lingered, in case their twins come back).
    tokio::time::sleep(auvtwin_node::host::DEFAULT_LINGER + Duration::from_millis(500)).await;
    for v in ["a1", "a2", "b1"] {
        assert!(!alive(v).await, "the controller still holds {v}");
    }
    stop.fire();
    let report = within(5.0, "controller stop", ctl).await.unwrap().unwrap();
    assert_eq!((report.joined, report.left), (3, 3), "{report:?}");
    let served: BTreeSet<&str> = report
        .per_vehicle
        .iter()
        .map(|r| r.vehicle.as_str())
        .collect();
    assert_eq!(served, BTreeSet::from(["a1", "a2", "b1"]));
    assert_eq!((report.totals.qp_clamped, report.totals.fallbacks), (0, 0));
    for r in &report.per_vehicle {
        assert!(
            r.stats.commands >= 3000,
            "{}: {} commands",
            r.vehicle,
            r.stats.commands
        );
    }
    for s in [ctl_s, twin_s, watch_s] {
        within(5.0, "close", async { s.close().await })
            .await
            .unwrap();
    }
}

#[test]
fn two_controllers_split_a_fleet_and_a_standby_takes_over_a_killed_one() {
    let _serial = SERIAL.blocking_lock();
    let dir = scratch("failover");
    let (model, log) = (fitted_model(&dir), dir.join("twin.csv"));
    let port = free_port();
    let ep = endpoint(port);
    let mut router = spawn(&["router", "-l", &ep, "--no-multicast-scouting"]);
    wait_for_port(port);
    let client = ["--mode", "client", "--no-multicast-scouting", "-e", &ep];
    let args = |head: &[&str]| -> Vec<String> {
        head.iter()
            .chain(client.iter())
            .map(|s| s.to_string())
            .collect()
    };
    let run = |a: Vec<String>| spawn(&a.iter().map(String::as_str).collect::<Vec<_>>());
    // 100 Hz for 8 s; the failsafe two periods after the last command.
    let mut twin = run(args(&[
        "twin",
        "--vehicles",
        "auv{1..4}",
        "--clock",
        "realtime",
        "--steps",
        "800",
        "--timeout-ms",
        "20",
        "--log-out",
        log.to_str().unwrap(),
        "--json",
    ]));
    let m = model.to_str().unwrap();
    let mut ctl_a = run(args(&[
        "controller",
        "--vehicles",
        "auv1,auv2",
        "--model",
        m,
        "--json",
    ]));
    let mut ctl_b = run(args(&[
        "controller",
        "--vehicles",
        "auv{3..4}",
        "--model",
        m,
        "--json",
    ]));
    wait_alive(port, "auv/*/alive/controller", 4);
    // The standby has no model of its own: it asks the others.
    let mut standby = run(args(&[
        "controller",
        "--vehicles",
        "*",
        "--standby",
        "--json",
    ]));
    // Half the run (t = 4 s) on A and B, then A is killed.
    wait_state(port, "auv1", 400);
    ctl_a.kill().unwrap();
    ctl_a.wait().unwrap();
    assert_eq!(wait_exit(&mut twin, 60.0), Some(0), "twin exit status");
    let twin_report = json_of(twin);
    for c in [&mut ctl_b, &mut standby] {
        assert_eq!(interrupt(c).0, Some(0));
    }
    let (report_b, report_s) = (json_of(ctl_b), json_of(standby));
    assert_eq!(interrupt(&mut router).0, Some(0));

    eprintln!("twin {twin_report}\nstandby {report_s}");
    assert_eq!(
        twin_report["conflicts"], 0,
        "two controllers commanded one vehicle"
    );
    // The standby commanded only what it took over; B kept its half.
    assert_took_over(&report_s, &["auv1", "auv2"], 300);
    assert!(report_b["commands"].as_u64().unwrap() >= 1500);
    assert_eq!(
        (
            report_b["qp_clamped"].as_u64(),
            report_b["fallbacks"].as_u64()
        ),
        (Some(0), Some(0))
    );
    assert_eq!(
        (
            report_s["qp_clamped"].as_u64(),
            report_s["fallbacks"].as_u64()
        ),
        (Some(0), Some(0))
    );
    let limits = auvtwin_domain::Limits::PAPER;
    // The failsafe steps the machine's load alone gives, in this run: those
    // of B's vehicles, which no takeover touched (0 on a quiet machine; 2–3
    // each seen once under CI's load, with 44 late commands). A takeover
    // may add at most two periods to that.
    let failsafe_of = |i: usize| {
        twin_report["per_vehicle"][i]["failsafe_steps"]
            .as_u64()
            .unwrap()
    };
    let load = failsafe_of(2).max(failsafe_of(3));
    // The twin's own clock stalled a whole period (its tick woke 10 ms or
    // more late: the host, not a controller, missed those steps; CI once
    // gave 16 ms at t = 7 s and 9–13 failsafe steps to every vehicle).
    let host_stalled = twin_report["late_by_second"]
        .as_array()
        .unwrap()
        .iter()
        .any(|s| s["tick_lag_us_max"].as_f64().unwrap() >= 10_000.0);
    assert!(
        load <= 5 || host_stalled,
        "B's vehicles: {load} failsafe steps with no takeover and no stall of the twin's clock"
    );
    for (i, v) in ["auv1", "auv2", "auv3", "auv4"].iter().enumerate() {
        let rows = twin_csv_of(&log, v);
        assert_eq!(rows.len(), 800, "{v}");
        for w in rows.windows(2) {
            assert!(
                limits.admits(w[1].s, w[0].s),
                "{v}: {} -> {}",
                w[0].s,
                w[1].s
            );
        }
        let failsafe = failsafe_of(i);
        assert!(
            failsafe <= 2 + load,
            "{v}: {failsafe} failsafe steps (two periods at most beyond the load's {load})"
        );
        // Tracking to the end.
        let tail: Vec<(f64, f64)> = rows
            .iter()
            .filter(|r| r.t >= 6.0)
            .map(|r| (r.t, r.v))
            .collect();
        let rmse = settled_after(&paper_reference(), &tail, 6.0);
        assert!(rmse <= 0.02, "{v}: rmse_settled {rmse} at the end");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_vehicles_model_history_survives_an_identifier_restart() {
    let _serial = SERIAL.lock().await;
    let dir = std::env::temp_dir().join(format!("auvtwin-fleet-history-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let history = dir.join("models");
    let ident_cfg = || {
        let mut c = IdentifierServiceSettings::fleet(
            Vehicles::parse("auv{1..2}").unwrap(),
            IdentSettings {
                first_fit: 300,
                refit_every: 200,
                holdout: 200,
                val_horizon: 50,
                ..IdentSettings::default()
            },
        );
        c.history = Some(history.clone());
        c
    };
    let port = free_port();
    let twin_s = listener(port).await;
    let ident_s = connector(port).await;
    let ctl_s = connector(port).await;
    let (stop, sd) = shutdown_pair();
    let ident = tokio::spawn({
        let (s, c) = (ident_s.clone(), ident_cfg());
        async move { auvtwin_services::identifier::run(c, &s, sd.wait()).await }
    });
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut twin = TwinSettings::fleet(
        PlantConfig::preset(Preset::Paper),
        auvtwin::cli::demo::fleet_ids(2),
    );
    twin.steps = Some(2500);
    twin.spread = 0.1;
    let (stop_c, sdc) = shutdown_pair();
    let ctl = tokio::spawn({
        let s = ctl_s.clone();
        async move {
            let cfg = ControllerServiceSettings::fleet(
                Vehicles::parse("auv1,auv2").unwrap(),
                paper_controller(),
            );
            auvtwin_services::controller::run(cfg, &s, sdc.wait()).await
        }
    });
    within(
        60.0,
        "twin",
        auvtwin_services::twin::run(twin, &twin_s, std::future::pending()),
    )
    .await
    .unwrap();
    stop.fire();
    stop_c.fire();
    let first = within(5.0, "identifier stop", ident)
        .await
        .unwrap()
        .unwrap();
    within(5.0, "controller stop", ctl).await.unwrap().unwrap();
    for s in [twin_s, ident_s, ctl_s] {
        within(5.0, "close", async { s.close().await })
            .await
            .unwrap();
    }
    let on_disk = |v: &str| -> BTreeSet<u64> {
        std::fs::read_dir(history.join(v))
            .unwrap()
            .filter_map(|e| {
                let name = e.unwrap().file_name().into_string().unwrap();
                name.strip_prefix("model-")?
                    .strip_suffix(".json")?
                    .parse()
                    .ok()
            })
            .collect()
    };
    let mut newest = BTreeMap::new();
    for v in ["auv1", "auv2"] {
        let published: BTreeSet<u64> = first
            .vehicle(v)
            .unwrap()
            .published
            .iter()
            .map(|p| p.version)
            .collect();
        assert!(published.len() >= 2, "{v}: {published:?}");
        assert_eq!(on_disk(v), published, "{v}: history vs published");
        newest.insert(v, *published.iter().max().unwrap());
    }
    // A new identifier, alone on a new session (nobody to answer a query):
    // it starts from each vehicle's own history.
    let alone = demo::loopback_session().await.unwrap();
    let (stop, sd) = shutdown_pair();
    let second = tokio::spawn({
        let (s, c) = (alone.clone(), ident_cfg());
        async move { auvtwin_services::identifier::run(c, &s, sd.wait()).await }
    });
    tokio::time::sleep(Duration::from_millis(500)).await;
    stop.fire();
    let second = within(5.0, "second identifier", second)
        .await
        .unwrap()
        .unwrap();
    within(5.0, "close", async { alone.close().await })
        .await
        .unwrap();
    for v in ["auv1", "auv2"] {
        let r = second.vehicle(v).unwrap();
        assert_eq!(r.resumed_from, Some(newest[v]), "{v}");
        assert_eq!(r.stats.history_models, on_disk(v).len() as u64, "{v}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_malformed_vehicle_id_or_set_is_a_clear_error_naming_it() {
    let _serial = super::support::SERIAL.blocking_lock();
    for (args, needle) in [
        (
            vec!["controller", "--vehicles", "auv{1.."],
            "\"auv{1..\": \"auv{1..\": '{' is not closed",
        ),
        (vec!["identifier", "--vehicles", "a,,b"], "item 2 is empty"),
        (
            vec!["twin", "--vehicles", "auv{3..1}"],
            "the range runs backwards (3 > 1)",
        ),
        (
            vec!["twin", "--vehicles", "*"],
            "the twin defines its vehicles",
        ),
        (
            vec!["controller", "--vehicle", "auv/1"],
            "vehicle id \"auv/1\"",
        ),
        (
            vec!["visualizer", "--vehicles", "a1,a1", "--rrd-out", "x.rrd"],
            "\"a1\" is listed twice",
        ),
        (vec!["demo", "--vehicles", "0", "--no-rrd"], "--vehicles 0"),
    ] {
        let mut cmd = Command::new(binary());
        cmd.args(&args);
        if args[0] != "demo" {
            cmd.arg("--no-multicast-scouting");
        }
        let out = cmd.output().expect("run auvtwin");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_standby_identifier_takes_over_and_the_versions_continue() {
    let _serial = SERIAL.lock().await;
    let port = free_port();
    let twin_s = listener(port).await;
    let ident_s = connector(port).await;
    let standby_s = connector(port).await;
    let ctl_s = connector(port).await;
    let quick = IdentSettings {
        first_fit: 300,
        refit_every: 100,
        holdout: 100,
        val_horizon: 50,
        margin: 0.0,
        ..IdentSettings::default()
    };
    let vehicles = Vehicles::parse("auv{1..2}").unwrap();
    let (stop_a, sda) = shutdown_pair();
    let ident_a = tokio::spawn({
        let (s, c) = (
            ident_s.clone(),
            IdentifierServiceSettings::fleet(vehicles.clone(), quick.clone()),
        );
        async move { auvtwin_services::identifier::run(c, &s, sda.wait()).await }
    });
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (stop_s, sds) = shutdown_pair();
    let standby = tokio::spawn({
        let mut c = IdentifierServiceSettings::fleet(Vehicles::Alive(String::new()), quick.clone());
        c.standby = Some(Duration::from_secs(3));
        let s = standby_s.clone();
        async move { auvtwin_services::identifier::run(c, &s, sds.wait()).await }
    });
    let (stop_c, sdc) = shutdown_pair();
    let ctl = tokio::spawn({
        let s = ctl_s.clone();
        let cfg = ControllerServiceSettings::fleet(vehicles.clone(), paper_controller());
        async move { auvtwin_services::controller::run(cfg, &s, sdc.wait()).await }
    });
    // The twin paced at 10x real time: 600 steps (first models) in 0.6 s.
    let mut twin = TwinSettings::fleet(
        PlantConfig::preset(Preset::Paper),
        auvtwin::cli::demo::fleet_ids(2),
    );
    twin.clock = auvtwin_twin::Clock::Realtime;
    twin.speedup = 10.0;
    twin.steps = Some(3000);
    let twin_task = tokio::spawn({
        let s = twin_s.clone();
        async move { auvtwin_services::twin::run(twin, &s, std::future::pending()).await }
    });
    tokio::time::sleep(Duration::from_millis(1200)).await;
    // The active identifier stops (its tokens go); the standby takes over.
    stop_a.fire();
    let a = within(5.0, "identifier A stop", ident_a)
        .await
        .unwrap()
        .unwrap();
    within(30.0, "twin", twin_task).await.unwrap().unwrap();
    stop_s.fire();
    stop_c.fire();
    let s = within(5.0, "standby stop", standby).await.unwrap().unwrap();
    let c = within(5.0, "controller stop", ctl).await.unwrap().unwrap();
    for sess in [twin_s, ident_s, standby_s, ctl_s] {
        within(5.0, "close", async { sess.close().await })
            .await
            .unwrap();
    }
    let taken: BTreeSet<&str> = s.taken_over().collect();
    assert_eq!(taken, BTreeSet::from(["auv1", "auv2"]));
    for v in ["auv1", "auv2"] {
        let before: Vec<u64> = a
            .vehicle(v)
            .unwrap()
            .published
            .iter()
            .map(|p| p.version)
            .collect();
        let after: Vec<u64> = s
            .vehicle(v)
            .unwrap()
            .published
            .iter()
            .map(|p| p.version)
            .collect();
        eprintln!("{v}: A published {before:?}, the standby {after:?}");
        assert!(
            !before.is_empty() && !after.is_empty(),
            "{v}: {before:?} then {after:?}"
        );
        assert!(
            after[0] > *before.iter().max().unwrap(),
            "{v}: the standby's versions {after:?} do not continue after {before:?}"
        );
        // The controller took the standby's models too.
        let swaps = &c.vehicle(v).unwrap().model_swaps;
        assert!(
            swaps.iter().any(|(_, ver)| after.contains(ver)),
            "{v}: swaps {swaps:?}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_seed_gives_the_same_run_in_the_offline_loop() {
    let _serial = SERIAL.lock().await;
    // Three vehicles that differ, the cores in the offline loop: models are
    // taken at the same steps and every speed is the same, bit for bit,
    // with nothing global between the runs.
    let mut opts = paper_demo();
    opts.mission.vehicles = auvtwin::cli::demo::fleet_ids(3);
    opts.mission.spread = 0.2;
    opts.mission.duration_s = 25.0;
    let mut runs = Vec::new();
    for _ in 0..2 {
        runs.push(within(60.0, "demo", offline(opts.clone())).await.unwrap());
    }
    let (a, b) = (&runs[0], &runs[1]);
    for v in &opts.mission.vehicles {
        let (la, lb) = (
            &a.twin.vehicle(v).unwrap().log,
            &b.twin.vehicle(v).unwrap().log,
        );
        assert_eq!(la.len(), 2500);
        let same = la
            .iter()
            .zip(lb.iter())
            .all(|(x, y)| x.v.to_bits() == y.v.to_bits() && x.s.to_bits() == y.s.to_bits());
        assert!(same, "{v}: the two runs differ");
        let (sa, sb) = (
            &a.controller.vehicle(v).unwrap().model_swaps,
            &b.controller.vehicle(v).unwrap().model_swaps,
        );
        assert!(!sa.is_empty(), "{v}: no model taken");
        assert_eq!(sa, sb, "{v}: models taken at other steps");
    }
    assert_eq!(
        a.report.rmse_settled.to_bits(),
        b.report.rmse_settled.to_bits()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_command_on_another_vehicles_key_is_refused_and_counted_as_misrouted() {
    let _serial = SERIAL.lock().await;
    let port = free_port();
    let twin_s = listener(port).await;
    let sender = connector(port).await;
    let mut t = TwinSettings::fleet(
        PlantConfig::preset(Preset::Paper),
        vec!["w1".into(), "w2".into()],
    );
    t.steps = Some(40);
    t.command_timeout = Duration::from_millis(40);
    t.wait = Some(Duration::from_secs(10));
    let states = sender
        .declare_subscriber(keys::every("", Kind::State))
        .await
        .unwrap();
    // The twin starts when both vehicles have a controller: the sender.
    let mut tokens = Vec::new();
    for v in ["w1", "w2"] {
        let token = sender
            .liveliness()
            .declare_token(keys::alive(v, Role::Controller));
        tokens.push(token.await.unwrap());
    }
    // Every state gets an answer with its run and step. w1's are its own;
    // w2's name w1: what another vehicle's command delivered on w2's key
    // looks like (one twin process, so the same run; the same step).
    let pump = async {
        while let Ok(sample) = states.recv_async().await {
            let key = sample.key_expr().as_str().to_string();
            let on = keys::parse(&key).unwrap().vehicle.to_string();
            let Ok(st) = decode::<StateMsg>(&sample.payload().to_bytes()) else {
                continue;
            };
            let cmd = answer(&st, "w1", 40.0, "test");
            let _ = auvtwin_node::put(&sender, &keys::rpm(&on), &cmd).await;
        }
    };
    let report = tokio::select! {
        r = within(30.0, "twin", auvtwin_services::twin::run(t, &twin_s, std::future::pending())) => r.unwrap(),
        _ = pump => panic!("the state subscriber ended"),
    };
    drop(tokens);
    let (w1, w2) = (report.vehicle("w1").unwrap(), report.vehicle("w2").unwrap());
    let figures =
        |r: &auvtwin_twin::TwinVehicleReport| (r.stats.steps, r.stats.failsafe_steps, r.misrouted);
    assert_eq!(figures(w1), (40, 0, 0));
    // w2 took none of them: each of its steps fell to the failsafe.
    let (steps, failsafe, misrouted) = figures(w2);
    assert_eq!((steps, failsafe), (40, 40));
    assert!(misrouted >= 40, "{misrouted} misrouted");
    assert_eq!(report.misrouted, w2.misrouted);
    assert_eq!(report.totals.conflicts, 0);
}

/// `--handover` runs Zenoh's tx runtime on its rx threads: a put that waited
/// for queue room on such a thread would hold the thread that drains the
/// queue. One query for every vehicle's held model is half a megabyte of
/// replies; the controller, handed over, answers it off Zenoh's threads
/// while it commands a realtime twin that is handed over too, and the loop
/// keeps its commands.
#[test]
fn with_the_runtimes_handed_over_a_fleet_query_is_answered_and_the_loop_holds() {
    let _serial = SERIAL.blocking_lock();
    let dir = scratch("handover");
    let model = fitted_model(&dir);
    let model_bytes = std::fs::metadata(&model).unwrap().len() as usize;
    const FLEET: usize = 500;
    assert!(
        FLEET * model_bytes > 4 * 65_535,
        "the replies ({FLEET} × {model_bytes} B) must overflow a link's queue"
    );
    let port = free_port();
    let ep = endpoint(port);
    let mut router = spawn(&["router", "-l", &ep, "--no-multicast-scouting"]);
    wait_for_port(port);
    let client = ["--mode", "client", "--no-multicast-scouting", "-e", &ep];
    let run = |head: &[&str]| {
        let a: Vec<&str> = head.iter().chain(client.iter()).copied().collect();
        spawn(&a)
    };
    let fleet = format!("auv{{1..{FLEET}}}");
    let m = model.to_str().unwrap();
    let mut ctl = run(&[
        "controller",
        "--vehicles",
        &fleet,
        "--model",
        m,
        "--handover",
    ]);
    wait_alive(port, "auv/*/alive/controller", FLEET);
    // 100 Hz for 4 s; the failsafe after 200 ms without a command.
    let mut twin = run(&[
        "twin",
        "--vehicles",
        "auv{1..10}",
        "--clock",
        "realtime",
        "--steps",
        "400",
        "--timeout-ms",
        "200",
        "--handover",
        "--json",
    ]);
    wait_state(port, "auv1", 100);
    let replies = runtime().block_on(async {
        let session = connector(port).await;
        let mut held = BTreeSet::new();
        for _ in 0..3 {
            let got = session
                .get("auv/*/model/held")
                .target(zenoh::query::QueryTarget::All)
                .timeout(Duration::from_secs(10))
                .await
                .expect("a model query");
            while let Ok(r) = got.recv_async().await {
                if let Ok(s) = r.result() {
                    decode::<ModelMsg>(&s.payload().to_bytes()).expect("a model payload");
                    let key = keys::parse(s.key_expr().as_str()).expect("a vehicle's key");
                    held.insert(key.vehicle.to_string());
                }
            }
        }
        session.close().await.unwrap();
        held
    });
    assert_eq!(wait_exit(&mut twin, 60.0), Some(0), "twin exit status");
    let twin_report = json_of(twin);
    assert_eq!(interrupt(&mut ctl).0, Some(0));
    assert_eq!(interrupt(&mut router).0, Some(0));
    eprintln!("twin {twin_report}");
    assert_eq!(replies.len(), FLEET, "held models answered");
    assert_eq!(twin_report["failsafe_steps"], 0, "commands lost");
    assert_eq!(twin_report["conflicts"], 0);
    assert_eq!(twin_report["steps_per_vehicle"], 400);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn handover_is_refused_for_a_lockstep_twin() {
    let out = Command::new(binary())
        .args([
            "twin",
            "--vehicle",
            "auv1",
            "--handover",
            "--no-multicast-scouting",
        ])
        .output()
        .expect("run auvtwin");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("twin --handover needs --clock realtime"),
        "{err}"
    );
}

#[test]
fn a_group_spacing_out_of_range_is_refused_naming_it() {
    for bad in ["10", "0", "2000000", "half"] {
        let out = Command::new(binary())
            .args([
                "twin",
                "--vehicles",
                "auv{1..3}",
                "--clock",
                "realtime",
                "--group-spacing-us",
                bad,
                "--no-multicast-scouting",
            ])
            .output()
            .expect("run auvtwin");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "--group-spacing-us {bad} was taken");
        assert!(
            err.contains("--group-spacing-us") && err.contains(bad),
            "{bad}: {err}"
        );
    }
}

#[test]
fn a_twin_alone_counts_its_late_commands_by_the_second_their_state_went_out() {
    let _serial = SERIAL.blocking_lock();
    let ep = endpoint(free_port());
    // No controller: every tick after the first finds its state unanswered.
    let r = cli_json(&[
        "twin",
        "--vehicles",
        "a{1..3}",
        "--clock",
        "realtime",
        "--steps",
        "150",
        "-l",
        &ep,
        "--no-multicast-scouting",
        "--json",
    ]);
    let late = r["late_commands"].as_u64().unwrap();
    assert!(late >= 3 * 148, "{late} late of 3 × 150 steps");
    let by = r["late_by_second"].as_array().expect("late_by_second");
    let seconds: Vec<u64> = by.iter().map(|s| s["t_s"].as_u64().unwrap()).collect();
    assert_eq!(seconds, [0, 1], "{by:?}");
    let sum: u64 = by.iter().map(|s| s["late"].as_u64().unwrap()).sum();
    assert_eq!(sum, late, "every late command in its second: {by:?}");
    // 100 Hz: the first second's states are steps 0..=99 (step 0's
    // command is not counted: no tick came before it).
    assert_eq!(by[0]["late"].as_u64(), Some(3 * 99), "{by:?}");
    // A sleeping thread always wakes a little late: every second's worst
    // tick lag is above 0 and below the second itself.
    for s in by {
        assert!(
            s["tick_lag_us_max"]
                .as_f64()
                .is_some_and(|l| l > 0.0 && l < 1e6),
            "{s}"
        );
    }
    let started = r["started_unix_ms"].as_u64().unwrap();
    let now = auvtwin_domain::unix_ns() / 1_000_000;
    assert!(
        started <= now && now - started < 60_000,
        "{started} vs {now}"
    );
}

#[test]
fn bench_fleet_reports_the_fleet_with_the_host_over_its_mission() {
    let _serial = SERIAL.blocking_lock();
    let all = cli_json(&[
        "bench",
        "fleet",
        "--vehicles",
        "10",
        "--clock",
        "realtime",
        "--duration",
        "3",
        "--json",
    ]);
    let f = &all[0];
    assert_eq!(f["vehicles"].as_u64(), Some(10), "{f}");
    assert_eq!(f["total_steps"].as_u64(), Some(10 * 300), "{f}");
    assert_eq!(f["conflicts"].as_u64(), Some(0), "{f}");
    for p in ["twin", "controller", "identifier", "router"] {
        let cpu = f["cpu_s"][p].as_f64().unwrap_or(f64::NAN);
        assert!(cpu > 0.0, "cpu_s of the {p}: {cpu} in {f}");
    }
    // The host probe sampled the mission: steal is counted (zero on a
    // machine without a hypervisor), and a sleeping thread always wakes a
    // little late.
    let steal = f["host_steal_ms"].as_f64().expect("host_steal_ms");
    assert!(steal.is_finite() && steal >= 0.0, "{f}");
    let lag = f["host_probe_lag_us_max"].as_f64().expect("probe lag");
    assert!(lag > 0.0 && lag < 3e6, "{f}");
    let by = f["late_by_second"].as_array().expect("late_by_second");
    let sum: u64 = by.iter().map(|s| s["late"].as_u64().unwrap()).sum();
    assert_eq!(Some(sum), f["late_commands"].as_u64(), "{f}");
    for s in by {
        assert!(s["t_s"].as_u64().unwrap() < 3, "{s}");
        assert!(s["probe_lag_us_max"].as_f64().is_some(), "{s}");
    }
}

/// Services start together at boot: a standby controller started before,
/// with or after the active one never commands a vehicle alongside it
/// (before the settle rule, a standby started with the active one
/// commanded every step of 20 vehicles at 100 Hz: 9 874 conflicts).
#[test]
fn a_standby_started_before_with_or_after_the_active_controller_never_doubles_its_commands() {
    let _serial = SERIAL.blocking_lock();
    let dir = scratch("startup-race");
    let model = fitted_model(&dir);
    let m = model.to_str().unwrap();
    // (name, seconds from the standby's start to the active's; negative:
    // the active first).
    for (order, gap) in [
        ("standby first", 1.5),
        ("together", 0.0),
        ("active first", -1.0),
    ] {
        let port = free_port();
        let ep = endpoint(port);
        let mut router = spawn(&["router", "-l", &ep]);
        wait_for_port(port);
        let client = ["--mode", "client", "-e", ep.as_str()];
        let run = |head: &[&str]| {
            let a: Vec<&str> = head.iter().chain(client.iter()).copied().collect();
            spawn(&a)
        };
        let mut twin = run(&[
            "twin",
            "--vehicles",
            "v{1..20}",
            "--clock",
            "realtime",
            "--steps",
            "300",
            "--timeout-ms",
            "20",
            "--json",
        ]);
        let active = [
            "controller",
            "--vehicles",
            "v{1..20}",
            "--model",
            m,
            "--json",
        ];
        let standby = [
            "controller",
            "--vehicles",
            "*",
            "--standby",
            "--standby-settle",
            "0.5",
            "--model",
            m,
            "--json",
        ];
        let pause = |s: f64| std::thread::sleep(Duration::from_secs_f64(s.abs()));
        let (mut a, mut s) = if gap > 0.0 {
            let s = run(&standby);
            pause(gap);
            (run(&active), s)
        } else if gap < 0.0 {
            let a = run(&active);
            pause(gap);
            (a, run(&standby))
        } else {
            (run(&active), run(&standby))
        };
        assert_eq!(
            wait_exit(&mut twin, 60.0),
            Some(0),
            "{order}: twin exit status"
        );
        let twin_report = json_of(twin);
        for c in [&mut a, &mut s] {
            assert_eq!(interrupt(c).0, Some(0), "{order}");
        }
        let (report_a, report_s) = (json_of(a), json_of(s));
        assert_eq!(interrupt(&mut router).0, Some(0));
        assert_eq!(
            twin_report["conflicts"], 0,
            "{order}: a standby commanded alongside the active controller: {twin_report}"
        );
        // The active one commanded every vehicle to the end.
        assert!(
            report_a["commands"].as_u64().unwrap() >= 20 * 100,
            "{order}: {report_a}"
        );
        // No gap at a handover either: a handover that waited for the
        // settle time would leave 50 failsafe steps a vehicle; five allow
        // the first step and a host stall of 40 ms (CI saw one of 30 ms).
        for v in twin_report["per_vehicle"].as_array().unwrap() {
            let f = v["failsafe_steps"].as_u64().unwrap();
            assert!(f <= 5, "{order}: {f} failsafe steps on {}", v["vehicle"]);
        }
        let standby_commands = report_s["commands"].as_u64().unwrap();
        if gap > 0.0 {
            // It served the fleet until the active one came, then yielded.
            assert!(standby_commands >= 20 * 20, "{order}: {report_s}");
        } else {
            assert_eq!(standby_commands, 0, "{order}: {report_s}");
        }
        eprintln!(
            "{order}: conflicts 0, standby commands {standby_commands}, failsafe steps {}",
            twin_report["failsafe_steps"]
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A controller joining 80 vehicles at once asks for the first 50 models
/// together and queues the other 30 under its query budget: every vehicle
/// still gets its model by query (the identifier's history version, never
/// published on this network), and each is asked for once, not re-asked.
#[test]
fn a_controller_joining_more_vehicles_than_it_asks_at_once_gets_every_model_asking_each_once() {
    let _serial = SERIAL.blocking_lock();
    const N: usize = 80;
    let dir = scratch("join80");
    let model = fitted_model(&dir);
    let history = dir.join("models");
    for i in 1..=N {
        let d = history.join(format!("j{i}"));
        std::fs::create_dir_all(&d).unwrap();
        std::fs::copy(&model, d.join("model-0000000001.json")).unwrap();
    }
    let port = free_port();
    let ep = endpoint(port);
    let mut router = spawn(&["router", "-l", &ep]);
    wait_for_port(port);
    let set = format!("j{{1..{N}}}");
    let client = ["--mode", "client", "-e", ep.as_str()];
    let run = |head: &[&str]| {
        let a: Vec<&str> = head.iter().chain(client.iter()).copied().collect();
        spawn(&a)
    };
    let hist = history.to_str().unwrap();
    let mut ident = run(&[
        "identifier",
        "--vehicles",
        &set,
        "--history",
        hist,
        "--no-drift",
        "--json",
    ]);
    wait_alive(port, &format!("auv/j{N}/alive/identifier"), 1);
    let mut ctl = run(&["controller", "--vehicles", &set, "--json"]);
    wait_alive(port, &format!("auv/j{N}/alive/controller"), 1);
    let mut twin = run(&strs(&realtime_twin(&set, 600)));
    assert_eq!(wait_exit(&mut twin, 90.0), Some(0), "twin exit status");
    let tw = json_of(twin);
    assert_eq!(interrupt(&mut ctl).0, Some(0));
    assert_eq!(interrupt(&mut ident).0, Some(0));
    let (c, id) = (json_of(ctl), json_of(ident));
    let per = |r: &serde_json::Value| r["per_vehicle"].as_array().unwrap().clone();
    assert_eq!(per(&c).len(), N, "the controller's vehicles");
    assert_eq!(tw["conflicts"], 0);
    for v in per(&c) {
        let name = v["vehicle"].as_str().unwrap();
        let first = v["model_swaps"][0][1].as_u64();
        assert_eq!(
            first,
            Some(1),
            "{name}: its first model is the history's version 1, asked for: {v}"
        );
        let mpc = v["first_mpc_step"].as_u64();
        assert!(
            mpc.is_some_and(|k| k <= 450),
            "{name}: first MPC step {mpc:?} of 600"
        );
    }
    // Each vehicle's model asked for once: the identifier answered 80
    // queries (a join that re-asked every vehicle answered 160-240).
    let answered: u64 = per(&id)
        .iter()
        .map(|v| v["queries_answered"].as_u64().expect("queries_answered"))
        .sum();
    eprintln!("the identifier answered {answered} model queries for {N} vehicles");
    assert!(
        (N as u64..=N as u64 + 5).contains(&answered),
        "{answered} model queries answered for {N} vehicles"
    );
    assert_eq!(interrupt(&mut router).0, Some(0));
    let _ = std::fs::remove_dir_all(&dir);
}
