//! `record`, `demo --mcap` and `replay`: recordings read back by Foxglove's
//! Python mcap reader (tests/python/check_mcap.py), a recorder killed with
//! SIGKILL, and an identifier fed by a replay reproducing the live models.

use std::path::Path;

use super::support::*;

const CHECK: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/check_mcap.py");

/// check_mcap.py's report; None (after a skip notice) without Python's mcap.
fn check_mcap(file: &Path, stream: bool) -> Option<serde_json::Value> {
    let mut cmd = Command::new("python3");
    cmd.arg(CHECK);
    if stream {
        cmd.arg("--stream");
    }
    let out = match cmd.arg(file).output() {
        Ok(out) => out,
        Err(e) => {
            skipped("the MCAP reader checks", &format!("python3: {e}"));
            return None;
        }
    };
    let err = String::from_utf8_lossy(&out.stderr);
    if err.contains("ModuleNotFoundError") {
        skipped(
            "the MCAP reader checks",
            &format!("{err} (.ci/run installs mcap with pip)"),
        );
        return None;
    }
    assert!(out.status.success(), "check_mcap.py: {err}");
    Some(serde_json::from_slice(&out.stdout).unwrap())
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn count(doc: &serde_json::Value, key: &str) -> u64 {
    doc["counts"][key].as_u64().unwrap_or(0)
}

#[test]
fn a_demo_recording_holds_every_published_message_valid_against_its_schema() {
    let _serial = SERIAL.blocking_lock();
    let dir = scratch("mission-demo");
    let file = dir.join("demo.mcap");
    let report = cli_json(&[
        "demo",
        "--scenario",
        "drift",
        "--duration",
        "20",
        "--no-rrd",
        "--mcap",
        s(&file),
        "--json",
    ]);
    let Some(doc) = check_mcap(&file, false) else {
        return;
    };
    assert_eq!(doc["invalid"], 0, "{doc}");
    let steps = report["steps"].as_u64().unwrap();
    // The twin's states k = 0..=steps, one command for each, every model.
    assert_eq!(count(&doc, "auv/auv1/state"), steps + 1, "{doc}");
    assert_eq!(count(&doc, "auv/auv1/rpm"), steps + 1, "{doc}");
    let models = report["model_versions"].as_u64().unwrap();
    assert!(models >= 1, "{report}");
    assert_eq!(count(&doc, "auv/auv1/model"), models, "{doc}");
    let total: u64 = doc["counts"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(Some(total), report["mcap_messages"].as_u64());
    for kind in ["state", "rpm", "model"] {
        let sc = &doc["schemas"][format!("auv/auv1/{kind}")];
        assert_eq!(sc["name"], format!("auvtwin/{kind}"), "{doc}");
        assert_eq!(sc["encoding"], "jsonschema");
        assert_eq!(sc["message_encoding"], "json");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_recorder_killed_with_sigkill_leaves_a_readable_file() {
    let _serial = SERIAL.blocking_lock();
    let dir = scratch("mission-kill");
    let file = dir.join("cut.mcap");
    let port = free_port();
    let ep = endpoint(port);
    let mut twin = spawn(&[
        "twin",
        "-l",
        &ep,
        "--clock",
        "realtime",
        "--no-multicast-scouting",
        "--steps",
        "100000",
    ]);
    wait_for_port(port);
    let mut ctl = spawn(&["controller", "-e", &ep, "--no-multicast-scouting"]);
    let mut rec = spawn(&[
        "record",
        "--mcap",
        s(&file),
        "-e",
        &ep,
        "--no-multicast-scouting",
        "--vehicles",
        "auv1",
    ]);
    // A second recorder, stopped with SIGINT: a complete file.
    let whole = dir.join("whole.mcap");
    let mut rec2 = spawn(&[
        "record",
        "--mcap",
        s(&whole),
        "-e",
        &ep,
        "--no-multicast-scouting",
        "--json",
    ]);
    wait_state(port, "auv1", 50);
    // Two seconds of a 100 Hz loop: at least one chunk is on disk.
    let mut seen = 0;
    poll_until(20.0, "states in the recording", || {
        seen = check_mcap(&file, true).map_or(u64::MAX, |d| count(&d, "auv/auv1/state"));
        seen >= 100
    });
    if seen == u64::MAX {
        for c in [&mut rec, &mut rec2, &mut ctl, &mut twin] {
            let _ = c.kill();
        }
        return;
    }
    rec.kill().unwrap();
    rec.wait().unwrap();
    let doc = check_mcap(&file, true).unwrap();
    assert_eq!(doc["invalid"], 0, "{doc}");
    let states = count(&doc, "auv/auv1/state");
    assert!(
        states >= seen,
        "{states} states after the kill, {seen} before"
    );
    // Our own reader replays it, and says it was cut short.
    let out = cli_json(&[
        "replay",
        s(&file),
        "--as-fast-as-possible",
        "--json",
        "--only",
        "status",
    ]);
    assert_eq!(out["cut_short"], true, "{out}");
    let (code, _) = interrupt(&mut rec2);
    assert_eq!(code, Some(0));
    let summary = json_of(rec2);
    let doc = check_mcap(&whole, false).unwrap();
    assert_eq!(doc["invalid"], 0, "{doc}");
    assert_eq!(doc["counts"], summary["per_key"], "{doc} vs {summary}");
    assert!(count(&doc, "auv/auv1/state") >= states, "{doc}");
    let out = cli_json(&[
        "replay",
        s(&whole),
        "--as-fast-as-possible",
        "--json",
        "--only",
        "status",
    ]);
    assert_eq!(out["cut_short"], false, "{out}");
    for c in [&mut ctl, &mut twin] {
        let _ = interrupt(c);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_identifier_fed_by_a_replay_reproduces_the_live_model_versions_and_alarms() {
    let _serial = SERIAL.blocking_lock();
    let dir = scratch("mission-replay");
    let file = dir.join("drift.mcap");
    let report = cli_json(&[
        "demo",
        "--scenario",
        "drift",
        "--no-rrd",
        "--mcap",
        s(&file),
        "--json",
    ]);
    let live_n = report["model_versions"].as_u64().unwrap() as usize;
    assert!(live_n >= 2, "the drift demo refits: {report}");
    // The live models, from the recording.
    let (recorded, cut_short) = auvtwin_bag::read_recording(&file).unwrap();
    assert!(!cut_short);
    let live: Vec<auvtwin_koopman::KoopmanModel> = recorded
        .iter()
        .filter(|m| m.key == "auv/auv1/model")
        .map(|m| auvtwin_wire::parse_model(&m.data).unwrap())
        .collect();
    assert_eq!(live.len(), live_n);

    let port = free_port();
    let ep = endpoint(port);
    let history = dir.join("history");
    let mut ident = spawn(&[
        "identifier",
        "--vehicle",
        "auv1",
        "--scenario",
        "drift",
        "--history",
        s(&history),
        "-l",
        &ep,
        "--no-multicast-scouting",
        "--json",
    ]);
    wait_for_port(port);
    let out = cli_json(&[
        "replay",
        s(&file),
        "--only",
        "state",
        "--as-fast-as-possible",
        "--wait-for",
        "identifier",
        "-e",
        &ep,
        "--no-multicast-scouting",
        "--json",
    ]);
    assert_eq!(
        out["messages"],
        report["steps"].as_u64().unwrap() + 1,
        "{out}"
    );
    let models = |dir: &Path| -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
            .map(|r| r.filter_map(|e| e.ok().map(|e| e.path())).collect())
            .unwrap_or_default();
        v.sort();
        v
    };
    let vdir = history.join("auv1");
    poll_until(30.0, "the replayed identifier's models", || {
        models(&vdir).len() >= live_n
    });
    let (code, _) = interrupt(&mut ident);
    assert_eq!(code, Some(0));
    // The same drift alarms, at the same steps with the same change points.
    let replayed_report = json_of(ident);
    let live_alarms = &report["per_vehicle"][0]["alarms"];
    assert!(
        !live_alarms.as_array().unwrap().is_empty(),
        "the drift demo alarms: {report}"
    );
    assert_eq!(
        &replayed_report["per_vehicle"][0]["alarms"], live_alarms,
        "{replayed_report}"
    );
    let replayed: Vec<_> = models(&vdir)
        .iter()
        .map(|p| auvtwin_wire::read_model_file(p).unwrap())
        .collect();
    assert_eq!(replayed.len(), live_n, "as many models as live");
    for (a, b) in live.iter().zip(&replayed) {
        assert_eq!(a.version, b.version);
        assert_eq!(a.provenance.samples, b.provenance.samples, "v{}", a.version);
        assert_eq!(
            a.provenance.last_step, b.provenance.last_step,
            "v{}",
            a.version
        );
        assert_eq!(a.a, b.a, "v{}: A", a.version);
        assert_eq!(a.b, b.b, "v{}: B", a.version);
        assert_eq!(a.c, b.c, "v{}: C", a.version);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
