//! `auvtwin record` and `auvtwin replay`: a mission to MCAP and back.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Result};
use auvtwin_node::ZenohArgs;
use auvtwin_services::mission::{self, Pace, RecordReport, ReplayOptions};
use auvtwin_wire::{Kind, Role, Vehicles};
use clap::Args;

#[derive(Args, Debug)]
pub struct RecordArgs {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// The MCAP file to write (zstd chunks, one channel per key, JSON
    /// payloads with a JSON Schema per kind).
    #[arg(long, value_name = "OUT.mcap")]
    pub mcap: PathBuf,
    /// Record only these vehicles (SPEC as for the services; default:
    /// everything on auv/**).
    #[arg(long, value_name = "SPEC")]
    pub vehicles: Option<String>,
    /// Stop after this many seconds (default: at Ctrl-C or SIGTERM).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
}

fn vehicles(spec: &Option<String>) -> Result<Vehicles> {
    Ok(match spec {
        Some(s) => Vehicles::parse(s)?,
        None => Vehicles::Alive(String::new()),
    })
}

pub async fn record(a: RecordArgs) -> Result<()> {
    if let Some(d) = a.duration {
        if !(d.is_finite() && d > 0.0) {
            bail!("--duration must be > 0, got {d}");
        }
    }
    let vehicles = vehicles(&a.vehicles)?;
    let summary = auvtwin_node::serve(&a.zenoh, async |session, stop| {
        let rec = mission::start_recording(session, &a.mcap, &vehicles).await?;
        match a.duration {
            Some(d) => {
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_secs_f64(d)) => {}
                    _ = stop => {}
                }
            }
            None => stop.await,
        }
        rec.finish().await
    })
    .await?;
    super::print_report(&RecordReport { summary }, a.json)
}

#[derive(Args, Debug)]
pub struct ReplayArgs {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// The recording (what `record` or `demo --mcap` wrote; a file cut
    /// short replays up to its last complete chunk).
    #[arg(value_name = "FILE.mcap")]
    pub file: PathBuf,
    /// Play at X times the recorded pace (by log time).
    #[arg(
        long,
        value_name = "X",
        default_value_t = 1.0,
        conflicts_with = "as_fast_as_possible"
    )]
    pub speed: f64,
    /// As fast as the subscribers take the samples.
    #[arg(long)]
    pub as_fast_as_possible: bool,
    /// Replay only these vehicles (default: all in the recording).
    #[arg(long, value_name = "SPEC")]
    pub vehicles: Option<String>,
    /// Replay only these kinds of key (e.g. `state` to feed an identifier,
    /// `state,rpm,model` for a visualizer); default: every key.
    #[arg(long, value_name = "KIND,…", value_delimiter = ',')]
    pub only: Vec<Kind>,
    /// Wait until every replayed vehicle has this service alive (its
    /// liveliness token), e.g. `identifier`; may repeat.
    #[arg(long, value_name = "SERVICE")]
    pub wait_for: Vec<Role>,
    /// Seconds to wait for --wait-for.
    #[arg(long, default_value_t = 10.0)]
    pub wait: f64,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
}

pub async fn replay(a: ReplayArgs) -> Result<()> {
    if !(a.wait.is_finite() && a.wait >= 0.0) {
        bail!("--wait must be >= 0, got {}", a.wait);
    }
    let opts = ReplayOptions {
        file: a.file.clone(),
        pace: match a.as_fast_as_possible {
            true => Pace::AsFastAsPossible,
            false => Pace::Speed(a.speed),
        },
        vehicles: vehicles(&a.vehicles)?,
        only: a.only.clone(),
        wait_for: a.wait_for.clone(),
        wait: Duration::from_secs_f64(a.wait),
    };
    let summary = auvtwin_node::serve(&a.zenoh, async |session, stop| {
        mission::replay(session, &opts, stop).await
    })
    .await?;
    super::print_report(&summary, a.json)
}
