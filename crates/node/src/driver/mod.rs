//! The one generic driver: it runs any [`Service`]'s per-vehicle cores on a
//! Zenoh session, carrying out what the [`FleetHost`] decides (which
//! vehicles to serve, when to answer them) and what each core asks
//! (publish, ask for models, hold a model for queries, stop).
//!
//! What it owns, so that a service is only decode → core → encode:
//! - subscriptions: per vehicle for a listed fleet, per kind with the
//!   vehicle prefix (`auv/a$*/state`) for `'*'` and `'a*'`, so a process
//!   hears only the vehicles it serves; each sample is handled in the
//!   callback that delivers it ([`Lane::Inline`], the dispatch rule of
//!   [`crate::dispatch`]) or on the service's worker thread
//!   ([`Lane::Worker`]: model builds, fits, plots);
//! - the cores' timers: one thread sleeps until the earliest deadline any
//!   core returned ([`VehicleCore::poll_timeout`]) and fires it;
//! - liveliness: the vehicles' sources (for `'*'`), the other instances of
//!   the service (for the standby rules), this instance's tokens;
//! - model queries: per-vehicle queryables answered from a task of the
//!   service's runtime, and the queries the cores ask for;
//! - statuses, spread over the status period.

use std::collections::{BinaryHeap, HashMap};
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, RwLock};
use std::time::{Duration, Instant};

use auvtwin_wire::{keys, Kind, Role, StatusMsg, VehicleCore, Vehicles};
use tokio::sync::mpsc;
use tracing::{info, warn};
use zenoh::Wait;

use crate::dispatch::{deliver, frame, set_thread_priority, Mailbox, Priority};
use crate::fleet::{self, StatusClock, Statuses, Traffic};
use crate::host::{FleetHost, HostAction, HostEvent, HostSettings};
use crate::NodeError;

mod asks;
mod context;
mod timers;
mod vehicle;
mod watch;

pub(crate) use watch::presence;

use asks::*;
use context::*;
use timers::*;
pub use vehicle::Vehicle;
use vehicle::*;
use watch::*;

/// Where a sample is handled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lane {
    /// In the callback that delivers it: the loop's path (a state answered
    /// with a command, a command stepping the plant).
    Inline,
    /// On the service's worker thread (decoding and building a model,
    /// fitting, plotting): never on the loop's path.
    Worker,
}

/// When a vehicle's samples are handled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum When {
    Always,
    /// Only while this instance answers the vehicle (a standby does not
    /// even decode them).
    Answering,
}

/// A key a service hears for a vehicle.
#[derive(Debug, Clone, PartialEq)]
pub enum HearKey {
    /// `auv/{v}/{kind}` (with a prefix set, one subscription for them all).
    Kind(Kind),
    /// Another key (a ROS 2 topic), subscribed per vehicle; `expected`
    /// are the keys its samples will carry (a topic's key with its type),
    /// declared so that their samples take a cached route instead of being
    /// matched against every subscription of the process.
    Key { key: String, expected: Vec<String> },
}

/// What a service hears for a vehicle, and how: `port` names it to the
/// service when a sample comes.
#[derive(Debug, Clone, PartialEq)]
pub struct Hear {
    pub port: u8,
    pub key: HearKey,
    pub lane: Lane,
    pub when: When,
}

impl Hear {
    /// `auv/{v}/{kind}`, handled in the callback that delivers it, always.
    pub fn inline(port: u8, kind: Kind) -> Self {
        Hear {
            port,
            key: HearKey::Kind(kind),
            lane: Lane::Inline,
            when: When::Always,
        }
    }

    /// `auv/{v}/{kind}`, handled on the worker thread, always.
    pub fn worker(port: u8, kind: Kind) -> Self {
        Hear {
            lane: Lane::Worker,
            ..Hear::inline(port, kind)
        }
    }

    /// Only while this instance answers the vehicle.
    pub fn answering(self) -> Self {
        Hear {
            when: When::Answering,
            ..self
        }
    }
}

/// A publisher a service declares per vehicle; outputs name it by index.
#[derive(Debug, Clone)]
pub struct Say {
    pub key: String,
    pub traffic: Traffic,
    pub congestion: zenoh::qos::CongestionControl,
    pub encoding: zenoh::bytes::Encoding,
}

impl Say {
    /// A JSON publisher on `key`.
    pub fn json(key: String, traffic: Traffic, congestion: zenoh::qos::CongestionControl) -> Self {
        Say {
            key,
            traffic,
            congestion,
            encoding: zenoh::bytes::Encoding::APPLICATION_JSON,
        }
    }
}

