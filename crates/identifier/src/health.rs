//! The vehicle's physics fitted back from its stream: the twin's own model
//! `(m − X_v̇) v̇ = r_d X_|v|v |v| v + r_t (1 − t) T(s, v)` with the drag,
//! thrust and mass ratios `r` to the nominal plant, on a sliding window.
//!
//! The fit is linear in its parameters and exact in that form: over each
//! interval of `q` steps (about 0.1 s), `v_{k+q} − v_k` is the integral of
//! v̇, which the trapezoid rule over the measured speeds and the applied
//! propeller speeds gives from the nominal drag and thrust forces. Rows of
//! consecutive, non-overlapping intervals are fitted by ordinary least
//! squares with their covariance.
//!
//! From speed and propeller speed alone only drag and thrust *per effective
//! mass* are identifiable (scaling all forces and the mass alike gives the
//! same speeds). So the drag and thrust ratios are fitted with the mass
//! nominal, and the mass ratio with drag and thrust nominal; `explanation`
//! names the simplest reading the data allow: one ratio (`mass`, `thrust`
//! or `drag`, the others nominal) unless two explain the stream
//! significantly better (an F test at 1 %: `drag_thrust`).
//!
//! A stream outside the family (an unmodelled force, another thrust law)
//! leaves residuals that are correlated from one interval to the next; the
//! intervals are then widened by that correlation (an effective sample
//! size) and the message says so (`in_family: false`).

use std::collections::VecDeque;

use auvtwin_domain::Vehicle;
use auvtwin_wire::{HealthIntervals, HealthMsg, SCHEMA};

/// One interval of the stream.
#[derive(Debug, Clone, Copy)]
struct Row {
    /// v at its end minus v at its start.
    y: f64,
    /// ∫ nominal drag force / m' dt, ∫ nominal net thrust / m' dt.
    xd: f64,
    xt: f64,
    /// Step of its start.
    k0: u64,
    /// It follows the previous row without a gap.
    continues: bool,
}

/// The interval being filled.
#[derive(Debug, Clone, Copy)]
struct Open {
    v0: f64,
    k0: u64,
    xd: f64,
    xt: f64,
    steps: usize,
    continues: bool,
}

/// Rows before a fit is reported.
pub const MIN_ROWS: usize = 20;

/// Share of the thrust regressor's energy the drag regressor must leave
/// unexplained (1 − cos² of their angle over the window, see
/// [`HealthFit::excitation`]) for a fit. A cruise at one speed gives 4e-5
/// with a steady propeller and 0.006–0.01 under the MPC's corrections
/// through the ROS 2 bridge (which read drag x6, thrust x2); a 6 s
/// reference step in a 30 s window 0.044, a window of the ROS 2 mission
/// holding its step 0.26 or more.
pub const MIN_EXCITATION: f64 = 0.02;

/// The grey-box fit of one vehicle.
#[derive(Debug, Clone)]
pub struct HealthFit {
    nominal: Vehicle,
    window_s: f64,
    dt: Option<f64>,
    rows: VecDeque<Row>,
    open: Option<Open>,
}

impl HealthFit {
    pub fn new(nominal: Vehicle, window_s: f64) -> Self {
        HealthFit {
            nominal,
            window_s,
            dt: None,
            rows: VecDeque::new(),
            open: None,
        }
    }

    /// Steps per interval at sample time `dt`: about 0.1 s, at least one.
    fn stride(dt: f64) -> usize {
        ((0.1 / dt).round() as usize).max(1)
    }

    /// One sample `(v_prev, s, v)` ending at step `k` of sample time `dt`.
    pub fn observe(&mut self, k: u64, dt: f64, v_prev: f64, s: f64, v: f64, continues: bool) {
        if self.dt.is_some_and(|d| (d - dt).abs() > 1e-9 * d) {
            self.rows.clear();
            self.open = None;
        }
        self.dt = Some(dt);
        let veh = &self.nominal;
        let m = veh.effective_mass();
        let mut open = match self.open.take() {
            Some(o) if continues => o,
            _ => Open {
                v0: v_prev,
                k0: k.saturating_sub(1),
                xd: 0.0,
                xt: 0.0,
                steps: 0,
                continues: false,
            },
        };
        open.xd += 0.5 * dt * (veh.drag_force(v_prev) + veh.drag_force(v)) / m;
        open.xt += 0.5 * dt * (veh.net_thrust(s, v_prev) + veh.net_thrust(s, v)) / m;
        open.steps += 1;
        if open.steps >= Self::stride(dt) {
            if open.xd.is_finite() && open.xt.is_finite() && (v - open.v0).is_finite() {
                self.rows.push_back(Row {
                    y: v - open.v0,
                    xd: open.xd,
                    xt: open.xt,
                    k0: open.k0,
                    continues: open.continues,
                });
            }
            open = Open {
                v0: v,
                k0: k,
                xd: 0.0,
                xt: 0.0,
                steps: 0,
                continues: true,
            };
        }
        self.open = Some(open);
        let keep = (self.window_s / dt).round() as u64;
        while self.rows.front().is_some_and(|r| r.k0 + keep < k) {
            self.rows.pop_front();
            if let Some(f) = self.rows.front_mut() {
                f.continues = false;
            }
        }
    }

