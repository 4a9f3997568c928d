//! The certified active-set path agrees with clarabel on a corpus of
//! closed-loop QPs: 10 224 constrained steps recorded from seeded runs of the
//! true plant under the MPC (the paper's and the LRAUV's vehicles; the
//! paper's reference scaled to each vehicle, the same run with the hull
//! fouling and the propeller wearing mid-run, and random references;
//! Nh ∈ {10, 50, 100}; both input maps; with and without soft output
//! bounds).
//!
//! Each QP is solved again by the active-set path and by the reference:
//! clarabel at tolerances 1e-10, its answer made exact on the active set it
//! found (`QpPath::ClarabelPolished`). An interior-point answer alone is no
//! reference for the moves: at the controller's 1e-8 clarabel's first move is
//! off by up to 1e-1 at Nh = 100 along the QP's flat directions (its cost is
//! right to 1e-8), and still by 6e-5 at 1e-12. On every QP both solve, the
//! first moves agree within 1e-6 (the bound; in units of s: Δu scaled
//! by s_max / u(s_max), the scale the cost uses) and the MPC's costs within
//! 1e-8 relative; the pins below are tighter, to catch a regression.

mod common;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use auvtwin_controller::{Mpc, MpcSettings, Outcome, QpPath};
use auvtwin_domain::Reference;
use auvtwin_koopman::{InputMap, KoopmanModel};
use auvtwin_twin::{steady_speed, Event, EventParameter, Plant, PlantConfig, Preset, Scales};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Debug, Clone, Copy)]
enum Scenario {
    /// The paper's reference (0.5, 1.0, 0.2, −0.4 m/s for the paper's
    /// vehicle), scaled to the vehicle's top speed, repeating.
    Paper,
    /// The same, with the hull fouling (drag × 1.6) and the propeller
    /// wearing (thrust × 0.7) a third of the way in.
    Drift,
    /// Setpoints drawn from a seed, held 0.3–3 s each.
    Random(u64),
}

#[derive(Debug, Clone, Copy)]
struct Case {
    preset: Preset,
    map: InputMap,
    soft: bool,
    nh: usize,
    scenario: Scenario,
    quota: usize,
}

/// Per horizon, QPs recorded from each run.
fn quota(nh: usize) -> usize {
    match nh {
        10 => 300,
        50 => 84,
        _ => 42,
    }
}

fn cases() -> Vec<Case> {
    let mut out = Vec::new();
    let mut seed = 0;
    for nh in [100usize, 50, 10] {
        for preset in [Preset::Paper, Preset::Lrauv] {
            for map in [InputMap::Identity, InputMap::SignedSquare] {
                for soft in [false, true] {
                    for scenario in [Scenario::Paper, Scenario::Drift, Scenario::Random(seed)] {
                        out.push(Case {
                            preset,
                            map,
                            soft,
                            nh,
                            scenario,
                            quota: quota(nh),
                        });
                    }
                    seed += 1;
                }
            }
        }
    }
    out
}

/// One recorded QP: the linear term, the bounds of `A x ≤ b`, the constant.
struct Qp {
    q: Vec<f64>,
    b: Vec<f64>,
    c: f64,
}

/// Runs the closed loop of `case` and records its first `quota` constrained steps.
fn record(case: &Case, model: &KoopmanModel) -> (Mpc, Vec<Qp>) {
    let mut cfg = PlantConfig::preset(case.preset);
    let top = steady_speed(&cfg.vehicle, &Scales::default(), cfg.limits.s_max);
    let dt = cfg.dt;
    let reference = match case.scenario {
        Scenario::Paper | Scenario::Drift => Reference {
            points: [(0.0, 0.5), (2.0, 1.0), (4.0, 0.2), (6.0, -0.4)]
                .iter()
                .map(|&(t, v)| (t, v * top / 1.5))
                .collect(),
            period: Some(8.0),
        },
        Scenario::Random(seed) => {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut t = 0.0;
            let mut points = Vec::new();
            while t < 600.0 {
                points.push((t, rng.gen_range(-0.6..0.9) * top));
                t += rng.gen_range(0.3..3.0);
            }
            Reference {
                points,
                period: None,
            }
        }
    };
    let steps_max = (600.0 / dt) as u64;
    if let Scenario::Drift = case.scenario {
        for (parameter, scale) in [(EventParameter::Drag, 1.6), (EventParameter::Thrust, 0.7)] {
            cfg.events.push(Event {
                at: 0.2 * steps_max as f64 * dt,
                parameter,
                scale,
                vehicles: None,
            });
        }
    }
    let settings = MpcSettings {
        horizon: case.nh,
        limits: cfg.limits,
        output_bounds: case.soft.then_some((-0.45 * top, 0.75 * top)),
        ..MpcSettings::default()
    };
    let mut mpc = Mpc::new(model.clone(), settings.clone())
        .unwrap_or_else(|e| panic!("{case:?}: building the MPC: {e}"));
    let mut plant = Plant::new(cfg);
    let mut preview = vec![0.0; case.nh];
    let mut s_prev = plant.s_applied();
    let mut out = Vec::with_capacity(case.quota);
    // The paper's run has no preview; the random references do.
    let preview_on = matches!(case.scenario, Scenario::Random(_));
    for _ in 0..steps_max {
        let t = plant.t();
        if preview_on {
            reference.preview(t, dt, &mut preview);
        } else {
            preview.fill(reference.at(t));
        }
        let cmd = mpc.step(plant.v_measured(), s_prev, &preview);
        assert!(
            !cmd.clamped && cmd.outcome != Outcome::Fallback,
            "{case:?}: {cmd:?}"
        );
        if matches!(cmd.outcome, Outcome::ActiveSet | Outcome::Solved) {
            let (q, b, c) = mpc.last_qp_vectors();
            out.push(Qp {
                q: q.to_vec(),
                b: b.to_vec(),
                c,
            });
            if out.len() == case.quota {
                break;
            }
        }
        plant.step(cmd.s);
        s_prev = cmd.s;
    }
    (mpc, out)
}

