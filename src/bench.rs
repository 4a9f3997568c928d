//! `auvtwin bench`: figures that need a running loop (criterion covers the cores).

use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::closed_loop::{self, SimReport};
use crate::demo::{self, DemoOptions};
use crate::host;
use crate::identify::{self, FitOptions};
use auvtwin_controller::MpcSettings;
use auvtwin_domain::Reference;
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
    // The loop as fast as it goes (the demo waits for the workers each step).
    opts.settle = false;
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
    /// The default: the shortcut, then the certified active-set path, then clarabel.
    pub with_shortcut: SimReport,
    /// The shortcut, then clarabel on every constrained step.
    pub shortcut_and_clarabel: SimReport,
    /// clarabel on every step.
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
    let run = |shortcut: bool, active_set: bool| {
        let settings = MpcSettings {
            unconstrained_shortcut: shortcut,
            active_set,
            ..MpcSettings::default()
        };
        closed_loop::run(
            &plant,
            model.clone(),
            settings,
            &reference,
            steps,
            closed_loop::LoopOptions::default(),
            |_, _| {},
        )
        .map(|r| r.0)
    };
    Ok(MpcFigures {
        with_shortcut: run(true, true)?,
        shortcut_and_clarabel: run(true, false)?,
        always_clarabel: run(false, false)?,
    })
}

/// The MPC at one horizon in the paper's closed loop: the default path
/// (shortcut, certified active set, clarabel) timed per step, and every
/// constrained step's QP solved again by clarabel (and OSQP, with the
/// `osqp` feature) in the same run.
#[derive(Debug, Clone, Serialize)]
pub struct HorizonFigures {
    pub nh: usize,
    pub steps: u64,
    /// Constrained steps (a bound active), and how they were answered.
    pub qp_steps: u64,
    pub active_set_steps: u64,
    pub clarabel_steps: u64,
    /// The default path's step time on constrained steps (µs).
    pub qp_us_p50: f64,
    pub qp_us_p99: f64,
    /// The same loop with the active-set path started cold (from the
    /// unconstrained minimum) on every constrained step (µs).
    pub cold_qp_us_p50: f64,
    pub cold_qp_us_p99: f64,
    /// clarabel on the same QPs (µs, `update_q` + `update_b` + solve).
    pub clarabel_qp_us_p50: f64,
    pub clarabel_qp_us_p99: f64,
    /// Largest |Δu₀ (default path) − Δu₀ (reference)| over the constrained
    /// steps; the reference is clarabel's answer made exact on its active
    /// set (`QpPath::ClarabelPolished`).
    pub max_abs_diff_first_move: f64,
    /// Largest |f − f_ref| / max(1, |f|, |f_ref|) of the MPC's cost.
    pub max_rel_diff_objective: f64,
    /// Largest |Δu₀ (clarabel as the controller runs it) − Δu₀ (reference)|:
    /// the interior-point answer's own error along flat directions.
    pub clarabel_max_abs_diff_first_move: f64,
    /// Constrained steps with no reference answer to compare with.
    pub reference_failures: u64,
    pub certificate_failures: u64,
    /// Building the MPC for a new model (`Mpc::new`), median of 5 (ms).
    pub setup_ms: f64,
    pub rmse_settled: f64,
    pub qp_clamped: u64,
    pub fallbacks: u64,
    /// OSQP 0.6 (its default tolerances 1e-3, warm-started) on the same QPs,
    /// where the binary was built with `--features osqp`, and its first
    /// move's largest distance from the reference.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub osqp_qp_us_p50: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub osqp_qp_us_p99: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub osqp_max_abs_diff_first_move: Option<f64>,
}

/// `bench mpc --json`: one object per horizon, and the three solver modes
/// at the paper's horizon.
#[derive(Debug, Clone, Serialize)]
pub struct MpcBench {
    pub horizons: Vec<HorizonFigures>,
    pub modes: MpcFigures,
}

/// Runs [`mpc`] and one [`HorizonFigures`] per horizon.
pub fn mpc_bench(horizons: &[usize], repeats: u32) -> Result<MpcBench> {
    let plant = PlantConfig::preset(Preset::Paper);
    let model = identify::fit(&FitOptions::paper(plant.clone()))?.model;
    let mut out = Vec::with_capacity(horizons.len());
    for &nh in horizons {
        out.push(mpc_horizon(&plant, &model, nh, repeats)?);
    }
    Ok(MpcBench {
        horizons: out,
        modes: mpc(repeats)?,
    })
}

