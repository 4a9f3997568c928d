//! The visualizer as a Zenoh service: subscribes to `auv/**`, logs to rerun.

use std::future::Future;
use std::sync::mpsc;
use std::time::Duration;

use anyhow::{anyhow, Result};
use auvtwin_protocol::{decode, keys, put, status_msg, Counters, ModelMsg, RpmMsg, StateMsg};
use tracing::{info, warn};

use crate::logger::{LogCounts, Logger};
use crate::sinks::Sinks;

/// Settings of the visualizer service.
#[derive(Debug, Clone)]
pub struct VisualizerService {
    /// The vehicle the blueprint lays out (every vehicle is logged).
    pub vehicle: String,
    pub sinks: Sinks,
    pub status_period: Duration,
}

/// What a visualizer run logged.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct VisualizerReport {
    pub counts: LogCounts,
    pub rejected: u64,
    /// Speed samples logged for the blueprint's vehicle.
    pub speed_samples: u64,
}

/// Runs until `shutdown` resolves, then drains what was received, flushes
/// every sink and returns.
///
/// Samples are taken off Zenoh in a callback that only queues the bytes, so
/// the visualizer never holds up the loop, and nothing is dropped: the queue
/// is unbounded and is drained completely before returning.
pub async fn run(
    cfg: VisualizerService,
    session: &zenoh::Session,
    shutdown: impl Future<Output = ()>,
) -> Result<VisualizerReport> {
    if cfg.sinks.is_empty() {
        return Err(anyhow!(
            "visualizer: no sink (use --spawn, --connect URL or --save FILE.rrd)"
        ));
    }
    keys::check_vehicle(&cfg.vehicle).map_err(anyhow::Error::msg)?;
    let zerr = |e: zenoh::Error| anyhow!("{e}");
    // The callback runs on the publisher's path when the loop shares this
    // session: it only appends the key and the payload's bytes to an inbox
    // (one uncontended lock, a copy into a buffer whose capacity is kept: no
    // allocation per sample, and the sample is freed on the thread that
    // allocated it). The worker swaps the inbox for an empty buffer.
    let inbox = std::sync::Arc::new(Inbox::default());
    let sub = session
        .declare_subscriber("auv/**")
        .callback({
            let inbox = inbox.clone();
            move |sample| inbox.push(sample.key_expr().as_str(), &sample.payload().to_bytes())
        })
        .await
        .map_err(zerr)?;
    let _token = session
        .liveliness()
        .declare_token(keys::alive(&cfg.vehicle, "visualizer"))
        .await
        .map_err(zerr)?;
    let status_key = keys::status(&cfg.vehicle, "visualizer");
    let started = std::time::Instant::now();
    info!("visualizer started");

    // The logger runs on its own thread at the lowest scheduling priority:
    // rerun's calls are synchronous, and plotting is background work that
    // must not take CPU from the loop (it catches up whenever the loop waits).
    let (stop_tx, stop_rx) = mpsc::channel::<()>();
    let (opened_tx, opened_rx) = mpsc::channel::<Result<()>>();
    let (sinks, blueprint) = (cfg.sinks.clone(), crate::blueprint::blueprint(&cfg.vehicle));
    let worker = std::thread::Builder::new()
        .name("auvtwin-visualizer".into())
        .spawn(move || -> Result<(Logger, Counters)> {
            lower_thread_priority();
            // Opened here so that rerun's own threads (batcher, sinks) inherit
            // the low priority.
            let rec = match sinks.open("auvtwin", blueprint) {
                Ok(r) => {
                    let _ = opened_tx.send(Ok(()));
                    r
                }
                Err(e) => {
                    let msg = format!("{e:#}");
                    let _ = opened_tx.send(Err(e));
                    return Err(anyhow!(msg));
                }
            };
            let mut logger = Logger::new(rec);
            let mut counters = Counters::default();
            let mut batch = Vec::new();
            loop {
                // Checked before draining: whatever was queued before the stop
                // request is handled by this last drain.
                let stopping = !matches!(stop_rx.try_recv(), Err(mpsc::TryRecvError::Empty));
                inbox.take_into(&mut batch);
                for (key, bytes) in Inbox::entries(&batch) {
                    handle(&mut logger, &mut counters, key, bytes);
                }
                if stopping {
                    break;
                }
                std::thread::sleep(Duration::from_millis(2));
            }
            logger.flush()?;
            Ok((logger, counters))
        })?;
    let opened = tokio::task::spawn_blocking(move || opened_rx.recv())
        .await
        .map_err(|e| anyhow!("visualizer worker: {e}"))?;
    match opened {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(e),
        Err(_) => {
            return Err(anyhow!(
                "visualizer worker stopped before opening the recording"
            ))
        }
    }

    tokio::pin!(shutdown);
    let mut tick = tokio::time::interval(cfg.status_period);
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            _ = tick.tick() => {
                let st = status_msg("visualizer", "running", started.elapsed().as_secs_f64(), &Counters::default());
                if let Err(e) = put(session, &status_key, &st).await {
                    warn!(error = %e, "status put failed");
                }
            }
        }
    }
    // No more samples: undeclare, then let the worker drain the queue.
    sub.undeclare().await.map_err(zerr)?;
    let _ = stop_tx.send(());
    let (logger, counters) = tokio::task::spawn_blocking(move || worker.join())
        .await
        .map_err(|e| anyhow!("visualizer worker: {e}"))?
        .map_err(|_| anyhow!("visualizer worker panicked"))??;
    info!(states = logger.counts().states, "visualizer stopped");
    Ok(VisualizerReport {
        counts: logger.counts().clone(),
        rejected: counters.get("rejected") as u64,
        speed_samples: logger.speed_samples(&cfg.vehicle),
    })
}

