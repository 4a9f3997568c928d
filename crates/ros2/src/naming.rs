//! Where a ROS 2 topic lives on Zenoh, and how a ROS 2 graph sees who
//! publishes and subscribes it.
//!
//! rmw_zenoh (Jazzy and later; matched against `rmw_zenoh_cpp`'s
//! `liveliness_utils.cpp` and `qos.cpp`, and ZettaScale's `ros-z`: see
//! docs/PROTOCOL.md):
//!
//! - a topic's samples are on `<domain>/<topic without its leading and
//!   trailing '/'>/<dds type>/<RIHS01 type hash>`, the dds type being
//!   `pkg::msg::dds_::Type_`;
//! - each node, publisher and subscription holds a liveliness token
//!   `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS>/<enclave>/
//!   <namespace>/<node>[/<topic>/<dds type>/<hash>/<qos>]`, names mangled
//!   ('/' to '%'), the QoS as `rel:dur:hist,depth:dl_s,dl_ns:ls_s,ls_ns:
//!   liv,lease_s,lease_ns` with what equals rmw_zenoh's default left empty;
//! - an entity's gid is the XXH3-128 of its token's key expression, low
//!   64 bits then high, little endian.
//!
//! zenoh-bridge-ros2dds (a ROS 2 on DDS, such as Iron): the topic's name
//! without its leading '/' is the key; the payload is the same CDR.

use std::fmt;
use std::str::FromStr;

/// How ROS 2 topics map to Zenoh keys.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Naming {
    /// A ROS 2 graph on rmw_zenoh: typed keys, liveliness tokens, attachments.
    #[default]
    RmwZenoh,
    /// zenoh-bridge-ros2dds in front of a ROS 2 on DDS: the topic is the key.
    DdsBridge,
}

impl Naming {
    pub fn as_str(self) -> &'static str {
        match self {
            Naming::RmwZenoh => "rmw-zenoh",
            Naming::DdsBridge => "dds-bridge",
        }
    }
}

impl fmt::Display for Naming {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Naming {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "rmw-zenoh" => Ok(Naming::RmwZenoh),
            "dds-bridge" => Ok(Naming::DdsBridge),
            _ => Err(format!("naming `{s}`: rmw-zenoh or dds-bridge")),
        }
    }
}

/// `pkg/msg/Type` (or `pkg/Type`) as DDS names it: `pkg::msg::dds_::Type_`.
pub fn dds_type_name(ros: &str) -> Option<String> {
    let (pkg, name) = match ros.split('/').collect::<Vec<_>>().as_slice() {
        [pkg, "msg", name] | [pkg, name] => (pkg.to_string(), name.to_string()),
        _ => return None,
    };
    let ok = |s: &str| !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
    (ok(&pkg) && ok(&name)).then(|| format!("{pkg}::msg::dds_::{name}_"))
}

/// `pkg::msg::dds_::Type_` as ROS 2 names it: `pkg/msg/Type`.
pub fn ros_type_name(dds: &str) -> Option<String> {
    let (pkg, rest) = dds.split_once("::msg::dds_::")?;
    let name = rest.strip_suffix('_')?;
    (!pkg.is_empty() && !name.is_empty() && !name.contains(':'))
        .then(|| format!("{pkg}/msg/{name}"))
}

/// A topic name that is not one.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("topic `{topic}`: {why}")]
pub struct TopicError {
    pub topic: String,
    pub why: &'static str,
}

/// Checks a ROS 2 topic name (absolute: `/model/tethys/odometry`).
pub fn check_topic(topic: &str) -> Result<(), TopicError> {
    let bad = |why| {
        Err(TopicError {
            topic: topic.to_string(),
            why,
        })
    };
    if !topic.starts_with('/') {
        return bad("must be absolute (start with '/')");
    }
    let inner = topic.trim_matches('/');
    if inner.is_empty() {
        return bad("is empty");
    }
    if inner.contains("//") {
        return bad("has an empty part ('//')");
    }
    if !inner
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '/')
    {
        return bad("may hold only letters, digits, '_' and '/'");
    }
    if inner
        .split('/')
        .any(|p| p.starts_with(|c: char| c.is_ascii_digit()))
    {
        return bad("a part may not start with a digit");
    }
    Ok(())
}

/// A topic's place on Zenoh.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicKey {
    pub naming: Naming,
    pub domain: u32,
    /// The ROS 2 name, absolute.
    pub topic: String,
}

