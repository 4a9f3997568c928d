//! The figures a run is judged by: tracking RMSE (settled: over the second
//! half of each reference segment), before and after a plant change, and
//! the time to recover.

use auvtwin_domain::Reference;
use serde::Serialize;

/// Tracking metrics over a log.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Tracking {
    pub rmse: f64,
    pub rmse_settled: f64,
    pub settled_samples: u64,
}

/// Whether time `t` lies in the second half of its reference segment (a
/// segment still running at `t_end` ends there).
pub fn is_settled(reference: &Reference, t: f64, t_end: f64) -> bool {
    let (_, start, end) = reference.segment(t);
    let end = end.min(t_end);
    t >= start + 0.5 * (end - start)
}

/// RMSE, and RMSE over the second half of each reference segment (the
/// segment of the last sample ends at the last sample), of `(t, v)` rows.
pub fn tracking(reference: &Reference, rows: impl Iterator<Item = (f64, f64)> + Clone) -> Tracking {
    let t_end = rows
        .clone()
        .map(|(t, _)| t)
        .fold(f64::NEG_INFINITY, f64::max);
    let (mut se, mut n, mut ss, mut ns) = (0.0, 0u64, 0.0, 0u64);
    for (t, v) in rows {
        let e = v - reference.at(t);
        se += e * e;
        n += 1;
        if is_settled(reference, t, t_end) {
            ss += e * e;
            ns += 1;
        }
    }
    let rms = |s: f64, n: u64| {
        if n > 0 {
            (s / n as f64).sqrt()
        } else {
            f64::NAN
        }
    };
    Tracking {
        rmse: rms(se, n),
        rmse_settled: rms(ss, ns),
        settled_samples: ns,
    }
}

/// p-th percentile (0–100) by nearest rank of sorted values; NaN for none.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Settled RMSE from the first reference segment that starts after `from_t`.
pub fn settled_after(reference: &Reference, rows: &[(f64, f64)], from_t: f64) -> f64 {
    let (_, start, end) = reference.segment(from_t);
    let begin = if from_t <= start + 1e-12 { start } else { end };
    tracking(reference, rows.iter().copied().filter(|(t, _)| *t >= begin)).rmse_settled
}

/// Before/after/recovery figures of a run with a plant event.
#[derive(Debug, Clone, Copy)]
pub struct DriftMetrics {
    pub before: f64,
    pub after: f64,
    pub recovery_s: Option<f64>,
}

/// Settled RMSE before `event_t` (from the first full segment after
/// `from_t`), over the last `tail_s` seconds, and the recovery time: the
/// first end τ ≥ event + W of a window (τ − W, τ] of one mean segment length
/// W whose settled RMSE is within 1.5× of before.
pub fn drift_metrics(
    reference: &Reference,
    rows: &[(f64, f64)],
    from_t: f64,
    event_t: f64,
    tail_s: f64,
) -> DriftMetrics {
    let t_end = rows.last().map_or(0.0, |r| r.0);
    let before_rows: Vec<(f64, f64)> = rows.iter().copied().filter(|(t, _)| *t < event_t).collect();
    let before = settled_after(reference, &before_rows, from_t);
    let rmse_where = |lo: f64, hi: f64| -> f64 {
        let (mut se, mut n) = (0.0, 0u64);
        for &(t, v) in rows.iter().filter(|(t, _)| *t > lo && *t <= hi) {
            if is_settled(reference, t, t_end) {
                let e = v - reference.at(t);
                se += e * e;
                n += 1;
            }
        }
        if n > 0 {
            (se / n as f64).sqrt()
        } else {
            f64::NAN
        }
    };
    let after = rmse_where(t_end - tail_s, t_end);
    let span = reference
        .period
        .unwrap_or_else(|| reference.points.last().map_or(1.0, |p| p.0.max(1.0)));
    let w = span / reference.points.len() as f64;
    let recovery_s = rows
        .iter()
        .map(|r| r.0)
        .filter(|t| *t >= event_t + w)
        .find(|&tau| rmse_where(tau - w, tau) <= 1.5 * before)
        .map(|tau| tau - event_t);
    DriftMetrics {
        before,
        after,
        recovery_s,
    }
}

/// The largest value, NaN if any is NaN.
pub fn worst(values: impl Iterator<Item = f64>) -> f64 {
    values.fold(f64::NEG_INFINITY, |a, b| {
        if a.is_nan() || b.is_nan() {
            f64::NAN
        } else {
            a.max(b)
        }
    })
}

/// The largest value, None if any is None (or none at all).
pub fn worst_opt(values: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let v: Option<Vec<f64>> = values.collect();
    v.filter(|v| !v.is_empty()).map(|v| worst(v.into_iter()))
}
