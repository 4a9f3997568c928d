//! The `auvtwin` command line: experiments and launchers over the service crates.
//!
//! - [`identify`]: the identification experiment of `auvtwin fit`.
//! - [`closed_loop`]: the offline closed loop of `auvtwin sim`.
//! - [`demo`]: every service in one process over one loopback Zenoh peer.
//! - [`bench`]: loop and per-step MPC figures for `auvtwin bench`.
//! - [`scenario`]: scenario files for `auvtwin demo --scenario`.
//! - [`progress`]: progress bars and spinners on stderr.
//! - [`wire_tools`]: `echo`, `status` and `set-reference` on a running system.

pub mod bench;
pub mod closed_loop;
pub mod demo;
pub mod host;
pub mod identify;
pub mod mission;
pub mod progress;
pub mod scenario;
pub mod wire_tools;
