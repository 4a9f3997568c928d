//! EDMD with a bound on the spectral radius of `A`: the least-squares fit
//! of [`crate::fit`] restricted to models whose every mode decays at least
//! as fast as the bound says,
//!
//! `min ‖Ȳ − A X̄ − B U‖²_F + α ‖[A, B]‖²  s.t.  ρ(A) ≤ ρ̄`.
//!
//! `ρ(A) ≤ ρ̄` is not a convex set, but for any invertible `M` the set
//! `{A : ‖M A M⁻¹‖₂ ≤ ρ̄}` is convex and lies inside it (`ρ(A) ≤ ‖M A M⁻¹‖₂`).
//! With `M = V⁻¹`, `V` a real eigenbasis of a model (real and imaginary
//! parts for a complex pair), `‖M A M⁻¹‖₂ = ρ(A)` at that model: the slice
//! is the widest of its kind around it. On each slice the fit is a convex
//! problem, solved to a duality gap of 1e-10 of its excess cost by a
//! barrier method (the linear matrix inequality `[[ρ̄ I, Z], [Zᵀ, ρ̄ I]] ⪰
//! 0` on `Z = M A M⁻¹`, Newton steps on `t·cost − log det`, the cost's
//! Hessian solved directly however ill-conditioned the Gram matrix); the
//! metric is then taken again from the answer's eigenbasis, while the
//! cost falls. That is the alternation of pykoop's spectral-radius-
//! constrained EDMD (Dahdah and Forbes, a bilinear matrix inequality solved
//! by fixing the Lyapunov metric and the model in turn), with the metric
//! step closed-form. Every iterate is strictly inside its slice, so the
//! answer meets the bound by construction, not by a rescaling.
//!
//! The cost is the paper's; where the unconstrained fit meets the bound it
//! is the answer.

use nalgebra::{DMatrix, DVector};

/// The largest lifted dimension fitted on slices: the barrier's Newton
/// system has `N(N+1)` unknowns coupled through `N⁴` Hessian entries.
pub const MAX_STABLE_DIM: usize = 32;
/// Newton steps per centring, and metrics (slices) tried.
const MAX_NEWTON: usize = 30;
const MAX_METRICS: usize = 64;
/// A slice whose answer lowers the excess cost by less than this fraction
/// ends the alternation. The alternation creeps: on the paper's
/// signed-square fit a stop at 1e-3 (after 10 slices) left its held-out
/// error 1.17× the unconstrained fit's; at 1e-5 (24 slices) 1.04×.
const MIN_GAIN: f64 = 1e-5;
/// The duality gap a slice is solved to, relative to its start's excess
/// cost over the unconstrained minimum.
const GAP: f64 = 1e-9;
/// An eigenbasis worse conditioned than this is not used as a metric.
const MAX_BASIS_COND: f64 = 1e8;

/// What the constrained fit did, for the fit's report.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Stabilised {
    /// ρ(A) of the unconstrained fit.
    pub unconstrained_radius: f64,
    /// Whether the bound was active (else the unconstrained fit is the answer).
    pub constrained: bool,
    /// Newton steps over all slices.
    pub iterations: usize,
    /// Slices (metrics) solved.
    pub metrics: usize,
}

/// `[A, B]` minimising `tr(W G Wᵀ) − 2 tr(H Wᵀ)` (G the regularised Gram
/// matrix, N+1 square; H the N × (N+1) cross sums) subject to ρ(A) ≤
/// `bound`, from the unconstrained minimiser `w0` (`H = W₀ G`). None when
/// the lifted dimension exceeds [`MAX_STABLE_DIM`] or no slice could be
/// solved (a defective spectrum in every metric tried).
pub(crate) fn constrain(
    g: &DMatrix<f64>,
    w0: &DMatrix<f64>,
    bound: f64,
) -> Option<(DMatrix<f64>, Stabilised)> {
    let n = w0.nrows();
    let rho0 = crate::model::spectral_radius(&w0.columns(0, n).into_owned());
    let mut report = Stabilised {
        unconstrained_radius: rho0,
        ..Stabilised::default()
    };
    if rho0.is_nan() || rho0 <= bound {
        return Some((w0.clone(), report));
    }
    if n > MAX_STABLE_DIM {
        return None;
    }
    report.constrained = true;
    let cost = |w: &DMatrix<f64>| {
        let e = w - w0;
        (&e * g * e.transpose()).trace()
    };
    let mut best: Option<(f64, DMatrix<f64>)> = None;
    let mut from = w0.clone();
    for _ in 0..MAX_METRICS {
        let basis =
            eigenbasis(&from.columns(0, n).into_owned()).unwrap_or_else(|| DMatrix::identity(n, n));
        let Some((w, steps)) = barrier(g, w0, &from, &basis, bound) else {
            break;
        };
        report.iterations += steps;
        report.metrics += 1;
        let c = cost(&w);
        let better = best.as_ref().is_none_or(|(b, _)| c < *b * (1.0 - MIN_GAIN));
        if !better {
            break;
        }
        from = w.clone();
        best = Some((c, w));
    }
    best.map(|(_, w)| (w, report))
}

