//! MPC correctness: closed form, KKT against an active-set reference, bounds
//! as a property, infeasible output bounds, settings validation.

mod common;

use auvtwin_controller::{Mpc, MpcSettings, Outcome};
use auvtwin_domain::Limits;
use auvtwin_koopman::InputMap;
use nalgebra::{DMatrix, DVector};

use common::{active_set_reference, prediction, random_model};

fn wide_limits() -> Limits {
    Limits {
        s_min: -1e3,
        s_max: 1e3,
        ds_min: -1e3,
        ds_max: 1e3,
    }
}

#[test]
fn unconstrained_solution_equals_the_closed_form_least_squares() {
    for (seed, map) in [
        (1, InputMap::Identity),
        (2, InputMap::Identity),
        (3, InputMap::SignedSquare),
    ] {
        let m = random_model(5, 0, map, seed);
        for (shortcut, active_set) in [(false, false), (false, true), (true, true)] {
            let settings = MpcSettings {
                horizon: 8,
                q: 2000.0,
                q_terminal: 3000.0,
                r: 0.5,
                limits: wide_limits(),
                unconstrained_shortcut: shortcut,
                active_set,
                ..MpcSettings::default()
            };
            let mut mpc = Mpc::new(m.clone(), settings.clone()).unwrap();
            let (v, s_prev) = (0.3, 2.0);
            let r: Vec<f64> = (0..8).map(|j| 0.5 + 0.05 * j as f64).collect();
            let cmd = mpc.step(v, s_prev, &r);
            assert_eq!(
                cmd.outcome,
                match (shortcut, active_set) {
                    (true, _) => Outcome::Unconstrained,
                    (false, true) => Outcome::ActiveSet,
                    (false, false) => Outcome::Solved,
                }
            );
            // Independent closed form: Δ = −(SᵀWS + R I)⁻¹ SᵀW (f − r).
            let u_prev = map.apply(s_prev);
            let (f, s) = prediction(&m, v, u_prev, 8);
            let w =
                DMatrix::from_diagonal(&DVector::from_fn(
                    8,
                    |j, _| if j == 7 { 3000.0 } else { 2000.0 },
                ));
            // R is on Δs; in model-input units R_u = R (s_max / u(s_max))².
            let r_u = 0.5 * (1e3 / map.apply(1e3)).powi(2);
            let h = s.transpose() * &w * &s + DMatrix::identity(8, 8) * r_u;
            let g = s.transpose() * &w * (&f - DVector::from_vec(r.clone()));
            let delta = -h.lu().solve(&g).unwrap();
            for (got, want) in mpc.last_delta().iter().zip(delta.iter()) {
                assert!(
                    (got - want).abs() <= 1e-6 * want.abs().max(1.0),
                    "map {map}, shortcut {shortcut}: Δ {got} vs closed form {want}"
                );
            }
            let s_want = map.invert(u_prev + delta[0]);
            assert!((cmd.s - s_want).abs() <= 1e-6 * s_want.abs().max(1.0));
            // Predicted speeds agree with the independent prediction.
            let pred = &f + &s * &delta;
            for (got, want) in mpc.predicted().iter().zip(pred.iter()) {
                assert!((got - want).abs() < 1e-6, "predicted {got} vs {want}");
            }
        }
    }
}

#[test]
fn constrained_solutions_satisfy_kkt_and_match_an_active_set_reference() {
    for dense in [false, true] {
        constrained_solutions_match_the_reference(dense);
    }
}

