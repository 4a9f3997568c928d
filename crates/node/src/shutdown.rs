//! How a service process starts and stops: the signal handlers first, then
//! the session, the service until Ctrl-C or SIGTERM, and the session closed
//! whatever the service returned.

use std::future::Future;

use crate::{NodeError, ZenohArgs};

/// Resolves on Ctrl-C or SIGTERM. The handlers are installed when this is
/// called (not when first awaited): call it before opening the session, so
/// that a signal during start-up stops the service cleanly too.
pub fn signal() -> impl Future<Output = ()> + Send + 'static {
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

/// Closes a session (its tokens go, its peers see it leave).
pub async fn close(session: zenoh::Session) -> Result<(), NodeError> {
    session.close().await.map_err(NodeError::zenoh(
        "closing the session",
        session.zid().to_string(),
    ))
}

/// Runs one service in its own session: [`signal`]'s handlers installed,
/// the session opened from `zenoh`, `service(session, stop)` run (`stop`
/// resolves on Ctrl-C or SIGTERM), the session closed even when the service
/// failed. The service's error comes first; a failure to close only when
/// the service succeeded.
pub async fn serve<T, E>(
    zenoh: &ZenohArgs,
    service: impl AsyncFnOnce(
        &zenoh::Session,
        std::pin::Pin<Box<dyn Future<Output = ()> + Send>>,
    ) -> Result<T, E>,
) -> Result<T, E>
where
    E: From<NodeError>,
{
    let stop = Box::pin(signal());
    let session = zenoh.open().await?;
    let out = service(&session, stop).await;
    let closed = close(session).await;
    let value = out?;
    closed?;
    Ok(value)
}

/// A stop signal many tasks can wait on: services started together in one
/// process (the demo in realtime, the tests) stop when it fires.
#[derive(Debug, Clone)]
pub struct Shutdown(tokio::sync::watch::Receiver<bool>);

/// Fires a [`Shutdown`].
#[derive(Debug)]
pub struct Trigger(tokio::sync::watch::Sender<bool>);

/// A trigger and the signal it fires.
pub fn shutdown_pair() -> (Trigger, Shutdown) {
    let (tx, rx) = tokio::sync::watch::channel(false);
    (Trigger(tx), Shutdown(rx))
}

impl Trigger {
    pub fn fire(&self) {
        let _ = self.0.send(true);
    }
}

impl Shutdown {
    /// Resolves once the trigger fires (or is dropped).
    pub async fn wait(mut self) {
        while !*self.0.borrow() {
            if self.0.changed().await.is_err() {
                return;
            }
        }
    }
}
