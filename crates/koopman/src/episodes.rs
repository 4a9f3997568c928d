//! What every fit does with its episodes before and after: hold the last
//! ones out, split them where the samples have a gap, find their sample
//! period, and the one validation metric (the model's multi-step
//! prediction over windows, pooled), the same for `fit` and the online
//! identifier's gate.

use crate::data::Episode;
use crate::model::KoopmanModel;
use crate::predict::predict;

/// Holds the last `fraction` of the episodes out for validation (at least
/// one when the fraction is > 0 and there are two or more). With
/// `split_one`, a single episode (one long recording) is cut instead: its
/// last `fraction` of samples validates.
pub fn hold_out(
    mut eps: Vec<Episode>,
    fraction: f64,
    split_one: bool,
) -> (Vec<Episode>, Vec<Episode>) {
    if fraction <= 0.0 {
        return (eps, Vec::new());
    }
    if eps.len() >= 2 {
        let n = ((eps.len() as f64 * fraction).floor() as usize).max(1);
        let held = eps.split_off(eps.len() - n);
        return (eps, held);
    }
    match eps.pop() {
        Some(e) if split_one && e.t.len() >= 4 => {
            let cut =
                ((e.t.len() as f64 * (1.0 - fraction)).round() as usize).clamp(2, e.t.len() - 2);
            let piece = |r: std::ops::Range<usize>, id: String| Episode {
                id,
                t: e.t[r.clone()].to_vec(),
                v: e.v[r.clone()].to_vec(),
                s: e.s[r].to_vec(),
            };
            let tail = piece(cut..e.t.len(), format!("{}@{}", e.id, e.t[cut]));
            let head = piece(0..cut, e.id.clone());
            (vec![head], vec![tail])
        }
        Some(e) => (vec![e], Vec::new()),
        None => (Vec::new(), Vec::new()),
    }
}

/// A step between two samples longer than this many periods is a gap:
/// no sample is paired across it. The one rule of every source (a CSV log,
/// a bag's resampled grid, the identifier's stream).
pub const GAP_PERIODS: f64 = 1.5;

/// Splits each episode where consecutive samples are more than
/// [`GAP_PERIODS`] dt apart (a logger that dropped samples, a pause).
/// Returns the pieces and the number of gaps.
pub fn split_at_gaps(eps: Vec<Episode>, dt: f64) -> (Vec<Episode>, usize) {
    let mut out = Vec::with_capacity(eps.len());
    let mut gaps = 0;
    for e in eps {
        let mut start = 0;
        for i in 1..=e.t.len() {
            let cut = i == e.t.len() || e.t[i] - e.t[i - 1] > GAP_PERIODS * dt;
            if cut {
                if i < e.t.len() {
                    gaps += 1;
                }
                let piece = Episode {
                    id: if start == 0 && i == e.t.len() {
                        e.id.clone()
                    } else {
                        format!("{}@{}", e.id, e.t[start])
                    },
                    t: e.t[start..i].to_vec(),
                    v: e.v[start..i].to_vec(),
                    s: e.s[start..i].to_vec(),
                };
                out.push(piece);
                start = i;
            }
        }
    }
    (out, gaps)
}

/// The median step between consecutive samples of the episodes.
pub fn median_dt(eps: &[Episode]) -> Option<f64> {
    let mut d: Vec<f64> = eps
        .iter()
        .flat_map(|e| e.t.windows(2).map(|w| w[1] - w[0]))
        .collect();
    if d.is_empty() {
        return None;
    }
    d.sort_by(f64::total_cmp);
    Some(d[d.len() / 2])
}

/// One validation window: the speed it starts from, the propeller speeds
/// applied, and the speeds that followed (one per input).
#[derive(Debug, Clone, Copy)]
pub struct Window<'a> {
    pub v0: f64,
    pub inputs: &'a [f64],
    pub truth: &'a [f64],
}

/// The validation metric: the model's multi-step prediction from each
/// window's first speed under its inputs, the relative RMSE pooled over
/// every window, `sqrt(Σ (v̂ − v)² / Σ v²)`. None without a window (or
/// with speeds all zero).
pub fn multistep_rel_rmse<'a>(
    model: &KoopmanModel,
    windows: impl IntoIterator<Item = Window<'a>>,
) -> Option<f64> {
    let (mut se, mut ss) = (0.0, 0.0);
    for w in windows {
        let pred = predict(model, &[w.v0], w.inputs);
        for (p, v) in pred.iter().zip(w.truth) {
            se += (p - v).powi(2);
            ss += v * v;
        }
    }
    (ss > 0.0).then(|| (se / ss).sqrt())
}

/// [`multistep_rel_rmse`] over windows of `horizon` samples (the last of
/// an episode shorter) of the held-out episodes.
pub fn holdout_rel_rmse(model: &KoopmanModel, held: &[Episode], horizon: usize) -> Option<f64> {
    let h = horizon.max(1);
    let windows = held.iter().flat_map(|e| {
        let n = e.samples();
        (0..n).step_by(h).map(move |i| {
            let len = h.min(n - i);
            Window {
                v0: e.v[i],
                inputs: &e.s[i..i + len],
                truth: &e.v[i + 1..=i + len],
            }
        })
    });
    multistep_rel_rmse(model, windows)
}
