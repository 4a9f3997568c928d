//! The Zenoh building blocks of the driver and the tools: the vehicle
//! options, waiting for services' tokens, declared keys and publishers at
//! the loop's priorities, spread-out statuses, model queries.

use std::collections::HashMap;
use std::time::Duration;

use auvtwin_domain::vehicle_hash;
use auvtwin_wire::keys::{self, Vehicles};
use auvtwin_wire::{Role, StatusMsg};

use crate::NodeError;

/// The vehicles a service serves, as every service takes them.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct VehicleArgs {
    /// One vehicle: every key is under auv/{vehicle}/ (default auv1).
    #[arg(long, value_name = "ID", conflicts_with = "vehicles")]
    pub vehicle: Option<String>,
    /// Vehicles served: ids separated by commas, each with at most one brace
    /// range, e.g. 'auv{1..100}' or 'a1,b{1..3}'; '*' serves every vehicle
    /// whose twin is alive, as they join and leave (not for the twin).
    #[arg(long, value_name = "SPEC")]
    pub vehicles: Option<String>,
}

impl VehicleArgs {
    /// One vehicle.
    pub fn one(v: &str) -> Self {
        VehicleArgs {
            vehicle: Some(v.to_string()),
            vehicles: None,
        }
    }

    /// The set these options name (default: `auv1`).
    pub fn resolve(&self) -> Result<Vehicles, NodeError> {
        let bad = |flag: &'static str| move |source| NodeError::Vehicles { flag, source };
        match (&self.vehicle, &self.vehicles) {
            (_, Some(spec)) => Vehicles::parse(spec).map_err(bad("--vehicles")),
            (Some(v), None) => Vehicles::one(v).map_err(bad("--vehicle")),
            (None, None) => Ok(Vehicles::List(vec!["auv1".into()])),
        }
    }
}

/// The vehicles among `wanted` that have a live token of `role` (an
/// active instance's or a standby's that serves; not the pending token of
/// one still looking for standbys), waited for until all have one and no
/// instance is still about to take one (below), or `wait` has passed. One liveliness subscriber per vehicle, with its
/// history: the tokens come once, as they appear, where a query per
/// missing vehicle every quarter second made a 1000-vehicle twin's router
/// match 4 000 token queries a second against the fleet's tokens (and a
/// service whose identity reads only its own vehicles asks no wider).
pub async fn wait_alive(
    session: &zenoh::Session,
    role: Role,
    wanted: &[String],
    wait: Duration,
) -> Alive {
    use crate::host::HostEvent;
    let until = tokio::time::Instant::now() + wait;
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<(String, bool)>();
    let mut watches = Vec::with_capacity(wanted.len());
    for v in wanted {
        let expr = format!("{}/**", keys::alive(v, role));
        let tx = tx.clone();
        let declared = watch_tokens(session, &expr, move |key, up| {
            let _ = tx.send((key.to_string(), up));
        })
        .await;
        match declared {
            Ok(w) => watches.push(w),
            Err(e) => tracing::warn!(%expr, error = %e, "cannot watch the tokens"),
        }
    }
    drop(tx);
    // Each vehicle's live tokens of the role (one may have several: an
    // active instance's and standbys'), and those of instances still
    // about to answer it. A vehicle is waited for until it has the one and
    // not the other: an instance withdraws its pending token as it takes
    // the vehicle, and a thousand withdrawn at once keep a router busy for
    // seconds; a loop started before they are through has its first
    // commands queued behind them.
    let mut live: HashMap<String, std::collections::HashSet<String>> = HashMap::new();
    let mut pending: HashMap<String, std::collections::HashSet<String>> = HashMap::new();
    let has = |m: &HashMap<String, std::collections::HashSet<String>>, v: &str| {
        m.get(v).is_some_and(|t| !t.is_empty())
    };
    while !wanted.iter().all(|v| has(&live, v) && !has(&pending, v)) {
        let Ok(Some((key, up))) = tokio::time::timeout_at(until, rx.recv()).await else {
            break;
        };
        let tokens = match crate::driver::presence(role, &key, true) {
            Some(HostEvent::ActiveUp(v) | HostEvent::StandbyUp { vehicle: v, .. }) => {
                live.entry(v).or_default()
            }
            Some(HostEvent::PendingUp { vehicle: v, .. }) => pending.entry(v).or_default(),
            _ => continue,
        };
        if up {
            tokens.insert(key);
        } else {
            tokens.remove(&key);
        }
    }
    drop(pending);
    let found = (live.into_iter())
        .filter(|(_, t)| !t.is_empty())
        .map(|(v, _)| v)
        .collect();
    Alive { found, watches }
}

