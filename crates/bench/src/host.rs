//! What the host did while a bench ran: CPU time the hypervisor took from
//! this machine, the CPU time it spent busy, and how late a bench thread
//! woke from a short sleep.
//!
//! A burst of late commands has two kinds of cause outside the loop's own
//! code: the hypervisor stops a virtual CPU (counted by the guest kernel as
//! `steal` in `/proc/stat`), or every core is busy. The probe samples both
//! every 10 ms, so that `bench fleet` can give, for each second of the
//! mission that had late commands, what the host did in it.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Serialize;

/// How often the probe samples.
const PERIOD: Duration = Duration::from_millis(10);

/// One sample: wall clock, the machine's steal so far, how late the probe
/// woke for it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub unix_ms: u64,
    /// Steal of every CPU together since boot (ms), if `/proc/stat` has it.
    pub steal_ms: Option<f64>,
    /// Busy time of every CPU together since boot (ms: user, nice,
    /// system, irq, softirq), if `/proc/stat` has it.
    pub busy_ms: Option<f64>,
    /// How late the probe's 10 ms sleep ended (µs).
    pub wake_lag_us: f64,
}

/// The host over one second.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HostSecond {
    /// CPU time (ms, every CPU together) the hypervisor took.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub steal_ms: Option<f64>,
    /// CPU time (ms, every CPU together) the machine was busy: every
    /// process on it, whichever network namespace.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub busy_ms: Option<f64>,
    /// The probe's worst wake-up lag (µs): a thread ready to run waited
    /// this long for a core.
    pub probe_lag_us_max: f64,
}

/// A running probe; [`HostProbe::stop`] ends it and gives its samples.
#[derive(Debug)]
pub struct HostProbe {
    stop: Arc<AtomicBool>,
    thread: JoinHandle<Vec<Sample>>,
}

impl HostProbe {
    pub fn start() -> std::io::Result<HostProbe> {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name("auvtwin-host-probe".into())
            .spawn(move || {
                let hz = clock_ticks_per_s();
                let mut samples = Vec::new();
                let mut due = Instant::now();
                while !flag.load(Ordering::Relaxed) {
                    due += PERIOD;
                    let now = Instant::now();
                    if due > now {
                        std::thread::sleep(due - now);
                    }
                    let woke = Instant::now();
                    let stat = std::fs::read_to_string("/proc/stat").unwrap_or_default();
                    let ms = |j: Option<u64>| j.zip(hz).map(|(j, hz)| j as f64 * 1e3 / hz);
                    samples.push(Sample {
                        unix_ms: auvtwin_domain::unix_ns() / 1_000_000,
                        steal_ms: ms(steal_jiffies(&stat)),
                        busy_ms: ms(busy_jiffies(&stat)),
                        wake_lag_us: woke.saturating_duration_since(due).as_secs_f64() * 1e6,
                    });
                    // After a stall, sample on from now rather than in a burst.
                    if woke.saturating_duration_since(due) > PERIOD {
                        due = woke;
                    }
                }
                samples
            })?;
        Ok(HostProbe { stop, thread })
    }

    pub fn stop(self) -> Vec<Sample> {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.join().unwrap_or_default()
    }
}

/// The kernel's clock ticks per second (`/proc` times count in them).
#[allow(unsafe_code)]
pub fn clock_ticks_per_s() -> Option<f64> {
    // SAFETY: sysconf only reads its integer argument.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    (hz > 0).then_some(hz as f64)
}

/// The `steal` field of the `cpu` line (every CPU together) of a
/// `/proc/stat` text, in clock ticks.
pub fn steal_jiffies(stat: &str) -> Option<u64> {
    let line = stat.lines().find(|l| l.starts_with("cpu "))?;
    // cpu user nice system idle iowait irq softirq steal …
    line.split_whitespace().nth(8)?.parse().ok()
}

/// The busy fields (user, nice, system, irq, softirq) of the `cpu` line
/// of a `/proc/stat` text, in clock ticks.
pub fn busy_jiffies(stat: &str) -> Option<u64> {
    let line = stat.lines().find(|l| l.starts_with("cpu "))?;
    let f: Vec<u64> = (line.split_whitespace().skip(1))
        .take(7)
        .map(|x| x.parse().ok())
        .collect::<Option<_>>()?;
    // user nice system idle iowait irq softirq
    (f.len() == 7).then(|| f[0] + f[1] + f[2] + f[5] + f[6])
}

/// The host over `[from_ms, to_ms)`: the steal (and busy time) between the last sample at
/// or before each end (none before the start: the first sample), and the
/// worst wake-up lag of the samples inside. `None` without samples inside.
pub fn over(samples: &[Sample], from_ms: u64, to_ms: u64) -> Option<HostSecond> {
    let inside: Vec<&Sample> = samples
        .iter()
        .filter(|s| s.unix_ms >= from_ms && s.unix_ms < to_ms)
        .collect();
    let last = inside.last()?;
    let first = samples
        .iter()
        .rev()
        .find(|s| s.unix_ms < from_ms)
        .unwrap_or(inside[0]);
    let between = |a: Option<f64>, b: Option<f64>| a.zip(b).map(|(a, b)| (b - a).max(0.0));
    let steal_ms = between(first.steal_ms, last.steal_ms);
    let busy_ms = between(first.busy_ms, last.busy_ms);
    let probe_lag_us_max = inside.iter().map(|s| s.wake_lag_us).fold(0.0, f64::max);
    Some(HostSecond {
        steal_ms,
        busy_ms,
        probe_lag_us_max,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_steal_field_is_read_from_the_every_cpu_line() {
        let stat = "cpu  3817365 391 323493 2266428 10899 0 39243 4809 0 0\n\
                    cpu0 1895763 193 158699 1153261 2864 0 19614 2402 0 0\n";
        assert_eq!(steal_jiffies(stat), Some(4809));
        assert_eq!(steal_jiffies("cpu0 1 2 3 4 5 6 7 8 0 0\n"), None);
        assert_eq!(steal_jiffies("cpu  1 2 3\n"), None);
        // user + nice + system + irq + softirq.
        assert_eq!(busy_jiffies(stat), Some(3817365 + 391 + 323493 + 39243));
        assert_eq!(busy_jiffies("cpu  1 2 3\n"), None);
    }

    #[test]
    fn a_second_gets_the_steal_between_its_ends_and_its_worst_wake_up() {
        let s = |unix_ms, steal_ms, wake_lag_us| Sample {
            unix_ms,
            steal_ms: Some(steal_ms),
            busy_ms: Some(2.0 * steal_ms),
            wake_lag_us,
        };
        let samples = [
            s(990, 100.0, 5.0),
            s(1000, 100.0, 50.0),
            s(1500, 120.0, 9000.0),
            s(1990, 130.0, 40.0),
            s(2000, 170.0, 7.0),
        ];
        let h = over(&samples, 1000, 2000).unwrap();
        // From the sample before the second (990) to its last (1990).
        assert_eq!(h.steal_ms, Some(30.0));
        assert_eq!(h.busy_ms, Some(60.0));
        assert_eq!(h.probe_lag_us_max, 9000.0);
        // No sample inside: nothing to say.
        assert_eq!(over(&samples, 3000, 4000), None);
        // Without a sample before, from the first inside.
        assert_eq!(over(&samples, 0, 1001).unwrap().steal_ms, Some(0.0));
    }
}