impl TopicKey {
    pub fn new(naming: Naming, domain: u32, topic: &str) -> Result<Self, TopicError> {
        check_topic(topic)?;
        Ok(TopicKey {
            naming,
            domain,
            topic: topic.to_string(),
        })
    }

    fn stripped(&self) -> &str {
        self.topic.trim_matches('/')
    }

    /// The key a publisher of `ros_type` (hash `hash`) puts on.
    pub fn publish_key(&self, ros_type: &str, hash: &str) -> String {
        match self.naming {
            Naming::RmwZenoh => format!(
                "{}/{}/{}/{hash}",
                self.domain,
                self.stripped(),
                dds_type_name(ros_type).unwrap_or_else(|| ros_type.to_string())
            ),
            Naming::DdsBridge => self.stripped().to_string(),
        }
    }

    /// What to subscribe for the topic's samples of any type (the type
    /// is then read from each sample's key).
    pub fn subscribe_key(&self) -> String {
        match self.naming {
            Naming::RmwZenoh => format!("{}/{}/*/*", self.domain, self.stripped()),
            Naming::DdsBridge => self.stripped().to_string(),
        }
    }

    /// The type (`pkg/msg/Type`) and hash a sample's key names, with
    /// rmw_zenoh; None for a key that is not this topic's, or with the DDS
    /// bridge (whose keys carry no type).
    pub fn type_of(&self, key: &str) -> Option<(String, String)> {
        if self.naming != Naming::RmwZenoh {
            return None;
        }
        let rest = key
            .strip_prefix(&format!("{}/{}/", self.domain, self.stripped()))?
            .split('/')
            .collect::<Vec<_>>();
        match rest.as_slice() {
            [dds, hash] => Some((
                ros_type_name(dds).unwrap_or_else(|| dds.to_string()),
                hash.to_string(),
            )),
            _ => None,
        }
    }
}

/// The QoS of a publisher or subscription, as far as the bridge sets it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    pub reliable: bool,
    pub transient_local: bool,
    /// Keep the last `depth` (None: keep all).
    pub depth: Option<u32>,
}

impl Qos {
    /// rmw_zenoh's default: reliable, volatile, keep last 42.
    pub const DEFAULT: Qos = Qos {
        reliable: true,
        transient_local: false,
        depth: Some(42),
    };

    /// Reliable, volatile, keep the last 10 (rclcpp's default profile).
    pub const RELIABLE_10: Qos = Qos {
        reliable: true,
        transient_local: false,
        depth: Some(10),
    };

    /// As a liveliness token holds it; what equals the default is empty.
    pub fn keyexpr(&self) -> String {
        let d = Qos::DEFAULT;
        let show = |differs: bool, v: u32| {
            if differs {
                v.to_string()
            } else {
                String::new()
            }
        };
        // rmw_qos enums: reliability reliable 1, best effort 2; durability
        // transient local 1, volatile 2; history keep last 1, keep all 2.
        let reliability = show(
            self.reliable != d.reliable,
            if self.reliable { 1 } else { 2 },
        );
        let durability = show(
            self.transient_local != d.transient_local,
            if self.transient_local { 1 } else { 2 },
        );
        let history = show(
            self.depth.is_some() != d.depth.is_some(),
            if self.depth.is_some() { 1 } else { 2 },
        );
        let depth = match self.depth {
            Some(n) if Some(n) != d.depth => n.to_string(),
            _ => String::new(),
        };
        format!("{reliability}:{durability}:{history},{depth}:,:,:,,")
    }
}

/// A kind of graph entity with a topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Entity {
    Publisher,
    Subscription,
}

/// The bridge's node in a ROS 2 graph on rmw_zenoh.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Graph {
    pub domain: u32,
    /// This Zenoh session's id, as it prints.
    pub zid: String,
    /// The node's namespace (`/`: none) and name.
    pub namespace: String,
    pub node: String,
    /// The security enclave (`/`: none).
    pub enclave: String,
}

fn mangle(s: &str) -> String {
    s.replace('/', "%")
}

impl Graph {
    /// The node's token; node and entity id are both `nid`, as rmw_zenoh
    /// makes them.
    pub fn node_token(&self, nid: u64) -> String {
        format!(
            "@ros2_lv/{}/{}/{nid}/{nid}/NN/{}/{}/{}",
            self.domain,
            self.zid,
            mangle(&self.enclave),
            mangle(&self.namespace),
            mangle(&self.node)
        )
    }