/// One horizon of [`mpc_bench`].
pub fn mpc_horizon(
    plant: &PlantConfig,
    model: &auvtwin_koopman::KoopmanModel,
    nh: usize,
    repeats: u32,
) -> Result<HorizonFigures> {
    use auvtwin_controller::{Mpc, QpPath};
    use std::time::Instant;
    let settings = MpcSettings {
        horizon: nh,
        ..MpcSettings::default()
    };
    let mut setups = Vec::new();
    for _ in 0..5 {
        let t0 = Instant::now();
        let m = Mpc::new(model.clone(), settings.clone())
            .with_context(|| format!("building the MPC at Nh = {nh}"))?;
        setups.push(t0.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(m);
    }
    setups.sort_by(f64::total_cmp);
    let reference = Reference {
        period: Some(8.0),
        ..Reference::paper()
    };
    // The constrained steps' QPs and the default path's first moves; the
    // other optimisers solve them after the loop, on an MPC built the same
    // way, so that their work does not evict the loop's data from the caches
    // between steps (a controller runs no second solver).
    let mut recorded: Vec<(Vec<f64>, Vec<f64>, f64, f64)> = Vec::new();
    let (report, _) = closed_loop::run(
        plant,
        model.clone(),
        settings.clone(),
        &reference,
        800 * repeats as u64,
        closed_loop::LoopOptions::default(),
        |mpc, _| {
            let (q, b, c) = mpc.last_qp_vectors();
            recorded.push((q.to_vec(), b.to_vec(), c, mpc.last_delta()[0]));
        },
    )?;
    let (cold, _) = closed_loop::run(
        plant,
        model.clone(),
        MpcSettings {
            warm_start: false,
            ..settings.clone()
        },
        &reference,
        800 * repeats as u64,
        closed_loop::LoopOptions::default(),
        |_, _| {},
    )?;
    let mut mpc = Mpc::new(model.clone(), settings)?;
    let mut clarabel_us = Vec::with_capacity(recorded.len());
    let (mut max_diff, mut max_obj, mut max_raw) = (0.0f64, 0.0f64, 0.0f64);
    let mut reference_failures = 0u64;
    #[cfg(feature = "osqp")]
    let mut osqp = osqp_ref::Reference::default();
    for (q, b, c, mine) in &recorded {
        mpc.load_qp(q, b, *c)?;
        // The default path's cost (where its answer was the step's).
        let own = mpc
            .resolve(QpPath::ActiveSet)
            .filter(|a| a.first_move == *mine);
        let t0 = Instant::now();
        let raw = mpc.resolve(QpPath::Clarabel);
        clarabel_us.push(t0.elapsed().as_secs_f64() * 1e6);
        match mpc.resolve(QpPath::ClarabelPolished) {
            Some(r) => {
                max_diff = max_diff.max((r.first_move - mine).abs());
                if let Some(a) = own {
                    let rel = (a.objective - r.objective).abs()
                        / a.objective.abs().max(r.objective.abs()).max(1.0);
                    max_obj = max_obj.max(rel);
                }
                if let Some(raw) = raw {
                    max_raw = max_raw.max((raw.first_move - r.first_move).abs());
                }
            }
            None => reference_failures += 1,
        }
        #[cfg(feature = "osqp")]
        osqp.solve(&mpc, *mine);
    }
    clarabel_us.sort_by(f64::total_cmp);
    #[cfg(feature = "osqp")]
    let (osqp_p50, osqp_p99, osqp_diff) = osqp.figures();
    #[cfg(not(feature = "osqp"))]
    let (osqp_p50, osqp_p99, osqp_diff) = (None, None, None);
    Ok(HorizonFigures {
        nh,
        steps: report.steps,
        qp_steps: report.qp_steps,
        active_set_steps: report.active_set_steps,
        clarabel_steps: report.clarabel_steps,
        qp_us_p50: report.qp_solve_us_p50,
        qp_us_p99: report.qp_solve_us_p99,
        cold_qp_us_p50: cold.qp_solve_us_p50,
        cold_qp_us_p99: cold.qp_solve_us_p99,
        clarabel_qp_us_p50: closed_loop::percentile(&clarabel_us, 50.0),
        clarabel_qp_us_p99: closed_loop::percentile(&clarabel_us, 99.0),
        max_abs_diff_first_move: max_diff,
        max_rel_diff_objective: max_obj,
        clarabel_max_abs_diff_first_move: max_raw,
        reference_failures,
        certificate_failures: report.certificate_failures,
        setup_ms: setups[setups.len() / 2],
        rmse_settled: report.rmse_settled,
        qp_clamped: report.qp_clamped,
        fallbacks: report.fallbacks,
        osqp_qp_us_p50: osqp_p50,
        osqp_qp_us_p99: osqp_p99,
        osqp_max_abs_diff_first_move: osqp_diff,
    })
}

/// OSQP as the outside reference on the benchmark's QPs.
#[cfg(feature = "osqp")]
mod osqp_ref {
    use auvtwin_controller::Mpc;
    use osqp::{CscMatrix, Problem, Settings};
    use std::borrow::Cow;
    use std::time::Instant;

    /// One OSQP problem per horizon, built at the first constrained step
    /// (P and A do not change over a run), warm-started from step to step.
    #[derive(Default)]
    pub struct Reference {
        problem: Option<Problem>,
        us: Vec<f64>,
        max_diff: f64,
    }

    impl std::fmt::Debug for Reference {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.debug_struct("Reference")
                .field("solves", &self.us.len())
                .finish()
        }
    }

    fn csc(d: &nalgebra::DMatrix<f64>, upper: bool) -> CscMatrix<'static> {
        let (mut indptr, mut indices, mut data) = (vec![0], Vec::new(), Vec::new());
        for j in 0..d.ncols() {
            for i in 0..d.nrows() {
                if d[(i, j)] != 0.0 && (!upper || i <= j) {
                    indices.push(i);
                    data.push(d[(i, j)]);
                }
            }
            indptr.push(indices.len());
        }
        CscMatrix {
            nrows: d.nrows(),
            ncols: d.ncols(),
            indptr: Cow::Owned(indptr),
            indices: Cow::Owned(indices),
            data: Cow::Owned(data),
        }
    }

    impl Reference {
        /// Solves the last step's QP, timing the updates and the solve, and
        /// compares the first move with `mine`.
        pub fn solve(&mut self, mpc: &Mpc, mine: f64) {
            if self.problem.is_none() {
                let (p, q, a, b) = mpc.last_qp();
                // OSQP as it is usually run (its default tolerances 1e-3,
                // no polishing), warm-started from the previous answer.
                let settings = Settings::default().verbose(false).warm_start(true);
                let l = vec![-f64::INFINITY; b.len()];
                match Problem::new(
                    csc(&p, true),
                    q.as_slice(),
                    csc(&a, false),
                    &l,
                    b.as_slice(),
                    &settings,
                ) {
                    Ok(pr) => self.problem = Some(pr),
                    Err(_) => return,
                }
            }
            let Some(pr) = self.problem.as_mut() else {
                return;
            };
            let (q, b, _) = mpc.last_qp_vectors();
            let t0 = Instant::now();
            pr.update_lin_cost(q);
            pr.update_upper_bound(b);
            let first = pr.solve().x().map(|x| x[0]);
            self.us.push(t0.elapsed().as_secs_f64() * 1e6);
            match first {
                Some(x0) => self.max_diff = self.max_diff.max((x0 - mine).abs()),
                None => self.max_diff = f64::INFINITY,
            }
        }

        pub fn figures(mut self) -> (Option<f64>, Option<f64>, Option<f64>) {
            if self.us.is_empty() {
                return (None, None, None);
            }
            self.us.sort_by(f64::total_cmp);
            (
                Some(crate::closed_loop::percentile(&self.us, 50.0)),
                Some(crate::closed_loop::percentile(&self.us, 99.0)),
                Some(self.max_diff),
            )
        }
    }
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

