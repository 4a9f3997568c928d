//! The fleet host: which vehicles a service process serves and when it
//! answers them, as a sans-IO state machine (in the manner of
//! quinn-proto's `Endpoint`): it is told what the network showed
//! ([`HostEvent`]: a vehicle's source appeared or left, another instance
//! of the service appeared or left) and that time passed; it says what to
//! do ([`HostAction`]: make a vehicle's core, start answering it, yield
//! it, drop it) and when it next wants to be woken. The generic driver
//! ([`crate::driver`]) carries the actions out on Zenoh; tests drive the
//! host with no runtime.
//!
//! # The rules
//!
//! - A listed vehicle is served from the start; with `'*'` (or `'a*'`) a
//!   vehicle is served while a source of its states (a twin or a ROS 2
//!   bridge) is alive, and dropped [`HostSettings::linger`] after the last
//!   one left (a twin that restarts within it keeps its vehicle's core).
//! - An active instance answers a vehicle once no standby serves it: it
//!   looks for standby tokens for [`HostSettings::look`], waits while one
//!   is there, and answers anyway after [`HostSettings::yield_wait`].
//! - A standby answers a vehicle only after it has seen, for
//!   [`HostSettings::standby`]'s settle time, that no other instance serves
//!   it, and at once when the instance it saw serving leaves. It yields the
//!   moment an active instance appears. Two standbys that took a vehicle
//!   over at once keep the one with the smaller id.
//!
//! # Calling order
//!
//! As for a core ([`auvtwin_wire::core`]): `handle_event` / `handle_timeout`,
//! then `poll_action` until None, then `poll_timeout`.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::time::{Duration, Instant};

use auvtwin_wire::Vehicles;

/// How a service instance takes its vehicles.
#[derive(Debug, Clone, PartialEq)]
pub struct HostSettings {
    pub vehicles: Vehicles,
    /// Standby, with its settle time (None: active).
    pub standby: Option<Duration>,
    /// Active: how long to look for standby tokens before answering.
    pub look: Duration,
    /// Active: the longest wait for a standby to yield.
    pub yield_wait: Duration,
    /// `'*'`: how long a vehicle whose last source left is kept before it
    /// is dropped.
    pub linger: Duration,
}

impl HostSettings {
    /// Active, looking 300 ms for standbys and waiting at most 2 s.
    pub fn active(vehicles: Vehicles) -> Self {
        HostSettings {
            vehicles,
            standby: None,
            look: Duration::from_millis(300),
            yield_wait: Duration::from_secs(2),
            linger: DEFAULT_LINGER,
        }
    }

    /// Active, or (with a settle time) a standby.
    pub fn new(vehicles: Vehicles, standby: Option<Duration>) -> Self {
        match standby {
            Some(settle) => HostSettings::standby(vehicles, settle),
            None => HostSettings::active(vehicles),
        }
    }

    /// A standby that settles for `settle` before it serves a vehicle no
    /// one serves.
    pub fn standby(vehicles: Vehicles, settle: Duration) -> Self {
        HostSettings {
            standby: Some(settle),
            ..HostSettings::active(vehicles)
        }
    }
}

/// How long a `'*'` host keeps a vehicle whose source left.
pub const DEFAULT_LINGER: Duration = Duration::from_secs(2);

/// What the network showed the host.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum HostEvent {
    /// A source of the vehicle's states (its twin or its ROS 2 bridge) is alive.
    SourceUp(String),
    /// That source left.
    SourceDown(String),
    /// An active instance of this service serves the vehicle.
    ActiveUp(String),
    ActiveDown(String),
    /// A standby instance `owner` serves the vehicle.
    StandbyUp {
        vehicle: String,
        owner: String,
    },
    StandbyDown {
        vehicle: String,
        owner: String,
    },
    /// An active instance `owner` is about to serve the vehicle (it looks
    /// for standbys before it answers): a standby yields to it at once, so
    /// the active one answers when the standby's token has gone, never while
    /// both answer.
    PendingUp {
        vehicle: String,
        owner: String,
    },
    PendingDown {
        vehicle: String,
        owner: String,
    },
}

