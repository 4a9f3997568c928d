//! The controller as a Zenoh service: state in, command out; models swap between steps.

use std::future::Future;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use auvtwin_koopman::KoopmanModel;
use auvtwin_protocol::{
    decode, encode, keys, put, status_msg, CommandMode, Counters, ModelMsg, ReferenceMsg, RpmMsg,
    StateMsg, SCHEMA,
};
use serde::Serialize;
use tracing::{info, warn};
use zenoh::Wait;

use crate::excite::{Excitation, ExcitationConfig};
use crate::mpc::{Mpc, Outcome};
use crate::reference::Reference;
use crate::settings::MpcSettings;

/// Settings of the controller service.
#[derive(Debug, Clone)]
pub struct ControllerService {
    pub vehicle: String,
    pub settings: MpcSettings,
    pub excitation: ExcitationConfig,
    pub reference: Reference,
    /// Let the MPC see the schedule over its horizon (else hold the current setpoint).
    pub preview: bool,
    /// A model to start from (else: the latest by query, else excitation).
    pub model: Option<KoopmanModel>,
    /// Ask for the latest model at start.
    pub query_model: bool,
    /// Ignore models after the first one (for comparisons).
    pub freeze_after_first: bool,
    pub status_period: Duration,
    /// Amplitude (units of s) of a uniform dither added to MPC commands, kept
    /// inside the bounds, so closed-loop data stays informative (0 = off).
    pub dither: f64,
    /// Answer states inside Zenoh's subscriber callback (lowest latency when
    /// the twin is on another session). Must be off when the twin shares this
    /// session: a put from a callback to a subscriber of the same session
    /// does not return.
    pub answer_in_callback: bool,
}

impl ControllerService {
    pub fn new(vehicle: &str, settings: MpcSettings, reference: Reference) -> Self {
        ControllerService {
            vehicle: vehicle.to_string(),
            settings,
            excitation: ExcitationConfig::default(),
            reference,
            preview: false,
            model: None,
            query_model: true,
            freeze_after_first: false,
            status_period: Duration::from_secs(1),
            answer_in_callback: true,
            dither: 0.0,
        }
    }
}

/// What a controller run did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ControllerReport {
    pub commands: u64,
    pub mpc_steps: u64,
    pub excite_steps: u64,
    pub fallback_steps: u64,
    /// Commands outside the bounds (the controller checks itself; must stay 0).
    pub violations: u64,
    /// (step, version) at each model swap.
    pub model_swaps: Vec<(u64, u64)>,
    /// Step of the first MPC command.
    pub first_mpc_step: Option<u64>,
    pub models_rejected: u64,
    pub rejected: u64,
    pub restarts_seen: u64,
    /// Time to compute each MPC command (µs).
    #[serde(skip)]
    pub solve_us: auvtwin_protocol::Histogram,
}

/// The controller's state between steps, shared by the state callback and
/// the model/reference handlers.
struct Core {
    cfg: ControllerService,
    mpc: Option<Mpc>,
    pending: Option<KoopmanModel>,
    excite: Excitation,
    reference: Reference,
    preview: Vec<f64>,
    run_id: String,
    report: ControllerReport,
    counters: Counters,
    state_key: String,
    dither_rng: rand_chacha::ChaCha8Rng,
}

impl Core {
    fn current_version(&self) -> u64 {
        self.newest_model().map_or(0, |x| x.version)
    }

    /// The newest model the controller holds (pending or in use).
    fn newest_model(&self) -> Option<&KoopmanModel> {
        self.pending.as_ref().or(self.mpc.as_ref().map(Mpc::model))
    }

    /// A model payload (a put or a query reply): decoded and offered, or
    /// rejected and counted.
    fn offer_payload(&mut self, payload: &[u8]) {
        match decode::<ModelMsg>(payload) {
            Ok(m) => {
                info!(version = m.model.version, "model received");
                self.offer_model(m.model);
            }
            Err(e) => {
                let key = keys::model(&self.cfg.vehicle);
                self.counters.reject(&key, &e);
            }
        }
    }

