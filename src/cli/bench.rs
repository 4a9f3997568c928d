//! `auvtwin bench`: figures that need a running loop or many MPC steps.

use anyhow::Result;
use auvtwin_bench as bench;
use auvtwin_twin::Preset;
use clap::Subcommand;

use super::args::{group_spacing_parser, preset_parser, ClockArgs, DEFAULT_GROUP_SPACING_US};

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// The control loop over Zenoh: steps/s and state-to-command latency.
    Loop {
        /// Simulated seconds per configuration.
        #[arg(long, default_value_t = 60.0)]
        duration: f64,
        #[command(flatten)]
        clock: ClockArgs,
        /// Only in one process (skip the three-process run).
        #[arg(long)]
        in_process_only: bool,
        #[arg(long)]
        json: bool,
    },
    /// Demo steps/s with and without the visualizer, interleaved runs.
    Visualizer {
        #[arg(long, default_value_t = 9)]
        runs: usize,
        /// Simulated seconds per run.
        #[arg(long, default_value_t = 60.0)]
        duration: f64,
        #[arg(long)]
        json: bool,
    },
    /// A fleet: an auvtwin router on loopback, and twin, controller and
    /// identifier as three client processes hosting every vehicle.
    Fleet {
        /// Vehicles in the fleet (auv1 … auvN).
        #[arg(long, default_value_t = 100)]
        vehicles: usize,
        /// Plant preset: paper (100 Hz) or lrauv (10 Hz).
        #[arg(long, default_value = "paper", value_parser = preset_parser())]
        preset: Preset,
        #[command(flatten)]
        clock: ClockArgs,
        /// Simulated seconds per vehicle (realtime: also wall seconds).
        #[arg(long, default_value_t = 60.0)]
        duration: f64,
        /// Each vehicle's drag, thrust and mass scaled by factors in [1 − F, 1 + F].
        #[arg(long, default_value_t = 0.0)]
        spread: f64,
        /// Also run the same fleet as three processes per vehicle (the old
        /// deployment), for comparison; with --partitions, the single trio
        /// of the whole fleet, after the partitions, in the same run.
        #[arg(long)]
        baseline: bool,
        /// Split the fleet into this many partitions (vehicles a1…, b1…,
        /// …), each a twin, a controller and an identifier process, all
        /// run at once: each partition's figures and where each router's
        /// puts went, per session.
        #[arg(long, value_name = "P", default_value_t = 1, conflicts_with_all = ["record", "drift_cost"])]
        partitions: usize,
        /// With --partitions: every partition on one router (`one`), a
        /// router per partition in a mesh on loopback (`mesh`), or each
        /// partition and its router a network-namespace host of one LAN,
        /// the routers meshed (`hosts`: needs root and `ip netns`; the
        /// hosts' CPU, services and router, per host).
        #[arg(long, value_enum, default_value = "one")]
        routers: RoutersArg,
        /// Run the fleet twice, without and then with `auvtwin record` (a
        /// fourth client): states on disk against states published, the
        /// recorder's CPU, and the services' CPU against the first run.
        #[arg(long)]
        record: bool,
        /// Realtime: run the twin and the controller without `--handover`
        /// (by default they run with it; lockstep never does).
        #[arg(long)]
        no_handover: bool,
        /// Run the fleet twice at once, on two routers, the identifier of
        /// one with its change detector and health fit and of the other
        /// without, three times: its CPU with them against its CPU without
        /// (both runs see the same host at the same time, so its noise
        /// cancels in their ratio).
        #[arg(long, conflicts_with = "record")]
        drift_cost: bool,
        /// Realtime: the twin's phase-group spacing in µs (`twin
        /// --group-spacing-us`).
        #[arg(long, value_name = "US", default_value_t = DEFAULT_GROUP_SPACING_US, value_parser = group_spacing_parser())]
        group_spacing_us: u64,
        #[arg(long)]
        json: bool,
    },
    /// ROS 2 vehicles at 10 Hz (stand-ins in this process speaking
    /// rmw_zenoh's wire) through one `auvtwin ros2` bridge, with a
    /// controller and an identifier: odometry → command as the vehicles see
    /// it, lost commands, the bridge's CPU.
    Ros2 {
        #[arg(long, default_value_t = 100)]
        vehicles: usize,
        /// Seconds measured (after --warmup).
        #[arg(long, default_value_t = 30.0)]
        duration: f64,
        /// Seconds before the measurement.
        #[arg(long, default_value_t = 5.0)]
        warmup: f64,
        /// The instants of the period the vehicles publish at: 1 is one
        /// simulator stepping them all together, --vehicles one simulator
        /// each at its own phase.
        #[arg(long, default_value_t = 10)]
        phases: usize,
        /// Run the bridge and the controller without `--handover`.
        #[arg(long)]
        no_handover: bool,
        /// Every session a peer connected directly to the others (found
        /// through the router: rmw_zenoh's default deployment), not a
        /// client of the router.
        #[arg(long)]
        peers: bool,
        /// Zenoh's rx threads in every process of the bench (its
        /// ZENOH_RUNTIME; 0: Zenoh's default of 2). One thread wakes no
        /// other for each message.
        #[arg(long, value_name = "N", default_value_t = 1)]
        rx_threads: usize,
        #[arg(long)]
        json: bool,
    },
    /// `fit --mcap` on a synthetic ROS 2 bag of the lrauv plant at 10 Hz
    /// (nav_msgs/Odometry and std_msgs/Float64), and its parts.
    Bag {
        /// Hours of data in the bag.
        #[arg(long, default_value_t = 1.0)]
        hours: f64,
        #[arg(long)]
        json: bool,
    },
    /// A controller process flooded for this long with oversize states and
    /// 1 MiB junk models on its vehicle's keys and with other vehicles'
    /// states and models, while its loop runs at 100 Hz: its resident
    /// memory once warm and at the end, and what it refused.
    Flood {
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        #[arg(long)]
        json: bool,
    },
    /// What change detection and the health fit cost the identifier's
    /// core: the drift demo's stream through a core without and with them,
    /// A-B-B-A, in this process.
    Drift {
        /// Rounds of four runs.
        #[arg(long, default_value_t = 5)]
        rounds: usize,
        #[arg(long)]
        json: bool,
    },
    /// Per-step MPC time in the paper's closed loop (p50, p99).
    Mpc {
        /// Repeats of the 8 s paper run.
        #[arg(long, default_value_t = 25)]
        repeats: u32,
        /// Horizons Nh to measure (comma-separated).
        #[arg(long, value_delimiter = ',', default_value = "10,50,100")]
        horizons: Vec<usize>,
        #[arg(long)]
        json: bool,
    },
}

