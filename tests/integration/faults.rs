//! Faults over real Zenoh: a killed and restarted identifier, a restarted
//! twin, and a relay that stalls and cuts the controller's link.

use std::collections::BTreeSet;
use std::path::Path;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use auvtwin_wire::{decode, ModelMsg, StateMsg};
use std::sync::atomic::AtomicU64;
use std::sync::Mutex;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use super::support::*;

/// Keeps the newest step of `auv/auv1/state` in `k` (a callback: nothing
/// queues up, nothing blocks the session while the test is elsewhere).
async fn watch_k(session: &zenoh::Session, k: Arc<AtomicU64>) -> zenoh::pubsub::Subscriber<()> {
    session
        .declare_subscriber("auv/auv1/state")
        .callback(move |s| {
            if let Ok(st) = decode::<StateMsg>(&s.payload().to_bytes()) {
                k.fetch_max(st.k, Ordering::SeqCst);
            }
        })
        .await
        .unwrap()
}

/// Polls `cond` every 5 ms for at most `secs`.
async fn wait_until(secs: f64, what: &str, mut cond: impl FnMut() -> bool) {
    within(secs, what, async {
        while !cond() {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killed_identifier_restarts_from_its_history_and_versions_never_go_back() {
    let _serial = SERIAL.lock().await;
    let port = free_port();
    let ep = endpoint(port);
    let dir = std::env::temp_dir().join(format!("auvtwin-ident-kill-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let history = dir.join("models");
    let log = dir.join("twin.csv");
    let common = [
        "--no-multicast-scouting",
        "--mode",
        "peer",
        "--scenario",
        "drift",
    ];
    let args = |head: &[&str]| -> Vec<String> {
        head.iter()
            .chain(common.iter())
            .map(|s| s.to_string())
            .collect()
    };
    let run = |a: &[String]| spawn(&a.iter().map(String::as_str).collect::<Vec<_>>());
    // The drift scenario paced at 5x real time (200 Hz of wall clock), so
    // that the test can kill and restart a process at chosen steps.
    let mut twin = run(&args(&[
        "twin",
        "-l",
        &ep,
        "--clock",
        "realtime",
        "--speedup",
        "5",
        "--steps",
        "6000",
        "--log-out",
        log.to_str().unwrap(),
    ]));
    let watcher = connector(port).await;
    let (seen, k) = (
        Arc::new(Mutex::new(Vec::<u64>::new())),
        Arc::new(AtomicU64::new(0)),
    );
    let _models = watcher
        .declare_subscriber("auv/auv1/model")
        .callback({
            let seen = seen.clone();
            move |s| {
                let m = decode::<ModelMsg>(&s.payload().to_bytes()).unwrap();
                seen.lock().unwrap().push(m.model.version);
            }
        })
        .await
        .unwrap();
    let _states = watch_k(&watcher, k.clone()).await;
    let ident_args = args(&[
        "identifier",
        "-e",
        &ep,
        "--history",
        history.to_str().unwrap(),
        "--json",
    ]);
    let mut ident_a = run(&ident_args);
    alive(port, "auv/auv1/alive/identifier", 1).await;
    let mut ctl = run(&args(&["controller", "-e", &ep, "--json"]));

    let newest = || seen.lock().unwrap().iter().max().copied();
    // Wait for the first model, and step 2000.
    wait_until(60.0, "first model and step 2000", || {
        newest().is_some() && k.load(Ordering::SeqCst) >= 2000
    })
    .await;
    // Kill it hard: no clean shutdown, no last status.
    ident_a.kill().unwrap();
    ident_a.wait().unwrap();
    let before_kill = newest().unwrap();
    let killed_at = k.load(Ordering::SeqCst);
    // Without the identifier for 600 steps (3 s of simulated time).
    wait_until(30.0, "600 steps without the identifier", || {
        k.load(Ordering::SeqCst) >= killed_at + 600
    })
    .await;
    assert_eq!(
        newest(),
        Some(before_kill),
        "a model appeared with the identifier dead"
    );
    let restarted_at = k.load(Ordering::SeqCst);
    let mut ident_b = run(&ident_args);
    let code = tokio::task::spawn_blocking(move || wait_exit(&mut twin, 120.0))
        .await
        .unwrap();
    assert_eq!(code, Some(0), "twin exit status");
    assert_eq!(interrupt(&mut ctl).0, Some(0));
    assert_eq!(interrupt(&mut ident_b).0, Some(0));
    let ctl_report = json_of(ctl);
    let b_report = json_of(ident_b);
    drop((_models, _states));
    watcher.close().await.unwrap();
    let seen = seen.lock().unwrap().clone();

    // Versions on the wire only ever go up, across the restart too.
    assert!(
        seen.windows(2).all(|w| w[1] > w[0]),
        "model versions went back: {seen:?}"
    );
    // The restarted identifier started from the newest model on disk and
    // refitted after the plant changed at t = 30 s.
    assert_eq!(
        b_report["per_vehicle"][0]["resumed_from"].as_u64(),
        Some(before_kill)
    );
    let published_b: Vec<u64> = b_report["per_vehicle"][0]["published"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["version"].as_u64().unwrap())
        .collect();
    assert!(
        !published_b.is_empty() && published_b.iter().all(|&v| v > before_kill),
        "refits after the restart: {published_b:?} (before the kill: {before_kill})"
    );
    // Every model published is on disk, nothing else.
    let on_disk: BTreeSet<u64> = std::fs::read_dir(history.join("auv1"))
        .unwrap()
        .filter_map(|e| {
            let name = e.unwrap().file_name().into_string().unwrap();
            name.strip_prefix("model-")?
                .strip_suffix(".json")?
                .parse()
                .ok()
        })
        .collect();
    let wire: BTreeSet<u64> = seen.iter().copied().collect();
    assert_eq!(on_disk, wire, "history on disk vs models on the wire");
    // The controller kept its model and tracked while the identifier was
    // gone, took the new models, and never left its bounds.
    assert_eq!(
        (
            ctl_report["qp_clamped"].as_u64(),
            ctl_report["fallbacks"].as_u64()
        ),
        (Some(0), Some(0))
    );
    let swaps: Vec<u64> = ctl_report["per_vehicle"][0]["model_swaps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s[1].as_u64().unwrap())
        .collect();
    assert!(swaps.windows(2).all(|w| w[1] > w[0]), "swaps {swaps:?}");
    assert!(swaps.iter().any(|&v| v > before_kill), "swaps {swaps:?}");
    let rows = twin_csv(&log);
    // Whole 2 s reference segments inside the outage.
    let outage_end = (restarted_at as f64 * 0.01 / 2.0).floor() * 2.0;
    let outage: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r.k >= killed_at && r.t < outage_end)
        .map(|r| (r.t, r.v))
        .collect();
    let failsafe_in_outage = rows
        .iter()
        .filter(|r| r.k >= killed_at && r.k < restarted_at && r.failsafe)
        .count();
    assert_eq!(failsafe_in_outage, 0, "the loop fell to the failsafe");
    let sc = auvtwin::scenario::Scenario::load("drift").unwrap();
    let rmse = settled_after(
        sc.reference.as_ref().unwrap(),
        &outage,
        killed_at as f64 * 0.01,
    );
    assert!(
        rmse <= 0.02,
        "tracking without the identifier: rmse_settled {rmse}"
    );
    // The history alone, without a controller to answer the start-up
    // query: an identifier on its own network resumes from the newest file
    // on disk. What a kill inside a write leaves (the temporary file, cut
    // short) is ignored.
    let newest_on_disk = *on_disk.iter().max().unwrap();
    let dir_v = history.join("auv1");
    let full = std::fs::read(dir_v.join(format!("model-{newest_on_disk:010}.json"))).unwrap();
    std::fs::write(
        dir_v.join(format!("model-{:010}.json.tmp", newest_on_disk + 1)),
        &full[..full.len() / 2],
    )
    .unwrap();
    let alone_port = free_port();
    let alone_ep = endpoint(alone_port);
    let mut alone = spawn(&[
        "identifier",
        "--mode",
        "peer",
        "--no-multicast-scouting",
        "-l",
        &alone_ep,
        "--history",
        history.to_str().unwrap(),
        "--json",
    ]);
    // Up (its token is declared once it has read its history).
    alive(alone_port, "auv/auv1/alive/identifier", 1).await;
    assert_eq!(interrupt(&mut alone).0, Some(0));
    let alone_report = json_of(alone);
    assert_eq!(
        alone_report["per_vehicle"][0]["resumed_from"].as_u64(),
        Some(newest_on_disk),
        "{alone_report}"
    );
    assert_eq!(
        alone_report["per_vehicle"][0]["history_models"].as_u64(),
        Some(on_disk.len() as u64)
    );
    eprintln!(
        "identifier killed at k {killed_at} after v{before_kill}, restarted at k {restarted_at}: \
         resumed from v{before_kill}, then published {published_b:?}; models on the wire {seen:?}; \
         rmse_settled without it {rmse:.4}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_restarted_twin_is_noticed_and_no_sample_pairs_across_it() {
    let _serial = SERIAL.blocking_lock();
    let port_a = free_port();
    let port_b = free_port();
    let dir = std::env::temp_dir().join(format!("auvtwin-twin-restart-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (log_a, log_b) = (dir.join("a.csv"), dir.join("b.csv"));
    // Controller and identifier listen; each twin connects to both. The
    // second twin is a new process with a new run id.
    let common = ["--no-multicast-scouting", "--mode", "peer"];
    let (ep_i, ep_c) = (endpoint(port_a), endpoint(port_b));
    let mut ident = spawn(&[&["identifier", "-l", &ep_i, "--json"][..], &common[..]].concat());
    let mut ctl = spawn(
        &[
            &["controller", "-l", &ep_c, "-e", &ep_i, "--json"][..],
            &common[..],
        ]
        .concat(),
    );
    // Both up, and the controller joined to the identifier.
    wait_alive(port_a, "auv/auv1/alive/identifier", 1);
    wait_alive(port_b, "auv/auv1/alive/controller", 1);
    // The second twin continues the first's clock: its first state is
    // k = 2501, right after the first run's last (k = 2500), so only the
    // run id keeps a sample from pairing the two runs.
    let twin = |log: &Path, first_step: &str| {
        spawn(
            &[
                &[
                    "twin",
                    "-e",
                    &ep_i,
                    "-e",
                    &ep_c,
                    "--steps",
                    "2500",
                    "--first-step",
                    first_step,
                    "--log-out",
                    log.to_str().unwrap(),
                    "--json",
                ][..],
                &common[..],
            ]
            .concat(),
        )
    };
    let mut a = twin(&log_a, "0");
    assert_eq!(wait_exit(&mut a, 120.0), Some(0), "first twin");
    let report_a = json_of(a);
    let mut b = twin(&log_b, "2501");
    assert_eq!(wait_exit(&mut b, 120.0), Some(0), "second twin");
    let report_b = json_of(b);
    assert_eq!(interrupt(&mut ctl).0, Some(0));
    assert_eq!(interrupt(&mut ident).0, Some(0));
    let ctl_report = json_of(ctl);
    let ident_report = json_of(ident);

    assert_ne!(report_a["run_id"], report_b["run_id"]);
    // Both noticed the restart.
    assert_eq!(ctl_report["restarts_seen"], 1, "{ctl_report}");
    assert_eq!(
        ident_report["per_vehicle"][0]["runs_seen"], 2,
        "{ident_report}"
    );
    // Pairs only within a run: at most 2500 per run of 2500 steps.
    let samples = ident_report["samples"].as_u64().unwrap();
    assert!(
        (4900..=5000).contains(&samples),
        "samples {samples}: a pair across the restart would make 5001"
    );
    // The second run tracks from its start with the model the controller
    // kept: no new excitation.
    let rows_a = twin_csv(&log_a);
    let rows_b = twin_csv(&log_b);
    assert_eq!(rows_b.len(), 2500);
    assert_eq!(
        (rows_a.last().unwrap().k + 1, rows_b[0].k),
        (2500, 2501),
        "the second run continues the first's steps"
    );
    let first_b_cmd = rows_b
        .iter()
        .position(|r| !r.failsafe)
        .expect("commands in run b");
    assert!(first_b_cmd <= 2, "second run started on the failsafe");
    let tb = speeds(&rows_b);
    let rmse = settled_after(&paper_reference(), &tb, rows_b[0].t);
    assert!(
        rmse <= 0.02,
        "tracking in the second run: rmse_settled {rmse}"
    );
    assert_eq!(
        (
            ctl_report["qp_clamped"].as_u64(),
            ctl_report["fallbacks"].as_u64()
        ),
        (Some(0), Some(0))
    );
    eprintln!(
        "twin restart: runs {}, controller restarts_seen {}, samples {samples}, second run rmse_settled {rmse:.4}",
        ident_report["per_vehicle"][0]["runs_seen"], ctl_report["restarts_seen"]
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Relay modes.
const PASS: u8 = 0;
const STALL: u8 = 1;
const CUT: u8 = 2;

/// A TCP relay from 127.0.0.1:`from` to 127.0.0.1:`to` that passes bytes,
/// holds them (STALL: nothing moves, as on a congested or blocked link) or
/// cuts every connection and refuses new ones (CUT: what was in flight is
/// lost).
fn relay(from: u16, to: u16, mode: Arc<AtomicU8>) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let listener = tokio::net::TcpListener::bind(("127.0.0.1", from))
            .await
            .expect("relay bind");
        loop {
            let Ok((down, _)) = listener.accept().await else {
                return;
            };
            if mode.load(Ordering::SeqCst) == CUT {
                drop(down);
                continue;
            }
            let Ok(up) = tokio::net::TcpStream::connect(("127.0.0.1", to)).await else {
                continue;
            };
            let _ = down.set_nodelay(true);
            let _ = up.set_nodelay(true);
            let (dr, dw) = down.into_split();
            let (ur, uw) = up.into_split();
            for (mut r, mut w) in [
                (
                    Box::new(dr) as Box<dyn tokio::io::AsyncRead + Unpin + Send>,
                    Box::new(uw) as Box<dyn tokio::io::AsyncWrite + Unpin + Send>,
                ),
                (Box::new(ur), Box::new(dw)),
            ] {
                let mode = mode.clone();
                tokio::spawn(async move {
                    let mut buf = vec![0u8; 64 * 1024];
                    loop {
                        let n = tokio::select! {
                            r = r.read(&mut buf) => match r {
                                Ok(0) | Err(_) => return,
                                Ok(n) => n,
                            },
                            _ = async {
                                while mode.load(Ordering::SeqCst) != CUT {
                                    tokio::time::sleep(Duration::from_millis(2)).await;
                                }
                            } => return,
                        };
                        loop {
                            match mode.load(Ordering::SeqCst) {
                                PASS => break,
                                CUT => return,
                                _ => tokio::time::sleep(Duration::from_millis(2)).await,
                            }
                        }
                        if w.write_all(&buf[..n]).await.is_err() {
                            return;
                        }
                    }
                });
            }
        }
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalling_and_cut_link_fires_the_failsafe_and_the_loop_recovers() {
    let _serial = SERIAL.lock().await;
    let (twin_port, relay_port) = (free_port(), free_port());
    let mode = Arc::new(AtomicU8::new(PASS));
    let relay_task = relay(relay_port, twin_port, mode.clone());
    let twin_s = listener(twin_port).await;
    let ident_s = connector(twin_port).await;
    // The controller reaches the twin only through the relay.
    let ctl_s = connector(relay_port).await;
    let (stop_ident, ident) = start_identifier(&ident_s);
    let (stop_ctl, ctl) = start_controller(&ctl_s);
    let mut twin = TwinSettings::new(PlantConfig::preset(Preset::Paper), "auv1");
    twin.steps = Some(9000);
    twin.command_timeout = Duration::from_millis(20);
    let twin_task = tokio::spawn({
        let s = twin_s.clone();
        async move { auvtwin_services::twin::run(twin, &s, std::future::pending()).await }
    });
    let k = Arc::new(AtomicU64::new(0));
    let watch = watch_k(&ident_s, k.clone()).await;
    let now = || k.load(Ordering::SeqCst);
    // Tracking by step 3000; then hold the link for 400 ms, pass again;
    // then cut it for 1.5 s (every byte in flight lost) and restore it.
    let mut windows = Vec::new();
    wait_until(60.0, "step 3000", || now() >= 3000).await;
    for (what, hold) in [(STALL, 400u64), (CUT, 1500)] {
        let k0 = now();
        mode.store(what, Ordering::SeqCst);
        tokio::time::sleep(Duration::from_millis(hold)).await;
        mode.store(PASS, Ordering::SeqCst);
        let k1 = now();
        windows.push((what, k0, k1));
        // Let the loop recover for 1500 steps before the next fault.
        wait_until(60.0, "recovery", || now() >= k1 + 1500).await;
    }
    let t0 = Instant::now();
    let tr = within(120.0, "twin run", twin_task).await.unwrap().unwrap();
    let tail_wall = t0.elapsed();
    stop_ctl.fire();
    let rc = within(5.0, "controller stop", ctl).await.unwrap().unwrap();
    stop_ident.fire();
    within(5.0, "identifier stop", ident)
        .await
        .unwrap()
        .unwrap();
    relay_task.abort();
    drop(watch);
    for s in [twin_s, ident_s, ctl_s] {
        within(5.0, "close", async { s.close().await })
            .await
            .unwrap();
    }

    // No stall: every step ran; the fault windows fired the failsafe, each
    // failsafe step within the limits and never speeding the propeller up.
    assert_eq!(tr.steps_per_vehicle, 9000);
    let limits = auvtwin_domain::Limits::PAPER;
    for &(what, k0, k1) in &windows {
        let span = &tr.log()[k0 as usize..(k1 as usize).min(tr.log().len())];
        let fs = span.iter().filter(|r| r.failsafe).count();
        assert!(
            fs >= 5,
            "fault {what} over steps {k0}..{k1}: only {fs} failsafe steps"
        );
    }
    for w in tr.log().windows(2) {
        assert!(
            limits.admits(w[1].s, w[0].s),
            "step {} -> {} breaks the limits",
            w[0].s,
            w[1].s
        );
        if w[1].failsafe {
            assert!(w[1].s.abs() <= w[0].s.abs() + 1e-12);
        }
    }
    // The loop recovered after each fault: the last 15 s track.
    let tail: Vec<(f64, f64)> = tr
        .log()
        .iter()
        .filter(|r| r.t >= 75.0)
        .map(|r| (r.t, r.v))
        .collect();
    let rmse = settled_after(&paper_reference(), &tail, 75.0);
    assert!(
        rmse <= 0.02,
        "tracking after the faults: rmse_settled {rmse}"
    );
    assert_eq!((rc.totals.qp_clamped, rc.totals.fallbacks), (0, 0));
    // The stall held the controller's answers for ~20 failsafe steps; once
    // released they arrived for old steps: counted stale, and none of them
    // was applied — every step that did not run on the failsafe took a
    // command answering its own step, so applied + stale fit in what the
    // controller sent.
    assert!(
        tr.totals.stale_commands >= 5,
        "the stall released only {} stale commands",
        tr.totals.stale_commands
    );
    let applied = tr.steps_per_vehicle - tr.totals.failsafe_steps;
    assert!(
        applied + tr.totals.stale_commands <= rc.totals.commands,
        "applied {applied} + stale {} > sent {}",
        tr.totals.stale_commands,
        rc.totals.commands
    );
    eprintln!(
        "faults {windows:?}: failsafe steps {}, late {}, stale {}, tail {:?}",
        tr.totals.failsafe_steps, tr.totals.late_commands, tr.totals.stale_commands, tail_wall
    );
}

#[test]
fn a_killed_controller_process_fires_the_failsafe_and_a_new_one_takes_over() {
    let _serial = SERIAL.blocking_lock();
    let port = free_port();
    let ep = endpoint(port);
    let dir = std::env::temp_dir().join(format!("auvtwin-ctl-kill-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("twin.csv");
    let common = ["--no-multicast-scouting", "--mode", "peer"];
    // 5x real time; the failsafe after 100 ms (50 steps) without a command.
    let mut twin = spawn(
        &[
            &[
                "twin",
                "-l",
                &ep,
                "--clock",
                "realtime",
                "--speedup",
                "5",
                "--steps",
                "6000",
                "--timeout-ms",
                "100",
                "--log-out",
                log.to_str().unwrap(),
            ][..],
            &common[..],
        ]
        .concat(),
    );
    wait_for_port(port);
    let mut ident = spawn(&[&["identifier", "-e", &ep][..], &common[..]].concat());
    let controller = || spawn(&[&["controller", "-e", &ep, "--json"][..], &common[..]].concat());
    let mut ctl_a = controller();
    // Tracking by t = 25 s (step 2500), then SIGKILL: no last command, no
    // clean undeclaration.
    wait_state(port, "auv1", 2500);
    ctl_a.kill().unwrap();
    ctl_a.wait().unwrap();
    std::thread::sleep(Duration::from_millis(1_500));
    let mut ctl_b = controller();
    assert_eq!(wait_exit(&mut twin, 60.0), Some(0), "twin exit status");
    assert_eq!(interrupt(&mut ctl_b).0, Some(0));
    let report_b = json_of(ctl_b);
    assert_eq!(interrupt(&mut ident).0, Some(0));

    let rows = twin_csv(&log);
    assert_eq!(rows.len(), 6000);
    let limits = auvtwin_domain::Limits::PAPER;
    // The kill's failsafe run: the longest after t = 20 s (a host stall
    // can make an isolated failsafe step elsewhere).
    let mut first_fs = None;
    let (mut i, mut best) = (0, 0);
    while i < rows.len() {
        if rows[i].t > 20.0 && rows[i].failsafe {
            let n = rows[i..].iter().take_while(|r| r.failsafe).count();
            if n > best {
                (first_fs, best) = (Some(i), n);
            }
            i += n;
        } else {
            i += 1;
        }
    }
    let first_fs = first_fs.expect("failsafe steps after the kill");
    let run: Vec<_> = rows[first_fs..].iter().take_while(|r| r.failsafe).collect();
    assert!(run.len() >= 100, "failsafe run of {} steps", run.len());
    let mut prev = rows[first_fs - 1].s;
    for r in &run {
        assert!(limits.admits(r.s, prev), "failsafe {prev} -> {}", r.s);
        assert!(r.s.abs() <= prev.abs() + 1e-12);
        prev = r.s;
    }
    assert_eq!(prev, 0.0, "the failsafe ramp did not reach s = 0");
    // The new controller got the model by query and tracks. It asks three
    // times over 0.5 s at start, then every second: at most one second (500
    // steps at 5x) of excitation even when discovery is slow.
    let excited = report_b["excite_steps"].as_u64().unwrap();
    assert!(
        excited <= 550,
        "the new controller excited {excited} steps: {report_b}"
    );
    assert_eq!(
        (
            report_b["qp_clamped"].as_u64(),
            report_b["fallbacks"].as_u64()
        ),
        (Some(0), Some(0))
    );
    let tail: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r.t >= 50.0)
        .map(|r| (r.t, r.v))
        .collect();
    let rmse = settled_after(&paper_reference(), &tail, 50.0);
    assert!(
        rmse <= 0.02,
        "tracking after the new controller: rmse_settled {rmse}"
    );
    eprintln!(
        "controller killed: {} failsafe steps from t = {:.2} s, ramp to 0; new controller excited {excited} steps, rmse_settled {rmse:.4}",
        run.len(),
        rows[first_fs].t
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `head` followed by the flags of a loopback peer without scouting.
fn peer_args(head: &[&str]) -> Vec<String> {
    head.iter()
        .chain(["--no-multicast-scouting", "--mode", "peer"].iter())
        .map(|s| s.to_string())
        .collect()
}

/// Spawns the binary with `args` and, if given, one environment variable
/// (a fault-injection point).
fn spawn_env(args: &[String], var: Option<(&str, &str)>) -> super::support::Proc {
    let mut c = Command::new(binary());
    c.args(args)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit());
    if let Some((k, v)) = var {
        c.env(k, v);
    }
    c.spawn()
        .map(super::support::Proc::new)
        .expect("spawn auvtwin")
}

/// Polls `cond` every 20 ms for up to `secs` (a blocking wait for process tests).

#[test]
fn an_identifier_killed_inside_a_history_write_leaves_nothing_half_read() {
    let _serial = SERIAL.blocking_lock();
    let port = free_port();
    let ep = endpoint(port);
    let dir = std::env::temp_dir().join(format!("auvtwin-kill-write-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let history = dir.join("models");
    let veh_dir = history.join("auv1");
    let identifier = |pause_ms: Option<&str>| {
        let args = peer_args(&[
            "identifier",
            "-e",
            &ep,
            "--history",
            history.to_str().unwrap(),
            "--first-fit",
            "300",
            "--json",
        ]);
        spawn_env(
            &args,
            pause_ms.map(|ms| (auvtwin_identifier::WRITE_PAUSE, ms)),
        )
    };
    let twin_args = peer_args(&["twin", "-l", &ep, "--steps", "200000"]);
    let mut twin = spawn_env(&twin_args, None);
    wait_for_port(port);
    let ctl_args = peer_args(&["controller", "-e", &ep]);
    let mut ctl = spawn_env(&ctl_args, None);
    // The first identifier writes its first model with a 60 s pause halfway.
    let mut a = identifier(Some("60000"));
    let tmp = veh_dir.join("model-0000000001.json.tmp");
    let done = veh_dir.join("model-0000000001.json");
    poll_until(60.0, "the first history write", || {
        std::fs::metadata(&tmp).is_ok_and(|m| m.len() > 0)
    });
    a.kill().unwrap();
    a.wait().unwrap();
    // Killed inside the write: the temporary file is cut short and nothing
    // else is on disk.
    let cut = std::fs::read(&tmp).unwrap();
    assert!(
        decode::<ModelMsg>(&cut).is_err(),
        "the temporary file should be cut short"
    );
    assert!(!done.exists(), "a model file appeared from a killed write");

    // A new identifier on the same history reads nothing of it, starts
    // afresh, and writes version 1 whole.
    let mut b = identifier(None);
    poll_until(60.0, "the restarted identifier's first model", || {
        done.exists()
    });
    assert_eq!(interrupt(&mut b).0, Some(0));
    assert_eq!(interrupt(&mut ctl).0, Some(0));
    assert_eq!(interrupt(&mut twin).0, Some(0));
    let report = json_of(b);
    let r = &report["per_vehicle"][0];
    assert_eq!(r["history_models"].as_u64(), Some(0), "{report}");
    assert!(r["resumed_from"].is_null(), "{report}");
    assert_eq!(r["published"][0]["version"].as_u64(), Some(1), "{report}");
    let m = decode::<ModelMsg>(&std::fs::read(&done).unwrap()).expect("a whole model on disk");
    assert_eq!(m.model.version, 1);
    assert!(
        !tmp.exists(),
        "the temporary file was replaced by the rename"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_slow_model_build_never_holds_up_the_commands() {
    let _serial = SERIAL.blocking_lock();
    let port = free_port();
    let ep = endpoint(port);
    // Lockstep with the default 500 ms command timeout; the controller takes
    // 3 s to build the MPC of the model it receives (at step ~600, long
    // before the run's end). If that build held what the state path needs,
    // the twin would time out and fall to the failsafe.
    let twin_args = peer_args(&["twin", "-l", &ep, "--steps", "50000", "--json"]);
    let mut twin = spawn_env(&twin_args, None);
    wait_for_port(port);
    // One model only (no refits): one slow build.
    let ident_args = peer_args(&[
        "identifier",
        "-e",
        &ep,
        "--first-fit",
        "300",
        "--refit-every",
        "1000000",
    ]);
    let mut ident = spawn_env(&ident_args, None);
    let ctl_args = peer_args(&["controller", "-e", &ep, "--json"]);
    let mut ctl = spawn_env(
        &ctl_args,
        Some((auvtwin_services::controller::MODEL_BUILD_PAUSE, "3000")),
    );
    assert_eq!(wait_exit(&mut twin, 120.0), Some(0), "twin exit status");
    let twin_report = json_of(twin);
    assert_eq!(interrupt(&mut ctl).0, Some(0));
    assert_eq!(interrupt(&mut ident).0, Some(0));
    let ctl_report = json_of(ctl);
    assert_eq!(
        (
            twin_report["failsafe_steps"].as_u64(),
            twin_report["late_commands"].as_u64()
        ),
        (Some(0), Some(0)),
        "the state path waited for a model build: {twin_report}"
    );
    // The builds did happen, slowly, and the models were taken.
    let swaps = ctl_report["per_vehicle"][0]["model_swaps"]
        .as_array()
        .unwrap();
    assert!(!swaps.is_empty(), "{ctl_report}");
}
