//! `auvtwin twin`: the vehicles' plants, alone.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Result;
use auvtwin_node::{VehicleArgs, ZenohArgs};
use auvtwin_services::twin::TwinSettings;
use auvtwin_wire::{Role, Vehicles};
use clap::Args;

use super::args::{
    group_spacing_parser, load_scenario, ClockArgs, HandoverArgs, PlantArgs,
    DEFAULT_GROUP_SPACING_US, PRECEDENCE,
};

#[derive(Args, Debug)]
#[command(after_help = PRECEDENCE)]
pub struct TwinArgs {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    #[command(flatten)]
    pub vehicles: VehicleArgs,
    /// Take the plant and its events from a scenario (name or file).
    #[arg(long)]
    pub scenario: Option<String>,
    #[command(flatten)]
    pub plant: PlantArgs,
    /// Each vehicle's drag, thrust and mass scaled by factors drawn from the
    /// seed and its id, uniform in [1 − F, 1 + F].
    #[arg(long, default_value_t = 0.0)]
    pub spread: f64,
    #[command(flatten)]
    pub clock: ClockArgs,
    #[command(flatten)]
    pub handover: HandoverArgs,
    /// Steps to run (default: until Ctrl-C).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Number the steps from K (t = K·Ts): a twin restarted mid-mission
    /// continues the clock; --steps are run from there.
    #[arg(long, value_name = "K", default_value_t = 0, value_parser = clap::value_parser!(u64).range(..=auvtwin_wire::MAX_WIRE_INT))]
    pub first_step: u64,
    /// Command timeout before the failsafe ramps s to 0, in ms.
    #[arg(long, default_value_t = 500)]
    pub timeout_ms: u64,
    /// Realtime clock only: simulated seconds per wall second (10: 1 kHz ticks).
    #[arg(long, default_value_t = 1.0)]
    pub speedup: f64,
    /// Realtime clock only: the fleet's ticks are spread over phase groups
    /// this many µs of wall clock apart (finer: more wake-ups; coarser: more
    /// states per group, a longer tail).
    #[arg(long, value_name = "US", default_value_t = DEFAULT_GROUP_SPACING_US, value_parser = group_spacing_parser())]
    pub group_spacing_us: u64,
    /// Seconds to wait for the controller before the first step.
    #[arg(long, default_value_t = 10.0)]
    pub wait_for_controller: f64,
    /// The services that must be alive for every vehicle (their liveliness
    /// tokens) before the first step, within --wait-for-controller; may
    /// repeat (default: controller).
    #[arg(long, value_name = "SERVICE")]
    pub wait_for: Vec<Role>,
    /// The vehicles whose services --wait-for waits for (default: this
    /// twin's own), e.g. a whole fleet split into partitions with
    /// `--wait-for twin` too, to start every partition's mission at once.
    #[arg(long, value_name = "SPEC")]
    pub wait_vehicles: Option<String>,
    /// Append the per-step log to this CSV as the run goes, flushed every
    /// second (episode,vehicle,k,t,v,v_true,s,failsafe; `fit --csv` takes it).
    #[arg(long, value_name = "FILE")]
    pub log_out: Option<PathBuf>,
    /// Print the run's report as JSON on exit.
    #[arg(long)]
    pub json: bool,
}

pub async fn run(a: TwinArgs) -> Result<()> {
    let sc = load_scenario(a.scenario.as_deref())?;
    let plant = a.plant.resolve(sc.as_ref().map(|s| &s.plant))?;
    let vehicles = match a.vehicles.resolve()? {
        Vehicles::List(l) => l,
        Vehicles::Alive(_) => anyhow::bail!(
            "twin --vehicles '*': the twin defines its vehicles; give a list such as 'auv{{1..10}}'"
        ),
    };
    if a.handover.handover && a.clock.clock() != auvtwin_twin::Clock::Realtime {
        anyhow::bail!(
            "twin --handover needs --clock realtime: a lockstep state is never dropped, \
             and a put that blocks on Zenoh's rx thread can hold the thread that drains its queue"
        );
    }
    let mut cfg = TwinSettings::fleet(plant, vehicles);
    cfg.spread = a.spread;
    cfg.clock = a.clock.clock();
    cfg.steps = a.steps;
    cfg.first_step = a.first_step;
    cfg.command_timeout = Duration::from_millis(a.timeout_ms);
    cfg.speedup = a.speedup;
    cfg.group_spacing = Duration::from_micros(a.group_spacing_us);
    cfg.wait =
        (a.wait_for_controller > 0.0).then(|| Duration::from_secs_f64(a.wait_for_controller));
    if !a.wait_for.is_empty() {
        cfg.wait_for = a.wait_for.clone();
    }
    if let Some(spec) = &a.wait_vehicles {
        match Vehicles::parse(spec) {
            Ok(Vehicles::List(l)) => cfg.wait_vehicles = Some(l),
            Ok(Vehicles::Alive(_)) => {
                anyhow::bail!(
                    "twin --wait-vehicles {spec:?}: name the vehicles, not a set of live ones"
                )
            }
            Err(e) => anyhow::bail!("twin --wait-vehicles {spec:?}: {e}"),
        }
    }
    cfg.keep_log = false;
    cfg.log_out = a.log_out.clone();
    let report = auvtwin_node::serve(&a.zenoh, async |session, stop| {
        auvtwin_services::twin::run(cfg, session, stop).await
    })
    .await?;
    if a.json {
        let mut v = serde_json::to_value(&report)?;
        v["cpu_s"] = serde_json::json!(auvtwin_bench::fleet::cpu_seconds(std::process::id()));
        println!("{v}");
    }
    Ok(())
}
