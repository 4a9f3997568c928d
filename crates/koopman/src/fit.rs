//! EDMD with Tikhonov regularisation from accumulated Gram matrices.
//!
//! With ψ = [φ(x); u] the fit solves
//! `min ‖Ȳ − A X̄ − B U‖²_F + α ‖[A, B]‖²_F`, whose minimiser is
//! `[A, B] = H (G + α I)⁻¹` with `G = Σ ψ ψᵀ` and `H = Σ φ(y) ψᵀ`.
//! Only `G` and `H` are kept (memory O(N²)); samples are buffered in fixed
//! chunks and folded in with one matrix product per chunk, so a batch fit, a
//! streamed fit and a fit in uneven chunks are the same computation.
//! (The paper's cost divides both terms by the sample count `L`; that leaves
//! the minimiser unchanged, so `α` here is the paper's `α`.)

use nalgebra::DMatrix;

use crate::lifting::{InputMap, Lifting};

/// Samples buffered before they are folded into the Gram matrices.
const CHUNK: usize = 512;
/// Up to this size of ψ, each sample is folded in directly (upper triangle
/// of `G` only); beyond it samples are buffered and folded in by gemm.
const DIRECT_MAX: usize = 24;

/// Why a fit could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    /// Fewer samples than unknowns per row of `[A, B]`.
    #[error("too few samples: {samples} usable samples for a lifted dimension of {lifted_dim} (need at least {needed})")]
    TooFewSamples {
        samples: u64,
        lifted_dim: usize,
        needed: usize,
    },
    /// `G + α I` is not positive definite (use `α > 0` or more varied data).
    #[error("regularised Gram matrix is singular (alpha = {alpha}); increase alpha or excite the plant more")]
    Singular { alpha: f64 },
    /// `α` must be finite and non-negative.
    #[error("alpha must be finite and >= 0, got {0}")]
    BadAlpha(f64),
    /// The bound on the spectral radius must be finite and positive.
    #[error("the bound on the spectral radius must be finite and > 0, got {0}")]
    BadRadius(f64),
    /// The bounded fit could not be computed (a lifted dimension beyond
    /// [`crate::MAX_STABLE_DIM`], or no slice solved).
    #[error("no model with spectral radius <= {radius} could be fitted for a lifted dimension of {lifted_dim} (the bounded fit handles up to {}); fit without the bound", crate::MAX_STABLE_DIM)]
    NotStabilised { lifted_dim: usize, radius: f64 },
    /// A sample held a NaN or an infinity.
    #[error("non-finite sample: x = {x}, s = {s}, y = {y}")]
    NonFinite { x: f64, s: f64, y: f64 },
}

/// The Tikhonov term of a fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Ridge {
    /// `α ‖[A, B]‖²_F`: `G + αI`, the paper's (its effect depends on the
    /// regressors' units: it barely penalises `B` when `u` spans ±2 500).
    Absolute(f64),
    /// `α Σ_j G_jj ‖W[:, j]‖²`: `G + α diag(G)`, the same as `α` on the
    /// problem with every regressor scaled to unit energy, so one `α`
    /// means the same for any units, input map and sample count.
    Relative(f64),
}

impl Ridge {
    /// The weight α.
    pub fn value(self) -> f64 {
        match self {
            Ridge::Absolute(a) | Ridge::Relative(a) => a,
        }
    }
}

/// Running sums `G = Σ w ψ ψᵀ`, `H = Σ w φ(y) ψᵀ` for one lifting and input map.
#[derive(Debug, Clone)]
pub struct GramAccumulator {
    lifting: Lifting,
    input_map: InputMap,
    n_lift: usize,
    n_in: usize,
    g: DMatrix<f64>,
    h: DMatrix<f64>,
    samples: u64,
    /// ψ for the buffered samples, one column each.
    psi: DMatrix<f64>,
    /// The same, transposed (one row each), so both products are plain gemms.
    psi_t: DMatrix<f64>,
    /// φ(y) for the buffered samples, one column each.
    zy: DMatrix<f64>,
    fill: usize,
    scratch: Vec<f64>,
    /// ψ of the current sample (direct mode).
    cur: Vec<f64>,
    /// Whether samples are folded in one by one (`G` then holds its upper triangle).
    direct: bool,
}

