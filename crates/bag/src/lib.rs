//! Where vehicle data lives: ROS 2 bags and MCAP files.
//!
//! - [`ros2msg`]: ROS 2 message definitions and the CDR reader that takes
//!   one numeric field out of a message by its dotted path.
//! - [`read_series`]: the (time, value) series of `TOPIC:FIELD`s in a bag
//!   (a `.mcap` or `.db3` file, or a rosbag2 folder of either storage).
//! - [`builtin`]: the definitions of the message types known without a
//!   schema (odometry, twists, `Float64`, `Float32`).
//! - [`resample`]: two series at their own rates onto one uniform grid,
//!   split into episodes at gaps, as `fit` takes them.
//! - [`Recorder`] and [`read_recording`]: recordings of the wire (JSON
//!   payloads on their keys) that `record` writes and `replay` reads.

mod bag;
mod builtin;
mod record;
mod resample;
pub mod ros2msg;
mod sqlite;
pub mod synthetic;

pub use bag::{
    bag_files, read_series, BagError, BagOptions, Series, Storage, TimeSource, TopicField,
};
pub use builtin::{builtin, builtin_definition, builtin_types};
pub use record::{read_recording, RecordError, RecordSummary, Recorded, Recorder, SchemaFor};
pub use resample::{median_period, resample, Resampled};
