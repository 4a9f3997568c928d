//! The twin's per-vehicle core without a network or a runtime: commands,
//! stale and foreign ones, two sources on one step, the failsafe, realtime
//! ticks, and each vehicle's own plant in a fleet.

use std::time::{Duration, Instant};

use auvtwin_domain::Limits;
use auvtwin_twin::{Command, Event, EventParameter, PlantConfig, Preset, TwinCore};
use auvtwin_wire::{CommandMode, RpmMsg, SCHEMA};

fn cmd(run: &str, k: u64, s: f64, source: &str) -> RpmMsg {
    RpmMsg {
        schema: SCHEMA,
        vehicle: "auv1".into(),
        run_id: run.into(),
        k,
        s,
        ds: 0.0,
        solve_us: 0.0,
        model_version: 1,
        mode: CommandMode::Mpc,
        r: None,
        predicted: vec![],
        source: source.into(),
    }
}

fn core() -> TwinCore {
    TwinCore::new("auv1", PlantConfig::preset(Preset::Paper), "run", true)
}

#[test]
fn a_command_for_the_current_state_is_taken_others_are_counted() {
    let mut c = core();
    let t0 = Instant::now();
    let st = c.state(t0);
    assert_eq!((st.k, st.run_id.as_str()), (0, "run"));
    assert!(st.limits.is_some(), "limits go out at k = 0");
    let now = t0 + Duration::from_micros(250);
    assert_eq!(
        c.on_command(&cmd("run", 0, 10.0, "a"), now),
        Command::Current(10.0)
    );
    c.step(Some(10.0));
    assert_eq!(c.k(), 1);
    // For the previous step (held, not stale), and of another run.
    assert_eq!(
        c.on_command(&cmd("run", 0, 10.0, "a"), now),
        Command::Previous
    );
    assert_eq!(
        c.on_command(&cmd("old", 1, 10.0, "a"), now),
        Command::OtherRun
    );
    c.step(Some(10.0));
    // Two steps old: stale.
    assert_eq!(c.on_command(&cmd("run", 0, 10.0, "a"), now), Command::Stale);
    let r = c.report();
    assert_eq!(r.stale_commands, 2);
    assert_eq!(r.conflicts, 0, "the same source twice is no conflict");
    assert_eq!(r.latency.count(), 1);
    assert!(
        (r.latency_us_p50 - 250.0).abs() < 10.0,
        "{}",
        r.latency_us_p50
    );
    assert_eq!(r.log.len(), 2);
    assert_eq!(r.log[0].s, 10.0);
}

#[test]
fn after_a_stall_a_burst_of_old_commands_is_counted_stale_and_never_applied() {
    let mut c = core();
    let timeout = Duration::from_millis(30);
    let t0 = Instant::now();
    let ms = |n: u64| t0 + Duration::from_millis(n);
    // Steps 0..3 answered in time.
    for k in 0..3u64 {
        c.state(ms(10 * k));
        c.on_command(&cmd("run", k, 5.0, "a"), ms(10 * k + 1));
        c.tick(ms(10 * k + 10), timeout);
    }
    // A stall: no command for steps 3..7; the held one runs out, the failsafe steps.
    for k in 3..7u64 {
        c.state(ms(10 * k));
        c.tick(ms(10 * k + 10), timeout);
    }
    assert_eq!(c.k(), 7);
    let before = c.report().stale_commands;
    // The stalled commands for steps 3..=5 arrive at once, fresh in time.
    c.state(ms(70));
    for k in 3..=5u64 {
        assert_eq!(
            c.on_command(&cmd("run", k, 20.0, "a"), ms(71)),
            Command::Stale,
            "k = {k}"
        );
    }
    c.tick(ms(75), timeout);
    let r = c.report();
    assert_eq!(r.stale_commands - before, 3);
    let last = r.log.last().unwrap();
    assert!(last.failsafe, "no command answers step 7 or 6: {last:?}");
    assert!(
        r.log.iter().all(|row| row.s <= 5.0),
        "a stale command was applied: {:?}",
        r.log
    );
    // The one for the previous step (6) is still taken at the next tick.
    c.state(ms(80));
    assert_eq!(
        c.on_command(&cmd("run", 7, 4.0, "a"), ms(81)),
        Command::Previous
    );
    c.tick(ms(85), timeout);
    assert_eq!(c.plant().s_applied(), 4.0);
}

