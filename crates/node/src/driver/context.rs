//! The driver's loop state and what it does for the host's actions.

use super::*;
/// The driver's loop state.
pub(super) struct Context<'a, S: Service> {
    pub(super) session: &'a zenoh::Session,
    pub(super) shared: Arc<Shared<S>>,
    pub(super) statuses: Statuses,
    pub(super) mailbox: Arc<Mailbox>,
    pub(super) prefix_subs: Vec<zenoh::pubsub::Subscriber<()>>,
    /// The prefix subscriptions' sinks, by hear index (for early samples).
    pub(super) prefix_sinks: Vec<Sink<S>>,
    pub(super) departed: Vec<Arc<Vehicle<S>>>,
    pub(super) joined: u64,
    pub(super) left: u64,
    pub(super) takeovers: Vec<(String, f64)>,
    pub(super) started: Instant,
    /// The cores' model queries, waiting for the service's budget.
    pub(super) asks: AskQueue,
}

impl<'a, S: Service> Context<'a, S> {
    pub(super) fn new(session: &'a zenoh::Session, shared: Arc<Shared<S>>) -> Self {
        let role = shared.svc.role();
        let mailbox = match shared.svc.worker_priority() {
            Priority::Idle => Mailbox::polled(),
            Priority::Normal => Mailbox::default(),
        };
        Context {
            session,
            shared,
            statuses: Statuses::new(role),
            mailbox: Arc::new(mailbox.bounded(MAX_QUEUED_BYTES)),
            prefix_subs: Vec::new(),
            prefix_sinks: Vec::new(),
            departed: Vec::new(),
            joined: 0,
            left: 0,
            takeovers: Vec::new(),
            started: Instant::now(),
            asks: AskQueue::new(Instant::now()),
        }
    }

