//! One vehicle's controller core without a network or a runtime, driven
//! as its driver drives it: excitation before a model, models swapped
//! between steps only, stale states ignored, a twin restart, each
//! vehicle's own excitation, the model-query back-off and the sample-time
//! tolerance.

mod common;

use std::time::{Duration, Instant};

use auvtwin_controller::{
    ControllerCore, ControllerInput, ControllerOutput, ControllerSettings, ExcitationConfig, Mpc,
    MpcSettings, QueryBackoff,
};
use auvtwin_domain::{Limits, Reference};
use auvtwin_koopman::InputMap;
use auvtwin_wire::{CommandMode, RpmMsg, StateMsg, VehicleCore};

fn config() -> ControllerSettings {
    ControllerSettings {
        mpc: MpcSettings::default(),
        excitation: ExcitationConfig::default(),
        reference: Reference::paper(),
        preview: false,
        freeze_after_first: false,
        dither: 0.0,
        source: "ctl-test".into(),
        model_queries: Some(QueryBackoff::default()),
    }
}

fn state(run: &str, k: u64, v: f64, s: f64) -> StateMsg {
    StateMsg::plain("auv1", run, k, 0.01, v, s)
}

fn mpc(version: u64) -> Box<Mpc> {
    let mut m = common::plant_model(InputMap::Identity);
    m.version = version;
    Box::new(Mpc::new(m, MpcSettings::default()).unwrap())
}

/// The command the core answers `st` with, if any.
fn on_state(c: &mut ControllerCore, st: &StateMsg) -> Option<RpmMsg> {
    c.handle_input(ControllerInput::State(st.clone()), Instant::now());
    let mut cmd = None;
    while let Some(out) = c.poll_output() {
        if let ControllerOutput::Command(m) = out {
            assert!(cmd.is_none(), "one command per state");
            cmd = Some(m);
        }
    }
    cmd
}

fn offer(c: &mut ControllerCore, m: Box<Mpc>) {
    c.handle_input(ControllerInput::Model(m), Instant::now());
}

#[test]
fn it_excites_inside_the_bounds_until_a_model_then_swaps_between_steps() {
    let mut c = ControllerCore::new("auv1", config());
    let l = Limits::PAPER;
    let mut s = 0.0;
    for k in 0..50 {
        let cmd = on_state(&mut c, &state("r", k, 0.1, s)).unwrap();
        assert_eq!(cmd.mode, CommandMode::Excite);
        assert_eq!(cmd.model_version, 0);
        assert!(l.admits(cmd.s, s), "{s} -> {}", cmd.s);
        assert_eq!(cmd.source, "ctl-test");
        s = cmd.s;
    }
    // A model offered between steps is held, not used, until the next state.
    assert!(c.wants(1));
    offer(&mut c, mpc(1));
    assert_eq!(c.newest_version(), 1);
    assert!(!c.wants(1), "the same version again is not wanted");
    offer(&mut c, mpc(1));
    assert_eq!(c.stats().models_stale, 1);
    let cmd = on_state(&mut c, &state("r", 50, 0.1, s)).unwrap();
    assert_eq!((cmd.mode, cmd.model_version), (CommandMode::Mpc, 1));
    assert_eq!(cmd.predicted.len(), 10);
    assert!(l.admits(cmd.s, s));
    let r = c.report();
    assert_eq!(r.model_swaps, vec![(50, 1)]);
    assert_eq!(r.first_mpc_step, Some(50));
    let s = r.stats;
    assert_eq!(
        (s.excite_steps, s.mpc_steps, s.qp_clamped, s.fallbacks),
        (50, 1, 0, 0)
    );
}

#[test]
fn stale_states_get_no_answer_and_a_restart_starts_afresh() {
    let mut c = ControllerCore::new("auv1", config());
    offer(&mut c, mpc(3));
    assert!(on_state(&mut c, &state("r", 10, 0.2, 0.0)).is_some());
    assert!(
        on_state(&mut c, &state("r", 10, 0.2, 0.0)).is_none(),
        "a repeat"
    );
    assert!(
        on_state(&mut c, &state("r", 9, 0.2, 0.0)).is_none(),
        "an older one"
    );
    // A new run of the twin from k = 0 is answered, and counted.
    assert!(on_state(&mut c, &state("r2", 0, 0.0, 0.0)).is_some());
    let r = c.report().stats;
    assert_eq!(r.stale_states, 2);
    assert_eq!(r.restarts_seen, 1);
    assert_eq!(r.commands, 2);
}

