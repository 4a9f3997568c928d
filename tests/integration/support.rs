//! What the integration tests share: the serial lock, starting services in
//! this process, running the built binary (every process a test starts is
//! ended when the test ends, passing or failing: [`Proc`]), reading what
//! it wrote, and waiting for something to be ready instead of sleeping.

pub use std::path::PathBuf;
pub use std::process::{Command, Stdio};
pub use std::time::{Duration, Instant};

pub use auvtwin_controller::{ControllerSettings, MpcSettings};
pub use auvtwin_domain::Reference;
pub use auvtwin_identifier::IdentSettings;
pub use auvtwin_node::{shutdown_pair, Trigger, ZenohArgs};
pub use auvtwin_services::controller::ControllerServiceSettings;
pub use auvtwin_services::demo::{self, DemoSettings};
pub use auvtwin_services::identifier::IdentifierServiceSettings;
pub use auvtwin_services::twin::TwinSettings;
pub use auvtwin_sim::{settled_after, MissionSettings};
pub use auvtwin_twin::{PlantConfig, Preset};
pub use auvtwin_wire::{Kind, Role};

use std::future::Future;
use std::net::TcpListener;

/// A service started in this process, with the service's own error.
pub type Task<T, E> = tokio::task::JoinHandle<Result<T, E>>;

/// The tests measure tracking and timing on a 2-core machine: every test in
/// this binary takes this lock first, so that none (a CPU-bound `fit` or
/// `bench` included) starves a realtime one into failsafe steps.
pub static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// A TCP port on 127.0.0.1 that was free a moment ago.
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// `tcp/127.0.0.1:{port}`.
pub fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// A peer listening on `port` (loopback only, multicast off).
pub async fn listener(port: u16) -> zenoh::Session {
    ZenohArgs::loopback(vec![endpoint(port)], vec![])
        .open()
        .await
        .expect("listening session")
}

/// A peer connecting to `port` (loopback only, multicast off).
pub async fn connector(port: u16) -> zenoh::Session {
    ZenohArgs::loopback(vec![], vec![endpoint(port)])
        .open()
        .await
        .expect("connecting session")
}

/// Awaits `f` for at most `secs` seconds, panicking with `what` on timeout.
pub async fn within<T>(secs: f64, what: &str, f: impl Future<Output = T>) -> T {
    match tokio::time::timeout(Duration::from_secs_f64(secs), f).await {
        Ok(v) => v,
        Err(_) => panic!("timed out after {secs} s: {what}"),
    }
}

/// A process a test started: killed (and waited for) when dropped if it
/// still runs, so that a failing test leaves nothing behind. Derefs to the
/// child.
#[derive(Debug)]
pub struct Proc(Option<std::process::Child>);

impl Proc {
    pub fn new(child: std::process::Child) -> Self {
        Proc(Some(child))
    }

    /// Waits for the exit and takes its output.
    pub fn wait_with_output(mut self) -> std::io::Result<std::process::Output> {
        self.0.take().expect("a child").wait_with_output()
    }
}

impl std::ops::Deref for Proc {
    type Target = std::process::Child;
    fn deref(&self) -> &std::process::Child {
        self.0.as_ref().expect("a child")
    }
}

impl std::ops::DerefMut for Proc {
    fn deref_mut(&mut self) -> &mut std::process::Child {
        self.0.as_mut().expect("a child")
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            if let Ok(None) = c.try_wait() {
                let _ = c.kill();
            }
            let _ = c.wait();
        }
    }
}

/// A `Child` spawned from `cmd`, under a [`Proc`] guard.
pub fn start(cmd: &mut Command) -> Proc {
    Proc::new(cmd.spawn().expect("spawn a process"))
}

/// Runs a lockstep demo in the offline loop, off the test's runtime threads.
pub async fn offline(
    opts: DemoSettings,
) -> Result<auvtwin_services::demo::DemoRun, auvtwin_services::demo::DemoError> {
    tokio::task::spawn_blocking(move || demo::offline(&opts))
        .await
        .expect("the demo's thread")
}

