//! Change detection on the model in use: a two-sided CUSUM (Page 1954) of
//! its one-step and `horizon`-step prediction errors, each divided by the
//! model's own held-out residual scale, with the alarm threshold set from
//! the mean run length between false alarms (Siegmund's approximation) and
//! the change point estimated as the last step each statistic was zero.
//!
//! The `horizon`-step errors are taken over consecutive, non-overlapping
//! windows (a prediction from the speed at a window's start under the
//! propeller speeds applied over it), so that they are independent of each
//! other as the CUSUM's run-length calibration assumes; the one-step errors
//! see a change at once, the long ones see a small one that builds up.

use auvtwin_koopman::{KoopmanModel, ResidualScale, ScaleSums};
use serde::{Deserialize, Serialize};

/// How the detector and the health fit watch a vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DriftSettings {
    /// Watch at all.
    pub enabled: bool,
    /// Mean run length between false alarms, in steps, on a model that
    /// fits the vehicle (the alarm threshold follows from it).
    pub run_length: f64,
    /// Steps of the long prediction error (the MPC's horizon Nh).
    pub horizon: usize,
    /// The shift the detector is tuned to, in residual scales (the CUSUM's
    /// reference value is half of it).
    pub shift: f64,
    /// Steps of errors seen in use before the test runs.
    pub calibration: usize,
    /// Steps over which the scale of the errors in use is remembered
    /// (exponential forgetting).
    pub memory: usize,
    /// Seconds of the stream the health fit keeps (from the estimated change
    /// point after an alarm).
    pub health_window: f64,
}

impl Default for DriftSettings {
    fn default() -> Self {
        DriftSettings {
            enabled: true,
            run_length: 1e11,
            horizon: 10,
            shift: 1.0,
            calibration: 500,
            memory: 1500,
            health_window: 30.0,
        }
    }
}

impl DriftSettings {
    /// The field that makes no sense, and why.
    pub fn invalid(&self) -> Option<(&'static str, String, &'static str)> {
        if !(self.run_length.is_finite() && self.run_length >= 10.0) {
            return Some((
                "drift.run_length",
                self.run_length.to_string(),
                "must be finite and >= 10 steps",
            ));
        }
        if self.horizon == 0 || self.horizon > 1000 {
            return Some((
                "drift.horizon",
                self.horizon.to_string(),
                "must be in 1..=1000",
            ));
        }
        if !(self.shift.is_finite() && self.shift > 0.0 && self.shift <= 20.0) {
            return Some(("drift.shift", self.shift.to_string(), "must be in (0, 20]"));
        }
        if self.calibration < 2 * self.horizon {
            return Some((
                "drift.calibration",
                self.calibration.to_string(),
                "must be at least 2 horizons",
            ));
        }
        if self.memory < self.calibration {
            return Some((
                "drift.memory",
                self.memory.to_string(),
                "must be at least the calibration",
            ));
        }
        if !(self.health_window.is_finite() && self.health_window > 0.0) {
            return Some((
                "drift.health_window",
                self.health_window.to_string(),
                "must be finite and > 0 s",
            ));
        }
        None
    }
}

/// Siegmund's approximation of a one-sided CUSUM's mean run length under
/// no change, for unit-variance Gaussian increments and reference `kappa`.
pub fn run_length(h: f64, kappa: f64) -> f64 {
    let b = 2.0 * kappa * (h + 1.166);
    ((b.exp() - b - 1.0) / (2.0 * kappa * kappa)).max(1.0)
}

/// The threshold whose [`run_length`] is `arl` (bisection).
pub fn threshold_for(arl: f64, kappa: f64) -> f64 {
    let (mut lo, mut hi) = (0.0_f64, 1000.0_f64);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if run_length(mid, kappa) < arl {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    hi
}

/// An upper 95 % confidence factor on a scale measured as the RMS of `n`
/// values (χ² with n degrees of freedom, normal approximation): a scale
/// from few windows is not trusted to be as small as it came out.
fn upper_factor(n: u64) -> f64 {
    1.0 + 1.645 / (2.0 * n.max(1) as f64).sqrt()
}

/// An alarm: the model in use no longer fits the vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Alarm {
    /// Step at which the statistic crossed the threshold.
    pub k: u64,
    /// Estimated change point (the first step the change shows in).
    pub change_k: u64,
    /// Version of the model that no longer fits.
    pub model_version: u64,
}

