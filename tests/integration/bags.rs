//! `fit --mcap`: ROS 2 bags written by rosbags and by Python's mcap writer
//! (tests/python/bags.py), fitted by the binary, and every error it names.

use std::path::{Path, PathBuf};
use std::process::Command;

use super::support::{binary, cli_json, scratch, skipped};

const BAGS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/bags.py");

/// Runs tests/python/bags.py; false (after a skip notice) where Python's
/// rosbags or mcap are missing, which CI does not allow.
fn python(args: &[&str]) -> bool {
    let out = Command::new("python3").arg(BAGS).args(args).output();
    match out {
        Ok(out) if out.status.success() => true,
        Ok(out) => {
            let err = String::from_utf8_lossy(&out.stderr);
            if err.contains("ModuleNotFoundError") {
                skipped(
                    "the ROS 2 bag tests",
                    &format!("{err} (.ci/run installs rosbags and mcap with pip)"),
                );
                return false;
            }
            panic!("bags.py {args:?}: {err}");
        }
        Err(e) => {
            skipped("the ROS 2 bag tests", &format!("python3: {e}"));
            false
        }
    }
}

/// The stderr of a run that must fail.
fn fails(args: &[&str]) -> String {
    let out = Command::new(binary())
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run auvtwin");
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success(), "auvtwin {args:?} succeeded: {err}");
    err
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `fit --preset lrauv --seed 3 --json --mcap BAG` of the test bag's
/// speed and command (a tenth of the unit), plus `extra`.
fn fit_bag(bag: &Path, extra: &[&str]) -> serde_json::Value {
    fit_bag_speed(bag, "/odom:twist.twist.linear.x", extra)
}

/// [`fit_bag`] of another speed topic and field.
fn fit_bag_speed(bag: &Path, speed: &str, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "fit",
        "--preset",
        "lrauv",
        "--seed",
        "3",
        "--json",
        "--mcap",
        s(bag),
        "--speed",
        speed,
        "--input",
        "/cmd:data",
        "--input-scale",
        "10",
    ];
    args.extend_from_slice(extra);
    cli_json(&args)
}

/// `fit --data-out`: episodes of the lrauv plant as a CSV in `dir`, and
/// the fit's report.
fn lrauv_csv(
    dir: &Path,
    trajectories: &str,
    steps: &str,
    seed: &str,
) -> (PathBuf, serde_json::Value) {
    let csv = dir.join("lrauv.csv");
    let report = cli_json(&[
        "fit",
        "--preset",
        "lrauv",
        "--trajectories",
        trajectories,
        "--steps",
        steps,
        "--seed",
        seed,
        "--data-out",
        s(&csv),
        "--json",
    ]);
    (csv, report)
}

