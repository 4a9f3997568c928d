//! A flood against a controller process: oversize states and junk models
//! on its own vehicle's keys, and states and models of vehicles it does
//! not serve, while its loop runs. Its memory must stay flat: every queue
//! on the way is bounded, an oversize payload is refused before it is
//! parsed, and a vehicle it does not serve never reaches it (its
//! subscriptions are its own vehicle's keys).

use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use auvtwin_services::controller::ControllerReport;
use auvtwin_wire::{encode, RpmMsg, StateMsg};
use serde::{Deserialize, Serialize};

/// What `bench flood` measured.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FloodFigures {
    pub seconds: f64,
    /// Flood puts sent, and their bytes; of them, those on the
    /// controller's own vehicle's keys (oversize states, junk models) and
    /// those on other vehicles' keys.
    pub flood_puts: u64,
    pub flood_bytes: u64,
    pub own_key_puts: u64,
    pub foreign_puts: u64,
    /// The controller's resident memory (KiB): once the flood has run a
    /// tenth of its time (allocator pools warm), at its end, and the most.
    pub rss_warm_kib: u64,
    pub rss_end_kib: u64,
    pub rss_max_kib: u64,
    /// `rss_end_kib − rss_warm_kib`.
    pub rss_growth_kib: i64,
    /// Genuine states put (100 Hz) and commands that answered them.
    pub states: u64,
    pub commands: u64,
    /// What the controller counted: payloads it refused (every flood put on
    /// its vehicle's keys), and its commands.
    pub rejected: u64,
    pub controller_commands: u64,
}

impl std::fmt::Display for FloodFigures {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "flood {:.0} s: {} puts ({} on its vehicle's keys, {} on others'), {:.1} MB; controller RSS {} KiB warm, {} KiB at the end \
             (growth {} KiB, max {} KiB); {} of {} states answered; {} payloads refused",
            self.seconds,
            self.flood_puts,
            self.own_key_puts,
            self.foreign_puts,
            self.flood_bytes as f64 / 1e6,
            self.rss_warm_kib,
            self.rss_end_kib,
            self.rss_growth_kib,
            self.rss_max_kib,
            self.commands,
            self.states,
            self.rejected
        )
    }
}

/// A process's resident set (KiB) from `/proc/PID/status`.
fn rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// Floods a controller of auv1 for `seconds` (see the module).
pub fn flood(seconds: f64) -> Result<FloodFigures> {
    if !(seconds.is_finite() && seconds >= 1.0) {
        bail!("bench flood: --seconds must be at least 1, got {seconds}");
    }
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let args = ["controller", "--vehicle", "auv1", "-l", &ep, "--json"]
        .into_iter()
        .chain(["--mode", "peer", "--no-multicast-scouting"])
        .map(String::from)
        .collect::<Vec<_>>();
    let mut ctl = crate::fleet::spawn_proc("controller", &args)?.child;
    let pid = ctl.id();
    let rt = tokio::runtime::Runtime::new()?;
    let mut figures = rt.block_on(async {
        let s = auvtwin_node::ZenohArgs {
            connect: vec![ep.clone()],
            mode: Some(auvtwin_node::Mode::Peer),
            ..auvtwin_node::ZenohArgs::default()
        }
        .open()
        .await?;
        let rpm = s
            .declare_subscriber("auv/auv1/rpm")
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        // The controller is up when its token is.
        let found = auvtwin_node::fleet::wait_alive(
            &s,
            auvtwin_wire::Role::Controller,
            &["auv1".to_string()],
            Duration::from_secs(20),
        )
        .await;
        if !found.contains("auv1") {
            bail!("bench flood: the controller did not come up");
        }
        let oversize_state = vec![b' '; 100 * 1024];
        let junk_model = vec![b'{'; 1024 * 1024];
        let small = encode(&StateMsg::plain("auv2", "flood", 0, 0.01, 0.1, 0.0))?;
        let t0 = Instant::now();
        let total = Duration::from_secs_f64(seconds);
        let mut f = FloodFigures {
            seconds,
            flood_puts: 0,
            flood_bytes: 0,
            own_key_puts: 0,
            foreign_puts: 0,
            rss_warm_kib: 0,
            rss_end_kib: 0,
            rss_max_kib: 0,
            rss_growth_kib: 0,
            states: 0,
            commands: 0,
            rejected: 0,
            controller_commands: 0,
        };
        let mut next_state = t0;
        let mut next_sample = t0;
        let mut warm = None;
        let mut tick = 0u64;
        while t0.elapsed() < total {
            // Every ms: an oversize state on auv1, a state and a model of
            // vehicles it does not serve; every 50 ms a 1 MiB junk model
            // on auv1's key.
            let mut flood = vec![
                ("auv/auv1/state", oversize_state.as_slice()),
                ("auv/auv2/state", small.as_slice()),
                ("auv/x9/model", oversize_state.as_slice()),
            ];
            if tick.is_multiple_of(50) {
                flood.push(("auv/auv1/model", junk_model.as_slice()));
            }
            for (key, bytes) in flood {
                s.put(key, bytes)
                    .congestion_control(zenoh::qos::CongestionControl::Drop)
                    .await
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
                f.flood_puts += 1;
                f.flood_bytes += bytes.len() as u64;
                match key.starts_with("auv/auv1/") {
                    true => f.own_key_puts += 1,
                    false => f.foreign_puts += 1,
                }
            }
            tick += 1;
            let now = Instant::now();
            if now >= next_state {
                let st = StateMsg::plain("auv1", "flood", f.states, 0.01, 0.2, 0.0);
                s.put("auv/auv1/state", encode(&st)?)
                    .await
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
                f.states += 1;
                next_state += Duration::from_millis(10);
            }
            while let Ok(Some(sample)) = rpm.try_recv() {
                if auvtwin_wire::decode::<RpmMsg>(&sample.payload().to_bytes()).is_ok() {
                    f.commands += 1;
                }
            }
            if now >= next_sample {
                let kib = rss_kib(pid).context("reading the controller's memory")?;
                f.rss_max_kib = f.rss_max_kib.max(kib);
                if warm.is_none() && t0.elapsed() >= total / 10 {
                    warm = Some(kib);
                }
                f.rss_end_kib = kib;
                next_sample += Duration::from_millis(500);
            }
            tokio::time::sleep_until((t0 + Duration::from_millis(tick)).into()).await;
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        while let Ok(Some(sample)) = rpm.try_recv() {
            if auvtwin_wire::decode::<RpmMsg>(&sample.payload().to_bytes()).is_ok() {
                f.commands += 1;
            }
        }
        f.rss_end_kib = rss_kib(pid).context("reading the controller's memory")?;
        f.rss_warm_kib = warm.unwrap_or(f.rss_end_kib);
        f.rss_growth_kib = f.rss_end_kib as i64 - f.rss_warm_kib as i64;
        s.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok::<_, anyhow::Error>(f)
    })?;
    ctl.interrupt();
    let out = ctl
        .wait_with_output()
        .context("waiting for the controller")?;
    if !out.status.success() {
        bail!("the controller failed: {}", out.status);
    }
    let report: ControllerReport = crate::parse(&out.stdout, "the controller's report")?;
    figures.rejected = report.per_vehicle.iter().map(|r| r.rejected).sum();
    figures.controller_commands = report.totals.commands;
    Ok(figures)
}
