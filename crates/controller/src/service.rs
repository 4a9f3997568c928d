//! The controller's Zenoh driver: one per process, for every vehicle it
//! serves. States (`auv/*/state`) are answered in the handler that receives
//! them, by the vehicle's [`ControllerCore`], through one publisher per
//! vehicle. Models and references go to a worker thread that decodes,
//! checks and builds them off the state path and hands the result over
//! between two steps.

use std::future::Future;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use auvtwin_koopman::KoopmanModel;
use auvtwin_node::dispatch::{deliver, spawn_worker, Mailbox, Priority};
use auvtwin_node::fleet;
use auvtwin_node::membership::{Change, Membership};
use auvtwin_node::NodeError;
use auvtwin_wire::{
    decode, decode_for, encode, keys, ModelMsg, ReferenceMsg, StateMsg, Vehicles, SCHEMA,
};
use serde::Serialize;
use tracing::{error, info, warn};
use zenoh::bytes::ZBytes;
use zenoh::Wait;

use crate::core::{ControllerCore, ControllerReport, CoreConfig};
use crate::excite::ExcitationConfig;
use crate::mpc::Mpc;
use crate::settings::{MpcSettings, SettingsError};
use auvtwin_domain::{Reference, ReferenceError};

/// What stops the controller, naming the setting or the Zenoh call.
#[derive(Debug, thiserror::Error)]
pub enum ControllerError {
    #[error(transparent)]
    Node(#[from] NodeError),
    #[error(transparent)]
    Settings(#[from] SettingsError),
    #[error(transparent)]
    Reference(#[from] ReferenceError),
    #[error("controller: dither = {0} must be finite and >= 0")]
    Dither(f64),
    #[error("controller: {0}")]
    Vehicle(#[from] auvtwin_wire::VehicleError),
    #[error("--model")]
    StartModel(#[source] SettingsError),
    #[error("encoding the model given at start")]
    EncodeStartModel(#[source] auvtwin_wire::DecodeError),
}

/// Settings of the controller service.
#[derive(Debug, Clone)]
pub struct ControllerService {
    /// The vehicles served: a list, or every vehicle whose twin is alive.
    pub vehicles: Vehicles,
    pub settings: MpcSettings,
    pub excitation: ExcitationConfig,
    pub reference: Reference,
    /// Let the MPC see the schedule over its horizon (else hold the current setpoint).
    pub preview: bool,
    /// A model to start every vehicle from (else: the latest by query, else excitation).
    pub model: Option<KoopmanModel>,
    /// Ask for the latest model of each vehicle at start.
    pub query_model: bool,
    /// Ignore models after the first one (for comparisons).
    pub freeze_after_first: bool,
    pub status_period: Duration,
    /// Amplitude (units of s) of a uniform dither added to MPC commands, kept
    /// inside the bounds, so closed-loop data stays informative (0 = off).
    pub dither: f64,
    /// Serve no vehicle while another controller's token for it is alive;
    /// take a vehicle over when that token disappears.
    pub standby: bool,
    /// Take only models signed by this key for the vehicle (see
    /// [`auvtwin_node::signing`]).
    pub trust_model_key: Option<auvtwin_node::signing::VerifyingKey>,
    /// How a command is put when the link's queue is full: `Block` (never
    /// lost; the default), or `Drop` (a command late by a full queue is
    /// worth nothing to a realtime twin, whose failsafe counts the step).
    /// `Drop` is what a process whose Zenoh runtimes are handed over to rx
    /// needs: there a blocked put holds the very thread that would drain
    /// the queue (see `auvtwin controller --handover`).
    pub command_congestion: zenoh::qos::CongestionControl,
}

impl ControllerService {
    pub fn new(vehicle: &str, settings: MpcSettings, reference: Reference) -> Self {
        Self::fleet(
            Vehicles::List(vec![vehicle.to_string()]),
            settings,
            reference,
        )
    }

    pub fn fleet(vehicles: Vehicles, settings: MpcSettings, reference: Reference) -> Self {
        ControllerService {
            vehicles,
            settings,
            excitation: ExcitationConfig::default(),
            reference,
            preview: false,
            model: None,
            query_model: true,
            freeze_after_first: false,
            status_period: Duration::from_secs(1),
            command_congestion: zenoh::qos::CongestionControl::Block,
            dither: 0.0,
            standby: false,
            trust_model_key: None,
        }
    }
}

/// Fault injection: with this variable set to N, building the MPC for each
/// model received pauses N ms, off the state path (see
/// [`auvtwin_node::fault`]).
pub const MODEL_BUILD_PAUSE: &str = "AUVTWIN_FAULT_MODEL_BUILD_PAUSE_MS";

/// What a controller run did: fleet totals and each vehicle's figures.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ControllerFleetReport {
    pub vehicles: usize,
    pub commands: u64,
    pub mpc_steps: u64,
    pub active_set_steps: u64,
    pub clarabel_steps: u64,
    pub certificate_failures: u64,
    pub excite_steps: u64,
    /// Steps that sent the shifted previous plan.
    pub fallbacks: u64,
    /// Commands the optimiser's answer needed the final clamp for.
    pub qp_clamped: u64,
    pub limits_narrowed: u64,
    pub models_rejected: u64,
    pub signatures_rejected: u64,
    pub rejected: u64,
    pub restarts_seen: u64,
    /// Vehicles that joined / left while it ran ('*').
    pub joined: u64,
    pub left: u64,
    /// Vehicles taken over from another controller (standby).
    pub takeovers: Vec<Takeover>,
    pub model_queries_answered: u64,
    pub per_vehicle: Vec<ControllerReport>,
    /// Every command's compute time (µs).
    #[serde(skip)]
    pub solve_us: auvtwin_wire::Histogram,
}

impl ControllerFleetReport {
    pub fn vehicle(&self, v: &str) -> Option<&ControllerReport> {
        self.per_vehicle.iter().find(|r| r.vehicle == v)
    }
}

/// A vehicle a standby controller took over.
#[derive(Debug, Clone, Serialize)]
pub struct Takeover {
    pub vehicle: String,
    /// Seconds since the controller started.
    pub at_s: f64,
}

/// One vehicle served (or watched, in standby).
struct Slot {
    vehicle: String,
    core: Mutex<ControllerCore>,
    rpm_pub: zenoh::pubsub::Publisher<'static>,
    state_key: String,
    /// The state and model keys, declared so their samples take cached routes.
    _keys: [zenoh::key_expr::KeyExpr<'static>; 2],
    /// Answering states (false: standby, another controller serves it).
    active: AtomicBool,
    /// The wire payload of the newest model held, for query replies.
    model_payload: Mutex<Option<zenoh::bytes::ZBytes>>,
}

impl Slot {
    fn lock(&self) -> std::sync::MutexGuard<'_, ControllerCore> {
        self.core.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Answers one state.
    fn on_state(&self, payload: &[u8]) {
        let st = decode_for::<StateMsg>(payload, &self.vehicle);
        let t0 = Instant::now();
        let mut c = self.lock();
        let st = match st {
            Ok(st) => st,
            Err(e) => {
                c.reject(&self.state_key, &e);
                return;
            }
        };
        let Some(mut msg) = c.on_state(&st) else {
            return;
        };
        c.record_solve(t0.elapsed().as_secs_f64() * 1e6, &mut msg);
        drop(c);
        match encode(&msg) {
            Ok(bytes) => {
                if let Err(e) = self.rpm_pub.put(bytes).wait() {
                    warn!(vehicle = %self.vehicle, error = %e, "command put failed");
                }
            }
            // The core never makes such a command; if it did, the twin's
            // failsafe is safer than a payload it would reject.
            Err(e) => error!(vehicle = %self.vehicle, error = %e, "command not sent"),
        }
    }

    /// Decodes, checks and builds a model payload (no lock held meanwhile),
    /// then offers it to the core.
    fn adopt_model(
        &self,
        payload: &[u8],
        settings: &MpcSettings,
        trusted: Option<&auvtwin_node::signing::VerifyingKey>,
    ) {
        let msg = match decode_for::<ModelMsg>(payload, &self.vehicle) {
            Ok(m) => m,
            Err(e) => {
                self.lock().reject(&keys::model(&self.vehicle), &e);
                return;
            }
        };
        if let Some(key) = trusted {
            let checked = auvtwin_node::signing::verify(
                key,
                &self.vehicle,
                &msg.model,
                msg.signature.as_ref(),
            );
            if let Err(e) = checked {
                warn!(vehicle = %self.vehicle, version = msg.model.version, error = %e, "model refused");
                self.lock().signature_rejected();
                return;
            }
        }
        let m = msg.model;
        let version = m.version;
        if !self.lock().wants(version) {
            return;
        }
        // Fault injection: a slow build (no lock is held here).
        auvtwin_node::fault::pause(MODEL_BUILD_PAUSE);
        match Mpc::new(m, settings.clone()) {
            Ok(mpc) => {
                let taken = self.lock().offer(Box::new(mpc));
                if taken {
                    info!(vehicle = %self.vehicle, version, "model received");
                    *self.model_payload.lock().unwrap_or_else(|p| p.into_inner()) =
                        Some(payload.into());
                }
            }
            Err(e) => {
                warn!(vehicle = %self.vehicle, version, error = %e, "model rejected");
                self.lock().model_rejected();
            }
        }
    }

    fn has_model(&self) -> bool {
        self.lock().newest_version() > 0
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

/// Everything the callbacks and the worker share.
struct Fleet {
    slots: fleet::Slots<Slot>,
    settings: MpcSettings,
    trust_model_key: Option<auvtwin_node::signing::VerifyingKey>,
    queries_answered: AtomicU64,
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
                let p = s
                    .model_payload
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .clone();
                (s.vehicle.clone(), p)
            })
            .collect()
    }

    fn answered(&self, _vehicle: &str) {
        self.queries_answered.fetch_add(1, Ordering::Relaxed);
    }
}

impl Fleet {
    fn get(&self, v: &str) -> Option<Arc<Slot>> {
        self.slots.get(v)
    }

    fn all(&self) -> Vec<Arc<Slot>> {
        self.slots.all().into_iter().map(|(_, s)| s).collect()
    }

    /// A model or reference payload, on the worker thread.
    fn slow_path(&self, key: &str, payload: &[u8]) {
        let Some(k) = keys::parse(key) else { return };
        let Some(slot) = self.get(k.vehicle) else {
            return;
        };
        match k.kind {
            "model" => slot.adopt_model(payload, &self.settings, self.trust_model_key.as_ref()),
            "reference" => match decode::<ReferenceMsg>(payload) {
                // decode checked the schedule (Reference::check).
                Ok(m) => {
                    info!(vehicle = %k.vehicle, "new reference");
                    slot.lock().set_reference(Reference::from(m));
                }
                Err(e) => slot.lock().reject(key, &e),
            },
            _ => {}
        }
    }
}

/// A vehicle whose twin left: its slot and token go; returns its figures.
fn leave(fleet: &Fleet, members: &mut Membership, v: &str) -> Option<ControllerReport> {
    let slot = fleet.slots.remove(v)?;
    members.leave(v);
    info!(vehicle = %v, "vehicle left");
    let r = slot.lock().report();
    Some(r)
}

/// What a new slot is made from.
struct Start<'a> {
    session: &'a zenoh::Session,
    fleet: &'a Arc<Fleet>,
    core_cfg: &'a CoreConfig,
    model: Option<&'a KoopmanModel>,
    /// The start model as a wire payload, for query replies.
    model_payload: Option<zenoh::bytes::ZBytes>,
    command_congestion: zenoh::qos::CongestionControl,
}

impl Start<'_> {
    /// Adds vehicle `v`: its core (with the start model, if any) and its
    /// command publisher; active unless another controller holds it.
    async fn add(&self, v: &str, held_elsewhere: bool) -> Result<Arc<Slot>, ControllerError> {
        let mut core = ControllerCore::new(v, self.core_cfg.clone());
        let mut model_payload = None;
        if let Some(m) = self.model {
            let mpc = Mpc::new(m.clone(), self.core_cfg.settings.clone())
                .map_err(ControllerError::StartModel)?;
            core.start_with(Box::new(mpc));
            model_payload = self.model_payload.clone();
        }
        let rpm_pub = fleet::publisher(
            self.session,
            keys::rpm(v),
            fleet::Traffic::Loop,
            self.command_congestion,
        )
        .await?;
        let declared = [
            fleet::declare_key(self.session, keys::state(v)).await?,
            fleet::declare_key(self.session, keys::model(v)).await?,
        ];
        let slot = Arc::new(Slot {
            vehicle: v.to_string(),
            core: Mutex::new(core),
            rpm_pub,
            state_key: keys::state(v),
            _keys: declared,
            active: AtomicBool::new(!held_elsewhere),
            model_payload: Mutex::new(model_payload),
        });
        self.fleet.slots.insert(v, slot.clone());
        Ok(slot)
    }
}

/// How long a model query waits for its replies.
const MODEL_QUERY: Duration = Duration::from_millis(500);
/// The first wait before asking again for a model not yet received, and
/// the longest (the wait doubles while a vehicle still has none).
const MODEL_RETRY_FIRST: Duration = Duration::from_secs(1);
const MODEL_RETRY_MAX: Duration = Duration::from_secs(30);

/// The wait before the next model query: doubled while some vehicle is
/// still `missing` a model (up to [`MODEL_RETRY_MAX`]), back to the first
/// once none is (a vehicle that joins later starts from 1 s again).
fn next_model_retry(now: Duration, missing: bool) -> Duration {
    if missing {
        (now * 2).min(MODEL_RETRY_MAX)
    } else {
        MODEL_RETRY_FIRST
    }
}

/// Asks for the latest model on `key` (a vehicle's, or `auv/*/model`); the
/// replies go to the worker's mailbox.
async fn query_models(session: &zenoh::Session, key: &str, mailbox: &Arc<Mailbox>) {
    fleet::ask_models_into(session, key, MODEL_QUERY, mailbox).await;
}

/// Asks for `key`'s models and handles the replies at once (before serving).
async fn query_models_now(session: &zenoh::Session, key: &str, fleet: &Arc<Fleet>) {
    let got = fleet::ask_models(session, key, MODEL_QUERY).await;
    let fleet = fleet.clone();
    let _ = tokio::task::spawn_blocking(move || {
        for (k, p) in got {
            fleet.slow_path(&k, &p);
        }
    })
    .await;
}

/// Runs the controller until `shutdown` resolves.
pub async fn run(
    cfg: ControllerService,
    session: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<ControllerFleetReport, ControllerError> {
    cfg.settings.validate()?;
    cfg.reference.validate()?;
    if !(cfg.dither.is_finite() && cfg.dither >= 0.0) {
        return Err(ControllerError::Dither(cfg.dither));
    }
    cfg.vehicles.check()?;
    if let Some(m) = &cfg.model {
        Mpc::new(m.clone(), cfg.settings.clone()).map_err(ControllerError::StartModel)?;
    }
    let core_cfg = CoreConfig {
        settings: cfg.settings.clone(),
        excitation: cfg.excitation,
        reference: cfg.reference.clone(),
        preview: cfg.preview,
        freeze_after_first: cfg.freeze_after_first,
        dither: cfg.dither,
        source: session.zid().to_string(),
    };
    let fleet = Arc::new(Fleet {
        slots: fleet::Slots::default(),
        settings: cfg.settings.clone(),
        trust_model_key: cfg.trust_model_key,
        queries_answered: AtomicU64::new(0),
    });
    let started = Instant::now();

    // Standby: which vehicles another controller serves, known before any
    // vehicle is taken on; with '*', the twins as they come and go.
    let mut members = Membership::start(session, "controller", &cfg.vehicles, cfg.standby).await?;

    // The worker: models and references, decoded and built off the state path.
    let mailbox = Arc::new(Mailbox::tracked());
    let worker = {
        let fleet = fleet.clone();
        spawn_worker(
            "auvtwin-controller-models",
            Priority::Normal,
            mailbox.clone(),
            Duration::from_millis(100),
            move |key, bytes| fleet.slow_path(key, bytes),
            || {},
        )?
    };
    let model_sub = fleet::into_mailbox(session, "model", &mailbox).await?;
    let ref_sub = fleet::into_mailbox(session, "reference", &mailbox).await?;

    let start = Start {
        session,
        fleet: &fleet,
        core_cfg: &core_cfg,
        model: cfg.model.as_ref(),
        model_payload: match cfg.model.as_ref() {
            Some(m) => Some(
                encode(&ModelMsg {
                    schema: SCHEMA,
                    vehicle: String::new(),
                    model: m.clone(),
                    signature: None,
                })
                .map_err(ControllerError::EncodeStartModel)?
                .into(),
            ),
            None => None,
        },
        command_congestion: cfg.command_congestion,
    };

    // The controller answers model queries with the model it holds, so a
    // restarted identifier continues the version numbers even when the
    // identifier that published it is gone.
    let queryable =
        fleet::model_queryable(session, fleet::ModelSource::Held, fleet.clone()).await?;

    // The vehicles served from the start.
    for v in cfg.vehicles.list().unwrap_or_default() {
        start.add(v, members.held_elsewhere(v)).await?;
    }
    if cfg.query_model && cfg.model.is_none() && cfg.vehicles.list().is_some() {
        // With other nodes on the network, a query sent right after opening
        // can go out before this session has met the identifier (peers find
        // each other by gossip after the first link): ask up to three times,
        // 250 ms apart. Alone on the session, local answers are complete at once.
        let info = session.info();
        let remote =
            info.peers_zid().await.next().is_some() || info.routers_zid().await.next().is_some();
        for attempt in 0..if remote { 3 } else { 1 } {
            if attempt > 0 {
                tokio::time::sleep(Duration::from_millis(250)).await;
            }
            query_models_now(session, keys::EVERY_MODEL_QUERY, &fleet).await;
            if fleet.all().iter().all(|s| s.has_model()) {
                break;
            }
        }
    }
    // States are taken only now, after the start-up query: a controller
    // joining a running loop starts from the model it found, not with a
    // step of excitation before the reply is in. Each state is answered in
    // the handler that receives it.
    let state_sub = session
        .declare_subscriber(keys::every("state"))
        .callback({
            let fleet = fleet.clone();
            move |sample| {
                let Some(k) = keys::parse(sample.key_expr().as_str()) else {
                    return;
                };
                let Some(slot) = fleet.get(k.vehicle) else {
                    return;
                };
                if !slot.active.load(Ordering::Acquire) {
                    return;
                }
                deliver(move || slot.on_state(&sample.payload().to_bytes()));
            }
        })
        .await
        .map_err(NodeError::zenoh("subscribing", keys::every("state")))?;

    let mut status_clock = fleet::StatusClock::new(cfg.status_period);
    let mut statuses = fleet::Statuses::new("controller");
    // Each vehicle's token last: it tells the twin the service is ready.
    for slot in fleet.all() {
        let active = slot.active.load(Ordering::Acquire);
        fleet::announce(session, &mut statuses, &mut members, &slot.vehicle, active).await?;
    }
    // Without a model, ask again after 1 s, then 2, 4, … up to 30 s: the
    // query at start can go out before the identifier's queryable is known
    // on this session (a joining process), and a late answer beats exciting
    // the plant again. Not every second for long: a query for every
    // vehicle's model makes the router match it against the whole fleet's
    // keys, and once a second that was most of a 1000-vehicle fleet's
    // state→command tail (p99 10 ms; 2.3 ms without).
    let mut retry_in = MODEL_RETRY_FIRST;
    let model_retry = tokio::time::sleep(retry_in);
    tokio::pin!(model_retry);
    tokio::pin!(shutdown);
    let mut report = ControllerFleetReport::default();
    let mut departed: Vec<ControllerReport> = Vec::new();
    info!(vehicles = %cfg.vehicles, standby = cfg.standby, "controller started");

    loop {
        tokio::select! {
            biased;
            _ = &mut shutdown => break,
            change = members.next() => match change {
                Change::Freed(v) => {
                    // Standby: the controller that held v is gone.
                    let Some(slot) = fleet.get(&v) else { continue };
                    if slot.active.load(Ordering::Acquire) {
                        continue;
                    }
                    slot.lock().forget_run();
                    slot.active.store(true, Ordering::Release);
                    info!(vehicle = %v, "taking the vehicle over");
                    report.takeovers.push(Takeover { vehicle: v.clone(), at_s: started.elapsed().as_secs_f64() });
                    members.serve(session, &v).await?;
                    if !slot.has_model() && cfg.query_model {
                        query_models(session, &keys::model_query(&v), &mailbox).await;
                    }
                }
                Change::Twins { joined, left } => {
                // '*': twins' vehicles joined or left, taken in one batch
                // (one model query for all joins).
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
                if cfg.query_model && cfg.model.is_none() && !fresh.is_empty() {
                    let key = match fresh.as_slice() {
                        [one] => keys::model_query(&one.vehicle),
                        _ => keys::EVERY_MODEL_QUERY.to_string(),
                    };
                    query_models_now(session, &key, &fleet).await;
                }
                for slot in &fresh {
                    let active = slot.active.load(Ordering::Acquire);
                    fleet::announce(session, &mut statuses, &mut members, &slot.vehicle, active).await?;
                }
                }
            },
            _ = &mut model_retry, if cfg.query_model => {
                // A few vehicles without a model: ask for each; many: one
                // query for every vehicle's (the replies of those that have
                // one are dropped as stale).
                let missing: Vec<Arc<Slot>> = fleet
                    .all()
                    .into_iter()
                    .filter(|s| s.active.load(Ordering::Acquire) && !s.has_model())
                    .collect();
                if missing.len() > 8 {
                    query_models(session, keys::EVERY_MODEL_QUERY, &mailbox).await;
                } else {
                    for slot in &missing {
                        query_models(session, &keys::model_query(&slot.vehicle), &mailbox).await;
                    }
                }
                retry_in = next_model_retry(retry_in, !missing.is_empty());
                model_retry.as_mut().reset(tokio::time::Instant::now() + retry_in);
            }
            due = status_clock.tick() => {
                let uptime = started.elapsed().as_secs_f64();
                statuses.put_due(session, &fleet.all(), Some(due), uptime).await;
            }
        }
    }
    drop(state_sub);
    drop(model_sub);
    drop(ref_sub);
    drop(queryable);
    mailbox.close();
    let _ = tokio::task::spawn_blocking(move || worker.join()).await;
    let slots = fleet.all();
    let uptime = started.elapsed().as_secs_f64();
    statuses.put_due(session, &slots, None, uptime).await;
    drop(members);
    let mut per_vehicle: Vec<ControllerReport> = slots.iter().map(|s| s.lock().report()).collect();
    per_vehicle.extend(departed);
    report.vehicles = per_vehicle.len();
    for r in &per_vehicle {
        report.commands += r.commands;
        report.mpc_steps += r.mpc_steps;
        report.active_set_steps += r.active_set_steps;
        report.clarabel_steps += r.clarabel_steps;
        report.certificate_failures += r.certificate_failures;
        report.excite_steps += r.excite_steps;
        report.fallbacks += r.fallbacks;
        report.qp_clamped += r.qp_clamped;
        report.limits_narrowed += r.limits_narrowed;
        report.models_rejected += r.models_rejected;
        report.signatures_rejected += r.signatures_rejected;
        report.rejected += r.rejected;
        report.restarts_seen += r.restarts_seen;
        report.solve_us.merge(&r.solve_us);
    }
    report.model_queries_answered = fleet.queries_answered.load(Ordering::Relaxed);
    report.per_vehicle = per_vehicle;
    info!(commands = report.commands, "controller stopped");
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn model_queries_back_off_to_30_s_and_start_over_at_1_s() {
        let mut wait = MODEL_RETRY_FIRST;
        let mut waits = Vec::new();
        for _ in 0..7 {
            wait = next_model_retry(wait, true);
            waits.push(wait.as_secs());
        }
        assert_eq!(waits, [2, 4, 8, 16, 30, 30, 30]);
        assert_eq!(next_model_retry(wait, false), MODEL_RETRY_FIRST);
    }
}
