//! The twin as a Zenoh service: publishes state, applies commands, keeps the clock.

use std::future::Future;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use auvtwin_protocol::{
    decode, keys, put, status_msg, Counters, EventMsg, RpmMsg, StateMsg, SCHEMA,
};
use serde::Serialize;
use tracing::{debug, info};

use crate::config::PlantConfig;
use crate::plant::Plant;

/// How the twin keeps time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Clock {
    /// Step k advances when the command for k arrives (or the timeout fires the failsafe).
    Lockstep,
    /// A timer at Ts; the latest command holds.
    Realtime,
}

/// Settings of the twin service.
#[derive(Debug, Clone)]
pub struct TwinService {
    pub plant: PlantConfig,
    pub vehicle: String,
    pub clock: Clock,
    /// Steps to run (None: until shutdown).
    pub steps: Option<u64>,
    /// With no command for this long the failsafe ramps s to 0 within the Δs
    /// limit: in lockstep per step, in realtime since the last command.
    pub command_timeout: Duration,
    /// Wall-clock period of the status message.
    pub status_period: Duration,
    /// Run id (None: derived from the seed and the wall clock).
    pub run_id: Option<String>,
    /// Keep the per-step log in the report.
    pub keep_log: bool,
    /// Before the first step, wait up to this long for the liveliness tokens
    /// of the services in `wait_for` (so lockstep does not start on the failsafe).
    pub wait_for_controller: Option<Duration>,
    /// Services to wait for (default: the controller).
    pub wait_for: Vec<String>,
}

impl TwinService {
    /// Defaults: lockstep, 500 ms command timeout, status every second.
    pub fn new(plant: PlantConfig, vehicle: &str) -> Self {
        TwinService {
            plant,
            vehicle: vehicle.to_string(),
            clock: Clock::Lockstep,
            steps: None,
            command_timeout: Duration::from_millis(500),
            status_period: Duration::from_secs(1),
            run_id: None,
            keep_log: true,
            wait_for_controller: Some(Duration::from_secs(10)),
            wait_for: vec!["controller".into()],
        }
    }
}

/// One step of the twin's log.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct TwinRow {
    pub k: u64,
    pub t: f64,
    pub v: f64,
    pub v_true: f64,
    /// Input applied over [k, k+1].
    pub s: f64,
    pub failsafe: bool,
}

/// What a twin run did.
#[derive(Debug, Clone, Serialize)]
pub struct TwinReport {
    pub run_id: String,
    pub steps: u64,
    pub wall_s: f64,
    /// Commands outside the actuator limits (clamped before use).
    pub clamped: u64,
    /// Steps run on the failsafe.
    pub failsafe_steps: u64,
    /// Realtime: steps at whose tick the command for the previous state had
    /// not arrived. Lockstep: steps whose command timed out.
    pub late_commands: u64,
    /// Latency from publishing a state to receiving its command (µs), sorted.
    #[serde(skip)]
    pub latency_us: Vec<f64>,
    pub latency_us_p50: f64,
    pub latency_us_p99: f64,
    pub latency_us_max: f64,
    pub rejected: u64,
    #[serde(skip)]
    pub log: Vec<TwinRow>,
}

fn state_msg(run_id: &str, plant: &Plant, events: Vec<EventMsg>, failsafe: bool) -> StateMsg {
    StateMsg {
        schema: SCHEMA,
        run_id: run_id.to_string(),
        k: plant.k(),
        t: plant.t(),
        dt: plant.config().dt,
        v: plant.v_measured(),
        s: plant.s_applied(),
        events,
        failsafe,
        limits: plant
            .k()
            .is_multiple_of(100)
            .then_some(plant.config().limits),
    }
}

