//! `bench bag`: `fit --bag` on a synthetic ROS 2 bag of the lrauv plant.

use anyhow::{bail, Result};
use auvtwin_sim::identify::{self, FitOptions, NoProgress};
use auvtwin_twin::{PlantConfig, Preset};
use serde::Serialize;

/// Figures of `bench bag`: `fit --mcap` on a synthetic bag.
#[derive(Debug, Clone, Serialize)]
pub struct BagFigures {
    pub hours: f64,
    pub messages: u64,
    pub bytes: u64,
    /// Reading and decoding the two topics (CDR, field paths, stamps).
    pub read_ms: f64,
    /// Resampling onto the grid and splitting into episodes.
    pub resample_ms: f64,
    /// The whole of `fit --mcap`: read, resample, fit, validate on the
    /// held-out episodes and on the built-in tests.
    pub fit_total_ms: f64,
    pub samples: u64,
    pub holdout_rel_rmse: Option<f64>,
}

impl std::fmt::Display for BagFigures {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "bag: {:.1} h of lrauv at 10 Hz, {} messages, {:.1} MB (zstd)",
            self.hours,
            self.messages,
            self.bytes as f64 / 1e6
        )?;
        writeln!(
            f,
            "  read {:.0} ms, resample {:.0} ms; fit --mcap in all {:.0} ms ({} samples, held-out rel. RMSE {})",
            self.read_ms,
            self.resample_ms,
            self.fit_total_ms,
            self.samples,
            self.holdout_rel_rmse
                .map_or("-".to_string(), |e| format!("{e:.4}"))
        )
    }
}

/// Writes `hours` of the lrauv plant (random inputs, runs of 10 s, 0.4 s
/// apart so that each is its own episode) as a ROS 2 bag and times
/// `fit --mcap` on it.
pub fn bag(hours: f64) -> Result<BagFigures> {
    use auvtwin_bag::{read_series, resample, BagOptions, TopicField};
    if !(hours.is_finite() && hours > 0.0 && hours <= 100.0) {
        bail!("bench bag --hours must be in (0, 100], got {hours}");
    }
    let plant = PlantConfig::preset(Preset::Lrauv);
    let runs = ((hours * 360.0).round() as usize).max(1);
    let mut episodes = Vec::with_capacity(runs);
    auvtwin_twin::random_episodes(
        &plant,
        &auvtwin_twin::RandomDesign {
            trajectories: runs,
            steps: 100,
            s_amp: 10.0,
            v0_amp: 0.5,
            seed: 5,
        },
        |mut e| {
            let t0 = episodes.len() as f64 * 10.4;
            e.t.iter_mut().for_each(|t| *t += t0);
            episodes.push(e);
        },
    );
    let path = std::env::temp_dir().join(format!("auvtwin-bench-bag-{}.mcap", std::process::id()));
    let messages = auvtwin_bag::synthetic::write_bag(&path, &episodes, 1_700_000_000.0)?;
    let bytes = std::fs::metadata(&path)?.len();
    let speed: TopicField = "/odom:twist.twist.linear.x".parse()?;
    let input: TopicField = "/cmd:data".parse()?;
    let t0 = std::time::Instant::now();
    let series = read_series(
        &path,
        &[speed.clone(), input.clone()],
        &BagOptions::default(),
    )?;
    let read_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t0 = std::time::Instant::now();
    let r = resample(
        &series[0],
        &series[1],
        plant.dt,
        1.0,
        auvtwin_koopman::InputMap::Identity,
        "bench",
    );
    let resample_ms = t0.elapsed().as_secs_f64() * 1e3;
    std::hint::black_box(&r);
    let mut opts = FitOptions::paper(plant);
    opts.bag = Some(identify::BagSource {
        path: path.clone(),
        speed,
        input,
        dt: None,
        input_scale: 1.0,
        read: BagOptions::default(),
    });
    let t0 = std::time::Instant::now();
    let fitted = identify::fit(&opts, &mut NoProgress);
    let fit_total_ms = t0.elapsed().as_secs_f64() * 1e3;
    let _ = std::fs::remove_file(&path);
    let fitted = fitted?;
    Ok(BagFigures {
        hours,
        messages,
        bytes,
        read_ms,
        resample_ms,
        fit_total_ms,
        samples: fitted.report.samples,
        holdout_rel_rmse: fitted.report.holdout_rel_rmse,
    })
}
