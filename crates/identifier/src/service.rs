//! The identifier's Zenoh driver: one per process, for every vehicle it
//! serves. The callbacks only copy states and models into a mailbox; a
//! worker thread pairs, fits, writes the history and publishes, so nothing
//! of it is on the loop's path.

use std::collections::{HashMap, HashSet};
use std::future::Future;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use auvtwin_protocol::dispatch::{spawn_worker, Mailbox, Priority};
use auvtwin_protocol::fleet::{self, Presence, Tokens};
use auvtwin_protocol::{decode, encode, keys, ModelMsg, StateMsg, Vehicles, SCHEMA};
use serde::Serialize;
use tracing::{info, warn};
use zenoh::Wait;

use crate::core::{IdentifierCore, IdentifierReport};
use crate::history::ModelHistory;
use crate::policy::IdentConfig;

/// Settings of the identifier service.
#[derive(Debug, Clone)]
pub struct IdentifierService {
    /// The vehicles served: a list, or every vehicle whose twin is alive.
    pub vehicles: Vehicles,
    pub ident: IdentConfig,
    /// Ask for the latest model at start, to continue its version numbers.
    pub query_model: bool,
    /// Publish only the first model (for comparisons).
    pub freeze_after_first: bool,
    pub status_period: Duration,
    /// Keep every published model in `DIR/{vehicle}/` and start from the newest.
    pub history: Option<PathBuf>,
    /// Publish for no vehicle while another identifier's token for it is
    /// alive (keep its data warm); take over when that token disappears.
    pub standby: bool,
}

impl IdentifierService {
    pub fn new(vehicle: &str, ident: IdentConfig) -> Self {
        Self::fleet(Vehicles::List(vec![vehicle.to_string()]), ident)
    }

    pub fn fleet(vehicles: Vehicles, ident: IdentConfig) -> Self {
        IdentifierService {
            vehicles,
            ident,
            query_model: true,
            freeze_after_first: false,
            status_period: Duration::from_secs(1),
            history: None,
            standby: false,
        }
    }
}

/// What an identifier run did: fleet totals and each vehicle's figures.
#[derive(Debug, Clone, Default, Serialize)]
pub struct IdentifierFleetReport {
    pub vehicles: usize,
    pub samples: u64,
    pub models: usize,
    pub rejected_candidates: u64,
    pub failed_fits: u64,
    pub queries_answered: u64,
    pub rejected: u64,
    pub history_errors: u64,
    pub joined: u64,
    pub left: u64,
    /// Vehicles taken over from another identifier (standby).
    pub takeovers: Vec<String>,
    pub per_vehicle: Vec<IdentifierReport>,
}

impl IdentifierFleetReport {
    pub fn vehicle(&self, v: &str) -> Option<&IdentifierReport> {
        self.per_vehicle.iter().find(|r| r.vehicle == v)
    }
}

/// One vehicle identified (or watched, in standby).
struct Slot {
    vehicle: String,
    core: Mutex<IdentifierCore>,
    model_pub: zenoh::pubsub::Publisher<'static>,
    /// The state key, declared so its samples take a cached route.
    _state_ke: zenoh::key_expr::KeyExpr<'static>,
    history: Option<ModelHistory>,
    active: AtomicBool,
    /// The newest model as a wire payload, for query replies.
    latest: Mutex<Option<zenoh::bytes::ZBytes>>,
}

impl Slot {
    fn lock(&self) -> std::sync::MutexGuard<'_, IdentifierCore> {
        self.core.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn set_latest(&self, bytes: Vec<u8>) {
        *self.latest.lock().unwrap_or_else(|p| p.into_inner()) = Some(bytes.into());
    }

    /// One state: pair, maybe fit; a new model goes to disk, then on the wire.
    fn on_state(&self, payload: &[u8]) {
        let st = decode::<StateMsg>(payload);
        let t0 = Instant::now();
        let mut c = self.lock();
        let st = match st {
            Ok(st) => st,
            Err(e) => {
                c.reject(&keys::state(&self.vehicle), &e);
                return;
            }
        };
        let Some(mut m) = c.on_state(&st, self.active.load(Ordering::Acquire)) else {
            return;
        };
        m.provenance.fit_ms = t0.elapsed().as_secs_f64() * 1e3;
        if let Some(h) = &self.history {
            if let Err(e) = h.record(&m) {
                c.history_error();
                warn!(vehicle = %self.vehicle, error = %format!("{e:#}"), "model history");
            }
        }
        drop(c);
        let bytes = encode(&ModelMsg {
            schema: SCHEMA,
            model: m,
        });
        self.set_latest(bytes.clone());
        if let Err(e) = self.model_pub.put(bytes).wait() {
            warn!(vehicle = %self.vehicle, error = %e, "model put failed");
        }
    }

