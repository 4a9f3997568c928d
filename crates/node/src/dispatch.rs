//! How a service's driver hands Zenoh samples to its per-vehicle cores.
//!
//! One rule holds whether the services share a Zenoh session or not: a
//! sample is handled on the thread that delivers it, except while that thread
//! is already inside a handler. A put made by a handler is delivered at once,
//! on the same thread, to every subscriber of the same session; such a
//! delivery is deferred and run, in order, when the outer handler returns
//! ([`deliver`], [`frame`]). Handlers never nest, the stack does not grow with
//! the length of a lockstep loop, and across sessions nothing is handed to
//! another thread (the answer to a state is computed and sent in the callback
//! that received it).
//!
//! Work that must stay off that path (fits, history writes, model decoding,
//! rerun logging) goes through a [`Mailbox`] to a worker thread: the callback
//! only copies the bytes. Nothing here is global: the deferred deliveries
//! are the delivering thread's own.

use std::cell::RefCell;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

type Job = Box<dyn FnOnce()>;

thread_local! {
    /// Deliveries deferred while this thread runs a handler (None: not in one).
    static DEFERRED: RefCell<Option<VecDeque<Job>>> = const { RefCell::new(None) };
}

/// Leaves the frame even if a handler panics.
struct FrameGuard;

impl Drop for FrameGuard {
    fn drop(&mut self) {
        DEFERRED.with(|d| *d.borrow_mut() = None);
    }
}

/// Whether this thread is inside a handler.
pub fn in_frame() -> bool {
    DEFERRED.with(|d| d.borrow().is_some())
}

/// Runs `f` as a handler: deliveries made on this thread meanwhile are
/// deferred, and run in order (each possibly deferring more) before this
/// returns. Inside a handler already, `f` just runs.
pub fn frame<R>(f: impl FnOnce() -> R) -> R {
    let outer = DEFERRED.with(|d| {
        let mut d = d.borrow_mut();
        if d.is_none() {
            *d = Some(VecDeque::new());
            true
        } else {
            false
        }
    });
    if !outer {
        return f();
    }
    let _guard = FrameGuard;
    let r = f();
    while let Some(job) = DEFERRED.with(|d| d.borrow_mut().as_mut().and_then(VecDeque::pop_front)) {
        job();
    }
    r
}

/// Handles a delivery: at once as a new handler, or deferred if this thread
/// is inside one.
pub fn deliver(f: impl FnOnce() + 'static) {
    if in_frame() {
        DEFERRED.with(|d| {
            if let Some(q) = d.borrow_mut().as_mut() {
                q.push_back(Box::new(f));
            }
        });
    } else {
        frame(f);
    }
}

/// Samples received and not yet handled, as `[key len u32][key][payload len
/// u32][payload]` records in one buffer: a push is one lock and a copy (no
/// allocation once the buffer has grown, and the sample is freed on the
/// thread that made it); the worker swaps the whole buffer out.
#[derive(Debug, Default)]
pub struct Mailbox {
    inner: Mutex<Inner>,
    ready: Condvar,
    /// Never wake the worker: it polls (a push costs no system call).
    polled: bool,
    /// Largest number of bytes waiting (0: no bound); samples that would
    /// exceed it are dropped and counted.
    max_bytes: usize,
    dropped: AtomicU64,
}

#[derive(Debug, Default)]
struct Inner {
    buf: Vec<u8>,
    closed: bool,
}