/// User + system CPU seconds a process has used so far (from /proc; NaN
/// where it cannot be read).
pub fn cpu_seconds(pid: u32) -> f64 {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return f64::NAN;
    };
    // The command name in parentheses may hold spaces: fields start after it.
    let Some((_, rest)) = stat.rsplit_once(')') else {
        return f64::NAN;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let (Some(ut), Some(st)) = (f.get(11), f.get(12)) else {
        return f64::NAN;
    };
    let (Ok(ut), Ok(st)) = (ut.parse::<f64>(), st.parse::<f64>()) else {
        return f64::NAN;
    };
    host::clock_ticks_per_s().map_or(f64::NAN, |hz| (ut + st) / hz)
}

/// What `bench fleet` runs.
#[derive(Debug, Clone)]
pub struct FleetBench {
    pub vehicles: usize,
    pub preset: Preset,
    pub clock: Clock,
    /// Simulated seconds per vehicle.
    pub duration_s: f64,
    pub spread: f64,
    /// Also run `auvtwin record` on the fleet (a fourth client process).
    pub record: bool,
    /// Run the twin and the controller with `--handover` (realtime only).
    pub handover: bool,
    /// Realtime: the twin's phase-group spacing (µs).
    pub group_spacing_us: u64,
}

/// Figures of a fleet run.
#[derive(Debug, Clone, Serialize)]
pub struct FleetFigures {
    pub setup: String,
    pub vehicles: usize,
    /// The twin and the controller ran with `--handover`.
    pub handover: bool,
    /// Realtime: the twin's phase groups were this many µs apart.
    pub group_spacing_us: Option<u64>,
    pub processes: usize,
    /// Steps per vehicle.
    pub steps: u64,
    pub total_steps: u64,
    pub wall_s: f64,
    /// Fleet steps per wall second.
    pub steps_per_s: f64,
    pub late_commands: u64,
    /// Of `late_commands`: those whose command came during the next step
    /// (the rest were lost, or later still).
    pub late_arrived: u64,
    /// Commands that came two or more steps late (never applied).
    pub stale_commands: u64,
    pub failsafe_steps: u64,
    pub failsafe_after_model: u64,
    pub conflicts: u64,
    pub clamped: u64,
    pub latency_us_p50: f64,
    pub latency_us_p90: f64,
    pub latency_us_p99: f64,
    pub latency_us_p999: f64,
    pub latency_us_max: f64,
    pub tick_lag_us_p99: f64,
    /// The twin's worst tick lag (µs): a burst of late commands while the
    /// twin's own tick was as late is the whole host stalling.
    pub tick_lag_us_max: f64,
    /// The host over the mission (realtime): CPU time the hypervisor took
    /// from this machine (ms, every CPU together), its worst second, and
    /// the worst wake-up lag of a bench thread sleeping 10 ms at a time.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub host_steal_ms: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub host_steal_ms_max_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub host_probe_lag_us_max: Option<f64>,
    /// The seconds of the mission with late commands: how many, the twin's
    /// worst tick lag, and (realtime) what the host did in that second.
    pub late_by_second: Vec<LateSecondFigures>,
    /// Models the identifier(s) published.
    pub models: u64,
    /// Vehicles that reached the MPC.
    pub vehicles_on_mpc: u64,
    /// User + system CPU seconds of each process kind over the run.
    pub cpu_s: std::collections::BTreeMap<String, f64>,
    /// Twin, controller and identifier together.
    pub cpu_s_services: f64,
    /// With `--record`: states the twin published (k = 0..=steps of every
    /// vehicle), and what the recorder wrote.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub published_states: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recorded_states: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recorded_messages: Option<u64>,
    /// The recorder's CPU over the services' CPU.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recorder_cpu_vs_services: Option<f64>,
    /// The services' CPU in this run over theirs in the same fleet's run
    /// without the recorder, measured just before.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub services_cpu_vs_unrecorded: Option<f64>,
}