    /// A model on the wire or in a reply: numbering continues after it.
    fn on_model(&self, payload: &[u8], at_start: bool) {
        match decode::<ModelMsg>(payload) {
            Ok(m) => {
                let mut c = self.lock();
                let newer = c.current().is_none_or(|cur| m.model.version > cur.version);
                if at_start {
                    info!(vehicle = %self.vehicle, version = m.model.version, "continuing after an existing model");
                    c.resume(m.model);
                } else {
                    c.seen(m.model);
                }
                drop(c);
                if newer {
                    self.set_latest(payload.to_vec());
                }
            }
            Err(e) => self.lock().reject(&keys::model(&self.vehicle), &e),
        }
    }
}

struct Fleet {
    slots: RwLock<HashMap<String, Arc<Slot>>>,
}

impl Fleet {
    fn get(&self, v: &str) -> Option<Arc<Slot>> {
        self.slots
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .get(v)
            .cloned()
    }

    fn all(&self) -> Vec<Arc<Slot>> {
        let mut v: Vec<Arc<Slot>> = self
            .slots
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .values()
            .cloned()
            .collect();
        v.sort_by(|a, b| a.vehicle.cmp(&b.vehicle));
        v
    }

    /// A sample from the mailbox, on the worker thread.
    fn handle(&self, key: &str, payload: &[u8]) {
        let Some(k) = keys::parse(key) else { return };
        let Some(slot) = self.get(k.vehicle) else {
            return;
        };
        match k.kind {
            "state" => slot.on_state(payload),
            "model" => slot.on_model(payload, false),
            _ => {}
        }
    }
}

fn zerr(e: zenoh::Error) -> anyhow::Error {
    anyhow!("{e}")
}

type Watch = (
    zenoh::pubsub::Subscriber<()>,
    tokio::sync::mpsc::UnboundedReceiver<Presence>,
);

async fn next(watch: &mut Option<Watch>) -> Option<Presence> {
    match watch {
        Some((_, rx)) => rx.recv().await,
        None => std::future::pending().await,
    }
}

/// Asks for the latest models on `key` and resumes after each (at start).
async fn resume_by_query(session: &zenoh::Session, key: &str, fleet: &Fleet) {
    // The controller answers with the model it uses, a running identifier
    // with its newest: versions continue after the highest.
    let Ok(replies) = session
        .get(key)
        .target(zenoh::query::QueryTarget::All)
        .timeout(Duration::from_millis(300))
        .await
    else {
        return;
    };
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            if let Some(k) = keys::parse(sample.key_expr().as_str()) {
                if let Some(slot) = fleet.get(k.vehicle) {
                    slot.on_model(&sample.payload().to_bytes(), true);
                }
            }
        }
    }
}

struct Start<'a> {
    session: &'a zenoh::Session,
    fleet: &'a Fleet,
    cfg: &'a IdentifierService,
}

impl Start<'_> {
    /// Adds vehicle `v`, starting from its history (`DIR/{v}/`) if any.
    async fn add(&self, v: &str, others: &HashSet<String>) -> Result<Arc<Slot>> {
        let mut core = IdentifierCore::new(v, self.cfg.ident.clone(), self.cfg.freeze_after_first);
        let mut latest = None;
        let history = match &self.cfg.history {
            Some(dir) => {
                let h = ModelHistory::open(dir.join(v))?;
                let scan = h.scan()?;
                core.history_found(scan.models, scan.unreadable.len());
                if let Some(m) = scan.newest {
                    info!(vehicle = %v, version = m.version, dir = %h.dir().display(), "starting from the model history");
                    latest = Some(
                        encode(&ModelMsg {
                            schema: SCHEMA,
                            model: m.clone(),
                        })
                        .into(),
                    );
                    core.resume(m);
                }
                Some(h)
            }
            None => None,
        };
        let model_pub = fleet::publisher(
            self.session,
            keys::model(v),
            fleet::Traffic::Model,
            zenoh::qos::CongestionControl::Block,
        )
        .await?;
        let slot = Arc::new(Slot {
            vehicle: v.to_string(),
            core: Mutex::new(core),
            model_pub,
            _state_ke: fleet::declare_key(self.session, keys::state(v)).await?,
            history,
            active: AtomicBool::new(!(self.cfg.standby && others.contains(v))),
            latest: Mutex::new(latest),
        });
        self.fleet
            .slots
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .insert(v.to_string(), slot.clone());
        Ok(slot)
    }
}

