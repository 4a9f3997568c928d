//! A dense QP solver for the condensed MPC: the dual active-set method of
//! Goldfarb and Idnani (1983), with every buffer allocated once.
//!
//! Solves `min ½ xᵀ G x + aᵀ x` subject to `A x ≤ b` for a symmetric
//! positive definite `G`. The Cholesky factor of `G` is computed once (per
//! model); each solve starts from the unconstrained minimum and adds the most
//! violated constraint at a time, dropping one whose multiplier would turn
//! negative, keeping `J = L⁻ᵀ Q` and the upper triangular `R` of the active
//! normals up to date with Givens rotations. The number of iterations is
//! bounded; a solve that does not finish reports so.
//!
//! [`DenseQp::certify`] checks the answer's KKT conditions independently
//! (primal and dual feasibility, complementarity, stationarity): the MPC uses
//! an answer only if it passes, and asks clarabel otherwise.

#![allow(clippy::needless_range_loop)] // index loops mirror the maths

use nalgebra::DMatrix;

/// Why a solve gave no answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QpFailure {
    /// No point satisfies the constraints (or they are too ill-conditioned).
    Infeasible,
    /// The iteration bound was reached.
    Iterations,
}

/// The certificate's tolerances.
pub const PRIMAL_TOL: f64 = 1e-9;
pub const DUAL_TOL: f64 = 1e-9;
pub const KKT_REL_TOL: f64 = 1e-8;

/// A dense strictly convex QP with its workspace.
#[derive(Debug, Clone)]
pub struct DenseQp {
    n: usize,
    m: usize,
    /// Rows of the constraints `A x ≤ b`, row-major (m × n).
    a: Vec<f64>,
    /// `G` (n × n, row-major), for the certificate.
    g: Vec<f64>,
    /// `L⁻ᵀ` with `G = L Lᵀ` (n × n, row-major).
    j0: Vec<f64>,
    // Per solve.
    j: Vec<f64>,
    r: Vec<f64>,
    x: Vec<f64>,
    u: Vec<f64>,
    d: Vec<f64>,
    z: Vec<f64>,
    rr: Vec<f64>,
    active: Vec<usize>,
    is_active: Vec<bool>,
    nact: usize,
    iterations: u32,
    max_iter: u32,
    /// The KKT system of the working set for [`DenseQp::polish`]
    /// ((n + n)², its right-hand side and pivots), allocated once.
    kkt: Vec<f64>,
    kkt_rhs: Vec<f64>,
}

#[inline]
fn givens(a: f64, b: f64) -> (f64, f64, f64) {
    // Returns (c, s, h) with [c s; -s c]ᵀ… rotating (a, b) onto (h, 0).
    let h = a.hypot(b);
    if h == 0.0 {
        (1.0, 0.0, 0.0)
    } else {
        (a / h, b / h, h)
    }
}

impl DenseQp {
    /// Sets up the solver for `G` (n × n, symmetric positive definite) and
    /// the constraint rows `A` (m × n). None if `G` is not positive definite.
    pub fn new(g: &DMatrix<f64>, a: &DMatrix<f64>) -> Option<Self> {
        let n = g.nrows();
        let m = a.nrows();
        if g.ncols() != n || a.ncols() != n || n == 0 {
            return None;
        }
        let l = g.clone().cholesky()?.l();
        // L⁻ᵀ: invert the lower triangle, transpose.
        let linv = l.solve_lower_triangular(&DMatrix::identity(n, n))?;
        let j0t = linv.transpose();
        if !j0t.iter().all(|v| v.is_finite()) {
            return None;
        }
        let row_major = |mat: &DMatrix<f64>| -> Vec<f64> {
            let mut v = Vec::with_capacity(mat.nrows() * mat.ncols());
            for i in 0..mat.nrows() {
                for k in 0..mat.ncols() {
                    v.push(mat[(i, k)]);
                }
            }
            v
        };
        Some(DenseQp {
            n,
            m,
            a: row_major(a),
            g: row_major(g),
            j0: row_major(&j0t),
            j: vec![0.0; n * n],
            r: vec![0.0; n * n],
            x: vec![0.0; n],
            u: vec![0.0; n + 1],
            d: vec![0.0; n],
            z: vec![0.0; n],
            rr: vec![0.0; n],
            active: vec![0; n],
            is_active: vec![false; m],
            nact: 0,
            iterations: 0,
            max_iter: (3 * (n + m)).max(50) as u32,
            kkt: vec![0.0; 4 * n * n],
            kkt_rhs: vec![0.0; 2 * n],
        })
    }

