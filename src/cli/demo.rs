//! `auvtwin demo` (the default command): every service in one process.

use std::path::PathBuf;

use anyhow::Result;
use auvtwin::demo::{self, DemoOptions};
use auvtwin::scenario::{default_ident, Scenario};
use auvtwin_koopman::InputMap;
use auvtwin_twin::PlantConfig;
use auvtwin_visualizer::Sinks;
use clap::Parser;

use super::args::{input_map_parser, ClockArgs, MpcArgs, PlantArgs, PolicyArgs, PRECEDENCE};

#[derive(Parser, Debug)]
#[command(after_help = PRECEDENCE)]
pub struct DemoArgs {
    /// Scenario: a shipped one (drift, payload, lrauv-wear), a TOML file, or
    /// none (the plant of --preset/--plant, no events, its default reference).
    #[arg(long, default_value = "drift")]
    pub scenario: String,
    #[command(flatten)]
    pub plant: PlantArgs,
    /// Simulated duration (s) [default: the scenario's, 60 without one].
    #[arg(long)]
    pub duration: Option<f64>,
    #[command(flatten)]
    pub clock: ClockArgs,
    /// Lockstep: do not wait for the identifier's and controller's workers
    /// before each step (faster; the step at which a model reaches the
    /// controller then depends on how the host schedules them).
    #[arg(long)]
    pub no_settle: bool,
    /// Vehicles in the fleet (auv1 … auvN), each with its own plant,
    /// controller and identifier core; the scenario applies to all.
    #[arg(long, default_value_t = 1)]
    pub vehicles: usize,
    /// Each vehicle's drag, thrust and mass scaled by factors drawn from the
    /// seed and its id, uniform in [1 − F, 1 + F].
    #[arg(long, default_value_t = 0.0)]
    pub spread: f64,
    /// Seed of the plant and of the excitation [default: the scenario's, 1].
    #[arg(long)]
    pub seed: Option<u64>,
    /// How s enters the identifier's model: identity or signed-square
    /// [default: the scenario's, identity].
    #[arg(long, value_parser = input_map_parser())]
    pub input_map: Option<InputMap>,
    #[command(flatten)]
    pub policy: PolicyArgs,
    #[command(flatten)]
    pub mpc: MpcArgs,
    /// Run the scenario a second time, same seed, with the identifier frozen
    /// after its first model, and report both.
    #[arg(long)]
    pub compare: bool,
    /// Save the rerun recording here [default: auvtwin-demo.rrd; none in a
    /// build without the `viewer` feature].
    #[arg(long, value_name = "FILE.rrd")]
    pub rrd_out: Option<PathBuf>,
    /// Do not save a recording.
    #[arg(long, conflicts_with = "rrd_out")]
    pub no_rrd: bool,
    /// Record every sample on the wire to this MCAP file, as `record` does.
    #[arg(long, value_name = "FILE.mcap")]
    pub mcap: Option<PathBuf>,
    /// Start a rerun viewer and watch live (`pip install rerun-sdk==0.36.3`).
    #[arg(long)]
    pub spawn_viewer: bool,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

impl DemoArgs {
    /// Defaults, then the scenario, then the typed flags.
    pub fn options(&self) -> Result<DemoOptions> {
        let sc = match self.scenario.as_str() {
            "none" => None,
            name => Some(Scenario::load(name)?),
        };
        let plant = self.plant.resolve(sc.as_ref().map(|s| &s.plant))?;
        let mut opts = match &sc {
            Some(sc) => DemoOptions::from_scenario(sc),
            None => DemoOptions::paper(),
        };
        opts.reference = super::args::reference(None, sc.as_ref(), &plant)?;
        if sc.is_none() {
            opts.ident = default_ident(&plant);
        }
        opts.plant = plant;
        if let Some(seed) = self.seed {
            opts.plant.seed = seed;
        }
        if let Some(d) = self.duration {
            if !(d.is_finite() && d > 0.0) {
                anyhow::bail!("--duration must be > 0, got {d}");
            }
            opts.duration_s = d;
        }
        opts.clock = self.clock.clock();
        opts.ident.input_map = self.input_map.unwrap_or(opts.ident.input_map);
        self.policy.apply(&mut opts.ident);
        opts.ident.validate()?;
        opts.mpc = self.mpc.resolve(opts.plant.limits, sc.as_ref())?;
        opts.dither = self.mpc.dither(sc.as_ref())?;
        opts.preview = self.mpc.preview;
        opts.settle = !self.no_settle;
        opts.progress = !self.json;
        if self.vehicles == 0 || self.vehicles > auvtwin_wire::keys::MAX_VEHICLES {
            anyhow::bail!(
                "--vehicles {}: must be 1 to {}",
                self.vehicles,
                auvtwin_wire::keys::MAX_VEHICLES
            );
        }
        opts.vehicles = demo::fleet_ids(self.vehicles);
        PlantConfig::check_spread(self.spread)?;
        opts.spread = self.spread;
        opts.sinks = Sinks {
            spawn: self.spawn_viewer,
            connect: None,
            save: match (&self.rrd_out, self.no_rrd) {
                (_, true) => None,
                (Some(p), false) => Some(p.clone()),
                (None, false) => cfg!(feature = "viewer").then(|| "auvtwin-demo.rrd".into()),
            },
        };
        #[cfg(not(feature = "viewer"))]
        if !opts.sinks.is_empty() {
            anyhow::bail!(
                "demo {}: this build has no rerun; rebuild with the default `viewer` feature",
                opts.sinks
            );
        }
        Ok(opts)
    }
}

pub async fn run(a: DemoArgs) -> Result<()> {
    let opts = a.options()?;
    let session = demo::loopback_session().await?;
    let recording = match &a.mcap {
        Some(p) => Some(
            auvtwin::mission::start_recording(
                &session,
                p,
                &auvtwin_wire::Vehicles::List(opts.vehicles.clone()),
            )
            .await?,
        ),
        None => None,
    };
    let mut run = tokio::select! {
        r = demo::run(&opts, &session) => r?,
        _ = auvtwin_node::shutdown::signal() => {
            if let Some(rec) = recording {
                rec.finish().await?;
            }
            auvtwin_node::shutdown::close(session).await?;
            return Err(super::Interrupted.into());
        }
    };
    if let Some(rec) = recording {
        let summary = rec.finish().await?;
        run.report.mcap = Some(summary.file);
        run.report.mcap_messages = Some(summary.messages);
    }
    if a.compare {
        let mut frozen = opts.clone();
        frozen.freeze_after_first = true;
        frozen.sinks = Sinks::default();
        let f = tokio::select! {
            r = demo::run(&frozen, &session) => r?,
            _ = auvtwin_node::shutdown::signal() => {
                auvtwin_node::shutdown::close(session).await?;
                return Err(super::Interrupted.into());
            }
        };
        run.report.compare_with(&f.report);
    }
    auvtwin_node::shutdown::close(session).await?;
    super::print_report(&run.report, a.json)
}
