//! The model value: lifting + A, B, C + dt + input map + version + provenance.

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use crate::fit::{FitError, GramAccumulator, Ridge};
use crate::lifting::{InputMap, Lifting};

/// Largest lifted dimension a model may have (a guard against absurd payloads).
pub const MAX_LIFTED_DIM: usize = 512;
/// Largest physical state dimension.
pub const MAX_STATE_DIM: usize = 64;
/// Largest spectral radius of `A` accepted: a sampled model of a physical
/// speed loop sits near 1; far beyond that it is garbage.
pub const MAX_SPECTRAL_RADIUS: f64 = 10.0;

/// Where a model came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Provenance {
    /// Samples the fit used (effective count for forgetting).
    pub samples: u64,
    /// Tikhonov weight.
    pub alpha: f64,
    /// Whether `alpha` weighs each regressor by its energy
    /// ([`crate::Ridge::Relative`]) rather than all alike.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub alpha_relative: bool,
    /// Free text: data source, window policy.
    #[serde(default)]
    pub source: String,
    /// Fit wall time in milliseconds.
    #[serde(default)]
    pub fit_ms: f64,
    /// Multi-step relative RMSE on validation data, when measured.
    #[serde(default)]
    pub validation_rel_rmse: Option<f64>,
    /// Plant step of the newest sample in the fit, when fitted online.
    #[serde(default)]
    pub last_step: Option<u64>,
    /// The model's own prediction-error scale on held-out data, when
    /// measured: what a change detector reads its errors against.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual_scale: Option<ResidualScale>,
}

/// A model's prediction-error scale on held-out data, in the state's units,
/// one step ahead and `horizon_steps` ahead (over non-overlapping windows):
/// `σ(d) = √(σ₀² + (γ d)²)`, where `d` is the change of state the model
/// predicts over that span. Errors grow with the size of the step a model
/// predicts (a transient is predicted less well than a steady speed), so
/// one constant would read every transient as a change.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ResidualScale {
    /// σ₀ one step ahead.
    pub one_step: f64,
    /// γ one step ahead (relative error of the predicted change).
    #[serde(default)]
    pub one_step_rel: f64,
    /// σ₀ `horizon_steps` ahead.
    pub horizon: f64,
    /// γ `horizon_steps` ahead.
    #[serde(default)]
    pub horizon_rel: f64,
    pub horizon_steps: usize,
    /// One-step errors the scale was measured on.
    pub samples: u64,
}

impl ResidualScale {
    /// The one-step scale where the model predicts a change `d`.
    pub fn one_step_at(&self, d: f64) -> f64 {
        self.one_step.hypot(self.one_step_rel * d)
    }

    /// The long scale where the model predicts a change `d`.
    pub fn horizon_at(&self, d: f64) -> f64 {
        self.horizon.hypot(self.horizon_rel * d)
    }
}

/// Sums to fit `e² ≈ σ₀² + γ² d²` (least squares, both ≥ 0) from pairs of
/// an error `e` and the predicted change `d`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ScaleSums {
    /// Pairs pushed.
    pub n: u64,
    /// Their weight after forgetting.
    w: f64,
    s_e2: f64,
    s_d2: f64,
    s_d4: f64,
    s_e2d2: f64,
}

impl ScaleSums {
    pub fn push(&mut self, e: f64, d: f64) {
        let (e2, d2) = (e * e, d * d);
        self.n += 1;
        self.w += 1.0;
        self.s_e2 += e2;
        self.s_d2 += d2;
        self.s_d4 += d2 * d2;
        self.s_e2d2 += e2 * d2;
    }

    /// Multiplies every sum by `lambda` (exponential forgetting).
    pub fn scale(&mut self, lambda: f64) {
        self.w *= lambda;
        self.s_e2 *= lambda;
        self.s_d2 *= lambda;
        self.s_d4 *= lambda;
        self.s_e2d2 *= lambda;
    }

    /// The pairs' weight after forgetting.
    pub fn weight(&self) -> f64 {
        self.w
    }