impl Mailbox {
    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A mailbox whose worker polls at its own pace (see
    /// [`Mailbox::take_into`]): pushes never wake it, so a push on the loop's
    /// path costs one uncontended lock and a copy.
    pub fn polled() -> Self {
        Mailbox {
            polled: true,
            ..Mailbox::default()
        }
    }

    /// Holds at most `max_bytes` waiting; a sample that would go past it is
    /// dropped and counted in [`Mailbox::dropped`] (the pusher never waits).
    pub fn bounded(mut self, max_bytes: usize) -> Self {
        self.max_bytes = max_bytes;
        self
    }

    /// Samples dropped because the mailbox was full.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Appends one sample; wakes the worker if the mailbox was empty. Once
    /// the mailbox is closed, samples are dropped (nothing will handle them).
    pub fn push(&self, key: &str, payload: &[u8]) {
        self.push_parts(key, &[payload]);
    }

    /// As [`Mailbox::push`], the payload being `parts` one after the other
    /// (e.g. a receive time before the sample's bytes), copied once.
    pub fn push_parts(&self, key: &str, parts: &[&[u8]]) {
        let len: usize = parts.iter().map(|p| p.len()).sum();
        let mut g = self.lock();
        if g.closed {
            return;
        }
        if self.max_bytes > 0 && g.buf.len() + 8 + key.len() + len > self.max_bytes {
            self.dropped.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let was_empty = g.buf.is_empty();
        g.buf.extend_from_slice(&(key.len() as u32).to_le_bytes());
        g.buf.extend_from_slice(key.as_bytes());
        g.buf.extend_from_slice(&(len as u32).to_le_bytes());
        for p in parts {
            g.buf.extend_from_slice(p);
        }
        drop(g);
        if was_empty && !self.polled {
            self.ready.notify_one();
        }
    }

    /// Bytes waiting.
    pub fn pending_bytes(&self) -> usize {
        self.lock().buf.len()
    }

    /// No more pushes will be handled: the worker drains what is left and stops.
    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }

    /// Waits up to `wait` for something to arrive (polled: sleeps `wait`).
    /// Returns false once the mailbox is closed and empty.
    fn wait(&self, wait: Duration) -> bool {
        let mut g = self.lock();
        if self.polled && !g.closed {
            drop(g);
            std::thread::sleep(wait);
            g = self.lock();
        } else if g.buf.is_empty() && !g.closed {
            g = self
                .ready
                .wait_timeout(g, wait)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
        !(g.closed && g.buf.is_empty())
    }

    /// Moves everything received into `out` (cleared first; both buffers
    /// keep their capacity), waiting up to `wait` for something to arrive.
    /// Returns false once the mailbox is closed and empty.
    pub fn take_into(&self, out: &mut Vec<u8>, wait: Duration) -> bool {
        out.clear();
        let more = self.wait(wait);
        std::mem::swap(&mut self.lock().buf, out);
        more || !out.is_empty()
    }

    /// The records of a buffer filled by [`Mailbox::take_into`].
    pub fn entries(mut buf: &[u8]) -> impl Iterator<Item = (&str, &[u8])> {
        std::iter::from_fn(move || {
            let mut field = || -> Option<&[u8]> {
                let n = u32::from_le_bytes(buf.get(..4)?.try_into().ok()?) as usize;
                let f = buf.get(4..4 + n)?;
                buf = &buf[4 + n..];
                Some(f)
            };
            let key = std::str::from_utf8(field()?).unwrap_or("");
            Some((key, field()?))
        })
    }
}

type Handler = Box<dyn FnMut(&str, &[u8]) + Send>;

/// A mailbox with its handler, run by the worker's thread.
struct Worker {
    mailbox: std::sync::Arc<Mailbox>,
    handler: Handler,
    batch: Vec<u8>,
}

impl Worker {
    /// Takes what is queued and handles it, each sample as a [`frame`].
    fn drain(&mut self) {
        self.batch.clear();
        std::mem::swap(&mut self.mailbox.lock().buf, &mut self.batch);
        for (key, bytes) in Mailbox::entries(&self.batch) {
            frame(|| (self.handler)(key, bytes));
        }
    }
}

/// How much CPU a worker thread may take from the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Priority {
    /// As the loop's threads (fits and model builds: in lockstep the loop
    /// runs as fast as it can, and work that lags it changes the run).
    Normal,
    /// Work that may wait for idle CPU (plots): `SCHED_IDLE` on Linux.
    Idle,
}

/// Gives the calling thread `priority` (per thread on Linux; elsewhere
/// `Idle` is nice 19 for the process). A failure leaves the thread as it was.
#[allow(unsafe_code)]
pub fn set_thread_priority(priority: Priority) {
    #[cfg(target_os = "linux")]
    if priority == Priority::Idle {
        let param = libc::sched_param { sched_priority: 0 };
        // SAFETY: sched_setscheduler reads `param` for the duration of the
        // call; pid 0 is the calling thread.
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) };
        if rc != 0 {
            tracing::warn!("could not lower a worker thread's priority");
        }
    }
    #[cfg(all(unix, not(target_os = "linux")))]
    if priority == Priority::Idle {
        // SAFETY: setpriority only reads its integer arguments.
        let _ = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, 19) };
    }
    #[cfg(not(unix))]
    let _ = priority;
}