impl std::fmt::Display for FleetFigures {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "{}", self.setup)?;
        writeln!(
            f,
            "  {} vehicles, {} processes: {} steps per vehicle ({} in all) in {:.1} s wall, {:.0} fleet steps/s",
            self.vehicles, self.processes, self.steps, self.total_steps, self.wall_s, self.steps_per_s
        )?;
        writeln!(
            f,
            "  late commands {} ({} came during the next step, {} stale commands later still), failsafe steps {} ({} after the first model), conflicts {}, clamped {}",
            self.late_commands, self.late_arrived, self.stale_commands, self.failsafe_steps, self.failsafe_after_model, self.conflicts, self.clamped
        )?;
        write!(
            f,
            "  state -> command p50 {:.0} us, p90 {:.0} us, p99 {:.0} us, p99.9 {:.0} us, max {:.0} us",
            self.latency_us_p50,
            self.latency_us_p90,
            self.latency_us_p99,
            self.latency_us_p999,
            self.latency_us_max
        )?;
        // Lockstep has no ticks to be late.
        if self.tick_lag_us_p99.is_finite() {
            write!(
                f,
                "; twin tick lag p99 {:.0} us, max {:.0} us",
                self.tick_lag_us_p99, self.tick_lag_us_max
            )?;
        }
        writeln!(f)?;
        if let (Some(steal), Some(lag)) = (self.host_steal_ms, self.host_probe_lag_us_max) {
            writeln!(
                f,
                "  host: {steal:.0} ms stolen by the hypervisor ({:.0} ms in the worst second); a 10 ms sleep woke up to {:.1} ms late",
                self.host_steal_ms_max_s.unwrap_or(0.0),
                lag / 1e3
            )?;
        }
        for s in self.late_by_second.iter().take(LATE_SECONDS_SHOWN) {
            write!(f, "  late at {} s: {}", s.twin.t_s, s.twin.late)?;
            if let Some(l) = s.twin.tick_lag_us_max {
                write!(f, "; twin tick lag {:.1} ms", l / 1e3)?;
            }
            if let Some(h) = s.host {
                if let Some(st) = h.steal_ms {
                    write!(f, ", steal {st:.0} ms")?;
                }
                write!(f, ", probe lag {:.1} ms", h.probe_lag_us_max / 1e3)?;
            }
            writeln!(f)?;
        }
        if self.late_by_second.len() > LATE_SECONDS_SHOWN {
            writeln!(
                f,
                "  … late commands in {} seconds in all (--json lists each)",
                self.late_by_second.len()
            )?;
        }
        writeln!(
            f,
            "  models {}, vehicles on the MPC {}/{}",
            self.models, self.vehicles_on_mpc, self.vehicles
        )?;
        let cpu: Vec<String> = self
            .cpu_s
            .iter()
            .map(|(k, v)| format!("{k} {v:.1}"))
            .collect();
        write!(
            f,
            "  cpu_s {} (services together {:.1} over {:.1} s)",
            cpu.join(", "),
            self.cpu_s_services,
            self.wall_s
        )?;
        if let (Some(p), Some(r), Some(m), Some(c)) = (
            self.published_states,
            self.recorded_states,
            self.recorded_messages,
            self.recorder_cpu_vs_services,
        ) {
            write!(
                f,
                "\n  recorder: {r} of {p} states on disk ({} dropped), {m} messages in all; its CPU {:.1} % of the services'",
                p.saturating_sub(r),
                100.0 * c
            )?;
        }
        if let Some(x) = self.services_cpu_vs_unrecorded {
            write!(
                f,
                "\n  the services' CPU with the recorder: {x:.3}x the run without it"
            )?;
        }
        Ok(())
    }
}

/// Late seconds the printed report lists.
const LATE_SECONDS_SHOWN: usize = 10;

/// The late commands of one second of a fleet's mission, beside the host.
#[derive(Debug, Clone, Serialize)]
pub struct LateSecondFigures {
    /// The twin's figures of the second.
    #[serde(flatten)]
    pub twin: auvtwin_twin::LateSecond,
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub host: Option<host::HostSecond>,
}

/// The host figures of a realtime mission of `seconds` from `start_ms`:
/// steal over it, its worst second, the probe's worst lag; and each of the
/// twin's late seconds beside the host in it. Without samples (lockstep:
/// simulated seconds are not the host's), the late seconds alone.
fn host_figures(
    samples: Option<&[host::Sample]>,
    start_ms: u64,
    seconds: u64,
    late: Vec<auvtwin_twin::LateSecond>,
) -> (
    Option<host::HostSecond>,
    Option<f64>,
    Vec<LateSecondFigures>,
) {
    let over = |from_s: u64, to_s: u64| {
        samples.and_then(|s| host::over(s, start_ms + 1000 * from_s, start_ms + 1000 * to_s))
    };
    let by_second: Vec<Option<host::HostSecond>> = (0..seconds).map(|t| over(t, t + 1)).collect();
    let worst = by_second
        .iter()
        .filter_map(|h| h.and_then(|h| h.steal_ms))
        .reduce(f64::max);
    let late = late
        .into_iter()
        .map(|twin| LateSecondFigures {
            host: match by_second.get(twin.t_s as usize) {
                Some(h) => *h,
                None => over(twin.t_s, twin.t_s + 1),
            },
            twin,
        })
        .collect();
    (over(0, seconds), worst, late)
}

/// A child process of this binary, its role and its output.
struct Proc {
    role: &'static str,
    child: std::process::Child,
}

fn spawn_proc(role: &'static str, args: &[String]) -> Result<Proc> {
    let exe = std::env::current_exe().context("locating the auvtwin binary")?;
    let child = Command::new(exe)
        .args(args)
        .env(
            "RUST_LOG",
            std::env::var("RUST_LOG").unwrap_or_else(|_| "warn".into()),
        )
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("spawning the {role} process"))?;
    Ok(Proc { role, child })
}

