//! The fleet ranked by health: every vehicle's newest drag ratio, highest
//! first (a fouled hull on top), with its interval, its thrust ratio, how
//! the fit reads the change and whether its drift alarm is on, as one
//! markdown table (`fleet/health_ranking`) sent again at most once a second
//! of mission time and at once when an alarm comes or goes.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, MutexGuard};

use auvtwin_wire::{DriftMsg, HealthMsg};

use crate::logger::fleet_path;

/// Rows shown at most; the rest are counted under the table.
pub const MAX_ROWS: usize = 100;

/// Mission seconds between two tables while nothing is alarmed anew.
const PERIOD_S: f64 = 1.0;

/// Mission seconds behind the last table at which a clock starts it anew.
const BEHIND_S: f64 = 10.0;

/// One vehicle's line.
#[derive(Debug, Clone, Default)]
struct Line {
    health: Option<HealthMsg>,
    alarm: bool,
}

/// The ranking of every vehicle a visualizer logs, shared by their logs.
#[derive(Debug, Default)]
pub struct Ranking {
    lines: BTreeMap<String, Line>,
    /// Mission time of the newest table sent.
    sent_at: Option<f64>,
}

/// A ranking shared by the logs of one recording.
pub type SharedRanking = Arc<Mutex<Ranking>>;

/// The ranking behind `shared` (one a panicking thread held is still read).
pub fn lock(shared: &SharedRanking) -> MutexGuard<'_, Ranking> {
    shared.lock().unwrap_or_else(|p| p.into_inner())
}

impl Ranking {
    /// A vehicle's newest health fit; true when a table is due at mission
    /// time `now`.
    pub fn health(&mut self, h: &HealthMsg, now: f64) -> bool {
        self.lines.entry(h.vehicle.clone()).or_default().health = Some(h.clone());
        self.due(now, false)
    }

    /// A vehicle's drift state; true when a table is due (an alarm that
    /// came or went is shown at once).
    pub fn drift(&mut self, d: &DriftMsg, now: f64) -> bool {
        let line = self.lines.entry(d.vehicle.clone()).or_default();
        let changed = line.alarm != d.alarm;
        line.alarm = d.alarm;
        self.due(now, changed)
    }

    /// Due once the newest mission time is a period past the last table.
    /// Vehicles on clocks of their own (bridged ROS 2 vehicles) are a little
    /// apart: one behind the others does not send it again; a clock far
    /// behind (a new recording's mission) does.
    fn due(&mut self, now: f64, at_once: bool) -> bool {
        let due = at_once
            || self
                .sent_at
                .is_none_or(|t0| now - t0 >= PERIOD_S || now < t0 - BEHIND_S);
        if due {
            self.sent_at = Some(now);
        }
        due
    }

    /// The vehicles, highest drag ratio first; vehicles with no fit yet
    /// last, by name.
    pub fn order(&self) -> Vec<&str> {
        let mut v: Vec<(&str, &Line)> = self.lines.iter().map(|(k, l)| (k.as_str(), l)).collect();
        v.sort_by(|(an, a), (bn, b)| match (&a.health, &b.health) {
            (Some(x), Some(y)) => y.drag_ratio.total_cmp(&x.drag_ratio).then(an.cmp(bn)),
            (Some(_), None) => std::cmp::Ordering::Less,
            (None, Some(_)) => std::cmp::Ordering::Greater,
            (None, None) => an.cmp(bn),
        });
        v.into_iter().map(|(k, _)| k).collect()
    }

    /// The table, in markdown.
    pub fn markdown(&self, now: f64) -> String {
        let order = self.order();
        let fitted = self.lines.values().filter(|l| l.health.is_some()).count();
        let alarms = self.lines.values().filter(|l| l.alarm).count();
        let mut out = format!(
            "**Fleet health at {now:.1} s**: {} vehicles, {fitted} fitted, {alarms} drift alarms on; \
             highest drag ratio first (ratios to the nominal plant, 95 % intervals)\n\n\
             | rank | vehicle | drag | 95 % | thrust | 95 % | mass | read as | drift |\n\
             |---:|---|---:|---|---:|---|---:|---|---|\n",
            self.lines.len()
        );
        for (i, name) in order.iter().take(MAX_ROWS).enumerate() {
            let line = &self.lines[*name];
            let drift = if line.alarm { "**alarm**" } else { "" };
            match &line.health {
                Some(h) => {
                    let iv = |x: [f64; 2]| format!("[{:.3}, {:.3}]", x[0], x[1]);
                    let read = if h.in_family {
                        h.explanation.replace('_', " + ")
                    } else {
                        format!("{} (outside the family)", h.explanation.replace('_', " + "))
                    };
                    out.push_str(&format!(
                        "| {} | {name} | {:.3} | {} | {:.3} | {} | {:.3} | {read} | {drift} |\n",
                        i + 1,
                        h.drag_ratio,
                        iv(h.ci95.drag),
                        h.thrust_ratio,
                        iv(h.ci95.thrust),
                        h.mass_ratio,
                    ));
                }
                None => out.push_str(&format!(
                    "| {} | {name} | - | | - | | - | no fit yet | {drift} |\n",
                    i + 1
                )),
            }
        }
        if order.len() > MAX_ROWS {
            out.push_str(&format!("\n… and {} more\n", order.len() - MAX_ROWS));
        }
        out
    }

