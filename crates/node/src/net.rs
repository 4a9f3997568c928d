//! The one Zenoh command-line block every service takes, and session set-up.

use std::path::PathBuf;

use crate::NodeError;

/// Zenoh session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Mode {
    Peer,
    Client,
    Router,
}

impl Mode {
    fn name(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
            Mode::Router => "router",
        }
    }
}

/// Zenoh options shared by every service.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ZenohArgs {
    /// A Zenoh configuration file (json5): TLS, authentication, access control, …
    #[arg(short = 'c', long = "config", value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable).
    #[arg(short = 'e', long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable).
    #[arg(short = 'l', long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Session mode (default: the config file's, else peer).
    #[arg(long, value_enum)]
    pub mode: Option<Mode>,
    /// Join Zenoh's multicast scouting (off by default: it answers and
    /// connects to whatever the LAN offers). Needs --insecure.
    #[arg(long, conflicts_with = "no_multicast_scouting")]
    pub multicast_scouting: bool,
    /// No multicast scouting: the default; kept so that older scripts run.
    #[arg(long, hide = true)]
    pub no_multicast_scouting: bool,
    /// Allow what exposes the vehicles beyond this host without TLS (warned
    /// at start): a listener or a plain-TCP connect beyond loopback,
    /// multicast scouting. Only on a network where every host may command
    /// the vehicles.
    #[arg(long)]
    pub insecure: bool,
    /// Config keys a command sets last, over the file's and the flags'
    /// (a router's admin space and statistics): key, json5 value.
    #[arg(skip)]
    pub overrides: Vec<(&'static str, String)>,
}

/// Where a peer or client with no endpoint given looks for the others: a
/// router on this host (`auvtwin router`, or rmw_zenoh's `rmw_zenohd`),
/// as a ROS 2 node on rmw_zenoh does.
pub const LOCAL_ROUTER: &str = "tcp/127.0.0.1:7447";

/// Config keys that hold file paths; a relative one is taken relative to the
/// config file's own folder, so a host's folder can be moved as a whole.
const PATH_KEYS: [&str; 9] = [
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate",
    "transport/auth/usrpwd/dictionary_file",
    "transport/auth/pubkey/public_key_file",
    "transport/auth/pubkey/private_key_file",
    "transport/auth/pubkey/known_keys_file",
];

/// Zenoh's default for the largest message it reassembles (1 GiB), and
/// ours: the largest payload of the protocol (a model, 8 MiB) and room for
/// its key and headers.
const ZENOH_DEFAULT_MAX_MESSAGE: u64 = 1 << 30;
/// Batches of the `InteractiveHigh` queue per link (Zenoh's limit: 16).
pub const LOOP_QUEUE_BATCHES: usize = 16;
pub const MAX_MESSAGE: u64 = (auvtwin_wire::MAX_PAYLOAD as u64) + (1 << 20);

/// Where a session listens by default: loopback only (Zenoh's own default
/// is every interface, tcp/[::]:0 for a peer and tcp/[::]:7447 for a
/// router). Listening elsewhere is asked for with -l or the config.
fn loopback_listen(mode: &str) -> &'static str {
    match mode {
        "router" => r#"["tcp/127.0.0.1:7447"]"#,
        "peer" => r#"["tcp/127.0.0.1:0"]"#,
        _ => "[]",
    }
}

/// Whether an endpoint (to listen on or to connect to) stays on this host,
/// or is protected by TLS (tls/, quic/), or is a local socket.
pub fn listen_is_safe(endpoint: &str) -> bool {
    let (proto, rest) = endpoint.split_once('/').unwrap_or(("", endpoint));
    match proto {
        "tls" | "quic" | "unixsock-stream" | "unixpipe" | "vsock" => return true,
        _ => {}
    }
    // Any interface binding (`#iface=…`) or other config: judged by its address.
    let address = rest.split(['#', '?']).next().unwrap_or("");
    let host = match address.rsplit_once(':') {
        Some((h, port)) if port.chars().all(|c| c.is_ascii_digit()) => h,
        _ => address,
    };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.eq_ignore_ascii_case("localhost") {
        return true;
    }
    host.parse::<std::net::IpAddr>()
        .is_ok_and(|ip| ip.is_loopback())
}

