//! Per-vehicle buffers of the wire's data, sent to rerun in columns on two
//! timelines: `sim_time`, the twin's clock, and `mission_time`, which is the
//! same clock made to keep increasing across twin restarts (a run that
//! starts its clock again is drawn after the one before, not over it). The
//! layout plots on `mission_time`.

use std::collections::BTreeMap;

use auvtwin_domain::Limits;
use auvtwin_wire::{CommandMode, DriftMsg, HealthMsg, ModelMsg, RpmMsg, StateMsg};

use crate::ranking::{Ranking, SharedRanking};
use crate::service::LogCounts;

/// Rows buffered before a column chunk is sent.
const FLUSH_ROWS: usize = 1000;

/// One scalar series: times and values.
#[derive(Debug, Default)]
struct Series {
    t: Vec<f64>,
    y: Vec<f64>,
}

impl Series {
    fn push(&mut self, t: f64, y: f64) {
        self.t.push(t);
        self.y.push(y);
    }
}

/// A rerun call that failed.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    #[error("logging to the recording")]
    Stream(#[from] rerun::RecordingStreamError),
    #[error("serialising a column for the recording")]
    Serialize(#[from] rerun::SerializationError),
    #[error("flushing the recording")]
    Flush(#[from] rerun::sink::SinkFlushError),
}

type Result<T, E = LogError> = std::result::Result<T, E>;

/// The timeline that keeps increasing across twin restarts.
pub const MISSION_TIME: &str = "mission_time";

/// Sends a series' buffered rows as one column chunk on `sim_time` and on
/// `mission_time` (`sim_time + offset`: the rows of one batch share a run).
fn send(
    rec: &rerun::RecordingStream,
    entity: String,
    series: &mut Series,
    offset: f64,
) -> Result<()> {
    if series.t.is_empty() {
        return Ok(());
    }
    let t = std::mem::take(&mut series.t);
    let y = std::mem::take(&mut series.y);
    let mission: Vec<f64> = t.iter().map(|t| t + offset).collect();
    let times = [
        rerun::TimeColumn::new_duration_secs("sim_time", t),
        rerun::TimeColumn::new_duration_secs(MISSION_TIME, mission),
    ];
    rec.send_columns(
        entity,
        times,
        rerun::Scalars::new(y).columns_of_unit_batches()?,
    )?;
    Ok(())
}

/// Entity path of a vehicle's item.
pub fn path(vehicle: &str, item: &str) -> String {
    format!("vehicles/{vehicle}/{item}")
}

/// Entity path of a fleet overview item (each vehicle a child of it).
pub fn fleet_path(item: &str) -> String {
    format!("fleet/{item}")
}

/// The overview colour of the `i`-th vehicle to appear: ten distinct
/// colours, then the same hues lighter, then darker.
fn colour(i: usize) -> rerun::Color {
    const PALETTE: [[u8; 3]; 10] = [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [127, 127, 127],
        [188, 189, 34],
        [23, 190, 207],
    ];
    let [r, g, b] = PALETTE[i % 10];
    let shade = |c: u8| -> u8 {
        match (i / 10) % 3 {
            0 => c,
            1 => c + (255 - c) / 2,
            _ => c / 2,
        }
    };
    rerun::Color::from_rgb(shade(r), shade(g), shade(b))
}

/// The series of one vehicle.
#[derive(Debug, Default)]
struct VehicleSeries {
    series: BTreeMap<&'static str, Series>,
    /// The vehicle's series in the fleet overview (`fleet/{item}/{vehicle}`).
    overview: BTreeMap<&'static str, Series>,
}

/// What a visualizer core is told: one vehicle's decoded messages.
#[derive(Debug, Clone)]
pub enum VisualizerInput {
    State(StateMsg),
    Command(RpmMsg),
    Model(Box<ModelMsg>),
    Drift(DriftMsg),
    Health(HealthMsg),
    Rejected(auvtwin_wire::Kind, auvtwin_wire::DecodeError),
}

/// One vehicle's plots: its messages, buffered per series and sent to the
/// recording in columns, in its own entity tree (`vehicles/{id}/…`) and
/// the fleet overview (`fleet/{item}/{id}`). A sans-IO core whose output
/// is the recording stream it logs to.
pub struct VehicleLog {
    rec: rerun::RecordingStream,
    vehicle: String,
    series: VehicleSeries,
    run_id: String,
    /// `mission_time − sim_time` for the current run, and the newest
    /// `mission_time` logged.
    offset: f64,
    mission_end: f64,
    dt: f64,
    limits: Option<Limits>,
    /// One-step prediction v̂_{k+1|k} from the command at k, waiting for state k+1.
    pending_prediction: Option<(u64, f64)>,
    model_version: u64,
    failsafe: bool,
    rows: usize,
    /// (k, v) of the newest state, for the tracking error when its command comes.
    last_state: Option<(u64, f64)>,
    counts: LogCounts,
    rejected: auvtwin_wire::Rejections,
    errors: u64,
    /// The drift alarm of the newest drift message.
    alarm: bool,
    /// The fleet's health ranking this log feeds (None: no ranking).
    ranking: Option<SharedRanking>,
}

impl std::fmt::Debug for VehicleLog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VehicleLog")
            .field("vehicle", &self.vehicle)
            .field("counts", &self.counts)
            .finish_non_exhaustive()
    }
}