/// `bench fleet --routers`.
#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum RoutersArg {
    One,
    Mesh,
    Hosts,
}

/// A list of figures as one JSON array, or each as its `Display`.
fn render_all<F: serde::Serialize + std::fmt::Display>(
    figures: &[F],
    json: bool,
) -> Result<String> {
    Ok(match json {
        true => format!("{}\n", serde_json::to_string(figures)?),
        false => figures.iter().map(|f| f.to_string()).collect(),
    })
}

pub fn run(b: BenchCommand) -> Result<()> {
    let what = match &b {
        BenchCommand::Loop { .. } => "bench loop",
        BenchCommand::Visualizer { .. } => "bench visualizer",
        BenchCommand::Fleet { .. } => "bench fleet",
        BenchCommand::Mpc { .. } => "bench mpc",
        BenchCommand::Bag { .. } => "bench bag",
        BenchCommand::Flood { .. } => "bench flood",
        BenchCommand::Drift { .. } => "bench drift",
        BenchCommand::Ros2 { .. } => "bench ros2",
    };
    let spinner = crate::progress::spinner(true, what);
    let text = figures(b);
    spinner.finish_and_clear();
    print!("{}", text?);
    Ok(())
}

/// Runs the bench; its figures as the text to print.
fn figures(b: BenchCommand) -> Result<String> {
    match b {
        BenchCommand::Loop {
            duration,
            clock,
            in_process_only,
            json,
        } => {
            let clock = clock.clock();
            let mut figures =
                vec![super::runtime()?.block_on(bench::loop_in_process(duration, clock))?];
            if !in_process_only {
                figures.push(bench::loop_processes(duration, clock)?);
            }
            render_all(&figures, json)
        }
        BenchCommand::Visualizer {
            runs,
            duration,
            json,
        } => {
            let c = bench::visualizer_cost(runs.max(1), duration)?;
            super::render(&c, json)
        }
        BenchCommand::Fleet {
            vehicles,
            preset,
            clock,
            duration,
            spread,
            baseline,
            partitions,
            routers,
            record,
            no_handover,
            drift_cost,
            group_spacing_us,
            json,
        } => {
            let clock = clock.clock();
            let opts = bench::FleetBench {
                vehicles,
                preset,
                clock,
                duration_s: duration,
                spread,
                record,
                handover: clock == auvtwin_twin::Clock::Realtime && !no_handover,
                group_spacing_us,
                drift: true,
            };
            if partitions > 1 || !matches!(routers, RoutersArg::One) {
                let b = bench::PartitionBench {
                    fleet: opts,
                    partitions,
                    routers: match routers {
                        RoutersArg::One => bench::Routers::One,
                        RoutersArg::Mesh => bench::Routers::Mesh,
                        RoutersArg::Hosts => bench::Routers::Hosts,
                    },
                };
                return super::render(&bench::partitions(&b, baseline)?, json);
            }
            let mut figures = Vec::new();
            if drift_cost {
                // Paired runs at once: what slows one slows the other.
                let plain = bench::FleetBench {
                    drift: false,
                    ..opts.clone()
                };
                for _ in 0..3 {
                    let (without, mut with) = std::thread::scope(|sc| {
                        let a = sc.spawn(|| bench::fleet(&plain));
                        let b = sc.spawn(|| bench::fleet(&opts));
                        let join = |h: std::thread::ScopedJoinHandle<'_, _>| {
                            h.join().unwrap_or_else(|_| {
                                Err(anyhow::anyhow!("bench fleet: a paired run panicked"))
                            })
                        };
                        Ok::<_, anyhow::Error>((join(a)?, join(b)?))
                    })?;
                    let cpu =
                        |f: &bench::FleetFigures| f.cpu_s.get("identifier").copied().unwrap_or(0.0);
                    with.identifier_cpu_vs_no_drift =
                        (cpu(&without) > 0.0).then(|| cpu(&with) / cpu(&without));
                    figures.extend([without, with]);
                }
            } else if record {
                // The same fleet without the recorder first: what it adds
                // to the services, measured in this run.
                let plain = bench::fleet(&bench::FleetBench {
                    record: false,
                    ..opts.clone()
                })?;
                let mut recorded = bench::fleet(&opts)?;
                recorded.services_cpu_vs_unrecorded =
                    Some(recorded.cpu_s_services / plain.cpu_s_services);
                figures.extend([plain, recorded]);
            } else {
                figures.push(bench::fleet(&opts)?);
            }
            if baseline {
                figures.push(bench::fleet_baseline(&opts)?);
            }
            match json {
                true => render_all(&figures, true),
                false => Ok(figures.iter().map(|f| format!("{f}\n")).collect()),
            }
        }
        BenchCommand::Bag { hours, json } => super::render(&bench::bag(hours)?, json),
        BenchCommand::Flood { seconds, json } => super::render(&bench::flood(seconds)?, json),
        BenchCommand::Drift { rounds, json } => {
            use clap::Parser;
            let demo = super::demo::DemoArgs::parse_from(["demo", "--no-rrd"]).options()?;
            super::render(&bench::drift_cost(&demo.mission, rounds)?, json)
        }
        BenchCommand::Ros2 {
            vehicles,
            duration,
            warmup,
            phases,
            no_handover,
            peers,
            rx_threads,
            json,
        } => {
            let opts = bench::Ros2Bench {
                vehicles,
                duration_s: duration,
                warmup_s: warmup,
                phases,
                handover: !no_handover,
                peers,
                rx_threads: (rx_threads > 0).then_some(rx_threads),
            };
            super::render(&bench::ros2(&opts)?, json)
        }
        BenchCommand::Mpc {
            repeats,
            horizons,
            json,
        } => {
            if let Some(bad) = horizons
                .iter()
                .find(|&&n| n == 0 || n > auvtwin_controller::MAX_HORIZON)
            {
                anyhow::bail!(
                    "bench mpc --horizons: {bad} is not a horizon in 1..={}",
                    auvtwin_controller::MAX_HORIZON
                );
            }
            super::render(&bench::mpc_bench(&horizons, repeats)?, json)
        }
    }
}
