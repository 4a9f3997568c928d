//! The secured deployment of `configs/zenoh/`: TLS with mutual
//! authentication, user/password, access control at the router. The
//! certificates and passwords are made by `configs/zenoh/setup.sh` into a
//! temporary directory for each test; nothing secret is committed.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use auvtwin_node::ZenohArgs;
use auvtwin_wire::{CommandMode, RpmMsg, StateMsg, SCHEMA};

use super::support::{
    binary, free_port, interrupt, json_of, spawn_in, twin_csv, wait_exit, within, SERIAL,
};

/// A deployment's secrets and configs, made by the shipped script.
struct Secrets {
    dir: PathBuf,
    port: u16,
}

impl Secrets {
    fn make(tag: &str, port: u16) -> Secrets {
        let dir = std::env::temp_dir().join(format!("auvtwin-sec-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/zenoh/setup.sh");
        let out = Command::new("sh")
            .arg(&script)
            .arg(&dir)
            .arg(format!("localhost:{port}"))
            .arg("127.0.0.1")
            .output()
            .expect("run configs/zenoh/setup.sh (needs sh and openssl)");
        assert!(
            out.status.success(),
            "setup.sh failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Secrets { dir, port }
    }

    fn config(&self, role: &str) -> PathBuf {
        self.dir.join(format!("{role}.json5"))
    }

    fn args(&self, role: &str) -> ZenohArgs {
        ZenohArgs {
            config: Some(self.config(role)),
            ..ZenohArgs::default()
        }
    }

    /// Starts the router and waits until it accepts TLS clients.
    fn router(&self) -> std::process::Child {
        let log = std::fs::File::create(self.dir.join("router.log")).unwrap();
        let router = Command::new(binary())
            .current_dir(&self.dir)
            .args(["router", "-c", self.config("router").to_str().unwrap()])
            .env(
                "RUST_LOG",
                "warn,zenoh_transport=debug,zenoh_link_tls=debug",
            )
            .stdout(Stdio::piped())
            .stderr(log)
            .spawn()
            .expect("spawn the router");
        let t0 = std::time::Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", self.port)).is_err() {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "router did not listen"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        router
    }

    /// Waits up to 5 s for the router's log (written by [`Secrets::router`])
    /// to say `reason` after byte `*from`; moves `*from` past it.
    fn router_said(&self, from: &mut usize, reason: &str) {
        let t0 = std::time::Instant::now();
        loop {
            let log = std::fs::read_to_string(self.dir.join("router.log")).unwrap_or_default();
            if let Some(i) = log.get(*from..).and_then(|new| new.find(reason)) {
                *from += i + reason.len();
                return;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(5),
                "the router did not refuse for {reason:?}; its log since: {}",
                log.get(*from..).unwrap_or("")
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The password `setup.sh` gave `role`.
    fn password(&self, role: &str) -> String {
        let dict = std::fs::read_to_string(self.dir.join("credentials.txt")).unwrap();
        dict.lines()
            .find_map(|l| l.strip_prefix(&format!("{role}:")))
            .expect("the role in credentials.txt")
            .to_string()
    }

    /// A copy of `role`'s config with text replaced.
    fn variant(&self, role: &str, name: &str, replace: &[(String, String)]) -> ZenohArgs {
        let mut text = std::fs::read_to_string(self.config(role)).unwrap();
        for (from, to) in replace {
            assert!(text.contains(from.as_str()), "{from} not in {role}.json5");
            text = text.replace(from.as_str(), to);
        }
        let path = self.dir.join(format!("{role}-{name}.json5"));
        std::fs::write(&path, text).unwrap();
        ZenohArgs {
            config: Some(path),
            ..ZenohArgs::default()
        }
    }
}

impl Drop for Secrets {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// A twin paced at 10× real time with no controller, and a client with
/// `role`'s credentials answering every state with s = 40. Returns the
/// largest |s| the twin applied.
async fn twin_under_commands_from(sec: &Secrets, role: &str, tag: &str) -> f64 {
    let log = sec.dir.join(format!("twin-{tag}.csv"));
    let mut twin = spawn_in(
        &sec.dir,
        &[
            "twin",
            "-c",
            sec.config("twin").to_str().unwrap(),
            // 200 Hz: a command must arrive within a step of its state
            // (over TLS and the router) to be taken.
            "--clock",
            "realtime",
            "--speedup",
            "2",
            "--steps",
            "600",
            "--timeout-ms",
            "50",
            "--wait-for-controller",
            "0",
            "--log-out",
            log.to_str().unwrap(),
        ],
    );
    let sender = within(10.0, "sender session", sec.args(role).open())
        .await
        .expect("the sender has valid credentials and joins");
    let states = sender.declare_subscriber("auv/auv1/state").await.unwrap();
    let pump = async {
        while let Ok(sample) = states.recv_async().await {
            let Ok(st) = auvtwin_wire::decode::<StateMsg>(&sample.payload().to_bytes()) else {
                continue;
            };
            let cmd = RpmMsg {
                schema: SCHEMA,
                run_id: st.run_id.clone(),
                k: st.k,
                s: 40.0,
                ds: 40.0 - st.s,
                solve_us: 0.0,
                model_version: 0,
                mode: CommandMode::Mpc,
                r: None,
                predicted: Vec::new(),
                source: "intruder".into(),
            };
            let _ = auvtwin_node::put(&sender, "auv/auv1/rpm", &cmd).await;
        }
    };
    tokio::select! {
        _ = pump => {}
        _ = tokio::time::sleep(Duration::from_secs(30)) => {}
        _ = async {
            while twin.try_wait().unwrap().is_none() {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        } => {}
    }
    assert_eq!(wait_exit(&mut twin, 30.0), Some(0), "twin exit status");
    drop(states);
    sender.close().await.unwrap();
    let rows = twin_csv(&log);
    assert_eq!(rows.len(), 600);
    rows.iter().map(|r| r.s.abs()).fold(0.0, f64::max)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn secured_loop_runs_over_tls_and_only_the_controller_commands_the_twin() {
    let _serial = SERIAL.lock().await;
    let port = free_port();
    let sec = Secrets::make("loop", port);
    let mut router = sec.router();

    // The loop, every service a TLS client of the router with its own role.
    let cfg = |role: &str| sec.config(role).to_str().unwrap().to_string();
    let (twin_c, ident_c, ctl_c) = (cfg("twin"), cfg("identifier"), cfg("controller"));
    let mut twin = spawn_in(
        &sec.dir,
        &["twin", "-c", &twin_c, "--steps", "2500", "--json"],
    );
    // The twin waits for its controller's token: the order of starts is free.
    // The identifier signs its models with setup.sh's key; the controller
    // takes only models that key signed.
    let (sign, trust) = (
        sec.dir.join("model-signing.key"),
        sec.dir.join("model-signing.pub"),
    );
    let mut ident = spawn_in(
        &sec.dir,
        &[
            "identifier",
            "-c",
            &ident_c,
            "--sign-model-key",
            sign.to_str().unwrap(),
        ],
    );
    let mut ctl = spawn_in(
        &sec.dir,
        &[
            "controller",
            "-c",
            &ctl_c,
            "--json",
            "--trust-model-key",
            trust.to_str().unwrap(),
        ],
    );
    assert_eq!(wait_exit(&mut twin, 120.0), Some(0), "twin exit status");
    let twin_report = json_of(twin);
    assert_eq!(interrupt(&mut ctl).0, Some(0));
    let ctl_report = json_of(ctl);
    assert_eq!(interrupt(&mut ident).0, Some(0));
    assert_eq!(twin_report["steps"], 2500);
    assert!(
        twin_report["failsafe_steps"].as_u64().unwrap() <= 5,
        "the loop over TLS fell back to the failsafe: {twin_report}"
    );
    assert!(ctl_report["commands"].as_u64().unwrap() >= 2400);
    // The identifier's model crossed the access control to the controller.
    let swaps = ctl_report["per_vehicle"][0]["model_swaps"]
        .as_array()
        .unwrap();
    assert!(!swaps.is_empty(), "no model reached the controller");
    assert_eq!(ctl_report["signatures_rejected"], 0, "{ctl_report}");
    assert_eq!(
        (
            ctl_report["qp_clamped"].as_u64(),
            ctl_report["fallbacks"].as_u64()
        ),
        (Some(0), Some(0))
    );

    // An intruder with valid credentials of a role that may not command
    // (the visualizer): its puts on auv/auv1/rpm never reach the twin.
    let intruder_max = twin_under_commands_from(&sec, "visualizer", "intruder").await;
    assert_eq!(
        intruder_max, 0.0,
        "an intruder's command reached the twin (|s| up to {intruder_max})"
    );
    // The same commands with the controller's credentials do reach it: the
    // test above can fail.
    let controller_max = twin_under_commands_from(&sec, "controller", "controller").await;
    assert!(
        controller_max >= 39.0,
        "the controller's commands did not reach the twin (|s| up to {controller_max})"
    );
    assert_eq!(interrupt(&mut router).0, Some(0));
    eprintln!(
        "secured loop: {} steps, failsafe {}, models {}; intruder max |s| {intruder_max}, controller max |s| {controller_max}",
        twin_report["steps"], twin_report["failsafe_steps"], swaps.len()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clients_with_a_wrong_certificate_password_or_transport_cannot_join() {
    let _serial = SERIAL.lock().await;
    let port = free_port();
    let sec = Secrets::make("join", port);
    let other = Secrets::make("other-ca", port);
    let mut router = sec.router();

    // Control: the right credentials join.
    let ok = within(10.0, "valid client", sec.args("controller").open()).await;
    assert!(ok.is_ok(), "a valid client could not join: {:?}", ok.err());
    ok.unwrap().close().await.unwrap();

    // A certificate and key from another deployment's CA, with the right
    // CA to check the router and the right password: only the certificate
    // is wrong.
    let ca = |s: &Secrets| format!("{}/ca.pem", s.dir.display());
    let wrong_cert = other.variant(
        "controller",
        "foreign-cert",
        &[
            (ca(&other), ca(&sec)),
            (other.password("controller"), sec.password("controller")),
        ],
    );
    let mut seen = 0;
    let res = within(10.0, "wrong certificate", wrong_cert.open()).await;
    assert!(res.is_err(), "a client with a foreign certificate joined");
    sec.router_said(&mut seen, "invalid peer certificate: BadSignature");

    // The right certificate with a wrong password, and a user the router
    // does not know.
    let pw = sec.password("controller");
    let wrong_pw = sec.variant(
        "controller",
        "wrong-password",
        &[(pw.clone(), "not-the-password".into())],
    );
    let res = within(10.0, "wrong password", wrong_pw.open()).await;
    assert!(res.is_err(), "a client with a wrong password joined");
    sec.router_said(&mut seen, "Invalid password");
    let unknown = sec.variant(
        "controller",
        "unknown-user",
        &[("user: \"controller\"".into(), "user: \"mallory\"".into())],
    );
    let res = within(10.0, "unknown user", unknown.open()).await;
    assert!(res.is_err(), "a client with an unknown user joined");
    sec.router_said(&mut seen, "Invalid user");

    // Plain TCP to the TLS port.
    let plain = ZenohArgs {
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        mode: Some(auvtwin_node::Mode::Client),
        no_multicast_scouting: true,
        ..ZenohArgs::default()
    };
    let res = within(10.0, "plain tcp", plain.open()).await;
    assert!(
        res.is_err(),
        "a plain TCP client joined the TLS-only router"
    );
    sec.router_said(&mut seen, "corrupt message");
    assert_eq!(interrupt(&mut router).0, Some(0));
}