impl GramAccumulator {
    /// An empty accumulator for scalar-input models.
    pub fn new(lifting: Lifting, input_map: InputMap) -> Self {
        let n_lift = lifting.dim();
        let n_in = 1;
        let m = n_lift + n_in;
        let direct = m <= DIRECT_MAX;
        let chunk = if direct { 0 } else { CHUNK };
        GramAccumulator {
            scratch: vec![0.0; n_lift],
            cur: vec![0.0; m],
            direct,
            lifting,
            input_map,
            n_lift,
            n_in,
            g: DMatrix::zeros(m, m),
            h: DMatrix::zeros(n_lift, m),
            samples: 0,
            psi: DMatrix::zeros(m, chunk),
            psi_t: DMatrix::zeros(chunk, m),
            zy: DMatrix::zeros(n_lift, chunk),
            fill: 0,
        }
    }

    /// The lifting these sums are taken in.
    pub fn lifting(&self) -> &Lifting {
        &self.lifting
    }

    /// The input map applied to `s` before it enters the sums.
    pub fn input_map(&self) -> InputMap {
        self.input_map
    }

    /// Number of samples folded in (or buffered).
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Adds one sample `(x, s, y)` with `y` the state one step after `x` under `s`.
    pub fn push(&mut self, x: &[f64], s: f64, y: &[f64]) -> Result<(), FitError> {
        check_finite(x, s, y)?;
        if self.direct {
            let n = self.n_lift;
            self.lifting.lift_into(x, &mut self.cur[..n]);
            self.cur[n] = self.input_map.apply(s);
            self.lifting.lift_into(y, &mut self.scratch);
            self.fold_direct();
            self.samples += 1;
            return Ok(());
        }
        let col = self.fill;
        self.lifting.lift_into(y, &mut self.scratch);
        self.zy.column_mut(col).copy_from_slice(&self.scratch);
        self.lifting.lift_into(x, &mut self.scratch);
        self.store_psi(col, s);
        self.advance();
        Ok(())
    }

    /// Adds the consecutive samples of one episode: `states` holds `L + 1`
    /// states of `n` entries each, `inputs` the `L` propeller speeds between
    /// them. Each state is lifted once.
    pub fn push_episode(&mut self, states: &[f64], inputs: &[f64]) -> Result<(), FitError> {
        let n = self.lifting.state_dim;
        assert_eq!(
            states.len(),
            (inputs.len() + 1) * n,
            "push_episode: states must hold one more state than there are inputs"
        );
        for (k, &s) in inputs.iter().enumerate() {
            let x = &states[k * n..(k + 1) * n];
            let y = &states[(k + 1) * n..(k + 2) * n];
            check_finite(x, s, y)?;
        }
        if inputs.is_empty() {
            return Ok(());
        }
        if self.direct {
            let nl = self.n_lift;
            self.lifting.lift_into(&states[..n], &mut self.cur[..nl]);
            for (k, &s) in inputs.iter().enumerate() {
                self.cur[nl] = self.input_map.apply(s);
                let y = &states[(k + 1) * n..(k + 2) * n];
                self.lifting.lift_into(y, &mut self.scratch);
                self.fold_direct();
                self.cur[..nl].copy_from_slice(&self.scratch);
            }
            self.samples += inputs.len() as u64;
            return Ok(());
        }
        // φ(x_0); afterwards φ(x_k) is the previous step's φ(y).
        self.lifting.lift_into(&states[..n], &mut self.scratch);
        for (k, &s) in inputs.iter().enumerate() {
            let col = self.fill;
            self.store_psi(col, s);
            let y = &states[(k + 1) * n..(k + 2) * n];
            self.lifting.lift_into(y, &mut self.scratch);
            self.zy.column_mut(col).copy_from_slice(&self.scratch);
            self.advance();
        }
        Ok(())
    }

    /// Multiplies the sums by `lambda` (exponential forgetting).
    pub fn scale(&mut self, lambda: f64) {
        self.flush();
        self.g *= lambda;
        self.h *= lambda;
    }

    /// Adds another accumulator's sums (same lifting and input map).
    pub fn merge(&mut self, other: &GramAccumulator) {
        assert_eq!(self.lifting, other.lifting, "merge: different liftings");
        assert_eq!(
            self.input_map, other.input_map,
            "merge: different input maps"
        );
        let mut other = other.clone();
        other.flush();
        self.flush();
        self.g += &other.g;
        self.h += &other.h;
        self.samples += other.samples;
    }

    /// Whether every sum is finite (a huge sample can overflow them to ∞,
    /// after which every fit on them fails until they are cleared).
    pub fn is_finite(&mut self) -> bool {
        self.flush();
        self.g.iter().chain(self.h.iter()).all(|x| x.is_finite())
    }

    /// Empties the sums, keeping the lifting and the buffers.
    pub fn clear(&mut self) {
        self.g.fill(0.0);
        self.h.fill(0.0);
        self.samples = 0;
        self.fill = 0;
    }

