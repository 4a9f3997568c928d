//! Helpers for the integration tests in `tests/integration/` (one test binary
//! of the root package, so that it can run the built `auvtwin` binary):
//! free loopback ports, sessions with multicast off, a timeout around awaits.

use std::future::Future;
use std::net::TcpListener;
use std::time::Duration;

use auvtwin_node::ZenohArgs;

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