impl VehicleLog {
    /// The plots of `vehicle`, the `index`-th to appear (its overview colour).
    pub fn new(rec: rerun::RecordingStream, vehicle: &str, index: usize) -> Result<Self> {
        let mut v = VehicleLog {
            rec,
            vehicle: vehicle.to_string(),
            series: VehicleSeries::default(),
            run_id: String::new(),
            offset: 0.0,
            mission_end: 0.0,
            dt: 0.0,
            limits: None,
            pending_prediction: None,
            model_version: 0,
            failsafe: false,
            rows: 0,
            last_state: None,
            counts: LogCounts {
                vehicles: 1,
                ..LogCounts::default()
            },
            rejected: auvtwin_wire::Rejections::default(),
            errors: 0,
            alarm: false,
            ranking: None,
        };
        v.log_styles(index)?;
        v.text(
            0.0,
            rerun::TextLogLevel::INFO,
            &format!("vehicle {vehicle} appeared"),
        )?;
        Ok(v)
    }

    /// The log feeds `ranking` (shared by every vehicle of the recording).
    pub fn with_ranking(mut self, ranking: SharedRanking) -> Self {
        self.ranking = Some(ranking);
        self
    }

    pub fn vehicle(&self) -> &str {
        &self.vehicle
    }

    /// Sends the fleet's ranking at vehicle time `t` when `due` says so.
    fn rank(&self, t: f64, due: impl FnOnce(&mut Ranking, f64) -> bool) -> Result<()> {
        let Some(shared) = &self.ranking else {
            return Ok(());
        };
        let now = t + self.offset;
        let mut r = crate::ranking::lock(shared);
        if due(&mut r, now) {
            self.rec.set_duration_secs("sim_time", t);
            self.rec.set_duration_secs(MISSION_TIME, now);
            r.log(&self.rec, now)?;
        }
        Ok(())
    }

    /// `mission_time − sim_time` of the vehicle's current run.
    pub fn mission_offset(&self) -> f64 {
        self.offset
    }

    pub fn counts(&self) -> &LogCounts {
        &self.counts
    }

    pub fn rejections(&self) -> &auvtwin_wire::Rejections {
        &self.rejected
    }

    /// Rerun calls that failed (each logged).
    pub fn errors(&self) -> u64 {
        self.errors
    }