    /// `G = Σ ψ ψᵀ` (after folding in buffered samples), symmetric.
    pub fn gram(&mut self) -> DMatrix<f64> {
        self.flush();
        if self.direct {
            let m = self.g.nrows();
            DMatrix::from_fn(m, m, |i, j| {
                if i <= j {
                    self.g[(i, j)]
                } else {
                    self.g[(j, i)]
                }
            })
        } else {
            (&self.g + self.g.transpose()) * 0.5
        }
    }

    /// Solves for `(A, B)` with Tikhonov weight `alpha` (the paper's: `G + αI`).
    pub fn solve(&mut self, alpha: f64) -> Result<(DMatrix<f64>, DMatrix<f64>), FitError> {
        self.solve_ridge(Ridge::Absolute(alpha))
    }

    /// Solves for `(A, B)` with the Tikhonov term `ridge`.
    pub fn solve_ridge(&mut self, ridge: Ridge) -> Result<(DMatrix<f64>, DMatrix<f64>), FitError> {
        let reg = self.regularised(ridge)?;
        self.solve_regularised(reg, ridge.value())
    }

    /// `[A, B] = H reg⁻¹` for a regularised Gram matrix `reg`.
    fn solve_regularised(
        &self,
        reg: DMatrix<f64>,
        alpha: f64,
    ) -> Result<(DMatrix<f64>, DMatrix<f64>), FitError> {
        let chol = reg.cholesky().ok_or(FitError::Singular { alpha })?;
        // (G + αI) Xᵀ = Hᵀ, X = [A, B].
        let xt = chol.solve(&self.h.transpose());
        if xt.iter().any(|v| !v.is_finite()) {
            return Err(FitError::Singular { alpha });
        }
        let x = xt.transpose();
        let a = x.columns(0, self.n_lift).into_owned();
        let b = x.columns(self.n_lift, self.n_in).into_owned();
        Ok((a, b))
    }

    /// Solves for `(A, B)` with the Tikhonov term `ridge` and the spectral
    /// radius of `A` at most `max_radius` ([`crate::stable`]): the
    /// unconstrained fit where it already meets the bound, else the
    /// least-squares optimum over models that meet it.
    pub fn solve_stable(
        &mut self,
        ridge: Ridge,
        max_radius: f64,
    ) -> Result<(DMatrix<f64>, DMatrix<f64>, crate::stable::Stabilised), FitError> {
        if !(max_radius.is_finite() && max_radius > 0.0) {
            return Err(FitError::BadRadius(max_radius));
        }
        let g = self.regularised(ridge)?;
        let (a0, b0) = self.solve_regularised(g.clone(), ridge.value())?;
        let mut w0 = DMatrix::zeros(self.n_lift, self.n_lift + self.n_in);
        w0.columns_mut(0, self.n_lift).copy_from(&a0);
        w0.columns_mut(self.n_lift, self.n_in).copy_from(&b0);
        let (w, report) =
            crate::stable::constrain(&g, &w0, max_radius).ok_or(FitError::NotStabilised {
                lifted_dim: self.n_lift,
                radius: max_radius,
            })?;
        if w.iter().any(|v| !v.is_finite()) {
            return Err(FitError::Singular {
                alpha: ridge.value(),
            });
        }
        let a = w.columns(0, self.n_lift).into_owned();
        let b = w.columns(self.n_lift, self.n_in).into_owned();
        Ok((a, b, report))
    }

