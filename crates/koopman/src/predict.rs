//! Multi-step prediction and the relative RMSE used to validate models.

use crate::model::KoopmanModel;

/// Predicts `x̂_1 … x̂_H` from `x_0` under the propeller speeds `inputs`
/// (`H = inputs.len()`), lifting only the initial state. Returns `H · n`
/// values, state after state.
pub fn predict(model: &KoopmanModel, x0: &[f64], inputs: &[f64]) -> Vec<f64> {
    let n = model.state_dim();
    let big_n = model.lifted_dim();
    let mut z = model.lifting.lift(x0);
    let mut next = vec![0.0; big_n];
    let mut out = Vec::with_capacity(inputs.len() * n);
    for &s in inputs {
        model.step_into(&z, s, &mut next);
        std::mem::swap(&mut z, &mut next);
        for i in 0..n {
            let mut x = 0.0;
            for (j, zj) in z.iter().enumerate() {
                x += model.c[(i, j)] * zj;
            }
            out.push(x);
        }
    }
    out
}

/// `‖truth − pred‖₂ / ‖truth‖₂`; the absolute error norm when `truth` is zero.
pub fn rel_rmse(truth: &[f64], pred: &[f64]) -> f64 {
    assert_eq!(truth.len(), pred.len(), "rel_rmse: lengths differ");
    let err: f64 = truth
        .iter()
        .zip(pred)
        .map(|(t, p)| (t - p) * (t - p))
        .sum::<f64>()
        .sqrt();
    let norm: f64 = truth.iter().map(|t| t * t).sum::<f64>().sqrt();
    if norm > 0.0 {
        err / norm
    } else {
        err
    }
}