    /// Variables.
    pub fn n(&self) -> usize {
        self.n
    }

    /// The solution of the last solve.
    pub fn x(&self) -> &[f64] {
        &self.x
    }

    /// Iterations (constraints added or dropped) of the last solve.
    pub fn iterations(&self) -> u32 {
        self.iterations
    }

    /// Constraints active at the last solution.
    pub fn active(&self) -> &[usize] {
        &self.active[..self.nact]
    }

    #[inline]
    fn row(&self, i: usize) -> &[f64] {
        &self.a[i * self.n..(i + 1) * self.n]
    }

    /// `b_i − a_iᵀ x` (≥ 0 when satisfied).
    #[inline]
    fn slack(&self, i: usize, b: &[f64]) -> f64 {
        let row = self.row(i);
        let mut acc = 0.0;
        for k in 0..self.n {
            acc += row[k] * self.x[k];
        }
        b[i] - acc
    }

    /// Solves with linear term `q` and bounds `b`, starting from the
    /// unconstrained minimum `x0 = −G⁻¹ q` (given). Never allocates.
    pub fn solve(&mut self, q: &[f64], b: &[f64], x0: &[f64]) -> Result<(), QpFailure> {
        let n = self.n;
        debug_assert!(q.len() == n && b.len() == self.m && x0.len() == n);
        self.x.copy_from_slice(x0);
        self.j.copy_from_slice(&self.j0);
        self.nact = 0;
        self.is_active.fill(false);
        self.iterations = 0;
        let scale = b.iter().fold(1.0f64, |a, v| a.max(v.abs()));
        let tol = 1e-12 * scale;
        loop {
            // Step 1: the most violated constraint (in units of its row norm).
            let mut p = usize::MAX;
            let mut worst = -tol;
            for i in 0..self.m {
                if self.is_active[i] {
                    continue;
                }
                let s = self.slack(i, b);
                if s < worst {
                    worst = s;
                    p = i;
                }
            }
            if p == usize::MAX {
                return Ok(());
            }
            // u⁺ = [u; 0] (the new constraint's multiplier in u[nact]).
            self.u[self.nact] = 0.0;
            loop {
                self.iterations += 1;
                if self.iterations > self.max_iter {
                    return Err(QpFailure::Iterations);
                }
                // Step 2a: d = Jᵀ n_p, n_p = −a_p (the constraint as n_pᵀ x ≥ −b_p).
                for k in 0..n {
                    let mut acc = 0.0;
                    for i in 0..n {
                        acc -= self.j[i * n + k] * self.a[p * n + i];
                    }
                    self.d[k] = acc;
                }
                // z = J₂ d₂ (primal direction), r = R⁻¹ d₁ (dual direction).
                let q = self.nact;
                let mut zz = 0.0;
                for i in 0..n {
                    let mut acc = 0.0;
                    for k in q..n {
                        acc += self.j[i * n + k] * self.d[k];
                    }
                    self.z[i] = acc;
                    zz += acc * acc;
                }
                for i in (0..q).rev() {
                    let mut acc = self.d[i];
                    for k in i + 1..q {
                        acc -= self.r[i * n + k] * self.rr[k];
                    }
                    self.rr[i] = acc / self.r[i * n + i];
                }
                // Step 2b: the partial step t1 (a multiplier reaches 0) and the
                // full step t2 (constraint p satisfied).
                let mut t1 = f64::INFINITY;
                let mut l = usize::MAX;
                for k in 0..q {
                    if self.rr[k] > 0.0 {
                        let t = self.u[k] / self.rr[k];
                        if t < t1 {
                            t1 = t;
                            l = k;
                        }
                    }
                }
                let s_p = -self.slack(p, b); // n_pᵀx − (−b_p) = b_p − a_pᵀx … as violation > 0
                let t2 = if zz > 1e-30 {
                    // zᵀ n_p = −zᵀ a_p.
                    let mut zn = 0.0;
                    for i in 0..n {
                        zn -= self.z[i] * self.a[p * n + i];
                    }
                    if zn > 0.0 {
                        s_p / zn
                    } else {
                        f64::INFINITY
                    }
                } else {
                    f64::INFINITY
                };
                let t = t1.min(t2);
                if !t.is_finite() {
                    return Err(QpFailure::Infeasible);
                }
                if t2.is_finite() {
                    for i in 0..n {
                        self.x[i] += t * self.z[i];
                    }
                }
                for k in 0..q {
                    self.u[k] -= t * self.rr[k];
                }
                self.u[q] += t;
                if t == t2 {
                    // Full step: p joins the active set.
                    if !self.add(p) {
                        return Err(QpFailure::Infeasible);
                    }
                    break;
                }
                // Partial step: constraint l leaves.
                self.drop(l);
            }
        }
    }

