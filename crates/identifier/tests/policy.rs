//! The identification policy without a network: pairing, gaps, restarts,
//! the gate, and the inputs that used to break it.

mod common;

use auvtwin_identifier::{FitOutcome, IdentSettings, Identifier, FIRST_MODEL_MAX_REL_RMSE};
use auvtwin_koopman::KoopmanModel;
use common::{feed, feed_losing, input, plant_step, quick, rollout_rel_rmse, DRAG};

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
        if let (FitOutcome::Accepted(_), Some(m)) = shifted.maybe_fit() {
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
        refits <= 6,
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
            (FitOutcome::Accepted(_), Some(m)) => models.push(m),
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
            (FitOutcome::Accepted(gate), _) => {
                assert!(gate.candidate <= FIRST_MODEL_MAX_REL_RMSE);
                published += 1;
            }
            (FitOutcome::Rejected(gate), _) => {
                assert!(!gate.accepts(IdentSettings::default().margin), "{gate:?}");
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

#[test]
fn one_state_lost_in_every_hundred_does_not_stall_identification() {
    // The service's windows (300 held out, scored over 100 steps): with one
    // state in every 100 lost no 100 contiguous samples exist. Scored only
    // on whole contiguous windows, the held-out error was ∞ and no model was
    // ever published.
    let cfg = IdentSettings {
        first_fit: 1000,
        refit_every: 500,
        holdout: 300,
        val_horizon: 100,
        input_map: auvtwin_koopman::InputMap::SignedSquare,
        ..IdentSettings::default()
    };
    let mut id = Identifier::new(cfg);
    let before = feed_losing(&mut id, "r", 0, 3000, DRAG, |k| k % 100 == 0);
    let first = before.first().expect("a model although states are lost");
    assert!(rollout_rel_rmse(first, DRAG) <= 0.1);
    assert!(
        id.holdout_windows().len() >= 3,
        "{:?}",
        id.holdout_windows()
    );
    // The plant changes: the identifier goes on publishing.
    let after = feed_losing(&mut id, "r", 3000, 4000, 4.0 * DRAG, |k| k % 100 == 0);
    let new = after
        .last()
        .expect("a model after the drift, states still lost");
    assert!(
        rollout_rel_rmse(new, 4.0 * DRAG) < 0.75 * rollout_rel_rmse(first, 4.0 * DRAG),
        "the refit does not follow the drift"
    );
}

#[test]
fn the_gate_compares_with_doing_nothing() {
    let gate = |candidate, reference, persistence| auvtwin_identifier::Gate {
        candidate,
        reference,
        persistence,
        windows: 9,
    };
    // A first model of 0.2 is under the old bar of 0.5 but worse than
    // holding the speed (0.05): refused. Better than holding it by the
    // margin: taken.
    assert!(!gate(0.2, None, 0.05).accepts(0.05));
    assert!(!gate(0.049, None, 0.05).accepts(0.05));
    assert!(gate(0.04, None, 0.05).accepts(0.05));
    assert!(!gate(0.4, None, 0.9).accepts(0.05) || 0.4 <= FIRST_MODEL_MAX_REL_RMSE);
    assert!(!gate(0.6, None, 0.9).accepts(0.05));
    // A refit must beat the model in use by the margin and doing nothing.
    assert!(gate(0.01, Some(0.02), 0.05).accepts(0.05));
    assert!(!gate(0.0195, Some(0.02), 0.05).accepts(0.05));
    assert!(!gate(0.06, Some(0.2), 0.05).accepts(0.05));
    // Nothing that cannot be scored passes.
    assert!(!gate(f64::NAN, None, 0.05).accepts(0.05));
    assert!(!gate(0.01, None, f64::INFINITY).accepts(0.05));
}

#[test]
fn the_persistence_score_is_the_held_speed_over_each_window() {
    let mut id = Identifier::new(IdentSettings {
        holdout: 8,
        val_horizon: 4,
        ..IdentSettings::default()
    });
    // Speeds 1, 2, …, 9: samples (v_k, v_{k+1}) = (1,2) … (8,9).
    for k in 0..9u64 {
        id.observe("r", k, 0.1, (k + 1) as f64, 0.0);
    }
    // Windows of 4 every 1 step: starts 0..=4, each predicting v0 for 4 steps.
    let windows = id.holdout_windows();
    assert_eq!(windows, [(0, 4), (1, 4), (2, 4), (3, 4), (4, 4)]);
    let (mut se, mut ss) = (0.0, 0.0);
    for start in 0..=4 {
        let v0 = (start + 1) as f64;
        for j in 1..=4 {
            let truth = v0 + j as f64;
            se += (truth - v0) * (truth - v0);
            ss += truth * truth;
        }
    }
    let want = (se / ss).sqrt();
    assert!((id.persistence_error_now() - want).abs() < 1e-12);
    // A lost state splits the run: runs shorter than half a window are not
    // scored, the rest are.
    let mut id = Identifier::new(IdentSettings {
        holdout: 8,
        val_horizon: 4,
        ..IdentSettings::default()
    });
    for k in [0u64, 1, 2, 3, 5, 6, 7, 8, 9] {
        id.observe("r", k, 0.1, k as f64, 0.0);
    }
    // Samples (0,1) (1,2) (2,3) | (5,6) … (8,9): runs of 3 and 4.
    assert_eq!(id.holdout_windows(), [(0, 3), (3, 4)]);
}

#[test]
fn a_model_whose_error_cannot_be_computed_is_never_the_one_compared_with() {
    let mut id = Identifier::new(quick());
    let first = feed(&mut id, "r", 0, 1000, DRAG);
    let good = first.last().expect("a model").clone();
    let published_before = first.len();
    // A well-formed model whose predictions overflow (B near 1e300) seen
    // on the wire becomes the current model: its error is NaN.
    let mut poison = good.clone();
    poison.b *= 1e300;
    poison.version = good.version + 1;
    poison.validate().expect("well-formed");
    id.resume_after(poison).unwrap();
    assert!(!id.holdout_error(id.current().unwrap()).is_finite());
    // Refits of the unchanged plant are still compared with the good model:
    // as few get through as before it came (with the NaN as the reference,
    // every finite candidate did).
    let (mut v, mut s_prev) = (0.0, 0.0);
    let (mut accepted, mut decisions) = (0, 0);
    for k in 1000..3000u64 {
        id.observe("r", k, 0.01, v, s_prev);
        let s = input(k);
        v = plant_step(v, s, DRAG);
        s_prev = s;
        match id.maybe_fit() {
            (FitOutcome::Accepted(g), _) | (FitOutcome::Rejected(g), _) => {
                decisions += 1;
                let r = g.reference.expect("the good model is the reference");
                assert!(r.is_finite(), "{g:?}");
            }
            _ => {}
        }
        if id
            .current()
            .is_some_and(|m| m.version > good.version + 1 + accepted)
        {
            accepted += 1;
        }
    }
    assert!(decisions >= 15, "{decisions}");
    assert!(
        accepted <= published_before as u64 + 2,
        "{accepted} of {decisions} refits published after the poison"
    );
}