    fn offer_model(&mut self, model: KoopmanModel) {
        if self.cfg.freeze_after_first && self.mpc.is_some() {
            self.counters.inc("models_ignored_frozen");
        } else if model.version <= self.current_version() {
            self.counters.inc("models_stale");
        } else {
            self.pending = Some(model);
        }
    }

    /// One step: decode the state, swap a pending model, command.
    fn on_state(&mut self, payload: &[u8]) -> Option<RpmMsg> {
        let st = match decode::<StateMsg>(payload) {
            Ok(st) => st,
            Err(e) => {
                let key = self.state_key.clone();
                self.counters.reject(&key, &e);
                return None;
            }
        };
        if st.run_id != self.run_id {
            if !self.run_id.is_empty() {
                info!(old = %self.run_id, new = %st.run_id, "twin restarted");
                self.report.restarts_seen += 1;
            }
            self.run_id = st.run_id.clone();
            if let Some(m) = self.mpc.as_mut() {
                m.reset();
            }
        }
        // Swap models only here, between two steps.
        if let Some(model) = self.pending.take() {
            if (model.dt - st.dt).abs() > 1e-9 * st.dt {
                warn!(
                    model_dt = model.dt,
                    plant_dt = st.dt,
                    "model rejected: sample time differs"
                );
                self.report.models_rejected += 1;
            } else {
                let version = model.version;
                match Mpc::new(model, self.cfg.settings.clone()) {
                    Ok(m) => {
                        info!(version, k = st.k, "model in use");
                        self.report.model_swaps.push((st.k, version));
                        self.mpc = Some(m);
                    }
                    Err(e) => {
                        warn!(error = %e, "model rejected");
                        self.report.models_rejected += 1;
                    }
                }
            }
        }
        let limits = self.cfg.settings.limits;
        let t0 = Instant::now();
        let setpoint = self.reference.at(st.t);
        let (s, mode, version) = match self.mpc.as_mut() {
            Some(m) => {
                if self.cfg.preview {
                    self.reference.preview(st.t, st.dt, &mut self.preview);
                } else {
                    self.preview.fill(setpoint);
                }
                let c = m.step(st.v, st.s, &self.preview);
                let mode = if c.outcome == Outcome::Fallback {
                    CommandMode::Fallback
                } else {
                    CommandMode::Mpc
                };
                let d = self.cfg.dither;
                let s = if d > 0.0 && mode == CommandMode::Mpc {
                    use rand::Rng;
                    let x: f64 = self.dither_rng.gen_range(-d..=d);
                    limits.clamp(c.s + x, st.s).0
                } else {
                    c.s
                };
                (s, mode, m.model().version)
            }
            None => (self.excite.next(&limits, st.s), CommandMode::Excite, 0),
        };
        let solve_us = t0.elapsed().as_secs_f64() * 1e6;
        let r = &mut self.report;
        if !limits.admits(s, st.s) {
            r.violations += 1;
        }
        match mode {
            CommandMode::Mpc => {
                r.mpc_steps += 1;
                r.first_mpc_step.get_or_insert(st.k);
            }
            CommandMode::Fallback => r.fallback_steps += 1,
            CommandMode::Excite => r.excite_steps += 1,
        }
        r.commands += 1;
        r.solve_us.record(solve_us);
        let predicted = match (&self.mpc, mode) {
            (Some(m), CommandMode::Mpc) => m.predicted().to_vec(),
            _ => Vec::new(),
        };
        Some(RpmMsg {
            schema: SCHEMA,
            run_id: st.run_id,
            k: st.k,
            s,
            ds: s - st.s,
            solve_us,
            model_version: version,
            mode,
            r: (mode != CommandMode::Excite).then_some(setpoint),
            predicted,
        })
    }
}

