//! The wire shared by every auvtwin service: what goes on it and how it is
//! read, with no Zenoh, no runtime and no command line (DESIGN §4).
//!
//! - [`keys`]: the key expressions under `auv/{vehicle}/`, parsed to a typed
//!   [`Key`], and vehicle lists ([`Vehicles`]).
//! - messages: every payload, JSON with a `schema` version; [`encode`] and
//!   [`decode`] are the only codec entry points, [`Message::check`] their
//!   validation.
//! - [`model_file`]: the one reader and writer of model files (a bare model,
//!   a `model` wire payload, an identifier history file).
//! - counters and the [`Histogram`] that the services' reports share.

mod counters;
mod histogram;
pub mod keys;
mod messages;
pub mod model_file;
mod schemas;

pub use counters::{status_msg, Counters};
pub use histogram::Histogram;
pub use keys::{Key, VehicleError, Vehicles};
pub use messages::{
    decode, decode_for, encode, signed_bytes, CheckError, CommandMode, DecodeError, EventMsg,
    Message, ModelMsg, ModelSignature, ReferenceMsg, RpmMsg, StateMsg, StatusMsg,
    MAX_ABS_PROPELLER, MAX_ABS_SPEED, MAX_PAYLOAD, MAX_SMALL_PAYLOAD, MAX_WIRE_INT, SCHEMA,
};
pub use model_file::{
    model_file_bytes, parse_model, read_model_file, write_model_file, ModelFileError,
};
pub use schemas::{json_schema, KINDS};
