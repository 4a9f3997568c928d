//! The ROS 2 bridge service: every vehicle's [`BridgeCore`] on the generic
//! driver. For each vehicle it hears the speed topic of a ROS 2 vehicle
//! (rmw_zenoh's typed keys, or zenoh-bridge-ros2dds's) and the loop's
//! commands (`auv/{v}/rpm`), both in the callback that delivers them; it
//! publishes the loop's states and the vehicle's command topic (CDR, with
//! rmw_zenoh's attachment), and holds the node, subscription and publisher
//! tokens that put it in the vehicle's ROS 2 graph. To the controller,
//! identifier, visualizer and recorder it is a twin: they run unchanged.

use std::collections::BTreeMap;
use std::future::Future;

use auvtwin_bag::ros2msg::{FieldPath, MsgDefs};
use auvtwin_node::fleet::Traffic;
use auvtwin_node::{
    DriverSettings, Emit, Hear, HearKey, HostSettings, Lane, Made, NodeError, Sample, Say, Service,
    Vehicle, When,
};
use auvtwin_ros2::naming::{self, Entity, Graph, Naming, Qos, TopicKey};
use auvtwin_ros2::{
    Attachment, BridgeCore, BridgeInput, BridgeOutput, BridgeSettings, BridgeSettingsError,
    BridgeStats, BridgeVehicleReport, OdometryRefusal,
};
use auvtwin_twin::PlantConfig;
use auvtwin_wire::{decode_for, keys, status_of, Kind, Role, RpmMsg, StatusMsg, Vehicles};
use serde::{Deserialize, Serialize};
use tracing::info;
use zenoh::qos::CongestionControl;

/// The placeholder for the vehicle's id in topic and node names.
pub const VEHICLE_PLACEHOLDER: &str = "{v}";

/// The speed type without `--speed-type`.
pub const DEFAULT_SPEED_TYPE: &str = "nav_msgs/msg/Odometry";
/// The command type without `--command-type`, and its field.
pub const DEFAULT_COMMAND_TYPE: &str = "std_msgs/msg/Float64";
pub const DEFAULT_COMMAND_FIELD: &str = "data";

