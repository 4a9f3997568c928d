//! A mission to MCAP and back: `record` writes every sample on the wire as
//! it arrives (the Zenoh driver of [`auvtwin_bag::Recorder`]), `replay`
//! puts a recording's samples back on their keys, paced by their log times.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use auvtwin_bag::{read_recording, RecordError, RecordSummary, Recorder};
use auvtwin_node::dispatch::{spawn_worker, Mailbox, Priority};
use auvtwin_node::fleet::{self, Traffic};
use auvtwin_node::NodeError;
use auvtwin_wire::{keys, Kind, Role, Vehicles};
use serde::Serialize;
use tracing::{info, warn};
use zenoh::qos::CongestionControl;

/// A recording or a replay that failed, naming the file, the key or the
/// service waited for.
#[derive(Debug, thiserror::Error)]
pub enum MissionError {
    #[error(transparent)]
    Node(#[from] NodeError),
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error("the recording's writer thread stopped")]
    Writer,
    #[error("replay speed {0}: must be finite and > 0")]
    Speed(f64),
    #[error("waiting for {role}: none alive within {wait_s:.1} s for {missing:?}")]
    NotAlive {
        role: Role,
        wait_s: f64,
        missing: Vec<String>,
    },
}

type Result<T, E = MissionError> = std::result::Result<T, E>;

/// The recorder and the first error it met, shared by the worker that
/// writes and [`Recording::finish`].
type Shared = Arc<Mutex<(Option<Recorder>, Option<RecordError>)>>;

/// The most bytes of samples a recording holds before its writer takes
/// them (every 20 ms): 64 MiB, about 30 s of a 1000-vehicle fleet at 10 Hz.
pub const RECORD_QUEUE_BYTES: usize = 64 << 20;

/// A recording running on a session: its subscribers copy each sample,
/// with its receive time, into a polled mailbox (no allocation, no thread
/// woken); a worker thread takes them every 20 ms, compresses and writes.
/// Nothing of it is on the loop's path. The mailbox holds at most
/// [`RECORD_QUEUE_BYTES`]: a disk slower than the wire for that long, or a
/// flood of puts, drops samples (counted in the summary's `dropped`, and
/// logged) instead of growing the recorder's memory without bound.
#[derive(Debug)]
pub struct Recording {
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    mailbox: Arc<Mailbox>,
    shared: Shared,
    worker: Option<std::thread::JoinHandle<()>>,
}

fn lock(shared: &Shared) -> std::sync::MutexGuard<'_, (Option<Recorder>, Option<RecordError>)> {
    shared.lock().unwrap_or_else(|p| p.into_inner())
}

/// The JSON Schema of a key's payload, for the recording's channels.
pub fn schema_for(key: &str) -> Option<(String, String)> {
    keys::parse(key).and_then(|k| auvtwin_wire::json_schema(k.kind))
}

/// Starts recording `vehicles` (every vehicle: `auv/**`) to `path`.
pub async fn start_recording(
    session: &zenoh::Session,
    path: &Path,
    vehicles: &Vehicles,
) -> Result<Recording> {
    let recorder = Recorder::create(path, schema_for)?;
    let shared: Shared = Arc::new(Mutex::new((Some(recorder), None)));
    let mailbox = Arc::new(Mailbox::polled().bounded(RECORD_QUEUE_BYTES));
    let write = |shared: &Shared, f: &mut dyn FnMut(&mut Recorder) -> Result<(), RecordError>| {
        let mut g = lock(shared);
        let (rec, err) = &mut *g;
        if err.is_some() {
            return;
        }
        if let Some(r) = rec.as_mut() {
            if let Err(e) = f(r) {
                warn!(error = %format!("{e:#}"), "recording stopped");
                *err = Some(e);
            }
        }
    };
    let worker = spawn_worker(
        "auvtwin-record",
        Priority::Normal,
        mailbox.clone(),
        Duration::from_millis(20),
        {
            let shared = shared.clone();
            move |key, bytes| {
                let Some((stamp, payload)) = bytes.split_first_chunk::<8>() else {
                    return;
                };
                let t = u64::from_le_bytes(*stamp);
                write(&shared, &mut |r| r.write(key, payload, t));
            }
        },
        {
            let shared = shared.clone();
            move || write(&shared, &mut |r| r.flush_due())
        },
    )?;
    let exprs: Vec<String> = match vehicles {
        Vehicles::Alive(p) => vec![format!("auv/{}/**", keys::vehicle_chunk(p))],
        Vehicles::List(vs) => vs.iter().map(|v| format!("auv/{v}/**")).collect(),
    };
    let mut subscribers = Vec::with_capacity(exprs.len());
    for ke in exprs {
        let mailbox = mailbox.clone();
        let sub = session
            .declare_subscriber(ke.clone())
            .callback(move |s: zenoh::sample::Sample| {
                let stamp = auvtwin_domain::unix_ns().to_le_bytes();
                mailbox.push_parts(s.key_expr().as_str(), &[&stamp, &s.payload().to_bytes()]);
            })
            .await
            .map_err(NodeError::zenoh("subscribing", ke))?;
        subscribers.push(sub);
    }
    info!(file = %path.display(), "recording");
    Ok(Recording {
        subscribers,
        mailbox,
        shared,
        worker: Some(worker),
    })
}