    /// `(σ₀, γ)`, σ₀ at least a tenth of the RMS error (None without two
    /// pairs or with an error that is not finite).
    pub fn fit(&self) -> Option<(f64, f64)> {
        if self.n < 2 || !self.s_e2.is_finite() || !self.s_e2d2.is_finite() {
            return None;
        }
        let n = self.w;
        let mean_e2 = self.s_e2 / n;
        let det = n * self.s_d4 - self.s_d2 * self.s_d2;
        let (mut a, mut b) = if det > 1e-12 * n * self.s_d4 {
            (
                (self.s_d4 * self.s_e2 - self.s_d2 * self.s_e2d2) / det,
                (n * self.s_e2d2 - self.s_d2 * self.s_e2) / det,
            )
        } else {
            (mean_e2, 0.0)
        };
        if b < 0.0 {
            (a, b) = (mean_e2, 0.0);
        }
        let floor = 0.01 * mean_e2;
        if a < floor {
            a = floor;
            b = if self.s_d4 > 0.0 {
                ((self.s_e2d2 - a * self.s_d2) / self.s_d4).max(0.0)
            } else {
                0.0
            };
        }
        let (s0, g) = (a.sqrt(), b.sqrt());
        (s0.is_finite() && g.is_finite() && s0 > 0.0).then_some((s0, g))
    }
}

/// A lifted linear predictor `z⁺ = A z + B u(s)`, `x̂ = C z`, `z = φ(x)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KoopmanModel {
    /// Monotone version number given by the publisher.
    pub version: u64,
    /// Sample time in seconds.
    pub dt: f64,
    /// The observables φ.
    pub lifting: Lifting,
    /// How `s` maps to the model input `u`.
    pub input_map: InputMap,
    /// `N × N`, as a list of rows.
    #[serde(with = "rows")]
    pub a: DMatrix<f64>,
    /// `N × 1`, as a list of rows.
    #[serde(with = "rows")]
    pub b: DMatrix<f64>,
    /// `n × N`, as a list of rows.
    #[serde(with = "rows")]
    pub c: DMatrix<f64>,
    /// Where the model came from.
    pub provenance: Provenance,
}

/// A model that fails [`KoopmanModel::validate`], naming the field and the value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    #[error("model field `{field}` has dimension {got}, expected {expected}")]
    Dimension {
        field: &'static str,
        got: String,
        expected: String,
    },
    #[error("model field `{field}` entry {index} is not finite ({value})")]
    NonFinite {
        field: &'static str,
        index: String,
        value: f64,
    },
    #[error("model field `{field}` = {value} is out of range: {why}")]
    Range {
        field: &'static str,
        value: f64,
        why: &'static str,
    },
    #[error("model field `{field}` = {value} exceeds the limit {limit}")]
    TooLarge {
        field: &'static str,
        value: usize,
        limit: usize,
    },
}

impl KoopmanModel {
    /// Fits a model from accumulated sums: `[A, B]` by Tikhonov EDMD and `C = [I, 0]`.
    pub fn fit(acc: &mut GramAccumulator, alpha: f64, dt: f64) -> Result<Self, FitError> {
        Ok(Self::fit_with(acc, Ridge::Absolute(alpha), None, dt)?.0)
    }

    /// A fit with the Tikhonov term `ridge` and, with `max_radius`, the
    /// spectral radius of `A` bounded ([`GramAccumulator::solve_stable`]);
    /// what the bound did, when there was one.
    pub fn fit_with(
        acc: &mut GramAccumulator,
        ridge: Ridge,
        max_radius: Option<f64>,
        dt: f64,
    ) -> Result<(Self, Option<crate::Stabilised>), FitError> {
        let (a, b, report) = match max_radius {
            Some(r) => {
                let (a, b, rep) = acc.solve_stable(ridge, r)?;
                (a, b, Some(rep))
            }
            None => {
                let (a, b) = acc.solve_ridge(ridge)?;
                (a, b, None)
            }
        };
        let mut model = Self::from_fit(acc, a, b, ridge.value(), dt);
        model.provenance.alpha_relative = matches!(ridge, Ridge::Relative(_));
        Ok((model, report))
    }