    /// Logs the table at the time the caller set on `rec`.
    pub fn log(&self, rec: &rerun::RecordingStream, now: f64) -> rerun::RecordingStreamResult<()> {
        rec.log(
            fleet_path("health_ranking"),
            &rerun::TextDocument::from_markdown(self.markdown(now)),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use auvtwin_wire::{HealthIntervals, SCHEMA};

    fn health(v: &str, t: f64, drag: f64) -> HealthMsg {
        HealthMsg {
            schema: SCHEMA,
            vehicle: v.into(),
            k: (t * 100.0) as u64,
            t,
            drag_ratio: drag,
            thrust_ratio: 1.0,
            mass_ratio: 1.0,
            ci95: HealthIntervals {
                drag: [drag - 0.01, drag + 0.01],
                thrust: [0.99, 1.01],
                mass: [0.99, 1.01],
            },
            samples: 3000,
            explanation: "drag".into(),
            in_family: true,
            note: String::new(),
        }
    }

    fn drift(v: &str, t: f64, alarm: bool) -> DriftMsg {
        DriftMsg {
            schema: SCHEMA,
            vehicle: v.into(),
            k: (t * 100.0) as u64,
            t,
            statistic: if alarm { 30.0 } else { 0.0 },
            threshold: 20.0,
            alarm,
            change_k: alarm.then_some(3000),
            model_version: 2,
            scale: "held_out".into(),
        }
    }

    #[test]
    fn vehicles_rank_by_drag_ratio_with_unfitted_ones_last_and_alarms_marked() {
        let mut r = Ranking::default();
        assert!(r.health(&health("a1", 10.0, 1.02), 10.0), "the first table");
        assert!(
            !r.health(&health("a2", 10.2, 1.61), 10.2),
            "within the second"
        );
        assert!(!r.drift(&drift("a3", 10.3, false), 10.3));
        assert!(r.drift(&drift("a2", 10.4, true), 10.4), "an alarm at once");
        assert!(!r.health(&health("a4", 10.5, 0.97), 10.5));
        assert!(r.health(&health("a1", 11.4, 1.01), 11.4), "a second later");
        assert_eq!(r.order(), ["a2", "a1", "a4", "a3"]);
        let md = r.markdown(11.4);
        let rows: Vec<&str> = md.lines().filter(|l| l.starts_with("| ")).collect();
        assert_eq!(rows.len(), 5, "{md}");
        assert!(
            rows[1].starts_with("| 1 | a2 | 1.610 | [1.600, 1.620] |"),
            "{md}"
        );
        assert!(rows[1].ends_with("| drag | **alarm** |"), "{md}");
        assert!(rows[2].starts_with("| 2 | a1 | 1.010 |"), "{md}");
        assert!(
            rows[4].contains("| a3 | - |") && rows[4].contains("no fit yet"),
            "{md}"
        );
        assert!(
            md.contains("4 vehicles, 3 fitted, 1 drift alarms on"),
            "{md}"
        );
        // A vehicle a little behind the others does not send it again; a
        // clock far behind does.
        assert!(!r.health(&health("a4", 11.0, 0.97), 11.0));
        assert!(r.health(&health("a1", 0.5, 1.0), 0.5));
    }

    #[test]
    fn a_big_fleet_shows_its_top_rows_and_counts_the_rest() {
        let mut r = Ranking::default();
        for i in 0..(MAX_ROWS + 7) {
            r.health(
                &health(&format!("v{i:03}"), 1.0, 1.0 + i as f64 * 1e-3),
                1.0,
            );
        }
        let md = r.markdown(1.0);
        assert_eq!(
            md.lines().filter(|l| l.starts_with("| ")).count(),
            MAX_ROWS + 1
        );
        assert!(md.contains("| 1 | v106 |"), "the highest drag first");
        assert!(md.ends_with("… and 7 more\n"), "{md}");
    }
}