impl Recording {
    /// Stops the subscribers, writes what is queued, and completes the file.
    pub async fn finish(mut self) -> Result<RecordSummary> {
        for s in self.subscribers.drain(..) {
            let _ = s.undeclare().await;
        }
        self.mailbox.close();
        let worker = self.worker.take().expect("finished once");
        tokio::task::spawn_blocking(move || worker.join())
            .await
            .map_err(|_| MissionError::Writer)?
            .map_err(|_| MissionError::Writer)?;
        let (rec, err) = {
            let mut g = lock(&self.shared);
            (g.0.take(), g.1.take())
        };
        if let Some(e) = err {
            return Err(e.into());
        }
        let mut summary = rec.ok_or(MissionError::Writer)?.finish()?;
        summary.dropped = self.mailbox.dropped();
        if summary.dropped > 0 {
            warn!(file = %summary.file, dropped = summary.dropped, "recording: samples dropped, the writer fell behind (its queue holds {} MiB)", RECORD_QUEUE_BYTES >> 20);
        }
        info!(file = %summary.file, messages = summary.messages, "recording finished");
        Ok(summary)
    }
}

/// How fast a replay goes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pace {
    /// Log times scaled by 1 / X (1: as recorded).
    Speed(f64),
    /// As fast as the subscribers take them (puts block when they fall behind).
    AsFastAsPossible,
}

/// What `replay` puts back.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    pub file: PathBuf,
    pub pace: Pace,
    /// The vehicles replayed (`Alive`: every vehicle in the recording).
    pub vehicles: Vehicles,
    /// Key kinds replayed; empty: every kind.
    pub only: Vec<Kind>,
    /// Services whose liveliness token (`auv/{v}/alive/{service}`) every
    /// replayed vehicle must have before the first sample.
    pub wait_for: Vec<Role>,
    pub wait: Duration,
}

/// What a replay put back.
#[derive(Debug, Clone, Serialize)]
pub struct ReplaySummary {
    pub file: String,
    pub messages: u64,
    pub per_key: BTreeMap<String, u64>,
    /// The recording ended before its footer (a recorder that was killed).
    pub cut_short: bool,
    /// Recorded seconds (first to last log time) and wall seconds taken.
    pub recorded_s: f64,
    pub wall_s: f64,
}

