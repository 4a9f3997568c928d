//! What the four services' Zenoh drivers share, so that a driver holds only
//! its own routing (DESIGN §4):
//!
//! - [`net`]: the Zenoh command-line block of every service, opening the
//!   session, [`put`] of one message.
//! - [`fleet`]: vehicle options, presence, per-vehicle liveliness tokens and
//!   publishers, the status publisher, the model query/reply helpers.
//! - [`membership`]: the vehicles a controller or identifier serves as twins
//!   come and go and, in standby, as other instances leave.
//! - [`dispatch`]: how a driver hands samples to its cores (one rule, shared
//!   session or not) and the mailbox of its worker thread.
//! - [`shutdown`]: signals, closing the session, [`serve`] (one service in
//!   its own session).
//! - [`signing`]: Ed25519 model signatures (the identifier signs, a
//!   controller verifies).
//! - [`fault`]: the fault-injection points of the fault tests.
//! - [`NodeError`]: the one error of all of them, the Zenoh cause kept.

pub mod dispatch;
mod error;
pub mod fault;
pub mod fleet;
pub mod membership;
pub mod net;
pub mod shutdown;
pub mod signing;

pub use error::{chain, NodeError};
pub use fleet::{Presence, VehicleArgs};
pub use membership::{Change, Membership};
pub use net::{put, Mode, ZenohArgs};
pub use shutdown::serve;
