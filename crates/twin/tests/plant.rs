//! Plant core tests: integrator order, steady state, events, determinism, config.

use std::path::Path;

use auvtwin_twin::{
    event_step, rk4, steady_speed, vdot, Event, EventParameter, Plant, PlantConfig, Preset, Scales,
};

/// Integrates 1 s from v0 = 0.3 under s = 30 with step dt.
fn integrate(cfg: &PlantConfig, dt: f64) -> f64 {
    let steps = (1.0 / dt).round() as usize;
    let mut v = 0.3;
    for _ in 0..steps {
        v = rk4(&cfg.vehicle, &Scales::default(), v, 30.0, 0.0, dt);
    }
    v
}

#[test]
fn rk4_converges_at_fourth_order() {
    let cfg = PlantConfig::preset(Preset::Paper);
    let reference = integrate(&cfg, 1e-4);
    // Coarse steps so that the error stands well above rounding.
    let e1 = (integrate(&cfg, 0.2) - reference).abs();
    let e2 = (integrate(&cfg, 0.1) - reference).abs();
    let e3 = (integrate(&cfg, 0.05) - reference).abs();
    let r1 = e1 / e2;
    let r2 = e2 / e3;
    assert!(
        (12.0..20.0).contains(&r1),
        "error ratio {r1} (e1 {e1}, e2 {e2})"
    );
    assert!(
        (12.0..20.0).contains(&r2),
        "error ratio {r2} (e2 {e2}, e3 {e3})"
    );
}

#[test]
fn steady_speed_is_the_root_of_the_force_balance() {
    for preset in [Preset::Paper, Preset::Lrauv] {
        let cfg = PlantConfig::preset(preset);
        for s in [-40.0, -3.0, 2.5, 10.0, 50.0] {
            let vs = steady_speed(&cfg.vehicle, &Scales::default(), s);
            let residual = vdot(&cfg.vehicle, &Scales::default(), vs, s, 0.0);
            assert!(
                residual.abs() < 1e-10,
                "{preset:?} s={s}: v̇(v_ss) = {residual}"
            );
            // And the simulated plant settles there.
            let mut p = Plant::new(PlantConfig {
                v0: 0.0,
                ..cfg.clone()
            });
            // Drag linearised at v_ss gives the slowest time constant; 30 of them.
            let tau =
                (cfg.vehicle.mass - cfg.vehicle.added_mass) / (2.0 * -cfg.vehicle.drag * vs.abs());
            for _ in 0..(30.0 * tau / cfg.dt) as usize {
                p.step(s);
            }
            assert!(
                (p.v_true() - vs).abs() < 1e-6 * vs.abs().max(1.0),
                "{preset:?} s={s}: plant {} vs root {vs}",
                p.v_true()
            );
        }
    }
}

#[test]
fn scenario_event_takes_effect_at_its_step() {
    let mut cfg = PlantConfig::preset(Preset::Paper);
    cfg.events = vec![Event {
        at: 0.25,
        parameter: EventParameter::Drag,
        scale: 1.6,
        vehicles: None,
    }];
    assert_eq!(event_step(0.25, 0.01), 25);
    assert_eq!(event_step(0.255, 0.01), 26);
    let mut with = Plant::new(cfg.clone());
    let mut without = Plant::new(PlantConfig {
        events: vec![],
        ..cfg.clone()
    });
    for k in 0..40u64 {
        let rw = with.step(20.0);
        let ro = without.step(20.0);
        if k < 25 {
            assert_eq!(rw.v_true, ro.v_true, "step {k} differs before the event");
            assert!(rw.events.is_empty());
        } else if k == 25 {
            assert_eq!(rw.events.len(), 1, "event should fire on step 25");
            assert!(rw.v_true < ro.v_true, "more drag must slow the vehicle");
        } else {
            assert!(rw.events.is_empty());
        }
    }
    assert_eq!(with.scales().drag, 1.6);
}

#[test]
fn thrust_and_mass_events_change_the_steady_state_and_the_response() {
    let cfg = PlantConfig::preset(Preset::Paper);
    let nominal = steady_speed(&cfg.vehicle, &Scales::default(), 10.0);
    let worn = steady_speed(
        &cfg.vehicle,
        &Scales {
            thrust: 0.7,
            ..Scales::default()
        },
        10.0,
    );
    assert!(worn < nominal);
    let heavy = vdot(
        &cfg.vehicle,
        &Scales {
            mass: 1.3,
            ..Scales::default()
        },
        0.0,
        10.0,
        0.0,
    );
    assert!(heavy < vdot(&cfg.vehicle, &Scales::default(), 0.0, 10.0, 0.0));
}

