//! `auvtwin demo` (the default command): every service of one mission in
//! one process.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use crate::scenario::{default_ident, Scenario};
use anyhow::Result;
use auvtwin_koopman::InputMap;
use auvtwin_services::demo::{self, DemoRun, DemoSettings};
use auvtwin_sim::MissionSettings;
use auvtwin_twin::{Clock, PlantConfig};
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
    /// lockstep: the cores in one loop, the same run for the same seed;
    /// realtime: the services on one Zenoh session at the plant's rate.
    #[command(flatten)]
    pub clock: ClockArgs,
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
    /// Record every message to this MCAP file, as `record` does.
    #[arg(long, value_name = "FILE.mcap")]
    pub mcap: Option<PathBuf>,
    /// Start a rerun viewer and watch live (`pip install rerun-sdk==0.36.3`).
    #[arg(long)]
    pub spawn_viewer: bool,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Fleet ids `auv1` … `auv{n}`.
pub fn fleet_ids(n: usize) -> Vec<String> {
    (1..=n).map(|i| format!("auv{i}")).collect()
}

impl DemoArgs {
    /// Defaults, then the scenario, then the typed flags.
    pub fn options(&self) -> Result<DemoSettings> {
        let sc = match self.scenario.as_str() {
            "none" => None,
            name => Some(Scenario::load(name)?),
        };
        let mut plant = self.plant.resolve(sc.as_ref().map(|s| &s.plant))?;
        if let Some(seed) = self.seed {
            plant.seed = seed;
        }
        let duration_s = match self.duration {
            Some(d) if !(d.is_finite() && d > 0.0) => {
                anyhow::bail!("--duration must be > 0, got {d}")
            }
            Some(d) => d,
            None => sc.as_ref().and_then(|s| s.duration_s).unwrap_or(60.0),
        };
        let mut ident = match &sc {
            Some(sc) => sc.ident.clone(),
            None => default_ident(&plant),
        };
        ident.input_map = self.input_map.unwrap_or(ident.input_map);
        self.policy.apply(&mut ident);
        ident.validate()?;
        if self.vehicles == 0 || self.vehicles > auvtwin_wire::keys::MAX_VEHICLES {
            anyhow::bail!(
                "--vehicles {}: must be 1 to {}",
                self.vehicles,
                auvtwin_wire::keys::MAX_VEHICLES
            );
        }
        PlantConfig::check_spread(self.spread)?;
        let mission = MissionSettings {
            reference: super::args::reference(None, sc.as_ref(), &plant)?,
            mpc: self.mpc.resolve(plant.limits, sc.as_ref())?,
            dither: self.mpc.dither(sc.as_ref())?,
            preview: self.mpc.preview,
            vehicles: fleet_ids(self.vehicles),
            spread: self.spread,
            ident,
            duration_s,
            excitation_seed: plant.seed.wrapping_add(7),
            run_id: format!("demo-{}", plant.seed),
            plant,
        };
        let sinks = Sinks {
            spawn: self.spawn_viewer,
            connect: None,
            save: match (&self.rrd_out, self.no_rrd) {
                (_, true) => None,
                (Some(p), false) => Some(p.clone()),
                (None, false) => cfg!(feature = "viewer").then(|| "auvtwin-demo.rrd".into()),
            },
        };
        #[cfg(not(feature = "viewer"))]
        if !sinks.is_empty() {
            anyhow::bail!(
                "demo {sinks}: this build has no rerun; rebuild with the default `viewer` feature"
            );
        }
        Ok(DemoSettings {
            mission,
            clock: self.clock.clock(),
            sinks,
            mcap: self.mcap.clone(),
            scenario: sc.map(|s| s.name),
            progress: None,
            stop: None,
        })
    }
}

/// One run of the demo, stopped by Ctrl-C (then: interrupted).
async fn once(mut settings: DemoSettings) -> Result<DemoRun> {
    if settings.clock == Clock::Lockstep {
        // The loop runs in a thread of its own: Ctrl-C stops it at its next
        // step and its recordings are finished with what ran.
        let stop = Arc::new(AtomicBool::new(false));
        settings.stop = Some(stop.clone());
        let mut task = tokio::task::spawn_blocking(move || demo::offline(&settings));
        let run = tokio::select! {
            r = &mut task => r,
            _ = auvtwin_node::shutdown::signal() => {
                stop.store(true, Ordering::Relaxed);
                task.await
            }
        };
        let run = run??;
        return match run.stopped_at {
            Some(_) => Err(super::Interrupted.into()),
            None => Ok(run),
        };
    }
    let run = async {
        let session = demo::loopback_session().await?;
        let run = demo::on_sessions(&settings, [&session, &session, &session]).await;
        auvtwin_node::shutdown::close(session).await?;
        Ok::<_, anyhow::Error>(run?)
    };
    tokio::select! {
        r = run => r,
        _ = auvtwin_node::shutdown::signal() => Err(super::Interrupted.into()),
    }
}

pub async fn run(a: DemoArgs) -> Result<()> {
    let mut settings = a.options()?;
    let steps = settings.mission.steps() * settings.mission.vehicles.len() as u64;
    let stepped = Arc::new(AtomicU64::new(0));
    settings.progress = Some(stepped.clone());
    let bar = crate::progress::Follow::new(stepped, steps, !a.json, "demo");
    let mut run = once(settings.clone()).await?;
    drop(bar);
    if a.compare {
        let mut frozen = settings;
        frozen.mission.ident.freeze_after_first = true;
        frozen.sinks = Sinks::default();
        frozen.mcap = None;
        let stepped = Arc::new(AtomicU64::new(0));
        frozen.progress = Some(stepped.clone());
        let _bar = crate::progress::Follow::new(stepped, steps, !a.json, "frozen");
        let f = once(frozen).await?;
        run.report.compare_with(&f.report);
    }
    super::print_report(&run.report, a.json)
}