/// Where the residual scale came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScaleSource {
    /// The model's own held-out residuals.
    HeldOut,
    /// Measured on the model's first steps in use (it carried none).
    Estimated,
}

impl ScaleSource {
    pub fn as_str(self) -> &'static str {
        match self {
            ScaleSource::HeldOut => "held_out",
            ScaleSource::Estimated => "estimated",
        }
    }
}

/// Largest increment of a statistic, in residual scales.
pub const CLIP: f64 = 4.0;

/// Fraction of its threshold above which a stream's errors stop feeding
/// its scale and correlation.
pub const LEARN: f64 = 0.25;

/// The four one-sided statistics: one-step up and down, long up and down.
const STREAMS: usize = 4;

/// One model watched.
#[derive(Debug, Clone)]
struct Watched {
    model: KoopmanModel,
    /// The model's own held-out scale (for this horizon), raised to its
    /// upper confidence bound.
    held: Option<ResidualScale>,
    g: [f64; STREAMS],
    /// Step at which each statistic was last zero (None before the first
    /// sample watched: then the step before it, where every statistic
    /// starts at zero).
    last_zero: Option<[u64; STREAMS]>,
    /// The long prediction in flight: lifted state, steps taken, the
    /// speed it started from.
    z: Vec<f64>,
    z_steps: usize,
    z_v0: f64,
    alarm: Option<Alarm>,
}

/// The detector of one vehicle.
///
/// Errors are read against the larger of two scales: the model's own
/// held-out one, and the one the vehicle's models have shown in use
/// (exponentially forgotten over `memory` steps, carried from model to
/// model, not fed while an alarm is on). A model is never judged on a kind
/// of data its held-out window did not contain — the excitation's model on
/// the MPC's first saturated steps, a model fitted on cruising on a
/// reference step — for the errors any model of this vehicle makes there
/// are in the second scale. The test runs once `calibration` steps of
/// errors have been seen.
#[derive(Debug, Clone)]
pub struct Detector {
    cfg: DriftSettings,
    /// Thresholds of the one-step and the long statistics.
    h1: f64,
    hh: f64,
    kappa: f64,
    watched: Option<Watched>,
    /// Errors in use: one step, long.
    in_use: (ScaleSums, ScaleSums),
    /// Serial correlation of the scaled errors in use, per stream.
    serial: [Serial; 2],
    scratch: Vec<f64>,
}

/// The lag-one correlation of a stream of scaled errors, forgotten like
/// the scales. A model's errors are not independent from step to step (a
/// bias it has at some speed lasts as long as the vehicle stays there); a
/// CUSUM of correlated increments crosses its threshold far sooner than
/// the run length it was set for. The increments are divided by the
/// square root of the AR(1) long-run variance factor `(1 + ρ) / (1 − ρ)`.
#[derive(Debug, Clone, Copy, Default)]
struct Serial {
    prev: Option<f64>,
    s_xx: f64,
    s_xy: f64,
}

impl Serial {
    /// Largest correlation used.
    const MAX_RHO: f64 = 0.95;

    fn rho(&self) -> f64 {
        if self.s_xx > 0.0 {
            (self.s_xy / self.s_xx).clamp(0.0, Self::MAX_RHO)
        } else {
            0.0
        }
    }

    fn factor(&self) -> f64 {
        let r = self.rho();
        ((1.0 + r) / (1.0 - r)).sqrt()
    }

    /// The next increment `x`; `learn`: it enters the sums (else it is
    /// only the one the next is paired with).
    fn push(&mut self, x: f64, forget: f64, continues: bool, learn: bool) {
        if !learn {
            self.prev = Some(x);
            return;
        }
        self.s_xx *= forget;
        self.s_xy *= forget;
        if let Some(p) = self.prev.filter(|_| continues) {
            self.s_xx += p * p;
            self.s_xy += p * x;
        }
        self.prev = Some(x);
    }
}

impl Detector {
    pub fn new(cfg: DriftSettings) -> Self {
        let kappa = 0.5 * cfg.shift;
        // Four one-sided tests share the false-alarm budget: each gets four
        // times the run length; the long ones see one error per horizon.
        let h1 = threshold_for(4.0 * cfg.run_length, kappa);
        let hh = threshold_for(4.0 * cfg.run_length / cfg.horizon as f64, kappa);
        Detector {
            cfg,
            h1,
            hh,
            kappa,
            watched: None,
            in_use: (ScaleSums::default(), ScaleSums::default()),
            serial: [Serial::default(); 2],
            scratch: Vec::new(),
        }
    }