/// clarabel (`dense` false) or the certified dense active-set path.
fn constrained_solutions_match_the_reference(dense: bool) {
    let solver = if dense { "active set" } else { "clarabel" };
    let mut active_seen = 0;
    for seed in 0..40u64 {
        let nh = 2 + (seed % 3) as usize; // 2..=4
        let kind = (seed % 3) as u8;
        let map = if seed % 4 == 3 {
            InputMap::SignedSquare
        } else {
            InputMap::Identity
        };
        let m = random_model(4, kind, map, 100 + seed);
        let settings = MpcSettings {
            horizon: nh,
            q: 2000.0,
            q_terminal: 2000.0,
            r: 0.01,
            limits: Limits {
                s_min: -5.0,
                s_max: 5.0,
                ds_min: -1.0,
                ds_max: 1.5,
            },
            unconstrained_shortcut: false,
            active_set: dense,
            ..MpcSettings::default()
        };
        let mut mpc = Mpc::new(m.clone(), settings).unwrap();
        let s_prev = -4.0 + (seed % 9) as f64;
        let r = vec![if seed % 2 == 0 { 3.0 } else { -2.0 }; nh];
        let cmd = mpc.step(0.1 * (seed % 5) as f64 - 0.2, s_prev, &r);
        let expected = if dense {
            Outcome::ActiveSet
        } else {
            Outcome::Solved
        };
        assert_eq!(cmd.outcome, expected, "seed {seed}");
        let (p, q, a, b) = mpc.last_qp();
        // Independent check of the QP's Hessian against simulated prediction matrices.
        let (_, s) = prediction(&m, 0.0, 0.0, nh);
        let mut h = s.transpose() * &s * 4000.0;
        let r_u = 0.01 * (5.0 / map.apply(5.0)).powi(2);
        for i in 0..nh {
            h[(i, i)] += 2.0 * r_u;
        }
        assert!(
            (&h - &p).norm() <= 1e-8 * h.norm().max(1.0),
            "seed {seed}: P differs"
        );

        let pairs: Vec<(usize, usize)> = (0..nh)
            .flat_map(|j| [(j, nh + j), (2 * nh + j, 3 * nh + j)])
            .collect();
        let (x_ref, lam) =
            active_set_reference(&p, &q, &a, &b, &pairs).expect("reference solution");
        let x = DVector::from_column_slice(mpc.last_delta());
        // The objective matches, and the point matches in the metric of P.
        // Elementwise the point is compared on the well-conditioned kinds: on
        // ill-conditioned ones (kind 2: the last moves barely reach the
        // output) the solver's residual tolerance, relative to entries of P
        // near 1e4, moves directions of curvature 2R = 0.02 by ~1e-5.
        let obj = |x: &DVector<f64>| 0.5 * (x.transpose() * &p * x)[(0, 0)] + q.dot(x);
        let (o, o_ref) = (obj(&x), obj(&x_ref));
        assert!(
            (o - o_ref).abs() <= 1e-7 * o_ref.abs().max(1.0),
            "seed {seed}: objective {o} vs {o_ref}"
        );
        let d = &x - &x_ref;
        let dist_p = (d.transpose() * &p * &d)[(0, 0)].sqrt();
        // At the optimum of a strictly convex QP, f(x) − f(x*) ≥ ½‖x − x*‖²_P:
        // the distance the objective tolerance allows.
        let allowed = (2.0 * 1e-7 * o_ref.abs().max(1.0)).sqrt();
        assert!(
            dist_p <= allowed,
            "seed {seed}: P-norm distance {dist_p} > {allowed}"
        );
        // The dense path is a direct method: it meets the reference
        // elementwise on every kind.
        if kind != 2 || dense {
            let tol = if dense { 1e-7 } else { 1e-5 };
            for (got, want) in x.iter().zip(x_ref.iter()) {
                assert!(
                    (got - want).abs() <= tol * want.abs().max(1.0),
                    "seed {seed}: {solver} {got} vs the enumerated reference {want}"
                );
            }
        }
        // KKT at clarabel's point with the reference multipliers.
        let grad = &p * &x + &q + a.transpose() * &lam;
        assert!(
            grad.amax() <= 1e-5 * (q.amax().max(1.0)),
            "seed {seed}: stationarity {}",
            grad.amax()
        );
        for rix in 0..a.nrows() {
            let slack = b[rix] - (a.row(rix) * &x)[(0, 0)];
            assert!(slack >= -1e-6, "seed {seed}: row {rix} violated by {slack}");
            assert!(
                (lam[rix] * slack).abs() <= 1e-5 * lam[rix].max(1.0),
                "seed {seed}: complementarity row {rix}"
            );
        }
        if lam.iter().any(|l| *l > 1e-9) {
            active_seen += 1;
        }
    }
    assert!(
        active_seen >= 20,
        "only {active_seen} instances had active constraints"
    );
}