/// A real basis `V` in which `A` is block diagonal with its eigenvalues
/// (2 × 2 rotation-scalings for complex pairs), columns of unit norm; None
/// when the spectrum is defective or clustered (V ill-conditioned).
fn eigenbasis(a: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let n = a.nrows();
    let schur = nalgebra::linalg::Schur::try_new(a.clone(), f64::EPSILON, 200 * n)?;
    let mut v = DMatrix::zeros(n, n);
    let mut col = 0;
    for l in schur.complex_eigenvalues().iter() {
        if l.im < 0.0 {
            continue; // the conjugate of a pair taken with its upper member
        }
        let shifted = a - DMatrix::identity(n, n) * l.re;
        if l.im == 0.0 {
            if col >= n {
                return None;
            }
            v.set_column(col, &null_vector(&shifted)?);
            col += 1;
        } else {
            // (A − aI) x + b y = 0, −b x + (A − aI) y = 0.
            let mut k = DMatrix::zeros(2 * n, 2 * n);
            k.view_mut((0, 0), (n, n)).copy_from(&shifted);
            k.view_mut((n, n), (n, n)).copy_from(&shifted);
            for i in 0..n {
                k[(i, n + i)] = l.im;
                k[(n + i, i)] = -l.im;
            }
            let xy = null_vector(&k)?;
            let (x, y) = orthogonal_phase(xy.rows(0, n).into_owned(), xy.rows(n, n).into_owned());
            if col + 1 >= n {
                return None;
            }
            let norm = (x.norm_squared() + y.norm_squared()).sqrt();
            v.set_column(col, &(&x / norm));
            v.set_column(col + 1, &(&y / norm));
            col += 2;
        }
    }
    if col != n {
        return None;
    }
    let sv = v
        .clone()
        .try_svd(false, false, f64::EPSILON, 200 * n)?
        .singular_values;
    let (lo, hi) = sv.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), s| {
        (lo.min(*s), hi.max(*s))
    });
    (lo > 0.0 && hi / lo <= MAX_BASIS_COND).then_some(v)
}

/// The unit vector `x` minimising `‖K x‖` (the right singular vector of the
/// smallest singular value).
fn null_vector(k: &DMatrix<f64>) -> Option<DVector<f64>> {
    let m = k.ncols();
    let svd = k.clone().try_svd(false, true, f64::EPSILON, 200 * m)?;
    let vt = svd.v_t?;
    let (i, _) = svd
        .singular_values
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    Some(vt.row(i).transpose())
}

/// `x + i y` turned by the phase that makes `x ⊥ y` (the best conditioned
/// real pair spanning the same invariant plane).
fn orthogonal_phase(x: DVector<f64>, y: DVector<f64>) -> (DVector<f64>, DVector<f64>) {
    let (xx, yy, xy) = (x.norm_squared(), y.norm_squared(), x.dot(&y));
    let theta = 0.5 * (2.0 * xy).atan2(xx - yy);
    let (c, s) = (theta.cos(), theta.sin());
    // (x + iy) e^{−iθ}.
    (&x * c + &y * s, &y * c - &x * s)
}

