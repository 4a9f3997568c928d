//! The fit with a bound on the spectral radius: it meets the bound, it is
//! the unconstrained fit where that already does, and it is a constrained
//! least-squares optimum, not a rescaling after the fact.

use auvtwin_koopman::{GramAccumulator, InputMap, KoopmanModel, Lifting, Ridge};
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Samples of a marginally stable plant (a mode at 1 exactly, which a
/// least-squares fit on noisy data puts above 1) under random inputs.
fn samples(seed: u64) -> Vec<(f64, f64, f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::new();
    for _ in 0..40 {
        let mut v: f64 = rng.gen_range(-0.5..0.5);
        for _ in 0..50 {
            let s: f64 = rng.gen_range(-1.0..1.0);
            let y = v + 0.02 * s + 0.01 * rng.gen_range(-1.0..1.0);
            out.push((v, s, y));
            v = y;
        }
    }
    out
}

fn accumulate(data: &[(f64, f64, f64)]) -> GramAccumulator {
    let mut acc = GramAccumulator::new(Lifting::random(1, 3, 1.0, 7), InputMap::Identity);
    for &(v, s, y) in data {
        acc.push(&[v], s, &[y]).unwrap();
    }
    acc
}

/// The fit's cost Σ ‖φ(y) − A φ(x) − B u‖² + α ‖[A, B]‖², computed from
/// the samples themselves.
fn cost(m: &KoopmanModel, data: &[(f64, f64, f64)], alpha: f64) -> f64 {
    let mut c = alpha * (m.a.norm_squared() + m.b.norm_squared());
    for &(v, s, y) in data {
        let z = DVector::from_vec(m.lifting.lift(&[v]));
        let zy = DVector::from_vec(m.lifting.lift(&[y]));
        let pred = &m.a * z + &m.b * s;
        c += (zy - pred).norm_squared();
    }
    c
}

#[test]
fn the_bounded_fit_meets_the_bound_at_a_lower_cost_than_any_rescaling() {
    let alpha = 1e-8;
    let (mut checked, mut active) = (0, 0);
    for seed in 1..=12 {
        let data = samples(seed);
        let mut acc = accumulate(&data);
        let free = KoopmanModel::fit(&mut acc, alpha, 0.1).unwrap();
        let (bounded, report) =
            KoopmanModel::fit_with(&mut acc, Ridge::Absolute(alpha), Some(1.0), 0.1).unwrap();
        let report = report.expect("a bound was asked for");
        let rho = bounded.spectral_radius();
        assert!(rho <= 1.0, "seed {seed}: ρ = {rho}");
        checked += 1;
        if !report.constrained {
            assert!(free.spectral_radius() <= 1.0);
            assert_eq!((&bounded.a, &bounded.b), (&free.a, &free.b), "seed {seed}");
            continue;
        }
        active += 1;
        assert!(free.spectral_radius() > 1.0, "seed {seed}");
        let (c_free, c_bounded) = (cost(&free, &data, alpha), cost(&bounded, &data, alpha));
        assert!(
            c_bounded >= c_free * (1.0 - 1e-12),
            "seed {seed}: below the minimum"
        );
        // A rescaling after the fact: A scaled onto the bound, B refitted
        // for it (the best B for that A). The bounded fit must cost less.
        let mut scaled = free.clone();
        scaled.a *= 1.0 / free.spectral_radius();
        let b = best_b(&data, &scaled, alpha);
        scaled.b = b;
        let c_scaled = cost(&scaled, &data, alpha);
        assert!(
            c_bounded < c_scaled,
            "seed {seed}: bounded {c_bounded} against rescaled {c_scaled} (free {c_free})"
        );
    }
    assert_eq!(checked, 12);
    assert!(active >= 4, "the bound was active for {active} of 12 seeds");
}

/// B minimising the cost for the model's A (a least squares in B alone).
fn best_b(data: &[(f64, f64, f64)], m: &KoopmanModel, alpha: f64) -> DMatrix<f64> {
    let n = m.lifted_dim();
    let (mut num, mut den) = (DVector::zeros(n), alpha);
    for &(v, s, y) in data {
        let z = DVector::from_vec(m.lifting.lift(&[v]));
        let zy = DVector::from_vec(m.lifting.lift(&[y]));
        num += (zy - &m.a * z) * s;
        den += s * s;
    }
    DMatrix::from_column_slice(n, 1, (num / den).as_slice())
}

#[test]
fn a_relative_ridge_does_not_depend_on_the_inputs_units() {
    // The same data with s in other units (÷1000): the relative ridge gives
    // the same predictions, the absolute one does not (it penalises a B
    // 1000 times larger a million times more).
    let data = samples(3);
    let scaled: Vec<_> = data.iter().map(|&(v, s, y)| (v, s * 1e-3, y)).collect();
    let alpha = 1e-2;
    let fit = |d: &[(f64, f64, f64)], ridge| {
        let mut acc = accumulate(d);
        KoopmanModel::fit_with(&mut acc, ridge, None, 0.1)
            .unwrap()
            .0
    };
    let (r1, r2) = (
        fit(&data, Ridge::Relative(alpha)),
        fit(&scaled, Ridge::Relative(alpha)),
    );
    assert!((&r1.a - &r2.a).amax() < 1e-9, "A differs");
    assert!((&r1.b - &r2.b * 1e-3).amax() < 1e-9, "B·s differs");
    let (a1, a2) = (
        fit(&data, Ridge::Absolute(alpha)),
        fit(&scaled, Ridge::Absolute(alpha)),
    );
    assert!(
        (&a1.b - &a2.b * 1000.0).amax() > 1e-6,
        "the absolute ridge is unit-free here?"
    );
    assert!(r1.provenance.alpha_relative && !a1.provenance.alpha_relative);
}