/// Replays a recording on `session` until its end or `stop`.
pub async fn replay(
    session: &zenoh::Session,
    opts: &ReplayOptions,
    stop: impl std::future::Future<Output = ()>,
) -> Result<ReplaySummary> {
    if let Pace::Speed(x) = opts.pace {
        if !(x.is_finite() && x > 0.0) {
            return Err(MissionError::Speed(x));
        }
    }
    let file = opts.file.clone();
    let (recorded, cut_short) = tokio::task::spawn_blocking(move || read_recording(&file))
        .await
        .map_err(|_| MissionError::Writer)??;
    if cut_short {
        warn!(file = %opts.file.display(), "the recording ends before its footer: replaying up to its last complete chunk");
    }
    let picked: Vec<_> = recorded
        .into_iter()
        .filter(|m| match keys::parse(&m.key) {
            Some(k) => {
                opts.vehicles.contains(k.vehicle)
                    && (opts.only.is_empty() || opts.only.contains(&k.kind))
            }
            None => false,
        })
        .collect();
    let mut vehicles: Vec<String> = picked
        .iter()
        .filter_map(|m| keys::parse(&m.key).map(|k| k.vehicle.to_string()))
        .collect();
    vehicles.sort();
    vehicles.dedup();
    for role in &opts.wait_for {
        let found = fleet::wait_alive(session, *role, &vehicles, opts.wait).await;
        let missing: Vec<String> = vehicles
            .iter()
            .filter(|v| !found.contains(v))
            .cloned()
            .collect();
        if !missing.is_empty() {
            return Err(MissionError::NotAlive {
                role: *role,
                wait_s: opts.wait.as_secs_f64(),
                missing,
            });
        }
    }
    let mut publishers: BTreeMap<String, zenoh::pubsub::Publisher<'static>> = BTreeMap::new();
    let mut per_key: BTreeMap<String, u64> = BTreeMap::new();
    let first = picked.first().map_or(0, |m| m.log_time);
    let last = picked.last().map_or(0, |m| m.log_time);
    let started = Instant::now();
    let mut messages = 0u64;
    tokio::pin!(stop);
    for m in &picked {
        if let Pace::Speed(x) = opts.pace {
            let at = Duration::from_secs_f64(m.log_time.saturating_sub(first) as f64 * 1e-9 / x);
            let until = tokio::time::Instant::from_std(started + at);
            if until > tokio::time::Instant::now() {
                tokio::select! {
                    _ = tokio::time::sleep_until(until) => {}
                    _ = &mut stop => break,
                }
            }
        } else if messages.is_multiple_of(256) {
            let stopped = tokio::select! {
                biased;
                _ = &mut stop => true,
                _ = std::future::ready(()) => false,
            };
            if stopped {
                break;
            }
        }
        if !publishers.contains_key(&m.key) {
            let traffic = match keys::parse(&m.key).map(|k| k.kind) {
                Some(Kind::Model | Kind::ModelHeld) => Traffic::Model,
                Some(Kind::Status) => Traffic::Status,
                _ => Traffic::Loop,
            };
            let p = fleet::publisher(
                session,
                m.key.clone(),
                traffic,
                CongestionControl::Block,
                zenoh::bytes::Encoding::APPLICATION_JSON,
            )
            .await?;
            publishers.insert(m.key.clone(), p);
        }
        publishers[&m.key]
            .put(m.data.clone())
            .await
            .map_err(NodeError::zenoh("putting", m.key.clone()))?;
        messages += 1;
        *per_key.entry(m.key.clone()).or_insert(0) += 1;
    }
    Ok(ReplaySummary {
        file: opts.file.display().to_string(),
        messages,
        per_key,
        cut_short,
        recorded_s: last.saturating_sub(first) as f64 * 1e-9,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

impl std::fmt::Display for ReplaySummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "replayed      {} messages on {} keys from {} ({:.1} s recorded, {:.2} s wall){}",
            self.messages,
            self.per_key.len(),
            self.file,
            self.recorded_s,
            self.wall_s,
            if self.cut_short { ", cut short" } else { "" }
        )
    }
}

/// The printed summary of a recording.
#[derive(Debug, Clone, Serialize)]
pub struct RecordReport {
    #[serde(flatten)]
    pub summary: RecordSummary,
}

impl std::fmt::Display for RecordReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = &self.summary;
        writeln!(
            f,
            "recorded      {} messages on {} keys to {}",
            s.messages,
            s.per_key.len(),
            s.file
        )?;
        if s.not_json > 0 {
            writeln!(f, "not JSON      {} payloads (not written)", s.not_json)?;
        }
        Ok(())
    }
}
