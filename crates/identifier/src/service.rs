//! The identifier as a Zenoh service: pairs the state stream, refits,
//! publishes versioned models and answers queries for the latest.

use std::future::Future;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use auvtwin_koopman::KoopmanModel;
use auvtwin_protocol::{
    decode, encode, keys, put, status_msg, Counters, ModelMsg, StateMsg, SCHEMA,
};
use serde::Serialize;
use tracing::{info, warn};

use crate::history::ModelHistory;
use crate::policy::{FitOutcome, IdentConfig, Identifier};

/// Settings of the identifier service.
#[derive(Debug, Clone)]
pub struct IdentifierService {
    pub vehicle: String,
    pub ident: IdentConfig,
    /// Ask for the latest model at start, to continue its version numbers.
    pub query_model: bool,
    /// Publish only the first model (for comparisons).
    pub freeze_after_first: bool,
    pub status_period: Duration,
    /// Keep every published model in this directory and start from the newest.
    pub history: Option<std::path::PathBuf>,
}

impl IdentifierService {
    pub fn new(vehicle: &str, ident: IdentConfig) -> Self {
        IdentifierService {
            vehicle: vehicle.to_string(),
            ident,
            query_model: true,
            freeze_after_first: false,
            status_period: Duration::from_secs(1),
            history: None,
        }
    }
}

/// A model the identifier published.
#[derive(Debug, Clone, Serialize)]
pub struct Published {
    pub version: u64,
    /// Step of the newest state when it was published.
    pub k: u64,
    pub holdout_rel_rmse: f64,
}

/// What an identifier run did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct IdentifierReport {
    pub samples: u64,
    pub published: Vec<Published>,
    pub rejected_candidates: u64,
    pub failed_fits: u64,
    pub queries_answered: u64,
    pub rejected: u64,
    /// Version of the model the run started from (history or query), if any.
    pub resumed_from: Option<u64>,
    /// Models in the history at start.
    pub history_models: usize,
    /// Models that could not be written to the history.
    pub history_errors: u64,
    /// Twin runs seen (a change of run id is a twin restart: never paired across).
    pub runs_seen: u64,
}

