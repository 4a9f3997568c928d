//! The twin's per-vehicle core without a network or a runtime, driven as
//! its driver drives it (inputs and timeouts in, outputs and deadlines
//! out): commands, stale and foreign ones, two sources on one step, the
//! lockstep rule, the failsafe deadline, the step limit, realtime ticks and
//! their phase, and each vehicle's own plant in a fleet.

use std::time::{Duration, Instant};

use auvtwin_domain::Limits;
use auvtwin_twin::{
    Clock, ClockSettings, Event, EventParameter, PlantConfig, Preset, TwinCore, TwinInput,
    TwinOutput,
};
use auvtwin_wire::{CommandMode, DecodeError, RpmMsg, StateMsg, VehicleCore, SCHEMA};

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

const TIMEOUT: Duration = Duration::from_millis(30);

fn settings(clock: Clock) -> ClockSettings {
    ClockSettings {
        clock,
        command_timeout: TIMEOUT,
        period: Duration::from_millis(10),
        ..ClockSettings::lockstep(0.01)
    }
}

fn core(clock: Clock) -> TwinCore {
    core_with(settings(clock))
}

fn core_with(clock: ClockSettings) -> TwinCore {
    TwinCore::new(
        "auv1",
        PlantConfig::preset(Preset::Paper),
        "run",
        clock,
        Duration::ZERO,
    )
}

/// Everything the core has to send.
fn outputs(c: &mut TwinCore) -> Vec<TwinOutput> {
    std::iter::from_fn(|| c.poll_output()).collect()
}

/// The states among the core's outputs.
fn states(c: &mut TwinCore) -> Vec<StateMsg> {
    outputs(c)
        .into_iter()
        .filter_map(|o| match o {
            TwinOutput::State(s) => Some(s),
            TwinOutput::Finished => None,
        })
        .collect()
}

fn send(c: &mut TwinCore, m: RpmMsg, at: Instant) -> Vec<StateMsg> {
    c.handle_input(TwinInput::Command(m), at);
    states(c)
}

/// Realtime: fires every tick due by `at`, as the driver does (one call
/// per due tick), and returns the states they published.
fn tick_until(c: &mut TwinCore, at: Instant) -> Vec<StateMsg> {
    let mut out = Vec::new();
    while c.poll_timeout().is_some_and(|d| d <= at) {
        c.handle_timeout(at);
        out.extend(states(c));
    }
    out
}

#[test]
fn lockstep_steps_on_the_command_for_the_current_state_and_counts_the_others() {
    let mut c = core(Clock::Lockstep);
    let t0 = Instant::now();
    assert_eq!(c.poll_timeout(), None, "no deadline before the start");
    c.handle_input(TwinInput::Start, t0);
    let st = states(&mut c);
    assert_eq!(st.len(), 1);
    assert_eq!((st[0].k, st[0].run_id.as_str()), (0, "run"));
    assert!(st[0].limits.is_some(), "limits go out at k = 0");
    assert_eq!(
        c.poll_timeout(),
        Some(t0 + TIMEOUT),
        "the failsafe deadline"
    );
    let now = t0 + Duration::from_micros(250);
    // The command for step 0 steps the plant and publishes step 1.
    let st = send(&mut c, cmd("run", 0, 10.0, "a"), now);
    assert_eq!(st.iter().map(|s| s.k).collect::<Vec<_>>(), [1]);
    assert_eq!(st[0].s, 10.0);
    assert_eq!(c.poll_timeout(), Some(now + TIMEOUT), "a new deadline");
    // For the previous step (not stale, no step), and of another run.
    assert!(send(&mut c, cmd("run", 0, 10.0, "a"), now).is_empty());
    assert!(send(&mut c, cmd("old", 1, 10.0, "a"), now).is_empty());
    let later = now + Duration::from_micros(250);
    assert_eq!(send(&mut c, cmd("run", 1, 10.0, "a"), later)[0].k, 2);
    // Two steps old: stale, never applied.
    assert!(send(&mut c, cmd("run", 0, 99.0, "a"), later).is_empty());
    c.handle_input(
        TwinInput::Rejected(DecodeError::Schema {
            got: 9,
            expected: 1,
        }),
        later,
    );
    let r = c.report();
    assert_eq!(r.stats.stale_commands, 2);
    assert_eq!(r.stats.previous_step_commands, 1);
    assert_eq!(r.stats.commands, 5, "every command is counted as received");
    assert_eq!(r.stats.conflicts, 0, "the same source twice is no conflict");
    assert_eq!((r.stats.steps, r.rejected, r.misrouted), (2, 1, 0));
    assert_eq!(r.latency.count(), 2);
    assert!(
        (r.latency_us_p50 - 250.0).abs() < 10.0,
        "{}",
        r.latency_us_p50
    );
    assert_eq!(r.log.len(), 2);
    assert_eq!(r.log[0].s, 10.0);
}

