//! Piecewise-constant setpoint schedules.

use serde::{Deserialize, Serialize};

/// Setpoints `(from time, value)`, sorted by time, optionally repeating.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Reference {
    /// `(t, v)`: from simulated time `t` (s) the setpoint is `v` (m/s).
    pub points: Vec<(f64, f64)>,
    /// When set, the schedule repeats with this period (s).
    #[serde(default)]
    pub period: Option<f64>,
}

/// A schedule that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReferenceError {
    #[error("reference: {0}")]
    Invalid(String),
}

impl Reference {
    /// The paper's run: 0.5 m/s for 0–2 s, 1.0 for 2–4 s, 0.2 for 4–6 s, −0.4 for 6–8 s.
    pub fn paper() -> Self {
        Reference {
            points: vec![(0.0, 0.5), (2.0, 1.0), (4.0, 0.2), (6.0, -0.4)],
            period: None,
        }
    }

    /// Parses `t:v,t:v,…` (e.g. `0:0.5,2:1.0`).
    pub fn parse_inline(text: &str) -> Result<Self, ReferenceError> {
        let mut points = Vec::new();
        for (i, item) in text.split(',').enumerate() {
            let item = item.trim();
            let (t, v) = item.split_once(':').ok_or_else(|| {
                ReferenceError::Invalid(format!("item {i} {item:?} is not time:value"))
            })?;
            let t: f64 = t.trim().parse().map_err(|_| {
                ReferenceError::Invalid(format!("item {i}: time {t:?} is not a number"))
            })?;
            let v: f64 = v.trim().parse().map_err(|_| {
                ReferenceError::Invalid(format!("item {i}: value {v:?} is not a number"))
            })?;
            points.push((t, v));
        }
        let r = Reference {
            points,
            period: None,
        };
        r.validate()?;
        Ok(r)
    }

    /// Non-empty, finite, strictly increasing times starting at or after 0.
    pub fn validate(&self) -> Result<(), ReferenceError> {
        Self::check(&self.points, self.period)
    }

    /// [`Reference::validate`] of the parts, for a schedule not yet built
    /// (a wire payload checks its points with this before it becomes one).
    pub fn check(points: &[(f64, f64)], period: Option<f64>) -> Result<(), ReferenceError> {
        if points.is_empty() {
            return Err(ReferenceError::Invalid("no setpoints".into()));
        }
        if points.len() > 100_000 {
            return Err(ReferenceError::Invalid(format!(
                "{} setpoints (at most 100000)",
                points.len()
            )));
        }
        let mut prev = f64::NEG_INFINITY;
        for (i, &(t, v)) in points.iter().enumerate() {
            if !t.is_finite() || !v.is_finite() {
                return Err(ReferenceError::Invalid(format!(
                    "setpoint {i} ({t}, {v}) is not finite"
                )));
            }
            if t <= prev {
                return Err(ReferenceError::Invalid(format!(
                    "setpoint {i} at t = {t} is not after t = {prev}"
                )));
            }
            prev = t;
        }
        if let Some(p) = period {
            if !(p.is_finite() && p > prev) {
                return Err(ReferenceError::Invalid(format!(
                    "period {p} must be finite and after the last setpoint ({prev})"
                )));
            }
        }
        Ok(())
    }

    /// Setpoint at time `t` (the first value before the first point).
    pub fn at(&self, t: f64) -> f64 {
        let t = match self.period {
            Some(p) if t >= 0.0 => t % p,
            _ => t,
        };
        // Points are few; the last one at or before t.
        let idx = self.points.partition_point(|&(ti, _)| ti <= t + 1e-12);
        self.points[idx.saturating_sub(1)].1
    }

    /// Index of the segment holding `t` (counting repeats), for per-segment metrics.
    pub fn segment(&self, t: f64) -> (u64, f64, f64) {
        let (cycle, tt) = match self.period {
            Some(p) if t >= 0.0 => ((t / p).floor() as u64, t % p),
            _ => (0, t),
        };
        let n = self.points.len();
        let idx = self
            .points
            .partition_point(|&(ti, _)| ti <= tt + 1e-12)
            .saturating_sub(1);
        let start = self.points[idx].0;
        let end = if idx + 1 < n {
            self.points[idx + 1].0
        } else {
            self.period.unwrap_or(f64::INFINITY)
        };
        let offset = cycle as f64 * self.period.unwrap_or(0.0);
        (cycle * n as u64 + idx as u64, start + offset, end + offset)
    }

    /// Writes the preview `r(t + dt), …, r(t + Nh·dt)` into `out`.
    pub fn preview(&self, t: f64, dt: f64, out: &mut [f64]) {
        for (j, o) in out.iter_mut().enumerate() {
            *o = self.at(t + (j + 1) as f64 * dt);
        }
    }
}
