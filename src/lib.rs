//! The `auvtwin` command line: experiments and launchers over the service crates.
//!
//! - [`identify`]: the identification experiment of `auvtwin fit`.
//! - [`closed_loop`]: the offline closed loop of `auvtwin sim`.

pub mod closed_loop;
pub mod identify;