/// What the host asks its driver to do.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum HostAction {
    /// Make the vehicle's core, its publishers and subscriptions; it is
    /// not answered yet (a standby keeps it warm).
    Serve(String),
    /// Declare that this active instance is about to answer the vehicle
    /// (its pending token, withdrawn once its own token is declared).
    Announce(String),
    /// Declare this instance's token for the vehicle and answer it.
    Activate(String),
    /// Stop answering the vehicle and withdraw the token (the core stays).
    Yield(String),
    /// The vehicle is gone: drop its core, its subscriptions and its token.
    Stop(String),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Active, not answering yet: looking for standbys (since).
    Looking(Instant),
    /// Standby, not answering: watching for other instances (since).
    Watching(Instant),
    Answering,
}

#[derive(Debug)]
struct Member {
    phase: Phase,
    /// Active instances seen serving the vehicle.
    actives: u32,
    /// Standby instances seen serving it, by id.
    standbys: BTreeSet<String>,
    /// Active instances about to serve it, by id.
    pending: BTreeSet<String>,
    /// Active, looking: a standby that served the vehicle yielded to this
    /// instance (it need not look any longer).
    yielded: bool,
    /// Another instance was seen serving it since this one watches.
    seen_server: bool,
    /// Its last source left: dropped at this instant unless one comes back.
    leaving: Option<Instant>,
}

/// The vehicles of one service instance.
#[derive(Debug)]
pub struct FleetHost {
    settings: HostSettings,
    /// This instance's id (its session's), for the standby tie-break.
    me: String,
    members: BTreeMap<String, Member>,
    /// Live sources per vehicle (`'*'`).
    sources: BTreeMap<String, u32>,
    actions: VecDeque<HostAction>,
}

impl FleetHost {
    /// A host whose listed vehicles (if any) are served from `now`.
    pub fn new(settings: HostSettings, me: &str, now: Instant) -> Self {
        let mut host = FleetHost {
            settings,
            me: me.to_string(),
            members: BTreeMap::new(),
            sources: BTreeMap::new(),
            actions: VecDeque::new(),
        };
        let listed: Vec<String> = host
            .settings
            .vehicles
            .list()
            .map(<[String]>::to_vec)
            .unwrap_or_default();
        for v in listed {
            host.join(v, now);
        }
        host
    }

    pub fn is_standby(&self) -> bool {
        self.settings.standby.is_some()
    }

    /// Whether the vehicle is served (answered) by this instance now.
    pub fn answers(&self, vehicle: &str) -> bool {
        self.members
            .get(vehicle)
            .is_some_and(|m| m.phase == Phase::Answering)
    }

    /// The vehicles with a core, in order of id.
    pub fn vehicles(&self) -> impl Iterator<Item = &str> {
        self.members.keys().map(String::as_str)
    }

    fn join(&mut self, v: String, now: Instant) {
        if self.members.contains_key(&v) {
            return;
        }
        let phase = match self.settings.standby {
            Some(_) => Phase::Watching(now),
            None => Phase::Looking(now),
        };
        self.members.insert(
            v.clone(),
            Member {
                phase,
                actives: 0,
                standbys: BTreeSet::new(),
                pending: BTreeSet::new(),
                yielded: false,
                seen_server: false,
                leaving: None,
            },
        );
        self.actions.push_back(HostAction::Serve(v.clone()));
        if !self.is_standby() {
            self.actions.push_back(HostAction::Announce(v.clone()));
        }
        self.advance(&v, now);
    }