fn interrupt(p: &mut Proc) {
    let _ = Command::new("kill")
        .args(["-INT", &p.child.id().to_string()])
        .status();
}

/// The arguments every service of the bench takes.
fn fleet_args(opts: &FleetBench, ep: &str) -> Vec<String> {
    let mut a: Vec<String> = ["--mode", "client", "--no-multicast-scouting", "-e", ep]
        .iter()
        .map(|s| s.to_string())
        .collect();
    if opts.preset == Preset::Lrauv {
        // The lrauv scenario: its plant, a 20 s reference and an
        // identification policy scaled to 10 Hz.
        a.extend(["--scenario".into(), "lrauv-wear".into()]);
    }
    a
}

fn steps_of(opts: &FleetBench) -> u64 {
    let dt = PlantConfig::preset(opts.preset).dt;
    (opts.duration_s / dt).round() as u64
}

fn clock_name(c: Clock) -> &'static str {
    match c {
        Clock::Lockstep => "lockstep",
        Clock::Realtime => "realtime",
    }
}

fn router(ep: &str) -> Result<Proc> {
    spawn_proc(
        "router",
        &["router", "-l", ep, "--no-multicast-scouting"].map(String::from),
    )
}

/// Waits for a process's JSON report on stdout.
fn json_report(p: Proc) -> Result<serde_json::Value> {
    let role = p.role;
    let out = p
        .child
        .wait_with_output()
        .with_context(|| format!("waiting for the {role}"))?;
    if !out.status.success() {
        bail!("{role} process failed: {}", out.status);
    }
    serde_json::from_slice(&out.stdout).with_context(|| format!("the {role}'s report"))
}

/// The fleet as one twin, one controller and one identifier process, all
/// clients of an auvtwin router on loopback.
pub fn fleet(opts: &FleetBench) -> Result<FleetFigures> {
    if opts.vehicles == 0 {
        bail!("bench fleet: --vehicles must be >= 1");
    }
    if opts.handover && opts.clock != Clock::Realtime {
        bail!("bench fleet: the runtime handover is for the realtime clock only");
    }
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let spec = format!("auv{{1..{}}}", opts.vehicles);
    let steps = steps_of(opts);
    let mut router = router(&ep)?;
    std::thread::sleep(Duration::from_millis(300));
    let common = fleet_args(opts, &ep);
    let with = |head: &[&str]| -> Vec<String> {
        head.iter()
            .map(|s| s.to_string())
            .chain(common.iter().cloned())
            .collect()
    };
    let mut twin_args = with(&[
        "twin",
        "--vehicles",
        &spec,
        "--clock",
        clock_name(opts.clock),
        "--steps",
        &steps.to_string(),
        "--spread",
        &opts.spread.to_string(),
        // The mission starts once every service serves every vehicle: a
        // fleet's start-up (declarations, first fits' buffers) is not the
        // loop's steady state.
        "--wait-for",
        "controller",
        "--wait-for",
        "identifier",
        "--json",
    ]);
    if opts.preset == Preset::Lrauv && opts.clock == Clock::Lockstep {
        twin_args.extend(["--timeout-ms".into(), "2000".into()]);
    }
    let mut ctl_args = with(&["controller", "--vehicles", &spec, "--json"]);
    if opts.clock == Clock::Realtime {
        twin_args.extend([
            "--group-spacing-us".into(),
            opts.group_spacing_us.to_string(),
        ]);
    }
    if opts.handover {
        twin_args.push("--handover".into());
        ctl_args.push("--handover".into());
    }
    let mcap =
        std::env::temp_dir().join(format!("auvtwin-bench-fleet-{}.mcap", std::process::id()));
    let mut recorder = match opts.record {
        true => {
            let p = spawn_proc(
                "recorder",
                &with(&["record", "--mcap", &mcap.display().to_string(), "--json"]),
            )?;
            std::thread::sleep(Duration::from_millis(300));
            Some(p)
        }
        false => None,
    };
    let probe = (opts.clock == Clock::Realtime)
        .then(host::HostProbe::start)
        .transpose()
        .context("starting the host probe thread")?;
    let twin = spawn_proc("twin", &twin_args)?;
    std::thread::sleep(Duration::from_millis(300));
    let mut ident = spawn_proc(
        "identifier",
        &with(&["identifier", "--vehicles", &spec, "--json"]),
    )?;
    let mut ctl = spawn_proc("controller", &ctl_args)?;
    let report = json_report(twin);
    let samples = probe.map(host::HostProbe::stop);
    // CPU of the services still running, at the end of the run.
    let cpu_ctl = cpu_seconds(ctl.child.id());
    let cpu_ident = cpu_seconds(ident.child.id());
    let cpu_router = cpu_seconds(router.child.id());
    interrupt(&mut ctl);
    interrupt(&mut ident);
    let ctl_r = json_report(ctl);
    let ident_r = json_report(ident);
    let recorded = match recorder.take() {
        Some(mut p) => {
            // Let the last samples arrive, then stop it.
            std::thread::sleep(Duration::from_millis(500));
            let cpu = cpu_seconds(p.child.id());
            interrupt(&mut p);
            let r = json_report(p);
            let _ = std::fs::remove_file(&mcap);
            Some((cpu, r?))
        }
        None => None,
    };
    interrupt(&mut router);
    let _ = router.child.wait();
    let r = report?;
    let (ctl_r, ident_r) = (ctl_r?, ident_r?);
    let f = |k: &str| r[k].as_f64().unwrap_or(f64::NAN);
    let u = |k: &str| r[k].as_u64().unwrap_or(0);
    let cpu_twin = f("cpu_s");
    let mut cpu_s = std::collections::BTreeMap::new();
    cpu_s.insert("twin".to_string(), cpu_twin);
    cpu_s.insert("controller".to_string(), cpu_ctl);
    cpu_s.insert("identifier".to_string(), cpu_ident);
    cpu_s.insert("router".to_string(), cpu_router);
    let services = cpu_twin + cpu_ctl + cpu_ident;
    let (mut recorded_states, mut recorded_messages, mut recorder_cpu) = (None, None, None);
    if let Some((cpu, rec)) = &recorded {
        cpu_s.insert("recorder".to_string(), *cpu);
        recorder_cpu = Some(cpu / services);
        recorded_messages = rec["messages"].as_u64();
        recorded_states = rec["per_key"].as_object().map(|keys| {
            keys.iter()
                .filter(|(k, _)| k.ends_with("/state"))
                .filter_map(|(_, n)| n.as_u64())
                .sum()
        });
    }
    let on_mpc = ctl_r["per_vehicle"].as_array().map_or(0, |l| {
        l.iter().filter(|v| v["first_mpc_step"].is_u64()).count() as u64
    });
    let (whole, worst, late_by_second) = host_figures(
        samples.as_deref(),
        u("started_unix_ms"),
        opts.duration_s.ceil() as u64,
        serde_json::from_value(r["late_by_second"].clone()).context("the twin's late_by_second")?,
    );
    Ok(FleetFigures {
        setup: format!(
            "fleet, {}, {:?} preset: one twin, one controller, one identifier process, clients of a router on tcp/127.0.0.1{}",
            clock_name(opts.clock),
            opts.preset,
            if opts.handover { "; twin and controller with --handover" } else { "" }
        )
        .to_lowercase(),
        vehicles: opts.vehicles,
        handover: opts.handover,
        group_spacing_us: (opts.clock == Clock::Realtime).then_some(opts.group_spacing_us),
        processes: 3,
        steps: u("steps"),
        total_steps: u("total_steps"),
        wall_s: f("wall_s"),
        steps_per_s: f("total_steps") / f("wall_s"),
        late_commands: u("late_commands"),
        late_arrived: u("late_arrived"),
        stale_commands: u("stale_commands"),
        failsafe_steps: u("failsafe_steps"),
        failsafe_after_model: u("failsafe_after_model"),
        conflicts: u("conflicts"),
        clamped: u("clamped"),
        latency_us_p50: f("latency_us_p50"),
        latency_us_p90: f("latency_us_p90"),
        latency_us_p99: f("latency_us_p99"),
        latency_us_p999: f("latency_us_p999"),
        latency_us_max: f("latency_us_max"),
        tick_lag_us_p99: f("tick_lag_us_p99"),
        tick_lag_us_max: f("tick_lag_us_max"),
        host_steal_ms: whole.and_then(|h| h.steal_ms),
        host_steal_ms_max_s: worst,
        host_probe_lag_us_max: whole.map(|h| h.probe_lag_us_max),
        late_by_second,
        models: ident_r["models"].as_u64().unwrap_or(0),
        vehicles_on_mpc: on_mpc,
        cpu_s_services: services,
        cpu_s,
        published_states: recorded
            .as_ref()
            .map(|_| u("total_steps") + opts.vehicles as u64),
        recorded_states,
        recorded_messages,
        recorder_cpu_vs_services: recorder_cpu,
        services_cpu_vs_unrecorded: None,
    })
}

