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
    /// [`DenseQp::solve_warm`] had no usable working set (none yet, a
    /// refresh due, or a nearly dependent one): solve cold.
    NoWarmStart,
}

/// Warm solves in a row before [`DenseQp::solve_warm`] starts afresh.
pub const WARM_REFRESH: u32 = 100;

/// The certificate's tolerances.
pub const PRIMAL_TOL: f64 = 1e-9;
pub const DUAL_TOL: f64 = 1e-9;
pub const KKT_REL_TOL: f64 = 1e-8;

/// The solver's own stop: every inactive row's violation over
/// `max(1, |b_i|)` at most this, a thousandth of [`PRIMAL_TOL`], so an answer
/// it calls optimal is inside the certificate's tolerance with room for the
/// rounding of the products.
pub const STOP_TOL: f64 = 1e-3 * PRIMAL_TOL;

/// Relative size below which a new constraint's normal counts as dependent
/// on the active ones.
const DEPENDENCE_TOL: f64 = 1e-14;

/// Whether the part of a constraint's normal outside the active normals'
/// span (`outside`, in the factor's metric) is rounding against the whole
/// (`whole`, the largest component of `Jᵀ n_p`). One relative test for both
/// places that ask (the step length and the factor update); an absolute
/// threshold took every constraint of a problem scaled by 1e-16 for a
/// dependent one.
fn dependent(outside: f64, whole: f64) -> bool {
    outside.is_nan() || outside <= DEPENDENCE_TOL * whole
}

/// KKT residuals of an answer, each ≥ 0 and relative: the worst row
/// violation over `max(1, |b_i|)`, the most negative multiplier, the worst
/// `|λ_i s_i| / ((1 + |λ_i|) max(1, |b_i|))`, and the worst row of
/// `G x + q + Aᵀ λ` over the sum of its terms' magnitudes.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Kkt {
    pub primal: f64,
    pub dual: f64,
    pub complementarity: f64,
    pub stationarity: f64,
}

impl Kkt {
    const NOT_FINITE: Kkt = Kkt {
        primal: f64::INFINITY,
        dual: f64::INFINITY,
        complementarity: f64::INFINITY,
        stationarity: f64::INFINITY,
    };

    /// Within [`PRIMAL_TOL`], [`DUAL_TOL`] and [`KKT_REL_TOL`].
    pub fn passes(&self) -> bool {
        self.primal <= PRIMAL_TOL
            && self.dual <= DUAL_TOL
            && self.complementarity <= KKT_REL_TOL
            && self.stationarity <= KKT_REL_TOL
    }
}

/// A dense strictly convex QP with its workspace.
#[derive(Debug, Clone)]
pub struct DenseQp {
    n: usize,
    m: usize,
    /// Rows of the constraints `A x ≤ b`, row-major (m × n).
    a: Vec<f64>,
    /// The same rows for forming `A x` at once: row `i` is stored either by
    /// its own nonzeros or, where that is shorter, by its difference from
    /// row `i − 1` (the MPC's rows of cumulative sums differ by one entry
    /// from their predecessors, so `A x` costs O(m) instead of O(m n)).
    diff: Vec<bool>,
    rptr: Vec<usize>,
    ridx: Vec<usize>,
    rval: Vec<f64>,
    /// Each row's nonzeros lie in `span[i].0 .. span[i].1`.
    span: Vec<(usize, usize)>,
    /// `G` (n × n, row-major), for the certificate.
    g: Vec<f64>,
    /// `J₀ = L⁻ᵀ` with `G = L Lᵀ`, column-major (column k of J₀ is row k of
    /// L⁻¹, nonzero in its first k + 1 entries).
    j0: Vec<f64>,
    // Per solve. `j` is column-major (the updates rotate pairs of columns).
    j: Vec<f64>,
    r: Vec<f64>,
    x: Vec<f64>,
    ax: Vec<f64>,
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
    kkt_b: Vec<f64>,
    kkt_res: Vec<f64>,
    kkt_piv: Vec<usize>,
    /// Rows chosen for the next round of [`DenseQp::crossover`].
    mark: Vec<u8>,
    /// Whether the factors and the working set are those of a finished
    /// solve (a warm start may reuse them), and warm solves since the last
    /// cold one.
    warm: bool,
    warm_solves: u32,
}

