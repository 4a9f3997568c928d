//! Progress on stderr for the commands that run longer than a moment: a bar
//! where the amount of work is known, a spinner with the elapsed time where
//! it is not. Hidden when stderr is not a terminal (or `on` is false, as
//! under `--json`), so logs and pipes stay clean.

use std::io::IsTerminal;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};

fn shown(on: bool) -> bool {
    on && std::io::stderr().is_terminal()
}

/// A bar of `len` units labelled `what`.
pub fn bar(len: u64, on: bool, what: &str) -> ProgressBar {
    if !shown(on) {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{msg:>10} [{bar:40}] {pos}/{len} ({eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    pb.set_message(what.to_string());
    pb
}

/// A spinner labelled `what`, with the elapsed time, ticking by itself.
pub fn spinner(on: bool, what: &str) -> ProgressBar {
    if !shown(on) {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new_spinner();
    pb.set_style(
        ProgressStyle::with_template("{spinner} {msg} ({elapsed})")
            .unwrap_or_else(|_| ProgressStyle::default_spinner()),
    );
    pb.set_message(what.to_string());
    pb.enable_steady_tick(Duration::from_millis(120));
    pb
}

/// A bar that follows `counter` (read ten times a second) until dropped.
#[derive(Debug)]
pub struct Follow {
    bar: ProgressBar,
    task: tokio::task::JoinHandle<()>,
}

impl Follow {
    /// Follows `counter` towards `len` on a bar labelled `what`; call it
    /// inside the runtime.
    pub fn new(counter: Arc<AtomicU64>, len: u64, on: bool, what: &str) -> Self {
        let bar = bar(len, on, what);
        let task = tokio::spawn({
            let bar = bar.clone();
            async move {
                let mut tick = tokio::time::interval(Duration::from_millis(100));
                loop {
                    tick.tick().await;
                    bar.set_position(counter.load(Ordering::Relaxed).min(len));
                }
            }
        });
        Follow { bar, task }
    }
}

impl Drop for Follow {
    fn drop(&mut self) {
        self.task.abort();
        self.bar.finish_and_clear();
    }
}

/// One bar per stage of a fit (`generate`, `fit`), as the fit reports them.
#[derive(Debug)]
pub struct Bars {
    on: bool,
    bar: Option<ProgressBar>,
}

impl Bars {
    pub fn new(on: bool) -> Self {
        Bars { on, bar: None }
    }
}

impl auvtwin_sim::identify::Progress for Bars {
    fn start(&mut self, stage: &str, total: u64) {
        self.bar = Some(bar(total, self.on, stage));
    }
    fn inc(&mut self) {
        if let Some(b) = &self.bar {
            b.inc(1);
        }
    }
    fn finish(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
    }
}
