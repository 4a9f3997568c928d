//! What every service's driver shares for a fleet: the vehicle options,
//! presence (which vehicles have a live twin, which have a live controller),
//! per-vehicle liveliness tokens and publishers.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use tokio::sync::mpsc;

use auvtwin_domain::vehicle_hash;
use auvtwin_wire::keys::{self, Vehicles};
use auvtwin_wire::StatusMsg;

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

/// A vehicle whose token appeared or disappeared.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Presence {
    Joined(String),
    Left(String),
}

/// Watches liveliness `auv/*/alive/{service}` (tokens already there first):
/// every appearance and disappearance, in order, on the returned channel.
pub async fn watch_presence(session: &zenoh::Session, service: &str) -> Result<Watch, NodeError> {
    let (tx, rx) = mpsc::unbounded_channel();
    let sub = session
        .liveliness()
        .declare_subscriber(keys::every_alive(service))
        .history(true)
        .callback(move |sample| {
            let Some(k) = keys::parse(sample.key_expr().as_str()) else {
                return;
            };
            let ev = match sample.kind() {
                zenoh::sample::SampleKind::Put => Presence::Joined(k.vehicle.to_string()),
                zenoh::sample::SampleKind::Delete => Presence::Left(k.vehicle.to_string()),
            };
            let _ = tx.send(ev);
        })
        .await
        .map_err(NodeError::zenoh(
            "watching liveliness",
            keys::every_alive(service),
        ))?;
    Ok((sub, rx))
}