/// The minimiser of the cost over the slice `‖V⁻¹ A V‖₂ ≤ r` by the barrier
/// method (see the module's notes), from `from` if it is strictly inside,
/// else from the unconstrained `A` shrunk inside in this metric. Returns
/// `[A, B]` strictly inside, and the Newton steps; None without a strictly
/// feasible start or a positive definite Newton system.
fn barrier(
    g: &DMatrix<f64>,
    w0: &DMatrix<f64>,
    from: &DMatrix<f64>,
    v: &DMatrix<f64>,
    r: f64,
) -> Option<(DMatrix<f64>, usize)> {
    let n = w0.nrows();
    let m = g.nrows();
    let minv = v.clone().try_inverse()?;
    let (nn, dim) = (n * n, n * m);
    // Jacobi scaling: unknowns W̃ = W D⁻¹ with D = diag(G_jj)^{-1/2}, whose
    // cost Hessian D G D has a unit diagonal (the Newton systems are that
    // much better conditioned); then A = W̃_A D_A and Z = V⁻¹ W̃_A (D_A V).
    let d = DVector::from_fn(m, |j, _| 1.0 / g[(j, j)].max(f64::MIN_POSITIVE).sqrt());
    let g = &DMatrix::from_fn(m, m, |i, j| g[(i, j)] * d[i] * d[j]);
    let unscale = |w: &DMatrix<f64>| DMatrix::from_fn(n, m, |i, j| w[(i, j)] * d[j]);
    let scale = |w: &DMatrix<f64>| DMatrix::from_fn(n, m, |i, j| w[(i, j)] / d[j]);
    let dv = DMatrix::from_fn(n, n, |l, j| d[l] * v[(l, j)]);
    let (w0, from) = (&scale(w0), &scale(from));
    // Unknowns vec(W) column-major (index i + n j). vec(Z) = vec(V⁻¹ A V)
    // = (Vᵀ ⊗ V⁻¹) vec(A) = T vec(A).
    let mut t_map = DMatrix::zeros(nn, nn);
    for j in 0..n {
        for i in 0..n {
            for l in 0..n {
                for k in 0..n {
                    t_map[(i + n * j, k + n * l)] = minv[(i, k)] * dv[(l, j)];
                }
            }
        }
    }
    // The cost ½ (x − x₀)ᵀ Q (x − x₀) with Q = 2 (G ⊗ I_n).
    let mut q = DMatrix::zeros(dim, dim);
    for j in 0..m {
        for l in 0..m {
            for i in 0..n {
                q[(i + n * j, i + n * l)] = 2.0 * g[(j, l)];
            }
        }
    }
    let x0 = DVector::from_column_slice(w0.as_slice());
    let cost = |x: &DVector<f64>| {
        let e = x - &x0;
        0.5 * e.dot(&(&q * &e))
    };
    let t_map_t = t_map.transpose();
    let z_of =
        |x: &DVector<f64>| DMatrix::from_column_slice(n, n, (&t_map * x.rows(0, nn)).as_slice());
    let log_barrier = |z: &DMatrix<f64>| -> Option<f64> {
        let ch = lmi(z, r).cholesky()?;
        Some(-2.0 * ch.l().diagonal().iter().map(|d| d.ln()).sum::<f64>())
    };
    let mut x = DVector::from_column_slice(from.as_slice());
    // From the last slice's answer (inside this one, which is wider there)
    // the path starts far along: the answer is near the optimum already.
    let warm = log_barrier(&z_of(&x)).is_some();
    if !warm {
        let z0 = z_of(&x0);
        let top = z0
            .clone()
            .try_svd(false, false, f64::EPSILON, 200 * n)?
            .singular_values
            .max();
        // Z shrunk inside, as scaled unknowns: W̃_A = V Z (D_A V)⁻¹.
        let za = z0 * (0.99 * r / top.max(f64::MIN_POSITIVE));
        let a0 = v * za * dv.clone().try_inverse()?;
        x = DVector::from_column_slice(with_best_b(g, w0, &a0).as_slice());
        log_barrier(&z_of(&x))?;
    }
    let excess = cost(&x);
    let weight = (2 * n) as f64; // the barrier parameter of a 2N × 2N LMI
    let mut steps = 0;
    if excess.is_nan() || excess <= 0.0 {
        return Some((
            unscale(&DMatrix::from_column_slice(n, m, x.as_slice())),
            steps,
        ));
    }
    let mut t = weight / (excess * if warm { 1e-2 } else { 1.0 });
    let mut hz = DMatrix::zeros(nn, nn);
    while weight / t > GAP * excess {
        for _ in 0..MAX_NEWTON {
            let z = z_of(&x);
            let p = lmi(&z, r).cholesky()?.inverse();
            let (p11, p12, p22) = (
                p.view((0, 0), (n, n)),
                p.view((0, n), (n, n)),
                p.view((n, n), (n, n)),
            );
            // ∇_Z (−log det F) = −2 P₁₂; its Hessian at (i + n j, k + n l)
            // is 2 (P₁₁[i,k] P₂₂[j,l] + P₁₂[i,l] P₁₂[k,j]).
            let gz = DVector::from_iterator(nn, p12.iter().map(|v| -2.0 * v));
            for j in 0..n {
                for i in 0..n {
                    for l in 0..n {
                        for k in 0..n {
                            hz[(i + n * j, k + n * l)] =
                                2.0 * (p11[(i, k)] * p22[(j, l)] + p12[(i, l)] * p12[(k, j)]);
                        }
                    }
                }
            }
            let mut grad = (&q * (&x - &x0)) * t;
            let gb = &t_map_t * gz;
            grad.rows_mut(0, nn).zip_apply(&gb, |a, b| *a += b);
            let mut hess = &q * t;
            let hb = &t_map_t * &hz * &t_map;
            hess.view_mut((0, 0), (nn, nn))
                .zip_apply(&hb, |a, b| *a += b);
            let Some(chol) = positive_definite(hess) else {
                // Rounding has made the Newton system indefinite even with
                // a shift: the iterate is strictly inside and as near the
                // centre as it can be computed.
                return Some((
                    unscale(&DMatrix::from_column_slice(n, m, x.as_slice())),
                    steps,
                ));
            };
            let step = -chol.solve(&grad);
            let decrement = -grad.dot(&step);
            steps += 1;
            if decrement.is_nan() || decrement <= 1e-10 {
                break;
            }
            // Backtracking inside the slice (Armijo on t·cost + barrier).
            let now = t * cost(&x) + log_barrier(&z)?;
            let mut s = 1.0;
            loop {
                let cand = &x + &step * s;
                if let Some(b) = log_barrier(&z_of(&cand)) {
                    if t * cost(&cand) + b <= now - 0.25 * s * decrement {
                        x = cand;
                        break;
                    }
                }
                s *= 0.5;
                if s < 1e-10 {
                    // No progress at this t: the centre is as good as the
                    // rounding allows.
                    break;
                }
            }
            if s < 1e-10 {
                break;
            }
        }
        t *= 8.0;
    }
    Some((
        unscale(&DMatrix::from_column_slice(n, m, x.as_slice())),
        steps,
    ))
}