/// The same fleet the old way: a twin, a controller and an identifier
/// process per vehicle, all clients of one router.
pub fn fleet_baseline(opts: &FleetBench) -> Result<FleetFigures> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let steps = steps_of(opts);
    let mut router = router(&ep)?;
    std::thread::sleep(Duration::from_millis(300));
    let common = fleet_args(opts, &ep);
    let mut twins = Vec::new();
    let mut others = Vec::new();
    for i in 1..=opts.vehicles {
        let v = format!("auv{i}");
        let with = |head: &[&str]| -> Vec<String> {
            head.iter()
                .map(|s| s.to_string())
                .chain(common.iter().cloned())
                .collect()
        };
        twins.push(spawn_proc(
            "twin",
            &with(&[
                "twin",
                "--vehicle",
                &v,
                "--clock",
                clock_name(opts.clock),
                "--steps",
                &steps.to_string(),
                "--json",
            ]),
        )?);
        others.push(spawn_proc(
            "identifier",
            &with(&["identifier", "--vehicle", &v, "--json"]),
        )?);
        others.push(spawn_proc(
            "controller",
            &with(&["controller", "--vehicle", &v, "--json"]),
        )?);
    }
    let reports: Vec<Result<serde_json::Value>> = twins.into_iter().map(json_report).collect();
    let mut cpu_s = std::collections::BTreeMap::new();
    for p in &others {
        *cpu_s.entry(p.role.to_string()).or_insert(0.0) += cpu_seconds(p.child.id());
    }
    cpu_s.insert("router".into(), cpu_seconds(router.child.id()));
    let mut models = 0;
    let mut on_mpc = 0;
    for mut p in others {
        interrupt(&mut p);
        let role = p.role;
        if let Ok(r) = json_report(p) {
            match role {
                "identifier" => models += r["models"].as_u64().unwrap_or(0),
                _ => on_mpc += r["per_vehicle"][0]["first_mpc_step"].is_u64() as u64,
            }
        }
    }
    interrupt(&mut router);
    let _ = router.child.wait();
    let mut fig = FleetFigures {
        setup: format!(
            "baseline, {}: three processes per vehicle, clients of a router on tcp/127.0.0.1",
            clock_name(opts.clock)
        ),
        vehicles: opts.vehicles,
        handover: false,
        group_spacing_us: None,
        processes: 3 * opts.vehicles,
        steps: 0,
        total_steps: 0,
        wall_s: 0.0,
        steps_per_s: 0.0,
        late_commands: 0,
        late_arrived: 0,
        stale_commands: 0,
        failsafe_steps: 0,
        failsafe_after_model: 0,
        conflicts: 0,
        clamped: 0,
        latency_us_p50: 0.0,
        latency_us_p90: 0.0,
        latency_us_p99: 0.0,
        latency_us_p999: 0.0,
        latency_us_max: 0.0,
        tick_lag_us_p99: 0.0,
        tick_lag_us_max: 0.0,
        host_steal_ms: None,
        host_steal_ms_max_s: None,
        host_probe_lag_us_max: None,
        late_by_second: Vec::new(),
        models,
        vehicles_on_mpc: on_mpc,
        cpu_s_services: 0.0,
        cpu_s,
        published_states: None,
        recorded_states: None,
        recorded_messages: None,
        recorder_cpu_vs_services: None,
        services_cpu_vs_unrecorded: None,
    };
    let mut cpu_twins = 0.0;
    for r in reports {
        let r = r?;
        let f = |k: &str| r[k].as_f64().unwrap_or(f64::NAN);
        let u = |k: &str| r[k].as_u64().unwrap_or(0);
        fig.steps = fig.steps.max(u("steps"));
        fig.total_steps += u("total_steps");
        fig.wall_s = fig.wall_s.max(f("wall_s"));
        fig.late_commands += u("late_commands");
        fig.late_arrived += u("late_arrived");
        fig.stale_commands += u("stale_commands");
        fig.failsafe_steps += u("failsafe_steps");
        fig.failsafe_after_model += u("failsafe_after_model");
        fig.conflicts += u("conflicts");
        fig.clamped += u("clamped");
        // Per-twin percentiles: the worst twin's (no merged histogram across processes).
        fig.latency_us_p50 = fig.latency_us_p50.max(f("latency_us_p50"));
        fig.latency_us_p90 = fig.latency_us_p90.max(f("latency_us_p90"));
        fig.latency_us_p99 = fig.latency_us_p99.max(f("latency_us_p99"));
        fig.latency_us_p999 = fig.latency_us_p999.max(f("latency_us_p999"));
        fig.latency_us_max = fig.latency_us_max.max(f("latency_us_max"));
        fig.tick_lag_us_p99 = fig.tick_lag_us_p99.max(f("tick_lag_us_p99"));
        fig.tick_lag_us_max = fig.tick_lag_us_max.max(f("tick_lag_us_max"));
        cpu_twins += f("cpu_s");
    }
    fig.cpu_s.insert("twin".into(), cpu_twins);
    fig.cpu_s_services = cpu_twins
        + fig.cpu_s.get("controller").copied().unwrap_or(0.0)
        + fig.cpu_s.get("identifier").copied().unwrap_or(0.0);
    fig.steps_per_s = fig.total_steps as f64 / fig.wall_s;
    fig.setup
        .push_str(" (latency: the worst twin's percentiles)");
    Ok(fig)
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