/// Runs the identifier until `shutdown` resolves.
pub async fn run(
    cfg: IdentifierService,
    session: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<IdentifierReport> {
    cfg.ident
        .validate()
        .map_err(|e| anyhow!("identifier config: {e}"))?;
    keys::check_vehicle(&cfg.vehicle).map_err(anyhow::Error::msg)?;
    let v = &cfg.vehicle;
    let zerr = |e: zenoh::Error| anyhow!("{e}");
    let (state_key, model_key) = (keys::state(v), keys::model(v));
    let status_key = keys::status(v, "identifier");
    let mut ident = Identifier::new(cfg.ident.clone());
    let mut counters = Counters::default();
    let mut report = IdentifierReport::default();

    let history = match &cfg.history {
        Some(dir) => {
            let h = ModelHistory::open(dir)?;
            let scan = h.scan()?;
            report.history_models = scan.models;
            counters.set("history_unreadable", scan.unreadable.len() as f64);
            if let Some(m) = scan.newest {
                info!(version = m.version, dir = %dir.display(), "starting from the model history");
                ident.resume_after(m);
            }
            Some(h)
        }
        None => None,
    };
    if cfg.query_model {
        // The controller answers with the model it uses, a running
        // identifier with its newest: versions continue after the highest.
        if let Ok(replies) = session
            .get(&model_key)
            .target(zenoh::query::QueryTarget::All)
            .timeout(Duration::from_millis(300))
            .await
        {
            while let Ok(reply) = replies.recv_async().await {
                if let Ok(sample) = reply.result() {
                    match decode::<ModelMsg>(&sample.payload().to_bytes()) {
                        Ok(m) => {
                            info!(
                                version = m.model.version,
                                "continuing after an existing model"
                            );
                            ident.resume_after(m.model);
                        }
                        Err(e) => counters.reject(&model_key, &e),
                    }
                }
            }
        }
    }

    let _token = session
        .liveliness()
        .declare_token(keys::alive(v, "identifier"))
        .await
        .map_err(zerr)?;
    let state_sub = session.declare_subscriber(&state_key).await.map_err(zerr)?;
    let queryable = session.declare_queryable(&model_key).await.map_err(zerr)?;
    let mut latest: Option<KoopmanModel> = ident.current().cloned();
    report.resumed_from = latest.as_ref().map(|m| m.version);
    let started = Instant::now();
    let mut last_status = Instant::now();
    tokio::pin!(shutdown);
    info!("identifier started");

    loop {
        tokio::select! {
            biased;
            _ = &mut shutdown => break,
            q = queryable.recv_async() => {
                let Ok(query) = q else { break };
                if let Some(m) = &latest {
                    let msg = ModelMsg { schema: SCHEMA, model: m.clone() };
                    if let Err(e) = query.reply(&model_key, encode(&msg)).encoding(zenoh::bytes::Encoding::APPLICATION_JSON).await {
                        warn!(error = %e, "query reply failed");
                    } else {
                        report.queries_answered += 1;
                    }
                }
            }
            r = state_sub.recv_async() => {
                let Ok(sample) = r else { break };
                let st = match decode::<StateMsg>(&sample.payload().to_bytes()) {
                    Ok(st) => st,
                    Err(e) => { counters.reject(&state_key, &e); continue; }
                };
                let runs = ident.runs_seen();
                ident.observe(&st.run_id, st.k, st.dt, st.v, st.s);
                if ident.runs_seen() != runs {
                    info!(run_id = %st.run_id, "twin run");
                }
                if cfg.freeze_after_first && !report.published.is_empty() {
                    continue;
                }
                let t0 = Instant::now();
                let (outcome, model) = ident.maybe_fit();
                match outcome {
                    FitOutcome::Waiting => {}
                    FitOutcome::Accepted { candidate, current } => {
                        let mut m = model.expect("accepted fits carry a model");
                        m.provenance.fit_ms = t0.elapsed().as_secs_f64() * 1e3;
                        m.provenance.last_step = Some(st.k);
                        info!(version = m.version, k = st.k, candidate, ?current, "publishing model");
                        if let Some(h) = &history {
                            if let Err(e) = h.record(&m) {
                                report.history_errors += 1;
                                counters.inc("history_errors");
                                warn!(error = %format!("{e:#}"), "model history");
                            }
                        }
                        put(session, &model_key, &ModelMsg { schema: SCHEMA, model: m.clone() }).await?;
                        report.published.push(Published { version: m.version, k: st.k, holdout_rel_rmse: candidate });
                        latest = Some(m);
                    }
                    FitOutcome::Rejected { candidate, current } => {
                        report.rejected_candidates += 1;
                        tracing::debug!(candidate, current, "candidate rejected by the gate");
                    }
                    FitOutcome::Failed(e) => {
                        report.failed_fits += 1;
                        warn!(error = %e, "fit failed");
                    }
                }
                if last_status.elapsed() >= cfg.status_period {
                    last_status = Instant::now();
                    counters.set("samples", ident.samples_seen() as f64);
                    counters.set("models", report.published.len() as f64);
                    put(session, &status_key, &status_msg("identifier", "running", started.elapsed().as_secs_f64(), &counters)).await?;
                }
            }
        }
    }
    report.samples = ident.samples_seen();
    report.runs_seen = ident.runs_seen();
    report.rejected = counters.get("rejected") as u64;
    put(
        session,
        &status_key,
        &status_msg(
            "identifier",
            "stopping",
            started.elapsed().as_secs_f64(),
            &counters,
        ),
    )
    .await?;
    info!(
        samples = report.samples,
        models = report.published.len(),
        "identifier stopped"
    );
    Ok(report)
}