/// What the driver does with one of a core's outputs.
#[derive(Debug)]
pub enum Emit {
    /// Put `bytes` (and `attachment`) through the vehicle's publisher `say`.
    Publish {
        say: usize,
        bytes: Vec<u8>,
        attachment: Option<Vec<u8>>,
    },
    /// Answer model queries for the vehicle with these bytes from now on.
    Hold(Vec<u8>),
    /// Ask the network for the vehicle's latest model (replies come on the
    /// port [`Service::model_reply_port`]).
    AskModel,
    /// The vehicle is done (a twin that ran its steps).
    Finished,
}

impl Emit {
    /// `bytes` through the publisher `say`.
    pub fn put(say: usize, bytes: Vec<u8>) -> Self {
        Emit::Publish {
            say,
            bytes,
            attachment: None,
        }
    }

    /// `msg` encoded, through the publisher `say`. A message that does not
    /// encode (one the cores never make) is logged and not sent: nothing
    /// at all is safer downstream than a payload its reader would refuse.
    pub fn encoded<M: auvtwin_wire::Message>(say: usize, vehicle: &str, msg: &M) -> Option<Self> {
        match auvtwin_wire::encode(msg) {
            Ok(bytes) => Some(Emit::put(say, bytes)),
            Err(e) => {
                tracing::error!(%vehicle, error = %crate::chain(&e), "{} not sent", M::WHAT);
                None
            }
        }
    }
}

/// A sample as the service sees it.
#[derive(Debug, Clone, Copy)]
pub struct Sample<'a> {
    pub key: &'a str,
    pub payload: &'a [u8],
    pub attachment: Option<&'a [u8]>,
}

/// What a service gives the driver. The calling order of its cores is
/// [`auvtwin_wire::core`]'s; the driver keeps it.
pub trait Service: Send + Sync + Sized + 'static {
    type Core: VehicleCore + Send + 'static;
    /// What the service keeps per vehicle beside the core (its history,
    /// the payload of the model it uses, …).
    type Extra: Send + Sync + 'static;

    fn role(&self) -> Role;
    /// The samples it hears for `vehicle`.
    fn hears(&self, vehicle: &str) -> Vec<Hear>;
    /// The publishers it declares for `vehicle`.
    fn says(&self, vehicle: &str) -> Vec<Say>;
    /// A new vehicle's core and extra.
    fn make(&self, vehicle: &str) -> Result<Made<Self>, NodeError>;
    /// Whether the core has what a query at join asks for (a model): the
    /// driver stops asking once every new vehicle has.
    fn has_model(&self, _core: &Self::Core) -> bool {
        true
    }
    /// The core's input for a sample on `port` (decoding, checking; on a
    /// worker lane also the heavy work), or None to drop it.
    fn input(
        &self,
        v: &Vehicle<Self>,
        port: u8,
        sample: Sample<'_>,
    ) -> Option<<Self::Core as VehicleCore>::Input>;
    /// What to do with one output; `since` is when the input that caused
    /// it arrived (a command's compute time).
    fn output(
        &self,
        v: &Vehicle<Self>,
        core: &mut Self::Core,
        out: <Self::Core as VehicleCore>::Output,
        since: Instant,
    ) -> Vec<Emit>;
    /// The input that tells a core it now answers its vehicle.
    fn activate(&self) -> Option<<Self::Core as VehicleCore>::Input> {
        None
    }
    /// The input that starts every core once the first vehicles are active
    /// and [`Service::ready`] has resolved.
    fn start(&self) -> Option<<Self::Core as VehicleCore>::Input> {
        None
    }
    /// Waited for before [`Service::start`] (a twin waits for its controllers).
    fn ready<'a>(
        &'a self,
        _session: &'a zenoh::Session,
        _vehicles: &'a [String],
    ) -> Pin<Box<dyn Future<Output = ()> + Send + 'a>> {
        Box::pin(async {})
    }
    /// The vehicle's status payload.
    fn status(&self, core: &Self::Core, state: &str, uptime_s: f64) -> StatusMsg;
    /// Which model source this service is for queries (None: it answers none).
    fn models(&self) -> Option<fleet::ModelSource> {
        None
    }
    /// The port model replies and asked-for models arrive on.
    fn model_reply_port(&self) -> Option<u8> {
        None
    }
    /// Ask for the vehicles' models before they are answered (a joining
    /// controller starts from the model it finds, not with excitation).
    fn asks_at_join(&self) -> bool {
        false
    }
    /// Once a second, with every vehicle (a twin writes its log).
    fn every_second(&self, _vehicles: &[Arc<Vehicle<Self>>]) {}
    /// Liveliness tokens the vehicle's instance holds besides its own
    /// while it answers the vehicle (a ROS 2 bridge's node, publisher and
    /// subscription in the ROS 2 graph); `zid` is this session's id.
    fn tokens(&self, _vehicle: &str, _zid: &str) -> Vec<String> {
        Vec::new()
    }
    /// The vehicle is now answered by this instance, its tokens declared.
    fn activated(&self, _v: &Vehicle<Self>, _zid: &str) {}
    /// Once a second, for each publisher `say` of a vehicle: whether any
    /// subscriber matches it. The input, if any, goes to the core.
    fn matching(
        &self,
        _v: &Vehicle<Self>,
        _say: usize,
        _matching: bool,
    ) -> Option<<Self::Core as VehicleCore>::Input> {
        None
    }
    /// The publishers [`Service::matching`] is told about (none: no check).
    fn watched(&self) -> &[usize] {
        &[]
    }
    /// Stop once every vehicle has said it is finished.
    fn stops_when_finished(&self) -> bool {
        false
    }
    /// The priority of the worker thread.
    fn worker_priority(&self) -> Priority {
        Priority::Normal
    }
}

