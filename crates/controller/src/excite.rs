//! Excitation used before a model exists: random inside every bound, seeded.

use auvtwin_domain::Limits;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// A zero-mean random command around a slowly changing bias, rate-limited.
///
/// Each step the target is `bias + U(−amp, amp)`; the bias is redrawn from
/// `U(−bias_amp, bias_amp)` every `hold` steps. The command is the target
/// clamped into the admissible interval after the previous command, so it
/// never leaves the bounds. The fast part makes the data rich in `s`; the
/// bias moves the speed over the operating range.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExcitationConfig {
    /// Amplitude of the per-step random part, as a fraction of the s range.
    pub amp: f64,
    /// Amplitude of the bias, as a fraction of the s range.
    pub bias_amp: f64,
    /// Steps between bias changes.
    pub hold: u32,
    pub seed: u64,
}

impl Default for ExcitationConfig {
    fn default() -> Self {
        ExcitationConfig {
            amp: 1.0,
            bias_amp: 0.04,
            hold: 150,
            seed: 7,
        }
    }
}

/// The excitation generator.
#[derive(Debug, Clone)]
pub struct Excitation {
    cfg: ExcitationConfig,
    rng: ChaCha8Rng,
    bias: f64,
    k: u32,
}

impl Excitation {
    pub fn new(cfg: ExcitationConfig) -> Self {
        Excitation {
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            cfg,
            bias: 0.0,
            k: 0,
        }
    }

    /// Next command after `s_prev`; always admissible under `limits`.
    pub fn next(&mut self, limits: &Limits, s_prev: f64) -> f64 {
        let half = 0.5 * (limits.s_max - limits.s_min);
        if self.k.is_multiple_of(self.cfg.hold.max(1)) {
            let b = self.cfg.bias_amp.abs() * half;
            self.bias = if b > 0.0 {
                self.rng.gen_range(-b..=b)
            } else {
                0.0
            };
        }
        self.k = self.k.wrapping_add(1);
        let a = self.cfg.amp.abs() * half;
        let noise = if a > 0.0 {
            self.rng.gen_range(-a..=a)
        } else {
            0.0
        };
        limits.clamp(self.bias + noise, s_prev).0
    }
}

/// A uniform dither on MPC commands, amplitude `d` (units of s), kept inside
/// the limits: the command plus U(−d, d), clamped against the previous one.
/// Persistent excitation for the identifier while the MPC is in control.
#[derive(Debug, Clone)]
pub struct Dither {
    amplitude: f64,
    rng: ChaCha8Rng,
}

impl Dither {
    pub fn new(amplitude: f64, seed: u64) -> Self {
        Dither {
            amplitude,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// `s` dithered, within `limits` from `s_prev` (`s` itself with no dither).
    pub fn apply(&mut self, s: f64, s_prev: f64, limits: &Limits) -> f64 {
        let d = self.amplitude;
        if d > 0.0 {
            let x: f64 = self.rng.gen_range(-d..=d);
            limits.clamp(s + x, s_prev).0
        } else {
            s
        }
    }
}