    /// Names and colours of every series, once, static.
    fn log_styles(&self, index: usize) -> Result<()> {
        let v = self.vehicle.as_str();
        let styles: [(&str, &str, [u8; 3], f32); 17] = [
            ("drift/statistic", "CUSUM statistic", [214, 39, 40], 1.5),
            ("drift/threshold", "alarm threshold", [127, 127, 127], 1.0),
            ("health/drag_ratio", "drag ratio", [140, 86, 75], 1.5),
            ("health/thrust_ratio", "thrust ratio", [31, 119, 180], 1.5),
            ("health/mass_ratio", "mass ratio", [148, 103, 189], 1.0),
            ("speed/actual", "speed v (m/s)", [31, 119, 180], 2.0),
            ("speed/reference", "reference (m/s)", [255, 127, 14], 1.5),
            (
                "speed/predicted",
                "model one-step prediction (m/s)",
                [44, 160, 44],
                1.0,
            ),
            (
                "speed/horizon_end",
                "MPC prediction at k+Nh (m/s)",
                [148, 103, 189],
                1.0,
            ),
            ("command/s", "propeller s", [31, 119, 180], 1.5),
            ("command/s_min", "s_min", [214, 39, 40], 1.0),
            ("command/s_max", "s_max", [214, 39, 40], 1.0),
            ("rate/ds", "Δs per step", [31, 119, 180], 1.5),
            ("rate/ds_min", "Δs_min", [214, 39, 40], 1.0),
            ("rate/ds_max", "Δs_max", [214, 39, 40], 1.0),
            (
                "model/error",
                "one-step prediction error (m/s)",
                [214, 39, 40],
                1.0,
            ),
            ("mpc/solve_us", "solve time (µs)", [127, 127, 127], 1.0),
        ];
        for (item, name, rgb, width) in styles {
            self.rec.log_static(
                path(v, item),
                &rerun::SeriesLines::new()
                    .with_names([name])
                    .with_colors([rerun::Color::from_rgb(rgb[0], rgb[1], rgb[2])])
                    .with_widths([width]),
            )?;
        }
        self.rec.log_static(
            path(v, "model/version"),
            &rerun::SeriesPoints::new()
                .with_names(["model version"])
                .with_marker_sizes([3.0]),
        )?;
        self.rec.log_static(
            path(v, "speed/drift_alarm"),
            &rerun::SeriesPoints::new()
                .with_names(["drift alarm"])
                .with_colors([rerun::Color::from_rgb(214, 39, 40)])
                .with_marker_sizes([6.0]),
        )?;
        self.rec.log_static(
            format!("{}/{v}", fleet_path("drag_ratio")),
            &rerun::SeriesLines::new()
                .with_names([v])
                .with_colors([colour(index)])
                .with_widths([1.5]),
        )?;
        self.rec.log_static(
            format!("{}/{v}", fleet_path("tracking_error")),
            &rerun::SeriesLines::new()
                .with_names([v])
                .with_colors([colour(index)])
                .with_widths([1.0]),
        )?;
        self.rec.log_static(
            format!("{}/{v}", fleet_path("model_version")),
            &rerun::SeriesPoints::new()
                .with_names([v])
                .with_colors([colour(index)])
                .with_marker_sizes([3.0]),
        )?;
        Ok(())
    }

    fn text(&mut self, t: f64, level: &str, text: &str) -> Result<()> {
        self.rec.set_duration_secs("sim_time", t);
        self.rec.set_duration_secs(MISSION_TIME, t + self.offset);
        self.rec.log(
            path(&self.vehicle, "log"),
            &rerun::TextLog::new(text).with_level(level),
        )?;
        self.counts.texts += 1;
        Ok(())
    }

    /// Logs one input; a rerun call that fails is logged and counted.
    pub fn take(&mut self, input: VisualizerInput) {
        let result = match input {
            VisualizerInput::State(st) => self.state(&st),
            VisualizerInput::Command(c) => self.command(&c),
            VisualizerInput::Model(m) => self.model(&m),
            VisualizerInput::Drift(d) => self.drift(&d),
            VisualizerInput::Health(h) => self.health(&h),
            VisualizerInput::Rejected(kind, e) => {
                self.rejected.count(&self.vehicle, kind, &e);
                Ok(())
            }
        };
        if let Err(e) = result {
            self.errors += 1;
            tracing::warn!(vehicle = %self.vehicle, error = %auvtwin_wire::error_chain(&e), "rerun logging failed");
        }
    }

