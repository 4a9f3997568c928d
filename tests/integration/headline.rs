//! The README's headline figures, pinned with margins that a regression of
//! a few tens of per cent would cross: `fit` and `sim` as a user runs them
//! (paper preset, seed 1). The drift demo's are pinned in
//! `drift_scenario_reidentifies_and_recovers_in_process` and
//! `…_across_processes`.

use super::*;

fn cli_json(args: &[&str]) -> serde_json::Value {
    let out = Command::new(binary())
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run auvtwin");
    assert!(
        out.status.success(),
        "auvtwin {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("a JSON report")
}

fn num(v: &serde_json::Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or_else(|| panic!("`{key}` in {v}"))
}

#[test]
fn fit_reaches_the_papers_accuracy_with_either_input_map() {
    // README: identity 0.1135, signed-square 0.0041.
    let identity = cli_json(&["fit", "--json"]);
    let e = num(&identity, "random_rel_rmse_median");
    assert!(e <= 0.125, "identity: median relative RMSE {e}");
    let signed = cli_json(&["fit", "--json", "--input-map", "signed-square"]);
    let e = num(&signed, "random_rel_rmse_median");
    assert!(e <= 0.005, "signed-square: median relative RMSE {e}");
}

#[test]
fn sim_tracks_the_paper_reference_without_clamping_or_fallbacks() {
    // README: 0.0049 without the offset-free correction, 0.00025 with it.
    let plain = cli_json(&["sim", "--json", "--disturbance-gain", "0"]);
    let e = num(&plain, "rmse_settled");
    assert!(e <= 0.0055, "rmse_settled without the correction {e}");
    let corrected = cli_json(&["sim", "--json"]);
    let e = num(&corrected, "rmse_settled");
    assert!(e <= 0.0004, "rmse_settled with the correction {e}");
    for r in [&plain, &corrected] {
        assert_eq!(
            (r["qp_clamped"].as_u64(), r["fallbacks"].as_u64()),
            (Some(0), Some(0)),
            "{r}"
        );
        assert!(
            r["qp_steps"].as_u64().unwrap() > 0,
            "some steps were constrained"
        );
    }
}
