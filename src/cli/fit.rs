//! `auvtwin fit`: identify a Koopman model and evaluate it.

use std::path::PathBuf;

use anyhow::Result;
use auvtwin::identify::{self, FitOptions};
use clap::Args;

use super::args::{EdmdArgs, PlantArgs};

#[derive(Args, Debug)]
pub struct FitArgs {
    #[command(flatten)]
    pub plant: PlantArgs,
    #[command(flatten)]
    pub edmd: EdmdArgs,
    /// Random trajectories in the generated identification data.
    #[arg(long, default_value_t = 1000)]
    pub trajectories: usize,
    /// Steps per generated trajectory.
    #[arg(long, default_value_t = 100)]
    pub steps: usize,
    /// Amplitude of the random s (default: 50 for paper, 10 for lrauv).
    #[arg(long)]
    pub s_amp: Option<f64>,
    /// Fit a log instead of generated data: CSV with columns episode,t,v,s
    /// (what `twin --log-out` and `fit --data-out` write).
    #[arg(long, value_name = "FILE")]
    pub csv: Option<PathBuf>,
    /// With --csv: the fraction of episodes (the last ones) held out to
    /// validate the model on that data (`holdout_rel_rmse`).
    #[arg(long, default_value_t = identify::DEFAULT_HOLDOUT)]
    pub holdout: f64,
    /// Write the model file (what every --model reads).
    #[arg(long, value_name = "FILE")]
    pub model_out: Option<PathBuf>,
    /// Write the identification data as CSV (the format --csv reads).
    #[arg(long, value_name = "FILE")]
    pub data_out: Option<PathBuf>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

impl FitArgs {
    /// The fit these flags describe, over the paper's experiment.
    pub fn options(&self, progress: bool) -> Result<FitOptions> {
        let mut o = FitOptions::paper(self.plant.resolve(None)?);
        self.edmd.apply_fit(&mut o);
        o.trajectories = self.trajectories;
        o.steps = self.steps;
        o.s_amp = self.s_amp;
        o.csv = self.csv.clone();
        o.holdout = self.holdout;
        o.progress = progress;
        Ok(o)
    }
}

pub fn run(a: FitArgs) -> Result<()> {
    let fitted = identify::fit(&a.options(!a.json)?)?;
    if let Some(p) = &a.model_out {
        auvtwin_wire::write_model_file(p, &fitted.model)?;
    }
    if let Some(p) = &a.data_out {
        identify::write_data(p, &fitted.episodes)?;
    }
    super::print_report(&fitted.report, a.json)?;
    if !a.json {
        for (p, what) in [(&a.model_out, "model"), (&a.data_out, "data")] {
            if let Some(p) = p {
                println!("{what} written to {}", p.display());
            }
        }
    }
    Ok(())
}