/// Runs the controller until `shutdown` resolves.
///
/// States are answered inside the subscriber's callback, on Zenoh's receive
/// thread: decode, MPC step, encode and put, with no task hand-off in between.
pub async fn run(
    cfg: ControllerService,
    session: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<ControllerReport> {
    cfg.settings.validate().map_err(|e| anyhow!("{e}"))?;
    cfg.reference.validate().map_err(|e| anyhow!("{e}"))?;
    if !(cfg.dither.is_finite() && cfg.dither >= 0.0) {
        return Err(anyhow!(
            "controller: dither = {} must be finite and >= 0",
            cfg.dither
        ));
    }
    keys::check_vehicle(&cfg.vehicle).map_err(anyhow::Error::msg)?;
    let v = cfg.vehicle.clone();
    let zerr = |e: zenoh::Error| anyhow!("{e}");
    let (state_key, rpm_key, model_key, ref_key) = (
        keys::state(&v),
        keys::rpm(&v),
        keys::model(&v),
        keys::reference(&v),
    );
    let status_key = keys::status(&v, "controller");
    let model_sub = session.declare_subscriber(&model_key).await.map_err(zerr)?;
    let ref_sub = session.declare_subscriber(&ref_key).await.map_err(zerr)?;
    let publisher = session
        .declare_publisher(rpm_key.clone())
        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
        .express(true)
        // A command is never dropped on the way out.
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .map_err(zerr)?;

    let core = std::sync::Arc::new(std::sync::Mutex::new(Core {
        mpc: None,
        pending: cfg.model.clone(),
        excite: Excitation::new(cfg.excitation),
        reference: cfg.reference.clone(),
        preview: vec![0.0; cfg.settings.horizon],
        run_id: String::new(),
        report: ControllerReport::default(),
        counters: Counters::default(),
        state_key: state_key.clone(),
        dither_rng: {
            use rand::SeedableRng;
            rand_chacha::ChaCha8Rng::seed_from_u64(cfg.excitation.seed ^ 0xd17e)
        },
        cfg,
    }));
    let lock = || core.lock().unwrap_or_else(|p| p.into_inner());
    let (query_model, period) = {
        let c = lock();
        (c.cfg.query_model, c.cfg.status_period)
    };
    if query_model && lock().newest_model().is_none() {
        // With other nodes on the network, a query sent right after opening
        // can go out before this session has met the identifier (peers find
        // each other by gossip after the first link): ask up to three times,
        // 250 ms apart, before falling back to exciting the plant. Alone on
        // the session, local answers are complete at once.
        let info = session.info();
        let remote =
            info.peers_zid().await.next().is_some() || info.routers_zid().await.next().is_some();
        let attempts = if remote { 3 } else { 1 };
        for attempt in 0..attempts {
            if attempt > 0 {
                tokio::time::sleep(Duration::from_millis(250)).await;
            }
            match session
                .get(&model_key)
                .target(zenoh::query::QueryTarget::All)
                .timeout(Duration::from_millis(500))
                .await
            {
                Ok(replies) => {
                    while let Ok(reply) = replies.recv_async().await {
                        if let Ok(sample) = reply.result() {
                            lock().offer_payload(&sample.payload().to_bytes());
                        }
                    }
                }
                Err(e) => warn!(error = %e, "model query failed"),
            }
            if lock().newest_model().is_some() {
                break;
            }
        }
    }
    let in_callback = lock().cfg.answer_in_callback;
    let (callback_sub, channel_sub, channel_pub) = if in_callback {
        let core = core.clone();
        let sub = session
            .declare_subscriber(&state_key)
            .callback(move |sample| {
                let msg = {
                    let mut c = core.lock().unwrap_or_else(|p| p.into_inner());
                    c.on_state(&sample.payload().to_bytes())
                };
                if let Some(msg) = msg {
                    if let Err(e) = publisher.put(encode(&msg)).wait() {
                        warn!(error = %e, "command put failed");
                    }
                }
            })
            .await
            .map_err(zerr)?;
        (Some(sub), None, None)
    } else {
        let sub = session.declare_subscriber(&state_key).await.map_err(zerr)?;
        (None, Some(sub), Some(publisher))
    };
    let next_state = || async {
        match &channel_sub {
            Some(sub) => sub.recv_async().await.ok(),
            None => std::future::pending().await,
        }
    };

    // The controller answers model queries with the model it holds, so a
    // restarted identifier continues the version numbers even when the
    // identifier that published it is gone.
    let model_queryable = session.declare_queryable(&model_key).await.map_err(zerr)?;
    // Declared last: its presence tells the twin the controller is ready.
    let _token = session
        .liveliness()
        .declare_token(keys::alive(&v, "controller"))
        .await
        .map_err(zerr)?;
    let started = Instant::now();
    let mut status_tick = tokio::time::interval(period);
    // Without a model, ask again every second: the query at start can go out
    // before the identifier's queryable is known on this session (a joining
    // process), and a late answer beats exciting the plant again.
    let mut model_retry = tokio::time::interval(Duration::from_secs(1));
    model_retry.tick().await;
    tokio::pin!(shutdown);
    info!("controller started");

    loop {
        tokio::select! {
            biased;
            _ = &mut shutdown => break,
            r = model_sub.recv_async() => {
                let Ok(sample) = r else {
                    warn!("model subscription closed");
                    break;
                };
                lock().offer_payload(&sample.payload().to_bytes());
            }
            q = model_queryable.recv_async() => {
                let Ok(query) = q else { break };
                let held = lock().newest_model().cloned();
                if let Some(model) = held {
                    let bytes = encode(&ModelMsg { schema: SCHEMA, model });
                    match query.reply(&model_key, bytes).encoding(zenoh::bytes::Encoding::APPLICATION_JSON).await {
                        Ok(()) => lock().counters.inc("model_queries_answered"),
                        Err(e) => warn!(error = %e, "model query reply failed"),
                    }
                }
            }
            r = ref_sub.recv_async() => {
                let Ok(sample) = r else { break };
                match decode::<ReferenceMsg>(&sample.payload().to_bytes()) {
                    Ok(m) => {
                        let r = Reference { points: m.points, period: m.period };
                        match r.validate() {
                            Ok(()) => {
                                info!("new reference");
                                let mut c = lock();
                                c.reference = r;
                                c.counters.inc("references");
                            }
                            Err(e) => warn!(error = %e, "reference rejected"),
                        }
                    }
                    Err(e) => lock().counters.reject(&ref_key, &e),
                }
            }
            r = next_state() => {
                let Some(sample) = r else { break };
                let msg = lock().on_state(&sample.payload().to_bytes());
                if let (Some(msg), Some(p)) = (msg, &channel_pub) {
                    p.put(encode(&msg)).await.map_err(zerr)?;
                }
            }
            _ = model_retry.tick(), if query_model => {
                if lock().newest_model().is_some() {
                    continue;
                }
                let core = core.clone();
                let asked = session
                    .get(&model_key)
                    .target(zenoh::query::QueryTarget::All)
                    .timeout(Duration::from_millis(500))
                    .callback(move |reply| {
                        if let Ok(sample) = reply.result() {
                            let mut c = core.lock().unwrap_or_else(|p| p.into_inner());
                            c.offer_payload(&sample.payload().to_bytes());
                        }
                    })
                    .await;
                if let Err(e) = asked {
                    warn!(error = %e, "model query failed");
                }
            }
            _ = status_tick.tick() => {
                let st = {
                    let mut c = lock();
                    let (n, ver, viol) = (c.report.commands, c.current_version(), c.report.violations);
                    c.counters.set("commands", n as f64);
                    c.counters.set("model_version", ver as f64);
                    c.counters.set("violations", viol as f64);
                    status_msg("controller", "running", started.elapsed().as_secs_f64(), &c.counters)
                };
                put(session, &status_key, &st).await?;
            }
        }
    }
    drop(callback_sub);
    drop(channel_sub);
    let (report, st) = {
        let mut c = lock();
        let n = c.report.commands as f64;
        c.counters.set("commands", n);
        let st = status_msg(
            "controller",
            "stopping",
            started.elapsed().as_secs_f64(),
            &c.counters,
        );
        c.report.rejected = c.counters.get("rejected") as u64;
        (std::mem::take(&mut c.report), st)
    };
    put(session, &status_key, &st).await?;
    info!(commands = report.commands, "controller stopped");
    Ok(report)
}