#[test]
fn warm_started_steps_of_a_closed_loop_match_the_enumerated_reference() {
    // One MPC per model, stepped in closed loop on the model itself, so
    // that every constrained step after the first starts warm from the
    // last working set (and every 100th afresh): each step's moves against
    // the enumerated optimum of that step's own QP.
    let (mut constrained, mut warm) = (0, 0);
    for seed in 0..8u64 {
        let nh = 3 + (seed % 2) as usize;
        let map = if seed % 4 == 3 {
            InputMap::SignedSquare
        } else {
            InputMap::Identity
        };
        let m = random_model(3, (seed % 2) as u8, map, 300 + seed);
        let settings = MpcSettings {
            horizon: nh,
            limits: Limits {
                s_min: -5.0,
                s_max: 5.0,
                ds_min: -1.0,
                ds_max: 1.5,
            },
            disturbance_gain: 0.0,
            ..MpcSettings::default()
        };
        let mut mpc = Mpc::new(m.clone(), settings).unwrap();
        let mut z = DVector::from_vec(m.lifting.lift(&[0.0]));
        let mut s_prev = 0.0;
        for k in 0..30 {
            let v = z[0];
            // A reference that jumps between far targets keeps bounds active.
            let r = if (k / 6) % 2 == 0 { 4.0 } else { -4.0 };
            let cmd = mpc.step(v, s_prev, &vec![r; nh]);
            if cmd.outcome == Outcome::ActiveSet {
                constrained += 1;
                if k > 0 {
                    warm += 1;
                }
                let (p, q, a, b) = mpc.last_qp();
                let pairs: Vec<(usize, usize)> = (0..nh)
                    .flat_map(|j| [(j, nh + j), (2 * nh + j, 3 * nh + j)])
                    .collect();
                let (x_ref, _) = active_set_reference(&p, &q, &a, &b, &pairs)
                    .expect("the reference solves every step's QP");
                for (j, (got, want)) in mpc.last_delta().iter().zip(x_ref.iter()).enumerate() {
                    assert!(
                        (got - want).abs() <= 1e-7 * want.abs().max(1.0),
                        "seed {seed} step {k} move {j}: {got} vs the enumerated {want}"
                    );
                }
            }
            assert_ne!(cmd.outcome, Outcome::Fallback, "seed {seed} step {k}");
            z = &m.a * &z + &m.b * map.apply(cmd.s);
            s_prev = cmd.s;
        }
    }
    assert!(
        constrained >= 40 && warm >= 30,
        "{constrained} constrained steps, {warm} of them warm"
    );
}

#[test]
fn infeasible_output_bounds_still_give_an_admissible_command() {
    let m = random_model(5, 0, InputMap::Identity, 7);
    let settings = MpcSettings {
        output_bounds: Some((5.0, 6.0)), // far out of reach in one horizon
        // The measurement is held at 0 whatever the command, so the offset
        // estimate would only grow; this test is about the soft bounds.
        disturbance_gain: 0.0,
        ..MpcSettings::default()
    };
    let mut mpc = Mpc::new(m, settings.clone()).unwrap();
    let mut s_prev = 0.0;
    for k in 0..50 {
        let cmd = mpc.step(0.0, s_prev, &[0.0; 10]);
        assert!(
            settings.limits.admits(cmd.s, s_prev),
            "step {k}: {} after {s_prev}",
            cmd.s
        );
        assert_ne!(
            cmd.outcome,
            Outcome::Fallback,
            "soft bounds keep the QP feasible"
        );
        s_prev = cmd.s;
    }
}

/// The first-order model v⁺ = 0.95 v + 0.01 s.
fn first_order() -> auvtwin_koopman::KoopmanModel {
    common::model(
        DMatrix::from_element(1, 1, 0.95),
        DMatrix::from_element(1, 1, 0.01),
        InputMap::Identity,
        1,
    )
}

#[test]
fn output_bounds_are_respected_when_reachable() {
    // Reference 2.0 but v ≤ 1.0.
    let m = first_order();
    let settings = MpcSettings {
        output_bounds: Some((-1.0, 1.0)),
        ..MpcSettings::default()
    };
    let mut mpc = Mpc::new(m, settings).unwrap();
    let (mut v, mut s_prev) = (0.0, 0.0);
    for k in 0..300 {
        let cmd = mpc.step(v, s_prev, &[2.0; 10]);
        // The plant is the model: a bound that is exact holds to rounding,
        // in the plan and in the speed.
        let worst = mpc.predicted().iter().fold(f64::MIN, |a, &p| a.max(p));
        assert!(
            worst <= 1.0 + 1e-9,
            "step {k}: the plan crosses the bound: {worst}"
        );
        v = 0.95 * v + 0.01 * cmd.s;
        s_prev = cmd.s;
        assert!(v <= 1.0 + 1e-9, "step {k}: speed {v} above the soft bound");
    }
    assert!(v > 0.99, "should ride the bound, got {v}");
}

