//! Koopman lifted linear predictors for the surge-speed loop: the pure maths.
//!
//! A model is `z⁺ = A z + B u`, `x̂ = C z`, `z = φ(x)`, identified by EDMD with
//! Tikhonov regularisation from accumulated Gram matrices, so one code path
//! serves a batch fit, a streamed fit and a sliding window.
//!
//! - [`lifting`]: the observables φ (state plus Gaussian RBFs) and input maps.
//! - [`fit`]: Gram accumulation and the regularised least-squares solve.
//! - [`stable`]: the same fit with a bound on the spectral radius of `A`.
//! - [`model`]: the model value, its JSON form and its validation.
//! - [`predict`]: multi-step prediction and relative RMSE.
//! - [`data`]: episodes of (t, v, s) samples and the CSV log format.
//! - [`episodes`]: held-out episodes, gaps, the sample period, and the one
//!   validation metric (multi-step, pooled over windows).

mod data;
mod episodes;
mod fit;
mod lifting;
mod model;
mod predict;
mod stable;

pub use data::{check_usable, read_csv, read_csv_log, write_csv, CsvError, CsvLog, Episode};
pub use episodes::{
    hold_out, holdout_rel_rmse, median_dt, multistep_rel_rmse, split_at_gaps, Window, GAP_PERIODS,
};
pub use fit::{FitError, GramAccumulator, Ridge};
pub use lifting::{InputMap, Lifting, UnknownInputMap};
pub use model::{KoopmanModel, ModelError, Provenance, ResidualScale, ScaleSums, MAX_LIFTED_DIM};
pub use predict::{predict, rel_rmse};
pub use stable::{Stabilised, MAX_STABLE_DIM};
