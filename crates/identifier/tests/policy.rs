//! The identification policy without a network: pairing, gaps, restarts,
//! the gate, and the inputs that used to break it.

mod common;

use auvtwin_identifier::{FitOutcome, IdentSettings, Identifier, FIRST_MODEL_MAX_REL_RMSE};
use auvtwin_koopman::KoopmanModel;
use common::{feed, input, plant_step, quick, rollout_rel_rmse, DRAG};

#[test]
fn samples_pair_only_consecutive_steps_of_one_run() {
    let mut id = Identifier::new(IdentSettings::default());
    let (mut v, mut s_prev) = (0.1, 0.0);
    // Run "a": states k = 0..=100 give 100 samples.
    for k in 0..=100u64 {
        let formed = id.observe("a", k, 0.01, v, s_prev);
        assert_eq!(formed, k > 0, "run a, k {k}");
        s_prev = ((k % 7) as f64 - 3.0) * 5.0;
        v = plant_step(v, s_prev, DRAG);
    }
    assert_eq!(id.samples_seen(), 100);
    // A restart (new run id, k from 0): the first state pairs with nothing.
    for k in 0..=50u64 {
        let formed = id.observe("b", k, 0.01, v, 1.0);
        assert_eq!(formed, k > 0, "run b, k {k}");
        v = plant_step(v, 1.0, DRAG);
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
    // Another run continuing the very next k: only the run id separates
    // them, and it does.
    assert!(!id.observe("c", 62, 0.01, v, 1.0), "paired across runs");
    assert!(id.observe("c", 63, 0.01, v, 1.0));
    assert_eq!(id.runs_seen(), 3);
    // k at the top of the range: no wrap, no sample.
    assert!(!id.observe("c", u64::MAX, 0.01, v, 1.0));
    assert!(!id.observe("c", 0, 0.01, v, 1.0));
}

#[test]
fn samples_paired_as_the_twin_sends_them_give_a_model_that_predicts_the_plant() {
    let mut id = Identifier::new(quick());
    let models = feed(&mut id, "r", 0, 1500, DRAG);
    let first = models.first().expect("a model");
    let e = rollout_rel_rmse(first, DRAG);
    assert!(e <= 0.1, "rollout relative RMSE {e}");
    let held_out = first.provenance.validation_rel_rmse.unwrap();
    assert!(held_out <= 0.05, "held-out relative RMSE {held_out}");
    // One step out (s_k with v_k, the input applied after it), the same data
    // gives a much worse model: the check above can fail.
    let mut shifted = Identifier::new(quick());
    let mut v = 0.0;
    let mut out = Vec::new();
    for k in 0..1500u64 {
        let s = input(k);
        shifted.observe("r", k, 0.01, v, s);
        v = plant_step(v, s, DRAG);
        if let (FitOutcome::Accepted { .. }, Some(m)) = shifted.maybe_fit() {
            out.push(m);
        }
    }
    let worse = out
        .first()
        .map_or(f64::INFINITY, |m| rollout_rel_rmse(m, DRAG));
    assert!(worse > 3.0 * e, "mis-paired {worse} vs paired {e}");
}

#[test]
fn the_gate_holds_back_refits_of_an_unchanged_plant_and_lets_a_drift_through() {
    let mut id = Identifier::new(quick());
    // Stationary: after the first model few candidates are 5 % better.
    let before = feed(&mut id, "r", 0, 3000, DRAG);
    assert!(!before.is_empty());
    let refits = before.len() - 1;
    assert!(
        refits <= 10,
        "{refits} of 25 stationary refits published: the gate let them through"
    );
    let old = before.last().unwrap().clone();
    // The hull fouls: drag doubles. The old model's error grows, so a
    // candidate fitted on the new data passes the gate.
    let after = feed(&mut id, "r", 3000, 3000, 4.0 * DRAG);
    let new = after.last().expect("a model after the drift");
    let (e_old, e_new) = (
        rollout_rel_rmse(&old, 4.0 * DRAG),
        rollout_rel_rmse(new, 4.0 * DRAG),
    );
    assert!(
        e_new < 0.75 * e_old,
        "after the drift: new model {e_new} vs old {e_old}"
    );
}

#[test]
fn a_model_of_other_dimensions_is_refused_where_it_enters() {
    let mut donor = Identifier::new(quick());
    let good = feed(&mut donor, "r", 0, 1000, DRAG).remove(0);
    // The same model claiming a two-dimensional state.
    let text = serde_json::to_string(&good).unwrap();
    let mut wrong: KoopmanModel = serde_json::from_str(&text).unwrap();
    wrong.lifting = auvtwin_koopman::Lifting::random(2, good.lifted_dim() - 2, 1.0, 1);
    wrong.c = nalgebra::DMatrix::identity(2, good.lifted_dim());
    wrong.version = 7;
    assert_eq!(wrong.state_dim(), 2);
    let mut id = Identifier::new(quick());
    let e = id.resume_after(wrong).unwrap_err().to_string();
    assert!(e.contains("state dimension 2"), "{e}");
    assert!(id.current().is_none());
    // Refits go on (before the fix the next fit panicked in the prediction).
    let models = feed(&mut id, "r", 0, 1000, DRAG);
    assert_eq!(models[0].version, 1, "numbering did not continue after it");
}

#[test]
fn sums_that_overflow_are_reset_and_fits_resume() {
    let mut id = Identifier::new(IdentSettings {
        first_fit: 300,
        refit_every: 100,
        holdout: 100,
        val_horizon: 50,
        ..IdentSettings::default()
    });
    // One absurd speed (the decoder rejects these; the policy must survive
    // one anyway) overflows the Gram sums.
    let (mut v, mut s_prev) = (0.0, 0.0);
    let mut failed = 0;
    let mut models = Vec::new();
    for k in 0..3000u64 {
        let meas = if k == 50 { 1e200 } else { v };
        id.observe("r", k, 0.01, meas, s_prev);
        s_prev = input(k);
        v = plant_step(v, s_prev, DRAG);
        match id.maybe_fit() {
            (FitOutcome::Failed(why), _) => {
                assert!(why.contains("not finite"), "{why}");
                failed += 1;
            }
            (FitOutcome::Accepted { .. }, Some(m)) => models.push(m),
            _ => {}
        }
    }
    assert_eq!(failed, 1, "the sums were reset once");
    let m = models.last().expect("fits resumed after the reset");
    let e = rollout_rel_rmse(m, DRAG);
    assert!(e <= 0.2, "{e}");
}

#[test]
fn the_first_model_must_be_finite_and_good_enough() {
    // Pure noise: no model can predict it.
    let mut id = Identifier::new(quick());
    let mut x: u64 = 1;
    let mut published = 0;
    for k in 0..2000u64 {
        x = x
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let v = ((x >> 11) as f64 / (1u64 << 53) as f64) - 0.5;
        id.observe("r", k, 0.01, v, input(k));
        match id.maybe_fit() {
            (FitOutcome::Accepted { candidate, .. }, _) => {
                assert!(candidate <= FIRST_MODEL_MAX_REL_RMSE);
                published += 1;
            }
            (FitOutcome::Rejected { candidate, .. }, _) => {
                assert!(
                    candidate > FIRST_MODEL_MAX_REL_RMSE || candidate.is_nan(),
                    "{candidate}"
                );
            }
            _ => {}
        }
    }
    assert_eq!(published, 0, "a model of noise was accepted as the first");
    assert!(id.current().is_none());
}

#[test]
fn a_change_of_sample_time_clears_the_sums_and_the_pairing() {
    let mut id = Identifier::new(quick());
    let (v, s) = (0.3, 5.0);
    assert!(!id.observe("r", 0, 0.01, v, 0.0));
    assert!(id.observe("r", 1, 0.01, v, s));
    // The next state of the same run arrives at a new rate: it must not be
    // paired with the state sampled at the old one.
    assert!(!id.observe("r", 2, 0.1, v, s));
    assert_eq!(id.samples_in_fit(), 0);
    assert!(id.observe("r", 3, 0.1, v, s));
}

#[test]
fn the_window_holds_its_whole_blocks_plus_the_block_being_filled() {
    let w = 400;
    let mut id = Identifier::new(IdentSettings {
        window: Some(w),
        ..quick()
    });
    let mut sizes = Vec::new();
    let (mut v, mut s_prev) = (0.0, 0.0);
    for k in 0..3000u64 {
        id.observe("r", k, 0.01, v, s_prev);
        s_prev = input(k);
        v = plant_step(v, s_prev, DRAG);
        if k > 1500 {
            sizes.push(id.samples_in_fit());
        }
    }
    let (lo, hi) = (*sizes.iter().min().unwrap(), *sizes.iter().max().unwrap());
    assert_eq!(
        (lo, hi),
        (w, w + 100 - 1),
        "as documented on IdentSettings::window"
    );
}
