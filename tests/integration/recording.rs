//! Recordings read back with rerun's own CLI: every speed sample, a twin restart and a new vehicle.

use super::support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn demo_recording_verifies_and_holds_every_speed_sample() {
    let _serial = SERIAL.lock().await;
    let dir = std::env::temp_dir().join(format!("auvtwin-rrd-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("demo.rrd");
    let mut opts = paper_demo();
    opts.mission.duration_s = 20.0;
    opts.sinks.save = Some(file.clone());
    let session = demo::loopback_session().await.unwrap();
    let run = within(60.0, "demo with visualizer", offline(opts.clone()))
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
    use auvtwin_visualizer::{Sinks, VisualizerSettings};
    let dir = std::env::temp_dir().join(format!("auvtwin-viz-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("viz.rrd");
    let session = demo::loopback_session().await.unwrap();
    let (stop, sd) = shutdown_pair();
    let viz = tokio::spawn({
        let s = session.clone();
        let mut cfg = VisualizerSettings::new(
            auvtwin_wire::Vehicles::Alive(String::new()),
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
        auvtwin_wire::StatusMsg,
    >::new()));
    let _status_sub = session
        .declare_subscriber("auv/*/status/visualizer")
        .callback({
            let statuses = statuses.clone();
            move |sample| {
                let key = sample.key_expr().as_str().to_string();
                if let Ok(st) =
                    auvtwin_wire::decode::<auvtwin_wire::StatusMsg>(&sample.payload().to_bytes())
                {
                    statuses.lock().unwrap().insert(key, st);
                }
            }
        })
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;
    // Twins with no controller run on the failsafe; 1 ms timeout per step.
    let twin = |vehicle: &str, run: &str, steps: u64| {
        let mut t = TwinSettings::new(PlantConfig::preset(Preset::Paper), vehicle);
        t.steps = Some(steps);
        t.run_id = Some(run.into());
        t.wait = None;
        t.command_timeout = Duration::from_millis(1);
        t
    };
    let r1 =
        auvtwin_services::twin::run(twin("auv1", "first", 300), &session, std::future::pending());
    within(30.0, "first run", r1).await.unwrap();
    // The twin restarts, and a second vehicle appears while it runs.
    let r2 = auvtwin_services::twin::run(
        twin("auv1", "second", 300),
        &session,
        std::future::pending(),
    );
    let r3 =
        auvtwin_services::twin::run(twin("auv2", "other", 200), &session, std::future::pending());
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