#[test]
fn a_frozen_core_keeps_its_first_model_and_a_wrong_dt_is_refused() {
    let mut c = ControllerCore::new(
        "auv1",
        ControllerSettings {
            freeze_after_first: true,
            ..config()
        },
    );
    offer(&mut c, mpc(1));
    offer(&mut c, mpc(2));
    assert_eq!(c.newest_version(), 1, "frozen after the first");
    assert_eq!(c.stats().models_ignored_frozen, 1);
    let mut other = ControllerCore::new("auv2", config());
    offer(&mut other, mpc(1));
    let mut st = state("r", 0, 0.0, 0.0);
    // 0.2 % off the model's 0.01 s: beyond the tolerance.
    st.dt = 0.01002;
    let cmd = on_state(&mut other, &st).unwrap();
    assert_eq!(
        cmd.mode,
        CommandMode::Excite,
        "a model for another dt is not used"
    );
    assert_eq!(other.report().stats.models_rejected, 1);
}

#[test]
fn a_model_whose_sample_time_is_within_a_tenth_of_a_percent_drives_the_loop() {
    // A model fitted from a bag whose stamps jitter: dt = 0.1000063 s for
    // the lrauv's 0.1 s loop (here scaled to the paper's 0.01 s).
    let mut m = common::plant_model(InputMap::Identity);
    m.version = 1;
    m.dt = 0.010_000_63;
    let mut c = ControllerCore::new("auv1", config());
    offer(
        &mut c,
        Box::new(Mpc::new(m, MpcSettings::default()).unwrap()),
    );
    let cmd = on_state(&mut c, &state("r", 0, 0.1, 0.0)).unwrap();
    assert_eq!(cmd.mode, CommandMode::Mpc);
    assert_eq!(c.report().stats.models_taken, 1);
    let off = c.report().model_dt_relative.unwrap();
    assert!((off - 63e-6).abs() < 1e-9, "{off}");
    assert_eq!(auvtwin_controller::DT_TOLERANCE, 1e-3);
}

#[test]
fn without_a_model_the_core_asks_again_after_1_2_4_up_to_30_s_and_stops_once_it_has_one() {
    let t0 = Instant::now();
    // The waits of one vehicle's queries, over their nominal 1, 2, 4 … 30 s.
    let ratios = |vehicle: &str| -> (ControllerCore, Instant, Vec<f64>) {
        let mut c = ControllerCore::new(vehicle, config());
        assert_eq!(c.poll_timeout(), None, "no query before it serves");
        c.handle_input(ControllerInput::Activate, t0);
        let mut at = t0;
        let mut out = Vec::new();
        for nominal in [1.0, 2.0, 4.0, 8.0, 16.0, 30.0, 30.0] {
            let due = c.poll_timeout().expect("a query deadline");
            out.push((due - at).as_secs_f64() / nominal);
            c.handle_timeout(due);
            assert!(matches!(c.poll_output(), Some(ControllerOutput::AskModel)));
            assert!(c.poll_output().is_none());
            at = due;
        }
        (c, at, out)
    };
    let (mut c, at, waits) = ratios("auv1");
    // Each vehicle at its own place in each wait: the first within [1, 2)
    // s, the others within half a wait of their nominal, all at one phase.
    let phase = waits[0] - 1.0;
    assert!((0.0..1.0).contains(&phase), "{waits:?}");
    for w in &waits[1..] {
        assert!((w - (0.5 + phase)).abs() < 1e-6, "{waits:?}");
    }
    let (_, _, other) = ratios("auv2");
    assert!(
        (other[0] - waits[0]).abs() > 1e-3,
        "two vehicles, one instant: {other:?}"
    );
    assert_eq!(ratios("auv1").2, waits, "the same id, the same instants");
    // Early calls do nothing.
    c.handle_timeout(at + Duration::from_millis(10));
    assert!(c.poll_output().is_none());
    offer(&mut c, mpc(1));
    assert_eq!(c.poll_timeout(), None, "a model ends the queries");
    assert_eq!(c.stats().model_queries, 7);
    // A core that never asks.
    let mut quiet = ControllerCore::new(
        "auv1",
        ControllerSettings {
            model_queries: None,
            ..config()
        },
    );
    quiet.handle_input(ControllerInput::Activate, t0);
    assert_eq!(quiet.poll_timeout(), None);
}

#[test]
fn each_vehicle_excites_with_its_own_draws() {
    let mut a = ControllerCore::new("auv1", config());
    let mut b = ControllerCore::new("auv2", config());
    let mut a2 = ControllerCore::new("auv1", config());
    let (mut sa, mut sb, mut sa2) = (Vec::new(), Vec::new(), Vec::new());
    for k in 0..20 {
        sa.push(on_state(&mut a, &state("r", k, 0.0, 0.0)).unwrap().s);
        sb.push(on_state(&mut b, &state("r", k, 0.0, 0.0)).unwrap().s);
        sa2.push(on_state(&mut a2, &state("r", k, 0.0, 0.0)).unwrap().s);
    }
    assert_eq!(sa, sa2, "same seed and id, same excitation");
    assert_ne!(sa, sb, "another vehicle, other draws");
}

