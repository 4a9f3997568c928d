//! The `auvtwin` command line as a library: each command's arguments and
//! its `run` (in [`cli`]), and what they share; the binary only
//! dispatches, and the tests read the same arguments.
//!
//! - [`cli`]: one module per command, the shared argument groups.
//! - [`scenario`]: scenario files for `--scenario`.
//! - [`progress`]: progress bars and spinners on stderr.

pub mod cli;
pub mod progress;
pub mod scenario;
