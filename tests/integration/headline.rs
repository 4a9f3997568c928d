//! The README's headline figures, pinned with margins that a regression of
//! a few tens of per cent would cross: `fit` and `sim` as a user runs them
//! (paper preset, seed 1). The drift demo's are pinned in
//! `drift_scenario_reidentifies_and_recovers_in_process` and
//! `…_across_processes`.

use super::support::*;

fn num(v: &serde_json::Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or_else(|| panic!("`{key}` in {v}"))
}

#[test]
fn fit_reaches_the_papers_accuracy_with_either_input_map() {
    let _serial = super::support::SERIAL.blocking_lock();
    // README: the bounded fit with α chosen on held-out episodes, ρ(A) ≤ 1:
    // identity 0.1107 (unconstrained 0.1135), signed-square 0.00421
    // (unconstrained 0.00406, 1.04×); the paper's own fit (α = 1e-6, no
    // bound) 0.1135 and 0.0041 with ρ(A) 1.0019 and 1.0021. The ratio's
    // pin (1.08) fails the alternation stopped early (1.17×, 0.0047).
    for (map, bound, ratio) in [("identity", 0.115, 1.0), ("signed-square", 0.0045, 1.08)] {
        let r = cli_json(&["fit", "--json", "--input-map", map]);
        let e = num(&r, "random_rel_rmse_median");
        assert!(e <= bound, "{map}: median relative RMSE {e}");
        let rho = num(&r, "spectral_radius");
        assert!(rho <= 1.0, "{map}: ρ(A) = {rho}");
        assert_eq!(r["max_spectral_radius"].as_f64(), Some(1.0), "{r}");
        // The bound was active: the unconstrained fit at the same α beside
        // it, above 1, and the bounded one no worse than the stated ratio.
        let free = &r["unconstrained"];
        assert!(num(free, "spectral_radius") > 1.0, "{r}");
        let e_free = num(free, "random_rel_rmse_median");
        assert!(
            e <= ratio * e_free,
            "{map}: {e} against unconstrained {e_free}"
        );
        // α: the relative grid's best on the held-out episodes.
        assert_eq!(r["alpha_relative"].as_bool(), Some(true), "{r}");
        let curve = r["alpha_curve"].as_array().expect("the α curve");
        assert_eq!(curve.len(), 9, "{r}");
        let best = curve
            .iter()
            .filter_map(|p| Some((p["rel_rmse"].as_f64()?, p["alpha"].as_f64()?)))
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .unwrap();
        assert_eq!(num(&r, "alpha"), best.1, "{r}");
        let cond = num(&r, "gram_condition_scaled");
        assert!(cond > 1.0 && cond.is_finite(), "{r}");
    }
    // The paper's fit as it was: unconstrained, α = 1e-6 absolute.
    let paper = cli_json(&[
        "fit",
        "--json",
        "--input-map",
        "signed-square",
        "--alpha",
        "1e-6",
        "--unconstrained",
    ]);
    assert!(num(&paper, "random_rel_rmse_median") <= 0.0045, "{paper}");
    assert!(num(&paper, "spectral_radius") > 1.0, "{paper}");
    assert!(
        paper.get("unconstrained").is_none() && paper.get("alpha_curve").is_none(),
        "{paper}"
    );
}

