//! The surge-speed plant, integrated with RK4 under a zero-order-hold input.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::config::{EventParameter, PlantConfig, Vehicle};

/// Multipliers on the nominal parameters (1 = nominal).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scales {
    pub drag: f64,
    pub thrust: f64,
    pub mass: f64,
}

impl Default for Scales {
    fn default() -> Self {
        Scales {
            drag: 1.0,
            thrust: 1.0,
            mass: 1.0,
        }
    }
}

/// Speed derivative `v̇(v, s)` for a vehicle under scales and external force `xe`.
#[inline]
pub fn vdot(veh: &Vehicle, sc: &Scales, v: f64, s: f64, xe: f64) -> f64 {
    let d3 = veh.diameter * veh.diameter * veh.diameter;
    let d4 = d3 * veh.diameter;
    let thrust = veh.rho * d4 * veh.alpha1 * s.abs() * s
        + veh.rho * d3 * veh.alpha2 * (1.0 - veh.wake) * s.abs() * v;
    let force =
        sc.drag * veh.drag * v.abs() * v + (1.0 - veh.thrust_deduction) * sc.thrust * thrust + xe;
    force / (sc.mass * veh.mass - veh.added_mass)
}

/// One classical RK4 step of length `dt` with `s` and `xe` held.
#[inline]
pub fn rk4(veh: &Vehicle, sc: &Scales, v: f64, s: f64, xe: f64, dt: f64) -> f64 {
    let k1 = vdot(veh, sc, v, s, xe);
    let k2 = vdot(veh, sc, v + 0.5 * dt * k1, s, xe);
    let k3 = vdot(veh, sc, v + 0.5 * dt * k2, s, xe);
    let k4 = vdot(veh, sc, v + dt * k3, s, xe);
    v + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
}

/// Steady speed under constant `s` with no external force: the root of
/// `X_|v|v |v| v + (1 − t) T(s, v) = 0` with the sign of `s`.
pub fn steady_speed(veh: &Vehicle, sc: &Scales, s: f64) -> f64 {
    let d3 = veh.diameter.powi(3);
    let d4 = d3 * veh.diameter;
    let kd = -(sc.drag * veh.drag); // |X_|v|v| > 0
    let b = (1.0 - veh.thrust_deduction)
        * sc.thrust
        * veh.rho
        * d3
        * veh.alpha2
        * (1.0 - veh.wake)
        * s.abs();
    let c = (1.0 - veh.thrust_deduction) * sc.thrust * veh.rho * d4 * veh.alpha1 * s * s;
    // kd w² − b w − c = 0 for the speed magnitude w, by symmetry in s.
    let w = (b + (b * b + 4.0 * kd * c).sqrt()) / (2.0 * kd);
    s.signum() * w
}

/// A scenario event that took effect at a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FiredEvent {
    pub parameter: EventParameter,
    pub scale: f64,
}

/// What the plant reports after a step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepReport {
    /// Step index of the new state.
    pub k: u64,
    /// Simulated time of the new state (s).
    pub t: f64,
    /// Measured speed (with noise).
    pub v: f64,
    /// True speed.
    pub v_true: f64,
    /// The input applied over the step just taken.
    pub s: f64,
    /// Events that took effect during the step just taken.
    pub events: Vec<FiredEvent>,
}

/// The simulated vehicle. Pure: time is the step counter, randomness is seeded.
#[derive(Debug, Clone)]
pub struct Plant {
    cfg: PlantConfig,
    /// Events sorted by their first step.
    schedule: Vec<(u64, FiredEvent)>,
    next_event: usize,
    scales: Scales,
    k: u64,
    v: f64,
    v_meas: f64,
    s_applied: f64,
    noise_rng: ChaCha8Rng,
    dist_rng: ChaCha8Rng,
}

/// First step `k` with `k·dt ≥ at` (rounding within 1e-9 of a step counts as on it).
pub fn event_step(at: f64, dt: f64) -> u64 {
    let x = at / dt;
    let r = x.round();
    if (x - r).abs() < 1e-9 {
        r as u64
    } else {
        x.ceil() as u64
    }
}

