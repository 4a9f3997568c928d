//! `auvtwin visualizer`: the rerun plots, alone.

use std::path::PathBuf;

use anyhow::Result;
use auvtwin_node::{VehicleArgs, ZenohArgs};
use auvtwin_visualizer::{Sinks, VisualizerSettings};
use auvtwin_wire::Vehicles;
use clap::Args;

#[derive(Args, Debug)]
pub struct VisualizerArgs {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// The vehicles logged (default: '*', every vehicle on the wire).
    #[command(flatten)]
    pub vehicles: VehicleArgs,
    /// The vehicle whose detail the layout shows (default: the first).
    #[arg(long, value_name = "ID")]
    pub focus: Option<String>,
    /// Start a rerun viewer and stream to it.
    #[arg(long)]
    pub spawn_viewer: bool,
    /// Stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy.
    #[arg(long, value_name = "URL")]
    pub connect_viewer: Option<String>,
    /// Save an .rrd recording.
    #[arg(long, value_name = "FILE.rrd")]
    pub rrd_out: Option<PathBuf>,
}

pub async fn run(a: VisualizerArgs) -> Result<()> {
    let vehicles = if a.vehicles.vehicle.is_none() && a.vehicles.vehicles.is_none() {
        Vehicles::Alive(String::new())
    } else {
        a.vehicles.resolve()?
    };
    let mut cfg = VisualizerSettings::new(
        vehicles,
        Sinks {
            spawn: a.spawn_viewer,
            connect: a.connect_viewer,
            save: a.rrd_out,
        },
    );
    cfg.focus = a.focus;
    let report = auvtwin_node::serve(&a.zenoh, async |session, stop| {
        auvtwin_visualizer::run(cfg, session, stop).await
    })
    .await?;
    eprintln!(
        "visualizer: {} states, {} commands, {} models logged ({} rejected)",
        report.counts.states, report.counts.commands, report.counts.models, report.rejected
    );
    Ok(())
}
