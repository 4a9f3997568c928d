//! The bridge core against a vehicle's odometry and a controller's
//! commands, with no Zenoh: its step numbering on the vehicle's clock, the
//! clamp, the failsafe and every refusal.

use std::time::{Duration, Instant};

use auvtwin_domain::Limits;
use auvtwin_ros2::{BridgeCore, BridgeInput, BridgeOutput, BridgeSettings, OdometryRefusal};
use auvtwin_wire::{CommandMode, RpmMsg, StateMsg, VehicleCore, SCHEMA};

const DT: f64 = 0.1;

fn limits() -> Limits {
    Limits {
        s_min: -20.0,
        s_max: 20.0,
        ds_min: -2.0,
        ds_max: 2.0,
    }
}

fn core() -> BridgeCore {
    let mut s = BridgeSettings::new("tethys", "r1", DT, limits());
    s.command_scale = 0.5;
    s.validate().unwrap();
    BridgeCore::new(s)
}

/// Odometry stamped `tau` (vehicle s) arriving at `now`; its outputs.
fn odom(c: &mut BridgeCore, tau: f64, speed: f64, now: Instant) -> Vec<BridgeOutput> {
    c.handle_input(
        BridgeInput::Odometry {
            speed,
            stamp: Some(tau),
            arrived: 1e9,
        },
        now,
    );
    outputs(c)
}

fn outputs(c: &mut BridgeCore) -> Vec<BridgeOutput> {
    std::iter::from_fn(|| c.poll_output()).collect()
}

fn state(out: &[BridgeOutput]) -> &StateMsg {
    match out {
        [BridgeOutput::State(s)] => s,
        other => panic!("expected one state, got {other:?}"),
    }
}

fn rpm(k: u64, s: f64, source: &str) -> RpmMsg {
    RpmMsg {
        schema: SCHEMA,
        vehicle: "tethys".into(),
        run_id: "r1".into(),
        k,
        s,
        ds: 0.0,
        solve_us: 1.0,
        model_version: 1,
        mode: CommandMode::Mpc,
        r: Some(1.0),
        predicted: Vec::new(),
        source: source.into(),
    }
}

fn command(c: &mut BridgeCore, m: RpmMsg, now: Instant) -> Vec<BridgeOutput> {
    c.handle_input(BridgeInput::Command(m), now);
    outputs(c)
}

#[test]
fn states_follow_the_vehicles_clock_once_per_period() {
    let mut c = core();
    let t0 = Instant::now();
    let wall = |ms: u64| t0 + Duration::from_millis(ms);
    // A vehicle at a real-time factor of 4 (25 ms of wall time a period),
    // its odometry at 20 Hz of its own clock, stamps jittered.
    let st = state(&odom(&mut c, 100.0, 0.5, wall(0))).clone();
    assert_eq!((st.k, st.t, st.dt, st.s), (0, 0.0, DT, 0.0));
    assert_eq!(st.limits, Some(limits()), "limits go out at k = 0");
    assert!(
        odom(&mut c, 100.049, 0.51, wall(12)).is_empty(),
        "same period"
    );
    let st = state(&odom(&mut c, 100.1003, 0.52, wall(25))).clone();
    assert_eq!((st.k, st.v, st.limits), (1, 0.52, None));
    assert!(odom(&mut c, 100.151, 0.53, wall(37)).is_empty());
    // A gap of two periods: step 4 next, two skipped.
    let st = state(&odom(&mut c, 100.3998, 0.54, wall(100))).clone();
    assert_eq!(st.k, 4);
    let s = c.stats();
    assert_eq!(
        (s.states, s.decimated, s.skipped_periods, s.odometry),
        (3, 2, 2, 5)
    );
    // The wall period follows the real-time factor (25 ms, not 100).
    let p = c.wall_period().as_secs_f64();
    assert!(p < 0.08, "wall period {p}");
}

#[test]
fn a_command_goes_out_clamped_scaled_and_numbered() {
    let mut c = core();
    let t0 = Instant::now();
    odom(&mut c, 5.0, 0.0, t0);
    // 10 from 0 is past the rate limit of 2: 2 goes out, times the scale.
    let out = command(&mut c, rpm(0, 10.0, "ctl"), t0);
    assert_eq!(
        out,
        [BridgeOutput::Command {
            value: 1.0,
            s: 2.0,
            sequence: 1,
            failsafe: false
        }]
    );
    assert_eq!(c.stats().clamped, 1);
    // The next state carries the command sent.
    let st = state(&odom(&mut c, 5.1, 0.1, t0 + Duration::from_millis(100))).clone();
    assert_eq!((st.k, st.s), (1, 2.0));
    let out = command(&mut c, rpm(1, 3.0, "ctl"), t0);
    assert!(matches!(out[..], [BridgeOutput::Command { sequence: 2, s, .. }] if s == 3.0));
    assert_eq!((c.stats().commands, c.stats().clamped), (2, 1));
    assert_eq!(c.report().latency.count(), 2);
}

#[test]
fn stale_duplicate_conflicting_and_future_commands_are_dropped() {
    let mut c = core();
    let t0 = Instant::now();
    odom(&mut c, 0.0, 0.0, t0);
    odom(&mut c, 0.1, 0.0, t0 + Duration::from_millis(100));
    assert!(
        command(&mut c, rpm(0, 1.0, "a"), t0).is_empty(),
        "older step"
    );
    let mut other_run = rpm(1, 1.0, "a");
    other_run.run_id = "old".into();
    assert!(command(&mut c, other_run, t0).is_empty());
    assert!(
        command(&mut c, rpm(2, 1.0, "a"), t0).is_empty(),
        "not published"
    );
    assert_eq!(command(&mut c, rpm(1, 1.0, "a"), t0).len(), 1);
    assert!(command(&mut c, rpm(1, 1.0, "a"), t0).is_empty(), "again");
    assert!(
        command(&mut c, rpm(1, 1.5, "b"), t0).is_empty(),
        "another controller"
    );
    let s = c.stats();
    assert_eq!(
        (
            s.stale_commands,
            s.future_commands,
            s.duplicate_commands,
            s.conflicts,
            s.commands
        ),
        (2, 1, 1, 1, 1)
    );
}