/// Runs the twin until `steps` are done or `shutdown` resolves.
pub async fn run(
    cfg: TwinService,
    session: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<TwinReport> {
    cfg.plant
        .validate("twin config")
        .map_err(|e| anyhow!("{e}"))?;
    keys::check_vehicle(&cfg.vehicle).map_err(anyhow::Error::msg)?;
    let v = &cfg.vehicle;
    let run_id = cfg.run_id.clone().unwrap_or_else(|| {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        format!("{:x}-{:x}", cfg.plant.seed, nanos)
    });
    let state_key = keys::state(v);
    let rpm_key = keys::rpm(v);
    let status_key = keys::status(v, "twin");
    let zerr = |e: zenoh::Error| anyhow!("{e}");
    let _token = session
        .liveliness()
        .declare_token(keys::alive(v, "twin"))
        .await
        .map_err(zerr)?;
    let rpm_sub = session.declare_subscriber(&rpm_key).await.map_err(zerr)?;
    let publisher = session
        .declare_publisher(&state_key)
        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
        // Express: sent at once, not batched (the loop waits on every message).
        .express(true)
        .await
        .map_err(zerr)?;
    if let Some(wait) = cfg.wait_for_controller {
        let until = Instant::now() + wait;
        for service in &cfg.wait_for {
            let key = keys::alive(v, service);
            'wait: while Instant::now() < until {
                if let Ok(replies) = session
                    .liveliness()
                    .get(&key)
                    .timeout(Duration::from_millis(200))
                    .await
                {
                    while let Ok(reply) = replies.recv_async().await {
                        if reply.result().is_ok() {
                            break 'wait;
                        }
                    }
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    }
    info!(run_id = %run_id, clock = ?cfg.clock, "twin started");

    let limits = cfg.plant.limits;
    let dt = cfg.plant.dt;
    let mut plant = Plant::new(cfg.plant.clone());
    let mut counters = Counters::default();
    let started = Instant::now();
    let mut last_status = Instant::now();
    let mut log = Vec::new();
    let (mut clamped, mut failsafe_steps, mut late) = (0u64, 0u64, 0u64);
    let mut latency = Vec::new();
    let mut events = Vec::new();
    let mut failsafe = false;
    tokio::pin!(shutdown);

    let mut interval = tokio::time::interval(Duration::from_secs_f64(dt));
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
    // Realtime: the latest command and when it arrived.
    let mut latest: Option<(f64, Instant)> = None;

    loop {
        let msg = state_msg(&run_id, &plant, std::mem::take(&mut events), failsafe);
        publisher
            .put(auvtwin_protocol::encode(&msg))
            .await
            .map_err(zerr)?;
        let published = Instant::now();
        if cfg.steps.is_some_and(|n| plant.k() >= n) {
            break;
        }
        let s_prev = plant.s_applied();
        let k = plant.k();
        let mut command: Option<f64> = None;
        let mut stop = false;
        match cfg.clock {
            Clock::Lockstep => {
                let deadline = tokio::time::sleep(cfg.command_timeout);
                tokio::pin!(deadline);
                while command.is_none() {
                    tokio::select! {
                        biased;
                        _ = &mut shutdown => { stop = true; break; }
                        r = rpm_sub.recv_async() => {
                            let Ok(sample) = r else { stop = true; break; };
                            match decode::<RpmMsg>(&sample.payload().to_bytes()) {
                                Ok(m) if m.run_id == run_id && m.k == k => {
                                    latency.push(published.elapsed().as_secs_f64() * 1e6);
                                    command = Some(m.s);
                                }
                                Ok(m) => {
                                    counters.inc("stale_commands");
                                    debug!(k = m.k, expected = k, "stale command");
                                }
                                Err(e) => counters.reject(&rpm_key, &e),
                            }
                        }
                        _ = &mut deadline => { late += 1; break; }
                    }
                }
            }
            Clock::Realtime => {
                let mut answered = false;
                loop {
                    tokio::select! {
                        biased;
                        _ = &mut shutdown => { stop = true; break; }
                        _ = interval.tick() => break,
                        r = rpm_sub.recv_async() => {
                            let Ok(sample) = r else { stop = true; break; };
                            match decode::<RpmMsg>(&sample.payload().to_bytes()) {
                                Ok(m) if m.run_id == run_id => {
                                    if m.k == k {
                                        answered = true;
                                        latency.push(published.elapsed().as_secs_f64() * 1e6);
                                    } else {
                                        counters.inc("stale_commands");
                                    }
                                    latest = Some((m.s, Instant::now()));
                                }
                                Ok(_) => counters.inc("stale_commands"),
                                Err(e) => counters.reject(&rpm_key, &e),
                            }
                        }
                    }
                }
                if !stop && k > 0 && !answered {
                    late += 1;
                }
                command = latest
                    .filter(|(_, at)| at.elapsed() <= cfg.command_timeout)
                    .map(|(s, _)| s);
            }
        }
        if stop {
            break;
        }
        failsafe = command.is_none();
        let s = match command {
            Some(s) => {
                let (c, changed) = limits.clamp(s, s_prev);
                if changed && (c - s).abs() > 1e-9 {
                    clamped += 1;
                    counters.inc("clamped");
                }
                c
            }
            None => {
                failsafe_steps += 1;
                counters.inc("failsafe_steps");
                // Ramp towards 0 within the rate limit.
                limits.clamp(0.0, s_prev).0
            }
        };
        let v_true = plant.v_true();
        let report = plant.step(s);
        events = report
            .events
            .iter()
            .map(|e| EventMsg {
                parameter: e.parameter.name().to_string(),
                scale: e.scale,
            })
            .collect();
        if !events.is_empty() {
            info!(k = report.k, ?events, "plant event");
        }
        if cfg.keep_log {
            log.push(TwinRow {
                k,
                t: k as f64 * dt,
                v: msg.v,
                v_true,
                s,
                failsafe,
            });
        }
        if last_status.elapsed() >= cfg.status_period {
            last_status = Instant::now();
            counters.set("step", plant.k() as f64);
            counters.set("late_commands", late as f64);
            let st = status_msg(
                "twin",
                "running",
                started.elapsed().as_secs_f64(),
                &counters,
            );
            put(session, &status_key, &st).await?;
        }
    }
    counters.set("step", plant.k() as f64);
    let st = status_msg(
        "twin",
        "stopping",
        started.elapsed().as_secs_f64(),
        &counters,
    );
    put(session, &status_key, &st).await?;
    latency.sort_by(f64::total_cmp);
    let pct = |p: f64| -> f64 {
        if latency.is_empty() {
            return f64::NAN;
        }
        let rank = ((p / 100.0) * latency.len() as f64).ceil() as usize;
        latency[rank.clamp(1, latency.len()) - 1]
    };
    let (latency_us_p50, latency_us_p99) = (pct(50.0), pct(99.0));
    let latency_us_max = latency.last().copied().unwrap_or(f64::NAN);
    info!(steps = plant.k(), "twin stopped");
    Ok(TwinReport {
        run_id,
        steps: plant.k(),
        wall_s: started.elapsed().as_secs_f64(),
        clamped,
        failsafe_steps,
        late_commands: late,
        latency_us: latency,
        latency_us_p50,
        latency_us_p99,
        latency_us_max,
        rejected: counters.get("rejected") as u64,
        log,
    })
}