    /// A publisher's or subscription's token (entity `id` of node `nid`).
    #[allow(clippy::too_many_arguments)]
    pub fn entity_token(
        &self,
        entity: Entity,
        nid: u64,
        id: u64,
        topic: &str,
        ros_type: &str,
        hash: &str,
        qos: Qos,
    ) -> String {
        let kind = match entity {
            Entity::Publisher => "MP",
            Entity::Subscription => "MS",
        };
        format!(
            "@ros2_lv/{}/{}/{nid}/{id}/{kind}/{}/{}/{}/{}/{}/{}/{}",
            self.domain,
            self.zid,
            mangle(&self.enclave),
            mangle(&self.namespace),
            mangle(&self.node),
            mangle(topic),
            dds_type_name(ros_type).unwrap_or_else(|| ros_type.to_string()),
            mangle(hash),
            qos.keyexpr()
        )
    }
}

/// An entity's gid: the XXH3-128 of its token, low then high 64 bits,
/// each little endian.
pub fn gid(token: &str) -> [u8; 16] {
    let h = xxhash_rust::xxh3::xxh3_128(token.as_bytes());
    let mut out = [0u8; 16];
    out[..8].copy_from_slice(&(h as u64).to_le_bytes());
    out[8..].copy_from_slice(&((h >> 64) as u64).to_le_bytes());
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn type_names_go_both_ways() {
        assert_eq!(
            dds_type_name("std_msgs/msg/Float64").as_deref(),
            Some("std_msgs::msg::dds_::Float64_")
        );
        assert_eq!(
            dds_type_name("nav_msgs/Odometry").as_deref(),
            Some("nav_msgs::msg::dds_::Odometry_")
        );
        assert_eq!(dds_type_name("Odometry"), None);
        assert_eq!(
            ros_type_name("nav_msgs::msg::dds_::Odometry_").as_deref(),
            Some("nav_msgs/msg/Odometry")
        );
        assert_eq!(ros_type_name("nav_msgs/msg/Odometry"), None);
    }

    #[test]
    fn keys_of_each_naming() {
        let t = TopicKey::new(Naming::RmwZenoh, 0, "/model/tethys/odometry").unwrap();
        let hash = "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0";
        let key = t.publish_key("nav_msgs/msg/Odometry", hash);
        assert_eq!(
            key,
            format!("0/model/tethys/odometry/nav_msgs::msg::dds_::Odometry_/{hash}")
        );
        assert_eq!(t.subscribe_key(), "0/model/tethys/odometry/*/*");
        assert_eq!(
            t.type_of(&key),
            Some(("nav_msgs/msg/Odometry".into(), hash.into()))
        );
        assert_eq!(t.type_of("0/model/tethys/odometry2/a/b"), None);
        let d = TopicKey::new(Naming::DdsBridge, 3, "/cmd_vel").unwrap();
        assert_eq!(d.publish_key("std_msgs/msg/Float64", hash), "cmd_vel");
        assert_eq!(d.subscribe_key(), "cmd_vel");
        for bad in ["odom", "/", "/a//b", "/a/*", "/a/1b"] {
            assert!(check_topic(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn tokens_and_qos_as_rmw_zenoh_writes_them() {
        assert_eq!(Qos::DEFAULT.keyexpr(), "::,:,:,:,,");
        assert_eq!(Qos::RELIABLE_10.keyexpr(), "::,10:,:,:,,");
        let best_effort = Qos {
            reliable: false,
            transient_local: true,
            depth: None,
        };
        assert_eq!(best_effort.keyexpr(), "2:1:2,:,:,:,,");
        let g = Graph {
            domain: 0,
            zid: "a1b2".into(),
            namespace: "/".into(),
            node: "auvtwin_bridge".into(),
            enclave: "/".into(),
        };
        assert_eq!(g.node_token(4), "@ros2_lv/0/a1b2/4/4/NN/%/%/auvtwin_bridge");
        assert_eq!(
            g.entity_token(
                Entity::Publisher,
                4,
                7,
                "/tethys/cmd",
                "std_msgs/msg/Float64",
                "RIHS01_x",
                Qos::RELIABLE_10
            ),
            "@ros2_lv/0/a1b2/4/7/MP/%/%/auvtwin_bridge/%tethys%cmd/std_msgs::msg::dds_::Float64_/RIHS01_x/::,10:,:,:,,"
        );
        // XXH3-128 of the empty input, as its reference implementation gives it.
        let h = gid("");
        assert_eq!(u128::from_le_bytes(h), 0x99aa06d3014798d86001c324468d497f);
    }
}
