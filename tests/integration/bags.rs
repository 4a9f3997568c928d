//! `fit --mcap`: ROS 2 bags written by rosbags and by Python's mcap writer
//! (tests/python/bags.py), fitted by the binary, and every error it names.

use std::path::Path;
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
        "/odom:twist.twist.linear.x",
        "--input",
        "/cmd:data",
        "--input-scale",
        "10",
    ];
    args.extend_from_slice(extra);
    cli_json(&args)
}

#[test]
fn a_ros2_bag_fits_as_well_as_the_uniformly_sampled_data() {
    let _serial = super::support::SERIAL.blocking_lock();
    let dir = scratch("bags-fit");
    let csv = dir.join("lrauv.csv");
    // The project's own uniformly sampled data from the lrauv plant.
    let gen = cli_json(&[
        "fit",
        "--preset",
        "lrauv",
        "--trajectories",
        "60",
        "--steps",
        "100",
        "--seed",
        "3",
        "--data-out",
        s(&csv),
        "--json",
    ]);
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
    let csv = dir.join("lrauv.csv");
    cli_json(&[
        "fit",
        "--preset",
        "lrauv",
        "--trajectories",
        "3",
        "--steps",
        "50",
        "--data-out",
        s(&csv),
        "--json",
    ]);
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
        e.contains("topic /json has schema encoding `jsonschema`"),
        "{e}"
    );
    assert!(e.contains("only `ros2msg`"), "{e}");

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
    assert!(e.contains("neither metadata.yaml nor .mcap files"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}
