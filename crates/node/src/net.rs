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
    /// Disable multicast scouting (find peers only through --connect/--listen).
    #[arg(long)]
    pub no_multicast_scouting: bool,
}

impl ZenohArgs {
    /// A loopback-only peer: no scouting, listening on or connecting to the given endpoints.
    pub fn loopback(listen: Vec<String>, connect: Vec<String>) -> Self {
        ZenohArgs {
            listen,
            connect,
            mode: Some(Mode::Peer),
            no_multicast_scouting: true,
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
        if self.no_multicast_scouting {
            set(&mut config, "scouting/multicast/enabled", "false".into())?;
        }
        // Zenoh holds a batch back for up to this many ms while messages keep
        // arriving (its timer has 1 ms resolution, so up to ~2 ms per hop):
        // across a router that is several ms on every state and command of
        // a fleet whose ticks come in bursts. At 0 a batch goes as soon as
        // the link is free, carrying whatever queued while it was busy.
        if config
            .get_json("transport/link/tx/queue/batching/time_limit")
            .is_ok_and(|v| v == "1")
        {
            set(
                &mut config,
                "transport/link/tx/queue/batching/time_limit",
                "0".into(),
            )?;
        }
        Ok(config)
    }

    /// Opens a session with these options.
    pub async fn open(&self) -> Result<zenoh::Session, NodeError> {
        let config = self.to_config()?;
        let endpoints = format!("connect {:?}, listen {:?}", self.connect, self.listen);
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