    /// The threshold a reported statistic is compared with.
    pub fn threshold(&self) -> f64 {
        self.h1
    }

    /// Version of the model watched.
    pub fn version(&self) -> Option<u64> {
        self.watched.as_ref().map(|w| w.model.version)
    }

    pub fn alarm(&self) -> Option<Alarm> {
        self.watched.as_ref().and_then(|w| w.alarm)
    }

    /// Where the scale of the model watched comes from.
    pub fn scale_source(&self) -> Option<ScaleSource> {
        self.watched.as_ref().map(|w| {
            if w.held.is_some() {
                ScaleSource::HeldOut
            } else {
                ScaleSource::Estimated
            }
        })
    }

    /// Whether the test runs (enough errors seen in use).
    pub fn armed(&self) -> bool {
        self.in_use.0.weight() >= self.cfg.calibration as f64 && self.in_use.1.n >= 2
    }

    /// The largest statistic, on the one-step threshold's scale.
    pub fn statistic(&self) -> f64 {
        let Some(w) = &self.watched else { return 0.0 };
        let r = self.h1 / self.hh;
        w.g[0].max(w.g[1]).max(r * w.g[2]).max(r * w.g[3])
    }

    /// Watch `model` from now on (a new model in use): the statistics start
    /// at zero and any alarm ends.
    pub fn watch(&mut self, model: &KoopmanModel) {
        let held = model
            .provenance
            .residual_scale
            .filter(|r| r.horizon_steps == self.cfg.horizon)
            .map(|r: ResidualScale| {
                let long_n = (r.samples / self.cfg.horizon as u64).max(1);
                let (f1, fh) = (upper_factor(r.samples), upper_factor(long_n));
                ResidualScale {
                    one_step: r.one_step * f1,
                    one_step_rel: r.one_step_rel * f1,
                    horizon: r.horizon * fh,
                    horizon_rel: r.horizon_rel * fh,
                    ..r
                }
            });
        self.watched = Some(Watched {
            model: model.clone(),
            held,
            g: [0.0; STREAMS],
            last_zero: None,
            z: Vec::new(),
            z_steps: 0,
            z_v0: 0.0,
            alarm: None,
        });
    }