#[test]
fn settings_are_validated_with_clear_errors() {
    let m = random_model(5, 0, InputMap::Identity, 1);
    let bad = |f: fn(&mut MpcSettings), what: &str| {
        let mut s = MpcSettings::default();
        f(&mut s);
        let e = Mpc::new(m.clone(), s).unwrap_err().to_string();
        assert!(e.contains(what), "expected {what:?} in {e:?}");
    };
    bad(|s| s.horizon = 0, "horizon");
    bad(|s| s.q = -1.0, "`q`");
    bad(|s| s.r = f64::NAN, "`r`");
    bad(|s| s.limits.s_min = 10.0, "s_min");
    bad(|s| s.limits.ds_max = f64::INFINITY, "ds_max");
    bad(|s| s.output_bounds = Some((1.0, -1.0)), "output_bounds");
    bad(|s| s.slack_quadratic = 0.0, "`slack_quadratic`");
    let mut wrong = m.clone();
    wrong.b = DMatrix::zeros(3, 1);
    let e = Mpc::new(wrong, MpcSettings::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("`b`"), "{e}");
}

#[test]
fn nan_measurement_is_answered_by_a_safe_hold() {
    let m = random_model(5, 0, InputMap::Identity, 1);
    let mut mpc = Mpc::new(m, MpcSettings::default()).unwrap();
    let cmd = mpc.step(f64::NAN, 10.0, &[0.5; 10]);
    assert_eq!(cmd.outcome, Outcome::Fallback);
    assert_eq!(cmd.s, 10.0);
    assert_eq!(mpc.failures(), 1);
}

/// One random MPC problem of the bounds property.
#[derive(Debug, Clone)]
struct Case {
    seed: u64,
    kind: u8,
    signed: bool,
    dim: usize,
    limits: Limits,
    nh: usize,
    v: f64,
    s_prev_frac: f64,
    refs: Vec<f64>,
    bounds: Option<(f64, f64)>,
    shortcut: bool,
}

impl Case {
    fn draw(rng: &mut impl rand::Rng) -> Self {
        let (smax, lo_frac) = (rng.gen_range(1.0..200.0), rng.gen_range(0.0..1.0));
        let (dmax, dlo_frac) = (rng.gen_range(0.5..80.0), rng.gen_range(0.0..1.0));
        let n_refs = rng.gen_range(1..25);
        Case {
            seed: rng.gen_range(0..10_000),
            kind: rng.gen_range(0..3),
            signed: rng.gen(),
            dim: rng.gen_range(1..8),
            limits: Limits {
                s_min: -smax * lo_frac,
                s_max: smax,
                ds_min: -dmax * dlo_frac,
                ds_max: dmax,
            },
            nh: rng.gen_range(1..20),
            v: rng.gen_range(-20.0..20.0),
            s_prev_frac: rng.gen_range(-1.5..1.5),
            refs: (0..n_refs).map(|_| rng.gen_range(-10.0..10.0)).collect(),
            bounds: rng
                .gen_bool(0.5)
                .then(|| (rng.gen_range(-5.0..0.0), rng.gen_range(0.0..5.0))),
            shortcut: rng.gen(),
        }
    }

    /// Five closed-loop steps; the first broken rule, if any.
    fn check(&self) -> Result<(), String> {
        let map = match self.signed {
            true => InputMap::SignedSquare,
            false => InputMap::Identity,
        };
        let m = random_model(self.dim, self.kind, map, self.seed);
        let limits = self.limits;
        let settings = MpcSettings {
            horizon: self.nh,
            limits,
            output_bounds: self.bounds,
            unconstrained_shortcut: self.shortcut,
            ..MpcSettings::default()
        };
        let mut mpc = Mpc::new(m, settings).map_err(|e| e.to_string())?;
        // s_prev inside the range (as the twin guarantees), or wherever the frac puts it.
        let mut s_prev = (self.s_prev_frac * limits.s_max).clamp(limits.s_min, limits.s_max);
        let mut v = self.v;
        for k in 0..5 {
            let cmd = mpc.step(v, s_prev, &self.refs);
            // Every problem here is feasible (the output bounds are soft):
            // the optimiser itself must respect the bounds and never fail.
            if cmd.clamped {
                return Err(format!(
                    "step {k}: the optimiser's answer needed the clamp ({:?})",
                    cmd.outcome
                ));
            }
            if cmd.outcome == Outcome::Fallback {
                return Err(format!("step {k}: fallback"));
            }
            if !limits.admits(cmd.s, s_prev) {
                return Err(format!(
                    "step {k}: s {} after {s_prev} under {limits:?}",
                    cmd.s
                ));
            }
            v = 0.9 * v + 0.01 * cmd.s;
            s_prev = cmd.s;
        }
        Ok(())
    }
}