#[test]
fn the_lockstep_failsafe_fires_at_its_deadline_and_ramps_to_zero_within_the_rate_limit() {
    let mut c = core(Clock::Lockstep);
    let l = Limits::PAPER;
    let t0 = Instant::now();
    c.handle_input(TwinInput::Start, t0);
    states(&mut c);
    // Outside the rate limit: clamped to +20.
    let st = send(&mut c, cmd("run", 0, 45.0, "a"), t0);
    assert_eq!(st[0].s, 20.0);
    // Not due yet: a timeout called early does nothing.
    c.handle_timeout(t0 + TIMEOUT - Duration::from_millis(1));
    assert!(outputs(&mut c).is_empty());
    let mut prev = 20.0;
    let mut at = t0;
    for _ in 0..3 {
        at = c.poll_timeout().expect("a deadline");
        c.handle_timeout(at);
        let st = states(&mut c);
        assert_eq!(st.len(), 1);
        assert!(st[0].failsafe);
        let s = st[0].s;
        assert!(l.admits(s, prev) && s.abs() <= prev.abs());
        prev = s;
    }
    assert_eq!(prev, 0.0);
    assert_eq!(at, t0 + TIMEOUT * 3);
    let r = c.report();
    let s = r.stats;
    assert_eq!((s.clamped, s.failsafe_steps, s.late_commands), (1, 3, 3));
    assert_eq!(s.failsafe_after_model, 3, "commands came from a model");
    assert!(r.log[1..].iter().all(|row| row.failsafe));
}

#[test]
fn the_step_limit_ends_the_vehicle_after_its_last_state() {
    let mut c = core_with(ClockSettings {
        steps: Some(2),
        first_step: 10,
        ..settings(Clock::Lockstep)
    });
    let t0 = Instant::now();
    c.handle_input(TwinInput::Start, t0);
    assert_eq!(states(&mut c)[0].k, 10);
    send(&mut c, cmd("run", 10, 1.0, "a"), t0);
    c.handle_input(TwinInput::Command(cmd("run", 11, 1.0, "a")), t0);
    let out = outputs(&mut c);
    assert!(
        matches!(&out[..], [TwinOutput::State(s), TwinOutput::Finished] if s.k == 12),
        "{out:?}"
    );
    assert!(c.is_finished());
    assert_eq!(c.poll_timeout(), None, "no failsafe after the end");
    // A command after the end steps nothing.
    assert!(send(&mut c, cmd("run", 12, 1.0, "a"), t0).is_empty());
    assert_eq!(c.report().stats.steps, 2);
}