    /// One sample `(v_prev, s, v)` ending at step `k`; `continues`: it
    /// follows the previous one without a gap. Returns a new alarm.
    pub fn observe(
        &mut self,
        k: u64,
        v_prev: f64,
        s: f64,
        v: f64,
        continues: bool,
    ) -> Option<Alarm> {
        let (h1, hh, kappa, horizon) = (self.h1, self.hh, self.kappa, self.cfg.horizon);
        let forget = 1.0 - 1.0 / self.cfg.memory as f64;
        let armed = self.armed();
        let w = self.watched.as_mut()?;
        if w.alarm.is_some() {
            return None;
        }
        let last_zero = w.last_zero.get_or_insert([k.saturating_sub(1); STREAMS]);
        let n = w.model.lifted_dim();
        // Two buffers of N: the lifted speed, then its step (no allocation
        // per sample).
        self.scratch.resize(2 * n, 0.0);
        let (z0, next) = self.scratch.split_at_mut(n);
        // One step from the measured speed.
        w.model.lifting.lift_into(&[v_prev], z0);
        w.model.step_into(z0, s, next);
        let p1 = w.model.output0(next);
        let (e1, d1) = (v - p1, p1 - v_prev);
        // The long prediction: a new window after a gap or a finished one.
        if !continues || w.z.len() != n {
            w.z.clear();
            w.z.extend_from_slice(z0);
            w.z_steps = 0;
            w.z_v0 = v_prev;
        }
        w.model.step_into(&w.z, s, next);
        w.z.copy_from_slice(next);
        w.z_steps += 1;
        let mut long = None;
        if w.z_steps == horizon {
            let ph = w.model.output0(&w.z);
            long = Some((v - ph, ph - w.z_v0));
            w.model.lifting.lift_into(&[v], &mut w.z);
            w.z_steps = 0;
            w.z_v0 = v;
        }
        let finite = |(e, d): (f64, f64)| e.is_finite() && d.is_finite();
        if !(finite((e1, d1)) && long.is_none_or(finite)) {
            // A model whose prediction overflows cannot be tested: no alarm
            // from it (the gate scores it as not finite).
            return None;
        }
        // The scales before this sample enters them. A stream whose
        // statistic has risen past LEARN of its threshold stops feeding its
        // scale and its correlation: errors that may be the change are not
        // learnt as the vehicle's normal (a bias the scale or the
        // correlation absorbed would never alarm).
        let scales = armed.then(|| (self.in_use.0.fit(), self.in_use.1.fit()));
        let learn1 = w.g[0].max(w.g[1]) < LEARN * h1;
        let learnh = w.g[2].max(w.g[3]) < LEARN * hh;
        if learn1 {
            self.in_use.0.scale(forget);
            self.in_use.0.push(e1, d1);
        }
        if let (Some((e, d)), true) = (long, learnh) {
            self.in_use.1.scale(forget.powi(horizon as i32));
            self.in_use.1.push(e, d);
        }
        let Some((Some((s1, g1)), Some((sh, gh)))) = scales else {
            // Not armed yet: a change cannot be dated before the test runs.
            *last_zero = [k; STREAMS];
            return None;
        };
        let held = w.held;
        let scale1 = |d: f64| {
            let used = s1.hypot(g1 * d);
            held.map_or(used, |h| used.max(h.one_step_at(d)))
        };
        let scaleh = |d: f64| {
            let used = sh.hypot(gh * d);
            held.map_or(used, |h| used.max(h.horizon_at(d)))
        };
        // Increments clipped at ±CLIP scales: one wild sample moves the
        // statistic by at most that (a heavy tail is not a change).
        let raw1 = e1 / scale1(d1);
        let x1 = (raw1 / self.serial[0].factor()).clamp(-CLIP, CLIP);
        self.serial[0].push(raw1, forget, continues, learn1);
        for (i, x) in [(0, x1), (1, -x1)] {
            w.g[i] = (w.g[i] + x - kappa).max(0.0);
            if w.g[i] == 0.0 {
                last_zero[i] = k;
            }
        }
        if let Some((e, d)) = long {
            let rawh = e / scaleh(d);
            let xh = (rawh / self.serial[1].factor()).clamp(-CLIP, CLIP);
            self.serial[1].push(rawh, forget.powi(horizon as i32), true, learnh);
            for (i, x) in [(2, xh), (3, -xh)] {
                w.g[i] = (w.g[i] + x - kappa).max(0.0);
                if w.g[i] == 0.0 {
                    // The next window starts here.
                    last_zero[i] = k;
                }
            }
        }
        // The first stream over its threshold names the change point: the
        // step after its statistic was last zero.
        let over = (0..STREAMS)
            .filter(|&i| w.g[i] > if i < 2 { h1 } else { hh })
            .min_by_key(|&i| last_zero[i])?;
        let alarm = Alarm {
            k,
            change_k: last_zero[over] + 1,
            model_version: w.model.version,
        };
        w.alarm = Some(alarm);
        // The vehicle changed: the errors its models made before say
        // nothing of the next ones. The test runs again once `calibration`
        // steps of them have been seen.
        self.in_use = (ScaleSums::default(), ScaleSums::default());
        self.serial = [Serial::default(); 2];
        Some(alarm)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_threshold_meets_the_run_length_it_was_set_for() {
        for arl in [1e3, 1e6, 4e9] {
            let h = threshold_for(arl, 0.5);
            assert!((run_length(h, 0.5) / arl - 1.0).abs() < 1e-6, "{arl}: {h}");
        }
        // The textbook case: k = 0.5, h = 4 gives an ARL of about 336.
        assert!((run_length(4.0, 0.5) - 336.0).abs() < 10.0);
        assert!(threshold_for(4e9, 0.5) > threshold_for(4e6, 0.5));
    }

    #[test]
    fn settings_out_of_range_are_named() {
        let bad = DriftSettings {
            run_length: 1.0,
            ..DriftSettings::default()
        };
        assert_eq!(bad.invalid().unwrap().0, "drift.run_length");
        let bad = DriftSettings {
            calibration: 3,
            ..DriftSettings::default()
        };
        assert_eq!(bad.invalid().unwrap().0, "drift.calibration");
        assert!(DriftSettings::default().invalid().is_none());
    }
}