/// A liveliness subscriber of `expr` with its history (the tokens alive
/// now, then each as it comes): `on(key, up)` for a token that appears
/// (`up`) or leaves.
pub(crate) async fn watch_tokens(
    session: &zenoh::Session,
    expr: &str,
    on: impl Fn(&str, bool) + Send + Sync + 'static,
) -> zenoh::Result<zenoh::pubsub::Subscriber<()>> {
    session
        .liveliness()
        .declare_subscriber(expr.to_string())
        .history(true)
        .callback(move |s| {
            on(
                s.key_expr().as_str(),
                s.kind() == zenoh::sample::SampleKind::Put,
            )
        })
        .await
}

/// The vehicles [`wait_alive`] found, and its watches. Dropping them
/// undeclares a liveliness subscriber per vehicle, and the router checks
/// each against the fleet's tokens: a twin keeps them to the end of its
/// run, not to drop a thousand of them at its first step.
pub struct Alive {
    pub found: std::collections::HashSet<String>,
    pub watches: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl std::fmt::Debug for Alive {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Alive")
            .field("found", &self.found.len())
            .field("watches", &self.watches.len())
            .finish()
    }
}

impl Alive {
    pub fn contains(&self, vehicle: &str) -> bool {
        self.found.contains(vehicle)
    }
}

/// Declares one vehicle's key to the session (and its peers): samples on it
/// are then routed by a cached route and sent under a short numeric id,
/// instead of matching the key against every subscription of the fleet on
/// each message.
pub async fn declare_key(
    session: &zenoh::Session,
    key: String,
) -> Result<zenoh::key_expr::KeyExpr<'static>, NodeError> {
    session
        .declare_keyexpr(key.clone())
        .await
        .map_err(NodeError::zenoh("declaring the key", key))
}

/// What a publisher carries, which sets its Zenoh priority: the loop's
/// states and commands go ahead of models, statuses last, in every queue on
/// the way (a burst of models never delays a command).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Traffic {
    /// States and commands: `InteractiveHigh`.
    Loop,
    /// Models: `DataLow`.
    Model,
    /// Statuses: `Background`.
    Status,
}

impl Traffic {
    pub fn priority(self) -> zenoh::qos::Priority {
        match self {
            Traffic::Loop => zenoh::qos::Priority::InteractiveHigh,
            Traffic::Model => zenoh::qos::Priority::DataLow,
            Traffic::Status => zenoh::qos::Priority::Background,
        }
    }
}

/// Declares the publisher of one vehicle's key (the key declared first, see
/// [`declare_key`]).
pub async fn publisher(
    session: &zenoh::Session,
    key: String,
    traffic: Traffic,
    congestion: zenoh::qos::CongestionControl,
    encoding: zenoh::bytes::Encoding,
) -> Result<zenoh::pubsub::Publisher<'static>, NodeError> {
    let ke = declare_key(session, key.clone()).await?;
    session
        .declare_publisher(ke)
        .encoding(encoding)
        .priority(traffic.priority())
        .congestion_control(congestion)
        .await
        .map_err(NodeError::zenoh("declaring the publisher", key))
}

/// Ticks of the status timer per status period.
const STATUS_SLICES: u64 = 20;

/// Spreads a fleet's statuses over the status period: the timer ticks
/// [`STATUS_SLICES`] times a period, and each vehicle's status goes out on
/// the tick its id falls on, so a thousand vehicles' statuses are not one
/// burst beside the loop's traffic.
#[derive(Debug)]
pub struct StatusClock {
    interval: tokio::time::Interval,
    n: u64,
}

/// The vehicles whose status is due on one tick of a [`StatusClock`].
#[derive(Debug, Clone, Copy)]
pub struct StatusSlice {
    index: u64,
}

impl StatusClock {
    pub fn new(period: Duration) -> Self {
        let mut interval = tokio::time::interval(period / STATUS_SLICES as u32);
        interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        StatusClock { interval, n: 0 }
    }

    /// Waits for the next tick.
    pub async fn tick(&mut self) -> StatusSlice {
        self.interval.tick().await;
        self.n += 1;
        StatusSlice {
            index: self.n % STATUS_SLICES,
        }
    }
}

impl StatusSlice {
    /// Whether `vehicle`'s status is due now.
    pub fn includes(&self, vehicle: &str) -> bool {
        vehicle_hash(vehicle) % STATUS_SLICES == self.index
    }
}

/// The status publishers of one service, one per vehicle, declared on first
/// use (a declared key is routed without matching it against the fleet's
/// keys on every message). Statuses go out at priority `Background`.
#[derive(Debug)]
pub struct Statuses {
    role: Role,
    publishers: HashMap<String, zenoh::pubsub::Publisher<'static>>,
}

impl Statuses {
    pub fn new(role: Role) -> Self {
        Statuses {
            role,
            publishers: HashMap::new(),
        }
    }