/// The Cholesky factor of a matrix positive definite in exact arithmetic,
/// shifted by up to 1e-8 of its largest diagonal entry where rounding made
/// it fail (the line search checks whatever step the factor gives).
fn positive_definite(m: DMatrix<f64>) -> Option<nalgebra::linalg::Cholesky<f64, nalgebra::Dyn>> {
    let top = m.diagonal().amax();
    let mut shift = 0.0;
    for _ in 0..5 {
        let mut k = m.clone();
        for i in 0..k.nrows() {
            k[(i, i)] += shift;
        }
        if let Some(ch) = k.cholesky() {
            return Some(ch);
        }
        shift = if shift == 0.0 {
            1e-16 * top
        } else {
            shift * 100.0
        };
    }
    None
}

/// `[[r I, Z], [Zᵀ, r I]]`, positive definite exactly when `‖Z‖₂ < r`.
fn lmi(z: &DMatrix<f64>, r: f64) -> DMatrix<f64> {
    let n = z.nrows();
    let mut f = DMatrix::identity(2 * n, 2 * n) * r;
    f.view_mut((0, n), (n, n)).copy_from(z);
    f.view_mut((n, 0), (n, n)).copy_from(&z.transpose());
    f
}

/// `[A, B]` with `B` minimising the cost for this `A`: the cost's gradient
/// in `B`, `2 (W − W₀) G[:, n..]`, set to 0.
fn with_best_b(g: &DMatrix<f64>, w0: &DMatrix<f64>, a: &DMatrix<f64>) -> DMatrix<f64> {
    let n = w0.nrows();
    let k = g.nrows() - n;
    let da = a - w0.columns(0, n);
    let rhs = &da * g.view((0, n), (n, k));
    let db = match g.view((n, n), (k, k)).into_owned().cholesky() {
        Some(ch) => -ch.solve(&rhs.transpose()).transpose(),
        None => DMatrix::zeros(n, k),
    };
    let mut w = w0.clone();
    w.columns_mut(0, n).copy_from(a);
    let b = w0.columns(n, k) + db;
    w.columns_mut(n, k).copy_from(&b);
    w
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_eigenbasis_makes_the_norm_the_spectral_radius() {
        // Real and complex modes, non-normal.
        let a = DMatrix::from_row_slice(
            4,
            4,
            &[
                0.9, 0.5, 0.1, 0.0, 0.0, 0.7, 0.3, -0.2, 0.0, -0.4, 0.7, 0.1, 0.0, 0.0, 0.0, 1.01,
            ],
        );
        let v = eigenbasis(&a).expect("distinct modes");
        let m = v.clone().try_inverse().unwrap();
        let two_norm = (&m * &a * &v).svd(false, false).singular_values.max();
        let rho = crate::model::spectral_radius(&a);
        assert!((two_norm - rho).abs() < 1e-10, "{two_norm} vs {rho}");
    }

    #[test]
    fn a_fit_that_is_already_stable_is_left_alone() {
        let g = DMatrix::from_row_slice(2, 2, &[2.0, 0.1, 0.1, 1.0]);
        let w0 = DMatrix::from_row_slice(1, 2, &[0.5, 0.3]);
        let (w, r) = constrain(&g, &w0, 1.0).unwrap();
        assert_eq!(w, w0);
        assert!(!r.constrained);
    }
}