/// Samples received and not yet logged, as `[key len u32][key][payload len
/// u32][payload]` records in one buffer.
#[derive(Default)]
struct Inbox {
    buf: std::sync::Mutex<Vec<u8>>,
}

impl Inbox {
    fn push(&self, key: &str, payload: &[u8]) {
        let mut b = self.buf.lock().unwrap_or_else(|p| p.into_inner());
        b.extend_from_slice(&(key.len() as u32).to_le_bytes());
        b.extend_from_slice(key.as_bytes());
        b.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        b.extend_from_slice(payload);
    }

    /// Moves everything received into `out` (cleared first; both buffers
    /// keep their capacity).
    fn take_into(&self, out: &mut Vec<u8>) {
        out.clear();
        let mut b = self.buf.lock().unwrap_or_else(|p| p.into_inner());
        std::mem::swap(&mut *b, out);
    }

    fn entries(mut buf: &[u8]) -> impl Iterator<Item = (&str, &[u8])> {
        std::iter::from_fn(move || {
            let mut field = || -> Option<&[u8]> {
                let n = u32::from_le_bytes(buf.get(..4)?.try_into().ok()?) as usize;
                let f = buf.get(4..4 + n)?;
                buf = &buf[4 + n..];
                Some(f)
            };
            let key = std::str::from_utf8(field()?).unwrap_or("");
            Some((key, field()?))
        })
    }
}

/// Routes one sample by key: `auv/{v}/state`, `auv/{v}/rpm`, `auv/{v}/model`.
fn handle(logger: &mut Logger, counters: &mut Counters, key: &str, bytes: &[u8]) {
    let mut parts = key.split('/');
    let (Some("auv"), Some(v), Some(kind)) = (parts.next(), parts.next(), parts.next()) else {
        return;
    };
    if keys::check_vehicle(v).is_err() {
        return;
    }
    let result = match kind {
        "state" => match decode::<StateMsg>(bytes) {
            Ok(m) => logger.state(v, &m),
            Err(e) => {
                counters.reject(key, &e);
                Ok(())
            }
        },
        "rpm" => match decode::<RpmMsg>(bytes) {
            Ok(m) => logger.command(v, &m),
            Err(e) => {
                counters.reject(key, &e);
                Ok(())
            }
        },
        "model" => match decode::<ModelMsg>(bytes) {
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

/// Gives the calling thread the lowest CPU priority: `SCHED_IDLE` on Linux
/// (it runs only on otherwise idle CPU), nice 19 elsewhere. Both are per
/// thread, so only the visualizer's worker is affected.
#[cfg(target_os = "linux")]
#[allow(unsafe_code)]
fn lower_thread_priority() {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: sched_setscheduler reads `param` for the duration of the call;
    // pid 0 is the calling thread. A failure leaves the policy unchanged.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) };
    if rc != 0 {
        warn!("could not lower the visualizer thread's priority");
    }
}

#[cfg(all(unix, not(target_os = "linux")))]
#[allow(unsafe_code)]
fn lower_thread_priority() {
    // SAFETY: setpriority only reads its integer arguments.
    let _ = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, 19) };
}

#[cfg(not(unix))]
fn lower_thread_priority() {}

#[cfg(test)]
mod tests {
    use super::Inbox;

    #[test]
    fn the_inbox_hands_over_every_sample_once_in_order() {
        let inbox = Inbox::default();
        let mut batch = Vec::new();
        for i in 0..1000u32 {
            let payload = vec![i as u8; (i % 7) as usize];
            inbox.push(&format!("auv/v{}/state", i % 3), &payload);
        }
        inbox.take_into(&mut batch);
        let got: Vec<(String, Vec<u8>)> = Inbox::entries(&batch)
            .map(|(k, b)| (k.to_string(), b.to_vec()))
            .collect();
        assert_eq!(got.len(), 1000);
        for (i, (k, b)) in got.iter().enumerate() {
            assert_eq!(k, &format!("auv/v{}/state", i % 3));
            assert_eq!(b, &vec![i as u8; i % 7]);
        }
        // Nothing twice.
        inbox.push("auv/a/rpm", b"x");
        inbox.take_into(&mut batch);
        assert_eq!(Inbox::entries(&batch).count(), 1);
        inbox.take_into(&mut batch);
        assert_eq!(Inbox::entries(&batch).count(), 0);
    }
}