    /// Forget everything before step `change_k` (a change was detected there).
    pub fn restart_at(&mut self, change_k: u64) {
        while self.rows.front().is_some_and(|r| r.k0 < change_k) {
            self.rows.pop_front();
        }
        if let Some(f) = self.rows.front_mut() {
            f.continues = false;
        }
        if self.open.is_some_and(|o| o.k0 < change_k) {
            self.open = None;
        }
    }

    /// Samples in the window.
    pub fn samples(&self) -> u64 {
        let q = self.dt.map_or(1, Self::stride) as u64;
        self.rows.len() as u64 * q
    }

    /// 1 − cos² of the angle between the drag and thrust regressors over
    /// the window (None: no rows).
    pub fn excitation(&self) -> Option<f64> {
        let [sdd, sdt, stt, ..] = self.sums();
        let e = 1.0 - sdt * sdt / (sdd * stt);
        e.is_finite().then_some(e)
    }

    /// The window's sums of products: xd·xd, xd·xt, xt·xt, xd·y, xt·y, y·y.
    fn sums(&self) -> [f64; 6] {
        let mut s = [0.0; 6];
        for r in &self.rows {
            for (acc, p) in s.iter_mut().zip([
                r.xd * r.xd,
                r.xd * r.xt,
                r.xt * r.xt,
                r.xd * r.y,
                r.xt * r.y,
                r.y * r.y,
            ]) {
                *acc += p;
            }
        }
        s
    }