impl ZenohArgs {
    /// A loopback-only peer: no scouting, listening on or connecting to the given endpoints.
    pub fn loopback(listen: Vec<String>, connect: Vec<String>) -> Self {
        ZenohArgs {
            listen,
            connect,
            mode: Some(Mode::Peer),
            ..ZenohArgs::default()
        }
    }

    /// The Zenoh configuration these options describe.
    pub fn to_config(&self) -> Result<zenoh::Config, NodeError> {
        let mut config = match &self.config {
            Some(p) => zenoh::Config::from_file(p).map_err(|source| NodeError::Config {
                path: p.clone(),
                source,
            })?,
            None => zenoh::Config::default(),
        };
        let set = |config: &mut zenoh::Config, key: &'static str, value: String| {
            config
                .insert_json5(key, &value)
                .map_err(|source| NodeError::ConfigKey { key, value, source })
        };
        if let Some(path) = &self.config {
            let folder = path.parent().unwrap_or(std::path::Path::new(""));
            for key in PATH_KEYS {
                let Ok(text) = config.get_json(key) else {
                    continue;
                };
                let Ok(serde_json::Value::String(file)) = serde_json::from_str(&text) else {
                    continue;
                };
                if std::path::Path::new(&file).is_relative() {
                    let full = folder.join(&file);
                    let Some(full) = full.to_str() else {
                        return Err(NodeError::ConfigPath {
                            path: path.clone(),
                            key,
                            value: file,
                        });
                    };
                    set(&mut config, key, serde_json::Value::from(full).to_string())?;
                }
            }
        }
        // Endpoints given: on the command line, or by the config file (where
        // they differ from Zenoh's default).
        let given = |key: &str, flags: &[String]| {
            !flags.is_empty()
                || self.config.is_some()
                    && config.get_json(key).ok() != zenoh::Config::default().get_json(key).ok()
        };
        let listen_given = given("listen/endpoints", &self.listen);
        let connect_given = given("connect/endpoints", &self.connect);
        let list = |endpoints: &[String]| serde_json::Value::from(endpoints.to_vec()).to_string();
        if let Some(m) = self.mode {
            set(&mut config, "mode", format!("\"{}\"", m.name()))?;
        }
        if !self.connect.is_empty() {
            set(&mut config, "connect/endpoints", list(&self.connect))?;
        }
        if !self.listen.is_empty() {
            set(&mut config, "listen/endpoints", list(&self.listen))?;
        }
        // Multicast scouting only when asked (a config file's own setting
        // is overridden: the flag is the one switch, and check_exposure
        // holds it to --insecure).
        set(
            &mut config,
            "scouting/multicast/enabled",
            self.multicast_scouting.to_string(),
        )?;
        let mode = Self::mode_of(&config);
        if !listen_given && !connect_given && mode != "router" {
            // No endpoint at all: meet the others at a router on this host.
            set(
                &mut config,
                "connect/endpoints",
                list(&[LOCAL_ROUTER.to_string()]),
            )?;
        }
        if !listen_given {
            let listen = loopback_listen(&mode);
            set(&mut config, "listen/endpoints", listen.into())?;
        }
        // Zenoh's defaults this project replaces; a value a config file sets
        // otherwise is kept.
        let ours = [
            // The largest message Zenoh reassembles: the protocol's.
            (
                "transport/link/rx/max_message_size",
                ZENOH_DEFAULT_MAX_MESSAGE.to_string(),
                MAX_MESSAGE.to_string(),
            ),
            // Zenoh holds a batch back for up to this many ms while messages
            // keep arriving (its timer has 1 ms resolution, so up to ~2 ms
            // per hop): across a router that is several ms on every state and
            // command of a fleet whose ticks come in bursts. At 0 a batch goes
            // as soon as the link is free, carrying whatever queued while it
            // was busy.
            (
                "transport/link/tx/queue/batching/time_limit",
                "1".into(),
                "0".into(),
            ),
            // The loop's states and commands go at `InteractiveHigh`, `Drop`.
            // Zenoh's queue of two batches per link drops the burst of a fleet
            // catching up after the host stalled (1 ms wait for a batch): 16,
            // allocated only as a burst needs them, carry it.
            (
                "transport/link/tx/queue/size/interactive_high",
                "2".into(),
                LOOP_QUEUE_BATCHES.to_string(),
            ),
        ];
        for (key, zenoh_default, value) in ours {
            if config.get_json(key).is_ok_and(|v| v == zenoh_default) {
                set(&mut config, key, value)?;
            }
        }
        for (key, value) in &self.overrides {
            set(&mut config, key, value.clone())?;
        }
        Ok(config)
    }

    /// A config's session mode (Zenoh's default: peer).
    fn mode_of(config: &zenoh::Config) -> String {
        config
            .get_json("mode")
            .ok()
            .and_then(|m| serde_json::from_str::<String>(&m).ok())
            .unwrap_or_else(|| "peer".into())
    }

    /// The endpoints a config listens on (for its mode: `listen/endpoints`
    /// is a list, or a list per mode).
    fn listening(config: &zenoh::Config) -> Vec<String> {
        Self::endpoints(config, "listen/endpoints")
    }

    /// The endpoints of `key` (a list, or a list per mode) for the config's mode.
    fn endpoints(config: &zenoh::Config, key: &str) -> Vec<String> {
        let Ok(text) = config.get_json(key) else {
            return Vec::new();
        };
        let value = serde_json::from_str::<serde_json::Value>(&text).unwrap_or_default();
        let list = match &value {
            serde_json::Value::Object(by_mode) => by_mode.get(&Self::mode_of(config)),
            other => Some(other),
        };
        list.and_then(|l| l.as_array())
            .map(|l| {
                l.iter()
                    .filter_map(|e| e.as_str().map(str::to_string))
                    .collect()
            })
            .unwrap_or_default()
    }

    /// Refuses what would expose the vehicles beyond this host without TLS
    /// — a listen or connect endpoint outside loopback, multicast scouting —
    /// unless `--insecure` (then warns).
    pub fn check_exposure(&self, config: &zenoh::Config) -> Result<(), NodeError> {
        let listen = Self::listening(config)
            .into_iter()
            .map(|e| ("listen on", e));
        let connect = Self::endpoints(config, "connect/endpoints")
            .into_iter()
            .map(|e| ("connect to", e));
        let mut exposed: Vec<(&str, String)> = listen
            .chain(connect)
            .filter(|(_, e)| !listen_is_safe(e))
            .collect();
        if config
            .get_json("scouting/multicast/enabled")
            .ok()
            .as_deref()
            == Some("true")
        {
            exposed.push(("join", "multicast scouting".into()));
        }
        for (what, endpoint) in exposed {
            if !self.insecure {
                return Err(NodeError::Insecure { what, endpoint });
            }
            tracing::warn!(
                what,
                %endpoint,
                "--insecure: without TLS; every host that reaches it may command the vehicles"
            );
        }
        Ok(())
    }

    /// Opens a session with these options.
    pub async fn open(&self) -> Result<zenoh::Session, NodeError> {
        let config = self.to_config()?;
        self.check_exposure(&config)?;
        let endpoints = format!(
            "connect {:?}, listen {:?}",
            Self::endpoints(&config, "connect/endpoints"),
            Self::listening(&config)
        );
        zenoh::open(config)
            .await
            .map_err(|source| NodeError::Open { endpoints, source })
    }
}