/// What keeps the bridge from starting, naming the setting and its value.
#[derive(Debug, thiserror::Error)]
pub enum Ros2Error {
    #[error(transparent)]
    Node(#[from] NodeError),
    #[error("ros2: {0}")]
    Vehicle(#[from] auvtwin_wire::VehicleError),
    #[error("ros2: no vehicle to bridge")]
    NoVehicle,
    #[error("ros2: {0}")]
    Topic(#[from] naming::TopicError),
    #[error("ros2: {what} type `{ty}` is not pkg/msg/Type")]
    TypeName { what: &'static str, ty: String },
    #[error("ros2: {what} type {ty}: no definition built in or given (--msgdef {ty}=FILE)")]
    NoDefinition { what: &'static str, ty: String },
    #[error("ros2: {what} type {ty}")]
    Definition {
        what: &'static str,
        ty: String,
        source: auvtwin_bag::ros2msg::MsgError,
    },
    #[error("ros2: node name `{0}`: letters, digits and '_' only, not starting with a digit")]
    NodeName(String),
    #[error(transparent)]
    Settings(#[from] BridgeSettingsError),
    #[error(transparent)]
    Plant(#[from] auvtwin_twin::ConfigError),
}

/// A `TOPIC:FIELD` of the bridge, the topic possibly holding `{v}`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicPath {
    pub topic: String,
    pub field: String,
}

/// Settings of the bridge service.
#[derive(Debug, Clone)]
pub struct Ros2Settings {
    pub vehicles: Vec<String>,
    /// The vehicle's surge speed (m/s): topic and field.
    pub speed: TopicPath,
    pub speed_type: String,
    /// The topic the vehicle takes its propeller command on, and the field.
    pub command: TopicPath,
    pub command_type: String,
    /// The vehicle's period and limits (the plant's).
    pub plant: PlantConfig,
    pub command_scale: f64,
    pub command_timeout_periods: f64,
    pub odometry_timeout_periods: f64,
    pub domain: u32,
    pub naming: Naming,
    /// The ROS 2 node name (`{v}` for the vehicle).
    pub node_name: String,
    /// Definitions of types not built in, by `pkg/msg/Type`.
    pub msgdefs: BTreeMap<String, String>,
    pub run_id: Option<String>,
    pub status_period: std::time::Duration,
}

impl Ros2Settings {
    /// A bridge of `vehicles` with the speed on `speed` and commands on `command`.
    pub fn new(vehicles: Vec<String>, speed: TopicPath, command: TopicPath) -> Self {
        Ros2Settings {
            vehicles,
            speed,
            speed_type: DEFAULT_SPEED_TYPE.into(),
            command,
            command_type: DEFAULT_COMMAND_TYPE.into(),
            plant: PlantConfig::preset(auvtwin_twin::Preset::Lrauv),
            command_scale: 1.0,
            command_timeout_periods: 2.0,
            odometry_timeout_periods: 5.0,
            domain: 0,
            naming: Naming::RmwZenoh,
            node_name: format!("auvtwin_bridge_{VEHICLE_PLACEHOLDER}"),
            msgdefs: BTreeMap::new(),
            run_id: None,
            status_period: std::time::Duration::from_secs(1),
        }
    }

    fn bridge(&self, vehicle: &str, run_id: &str) -> BridgeSettings {
        BridgeSettings {
            command_scale: self.command_scale,
            command_timeout_periods: self.command_timeout_periods,
            odometry_timeout_periods: self.odometry_timeout_periods,
            ..BridgeSettings::new(vehicle, run_id, self.plant.dt, self.plant.limits)
        }
    }

    /// Every setting checked, each vehicle's topics and types resolved.
    pub fn validate(&self) -> Result<(), Ros2Error> {
        self.resolve("v").map(|_| ())
    }

    fn definitions(&self, what: &'static str, ty: &str) -> Result<MsgDefs, Ros2Error> {
        let full = full_type(ty).ok_or_else(|| Ros2Error::TypeName {
            what,
            ty: ty.to_string(),
        })?;
        let text = match self.msgdefs.get(&full) {
            Some(t) => t.as_str(),
            None => {
                auvtwin_bag::builtin_definition(&full).ok_or_else(|| Ros2Error::NoDefinition {
                    what,
                    ty: full.clone(),
                })?
            }
        };
        MsgDefs::parse(&full, text).map_err(|source| Ros2Error::Definition {
            what,
            ty: full,
            source,
        })
    }

    /// What the bridge needs for `vehicle`.
    fn resolve(&self, vehicle: &str) -> Result<Resolved, Ros2Error> {
        if self.vehicles.is_empty() {
            return Err(Ros2Error::NoVehicle);
        }
        Vehicles::List(self.vehicles.clone()).check()?;
        self.plant.validate("ros2 plant")?;
        self.bridge(vehicle, "r").validate()?;
        let node = self
            .node_name
            .replace(VEHICLE_PLACEHOLDER, &ros_name(vehicle));
        let node_ok = node.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
            && node.starts_with(|c: char| c.is_ascii_alphabetic() || c == '_');
        if !node_ok {
            return Err(Ros2Error::NodeName(node));
        }
        let topic = |t: &TopicPath| t.topic.replace(VEHICLE_PLACEHOLDER, vehicle);
        let speed_key = TopicKey::new(self.naming, self.domain, &topic(&self.speed))?;
        let command_key = TopicKey::new(self.naming, self.domain, &topic(&self.command))?;
        let speed_defs = self.definitions("speed", &self.speed_type)?;
        let field = |defs: &MsgDefs, what, path: &str| {
            defs.path(path).map_err(|source| Ros2Error::Definition {
                what,
                ty: defs.type_name(),
                source,
            })
        };
        let speed_path = field(&speed_defs, "speed", &self.speed.field)?;
        let stamp = match speed_defs.has_header() {
            true => Some((
                field(&speed_defs, "speed", "header.stamp.sec")?,
                field(&speed_defs, "speed", "header.stamp.nanosec")?,
            )),
            false => None,
        };
        let command_defs = self.definitions("command", &self.command_type)?;
        let command_path = field(&command_defs, "command", &self.command.field)?;
        Ok(Resolved {
            node,
            speed_type: speed_defs.type_name(),
            speed_hash: speed_defs.rihs01(),
            command_type: command_defs.type_name(),
            command_hash: command_defs.rihs01(),
            speed_key,
            command_key,
            speed_defs,
            speed_path,
            stamp,
            command_defs,
            command_path,
        })
    }
}

/// `pkg/msg/Type` of `pkg/msg/Type` or `pkg/Type`.
fn full_type(ty: &str) -> Option<String> {
    let dds = naming::dds_type_name(ty)?;
    naming::ros_type_name(&dds)
}

/// A vehicle id as a ROS name part ('-' is not allowed there).
fn ros_name(vehicle: &str) -> String {
    vehicle.replace('-', "_")
}

/// One vehicle's topics, types and fields.
#[derive(Debug)]
struct Resolved {
    node: String,
    speed_type: String,
    speed_hash: String,
    command_type: String,
    command_hash: String,
    speed_key: TopicKey,
    command_key: TopicKey,
    speed_defs: MsgDefs,
    speed_path: FieldPath,
    stamp: Option<(FieldPath, FieldPath)>,
    command_defs: MsgDefs,
    command_path: FieldPath,
}

impl Resolved {
    /// Node, subscription and publisher ids in the ROS 2 graph.
    fn ids(index: u64) -> (u64, u64, u64) {
        (3 * index + 1, 3 * index + 2, 3 * index + 3)
    }

    fn graph(&self, cfg: &Ros2Settings, zid: &str) -> Graph {
        Graph {
            domain: cfg.domain,
            zid: zid.to_string(),
            namespace: "/".into(),
            node: self.node.clone(),
            enclave: "/".into(),
        }
    }

    /// The tokens: node, speed subscription, command publisher.
    fn tokens(&self, cfg: &Ros2Settings, zid: &str, index: u64) -> [String; 3] {
        let g = self.graph(cfg, zid);
        let (nid, sub, publ) = Self::ids(index);
        [
            g.node_token(nid),
            g.entity_token(
                Entity::Subscription,
                nid,
                sub,
                &self.speed_key.topic,
                &self.speed_type,
                &self.speed_hash,
                Qos::RELIABLE_10,
            ),
            g.entity_token(
                Entity::Publisher,
                nid,
                publ,
                &self.command_key.topic,
                &self.command_type,
                &self.command_hash,
                Qos::RELIABLE_10,
            ),
        ]
    }

    /// A speed sample as the core's input.
    fn speed(&self, s: &Sample<'_>) -> BridgeInput {
        if let Some((ty, _hash)) = self.speed_key.type_of(s.key) {
            if ty != self.speed_type {
                return BridgeInput::Refused(OdometryRefusal::WrongType {
                    got: ty,
                    want: self.speed_type.clone(),
                });
            }
        }
        let read = |p: &FieldPath| self.speed_defs.read(p, s.payload);
        let speed = match read(&self.speed_path) {
            Ok(v) => v,
            Err(e) => return BridgeInput::Refused(OdometryRefusal::Undecodable(e.to_string())),
        };
        let stamp = match &self.stamp {
            Some((sec, nsec)) => match (read(sec), read(nsec)) {
                (Ok(s), Ok(n)) => Some(s + n * 1e-9),
                (Err(e), _) | (_, Err(e)) => {
                    return BridgeInput::Refused(OdometryRefusal::Undecodable(e.to_string()))
                }
            },
            None => None,
        };
        BridgeInput::Odometry {
            speed,
            stamp,
            arrived: auvtwin_domain::unix_ns() as f64 * 1e-9,
        }
    }
}

/// Per vehicle: its resolved topics, its index and its command gid.
#[derive(Debug)]
struct Ros2Vehicle {
    resolved: std::sync::Arc<Resolved>,
    gid: std::sync::OnceLock<[u8; 16]>,
    index: u64,
}

/// Ports and publishers.
const SPEED: u8 = 0;
const RPM: u8 = 1;
const STATE_SAY: usize = 0;
const COMMAND_SAY: usize = 1;

struct Bridge {
    cfg: Ros2Settings,
    run_id: String,
    /// Each vehicle's place in the list (its entities' ids in the graph)
    /// and its topics, resolved once at start.
    vehicles: std::collections::BTreeMap<String, (u64, std::sync::Arc<Resolved>)>,
}

impl Service for Bridge {
    type Core = BridgeCore;
    type Extra = Ros2Vehicle;

    fn role(&self) -> Role {
        Role::Ros2
    }

    fn hears(&self, vehicle: &str) -> Vec<Hear> {
        let (key, expected) = match self.vehicles.get(vehicle) {
            Some((_, r)) => (
                r.speed_key.subscribe_key(),
                vec![r.speed_key.publish_key(&r.speed_type, &r.speed_hash)],
            ),
            None => return vec![Hear::inline(RPM, Kind::Rpm)],
        };
        vec![
            Hear {
                port: SPEED,
                key: HearKey::Key { key, expected },
                lane: Lane::Inline,
                when: When::Always,
            },
            Hear::inline(RPM, Kind::Rpm),
        ]
    }

    fn says(&self, vehicle: &str) -> Vec<Say> {
        let mut says = vec![Say::json(
            keys::state(vehicle),
            Traffic::Loop,
            CongestionControl::Drop,
        )];
        if let Some((_, r)) = self.vehicles.get(vehicle) {
            says.push(Say {
                key: r.command_key.publish_key(&r.command_type, &r.command_hash),
                traffic: Traffic::Loop,
                // As rmw_zenoh publishes a reliable keep-last topic.
                congestion: CongestionControl::Drop,
                encoding: zenoh::bytes::Encoding::default(),
            });
        }
        says
    }

    fn make(&self, vehicle: &str) -> Result<Made<Self>, NodeError> {
        let (index, resolved) = match self.vehicles.get(vehicle) {
            Some((i, r)) => (*i, r.clone()),
            None => {
                return Err(NodeError::Vehicle {
                    role: Role::Ros2,
                    vehicle: vehicle.to_string(),
                    source: Box::new(Ros2Error::NoVehicle),
                })
            }
        };
        info!(
            %vehicle,
            speed = %resolved.speed_key.subscribe_key(),
            command = %resolved.command_key.publish_key(&resolved.command_type, &resolved.command_hash),
            naming = %self.cfg.naming,
            "bridging"
        );
        Ok(Made {
            core: BridgeCore::new(self.cfg.bridge(vehicle, &self.run_id)),
            extra: Ros2Vehicle {
                resolved,
                gid: std::sync::OnceLock::new(),
                index,
            },
            held: None,
        })
    }

    fn input(&self, v: &Vehicle<Self>, port: u8, s: Sample<'_>) -> Option<BridgeInput> {
        Some(match port {
            SPEED => v.extra.resolved.speed(&s),
            RPM => match decode_for::<RpmMsg>(s.payload, &v.id) {
                Ok(m) => BridgeInput::Command(m),
                Err(e) => BridgeInput::Rejected(Kind::Rpm, e),
            },
            _ => return None,
        })
    }

    fn output(
        &self,
        v: &Vehicle<Self>,
        _core: &mut BridgeCore,
        out: BridgeOutput,
        _since: std::time::Instant,
    ) -> Vec<Emit> {
        match out {
            BridgeOutput::State(st) => Emit::encoded(STATE_SAY, &v.id, &st).into_iter().collect(),
            BridgeOutput::Command {
                value, sequence, ..
            } => {
                let r = &v.extra.resolved;
                let bytes = r.command_defs.write(&r.command_path, value);
                let attachment = match self.cfg.naming {
                    Naming::RmwZenoh => Some(
                        Attachment {
                            sequence,
                            source_timestamp_ns: auvtwin_domain::unix_ns() as i64,
                            source_gid: v.extra.gid.get().copied().unwrap_or_default(),
                        }
                        .encode(),
                    ),
                    Naming::DdsBridge => None,
                };
                vec![Emit::Publish {
                    say: COMMAND_SAY,
                    bytes,
                    attachment,
                }]
            }
        }
    }

    fn tokens(&self, vehicle: &str, zid: &str) -> Vec<String> {
        if self.cfg.naming != Naming::RmwZenoh {
            return Vec::new();
        }
        let Some((index, r)) = self.vehicles.get(vehicle) else {
            return Vec::new();
        };
        r.tokens(&self.cfg, zid, *index).to_vec()
    }

    fn activated(&self, v: &Vehicle<Self>, zid: &str) {
        // The publisher's gid: its token hashed, as rmw_zenoh derives it.
        let [_, _, publisher] = v.extra.resolved.tokens(&self.cfg, zid, v.extra.index);
        let _ = v.extra.gid.set(naming::gid(&publisher));
    }

    fn matching(&self, _v: &Vehicle<Self>, say: usize, matching: bool) -> Option<BridgeInput> {
        (say == COMMAND_SAY).then_some(BridgeInput::Listeners(matching))
    }

    fn watched(&self) -> &[usize] {
        &[COMMAND_SAY]
    }

    fn status(&self, core: &BridgeCore, state: &str, uptime_s: f64) -> StatusMsg {
        status_of(
            Role::Ros2,
            state,
            uptime_s,
            core.stats(),
            core.rejections(),
            &[("wall_period_ms", core.wall_period().as_secs_f64() * 1e3)],
        )
    }
}

/// What a bridge run did.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Ros2Report {
    pub vehicles: usize,
    #[serde(flatten)]
    pub totals: BridgeStats,
    pub rejected: u64,
    pub misrouted: u64,
    pub per_vehicle: Vec<BridgeVehicleReport>,
}

impl Ros2Report {
    pub fn of(per_vehicle: Vec<BridgeVehicleReport>) -> Self {
        let mut r = Ros2Report {
            vehicles: per_vehicle.len(),
            ..Ros2Report::default()
        };
        for v in &per_vehicle {
            auvtwin_wire::Stats::merge(&mut r.totals, &v.stats);
            r.rejected += v.rejected;
            r.misrouted += v.misrouted;
        }
        r.per_vehicle = per_vehicle;
        r
    }

    pub fn vehicle(&self, v: &str) -> Option<&BridgeVehicleReport> {
        self.per_vehicle.iter().find(|r| r.vehicle == v)
    }
}

/// Runs the bridge until `shutdown` resolves.
pub async fn run(
    cfg: Ros2Settings,
    session: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<Ros2Report, Ros2Error> {
    cfg.validate()?;
    let mut vehicles = std::collections::BTreeMap::new();
    for (i, v) in cfg.vehicles.iter().enumerate() {
        vehicles.insert(v.clone(), (i as u64, std::sync::Arc::new(cfg.resolve(v)?)));
    }
    let run_id = cfg
        .run_id
        .clone()
        .unwrap_or_else(|| format!("ros2-{:016x}", crate::random_bits()));
    let settings = DriverSettings {
        host: HostSettings::active(Vehicles::List(cfg.vehicles.clone())),
        status_period: cfg.status_period,
    };
    let outcome = auvtwin_node::driver::run(
        Bridge {
            cfg,
            run_id,
            vehicles,
        },
        settings,
        session,
        shutdown,
    )
    .await?;
    let per_vehicle = outcome.vehicles.iter().map(|v| v.core().report()).collect();
    let report = Ros2Report::of(per_vehicle);
    info!(
        states = report.totals.states,
        commands = report.totals.commands,
        "ros2 bridge stopped"
    );
    Ok(report)
}
