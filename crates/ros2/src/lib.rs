//! The ROS 2 side of auvtwin, with no Zenoh in it (the service that runs
//! it on a session is `auvtwin_services::ros2`).
//!
//! - [`naming`]: where a ROS 2 topic lives on Zenoh: rmw_zenoh's key
//!   expressions (`<domain>/<topic>/<dds type>/<RIHS01 hash>`) and its
//!   graph's liveliness tokens (`@ros2_lv/…`, the gid they hash to), or
//!   zenoh-bridge-ros2dds's (the topic's name); the QoS string.
//! - [`attachment`]: what rmw_zenoh attaches to each sample (sequence
//!   number, source timestamp, source gid).
//! - [`bridge`]: the bridge core (a [`auvtwin_wire::VehicleCore`]): the
//!   vehicle's odometry to the loop's states once per control period of
//!   the vehicle's clock, the controller's commands to the vehicle, and the
//!   twin's safety duties (limits, failsafe, refusals) for a real vehicle.
//!
//! What was matched, and where it comes from, is in docs/PROTOCOL.md.

pub mod attachment;
pub mod bridge;
pub mod naming;

pub use attachment::{Attachment, AttachmentError};
pub use bridge::{
    BridgeCore, BridgeInput, BridgeOutput, BridgeSettings, BridgeSettingsError, BridgeStats,
    BridgeVehicleReport, OdometryRefusal,
};
pub use naming::{dds_type_name, ros_type_name, Graph, Naming, Qos, TopicKey};
