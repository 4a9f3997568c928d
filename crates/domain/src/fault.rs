//! Fault injection for the tests of faults that depend on where a process
//! is when something happens (a kill inside a write, a slow model build).
//! Each point reads an environment variable naming a pause in ms; unset
//! (the default) it costs one lookup and does nothing.

use std::time::Duration;

/// Pauses for `$var` ms if the variable is set to a number.
pub fn pause(var: &str) {
    if let Some(d) = pause_of(var) {
        std::thread::sleep(d);
    }
}

/// Whether `$var` is set to a number of ms (for a point that pauses in
/// the middle of its work).
pub fn pause_of(var: &str) -> Option<Duration> {
    std::env::var(var)
        .ok()?
        .parse()
        .ok()
        .map(Duration::from_millis)
}
