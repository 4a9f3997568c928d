//! The identification policy without a network: pairing, gaps, restarts, the gate.

use auvtwin_identifier::{FitOutcome, IdentConfig, Identifier};

fn plant_step(v: f64, s: f64) -> f64 {
    v + 0.01 * (0.0019 * s.abs() * s - 0.04 * v.abs() * v)
}

#[test]
fn samples_pair_only_consecutive_steps_of_one_run() {
    let mut id = Identifier::new(IdentConfig::default());
    let mut v = 0.1;
    // Run "a": states k = 0..=100 give 100 samples.
    for k in 0..=100u64 {
        let s = ((k % 7) as f64 - 3.0) * 5.0;
        let formed = id.observe("a", k, 0.01, v, s);
        assert_eq!(formed, k > 0, "run a, k {k}");
        v = plant_step(v, s);
    }
    assert_eq!(id.samples_seen(), 100);
    // A restart (new run id, k from 0): the first state pairs with nothing.
    for k in 0..=50u64 {
        let formed = id.observe("b", k, 0.01, v, 1.0);
        assert_eq!(formed, k > 0, "run b, k {k}");
        v = plant_step(v, 1.0);
    }
    assert_eq!(id.samples_seen(), 150);
    assert_eq!(id.runs_seen(), 2);
    // A gap inside a run (k jumps): no sample across it.
    assert!(!id.observe("b", 60, 0.01, v, 1.0));
    assert!(id.observe("b", 61, 0.01, v, 1.0));
    // A state repeated or out of order: no sample.
    assert!(!id.observe("b", 61, 0.01, v, 1.0));
    assert!(!id.observe("b", 60, 0.01, v, 1.0));
    assert_eq!(id.samples_seen(), 151);
}

#[test]
fn first_fit_waits_for_enough_samples_then_the_gate_decides() {
    let cfg = IdentConfig {
        first_fit: 300,
        refit_every: 100,
        holdout: 200,
        val_horizon: 50,
        ..IdentConfig::default()
    };
    let mut id = Identifier::new(cfg);
    let mut v = 0.0;
    let mut published = Vec::new();
    let mut rejected = 0;
    for k in 0..3000u64 {
        let s = (((k * 7919) % 101) as f64 - 50.0) * 0.8;
        id.observe("r", k, 0.01, v, s);
        v = plant_step(v, s);
        match id.maybe_fit() {
            (FitOutcome::Accepted { .. }, Some(m)) => published.push((k, m.version)),
            (FitOutcome::Rejected { candidate, current }, _) => {
                assert!(candidate >= 0.95 * current);
                rejected += 1;
            }
            _ => {}
        }
    }
    // Nothing before 300 samples are in the fit (plus the 200 held out).
    assert!(
        published.first().is_some_and(|(k, _)| *k >= 500),
        "{published:?}"
    );
    let versions: Vec<u64> = published.iter().map(|p| p.1).collect();
    assert!(
        versions.windows(2).all(|w| w[1] == w[0] + 1),
        "{versions:?}"
    );
    // On stationary data a new fit is rarely 5 % better: the gate holds most back.
    assert!(rejected > 0, "the gate never rejected a candidate");
}