    /// Adds constraint `p` (its `d = Jᵀ n_p` computed): rotates d onto its
    /// first `nact + 1` entries, updating J, and appends the column to R.
    fn add(&mut self, p: usize) -> bool {
        let n = self.n;
        let q = self.nact;
        for k in (q + 1..n).rev() {
            let (c, s, h) = givens(self.d[k - 1], self.d[k]);
            if h == 0.0 {
                continue;
            }
            self.d[k - 1] = h;
            self.d[k] = 0.0;
            for i in 0..n {
                let a = self.j[i * n + k - 1];
                let b = self.j[i * n + k];
                self.j[i * n + k - 1] = c * a + s * b;
                self.j[i * n + k] = -s * a + c * b;
            }
        }
        if self.d[q].abs() <= 1e-14 * self.d.iter().fold(1.0f64, |a, v| a.max(v.abs())) {
            // Dependent on the active normals.
            return false;
        }
        for i in 0..=q {
            self.r[i * n + q] = self.d[i];
        }
        self.active[q] = p;
        self.is_active[p] = true;
        self.nact += 1;
        true
    }

    /// Drops the active constraint at position `l`: removes its column of R
    /// and restores the triangle with rotations, applied to J as well.
    fn drop(&mut self, l: usize) {
        let n = self.n;
        let q = self.nact;
        self.is_active[self.active[l]] = false;
        for k in l..q - 1 {
            self.active[k] = self.active[k + 1];
            self.u[k] = self.u[k + 1];
            for i in 0..=k + 1 {
                self.r[i * n + k] = self.r[i * n + k + 1];
            }
        }
        // The new multiplier slot moves down with the others.
        self.u[q - 1] = self.u[q];
        // R is now upper Hessenberg in columns l..q-1: rotate rows k, k+1.
        for k in l..q - 1 {
            let (c, s, h) = givens(self.r[k * n + k], self.r[(k + 1) * n + k]);
            if h == 0.0 {
                continue;
            }
            self.r[k * n + k] = h;
            self.r[(k + 1) * n + k] = 0.0;
            for col in k + 1..q - 1 {
                let a = self.r[k * n + col];
                let b = self.r[(k + 1) * n + col];
                self.r[k * n + col] = c * a + s * b;
                self.r[(k + 1) * n + col] = -s * a + c * b;
            }
            for i in 0..n {
                let a = self.j[i * n + k];
                let b = self.j[i * n + k + 1];
                self.j[i * n + k] = c * a + s * b;
                self.j[i * n + k + 1] = -s * a + c * b;
            }
        }
        self.nact -= 1;
    }