#[test]
fn a_ros2_bag_fits_as_well_as_the_uniformly_sampled_data() {
    let _serial = super::support::SERIAL.blocking_lock();
    let dir = scratch("bags-fit");
    // The project's own uniformly sampled data from the lrauv plant.
    let (csv, gen) = lrauv_csv(&dir, "60", "100", "3");
    assert_eq!(gen["episodes"], 60);
    let bag = dir.join("bag");
    if !python(&["bag", s(&csv), s(&bag), "7"]) {
        return;
    }
    let uniform = cli_json(&[
        "fit",
        "--preset",
        "lrauv",
        "--csv",
        s(&csv),
        "--seed",
        "3",
        "--json",
    ]);
    let fitted = fit_bag(&bag, &[]);
    let base = uniform["holdout_rel_rmse"].as_f64().unwrap();
    let got = fitted["holdout_rel_rmse"].as_f64().unwrap();
    eprintln!("held-out rel. RMSE: bag {got:.5}, uniform CSV {base:.5}");
    assert!(got <= 1.5 * base, "bag {got} vs uniform {base}");
    // The grid is the speed topic's period (median, refined); one episode per run of
    // the CSV (2 s gaps between them), the last 20 % held out.
    let dt = fitted["dt"].as_f64().unwrap();
    assert!((dt - 0.1).abs() < 1e-3, "dt {dt}");
    assert_eq!(fitted["episodes"], 48, "{fitted}");
    assert_eq!(fitted["holdout_episodes"], 12);
    assert_eq!(fitted["gaps"], 59);
    assert_eq!(
        fitted["topics"],
        serde_json::json!(["/odom:twist.twist.linear.x", "/cmd:data"])
    );
    let samples = fitted["samples"].as_u64().unwrap();
    assert!((48 * 95..=48 * 99).contains(&samples), "samples {samples}");

    // A single .mcap file of the folder reads the same; log time instead of
    // header.stamp shifts the speed by the logging delay: another fit.
    let file = bag.join("bag.mcap");
    let one = fit_bag(&file, &[]);
    assert_eq!(one["holdout_rel_rmse"], fitted["holdout_rel_rmse"]);
    let log = fit_bag(&file, &["--time", "log"]);
    assert_ne!(log["holdout_rel_rmse"], fitted["holdout_rel_rmse"]);

    // The model it writes is a model file every --model reads.
    let model = dir.join("bag-model.json");
    let _ = fit_bag(&bag, &["--model-out", s(&model)]);
    assert!(auvtwin_wire::read_model_file(&model).is_ok());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bag_errors_name_the_file_the_topic_and_the_field() {
    let _serial = super::support::SERIAL.blocking_lock();
    let dir = scratch("bags-errors");
    let (csv, _) = lrauv_csv(&dir, "3", "50", "1");
    let bag = dir.join("bag");
    let bad = dir.join("bad.mcap");
    if !python(&["bag", s(&csv), s(&bag), "1"]) || !python(&["bad", s(&bad)]) {
        return;
    }
    let fit = |b: &Path, speed: &str, input: &str| {
        fails(&["fit", "--mcap", s(b), "--speed", speed, "--input", input])
    };
    let e = fit(&bag, "/speed:data", "/cmd:data");
    assert!(e.contains("topic /speed is not in the bag"), "{e}");
    assert!(e.contains("/odom (nav_msgs/msg/Odometry)"), "{e}");
    assert!(e.contains("/diagnostics (std_msgs/msg/String)"), "{e}");

    let e = fit(&bag, "/odom:twist.twist.linar.x", "/cmd:data");
    assert!(
        e.contains("/odom") && e.contains("twist.twist.linar.x"),
        "{e}"
    );
    assert!(
        e.contains("no field `linar` (its fields: linear, angular)"),
        "{e}"
    );

    let e = fit(&bag, "/odom:child_frame_id", "/cmd:data");
    assert!(
        e.contains("`child_frame_id` is string, not a number"),
        "{e}"
    );
    let e = fit(&bag, "/depth:vector", "/cmd:data");
    assert!(e.contains("not a number"), "{e}");

    let e = fit(&bad, "/json:v", "/short:data");
    assert!(
        e.contains("topic /json has message encoding `json`; only `cdr`"),
        "{e}"
    );

    let e = fit(&bad, "/broken:data", "/short:data");
    assert!(e.contains("bad.mcap: topic /broken, message 1"), "{e}");
    assert!(e.contains("CDR does not decode"), "{e}");

    let e = fit(&bad, "/short:data", "/short:data");
    assert!(e.contains("/short:data (3 samples)"), "{e}");
    assert!(e.contains("samples"), "{e}");

    let e = fit(&bag, "odom", "/cmd:data");
    assert!(e.contains("`odom`: expected TOPIC:FIELD"), "{e}");
    let e = fails(&[
        "fit",
        "--mcap",
        s(&bag),
        "--speed",
        "/odom:twist.twist.linear.x",
    ]);
    assert!(e.contains("--input"), "{e}");
    let missing = dir.join("nothing.mcap");
    let e = fit(&missing, "/odom:twist.twist.linear.x", "/cmd:data");
    assert!(e.contains("nothing.mcap"), "{e}");
    std::fs::write(dir.join("junk.mcap"), b"not an mcap file at all").unwrap();
    let e = fit(
        &dir.join("junk.mcap"),
        "/odom:twist.twist.linear.x",
        "/cmd:data",
    );
    assert!(e.contains("junk.mcap: not a readable MCAP file"), "{e}");
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = fit(&empty, "/odom:twist.twist.linear.x", "/cmd:data");
    assert!(
        e.contains("neither metadata.yaml nor .mcap or .db3 files"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The model matrices of a model file, flattened.
fn matrices(path: &Path) -> Vec<f64> {
    let m = auvtwin_wire::read_model_file(path).unwrap();
    let mut out: Vec<f64> = m.a.iter().copied().collect();
    out.extend(m.b.iter().copied());
    out.extend(m.c.iter().copied());
    out
}

#[test]
fn sqlite3_and_humble_bags_fit_the_same_model_as_mcap() {
    let _serial = super::support::SERIAL.blocking_lock();
    let dir = scratch("bags-storage");
    let (csv, _) = lrauv_csv(&dir, "20", "100", "5");
    let (mcap, sqlite, humble) = (dir.join("mcap"), dir.join("sqlite3"), dir.join("humble"));
    if !python(&["bag", s(&csv), s(&mcap), "4", "mcap"])
        || !python(&["bag", s(&csv), s(&sqlite), "4", "sqlite3"])
        || !python(&["bag", s(&csv), s(&humble), "4", "sqlite3", "5"])
    {
        return;
    }
    // The same messages in three storages: the same model, bit for bit up
    // to 1e-12.
    let fit_to = |bag: &Path, name: &str, speed: &str, extra: &[&str]| {
        let out = dir.join(name);
        let mut args = vec!["--model-out", s(&out)];
        args.extend_from_slice(extra);
        let report = fit_bag_speed(bag, speed, &args);
        (report, matrices(&out))
    };
    const ODOM: &str = "/odom:twist.twist.linear.x";
    let (rm, m) = fit_to(&mcap, "m.json", ODOM, &[]);
    let (rs, q) = fit_to(&sqlite, "s.json", ODOM, &[]);
    let (rh, h) = fit_to(&humble, "h.json", ODOM, &[]);
    assert_eq!(rm["samples"], rs["samples"]);
    assert_eq!(rm["samples"], rh["samples"]);
    for (name, other) in [("sqlite3", &q), ("humble", &h)] {
        assert_eq!(m.len(), other.len());
        let worst = m
            .iter()
            .zip(other.iter())
            .map(|(a, b)| (a - b).abs() / a.abs().max(1.0))
            .fold(0.0, f64::max);
        assert!(worst <= 1e-12, "{name}: {worst}");
    }
    // A type the bag carries no definition of and auvtwin does not know:
    // named, with the option that gives it.
    let e = fails(&[
        "fit",
        "--bag",
        s(&humble),
        "--speed",
        "/surge:speed",
        "--input",
        "/cmd:data",
    ]);
    assert!(
        e.contains("topic /surge has type auv_interfaces/msg/Surge"),
        "{e}"
    );
    assert!(e.contains("--msgdef auv_interfaces/msg/Surge=FILE"), "{e}");
    // Given with --msgdef, the same speed at the same stamps: the same model.
    let def = dir.join("Surge.msg");
    assert!(python(&["surge-msg", s(&def)]));
    let msgdef = format!("auv_interfaces/msg/Surge={}", s(&def));
    let (_, g) = fit_to(&humble, "g.json", "/surge:speed", &["--msgdef", &msgdef]);
    assert_eq!(g, h);
    // The MCAP bag carries the definition itself: no --msgdef needed.
    let (_, gm) = fit_to(&mcap, "gm.json", "/surge:speed", &[]);
    assert_eq!(gm, m);
    let _ = std::fs::remove_dir_all(&dir);
}