/// Cases that once broke the rule (kept from earlier runs of this property).
fn regressions() -> Vec<Case> {
    let l = |s_max, ds_min, ds_max| Limits {
        s_min: -0.0,
        s_max,
        ds_min,
        ds_max,
    };
    let case = |seed, kind, signed, dim, limits, nh, v, s_prev_frac, refs: &[f64], bounds| Case {
        seed,
        kind,
        signed,
        dim,
        limits,
        nh,
        v,
        s_prev_frac,
        refs: refs.to_vec(),
        bounds,
        shortcut: false,
    };
    vec![
        case(0, 2, false, 1, l(1.0, -0.0, 0.5), 1, 0.0, 0.0, &[0.0], None),
        case(
            1973,
            2,
            false,
            2,
            l(1.0, -0.0, 0.5),
            14,
            -15.58494781234492,
            1.0159536976860928,
            &[0.0],
            None,
        ),
        case(
            5548,
            0,
            true,
            5,
            l(192.85399092320577, -0.0, 66.41104541823358),
            8,
            -2.671831332654795,
            0.8896775717848017,
            &[
                -3.1613147301040585,
                0.0,
                0.0,
                1.765338891686669,
                9.004685820907174,
            ],
            Some((0.0, 0.0)),
        ),
        case(
            5512,
            1,
            true,
            2,
            l(176.3710161279515, -61.40635862963367, 76.294358424464),
            12,
            -10.48127436825144,
            0.8772355879950513,
            &[
                0.0,
                -5.7113892660926995,
                2.1371344330005426,
                3.911537307618363,
                9.74235532122871,
                -4.760637535990087,
                0.0,
                -2.590176251716383,
                0.0,
                -7.030815816562681,
                -1.8816491594320268,
                -1.8140864031851511,
            ],
            Some((-3.84291938458293, 2.4212507790323268)),
        ),
    ]
}

#[test]
fn every_command_is_inside_the_bounds() {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let cases = regressions()
        .into_iter()
        .chain((0..200).map(|_| Case::draw(&mut rng)));
    for case in cases {
        if let Err(why) = case.check() {
            panic!("{why}\n{case:?}");
        }
    }
}