    /// The fit as a message, once the window holds [`MIN_ROWS`] rows (None
    /// before, or when the regressors carry no information).
    pub fn estimate(&self, vehicle: &str, k: u64, t: f64) -> Option<HealthMsg> {
        let n = self.rows.len();
        if n < MIN_ROWS {
            return None;
        }
        // Two ratios, mass nominal: y = r_d xd + r_t xt.
        let [sdd, sdt, stt, sdy, sty, syy] = self.sums();
        // Drag and thrust are told apart only by how differently their
        // forces vary over the window. At a cruise at one speed they balance
        // on every row, and what is left of their difference is the noise of
        // the measured speed that also makes y: the fit would then read that
        // noise as a confident wrong pair of ratios. Below MIN_EXCITATION
        // there is no estimate (the last one stands, with its time).
        let det = sdd * stt - sdt * sdt;
        if !(det.is_finite() && det >= MIN_EXCITATION * (sdd * stt).max(f64::MIN_POSITIVE)) {
            return None;
        }
        let rd = (stt * sdy - sdt * sty) / det;
        let rt = (sdd * sty - sdt * sdy) / det;
        let resid2: Vec<f64> = self
            .rows
            .iter()
            .map(|r| r.y - rd * r.xd - rt * r.xt)
            .collect();
        let rss2: f64 = resid2.iter().map(|e| e * e).sum();
        let s2 = rss2 / (n - 2) as f64;
        // Mass only: y = φ (xd + xt), r_m from φ = m' / m'_new.
        let sxx = sdd + 2.0 * sdt + stt;
        let phi = (sdy + sty) / sxx;
        let rss1 = (syy - phi * (sdy + sty)).max(0.0);
        let s1 = rss1 / (n - 1) as f64;
        // The correlation of consecutive residuals: white when the family
        // fits (slightly negative: neighbours share an endpoint's noise).
        let (mut num, mut pairs) = (0.0, 0usize);
        for (i, r) in self.rows.iter().enumerate().skip(1) {
            if r.continues {
                num += resid2[i] * resid2[i - 1];
                pairs += 1;
            }
        }
        let rho = if pairs > 0 && rss2 > 0.0 {
            (num / pairs as f64) / (rss2 / n as f64)
        } else {
            0.0
        };
        // Residuals within 0.1 % of the signal are no misfit, correlated or not.
        let negligible = rss2 <= 1e-6 * syy;
        let in_family = negligible || rho <= 3.0 / (pairs.max(1) as f64).sqrt();
        let inflate = if rho > 0.0 && !negligible {
            ((1.0 + rho) / (1.0 - rho).max(1e-3)).sqrt()
        } else {
            1.0
        };
        let z = t_quantile(n - 2) * inflate;
        let se_d = (s2 * stt / det).sqrt();
        let se_t = (s2 * sdd / det).sqrt();
        let se_phi = (s1 / sxx).sqrt();
        let veh = &self.nominal;
        let m = veh.effective_mass();
        // m'_new = m' / φ, and m'_new = r_m m − X_v̇.
        let mass_of = |phi: f64| {
            if phi > 0.0 {
                ((m / phi + veh.added_mass) / veh.mass).min(LARGE)
            } else {
                LARGE
            }
        };
        // The one-ratio readings: the mass alone (above), the thrust alone
        // (y − xd = r_t xt), the drag alone (y − xt = r_d xd); the best of
        // them stands unless two ratios explain the stream significantly
        // better (F test at 1 %), or the two agree to 1 % (a mass change).
        let rss_thrust = (syy - 2.0 * sdy + sdd - (sty - sdt).powi(2) / stt).max(0.0);
        let rss_drag = (syy - 2.0 * sty + stt - (sdy - sdt).powi(2) / sdd).max(0.0);
        let (one, rss_one) = [("mass", rss1), ("thrust", rss_thrust), ("drag", rss_drag)]
            .into_iter()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .expect("three readings");
        let f = ((rss_one - rss2) / s2.max(f64::MIN_POSITIVE)).max(0.0);
        let alike = (rd - rt).abs() <= 0.005 * (rd.abs() + rt.abs());
        let explanation = if alike {
            "mass"
        } else if f < F_CRIT_1PCT {
            one
        } else {
            "drag_thrust"
        };
        let mut note = String::new();
        if !in_family {
            note = format!(
                "residuals correlated ({rho:.2} between neighbours): the vehicle is outside \
                 the grey-box family (an unmodelled force or another thrust law); intervals \
                 widened {inflate:.1}x"
            );
        } else if explanation == "mass" && (phi - 1.0).abs() > z * se_phi {
            note = "drag and thrust changed alike: read as a mass change (speed alone cannot \
                    tell them apart)"
                .into();
        }
        let interval = |c: f64, se: f64| interval(c, z * se);
        let msg = HealthMsg {
            schema: SCHEMA,
            vehicle: vehicle.to_string(),
            k,
            t,
            drag_ratio: rd.clamp(-LARGE, LARGE),
            thrust_ratio: rt.clamp(-LARGE, LARGE),
            mass_ratio: mass_of(phi),
            ci95: HealthIntervals {
                drag: interval(rd, se_d),
                thrust: interval(rt, se_t),
                mass: [mass_of(phi + z * se_phi), mass_of(phi - z * se_phi)],
            },
            samples: self.samples(),
            explanation: explanation.into(),
            in_family,
            note,
        };
        let finite = [msg.drag_ratio, msg.thrust_ratio, msg.mass_ratio]
            .iter()
            .chain(msg.ci95.drag.iter())
            .chain(msg.ci95.thrust.iter())
            .chain(msg.ci95.mass.iter())
            .all(|x| x.is_finite());
        finite.then_some(msg)
    }
}

/// Where an interval has no end (a ratio not determined by the data).
const LARGE: f64 = 1e6;

/// `c ± w` within ±[`LARGE`], the centre bounded first: a ratio the data
/// does not determine (-2.4e7 on a fleet's failsafe start) gives
/// [-1e6, -1e6 + w], an interval, not [-1e6, -2.3e7].
fn interval(c: f64, w: f64) -> [f64; 2] {
    let (c, w) = (c.clamp(-LARGE, LARGE), w.min(LARGE));
    [(c - w).max(-LARGE), (c + w).min(LARGE)]
}
/// F(1, ∞) at 1 %.
const F_CRIT_1PCT: f64 = 6.63;

