//! The secured deployment of `configs/zenoh/`: TLS with mutual
//! authentication, user/password, per-vehicle access control and resource
//! limits at the router. The certificates and passwords are made by
//! `configs/zenoh/setup.sh` into a temporary directory for each test;
//! nothing secret is committed.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use auvtwin_node::ZenohArgs;
use auvtwin_wire::StateMsg;

use super::support::{
    answer, binary, free_port, interrupt, json_of, spawn_in, twin_csv, wait_exit, within, SERIAL,
};

/// A deployment's secrets and configs, made by the shipped script.
pub(super) struct Secrets {
    pub(super) dir: PathBuf,
    port: u16,
}

impl Secrets {
    /// The deployment of vehicles auv1 and auv2 (one identity per role and
    /// vehicle) and `controller-fleet` for auv2 and auv3.
    pub(super) fn make(tag: &str, port: u16) -> Secrets {
        Self::make_with(tag, port, &[])
    }

    /// The same deployment with `more` of setup.sh's arguments.
    pub(super) fn make_with(tag: &str, port: u16, more: &[&str]) -> Secrets {
        let dir = std::env::temp_dir().join(format!("auvtwin-sec-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/zenoh/setup.sh");
        let out = Command::new("sh")
            .arg(&script)
            .arg(&dir)
            .arg(format!("localhost:{port}"))
            .args(["--vehicles", "auv{1..2}"])
            .args(["--identity", "controller-fleet", "--vehicles", "auv2,auv3"])
            .args(more)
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

    pub(super) fn config(&self, identity: &str) -> PathBuf {
        self.dir.join(format!("{identity}.json5"))
    }

    pub(super) fn args(&self, identity: &str) -> ZenohArgs {
        ZenohArgs {
            config: Some(self.config(identity)),
            ..ZenohArgs::default()
        }
    }

    /// Starts the router and waits until it accepts TLS clients. Its log
    /// level is `AUVTWIN_ROUTER_LOG` if set (which also keeps the folder,
    /// with router.log, after the test).
    pub(super) fn router(&self) -> super::support::Proc {
        self.router_named("router", self.port)
    }

    /// Starts the router `name` (a mesh router: `router-NAME`) listening
    /// on `port`, as [`Secrets::router`] (its log `NAME.log`).
    pub(super) fn router_named(&self, name: &str, port: u16) -> super::support::Proc {
        let log = std::fs::File::create(self.dir.join(format!("{name}.log"))).unwrap();
        let router = Command::new(binary())
            .current_dir(&self.dir)
            .args(["router", "-c", self.config(name).to_str().unwrap()])
            .env(
                "RUST_LOG",
                std::env::var("AUVTWIN_ROUTER_LOG")
                    .unwrap_or("warn,zenoh_transport=debug,zenoh_link_tls=debug".into()),
            )
            .stdout(Stdio::piped())
            .stderr(log)
            .spawn()
            .map(super::support::Proc::new)
            .expect("spawn the router");
        let t0 = std::time::Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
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
    pub(super) fn router_said(&self, from: &mut usize, reason: &str) {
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

    /// The files of `name`'s bundle (`hosts/NAME/`), sorted.
    pub(super) fn bundle_files(&self, name: &str) -> Vec<String> {
        let mut files: Vec<String> = std::fs::read_dir(self.dir.join("hosts").join(name))
            .unwrap()
            .map(|f| f.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        files.sort();
        files
    }

    /// The password `setup.sh` gave `identity`.
    pub(super) fn password(&self, identity: &str) -> String {
        let dict = std::fs::read_to_string(self.dir.join("router-users.txt")).unwrap();
        dict.lines()
            .find_map(|l| l.strip_prefix(&format!("{identity}:")))
            .expect("the identity in router-users.txt")
            .to_string()
    }

    /// A copy of `role`'s config with text replaced.
    pub(super) fn variant(
        &self,
        role: &str,
        name: &str,
        replace: &[(String, String)],
    ) -> ZenohArgs {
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
        if std::env::var_os("AUVTWIN_ROUTER_LOG").is_none() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// A twin paced at 10× real time with no controller, and a client with
/// `role`'s credentials answering every state with s = 40. Returns the
/// largest |s| the twin applied.
async fn twin_under_commands_from(sec: &Secrets, role: &str, tag: &str) -> f64 {
    twin_of_under_commands_from(sec, "twin-auv1", role, tag).await
}

/// [`twin_under_commands_from`] with the twin's identity `twin`.
async fn twin_of_under_commands_from(sec: &Secrets, twin: &str, role: &str, tag: &str) -> f64 {
    let log = sec.dir.join(format!("twin-{tag}.csv"));
    let mut twin = spawn_in(
        &sec.dir,
        &[
            "twin",
            "-c",
            sec.config(twin).to_str().unwrap(),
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
            let cmd = answer(&st, "auv1", 40.0, "intruder");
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
async fn secured_loop_runs_over_tls_from_host_bundles_and_only_its_own_controller_commands_the_twin(
) {
    let _serial = SERIAL.lock().await;
    let port = free_port();
    let sec = Secrets::make("loop", port);
    let mut router = sec.router();

    // The loop, every service a TLS client of the router with its own
    // identity, each started from a copy of its hosts/ bundle elsewhere (the
    // paths in a config are relative to its folder, so the bundle moves).
    let moved = sec.dir.join("moved");
    let bundle = |identity: &str| -> String {
        let to = moved.join(identity);
        std::fs::create_dir_all(&to).unwrap();
        for f in std::fs::read_dir(sec.dir.join("hosts").join(identity)).unwrap() {
            let f = f.unwrap();
            std::fs::copy(f.path(), to.join(f.file_name())).unwrap();
        }
        to.join(format!("{identity}.json5"))
            .to_str()
            .unwrap()
            .to_string()
    };
    let (twin_c, ident_c, ctl_c) = (
        bundle("twin-auv1"),
        bundle("identifier-auv1"),
        bundle("controller-auv1"),
    );
    // A bundle holds only its identity's files and the CA certificate.
    assert_eq!(
        sec.bundle_files("controller-auv1"),
        [
            "ca.pem",
            "controller-auv1-key.pem",
            "controller-auv1.json5",
            "controller-auv1.pem",
            "identifier-auv1-signing.pub",
            "trust-model-key.args"
        ]
    );
    let mut twin = spawn_in(
        &std::env::temp_dir(),
        &["twin", "-c", &twin_c, "--steps", "2500", "--json"],
    );
    // The twin waits for its controller's token: the order of starts is free.
    // The identifier signs its models with its own key from setup.sh (in
    // its bundle); the controller, run in its bundle's folder with the
    // flags setup.sh wrote there, takes only models that key signed for auv1.
    let sign = moved.join("identifier-auv1/identifier-auv1-signing.key");
    let ctl_dir = moved.join("controller-auv1");
    let trust = std::fs::read_to_string(ctl_dir.join("trust-model-key.args")).unwrap();
    assert_eq!(
        trust.trim(),
        "--trust-model-key auv1=identifier-auv1-signing.pub"
    );
    let mut ident = spawn_in(
        &std::env::temp_dir(),
        &[
            "identifier",
            "-c",
            &ident_c,
            "--sign-model-key",
            sign.to_str().unwrap(),
        ],
    );
    let mut ctl_args = vec!["controller", "-c", &ctl_c, "--json"];
    ctl_args.extend(trust.split_whitespace());
    let mut ctl = spawn_in(&ctl_dir, &ctl_args);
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

    // Another vehicle's controller, with valid credentials: its puts on
    // auv/auv1/rpm never reach auv1's twin.
    let intruder_max = twin_under_commands_from(&sec, "controller-auv2", "intruder").await;
    assert_eq!(
        intruder_max, 0.0,
        "another vehicle's controller commanded auv1 (|s| up to {intruder_max})"
    );
    // The same commands with auv1's controller identity do reach it: the
    // check above can fail.
    let controller_max = twin_under_commands_from(&sec, "controller-auv1", "controller").await;
    assert!(
        controller_max >= 39.0,
        "auv1's controller's commands did not reach the twin (|s| up to {controller_max})"
    );
    assert_eq!(interrupt(&mut router).0, Some(0));
    eprintln!(
        "secured loop: {} steps, failsafe {}, models {}; controller-auv2 max |s| {intruder_max}, controller-auv1 max |s| {controller_max}",
        twin_report["steps"], twin_report["failsafe_steps"], swaps.len()
    );
}

/// A certificate for `identity` signed by the deployment's CA with its
/// own key, valid only in 2020: `{identity}-expired.pem`.
fn expired_certificate(sec: &Secrets, identity: &str) {
    let d = &sec.dir;
    std::fs::write(d.join("index.txt"), "").unwrap();
    std::fs::write(d.join("serial"), "01\n").unwrap();
    std::fs::write(
        d.join("ca.cnf"),
        "[ca]\ndefault_ca = d\n[d]\ndatabase = index.txt\nnew_certs_dir = .\nserial = serial\n\
         default_md = sha256\npolicy = p\nunique_subject = no\n[p]\ncommonName = supplied\n",
    )
    .unwrap();
    // The extensions of setup.sh's client certificates (a version 3 one).
    std::fs::write(
        d.join("client.ext"),
        "basicConstraints = critical,CA:FALSE\n\
         keyUsage = critical,digitalSignature,keyEncipherment\n\
         extendedKeyUsage = clientAuth\n",
    )
    .unwrap();
    let run = |args: &[&str]| {
        let out = Command::new("openssl")
            .current_dir(d)
            .args(args)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "openssl {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    let key = format!("{identity}-key.pem");
    let csr = format!("{identity}.csr");
    run(&[
        "req",
        "-new",
        "-key",
        &key,
        "-subj",
        &format!("/CN={identity}"),
        "-out",
        &csr,
    ]);
    run(&[
        "ca",
        "-batch",
        "-config",
        "ca.cnf",
        "-cert",
        "ca.pem",
        "-keyfile",
        "ca-key.pem",
        "-in",
        &csr,
        "-out",
        &format!("{identity}-expired.pem"),
        "-startdate",
        "20200101000000Z",
        "-enddate",
        "20200102000000Z",
        "-extfile",
        "client.ext",
        "-notext",
    ]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clients_with_a_wrong_certificate_password_or_transport_cannot_join_and_the_router_says_why(
) {
    let _serial = SERIAL.lock().await;
    let port = free_port();
    let sec = Secrets::make("join", port);
    let other = Secrets::make("other-ca", port);
    let mut router = sec.router();

    // Control: the right credentials join.
    let ok = within(10.0, "valid client", sec.args("controller-auv1").open()).await;
    assert!(ok.is_ok(), "a valid client could not join: {:?}", ok.err());
    ok.unwrap().close().await.unwrap();

    let ca = |s: &Secrets| s.dir.join("ca.pem").to_str().unwrap().to_string();
    let ca_line = "root_ca_certificate: \"ca.pem\"".to_string();
    let pw = sec.password("controller-auv1");
    let mut seen = 0;
    let refused = |res: Result<zenoh::Session, auvtwin_node::NodeError>, what: &str| match res {
        Ok(_) => panic!("a client with {what} joined"),
        Err(e) => eprintln!("{what}: {}", auvtwin_node::chain(&e)),
    };

    // A certificate and key from another deployment's CA, with the right
    // CA to check the router and the right password: only the certificate
    // is wrong.
    let foreign = other.variant(
        "controller-auv1",
        "foreign-cert",
        &[
            (
                ca_line.clone(),
                format!("root_ca_certificate: {:?}", ca(&sec)),
            ),
            (other.password("controller-auv1"), pw.clone()),
        ],
    );
    refused(
        within(10.0, "foreign certificate", foreign.open()).await,
        "a foreign certificate",
    );
    sec.router_said(&mut seen, "invalid peer certificate: BadSignature");

    // Our own certificate, expired.
    expired_certificate(&sec, "controller-auv1");
    let expired = sec.variant(
        "controller-auv1",
        "expired",
        &[(
            "connect_certificate: \"controller-auv1.pem\"".into(),
            "connect_certificate: \"controller-auv1-expired.pem\"".into(),
        )],
    );
    refused(
        within(10.0, "expired certificate", expired.open()).await,
        "an expired certificate",
    );
    sec.router_said(&mut seen, "invalid peer certificate: certificate expired");

    // No certificate at all (a client that does not offer one).
    let none = sec.variant(
        "controller-auv1",
        "no-cert",
        &[
            ("enable_mtls: true".into(), "enable_mtls: false".into()),
            (
                "connect_private_key: \"controller-auv1-key.pem\",".into(),
                String::new(),
            ),
            (
                "connect_certificate: \"controller-auv1.pem\",".into(),
                String::new(),
            ),
        ],
    );
    refused(
        within(10.0, "no certificate", none.open()).await,
        "no certificate",
    );
    sec.router_said(&mut seen, "peer sent no certificates");

    // The client checks the router against another CA: the client refuses
    // the router's certificate and tells it so.
    let wrong_ca = sec.variant(
        "controller-auv1",
        "wrong-ca",
        &[(ca_line, format!("root_ca_certificate: {:?}", ca(&other)))],
    );
    refused(
        within(10.0, "wrong CA", wrong_ca.open()).await,
        "a CA that did not sign the router",
    );
    sec.router_said(&mut seen, "received fatal alert: DecryptError");

    // The right certificate with a wrong password, and a user the router
    // does not know.
    let wrong_pw = sec.variant(
        "controller-auv1",
        "wrong-password",
        &[(pw, "not-the-password".into())],
    );
    refused(
        within(10.0, "wrong password", wrong_pw.open()).await,
        "a wrong password",
    );
    sec.router_said(&mut seen, "Invalid password");
    let unknown = sec.variant(
        "controller-auv1",
        "unknown-user",
        &[(
            "user: \"controller-auv1\"".into(),
            "user: \"mallory\"".into(),
        )],
    );
    refused(
        within(10.0, "unknown user", unknown.open()).await,
        "an unknown user",
    );
    sec.router_said(&mut seen, "Invalid user");

    // Plain TCP to the TLS port.
    let plain = ZenohArgs {
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        mode: Some(auvtwin_node::Mode::Client),
        ..ZenohArgs::default()
    };
    refused(
        within(10.0, "plain tcp", plain.open()).await,
        "plain TCP to the TLS-only router",
    );
    sec.router_said(&mut seen, "corrupt message");
    assert_eq!(interrupt(&mut router).0, Some(0));
}

#[test]
fn setup_sh_run_again_keeps_the_ca_the_signing_key_and_every_identity_and_never_writes_elsewhere() {
    let base = std::env::temp_dir().join(format!("auvtwin-setup-again-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    std::fs::create_dir_all(&base).unwrap();
    let run = base.join("deploy");
    let out = run.to_str().unwrap();
    let (code, err) = setup(&[out, "localhost:7447", "--vehicles", "a1"]);
    assert_eq!(code, Some(0), "{err}");
    let read = |f: &str| std::fs::read(run.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
    let password = |name: &str| {
        String::from_utf8(read("router-users.txt"))
            .unwrap()
            .lines()
            .find_map(|l| l.strip_prefix(&format!("{name}:")).map(str::to_string))
            .unwrap_or_else(|| panic!("{name} in router-users.txt"))
    };
    let kept = [
        "ca-key.pem",
        "ca.pem",
        "identifier-a1-signing.key",
        "identifier-a1-signing.pub",
    ];
    let before: Vec<Vec<u8>> = kept.iter().map(|f| read(f)).collect();
    let identity = ["controller-a1.pem", "controller-a1-key.pem"];
    let id_before: Vec<Vec<u8>> = identity.iter().map(|f| read(f)).collect();
    let pw_before = password("controller-a1");

    // A vehicle added: the CA, the signing key and the existing identities
    // (key, certificate, password) kept; the new vehicle's made; the
    // router's rules list it.
    let (code, err) = setup(&[out, "localhost:7447", "--vehicles", "a1,a2"]);
    assert_eq!(code, Some(0), "{err}");
    for (f, b) in kept.iter().zip(&before) {
        assert_eq!(&read(f), b, "{f} was replaced");
    }
    for (f, b) in identity.iter().zip(&id_before) {
        assert_eq!(&read(f), b, "{f} was replaced");
    }
    assert_eq!(password("controller-a1"), pw_before);
    assert!(run.join("controller-a2.pem").exists());
    let router = String::from_utf8(read("router.json5")).unwrap();
    assert!(
        router.contains("auv/a2/rpm") && router.contains("auv/a1/rpm"),
        "{router}"
    );
    assert_eq!(
        std::fs::read(run.join("hosts/controller-a1/controller-a1-key.pem")).unwrap(),
        id_before[1],
        "the bundle carries the kept key"
    );
    // Each identifier its own signing key; a controller trusts each for
    // its vehicles only.
    assert_ne!(
        read("identifier-a2-signing.pub"),
        read("identifier-a1-signing.pub")
    );
    assert_eq!(
        String::from_utf8(read("hosts/controller-a2/trust-model-key.args")).unwrap(),
        "--trust-model-key a2=identifier-a2-signing.pub\n"
    );

    // A signing key made on the identifier's host: only its public key
    // comes in (refused while a key made here is there, never removed).
    let host_key = base.join("host-signing.key");
    let host_pub = base.join("host-signing.pub");
    for args in [
        vec![
            "genpkey",
            "-algorithm",
            "ed25519",
            "-out",
            host_key.to_str().unwrap(),
        ],
        vec![
            "pkey",
            "-in",
            host_key.to_str().unwrap(),
            "-pubout",
            "-out",
            host_pub.to_str().unwrap(),
        ],
    ] {
        assert!(Command::new("openssl")
            .args(&args)
            .status()
            .unwrap()
            .success());
    }
    let import = format!("identifier-a2={}", host_pub.display());
    let with_import = [
        out,
        "localhost:7447",
        "--vehicles",
        "a1,a2",
        "--signing-pub",
        &import,
    ];
    let (code, err) = setup(&with_import);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("identifier-a2-signing.key exists"), "{err}");
    assert!(run.join("identifier-a2-signing.key").exists());
    std::fs::remove_file(run.join("identifier-a2-signing.key")).unwrap();
    let (code, err) = setup(&with_import);
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(
        read("identifier-a2-signing.pub"),
        std::fs::read(&host_pub).unwrap()
    );
    assert!(!run
        .join("hosts/identifier-a2/identifier-a2-signing.key")
        .exists());
    assert_eq!(
        std::fs::read(run.join("hosts/controller-a2/identifier-a2-signing.pub")).unwrap(),
        std::fs::read(&host_pub).unwrap()
    );
    // Run again without the flag: the imported public key is kept.
    let (code, err) = setup(&[out, "localhost:7447", "--vehicles", "a1,a2"]);
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(
        read("identifier-a2-signing.pub"),
        std::fs::read(&host_pub).unwrap()
    );
    assert!(!run.join("identifier-a2-signing.key").exists());
    let (code, err) = setup(&[
        out,
        "localhost:7447",
        "--signing-pub",
        &format!("identifier-zz={}", host_pub.display()),
    ]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("there is no identity identifier-zz"), "{err}");

    // Revoked: in no rule, no password, no bundle, now and on later runs;
    // the name is never given again.
    let (code, err) = setup(&[
        out,
        "localhost:7447",
        "--vehicles",
        "a1,a2",
        "--revoke",
        "twin-a2",
    ]);
    assert_eq!(code, Some(0), "{err}");
    assert!(err.contains("twin-a2 is revoked"), "{err}");
    let gone = |run: &Path| {
        let router = std::fs::read_to_string(run.join("router.json5")).unwrap();
        let users = std::fs::read_to_string(run.join("router-users.txt")).unwrap();
        !router.contains("twin-a2")
            && !users.contains("twin-a2:")
            && !run.join("hosts/twin-a2").exists()
            && router.contains("twin-a1")
    };
    assert!(gone(&run));
    let (code, err) = setup(&[out, "localhost:7447", "--vehicles", "a1,a2"]);
    assert_eq!(code, Some(0), "{err}");
    assert!(gone(&run), "a later run brought the revoked identity back");
    let (code, err) = setup(&[
        out,
        "localhost:7447",
        "--vehicles",
        "a1",
        "--identity",
        "twin-a2",
        "--vehicles",
        "a2",
    ]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("twin-a2 was revoked"), "{err}");
    let (code, err) = setup(&[out, "localhost:7447", "--revoke", "twin-nobody"]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("no identity twin-nobody"), "{err}");

    // An encrypted CA key: every run that signs needs its passphrase.
    let enc = base.join("encrypted");
    let pass = base.join("ca-pass");
    std::fs::write(&pass, "a passphrase kept apart\n").unwrap();
    let (enc_s, pass_s) = (enc.to_str().unwrap(), pass.to_str().unwrap());
    let (code, err) = setup(&[enc_s, "localhost:7447", "--ca-pass-file", pass_s]);
    assert_eq!(code, Some(0), "{err}");
    let ca_key = std::fs::read_to_string(enc.join("ca-key.pem")).unwrap();
    assert!(ca_key.contains("ENCRYPTED PRIVATE KEY"), "{ca_key}");
    let (code, err) = setup(&[enc_s, "localhost:7447", "--vehicles", "auv1,auv2"]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("--ca-pass-file"), "{err}");
    let (code, err) = setup(&[
        enc_s,
        "localhost:7447",
        "--vehicles",
        "auv1,auv2",
        "--ca-pass-file",
        pass_s,
    ]);
    assert_eq!(code, Some(0), "{err}");
    let verified = Command::new("openssl")
        .args(["verify", "-CAfile", "ca.pem", "twin-auv2.pem"])
        .current_dir(&enc)
        .output()
        .unwrap();
    assert!(verified.status.success(), "{verified:?}");

    // OUT_DIR '-' is the folder named '-', not the shell's previous folder.
    let cwd = base.join("cwd");
    let elsewhere = base.join("elsewhere");
    std::fs::create_dir_all(&cwd).unwrap();
    std::fs::create_dir_all(&elsewhere).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/zenoh/setup.sh");
    let status = Command::new("sh")
        .arg(&script)
        .args(["-", "localhost:7447"])
        .current_dir(&cwd)
        .env("OLDPWD", &elsewhere)
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    assert!(cwd.join("-").join("ca.pem").exists());
    assert_eq!(
        std::fs::read_dir(&elsewhere).unwrap().count(),
        0,
        "wrote into OLDPWD"
    );
    let _ = std::fs::remove_dir_all(&base);
}

/// Runs setup.sh with `args`; (exit code, stderr).
fn setup(args: &[&str]) -> (Option<i32>, String) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/zenoh/setup.sh");
    let out = Command::new("sh").arg(&script).args(args).output().unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn setup_sh_refuses_unsafe_names_keeps_every_secret_private_and_bundles_only_what_a_host_needs() {
    // A folder whose name a shell would split or expand, and a key file
    // that was there before, readable by everyone.
    let base = std::env::temp_dir().join(format!("auvtwin setup $HOME {}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    std::fs::create_dir_all(&base).unwrap();
    use std::os::unix::fs::PermissionsExt;
    let stale = base.join("controller-b2-key.pem");
    std::fs::write(&stale, "old").unwrap();
    std::fs::set_permissions(&stale, std::fs::Permissions::from_mode(0o644)).unwrap();
    let out = base.to_str().unwrap();

    // Refused, each naming what is wrong, before anything is written.
    for (args, says) in [
        (vec!["--vehicles", "auv1;rm -rf ~"], "auv1;rm -rf ~"),
        (vec!["--vehicles", "a{1..3"], "is not closed"),
        (vec!["--vehicles", "a{3..1}"], "runs backwards"),
        (vec!["--vehicles", "a1,a1"], "listed twice"),
        (
            vec!["--identity", "boss", "--vehicles", "a1"],
            "identity 'boss'",
        ),
        (vec!["--identity", "controller-x"], "needs --vehicles"),
        (vec!["host;reboot"], "is not a host name"),
        (vec!["--mesh-router", "b=host;reboot"], "is not a host name"),
        (vec!["--mesh-router", "b c=h1"], "must be NAME=HOST[:PORT]"),
        (
            vec!["--mesh-router", "b=h1", "--mesh-router", "b=h2"],
            "listed twice",
        ),
        (vec!["--at", "b"], "must follow --identity"),
        (
            vec!["--identity", "twin-x", "--vehicles", "a1", "--at", "zz"],
            "there is no --mesh-router zz",
        ),
    ] {
        let mut all = vec![out, "localhost:7447"];
        all.extend(&args);
        let (code, err) = setup(&all);
        assert_eq!(code, Some(1), "{args:?} was not refused: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
    }
    assert!(!base.join("ca.pem").exists(), "a refused run wrote files");

    // The folder holds a file no run of setup.sh made: refused without
    // --force, nothing written.
    let (code, err) = setup(&[out, "localhost:7447"]);
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("not empty") && err.contains("--force"),
        "{err}"
    );
    assert!(!base.join("ca.pem").exists(), "a refused run wrote files");
    let (code, err) = setup(&[
        out,
        "localhost:7447",
        "--vehicles",
        "a1,b{1..2}",
        "--identity",
        "controller-west",
        "--vehicles",
        "b{1..2}",
        "--force",
    ]);
    assert_eq!(code, Some(0), "{err}");
    // One identity per role and vehicle, the fleet-wide ones, the extra one.
    for v in ["a1", "b1", "b2"] {
        for role in ["twin", "controller", "identifier"] {
            assert!(
                base.join(format!("{role}-{v}.json5")).exists(),
                "{role}-{v}"
            );
        }
    }
    for name in ["controller-west", "visualizer", "operator", "router"] {
        assert!(base.join(format!("{name}.json5")).exists(), "{name}");
    }
    // Every secret 0600 (the stale key too), the folders 0700, and no
    // config names the folder it was made in.
    let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
    let mut secrets = 0;
    let mut walk = vec![base.clone()];
    while let Some(dir) = walk.pop() {
        assert_eq!(mode(&dir), 0o700, "{}", dir.display());
        for f in std::fs::read_dir(&dir).unwrap() {
            let p = f.unwrap().path();
            if p.is_dir() {
                walk.push(p);
                continue;
            }
            let name = p.file_name().unwrap().to_str().unwrap().to_string();
            if name.ends_with("-key.pem")
                || name.ends_with(".json5")
                || name == "router-users.txt"
                || name.ends_with("-signing.key")
            {
                assert_eq!(mode(&p), 0o600, "{}", p.display());
                secrets += 1;
            }
            if name.ends_with(".json5") {
                let text = std::fs::read_to_string(&p).unwrap();
                assert!(!text.contains(out), "{} names its folder", p.display());
            }
        }
    }
    assert!(secrets > 30, "{secrets} secrets");
    assert_eq!(mode(&stale), 0o600);
    assert_ne!(std::fs::read_to_string(&stale).unwrap(), "old");
    // A host bundle has its identity's files and the CA certificate only:
    // never the CA key, nobody else's key, and the password dictionary only
    // on the router.
    for bundle in std::fs::read_dir(base.join("hosts")).unwrap() {
        let bundle = bundle.unwrap();
        let name = bundle.file_name().to_str().unwrap().to_string();
        for f in std::fs::read_dir(bundle.path()).unwrap() {
            let f = f.unwrap().file_name().to_str().unwrap().to_string();
            let own = f.starts_with(&format!("{name}."))
                || f == format!("{name}-key.pem")
                || (f == format!("{name}-signing.key") && name.starts_with("identifier-"));
            let controller = name.starts_with("controller-");
            let shared = f == "ca.pem"
                || (f == "router-users.txt" && name == "router")
                || (controller && f.starts_with("identifier-") && f.ends_with("-signing.pub"))
                || (controller && f == "trust-model-key.args");
            assert!(own || shared, "hosts/{name}/ holds {f}");
        }
    }
    // controller-west (b1, b2) trusts identifier-b1 for b1 and
    // identifier-b2 for b2, and carries no other identifier's key.
    let west = base.join("hosts/controller-west");
    assert_eq!(
        std::fs::read_to_string(west.join("trust-model-key.args")).unwrap(),
        "--trust-model-key b1=identifier-b1-signing.pub\n--trust-model-key b2=identifier-b2-signing.pub\n"
    );
    assert!(!west.join("identifier-a1-signing.pub").exists());
    let _ = std::fs::remove_dir_all(&base);
}

#[test]
fn a_listener_beyond_loopback_without_tls_is_refused_unless_insecure() {
    let port = free_port();
    let open = format!("tcp/0.0.0.0:{port}");
    // The router and a service, asked to listen on every interface.
    for args in [
        vec!["router", "-l", open.as_str()],
        vec!["twin", "-l", open.as_str(), "--steps", "10"],
    ] {
        let out = Command::new(binary()).args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
        assert!(
            err.contains(&format!("refusing to listen on {open} without TLS"))
                && err.contains("configs/zenoh/setup.sh")
                && err.contains("--insecure"),
            "{args:?}: {err}"
        );
    }
    // With --insecure the router starts, and says so.
    let mut router = Command::new(binary())
        .args(["router", "-l", open.as_str(), "--insecure"])
        .stderr(Stdio::piped())
        .spawn()
        .map(super::support::Proc::new)
        .unwrap();
    super::support::wait_stderr(&mut router, "--insecure: without TLS", 10.0);
    super::support::wait_for_port(port);
    assert_eq!(interrupt(&mut router).0, Some(0));
}

/// A secured mesh from setup.sh: a second router (`--mesh-router b=…`)
/// with its own identity connects to the main one over mutual TLS, with
/// its password; a twin placed at it (`--at b`) is commanded through the
/// mesh by its controller at the main router, and the access control still
/// holds across it: another vehicle's controller commands nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_secured_mesh_of_two_routers_carries_the_loop_and_keeps_each_identitys_rules() {
    let _serial = SERIAL.lock().await;
    let (port, port_b) = (free_port(), free_port());
    let b = format!("b=localhost:{port_b}");
    let sec = Secrets::make_with(
        "mesh",
        port,
        &[
            "--identity",
            "twin-far",
            "--vehicles",
            "auv1",
            "--at",
            "b",
            "--mesh-router",
            &b,
        ],
    );
    // Router b's bundle holds its own identity and the dictionary.
    assert_eq!(
        sec.bundle_files("router-b"),
        [
            "ca.pem",
            "router-b-key.pem",
            "router-b.json5",
            "router-b.pem",
            "router-users.txt"
        ]
    );
    let far = std::fs::read_to_string(sec.config("twin-far")).unwrap();
    assert!(
        far.contains(&format!("tls/localhost:{port_b}")),
        "twin-far is not a client of router b: {far}"
    );
    let mut main = sec.router();
    let mut router_b = sec.router_named("router-b", port_b);
    let model = super::support::fitted_model(&sec.dir);
    let mut twin = spawn_in(
        &sec.dir,
        &[
            "twin",
            "-c",
            sec.config("twin-far").to_str().unwrap(),
            "--steps",
            "2500",
            "--json",
        ],
    );
    let mut ctl = spawn_in(
        &sec.dir,
        &[
            "controller",
            "-c",
            sec.config("controller-auv1").to_str().unwrap(),
            "--model",
            model.to_str().unwrap(),
            "--json",
        ],
    );
    assert_eq!(wait_exit(&mut twin, 120.0), Some(0), "twin exit status");
    let twin_report = json_of(twin);
    assert_eq!(interrupt(&mut ctl).0, Some(0));
    let ctl_report = json_of(ctl);
    assert_eq!(twin_report["steps"], 2500);
    assert!(
        twin_report["failsafe_steps"].as_u64().unwrap() <= 5,
        "the loop across the mesh fell back to the failsafe: {twin_report}"
    );
    assert!(
        ctl_report["mpc_steps"].as_u64().unwrap() >= 2400,
        "{ctl_report}"
    );
    // Across the mesh another vehicle's controller still commands nothing;
    // auv1's own does (the check can fail).
    let intruder =
        twin_of_under_commands_from(&sec, "twin-far", "controller-auv2", "intruder").await;
    assert_eq!(
        intruder, 0.0,
        "controller-auv2 commanded auv1 across the mesh"
    );
    let own = twin_of_under_commands_from(&sec, "twin-far", "controller-auv1", "own").await;
    assert!(
        own >= 39.0,
        "auv1's controller did not reach it across the mesh ({own})"
    );
    assert_eq!(interrupt(&mut router_b).0, Some(0));
    assert_eq!(interrupt(&mut main).0, Some(0));
    eprintln!(
        "secured mesh: {} steps, failsafe {}, controller-auv2 max |s| {intruder}, controller-auv1 {own}",
        twin_report["steps"], twin_report["failsafe_steps"]
    );
}
