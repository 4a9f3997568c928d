//! One module per command; the shared argument groups in [`args`]; the
//! runtime, signals and exit codes here.

pub mod args;
pub mod bench;
pub mod controller;
pub mod demo;
pub mod fit;
pub mod identifier;
pub mod mission;
pub mod ros2;
pub mod router;
pub mod sim;
pub mod tools;
pub mod twin;
pub mod visualizer;

use anyhow::{Context, Result};

/// A run the user stopped with Ctrl-C before it finished: exit code 130, as
/// a shell reports a command SIGINT ended. (The services treat Ctrl-C as
/// their normal stop and exit 0.)
#[derive(Debug)]
pub struct Interrupted;

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("interrupted")
    }
}

impl std::error::Error for Interrupted {}

/// Runs `f` on the multi-threaded runtime (2 workers; `AUVTWIN_RT=N`).
pub fn block_on<F: std::future::Future<Output = Result<()>>>(f: F) -> Result<()> {
    runtime()?.block_on(f)
}

pub fn runtime() -> Result<tokio::runtime::Runtime> {
    let workers: usize = std::env::var("AUVTWIN_RT")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2);
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(workers)
        .enable_all()
        .build()
        .context("starting the async runtime")
}

/// Reads and validates a model file: what `fit --model-out` writes, an
/// identifier's history file, a model payload or a bare model.
pub fn load_model(p: &std::path::Path) -> Result<auvtwin_koopman::KoopmanModel> {
    Ok(auvtwin_wire::read_model_file(p)?)
}

/// `report` as one JSON object (a line), or as its `Display`.
pub fn render<R: serde::Serialize + std::fmt::Display>(report: &R, json: bool) -> Result<String> {
    Ok(match json {
        true => format!("{}\n", serde_json::to_string(report)?),
        false => report.to_string(),
    })
}

/// Prints [`render`]'s text.
pub fn print_report<R: serde::Serialize + std::fmt::Display>(report: &R, json: bool) -> Result<()> {
    print!("{}", render(report, json)?);
    Ok(())
}
