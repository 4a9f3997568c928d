//! Two series at their own rates and instants onto one uniform grid.
//!
//! The grid starts at the speed topic's first sample and steps by `dt`. At
//! each grid time `t_k` the speed is interpolated linearly between the
//! samples around it; the input is the zero-order hold of its messages
//! (each command in force until the next), averaged over the step
//! `[t_k, t_k + dt)` — the input that step really had, whatever the phase
//! between the two topics. A grid time is usable only where neither topic
//! has a gap longer than [`GAP_PERIODS`]·dt (1.5) around it — the rule of
//! `fit --csv` and of the identifier's pairing: a lost sample is a gap, never
//! interpolated across; runs of usable grid times are the episodes.

use auvtwin_koopman::{Episode, InputMap, GAP_PERIODS};

use crate::bag::Series;

/// The episodes of two series on a uniform grid.
#[derive(Debug, Clone)]
pub struct Resampled {
    pub episodes: Vec<Episode>,
    pub dt: f64,
    /// Splits: places where a gap of either topic ended an episode.
    pub gaps: usize,
}

/// The period of a series of times: the median of the positive periods,
/// refined by least squares. Each time gets its period index (the previous
/// index plus its gap in whole median periods: a gap of three periods counts
/// three, a duplicate none), and the period is the slope of the times
/// against those indices. Stamp jitter of σ then costs σ·√(12/n³) per
/// period, where the mean of the periods would cost σ·√2/n; a clock that
/// runs fast shows as such.
pub fn median_period(t: &[f64]) -> Option<f64> {
    let mut d: Vec<f64> = t
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|d| *d > 0.0 && d.is_finite())
        .collect();
    if d.is_empty() {
        return None;
    }
    d.sort_by(f64::total_cmp);
    let median = d[d.len() / 2];
    let mut k = 0.0;
    let mut idx = Vec::with_capacity(t.len());
    idx.push(0.0);
    for w in t.windows(2) {
        k += ((w[1] - w[0]) / median).round().max(0.0);
        idx.push(k);
    }
    let n = t.len() as f64;
    let (mk, mt) = (idx.iter().sum::<f64>() / n, t.iter().sum::<f64>() / n);
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (k, t) in idx.iter().zip(t) {
        sxy += (k - mk) * (t - mt);
        sxx += (k - mk) * (k - mk);
    }
    match sxx > 0.0 {
        true => Some(sxy / sxx),
        false => Some(median),
    }
}

/// Resamples `speed` and `input` (times sorted, as [`crate::read_series`]
/// returns them) onto a grid of step `dt`; the input is multiplied by
/// `input_scale`. Episodes are named `{name}#{n}`.
///
/// The input of a step is what the model will see of it: the mean of
/// `map(s)` over the step, given back in units of s (`map⁻¹` of it), so
/// that the fit's `map(s)` is that mean. Under `signed-square` a command
/// that changes from 100 to 150 halfway through a step is 127.5 (|s|s
/// averaged), not 125 (s averaged, 4 % short in thrust).
pub fn resample(
    speed: &Series,
    input: &Series,
    dt: f64,
    input_scale: f64,
    map: InputMap,
    name: &str,
) -> Resampled {
    let gap = GAP_PERIODS * dt;
    let (st, sx) = (&speed.t, &speed.x);
    let (ut, ux) = (&input.t, &input.x);
    let mut episodes = Vec::new();
    let mut cur = Episode::default();
    let mut close = |cur: &mut Episode| {
        if cur.t.len() >= 2 {
            cur.id = format!("{name}#{}", episodes.len() + 1);
            episodes.push(std::mem::take(cur));
        } else {
            *cur = Episode::default();
        }
    };
    if st.is_empty() || ut.is_empty() || !(dt.is_finite() && dt > 0.0) {
        return Resampled {
            episodes,
            dt,
            gaps: 0,
        };
    }
    let t0 = st[0];
    let end = st[st.len() - 1];
    let (mut i, mut j) = (0usize, 0usize);
    let mut k = 0u64;
    loop {
        let tg = t0 + k as f64 * dt;
        k += 1;
        if tg > end + 1e-9 * dt {
            break;
        }
        while i + 1 < st.len() && st[i + 1] <= tg {
            i += 1;
        }
        while j + 1 < ut.len() && ut[j + 1] <= tg {
            j += 1;
        }
        let v = if st[i] == tg {
            Some(sx[i])
        } else if i + 1 < st.len() && st[i] < tg && st[i + 1] - st[i] <= gap {
            let w = (tg - st[i]) / (st[i + 1] - st[i]);
            Some(sx[i] + w * (sx[i + 1] - sx[i]))
        } else {
            None
        };
        let input_ok = ut[j] <= tg
            && if j + 1 < ut.len() {
                ut[j + 1] - ut[j] <= gap
            } else {
                tg - ut[j] <= gap
            };
        match v {
            Some(v) if input_ok => {
                cur.t.push(tg);
                cur.v.push(v);
                let mean = step_mean(ut, ux, j, tg, tg + dt, |x| map.apply(input_scale * x));
                cur.s.push(map.invert(mean));
            }
            _ => close(&mut cur),
        }
    }
    close(&mut cur);
    let gaps = episodes.len().saturating_sub(1);
    Resampled { episodes, dt, gaps }
}

