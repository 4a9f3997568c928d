//! `auvtwin`: identification, offline closed loop, and the services.

use std::path::PathBuf;

use anyhow::{Context, Result};
use auvtwin::closed_loop;
use auvtwin::demo::{self as demo_mod, DemoOptions};
use auvtwin::identify::{self, FitOptions};
use auvtwin_controller::{MpcSettings, Reference};
use auvtwin_identifier::{IdentConfig, IdentifierService};
use auvtwin_koopman::{InputMap, KoopmanModel};
use auvtwin_protocol::{VehicleArgs, Vehicles, ZenohArgs};
use auvtwin_twin::{Clock, TwinService};
use auvtwin_twin::{PlantConfig, Preset};
use auvtwin_visualizer::{Sinks, VisualizerService};
use clap::{Args, Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(
    name = "auvtwin",
    version,
    about = "Koopman MPC digital twin of an AUV speed loop"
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
            "auvtwin_protocol",
            "auvtwin_koopman",
            "auvtwin_twin",
            "auvtwin_identifier",
            "auvtwin_controller",
            "auvtwin_visualizer",
        ];
        let mut filter = others.to_string();
        for c in crates {
            filter.push_str(&format!(",{c}={ours}"));
        }
        filter
    }
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Identify a Koopman model (default: the paper's experiment) and evaluate it.
    Fit(FitArgs),
    /// Close the loop offline: the true plant driven by the MPC.
    Sim(SimArgs),
    /// All services in one process over a loopback Zenoh peer (the default command).
    Demo(DemoArgs),
    /// Run the twin service alone.
    Twin(TwinArgs),
    /// Run the identifier service alone.
    Identifier(IdentifierArgs),
    /// Run the controller service alone.
    Controller(ControllerArgs),
    /// Run the visualizer service alone (rerun: --spawn, --connect-viewer, --save).
    Visualizer(VisualizerArgs),
    /// A Zenoh router (no zenohd needed): the meeting point of a multi-host
    /// deployment, and where access control is enforced (see configs/zenoh/).
    Router(RouterArgs),
    /// Print the samples on a key expression, decoded (like `ros2 topic echo`).
    Echo(auvtwin::wire_tools::EchoArgs),
    /// Print every live service's status per vehicle, and exit.
    Status(auvtwin::wire_tools::StatusArgs),
    /// Give a running vehicle a new reference.
    SetReference(auvtwin::wire_tools::SetReferenceArgs),
    /// Benchmarks that need a running loop.
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Subcommand, Debug)]
enum BenchCommand {
    /// The control loop over Zenoh: steps/s and state-to-command latency.
    Loop {
        /// Simulated seconds per configuration.
        #[arg(long, default_value_t = 60.0)]
        duration: f64,
        /// Pace at 100 Hz instead of lockstep.
        #[arg(long)]
        realtime: bool,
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
        /// Plant preset (paper: 100 Hz; lrauv: 10 Hz).
        #[arg(long, default_value = "paper")]
        preset: Preset,
        /// Pace at Ts instead of lockstep.
        #[arg(long)]
        realtime: bool,
        /// Simulated seconds per vehicle (realtime: also wall seconds).
        #[arg(long, default_value_t = 60.0)]
        duration: f64,
        /// Each vehicle's drag, thrust and mass scaled by factors in [1 − F, 1 + F].
        #[arg(long, default_value_t = 0.0)]
        spread: f64,
        /// Also run the same fleet as three processes per vehicle (the old
        /// deployment), for comparison.
        #[arg(long)]
        baseline: bool,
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

#[derive(Parser, Debug)]
struct DemoArgs {
    /// Scenario: a shipped one (drift, payload, lrauv-wear), a TOML file, or
    /// none (the plant of --preset/--plant, no events, the paper's reference).
    #[arg(long, default_value = "drift")]
    scenario: String,
    #[command(flatten)]
    plant: PlantArgs,
    /// Simulated duration (s; default: the scenario's, 60 without one).
    #[arg(long)]
    duration: Option<f64>,
    /// Pace the twin with the wall clock (default: lockstep, as fast as the loop goes).
    #[arg(long)]
    realtime: bool,
    /// Lockstep: do not wait for the identifier's and controller's workers
    /// before each step (faster; the step at which a model reaches the
    /// controller then depends on how the host schedules them).
    #[arg(long)]
    no_settle: bool,
    /// Vehicles in the fleet (auv1 … auvN), each with its own plant,
    /// controller and identifier core; the scenario applies to all.
    #[arg(long, default_value_t = 1)]
    vehicles: usize,
    /// Each vehicle's drag, thrust and mass scaled by factors drawn from the
    /// seed and its id, uniform in [1 − F, 1 + F].
    #[arg(long, default_value_t = 0.0)]
    spread: f64,
    /// Seed of the plant and of the excitation (overrides the scenario's).
    #[arg(long)]
    seed: Option<u64>,
    /// Model input map for the identifier.
    #[arg(long, default_value = "identity")]
    input_map: InputMap,
    /// Let the MPC see the reference schedule over its horizon.
    #[arg(long)]
    preview: bool,
    /// Run the scenario a second time, same seed, with the identifier frozen
    /// after its first model, and report both.
    #[arg(long)]
    compare: bool,
    /// Save the rerun recording here.
    #[arg(long, default_value = "auvtwin-demo.rrd")]
    save: PathBuf,
    /// Do not save a recording.
    #[arg(long)]
    no_save: bool,
    /// Start a rerun viewer and watch live (`pip install rerun-sdk==0.36.3`).
    #[arg(long)]
    spawn_viewer: bool,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct VisualizerArgs {
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// The vehicles logged (default: '*', every vehicle on the wire).
    #[command(flatten)]
    vehicles: VehicleArgs,
    /// The vehicle whose detail the layout shows (default: the first).
    #[arg(long, value_name = "ID")]
    focus: Option<String>,
    /// Start a rerun viewer.
    #[arg(long)]
    spawn: bool,
    /// Stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy.
    #[arg(long, value_name = "URL")]
    connect_viewer: Option<String>,
    /// Save an .rrd recording.
    #[arg(long, value_name = "FILE.rrd")]
    save: Option<PathBuf>,
}

#[derive(Args, Debug)]
struct RouterArgs {
    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[derive(Args, Debug)]
struct TwinArgs {
    #[command(flatten)]
    zenoh: ZenohArgs,
    #[command(flatten)]
    vehicles: VehicleArgs,
    #[command(flatten)]
    plant: PlantArgs,
    /// Each vehicle's drag, thrust and mass scaled by factors drawn from the
    /// seed and its id, uniform in [1 − F, 1 + F].
    #[arg(long, default_value_t = 0.0)]
    spread: f64,
    /// Take the plant (and its events) from a scenario (name or file).
    #[arg(long)]
    scenario: Option<String>,
    /// Clock: lockstep (advance on each command) or realtime (timer at Ts).
    #[arg(long, value_enum, default_value = "lockstep")]
    clock: Clock,
    /// Steps to run (default: until Ctrl-C).
    #[arg(long)]
    steps: Option<u64>,
    /// Number the steps from K (t = K·Ts): a twin restarted mid-mission
    /// continues the clock; --steps are run from there.
    #[arg(long, value_name = "K", default_value_t = 0, value_parser = clap::value_parser!(u64).range(..=auvtwin_protocol::MAX_WIRE_INT))]
    first_step: u64,
    /// Command timeout before the failsafe ramps s to 0, in ms.
    #[arg(long, default_value_t = 500)]
    timeout_ms: u64,
    /// Realtime clock only: simulated seconds per wall second (10: 1 kHz ticks).
    #[arg(long, default_value_t = 1.0)]
    speedup: f64,
    /// Seconds to wait for the controller before the first step.
    #[arg(long, default_value_t = 10.0)]
    wait_for_controller: f64,
    /// Append the per-step log to this CSV as the run goes, flushed every
    /// second (episode,vehicle,k,t,v,v_true,s,failsafe; `fit --csv` takes it).
    #[arg(long)]
    log_out: Option<PathBuf>,
    /// Print the run's report as JSON on exit.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct IdentifierArgs {
    #[command(flatten)]
    zenoh: ZenohArgs,
    #[command(flatten)]
    vehicles: VehicleArgs,
    /// Publish for no vehicle while another identifier's token for it is
    /// alive; take it over when that token disappears.
    #[arg(long)]
    standby: bool,
    /// Model input map.
    #[arg(long, default_value = "identity")]
    input_map: InputMap,
    /// Gaussian RBFs K.
    #[arg(long, default_value_t = 4)]
    rbf: usize,
    /// Samples before the first fit.
    #[arg(long, default_value_t = 1000)]
    first_fit: u64,
    /// New samples between refits.
    #[arg(long, default_value_t = 500)]
    refit_every: u64,
    /// Exponential forgetting per sample, in (0, 1].
    #[arg(long, default_value_t = 1.0)]
    forgetting: f64,
    /// Sliding window in samples (default: all data, or forgetting).
    #[arg(long)]
    window: Option<u64>,
    /// Take the identification policy from a scenario (name or file).
    #[arg(long)]
    scenario: Option<String>,
    /// Publish the first model only.
    #[arg(long)]
    freeze_after_first: bool,
    /// Keep every published model in DIR/{vehicle}/ (one JSON file each) and start from the newest.
    #[arg(long, value_name = "DIR")]
    history: Option<PathBuf>,
    /// Print the run's report as JSON on exit.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct ControllerArgs {
    #[command(flatten)]
    zenoh: ZenohArgs,
    #[command(flatten)]
    vehicles: VehicleArgs,
    /// Serve no vehicle while another controller's token for it is alive;
    /// take it over (from the model by query) when that token disappears.
    #[arg(long)]
    standby: bool,
    #[command(flatten)]
    plant: PlantArgs,
    /// Start from this model file instead of asking for the latest (what
    /// `fit --out` writes, an identifier's history file, a model payload or
    /// a bare model).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Reference (file or inline t:v,...; default: the paper's, repeated every 8 s).
    #[arg(long)]
    reference: Option<String>,
    /// Prediction horizon Nh.
    #[arg(long, default_value_t = 10)]
    horizon: usize,
    /// Let the MPC see the reference schedule over its horizon.
    #[arg(long)]
    preview: bool,
    /// Seed of the excitation used before a model exists.
    #[arg(long, default_value_t = 8)]
    seed: u64,
    /// Take the reference, dither and correction gain from a scenario (name or file).
    #[arg(long)]
    scenario: Option<String>,
    /// Uniform dither on MPC commands (units of s), inside the bounds.
    #[arg(long, default_value_t = 0.0)]
    dither: f64,
    /// Offset-free correction gain in [0, 1].
    #[arg(long, default_value_t = 0.5)]
    disturbance_gain: f64,
    /// Print the run's report as JSON on exit.
    #[arg(long)]
    json: bool,
}

/// Plant selection shared by `fit` and `sim`.
#[derive(Args, Debug, Clone)]
struct PlantArgs {
    /// Parameter preset.
    #[arg(long, default_value = "paper")]
    preset: Preset,
    /// Plant TOML file (overrides --preset; see configs/plant-*.toml).
    #[arg(long)]
    plant: Option<PathBuf>,
}

impl PlantArgs {
    fn load(&self) -> Result<PlantConfig> {
        match &self.plant {
            Some(p) => Ok(PlantConfig::from_toml_file(p)?),
            None => Ok(PlantConfig::preset(self.preset)),
        }
    }
}

/// Identification options shared by `fit` and `sim`.
#[derive(Args, Debug, Clone)]
struct IdentArgs {
    /// How s enters the model: identity (the paper) or signed-square (u = |s|s).
    #[arg(long, default_value = "identity")]
    input_map: InputMap,
    /// Number of Gaussian RBFs K (lifted dimension N = 1 + K).
    #[arg(long, default_value_t = 4)]
    rbf: usize,
    /// RBF width σ.
    #[arg(long, default_value_t = 1.0)]
    sigma: f64,
    /// Tikhonov weight α.
    #[arg(long, default_value_t = identify::DEFAULT_ALPHA)]
    alpha: f64,
    /// Seed of the RBF centres and of the data (the test data uses a derived seed).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Random trajectories in the identification data.
    #[arg(long, default_value_t = 1000)]
    trajectories: usize,
    /// Steps per trajectory.
    #[arg(long, default_value_t = 100)]
    steps: usize,
    /// Amplitude of the random s (default: 50 for paper, 10 for lrauv).
    #[arg(long)]
    s_amp: Option<f64>,
    /// Fit a log instead of generated data: CSV with columns episode,t,v,s.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// With --csv: the fraction of episodes (the last ones) held out to
    /// validate the model on that data (`holdout_rel_rmse`).
    #[arg(long, default_value_t = identify::DEFAULT_HOLDOUT)]
    holdout: f64,
}

impl IdentArgs {
    fn options(&self, plant: PlantConfig, progress: bool) -> FitOptions {
        FitOptions {
            plant,
            input_map: self.input_map,
            rbf: self.rbf,
            sigma: self.sigma,
            alpha: self.alpha,
            seed: self.seed,
            trajectories: self.trajectories,
            steps: self.steps,
            s_amp: self.s_amp,
            csv: self.csv.clone(),
            holdout: self.holdout,
            progress,
        }
    }
}

#[derive(Args, Debug)]
struct FitArgs {
    #[command(flatten)]
    plant: PlantArgs,
    #[command(flatten)]
    ident: IdentArgs,
    /// Write the model as JSON.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write the identification data as CSV (the format --csv reads).
    #[arg(long)]
    data_out: Option<PathBuf>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Parser, Debug)]
struct SimArgs {
    #[command(flatten)]
    plant: PlantArgs,
    #[command(flatten)]
    ident: IdentArgs,
    /// Use this model file instead of fitting one (what `fit --out` writes,
    /// an identifier's history file, a model payload or a bare model).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Prediction horizon Nh.
    #[arg(long, default_value_t = 10)]
    horizon: usize,
    /// Stage and terminal weight Q = Q_N.
    #[arg(long, default_value_t = 2000.0)]
    q: f64,
    /// Weight R on Δu².
    #[arg(long, default_value_t = 0.01)]
    r: f64,
    /// Reference: a TOML/JSON file ({points = [[t, v], ...], period}) or inline t:v,t:v
    /// (default: the paper's 0:0.5,2:1.0,4:0.2,6:-0.4).
    #[arg(long)]
    reference: Option<String>,
    /// Offset-free correction gain in [0, 1] (0 turns it off).
    #[arg(long, default_value_t = 0.5)]
    disturbance_gain: f64,
    /// Let the MPC see the reference schedule over its horizon (default: the
    /// paper's constant setpoint, the current one held over the horizon).
    #[arg(long)]
    preview: bool,
    /// Soft bounds on the predicted speed, min:max (m/s).
    #[arg(long)]
    output_bounds: Option<String>,
    /// Simulated duration in seconds (default: 2 s past the last setpoint).
    #[arg(long)]
    duration: Option<f64>,
    /// Write the closed-loop log as CSV.
    #[arg(long)]
    csv_out: Option<PathBuf>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(cli.log_level())),
        )
        .with_writer(std::io::stderr)
        .init();
    let result = match cli.command {
        Some(Command::Fit(a)) => fit(a),
        Some(Command::Sim(a)) => sim(a),
        Some(Command::Demo(a)) => runtime().and_then(|rt| rt.block_on(demo(a))),
        Some(Command::Twin(a)) => runtime().and_then(|rt| rt.block_on(twin(a))),
        Some(Command::Identifier(a)) => runtime().and_then(|rt| rt.block_on(identifier(a))),
        Some(Command::Controller(a)) => runtime().and_then(|rt| rt.block_on(controller(a))),
        Some(Command::Visualizer(a)) => runtime().and_then(|rt| rt.block_on(visualizer(a))),
        Some(Command::Router(a)) => runtime().and_then(|rt| rt.block_on(router(a))),
        Some(Command::Echo(a)) => runtime()
            .and_then(|rt| rt.block_on(async { auvtwin::wire_tools::run_echo(a, ctrl_c()).await })),
        Some(Command::Status(a)) => {
            runtime().and_then(|rt| rt.block_on(auvtwin::wire_tools::run_status(a)))
        }
        Some(Command::SetReference(a)) => {
            runtime().and_then(|rt| rt.block_on(auvtwin::wire_tools::run_set_reference(a)))
        }
        Some(Command::Bench(b)) => bench(b),
        None => runtime().and_then(|rt| rt.block_on(demo(DemoArgs::parse_from(["auvtwin-demo"])))),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) if e.is::<Interrupted>() => {
            eprintln!("interrupted");
            std::process::ExitCode::from(130)
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// A run the user stopped with Ctrl-C before it finished: exit code 130, as
/// a shell reports a command SIGINT ended. (The services treat Ctrl-C as
/// their normal stop and exit 0.)
#[derive(Debug)]
struct Interrupted;

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("interrupted")
    }
}

impl std::error::Error for Interrupted {}

fn fit(a: FitArgs) -> Result<()> {
    let plant = a.plant.load()?;
    let opts = a.ident.options(plant, !a.json);
    let fitted = identify::fit(&opts)?;
    if let Some(p) = &a.out {
        auvtwin_protocol::write_model_file(p, &fitted.model)?;
    }
    if let Some(p) = &a.data_out {
        identify::write_data(p, &fitted.episodes)?;
    }
    let r = &fitted.report;
    if a.json {
        println!("{}", serde_json::to_string(r)?);
    } else {
        println!("data          {}", r.source);
        println!("samples       {} in {} episodes", r.samples, r.episodes);
        println!(
            "model         N = {} (state + {} RBFs), input map {}, alpha {:e}",
            r.lifted_dim,
            r.lifted_dim - 1,
            r.input_map,
            r.alpha
        );
        println!(
            "fit           {:.2} ms (lifting + Gram accumulation + solve)",
            r.fit_ms
        );
        println!("spectral rad. {:.6}", r.spectral_radius);
        if let Some(e) = r.holdout_rel_rmse {
            println!(
                "held out      rel. RMSE {e:.4} (median over 1 s windows of the last {} episodes)",
                r.holdout_episodes
            );
        }
        if r.gaps > 0 {
            println!("gaps          {} (no sample paired across one)", r.gaps);
        }
        println!(
            "square wave   rel. RMSE {:.4} (v0 = 0), {:.4} (v0 = -0.1)",
            r.square_wave_rel_rmse[0], r.square_wave_rel_rmse[1]
        );
        println!(
            "random test   median rel. RMSE {:.4} over 200 fresh trajectories",
            r.random_rel_rmse_median
        );
        if let Some(p) = &a.out {
            println!("model written to {}", p.display());
        }
        if let Some(p) = &a.data_out {
            println!("data written to {}", p.display());
        }
    }
    Ok(())
}

/// `--reference`: a TOML or JSON file, or `t:v,t:v,…`; without one, the
/// plant's default (see [`auvtwin::scenario::default_reference`]).
fn parse_reference(arg: Option<&str>, plant: &PlantConfig) -> Result<Reference> {
    let Some(arg) = arg else {
        return Ok(auvtwin::scenario::default_reference(plant));
    };
    let path = std::path::Path::new(arg);
    if path.exists() {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {arg}"))?;
        let r: Reference = if arg.ends_with(".json") {
            serde_json::from_str(&text).with_context(|| format!("parsing {arg}"))?
        } else {
            toml::from_str(&text).with_context(|| format!("parsing {arg}"))?
        };
        r.validate().with_context(|| arg.to_string())?;
        Ok(r)
    } else {
        Ok(Reference::parse_inline(arg).with_context(|| format!("--reference {arg:?}"))?)
    }
}

/// The time to run a reference through once: a period, or the last
/// setpoint's time plus the last segment's length (2 s without one).
fn once_through(r: &Reference) -> f64 {
    if let Some(p) = r.period {
        return p;
    }
    match r.points.as_slice() {
        [.., (a, _), (b, _)] => b + (b - a),
        [(t, _)] => t + 2.0,
        [] => 2.0,
    }
}

fn parse_bounds(arg: &str) -> Result<(f64, f64)> {
    let (lo, hi) = arg
        .split_once(':')
        .with_context(|| format!("--output-bounds {arg:?}: expected min:max"))?;
    let lo: f64 = lo
        .trim()
        .parse()
        .with_context(|| format!("--output-bounds: min {lo:?}"))?;
    let hi: f64 = hi
        .trim()
        .parse()
        .with_context(|| format!("--output-bounds: max {hi:?}"))?;
    Ok((lo, hi))
}

fn sim(a: SimArgs) -> Result<()> {
    let plant = a.plant.load()?;
    let mut reference = parse_reference(a.reference.as_deref(), &plant)?;
    if a.reference.is_none() {
        // The paper's run: the schedule once, not repeating.
        reference.period = None;
    }
    let model = match &a.model {
        Some(p) => load_model(p)?,
        None => identify::fit(&a.ident.options(plant.clone(), false))?.model,
    };
    let settings = MpcSettings {
        horizon: a.horizon,
        q: a.q,
        q_terminal: a.q,
        r: a.r,
        disturbance_gain: a.disturbance_gain,
        limits: plant.limits,
        output_bounds: a.output_bounds.as_deref().map(parse_bounds).transpose()?,
        ..MpcSettings::default()
    };
    // By default one pass over the reference: its last setpoint held as long
    // as the one before it (a repeating reference: one period).
    let duration = a.duration.unwrap_or_else(|| once_through(&reference));
    if !(duration.is_finite() && duration > 0.0) {
        anyhow::bail!("--duration must be > 0, got {duration}");
    }
    let steps = (duration / plant.dt).round() as u64;
    let (report, rows) = closed_loop::run(
        &plant,
        model,
        settings,
        &reference,
        steps,
        a.preview,
        |_, _| {},
    )?;
    if let Some(p) = &a.csv_out {
        let mut w =
            csv::Writer::from_path(p).with_context(|| format!("creating {}", p.display()))?;
        for r in &rows {
            w.serialize(r)?;
        }
        w.flush()?;
    }
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("steps         {}", report.steps);
        println!(
            "rmse          {:.5} m/s (settled {:.5})",
            report.rmse, report.rmse_settled
        );
        println!(
            "max |s|       {:.3}  max |ds| {:.3}  qp_clamped {}  fallbacks {}",
            report.max_abs_u, report.max_abs_du, report.qp_clamped, report.fallbacks
        );
        println!(
            "solve         p50 {:.1} us, p99 {:.1} us; {} unconstrained, {} QP ({} active set, {} clarabel, {} certificate failures), {} failures",
            report.solve_us_p50,
            report.solve_us_p99,
            report.unconstrained_steps,
            report.qp_steps,
            report.active_set_steps,
            report.clarabel_steps,
            report.certificate_failures,
            report.solver_failures
        );
    }
    Ok(())
}