#[test]
fn a_missing_state_does_not_update_the_disturbance_estimate_across_the_gap() {
    let mut c = ControllerCore::new("auv1", config());
    offer(&mut c, mpc(1));
    let mut s = 0.0;
    for k in 0..5 {
        s = on_state(&mut c, &state("r", k, 0.3 + 0.01 * k as f64, s))
            .unwrap()
            .s;
    }
    let before = c.mpc().unwrap().disturbance().to_vec();
    // State 5 is lost; state 6 comes with a speed far from any prediction.
    on_state(&mut c, &state("r", 6, 0.9, s)).unwrap();
    assert_eq!(
        c.mpc().unwrap().disturbance(),
        &before[..],
        "φ(v_6) must not be paired with φ(v_4) and u_5"
    );
    // The next consecutive state updates it again.
    on_state(&mut c, &state("r", 7, 0.9, s)).unwrap();
    assert_ne!(c.mpc().unwrap().disturbance(), &before[..]);
}

#[test]
fn the_twins_narrower_limits_are_intersected_with_the_controllers() {
    let mut c = ControllerCore::new("auv1", config());
    offer(&mut c, mpc(1));
    let twin = Limits {
        s_min: -5.0,
        s_max: 12.0,
        ds_min: -3.0,
        ds_max: 60.0,
    };
    let mut s = 0.0;
    for k in 0..200 {
        let mut st = state("r", k, 0.0, s);
        st.t = 1.0; // the paper schedule's setpoint is high there
        if k % 100 == 0 {
            st.limits = Some(twin);
        }
        let cmd = on_state(&mut c, &st).unwrap();
        assert!(
            cmd.s <= 12.0 + 1e-9 && cmd.s - s <= 20.0 + 1e-9 && cmd.s - s >= -3.0 - 1e-9,
            "k {k}: {s} -> {}",
            cmd.s
        );
        s = cmd.s;
    }
    assert!(s > 11.9, "rides the twin's s_max: {s}");
    let used = c.limits();
    assert_eq!(
        (used.s_min, used.s_max, used.ds_min, used.ds_max),
        (-5.0, 12.0, -3.0, 20.0)
    );
    let r = c.report().stats;
    assert_eq!(r.limits_narrowed, 1, "logged once, not every 100 steps");
    assert_eq!((r.qp_clamped, r.fallbacks), (0, 0));
}

#[test]
fn limits_narrowed_below_the_running_command_bring_it_back_at_the_full_rate() {
    // The vehicle runs at s = 40 when the twin (or a bridge) narrows the
    // range to [−5, 12] with Δs ≥ −3: ten steps out of reach. Every step
    // must come down by exactly the rate, solved (no clamp, no fallback, no
    // infeasible QP), then stay inside the new range.
    let mut c = ControllerCore::new("auv1", config());
    offer(&mut c, mpc(1));
    let twin = Limits {
        s_min: -5.0,
        s_max: 12.0,
        ds_min: -3.0,
        ds_max: 20.0,
    };
    let mut s = 40.0;
    for k in 0..40 {
        let mut st = state("r", k, 0.8, s);
        st.t = 1.0;
        if k == 0 {
            st.limits = Some(twin);
        }
        let cmd = on_state(&mut c, &st).unwrap();
        assert_eq!(cmd.mode, CommandMode::Mpc, "k {k}");
        if s > 15.0 {
            assert!((cmd.s - (s - 3.0)).abs() < 1e-9, "k {k}: {s} -> {}", cmd.s);
        } else {
            assert!(
                cmd.s <= 12.0 + 1e-9 && cmd.s >= s - 3.0 - 1e-9,
                "k {k}: {s} -> {}",
                cmd.s
            );
        }
        s = cmd.s;
    }
    assert!(s <= 12.0 + 1e-9, "{s}");
    let r = c.report().stats;
    assert_eq!(
        (r.qp_clamped, r.fallbacks, r.infeasible_steps),
        (0, 0, 0),
        "{r:?}"
    );
}

#[test]
fn a_solver_that_fails_is_counted_as_a_fallback() {
    let mut settings = MpcSettings {
        unconstrained_shortcut: false,
        active_set: false,
        ..MpcSettings::default()
    };
    settings.solver.max_iter = 1;
    let mut m = common::plant_model(InputMap::Identity);
    m.version = 1;
    let mut c = ControllerCore::new("auv1", config());
    offer(&mut c, Box::new(Mpc::new(m, settings).unwrap()));
    let mut s = 0.0;
    for k in 0..3 {
        let cmd = on_state(&mut c, &state("r", k, 0.2, s)).unwrap();
        assert_eq!(cmd.mode, CommandMode::Fallback);
        assert!(Limits::PAPER.admits(cmd.s, s));
        s = cmd.s;
    }
    let r = c.report().stats;
    assert_eq!((r.fallbacks, r.mpc_steps), (3, 0));
}
