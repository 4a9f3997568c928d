//! `auvtwin bench`: figures that need a running loop (criterion covers the cores).

use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::closed_loop::{self, SimReport};
use crate::demo::{self, DemoOptions};
use crate::identify::{self, FitOptions};
use auvtwin_controller::{MpcSettings, Reference};
use auvtwin_twin::{Clock, PlantConfig, Preset};

/// Loop figures of one configuration.
#[derive(Debug, Clone, Serialize)]
pub struct LoopFigures {
    pub setup: String,
    pub steps: u64,
    pub steps_per_s: f64,
    pub latency_us_p50: f64,
    pub latency_us_p99: f64,
    pub latency_us_max: f64,
    pub tick_lag_us_p99: f64,
    pub tick_lag_us_max: f64,
    pub late_commands: u64,
    pub failsafe_steps: u64,
}

/// Lockstep (or realtime) loop in one process on one session.
pub async fn loop_in_process(duration_s: f64, clock: Clock) -> Result<LoopFigures> {
    let mut opts = DemoOptions::paper();
    opts.duration_s = duration_s;
    opts.clock = clock;
    let session = demo::loopback_session().await?;
    let run = demo::run(&opts, &session).await?;
    session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
    let t = &run.twin;
    Ok(LoopFigures {
        setup: format!("{:?}, one process, one session", clock).to_lowercase(),
        steps: t.steps,
        steps_per_s: t.steps as f64 / t.wall_s,
        latency_us_p50: t.latency_us_p50,
        latency_us_p99: t.latency_us_p99,
        latency_us_max: t.latency_us_max,
        tick_lag_us_p99: t.tick_lag_us_p99,
        tick_lag_us_max: t.tick_lag_us_max,
        late_commands: t.late_commands,
        failsafe_steps: t.failsafe_steps,
    })
}

/// The loop with twin, identifier and controller as three processes of this
/// binary on loopback TCP, multicast off.
pub fn loop_processes(duration_s: f64, clock: Clock) -> Result<LoopFigures> {
    let exe = std::env::current_exe().context("locating the auvtwin binary")?;
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let steps = (duration_s / 0.01).round() as u64;
    let clock_name = match clock {
        Clock::Lockstep => "lockstep",
        Clock::Realtime => "realtime",
    };
    let spawn = |args: &[&str]| {
        Command::new(&exe)
            .args(args)
            .args(["--no-multicast-scouting", "--mode", "peer"])
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("spawning a service process")
    };
    let twin = spawn(&[
        "twin",
        "-l",
        &ep,
        "--clock",
        clock_name,
        "--steps",
        &steps.to_string(),
        "--json",
    ])?;
    std::thread::sleep(Duration::from_millis(300));
    let mut ident = spawn(&["identifier", "-e", &ep])?;
    let mut ctl = spawn(&["controller", "-e", &ep])?;
    let out = twin.wait_with_output().context("waiting for the twin")?;
    for child in [&mut ctl, &mut ident] {
        let _ = Command::new("kill")
            .args(["-INT", &child.id().to_string()])
            .status();
        let _ = child.wait();
    }
    if !out.status.success() {
        bail!("twin process failed: {}", out.status);
    }
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).context("twin report")?;
    let f = |k: &str| r[k].as_f64().unwrap_or(f64::NAN);
    Ok(LoopFigures {
        setup: format!("{clock_name}, three processes over tcp/127.0.0.1"),
        steps: r["steps"].as_u64().unwrap_or(0),
        steps_per_s: f("steps") / f("wall_s"),
        latency_us_p50: f("latency_us_p50"),
        latency_us_p99: f("latency_us_p99"),
        latency_us_max: f("latency_us_max"),
        tick_lag_us_p99: f("tick_lag_us_p99"),
        tick_lag_us_max: f("tick_lag_us_max"),
        late_commands: r["late_commands"].as_u64().unwrap_or(0),
        failsafe_steps: r["failsafe_steps"].as_u64().unwrap_or(0),
    })
}

/// Per-step MPC timing in the paper's closed loop on the true plant.
#[derive(Debug, Clone, Serialize)]
pub struct MpcFigures {
    pub with_shortcut: SimReport,
    pub always_clarabel: SimReport,
}

/// Runs the paper's tracking run `repeats` times over (reference repeated).
pub fn mpc(repeats: u32) -> Result<MpcFigures> {
    let plant = PlantConfig::preset(Preset::Paper);
    let model = identify::fit(&FitOptions::paper(plant.clone()))?.model;
    let reference = Reference {
        period: Some(8.0),
        ..Reference::paper()
    };
    let steps = 800 * repeats as u64;
    let run = |shortcut: bool| {
        let settings = MpcSettings {
            unconstrained_shortcut: shortcut,
            ..MpcSettings::default()
        };
        closed_loop::run(&plant, model.clone(), settings, &reference, steps, false).map(|r| r.0)
    };
    Ok(MpcFigures {
        with_shortcut: run(true)?,
        always_clarabel: run(false)?,
    })
}

/// Demo steps/s with and without the visualizer (saving an .rrd), runs
/// interleaved so that both see the same machine; medians and their ratio.
#[derive(Debug, Clone, Serialize)]
pub struct VisualizerCost {
    pub runs: usize,
    pub steps: u64,
    pub steps_per_s_without: f64,
    pub steps_per_s_with: f64,
    /// with / without (1 = no cost).
    pub ratio: f64,
    pub all_without: Vec<f64>,
    pub all_with: Vec<f64>,
}

pub async fn visualizer_cost(runs: usize, duration_s: f64) -> Result<VisualizerCost> {
    let dir = std::env::temp_dir().join(format!("auvtwin-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let (mut with, mut without) = (Vec::new(), Vec::new());
    let mut steps = 0;
    for i in 0..runs {
        for visualize in [i % 2 == 0, i % 2 != 0] {
            let mut opts = DemoOptions::paper();
            opts.duration_s = duration_s;
            if visualize {
                opts.sinks.save = Some(dir.join("bench.rrd"));
            }
            let session = demo::loopback_session().await?;
            let run = demo::run(&opts, &session).await?;
            session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
            steps = run.twin.steps;
            let sps = run.report.steps_per_s;
            if visualize {
                with.push(sps)
            } else {
                without.push(sps)
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (mw, mo) = (median(&mut with), median(&mut without));
    Ok(VisualizerCost {
        runs,
        steps,
        steps_per_s_without: mo,
        steps_per_s_with: mw,
        ratio: mw / mo,
        all_without: without,
        all_with: with,
    })
}
