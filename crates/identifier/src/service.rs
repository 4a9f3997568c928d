//! The identifier's Zenoh driver: one per process, for every vehicle it
//! serves. The callbacks only copy states and models into a mailbox; a
//! worker thread pairs, fits, writes the history and publishes, so nothing
//! of it is on the loop's path.

use std::future::Future;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use auvtwin_node::dispatch::{spawn_worker, Mailbox, Priority};
use auvtwin_node::fleet;
use auvtwin_node::membership::{Change, Membership};
use auvtwin_node::NodeError;
use auvtwin_wire::{decode_for, encode, keys, ModelMsg, StateMsg, Vehicles, SCHEMA};
use serde::Serialize;
use tracing::{info, warn};
use zenoh::bytes::ZBytes;
use zenoh::Wait;

use crate::core::{IdentifierCore, IdentifierReport};
use crate::history::{HistoryError, ModelHistory};
use crate::policy::{IdentConfig, IdentConfigError};

/// What stops the identifier, naming the setting, the history or the Zenoh call.
#[derive(Debug, thiserror::Error)]
pub enum IdentifierError {
    #[error(transparent)]
    Node(#[from] NodeError),
    #[error(transparent)]
    Config(#[from] IdentConfigError),
    #[error(transparent)]
    History(#[from] HistoryError),
    #[error("identifier: {0}")]
    Vehicle(#[from] auvtwin_wire::VehicleError),
    #[error(transparent)]
    Signing(#[from] auvtwin_node::signing::SigningError),
    #[error("encoding {vehicle}'s model")]
    Encode {
        vehicle: String,
        #[source]
        source: auvtwin_wire::DecodeError,
    },
}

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
    /// Sign every model payload with this Ed25519 key (see
    /// [`auvtwin_node::signing`]).
    pub sign_key: Option<Arc<auvtwin_node::signing::SigningKey>>,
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
            sign_key: None,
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
    sign_key: Option<Arc<auvtwin_node::signing::SigningKey>>,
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
        let st = decode_for::<StateMsg>(payload, &self.vehicle);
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
        let bytes = match model_payload(self.sign_key.as_deref(), &self.vehicle, m) {
            Ok(b) => b,
            Err(e) => {
                warn!(vehicle = %self.vehicle, error = %format!("{e:#}"), "model not published");
                return;
            }
        };
        self.set_latest(bytes.clone());
        if let Err(e) = self.model_pub.put(bytes).wait() {
            warn!(vehicle = %self.vehicle, error = %e, "model put failed");
        }
    }

    /// A model on the wire or in a reply: numbering continues after it.
    fn on_model(&self, payload: &[u8], at_start: bool) {
        match decode_for::<ModelMsg>(payload, &self.vehicle) {
            Ok(m) => {
                let mut c = self.lock();
                let version = m.model.version;
                let taken = if at_start {
                    c.resume(m.model)
                } else {
                    c.seen(m.model)
                };
                drop(c);
                if taken {
                    if at_start {
                        info!(vehicle = %self.vehicle, version, "continuing after an existing model");
                    }
                    self.set_latest(payload.to_vec());
                }
            }
            Err(e) => self.lock().reject(&keys::model(&self.vehicle), &e),
        }
    }
}

impl fleet::Served for Slot {
    fn vehicle(&self) -> &str {
        &self.vehicle
    }
    fn serving(&self) -> bool {
        self.active.load(Ordering::Acquire)
    }
    fn status(&self, state: &str, uptime_s: f64) -> auvtwin_wire::StatusMsg {
        self.lock().status(state, uptime_s)
    }
}

struct Fleet {
    slots: fleet::Slots<Slot>,
}

impl fleet::HeldModels for Fleet {
    fn held(&self, asked: &zenoh::key_expr::KeyExpr<'_>) -> Vec<(String, Option<ZBytes>)> {
        let slots = match fleet::asked_vehicle(asked) {
            Some(v) => self.get(v).into_iter().collect(),
            None => self.all(),
        };
        slots
            .into_iter()
            .map(|s| {
                let p = s.latest.lock().unwrap_or_else(|p| p.into_inner()).clone();
                (s.vehicle.clone(), p)
            })
            .collect()
    }

    fn answered(&self, vehicle: &str) {
        if let Some(s) = self.get(vehicle) {
            s.lock().query_answered();
        }
    }
}

impl Fleet {
    fn get(&self, v: &str) -> Option<Arc<Slot>> {
        self.slots.get(v)
    }

    fn all(&self) -> Vec<Arc<Slot>> {
        self.slots.all().into_iter().map(|(_, s)| s).collect()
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

/// Asks for the latest models on `key` and resumes the vehicles in `fresh`
/// after each (at start, or as they join).
async fn resume_by_query(session: &zenoh::Session, key: &str, fresh: &[Arc<Slot>]) {
    // The controller answers with the model it uses, a running identifier
    // with its newest: versions continue after the highest.
    for (key, payload) in fleet::ask_models(session, key, Duration::from_millis(300)).await {
        if let Some(k) = keys::parse(&key) {
            if let Some(slot) = fresh.iter().find(|s| s.vehicle == k.vehicle) {
                slot.on_model(&payload, true);
            }
        }
    }
}

/// A model's wire payload for `vehicle`, signed when the identifier has a key.
fn model_payload(
    key: Option<&auvtwin_node::signing::SigningKey>,
    vehicle: &str,
    model: auvtwin_koopman::KoopmanModel,
) -> Result<Vec<u8>, IdentifierError> {
    let signature = match key {
        Some(k) => Some(auvtwin_node::signing::sign(k, vehicle, &model)?),
        None => None,
    };
    encode(&ModelMsg {
        schema: SCHEMA,
        vehicle: vehicle.to_string(),
        model,
        signature,
    })
    .map_err(|source| IdentifierError::Encode {
        vehicle: vehicle.to_string(),
        source,
    })
}

struct Start<'a> {
    session: &'a zenoh::Session,
    fleet: &'a Fleet,
    cfg: &'a IdentifierService,
}

impl Start<'_> {
    /// Adds vehicle `v`, starting from its history (`DIR/{v}/`) if any.
    async fn add(&self, v: &str, held_elsewhere: bool) -> Result<Arc<Slot>, IdentifierError> {
        let mut core = IdentifierCore::new(v, self.cfg.ident.clone(), self.cfg.freeze_after_first);
        let mut latest = None;
        let history = match &self.cfg.history {
            Some(dir) => {
                let h = ModelHistory::open(dir.join(v))?;
                let scan = h.scan()?;
                core.history_found(scan.models, scan.unreadable.len());
                if let Some(m) = scan.newest {
                    let bytes = model_payload(self.cfg.sign_key.as_deref(), v, m.clone())?;
                    let version = m.version;
                    if core.resume(m) {
                        info!(vehicle = %v, version, dir = %h.dir().display(), "starting from the model history");
                        latest = Some(bytes.into());
                    }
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
            active: AtomicBool::new(!held_elsewhere),
            latest: Mutex::new(latest),
            sign_key: self.cfg.sign_key.clone(),
        });
        self.fleet.slots.insert(v, slot.clone());
        Ok(slot)
    }
}

fn leave(fleet: &Fleet, members: &mut Membership, v: &str) -> Option<IdentifierReport> {
    let slot = fleet.slots.remove(v)?;
    members.leave(v);
    info!(vehicle = %v, "vehicle left");
    let r = slot.lock().report();
    Some(r)
}

/// Runs the identifier until `shutdown` resolves.
pub async fn run(
    cfg: IdentifierService,
    session: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<IdentifierFleetReport, IdentifierError> {
    cfg.ident.validate()?;
    cfg.vehicles.check()?;
    let fleet = Arc::new(Fleet {
        slots: fleet::Slots::default(),
    });
    let started = Instant::now();
    // Standby: which vehicles another identifier serves, known before any
    // vehicle is taken on; with '*', the twins as they come and go.
    let mut members = Membership::start(session, "identifier", &cfg.vehicles, cfg.standby).await?;
    let start = Start {
        session,
        fleet: &fleet,
        cfg: &cfg,
    };
    if let Some(list) = cfg.vehicles.list() {
        for v in list {
            start.add(v, members.held_elsewhere(v)).await?;
        }
        if cfg.query_model {
            resume_by_query(session, keys::EVERY_MODEL_QUERY, &fleet.all()).await;
        }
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
    let state_sub = fleet::into_mailbox(session, "state", &mailbox).await?;
    let model_sub = fleet::into_mailbox(session, "model", &mailbox).await?;
    let queryable =
        fleet::model_queryable(session, fleet::ModelSource::Identifier, fleet.clone()).await?;
    let mut status_clock = fleet::StatusClock::new(cfg.status_period);
    let mut statuses = fleet::Statuses::new("identifier");
    // Each vehicle's token last: it tells the twin the service is ready.
    for slot in fleet.all() {
        let active = slot.active.load(Ordering::Acquire);
        fleet::announce(session, &mut statuses, &mut members, &slot.vehicle, active).await?;
    }
    let mut report = IdentifierFleetReport::default();
    let mut departed = Vec::new();
    tokio::pin!(shutdown);
    info!(vehicles = %cfg.vehicles, standby = cfg.standby, "identifier started");

    loop {
        tokio::select! {
            biased;
            _ = &mut shutdown => break,
            change = members.next() => match change {
                Change::Freed(v) => {
                    // Standby: the identifier that held v is gone.
                    let Some(slot) = fleet.get(&v) else { continue };
                    if slot.active.swap(true, Ordering::AcqRel) {
                        continue;
                    }
                    info!(vehicle = %v, "taking the vehicle over");
                    report.takeovers.push(v.clone());
                    members.serve(session, &v).await?;
                }
                Change::Twins { joined, left } => {
                for v in left {
                    if let Some(r) = leave(&fleet, &mut members, &v) {
                        statuses.remove(&v);
                        report.left += 1;
                        departed.push(r);
                    }
                }
                let mut fresh = Vec::new();
                for v in joined {
                    if fleet.get(&v).is_none() {
                        fresh.push(start.add(&v, members.held_elsewhere(&v)).await?);
                        report.joined += 1;
                        info!(vehicle = %v, "vehicle appeared");
                    }
                }
                if cfg.query_model && !fresh.is_empty() {
                    let key = match fresh.as_slice() {
                        [one] => keys::model_query(&one.vehicle),
                        _ => keys::EVERY_MODEL_QUERY.to_string(),
                    };
                    resume_by_query(session, &key, &fresh).await;
                }
                for slot in &fresh {
                    let active = slot.active.load(Ordering::Acquire);
                    fleet::announce(session, &mut statuses, &mut members, &slot.vehicle, active).await?;
                }
                }
            },
            due = status_clock.tick() => {
                let uptime = started.elapsed().as_secs_f64();
                statuses.put_due(session, &fleet.all(), Some(due), uptime).await;
            }
        }
    }
    drop(state_sub);
    drop(model_sub);
    drop(queryable);
    // What was received before the stop is still handled.
    mailbox.close();
    let _ = tokio::task::spawn_blocking(move || worker.join()).await;
    let slots = fleet.all();
    let uptime = started.elapsed().as_secs_f64();
    statuses.put_due(session, &slots, None, uptime).await;
    drop(members);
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
