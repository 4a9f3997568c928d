//! Observables φ(x) = [x, RBF_1(x), …, RBF_K(x)] and the input maps.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// How the commanded propeller speed `s` enters the linear predictor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum InputMap {
    /// `u = s`, as in the paper.
    #[default]
    Identity,
    /// `u = |s| s`, the paper's Remark 1: thrust is linear in `u`.
    SignedSquare,
}

impl InputMap {
    /// Model input for a propeller speed.
    #[inline]
    pub fn apply(self, s: f64) -> f64 {
        match self {
            InputMap::Identity => s,
            InputMap::SignedSquare => s.abs() * s,
        }
    }

    /// Propeller speed for a model input (the inverse map; both maps are monotone).
    #[inline]
    pub fn invert(self, u: f64) -> f64 {
        match self {
            InputMap::Identity => u,
            InputMap::SignedSquare => u.signum() * u.abs().sqrt(),
        }
    }

    /// Name as used on the command line and in JSON.
    pub fn name(self) -> &'static str {
        match self {
            InputMap::Identity => "identity",
            InputMap::SignedSquare => "signed-square",
        }
    }
}

/// A name that is not an input map.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown input map {0:?} (expected \"identity\" or \"signed-square\")")]
pub struct UnknownInputMap(pub String);

impl std::str::FromStr for InputMap {
    type Err = UnknownInputMap;
    fn from_str(s: &str) -> Result<Self, UnknownInputMap> {
        match s {
            "identity" => Ok(InputMap::Identity),
            "signed-square" => Ok(InputMap::SignedSquare),
            other => Err(UnknownInputMap(other.to_string())),
        }
    }
}

impl std::fmt::Display for InputMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The lifting φ: the state itself followed by `K` Gaussian RBFs
/// `exp(−‖x − c_i‖² / (2σ²))`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lifting {
    /// Dimension `n` of the physical state (1 for surge speed).
    pub state_dim: usize,
    /// RBF centres, `K` rows of `n` entries.
    pub centers: Vec<Vec<f64>>,
    /// RBF width σ.
    pub sigma: f64,
}

impl Lifting {
    /// `K` centres drawn uniformly in `[-1, 1]^n` from `seed`.
    pub fn random(state_dim: usize, rbf: usize, sigma: f64, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let centers = (0..rbf)
            .map(|_| (0..state_dim).map(|_| rng.gen_range(-1.0..=1.0)).collect())
            .collect();
        Lifting {
            state_dim,
            centers,
            sigma,
        }
    }

    /// Lifted dimension `N = n + K`.
    pub fn dim(&self) -> usize {
        self.state_dim + self.centers.len()
    }

    /// Writes φ(x) into `out` (length [`Self::dim`]); never allocates.
    #[inline]
    pub fn lift_into(&self, x: &[f64], out: &mut [f64]) {
        let n = self.state_dim;
        debug_assert_eq!(x.len(), n);
        debug_assert_eq!(out.len(), self.dim());
        out[..n].copy_from_slice(x);
        let k = -0.5 / (self.sigma * self.sigma);
        for (o, c) in out[n..].iter_mut().zip(&self.centers) {
            let d2: f64 = x.iter().zip(c).map(|(a, b)| (a - b) * (a - b)).sum();
            *o = (k * d2).exp();
        }
    }

    /// φ(x) as a new vector.
    pub fn lift(&self, x: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.dim()];
        self.lift_into(x, &mut out);
        out
    }
}
