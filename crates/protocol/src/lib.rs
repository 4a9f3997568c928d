//! The wire shared by every auvtwin service, and the types all of them agree on.
//!
//! - [`keys`]: the key expressions under `auv/{vehicle}/`.
//! - [`messages`]: every payload, JSON with a `schema` version; [`encode`] and
//!   [`decode`] are the only codec entry points.
//! - [`net`]: the Zenoh command-line block of every service and session set-up.
//! - [`limits`]: actuator bounds on `s` and `Δs`, shared by twin and controller.

mod counters;
mod histogram;
pub mod keys;
mod limits;
mod messages;
pub mod net;

pub use counters::{status_msg, Counters};
pub use histogram::Histogram;
pub use limits::{Limits, LimitsError};
pub use messages::{
    decode, encode, CommandMode, DecodeError, EventMsg, Message, ModelMsg, ReferenceMsg, RpmMsg,
    StateMsg, StatusMsg, MAX_PAYLOAD, SCHEMA,
};
pub use net::{put, Mode, ZenohArgs};
