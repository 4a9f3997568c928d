//! `bench loop`: the control loop over Zenoh, in one process and as three
//! processes, steps/s and state-to-command latency.

use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use auvtwin_services::demo::{self, DemoSettings};
use auvtwin_services::twin::TwinReport;
use auvtwin_twin::Clock;
use serde::Serialize;

use crate::{paper_mission, Guard};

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

/// Lockstep (or realtime) loop of the services in one process on one session.
pub async fn loop_in_process(duration_s: f64, clock: Clock) -> Result<LoopFigures> {
    let mut mission = paper_mission();
    mission.duration_s = duration_s;
    let settings = DemoSettings {
        mission,
        clock,
        sinks: Default::default(),
        mcap: None,
        scenario: None,
        progress: None,
        stop: None,
    };
    let session = demo::loopback_session().await?;
    let run = demo::on_sessions(&settings, [&session, &session, &session]).await?;
    session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
    let t = &run.twin;
    Ok(LoopFigures {
        setup: format!("{:?}, one process, one session", clock).to_lowercase(),
        steps: t.steps_per_vehicle,
        steps_per_s: t.steps_per_vehicle as f64 / t.wall_s,
        latency_us_p50: t.latency_us_p50,
        latency_us_p99: t.latency_us_p99,
        latency_us_max: t.latency_us_max,
        tick_lag_us_p99: t.tick_lag_us_p99,
        tick_lag_us_max: t.tick_lag_us_max,
        late_commands: t.totals.late_commands,
        failsafe_steps: t.totals.failsafe_steps,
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
            .args(["--mode", "peer"])
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map(Guard::new)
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
    ctl.interrupt();
    ident.interrupt();
    if !out.status.success() {
        bail!("twin process failed: {}", out.status);
    }
    let r: TwinReport = crate::parse(&out.stdout, "the twin's report")?;
    Ok(LoopFigures {
        setup: format!("{clock_name}, three processes over tcp/127.0.0.1"),
        steps: r.steps_per_vehicle,
        steps_per_s: r.steps_per_vehicle as f64 / r.wall_s,
        latency_us_p50: r.latency_us_p50,
        latency_us_p99: r.latency_us_p99,
        latency_us_max: r.latency_us_max,
        tick_lag_us_p99: r.tick_lag_us_p99,
        tick_lag_us_max: r.tick_lag_us_max,
        late_commands: r.totals.late_commands,
        failsafe_steps: r.totals.failsafe_steps,
    })
}

impl std::fmt::Display for LoopFigures {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "{:<45} {:>6} steps  {:>9.0} steps/s  latency p50 {:>6.0} us  p99 {:>6.0} us  max {:>7.0} us  late {}  failsafe {}",
            self.setup, self.steps, self.steps_per_s, self.latency_us_p50, self.latency_us_p99, self.latency_us_max, self.late_commands, self.failsafe_steps
        )?;
        if self.tick_lag_us_max > 0.0 {
            writeln!(
                f,
                "{:<45} twin tick lag p99 {:>6.0} us  max {:>7.0} us",
                "", self.tick_lag_us_p99, self.tick_lag_us_max
            )?;
        }
        Ok(())
    }
}