#[derive(Debug, Default)]
struct Tally {
    qps: usize,
    compared: usize,
    /// QPs the active-set path did not certify (the controller asks clarabel).
    fast_failed: usize,
    /// QPs the tight clarabel did not solve.
    reference_failed: usize,
    max_first_move: f64,
    max_objective: f64,
    worst: String,
    worst_objective: String,
}

fn check(case: &Case, model: &KoopmanModel, tally: &Mutex<Tally>) {
    let (mut fast, qps) = record(case, model);
    let mut tight = fast.settings().clone();
    tight.solver.tol = 1e-10;
    tight.solver.max_iter = 200;
    let mut reference = Mpc::new(model.clone(), tight).unwrap();
    let lim = fast.settings().limits;
    let s_scale = lim.s_max.abs().max(lim.s_min.abs());
    let to_s = s_scale / case.map.apply(s_scale).abs();
    let mut local = Tally {
        qps: qps.len(),
        ..Tally::default()
    };
    for (i, qp) in qps.iter().enumerate() {
        fast.load_qp(&qp.q, &qp.b, qp.c).unwrap();
        reference.load_qp(&qp.q, &qp.b, qp.c).unwrap();
        let (a, c) = (
            fast.resolve(QpPath::ActiveSet),
            reference.resolve(QpPath::ClarabelPolished),
        );
        match (a, c) {
            (Some(a), Some(c)) => {
                local.compared += 1;
                let dm = (a.first_move - c.first_move).abs() * to_s;
                let dobj = (a.objective - c.objective).abs()
                    / a.objective.abs().max(c.objective.abs()).max(1.0);
                if dm > local.max_first_move {
                    local.worst = format!("{case:?} QP {i}: {a:?} vs clarabel {c:?}");
                }
                local.max_first_move = local.max_first_move.max(dm);
                if dobj > local.max_objective {
                    local.worst_objective = format!("{case:?} QP {i}: {a:?} vs clarabel {c:?}");
                }
                local.max_objective = local.max_objective.max(dobj);
            }
            (None, _) => local.fast_failed += 1,
            (_, None) => local.reference_failed += 1,
        }
    }
    let mut t = tally.lock().unwrap();
    t.qps += local.qps;
    t.compared += local.compared;
    t.fast_failed += local.fast_failed;
    t.reference_failed += local.reference_failed;
    if local.max_first_move > t.max_first_move {
        t.max_first_move = local.max_first_move;
        t.worst = local.worst;
    }
    if local.max_objective > t.max_objective {
        t.max_objective = local.max_objective;
        t.worst_objective = local.worst_objective;
    }
}

#[test]
fn the_active_set_path_agrees_with_clarabel_on_ten_thousand_closed_loop_qps() {
    let cases = cases();
    let models: Vec<((Preset, InputMap), KoopmanModel)> = [Preset::Paper, Preset::Lrauv]
        .into_iter()
        .flat_map(|p| {
            [InputMap::Identity, InputMap::SignedSquare]
                .into_iter()
                .map(move |m| ((p, m), common::plant_model_for(p, m)))
        })
        .collect();
    let model = |c: &Case| {
        &models
            .iter()
            .find(|(k, _)| *k == (c.preset, c.map))
            .expect("every preset and map fitted")
            .1
    };
    let next = AtomicUsize::new(0);
    let tally = Mutex::new(Tally::default());
    std::thread::scope(|s| {
        for _ in 0..2 {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(case) = cases.get(i) else { break };
                check(case, model(case), &tally);
            });
        }
    });
    let t = tally.into_inner().unwrap();
    eprintln!(
        "corpus: {} QPs, {} compared, {} not certified, {} reference failures; max |Δ first move| {:.2e} (units of s), max objective rel diff {:.2e}; worst: {}",
        t.qps, t.compared, t.fast_failed, t.reference_failed, t.max_first_move, t.max_objective, t.worst
    );
    assert!(t.qps >= 10_000, "only {} constrained steps recorded", t.qps);
    // README: 10 222 of 10 224 compared, none uncertified, first moves within
    // 2.3e-9, costs within 5.7e-11. The fast path must answer nearly every
    // step for its speed to matter, and the reference must be a reference.
    assert!(t.fast_failed <= 10, "{t:?}");
    assert!(t.reference_failed <= 20, "{t:?}");
    assert!(t.max_first_move <= 1e-7, "{t:?}");
    assert!(t.max_objective <= 1e-9, "{t:?}");
}