    fn from_fit(
        acc: &GramAccumulator,
        a: DMatrix<f64>,
        b: DMatrix<f64>,
        alpha: f64,
        dt: f64,
    ) -> Self {
        let lifting = acc.lifting().clone();
        let n = lifting.state_dim;
        let big_n = lifting.dim();
        let c = DMatrix::from_fn(n, big_n, |i, j| if i == j { 1.0 } else { 0.0 });
        KoopmanModel {
            version: 0,
            dt,
            input_map: acc.input_map(),
            lifting,
            a,
            b,
            c,
            provenance: Provenance {
                samples: acc.samples(),
                alpha,
                ..Provenance::default()
            },
        }
    }

    /// Lifted dimension `N`.
    pub fn lifted_dim(&self) -> usize {
        self.a.nrows()
    }

    /// Physical state dimension `n`.
    pub fn state_dim(&self) -> usize {
        self.c.nrows()
    }

    /// Spectral radius of `A` (max |λ|); NaN when `A` is not square or not finite.
    pub fn spectral_radius(&self) -> f64 {
        spectral_radius(&self.a)
    }

    /// The first state the output row reads from a lifted state: `(C z)₀`
    /// (the speed, for the speed loop).
    pub fn output0(&self, z: &[f64]) -> f64 {
        z.iter()
            .enumerate()
            .map(|(j, zj)| self.c[(0, j)] * zj)
            .sum()
    }

    /// One step of the lifted dynamics: `out = A z + B u(s)`.
    pub fn step_into(&self, z: &[f64], s: f64, out: &mut [f64]) {
        let u = self.input_map.apply(s);
        let n = self.a.nrows();
        for (i, o) in out.iter_mut().enumerate().take(n) {
            let mut acc = self.b[(i, 0)] * u;
            for (j, zj) in z.iter().enumerate() {
                acc += self.a[(i, j)] * zj;
            }
            *o = acc;
        }
    }

    /// Checks dimensions, finiteness, sizes and the spectral radius.
    pub fn validate(&self) -> Result<(), ModelError> {
        let l = &self.lifting;
        if l.state_dim == 0 || l.state_dim > MAX_STATE_DIM {
            return Err(ModelError::TooLarge {
                field: "lifting.state_dim",
                value: l.state_dim,
                limit: MAX_STATE_DIM,
            });
        }
        if l.centers.len() + l.state_dim > MAX_LIFTED_DIM {
            return Err(ModelError::TooLarge {
                field: "lifting.centers",
                value: l.centers.len() + l.state_dim,
                limit: MAX_LIFTED_DIM,
            });
        }
        for (i, c) in l.centers.iter().enumerate() {
            if c.len() != l.state_dim {
                return Err(ModelError::Dimension {
                    field: "lifting.centers",
                    got: format!("row {i} of length {}", c.len()),
                    expected: format!("length {}", l.state_dim),
                });
            }
            for (j, v) in c.iter().enumerate() {
                if !v.is_finite() {
                    return Err(ModelError::NonFinite {
                        field: "lifting.centers",
                        index: format!("[{i}][{j}]"),
                        value: *v,
                    });
                }
            }
        }
        if !(l.sigma.is_finite() && l.sigma > 0.0) {
            return Err(ModelError::Range {
                field: "lifting.sigma",
                value: l.sigma,
                why: "must be finite and > 0",
            });
        }
        if !(self.dt.is_finite() && self.dt > 0.0) {
            return Err(ModelError::Range {
                field: "dt",
                value: self.dt,
                why: "must be finite and > 0",
            });
        }
        let big_n = l.dim();
        let n = l.state_dim;
        check_dims("a", &self.a, big_n, big_n)?;
        check_dims("b", &self.b, big_n, 1)?;
        check_dims("c", &self.c, n, big_n)?;
        check_finite("a", &self.a)?;
        check_finite("b", &self.b)?;
        check_finite("c", &self.c)?;
        let rho = self.spectral_radius();
        if !(rho.is_finite() && rho <= MAX_SPECTRAL_RADIUS) {
            return Err(ModelError::Range {
                field: "a (spectral radius)",
                value: rho,
                why: "must be finite and <= 10",
            });
        }
        if let Some(r) = &self.provenance.residual_scale {
            for (field, value) in [
                ("provenance.residual_scale.one_step_rel", r.one_step_rel),
                ("provenance.residual_scale.horizon_rel", r.horizon_rel),
            ] {
                if !(value.is_finite() && value >= 0.0) {
                    return Err(ModelError::Range {
                        field,
                        value,
                        why: "must be finite and >= 0",
                    });
                }
            }
            for (field, value) in [
                ("provenance.residual_scale.one_step", r.one_step),
                ("provenance.residual_scale.horizon", r.horizon),
            ] {
                if !(value.is_finite() && value > 0.0) {
                    return Err(ModelError::Range {
                        field,
                        value,
                        why: "must be finite and > 0",
                    });
                }
            }
            if r.horizon_steps == 0 || r.horizon_steps > 1000 {
                return Err(ModelError::Range {
                    field: "provenance.residual_scale.horizon_steps",
                    value: r.horizon_steps as f64,
                    why: "must be in 1..=1000",
                });
            }
        }
        Ok(())
    }
}