    /// Checks the last solution's KKT conditions for `q`, `b`: every row
    /// within [`PRIMAL_TOL`] (relative to `max(1, |b_i|)`), multipliers ≥
    /// −[`DUAL_TOL`], complementarity and stationarity within
    /// [`KKT_REL_TOL`] relative. Never allocates.
    pub fn certify(&self, q: &[f64], b: &[f64]) -> bool {
        let n = self.n;
        if !self.x.iter().all(|v| v.is_finite()) {
            return false;
        }
        for i in 0..self.m {
            if self.slack(i, b) < -PRIMAL_TOL * b[i].abs().max(1.0) {
                return false;
            }
        }
        let mut scale = 1.0f64;
        for k in 0..self.nact {
            let lam = self.u[k];
            if !(lam.is_finite() && lam >= -DUAL_TOL) {
                return false;
            }
            let i = self.active[k];
            // Complementarity: an active constraint holds with equality.
            let s = self.slack(i, b);
            if (lam * s).abs() > KKT_REL_TOL * (1.0 + lam.abs()) * b[i].abs().max(1.0) {
                return false;
            }
        }
        // Stationarity: G x + q + Σ λ_i a_i = 0.
        let mut worst = 0.0f64;
        for r in 0..n {
            let mut gx = 0.0;
            for k in 0..n {
                gx += self.g[r * n + k] * self.x[k];
            }
            let mut at = 0.0;
            for k in 0..self.nact {
                at += self.u[k] * self.a[self.active[k] * n + r];
            }
            scale = scale.max(gx.abs()).max(q[r].abs()).max(at.abs());
            worst = worst.max((gx + q[r] + at).abs());
        }
        worst <= KKT_REL_TOL * scale
    }

    /// Re-solves the last working set's KKT system from scratch,
    /// `[G A_Wᵀ; A_W 0] [x; λ] = [−q; b_W]` (dense LU with partial pivoting in
    /// a workspace allocated once), and takes its `x` and `λ`: this removes
    /// the rounding the updates accumulate when the start (the unconstrained
    /// optimum) lies far from the answer. False if the system is singular.
    /// Certify the result as any other.
    pub fn polish(&mut self, q: &[f64], b: &[f64]) -> bool {
        let (n, na) = (self.n, self.nact);
        let dim = n + na;
        let k = &mut self.kkt[..dim * dim];
        k.fill(0.0);
        for r in 0..n {
            k[r * dim..r * dim + n].copy_from_slice(&self.g[r * n..(r + 1) * n]);
        }
        for (j, &i) in self.active[..na].iter().enumerate() {
            for c in 0..n {
                let a = self.a[i * n + c];
                k[(n + j) * dim + c] = a;
                k[c * dim + n + j] = a;
            }
        }
        let rhs = &mut self.kkt_rhs[..dim];
        for r in 0..n {
            rhs[r] = -q[r];
        }
        for (j, &i) in self.active[..na].iter().enumerate() {
            rhs[n + j] = b[i];
        }
        // Gaussian elimination with partial pivoting, rows swapped in place.
        let scale = k
            .iter()
            .fold(0.0f64, |m, v| m.max(v.abs()))
            .max(f64::MIN_POSITIVE);
        for col in 0..dim {
            let (mut piv, mut best) = (col, 0.0);
            for r in col..dim {
                let v = k[r * dim + col].abs();
                if v > best {
                    (piv, best) = (r, v);
                }
            }
            if best <= 1e-14 * scale || best.is_nan() {
                return false;
            }
            if piv != col {
                for c in 0..dim {
                    k.swap(piv * dim + c, col * dim + c);
                }
                rhs.swap(piv, col);
            }
            let d = k[col * dim + col];
            for r in col + 1..dim {
                let f = k[r * dim + col] / d;
                if f != 0.0 {
                    for c in col..dim {
                        k[r * dim + c] -= f * k[col * dim + c];
                    }
                    rhs[r] -= f * rhs[col];
                }
            }
        }
        for col in (0..dim).rev() {
            let mut acc = rhs[col];
            for c in col + 1..dim {
                acc -= k[col * dim + c] * rhs[c];
            }
            rhs[col] = acc / k[col * dim + col];
        }
        if !rhs.iter().all(|v| v.is_finite()) {
            return false;
        }
        self.x.copy_from_slice(&rhs[..n]);
        self.u[..na].copy_from_slice(&rhs[n..dim]);
        true
    }

