//! Which vehicles a controller or an identifier serves, as they change: the
//! listed ones or every live twin's (`'*'`), and in standby the ones no
//! other instance of the service holds. The driver keeps its own slots; this
//! keeps the tokens and the presence watches and says what changed.

use std::collections::HashSet;
use std::time::Duration;

use auvtwin_wire::Vehicles;

use crate::fleet::{self, Presence, Tokens, Watch};
use crate::NodeError;

/// How long a standby looks for the tokens of the vehicles another instance
/// already serves before it takes any on.
const STANDBY_LOOK: Duration = Duration::from_millis(300);

/// A change of the vehicles served.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Change {
    /// `'*'`: twins appeared (`joined`) and left (`left`); every event
    /// already queued is folded in, so joins come in one batch.
    Twins {
        joined: Vec<String>,
        left: Vec<String>,
    },
    /// Standby: the other instance serving `0` has gone; this one may take
    /// the vehicle over (its slot, if any, becomes active).
    Freed(String),
}

/// The vehicles of one service and its liveliness tokens.
#[derive(Debug)]
pub struct Membership {
    tokens: Tokens,
    /// Standby: vehicles another instance of the service holds.
    others: HashSet<String>,
    peers: Option<Watch>,
    twins: Option<Watch>,
}

impl Membership {
    /// Starts watching: in standby, the tokens of other instances of
    /// `service` (those alive now are known when this returns); with `'*'`,
    /// the twins' tokens. No token of this service is declared yet.
    pub async fn start(
        session: &zenoh::Session,
        service: &str,
        vehicles: &Vehicles,
        standby: bool,
    ) -> Result<Self, NodeError> {
        let mut others = HashSet::new();
        let mut peers = None;
        if standby {
            let watch = fleet::watch_presence(session, service).await?;
            let wanted = vehicles.list().map(<[String]>::to_vec).unwrap_or_default();
            others = fleet::wait_alive(session, service, &wanted, STANDBY_LOOK).await;
            peers = Some(watch);
        }
        let twins = match vehicles {
            Vehicles::Alive => Some(fleet::watch_presence(session, "twin").await?),
            Vehicles::List(_) => None,
        };
        Ok(Membership {
            tokens: Tokens::new(service),
            others,
            peers,
            twins,
        })
    }

    /// Whether another instance holds `v` (a standby's slot for it starts
    /// inactive).
    pub fn held_elsewhere(&self, v: &str) -> bool {
        self.others.contains(v)
    }

    /// Declares this service's token for `v`: it serves the vehicle now.
    pub async fn serve(&mut self, session: &zenoh::Session, v: &str) -> Result<(), NodeError> {
        self.tokens.declare(session, v).await
    }

    /// Withdraws the token of `v` (its twin left).
    pub fn leave(&mut self, v: &str) {
        self.tokens.remove(v);
    }

    /// The next change (never, for a list without standby). Cancel-safe: an
    /// event is taken off its channel only when it is acted on.
    pub async fn next(&mut self) -> Change {
        loop {
            tokio::select! {
                biased;
                ev = fleet::next(&mut self.peers) => match ev {
                    Some(Presence::Joined(v)) => {
                        if !self.tokens.contains(&v) {
                            self.others.insert(v);
                        }
                    }
                    Some(Presence::Left(v)) => {
                        if self.others.remove(&v) {
                            return Change::Freed(v);
                        }
                    }
                    None => self.peers = None,
                },
                ev = fleet::next(&mut self.twins) => match ev {
                    Some(first) => {
                        let (joined, left) = fleet::drain_presence(first, &mut self.twins);
                        return Change::Twins { joined, left };
                    }
                    None => self.twins = None,
                },
            }
        }
    }
}