    /// The loop: host events and timeouts, model queries, statuses, until
    /// `shutdown` (or every vehicle finished).
    pub(super) async fn run(
        &mut self,
        host: &mut FleetHost,
        mut inbox: Inbox,
        status_period: Duration,
        shutdown: impl Future<Output = ()>,
    ) -> Result<(), NodeError> {
        let (svc, shared) = (self.shared.svc.clone(), self.shared.clone());
        let first: Vec<String> = (shared.set.list())
            .map(<[String]>::to_vec)
            .unwrap_or_default();
        let mut host_timer = Box::pin(tokio::time::sleep(Duration::from_secs(3600)));
        let mut ask_timer = Box::pin(tokio::time::sleep(Duration::from_secs(3600)));
        tokio::pin!(shutdown);
        // Until the listed vehicles are answered, then the service's own wait.
        let mut starting = svc.start().is_some();
        let mut status_clock = StatusClock::new(status_period);
        let mut second = tokio::time::interval(Duration::from_secs(1));
        second.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            if let Some(at) = host.poll_timeout() {
                host_timer
                    .as_mut()
                    .reset(tokio::time::Instant::from_std(at));
            }
            if let Some(at) = self.asks.next_at() {
                ask_timer.as_mut().reset(tokio::time::Instant::from_std(at));
            }
            if starting && first.iter().all(|v| host.answers(v)) {
                starting = false;
                tokio::select! {
                    _ = svc.ready(self.session, &first) => {}
                    _ = &mut shutdown => return Ok(()),
                }
                self.start_all();
            }
            if shared.all_finished() {
                return Ok(());
            }
            tokio::select! {
                biased;
                _ = &mut shutdown => return Ok(()),
                _ = shared.done.notified() => {}
                Some(ev) = inbox.events.recv() => {
                    host.handle_event(ev, Instant::now());
                    while let Ok(ev) = inbox.events.try_recv() {
                        host.handle_event(ev, Instant::now());
                    }
                    self.act(host).await?;
                }
                _ = &mut host_timer, if host.poll_timeout().is_some() => {
                    host.handle_timeout(Instant::now());
                    self.act(host).await?;
                    host_timer.as_mut().reset(tokio::time::Instant::now() + Duration::from_secs(3600));
                }
                Some(first) = inbox.asks.recv() => {
                    self.asks.push(first);
                    while let Ok(v) = inbox.asks.try_recv() {
                        self.asks.push(v);
                    }
                    self.flush_asks().await;
                }
                _ = &mut ask_timer, if self.asks.next_at().is_some() => {
                    self.flush_asks().await;
                }
                due = status_clock.tick() => self.put_statuses(Some(due)).await,
                _ = second.tick() => {
                    svc.every_second(&shared.all());
                    self.check_matching().await;
                }
            }
        }
    }

    /// Stops hearing, joins the threads, says `stopping`, and gives back
    /// every vehicle served.
    pub(super) async fn finish(mut self, threads: Threads) -> Outcome<S> {
        let shared = self.shared.clone();
        shared.timers.stop();
        self.prefix_subs.clear();
        for v in shared.all() {
            let taken = std::mem::take(&mut *v.declared.lock().unwrap_or_else(|p| p.into_inner()));
            drop(taken.subscribers);
        }
        self.mailbox.close();
        threads.join().await;
        self.put_statuses(None).await;
        shared.svc.every_second(&shared.all());
        let mut all = shared.all();
        all.append(&mut self.departed);
        all.sort_by(|a, b| a.id.cmp(&b.id));
        for v in &all {
            *v.declared.lock().unwrap_or_else(|p| p.into_inner()) = Declared::default();
        }
        Outcome {
            service: shared.svc.clone(),
            vehicles: all,
            joined: self.joined,
            left: self.left,
            takeovers: self.takeovers,
            queries_answered: shared.queries_answered.load(Ordering::Relaxed),
            dropped_samples: self.mailbox.dropped(),
            wall_s: self.started.elapsed().as_secs_f64(),
        }
    }

    /// Carries out the host's actions; new vehicles in one batch (one
    /// query for their models).
    pub(super) async fn act(&mut self, host: &mut FleetHost) -> Result<(), NodeError> {
        let mut fresh = Vec::new();
        let mut activate = Vec::new();
        let mut announce = Vec::new();
        while let Some(a) = host.poll_action() {
            match a {
                HostAction::Serve(v) => fresh.push(self.serve(&v).await?),
                HostAction::Activate(v) => activate.push(v),
                HostAction::Announce(v) => announce.push(v),
                HostAction::Yield(v) => self.yield_vehicle(&v),
                HostAction::Stop(v) => self.stop(&v),
            }
        }
        // Subscribed first (what comes meanwhile is heard, and states wait
        // for the vehicle to be answered), then its models asked for.
        for v in &fresh {
            self.subscribe(v).await?;
        }
        for v in announce {
            self.announce(&v).await?;
        }
        if !fresh.is_empty() && self.shared.svc.asks_at_join() {
            let ids: Vec<String> = fresh.iter().map(|v| v.id.clone()).collect();
            self.ask_now(&ids).await;
        }
        for v in activate {
            self.activate(&v, host.is_standby()).await?;
        }
        Ok(())
    }

    /// Makes a vehicle's core, publishers and status publisher; a vehicle
    /// that left and came back (its twin restarted) gets its core back, so
    /// its counters and logs go on.
    pub(super) async fn serve(&mut self, id: &str) -> Result<Arc<Vehicle<S>>, NodeError> {
        if let Some(i) = self.departed.iter().position(|v| v.id == id) {
            let v = self.departed.swap_remove(i);
            self.statuses.declare(self.session, id).await;
            self.insert(&v);
            return Ok(v);
        }
        let svc = &self.shared.svc;
        let Made { core, extra, held } = svc.make(id)?;
        let mut says = Vec::new();
        for s in svc.says(id) {
            says.push(
                fleet::publisher(self.session, s.key, s.traffic, s.congestion, s.encoding).await?,
            );
        }
        self.statuses.declare(self.session, id).await;
        let index = {
            let mut all = self
                .shared
                .by_index
                .write()
                .unwrap_or_else(|p| p.into_inner());
            all.push(None);
            (all.len() - 1) as u32
        };
        let v = Arc::new(Vehicle {
            id: id.to_string(),
            index,
            core: Mutex::new(core),
            extra,
            answering: AtomicBool::new(false),
            finished: AtomicBool::new(false),
            queries_answered: AtomicU64::new(0),
            says,
            held: Mutex::new(held.map(Into::into)),
            declared: Mutex::new(Declared::default()),
        });
        self.insert(&v);
        Ok(v)
    }

    pub(super) fn insert(&mut self, v: &Arc<Vehicle<S>>) {
        // Under the lock a callback that missed the vehicle stashes with:
        // every early sample is handled before any later one.
        let mut early = self.shared.early.lock().unwrap_or_else(|p| p.into_inner());
        self.shared
            .vehicles
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .insert(v.id.clone(), v.clone());
        if let Some(e) = early.remove(&v.id) {
            for (i, sample) in &e.samples {
                if let Some(sink) = self.prefix_sinks.get(*i) {
                    sink(v, sample);
                }
            }
        }
        drop(early);
        self.shared
            .by_index
            .write()
            .unwrap_or_else(|p| p.into_inner())[v.index as usize] = Some(v.clone());
        if self.shared.set.prefix().is_some() {
            self.joined += 1;
            info!(vehicle = %v.id, "vehicle appeared");
        }
    }

    /// Declares the vehicle's own subscriptions (the keys of a prefix set
    /// are declared so that their samples take a cached route) and its
    /// model queryable.
    pub(super) async fn subscribe(&mut self, v: &Arc<Vehicle<S>>) -> Result<(), NodeError> {
        let svc = self.shared.svc.clone();
        let prefixed = svc_prefix(&self.shared).is_some();
        let mut declared = Declared::default();
        for h in svc.hears(&v.id) {
            let key = match &h.key {
                HearKey::Kind(kind) if prefixed => {
                    declared
                        .keys
                        .push(fleet::declare_key(self.session, kind.key(&v.id)).await?);
                    continue;
                }
                HearKey::Kind(kind) => kind.key(&v.id),
                HearKey::Key { key, expected } => {
                    for k in expected {
                        declared
                            .keys
                            .push(fleet::declare_key(self.session, k.clone()).await?);
                    }
                    key.clone()
                }
            };
            let sink = self.sink(h.port, h.lane, h.when);
            let target = v.clone();
            let sub = self
                .session
                .declare_subscriber(key.clone())
                .callback(move |s| sink(&target, &s))
                .await
                .map_err(NodeError::zenoh("subscribing", key))?;
            declared.subscribers.push(sub);
        }
        if svc.model_reply_port().is_some() {
            declared.query_key =
                Some(fleet::declare_key(self.session, keys::model_query(&v.id)).await?);
        }
        if let Some(source) = svc.models() {
            declared.queryable = Some(self.queryable(v, source).await?);
        }
        *v.declared.lock().unwrap_or_else(|p| p.into_inner()) = declared;
        Ok(())
    }

    /// The callback body for samples of one port.
    pub(super) fn sink(
        &self,
        port: u8,
        lane: Lane,
        when: When,
    ) -> impl Fn(&Arc<Vehicle<S>>, &zenoh::sample::Sample) + Send + Sync + 'static {
        let shared = self.shared.clone();
        let mailbox = self.mailbox.clone();
        move |v, s| {
            if s.kind() == zenoh::sample::SampleKind::Delete
                || (when == When::Answering && !v.answering())
            {
                return;
            }
            match lane {
                Lane::Inline => {
                    let (shared, v, s) = (shared.clone(), v.clone(), s.clone());
                    deliver(move || {
                        let payload = s.payload().to_bytes();
                        let attachment = s.attachment().map(|a| a.to_bytes());
                        shared.handle(
                            &v,
                            port,
                            Sample {
                                key: s.key_expr().as_str(),
                                payload: &payload,
                                attachment: attachment.as_deref(),
                            },
                        );
                    });
                }
                Lane::Worker => {
                    mailbox.push_parts(s.key_expr().as_str(), &[&[port], &s.payload().to_bytes()])
                }
            }
        }
    }

    /// A prefix set's subscriptions, one per kind heard, routed by the key's vehicle.
    pub(super) async fn subscribe_prefix(&mut self, prefix: &str) -> Result<(), NodeError> {
        let svc = self.shared.svc.clone();
        for (i, h) in svc.hears("*").into_iter().enumerate() {
            let HearKey::Kind(kind) = h.key else { continue };
            let key = keys::every(prefix, kind);
            let sink: Sink<S> = Arc::new(self.sink(h.port, h.lane, h.when));
            while self.prefix_sinks.len() < i {
                self.prefix_sinks.push(Arc::new(|_, _| {}));
            }
            self.prefix_sinks.push(sink.clone());
            let shared = self.shared.clone();
            let sub = self
                .session
                .declare_subscriber(key.clone())
                .callback(move |s| {
                    let Some(k) = keys::parse(s.key_expr().as_str()) else {
                        return;
                    };
                    match shared.get(k.vehicle) {
                        Some(v) => sink(&v, &s),
                        None => shared.stash(k.vehicle, i, &s, &sink),
                    }
                })
                .await
                .map_err(NodeError::zenoh("subscribing", key))?;
            self.prefix_subs.push(sub);
        }
        Ok(())
    }

    /// The vehicle's model queryable (`auv/{v}/model` or `auv/{v}/model/held`).
    pub(super) async fn queryable(
        &self,
        v: &Arc<Vehicle<S>>,
        source: fleet::ModelSource,
    ) -> Result<QueryTask, NodeError> {
        let key = source.reply_key(&v.id);
        let (tx, mut rx) = mpsc::channel::<zenoh::query::Query>(QUERIES_PENDING);
        let q = self
            .session
            .declare_queryable(key.clone())
            .callback({
                let key = key.clone();
                move |query| {
                    if let Err(e) = tx.try_send(query) {
                        warn!(%key, pending = QUERIES_PENDING, error = %e, "model query refused: too many pending");
                    }
                }
            })
            .await
            .map_err(NodeError::zenoh("declaring the queryable", key.clone()))?;
        let (v, shared) = (v.clone(), self.shared.clone());
        Ok(QueryTask(tokio::spawn(async move {
            let _q = q;
            while let Some(query) = rx.recv().await {
                let held = v.held.lock().unwrap_or_else(|p| p.into_inner()).clone();
                let Some(p) = held else { continue };
                match query
                    .reply(key.clone(), p)
                    .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                    .await
                {
                    Ok(()) => {
                        v.queries_answered.fetch_add(1, Ordering::Relaxed);
                        shared.queries_answered.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(e) => warn!(vehicle = %v.id, error = %e, "model query reply failed"),
                }
            }
        })))
    }

    /// Tells the service whether its watched publishers have subscribers.
    async fn check_matching(&self) {
        let svc = &self.shared.svc;
        if svc.watched().is_empty() {
            return;
        }
        for v in self.shared.all().iter().filter(|v| v.answering()) {
            for &say in svc.watched() {
                let Some(p) = v.says.get(say) else { continue };
                let Ok(status) = p.matching_status().await else {
                    continue;
                };
                if let Some(input) = svc.matching(v, say, status.matching()) {
                    let now = Instant::now();
                    self.shared
                        .drive(v, now, move |c| c.handle_input(input, now));
                }
            }
        }
    }

    /// Declares that this active instance is about to answer the vehicle
    /// (`auv/{v}/alive/{role}/pending/{zid}`): a standby serving it yields.
    pub(super) async fn announce(&mut self, id: &str) -> Result<(), NodeError> {
        let Some(v) = self.shared.get(id) else {
            return Ok(());
        };
        let key = format!(
            "{}/pending/{}",
            keys::alive(id, self.shared.svc.role()),
            self.session.zid()
        );
        let token = self.declare_token(key).await?;
        v.declared.lock().unwrap_or_else(|p| p.into_inner()).pending = Some(token);
        Ok(())
    }

    async fn declare_token(
        &self,
        key: String,
    ) -> Result<zenoh::liveliness::LivelinessToken, NodeError> {
        self.session
            .liveliness()
            .declare_token(key.clone())
            .await
            .map_err(NodeError::zenoh("declaring the token", key))
    }

    /// Declares this instance's token for the vehicle and answers it.
    pub(super) async fn activate(&mut self, id: &str, standby: bool) -> Result<(), NodeError> {
        let Some(v) = self.shared.get(id) else {
            return Ok(());
        };
        let role = self.shared.svc.role();
        let key = match standby {
            false => keys::alive(id, role),
            true => format!("{}/standby/{}", keys::alive(id, role), self.session.zid()),
        };
        let token = self.declare_token(key).await?;
        let mut extra = Vec::new();
        for key in self.shared.svc.tokens(id, &self.session.zid().to_string()) {
            extra.push(self.declare_token(key).await?);
        }
        {
            // Its own token first, then the pending one withdrawn: a
            // standby never sees the vehicle free in between.
            let mut d = v.declared.lock().unwrap_or_else(|p| p.into_inner());
            d.token = Some(token);
            d.tokens = extra;
            d.pending = None;
        }
        self.shared
            .svc
            .activated(&v, &self.session.zid().to_string());
        v.answering.store(true, Ordering::Release);
        if standby {
            info!(vehicle = %id, "taking the vehicle over");
            self.takeovers
                .push((id.to_string(), self.started.elapsed().as_secs_f64()));
        }
        if let Some(input) = self.shared.svc.activate() {
            let now = Instant::now();
            self.shared
                .drive(&v, now, move |c| c.handle_input(input, now));
        }
        Ok(())
    }

    pub(super) fn yield_vehicle(&mut self, id: &str) {
        if let Some(v) = self.shared.get(id) {
            v.answering.store(false, Ordering::Release);
            let mut d = v.declared.lock().unwrap_or_else(|p| p.into_inner());
            d.token = None;
            d.tokens.clear();
            info!(vehicle = %id, "yielding the vehicle to an active instance");
        }
    }

    pub(super) fn stop(&mut self, id: &str) {
        let removed = self
            .shared
            .vehicles
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .remove(id);
        if let Some(v) = removed {
            v.answering.store(false, Ordering::Release);
            *v.declared.lock().unwrap_or_else(|p| p.into_inner()) = Declared::default();
            self.shared
                .by_index
                .write()
                .unwrap_or_else(|p| p.into_inner())[v.index as usize] = None;
            self.statuses.remove(id);
            self.left += 1;
            info!(vehicle = %id, "vehicle left");
            self.departed.push(v);
        }
    }

    /// Gives every core its start input.
    pub(super) fn start_all(&self) {
        let Some(_) = self.shared.svc.start() else {
            return;
        };
        let now = Instant::now();
        frame(|| {
            for v in self.shared.all() {
                if let Some(input) = self.shared.svc.start() {
                    self.shared
                        .drive(&v, now, move |c| c.handle_input(input, now));
                }
            }
        });
    }

    /// Asks for the models of the waiting vehicles the budget lets out
    /// (every one in one query for a prefix set with many waiting).
    pub(super) async fn flush_asks(&mut self) {
        let one_query = self.shared.set.prefix().is_some() && self.asks.len() > ASK_ONE_QUERY;
        let shared = self.shared.clone();
        let asked = self
            .asks
            .take(Instant::now(), one_query, |v| shared.lacks_model(v));
        if !asked.is_empty() {
            self.ask(&asked).await;
        }
    }

    /// Asks for the models of `asked` and hands the replies to the worker.
    pub(super) async fn ask(&self, asked: &[String]) {
        let declared = |v: &String| {
            let key = self.shared.get(v).and_then(|v| {
                let d = v.declared.lock().unwrap_or_else(|p| p.into_inner());
                d.query_key.clone()
            });
            key.map_or_else(|| keys::model_query(v).try_into(), Ok)
        };
        let keys: Vec<zenoh::key_expr::KeyExpr<'static>> = match self.shared.set.prefix() {
            Some(p) if asked.len() > ASK_ONE_QUERY => {
                keys::every_model_query(p).try_into().into_iter().collect()
            }
            _ => asked.iter().filter_map(|v| declared(v).ok()).collect(),
        };
        for key in keys {
            fleet::ask_models_into(
                self.session,
                &key,
                MODEL_QUERY,
                &self.mailbox,
                self.reply_port(),
            )
            .await;
        }
    }

    pub(super) fn reply_port(&self) -> u8 {
        self.shared.svc.model_reply_port().unwrap_or(u8::MAX)
    }

    /// Asks for `ids`' models and handles the replies before they are
    /// answered. With other nodes on the network a query sent right after
    /// opening can go out before this session has met the identifier:
    /// asked up to three times, 250 ms apart, each time for the vehicles
    /// still without a model and without a reply (a model received may
    /// still be on its way through the worker). A fleet joining asks for its first
    /// [`JOIN_ASKS`] this way and queues the rest for the budget (each
    /// query costs the router about a millisecond here, on the link the
    /// service's commands take: a thousand at once, three times, held a
    /// thousand vehicles' first commands back for seconds); what they
    /// wait for still comes by subscription when it is published.
    pub(super) async fn ask_now(&mut self, ids: &[String]) {
        let Some(port) = self.shared.svc.model_reply_port() else {
            return;
        };
        let prefix = svc_prefix(&self.shared).map(str::to_string);
        let ids = match (ids, &prefix) {
            ([_], _) | (_, Some(_)) => ids,
            _ => {
                let (now, later) = ids.split_at(ids.len().min(JOIN_ASKS));
                for v in later {
                    self.asks.push(v.clone());
                }
                now
            }
        };
        let info = self.session.info();
        let remote =
            info.peers_zid().await.next().is_some() || info.routers_zid().await.next().is_some();
        let mut replied = std::collections::HashSet::new();
        for attempt in 0..if remote { 3 } else { 1 } {
            if attempt > 0 {
                tokio::time::sleep(Duration::from_millis(250)).await;
            }
            let missing: Vec<String> = match attempt {
                0 => ids.to_vec(),
                _ => (ids.iter())
                    .filter(|v| !replied.contains(v.as_str()) && self.shared.lacks_model(v))
                    .cloned()
                    .collect(),
            };
            if missing.is_empty() {
                break;
            }
            // One query for a prefix set; else one per vehicle (asked
            // together), never wider than the vehicles served: an identity
            // that reads only its own vehicles may ask no more.
            let asked: Vec<String> = match (&missing[..], &prefix) {
                ([one], _) => vec![keys::model_query(one)],
                (_, Some(p)) => vec![keys::every_model_query(p)],
                _ => missing.iter().map(|v| keys::model_query(v)).collect(),
            };
            let got: Vec<(String, Vec<u8>)> = futures::future::join_all(
                asked
                    .iter()
                    .map(|key| fleet::ask_models(self.session, key, MODEL_QUERY)),
            )
            .await
            .into_iter()
            .flatten()
            .collect();
            for (k, _) in &got {
                if let Some(k) = keys::parse(k) {
                    replied.insert(k.vehicle.to_string());
                }
            }
            let shared = self.shared.clone();
            let _ = tokio::task::spawn_blocking(move || {
                for (k, p) in got {
                    let Some(vehicle) = keys::parse(&k).map(|k| k.vehicle.to_string()) else {
                        continue;
                    };
                    if let Some(v) = shared.get(&vehicle) {
                        let s = Sample {
                            key: &k,
                            payload: &p,
                            attachment: None,
                        };
                        shared.handle(&v, port, s);
                    }
                }
            })
            .await;
        }
    }

    /// The statuses due now (every vehicle's, `stopping`, with None).
    pub(super) async fn put_statuses(&mut self, due: Option<fleet::StatusSlice>) {
        let state = if due.is_some() { "running" } else { "stopping" };
        let uptime = self.started.elapsed().as_secs_f64();
        for v in self.shared.all() {
            // A standby's vehicle is someone else's to report.
            if !v.answering() || due.is_some_and(|d| !d.includes(&v.id)) {
                continue;
            }
            let st = self.shared.svc.status(&v.core(), state, uptime);
            self.statuses.put(self.session, &v.id, &st).await;
        }
    }
}

