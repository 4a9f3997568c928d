//! `auvtwin fit`: identify a Koopman model and evaluate it.

use std::path::PathBuf;

use anyhow::Result;
use auvtwin_bag::TopicField;
use auvtwin_sim::identify::{self, FitOptions, McapSource};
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
    #[arg(long, value_name = "FILE", conflicts_with = "mcap")]
    pub csv: Option<PathBuf>,
    /// Fit a ROS 2 bag instead: a .mcap file or a rosbag2 folder (MCAP
    /// storage, CDR messages with their ros2msg definitions). Needs --speed
    /// and --input.
    #[arg(long, value_name = "BAG", requires_all = ["speed", "input"])]
    pub mcap: Option<PathBuf>,
    /// With --mcap: the surge speed (m/s), as TOPIC:FIELD with a dotted
    /// field path, e.g. /odom:twist.twist.linear.x.
    #[arg(long, value_name = "TOPIC:FIELD", requires = "mcap")]
    pub speed: Option<TopicField>,
    /// With --mcap: the propeller command, as TOPIC:FIELD, e.g. /cmd:data.
    #[arg(long, value_name = "TOPIC:FIELD", requires = "mcap")]
    pub input: Option<TopicField>,
    /// With --mcap: the grid step in seconds (default: the median period of
    /// the speed topic).
    #[arg(long, value_name = "S", requires = "mcap")]
    pub dt: Option<f64>,
    /// With --mcap: the input is multiplied by K (its unit to the model's s).
    #[arg(long, value_name = "K", default_value_t = 1.0, requires = "mcap")]
    pub input_scale: f64,
    /// With --mcap: the time of a sample: `header` (header.stamp where the
    /// message has one, else the log time) or `log` (always the log time).
    #[arg(long, value_name = "SOURCE", default_value = "header", value_parser = ["header", "log"], requires = "mcap")]
    pub time: String,
    /// With --csv or --mcap: the fraction of episodes (the last ones) held
    /// out to validate the model on that data (`holdout_rel_rmse`); a bag of
    /// one episode holds out the last fraction of it.
    #[arg(long, default_value_t = identify::DEFAULT_HOLDOUT, value_parser = super::args::fraction_parser)]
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
    pub fn options(&self) -> Result<FitOptions> {
        let mut o = FitOptions::paper(self.plant.resolve(None)?);
        self.edmd.apply_fit(&mut o);
        o.trajectories = self.trajectories;
        o.steps = self.steps;
        o.s_amp = self.s_amp;
        o.csv = self.csv.clone();
        o.mcap = match (&self.mcap, &self.speed, &self.input) {
            (Some(path), Some(speed), Some(input)) => Some(McapSource {
                path: path.clone(),
                speed: speed.clone(),
                input: input.clone(),
                dt: self.dt,
                input_scale: self.input_scale,
                time: self.time.parse().map_err(anyhow::Error::msg)?,
            }),
            _ => None,
        };
        o.holdout = self.holdout;
        Ok(o)
    }
}

pub fn run(a: FitArgs) -> Result<()> {
    let mut bars = crate::progress::Bars::new(!a.json);
    let fitted = identify::fit(&a.options()?, &mut bars)?;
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