    /// The condition number of the Gram matrix scaled to a unit diagonal
    /// (Jacobi), `cond(D G D)` with `D = diag(G)^{-1/2}`: what the
    /// regressors' collinearity alone costs, whatever their units. ∞ when
    /// a regressor never varies.
    pub fn scaled_condition(&mut self) -> f64 {
        let g = self.gram();
        let m = g.nrows();
        let d: Vec<f64> = (0..m).map(|j| g[(j, j)]).collect();
        if d.iter().any(|v| v.is_nan() || *v <= 0.0) {
            return f64::INFINITY;
        }
        let scaled = DMatrix::from_fn(m, m, |i, j| g[(i, j)] / (d[i] * d[j]).sqrt());
        let ev = scaled.symmetric_eigenvalues();
        let (lo, hi) = ev.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), v| {
            (lo.min(*v), hi.max(*v))
        });
        if lo > 0.0 {
            hi / lo
        } else {
            f64::INFINITY
        }
    }

    /// `G + αI` or `G + α diag(G)`, after the checks every solve makes.
    fn regularised(&mut self, ridge: Ridge) -> Result<DMatrix<f64>, FitError> {
        let alpha = ridge.value();
        if !(alpha.is_finite() && alpha >= 0.0) {
            return Err(FitError::BadAlpha(alpha));
        }
        let m = self.n_lift + self.n_in;
        if self.samples < m as u64 {
            return Err(FitError::TooFewSamples {
                samples: self.samples,
                lifted_dim: self.n_lift,
                needed: m,
            });
        }
        let mut reg = self.gram();
        for i in 0..m {
            reg[(i, i)] += match ridge {
                Ridge::Absolute(a) => a,
                Ridge::Relative(a) => a * reg[(i, i)],
            };
        }
        Ok(reg)
    }

    /// Folds `cur` (ψ) and `scratch` (φ(y)) into the upper triangle of `G` and into `H`.
    #[inline]
    fn fold_direct(&mut self) {
        let g = self.g.as_mut_slice();
        let h = self.h.as_mut_slice();
        // Fixed sizes unroll and vectorise; the match is on a value fixed at
        // construction, so it predicts perfectly.
        match self.cur.len() {
            2 => fold_fixed::<2>(g, h, &self.cur, &self.scratch),
            3 => fold_fixed::<3>(g, h, &self.cur, &self.scratch),
            4 => fold_fixed::<4>(g, h, &self.cur, &self.scratch),
            5 => fold_fixed::<5>(g, h, &self.cur, &self.scratch),
            6 => fold_fixed::<6>(g, h, &self.cur, &self.scratch),
            7 => fold_fixed::<7>(g, h, &self.cur, &self.scratch),
            8 => fold_fixed::<8>(g, h, &self.cur, &self.scratch),
            9 => fold_fixed::<9>(g, h, &self.cur, &self.scratch),
            10 => fold_fixed::<10>(g, h, &self.cur, &self.scratch),
            11 => fold_fixed::<11>(g, h, &self.cur, &self.scratch),
            12 => fold_fixed::<12>(g, h, &self.cur, &self.scratch),
            _ => fold_dyn(g, h, &self.cur, &self.scratch),
        }
    }

    #[inline]
    fn store_psi(&mut self, col: usize, s: f64) {
        let n = self.n_lift;
        let u = self.input_map.apply(s);
        for i in 0..n {
            let v = self.scratch[i];
            self.psi[(i, col)] = v;
            self.psi_t[(col, i)] = v;
        }
        self.psi[(n, col)] = u;
        self.psi_t[(col, n)] = u;
    }

    #[inline]
    fn advance(&mut self) {
        self.fill += 1;
        self.samples += 1;
        if self.fill == CHUNK {
            self.flush();
        }
    }

    fn flush(&mut self) {
        let f = self.fill;
        if f == 0 {
            return;
        }
        let psi = self.psi.columns(0, f);
        let psi_t = self.psi_t.rows(0, f);
        let zy = self.zy.columns(0, f);
        self.g.gemm(1.0, &psi, &psi_t, 1.0);
        self.h.gemm(1.0, &zy, &psi_t, 1.0);
        self.fill = 0;
    }
}

fn check_finite(x: &[f64], s: f64, y: &[f64]) -> Result<(), FitError> {
    if x.iter().chain(y).all(|v| v.is_finite()) && s.is_finite() {
        Ok(())
    } else {
        Err(FitError::NonFinite {
            x: x.first().copied().unwrap_or(f64::NAN),
            s,
            y: y.first().copied().unwrap_or(f64::NAN),
        })
    }
}

/// `G[:, j] += ψ ψ_j` (upper triangle, column-major `m × m`) and
/// `H[:, j] += φ(y) ψ_j` (column-major `n × m`).
#[inline(always)]
fn fold_fixed<const M: usize>(g: &mut [f64], h: &mut [f64], psi: &[f64], zy: &[f64]) {
    let n = M - 1;
    let psi: &[f64; M] = psi.try_into().expect("psi has M entries");
    let g: &mut [f64] = &mut g[..M * M];
    let h: &mut [f64] = &mut h[..n * M];
    let zy = &zy[..n];
    for j in 0..M {
        let pj = psi[j];
        for i in 0..=j {
            g[j * M + i] += psi[i] * pj;
        }
        for i in 0..n {
            h[j * n + i] += zy[i] * pj;
        }
    }
}

fn fold_dyn(g: &mut [f64], h: &mut [f64], psi: &[f64], zy: &[f64]) {
    let m = psi.len();
    let n = zy.len();
    for j in 0..m {
        let pj = psi[j];
        for (gi, pi) in g[j * m..j * m + j + 1].iter_mut().zip(psi) {
            *gi += pi * pj;
        }
        for (hi, zi) in h[j * n..(j + 1) * n].iter_mut().zip(zy) {
            *hi += zi * pj;
        }
    }
}
