//! The cores' model queries, under one budget per service.
//!
//! A query makes the router match its key against the fleet's keys and
//! every queryable of the vehicle answer it: a thousand vehicles without a
//! model, each asking on its own back-off, were a thousand queries a second
//! the first seconds and stalled the whole fleet's loop. The cores still
//! say when they would ask; the queue takes each vehicle once, and the
//! budget lets out at most [`ASKS_PER_SECOND`] a second (a burst of
//! [`ASK_BURST`]), in the order they asked. What a vehicle asks for still
//! comes by its subscription the moment it is published: a query only
//! covers one missed.

use std::collections::{HashSet, VecDeque};
use std::time::{Duration, Instant};

/// Model queries a service sends a second at most.
pub(super) const ASKS_PER_SECOND: f64 = 20.0;
/// Model queries a service may send at once (the budget's depth).
pub(super) const ASK_BURST: f64 = 20.0;

/// The vehicles waiting to ask, and the budget they ask from.
#[derive(Debug)]
pub(super) struct AskQueue {
    waiting: VecDeque<String>,
    queued: HashSet<String>,
    tokens: f64,
    at: Instant,
    rate: f64,
    burst: f64,
}

impl AskQueue {
    pub(super) fn new(now: Instant) -> Self {
        Self::with_budget(now, ASKS_PER_SECOND, ASK_BURST)
    }

    pub(super) fn with_budget(now: Instant, rate: f64, burst: f64) -> Self {
        AskQueue {
            waiting: VecDeque::new(),
            queued: HashSet::new(),
            tokens: burst,
            at: now,
            rate,
            burst,
        }
    }

    /// `v` would ask (once in the queue however often it asks).
    pub(super) fn push(&mut self, v: String) {
        if self.queued.insert(v.clone()) {
            self.waiting.push_back(v);
        }
    }

    /// Vehicles waiting.
    pub(super) fn len(&self) -> usize {
        self.waiting.len()
    }

    fn refill(&mut self, now: Instant) {
        let dt = now.saturating_duration_since(self.at).as_secs_f64();
        self.tokens = (self.tokens + dt * self.rate).min(self.burst);
        self.at = now;
    }

    /// The vehicles to ask now, oldest first; those `still` says need
    /// nothing any more leave the queue on the way and cost nothing (only
    /// the vehicles let out are looked at: a thousand waiting are not
    /// checked on every take). `one_query`: every waiting vehicle goes out
    /// in one query (a prefix set's), for one token.
    pub(super) fn take(
        &mut self,
        now: Instant,
        one_query: bool,
        mut still: impl FnMut(&str) -> bool,
    ) -> Vec<String> {
        self.refill(now);
        if self.tokens < 1.0 {
            return Vec::new();
        }
        let budget = match one_query {
            true => usize::MAX,
            false => self.tokens.floor() as usize,
        };
        let mut out = Vec::new();
        while out.len() < budget {
            let Some(v) = self.waiting.pop_front() else {
                break;
            };
            self.queued.remove(&v);
            if still(&v) {
                out.push(v);
            }
        }
        if !out.is_empty() {
            self.tokens -= if one_query { 1.0 } else { out.len() as f64 };
        }
        out
    }

    /// When the next waiting vehicle may ask (None: none waits).
    pub(super) fn next_at(&self) -> Option<Instant> {
        if self.waiting.is_empty() {
            return None;
        }
        let short = (1.0 - self.tokens).max(0.0);
        Some(self.at + Duration::from_secs_f64(short / self.rate))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ids(n: usize) -> Vec<String> {
        (1..=n).map(|i| format!("auv{i}")).collect()
    }

    #[test]
    fn a_fleet_asking_at_once_goes_out_at_the_budgets_rate_oldest_first() {
        let t0 = Instant::now();
        let mut q = AskQueue::with_budget(t0, 20.0, 20.0);
        for v in ids(1000) {
            q.push(v);
        }
        // The same vehicle asking again waits once.
        q.push("auv1".into());
        assert_eq!(q.len(), 1000);
        let first = q.take(t0, false, |_| true);
        assert_eq!(first, ids(20));
        assert!(q.take(t0, false, |_| true).is_empty());
        let next = q.next_at().unwrap();
        assert_eq!(next - t0, Duration::from_millis(50));
        // Over ten seconds: 20 a second, nothing more, in order.
        let mut sent = first.len();
        let mut last = String::new();
        let mut t = t0;
        while t - t0 < Duration::from_secs(10) {
            t = q.next_at().unwrap();
            let got = q.take(t, false, |_| true);
            assert!(!got.is_empty(), "a due take lets one out");
            sent += got.len();
            last = got.last().unwrap().clone();
        }
        assert_eq!(sent, 20 + 200, "sent {sent}");
        assert_eq!(last, "auv220");
    }

    #[test]
    fn a_vehicle_that_got_its_model_meanwhile_does_not_ask() {
        let t0 = Instant::now();
        let mut q = AskQueue::with_budget(t0, 20.0, 2.0);
        for v in ids(4) {
            q.push(v);
        }
        let got = q.take(t0, false, |v| v != "auv1");
        assert_eq!(got, ["auv2", "auv3"]);
        // Gone from the queue: asking again queues it again.
        q.push("auv1".into());
        assert_eq!(q.len(), 2);
    }

    #[test]
    fn a_prefix_set_asks_every_waiting_vehicle_for_one_token() {
        let t0 = Instant::now();
        let mut q = AskQueue::with_budget(t0, 1.0, 1.0);
        for v in ids(500) {
            q.push(v);
        }
        assert_eq!(q.take(t0, true, |_| true).len(), 500);
        assert_eq!(q.next_at(), None);
        q.push("auv7".into());
        assert!(q.take(t0, true, |_| true).is_empty(), "the token is spent");
        let at = q.next_at().unwrap();
        assert_eq!(at - t0, Duration::from_secs(1));
        assert_eq!(q.take(at, true, |_| true), ["auv7"]);
    }
}
