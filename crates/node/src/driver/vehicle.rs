//! A vehicle the driver serves, and what its threads share.

use super::*;
/// One vehicle a driver serves: its core, the service's extra, and what
/// the driver declared for it.
pub struct Vehicle<S: Service> {
    pub id: String,
    /// Its index in the driver (its timer's).
    pub(super) index: u32,
    pub(super) core: Mutex<S::Core>,
    pub extra: S::Extra,
    pub(super) answering: AtomicBool,
    pub(super) finished: AtomicBool,
    pub(super) queries_answered: AtomicU64,
    pub(super) says: Vec<zenoh::pubsub::Publisher<'static>>,
    pub(super) held: Mutex<Option<zenoh::bytes::ZBytes>>,
    pub(super) declared: Mutex<Declared>,
}

#[derive(Default)]
pub(super) struct Declared {
    pub(super) subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    pub(super) queryable: Option<QueryTask>,
    pub(super) token: Option<zenoh::liveliness::LivelinessToken>,
    /// An active instance's pending token, until its own token is declared.
    pub(super) pending: Option<zenoh::liveliness::LivelinessToken>,
    /// The service's own tokens for the vehicle ([`Service::tokens`]).
    pub(super) tokens: Vec<zenoh::liveliness::LivelinessToken>,
    pub(super) keys: Vec<zenoh::key_expr::KeyExpr<'static>>,
    /// Its model query's key (`auv/{v}/model/**`), declared: a query on it
    /// takes a route the router keeps, where a query on a key never
    /// declared is matched against every key of the fleet, each time (a
    /// 600-vehicle controller's queries stalled the loop's traffic so).
    pub(super) query_key: Option<zenoh::key_expr::KeyExpr<'static>>,
}

impl<S: Service> std::fmt::Debug for Vehicle<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Vehicle").field("id", &self.id).finish()
    }
}

impl<S: Service> Vehicle<S> {
    /// The core, locked (a poisoned lock is taken over: a core is plain data).
    pub fn core(&self) -> std::sync::MutexGuard<'_, S::Core> {
        self.core.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Whether this instance answers the vehicle now.
    pub fn answering(&self) -> bool {
        self.answering.load(Ordering::Acquire)
    }

    /// Model queries answered with the vehicle's held model.
    pub fn queries_answered(&self) -> u64 {
        self.queries_answered.load(Ordering::Relaxed)
    }

    /// Answers model queries for the vehicle with `bytes` from now on.
    pub fn hold(&self, bytes: Vec<u8>) {
        *self.held.lock().unwrap_or_else(|p| p.into_inner()) = Some(bytes.into());
    }
}

/// What a subscription does with a sample of a served vehicle.
pub(super) type Sink<S> = Arc<dyn Fn(&Arc<Vehicle<S>>, &zenoh::sample::Sample) + Send + Sync>;

/// Everything the callbacks, the worker, the timer thread and the loop share.
pub(super) struct Shared<S: Service> {
    pub(super) svc: Arc<S>,
    /// The set served (a prefix set's subscriptions are per kind).
    pub(super) set: Vehicles,
    pub(super) vehicles: RwLock<HashMap<String, Arc<Vehicle<S>>>>,
    /// Every vehicle ever served, by index (the timers name them so).
    pub(super) by_index: RwLock<Vec<Option<Arc<Vehicle<S>>>>>,
    pub(super) timers: Arc<Timers>,
    pub(super) asks: mpsc::UnboundedSender<String>,
    pub(super) finished: AtomicU64,
    pub(super) done: tokio::sync::Notify,
    pub(super) queries_answered: AtomicU64,
    /// A prefix set's samples of vehicles not served yet (their source's
    /// token is still on its way), replayed in order when they are.
    pub(super) early: Mutex<HashMap<String, Early>>,
}

/// Samples of a vehicle heard before it was served: by the index of the
/// hear they came on, since `first`.
pub(super) struct Early {
    pub(super) first: Instant,
    pub(super) samples: Vec<(usize, zenoh::sample::Sample)>,
}

/// Early samples kept per vehicle, and vehicles kept; older than the
/// linger, they are dropped.
pub(super) const EARLY_SAMPLES: usize = 256;
pub(super) const EARLY_VEHICLES: usize = 1024;

impl<S: Service> Shared<S> {
    pub(super) fn new(svc: Arc<S>, set: Vehicles, asks: mpsc::UnboundedSender<String>) -> Self {
        Shared {
            svc,
            set,
            vehicles: RwLock::new(HashMap::new()),
            by_index: RwLock::new(Vec::new()),
            timers: Timers::new(),
            asks,
            finished: AtomicU64::new(0),
            done: tokio::sync::Notify::new(),
            queries_answered: AtomicU64::new(0),
            early: Mutex::new(HashMap::new()),
        }
    }