    pub fn handle_event(&mut self, ev: HostEvent, now: Instant) {
        match ev {
            HostEvent::SourceUp(v) => {
                if self.settings.vehicles.prefix().is_some() && self.settings.vehicles.contains(&v)
                {
                    *self.sources.entry(v.clone()).or_default() += 1;
                    if let Some(m) = self.members.get_mut(&v) {
                        m.leaving = None;
                    }
                    self.join(v.clone(), now);
                    self.advance(&v, now);
                }
            }
            HostEvent::SourceDown(v) => {
                let Some(n) = self.sources.get_mut(&v) else {
                    return;
                };
                *n = n.saturating_sub(1);
                if *n == 0 {
                    self.sources.remove(&v);
                    if let Some(m) = self.members.get_mut(&v) {
                        m.leaving = Some(now + self.settings.linger);
                    }
                    self.drop_gone(now);
                }
            }
            HostEvent::ActiveUp(v) => {
                let standby = self.is_standby();
                let Some(m) = self.members.get_mut(&v) else {
                    return;
                };
                m.actives += 1;
                m.seen_server = true;
                if standby {
                    Self::yield_to_active(m, &mut self.actions, v, now);
                }
            }
            HostEvent::ActiveDown(v) => {
                if let Some(m) = self.members.get_mut(&v) {
                    m.actives = m.actives.saturating_sub(1);
                }
                self.advance(&v, now);
            }
            HostEvent::StandbyUp { vehicle, owner } => {
                if owner == self.me {
                    return;
                }
                let standby = self.is_standby();
                let me = self.me.clone();
                let Some(m) = self.members.get_mut(&vehicle) else {
                    return;
                };
                m.standbys.insert(owner.clone());
                m.seen_server = true;
                if standby && m.phase == Phase::Answering && owner < me {
                    self.actions.push_back(HostAction::Yield(vehicle));
                    m.phase = Phase::Watching(now);
                }
            }
            HostEvent::StandbyDown { vehicle, owner } => {
                if let Some(m) = self.members.get_mut(&vehicle) {
                    if m.standbys.remove(&owner) && matches!(m.phase, Phase::Looking(_)) {
                        m.yielded = true;
                    }
                }
                self.advance(&vehicle, now);
            }
            HostEvent::PendingUp { vehicle, owner } => {
                if owner == self.me {
                    return;
                }
                let standby = self.is_standby();
                let Some(m) = self.members.get_mut(&vehicle) else {
                    return;
                };
                m.pending.insert(owner);
                m.seen_server = true;
                if standby {
                    Self::yield_to_active(m, &mut self.actions, vehicle, now);
                }
            }
            HostEvent::PendingDown { vehicle, owner } => {
                if let Some(m) = self.members.get_mut(&vehicle) {
                    m.pending.remove(&owner);
                }
                self.advance(&vehicle, now);
            }
        }
    }

    /// A standby: an active instance serves the vehicle or is about to;
    /// stop answering it (if it did) and watch.
    fn yield_to_active(
        m: &mut Member,
        actions: &mut VecDeque<HostAction>,
        v: String,
        now: Instant,
    ) {
        if m.phase == Phase::Answering {
            actions.push_back(HostAction::Yield(v));
        }
        m.phase = Phase::Watching(now);
    }

    pub fn handle_timeout(&mut self, now: Instant) {
        self.drop_gone(now);
        let vehicles: Vec<String> = self.members.keys().cloned().collect();
        for v in vehicles {
            self.advance(&v, now);
        }
    }

    /// Drops the vehicles whose linger ran out.
    fn drop_gone(&mut self, now: Instant) {
        let gone: Vec<String> = (self.members.iter())
            .filter(|(_, m)| m.leaving.is_some_and(|t| t <= now))
            .map(|(v, _)| v.clone())
            .collect();
        for v in gone {
            self.members.remove(&v);
            self.actions.push_back(HostAction::Stop(v));
        }
    }

    /// Starts answering `v` if its rule says so now.
    fn advance(&mut self, v: &str, now: Instant) {
        let settings = &self.settings;
        let Some(m) = self.members.get_mut(v) else {
            return;
        };
        // An active instance about to answer counts as serving (a standby
        // leaves the vehicle to it).
        let free = m.actives == 0 && m.standbys.is_empty() && m.pending.is_empty();
        // A vehicle whose source left is not taken up while it lingers.
        let go = m.leaving.is_none()
            && match m.phase {
                Phase::Answering => false,
                Phase::Looking(since) => {
                    let looked = now >= since + settings.look;
                    let waited = now >= since + settings.yield_wait;
                    // A standby that served it has yielded: the vehicle is
                    // free now, answered at once.
                    ((looked || m.yielded) && m.standbys.is_empty()) || waited
                }
                Phase::Watching(since) => {
                    let settle = settings.standby.unwrap_or_default();
                    free && (m.seen_server || now >= since + settle)
                }
            };
        if go {
            m.phase = Phase::Answering;
            self.actions.push_back(HostAction::Activate(v.to_string()));
        }
    }

