//! `auvtwin`: identification, offline closed loop, and the services. This
//! file only dispatches; each command lives in its module under `src/cli/`.

use auvtwin::cli::{
    self, bench, controller, demo, fit, identifier, mission, ros2, router, sim, tools, twin,
    visualizer,
};
use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(
    name = "auvtwin",
    version,
    about = "Koopman MPC digital twin of an AUV speed loop",
    after_help = cli::args::PRECEDENCE
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    /// More log output (-v: debug, -vv: trace). Services log their
    /// lifecycle at info by default, the other commands only warnings;
    /// RUST_LOG (e.g. `RUST_LOG=auvtwin_controller=debug`) overrides both.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    /// Only errors.
    #[arg(short, long, global = true, conflicts_with = "verbose")]
    quiet: bool,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Identify a Koopman model (default: the paper's experiment) and evaluate it.
    Fit(fit::FitArgs),
    /// Close the loop offline: the true plant driven by the MPC.
    Sim(sim::SimArgs),
    /// All services in one process over a loopback Zenoh peer (the default command).
    Demo(demo::DemoArgs),
    /// Run the twin service alone.
    Twin(twin::TwinArgs),
    /// Run the identifier service alone.
    Identifier(identifier::IdentifierArgs),
    /// Run the controller service alone.
    Controller(controller::ControllerArgs),
    /// Run the visualizer service alone (rerun: --spawn-viewer, --connect-viewer, --rrd-out).
    Visualizer(visualizer::VisualizerArgs),
    /// Bridge a vehicle that speaks ROS 2 (rmw_zenoh, or zenoh-bridge-ros2dds)
    /// into the loop: it stands where the twin stands.
    Ros2(ros2::Ros2Args),
    /// A Zenoh router (no zenohd needed): the meeting point of a multi-host
    /// deployment, and where access control is enforced (see configs/zenoh/).
    Router(router::RouterArgs),
    /// Print the samples on a key expression, decoded (like `ros2 topic echo`).
    Echo(tools::EchoArgs),
    /// Print every live service's status per vehicle, and exit.
    Status(tools::StatusArgs),
    /// Give a running vehicle a new reference.
    SetReference(tools::SetReferenceArgs),
    /// Print the puts each router of the system sent and received on each
    /// of its sessions (routers started with `--stats` or `--stats-key`).
    Traffic(tools::TrafficArgs),
    /// Record every sample on the wire to an MCAP file (Foxglove, rerun, replay).
    Record(mission::RecordArgs),
    /// Put a recorded mission's samples back on the wire, paced by their log times.
    Replay(mission::ReplayArgs),
    /// Benchmarks that need a running loop.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

impl Cli {
    /// The log filter when RUST_LOG is not set: the project's crates at the
    /// chosen level, Zenoh's one level quieter.
    fn log_level(&self) -> String {
        let service = matches!(
            self.command,
            Some(
                Command::Twin(_)
                    | Command::Identifier(_)
                    | Command::Controller(_)
                    | Command::Visualizer(_)
                    | Command::Router(_)
                    | Command::Ros2(_)
                    | Command::Record(_)
                    | Command::Replay(_)
            )
        );
        let (ours, others) = match (self.quiet, self.verbose, service) {
            (true, _, _) => ("error", "error"),
            (false, 0, true) => ("info", "warn"),
            (false, 0, false) => ("warn", "warn"),
            (false, 1, _) => ("debug", "info"),
            (false, _, _) => ("trace", "debug"),
        };
        let crates = [
            "auvtwin",
            "auvtwin_domain",
            "auvtwin_wire",
            "auvtwin_node",
            "auvtwin_koopman",
            "auvtwin_twin",
            "auvtwin_identifier",
            "auvtwin_controller",
            "auvtwin_visualizer",
            "auvtwin_services",
            "auvtwin_sim",
            "auvtwin_bag",
            "auvtwin_ros2",
            "auvtwin_bench",
        ];
        let mut filter = others.to_string();
        for c in crates {
            filter.push_str(&format!(",{c}={ours}"));
        }
        filter
    }
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    // Before tracing, the runtime or Zenoh start a thread.
    match &cli.command {
        Some(Command::Twin(a)) => a.handover.apply(),
        Some(Command::Controller(a)) => a.handover.apply(),
        Some(Command::Ros2(a)) => a.handover.apply(),
        // The stand-ins' session, in this process (the services get
        // theirs from the bench).
        Some(Command::Bench(bench::BenchCommand::Ros2 { rx_threads, .. }))
            if *rx_threads > 0 && std::env::var_os("ZENOH_RUNTIME").is_none() =>
        {
            std::env::set_var(
                "ZENOH_RUNTIME",
                auvtwin_bench::ros2::zenoh_runtime(*rx_threads, false),
            );
        }
        _ => {}
    }
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(cli.log_level())),
        )
        .with_writer(std::io::stderr)
        .init();
    let result = match cli.command {
        Some(Command::Fit(a)) => fit::run(a),
        Some(Command::Sim(a)) => sim::run(a),
        Some(Command::Demo(a)) => cli::block_on(demo::run(a)),
        None => cli::block_on(demo::run(demo::DemoArgs::parse_from(["auvtwin-demo"]))),
        Some(Command::Twin(a)) => cli::block_on(twin::run(a)),
        Some(Command::Identifier(a)) => cli::block_on(identifier::run(a)),
        Some(Command::Controller(a)) => cli::block_on(controller::run(a)),
        Some(Command::Visualizer(a)) => cli::block_on(visualizer::run(a)),
        Some(Command::Router(a)) => cli::block_on(router::run(a)),
        Some(Command::Ros2(a)) => cli::block_on(ros2::run(a)),
        Some(Command::Echo(a)) => {
            cli::block_on(async { tools::run_echo(a, auvtwin_node::shutdown::signal()).await })
        }
        Some(Command::Status(a)) => cli::block_on(tools::run_status(a)),
        Some(Command::SetReference(a)) => cli::block_on(tools::run_set_reference(a)),
        Some(Command::Traffic(a)) => cli::block_on(tools::run_traffic(a)),
        Some(Command::Record(a)) => cli::block_on(mission::record(a)),
        Some(Command::Replay(a)) => cli::block_on(mission::replay(a)),
        Some(Command::Bench(b)) => bench::run(b),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) if e.is::<cli::Interrupted>() => {
            eprintln!("interrupted");
            std::process::ExitCode::from(130)
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