#[test]
fn realtime_ticks_at_their_phase_and_hold_the_newest_command_until_the_timeout() {
    let phase = Duration::from_micros(500);
    let mut c = TwinCore::new(
        "auv1",
        PlantConfig::preset(Preset::Paper),
        "run",
        settings(Clock::Realtime),
        phase,
    );
    let t0 = Instant::now();
    let ms = |n: u64| t0 + Duration::from_millis(n) + phase;
    c.handle_input(TwinInput::Start, t0);
    assert!(
        outputs(&mut c).is_empty(),
        "realtime publishes at its first tick"
    );
    assert_eq!(c.poll_timeout(), Some(t0 + phase), "tick 0 at the phase");
    // Tick 0 publishes step 0 without stepping.
    assert_eq!(tick_until(&mut c, ms(0))[0].k, 0);
    assert_eq!(c.poll_timeout(), Some(ms(10)));
    assert!(send(&mut c, cmd("run", 0, 8.0, "a"), ms(1)).is_empty());
    let st = tick_until(&mut c, ms(10));
    assert_eq!((st[0].k, st[0].s), (1, 8.0));
    // No command for step 1: late; the held one applies while fresh.
    assert_eq!(tick_until(&mut c, ms(20))[0].s, 8.0);
    // Past the timeout: the failsafe. Ticks 3 and 4, fired late at 40 ms
    // one after the other, both find the held command too old.
    let st = tick_until(&mut c, ms(40));
    assert_eq!(st.len(), 2, "ticks 3 and 4, one after the other");
    assert!(st.iter().all(|s| s.failsafe));
    assert_eq!(st[1].s, 0.0);
    let r = c.report();
    assert_eq!(r.stats.late_commands, 3);
    assert_eq!(r.stats.failsafe_steps, 2);
    assert_eq!(r.tick_lag.all.count(), 4);
}

#[test]
fn after_a_stall_a_burst_of_old_commands_is_counted_stale_and_never_applied() {
    let mut c = core(Clock::Realtime);
    let t0 = Instant::now();
    let ms = |n: u64| t0 + Duration::from_millis(n);
    c.handle_input(TwinInput::Start, t0);
    tick_until(&mut c, ms(0));
    // Steps 0..3 answered in time.
    for k in 0..3u64 {
        send(&mut c, cmd("run", k, 5.0, "a"), ms(10 * k + 1));
        tick_until(&mut c, ms(10 * k + 10));
    }
    // A stall: no command for steps 3..7; the held one runs out, the failsafe steps.
    tick_until(&mut c, ms(70));
    assert_eq!(c.k(), 7);
    let before = c.stats().stale_commands;
    // The stalled commands for steps 3..=5 arrive at once, fresh in time.
    for k in 3..=5u64 {
        send(&mut c, cmd("run", k, 20.0, "a"), ms(71));
    }
    tick_until(&mut c, ms(80));
    let r = c.report();
    assert_eq!(r.stats.stale_commands - before, 3);
    let last = r.log.last().unwrap();
    assert!(last.failsafe, "no command answers step 7 or 6: {last:?}");
    assert!(
        r.log.iter().all(|row| row.s <= 5.0),
        "a stale command was applied: {:?}",
        r.log
    );
    // The one for the previous step (7) is still taken at the next tick.
    send(&mut c, cmd("run", 7, 4.0, "a"), ms(81));
    tick_until(&mut c, ms(90));
    assert_eq!(c.plant().s_applied(), 4.0);
}

