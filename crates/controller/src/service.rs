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
    #[serde(skip)]
    pub solve_us: Vec<f64>,
}

/// Runs the controller until `shutdown` resolves.
pub async fn run(
    cfg: ControllerService,
    session: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<ControllerReport> {
    cfg.settings.validate().map_err(|e| anyhow!("{e}"))?;
    cfg.reference.validate().map_err(|e| anyhow!("{e}"))?;
    keys::check_vehicle(&cfg.vehicle).map_err(anyhow::Error::msg)?;
    let v = &cfg.vehicle;
    let zerr = |e: zenoh::Error| anyhow!("{e}");
    let (state_key, rpm_key, model_key, ref_key) = (
        keys::state(v),
        keys::rpm(v),
        keys::model(v),
        keys::reference(v),
    );
    let status_key = keys::status(v, "controller");
    let _token = session
        .liveliness()
        .declare_token(keys::alive(v, "controller"))
        .await
        .map_err(zerr)?;
    let state_sub = session.declare_subscriber(&state_key).await.map_err(zerr)?;
    let model_sub = session.declare_subscriber(&model_key).await.map_err(zerr)?;
    let ref_sub = session.declare_subscriber(&ref_key).await.map_err(zerr)?;
    let publisher = session
        .declare_publisher(&rpm_key)
        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
        .express(true)
        .await
        .map_err(zerr)?;

    let mut counters = Counters::default();
    let mut report = ControllerReport::default();
    let mut pending: Option<KoopmanModel> = cfg.model.clone();
    if pending.is_none() && cfg.query_model {
        match session
            .get(&model_key)
            .timeout(Duration::from_millis(500))
            .await
        {
            Ok(replies) => {
                while let Ok(reply) = replies.recv_async().await {
                    if let Ok(sample) = reply.result() {
                        match decode::<ModelMsg>(&sample.payload().to_bytes()) {
                            Ok(m) => {
                                info!(version = m.model.version, "latest model by query");
                                if pending.as_ref().is_none_or(|p| m.model.version > p.version) {
                                    pending = Some(m.model);
                                }
                            }
                            Err(e) => counters.reject(&model_key, &e),
                        }
                    }
                }
            }
            Err(e) => warn!(error = %e, "model query failed"),
        }
    }

    let mut mpc: Option<Mpc> = None;
    let mut excite = Excitation::new(cfg.excitation);
    let mut reference = cfg.reference.clone();
    let mut preview = vec![0.0; cfg.settings.horizon];
    let mut run_id = String::new();
    let started = Instant::now();
    let mut last_status = Instant::now();
    let limits = cfg.settings.limits;
    tokio::pin!(shutdown);
    info!("controller started");

    loop {
        tokio::select! {
            biased;
            _ = &mut shutdown => break,
            r = model_sub.recv_async() => {
                let Ok(sample) = r else { break };
                match decode::<ModelMsg>(&sample.payload().to_bytes()) {
                    Ok(m) => {
                        let current = pending.as_ref().or(mpc.as_ref().map(Mpc::model)).map_or(0, |x| x.version);
                        if cfg.freeze_after_first && mpc.is_some() {
                            counters.inc("models_ignored_frozen");
                        } else if m.model.version <= current {
                            counters.inc("models_stale");
                        } else {
                            pending = Some(m.model);
                        }
                    }
                    Err(e) => { counters.reject(&model_key, &e); }
                }
            }
            r = ref_sub.recv_async() => {
                let Ok(sample) = r else { break };
                match decode::<ReferenceMsg>(&sample.payload().to_bytes()) {
                    Ok(m) => {
                        let r = Reference { points: m.points, period: m.period };
                        match r.validate() {
                            Ok(()) => { info!("new reference"); reference = r; counters.inc("references"); }
                            Err(e) => warn!(error = %e, "reference rejected"),
                        }
                    }
                    Err(e) => counters.reject(&ref_key, &e),
                }
            }
            r = state_sub.recv_async() => {
                let Ok(sample) = r else { break };
                let st = match decode::<StateMsg>(&sample.payload().to_bytes()) {
                    Ok(st) => st,
                    Err(e) => { counters.reject(&state_key, &e); continue; }
                };
                if st.run_id != run_id {
                    if !run_id.is_empty() {
                        info!(old = %run_id, new = %st.run_id, "twin restarted");
                        report.restarts_seen += 1;
                    }
                    run_id = st.run_id.clone();
                    if let Some(m) = mpc.as_mut() { m.reset(); }
                }
                // Swap models only here, between two steps.
                if let Some(model) = pending.take() {
                    if (model.dt - st.dt).abs() > 1e-9 * st.dt {
                        warn!(model_dt = model.dt, plant_dt = st.dt, "model rejected: sample time differs");
                        report.models_rejected += 1;
                    } else {
                        let version = model.version;
                        match Mpc::new(model, cfg.settings.clone()) {
                            Ok(m) => {
                                info!(version, k = st.k, "model in use");
                                report.model_swaps.push((st.k, version));
                                mpc = Some(m);
                            }
                            Err(e) => { warn!(error = %e, "model rejected"); report.models_rejected += 1; }
                        }
                    }
                }
                let t0 = Instant::now();
                let (s, mode, version) = match mpc.as_mut() {
                    Some(m) => {
                        if cfg.preview {
                            reference.preview(st.t, st.dt, &mut preview);
                        } else {
                            preview.fill(reference.at(st.t));
                        }
                        let c = m.step(st.v, st.s, &preview);
                        let mode = if c.outcome == Outcome::Fallback { CommandMode::Fallback } else { CommandMode::Mpc };
                        (c.s, mode, m.model().version)
                    }
                    None => (excite.next(&limits, st.s), CommandMode::Excite, 0),
                };
                let solve_us = t0.elapsed().as_secs_f64() * 1e6;
                if !limits.admits(s, st.s) {
                    report.violations += 1;
                }
                match mode {
                    CommandMode::Mpc => { report.mpc_steps += 1; report.first_mpc_step.get_or_insert(st.k); }
                    CommandMode::Fallback => report.fallback_steps += 1,
                    CommandMode::Excite => report.excite_steps += 1,
                }
                report.commands += 1;
                report.solve_us.push(solve_us);
                let msg = RpmMsg {
                    schema: SCHEMA,
                    run_id: st.run_id,
                    k: st.k,
                    s,
                    ds: s - st.s,
                    solve_us,
                    model_version: version,
                    mode,
                    predicted: match (&mpc, mode) { (Some(m), CommandMode::Mpc) => m.predicted().to_vec(), _ => Vec::new() },
                };
                publisher.put(encode(&msg)).await.map_err(zerr)?;
                if last_status.elapsed() >= cfg.status_period {
                    last_status = Instant::now();
                    counters.set("commands", report.commands as f64);
                    counters.set("model_version", version as f64);
                    counters.set("violations", report.violations as f64);
                    put(session, &status_key, &status_msg("controller", "running", started.elapsed().as_secs_f64(), &counters)).await?;
                }
            }
        }
    }
    report.rejected = counters.get("rejected") as u64;
    counters.set("commands", report.commands as f64);
    put(
        session,
        &status_key,
        &status_msg(
            "controller",
            "stopping",
            started.elapsed().as_secs_f64(),
            &counters,
        ),
    )
    .await?;
    info!(commands = report.commands, "controller stopped");
    Ok(report)
}
