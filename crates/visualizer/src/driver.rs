//! The visualizer's Zenoh driver with rerun: subscribes to `auv/**`, logs
//! every vehicle it serves, each in its own entity tree.

use std::future::Future;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Duration;

use auvtwin_node::dispatch::{set_thread_priority, Mailbox, Priority};
use auvtwin_node::fleet;
use auvtwin_node::membership::{Change, Membership};
use auvtwin_node::NodeError;
use auvtwin_wire::{decode_for, keys, status_msg, Counters, ModelMsg, RpmMsg, StateMsg};
use tracing::{info, warn};

use crate::blueprint::TimeWindow;
use crate::logger::Logger;
use crate::service::{LogCounts, VisualizerError, VisualizerReport, VisualizerService};

/// What the worker shares with the status timer.
#[derive(Debug, Clone, Default)]
struct Progress {
    counters: Counters,
    counts: LogCounts,
    vehicles: Vec<String>,
}

/// Runs until `shutdown` resolves, then drains what was received, flushes
/// every sink and returns.
///
/// Samples are taken off Zenoh in a callback that only copies the bytes into
/// a mailbox, so the visualizer never holds up the loop, and nothing is
/// dropped: the mailbox is drained completely before returning.
pub async fn run(
    cfg: VisualizerService,
    session: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<VisualizerReport, VisualizerError> {
    if cfg.sinks.is_empty() {
        return Err(VisualizerError::NoSink);
    }
    if let Some(f) = &cfg.focus {
        keys::check_vehicle(f).map_err(VisualizerError::Focus)?;
        if !cfg.vehicles.contains(f) {
            return Err(VisualizerError::FocusNotServed {
                focus: f.clone(),
                vehicles: cfg.vehicles.to_string(),
            });
        }
    }
    let fleet_layout = cfg.vehicles.list().is_none_or(|l| l.len() > 1);
    let focus = cfg
        .focus
        .clone()
        .or_else(|| cfg.vehicles.first().map(str::to_string));
    // The callback runs on the publisher's path when the loop shares this
    // session: it only appends the key and the payload's bytes to a mailbox
    // (one uncontended lock, a copy into a buffer whose capacity is kept: no
    // allocation per sample, and the sample is freed on the thread that
    // allocated it). The worker swaps the mailbox for an empty buffer.
    let mailbox = Arc::new(Mailbox::polled().bounded(MAX_QUEUED_BYTES));
    let sub = session
        .declare_subscriber("auv/**")
        .callback({
            let mailbox = mailbox.clone();
            let vehicles = cfg.vehicles.clone();
            move |sample| {
                let key = sample.key_expr().as_str();
                if keys::parse(key).is_some_and(|k| vehicles.contains(k.vehicle)) {
                    mailbox.push(key, &sample.payload().to_bytes())
                }
            }
        })
        .await
        .map_err(NodeError::zenoh("subscribing", "auv/**"))?;
    let mut members = Membership::start(session, "visualizer", &cfg.vehicles, false).await?;
    for v in cfg.vehicles.list().unwrap_or_default() {
        members.serve(session, v).await?;
    }
    let started = std::time::Instant::now();
    info!(vehicles = %cfg.vehicles, "visualizer started");

    // The logger runs on its own thread at the lowest scheduling priority:
    // rerun's calls are synchronous, and plotting is background work that
    // must not take CPU from the loop (it catches up whenever the loop waits).
    let (opened_tx, opened_rx) = mpsc::channel::<Result<(), VisualizerError>>();
    let progress = Arc::new(std::sync::Mutex::new(Progress::default()));
    let sinks = cfg.sinks.clone();
    let worker = {
        let (mailbox, progress, focus) = (mailbox.clone(), progress.clone(), focus.clone());
        std::thread::Builder::new()
            .name("auvtwin-visualizer".into())
            .spawn(
                move || -> Result<(Logger, Counters, Option<String>), VisualizerError> {
                    set_thread_priority(Priority::Idle);
                    // Opened here so that rerun's own threads (batcher, sinks)
                    // inherit the low priority. With a focus known the layout is
                    // the recording's default; with '*' it is sent when the first
                    // vehicle appears.
                    let window = match sinks.is_live() {
                        true => TimeWindow::LIVE,
                        false => TimeWindow::WholeRun,
                    };
                    let layout = focus
                        .as_deref()
                        .map(|f| crate::blueprint::blueprint(f, fleet_layout, window));
                    let rec = match sinks.open("auvtwin", layout) {
                        Ok(r) => {
                            let _ = opened_tx.send(Ok(()));
                            r
                        }
                        Err(e) => {
                            let _ = opened_tx.send(Err(e));
                            return Err(VisualizerError::WorkerStopped);
                        }
                    };
                    let mut logger = Logger::new(rec);
                    let mut counters = Counters::default();
                    let mut focus = focus;
                    let mut batch = Vec::new();
                    loop {
                        let more = mailbox.take_into(&mut batch, Duration::from_millis(2));
                        for (key, bytes) in Mailbox::entries(&batch) {
                            handle(&mut logger, &mut counters, key, bytes);
                        }
                        if focus.is_none() {
                            if let Some(v) = logger.vehicles().next().map(str::to_string) {
                                if let Err(e) =
                                    crate::blueprint::blueprint(&v, fleet_layout, window)
                                        .send(logger.stream(), true)
                                {
                                    warn!(error = %e, "sending the layout");
                                }
                                focus = Some(v);
                            }
                        }
                        if let Ok(mut p) = progress.lock() {
                            p.counters = counters.clone();
                            p.counts = logger.counts().clone();
                            if p.vehicles.len() != logger.counts().vehicles {
                                p.vehicles = logger.vehicles().map(str::to_string).collect();
                            }
                        }
                        if !more {
                            break;
                        }
                    }
                    logger
                        .flush()
                        .map_err(|e| VisualizerError::Log(Box::new(e)))?;
                    Ok((logger, counters, focus))
                },
            )
            .map_err(|source| NodeError::Thread {
                name: "auvtwin-visualizer".into(),
                source,
            })?
    };
    let opened = tokio::task::spawn_blocking(move || opened_rx.recv())
        .await
        .map_err(|_| VisualizerError::WorkerPanicked)?;
    match opened {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(e),
        Err(_) => return Err(VisualizerError::WorkerStopped),
    }

    tokio::pin!(shutdown);
    let mut tick = tokio::time::interval(cfg.status_period);
    let mut statuses = fleet::Statuses::new("visualizer");
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            change = members.next() => {
                if let Change::Twins { joined, left } = change {
                    for v in left {
                        members.leave(&v);
                    }
                    for v in joined {
                        members.serve(session, &v).await?;
                    }
                }
            }
            _ = tick.tick() => {
                let p = progress.lock().map(|p| p.clone()).unwrap_or_default();
                let mut c = p.counters;
                c.set("states", p.counts.states as f64);
                c.set("commands", p.counts.commands as f64);
                c.set("models", p.counts.models as f64);
                c.set("vehicles", p.counts.vehicles as f64);
                c.set("queued_bytes", mailbox.pending_bytes() as f64);
                c.set("dropped_samples", mailbox.dropped() as f64);
                let st = status_msg("visualizer", "running", started.elapsed().as_secs_f64(), &c);
                for v in &p.vehicles {
                    statuses.put(session, v, &st).await;
                }
            }
        }
    }
    // No more samples: undeclare, then let the worker drain the mailbox.
    sub.undeclare()
        .await
        .map_err(NodeError::zenoh("undeclaring the subscriber", "auv/**"))?;
    mailbox.close();
    let (logger, counters, focus) = tokio::task::spawn_blocking(move || worker.join())
        .await
        .map_err(|_| VisualizerError::WorkerPanicked)?
        .map_err(|_| VisualizerError::WorkerPanicked)??;
    drop(members);
    info!(states = logger.counts().states, "visualizer stopped");
    Ok(VisualizerReport {
        counts: logger.counts().clone(),
        rejected: counters.get("rejected") as u64,
        dropped_samples: mailbox.dropped(),
        dropped_vehicles: counters.get("dropped_vehicles") as u64,
        speed_samples: focus.as_deref().map_or(0, |f| logger.speed_samples(f)),
        focus,
    })
}