    pub fn poll_action(&mut self) -> Option<HostAction> {
        self.actions.pop_front()
    }

    pub fn poll_timeout(&self) -> Option<Instant> {
        let s = &self.settings;
        let leaving = self.members.values().filter_map(|m| m.leaving).min();
        let phases = self
            .members
            .values()
            .filter_map(|m| match m.phase {
                Phase::Answering => None,
                Phase::Looking(since) if m.standbys.is_empty() => Some(since + s.look),
                Phase::Looking(since) => Some(since + s.yield_wait),
                Phase::Watching(since) if !m.seen_server => {
                    Some(since + s.standby.unwrap_or_default())
                }
                Phase::Watching(_) => None,
            })
            .min();
        [leaving, phases].into_iter().flatten().min()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn list(vs: &[&str]) -> Vehicles {
        Vehicles::List(vs.iter().map(|v| v.to_string()).collect())
    }

    fn actions(h: &mut FleetHost) -> Vec<HostAction> {
        std::iter::from_fn(|| h.poll_action()).collect()
    }

    fn serve(v: &str) -> HostAction {
        HostAction::Serve(v.into())
    }
    fn activate(v: &str) -> HostAction {
        HostAction::Activate(v.into())
    }
    fn announce(v: &str) -> HostAction {
        HostAction::Announce(v.into())
    }

    #[test]
    fn a_standby_serving_a_vehicle_yields_to_an_active_one_about_to_serve_it() {
        let t0 = Instant::now();
        let ms = |n| t0 + Duration::from_millis(n);
        let settle = Duration::from_millis(500);
        let mut s = FleetHost::new(HostSettings::standby(list(&["a"]), settle), "z9", t0);
        assert_eq!(actions(&mut s), [serve("a")]);
        assert_eq!(run_until(&mut s, ms(500)), [activate("a")]);
        // An active one starts: it announces itself before it answers, and
        // the standby yields at once (it used to wait for the active one's
        // own token, which came only after the active one had looked for 2 s
        // and answered: both answered until the standby heard of it).
        let mut a = FleetHost::new(HostSettings::active(list(&["a"])), "z1", ms(1000));
        assert_eq!(actions(&mut a), [serve("a"), announce("a")]);
        a.handle_event(
            HostEvent::StandbyUp {
                vehicle: "a".into(),
                owner: "z9".into(),
            },
            ms(1001),
        );
        s.handle_event(
            HostEvent::PendingUp {
                vehicle: "a".into(),
                owner: "z1".into(),
            },
            ms(1002),
        );
        assert_eq!(actions(&mut s), [HostAction::Yield("a".into())]);
        assert!(!s.answers("a"));
        // The standby's token goes; the active one answers at once, not
        // after its look nor after the 2 s wait for a standby that never
        // yields.
        a.handle_event(
            HostEvent::StandbyDown {
                vehicle: "a".into(),
                owner: "z9".into(),
            },
            ms(1010),
        );
        assert_eq!(actions(&mut a), [activate("a")]);
        // Its own token, then its pending one withdrawn: the standby never
        // finds the vehicle free; it does once the active one is gone.
        s.handle_event(HostEvent::ActiveUp("a".into()), ms(1301));
        s.handle_event(
            HostEvent::PendingDown {
                vehicle: "a".into(),
                owner: "z1".into(),
            },
            ms(1302),
        );
        assert_eq!(run_until(&mut s, ms(5000)), []);
        s.handle_event(HostEvent::ActiveDown("a".into()), ms(6000));
        assert_eq!(actions(&mut s), [activate("a")]);
        // An active one that dies before it answers leaves the vehicle to
        // the standby as well.
        let mut s2 = FleetHost::new(HostSettings::standby(list(&["b"]), settle), "z9", t0);
        actions(&mut s2);
        s2.handle_event(
            HostEvent::PendingUp {
                vehicle: "b".into(),
                owner: "z1".into(),
            },
            ms(100),
        );
        assert_eq!(run_until(&mut s2, ms(2000)), []);
        s2.handle_event(
            HostEvent::PendingDown {
                vehicle: "b".into(),
                owner: "z1".into(),
            },
            ms(2100),
        );
        assert_eq!(actions(&mut s2), [activate("b")]);
    }

    /// Fires every timeout due by `at`.
    fn run_until(h: &mut FleetHost, at: Instant) -> Vec<HostAction> {
        while h.poll_timeout().is_some_and(|d| d <= at) {
            h.handle_timeout(at);
        }
        actions(h)
    }

    #[test]
    fn an_active_answers_its_vehicles_after_looking_for_standbys() {
        let t0 = Instant::now();
        let ms = |n| t0 + Duration::from_millis(n);
        let mut h = FleetHost::new(HostSettings::active(list(&["a", "b"])), "z1", t0);
        assert_eq!(
            actions(&mut h),
            [serve("a"), announce("a"), serve("b"), announce("b")]
        );
        assert_eq!(h.poll_timeout(), Some(ms(300)));
        // A standby serves b: a is answered after the look, b waits.
        h.handle_event(
            HostEvent::StandbyUp {
                vehicle: "b".into(),
                owner: "z9".into(),
            },
            ms(10),
        );
        assert_eq!(run_until(&mut h, ms(300)), [activate("a")]);
        assert!(h.answers("a") && !h.answers("b"));
        // The standby yields: b is answered at once.
        h.handle_event(
            HostEvent::StandbyDown {
                vehicle: "b".into(),
                owner: "z9".into(),
            },
            ms(400),
        );
        assert_eq!(actions(&mut h), [activate("b")]);
        assert_eq!(h.poll_timeout(), None);
    }

    #[test]
    fn an_active_answers_anyway_when_a_standby_never_yields() {
        let t0 = Instant::now();
        let mut h = FleetHost::new(HostSettings::active(list(&["a"])), "z1", t0);
        actions(&mut h);
        h.handle_event(
            HostEvent::StandbyUp {
                vehicle: "a".into(),
                owner: "z9".into(),
            },
            t0,
        );
        assert_eq!(run_until(&mut h, t0 + Duration::from_millis(1999)), []);
        assert_eq!(
            run_until(&mut h, t0 + Duration::from_secs(2)),
            [activate("a")]
        );
    }

    #[test]
    fn a_standby_started_with_the_active_never_answers_beside_it() {
        let t0 = Instant::now();
        let s = |n| t0 + Duration::from_millis(n);
        let settle = Duration::from_secs(3);
        let mut h = FleetHost::new(HostSettings::standby(list(&["a", "b"]), settle), "z5", t0);
        assert_eq!(actions(&mut h), [serve("a"), serve("b")]);
        // The active comes up 500 ms later, for a only.
        h.handle_event(HostEvent::ActiveUp("a".into()), s(500));
        assert_eq!(run_until(&mut h, s(2999)), []);
        // Nobody serves b for the settle time: the standby takes it.
        assert_eq!(run_until(&mut h, s(3000)), [activate("b")]);
        assert!(!h.answers("a"));
        // The active dies: a is taken over at once.
        h.handle_event(HostEvent::ActiveDown("a".into()), s(9000));
        assert_eq!(actions(&mut h), [activate("a")]);
        // A new active appears: the standby yields the moment it does.
        h.handle_event(HostEvent::ActiveUp("a".into()), s(9500));
        assert_eq!(actions(&mut h), [HostAction::Yield("a".into())]);
        assert!(!h.answers("a") && h.answers("b"));
        assert_eq!(h.poll_timeout(), None, "it waits for that one to leave");
    }

    #[test]
    fn two_standbys_that_took_a_vehicle_at_once_keep_the_smaller_id() {
        let t0 = Instant::now();
        let settle = Duration::from_secs(1);
        let (mut x, mut y) = (
            FleetHost::new(HostSettings::standby(list(&["a"]), settle), "z1", t0),
            FleetHost::new(HostSettings::standby(list(&["a"]), settle), "z2", t0),
        );
        let later = t0 + settle;
        for h in [&mut x, &mut y] {
            actions(h);
            assert_eq!(run_until(h, later), [activate("a")]);
        }
        // Each sees the other's token (and its own, ignored).
        for (h, other) in [(&mut x, "z2"), (&mut y, "z1")] {
            for owner in [other, if other == "z1" { "z2" } else { "z1" }] {
                h.handle_event(
                    HostEvent::StandbyUp {
                        vehicle: "a".into(),
                        owner: owner.into(),
                    },
                    later,
                );
            }
        }
        assert_eq!(actions(&mut x), []);
        assert_eq!(actions(&mut y), [HostAction::Yield("a".into())]);
        assert!(x.answers("a") && !y.answers("a"));
        // When z1 goes, z2 takes the vehicle at once.
        y.handle_event(
            HostEvent::StandbyDown {
                vehicle: "a".into(),
                owner: "z1".into(),
            },
            later,
        );
        assert_eq!(actions(&mut y), [activate("a")]);
    }

    #[test]
    fn with_a_prefix_vehicles_come_and_go_with_their_sources() {
        let t0 = Instant::now();
        let mut h = FleetHost::new(HostSettings::active(Vehicles::Alive("a".into())), "z1", t0);
        assert_eq!(actions(&mut h), []);
        h.handle_event(HostEvent::SourceUp("a1".into()), t0);
        h.handle_event(HostEvent::SourceUp("b1".into()), t0);
        // A twin and a bridge for a1: it stays until both are gone.
        h.handle_event(HostEvent::SourceUp("a1".into()), t0);
        assert_eq!(actions(&mut h), [serve("a1"), announce("a1")]);
        let looked = t0 + HostSettings::active(list(&[])).look;
        assert_eq!(run_until(&mut h, looked), [activate("a1")]);
        h.handle_event(HostEvent::SourceDown("a1".into()), t0);
        assert_eq!(actions(&mut h), []);
        h.handle_event(HostEvent::SourceDown("a1".into()), t0);
        // Kept for the linger: a source back within it keeps the core.
        let linger = DEFAULT_LINGER;
        assert_eq!(run_until(&mut h, t0 + linger / 2), []);
        h.handle_event(HostEvent::SourceUp("a1".into()), t0 + linger / 2);
        assert_eq!(run_until(&mut h, t0 + linger * 2), []);
        // Gone for good: dropped when the linger runs out, not before.
        let left = t0 + linger * 2;
        h.handle_event(HostEvent::SourceDown("a1".into()), left);
        assert_eq!(h.poll_timeout(), Some(left + linger));
        assert_eq!(run_until(&mut h, left + linger / 2), []);
        assert_eq!(
            run_until(&mut h, left + linger),
            [HostAction::Stop("a1".into())]
        );
        assert_eq!(h.vehicles().count(), 0);
        // A standby does not take up a lingering vehicle whose active
        // instance stops (the whole fleet shutting down), only one whose
        // source is back.
        let settle = Duration::from_secs(1);
        let mut sb = FleetHost::new(
            HostSettings::standby(Vehicles::Alive("".into()), settle),
            "z2",
            t0,
        );
        sb.handle_event(HostEvent::SourceUp("c1".into()), t0);
        sb.handle_event(HostEvent::ActiveUp("c1".into()), t0);
        assert_eq!(run_until(&mut sb, t0 + settle), [serve("c1")]);
        sb.handle_event(HostEvent::SourceDown("c1".into()), t0 + settle);
        sb.handle_event(HostEvent::ActiveDown("c1".into()), t0 + settle);
        assert_eq!(run_until(&mut sb, t0 + settle * 2), []);
        sb.handle_event(HostEvent::SourceUp("c1".into()), t0 + settle * 2);
        assert_eq!(actions(&mut sb), [activate("c1")]);
        // A source of a listed service's vehicle changes nothing.
        let mut l = FleetHost::new(HostSettings::active(list(&["a1"])), "z1", t0);
        actions(&mut l);
        l.handle_event(HostEvent::SourceDown("a1".into()), t0);
        assert_eq!(actions(&mut l), []);
    }
}