#[test]
fn the_active_set_path_agrees_with_clarabel_on_closed_loop_qps() {
    use rand::{Rng, SeedableRng};
    // Closed loops on the paper's plant with random setpoints: on every
    // constrained step both solvers see the same QP; the certified dense
    // answer (exact up to rounding) must match clarabel's first move and be
    // at least as good in objective.
    let mut compared = 0;
    let mut worst = 0.0f64;
    for (nh, map, bounds, seed) in [
        (10, InputMap::Identity, None, 1u64),
        (10, InputMap::SignedSquare, None, 2),
        (10, InputMap::Identity, Some((-0.6, 0.9)), 3),
        (50, InputMap::Identity, None, 4),
        (50, InputMap::SignedSquare, Some((-0.6, 0.9)), 5),
    ] {
        let model = common::plant_model(map);
        let settings = |active_set| MpcSettings {
            horizon: nh,
            output_bounds: bounds,
            active_set,
            ..MpcSettings::default()
        };
        let mut dense = Mpc::new(model.clone(), settings(true)).unwrap();
        let mut clar = Mpc::new(model, settings(false)).unwrap();
        let mut plant = auvtwin_twin::Plant::new(auvtwin_twin::PlantConfig::preset(
            auvtwin_twin::Preset::Paper,
        ));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let (mut s_prev, mut r) = (0.0, 0.5);
        for k in 0..1200 {
            if k % 150 == 0 {
                r = rng.gen_range(-1.2..1.2);
            }
            let v = plant.v_measured();
            let refs = vec![r; nh];
            let a = dense.step(v, s_prev, &refs);
            let (p, q, a_con, b_con) = dense.last_qp();
            let x_dense = DVector::from_column_slice(dense.last_delta());
            let b = clar.step(v, s_prev, &refs);
            if a.outcome == Outcome::ActiveSet && b.outcome == Outcome::Solved {
                let x_clar = DVector::from_column_slice(clar.last_delta());
                let d0 = (x_dense[0] - x_clar[0]).abs() / x_clar[0].abs().max(1.0);
                // The objective of Δ with its best slack (the largest
                // output-bound violation, or none).
                let obj = |x: &DVector<f64>| {
                    let n = x.len();
                    let mut full = DVector::zeros(q.len());
                    full.rows_mut(0, n).copy_from(x);
                    if q.len() > n {
                        let mut eps = 0.0f64;
                        for row in 4 * n..a_con.nrows() {
                            let lhs = (a_con.row(row).columns(0, n) * x)[(0, 0)];
                            eps = eps.max(lhs - b_con[row]);
                        }
                        full[n] = eps;
                    }
                    0.5 * (full.transpose() * &p * &full)[(0, 0)] + q.dot(&full)
                };
                // clarabel stops at a relative gap and feasibility of 1e-8.
                // Without soft bounds the exact answer is never worse than
                // that; with them (a linear penalty of 1e5 on the slack)
                // clarabel's small infeasibilities move the objective by
                // more, and only the first moves are compared.
                let (od, oc) = (obj(&x_dense), obj(&x_clar));
                if bounds.is_none() {
                    assert!(
                        od <= oc + 1e-9 * oc.abs().max(1.0),
                        "Nh {nh} {map} step {k}: objective {od} above clarabel's {oc}"
                    );
                }
                // With soft bounds the exact penalty grows with the gap
                // between the reference and the bounds, and the
                // controller's clarabel (tolerances 1e-8, relative to that
                // penalty) loses accuracy with it: there the dense answer
                // is compared with clarabel run on the same QP at 1e-12, a
                // set-up that shares nothing with the dense path.
                // The first move is poorly determined along the QP's flat
                // directions at Nh = 50 (2.6e-3 apart for a cost 2e-8 apart),
                // so the cost is checked: the exact answer's is never above
                // clarabel's at 1e-12 by more than 1e-8 (and the price of
                // clarabel's feasibility tolerance; it is often below, by
                // up to 8e-8, where clarabel stops short), and the first
                // move within 1e-4 of clarabel's at Nh = 10, no waiver.
                let d0 = if bounds.is_some() {
                    let tight = common::clarabel_reference(&p, &q, &a_con, &b_con)
                        .expect("clarabel at 1e-12 solves the step's QP");
                    let n = x_dense.len();
                    let ot = 0.5 * (tight.transpose() * &p * &tight)[(0, 0)] + q.dot(&tight);
                    let od_full = obj(&x_dense);
                    // clarabel's feasibility tolerance, priced at the
                    // slack's exact penalty q[n], moves its cost too.
                    let slack_price = 1e-10 * q[n].abs();
                    assert!(
                        od_full <= ot + 1e-8 * ot.abs().max(1.0) + slack_price,
                        "Nh {nh} {map} step {k}: cost {od_full} against clarabel at 1e-12 {ot}"
                    );
                    (x_dense[0] - tight[0]).abs() / tight[0].abs().max(1.0)
                } else {
                    d0
                };
                // At Nh = 50 with soft bounds the first move is not unique
                // to any tolerance (seen: 1.0 apart at costs 3e-8 apart):
                // there only the cost is compared.
                let tol = match (bounds, nh) {
                    (None, _) => 1e-4,
                    (Some(_), 10) => 1e-4,
                    (Some(_), _) => f64::INFINITY,
                };
                assert!(
                    d0 <= tol,
                    "Nh {nh} {map} {bounds:?} step {k}: first move differs by {d0} (objective dense {od}, clarabel {oc})"
                );
                worst = worst.max(d0);
                compared += 1;
            }
            assert_ne!(
                a.outcome,
                Outcome::Solved,
                "Nh {nh} {map} step {k}: certificate failed"
            );
            plant.step(b.s);
            s_prev = b.s;
        }
    }
    eprintln!("{compared} constrained steps compared, worst first-move difference {worst:e}");
    assert!(
        compared >= 500,
        "only {compared} constrained steps compared"
    );
}