fn runtime() -> Result<tokio::runtime::Runtime> {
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

/// Resolves on Ctrl-C or SIGTERM. The handlers are installed when this is
/// called (not when first awaited): call it before opening the session, so
/// that a signal during start-up stops the service cleanly too.
fn ctrl_c() -> impl std::future::Future<Output = ()> + 'static {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let handlers = (
            signal(SignalKind::interrupt()),
            signal(SignalKind::terminate()),
        );
        async move {
            match handlers {
                (Ok(mut int), Ok(mut term)) => {
                    tokio::select! {
                        _ = int.recv() => {}
                        _ = term.recv() => {}
                    }
                }
                _ => {
                    let _ = tokio::signal::ctrl_c().await;
                }
            }
        }
    }
    #[cfg(not(unix))]
    {
        async {
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

async fn close(session: zenoh::Session) -> Result<()> {
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the Zenoh session: {e}"))
}

async fn demo(a: DemoArgs) -> Result<()> {
    let mut opts = DemoOptions::paper();
    if a.scenario == "none" {
        let plant = a.plant.load()?;
        opts.reference = auvtwin::scenario::default_reference(&plant);
        if plant.preset == Preset::Lrauv {
            opts.ident.first_fit = 300;
            opts.ident.refit_every = 200;
            opts.ident.holdout = 100;
            opts.ident.val_horizon = 50;
        }
        opts.plant = plant;
    } else {
        let sc = auvtwin::scenario::Scenario::load(&a.scenario)?;
        opts.plant = sc.plant;
        opts.duration_s = sc.duration_s;
        opts.reference = sc.reference;
        opts.ident = sc.ident;
        opts.dither = sc.dither;
        if let Some(g) = sc.disturbance_gain {
            opts.disturbance_gain = g;
        }
        opts.scenario = Some(sc.name);
    }
    if let Some(seed) = a.seed {
        opts.plant.seed = seed;
    }
    if let Some(d) = a.duration {
        if !(d.is_finite() && d > 0.0) {
            anyhow::bail!("--duration must be > 0, got {d}");
        }
        opts.duration_s = d;
    }
    opts.clock = if a.realtime {
        Clock::Realtime
    } else {
        Clock::Lockstep
    };
    opts.input_map = a.input_map;
    opts.preview = a.preview;
    opts.settle = !a.no_settle;
    if a.vehicles == 0 || a.vehicles > auvtwin_protocol::keys::MAX_VEHICLES {
        anyhow::bail!(
            "--vehicles {}: must be 1 to {}",
            a.vehicles,
            auvtwin_protocol::keys::MAX_VEHICLES
        );
    }
    opts.vehicles = demo_mod::fleet_ids(a.vehicles);
    PlantConfig::check_spread(a.spread)?;
    opts.spread = a.spread;
    opts.sinks = Sinks {
        spawn: a.spawn_viewer,
        connect: None,
        save: (!a.no_save).then(|| a.save.clone()),
    };
    let session = demo_mod::loopback_session().await?;
    let run = tokio::select! {
        r = demo_mod::run(&opts, &session) => r?,
        _ = ctrl_c() => { close(session).await?; return Err(Interrupted.into()); }
    };
    let mut run = run;
    if a.compare {
        let mut frozen = opts.clone();
        frozen.freeze_after_first = true;
        frozen.sinks = Sinks::default();
        let f = demo_mod::run(&frozen, &session).await?;
        run.report.compare_with(&f.report);
    }
    close(session).await?;
    let r = &run.report;
    if a.json {
        println!("{}", serde_json::to_string(r)?);
    } else {
        if r.vehicles > 1 {
            println!(
                "fleet         {} vehicles, spread {}; tracking figures below are the worst vehicle's",
                r.vehicles, r.spread
            );
        }
        println!(
            "demo          {} steps ({:.1} s simulated) per vehicle in {:.2} s wall, {:.0} steps/s",
            r.steps,
            r.steps as f64 * opts.plant.dt,
            r.wall_s,
            r.steps_per_s
        );
        println!(
            "models        {} published; MPC from step {}",
            r.model_versions,
            r.first_mpc_step.map_or("-".into(), |k| k.to_string())
        );
        println!("tracking      rmse_settled {:.5} m/s", r.rmse_settled);
        if let (Some(ev), Some(b), Some(af)) =
            (r.event_t, r.rmse_settled_before, r.rmse_settled_after)
        {
            println!(
                "plant change  at {ev} s: settled RMSE {b:.5} before, {af:.5} over the last 20 s; recovered in {}",
                r.recovery_s.map_or("(never)".to_string(), |x| format!("{x:.2} s"))
            );
        }
        if let (Some(fz), Some(ratio)) = (r.rmse_settled_after_frozen, r.after_vs_frozen) {
            println!("frozen model  settled RMSE {fz:.5} over the last 20 s; re-identified / frozen = {ratio:.3}");
        }
        println!(
            "safety        qp_clamped {}, fallbacks {}, commands the twin clamped {}, late commands {}, failsafe steps {}",
            r.qp_clamped, r.fallbacks, r.violations, r.late_commands, r.failsafe_steps
        );
        println!("latency       state -> command p50 {:.0} us, p99 {:.0} us; solve p50 {:.1} us, p99 {:.1} us", r.latency_us_p50, r.latency_us_p99, r.solve_us_p50, r.solve_us_p99);
        if let Some(p) = &r.recording {
            println!("recording     {p} (view it: pip install rerun-sdk==0.36.3, then rerun {p})");
        }
        if r.vehicles > 1 {
            println!(
                "per vehicle   models  first MPC  rmse_settled  before    after     recovery_s"
            );
            for v in &r.per_vehicle {
                let f = |x: Option<f64>| x.map_or("-".to_string(), |x| format!("{x:.5}"));
                println!(
                    "  {:<10}  {:>6}  {:>9}  {:>12.5}  {:<8}  {:<8}  {}",
                    v.vehicle,
                    v.model_versions,
                    v.first_mpc_step.map_or("-".into(), |k| k.to_string()),
                    v.rmse_settled,
                    f(v.rmse_settled_before),
                    f(v.rmse_settled_after),
                    v.recovery_s.map_or("-".into(), |x| format!("{x:.2}"))
                );
            }
        }
    }
    Ok(())
}

async fn router(mut a: RouterArgs) -> Result<()> {
    let stop = ctrl_c();
    if a.zenoh.mode.is_none() {
        a.zenoh.mode = Some(auvtwin_protocol::net::Mode::Router);
    }
    let session = a.zenoh.open().await?;
    let zid = session.zid();
    tracing::info!(%zid, listen = ?a.zenoh.listen, "router running");
    eprintln!("auvtwin router {zid} running (Ctrl-C to stop)");
    stop.await;
    close(session).await
}

async fn twin(a: TwinArgs) -> Result<()> {
    let stop = ctrl_c();
    let plant = match &a.scenario {
        Some(sc) => auvtwin::scenario::Scenario::load(sc)?.plant,
        None => a.plant.load()?,
    };
    let vehicles = match a.vehicles.resolve()? {
        Vehicles::List(l) => l,
        Vehicles::Alive => anyhow::bail!(
            "twin --vehicles '*': the twin defines its vehicles; give a list such as 'auv{{1..10}}'"
        ),
    };
    let session = a.zenoh.open().await?;
    let mut cfg = TwinService::fleet(plant, vehicles);
    cfg.spread = a.spread;
    cfg.clock = a.clock;
    cfg.steps = a.steps;
    cfg.first_step = a.first_step;
    cfg.command_timeout = std::time::Duration::from_millis(a.timeout_ms);
    cfg.speedup = a.speedup;
    cfg.wait_for_controller = (a.wait_for_controller > 0.0)
        .then(|| std::time::Duration::from_secs_f64(a.wait_for_controller));
    cfg.keep_log = false;
    cfg.log_out = a.log_out.clone();
    let report = auvtwin_twin::run(cfg, &session, stop).await;
    close(session).await?;
    let report = report?;
    if a.json {
        let mut v = serde_json::to_value(&report)?;
        v["cpu_s"] = serde_json::json!(auvtwin::bench::cpu_seconds(std::process::id()));
        println!("{v}");
    }
    Ok(())
}

async fn identifier(a: IdentifierArgs) -> Result<()> {
    let stop = ctrl_c();
    let ident = match &a.scenario {
        Some(sc) => IdentConfig {
            input_map: a.input_map,
            ..auvtwin::scenario::Scenario::load(sc)?.ident
        },
        None => IdentConfig {
            input_map: a.input_map,
            rbf: a.rbf,
            first_fit: a.first_fit,
            refit_every: a.refit_every,
            forgetting: a.forgetting,
            window: a.window,
            ..IdentConfig::default()
        },
    };
    ident
        .validate()
        .map_err(|e| anyhow::anyhow!("identifier settings: {e}"))?;
    let mut svc = IdentifierService::fleet(a.vehicles.resolve()?, ident);
    svc.freeze_after_first = a.freeze_after_first;
    svc.standby = a.standby;
    svc.history = a.history.clone();
    let session = a.zenoh.open().await?;
    let report = auvtwin_identifier::run(svc, &session, stop).await;
    close(session).await?;
    let report = report?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}

async fn controller(a: ControllerArgs) -> Result<()> {
    let stop = ctrl_c();
    let scenario = a
        .scenario
        .as_deref()
        .map(auvtwin::scenario::Scenario::load)
        .transpose()?;
    let plant = match &scenario {
        Some(sc) => sc.plant.clone(),
        None => a.plant.load()?,
    };
    let reference = match (a.reference.as_deref(), &scenario) {
        (Some(r), _) => parse_reference(Some(r), &plant)?,
        (None, Some(sc)) => sc.reference.clone(),
        (None, None) => auvtwin::scenario::default_reference(&plant),
    };
    let settings = MpcSettings {
        horizon: a.horizon,
        limits: plant.limits,
        disturbance_gain: scenario
            .as_ref()
            .and_then(|s| s.disturbance_gain)
            .unwrap_or(a.disturbance_gain),
        ..MpcSettings::default()
    };
    let mut cfg =
        auvtwin_controller::ControllerService::fleet(a.vehicles.resolve()?, settings, reference);
    cfg.standby = a.standby;
    cfg.preview = a.preview;
    cfg.excitation.seed = a.seed;
    cfg.dither = scenario.as_ref().map_or(a.dither, |s| s.dither);
    if let Some(p) = &a.model {
        cfg.model = Some(load_model(p)?);
    }
    let session = a.zenoh.open().await?;
    let report = auvtwin_controller::run(cfg, &session, stop).await;
    close(session).await?;
    let report = report?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}

fn bench(b: BenchCommand) -> Result<()> {
    match b {
        BenchCommand::Loop {
            duration,
            realtime,
            in_process_only,
            json,
        } => {
            let clock = if realtime {
                Clock::Realtime
            } else {
                Clock::Lockstep
            };
            let mut figures =
                vec![runtime()?.block_on(auvtwin::bench::loop_in_process(duration, clock))?];
            if !in_process_only {
                figures.push(auvtwin::bench::loop_processes(duration, clock)?);
            }
            if json {
                println!("{}", serde_json::to_string(&figures)?);
            } else {
                for f in &figures {
                    println!(
                        "{:<45} {:>6} steps  {:>9.0} steps/s  latency p50 {:>6.0} us  p99 {:>6.0} us  max {:>7.0} us  late {}  failsafe {}",
                        f.setup, f.steps, f.steps_per_s, f.latency_us_p50, f.latency_us_p99, f.latency_us_max, f.late_commands, f.failsafe_steps
                    );
                    if realtime {
                        println!(
                            "{:<45} twin tick lag p99 {:>6.0} us  max {:>7.0} us",
                            "", f.tick_lag_us_p99, f.tick_lag_us_max
                        );
                    }
                }
            }
        }
        BenchCommand::Visualizer {
            runs,
            duration,
            json,
        } => {
            let c = runtime()?.block_on(auvtwin::bench::visualizer_cost(runs.max(1), duration))?;
            if json {
                println!("{}", serde_json::to_string(&c)?);
            } else {
                println!(
                    "demo {} steps, median of {} interleaved runs: {:.0} steps/s without the visualizer, {:.0} with (ratio {:.3})",
                    c.steps, c.runs, c.steps_per_s_without, c.steps_per_s_with, c.ratio
                );
            }
        }
        BenchCommand::Fleet {
            vehicles,
            preset,
            realtime,
            duration,
            spread,
            baseline,
            json,
        } => {
            let opts = auvtwin::bench::FleetBench {
                vehicles,
                preset,
                clock: if realtime {
                    Clock::Realtime
                } else {
                    Clock::Lockstep
                },
                duration_s: duration,
                spread,
            };
            let mut figures = vec![auvtwin::bench::fleet(&opts)?];
            if baseline {
                figures.push(auvtwin::bench::fleet_baseline(&opts)?);
            }
            if json {
                println!("{}", serde_json::to_string(&figures)?);
            } else {
                for f in &figures {
                    println!("{f}");
                }
            }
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
            let f = auvtwin::bench::mpc_bench(&horizons, repeats)?;
            if json {
                println!("{}", serde_json::to_string(&f)?);
            } else {
                for h in &f.horizons {
                    let osqp = match (h.osqp_qp_us_p50, h.osqp_qp_us_p99) {
                        (Some(a), Some(b)) => format!("; osqp p50 {a:.1} us, p99 {b:.1} us"),
                        _ => String::new(),
                    };
                    println!(
                        "Nh = {:<4} {} constrained of {} steps ({} active set, {} clarabel, {} certificate failures): p50 {:.1} us, p99 {:.1} us (cold start {:.1}, {:.1}); clarabel same QPs p50 {:.1} us, p99 {:.1} us{osqp}; vs the reference max |first move diff| {:.1e} (clarabel's own {:.1e}), cost rel diff {:.1e}, {} without reference; set-up {:.2} ms",
                        h.nh, h.qp_steps, h.steps, h.active_set_steps, h.clarabel_steps, h.certificate_failures, h.qp_us_p50, h.qp_us_p99, h.cold_qp_us_p50, h.cold_qp_us_p99, h.clarabel_qp_us_p50, h.clarabel_qp_us_p99, h.max_abs_diff_first_move, h.clarabel_max_abs_diff_first_move, h.max_rel_diff_objective, h.reference_failures, h.setup_ms
                    );
                }
                let m = &f.modes;
                for (name, r) in [
                    ("shortcut + active set", &m.with_shortcut),
                    ("shortcut + clarabel", &m.shortcut_and_clarabel),
                    ("always clarabel", &m.always_clarabel),
                ] {
                    println!(
                        "{name:<22} {} steps: per step p50 {:.1} us, p99 {:.1} us; constrained steps ({}: {} active set, {} clarabel, {} certificate failures) p50 {:.1} us, p99 {:.1} us; rmse_settled {:.5}, qp_clamped {}, fallbacks {}",
                        r.steps, r.solve_us_p50, r.solve_us_p99, r.qp_steps, r.active_set_steps, r.clarabel_steps, r.certificate_failures, r.qp_solve_us_p50, r.qp_solve_us_p99, r.rmse_settled, r.qp_clamped, r.fallbacks
                    );
                }
            }
        }
    }
    Ok(())
}

async fn visualizer(a: VisualizerArgs) -> Result<()> {
    let stop = ctrl_c();
    let vehicles = if a.vehicles.vehicle.is_none() && a.vehicles.vehicles.is_none() {
        Vehicles::Alive
    } else {
        a.vehicles.resolve()?
    };
    let mut cfg = VisualizerService::new(
        vehicles,
        Sinks {
            spawn: a.spawn,
            connect: a.connect_viewer,
            save: a.save,
        },
    );
    cfg.focus = a.focus;
    let session = a.zenoh.open().await?;
    let report = auvtwin_visualizer::run(cfg, &session, stop).await;
    close(session).await?;
    let report = report?;
    eprintln!(
        "visualizer: {} states, {} commands, {} models logged ({} rejected)",
        report.counts.states, report.counts.commands, report.counts.models, report.rejected
    );
    Ok(())
}

/// Reads and validates a model file: what `fit --out` writes, an
/// identifier's history file, or a bare model.
fn load_model(p: &std::path::Path) -> Result<KoopmanModel> {
    Ok(auvtwin_protocol::read_model_file(p)?)
}
