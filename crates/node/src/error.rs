//! The one error of the node layer: what was being done, on which key or
//! file, and Zenoh's own error as the cause (`source()`), never flattened
//! into a string.

use std::path::PathBuf;

use auvtwin_wire::{EncodeError, VehicleError};

/// A Zenoh operation or a service option that failed.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    #[error("reading Zenoh config {}", path.display())]
    Config {
        path: PathBuf,
        #[source]
        source: zenoh::Error,
    },
    #[error("setting Zenoh {key} = {value}")]
    ConfigKey {
        key: &'static str,
        value: String,
        #[source]
        source: zenoh::Error,
    },
    #[error("opening the Zenoh session ({endpoints})")]
    Open {
        endpoints: String,
        #[source]
        source: zenoh::Error,
    },
    /// Declaring a key, publisher, subscriber, queryable or token, or a put.
    #[error("{what} {key}")]
    Zenoh {
        what: &'static str,
        key: String,
        #[source]
        source: zenoh::Error,
    },
    #[error("encoding for {key}")]
    Encode {
        key: String,
        #[source]
        source: EncodeError,
    },
    #[error("starting the thread {name}")]
    Thread {
        name: String,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "refusing to {what} {endpoint} without TLS: any host that reaches it could \
         command the vehicles. Use the secured recipe (configs/zenoh/setup.sh, \
         docs/SECURITY.md), stay on loopback, or give --insecure on a network you trust"
    )]
    Insecure {
        what: &'static str,
        endpoint: String,
    },
    #[error("Zenoh config {}: {key} = {value:?} is not a file path", path.display())]
    ConfigPath {
        path: PathBuf,
        key: &'static str,
        value: String,
    },
    #[error("{flag}")]
    Vehicles {
        flag: &'static str,
        #[source]
        source: VehicleError,
    },
    #[error("router statistics key {key:?} is not a key expression")]
    StatsKey {
        key: String,
        #[source]
        source: zenoh::Error,
    },
    #[error("the admin-space reply on {key}: {why}")]
    AdminReply { key: String, why: String },
    /// A service could not make a vehicle's core (its history, its start
    /// model): the service's own error, kept as the cause.
    #[error("{role} for vehicle {vehicle}")]
    Vehicle {
        role: auvtwin_wire::Role,
        vehicle: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

impl NodeError {
    /// The mapper of a failed Zenoh call: `what` was done on `key`.
    pub fn zenoh(what: &'static str, key: impl Into<String>) -> impl FnOnce(zenoh::Error) -> Self {
        let key = key.into();
        move |source| NodeError::Zenoh { what, key, source }
    }
}

/// An error and its causes on one line, `outer: cause: cause`, for logs.
pub use auvtwin_wire::error_chain as chain;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_zenoh_failure_keeps_its_cause() {
        let cause: zenoh::Error = "link refused".into();
        let e = NodeError::zenoh("declaring the publisher", "auv/auv1/rpm")(cause);
        assert_eq!(e.to_string(), "declaring the publisher auv/auv1/rpm");
        let source = std::error::Error::source(&e).expect("a cause");
        assert_eq!(source.to_string(), "link refused");
        assert_eq!(
            chain(&e),
            "declaring the publisher auv/auv1/rpm: link refused"
        );
    }

    #[test]
    fn a_bad_vehicle_flag_names_the_flag_and_the_value() {
        let e = crate::VehicleArgs {
            vehicle: None,
            vehicles: Some("auv{3..1}".into()),
        }
        .resolve()
        .unwrap_err();
        let text = chain(&e);
        assert!(text.starts_with("--vehicles: "), "{text}");
        assert!(
            text.contains("auv{3..1}") || text.contains("3..1"),
            "{text}"
        );
    }
}