#[test]
fn same_seed_same_trajectory_bit_for_bit() {
    let mut cfg = PlantConfig::preset(Preset::Paper);
    cfg.noise.speed_std = 0.01;
    cfg.disturbance.std = 2.0;
    cfg.disturbance.amplitude = 1.0;
    cfg.seed = 99;
    let run = |cfg: &PlantConfig| {
        let mut p = Plant::new(cfg.clone());
        (0..500)
            .map(|k| {
                let r = p.step(((k % 37) as f64 - 18.0) * 2.0);
                (r.v.to_bits(), r.v_true.to_bits())
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(run(&cfg), run(&cfg));
    let other = PlantConfig {
        seed: 100,
        ..cfg.clone()
    };
    assert_ne!(run(&cfg), run(&other));
}

#[test]
fn shipped_example_configs_load() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let paper = PlantConfig::from_toml_file(&dir.join("plant-paper.toml")).unwrap();
    assert_eq!(paper, PlantConfig::preset(Preset::Paper));
    let lrauv = PlantConfig::from_toml_file(&dir.join("plant-lrauv.toml")).unwrap();
    assert_eq!(lrauv.dt, 0.1);
    assert_eq!(lrauv.vehicle.alpha1, 0.004422);
    assert_eq!(lrauv.limits.s_max, 150.0);
}

#[test]
fn toml_overrides_a_preset_and_bad_values_are_named() {
    let cfg = PlantConfig::from_toml_str(
        "preset = \"lrauv\"\nseed = 5\n[vehicle]\nmass = 160.0\n[[events]]\nat = 3.0\nparameter = \"thrust\"\nscale = 0.5\n",
        "x.toml",
    )
    .unwrap();
    assert_eq!(cfg.vehicle.mass, 160.0);
    assert_eq!(cfg.vehicle.alpha1, 0.004422);
    assert_eq!(cfg.seed, 5);
    assert_eq!(cfg.events.len(), 1);

    let e = PlantConfig::from_toml_str("dt = -1.0\n", "x.toml")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("x.toml") && e.contains("dt") && e.contains("-1"),
        "{e}"
    );
    let e = PlantConfig::from_toml_str("[limits]\ns_min = 10.0\n", "x.toml")
        .unwrap_err()
        .to_string();
    assert!(e.contains("limits.s_min") && e.contains("10"), "{e}");
    let e = PlantConfig::from_toml_str("[vehicle]\nmas = 1.0\n", "x.toml")
        .unwrap_err()
        .to_string();
    assert!(e.contains("mas"), "{e}");
    let e = PlantConfig::from_toml_str("preset = \"sub\"\n", "x.toml")
        .unwrap_err()
        .to_string();
    assert!(e.contains("sub"), "{e}");
    let e = PlantConfig::from_toml_str(
        "[[events]]\nat = 1.0\nparameter = \"drag\"\nscale = -2.0\n",
        "x.toml",
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("events[0].scale"), "{e}");
    let e = PlantConfig::from_toml_str("[vehicle]\ndrag = 3.0\n", "x.toml")
        .unwrap_err()
        .to_string();
    assert!(e.contains("vehicle.drag"), "{e}");
}

#[test]
fn each_generated_trajectory_draws_its_own_noise() {
    let mut cfg = auvtwin_twin::PlantConfig::preset(auvtwin_twin::Preset::Paper);
    cfg.noise.speed_std = 0.01;
    // No input and v0 = 0: trajectories differ only by their noise.
    let design = auvtwin_twin::RandomDesign {
        trajectories: 3,
        steps: 50,
        s_amp: 0.0,
        v0_amp: 0.0,
        seed: 1,
    };
    let mut eps = Vec::new();
    auvtwin_twin::random_episodes(&cfg, &design, |e| eps.push(e.v));
    assert_ne!(
        eps[0], eps[1],
        "trajectories 0 and 1 share one noise sequence"
    );
    assert_ne!(eps[1], eps[2]);
    let mut again = Vec::new();
    auvtwin_twin::random_episodes(&cfg, &design, |e| again.push(e.v));
    assert_eq!(eps, again, "the same seed gives the same data");
}
