//! The MPC step allocates nothing of its own in the steady state: a counting
//! allocator around each of many steps, with constraints active (the dense
//! active-set path answers, or clarabel with it switched off) and inactive
//! (the unconstrained shortcut answers).
//!
//! clarabel 0.11 itself makes exactly one small allocation per solve: its
//! internal timers clear a map of sub-timers at the start of each solve and
//! re-insert them (`timers.rs`, `InnerTimer::reset`), and timers cannot be
//! turned off. The test pins that down: zero allocations on shortcut steps,
//! at most three on solver steps (one or two seen, by code path).
#![allow(unsafe_code)]

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

use auvtwin_controller::{Mpc, MpcSettings, Outcome, QpPath};
use auvtwin_koopman::InputMap;

struct Counting;
static ALLOCS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    /// Only allocations made by the test's own thread count (the harness
    /// may allocate on other threads meanwhile).
    static TRACK: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

fn count() {
    if TRACK.with(|t| t.get()) {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
    }
}

// SAFETY: forwards to the system allocator and only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn mpc_step_does_not_allocate() {
    TRACK.with(|t| t.set(true));
    for (map, bounds, active_set) in [
        (InputMap::Identity, None, true),
        (InputMap::SignedSquare, None, true),
        (InputMap::Identity, Some((-0.3, 0.3)), true),
        (InputMap::Identity, None, false),
        (InputMap::Identity, Some((-0.3, 0.3)), false),
    ] {
        let m = common::plant_model(map);
        let mut plant = auvtwin_twin::Plant::new(auvtwin_twin::PlantConfig::preset(
            auvtwin_twin::Preset::Paper,
        ));
        let settings = MpcSettings {
            output_bounds: bounds,
            active_set,
            ..MpcSettings::default()
        };
        let mut mpc = Mpc::new(m, settings).unwrap();
        let refs = [-0.4; 10];
        let mut s_prev = 0.0;
        let mut v = 0.0;
        // Warm up: the first solve may size internal buffers.
        for _ in 0..5 {
            let c = mpc.step(v, s_prev, &refs);
            s_prev = c.s;
            v = plant.step(c.s).v;
        }
        let (mut solved, mut shortcut, mut dense, mut resolved) = (0, 0, 0, 0);
        for k in 0..500 {
            // Alternate far references (bounds active: clarabel) and near ones.
            let r = if k % 100 < 50 {
                &refs[..]
            } else {
                &[0.2; 10][..]
            };
            let a0 = ALLOCS.load(Ordering::SeqCst);
            let c = mpc.step(v, s_prev, r);
            let n = ALLOCS.load(Ordering::SeqCst) - a0;
            if active_set && matches!(c.outcome, Outcome::ActiveSet) {
                // The same QP again, as the benchmark and the agreement
                // checks solve it: the active-set path allocates nothing,
                // clarabel's polished answer only clarabel's own timers.
                let a0 = ALLOCS.load(Ordering::SeqCst);
                assert!(mpc.resolve(QpPath::ActiveSet).is_some());
                assert_eq!(
                    ALLOCS.load(Ordering::SeqCst) - a0,
                    0,
                    "{map} {bounds:?}: resolve"
                );
                let a0 = ALLOCS.load(Ordering::SeqCst);
                let polished = mpc.resolve(QpPath::ClarabelPolished);
                let n = ALLOCS.load(Ordering::SeqCst) - a0;
                assert!(
                    n <= 3,
                    "{map} {bounds:?}: {n} allocations in a polished re-solve"
                );
                resolved += usize::from(polished.is_some());
            }
            match c.outcome {
                Outcome::Solved => {
                    solved += 1;
                    assert!(
                        n <= 3,
                        "{map} {bounds:?} step {k}: {n} allocations in a solver step"
                    );
                }
                Outcome::ActiveSet => {
                    dense += 1;
                    assert_eq!(
                        n, 0,
                        "{map} {bounds:?} step {k}: {n} allocations in an active-set step"
                    );
                }
                Outcome::Unconstrained | Outcome::Pinned => {
                    shortcut += 1;
                    assert_eq!(
                        n, 0,
                        "{map} {bounds:?} step {k}: {n} allocations in a shortcut step"
                    );
                }
                Outcome::Fallback => panic!("{map} {bounds:?} step {k}: fallback"),
            }
            v = plant.step(c.s).v;
            s_prev = c.s;
        }
        if active_set {
            assert!(
                resolved > 0,
                "{map} {bounds:?}: no polished re-solve succeeded; the check would prove nothing"
            );
            assert!(
                dense > 0,
                "{map} {bounds:?}: the active-set path never ran; the test would prove nothing"
            );
        } else {
            assert!(
                solved > 0,
                "{map} {bounds:?}: clarabel never ran; the test would prove nothing"
            );
        }
        assert!(shortcut > 0, "{map}: the shortcut never ran");
    }
}
