//! The shape of every service's per-vehicle logic: a sans-IO state machine
//! in the manner of str0m's `Rtc` and quinn-proto's `Connection`.
//!
//! A core owns its rules and its timers. It is told what arrived
//! ([`VehicleCore::handle_input`]) and that time has passed
//! ([`VehicleCore::handle_timeout`]); it says what to send
//! ([`VehicleCore::poll_output`]) and when it next wants to be woken
//! ([`VehicleCore::poll_timeout`]). It never reads a clock, opens a socket or
//! spawns a thread, so the same core runs under a Zenoh driver, a fleet of
//! a thousand, the offline loop and a unit test.
//!
//! # Calling order
//!
//! The driver of a core keeps to this order; a core may rely on it.
//!
//! 1. `handle_input(input, now)` for each input, in the order they arrived,
//!    and `handle_timeout(now)` once `now` has reached the instant the last
//!    `poll_timeout` returned (calling it earlier is allowed and does
//!    nothing that is not due). `now` never goes back between calls.
//! 2. After each of those calls, `poll_output()` until it returns `None`,
//!    carrying out every output in order before the next input.
//! 3. Then `poll_timeout()`, and (re)arm the timer with what it returns
//!    (`None`: no timer). A deadline returned earlier and not returned now
//!    is void.

use std::time::Instant;

/// One vehicle's sans-IO core; see the [module](self) for the calling order.
pub trait VehicleCore {
    /// What the core is told (decoded messages, built models, …).
    type Input;
    /// What the core asks its driver to send or do.
    type Output;

    /// Takes one input that arrived at `now`.
    fn handle_input(&mut self, input: Self::Input, now: Instant);

    /// Time has reached `now`: runs what is due (a failsafe, a tick, a retry).
    fn handle_timeout(&mut self, now: Instant);

    /// The next output, if any.
    fn poll_output(&mut self) -> Option<Self::Output>;

    /// When the core next wants [`VehicleCore::handle_timeout`] (None: never).
    fn poll_timeout(&self) -> Option<Instant>;
}

/// Runs `f` on `core` and hands every output it then has to `sink`, in
/// order: steps 1 and 2 of the calling order.
pub fn drive<C: VehicleCore>(
    core: &mut C,
    f: impl FnOnce(&mut C),
    mut sink: impl FnMut(C::Output),
) {
    f(core);
    while let Some(out) = core.poll_output() {
        sink(out);
    }
}