impl std::fmt::Display for VisualizerCost {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "demo {} steps, median of {} interleaved runs: {:.0} steps/s without the visualizer, {:.0} with (ratio {:.3})",
            self.steps, self.runs, self.steps_per_s_without, self.steps_per_s_with, self.ratio
        )
    }
}

impl std::fmt::Display for MpcBench {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for h in &self.horizons {
            let osqp = match (h.osqp_qp_us_p50, h.osqp_qp_us_p99) {
                (Some(a), Some(b)) => format!("; osqp p50 {a:.1} us, p99 {b:.1} us"),
                _ => String::new(),
            };
            writeln!(
                f,
                "Nh = {:<4} {} constrained of {} steps ({} active set, {} clarabel, {} certificate failures): p50 {:.1} us, p99 {:.1} us (cold start {:.1}, {:.1}); clarabel same QPs p50 {:.1} us, p99 {:.1} us{osqp}; vs the reference max |first move diff| {:.1e} (clarabel's own {:.1e}), cost rel diff {:.1e}, {} without reference; set-up {:.2} ms",
                h.nh, h.qp_steps, h.steps, h.active_set_steps, h.clarabel_steps, h.certificate_failures, h.qp_us_p50, h.qp_us_p99, h.cold_qp_us_p50, h.cold_qp_us_p99, h.clarabel_qp_us_p50, h.clarabel_qp_us_p99, h.max_abs_diff_first_move, h.clarabel_max_abs_diff_first_move, h.max_rel_diff_objective, h.reference_failures, h.setup_ms
            )?;
        }
        let m = &self.modes;
        for (name, r) in [
            ("shortcut + active set", &m.with_shortcut),
            ("shortcut + clarabel", &m.shortcut_and_clarabel),
            ("always clarabel", &m.always_clarabel),
        ] {
            writeln!(
                f,
                "{name:<22} {} steps: per step p50 {:.1} us, p99 {:.1} us; constrained steps ({}: {} active set, {} clarabel, {} certificate failures) p50 {:.1} us, p99 {:.1} us; rmse_settled {:.5}, qp_clamped {}, fallbacks {}",
                r.steps, r.solve_us_p50, r.solve_us_p99, r.qp_steps, r.active_set_steps, r.clarabel_steps, r.certificate_failures, r.qp_solve_us_p50, r.qp_solve_us_p99, r.rmse_settled, r.qp_clamped, r.fallbacks
            )?;
        }
        Ok(())
    }
}

