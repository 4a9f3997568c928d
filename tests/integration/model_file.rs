//! One model file: what `fit --model-out` writes, an identifier's history file, a
//! model payload off the wire and a bare model are all taken by `--model`;
//! the Python reader in examples/python reproduces the Rust prediction.

use std::process::Command;

use auvtwin_koopman::{predict, InputMap, KoopmanModel};
use auvtwin_sim::identify::{self, FitOptions, NoProgress};
use auvtwin_twin::{PlantConfig, Preset};

use super::support::{binary, scratch};

/// `sim --model FILE --json` (the paper's run), as JSON; Err(stderr) on failure.
fn sim_with(path: &std::path::Path) -> Result<serde_json::Value, String> {
    let out = Command::new(binary())
        .args(["sim", "--json", "--model"])
        .arg(path)
        .output()
        .unwrap();
    if out.status.success() {
        Ok(serde_json::from_slice(&out.stdout).expect("a JSON report"))
    } else {
        Err(String::from_utf8_lossy(&out.stderr).into_owned())
    }
}

#[test]
fn every_model_flag_takes_each_form_of_model_file() {
    let _serial = super::support::SERIAL.blocking_lock();
    let dir = scratch("model-file-forms");
    let fitted = dir.join("fitted.json");
    super::support::cli_json(&["fit", "--json", "--model-out", fitted.to_str().unwrap()]);
    // fit --model-out writes the wire's envelope.
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&fitted).unwrap()).unwrap();
    assert_eq!(doc["schema"], 1, "{doc}");
    let model: KoopmanModel = serde_json::from_value(doc["model"].clone()).unwrap();
    // The same model as a bare object and as an identifier's history file.
    let bare = dir.join("bare.json");
    std::fs::write(&bare, serde_json::to_vec(&model).unwrap()).unwrap();
    let history = auvtwin_identifier::ModelHistory::open(dir.join("history")).unwrap();
    let recorded = history.record(&model).unwrap();
    let reference = sim_with(&fitted).unwrap();
    for path in [&bare, &recorded] {
        let r = sim_with(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        // The same model: the same closed loop, bit for bit.
        assert_eq!(r["rmse"], reference["rmse"], "{}", path.display());
        assert_eq!(r["model_lifted_dim"], 5);
    }
    // A broken file is refused, naming the file and what is wrong.
    let mut broken = doc.clone();
    broken["model"]["a"][0][0] = serde_json::json!("x");
    let bad = dir.join("bad.json");
    std::fs::write(&bad, serde_json::to_vec(&broken).unwrap()).unwrap();
    let err = sim_with(&bad).unwrap_err();
    assert!(err.contains("bad.json") && err.contains("invalid"), "{err}");
    let mut wrong_schema = doc.clone();
    wrong_schema["schema"] = serde_json::json!(7);
    std::fs::write(&bad, serde_json::to_vec(&wrong_schema).unwrap()).unwrap();
    let err = sim_with(&bad).unwrap_err();
    assert!(err.contains("bad.json") && err.contains('7'), "{err}");
    let err = sim_with(&dir.join("missing.json")).unwrap_err();
    assert!(err.contains("missing.json"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

const VECTORS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/model-vectors.json");

/// The committed test vectors: a paper model of each input map, a speed and
/// a sequence of propeller speeds, and the Rust prediction. Written again
/// with `AUVTWIN_WRITE_VECTORS=1`.
fn vectors() -> serde_json::Value {
    if std::env::var_os("AUVTWIN_WRITE_VECTORS").is_some() {
        let mut cases = Vec::new();
        for (map, v0) in [(InputMap::Identity, 0.3), (InputMap::SignedSquare, -0.2)] {
            let mut opts = FitOptions::paper(PlantConfig::preset(Preset::Paper));
            opts.input_map = map;
            let model = identify::fit(&opts, &mut NoProgress).unwrap().model;
            let inputs: Vec<f64> = (0..200).map(|k| 50.0 * (0.07 * k as f64).sin()).collect();
            let prediction = predict(&model, &[v0], &inputs);
            let file: serde_json::Value =
                serde_json::from_slice(&auvtwin_wire::model_file_bytes(&model).unwrap()).unwrap();
            cases.push(serde_json::json!({
                "model_file": file, "v0": v0, "inputs": inputs, "prediction": prediction,
            }));
        }
        let doc = serde_json::json!({ "cases": cases });
        std::fs::write(VECTORS, serde_json::to_string_pretty(&doc).unwrap()).unwrap();
    }
    serde_json::from_slice(&std::fs::read(VECTORS).expect("tests/data/model-vectors.json")).unwrap()
}

#[test]
fn the_python_reader_reproduces_the_rust_prediction() {
    let _serial = super::support::SERIAL.blocking_lock();
    let doc = vectors();
    let cases = doc["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 2);
    for case in cases {
        // The vector is still what the Rust code predicts.
        let bytes = serde_json::to_vec(&case["model_file"]).unwrap();
        let model = auvtwin_wire::parse_model(&bytes).unwrap();
        let inputs: Vec<f64> = serde_json::from_value(case["inputs"].clone()).unwrap();
        let want: Vec<f64> = serde_json::from_value(case["prediction"].clone()).unwrap();
        let got = predict(&model, &[case["v0"].as_f64().unwrap()], &inputs);
        assert_eq!(
            got, want,
            "the Rust prediction moved: write the vectors again"
        );
    }
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/python/model.py");
    let out = match Command::new("python3")
        .args([script, "--check", VECTORS])
        .output()
    {
        Ok(out) => out,
        Err(e) => {
            super::support::skipped("the Python model reader", &format!("python3: {e}"));
            return;
        }
    };
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("400 predictions in 2 cases"), "{text}");
}