/// Bytes of samples waiting for the logger at most (a flood on `auv/**`
/// past it is dropped and counted, `dropped_samples`; the loop never waits).
pub const MAX_QUEUED_BYTES: usize = 64 * 1024 * 1024;

/// Vehicles logged at most; samples of further vehicles are dropped and
/// counted (`dropped_vehicles`).
pub const MAX_VEHICLES: usize = 4096;

/// Routes one sample by key: `auv/{v}/state`, `auv/{v}/rpm`, `auv/{v}/model`.
fn handle(logger: &mut Logger, counters: &mut Counters, key: &str, bytes: &[u8]) {
    let Some(k) = keys::parse(key) else {
        return;
    };
    let v = k.vehicle;
    if !logger.knows(v) && logger.counts().vehicles >= MAX_VEHICLES {
        counters.inc("dropped_vehicles");
        return;
    }
    let result = match k.kind {
        "state" => match decode_for::<StateMsg>(bytes, v) {
            Ok(m) => logger.state(v, &m),
            Err(e) => {
                counters.reject(key, &e);
                Ok(())
            }
        },
        "rpm" => match decode_for::<RpmMsg>(bytes, v) {
            Ok(m) => logger.command(v, &m),
            Err(e) => {
                counters.reject(key, &e);
                Ok(())
            }
        },
        "model" => match decode_for::<ModelMsg>(bytes, v) {
            Ok(m) => logger.model(v, &m),
            Err(e) => {
                counters.reject(key, &e);
                Ok(())
            }
        },
        _ => Ok(()),
    };
    if let Err(e) = result {
        warn!(key, error = %e, "rerun logging failed");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use auvtwin_wire::encode;

    fn state(vehicle: &str, k: u64) -> Vec<u8> {
        let mut m = crate::logger::tests::state("r", k);
        m.vehicle = vehicle.into();
        encode(&m).unwrap()
    }

    #[test]
    fn vehicles_past_the_bound_are_dropped_and_counted() {
        let (rec, _storage) = rerun::RecordingStreamBuilder::new("test")
            .memory()
            .expect("an in-memory recording");
        let mut logger = Logger::new(rec);
        let mut counters = Counters::default();
        for i in 0..MAX_VEHICLES + 3 {
            handle(
                &mut logger,
                &mut counters,
                &format!("auv/v{i}/state"),
                &state(&format!("v{i}"), 0),
            );
        }
        assert_eq!(logger.counts().vehicles, MAX_VEHICLES);
        assert_eq!(counters.get("dropped_vehicles"), 3.0);
        // A vehicle already logged is still served.
        handle(&mut logger, &mut counters, "auv/v0/state", &state("v0", 1));
        assert_eq!(logger.counts().states, MAX_VEHICLES as u64 + 1);
        // Another vehicle's state on v0's key is refused, not logged as v0's.
        handle(&mut logger, &mut counters, "auv/v0/state", &state("v1", 2));
        assert_eq!(logger.counts().states, MAX_VEHICLES as u64 + 1);
        assert_eq!(counters.get("misrouted"), 1.0);
    }
}
