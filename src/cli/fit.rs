//! `auvtwin fit`: identify a Koopman model and evaluate it.

use std::path::PathBuf;

use anyhow::Result;
use auvtwin_bag::{BagOptions, TopicField};
use auvtwin_sim::identify::{self, BagSource, FitOptions};
use clap::Args;

use super::args::{EdmdArgs, PlantArgs};

#[derive(Args, Debug)]
pub struct FitArgs {
    /// The plant of the generated data; with --csv or --bag, naming one says
    /// the data came from it, and the model is also scored on fresh
    /// trajectories of it (`random_rel_rmse_median`).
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
    #[arg(long, value_name = "FILE", conflicts_with = "bag")]
    pub csv: Option<PathBuf>,
    /// Fit a ROS 2 bag instead: a .mcap or .db3 file, or a rosbag2 folder
    /// (MCAP or sqlite3 storage, CDR messages). Needs --speed and --input.
    #[arg(long, visible_alias = "mcap", value_name = "BAG", requires_all = ["speed", "input"])]
    pub bag: Option<PathBuf>,
    /// With --bag: the surge speed (m/s), as TOPIC:FIELD with a dotted
    /// field path, e.g. /odom:twist.twist.linear.x.
    #[arg(long, value_name = "TOPIC:FIELD", requires = "bag")]
    pub speed: Option<TopicField>,
    /// With --bag: the propeller command, as TOPIC:FIELD, e.g. /cmd:data.
    #[arg(long, value_name = "TOPIC:FIELD", requires = "bag")]
    pub input: Option<TopicField>,
    /// With --bag: the grid step in seconds (default: the median period of
    /// the speed topic; within 0.1 % of the plant's period, the plant's).
    #[arg(long, value_name = "S", requires = "bag")]
    pub dt: Option<f64>,
    /// With --bag: the input is multiplied by K (its unit to the model's s).
    #[arg(long, value_name = "K", default_value_t = 1.0, requires = "bag")]
    pub input_scale: f64,
    /// With --bag: the time of a sample: `header` (header.stamp where the
    /// message has one, else the log time) or `log` (always the log time).
    #[arg(long, value_name = "SOURCE", default_value = "header", value_parser = ["header", "log"], requires = "bag")]
    pub time: String,
    /// With --bag: the definition of a message type the bag does not carry
    /// (sqlite3 bags before Iron carry none), as TYPE=FILE: the .msg text,
    /// then each type it uses after a `===` line and `MSG: pkg/Type`.
    /// Repeatable. Odometry, TwistStamped, TwistWithCovarianceStamped,
    /// Float64 and Float32 are built in.
    #[arg(long, value_name = "TYPE=FILE", requires = "bag")]
    pub msgdef: Vec<String>,
    /// With --csv or --mcap: the fraction of episodes (the last ones) held
    /// out to validate the model on that data (`holdout_rel_rmse`); a bag of
    /// one episode holds out the last fraction of it.
    #[arg(long, default_value_t = identify::DEFAULT_HOLDOUT, value_parser = super::args::fraction_parser)]
    pub holdout: f64,
    /// The bound on the spectral radius of A the fit meets (every mode of
    /// the model decays or holds), by a constrained least squares; the
    /// unconstrained fit is reported beside it where the bound is active.
    #[arg(long, value_name = "R", default_value_t = identify::DEFAULT_MAX_SPECTRAL_RADIUS, conflicts_with = "unconstrained")]
    pub max_spectral_radius: f64,
    /// Fit without a bound on the spectral radius (the paper's EDMD).
    #[arg(long)]
    pub unconstrained: bool,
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
        o.bag = match (&self.bag, &self.speed, &self.input) {
            (Some(path), Some(speed), Some(input)) => Some(BagSource {
                path: path.clone(),
                speed: speed.clone(),
                input: input.clone(),
                dt: self.dt,
                input_scale: self.input_scale,
                read: BagOptions {
                    time: self.time.parse().map_err(anyhow::Error::msg)?,
                    msgdefs: super::args::msgdefs(&self.msgdef)?,
                },
            }),
            _ => None,
        };
        o.holdout = self.holdout;
        o.max_spectral_radius = (!self.unconstrained).then_some(self.max_spectral_radius);
        // A plant named beside a log or bag says the data came from it.
        o.data_from_plant = self.plant.preset.is_some() || self.plant.plant.is_some();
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