#[test]
fn two_sources_answering_one_step_are_a_conflict_counted_once() {
    let mut c = core(Clock::Lockstep);
    let now = Instant::now();
    c.handle_input(TwinInput::Start, now);
    send(&mut c, cmd("run", 0, 5.0, "a"), now);
    // A second controller answers step 0 too (twice), then step 1 first.
    send(&mut c, cmd("run", 0, 7.0, "b"), now);
    send(&mut c, cmd("run", 0, 7.0, "b"), now);
    assert_eq!(send(&mut c, cmd("run", 1, 7.0, "b"), now)[0].s, 7.0);
    // A handover: from step 2 only b answers; no conflict.
    send(&mut c, cmd("run", 2, 7.0, "b"), now);
    assert_eq!(c.report().stats.conflicts, 1);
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
    let mut c = core_with(ClockSettings {
        first_step: 2501,
        ..settings(Clock::Lockstep)
    });
    let now = Instant::now();
    c.handle_input(TwinInput::Start, now);
    let st = states(&mut c);
    assert_eq!(st[0].k, 2501);
    assert!((st[0].t - 25.01).abs() < 1e-9, "t = k·dt: {}", st[0].t);
    assert_eq!(send(&mut c, cmd("run", 2501, 3.0, "a"), now)[0].k, 2502);
    let r = c.report();
    assert_eq!((r.stats.steps, r.log[0].k), (1, 2501));
}

#[test]
fn a_late_command_is_told_from_a_lost_one() {
    let mut c = TwinCore::new(
        "auv1",
        PlantConfig::preset(Preset::Paper),
        "run",
        ClockSettings {
            command_timeout: Duration::from_millis(500),
            ..settings(Clock::Realtime)
        },
        Duration::ZERO,
    );
    let t0 = Instant::now();
    let ms = |n: u64| t0 + Duration::from_millis(n);
    c.handle_input(TwinInput::Start, t0);
    tick_until(&mut c, ms(0));
    // Step 0 answered in time.
    send(&mut c, cmd("run", 0, 1.0, "a"), ms(1));
    tick_until(&mut c, ms(10));
    // Step 1: its command comes after the tick, during step 2 (twice: one
    // arrival counts once).
    tick_until(&mut c, ms(20));
    send(&mut c, cmd("run", 1, 2.0, "a"), ms(21));
    send(&mut c, cmd("run", 1, 2.0, "a"), ms(22));
    send(&mut c, cmd("run", 2, 2.0, "a"), ms(23));
    tick_until(&mut c, ms(30));
    // Steps 3, 4 and 5: none answered; 3's command comes during step 5.
    tick_until(&mut c, ms(50));
    send(&mut c, cmd("run", 3, 2.0, "a"), ms(51));
    tick_until(&mut c, ms(60));
    let r = c.report();
    assert_eq!(
        r.stats.late_commands, 4,
        "steps 1, 3, 4 and 5 unanswered at their tick"
    );
    assert_eq!(
        r.stats.late_arrived, 1,
        "only step 1's command came during the next step"
    );
    assert_eq!(r.late_steps, [1, 3, 4, 5], "when the late commands came");
    assert_eq!(r.stats.stale_commands, 1);

    // Lockstep: a command after its timeout, during the failsafe step.
    let mut c = core(Clock::Lockstep);
    c.handle_input(TwinInput::Start, ms(0));
    assert_eq!(states(&mut c)[0].k, 0);
    c.handle_timeout(ms(30));
    assert_eq!(states(&mut c)[0].k, 1, "the failsafe step");
    assert!(send(&mut c, cmd("run", 0, 1.0, "a"), ms(31)).is_empty());
    let r = c.report();
    assert_eq!((r.stats.late_commands, r.stats.late_arrived), (1, 1));
    assert_eq!(r.late_steps, [0]);
}

#[test]
fn late_steps_are_kept_up_to_a_bound_and_counted_past_it() {
    let mut c = core(Clock::Lockstep);
    let t0 = Instant::now();
    c.handle_input(TwinInput::Start, t0);
    let n = auvtwin_twin::LATE_STEPS_KEPT as u64 + 5;
    for k in 0..n {
        let due = c.poll_timeout().unwrap();
        c.handle_timeout(due);
        assert_eq!(c.k(), k + 1);
    }
    let r = c.report();
    assert_eq!(r.stats.late_commands, n);
    assert_eq!(r.late_steps.len(), auvtwin_twin::LATE_STEPS_KEPT);
    assert_eq!(r.late_steps[..3], [0, 1, 2]);
}