/// The vehicles among `wanted` that have a live `service` token, asked until
/// all have one or `wait` has passed.
pub async fn wait_alive(
    session: &zenoh::Session,
    service: &str,
    wanted: &[String],
    wait: Duration,
) -> std::collections::HashSet<String> {
    let until = Instant::now() + wait;
    let mut found = std::collections::HashSet::new();
    loop {
        if let Ok(replies) = session
            .liveliness()
            .get(keys::every_alive(service))
            .timeout(Duration::from_millis(200))
            .await
        {
            while let Ok(reply) = replies.recv_async().await {
                if let Ok(sample) = reply.result() {
                    if let Some(k) = keys::parse(sample.key_expr().as_str()) {
                        found.insert(k.vehicle.to_string());
                    }
                }
            }
        }
        if wanted.iter().all(|v| found.contains(v)) || Instant::now() >= until {
            return found;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Liveliness tokens `auv/{v}/alive/{service}`, one per vehicle served.
#[derive(Debug)]
pub struct Tokens {
    service: String,
    tokens: HashMap<String, zenoh::liveliness::LivelinessToken>,
}

impl Tokens {
    pub fn new(service: &str) -> Self {
        Tokens {
            service: service.to_string(),
            tokens: HashMap::new(),
        }
    }

    /// Declares the token of `v` (once).
    pub async fn declare(&mut self, session: &zenoh::Session, v: &str) -> Result<(), NodeError> {
        if self.tokens.contains_key(v) {
            return Ok(());
        }
        let t = session
            .liveliness()
            .declare_token(keys::alive(v, &self.service))
            .await
            .map_err(NodeError::zenoh(
                "declaring the token",
                keys::alive(v, &self.service),
            ))?;
        self.tokens.insert(v.to_string(), t);
        Ok(())
    }

    /// Undeclares the token of `v`, if any.
    pub fn remove(&mut self, v: &str) {
        self.tokens.remove(v);
    }

    pub fn contains(&self, v: &str) -> bool {
        self.tokens.contains_key(v)
    }

    pub fn len(&self) -> usize {
        self.tokens.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tokens.is_empty()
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
/// [`declare_key`]), encoding `application/json`.
pub async fn publisher(
    session: &zenoh::Session,
    key: String,
    traffic: Traffic,
    congestion: zenoh::qos::CongestionControl,
) -> Result<zenoh::pubsub::Publisher<'static>, NodeError> {
    let ke = declare_key(session, key.clone()).await?;
    session
        .declare_publisher(ke)
        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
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
    service: String,
    publishers: HashMap<String, zenoh::pubsub::Publisher<'static>>,
}

impl Statuses {
    pub fn new(service: &str) -> Self {
        Statuses {
            service: service.to_string(),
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
            keys::status(vehicle, &self.service),
            Traffic::Status,
            zenoh::qos::CongestionControl::Drop,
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

    /// Puts the status of each vehicle served that is due now (every one,
    /// `stopping`, when `due` is None).
    pub async fn put_due<S: Served>(
        &mut self,
        session: &zenoh::Session,
        slots: &[std::sync::Arc<S>],
        due: Option<StatusSlice>,
        uptime_s: f64,
    ) {
        let state = if due.is_some() { "running" } else { "stopping" };
        for slot in slots {
            let v = slot.vehicle();
            if !slot.serving() || due.is_some_and(|d| !d.includes(v)) {
                continue;
            }
            let st = slot.status(state, uptime_s);
            self.put(session, v, &st).await;
        }
    }
}

/// A driver's slot for one vehicle, as the status loop sees it.
pub trait Served {
    fn vehicle(&self) -> &str;
    /// Whether this service serves the vehicle now (a standby does not).
    fn serving(&self) -> bool;
    fn status(&self, state: &str, uptime_s: f64) -> StatusMsg;
}

/// A presence watch: its subscriber and the events it sends.
pub type Watch = (
    zenoh::pubsub::Subscriber<()>,
    mpsc::UnboundedReceiver<Presence>,
);

/// The next event of `watch` (never, without one): for `select!` loops.
pub async fn next(watch: &mut Option<Watch>) -> Option<Presence> {
    match watch {
        Some((_, rx)) => rx.recv().await,
        None => std::future::pending().await,
    }
}

/// A driver's per-vehicle state, by vehicle id: read by the callbacks,
/// changed as vehicles join and leave.
#[derive(Debug)]
pub struct Slots<S> {
    map: std::sync::RwLock<HashMap<String, std::sync::Arc<S>>>,
}

impl<S> Default for Slots<S> {
    fn default() -> Self {
        Slots {
            map: std::sync::RwLock::new(HashMap::new()),
        }
    }
}

impl<S> Slots<S> {
    pub fn get(&self, v: &str) -> Option<std::sync::Arc<S>> {
        self.map
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .get(v)
            .cloned()
    }

    /// Every slot, in order of vehicle id.
    pub fn all(&self) -> Vec<(String, std::sync::Arc<S>)> {
        let mut v: Vec<(String, std::sync::Arc<S>)> = self
            .map
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .map(|(k, s)| (k.clone(), s.clone()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    pub fn insert(&self, v: &str, slot: std::sync::Arc<S>) {
        self.map
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .insert(v.to_string(), slot);
    }

    pub fn remove(&self, v: &str) -> Option<std::sync::Arc<S>> {
        self.map
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .remove(v)
    }
}

/// The newest model payload a service holds for each vehicle, to answer
/// model queries with.
pub trait HeldModels: Send + Sync + 'static {
    /// The vehicles a query `asked` (a key expression) may cover, with
    /// their held payload, if any.
    fn held(
        &self,
        asked: &zenoh::key_expr::KeyExpr<'_>,
    ) -> Vec<(String, Option<zenoh::bytes::ZBytes>)>;
    /// A reply went out for `vehicle`.
    fn answered(&self, vehicle: &str);
}

/// The vehicles a query on `asked` names: a query on one vehicle's model
/// keys (`auv/{v}/model`, `auv/{v}/model/**`, …) names that vehicle;
/// anything else may cover every vehicle.
pub fn asked_vehicle<'a>(asked: &'a zenoh::key_expr::KeyExpr<'_>) -> Option<&'a str> {
    keys::parse(asked.as_str())
        .filter(|k| k.kind == "model")
        .map(|k| k.vehicle)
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
    fn reply_key(self, v: &str) -> String {
        match self {
            ModelSource::Identifier => keys::model(v),
            ModelSource::Held => keys::model_held(v),
        }
    }

    fn declared(self) -> String {
        self.reply_key("*")
    }
}

/// A declared model queryable: its queries are answered on a task of this
/// process's runtime; dropping it stops the task and undeclares it.
#[derive(Debug)]
pub struct ModelQueryable {
    task: tokio::task::JoinHandle<()>,
}

impl Drop for ModelQueryable {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// Queries waiting for their replies; beyond this many a query is refused
/// (its querier gets no reply and times out) and logged.
const QUERIES_PENDING: usize = 1024;

/// Declares the model queryable of `source` (`auv/*/model` or
/// `auv/*/model/held`): each query is answered, for every vehicle it
/// covers, with the model `holder` holds (the payload as published).
///
/// The replies are put from a task of this process's runtime, never from
/// Zenoh's receiving thread: one query for `auv/*/model` of a large fleet
/// is megabytes of replies, and a put that waits for queue room on that
/// thread could hold the very thread that drains the queue (with the
/// runtimes handed over to rx, `--handover`).
pub async fn model_queryable(
    session: &zenoh::Session,
    source: ModelSource,
    holder: std::sync::Arc<dyn HeldModels>,
) -> Result<ModelQueryable, NodeError> {
    let (tx, mut rx) = tokio::sync::mpsc::channel::<zenoh::query::Query>(QUERIES_PENDING);
    let queryable = session
        .declare_queryable(source.declared())
        .callback(move |query| {
            if let Err(e) = tx.try_send(query) {
                tracing::warn!(
                    key = %source.declared(),
                    pending = QUERIES_PENDING,
                    error = %e,
                    "model query refused: too many pending"
                );
            }
        })
        .await
        .map_err(NodeError::zenoh(
            "declaring the queryable",
            source.declared(),
        ))?;
    let task = tokio::spawn(async move {
        let _queryable = queryable;
        while let Some(query) = rx.recv().await {
            let asked = query.key_expr().clone();
            for (v, payload) in holder.held(&asked) {
                let Some(p) = payload else { continue };
                let Ok(ke) = zenoh::key_expr::KeyExpr::new(source.reply_key(&v)) else {
                    continue;
                };
                if !asked.intersects(&ke) {
                    continue;
                }
                match query
                    .reply(ke, p)
                    .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                    .await
                {
                    Ok(()) => holder.answered(&v),
                    Err(e) => tracing::warn!(vehicle = %v, error = %e, "model query reply failed"),
                }
            }
        }
    });
    Ok(ModelQueryable { task })
}

/// Asks every model queryable on `key` ([`keys::model_query`] of a vehicle,
/// or [`keys::EVERY_MODEL_QUERY`]) and collects the replies as (key, payload); a query that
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

/// As [`ask_models`], each reply pushed to `mailbox` as it arrives (the
/// call returns once the query is out).
pub async fn ask_models_into(
    session: &zenoh::Session,
    key: &str,
    timeout: Duration,
    mailbox: &std::sync::Arc<crate::dispatch::Mailbox>,
) {
    let mailbox = mailbox.clone();
    let asked = session
        .get(key)
        .target(zenoh::query::QueryTarget::All)
        .timeout(timeout)
        .callback(move |reply| {
            if let Ok(sample) = reply.result() {
                mailbox.push(sample.key_expr().as_str(), &sample.payload().to_bytes());
            }
        })
        .await;
    if let Err(e) = asked {
        tracing::warn!(key, error = %e, "model query failed");
    }
}

/// Subscribes to `auv/*/{kind}`, copying every sample into `mailbox` (for
/// work that must stay off the loop's path).
pub async fn into_mailbox(
    session: &zenoh::Session,
    kind: &str,
    mailbox: &std::sync::Arc<crate::dispatch::Mailbox>,
) -> Result<zenoh::pubsub::Subscriber<()>, NodeError> {
    let mailbox = mailbox.clone();
    session
        .declare_subscriber(keys::every(kind))
        .callback(move |sample| {
            mailbox.push(sample.key_expr().as_str(), &sample.payload().to_bytes())
        })
        .await
        .map_err(NodeError::zenoh("subscribing", keys::every(kind)))
}

/// Presence events folded in order: the vehicles that joined (and have not
/// left again) and those that left (and have not come back).
pub fn fold_presence(events: impl IntoIterator<Item = Presence>) -> (Vec<String>, Vec<String>) {
    let (mut joined, mut left): (Vec<String>, Vec<String>) = (Vec::new(), Vec::new());
    for ev in events {
        match ev {
            Presence::Joined(v) => {
                left.retain(|x| x != &v);
                if !joined.contains(&v) {
                    joined.push(v);
                }
            }
            Presence::Left(v) => {
                if let Some(i) = joined.iter().position(|x| x == &v) {
                    joined.remove(i);
                } else if !left.contains(&v) {
                    left.push(v);
                }
            }
        }
    }
    (joined, left)
}

/// `first` and the events already queued behind it, folded
/// ([`fold_presence`]): a driver takes joins in one batch (one model query
/// for all).
pub fn drain_presence(first: Presence, watch: &mut Option<Watch>) -> (Vec<String>, Vec<String>) {
    let mut events = vec![first];
    if let Some((_, rx)) = watch.as_mut() {
        while let Ok(ev) = rx.try_recv() {
            events.push(ev);
        }
    }
    fold_presence(events)
}

/// Makes `vehicle`'s service known: its status publisher first, then, when
/// the service is `active` for it, its liveliness token. The token tells
/// the twin the service is ready for the vehicle, so it comes last.
pub async fn announce(
    session: &zenoh::Session,
    statuses: &mut Statuses,
    members: &mut crate::membership::Membership,
    vehicle: &str,
    active: bool,
) -> Result<(), NodeError> {
    statuses.declare(session, vehicle).await;
    if active {
        members.serve(session, vehicle).await?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn queued_presence_folds_in_order() {
        let j = |v: &str| Presence::Joined(v.into());
        let l = |v: &str| Presence::Left(v.into());
        // b comes and goes, c goes and comes back, d goes, e and a come.
        let (joined, left) = fold_presence([
            j("a"),
            j("b"),
            l("b"),
            l("c"),
            j("c"),
            l("d"),
            j("e"),
            j("a"),
        ]);
        assert_eq!(joined, ["a", "c", "e"]);
        assert_eq!(left, ["d"]);
    }
}