/// The paper's lockstep demo of one vehicle (60 s, its reference repeated
/// every 8 s), no recording.
pub fn paper_demo() -> DemoSettings {
    let plant = PlantConfig::preset(Preset::Paper);
    DemoSettings {
        mission: MissionSettings {
            reference: paper_reference(),
            duration_s: 60.0,
            preview: false,
            vehicles: vec!["auv1".into()],
            spread: 0.0,
            ident: IdentSettings::default(),
            dither: 0.0,
            mpc: MpcSettings::default(),
            excitation_seed: plant.seed.wrapping_add(7),
            run_id: format!("demo-{}", plant.seed),
            plant,
        },
        clock: auvtwin_twin::Clock::Lockstep,
        sinks: Default::default(),
        mcap: None,
        scenario: None,
        progress: None,
        stop: None,
    }
}

/// A command of `vehicle` answering `st` with propeller speed `s`, as a
/// controller other than ours would send it.
pub fn answer(
    st: &auvtwin_wire::StateMsg,
    vehicle: &str,
    s: f64,
    source: &str,
) -> auvtwin_wire::RpmMsg {
    auvtwin_wire::RpmMsg {
        schema: auvtwin_wire::SCHEMA,
        vehicle: vehicle.into(),
        run_id: st.run_id.clone(),
        k: st.k,
        s,
        ds: s - st.s,
        solve_us: 0.0,
        model_version: 0,
        mode: auvtwin_wire::CommandMode::Mpc,
        r: None,
        predicted: Vec::new(),
        source: source.into(),
    }
}

pub fn paper_reference() -> Reference {
    Reference {
        period: Some(8.0),
        ..Reference::paper()
    }
}

/// An identifier with default settings on `session`, and what stops it.
pub fn start_identifier(
    session: &zenoh::Session,
) -> (
    Trigger,
    Task<
        auvtwin_services::identifier::IdentifierReport,
        auvtwin_services::identifier::IdentifierError,
    >,
) {
    let (stop, sd) = shutdown_pair();
    let s = session.clone();
    let task = tokio::spawn(async move {
        let cfg = IdentifierServiceSettings::new("auv1", IdentSettings::default());
        auvtwin_services::identifier::run(cfg, &s, sd.wait()).await
    });
    (stop, task)
}

/// The paper's controller core settings (default MPC, the paper's reference).
pub fn paper_controller() -> ControllerSettings {
    ControllerSettings::new(MpcSettings::default(), paper_reference())
}

/// The paper's controller on `session`, and what stops it.
pub fn start_controller(
    session: &zenoh::Session,
) -> (
    Trigger,
    Task<
        auvtwin_services::controller::ControllerReport,
        auvtwin_services::controller::ControllerError,
    >,
) {
    let (stop, sd) = shutdown_pair();
    let s = session.clone();
    let task = tokio::spawn(async move {
        let cfg = ControllerServiceSettings::new("auv1", paper_controller());
        auvtwin_services::controller::run(cfg, &s, sd.wait()).await
    });
    (stop, task)
}

/// An empty scratch folder `auvtwin-{name}-{pid}` under the temp dir.
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("auvtwin-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `DIR/model.json`, written by `fit --model-out` (the paper's experiment).
pub fn fitted_model(dir: &std::path::Path) -> PathBuf {
    let model = dir.join("model.json");
    let mut fit = spawn(&["fit", "--model-out", model.to_str().unwrap(), "--json"]);
    assert_eq!(wait_exit(&mut fit, 60.0), Some(0), "fit");
    model
}

pub fn binary() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_auvtwin"))
}