/// A core whose first two steps (0.1 s apart from t0) were answered with
/// 2 and 4.
fn two_steps_answered() -> (BridgeCore, Instant) {
    let mut c = core();
    let t0 = Instant::now();
    odom(&mut c, 0.0, 0.0, t0);
    command(&mut c, rpm(0, 2.0, "a"), t0);
    odom(&mut c, 0.1, 0.0, t0 + Duration::from_millis(100));
    command(&mut c, rpm(1, 4.0, "a"), t0 + Duration::from_millis(100));
    (c, t0)
}

#[test]
fn a_silent_controller_gets_the_failsafe_ramp() {
    let (mut c, t0) = two_steps_answered();
    odom(&mut c, 0.2, 0.0, t0 + Duration::from_millis(200));
    // No answer to step 2: the failsafe two periods later, one rate step down.
    let due = c.poll_timeout().expect("a deadline");
    assert!(due <= t0 + Duration::from_millis(401), "{:?}", due - t0);
    c.handle_timeout(due);
    assert_eq!(
        outputs(&mut c),
        [BridgeOutput::Command {
            value: 1.0,
            s: 2.0,
            sequence: 3,
            failsafe: true
        }]
    );
    // Its late answer is dropped; the next state says the step was on the failsafe.
    assert!(command(&mut c, rpm(2, 4.0, "a"), due).is_empty());
    let st = state(&odom(&mut c, 0.3, 0.0, due)).clone();
    assert!(st.failsafe);
    assert_eq!(st.s, 2.0);
    let s = c.stats();
    assert_eq!(
        (s.failsafe_commands, s.late_commands, s.stale_commands),
        (1, 1, 1)
    );
}

#[test]
fn lost_odometry_ramps_the_propeller_down_every_period_until_it_returns() {
    let (mut c, t0) = two_steps_answered();
    let mut sent = Vec::new();
    let mut now = t0 + Duration::from_millis(100);
    while sent.len() < 3 {
        now = c.poll_timeout().unwrap();
        c.handle_timeout(now);
        for o in outputs(&mut c) {
            if let BridgeOutput::Command {
                s, failsafe: true, ..
            } = o
            {
                sent.push(s);
            }
        }
    }
    assert_eq!(sent, [2.0, 0.0, 0.0]);
    assert!(
        now >= t0 + Duration::from_millis(600),
        "lost after 5 periods"
    );
    assert_eq!(c.stats().odometry_lost, 1);
    // Back: the next period is a state again.
    assert_eq!(state(&odom(&mut c, 0.9, 0.0, now)).k, 9);
}

#[test]
fn bad_odometry_is_counted_and_changes_nothing() {
    let mut c = core();
    let t0 = Instant::now();
    odom(&mut c, 1.0, 0.0, t0);
    assert!(odom(&mut c, 1.1, f64::NAN, t0).is_empty());
    assert!(odom(&mut c, 1.0, 0.1, t0).is_empty(), "same stamp");
    assert_eq!(state(&odom(&mut c, 1.2, 0.2, t0)).k, 2);
    assert!(odom(&mut c, 1.15, 0.2, t0).is_empty(), "out of order");
    c.handle_input(
        BridgeInput::Refused(OdometryRefusal::WrongType {
            got: "geometry_msgs/msg/TwistStamped".into(),
            want: "nav_msgs/msg/Odometry".into(),
        }),
        t0,
    );
    c.handle_input(
        BridgeInput::Refused(OdometryRefusal::Undecodable("3 bytes".into())),
        t0,
    );
    let s = c.stats();
    assert_eq!(
        (
            s.not_finite,
            s.duplicates,
            s.out_of_order,
            s.wrong_type,
            s.undecodable,
            s.states
        ),
        (1, 1, 1, 1, 1, 2)
    );
    // A clock that goes back far is the vehicle restarting: a new run from step 0.
    let st = state(&odom(&mut c, 0.0, 0.0, t0)).clone();
    assert_eq!((st.k, st.run_id.as_str()), (0, "r1.1"));
    assert_eq!(c.stats().restarts, 1);
    // Commands while nobody subscribes the command topic are counted.
    c.handle_input(BridgeInput::Listeners(false), t0);
    let mut m = rpm(0, 1.0, "a");
    m.run_id = "r1.1".into();
    assert_eq!(command(&mut c, m, t0).len(), 1);
    assert_eq!(c.stats().commands_unheard, 1);
}

#[test]
fn settings_out_of_range_are_named() {
    let mut s = BridgeSettings::new("v", "r", 0.1, limits());
    s.command_scale = 0.0;
    assert!(s
        .validate()
        .unwrap_err()
        .to_string()
        .contains("command_scale"));
    let mut s = BridgeSettings::new("v", "r", -1.0, limits());
    assert!(s.validate().unwrap_err().to_string().contains("`dt` = -1"));
    s.dt = 0.1;
    s.odometry_timeout_periods = 0.5;
    assert!(s
        .validate()
        .unwrap_err()
        .to_string()
        .contains("odometry_timeout_periods"));
}