/// Figures of `bench bag`: `fit --mcap` on a synthetic bag.
#[derive(Debug, Clone, Serialize)]
pub struct BagFigures {
    pub hours: f64,
    pub messages: u64,
    pub bytes: u64,
    /// Reading and decoding the two topics (CDR, field paths, stamps).
    pub read_ms: f64,
    /// Resampling onto the grid and splitting into episodes.
    pub resample_ms: f64,
    /// The whole of `fit --mcap`: read, resample, fit, validate on the
    /// held-out episodes and on the built-in tests.
    pub fit_total_ms: f64,
    pub samples: u64,
    pub holdout_rel_rmse: Option<f64>,
}

impl std::fmt::Display for BagFigures {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "bag: {:.1} h of lrauv at 10 Hz, {} messages, {:.1} MB (zstd)",
            self.hours,
            self.messages,
            self.bytes as f64 / 1e6
        )?;
        writeln!(
            f,
            "  read {:.0} ms, resample {:.0} ms; fit --mcap in all {:.0} ms ({} samples, held-out rel. RMSE {})",
            self.read_ms,
            self.resample_ms,
            self.fit_total_ms,
            self.samples,
            self.holdout_rel_rmse
                .map_or("-".to_string(), |e| format!("{e:.4}"))
        )
    }
}

/// Writes `hours` of the lrauv plant (random inputs, runs of 10 s, 0.4 s
/// apart so that each is its own episode) as a ROS 2 bag and times
/// `fit --mcap` on it.
pub fn bag(hours: f64) -> Result<BagFigures> {
    use auvtwin_bag::{read_series, resample, TimeSource, TopicField};
    if !(hours.is_finite() && hours > 0.0 && hours <= 100.0) {
        bail!("bench bag --hours must be in (0, 100], got {hours}");
    }
    let plant = PlantConfig::preset(Preset::Lrauv);
    let runs = ((hours * 360.0).round() as usize).max(1);
    let mut episodes = Vec::with_capacity(runs);
    auvtwin_twin::random_episodes(
        &plant,
        &auvtwin_twin::RandomDesign {
            trajectories: runs,
            steps: 100,
            s_amp: 10.0,
            v0_amp: 0.5,
            seed: 5,
        },
        |mut e| {
            let t0 = episodes.len() as f64 * 10.4;
            e.t.iter_mut().for_each(|t| *t += t0);
            episodes.push(e);
        },
    );
    let path = std::env::temp_dir().join(format!("auvtwin-bench-bag-{}.mcap", std::process::id()));
    let messages = auvtwin_bag::synthetic::write_bag(&path, &episodes, 1_700_000_000.0)?;
    let bytes = std::fs::metadata(&path)?.len();
    let speed: TopicField = "/odom:twist.twist.linear.x".parse()?;
    let input: TopicField = "/cmd:data".parse()?;
    let t0 = std::time::Instant::now();
    let series = read_series(&path, &[speed.clone(), input.clone()], TimeSource::Header)?;
    let read_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t0 = std::time::Instant::now();
    let r = resample(&series[0], &series[1], plant.dt, 1.0, "bench");
    let resample_ms = t0.elapsed().as_secs_f64() * 1e3;
    std::hint::black_box(&r);
    let mut opts = FitOptions::paper(plant);
    opts.mcap = Some(identify::McapSource {
        path: path.clone(),
        speed,
        input,
        dt: None,
        input_scale: 1.0,
        time: TimeSource::Header,
    });
    let t0 = std::time::Instant::now();
    let fitted = identify::fit(&opts);
    let fit_total_ms = t0.elapsed().as_secs_f64() * 1e3;
    let _ = std::fs::remove_file(&path);
    let fitted = fitted?;
    Ok(BagFigures {
        hours,
        messages,
        bytes,
        read_ms,
        resample_ms,
        fit_total_ms,
        samples: fitted.report.samples,
        holdout_rel_rmse: fitted.report.holdout_rel_rmse,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_late_second_is_the_twins_figures_and_the_hosts_side_by_side() {
        let twin = auvtwin_twin::LateSecond {
            t_s: 3,
            late: 7,
            tick_lag_us_max: Some(120.0),
        };
        let samples = [0u64, 2_500, 3_200, 3_990].map(|ms| host::Sample {
            unix_ms: 1_000_000 + ms,
            steal_ms: Some(ms as f64 / 100.0),
            wake_lag_us: ms as f64,
        });
        let (whole, worst, late) = host_figures(Some(&samples), 1_000_000, 4, vec![twin.clone()]);
        assert_eq!(late[0].twin, twin);
        // Second 3: steal from the last sample before it (2 500 ms) to its last.
        let json = serde_json::to_value(&late[0]).unwrap();
        assert_eq!(json["t_s"], 3);
        assert_eq!(json["late"], 7);
        assert_eq!(json["tick_lag_us_max"], 120.0);
        assert_eq!(json["steal_ms"].as_f64(), Some(39.9 - 25.0));
        assert_eq!(json["probe_lag_us_max"], 3_990.0);
        assert_eq!(whole.and_then(|h| h.steal_ms), Some(39.9));
        // The worst second is second 2: 0 → 25 ms.
        assert_eq!(worst, Some(25.0));
        // Lockstep: the twin's figures alone.
        let (whole, worst, late) = host_figures(None, 0, 4, vec![twin]);
        assert_eq!((whole, worst, late[0].host), (None, None, None));
        assert!(serde_json::to_value(&late[0])
            .unwrap()
            .get("steal_ms")
            .is_none());
    }
}
