//! Helpers shared by the controller tests.
#![allow(dead_code)]

use auvtwin_koopman::{InputMap, KoopmanModel, Lifting, Provenance};
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A model with the given A (N × N), B (N × 1), RBF lifting of N − 1 centres.
pub fn model(a: DMatrix<f64>, b: DMatrix<f64>, map: InputMap, seed: u64) -> KoopmanModel {
    let n = a.nrows();
    let c = DMatrix::from_fn(1, n, |_, j| if j == 0 { 1.0 } else { 0.0 });
    KoopmanModel {
        version: 1,
        dt: 0.01,
        lifting: Lifting::random(1, n - 1, 1.0, seed),
        input_map: map,
        a,
        b,
        c,
        provenance: Provenance::default(),
    }
}

/// Random model of dimension `n`: `kind` 0 stable, 1 unstable, 2 ill-conditioned.
pub fn random_model(n: usize, kind: u8, map: InputMap, seed: u64) -> KoopmanModel {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut a = DMatrix::from_fn(n, n, |_, _| rng.gen_range(-1.0..1.0));
    let rho = a
        .clone()
        .complex_eigenvalues()
        .iter()
        .map(|l| l.norm())
        .fold(0.0, f64::max);
    let target = match kind {
        0 => rng.gen_range(0.5..0.99),
        1 => rng.gen_range(1.01..1.3),
        _ => 0.999,
    };
    a *= target / rho.max(1e-9);
    let scale = if map == InputMap::SignedSquare {
        1e-4
    } else {
        1e-2
    };
    let mut b = DMatrix::from_fn(n, 1, |_, _| rng.gen_range(-1.0..1.0) * scale);
    if kind == 2 {
        // Nearly uncontrollable: B almost orthogonal to C's reach.
        for i in 0..n {
            b[(i, 0)] *= if i == 0 { 1e-6 } else { 1.0 };
        }
        if n > 1 {
            a[(0, 1)] = 1e-6;
        }
    }
    model(a, b, map, seed)
}

/// Independent prediction matrices by simulating the lifted model:
/// outputs v̂_1..v̂_Nh = f + S Δ for decision Δ (in model-input units).
pub fn prediction(
    m: &KoopmanModel,
    v: f64,
    u_prev: f64,
    nh: usize,
) -> (DVector<f64>, DMatrix<f64>) {
    let sim = |delta: &[f64]| -> DVector<f64> {
        let mut z = DVector::from_vec(m.lifting.lift(&[v]));
        let mut u = u_prev;
        let mut out = DVector::zeros(nh);
        for j in 0..nh {
            u += delta[j];
            z = &m.a * &z + &m.b * u;
            out[j] = (&m.c * &z)[(0, 0)];
        }
        out
    };
    let f = sim(&vec![0.0; nh]);
    let mut s = DMatrix::zeros(nh, nh);
    for l in 0..nh {
        let mut d = vec![0.0; nh];
        d[l] = 1.0;
        let col = sim(&d) - &f;
        s.set_column(l, &col);
    }
    (f, s)
}