impl Plant {
    /// A plant at step 0 with `v = v0` (the config is assumed validated).
    pub fn new(cfg: PlantConfig) -> Self {
        Plant::starting_at(cfg, 0)
    }

    /// A plant whose clock starts at step `k0` (t = k0·dt), with `v = v0`:
    /// a twin restarted mid-mission continues its step numbering. Events
    /// scheduled before `k0` take effect on the first step.
    pub fn starting_at(cfg: PlantConfig, k0: u64) -> Self {
        let mut schedule: Vec<(u64, FiredEvent)> = cfg
            .events
            .iter()
            .map(|e| {
                (
                    event_step(e.at, cfg.dt),
                    FiredEvent {
                        parameter: e.parameter,
                        scale: e.scale,
                    },
                )
            })
            .collect();
        schedule.sort_by_key(|(k, _)| *k);
        let mut noise_rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        noise_rng.set_stream(1);
        let mut dist_rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        dist_rng.set_stream(2);
        let v = cfg.v0;
        let mut p = Plant {
            schedule,
            next_event: 0,
            scales: Scales::default(),
            k: k0,
            v,
            v_meas: v,
            s_applied: 0.0,
            noise_rng,
            dist_rng,
            cfg,
        };
        p.v_meas = p.measure();
        p
    }

    /// The configuration in force.
    pub fn config(&self) -> &PlantConfig {
        &self.cfg
    }

    /// Current step index.
    pub fn k(&self) -> u64 {
        self.k
    }

    /// Current simulated time (s).
    pub fn t(&self) -> f64 {
        self.k as f64 * self.cfg.dt
    }

    /// True speed.
    pub fn v_true(&self) -> f64 {
        self.v
    }

    /// Measured speed of the current state.
    pub fn v_measured(&self) -> f64 {
        self.v_meas
    }

    /// The input applied over the last step (0 before the first).
    pub fn s_applied(&self) -> f64 {
        self.s_applied
    }

    /// Current parameter multipliers.
    pub fn scales(&self) -> Scales {
        self.scales
    }

    /// Advances one step under `s`, exactly as given (limits are the caller's
    /// business: see [`auvtwin_domain::Limits::clamp`]).
    pub fn step(&mut self, s: f64) -> StepReport {
        let mut events = Vec::new();
        while let Some(&(ke, ev)) = self.schedule.get(self.next_event) {
            if ke > self.k {
                break;
            }
            match ev.parameter {
                EventParameter::Drag => self.scales.drag = ev.scale,
                EventParameter::Thrust => self.scales.thrust = ev.scale,
                EventParameter::Mass => self.scales.mass = ev.scale,
            }
            events.push(ev);
            self.next_event += 1;
        }
        let xe = self.disturbance();
        self.v = rk4(&self.cfg.vehicle, &self.scales, self.v, s, xe, self.cfg.dt);
        self.k += 1;
        self.s_applied = s;
        self.v_meas = self.measure();
        StepReport {
            k: self.k,
            t: self.t(),
            v: self.v_meas,
            v_true: self.v,
            s,
            events,
        }
    }

    fn disturbance(&mut self) -> f64 {
        let d = &self.cfg.disturbance;
        let mut xe = d.constant;
        if d.amplitude != 0.0 {
            xe += d.amplitude * (std::f64::consts::TAU * self.t() / d.period).sin();
        }
        if d.std > 0.0 {
            let n: f64 = StandardNormal.sample(&mut self.dist_rng);
            xe += d.std * n;
        }
        xe
    }

    fn measure(&mut self) -> f64 {
        let sd = self.cfg.noise.speed_std;
        if sd > 0.0 {
            let n: f64 = StandardNormal.sample(&mut self.noise_rng);
            self.v + sd * n
        } else {
            self.v
        }
    }
}