#[test]
fn two_sources_answering_one_step_are_a_conflict_counted_once() {
    let mut c = core();
    let now = Instant::now();
    c.state(now);
    assert_eq!(
        c.on_command(&cmd("run", 0, 5.0, "a"), now),
        Command::Current(5.0)
    );
    c.step(Some(5.0));
    c.state(now);
    // A second controller answers step 0 too (twice), then step 1 first.
    assert_eq!(
        c.on_command(&cmd("run", 0, 7.0, "b"), now),
        Command::Previous
    );
    assert_eq!(
        c.on_command(&cmd("run", 0, 7.0, "b"), now),
        Command::Previous
    );
    assert_eq!(
        c.on_command(&cmd("run", 1, 7.0, "b"), now),
        Command::Current(7.0)
    );
    c.step(Some(7.0));
    // A handover: from step 2 only b answers; no conflict.
    c.state(now);
    c.on_command(&cmd("run", 2, 7.0, "b"), now);
    let r = c.report();
    assert_eq!(r.conflicts, 1);
}

#[test]
fn the_failsafe_ramps_to_zero_within_the_rate_limit_and_clamps_are_counted() {
    let mut c = core();
    let l = Limits::PAPER;
    let t0 = Instant::now();
    c.state(t0);
    // Outside the rate limit: clamped to +20.
    c.on_command(&cmd("run", 0, 45.0, "a"), t0);
    c.step(Some(45.0));
    assert_eq!(c.plant().s_applied(), 20.0);
    c.state(t0);
    assert!(!c.due(t0 + Duration::from_millis(499), Duration::from_millis(500)));
    assert!(c.due(t0 + Duration::from_millis(500), Duration::from_millis(500)));
    let mut prev = 20.0;
    for _ in 0..3 {
        c.time_out();
        let s = c.plant().s_applied();
        assert!(l.admits(s, prev) && s.abs() <= prev.abs());
        prev = s;
    }
    assert_eq!(prev, 0.0);
    let r = c.report();
    assert_eq!((r.clamped, r.failsafe_steps, r.late_commands), (1, 3, 3));
    assert_eq!(r.failsafe_after_model, 3, "commands came from a model");
    assert!(r.log[1..].iter().all(|row| row.failsafe));
}

#[test]
fn realtime_ticks_hold_the_newest_command_until_the_timeout() {
    let mut c = core();
    let timeout = Duration::from_millis(30);
    let t0 = Instant::now();
    c.state(t0);
    c.on_command(&cmd("run", 0, 8.0, "a"), t0 + Duration::from_millis(1));
    c.tick(t0 + Duration::from_millis(10), timeout);
    assert_eq!(c.plant().s_applied(), 8.0);
    c.state(t0 + Duration::from_millis(10));
    // No command for step 1: late, the held one applies while fresh.
    c.tick(t0 + Duration::from_millis(20), timeout);
    assert_eq!(c.plant().s_applied(), 8.0);
    c.state(t0 + Duration::from_millis(20));
    // Past the timeout: the failsafe.
    c.tick(t0 + Duration::from_millis(40), timeout);
    assert_eq!(c.plant().s_applied(), 0.0);
    let r = c.report();
    assert_eq!(r.late_commands, 2);
    assert_eq!(r.failsafe_steps, 1);
}

#[test]
fn vehicles_of_a_fleet_get_their_own_plant_from_the_seed_and_id() {
    let mut base = PlantConfig::preset(Preset::Paper);
    base.events = vec![
        Event {
            at: 1.0,
            parameter: EventParameter::Drag,
            scale: 1.5,
            vehicles: None,
        },
        Event {
            at: 2.0,
            parameter: EventParameter::Mass,
            scale: 1.2,
            vehicles: Some(vec!["auv2".into()]),
        },
    ];
    let a = base.for_vehicle("auv1", 0.2);
    let b = base.for_vehicle("auv2", 0.2);
    assert_eq!(
        a,
        base.for_vehicle("auv1", 0.2),
        "same seed and id, same plant"
    );
    assert_ne!(a.seed, b.seed, "each vehicle draws its own noise");
    assert_ne!(a.vehicle.drag, b.vehicle.drag);
    for (cfg, nominal) in [(&a, &base), (&b, &base)] {
        for (x, x0) in [
            (cfg.vehicle.drag, nominal.vehicle.drag),
            (cfg.vehicle.alpha1, nominal.vehicle.alpha1),
            (cfg.vehicle.mass, nominal.vehicle.mass),
        ] {
            let f = x / x0;
            assert!((0.8..=1.2).contains(&f), "factor {f}");
        }
        // Thrust scales as a whole.
        assert!(
            (cfg.vehicle.alpha2 / nominal.vehicle.alpha2
                - cfg.vehicle.alpha1 / nominal.vehicle.alpha1)
                .abs()
                < 1e-12
        );
        cfg.validate("test").unwrap();
    }
    // Without spread only the seed differs.
    let c = base.for_vehicle("auv1", 0.0);
    assert_eq!(c.vehicle, base.vehicle);
    // Events for every vehicle, and one for auv2 only.
    assert_eq!(a.events.len(), 1);
    assert_eq!(b.events.len(), 2);
    assert!(PlantConfig::check_spread(0.95).is_err());
    assert!(PlantConfig::check_spread(f64::NAN).is_err());
}