#[test]
fn sim_tracks_the_paper_reference_without_clamping_or_fallbacks() {
    let _serial = super::support::SERIAL.blocking_lock();
    // README: 0.00537 without the offset-free correction (the bounded fit
    // with α chosen on data; 0.0049 with the paper's unconstrained fit),
    // 0.00025 with it.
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

/// `bench flood`: what the flood puts on the controller's own keys is
/// refused and counted (never more than was sent), and the loop goes on
/// answering its states meanwhile.
#[test]
fn bench_flood_counts_what_it_refuses_and_the_loop_goes_on() {
    let _serial = super::support::SERIAL.blocking_lock();
    let f = cli_json(&["bench", "flood", "--seconds", "2", "--json"]);
    let (own, foreign, rejected) = (
        num(&f, "own_key_puts"),
        num(&f, "foreign_puts"),
        num(&f, "rejected"),
    );
    assert!(own > 0.0 && foreign > own, "{f}");
    assert!(rejected > 0.0 && rejected <= own, "{f}");
    let (states, commands) = (num(&f, "states"), num(&f, "commands"));
    // The flood's sender shares the 2 cores with the loop for 2 s: 84–99 %
    // of the states are answered here (176, 192, 198 of 200 in three runs);
    // over 60 s the bench answers 6 000 of 6 000 (README).
    assert!(states >= 100.0 && commands >= 0.75 * states, "{f}");
    assert!(num(&f, "rss_end_kib") > 0.0, "{f}");
}

#[test]
fn bench_mpc_reports_one_object_per_horizon_with_clarabel_on_the_same_qps() {
    let _serial = super::support::SERIAL.blocking_lock();
    let f = cli_json(&[
        "bench",
        "mpc",
        "--repeats",
        "1",
        "--horizons",
        "10,50",
        "--json",
    ]);
    let hs = f["horizons"].as_array().expect("`horizons` is a list");
    assert_eq!(hs.len(), 2, "{f}");
    for (h, nh) in hs.iter().zip([10, 50]) {
        assert_eq!(h["nh"].as_u64(), Some(nh), "{h}");
        let qp_steps = num(h, "qp_steps");
        assert!(qp_steps > 0.0, "{h}");
        // Every constrained step answered by the certified fast path.
        assert_eq!(num(h, "active_set_steps"), qp_steps, "{h}");
        assert_eq!(num(h, "certificate_failures"), 0.0, "{h}");
        for key in [
            "qp_us_p50",
            "qp_us_p99",
            "clarabel_qp_us_p50",
            "clarabel_qp_us_p99",
            "setup_ms",
        ] {
            let v = num(h, key);
            assert!(v.is_finite() && v > 0.0, "{key} = {v} in {h}");
        }
        assert!(num(h, "max_abs_diff_first_move") <= 1e-6, "{h}");
        // Against clarabel's own answer, which shares no code with the
        // dense path or its certificate: the same cost to 1e-6.
        assert!(num(h, "clarabel_max_rel_diff_objective") <= 1e-6, "{h}");
        assert!(num(h, "max_rel_diff_objective") <= 1e-8, "{h}");
        assert_eq!(num(h, "reference_failures"), 0.0, "{h}");
        assert_eq!(num(h, "qp_clamped") + num(h, "fallbacks"), 0.0, "{h}");
    }
    assert!(
        f["modes"]["with_shortcut"]["steps"].as_u64().unwrap() > 0,
        "{f}"
    );
    // A horizon the MPC cannot take is refused by name.
    let out = Command::new(binary())
        .args(["bench", "mpc", "--horizons", "10,0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--horizons") && err.contains('0'), "{err}");
}

#[test]
fn sim_of_the_lrauv_uses_a_reference_its_10_hz_dynamics_can_follow() {
    let _serial = super::support::SERIAL.blocking_lock();
    // README: 20 s segments (0.2, 0.3, 0.1, −0.2 m/s), rmse_settled 3.4e-5
    // (the paper's 2 s segments gave 0.115: 20 steps are too few).
    let r = cli_json(&["sim", "--preset", "lrauv", "--json"]);
    assert_eq!(r["steps"].as_u64(), Some(800), "{r}");
    let e = num(&r, "rmse_settled");
    assert!(e <= 1e-4, "lrauv rmse_settled {e}");
    assert_eq!(num(&r, "qp_clamped") + num(&r, "fallbacks"), 0.0, "{r}");
}

#[test]
fn fit_on_a_csv_validates_on_its_last_episodes_and_never_pairs_across_a_gap() {
    let _serial = super::support::SERIAL.blocking_lock();
    let dir = std::env::temp_dir().join(format!("auvtwin-holdout-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let data = dir.join("data.csv");
    let data_s = data.to_str().unwrap();
    cli_json(&["fit", "--json", "--data-out", data_s]);
    // README: 200 of 1000 episodes held out, relative RMSE 0.122 on them
    // (the built-in test gives 0.114 on the same plant).
    let r = cli_json(&["fit", "--json", "--csv", data_s]);
    assert_eq!(r["holdout_episodes"].as_u64(), Some(200), "{r}");
    assert_eq!(r["episodes"].as_u64(), Some(800), "{r}");
    let e = num(&r, "holdout_rel_rmse");
    assert!(e > 0.0 && e <= 0.135, "holdout_rel_rmse {e}");
    assert_eq!(r["gaps"].as_u64(), Some(0), "{r}");
    // A log is not scored on the built-in plant unless the plant is named
    // (the data then says it came from it).
    assert!(r.get("random_rel_rmse_median").is_none(), "{r}");
    assert!(r.get("square_wave_rel_rmse").is_none(), "{r}");
    let named = cli_json(&["fit", "--json", "--csv", data_s, "--preset", "paper"]);
    let e = num(&named, "random_rel_rmse_median");
    assert!(e > 0.0 && e <= 0.125, "random_rel_rmse_median {e}");
    // Every seventh row of episode 3 dropped: each drop is a gap of 2 dt, and
    // the samples across it are not paired.
    let text = std::fs::read_to_string(&data).unwrap();
    let mut dropped = 0;
    let kept: Vec<&str> = text
        .lines()
        .enumerate()
        .filter(|(i, l)| {
            let drop = *i > 0 && l.starts_with("3,") && i % 7 == 0;
            dropped += usize::from(drop);
            !drop
        })
        .map(|(_, l)| l)
        .collect();
    let gappy = dir.join("gappy.csv");
    std::fs::write(&gappy, kept.join("\n") + "\n").unwrap();
    let g = cli_json(&["fit", "--json", "--csv", gappy.to_str().unwrap()]);
    assert_eq!(g["gaps"].as_u64(), Some(dropped as u64), "{g}");
    // Each dropped row costs its two pairs (v_{k−1}→v_k, v_k→v_{k+1}).
    let lost = num(&r, "samples") - num(&g, "samples");
    assert_eq!(lost, 2.0 * dropped as f64, "{g}");
    // A bad fraction is refused by name.
    let out = Command::new(binary())
        .args(["fit", "--csv", data_s, "--holdout", "1.5"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("--holdout"));
    let _ = std::fs::remove_dir_all(&dir);
}
