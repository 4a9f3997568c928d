//! `auvtwin echo`, `status` and `set-reference`: the tools on a running
//! system (their work is [`auvtwin_services::tools`]).

use std::collections::BTreeMap;

use anyhow::{bail, Context, Result};
use auvtwin_services::tools::{echo, set_reference, status, status_table};
use auvtwin_wire::{keys, StatusMsg, Vehicles};

/// `auvtwin echo`.
#[derive(clap::Args, Debug)]
pub struct EchoArgs {
    #[command(flatten)]
    pub zenoh: auvtwin_node::ZenohArgs,
    /// Key expression, e.g. `auv/auv1/state`, `auv/*/rpm`, `auv/**`.
    pub keyexpr: String,
    /// Print each payload as received (JSON) instead of decoded.
    #[arg(long)]
    pub json: bool,
    /// Exit after this many samples.
    #[arg(long)]
    pub count: Option<u64>,
    /// Exit after this many seconds.
    #[arg(long)]
    pub duration: Option<f64>,
}

/// `auvtwin status`.
#[derive(clap::Args, Debug)]
pub struct StatusArgs {
    #[command(flatten)]
    pub zenoh: auvtwin_node::ZenohArgs,
    /// The vehicles to show (default: every vehicle heard from).
    #[command(flatten)]
    pub vehicles: auvtwin_node::VehicleArgs,
    /// Seconds to listen (services publish their status every second).
    #[arg(long, default_value_t = 2.5)]
    pub wait: f64,
    /// One JSON object: `{vehicle: {service: status}}`.
    #[arg(long)]
    pub json: bool,
}

/// `auvtwin set-reference`.
#[derive(clap::Args, Debug)]
pub struct SetReferenceArgs {
    #[command(flatten)]
    pub zenoh: auvtwin_node::ZenohArgs,
    /// The vehicle.
    #[arg(long, value_name = "ID", default_value = "auv1")]
    pub vehicle: String,
    /// Setpoints `t:v,t:v,…` (simulated seconds, m/s).
    pub points: String,
    /// Repeat the schedule with this period (s).
    #[arg(long)]
    pub period: Option<f64>,
    /// Times are relative to the vehicle's current `t` (read from its next state).
    #[arg(long)]
    pub from_now: bool,
    /// Seconds to wait for the vehicle's controller (and, with --from-now, its state).
    #[arg(long, default_value_t = 5.0)]
    pub wait: f64,
}

/// `auvtwin traffic`.
#[derive(clap::Args, Debug)]
pub struct TrafficArgs {
    #[command(flatten)]
    pub zenoh: auvtwin_node::ZenohArgs,
    /// Seconds to wait for the routers' answers.
    #[arg(long, default_value_t = 2.0)]
    pub wait: f64,
    /// One JSON array of routers.
    #[arg(long)]
    pub json: bool,
}

/// Runs `auvtwin traffic`.
pub async fn run_traffic(a: TrafficArgs) -> Result<()> {
    if !(a.wait.is_finite() && a.wait > 0.0) {
        bail!("--wait must be > 0, got {}", a.wait);
    }
    let session = a.zenoh.open().await?;
    let routers =
        auvtwin_node::traffic::routers(&session, std::time::Duration::from_secs_f64(a.wait)).await;
    let _ = session.close().await;
    let routers = routers?;
    if a.json {
        println!("{}", serde_json::to_string(&routers)?);
        return Ok(());
    }
    if routers.is_empty() {
        bail!(
            "no router answered within {} s (a router shows its traffic when started with --stats or --stats-key)",
            a.wait
        );
    }
    for r in &routers {
        println!("router {}", r.zid);
        for s in &r.sessions {
            let keys: Vec<String> = s
                .by_key
                .iter()
                .map(|k| format!("{} {}/{}", k.key, k.flow.tx_puts, k.flow.rx_puts))
                .collect();
            println!(
                "  {:<7} {}  puts sent {:>9} received {:>9}  {}",
                s.whatami,
                s.peer,
                s.puts.tx_puts,
                s.puts.rx_puts,
                keys.join("  ")
            );
        }
    }
    Ok(())
}

/// Runs `auvtwin echo`.
pub async fn run_echo(a: EchoArgs, stop: impl std::future::Future<Output = ()>) -> Result<()> {
    if let Some(d) = a.duration {
        if !(d.is_finite() && d > 0.0) {
            bail!("--duration must be > 0, got {d}");
        }
    }
    let session = a.zenoh.open().await?;
    let r = echo(&session, &a.keyexpr, a.json, a.count, a.duration, stop).await;
    let _ = session.close().await;
    r?;
    Ok(())
}

/// Runs `auvtwin status`.
pub async fn run_status(a: StatusArgs) -> Result<()> {
    if !(a.wait.is_finite() && a.wait > 0.0) {
        bail!("--wait must be > 0, got {}", a.wait);
    }
    let vehicles = if a.vehicles.vehicle.is_none() && a.vehicles.vehicles.is_none() {
        Vehicles::Alive(String::new())
    } else {
        a.vehicles.resolve()?
    };
    let session = a.zenoh.open().await?;
    let statuses = status(&session, &vehicles, a.wait).await;
    let _ = session.close().await;
    let statuses = statuses?;
    if a.json {
        let mut doc: BTreeMap<&str, BTreeMap<&str, &StatusMsg>> = BTreeMap::new();
        for ((v, s), m) in &statuses {
            doc.entry(v).or_default().insert(s, m);
        }
        println!("{}", serde_json::to_string(&doc)?);
    } else if statuses.is_empty() {
        bail!("no service status heard within {} s", a.wait);
    } else {
        print!("{}", status_table(&statuses));
    }
    Ok(())
}

/// Runs `auvtwin set-reference`.
pub async fn run_set_reference(a: SetReferenceArgs) -> Result<()> {
    let parsed = auvtwin_domain::Reference::parse_inline(&a.points)
        .with_context(|| format!("set-reference {:?}", a.points))?;
    let checked = auvtwin_domain::Reference {
        period: a.period,
        ..parsed
    };
    checked.validate().context("set-reference")?;
    let session = a.zenoh.open().await?;
    let r = set_reference(
        &session,
        &a.vehicle,
        checked.points,
        a.period,
        a.from_now,
        a.wait,
    )
    .await;
    let _ = session.close().await;
    let msg = r?;
    let pts: Vec<String> = msg
        .points
        .iter()
        .map(|(t, v)| format!("{t:.3}:{v}"))
        .collect();
    eprintln!(
        "{}: reference {}",
        keys::reference(&a.vehicle),
        pts.join(",")
    );
    Ok(())
}