/// Runs `handle` on every sample of `mailbox` on a thread of its own at
/// `priority` until the mailbox is closed and drained; `idle` runs whenever
/// `every` has passed without it (timers of the worker). Each sample is
/// handled as a [`frame`].
pub fn spawn_worker(
    name: &str,
    priority: Priority,
    mailbox: std::sync::Arc<Mailbox>,
    every: Duration,
    handle: impl FnMut(&str, &[u8]) + Send + 'static,
    mut idle: impl FnMut() + Send + 'static,
) -> Result<std::thread::JoinHandle<()>, crate::NodeError> {
    let mut worker = Worker {
        mailbox,
        handler: Box::new(handle),
        batch: Vec::new(),
    };
    std::thread::Builder::new()
        .name(name.to_string())
        .spawn(move || {
            set_thread_priority(priority);
            let mut last_idle = Instant::now();
            loop {
                let more = worker.mailbox.wait(every);
                worker.drain();
                if last_idle.elapsed() >= every {
                    last_idle = Instant::now();
                    frame(&mut idle);
                }
                if !more && worker.mailbox.pending_bytes() == 0 {
                    break;
                }
            }
        })
        .map_err(|source| crate::NodeError::Thread {
            name: name.to_string(),
            source,
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn the_mailbox_hands_over_every_sample_once_in_order() {
        let bounded = Mailbox::default().bounded(100);
        bounded.push("k", &[0u8; 60]);
        bounded.push("k", &[0u8; 60]);
        assert_eq!((bounded.dropped(), bounded.pending_bytes()), (1, 69));
        let mb = Mailbox::default();
        let mut batch = Vec::new();
        for i in 0..1000u32 {
            let payload = vec![i as u8; (i % 7) as usize];
            mb.push(&format!("auv/v{}/state", i % 3), &payload);
        }
        assert!(mb.take_into(&mut batch, Duration::ZERO));
        let got: Vec<(String, Vec<u8>)> = Mailbox::entries(&batch)
            .map(|(k, b)| (k.to_string(), b.to_vec()))
            .collect();
        assert_eq!(got.len(), 1000);
        for (i, (k, b)) in got.iter().enumerate() {
            assert_eq!(k, &format!("auv/v{}/state", i % 3));
            assert_eq!(b, &vec![i as u8; i % 7]);
        }
        mb.push("auv/a/rpm", b"x");
        mb.take_into(&mut batch, Duration::ZERO);
        assert_eq!(Mailbox::entries(&batch).count(), 1);
        mb.take_into(&mut batch, Duration::ZERO);
        assert_eq!(Mailbox::entries(&batch).count(), 0);
        mb.push("auv/a/rpm", b"y");
        mb.close();
        assert!(
            mb.take_into(&mut batch, Duration::ZERO),
            "drains after close"
        );
        assert!(!mb.take_into(&mut batch, Duration::ZERO), "then stops");
        mb.push("auv/a/rpm", b"too late");
        assert_eq!(mb.pending_bytes(), 0, "a closed mailbox takes nothing");
    }

    #[test]
    fn deliveries_inside_a_handler_run_after_it_in_order_never_nested() {
        let log = Arc::new(Mutex::new(Vec::new()));
        // A chain like lockstep on one session: each handler "puts", which
        // delivers the next step to the other side on the same thread.
        fn step(n: u32, depth: Arc<std::sync::atomic::AtomicU32>, log: Arc<Mutex<Vec<u32>>>) {
            let d = depth.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            assert_eq!(d, 0, "handlers nested");
            log.lock().unwrap().push(n);
            if n < 100_000 {
                let (depth2, log2) = (depth.clone(), log.clone());
                deliver(move || step(n + 1, depth2, log2));
            }
            depth.fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
        }
        let depth = Arc::new(std::sync::atomic::AtomicU32::new(0));
        deliver({
            let (d, l) = (depth.clone(), log.clone());
            move || step(0, d, l)
        });
        let log = log.lock().unwrap();
        assert_eq!(log.len(), 100_001);
        assert!(log.windows(2).all(|w| w[1] == w[0] + 1));
        assert!(!in_frame());
    }

    #[test]
    fn a_worker_handles_every_sample_and_stops_when_closed() {
        let mb = Arc::new(Mailbox::default());
        let seen = Arc::new(Mutex::new(Vec::new()));
        let worker = spawn_worker(
            "test-worker",
            Priority::Normal,
            mb.clone(),
            Duration::from_millis(1),
            {
                let seen = seen.clone();
                move |k, b| seen.lock().unwrap().push((k.to_string(), b.len()))
            },
            || {},
        )
        .unwrap();
        for i in 0..500 {
            mb.push("auv/a/state", &vec![0; i]);
        }
        mb.close();
        worker.join().unwrap();
        let seen = seen.lock().unwrap();
        assert_eq!(seen.len(), 500);
        assert!(seen.iter().enumerate().all(|(i, (_, n))| *n == i));
    }
}
