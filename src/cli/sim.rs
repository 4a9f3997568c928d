//! `auvtwin sim`: the closed loop offline, the true plant driven by the MPC.

use std::path::PathBuf;

use anyhow::{Context, Result};
use auvtwin_domain::Reference;
use auvtwin_sim::closed_loop::{self, LoopOptions};
use auvtwin_sim::identify::{self, FitOptions, NoProgress};
use clap::Args;

use super::args::{EdmdArgs, MpcArgs, PlantArgs};

#[derive(Args, Debug)]
pub struct SimArgs {
    #[command(flatten)]
    pub plant: PlantArgs,
    /// Use this model file instead of fitting one (what `fit --model-out`
    /// writes, an identifier's history file, a model payload or a bare model).
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// Without --model: the model fitted as `fit` does with these flags.
    #[command(flatten)]
    pub edmd: EdmdArgs,
    #[command(flatten)]
    pub mpc: MpcArgs,
    /// Reference: a TOML/JSON file ({points = [[t, v], ...], period}) or
    /// inline t:v,t:v (default: the plant's, run once: the paper's
    /// 0:0.5,2:1.0,4:0.2,6:-0.4; the LRAUV's 20 s segments).
    #[arg(long)]
    pub reference: Option<String>,
    /// Simulated duration in seconds (default: once through the reference).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Write the closed-loop log as CSV (k,t,v,r,s,ds,solve_us).
    #[arg(long, value_name = "FILE")]
    pub log_out: Option<PathBuf>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// The time to run a reference through once: a period, or the last
/// setpoint's time plus the last segment's length (2 s without one).
fn once_through(r: &Reference) -> f64 {
    if let Some(p) = r.period {
        return p;
    }
    match r.points.as_slice() {
        [.., (a, _), (b, _)] => b + (b - a),
        [(t, _)] => t + 2.0,
        [] => 2.0,
    }
}

pub fn run(a: SimArgs) -> Result<()> {
    let plant = a.plant.resolve(None)?;
    let mut reference = super::args::reference(a.reference.as_deref(), None, &plant)?;
    if a.reference.is_none() {
        // The paper's run: the schedule once, not repeating.
        reference.period = None;
    }
    let mut fit = FitOptions::paper(plant.clone());
    a.edmd.apply_fit(&mut fit);
    let model = match &a.model {
        Some(p) => super::load_model(p)?,
        None => identify::fit(&fit, &mut NoProgress)?.model,
    };
    let settings = a.mpc.resolve(plant.limits, None)?;
    let duration = a.duration.unwrap_or_else(|| once_through(&reference));
    if !(duration.is_finite() && duration > 0.0) {
        anyhow::bail!("--duration must be > 0, got {duration}");
    }
    let steps = (duration / plant.dt).round() as u64;
    let options = LoopOptions {
        preview: a.mpc.preview,
        dither: a.mpc.dither(None)?,
        seed: fit.seed,
    };
    let (report, rows) = closed_loop::run(&plant, model, settings, &reference, steps, options)?;
    if let Some(p) = &a.log_out {
        let mut w =
            csv::Writer::from_path(p).with_context(|| format!("creating {}", p.display()))?;
        for r in &rows {
            w.serialize(r)?;
        }
        w.flush()?;
    }
    super::print_report(&report, a.json)
}