#[test]
fn a_model_with_huge_entries_is_refused_at_set_up_not_turned_into_nan_commands() {
    // Nilpotent A (spectral radius 0, within any limit) with entries near
    // 1e300: A² overflows.
    let mut a = DMatrix::zeros(3, 3);
    a[(0, 1)] = 1e300;
    a[(1, 2)] = 1e300;
    let b = DMatrix::from_column_slice(3, 1, &[1.0, 1.0, 1.0]);
    let mut m = common::model(a, b, InputMap::Identity, 1);
    m.c = DMatrix::from_row_slice(1, 3, &[1.0, 0.0, 0.0]);
    m.validate()
        .expect("the model itself is finite and passes validation");
    let e = Mpc::new(m, MpcSettings::default()).unwrap_err().to_string();
    assert!(e.contains("too large") || e.contains("condition"), "{e}");
}

#[test]
fn a_soft_output_bound_holds_with_the_reference_far_past_it() {
    // The reference is 4 m/s, 3 past the bound of 1.
    let m = first_order();
    let settings = MpcSettings {
        output_bounds: Some((-1.0, 1.0)),
        disturbance_gain: 0.0,
        ..MpcSettings::default()
    };
    let mut mpc = Mpc::new(m, settings).unwrap();
    let (mut v, mut s_prev) = (0.0, 0.0);
    for k in 0..400 {
        let cmd = mpc.step(v, s_prev, &[4.0; 10]);
        assert_ne!(cmd.outcome, Outcome::Fallback);
        assert!(!cmd.clamped, "step {k}");
        let worst = mpc.predicted().iter().fold(f64::MIN, |a, &p| a.max(p));
        assert!(
            worst <= 1.0 + 1e-6,
            "step {k}: the plan crosses the bound: {worst}"
        );
        v = 0.95 * v + 0.01 * cmd.s;
        s_prev = cmd.s;
        assert!(v <= 1.0 + 1e-6, "step {k}: speed {v} above the bound");
    }
    assert!(v > 0.99, "should ride the bound, got {v}");
}

#[test]
fn bounds_that_pin_every_move_are_answered_by_holding_not_a_fallback() {
    // At s_max with no room to slow down (ds_min = 0): the only plan is to hold.
    let m = random_model(2, 0, InputMap::Identity, 3);
    let limits = Limits {
        s_min: 0.0,
        s_max: 1.0,
        ds_min: 0.0,
        ds_max: 0.5,
    };
    for shortcut in [false, true] {
        let settings = MpcSettings {
            horizon: 14,
            limits,
            unconstrained_shortcut: shortcut,
            ..MpcSettings::default()
        };
        let mut mpc = Mpc::new(m.clone(), settings).unwrap();
        let cmd = mpc.step(-3.0, 1.0, &[0.0]);
        assert_eq!(cmd.outcome, Outcome::Pinned);
        assert_eq!((cmd.s, cmd.clamped, mpc.failures()), (1.0, false, 0));
    }
}

#[test]
fn after_a_limit_change_far_outside_the_range_the_qp_stays_feasible() {
    // Limits narrowed to s in [-5, 12], ds in [-3, 20] while s_prev = 40:
    // the range is out of reach for ten steps. The QP's input rows are the
    // reachable box, so every step solves (no fallback, no certificate
    // failure) and the command comes down at the full rate.
    for map in [InputMap::Identity, InputMap::SignedSquare] {
        let m = random_model(5, 0, map, 1);
        let mut mpc = Mpc::new(m, MpcSettings::default()).unwrap();
        mpc.set_limits(auvtwin_domain::Limits {
            s_min: -5.0,
            s_max: 12.0,
            ds_min: -3.0,
            ds_max: 20.0,
        });
        let mut s = 40.0;
        for k in 0..12 {
            let cmd = mpc.step(0.2, s, &[0.5; 10]);
            assert_ne!(cmd.outcome, Outcome::Fallback, "{map:?} step {k}: {cmd:?}");
            if s > 15.0 {
                assert!(
                    (cmd.s - (s - 3.0)).abs() < 1e-6,
                    "{map:?} step {k}: {cmd:?}"
                );
            }
            assert!(cmd.s <= s.max(12.0) && cmd.s >= s - 3.0 - 1e-9);
            s = cmd.s;
        }
        assert_eq!(mpc.failures(), 0, "{map:?}");
        assert_eq!(mpc.certificate_failures(), 0, "{map:?}");
        assert_eq!(mpc.infeasible_steps(), 0, "{map:?}");
        assert!(s <= 12.0 + 1e-9, "{map:?}: {s}");
    }
}