/// A new vehicle's core, the service's extra for it, and the model payload
/// it answers queries with from the start (a model given at start).
pub struct Made<S: Service> {
    pub core: S::Core,
    pub extra: S::Extra,
    pub held: Option<Vec<u8>>,
}

impl<S: Service> std::fmt::Debug for Made<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Made").finish_non_exhaustive()
    }
}

/// What a driver run did, for the service's report.
pub struct Outcome<S: Service> {
    /// The service, back from the driver.
    pub service: Arc<S>,
    /// Every vehicle served, those that left included, in order of id.
    pub vehicles: Vec<Arc<Vehicle<S>>>,
    /// Vehicles that joined and left while it ran (`'*'`).
    pub joined: u64,
    pub left: u64,
    /// Vehicles a standby took over, with the seconds since the start.
    pub takeovers: Vec<(String, f64)>,
    pub queries_answered: u64,
    /// Samples dropped because the worker's queue was full.
    pub dropped_samples: u64,
    pub wall_s: f64,
}

impl<S: Service> std::fmt::Debug for Outcome<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Outcome")
            .field("vehicles", &self.vehicles.len())
            .field("joined", &self.joined)
            .field("left", &self.left)
            .finish_non_exhaustive()
    }
}

/// How a driver run goes.
#[derive(Debug, Clone)]
pub struct DriverSettings {
    pub host: HostSettings,
    pub status_period: Duration,
}

/// Runs `svc` on `session` until `shutdown` resolves (or, for a service
/// that stops when finished, until every vehicle is).
pub async fn run<S: Service>(
    svc: S,
    settings: DriverSettings,
    session: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<Outcome<S>, NodeError> {
    let svc = Arc::new(svc);
    let role = svc.role();
    let vehicles = settings.host.vehicles.clone();
    let (asks_tx, asks) = mpsc::unbounded_channel();
    let shared = Arc::new(Shared::new(svc.clone(), vehicles.clone(), asks_tx));
    let mut ctx = Context::new(session, shared.clone());
    let threads = Threads::spawn(&shared, &ctx.mailbox)?;
    if let Some(prefix) = vehicles.prefix() {
        ctx.subscribe_prefix(prefix).await?;
    }
    let (events_tx, events) = mpsc::unbounded_channel();
    let _watches = watch(session, role, &vehicles, events_tx).await?;
    let me = session.zid().to_string();
    let mut host = FleetHost::new(host_settings(&settings.host, role), &me, Instant::now());
    ctx.act(&mut host).await?;
    info!(vehicles = %vehicles, role = %role, "{role} started");
    let inbox = Inbox { events, asks };
    ctx.run(&mut host, inbox, settings.status_period, shutdown)
        .await?;
    let outcome = ctx.finish(threads).await;
    info!(role = %role, "{role} stopped");
    Ok(outcome)
}

/// The host's settings for a service of `role`.
fn host_settings(settings: &HostSettings, role: Role) -> HostSettings {
    let mut s = settings.clone();
    if !role.has_instances() {
        // No other instance to look for or wait on.
        s.look = Duration::ZERO;
        s.yield_wait = Duration::ZERO;
    }
    s
}

/// What the driver's loop hears besides its timers: the host's events
/// and the cores' model queries.
struct Inbox {
    events: mpsc::UnboundedReceiver<HostEvent>,
    asks: mpsc::UnboundedReceiver<String>,
}

/// Bytes of samples waiting for the worker at most: a flood past it is
/// dropped and counted (the loop never waits).
pub const MAX_QUEUED_BYTES: usize = 64 * 1024 * 1024;

/// How long a model query waits for its replies.
const MODEL_QUERY: Duration = Duration::from_millis(500);

/// More vehicles than this asking at once, with a prefix set: one query
/// for the prefix instead of one per vehicle.
const ASK_ONE_QUERY: usize = 8;

/// Vehicles a service asks for at once as it joins (the rest wait for the
/// budget of [`asks`]).
const JOIN_ASKS: usize = 50;