/// The mean over `[a, b)` of `f` of the zero-order hold of `(t, x)`, where
/// `t[j]` is the last time at or before `a`.
fn step_mean(t: &[f64], x: &[f64], j: usize, a: f64, b: f64, f: impl Fn(f64) -> f64) -> f64 {
    let mut acc = 0.0;
    let mut from = a;
    let first = f(x[j]);
    let (mut value, mut same) = (first, true);
    let mut n = j + 1;
    while n < t.len() && t[n] < b {
        acc += value * (t[n] - from);
        from = t[n];
        value = f(x[n]);
        same &= value == first;
        n += 1;
    }
    if same {
        // One value over the whole step: itself, not Σ value·Δt / (b − a).
        return first;
    }
    acc += value * (b - from);
    acc / (b - a)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn series(t: Vec<f64>, x: Vec<f64>) -> Series {
        Series {
            t,
            x,
            ..Series::default()
        }
    }

    #[test]
    fn interpolates_the_speed_and_holds_the_input() {
        // Speed at 10 Hz, 5 ms late; input at 20 Hz, changing at 0.3 s.
        let st: Vec<f64> = (0..10).map(|k| 0.005 + 0.1 * k as f64).collect();
        let sx: Vec<f64> = st.iter().map(|t| 2.0 * t).collect();
        let ut: Vec<f64> = (0..20).map(|k| 0.05 * k as f64).collect();
        let ux: Vec<f64> = ut
            .iter()
            .map(|&t| if t < 0.3 { 1.0 } else { 3.0 })
            .collect();
        let r = resample(
            &series(st, sx),
            &series(ut, ux),
            0.1,
            10.0,
            InputMap::Identity,
            "b",
        );
        assert_eq!(r.episodes.len(), 1);
        let e = &r.episodes[0];
        assert_eq!(e.t.len(), 10);
        for (t, v) in e.t.iter().zip(&e.v) {
            assert!((v - 2.0 * t).abs() < 1e-12);
        }
        assert_eq!(e.s[0], 10.0);
        // [0.205, 0.305): 0.095 s of 1 and 0.005 s of 3, times 10.
        assert!((e.s[2] - 11.0).abs() < 1e-9, "{}", e.s[2]);
        assert_eq!(e.s[4], 30.0);
        assert_eq!(e.id, "b#1");
    }

    #[test]
    fn gaps_of_either_topic_split_episodes() {
        let mut st: Vec<f64> = (0..50).map(|k| 0.1 * k as f64).collect();
        st.retain(|t| !(2.0..2.45).contains(t)); // a 0.5 s gap in the speed
        let sx = vec![1.0; st.len()];
        let mut ut: Vec<f64> = (0..100).map(|k| 0.05 * k as f64).collect();
        ut.retain(|t| !(3.5..3.9).contains(t)); // a 0.45 s gap in the input
        let ux = vec![0.5; ut.len()];
        let r = resample(
            &series(st, sx),
            &series(ut, ux),
            0.1,
            1.0,
            InputMap::Identity,
            "b",
        );
        assert_eq!(
            r.episodes.len(),
            3,
            "{:?}",
            r.episodes.iter().map(|e| e.t.len()).collect::<Vec<_>>()
        );
        assert_eq!(r.gaps, 2);
        for e in &r.episodes {
            assert!(e.t.windows(2).all(|w| (w[1] - w[0] - 0.1).abs() < 1e-9));
        }
        // No grid time inside a gap.
        assert!(r
            .episodes
            .iter()
            .flat_map(|e| &e.t)
            .all(|t| !(1.95..2.45).contains(t) && !(3.45..3.9).contains(t)));
    }

    #[test]
    fn one_lost_speed_message_is_a_gap_as_in_a_csv_log() {
        // 10 Hz, the message of 2.0 s lost: 0.2 s between two speeds. It
        // was interpolated across (gaps up to 3·dt were bridged); a CSV log
        // with the same row missing splits there, and so does a bag.
        let mut st: Vec<f64> = (0..40).map(|k| 0.1 * k as f64).collect();
        st.remove(20);
        let sx: Vec<f64> = st.iter().map(|t| t * t).collect();
        let ut: Vec<f64> = (0..40).map(|k| 0.1 * k as f64).collect();
        let r = resample(
            &series(st, sx),
            &series(ut, vec![1.0; 40]),
            0.1,
            1.0,
            InputMap::Identity,
            "b",
        );
        assert_eq!(r.gaps, 1);
        assert_eq!(r.episodes.len(), 2);
        assert!(r
            .episodes
            .iter()
            .flat_map(|e| &e.t)
            .all(|t| (t - 2.0).abs() > 1e-6));
    }

    #[test]
    fn the_grid_starts_where_both_topics_have_begun() {
        let st: Vec<f64> = (0..30).map(|k| 0.1 * k as f64).collect();
        let ut: Vec<f64> = (10..60).map(|k| 0.05 * k as f64).collect();
        let r = resample(
            &series(st.clone(), vec![0.0; 30]),
            &series(ut, vec![1.0; 50]),
            0.1,
            1.0,
            InputMap::Identity,
            "b",
        );
        assert_eq!(r.episodes.len(), 1);
        assert!((r.episodes[0].t[0] - 0.5).abs() < 1e-9);
        assert!((median_period(&st).unwrap() - 0.1).abs() < 1e-12);
        assert_eq!(median_period(&[1.0]), None);
    }

    #[test]
    fn under_signed_square_a_step_carries_the_mean_thrust_not_the_mean_command() {
        // Speed at 10 Hz; the command 100 until 0.15 s, then 150: the step
        // [0.1, 0.2) has each for half of it.
        let st: Vec<f64> = (0..5).map(|k| 0.1 * k as f64).collect();
        let ut = vec![0.0, 0.15];
        let ux = vec![100.0, 150.0];
        let run = |map| {
            let r = resample(
                &series(st.clone(), vec![0.0; 5]),
                &series(ut.clone(), ux.clone()),
                0.1,
                1.0,
                map,
                "b",
            );
            r.episodes[0].s[1]
        };
        let s = run(InputMap::SignedSquare);
        let thrust = InputMap::SignedSquare.apply(s);
        assert!(
            (thrust - (100.0f64 * 100.0 + 150.0 * 150.0) / 2.0).abs() < 1e-9,
            "{s}"
        );
        assert!((s - 127.475_487_839_8).abs() < 1e-6, "{s}");
        assert!((run(InputMap::Identity) - 125.0).abs() < 1e-12);
    }

    #[test]
    fn the_period_of_jittered_stamps_on_a_fast_clock_is_its_true_period() {
        // A seeded xorshift: uniform jitter in ±2.6 ms (σ 1.5 ms).
        let mut x = 0x9e37_79b9_7f4a_7c15_u64;
        let mut jitter = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64 * 5.2e-3 - 2.6e-3
        };
        let period = 0.1 * (1.0 + 63e-6);
        // 1.5 ms of jitter, a gap of three periods, a duplicate.
        let mut t: Vec<f64> = (0..600)
            .filter(|k| !(200..203).contains(k))
            .map(|k| k as f64 * period + jitter())
            .collect();
        t.insert(100, t[100]);
        let p = median_period(&t).unwrap();
        assert!((p / period - 1.0).abs() < 1e-5, "{p}");
    }
}
