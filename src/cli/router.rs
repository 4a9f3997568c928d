//! `auvtwin router`: a Zenoh router, no zenohd needed.

use anyhow::Result;
use auvtwin_protocol::ZenohArgs;
use clap::Args;

#[derive(Args, Debug)]
pub struct RouterArgs {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

pub async fn run(mut a: RouterArgs) -> Result<()> {
    let stop = super::ctrl_c();
    if a.zenoh.mode.is_none() {
        a.zenoh.mode = Some(auvtwin_protocol::net::Mode::Router);
    }
    let session = a.zenoh.open().await?;
    let zid = session.zid();
    tracing::info!(%zid, listen = ?a.zenoh.listen, "router running");
    eprintln!("auvtwin router {zid} running (Ctrl-C to stop)");
    stop.await;
    super::close(session).await
}