fn leave(fleet: &Fleet, tokens: &mut Tokens, v: &str) -> Option<IdentifierReport> {
    let slot = fleet
        .slots
        .write()
        .unwrap_or_else(|p| p.into_inner())
        .remove(v)?;
    tokens.remove(v);
    info!(vehicle = %v, "vehicle left");
    let r = slot.lock().report();
    Some(r)
}

/// Runs the identifier until `shutdown` resolves.
pub async fn run(
    cfg: IdentifierService,
    session: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<IdentifierFleetReport> {
    cfg.ident
        .validate()
        .map_err(|e| anyhow!("identifier config: {e}"))?;
    if let Some(l) = cfg.vehicles.list() {
        if l.is_empty() {
            return Err(anyhow!("identifier: no vehicle to serve"));
        }
        for v in l {
            keys::check_vehicle(v).map_err(|e| anyhow!("identifier: {e}"))?;
        }
    }
    let fleet = Arc::new(Fleet {
        slots: RwLock::new(HashMap::new()),
    });
    let started = Instant::now();
    let mut others: HashSet<String> = HashSet::new();
    let mut peer_presence = None;
    if cfg.standby {
        let watch = fleet::watch_presence(session, "identifier").await?;
        let wanted: Vec<String> = cfg
            .vehicles
            .list()
            .map(<[String]>::to_vec)
            .unwrap_or_default();
        others =
            fleet::wait_alive(session, "identifier", &wanted, Duration::from_millis(300)).await;
        peer_presence = Some(watch);
    }
    let start = Start {
        session,
        fleet: &fleet,
        cfg: &cfg,
    };
    let mut twin_presence = None;
    match &cfg.vehicles {
        Vehicles::List(list) => {
            for v in list {
                start.add(v, &others).await?;
            }
            if cfg.query_model {
                resume_by_query(session, &keys::every("model"), &fleet).await;
            }
        }
        Vehicles::Alive => twin_presence = Some(fleet::watch_presence(session, "twin").await?),
    }

    // Woken by the first state after each drain (one wake per burst of a
    // fleet's states): in lockstep the loop runs as fast as it can, and a
    // model that waits for a poll comes hundreds of steps late.
    let mailbox = Arc::new(Mailbox::tracked());
    let worker = {
        let fleet = fleet.clone();
        spawn_worker(
            "auvtwin-identifier",
            Priority::Normal,
            mailbox.clone(),
            Duration::from_millis(100),
            move |key, bytes| fleet.handle(key, bytes),
            || {},
        )?
    };
    let sub = |kind: &'static str| {
        let mailbox = mailbox.clone();
        session
            .declare_subscriber(keys::every(kind))
            .callback(move |sample| {
                mailbox.push(sample.key_expr().as_str(), &sample.payload().to_bytes())
            })
    };
    let state_sub = sub("state").await.map_err(zerr)?;
    let model_sub = sub("model").await.map_err(zerr)?;
    let queryable = session
        .declare_queryable(keys::every("model"))
        .callback({
            let fleet = fleet.clone();
            move |query| {
                let asked = query.key_expr().clone();
                let slots = match keys::parse(asked.as_str()) {
                    Some(k) if k.kind == "model" && k.rest.is_empty() => {
                        fleet.get(k.vehicle).into_iter().collect()
                    }
                    _ => fleet.all(),
                };
                for slot in slots {
                    let Ok(ke) = zenoh::key_expr::KeyExpr::new(keys::model(&slot.vehicle)) else {
                        continue;
                    };
                    if !asked.intersects(&ke) {
                        continue;
                    }
                    let latest = slot
                        .latest
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .clone();
                    if let Some(p) = latest {
                        match query
                            .reply(ke, p)
                            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                            .wait()
                        {
                            Ok(()) => slot.lock().query_answered(),
                            Err(e) => warn!(error = %e, "query reply failed"),
                        }
                    }
                }
            }
        })
        .await
        .map_err(zerr)?;
    let mut tokens = Tokens::new("identifier");
    for slot in fleet.all() {
        if slot.active.load(Ordering::Acquire) {
            tokens.declare(session, &slot.vehicle).await?;
        }
    }
    let mut report = IdentifierFleetReport::default();
    let mut departed = Vec::new();
    let mut status_clock = fleet::StatusClock::new(cfg.status_period);
    let mut statuses = fleet::Statuses::new("identifier");
    tokio::pin!(shutdown);
    info!(vehicles = %cfg.vehicles, standby = cfg.standby, "identifier started");

    loop {
        tokio::select! {
            biased;
            _ = &mut shutdown => break,
            ev = next(&mut peer_presence) => {
                let Some(ev) = ev else { continue };
                match ev {
                    Presence::Joined(v) => {
                        if !tokens.contains(&v) {
                            others.insert(v);
                        }
                    }
                    Presence::Left(v) => {
                        if !others.remove(&v) {
                            continue;
                        }
                        let Some(slot) = fleet.get(&v) else { continue };
                        if slot.active.swap(true, Ordering::AcqRel) {
                            continue;
                        }
                        info!(vehicle = %v, "taking the vehicle over");
                        report.takeovers.push(v.clone());
                        tokens.declare(session, &v).await?;
                    }
                }
            }
            ev = next(&mut twin_presence) => {
                let Some(ev) = ev else { continue };
                match ev {
                    Presence::Joined(v) => {
                        if fleet.get(&v).is_some() {
                            continue;
                        }
                        let slot = start.add(&v, &others).await?;
                        report.joined += 1;
                        info!(vehicle = %v, "vehicle appeared");
                        if cfg.query_model {
                            resume_by_query(session, &keys::model(&v), &fleet).await;
                        }
                        if slot.active.load(Ordering::Acquire) {
                            tokens.declare(session, &v).await?;
                        }
                    }
                    Presence::Left(v) => {
                        if let Some(r) = leave(&fleet, &mut tokens, &v) {
                            statuses.remove(&v);
                            report.left += 1;
                            departed.push(r);
                        }
                    }
                }
            }
            due = status_clock.tick() => {
                let uptime = started.elapsed().as_secs_f64();
                for slot in fleet.all() {
                    if !slot.active.load(Ordering::Acquire) || !due.includes(&slot.vehicle) {
                        continue;
                    }
                    let st = slot.lock().status("running", uptime);
                    statuses.put(session, &slot.vehicle, &st).await;
                }
            }
        }
    }
    drop(state_sub);
    drop(model_sub);
    drop(queryable);
    drop(twin_presence);
    drop(peer_presence);
    // What was received before the stop is still handled.
    mailbox.close();
    let _ = tokio::task::spawn_blocking(move || worker.join()).await;
    let uptime = started.elapsed().as_secs_f64();
    let slots = fleet.all();
    for slot in &slots {
        if slot.active.load(Ordering::Acquire) {
            let st = slot.lock().status("stopping", uptime);
            statuses.put(session, &slot.vehicle, &st).await;
        }
    }
    drop(tokens);
    let mut per_vehicle: Vec<IdentifierReport> = slots.iter().map(|s| s.lock().report()).collect();
    per_vehicle.extend(departed);
    report.vehicles = per_vehicle.len();
    for r in &per_vehicle {
        report.samples += r.samples;
        report.models += r.published.len();
        report.rejected_candidates += r.rejected_candidates;
        report.failed_fits += r.failed_fits;
        report.queries_answered += r.queries_answered;
        report.rejected += r.rejected;
        report.history_errors += r.history_errors;
    }
    report.per_vehicle = per_vehicle;
    info!(
        samples = report.samples,
        models = report.models,
        "identifier stopped"
    );
    Ok(report)
}
