//! A surge-speed plant for the identifier's tests, and the protocol's pairing.
#![allow(dead_code)]

use auvtwin_identifier::{FitOutcome, IdentSettings, Identifier};
use auvtwin_koopman::{predict, KoopmanModel};

/// Small windows (a first fit after 300 samples, refits every 100, 200
/// held out in windows of 50) and the paper's signed-square input map: the
/// plant is quadratic in s.
pub fn quick() -> IdentSettings {
    IdentSettings {
        first_fit: 300,
        refit_every: 100,
        holdout: 200,
        val_horizon: 50,
        input_map: auvtwin_koopman::InputMap::SignedSquare,
        ..IdentSettings::default()
    }
}

/// v⁺ = v + h (α s|s| − d v|v|), the paper's form with drag `d`, fast
/// enough (h = 0.1) that a few hundred samples show its dynamics.
pub fn plant_step(v: f64, s: f64, drag: f64) -> f64 {
    v + 0.1 * (0.0019 * s.abs() * s - drag * v.abs() * v)
}

pub const DRAG: f64 = 0.04;

/// A pseudo-random propeller speed for step `k`: levels in ±8 (speeds up
/// to about 1.7 m/s, where the lifting's centres are), each held
/// for 5 steps.
pub fn input(k: u64) -> f64 {
    ((((k / 5) * 7919) % 101) as f64 - 50.0) * 0.16
}

/// Feeds states `k0 .. k0 + n` of run `run` as the twin sends them: state
/// `k` carries `v_k` and the input that led to it, `s_{k−1}` (0 at the
/// run's first state). Returns the models accepted.
pub fn feed(id: &mut Identifier, run: &str, k0: u64, n: u64, drag: f64) -> Vec<KoopmanModel> {
    feed_losing(id, run, k0, n, drag, |_| false)
}

/// [`feed`], but the states of the steps `lost` picks never arrive.
pub fn feed_losing(
    id: &mut Identifier,
    run: &str,
    k0: u64,
    n: u64,
    drag: f64,
    lost: impl Fn(u64) -> bool,
) -> Vec<KoopmanModel> {
    let (mut v, mut s_prev) = (0.0, 0.0);
    let mut out = Vec::new();
    for k in k0..k0 + n {
        if !lost(k) {
            id.observe(run, k, 0.01, v, s_prev);
        }
        let s = input(k);
        v = plant_step(v, s, drag);
        s_prev = s;
        if let (FitOutcome::Accepted(_), Some(m)) = id.maybe_fit() {
            out.push(m);
        }
    }
    out
}

/// Multi-step relative RMSE of `model` against the plant on data it was
/// not fitted on: 20 windows of 50 steps, each predicted from the plant's
/// speed at its start (as the identifier's own held-out check, but on a
/// fresh input sequence).
pub fn rollout_rel_rmse(model: &KoopmanModel, drag: f64) -> f64 {
    let inputs: Vec<f64> = (0..1000).map(|j| input(j + 1_000_003)).collect();
    let mut speeds = vec![0.0];
    for s in &inputs {
        speeds.push(plant_step(*speeds.last().unwrap(), *s, drag));
    }
    let (mut se, mut ss) = (0.0, 0.0);
    for w in 0..20 {
        let (a, b) = (50 * w, 50 * (w + 1));
        let pred = predict(model, &[speeds[a]], &inputs[a..b]);
        for (p, v) in pred.iter().zip(&speeds[a + 1..=b]) {
            se += (p - v).powi(2);
            ss += v * v;
        }
    }
    (se / ss).sqrt()
}
