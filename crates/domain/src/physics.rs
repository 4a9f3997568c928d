//! The surge-speed physics' parameters, shared by the twin that simulates
//! them and the identifier that estimates them back (its health fit).

use serde::{Deserialize, Serialize};

/// Hydrodynamic and propeller parameters of
/// `(m − X_v̇) v̇ = X_|v|v |v| v + (1 − t) T + x_e`,
/// `T = ρ D⁴ α1 |s| s + ρ D³ α2 (1 − w) |s| v`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Vehicle {
    /// Mass m (kg).
    pub mass: f64,
    /// Added mass X_v̇ (kg, negative).
    pub added_mass: f64,
    /// Quadratic drag X_|v|v (kg/m, negative).
    pub drag: f64,
    /// Thrust deduction t.
    pub thrust_deduction: f64,
    /// Water density ρ (kg/m³).
    pub rho: f64,
    /// Propeller diameter D (m).
    pub diameter: f64,
    /// Thrust coefficient α1 (K_T at zero advance ratio; C_t for `lrauv`).
    pub alpha1: f64,
    /// Advance-ratio slope α2 of K_T (0 for `lrauv`).
    pub alpha2: f64,
    /// Wake fraction w.
    pub wake: f64,
}

impl Vehicle {
    /// The paper's vehicle (its MATLAB experiment's parameters).
    pub const PAPER: Vehicle = Vehicle {
        mass: 146.471,
        added_mass: -4.876161,
        drag: -6.2282,
        thrust_deduction: 0.1,
        rho: 1000.0,
        diameter: 0.2,
        alpha1: 0.2,
        alpha2: 0.1,
        wake: 0.1,
    };

    /// Effective mass `m − X_v̇` (kg).
    pub fn effective_mass(&self) -> f64 {
        self.mass - self.added_mass
    }

    /// The propeller's force on the hull, `(1 − t) T(s, v)` (N).
    pub fn net_thrust(&self, s: f64, v: f64) -> f64 {
        let d3 = self.diameter * self.diameter * self.diameter;
        let d4 = d3 * self.diameter;
        let thrust = self.rho * d4 * self.alpha1 * s.abs() * s
            + self.rho * d3 * self.alpha2 * (1.0 - self.wake) * s.abs() * v;
        (1.0 - self.thrust_deduction) * thrust
    }

    /// The hull's drag force `X_|v|v |v| v` (N).
    pub fn drag_force(&self, v: f64) -> f64 {
        self.drag * v.abs() * v
    }
}
