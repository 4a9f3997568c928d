//! `auvtwin ros2`: the bridge to a vehicle that speaks ROS 2.

use anyhow::{Context, Result};
use auvtwin_node::{VehicleArgs, ZenohArgs};
use auvtwin_ros2::Naming;
use auvtwin_services::ros2::{
    Ros2Settings, TopicPath, DEFAULT_COMMAND_FIELD, DEFAULT_COMMAND_TYPE, DEFAULT_SPEED_TYPE,
};
use clap::Args;

use super::args::PlantArgs;

#[derive(Args, Debug)]
#[command(after_help = "A topic may hold {v}, the vehicle's id, for a fleet: \
--vehicles 'auv{1..4}' --speed '/model/{v}/odometry:twist.twist.linear.x'. \
The vehicle's period and limits are the plant's (--preset lrauv: 0.1 s).")]
pub struct Ros2Args {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    #[command(flatten)]
    pub vehicles: VehicleArgs,
    /// The vehicle's surge speed (m/s): TOPIC:FIELD, a dotted path in the
    /// message, e.g. /model/tethys/odometry:twist.twist.linear.x.
    #[arg(long, value_name = "TOPIC:FIELD")]
    pub speed: String,
    /// Where the vehicle takes its propeller command: TOPIC[:FIELD]
    /// (field `data` by default).
    #[arg(long, value_name = "TOPIC[:FIELD]")]
    pub command: String,
    /// The speed topic's type (with rmw_zenoh, each sample's key must name it).
    #[arg(long, value_name = "TYPE", default_value = DEFAULT_SPEED_TYPE)]
    pub speed_type: String,
    /// The command topic's type.
    #[arg(long, value_name = "TYPE", default_value = DEFAULT_COMMAND_TYPE)]
    pub command_type: String,
    /// The command topic carries s × K (K for its unit: rad/s against rpm, …).
    #[arg(long, value_name = "K", default_value_t = 1.0)]
    pub command_scale: f64,
    #[command(flatten)]
    pub plant: PlantArgs,
    /// The ROS 2 domain id.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub domain: u32,
    /// How ROS 2 topics map to Zenoh keys: rmw-zenoh (Jazzy and later, no
    /// bridge) or dds-bridge (zenoh-bridge-ros2dds before a ROS 2 on DDS).
    #[arg(long, value_name = "NAMING", default_value = "rmw-zenoh", value_parser = ["rmw-zenoh", "dds-bridge"])]
    pub naming: String,
    /// The node's name in the ROS 2 graph ({v}: the vehicle).
    #[arg(long, value_name = "NAME", default_value = "auvtwin_bridge_{v}")]
    pub node_name: String,
    /// The definition of a type not built in, as TYPE=FILE (repeatable;
    /// Odometry, TwistStamped, TwistWithCovarianceStamped, Float64 and
    /// Float32 are built in).
    #[arg(long, value_name = "TYPE=FILE")]
    pub msgdef: Vec<String>,
    /// The failsafe command after this many periods without a command.
    #[arg(long, value_name = "N", default_value_t = 2.0)]
    pub timeout_periods: f64,
    /// The vehicle is lost (the failsafe every period) after this many
    /// periods without odometry.
    #[arg(long, value_name = "N", default_value_t = 5.0)]
    pub odometry_timeout_periods: f64,
    #[command(flatten)]
    pub handover: super::args::HandoverArgs,
    /// Print the run's report as JSON on exit.
    #[arg(long)]
    pub json: bool,
}

/// `TOPIC:FIELD`, or `TOPIC` with `default` as its field.
fn topic_path(flag: &str, arg: &str, default: Option<&str>) -> Result<TopicPath> {
    let (topic, field) = match (arg.split_once(':'), default) {
        (Some((t, f)), _) => (t, f),
        (None, Some(f)) => (arg, f),
        (None, None) => anyhow::bail!("{flag} `{arg}`: expected TOPIC:FIELD"),
    };
    anyhow::ensure!(
        !topic.is_empty() && !field.is_empty(),
        "{flag} `{arg}`: expected TOPIC:FIELD"
    );
    Ok(TopicPath {
        topic: topic.to_string(),
        field: field.to_string(),
    })
}

impl Ros2Args {
    pub fn settings(&self) -> Result<Ros2Settings> {
        let vehicles = self.vehicles.resolve()?;
        let list = vehicles
            .list()
            .context("ros2 bridges the vehicles it names (not '*')")?
            .to_vec();
        let mut cfg = Ros2Settings::new(
            list,
            topic_path("--speed", &self.speed, None)?,
            topic_path("--command", &self.command, Some(DEFAULT_COMMAND_FIELD))?,
        );
        cfg.speed_type = self.speed_type.clone();
        cfg.command_type = self.command_type.clone();
        cfg.command_scale = self.command_scale;
        cfg.plant = self.plant.resolve(None)?;
        cfg.domain = self.domain;
        cfg.naming = self.naming.parse::<Naming>().map_err(anyhow::Error::msg)?;
        cfg.node_name = self.node_name.clone();
        cfg.msgdefs = super::args::msgdefs(&self.msgdef)?;
        cfg.command_timeout_periods = self.timeout_periods;
        cfg.odometry_timeout_periods = self.odometry_timeout_periods;
        cfg.validate()?;
        Ok(cfg)
    }
}

pub async fn run(a: Ros2Args) -> Result<()> {
    let cfg = a.settings()?;
    let report = auvtwin_node::serve(&a.zenoh, async |session, stop| {
        auvtwin_services::ros2::run(cfg, session, stop).await
    })
    .await?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}