fn check_dims(
    field: &'static str,
    m: &DMatrix<f64>,
    rows: usize,
    cols: usize,
) -> Result<(), ModelError> {
    if m.nrows() != rows || m.ncols() != cols {
        return Err(ModelError::Dimension {
            field,
            got: format!("{}x{}", m.nrows(), m.ncols()),
            expected: format!("{rows}x{cols}"),
        });
    }
    Ok(())
}

fn check_finite(field: &'static str, m: &DMatrix<f64>) -> Result<(), ModelError> {
    for i in 0..m.nrows() {
        for j in 0..m.ncols() {
            let v = m[(i, j)];
            if !v.is_finite() {
                return Err(ModelError::NonFinite {
                    field,
                    index: format!("[{i}][{j}]"),
                    value: v,
                });
            }
        }
    }
    Ok(())
}

/// Spectral radius of a square matrix; NaN if it is not square or not finite.
pub(crate) fn spectral_radius(a: &DMatrix<f64>) -> f64 {
    if a.nrows() != a.ncols() || a.iter().any(|v| !v.is_finite()) {
        return f64::NAN;
    }
    if a.nrows() == 0 {
        return 0.0;
    }
    // Scaled to unit max entry so the QR iterations cannot overflow (ρ(cA) =
    // c ρ(A)), and with a bounded number of iterations: a matrix from the
    // wire must never hang its validation (found by the fuzzer: entries near
    // 1e308 made the unbounded Schur iteration spin forever).
    let scale = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if scale == 0.0 {
        return 0.0;
    }
    let max_niter = 200 * a.nrows();
    match nalgebra::linalg::Schur::try_new(a / scale, f64::EPSILON, max_niter) {
        Some(schur) => {
            scale
                * schur
                    .complex_eigenvalues()
                    .iter()
                    .map(|l| l.norm())
                    .fold(0.0, f64::max)
        }
        None => f64::NAN,
    }
}

/// Serialises a matrix as a list of rows, and reads one back without panicking
/// on ragged input.
mod rows {
    use nalgebra::DMatrix;
    use serde::de::Error as _;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(m: &DMatrix<f64>, ser: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeSeq;
        let mut seq = ser.serialize_seq(Some(m.nrows()))?;
        for i in 0..m.nrows() {
            let row: Vec<f64> = m.row(i).iter().copied().collect();
            seq.serialize_element(&row)?;
        }
        seq.end()
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(de: D) -> Result<DMatrix<f64>, D::Error> {
        let rows: Vec<Vec<f64>> = Vec::deserialize(de)?;
        let nrows = rows.len();
        let ncols = rows.first().map_or(0, Vec::len);
        for (i, r) in rows.iter().enumerate() {
            if r.len() != ncols {
                return Err(D::Error::custom(format!(
                    "matrix row {i} has {} entries, row 0 has {ncols}",
                    r.len()
                )));
            }
        }
        Ok(DMatrix::from_fn(nrows, ncols, |i, j| rows[i][j]))
    }
}
