//! The wire shared by every auvtwin service: what goes on it, how it is
//! read, and the shape of the logic on either side of it, with no Zenoh, no
//! runtime and no command line (DESIGN §4).
//!
//! - [`Kind`] and [`Role`]: the kinds of key and the services, as enums.
//! - [`keys`]: the key expressions under `auv/{vehicle}/`, parsed to a typed
//!   [`Key`], and vehicle sets ([`Vehicles`]).
//! - messages: every payload, JSON with a `schema` version; [`encode`] and
//!   [`decode`] are the only codec entry points, [`Message::check`] their
//!   validation.
//! - [`core`]: the sans-IO [`VehicleCore`] trait every service's
//!   per-vehicle logic implements, and its calling order.
//! - [`Stats`], [`stats!`] and [`Rejections`]: typed counters, the status
//!   payloads and fleet totals made from them.
//! - [`model_file`]: the one reader and writer of model files (a bare model,
//!   a `model` wire payload, an identifier history file).
//! - [`Histogram`]: timings in constant memory.

pub mod core;
mod histogram;
pub mod keys;
mod kind;
mod messages;
pub mod model_file;
mod schemas;
mod stats;

pub use crate::core::VehicleCore;
pub use histogram::{figure, Histogram};
pub use keys::{Key, VehicleError, Vehicles};
pub use kind::{Kind, Role, UnknownName};
pub use messages::{
    decode, decode_for, encode, encode_model, error_chain, signed_bytes, CheckError, CommandMode,
    DecodeError, DriftMsg, EncodeError, EventMsg, HealthIntervals, HealthMsg, Interval, Message,
    ModelMsg, ModelSignature, ModelView, ReferenceMsg, RpmMsg, StateMsg, StatusMsg,
    MAX_ABS_PROPELLER, MAX_ABS_SPEED, MAX_PAYLOAD, MAX_SMALL_PAYLOAD, MAX_WIRE_INT, SCHEMA,
};
pub use model_file::{
    model_file_bytes, parse_model, read_model_file, write_atomically, write_model_file,
    ModelFileError,
};
pub use schemas::{json_schema, KINDS};
pub use stats::{status_of, Rejections, Stats};