#[test]
fn an_event_naming_a_bad_vehicle_is_a_config_error() {
    let text = r#"
        preset = "paper"
        [[events]]
        at = 1.0
        parameter = "drag"
        scale = 1.5
        vehicles = ["auv/1"]
    "#;
    let e = PlantConfig::from_toml_str(text, "plant.toml")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("events[0].vehicles") && e.contains("auv/1"),
        "{e}"
    );
}

#[test]
fn a_twin_restarted_mid_mission_continues_the_step_numbering() {
    let mut c = TwinCore::starting_at(
        "auv1",
        PlantConfig::preset(Preset::Paper),
        "run2",
        true,
        2501,
    );
    let now = Instant::now();
    let st = c.state(now);
    assert_eq!(st.k, 2501);
    assert!((st.t - 25.01).abs() < 1e-9, "t = k·dt: {}", st.t);
    assert_eq!(
        c.on_command(&cmd("run2", 2501, 3.0, "a"), now),
        Command::Current(3.0)
    );
    c.step(Some(3.0));
    let r = c.report();
    assert_eq!((r.steps, r.log[0].k), (1, 2501));
}

#[test]
fn a_late_command_is_told_from_a_lost_one() {
    let mut c = core();
    let t0 = Instant::now();
    let ms = |n: u64| t0 + Duration::from_millis(n);
    let timeout = Duration::from_millis(500);
    // Step 0 answered in time.
    c.state(ms(0));
    c.on_command(&cmd("run", 0, 1.0, "a"), ms(1));
    c.tick(ms(10), timeout);
    // Step 1: its command comes after the tick, during step 2 (twice: one
    // arrival counts once).
    c.state(ms(10));
    c.tick(ms(20), timeout);
    c.state(ms(20));
    assert_eq!(
        c.on_command(&cmd("run", 1, 2.0, "a"), ms(21)),
        Command::Previous
    );
    c.on_command(&cmd("run", 1, 2.0, "a"), ms(22));
    c.on_command(&cmd("run", 2, 2.0, "a"), ms(23));
    c.tick(ms(30), timeout);
    // Steps 3, 4 and 5: none answered; 3's command comes during step 5.
    for t in [30, 40] {
        c.state(ms(t));
        c.tick(ms(t + 10), timeout);
    }
    c.state(ms(50));
    assert_eq!(
        c.on_command(&cmd("run", 3, 2.0, "a"), ms(51)),
        Command::Stale
    );
    c.tick(ms(60), timeout);
    let r = c.report();
    assert_eq!(
        r.late_commands, 4,
        "steps 1, 3, 4 and 5 unanswered at their tick"
    );
    assert_eq!(
        r.late_arrived, 1,
        "only step 1's command came during the next step"
    );
    assert_eq!(r.late_steps, [1, 3, 4, 5], "when the late commands came");
    assert_eq!(r.stale_commands, 1);

    // Lockstep: a command after its timeout, during the failsafe step.
    let mut c = core();
    c.state(ms(0));
    c.time_out();
    c.state(ms(500));
    assert_eq!(
        c.on_command(&cmd("run", 0, 1.0, "a"), ms(501)),
        Command::Previous
    );
    let r = c.report();
    assert_eq!((r.late_commands, r.late_arrived), (1, 1));
    assert_eq!(r.late_steps, [0]);
}

#[test]
fn late_steps_are_kept_up_to_a_bound_and_counted_past_it() {
    let mut c = core();
    let t0 = Instant::now();
    let n = auvtwin_twin::LATE_STEPS_KEPT as u64 + 5;
    for k in 0..n {
        c.state(t0);
        c.time_out();
        assert_eq!(c.k(), k + 1);
    }
    let r = c.report();
    assert_eq!(r.late_commands, n);
    assert_eq!(r.late_steps.len(), auvtwin_twin::LATE_STEPS_KEPT);
    assert_eq!(r.late_steps[..3], [0, 1, 2]);
}