/// Minimiser of ½xᵀPx + qᵀx s.t. Ax ≤ b by enumerating which member of each
/// row pair (2i, 2i+1 as upper/lower of one expression) is active. Returns
/// (x, multipliers) or None.
pub fn active_set_reference(
    p: &DMatrix<f64>,
    q: &DVector<f64>,
    a: &DMatrix<f64>,
    b: &DVector<f64>,
    pairs: &[(usize, usize)],
) -> Option<(DVector<f64>, DVector<f64>)> {
    let n = p.nrows();
    let m = a.nrows();
    let combos = 3usize.pow(pairs.len() as u32);
    let mut best: Option<(f64, DVector<f64>, DVector<f64>)> = None;
    for code in 0..combos {
        let mut c = code;
        let mut active = Vec::new();
        for &(up, lo) in pairs {
            match c % 3 {
                1 => active.push(up),
                2 => active.push(lo),
                _ => {}
            }
            c /= 3;
        }
        let k = active.len();
        let mut kkt = DMatrix::zeros(n + k, n + k);
        kkt.view_mut((0, 0), (n, n)).copy_from(p);
        let mut rhs = DVector::zeros(n + k);
        rhs.rows_mut(0, n).copy_from(&(-q));
        for (i, &r) in active.iter().enumerate() {
            for j in 0..n {
                kkt[(n + i, j)] = a[(r, j)];
                kkt[(j, n + i)] = a[(r, j)];
            }
            rhs[n + i] = b[r];
        }
        let Some(sol) = kkt.lu().solve(&rhs) else {
            continue;
        };
        let x = sol.rows(0, n).into_owned();
        let feasible = (0..m).all(|r| (a.row(r) * &x)[(0, 0)] <= b[r] + 1e-9);
        let lam_ok = (0..k).all(|i| sol[n + i] >= -1e-9);
        if feasible && lam_ok {
            let mut lam = DVector::zeros(m);
            for (i, &r) in active.iter().enumerate() {
                lam[r] = sol[n + i];
            }
            let obj = 0.5 * (x.transpose() * p * &x)[(0, 0)] + q.dot(&x);
            if best.as_ref().is_none_or(|(o, _, _)| obj < *o) {
                best = Some((obj, x, lam));
            }
        }
    }
    best.map(|(_, x, l)| (x, l))
}

/// A model fitted on the paper's plant (200 random trajectories).
pub fn plant_model(map: InputMap) -> KoopmanModel {
    plant_model_for(auvtwin_twin::Preset::Paper, map)
}

/// [`plant_model`] for a preset's plant (random inputs over its whole range).
pub fn plant_model_for(preset: auvtwin_twin::Preset, map: InputMap) -> KoopmanModel {
    use auvtwin_koopman::GramAccumulator;
    use auvtwin_twin::{random_episodes, PlantConfig, RandomDesign};
    let cfg = PlantConfig::preset(preset);
    let mut acc = GramAccumulator::new(Lifting::random(1, 4, 1.0, 1), map);
    random_episodes(
        &cfg,
        &RandomDesign {
            trajectories: 200,
            s_amp: cfg.limits.s_max,
            ..RandomDesign::paper(5)
        },
        |e| e.accumulate(&mut acc).unwrap(),
    );
    KoopmanModel::fit(&mut acc, 1e-6, 0.01).unwrap()
}

/// clarabel's minimiser of ½xᵀPx + qᵀx s.t. Ax ≤ b (dense inputs, tight
/// tolerances), independent of the MPC's own set-up: None unless solved.
pub fn clarabel_reference(
    p: &DMatrix<f64>,
    q: &DVector<f64>,
    a: &DMatrix<f64>,
    b: &DVector<f64>,
) -> Option<DVector<f64>> {
    use clarabel::algebra::CscMatrix;
    use clarabel::solver::{
        DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus,
    };
    let csc = |m: &DMatrix<f64>, upper: bool| {
        let (mut colptr, mut rowval, mut nzval) = (vec![0], vec![], vec![]);
        for j in 0..m.ncols() {
            for i in 0..m.nrows() {
                if m[(i, j)] != 0.0 && (!upper || i <= j) {
                    rowval.push(i);
                    nzval.push(m[(i, j)]);
                }
            }
            colptr.push(rowval.len());
        }
        CscMatrix::new(m.nrows(), m.ncols(), colptr, rowval, nzval)
    };
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .tol_gap_abs(1e-12)
        .tol_gap_rel(1e-12)
        .tol_feas(1e-12)
        .max_iter(200)
        .build()
        .ok()?;
    let mut solver = DefaultSolver::new(
        &csc(p, true),
        q.as_slice(),
        &csc(a, false),
        b.as_slice(),
        &[NonnegativeConeT(a.nrows())],
        settings,
    )
    .ok()?;
    solver.solve();
    matches!(
        solver.solution.status,
        SolverStatus::Solved | SolverStatus::AlmostSolved
    )
    .then(|| DVector::from_column_slice(&solver.solution.x))
}