#[test]
fn the_soft_output_bound_is_exact_where_the_hard_problem_is_feasible() {
    // The review's counterexample: A = [[0.95, 0.05], [0, 0.9]], B = [1e-5,
    // 0.01], Nh = 10, Q = Q_N = 2000, R = 0.01, v ∈ [−1, 1], z₀ = [0.8926,
    // 1.6648], s_prev = 37.705, r = 1.1428. The hard QP is feasible with its
    // output multipliers summing to 5.6e5, above the a-priori penalty, and
    // the soft optimum went 8.9e-5 above v_max. The lifting here is
    // [v, RBF centred on v₀] (1 at v₀), so the second coordinate is scaled
    // by κ = 1.6648: the same system in the coordinates T = diag(1, 1/κ).
    let (v0, kappa, s_prev, r) = (0.8926, 1.6648, 37.705, 1.1428);
    let a = DMatrix::from_row_slice(2, 2, &[0.95, 0.05 * kappa, 0.0, 0.9]);
    let b = DMatrix::from_column_slice(2, 1, &[1e-5, 0.01 / kappa]);
    let mut m = common::model(a, b, InputMap::Identity, 1);
    m.lifting.centers = vec![vec![v0]];
    let settings = MpcSettings {
        output_bounds: Some((-1.0, 1.0)),
        disturbance_gain: 0.0,
        ..MpcSettings::default()
    };
    let nh = settings.horizon;
    let limits = settings.limits;
    // The hard QP, built here from a simulation of the model: moves boxed,
    // the input inside [s_min, s_max], the predicted speeds inside [−1, 1].
    let (f, s) = prediction(&m, v0, s_prev, nh);
    let w = 2000.0;
    let p = (s.transpose() * &s * w + DMatrix::identity(nh, nh) * settings.r) * 2.0;
    let q = s.transpose() * (&f - DVector::from_element(nh, r)) * (2.0 * w);
    let low = DMatrix::from_fn(nh, nh, |i, j| if j <= i { 1.0 } else { 0.0 });
    let eye = DMatrix::<f64>::identity(nh, nh);
    let mut rows = DMatrix::zeros(6 * nh, nh);
    let mut rhs = DVector::zeros(6 * nh);
    let (lo0, hi0) = limits.interval(s_prev);
    for (blk, (mat, sign)) in [
        (&eye, 1.0),
        (&eye, -1.0),
        (&low, 1.0),
        (&low, -1.0),
        (&s, 1.0),
        (&s, -1.0),
    ]
    .into_iter()
    .enumerate()
    {
        rows.view_mut((blk * nh, 0), (nh, nh))
            .copy_from(&(mat * sign));
        for j in 0..nh {
            rhs[blk * nh + j] = match blk {
                0 => {
                    if j == 0 {
                        hi0 - s_prev
                    } else {
                        limits.ds_max
                    }
                }
                1 => {
                    if j == 0 {
                        s_prev - lo0
                    } else {
                        -limits.ds_min
                    }
                }
                2 => limits.s_max - s_prev,
                3 => s_prev - limits.s_min,
                4 => 1.0 - f[j],
                _ => f[j] + 1.0,
            };
        }
    }
    let hard = common::clarabel_reference(&p, &q, &rows, &rhs).expect("the hard QP is feasible");
    let worst_hard = (&f + &s * &hard).max();
    assert!(
        worst_hard <= 1.0 + 1e-7,
        "the reference meets the bound: {worst_hard}"
    );

    let mut mpc = Mpc::new(m, settings).unwrap();
    let cmd = mpc.step(v0, s_prev, &[r; 10]);
    assert_ne!(cmd.outcome, Outcome::Fallback);
    assert!(!cmd.clamped && !cmd.infeasible, "{cmd:?}");
    let worst = mpc.predicted().iter().fold(f64::MIN, |a, &p| a.max(p));
    assert!(
        worst <= 1.0 + 1e-9,
        "the soft optimum crosses v_max: {worst}"
    );
    assert!(
        (cmd.ds - hard[0]).abs() <= 1e-6,
        "first move {} against the hard QP's {}",
        cmd.ds,
        hard[0]
    );
}