/// Student's t quantile at 97.5 % for `dof` degrees of freedom (Cornish–
/// Fisher expansion about the normal; within 1 % from 5 dof).
fn t_quantile(dof: usize) -> f64 {
    let z: f64 = 1.959_964;
    let n = dof.max(1) as f64;
    z + (z.powi(3) + z) / (4.0 * n)
        + (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / (96.0 * n * n)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper() -> Vehicle {
        Vehicle::PAPER
    }

    /// Euler-free truth: a fine RK4 of the scaled plant under a varied input.
    fn run(fit: &mut HealthFit, drag: f64, thrust: f64, mass: f64, steps: u64) {
        let veh = paper();
        let m_new = mass * veh.mass - veh.added_mass;
        let f = |v: f64, s: f64| (drag * veh.drag_force(v) + thrust * veh.net_thrust(s, v)) / m_new;
        let dt = 0.01;
        let mut v = 0.2;
        for k in 1..=steps {
            let s = 30.0 * ((k as f64) * 0.013).sin() + 10.0 * ((k as f64) * 0.071).sin();
            let (k1, k2) = (f(v, s), f(v + 0.5 * dt * f(v, s), s));
            let k3 = f(v + 0.5 * dt * k2, s);
            let k4 = f(v + dt * k3, s);
            let next = v + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
            fit.observe(k, dt, v, s, next, k > 1);
            v = next;
        }
    }

    #[test]
    fn the_ratios_of_a_changed_plant_come_back() {
        let mut fit = HealthFit::new(paper(), 30.0);
        run(&mut fit, 1.6, 0.7, 1.0, 2000);
        let h = fit.estimate("auv1", 2000, 20.0).unwrap();
        assert!((h.drag_ratio - 1.6).abs() < 0.01, "{h:?}");
        assert!((h.thrust_ratio - 0.7).abs() < 0.01, "{h:?}");
        assert_eq!(h.explanation, "drag_thrust");
        assert!(h.ci95.drag[0] <= h.drag_ratio && h.drag_ratio <= h.ci95.drag[1]);

        let mut fit = HealthFit::new(paper(), 30.0);
        run(&mut fit, 1.0, 1.0, 1.3, 2000);
        let h = fit.estimate("auv1", 2000, 20.0).unwrap();
        assert!((h.mass_ratio - 1.3).abs() < 0.01, "{h:?}");
        assert_eq!(h.explanation, "mass", "{h:?}");
    }

    /// A cruise at one speed, the propeller holding it with the MPC's
    /// small corrections and the speed measured with noise: drag and thrust
    /// balance on every row, so no ratio is reported (before the rule it
    /// read drag x6 and thrust x2 with narrow intervals through the ROS 2
    /// bridge); a reference step in the window brings the estimate back.
    #[test]
    fn a_cruise_at_one_speed_gives_no_estimate_and_a_step_brings_it_back() {
        let veh = paper();
        let m = veh.effective_mass();
        let v0 = 0.8;
        // The propeller speed whose thrust balances the drag at v0.
        let (mut lo, mut hi) = (0.0, 200.0);
        for _ in 0..80 {
            let mid = 0.5 * (lo + hi);
            if veh.net_thrust(mid, v0) + veh.drag_force(v0) > 0.0 {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        let s0 = 0.5 * (lo + hi);
        let mut noise = 1u64;
        let mut gauss = || {
            // A small deterministic noise: sum of four uniforms, centred.
            let mut u = 0.0;
            for _ in 0..4 {
                noise = noise
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                u += (noise >> 11) as f64 / (1u64 << 53) as f64;
            }
            (u - 2.0) * 0.002 * 3f64.sqrt()
        };
        let mut fit = HealthFit::new(veh, 30.0);
        let (dt, mut v, mut meas) = (0.01, v0, v0);
        let mut step = |fit: &mut HealthFit, k: u64, s: f64, v: &mut f64, meas: &mut f64| {
            let f = |v: f64| (veh.drag_force(v) + veh.net_thrust(s, v)) / m;
            *v += dt * f(*v + 0.5 * dt * f(*v));
            let next = *v + gauss();
            fit.observe(k, dt, *meas, s, next, k > 1);
            *meas = next;
        };
        for k in 1..=3000 {
            let s = s0 * (1.0 + 0.01 * ((k as f64) * 0.37).sin());
            step(&mut fit, k, s, &mut v, &mut meas);
        }
        assert!(fit.samples() >= 2000, "the window is full");
        assert!(
            fit.estimate("auv1", 3000, 30.0).is_none(),
            "a cruise gives no ratios: excitation {:?}",
            fit.excitation()
        );
        for k in 3001..=3600 {
            step(&mut fit, k, 1.4 * s0, &mut v, &mut meas);
        }
        let h = fit.estimate("auv1", 3600, 36.0);
        let h =
            h.unwrap_or_else(|| panic!("a step gives ratios: excitation {:?}", fit.excitation()));
        assert!(
            (h.drag_ratio - 1.0).abs() < 0.1 && (h.thrust_ratio - 1.0).abs() < 0.05,
            "{h:?}"
        );
    }

    #[test]
    fn an_interval_of_a_ratio_past_the_bound_is_still_an_interval() {
        let [lo, hi] = interval(-2.4e7, 1e5);
        assert_eq!(lo, -LARGE);
        assert!(lo <= hi && hi <= -LARGE + 1e5, "[{lo}, {hi}]");
        let [lo, hi] = interval(1.6, 0.1);
        assert!((lo - 1.5).abs() < 1e-12 && (hi - 1.7).abs() < 1e-12);
        assert_eq!(interval(3e6, 5e6), [0.0, LARGE]);
    }

    #[test]
    fn too_few_rows_give_no_estimate() {
        let mut fit = HealthFit::new(paper(), 30.0);
        run(&mut fit, 1.0, 1.0, 1.0, 100);
        assert!(fit.estimate("auv1", 100, 1.0).is_none());
    }
}