    /// Declares the status publisher of `vehicle` (once). A service
    /// declares those of the vehicles it starts with before it declares its
    /// tokens: a fleet's publishers declared on the first status instead
    /// would load the router for the loop's first second (1000 vehicles: up
    /// to 75 ms state→command then). A failure is logged; `put` retries.
    pub async fn declare(&mut self, session: &zenoh::Session, vehicle: &str) {
        if self.publishers.contains_key(vehicle) {
            return;
        }
        match publisher(
            session,
            keys::status(vehicle, self.role),
            Traffic::Status,
            zenoh::qos::CongestionControl::Drop,
            zenoh::bytes::Encoding::APPLICATION_JSON,
        )
        .await
        {
            Ok(p) => {
                self.publishers.insert(vehicle.to_string(), p);
            }
            Err(e) => tracing::warn!(error = %crate::error::chain(&e), "status publisher"),
        }
    }

    /// Puts `st` on `auv/{vehicle}/status/{service}`; a failure is logged.
    pub async fn put(&mut self, session: &zenoh::Session, vehicle: &str, st: &StatusMsg) {
        self.declare(session, vehicle).await;
        if let Some(p) = self.publishers.get(vehicle) {
            match auvtwin_wire::encode(st) {
                Ok(bytes) => {
                    if let Err(e) = p.put(bytes).await {
                        tracing::warn!(key = %p.key_expr(), error = %e, "status put failed");
                    }
                }
                Err(e) => tracing::error!(key = %p.key_expr(), error = %e, "status not sent"),
            }
        }
    }

    /// Forgets a vehicle that left.
    pub fn remove(&mut self, vehicle: &str) {
        self.publishers.remove(vehicle);
    }
}

/// Who answers model queries, and so on which key the replies go.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelSource {
    /// The identifier that made the model: replies on `auv/{v}/model`.
    Identifier,
    /// A service holding a model it was given (a controller): replies on
    /// `auv/{v}/model/held`, which access control keeps apart from the
    /// identifier's key.
    Held,
}

impl ModelSource {
    /// The key a reply for `v` goes on.
    pub fn reply_key(self, v: &str) -> String {
        match self {
            ModelSource::Identifier => keys::model(v),
            ModelSource::Held => keys::model_held(v),
        }
    }
}

/// Asks every other session's model queryable on `key`
/// ([`keys::model_query`] of a vehicle, or [`keys::EVERY_MODEL_QUERY`]) and
/// collects the replies as (key, payload); a query that
/// fails is logged and gives none.
pub async fn ask_models(
    session: &zenoh::Session,
    key: &str,
    timeout: Duration,
) -> Vec<(String, Vec<u8>)> {
    let mut got = Vec::new();
    match session
        .get(key)
        .target(zenoh::query::QueryTarget::All)
        // Never this session's own queryable: an identifier asking for the
        // held models at start answered its own query (every vehicle's
        // model encoded for nothing).
        .allowed_destination(zenoh::sample::Locality::Remote)
        // Every reply, not one per key: a hostile responder's reply on the
        // held key must not hide a controller's genuine one (each is checked
        // by the service, the newest it trusts taken).
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(timeout)
        .await
    {
        Ok(replies) => {
            while let Ok(reply) = replies.recv_async().await {
                if let Ok(sample) = reply.result() {
                    got.push((
                        sample.key_expr().as_str().to_string(),
                        sample.payload().to_bytes().to_vec(),
                    ));
                }
            }
        }
        Err(e) => tracing::warn!(key, error = %e, "model query failed"),
    }
    got
}

/// As [`ask_models`], each reply pushed to `mailbox` as it arrives, as a
/// sample of `port` (the call returns once the query is out).
pub async fn ask_models_into(
    session: &zenoh::Session,
    key: &zenoh::key_expr::KeyExpr<'static>,
    timeout: Duration,
    mailbox: &std::sync::Arc<crate::dispatch::Mailbox>,
    port: u8,
) {
    let mailbox = mailbox.clone();
    let asked = session
        .get(key)
        .target(zenoh::query::QueryTarget::All)
        // Never this session's own queryable: an identifier asking for the
        // held models at start answered its own query (every vehicle's
        // model encoded for nothing).
        .allowed_destination(zenoh::sample::Locality::Remote)
        // Every reply, not one per key: a hostile responder's reply on the
        // held key must not hide a controller's genuine one (each is checked
        // by the service, the newest it trusts taken).
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(timeout)
        .callback(move |reply| {
            if let Ok(sample) = reply.result() {
                mailbox.push_parts(
                    sample.key_expr().as_str(),
                    &[&[port], &sample.payload().to_bytes()],
                );
            }
        })
        .await;
    if let Err(e) = asked {
        tracing::warn!(%key, error = %e, "model query failed");
    }
}
