//! One vehicle's controller core without a network or a runtime: excitation
//! before a model, models swapped between steps only, stale states ignored,
//! a twin restart, and each vehicle's own excitation.

mod common;

use auvtwin_controller::{
    ControllerCore, CoreConfig, ExcitationConfig, Mpc, MpcSettings, Reference,
};
use auvtwin_koopman::InputMap;
use auvtwin_protocol::{CommandMode, Limits, StateMsg, SCHEMA};

fn config() -> CoreConfig {
    CoreConfig {
        settings: MpcSettings::default(),
        excitation: ExcitationConfig::default(),
        reference: Reference::paper(),
        preview: false,
        freeze_after_first: false,
        dither: 0.0,
        source: "ctl-test".into(),
    }
}

fn state(run: &str, k: u64, v: f64, s: f64) -> StateMsg {
    StateMsg {
        schema: SCHEMA,
        run_id: run.into(),
        k,
        t: k as f64 * 0.01,
        dt: 0.01,
        v,
        s,
        events: vec![],
        failsafe: false,
        limits: None,
    }
}

fn mpc(version: u64) -> Box<Mpc> {
    let mut m = common::plant_model(InputMap::Identity);
    m.version = version;
    Box::new(Mpc::new(m, MpcSettings::default()).unwrap())
}

#[test]
fn it_excites_inside_the_bounds_until_a_model_then_swaps_between_steps() {
    let mut c = ControllerCore::new("auv1", config());
    let l = Limits::PAPER;
    let mut s = 0.0;
    for k in 0..50 {
        let cmd = c.on_state(&state("r", k, 0.1, s)).unwrap();
        assert_eq!(cmd.mode, CommandMode::Excite);
        assert_eq!(cmd.model_version, 0);
        assert!(l.admits(cmd.s, s), "{s} -> {}", cmd.s);
        assert_eq!(cmd.source, "ctl-test");
        s = cmd.s;
    }
    // A model offered between steps is held, not used, until the next state.
    assert!(c.wants(1));
    assert!(c.offer(mpc(1)));
    assert_eq!(c.newest_version(), 1);
    assert!(!c.wants(1), "the same version again is not wanted");
    assert!(!c.offer(mpc(1)));
    let cmd = c.on_state(&state("r", 50, 0.1, s)).unwrap();
    assert_eq!((cmd.mode, cmd.model_version), (CommandMode::Mpc, 1));
    assert_eq!(cmd.predicted.len(), 10);
    assert!(l.admits(cmd.s, s));
    let r = c.report();
    assert_eq!(r.model_swaps, vec![(50, 1)]);
    assert_eq!(r.first_mpc_step, Some(50));
    assert_eq!((r.excite_steps, r.mpc_steps, r.violations), (50, 1, 0));
}

#[test]
fn stale_states_get_no_answer_and_a_restart_starts_afresh() {
    let mut c = ControllerCore::new("auv1", config());
    c.offer(mpc(3));
    assert!(c.on_state(&state("r", 10, 0.2, 0.0)).is_some());
    assert!(c.on_state(&state("r", 10, 0.2, 0.0)).is_none(), "a repeat");
    assert!(
        c.on_state(&state("r", 9, 0.2, 0.0)).is_none(),
        "an older one"
    );
    // A new run of the twin from k = 0 is answered, and counted.
    assert!(c.on_state(&state("r2", 0, 0.0, 0.0)).is_some());
    let r = c.report();
    assert_eq!(r.stale_states, 2);
    assert_eq!(r.restarts_seen, 1);
    assert_eq!(r.commands, 2);
}

#[test]
fn a_frozen_core_keeps_its_first_model_and_a_wrong_dt_is_refused() {
    let mut c = ControllerCore::new(
        "auv1",
        CoreConfig {
            freeze_after_first: true,
            ..config()
        },
    );
    assert!(c.offer(mpc(1)));
    assert!(!c.offer(mpc(2)), "frozen after the first");
    let mut other = ControllerCore::new("auv2", config());
    other.offer(mpc(1));
    let mut st = state("r", 0, 0.0, 0.0);
    st.dt = 0.1;
    let cmd = other.on_state(&st).unwrap();
    assert_eq!(
        cmd.mode,
        CommandMode::Excite,
        "a model for another dt is not used"
    );
    assert_eq!(other.report().models_rejected, 1);
}

#[test]
fn each_vehicle_excites_with_its_own_draws() {
    let mut a = ControllerCore::new("auv1", config());
    let mut b = ControllerCore::new("auv2", config());
    let mut a2 = ControllerCore::new("auv1", config());
    let (mut sa, mut sb, mut sa2) = (Vec::new(), Vec::new(), Vec::new());
    for k in 0..20 {
        sa.push(a.on_state(&state("r", k, 0.0, 0.0)).unwrap().s);
        sb.push(b.on_state(&state("r", k, 0.0, 0.0)).unwrap().s);
        sa2.push(a2.on_state(&state("r", k, 0.0, 0.0)).unwrap().s);
    }
    assert_eq!(sa, sa2, "same seed and id, same excitation");
    assert_ne!(sa, sb, "another vehicle, other draws");
}