    /// A state from the twin.
    pub fn state(&mut self, st: &StateMsg) -> Result<()> {
        self.counts.states += 1;
        let restarted = !self.run_id.is_empty() && self.run_id != st.run_id;
        self.run_id = st.run_id.clone();
        self.dt = st.dt;
        if restarted {
            self.flush_series()?;
            self.pending_prediction = None;
            // A clock that starts again (or goes back) continues one step
            // after the last run on the mission timeline; one that goes on
            // (`--first-step`) keeps its offset.
            if st.t + self.offset <= self.mission_end {
                self.offset = self.mission_end + st.dt - st.t;
            }
            self.text(
                st.t,
                rerun::TextLogLevel::WARN,
                &format!("twin restarted: run {}", st.run_id),
            )?;
        }
        for e in &st.events {
            self.text(
                st.t,
                rerun::TextLogLevel::WARN,
                &format!("plant event: {} × {}", e.parameter, e.scale),
            )?;
        }
        if st.failsafe != self.failsafe {
            let (level, text) = if st.failsafe {
                (
                    rerun::TextLogLevel::WARN,
                    "failsafe: no command in time, ramping s to 0",
                )
            } else {
                (rerun::TextLogLevel::INFO, "commands resumed")
            };
            self.text(st.t, level, text)?;
        }
        self.failsafe = st.failsafe;
        if let Some(l) = st.limits {
            self.limits = Some(l);
        }
        self.last_state = Some((st.k, st.v));
        self.mission_end = self.mission_end.max(st.t + self.offset);
        let s = &mut self.series.series;
        s.entry("speed/actual").or_default().push(st.t, st.v);
        self.counts.speed_samples += 1;
        if let Some((k, p)) = self.pending_prediction.take() {
            if k == st.k {
                s.entry("speed/predicted").or_default().push(st.t, p);
                s.entry("model/error").or_default().push(st.t, st.v - p);
            }
        }
        if let Some(l) = self.limits {
            // Bounds as lines: one point per 100 steps is enough.
            if st.k.is_multiple_of(100) {
                s.entry("command/s_min").or_default().push(st.t, l.s_min);
                s.entry("command/s_max").or_default().push(st.t, l.s_max);
                s.entry("rate/ds_min").or_default().push(st.t, l.ds_min);
                s.entry("rate/ds_max").or_default().push(st.t, l.ds_max);
            }
        }
        self.row()
    }

    /// A command from the controller.
    pub fn command(&mut self, c: &RpmMsg) -> Result<()> {
        self.counts.commands += 1;
        if self.dt <= 0.0 {
            return Ok(()); // no clock yet for this vehicle
        }
        let t = c.k as f64 * self.dt;
        let s = &mut self.series.series;
        s.entry("command/s").or_default().push(t, c.s);
        s.entry("rate/ds").or_default().push(t, c.ds);
        s.entry("mpc/solve_us").or_default().push(t, c.solve_us);
        if let Some(r) = c.r {
            s.entry("speed/reference").or_default().push(t, r);
            if let Some((k, v)) = self.last_state {
                if k == c.k {
                    self.series
                        .overview
                        .entry("tracking_error")
                        .or_default()
                        .push(t, v - r);
                }
            }
        }
        let s = &mut self.series.series;
        if c.mode == CommandMode::Mpc {
            if let Some(&p) = c.predicted.first() {
                self.pending_prediction = Some((c.k + 1, p));
            }
            if let Some(&p) = c.predicted.last() {
                let nh = c.predicted.len() as f64;
                s.entry("speed/horizon_end")
                    .or_default()
                    .push(t + nh * self.dt, p);
            }
        }
        if c.model_version != self.model_version {
            self.model_version = c.model_version;
            s.entry("model/version")
                .or_default()
                .push(t, c.model_version as f64);
            self.series
                .overview
                .entry("model_version")
                .or_default()
                .push(t, c.model_version as f64);
        }
        self.row()
    }

    /// A model from the identifier.
    pub fn model(&mut self, m: &ModelMsg) -> Result<()> {
        self.counts.models += 1;
        let t = m
            .model
            .provenance
            .last_step
            .map_or(0.0, |k| k as f64 * m.model.dt);
        let err = m
            .model
            .provenance
            .validation_rel_rmse
            .map_or("-".to_string(), |e| format!("{e:.4}"));
        self.text(
            t,
            rerun::TextLogLevel::INFO,
            &format!(
                "model v{} published: N = {}, {} input map, {} samples, held-out rel. RMSE {err}",
                m.model.version,
                m.model.lifted_dim(),
                m.model.input_map,
                m.model.provenance.samples
            ),
        )
    }

