//! The cores' timers.

use super::*;
/// The cores' deadlines: a heap of (instant, vehicle index) in front of one
/// thread. Re-arming is lazy: a deadline later than the one armed changes
/// nothing (the armed one fires, the core finds nothing due and returns
/// its deadline again), so a lockstep twin arms once per timeout, not once
/// per step; an earlier one is pushed.
pub(super) struct Timers {
    pub(super) inner: Mutex<TimerState>,
    pub(super) wake: Condvar,
}

#[derive(Default)]
pub(super) struct TimerState {
    pub(super) heap: BinaryHeap<std::cmp::Reverse<(Instant, u32)>>,
    /// The earliest deadline armed per vehicle index.
    pub(super) armed: Vec<Option<Instant>>,
    pub(super) stop: bool,
}

impl Timers {
    pub(super) fn new() -> Arc<Self> {
        Arc::new(Timers {
            inner: Mutex::new(TimerState::default()),
            wake: Condvar::new(),
        })
    }

    pub(super) fn lock(&self) -> std::sync::MutexGuard<'_, TimerState> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Arms vehicle `index`'s timer at `at` (None: nothing to arm).
    pub(super) fn set(&self, index: u32, at: Option<Instant>) {
        let Some(at) = at else { return };
        let mut g = self.lock();
        let i = index as usize;
        if g.armed.len() <= i {
            g.armed.resize(i + 1, None);
        }
        if g.armed[i].is_some_and(|cur| cur <= at) {
            return;
        }
        g.armed[i] = Some(at);
        let earliest = g.heap.peek().is_none_or(|e| at < e.0 .0);
        g.heap.push(std::cmp::Reverse((at, index)));
        if earliest {
            self.wake.notify_one();
        }
    }

    pub(super) fn stop(&self) {
        self.lock().stop = true;
        self.wake.notify_all();
    }

    /// Waits for the next due deadlines; returns the vehicles due (None: stopped).
    pub(super) fn next_due(&self) -> Option<Vec<u32>> {
        let mut g = self.lock();
        loop {
            if g.stop {
                return None;
            }
            let now = Instant::now();
            let mut due = Vec::new();
            while let Some(std::cmp::Reverse((at, _))) = g.heap.peek() {
                if *at > now {
                    break;
                }
                let std::cmp::Reverse((at, i)) = g.heap.pop().expect("peeked");
                if g.armed.get(i as usize).copied().flatten() == Some(at) {
                    g.armed[i as usize] = None;
                    due.push(i);
                }
            }
            if !due.is_empty() {
                return Some(due);
            }
            g = match g.heap.peek().map(|e| e.0 .0) {
                Some(at) => {
                    let wait = at.saturating_duration_since(now);
                    self.wake
                        .wait_timeout(g, wait)
                        .unwrap_or_else(|p| p.into_inner())
                        .0
                }
                None => self.wake.wait(g).unwrap_or_else(|p| p.into_inner()),
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    pub(super) fn the_timers_fire_each_vehicles_earliest_deadline_once() {
        let t = Timers::new();
        let now = Instant::now();
        let ms = |n| Some(now + Duration::from_millis(n));
        t.set(0, ms(5));
        t.set(1, ms(1));
        // 0's deadline moves earlier; its first one is void.
        t.set(0, ms(2));
        // A later one for 2 changes nothing: its earlier one fires.
        t.set(2, ms(3));
        t.set(2, ms(50));
        t.set(2, None);
        let mut fired = Vec::new();
        while fired.len() < 3 {
            fired.extend(t.next_due().unwrap());
        }
        assert_eq!(fired, [1, 0, 2]);
        assert!(now.elapsed() < Duration::from_millis(40));
        t.set(3, ms(20));
        let t2 = t.clone();
        let stopper = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(5));
            t2.stop();
        });
        assert_eq!(t.next_due(), None, "stopped before d was due");
        stopper.join().unwrap();
    }
}
