//! Actuator limits, shared by the twin (which clamps) and the controller
//! (which must never need clamping).

use serde::{Deserialize, Serialize};

/// Bounds on the propeller speed `s` and on its change per step `Δs`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    pub s_min: f64,
    pub s_max: f64,
    pub ds_min: f64,
    pub ds_max: f64,
}

/// Limits that make no sense, naming the field and the value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("limits: `{field}` = {value}: {why}")]
pub struct LimitsError {
    pub field: &'static str,
    pub value: f64,
    pub why: &'static str,
}

impl Limits {
    /// The paper's MATLAB run: `s ∈ [−50, 50]`, `Δs ∈ [−20, 20]`.
    pub const PAPER: Limits = Limits {
        s_min: -50.0,
        s_max: 50.0,
        ds_min: -20.0,
        ds_max: 20.0,
    };

    /// The Gazebo LRAUV run: `ω ∈ [−150, 150]`, `Δω ∈ [−50, 50]`.
    pub const LRAUV: Limits = Limits {
        s_min: -150.0,
        s_max: 150.0,
        ds_min: -50.0,
        ds_max: 50.0,
    };

    /// Finite, ordered, and holding still (`s = 0`, `Δs = 0`) is allowed.
    pub fn validate(&self) -> Result<(), LimitsError> {
        for (field, value) in [
            ("s_min", self.s_min),
            ("s_max", self.s_max),
            ("ds_min", self.ds_min),
            ("ds_max", self.ds_max),
        ] {
            if !value.is_finite() {
                return Err(LimitsError {
                    field,
                    value,
                    why: "must be finite",
                });
            }
        }
        if self.s_min > 0.0 {
            return Err(LimitsError {
                field: "s_min",
                value: self.s_min,
                why: "must be <= 0 so that the propeller can stop",
            });
        }
        if self.s_max < 0.0 {
            return Err(LimitsError {
                field: "s_max",
                value: self.s_max,
                why: "must be >= 0 so that the propeller can stop",
            });
        }
        if self.ds_min > 0.0 {
            return Err(LimitsError {
                field: "ds_min",
                value: self.ds_min,
                why: "must be <= 0 so that the propeller can hold its speed",
            });
        }
        if self.ds_max < 0.0 {
            return Err(LimitsError {
                field: "ds_max",
                value: self.ds_max,
                why: "must be >= 0 so that the propeller can hold its speed",
            });
        }
        Ok(())
    }

    /// The interval of commands allowed after `s_prev`: inside `[s_min, s_max]`
    /// and within one rate step of `s_prev`. When `s_prev` lies outside the
    /// range by more than one step, the rate bound wins and the interval moves
    /// towards the range.
    #[inline]
    pub fn interval(&self, s_prev: f64) -> (f64, f64) {
        let lo_rate = s_prev + self.ds_min;
        let hi_rate = s_prev + self.ds_max;
        let lo = lo_rate.max(self.s_min);
        let hi = hi_rate.min(self.s_max);
        if lo <= hi {
            (lo, hi)
        } else if hi_rate < self.s_min {
            (hi_rate, hi_rate)
        } else {
            (lo_rate, lo_rate)
        }
    }

    /// Clamps `s` into [`Self::interval`]; a NaN becomes `s_prev` held
    /// inside the interval. Returns the command and whether it changed.
    #[inline]
    pub fn clamp(&self, s: f64, s_prev: f64) -> (f64, bool) {
        let (lo, hi) = self.interval(s_prev);
        if s.is_nan() {
            return (s_prev.clamp(lo, hi), true);
        }
        let c = s.clamp(lo, hi);
        (c, c != s)
    }

    /// The bounds both `self` and `other` allow (valid whenever both are:
    /// each holds 0 in both intervals).
    pub fn intersect(&self, other: &Limits) -> Limits {
        Limits {
            s_min: self.s_min.max(other.s_min),
            s_max: self.s_max.min(other.s_max),
            ds_min: self.ds_min.max(other.ds_min),
            ds_max: self.ds_max.min(other.ds_max),
        }
    }

    /// Whether `s` after `s_prev` respects both bounds (with a tolerance of
    /// 1e-9 for rounding).
    #[inline]
    pub fn admits(&self, s: f64, s_prev: f64) -> bool {
        const TOL: f64 = 1e-9;
        s.is_finite()
            && s >= self.s_min - TOL
            && s <= self.s_max + TOL
            && s - s_prev >= self.ds_min - TOL
            && s - s_prev <= self.ds_max + TOL
    }
}
