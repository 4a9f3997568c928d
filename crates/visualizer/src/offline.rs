//! The visualizer beside the offline loop (the lockstep demo): the loop
//! hands it each message as its wire payload, one copy into a mailbox; a
//! thread at idle priority plots them, as the service's worker does.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use auvtwin_node::dispatch::{set_thread_priority, Mailbox, Priority};
use auvtwin_wire::{keys, Stats};

use crate::driver::{decode_input, open, Opened, MAX_VEHICLES};
use crate::logger::VehicleLog;
use crate::ranking::SharedRanking;
use crate::service::{VisualizerError, VisualizerReport, VisualizerSettings};

/// A visualizer fed by a loop in this process.
#[derive(Debug)]
pub struct OfflineVisualizer {
    mailbox: Arc<Mailbox>,
    worker: std::thread::JoinHandle<Result<VisualizerReport, VisualizerError>>,
}

impl OfflineVisualizer {
    /// Opens the sinks and starts the plotting thread.
    pub fn open(cfg: &VisualizerSettings) -> Result<Self, VisualizerError> {
        let Opened { rec, focus, .. } = open(cfg)?;
        let mailbox = Arc::new(Mailbox::polled().bounded(auvtwin_node::driver::MAX_QUEUED_BYTES));
        let worker = {
            let mailbox = mailbox.clone();
            std::thread::Builder::new()
                .name("auvtwin-visualizer".into())
                .spawn(move || plot(rec, &mailbox, focus))
                .map_err(|source| auvtwin_node::NodeError::Thread {
                    name: "auvtwin-visualizer".into(),
                    source,
                })?
        };
        Ok(OfflineVisualizer { mailbox, worker })
    }

    /// One message on its key (never blocks the loop).
    pub fn push(&self, key: &str, payload: &[u8]) {
        self.mailbox.push(key, payload);
    }

    /// Plots what is queued, flushes every sink and reports.
    pub fn finish(self) -> Result<VisualizerReport, VisualizerError> {
        self.mailbox.close();
        let mut report = self
            .worker
            .join()
            .map_err(|_| VisualizerError::WorkerPanicked)??;
        report.dropped_samples = self.mailbox.dropped();
        Ok(report)
    }
}

/// The plotting thread: each vehicle's plots, made as it first appears.
fn plot(
    rec: rerun::RecordingStream,
    mailbox: &Mailbox,
    focus: Option<String>,
) -> Result<VisualizerReport, VisualizerError> {
    set_thread_priority(Priority::Idle);
    let mut logs: BTreeMap<String, VehicleLog> = BTreeMap::new();
    let ranking = SharedRanking::default();
    let mut report = VisualizerReport::default();
    let mut batch = Vec::new();
    loop {
        let more = mailbox.take_into(&mut batch, Duration::from_millis(2));
        for (key, bytes) in Mailbox::entries(&batch) {
            let Some(k) = keys::parse(key) else { continue };
            let Some(input) = decode_input(k.kind, k.vehicle, bytes) else {
                continue;
            };
            if !logs.contains_key(k.vehicle) {
                if logs.len() >= MAX_VEHICLES {
                    report.dropped_vehicles += 1;
                    continue;
                }
                let log = VehicleLog::new(rec.clone(), k.vehicle, logs.len())
                    .map_err(|e| VisualizerError::Log(Box::new(e)))?
                    .with_ranking(ranking.clone());
                logs.insert(k.vehicle.to_string(), log);
            }
            if let Some(log) = logs.get_mut(k.vehicle) {
                log.take(input);
            }
        }
        if !more {
            break;
        }
    }
    for (v, log) in logs.iter_mut() {
        log.flush_series()
            .map_err(|e| VisualizerError::Log(Box::new(e)))?;
        report.counts.merge(log.counts());
        report.rejected += log.rejections().total();
        if focus.as_deref() == Some(v.as_str()) {
            report.speed_samples = log.counts().speed_samples;
        }
    }
    report.focus = focus;
    rec.flush_blocking()
        .map_err(|e| VisualizerError::Log(Box::new(e)))?;
    Ok(report)
}