/// Puts a message on a key with encoding `application/json`.
pub async fn put<T: auvtwin_wire::Message>(
    session: &zenoh::Session,
    key: &str,
    msg: &T,
) -> Result<(), NodeError> {
    let bytes = auvtwin_wire::encode(msg).map_err(|source| NodeError::Encode {
        key: key.to_string(),
        source,
    })?;
    session
        .put(key, bytes)
        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
        .await
        .map_err(NodeError::zenoh("put on", key))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_tls_and_local_sockets_are_safe_to_listen_on_and_the_rest_is_not() {
        for safe in [
            "tcp/127.0.0.1:7447",
            "tcp/127.0.0.2:0",
            "tcp/[::1]:7447",
            "tcp/localhost:7447",
            "udp/127.0.0.1:7447",
            "tls/0.0.0.0:7447",
            "quic/[::]:7447",
            "unixsock-stream//tmp/auvtwin.sock",
        ] {
            assert!(listen_is_safe(safe), "{safe}");
        }
        for open in [
            "tcp/0.0.0.0:7447",
            "tcp/[::]:0",
            "tcp/10.0.0.2:7447",
            "tcp/host-a:7447",
            "udp/0.0.0.0:7447",
            "ws/0.0.0.0:8000",
            "tcp/0.0.0.0:7447#iface=lo",
        ] {
            assert!(!listen_is_safe(open), "{open}");
        }
    }

    #[test]
    fn a_session_listens_on_loopback_unless_asked_and_refuses_an_open_address() {
        // Nothing asked: loopback, for a peer and for a router (Zenoh's own
        // default is every interface).
        let peer = ZenohArgs::default();
        let config = peer.to_config().unwrap();
        assert_eq!(ZenohArgs::listening(&config), ["tcp/127.0.0.1:0"]);
        assert!(peer.check_exposure(&config).is_ok());
        let router = ZenohArgs {
            mode: Some(Mode::Router),
            ..ZenohArgs::default()
        };
        let config = router.to_config().unwrap();
        assert_eq!(ZenohArgs::listening(&config), ["tcp/127.0.0.1:7447"]);
        // Asked for every interface without TLS: refused, naming the
        // endpoint and the recipe; allowed with --insecure.
        let mut open = ZenohArgs {
            mode: Some(Mode::Router),
            listen: vec!["tcp/0.0.0.0:7447".into()],
            ..ZenohArgs::default()
        };
        let config = open.to_config().unwrap();
        let e = open.check_exposure(&config).unwrap_err().to_string();
        assert!(
            e.contains("tcp/0.0.0.0:7447") && e.contains("setup.sh") && e.contains("--insecure"),
            "{e}"
        );
        open.insecure = true;
        assert!(open.check_exposure(&config).is_ok());
        // The largest message Zenoh reassembles is the protocol's.
        assert_eq!(
            config
                .get_json("transport/link/rx/max_message_size")
                .unwrap(),
            MAX_MESSAGE.to_string()
        );
    }

    #[test]
    fn by_default_nothing_leaves_the_host_and_the_services_meet_at_its_router() {
        let get = |c: &zenoh::Config, key: &str| c.get_json(key).unwrap();
        // No flags: no multicast scouting, a loopback listener, and the
        // local router as the meeting point (a router itself connects to
        // nothing).
        let peer = ZenohArgs::default();
        let config = peer.to_config().unwrap();
        assert_eq!(get(&config, "scouting/multicast/enabled"), "false");
        assert_eq!(
            ZenohArgs::endpoints(&config, "connect/endpoints"),
            [LOCAL_ROUTER]
        );
        assert!(peer.check_exposure(&config).is_ok());
        let router = ZenohArgs {
            mode: Some(Mode::Router),
            ..ZenohArgs::default()
        };
        let config = router.to_config().unwrap();
        assert!(ZenohArgs::endpoints(&config, "connect/endpoints").is_empty());
        assert_eq!(get(&config, "scouting/multicast/enabled"), "false");
        // An endpoint given: no default connect (a listener would connect
        // to itself on 7447).
        let listener = ZenohArgs::loopback(vec!["tcp/127.0.0.1:7447".into()], vec![]);
        let config = listener.to_config().unwrap();
        assert!(ZenohArgs::endpoints(&config, "connect/endpoints").is_empty());
        // A config file that turns multicast on does not: the flag does.
        let dir = std::env::temp_dir().join(format!("auvtwin-scout-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("z.json5");
        std::fs::write(&file, r#"{ scouting: { multicast: { enabled: true } } }"#).unwrap();
        let from_file = ZenohArgs {
            config: Some(file),
            ..ZenohArgs::default()
        };
        let config = from_file.to_config().unwrap();
        assert_eq!(get(&config, "scouting/multicast/enabled"), "false");
        let _ = std::fs::remove_dir_all(&dir);
        // Asked for: multicast scouting, or plain TCP to another host, are
        // refused without --insecure, naming what; TLS to another host is not.
        let mut scouting = ZenohArgs {
            multicast_scouting: true,
            ..ZenohArgs::default()
        };
        let config = scouting.to_config().unwrap();
        let e = scouting.check_exposure(&config).unwrap_err().to_string();
        assert!(
            e.contains("multicast scouting") && e.contains("--insecure"),
            "{e}"
        );
        scouting.insecure = true;
        assert!(scouting.check_exposure(&config).is_ok());
        let mut remote = ZenohArgs {
            mode: Some(Mode::Client),
            connect: vec!["tcp/10.0.0.2:7447".into()],
            ..ZenohArgs::default()
        };
        let config = remote.to_config().unwrap();
        let e = remote.check_exposure(&config).unwrap_err().to_string();
        assert!(e.contains("connect to tcp/10.0.0.2:7447"), "{e}");
        remote.insecure = true;
        assert!(remote.check_exposure(&config).is_ok());
        let tls = ZenohArgs {
            mode: Some(Mode::Client),
            connect: vec!["tls/host-a:7447".into()],
            ..ZenohArgs::default()
        };
        let config = tls.to_config().unwrap();
        assert!(tls.check_exposure(&config).is_ok());
    }

    #[test]
    fn the_loop_gets_unheld_batches_and_a_deep_queue_unless_a_config_file_sets_them() {
        let get = |c: &zenoh::Config, key: &str| c.get_json(key).unwrap();
        let (limit, queue) = (
            "transport/link/tx/queue/batching/time_limit",
            "transport/link/tx/queue/size/interactive_high",
        );
        let config = ZenohArgs::default().to_config().unwrap();
        assert_eq!(get(&config, limit), "0");
        assert_eq!(get(&config, queue), LOOP_QUEUE_BATCHES.to_string());
        // Other priorities keep Zenoh's default.
        assert_eq!(get(&config, "transport/link/tx/queue/size/data_low"), "2");
        // A config file's own values are kept.
        let dir = std::env::temp_dir().join(format!("auvtwin-queue-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("z.json5");
        std::fs::write(
            &file,
            r#"{ transport: { link: { tx: { queue: { size: { interactive_high: 4 },
                 batching: { time_limit: 3 } } } } } }"#,
        )
        .unwrap();
        let config = ZenohArgs {
            config: Some(file),
            ..ZenohArgs::default()
        }
        .to_config()
        .unwrap();
        assert_eq!(get(&config, queue), "4");
        assert_eq!(get(&config, limit), "3");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn relative_paths_in_a_config_are_taken_from_its_folder() {
        let dir = std::env::temp_dir().join(format!("auvtwin-net-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("twin.json5");
        std::fs::write(
            &file,
            r#"{ mode: "client", transport: { link: { tls: { root_ca_certificate: "ca.pem",
                 connect_certificate: "/etc/auvtwin/twin.pem" } } } }"#,
        )
        .unwrap();
        let args = ZenohArgs {
            config: Some(file),
            ..ZenohArgs::default()
        };
        let config = args.to_config().unwrap();
        let got = |key| serde_json::from_str::<String>(&config.get_json(key).unwrap()).unwrap();
        assert_eq!(
            got("transport/link/tls/root_ca_certificate"),
            dir.join("ca.pem").to_str().unwrap()
        );
        assert_eq!(
            got("transport/link/tls/connect_certificate"),
            "/etc/auvtwin/twin.pem"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
