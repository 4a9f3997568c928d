//! The wire shared by every auvtwin service, and the types all of them agree on.
//!
//! - [`keys`]: the key expressions under `auv/{vehicle}/`.
//! - [`messages`]: every payload, JSON with a `schema` version; [`encode`] and
//!   [`decode`] are the only codec entry points.
//! - [`net`]: the Zenoh command-line block of every service and session set-up.
//! - [`limits`]: actuator bounds on `s` and `Δs`, shared by twin and controller.
//! - [`dispatch`]: how a driver hands samples to its cores (one rule, shared
//!   session or not) and the mailbox of its worker thread.
//! - [`fleet`]: vehicle options, presence, per-vehicle tokens and publishers.

mod counters;
pub mod dispatch;
pub mod fault;
pub mod fleet;
mod histogram;
pub mod keys;
mod limits;
mod messages;
pub mod model_file;
pub mod net;

pub use counters::{status_msg, Counters};
pub use fleet::{Presence, VehicleArgs};
pub use histogram::Histogram;
pub use keys::{Key, VehicleError, Vehicles};
pub use limits::{Limits, LimitsError};
pub use messages::{
    decode, encode, CheckError, CommandMode, DecodeError, EventMsg, Message, ModelMsg,
    ReferenceMsg, RpmMsg, StateMsg, StatusMsg, MAX_ABS_PROPELLER, MAX_ABS_SPEED, MAX_PAYLOAD,
    MAX_WIRE_INT, SCHEMA,
};
pub use model_file::{
    model_file_bytes, parse_model, read_model_file, write_model_file, ModelFileError,
};
pub use net::{put, Mode, ZenohArgs};