    /// The identifier's change detector: its statistic and threshold, and
    /// each alarm marked on the speed plot and logged.
    pub fn drift(&mut self, d: &DriftMsg) -> Result<()> {
        self.counts.drifts += 1;
        let s = &mut self.series.series;
        s.entry("drift/statistic")
            .or_default()
            .push(d.t, d.statistic);
        s.entry("drift/threshold")
            .or_default()
            .push(d.t, d.threshold);
        if d.alarm && !self.alarm {
            let v = self.last_state.map_or(0.0, |(_, v)| v);
            s.entry("speed/drift_alarm").or_default().push(d.t, v);
            let change = d.change_k.map_or(String::new(), |c| {
                format!(" since step {c} ({:.2} s)", c as f64 * self.dt)
            });
            self.text(
                d.t,
                rerun::TextLogLevel::WARN,
                &format!(
                    "drift alarm: model v{} no longer fits the vehicle{change}",
                    d.model_version
                ),
            )?;
        }
        self.alarm = d.alarm;
        self.rank(d.t, |r, now| r.drift(d, now))?;
        self.row()
    }

    /// The health fit: the ratios to the nominal plant.
    pub fn health(&mut self, h: &HealthMsg) -> Result<()> {
        self.counts.healths += 1;
        let s = &mut self.series.series;
        s.entry("health/drag_ratio")
            .or_default()
            .push(h.t, h.drag_ratio);
        s.entry("health/thrust_ratio")
            .or_default()
            .push(h.t, h.thrust_ratio);
        s.entry("health/mass_ratio")
            .or_default()
            .push(h.t, h.mass_ratio);
        self.series
            .overview
            .entry("drag_ratio")
            .or_default()
            .push(h.t, h.drag_ratio);
        self.rank(h.t, |r, now| r.health(h, now))?;
        self.row()
    }

    /// One row more; a full buffer goes out as column chunks.
    fn row(&mut self) -> Result<()> {
        self.rows += 1;
        if self.rows >= FLUSH_ROWS {
            self.flush_series()?;
        }
        Ok(())
    }

    /// Sends the vehicle's buffered rows.
    pub fn flush_series(&mut self) -> Result<()> {
        let v = self.vehicle.clone();
        for (item, series) in self.series.series.iter_mut() {
            send(&self.rec, path(&v, item), series, self.offset)?;
        }
        for (item, series) in self.series.overview.iter_mut() {
            send(
                &self.rec,
                format!("{}/{v}", fleet_path(item)),
                series,
                self.offset,
            )?;
        }
        self.rows = 0;
        Ok(())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use auvtwin_wire::SCHEMA;

    /// A state of run `run` at step `k` (100 Hz).
    pub(crate) fn state(run: &str, k: u64) -> StateMsg {
        StateMsg {
            schema: SCHEMA,
            vehicle: "auv1".into(),
            run_id: run.into(),
            k,
            t: k as f64 * 0.01,
            dt: 0.01,
            v: 0.1,
            s: 1.0,
            events: vec![],
            failsafe: false,
            limits: None,
        }
    }

    #[test]
    fn a_restarted_clock_continues_after_the_last_run_on_the_mission_timeline() {
        let (rec, _storage) = rerun::RecordingStreamBuilder::new("test")
            .memory()
            .expect("an in-memory recording");
        let mut log = VehicleLog::new(rec.clone(), "a1", 0).unwrap();
        for k in 0..=100 {
            log.state(&state("first", k)).unwrap();
        }
        assert_eq!(log.mission_offset(), 0.0);
        // The twin starts again from t = 0: drawn one step after t = 1.
        for k in 0..=50 {
            log.state(&state("second", k)).unwrap();
        }
        let offset = log.mission_offset();
        assert!((offset - 1.01).abs() < 1e-12, "{offset}");
        // A twin restarted with --first-step goes on from its clock: the
        // offset stays.
        for k in 60..=70 {
            log.state(&state("third", k)).unwrap();
        }
        assert!((log.mission_offset() - 1.01).abs() < 1e-12);
        assert_eq!(log.counts().speed_samples, 101 + 51 + 11);
        // Another vehicle keeps its own.
        let mut other = VehicleLog::new(rec.clone(), "a2", 1).unwrap();
        other.state(&state("first", 0)).unwrap();
        assert_eq!(other.mission_offset(), 0.0);
        log.flush_series().unwrap();
        rec.flush_blocking().unwrap();
    }
}