    /// A service that stops when finished has no vehicle left running.
    pub(super) fn all_finished(&self) -> bool {
        let n = self.vehicles.read().map_or(0, |m| m.len()) as u64;
        self.svc.stops_when_finished() && n > 0 && self.finished.load(Ordering::Acquire) >= n
    }

    pub(super) fn get(&self, v: &str) -> Option<Arc<Vehicle<S>>> {
        self.vehicles
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .get(v)
            .cloned()
    }

    /// A vehicle served here that still has no model (one no longer
    /// served lacks nothing: it is not asked for).
    pub(super) fn lacks_model(&self, v: &str) -> bool {
        self.get(v).is_some_and(|v| !self.svc.has_model(&v.core()))
    }

    /// Keeps a sample of a vehicle not served yet (or, served meanwhile,
    /// hands it on).
    pub(super) fn stash(
        &self,
        vehicle: &str,
        hear: usize,
        s: &zenoh::sample::Sample,
        sink: &Sink<S>,
    ) {
        if !self.set.contains(vehicle) {
            return;
        }
        let mut early = self.early.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(v) = self.get(vehicle) {
            drop(early);
            return sink(&v, s);
        }
        let now = Instant::now();
        early.retain(|_, e| now.duration_since(e.first) < crate::host::DEFAULT_LINGER);
        if early.len() >= EARLY_VEHICLES && !early.contains_key(vehicle) {
            return;
        }
        let e = early.entry(vehicle.to_string()).or_insert_with(|| Early {
            first: now,
            samples: Vec::new(),
        });
        if e.samples.len() < EARLY_SAMPLES {
            e.samples.push((hear, s.clone()));
        }
    }

    pub(super) fn all(&self) -> Vec<Arc<Vehicle<S>>> {
        let mut all: Vec<Arc<Vehicle<S>>> = self
            .vehicles
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .values()
            .cloned()
            .collect();
        all.sort_by(|a, b| a.id.cmp(&b.id));
        all
    }

    /// Runs `f` on the vehicle's core, then carries out its outputs and
    /// re-arms its timer (the calling order).
    pub(super) fn drive(&self, v: &Vehicle<S>, since: Instant, f: impl FnOnce(&mut S::Core)) {
        let mut core = v.core();
        f(&mut core);
        while let Some(out) = core.poll_output() {
            for emit in self.svc.output(v, &mut core, out, since) {
                self.emit(v, emit);
            }
        }
        self.timers.set(v.index, core.poll_timeout());
    }

    pub(super) fn emit(&self, v: &Vehicle<S>, emit: Emit) {
        match emit {
            Emit::Publish {
                say,
                bytes,
                attachment,
            } => {
                let Some(p) = v.says.get(say) else { return };
                let put = p.put(bytes);
                let put = match attachment {
                    Some(a) => put.attachment(a),
                    None => put,
                };
                if let Err(e) = put.wait() {
                    warn!(key = %p.key_expr(), error = %e, "put failed");
                }
            }
            Emit::Hold(bytes) => v.hold(bytes),
            Emit::AskModel => {
                let _ = self.asks.send(v.id.clone());
            }
            Emit::Finished => {
                if !v.finished.swap(true, Ordering::AcqRel) {
                    self.finished.fetch_add(1, Ordering::AcqRel);
                    self.done.notify_one();
                }
            }
        }
    }

    /// A sample for `v` on `port`, on whichever thread handles it.
    pub(super) fn handle(&self, v: &Vehicle<S>, port: u8, sample: Sample<'_>) {
        if let Some(input) = self.svc.input(v, port, sample) {
            let since = Instant::now();
            self.drive(v, since, |c| c.handle_input(input, since));
        }
    }

    /// The due vehicles' timeouts.
    pub(super) fn fire(&self, due: &[u32]) {
        frame(|| {
            for &i in due {
                let v = self
                    .by_index
                    .read()
                    .unwrap_or_else(|p| p.into_inner())
                    .get(i as usize)
                    .cloned()
                    .flatten();
                if let Some(v) = v {
                    let now = Instant::now();
                    self.drive(&v, now, |c| c.handle_timeout(now));
                }
            }
        });
    }
}

/// A model queryable whose replies are put from a task of this process's
/// runtime, never from Zenoh's receiving thread (a fleet query is
/// megabytes of replies; a put that waits for queue room on that thread
/// could hold the very thread that drains the queue).
pub(super) struct QueryTask(pub(super) tokio::task::JoinHandle<()>);

impl Drop for QueryTask {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Queries waiting for their replies, per queryable; beyond this a query
/// is refused (its querier times out) and logged.
pub(super) const QUERIES_PENDING: usize = 1024;