#[inline]
fn givens(a: f64, b: f64) -> (f64, f64, f64) {
    // Returns (c, s, h) with [c s; -s c]ᵀ… rotating (a, b) onto (h, 0).
    // hypot's care for overflow costs more than the whole rotation; the
    // entries here are far from 1e150.
    let mut h = (a * a + b * b).sqrt();
    if !h.is_finite() {
        h = a.hypot(b);
    }
    if h == 0.0 {
        (1.0, 0.0, 0.0)
    } else {
        (a / h, b / h, h)
    }
}

/// Rotates the pair `(x, y)` elementwise: `x ← c x + s y`, `y ← −s x + c y`.
#[inline]
fn rotate(x: &mut [f64], y: &mut [f64], c: f64, s: f64) {
    for (a, b) in x.iter_mut().zip(y.iter_mut()) {
        let (va, vb) = (*a, *b);
        *a = c * va + s * vb;
        *b = -s * va + c * vb;
    }
}

/// `xᵀ y` over the shorter length, with four partial sums (a single
/// running sum is bound by the latency of each add).
#[inline]
pub(crate) fn dot(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len().min(y.len());
    let (x, y) = (&x[..n], &y[..n]);
    let mut acc = [0.0; 4];
    let (xc, yc) = (x.chunks_exact(4), y.chunks_exact(4));
    let (xr, yr) = (xc.remainder(), yc.remainder());
    for (a, b) in xc.zip(yc) {
        acc[0] += a[0] * b[0];
        acc[1] += a[1] * b[1];
        acc[2] += a[2] * b[2];
        acc[3] += a[3] * b[3];
    }
    let mut tail = 0.0;
    for (a, b) in xr.iter().zip(yr) {
        tail += a * b;
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// A matrix's entries row by row.
pub(crate) fn row_major(mat: &DMatrix<f64>) -> Vec<f64> {
    let mut v = Vec::with_capacity(mat.nrows() * mat.ncols());
    for i in 0..mat.nrows() {
        for k in 0..mat.ncols() {
            v.push(mat[(i, k)]);
        }
    }
    v
}

/// Solves `LU x = P rhs` in place with the factors and swaps [`DenseQp::polish`] leaves.
fn lu_solve(k: &[f64], piv: &[usize], dim: usize, x: &mut [f64]) {
    for col in 0..dim {
        x.swap(col, piv[col]);
    }
    for r in 0..dim {
        let acc = x[r] - dot(&k[r * dim..r * dim + r], &x[..r]);
        x[r] = acc;
    }
    for r in (0..dim).rev() {
        let acc = x[r] - dot(&k[r * dim + r + 1..(r + 1) * dim], &x[r + 1..dim]);
        x[r] = acc / k[r * dim + r];
    }
}

/// Two distinct columns of a column-major n × n matrix, mutably.
#[inline]
fn columns(j: &mut [f64], n: usize, k: usize, l: usize) -> (&mut [f64], &mut [f64]) {
    debug_assert!(k < l);
    let (lo, hi) = j.split_at_mut(l * n);
    (&mut lo[k * n..(k + 1) * n], &mut hi[..n])
}

/// `L⁻¹` (row-major, lower triangular) of the Cholesky factor of `G`
/// (row-major n × n); None unless `G` is numerically positive definite.
/// Also returns the factor's smallest and largest diagonal entries.
pub(crate) fn cholesky_inverse(g: &[f64], n: usize) -> Option<(Vec<f64>, f64, f64)> {
    let mut l = vec![0.0; n * n];
    for i in 0..n {
        for k in 0..=i {
            let acc = g[i * n + k] - dot(&l[i * n..i * n + k], &l[k * n..k * n + k]);
            if i == k {
                if !(acc > 0.0 && acc.is_finite()) {
                    return None;
                }
                l[i * n + i] = acc.sqrt();
            } else {
                l[i * n + k] = acc / l[k * n + k];
            }
        }
    }
    let (lo, hi) = (0..n).fold((f64::INFINITY, 0.0f64), |(lo, hi), i| {
        (lo.min(l[i * n + i]), hi.max(l[i * n + i]))
    });
    // Forward substitution for L⁻¹, built transposed (`t[c][i] = L⁻¹_{ic}`)
    // so that each entry is one contiguous dot product.
    let mut t = vec![0.0; n * n];
    for i in 0..n {
        t[i * n + i] = 1.0 / l[i * n + i];
        for c in 0..i {
            let acc = -dot(&l[i * n + c..i * n + i], &t[c * n + c..c * n + i]);
            t[c * n + i] = acc / l[i * n + i];
        }
    }
    let mut inv = vec![0.0; n * n];
    for i in 0..n {
        for c in 0..=i {
            inv[i * n + c] = t[c * n + i];
        }
    }
    inv.iter().all(|v| v.is_finite()).then_some((inv, lo, hi))
}

/// `−G⁻¹ q = −L⁻ᵀ (L⁻¹ q)` into `out[..n]`, from `L⁻¹` (row-major, lower
/// triangular) of `G = L Lᵀ`: n² multiply-adds. Never allocates.
pub(crate) fn unconstrained(l_inv: &[f64], n: usize, q: &[f64], out: &mut [f64]) {
    out[..n].fill(0.0);
    for k in 0..n {
        let row = &l_inv[k * n..k * n + k + 1];
        let y = dot(row, &q[..k + 1]);
        for (o, c) in out[..k + 1].iter_mut().zip(row) {
            *o -= y * c;
        }
    }
}

impl DenseQp {
    /// Sets up the solver for `G` (n × n, symmetric positive definite) and
    /// the constraint rows `A` (m × n). None if `G` is not positive definite.
    pub fn new(g: &DMatrix<f64>, a: &DMatrix<f64>) -> Option<Self> {
        let n = g.nrows();
        let (l_inv, _, _) = cholesky_inverse(&row_major(g), n)?;
        Self::with_factor(g, a, l_inv)
    }

    /// [`DenseQp::new`] with `L⁻¹` (row-major, lower triangular) of `G = L
    /// Lᵀ` already computed. None if the sizes do not match or an entry is
    /// not finite.
    pub(crate) fn with_factor(g: &DMatrix<f64>, a: &DMatrix<f64>, l_inv: Vec<f64>) -> Option<Self> {
        let n = g.nrows();
        let m = a.nrows();
        if g.ncols() != n || a.ncols() != n || n == 0 || l_inv.len() != n * n {
            return None;
        }
        if !l_inv.iter().all(|v| v.is_finite()) {
            return None;
        }
        let g = row_major(g);
        // Column-major J₀ = L⁻ᵀ is L⁻¹ row-major.
        let j0 = l_inv;
        let a = row_major(a);
        let (mut diff, mut rptr, mut ridx, mut rval) =
            (Vec::new(), vec![0], Vec::new(), Vec::new());
        let mut span = Vec::with_capacity(m);
        for i in 0..m {
            let row = &a[i * n..(i + 1) * n];
            let own = row.iter().filter(|v| **v != 0.0).count();
            let by_diff = i > 0 && {
                let prev = &a[(i - 1) * n..i * n];
                row.iter().zip(prev).filter(|(x, y)| x != y).count() < own
            };
            for k in 0..n {
                let v = if by_diff {
                    row[k] - a[(i - 1) * n + k]
                } else {
                    row[k]
                };
                if v != 0.0 {
                    ridx.push(k);
                    rval.push(v);
                }
            }
            diff.push(by_diff);
            rptr.push(ridx.len());
            let lo = row.iter().position(|v| *v != 0.0).unwrap_or(0);
            let hi = row.iter().rposition(|v| *v != 0.0).map_or(0, |h| h + 1);
            span.push((lo, hi.max(lo)));
        }
        Some(DenseQp {
            n,
            m,
            a,
            diff,
            rptr,
            ridx,
            rval,
            span,
            g,
            j: j0.clone(),
            j0,
            r: vec![0.0; n * n],
            x: vec![0.0; n],
            ax: vec![0.0; m],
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
            kkt_b: vec![0.0; 2 * n],
            kkt_res: vec![0.0; 2 * n],
            kkt_piv: vec![0; 2 * n],
            mark: vec![0; m],
            warm: false,
            warm_solves: 0,
        })
    }

    /// The unconstrained minimum `−G⁻¹ q` into `out`. Never allocates.
    pub fn unconstrained(&self, q: &[f64], out: &mut [f64]) {
        unconstrained(&self.j0, self.n, q, out);
    }

    /// `A x` for every row, into `ax` (difference-coded rows).
    fn form_ax(&mut self) {
        let mut prev = 0.0;
        for i in 0..self.m {
            let mut acc = if self.diff[i] { prev } else { 0.0 };
            for p in self.rptr[i]..self.rptr[i + 1] {
                acc += self.rval[p] * self.x[self.ridx[p]];
            }
            self.ax[i] = acc;
            prev = acc;
        }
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

    /// `b_i − a_iᵀ x` (≥ 0 when satisfied).
    #[inline]
    fn slack(&self, i: usize, b: &[f64]) -> f64 {
        let (lo, hi) = self.span[i];
        b[i] - dot(&self.a[i * self.n + lo..i * self.n + hi], &self.x[lo..hi])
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
        self.warm_solves = 0;
        let r = self.iterate(b);
        self.warm = r.is_ok();
        r
    }

    /// Solves with linear term `q` and bounds `b` from the last solve's
    /// working set: its factors (`J`, `R`) depend on `G` and the rows only,
    /// so the minimum on that set for the new `q`, `b` costs about 3 n²
    /// (see [`DenseQp::on_working_set`]); rows whose multipliers come out
    /// negative leave, most negative first, until the start is dual
    /// feasible, and the dual iterations go on from there. Without a
    /// usable last solve, or every [`WARM_REFRESH`] warm solves (rounding
    /// in the updated factors), it returns [`QpFailure::NoWarmStart`] and
    /// the caller solves cold ([`DenseQp::solve`]). Never allocates.
    pub fn solve_warm(&mut self, q: &[f64], b: &[f64]) -> Result<(), QpFailure> {
        if !self.warm || self.warm_solves >= WARM_REFRESH {
            return Err(QpFailure::NoWarmStart);
        }
        self.warm_solves += 1;
        self.iterations = 0;
        loop {
            self.on_working_set(q, b);
            let (mut worst, mut l) = (0.0, usize::MAX);
            for k in 0..self.nact {
                if !self.u[k].is_finite() {
                    // A nearly dependent set: start afresh.
                    self.warm = false;
                    return Err(QpFailure::NoWarmStart);
                }
                if self.u[k] < worst {
                    (worst, l) = (self.u[k], k);
                }
            }
            if l == usize::MAX {
                break;
            }
            self.iterations += 1;
            self.drop(l);
        }
        let r = self.iterate(b);
        self.warm = r.is_ok();
        r
    }

    /// The minimum on the current working set as equalities, and its
    /// multipliers, from the factors: with `JᵀN = [R; 0]` (N the active
    /// normals `n_p = −a_p`, so `N_Aᵀ x = −b_A`), `x = J₁ R⁻ᵀ(−b_A) − J₂ J₂ᵀ q`
    /// and `u = R⁻¹ (R⁻ᵀ(−b_A) + J₁ᵀ q)`.
    fn on_working_set(&mut self, q: &[f64], b: &[f64]) {
        let (n, na) = (self.n, self.nact);
        for k in 0..na {
            let mut acc = -b[self.active[k]];
            for i in 0..k {
                acc -= self.r[i * n + k] * self.rr[i];
            }
            self.rr[k] = acc / self.r[k * n + k];
        }
        self.x.fill(0.0);
        for k in 0..n {
            let col = &self.j[k * n..(k + 1) * n];
            let jq = dot(col, q);
            let w = if k < na { self.rr[k] } else { -jq };
            if w != 0.0 {
                for (xi, c) in self.x.iter_mut().zip(col) {
                    *xi += w * c;
                }
            }
            if k < na {
                self.d[k] = self.rr[k] + jq;
            }
        }
        for k in (0..na).rev() {
            let mut acc = self.d[k];
            for i in k + 1..na {
                acc -= self.r[k * n + i] * self.u[i];
            }
            self.u[k] = acc / self.r[k * n + k];
        }
    }

    /// The dual iterations from the current state (x the minimum on the
    /// working set, its multipliers ≥ 0, the factors up to date).
    fn iterate(&mut self, b: &[f64]) -> Result<(), QpFailure> {
        let n = self.n;
        loop {
            // Step 1: the most violated constraint, each row's violation
            // measured as the certificate does (over max(1, |b_i|)), so that
            // the solver stops only inside the certificate's tolerance.
            self.form_ax();
            let mut p = usize::MAX;
            let mut worst = -STOP_TOL;
            for i in 0..self.m {
                if self.is_active[i] {
                    continue;
                }
                let s = (b[i] - self.ax[i]) / b[i].abs().max(1.0);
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
                self.load_d(p);
                // z = J₂ d₂ (primal direction), r = R⁻¹ d₁ (dual direction).
                let q = self.nact;
                self.z.fill(0.0);
                for k in q..n {
                    let dk = self.d[k];
                    if dk != 0.0 {
                        for (zi, jk) in self.z.iter_mut().zip(&self.j[k * n..(k + 1) * n]) {
                            *zi += jk * dk;
                        }
                    }
                }
                let zz = dot(&self.z, &self.z);
                let d_max = self.d[..q].iter().fold(zz.sqrt(), |a, v| a.max(v.abs()));
                let independent = !dependent(zz.sqrt(), d_max);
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
                let t2 = if independent {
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

    /// `d = Jᵀ n_p` with `n_p = −a_p`.
    #[inline]
    fn load_d(&mut self, p: usize) {
        let n = self.n;
        let (lo, hi) = self.span[p];
        let a_p = &self.a[p * n + lo..p * n + hi];
        for k in 0..n {
            self.d[k] = -dot(&self.j[k * n + lo..k * n + hi], a_p);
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
            let (x, y) = columns(&mut self.j, n, k - 1, k);
            rotate(x, y, c, s);
        }
        if dependent(
            self.d[q].abs(),
            self.d.iter().fold(0.0f64, |a, v| a.max(v.abs())),
        ) {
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
            let (x, y) = columns(&mut self.j, n, k, k + 1);
            rotate(x, y, c, s);
        }
        self.nact -= 1;
    }

    /// The last solution's KKT residuals for `q`, `b`, each relative to the
    /// size of what it compares (see [`Kkt`]). Never allocates.
    pub fn kkt(&self, q: &[f64], b: &[f64]) -> Kkt {
        let n = self.n;
        if !self.x.iter().all(|v| v.is_finite()) {
            return Kkt::NOT_FINITE;
        }
        let mut k = Kkt::default();
        for i in 0..self.m {
            k.primal = k.primal.max(-self.slack(i, b) / b[i].abs().max(1.0));
        }
        for a in 0..self.nact {
            let lam = self.u[a];
            if !lam.is_finite() {
                return Kkt::NOT_FINITE;
            }
            k.dual = k.dual.max(-lam);
            let i = self.active[a];
            // Complementarity: an active constraint holds with equality.
            let s = self.slack(i, b);
            k.complementarity = k
                .complementarity
                .max((lam * s).abs() / ((1.0 + lam.abs()) * b[i].abs().max(1.0)));
        }
        // Stationarity, row by row: G x + q + Σ λ_i a_i = 0, relative to the
        // sum of the magnitudes of its terms (what rounding scales with).
        for r in 0..n {
            let (mut res, mut size) = (q[r], q[r].abs());
            for c in 0..n {
                let t = self.g[r * n + c] * self.x[c];
                res += t;
                size += t.abs();
            }
            for a in 0..self.nact {
                let t = self.u[a] * self.a[self.active[a] * n + r];
                res += t;
                size += t.abs();
            }
            k.stationarity = k.stationarity.max(res.abs() / size.max(1.0));
        }
        k
    }

    /// Whether the last solution passes its KKT certificate: every row
    /// within [`PRIMAL_TOL`] (relative to `max(1, |b_i|)`), multipliers ≥
    /// −[`DUAL_TOL`], complementarity and stationarity within
    /// [`KKT_REL_TOL`] relative. Never allocates.
    pub fn certify(&self, q: &[f64], b: &[f64]) -> bool {
        self.kkt(q, b).passes()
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
        let rhs0 = &mut self.kkt_b[..dim];
        for r in 0..n {
            rhs0[r] = -q[r];
        }
        for (j, &i) in self.active[..na].iter().enumerate() {
            rhs0[n + j] = b[i];
        }
        // LU with partial pivoting in place: U on and above the diagonal,
        // the multipliers below it, the row swaps in `piv`.
        let piv = &mut self.kkt_piv[..dim];
        let scale = k
            .iter()
            .fold(0.0f64, |m, v| m.max(v.abs()))
            .max(f64::MIN_POSITIVE);
        for col in 0..dim {
            let (mut p, mut best) = (col, 0.0);
            for r in col..dim {
                let v = k[r * dim + col].abs();
                if v > best {
                    (p, best) = (r, v);
                }
            }
            if best <= 1e-14 * scale || best.is_nan() {
                return false;
            }
            piv[col] = p;
            if p != col {
                for c in 0..dim {
                    k.swap(p * dim + c, col * dim + c);
                }
            }
            let d = k[col * dim + col];
            for r in col + 1..dim {
                let f = k[r * dim + col] / d;
                k[r * dim + col] = f;
                if f != 0.0 {
                    for c in col + 1..dim {
                        k[r * dim + c] -= f * k[col * dim + c];
                    }
                }
            }
        }
        let x = &mut self.kkt_rhs[..dim];
        x.copy_from_slice(rhs0);
        lu_solve(k, piv, dim, x);
        // Two steps of iterative refinement: the residual of the unfactored
        // system (from G and A), solved with the same factors, corrects the
        // rounding of elimination on an ill-scaled KKT matrix.
        let res = &mut self.kkt_res[..dim];
        for _ in 0..2 {
            for r in 0..n {
                let mut acc = rhs0[r] - dot(&self.g[r * n..(r + 1) * n], &x[..n]);
                for (j, &i) in self.active[..na].iter().enumerate() {
                    acc -= self.a[i * n + r] * x[n + j];
                }
                res[r] = acc;
            }
            for (j, &i) in self.active[..na].iter().enumerate() {
                res[n + j] = rhs0[n + j] - dot(&self.a[i * n..(i + 1) * n], &x[..n]);
            }
            lu_solve(k, piv, dim, res);
            for (xi, d) in x.iter_mut().zip(res.iter()) {
                *xi += d;
            }
        }
        if !x.iter().all(|v| v.is_finite()) {
            return false;
        }
        self.x.copy_from_slice(&x[..n]);
        self.u[..na].copy_from_slice(&x[n..dim]);
        true
    }

    /// Takes `rows` as the working set, leaving out each row that depends
    /// on those before it (two bounds on the same move, say), and
    /// [`DenseQp::polish`]es on it: the exact answer for an active set found
    /// elsewhere (an interior-point solution's). Certify the result as any
    /// other. Never allocates.
    pub fn polish_on(&mut self, rows: impl Iterator<Item = usize>, q: &[f64], b: &[f64]) -> bool {
        // The factors below are built for this set (a warm start from it
        // is valid only once a solve has finished on it).
        self.warm = false;
        self.j.copy_from_slice(&self.j0);
        self.is_active.fill(false);
        self.nact = 0;
        for i in rows {
            if i >= self.m || self.is_active[i] {
                return false;
            }
            if self.nact == self.n {
                continue;
            }
            self.load_d(i);
            // `add` rotates only the columns not yet in use, and leaves out
            // a dependent row.
            self.add(i);
        }
        self.polish(q, b)
    }

    /// [`DenseQp::polish_on`] `rows`, then up to `rounds` corrections of the
    /// set, one row at a time, until the answer is certified: the row with
    /// the most negative multiplier leaves or, when none is negative, the
    /// most violated row joins. Turns an
    /// interior-point solution's approximate active set into the exact
    /// answer (a crossover). Never allocates.
    pub fn crossover(
        &mut self,
        rows: impl Iterator<Item = usize>,
        q: &[f64],
        b: &[f64],
        rounds: usize,
    ) -> bool {
        if !self.polish_on(rows, q, b) {
            return false;
        }
        for _ in 0..rounds {
            if self.certify(q, b) {
                return true;
            }
            // One change a round: the most negative multiplier's row leaves;
            // when there is none, the most violated row joins, ahead of the
            // kept ones (a full set makes room for it by leaving out a kept
            // row it depends on).
            let (mut worst_dual, mut leave) = (-DUAL_TOL, usize::MAX);
            for a in 0..self.nact {
                if self.u[a] < worst_dual {
                    (worst_dual, leave) = (self.u[a], self.active[a]);
                }
            }
            let mut join = usize::MAX;
            if leave == usize::MAX {
                let mut worst = 0.0;
                for i in 0..self.m {
                    let v = -self.slack(i, b) / b[i].abs().max(1.0);
                    if v > PRIMAL_TOL && v > worst && !self.is_active[i] {
                        (worst, join) = (v, i);
                    }
                }
            }
            self.mark.fill(0);
            for a in 0..self.nact {
                if self.active[a] != leave {
                    self.mark[self.active[a]] = 1;
                }
            }
            if join != usize::MAX {
                self.mark[join] = 2;
            }
            let mark = std::mem::take(&mut self.mark);
            let rows = (0..self.m)
                .filter(|&i| mark[i] == 2)
                .chain((0..self.m).filter(|&i| mark[i] == 1));
            let ok = self.polish_on(rows, q, b);
            self.mark = mark;
            if !ok {
                return false;
            }
        }
        self.certify(q, b)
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
    use nalgebra::DVector;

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

    #[test]
    fn the_solver_stops_only_inside_the_certificates_tolerance() {
        // min ½x² − 0.5x s.t. x ≥ 1, beside a row with a bound of 1e12.
        // Stopping at 1e-12 · max|b| (= 1) took x = 0.5, 0.5 below its bound,
        // for optimal, and the certificate refused it.
        let (x, ok) = solve(
            DMatrix::identity(1, 1),
            &[-0.5],
            DMatrix::from_row_slice(2, 1, &[1.0, -1.0]),
            &[1e12, -1.0],
        );
        assert!(ok, "{x:?}");
        assert!((x[0] - 1.0).abs() < 1e-12, "{x:?}");
    }

    #[test]
    fn a_row_with_small_coefficients_is_not_taken_for_a_dependent_one() {
        // (x + y)·c ≥ 1 with c = 1e-16: the step direction's squared norm
        // is 2e-32, which an absolute dependence test (zz > 1e-30) took for
        // none, calling a feasible problem infeasible. Optimum x = y = 1/(2c).
        for c in [1.0, 1e-16] {
            let (x, ok) = solve(
                DMatrix::identity(2, 2),
                &[0.0, 0.0],
                DMatrix::from_row_slice(1, 2, &[-c, -c]),
                &[-1.0],
            );
            let want = 0.5 / c;
            assert!(ok, "c = {c}: {x:?}");
            assert!(
                x.iter().all(|v| (v - want).abs() <= 1e-12 * want),
                "c = {c}: {x:?}"
            );
        }
    }

    /// A random SPD matrix and constraint rows of the MPC's shapes
    /// (boxes, cumulative sums), row-major helpers for the checks below.
    fn mpc_like(n: usize, seed: u64) -> (DMatrix<f64>, DMatrix<f64>) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let m = DMatrix::from_fn(n, n, |_, _| rng.gen_range(-1.0..1.0));
        let g = &m * m.transpose() + DMatrix::identity(n, n) * 0.1;
        let a = crate::mpc::constraint_rows(&DMatrix::zeros(n, n), n, false);
        (g, a)
    }

    #[test]
    fn the_factor_and_the_difference_coded_rows_are_exact() {
        let n = 12;
        let (g, a) = mpc_like(n, 3);
        let (l_inv, lo, hi) = cholesky_inverse(&row_major(&g), n).unwrap();
        assert!(lo > 0.0 && hi >= lo);
        // L⁻ᵀ L⁻¹ = G⁻¹.
        let li = DMatrix::from_row_slice(n, n, &l_inv);
        let err = (li.transpose() * &li * &g - DMatrix::identity(n, n))
            .abs()
            .max();
        assert!(err < 1e-10, "{err}");
        let q: Vec<f64> = (0..n).map(|i| (i as f64 * 0.7).sin()).collect();
        let mut x = vec![0.0; n];
        unconstrained(&l_inv, n, &q, &mut x);
        let want = -(g.clone().cholesky().unwrap().inverse()) * DVector::from_column_slice(&q);
        for (got, want) in x.iter().zip(want.iter()) {
            assert!((got - want).abs() < 1e-10, "{got} vs {want}");
        }
        // A x by difference-coded rows equals the dense product.
        let mut qp = DenseQp::new(&g, &a).unwrap();
        qp.x.copy_from_slice(&x);
        qp.form_ax();
        let dense = &a * DVector::from_column_slice(&x);
        for (got, want) in qp.ax.iter().zip(dense.iter()) {
            assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        }
        // The cumulative-sum rows are stored by their one-entry differences.
        assert_eq!(qp.rval.len(), 4 * n);
        assert!(cholesky_inverse(&row_major(&(-&g)), n).is_none());
    }

    #[test]
    fn polishing_on_a_wrong_or_redundant_set_reaches_the_solve_s_answer() {
        let n = 8;
        let (g, a) = mpc_like(n, 5);
        let q: Vec<f64> = (0..n).map(|i| -10.0 * (1.0 + i as f64)).collect();
        let mut b = vec![0.0; 4 * n];
        for j in 0..n {
            b[j] = 1.0;
            b[n + j] = 1.0;
            b[2 * n + j] = 2.5;
            b[3 * n + j] = 2.5;
        }
        let mut qp = DenseQp::new(&g, &a).unwrap();
        let mut x0 = vec![0.0; n];
        qp.unconstrained(&q, &mut x0);
        qp.solve(&q, &b, &x0).unwrap();
        assert!(qp.certify(&q, &b));
        assert!(qp.active().len() >= 2, "{:?}", qp.active());
        let want = qp.x().to_vec();
        let set: Vec<usize> = qp.active().to_vec();
        // The set with a row of the same normal as one in it after it (the
        // first move's cumulative bound, |Δ₀| ≤ 2.5, behind its box bound,
        // |Δ₀| ≤ 1): the dependent row is left out and the answer is the same.
        let box0 = *set
            .iter()
            .find(|&&i| i == 0 || i == n)
            .expect("a bound on Δ₀ is active");
        let redundant = set.iter().copied().chain([box0 + 2 * n]);
        assert!(qp.crossover(redundant, &q, &b, 50));
        let close = |x: &[f64]| x.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-9);
        assert!(close(qp.x()), "{:?} vs {want:?}", qp.x());
        // An interior-point answer's set is near the right one: each set
        // with one active row missing is corrected (the row joins).
        for skip in 0..set.len() {
            let near = set
                .iter()
                .enumerate()
                .filter(|(i, _)| *i != skip)
                .map(|(_, r)| *r);
            assert!(qp.crossover(near, &q, &b, 50), "without {}", set[skip]);
            assert!(
                close(qp.x()),
                "without {}: {:?} vs {want:?}",
                set[skip],
                qp.x()
            );
        }
        // A perturbed answer fails the certificate: it can fail.
        qp.x[0] += 1e-4;
        let k = qp.kkt(&q, &b);
        assert!(!k.passes(), "{k:?}");
    }
}
