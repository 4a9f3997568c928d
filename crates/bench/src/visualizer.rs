//! `bench visualizer`: the lockstep demo's steps/s with and without the
//! visualizer saving an .rrd, interleaved runs.

use anyhow::Result;
use auvtwin_services::demo::{self, DemoSettings};
use serde::Serialize;

use crate::paper_mission;

/// Demo steps/s with and without the visualizer (saving an .rrd), runs
/// interleaved so that both see the same machine; medians and their ratio.
#[derive(Debug, Clone, Serialize)]
pub struct VisualizerCost {
    pub runs: usize,
    pub steps: u64,
    pub steps_per_s_without: f64,
    pub steps_per_s_with: f64,
    /// with / without (1 = no cost).
    pub ratio: f64,
    pub all_without: Vec<f64>,
    pub all_with: Vec<f64>,
}

pub fn visualizer_cost(runs: usize, duration_s: f64) -> Result<VisualizerCost> {
    let dir = std::env::temp_dir().join(format!("auvtwin-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let (mut with, mut without) = (Vec::new(), Vec::new());
    let mut steps = 0;
    for i in 0..runs {
        for visualize in [i % 2 == 0, i % 2 != 0] {
            let mut mission = paper_mission();
            mission.duration_s = duration_s;
            let mut settings = DemoSettings {
                mission,
                clock: auvtwin_twin::Clock::Lockstep,
                sinks: Default::default(),
                mcap: None,
                scenario: None,
                progress: None,
                stop: None,
            };
            let rrd = dir.join("bench.rrd");
            let _ = std::fs::remove_file(&rrd);
            if visualize {
                settings.sinks.save = Some(rrd);
            }
            let run = demo::offline(&settings)?;
            steps = run.twin.steps_per_vehicle;
            let sps = run.report.steps_per_s;
            if visualize {
                with.push(sps)
            } else {
                without.push(sps)
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (mw, mo) = (median(&mut with), median(&mut without));
    Ok(VisualizerCost {
        runs,
        steps,
        steps_per_s_without: mo,
        steps_per_s_with: mw,
        ratio: mw / mo,
        all_without: without,
        all_with: with,
    })
}

impl std::fmt::Display for VisualizerCost {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "demo {} steps, median of {} interleaved runs: {:.0} steps/s without the visualizer, {:.0} with (ratio {:.3})",
            self.steps, self.runs, self.steps_per_s_without, self.steps_per_s_with, self.ratio
        )
    }
}