    /// The multiplier of each constraint at the last solution (0 if inactive).
    pub fn multipliers(&self, out: &mut [f64]) {
        out.fill(0.0);
        for k in 0..self.nact {
            out[self.active[k]] = self.u[k];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn solve(g: DMatrix<f64>, q: &[f64], a: DMatrix<f64>, b: &[f64]) -> (Vec<f64>, bool) {
        let mut qp = DenseQp::new(&g, &a).unwrap();
        let x0 =
            -(g.clone().cholesky().unwrap().inverse()) * nalgebra::DVector::from_column_slice(q);
        qp.solve(q, b, x0.as_slice()).unwrap();
        (qp.x().to_vec(), qp.certify(q, b))
    }

    #[test]
    fn a_textbook_problem() {
        // min ½(x² + y²) + x  s.t.  x + 2y ≥ 1  →  (−0.6, 0.8).
        let (x, ok) = solve(
            DMatrix::identity(2, 2),
            &[1.0, 0.0],
            DMatrix::from_row_slice(1, 2, &[-1.0, -2.0]),
            &[-1.0],
        );
        assert!(ok);
        assert!(
            (x[0] + 0.6).abs() < 1e-12 && (x[1] - 0.8).abs() < 1e-12,
            "{x:?}"
        );
    }

    #[test]
    fn boxes_with_a_drop() {
        // min ½‖x − c‖² in a box: the answer is c clamped.
        let c = [3.0, -2.0, 0.5, 10.0];
        let q: Vec<f64> = c.iter().map(|v| -v).collect();
        let mut a = DMatrix::zeros(8, 4);
        let mut b = vec![0.0; 8];
        for i in 0..4 {
            a[(i, i)] = 1.0;
            b[i] = 1.0;
            a[(4 + i, i)] = -1.0;
            b[4 + i] = 1.0;
        }
        // A coupling row that becomes active then inactive as others enter.
        let mut a2 = DMatrix::zeros(9, 4);
        a2.view_mut((0, 0), (8, 4)).copy_from(&a);
        a2[(8, 0)] = 1.0;
        a2[(8, 3)] = 1.0;
        let mut b2 = b.clone();
        b2.push(1.5);
        let (x, ok) = solve(DMatrix::identity(4, 4), &q, a2, &b2);
        assert!(ok, "{x:?}");
        // x0 + x3 ≤ 1.5 with both pushed to 1: the optimum splits the cut.
        assert!((x[0] + x[3] - 1.5).abs() < 1e-9, "{x:?}");
        assert!((x[1] + 1.0).abs() < 1e-12 && (x[2] - 0.5).abs() < 1e-12);
    }

    #[test]
    fn infeasible_constraints_are_reported() {
        let g = DMatrix::identity(1, 1);
        let a = DMatrix::from_row_slice(2, 1, &[1.0, -1.0]);
        let mut qp = DenseQp::new(&g, &a).unwrap();
        // x ≤ −1 and x ≥ 1.
        assert!(qp.solve(&[0.0], &[-1.0, -1.0], &[0.0]).is_err());
    }
}
