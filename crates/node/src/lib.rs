//! What every service shares to run on Zenoh (DESIGN §4): the fleet host,
//! the one generic driver, and their building blocks.
//!
//! - [`host`]: the [`FleetHost`], a sans-IO state machine that decides
//!   which vehicles a service instance serves and when it answers them
//!   (lists, `'*'` and prefixes, standby takeover and yielding).
//! - [`driver`]: the generic async driver that runs any [`Service`]'s cores
//!   on a session: per-vehicle subscriptions, the cores' timers, tokens,
//!   model queries, statuses.
//! - [`net`]: the Zenoh command-line block of every service, opening the
//!   session, [`put`] of one message.
//! - [`fleet`]: vehicle options, waiting for tokens, declared keys and
//!   publishers at the loop's priorities, statuses, model queries.
//! - [`dispatch`]: the one rule for handling a sample on the thread that
//!   delivers it, and the mailbox of a worker thread.
//! - [`shutdown`]: signals, the [`Shutdown`] many services wait on,
//!   closing the session, [`serve`] (one service in its own session).
//! - [`signing`]: Ed25519 model signatures (the identifier signs, a
//!   controller verifies).
//! - [`NodeError`]: the one error of all of them, the Zenoh cause kept.

pub mod dispatch;
pub mod driver;
mod error;
pub mod fleet;
pub mod host;
pub mod net;
pub mod shutdown;
pub mod signing;
pub mod traffic;

pub use driver::{
    DriverSettings, Emit, Hear, HearKey, Lane, Made, Sample, Say, Service, Vehicle, When,
};
pub use error::{chain, NodeError};
pub use fleet::{Traffic, VehicleArgs};
pub use host::{FleetHost, HostAction, HostEvent, HostSettings};
pub use net::{put, Mode, ZenohArgs};
pub use shutdown::{serve, shutdown_pair, Shutdown, Trigger};
