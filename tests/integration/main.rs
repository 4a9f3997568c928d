//! Integration tests over real Zenoh sessions: in one process on separate
//! sessions, and as separate OS processes of the built binary. Helpers are
//! in `support`.

mod acl;
mod bags;
mod drift;
mod faults;
mod fleet;
mod headline;
mod loops;
mod mission;
mod model_file;
mod netns;
mod partitions;
mod processes;
mod recording;
mod ros2;
mod security;
mod signing;
mod support;
mod watch;
mod wire_tools;