pub(super) fn svc_prefix<S: Service>(shared: &Shared<S>) -> Option<&str> {
    shared.set.prefix()
}

/// The driver's two threads: the worker and the timers.
pub(super) struct Threads {
    worker: std::thread::JoinHandle<()>,
    timer: std::thread::JoinHandle<()>,
}

impl Threads {
    pub(super) fn spawn<S: Service>(
        shared: &Arc<Shared<S>>,
        mailbox: &Arc<Mailbox>,
    ) -> Result<Self, NodeError> {
        Ok(Threads {
            worker: spawn_worker(shared, mailbox)?,
            timer: spawn_timer(shared)?,
        })
    }

    /// Waits for both (the mailbox closed and the timers stopped).
    async fn join(self) {
        let _ = tokio::task::spawn_blocking(move || {
            let _ = self.worker.join();
            let _ = self.timer.join();
        })
        .await;
    }
}

/// The worker thread: samples of the worker lanes, in order.
pub(super) fn spawn_worker<S: Service>(
    shared: &Arc<Shared<S>>,
    mailbox: &Arc<Mailbox>,
) -> Result<std::thread::JoinHandle<()>, NodeError> {
    let shared = shared.clone();
    let priority = shared.svc.worker_priority();
    crate::dispatch::spawn_worker(
        &format!("auvtwin-{}", shared.svc.role()),
        priority,
        mailbox.clone(),
        Duration::from_millis(2),
        move |key, bytes| {
            let Some((port, payload)) = bytes.split_first() else {
                return;
            };
            let Some(vehicle) = keys::parse(key).map(|k| k.vehicle) else {
                return;
            };
            if let Some(v) = shared.get(vehicle) {
                let s = Sample {
                    key,
                    payload,
                    attachment: None,
                };
                shared.handle(&v, *port, s);
            }
        },
        || {},
    )
}

/// The timer thread: fires the cores' deadlines.
pub(super) fn spawn_timer<S: Service>(
    shared: &Arc<Shared<S>>,
) -> Result<std::thread::JoinHandle<()>, NodeError> {
    let shared = shared.clone();
    let name = format!("auvtwin-{}-timers", shared.svc.role());
    std::thread::Builder::new()
        .name(name.clone())
        .spawn(move || {
            set_thread_priority(Priority::Normal);
            while let Some(due) = shared.timers.next_due() {
                shared.fire(&due);
            }
        })
        .map_err(|source| NodeError::Thread { name, source })
}