/// Runs the binary to completion and parses the JSON it prints; panics with
/// its stderr if it fails.
pub fn cli_json(args: &[&str]) -> serde_json::Value {
    let out = Command::new(binary())
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run auvtwin");
    assert!(
        out.status.success(),
        "auvtwin {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("a JSON report")
}

/// The services' log filter: `warn`, or `AUVTWIN_TEST_LOG` to look into
/// one test (`AUVTWIN_TEST_LOG=auvtwin_identifier=info`).
pub fn service_log() -> String {
    std::env::var("AUVTWIN_TEST_LOG").unwrap_or_else(|_| "warn".into())
}

pub fn spawn(args: &[&str]) -> Proc {
    spawn_in(&std::env::current_dir().expect("current dir"), args)
}

/// Runs the binary in `dir` (stdout piped, stderr inherited).
pub fn spawn_in(dir: &std::path::Path, args: &[&str]) -> Proc {
    start(
        Command::new(binary())
            .current_dir(dir)
            .args(args)
            .env("RUST_LOG", service_log())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit()),
    )
}

/// Sends SIGINT and waits for the exit; returns (status code, seconds taken).
pub fn interrupt(child: &mut Proc) -> (Option<i32>, f64) {
    let t0 = Instant::now();
    let ok = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .expect("kill")
        .success();
    assert!(ok, "kill -INT failed");
    loop {
        if let Some(st) = child.try_wait().expect("wait") {
            return (st.code(), t0.elapsed().as_secs_f64());
        }
        if t0.elapsed() > Duration::from_secs(10) {
            let _ = child.kill();
            panic!("process {} did not exit within 10 s of SIGINT", child.id());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The rows of a twin's `--log-out` CSV
/// (episode,vehicle,k,t,v,v_true,s,failsafe) for one vehicle.
pub fn twin_csv_of(path: &std::path::Path, vehicle: &str) -> Vec<auvtwin_twin::TwinRow> {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("twin log {}: {e}", path.display()));
    // Whole lines only: a twin killed while writing may leave a part of one
    // at the end (as `fit --csv` does, it is dropped).
    let mut lines = text
        .split_inclusive('\n')
        .filter_map(|l| l.strip_suffix('\n'));
    assert_eq!(lines.next(), Some(auvtwin_services::twin::LOG_HEADER));
    lines
        .map(|l| l.split(',').collect::<Vec<&str>>())
        .filter(|f| f[1] == vehicle)
        .map(|f| auvtwin_twin::TwinRow {
            k: f[2].parse().unwrap(),
            t: f[3].parse().unwrap(),
            v: f[4].parse().unwrap(),
            v_true: f[5].parse().unwrap(),
            s: f[6].parse().unwrap(),
            failsafe: f[7] == "true",
        })
        .collect()
}

/// The rows of `auv1` in a twin's `--log-out` CSV.
pub fn twin_csv(path: &std::path::Path) -> Vec<auvtwin_twin::TwinRow> {
    twin_csv_of(path, "auv1")
}

/// (t, v) of a twin's log, for the tracking metrics.
pub fn speeds(rows: &[auvtwin_twin::TwinRow]) -> Vec<(f64, f64)> {
    rows.iter().map(|r| (r.t, r.v)).collect()
}

/// The JSON report a finished child printed on stdout.
pub fn json_of(child: Proc) -> serde_json::Value {
    let out = child.wait_with_output().unwrap();
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "JSON report: {e}: {:?}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

pub fn wait_exit(child: &mut Proc, secs: f64) -> Option<i32> {
    let t0 = Instant::now();
    loop {
        if let Some(st) = child.try_wait().expect("wait") {
            return st.code();
        }
        if t0.elapsed().as_secs_f64() > secs {
            let _ = child.kill();
            panic!("process did not finish within {secs} s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `rerun` from rerun-sdk 0.36.3, if installed; CI must have it.
pub fn rerun_cli() -> Option<PathBuf> {
    let found = Command::new("rerun")
        .arg("--version")
        .output()
        .ok()
        .filter(|o| o.status.success() && String::from_utf8_lossy(&o.stdout).contains("0.36"));
    if found.is_some() {
        return Some(PathBuf::from("rerun"));
    }
    skipped(
        "the .rrd checks",
        "rerun 0.36 is not on the PATH (.ci/run installs it: pip install rerun-sdk==0.36.3)",
    );
    None
}

/// A check that cannot run here: under CI (`CI` set) that is a failure;
/// elsewhere a "SKIPPED" line goes straight to the terminal, past the test
/// harness's output capture, so a passing run still shows what it left out.
pub fn skipped(what: &str, why: &str) {
    assert!(
        std::env::var_os("CI").is_none(),
        "{what} cannot run under CI: {why}"
    );
    use std::io::Write;
    let _ = writeln!(std::io::stderr().lock(), "SKIPPED {what}: {why}");
}

/// Data rows (scalars, text logs and documents, not static styles) per entity path in a
/// recording, read back with `rerun rrd print`.
pub fn rrd_rows(
    rerun: &PathBuf,
    path: &std::path::Path,
) -> std::collections::BTreeMap<String, u64> {
    let verify = Command::new(rerun)
        .args(["rrd", "verify"])
        .arg(path)
        .output()
        .expect("rerun rrd verify");
    assert!(
        verify.status.success(),
        "rerun rrd verify failed: {}",
        String::from_utf8_lossy(&verify.stderr)
    );
    let out = Command::new(rerun)
        .args(["rrd", "print"])
        .arg(path)
        .output()
        .expect("rerun rrd print");
    assert!(out.status.success());
    let mut rows = std::collections::BTreeMap::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        // Chunk(…) with 500 rows (9.5 KiB) - /vehicles/auv1/speed/actual - data columns: […]
        let Some(rest) = line.strip_prefix("Chunk(") else {
            continue;
        };
        let Some((_, after)) = rest.split_once(" with ") else {
            continue;
        };
        let Some((n, after)) = after.split_once(" rows") else {
            continue;
        };
        let Some(entity) = after.split(" - ").nth(1) else {
            continue;
        };
        if !(after.contains("Scalars:scalars")
            || after.contains("TextLog:text")
            || after.contains("TextDocument:text"))
        {
            continue;
        }
        *rows.entry(entity.trim().to_string()).or_insert(0) += n.trim().parse::<u64>().unwrap_or(0);
    }
    rows
}

/// The drift scenario's demo (the `demo` command's defaults), with the
/// identifier frozen after its first model or not.
pub fn drift_options(frozen: bool) -> DemoSettings {
    let mut opts = demo_args(&["demo", "--no-rrd"]);
    opts.mission.ident.freeze_after_first = frozen;
    opts
}

/// The demo these command-line arguments describe.
pub fn demo_args(args: &[&str]) -> DemoSettings {
    use clap::Parser;
    auvtwin::cli::demo::DemoArgs::parse_from(args)
        .options()
        .expect("demo options")
}

/// Polls `cond` every 20 ms until it holds; fails after `secs`, naming `what`.
pub fn poll_until(secs: f64, what: &str, mut cond: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !cond() {
        assert!(
            t0.elapsed().as_secs_f64() < secs,
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A runtime for the waits of tests that are not async (Zenoh needs the
/// multi-threaded scheduler).
pub fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("a runtime")
}

/// Waits until something accepts TCP connections on 127.0.0.1:`port` (a
/// router or a service listening there); fails after 30 s.
pub fn wait_for_port(port: u16) {
    poll_until(30.0, &format!("a listener on port {port}"), || {
        std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()
    });
}

/// Waits until at least `n` liveliness tokens match `key` (e.g.
/// `auv/*/alive/controller`), seen from a session connected to `port`;
/// fails after 30 s. From a test that is not async.
pub fn wait_alive(port: u16, key: &str, n: usize) {
    let rt = runtime();
    rt.block_on(alive(port, key, n));
}

/// As [`wait_alive`], inside a runtime.
pub async fn alive(port: u16, key: &str, n: usize) {
    wait_tokens(port, key, &format!("{n} tokens"), |seen| seen >= n).await
}

/// Asks for the tokens on `key` until their count passes `done`.
async fn wait_tokens(port: u16, key: &str, what: &str, done: impl Fn(usize) -> bool) {
    let session = connector(port).await;
    let t0 = Instant::now();
    loop {
        let replies = session
            .liveliness()
            .get(key)
            .timeout(Duration::from_millis(500))
            .await
            .expect("a liveliness query");
        let mut seen = 0;
        while let Ok(r) = replies.recv_async().await {
            seen += usize::from(r.result().is_ok());
        }
        if done(seen) {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "timed out waiting for {what} on {key} ({seen} seen)"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    session.close().await.expect("close");
}

/// Reads the child's piped stderr until a line contains `text` (fails after
/// `secs` or at the end of the stream), then keeps draining it on a thread
/// so that the child never blocks on a full pipe.
pub fn wait_stderr(child: &mut Proc, text: &str, secs: f64) {
    use std::io::BufRead;
    let stderr = child.stderr.take().expect("a piped stderr");
    let (tx, rx) = std::sync::mpsc::channel();
    let text = text.to_string();
    std::thread::spawn(move || {
        let mut seen = false;
        for line in std::io::BufReader::new(stderr).lines() {
            let Ok(line) = line else { break };
            if !seen && line.contains(&text) {
                seen = true;
                let _ = tx.send(());
            }
        }
    });
    rx.recv_timeout(Duration::from_secs_f64(secs))
        .expect("the expected line on stderr");
}

/// Waits until `vehicle`'s twin publishes a state of step `k` or later,
/// seen from a session connected to `port` (a loop that has run that far);
/// fails after 60 s. From a test that is not async.
pub fn wait_state(port: u16, vehicle: &str, k: u64) {
    let rt = runtime();
    rt.block_on(async {
        let session = connector(port).await;
        let sub = session
            .declare_subscriber(format!("auv/{vehicle}/state"))
            .await
            .expect("a subscriber");
        within(60.0, &format!("{vehicle} at step {k}"), async {
            while let Ok(s) = sub.recv_async().await {
                let st: auvtwin_wire::StateMsg =
                    auvtwin_wire::decode(&s.payload().to_bytes()).expect("a state");
                if st.k >= k {
                    break;
                }
            }
        })
        .await;
        drop(sub);
        session.close().await.expect("close");
    });
}

/// A standby controller's report took over exactly `taken` (and commanded
/// them, at least `min_commands` each, with the model it asked for) and
/// commanded no other vehicle.
pub fn assert_took_over(report: &serde_json::Value, taken: &[&str], min_commands: u64) {
    let takeovers: std::collections::BTreeSet<&str> = report["takeovers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["vehicle"].as_str().unwrap())
        .collect();
    assert_eq!(
        takeovers,
        taken.iter().copied().collect(),
        "the standby's takeovers"
    );
    for v in report["per_vehicle"].as_array().unwrap() {
        let n = v["commands"].as_u64().unwrap();
        match taken.contains(&v["vehicle"].as_str().unwrap()) {
            true => assert!(n >= min_commands, "{v}"),
            false => assert_eq!(n, 0, "{v}"),
        }
        assert_eq!(
            v["excite_steps"], 0,
            "the standby took the model by query: {v}"
        );
    }
}

/// `twin --vehicles SET --clock realtime --steps STEPS --timeout-ms 20
/// --json`: a realtime fleet twin whose failsafe comes two periods (100 Hz)
/// after the last command.
pub fn realtime_twin(set: &str, steps: u64) -> Vec<String> {
    [
        "twin",
        "--vehicles",
        set,
        "--clock",
        "realtime",
        "--steps",
        &steps.to_string(),
        "--timeout-ms",
        "20",
        "--json",
    ]
    .map(String::from)
    .to_vec()
}

/// Arguments as the `&str`s `spawn` takes.
pub fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}
