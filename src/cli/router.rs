//! `auvtwin router`: a Zenoh router, no zenohd needed.

use anyhow::Result;
use auvtwin_node::ZenohArgs;
use clap::Args;

#[derive(Args, Debug)]
pub struct RouterArgs {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

pub async fn run(mut a: RouterArgs) -> Result<()> {
    if a.zenoh.mode.is_none() {
        a.zenoh.mode = Some(auvtwin_node::net::Mode::Router);
    }
    let listen = a.zenoh.listen.clone();
    auvtwin_node::serve(&a.zenoh, async |session, stop| {
        let zid = session.zid();
        tracing::info!(%zid, ?listen, "router running");
        eprintln!("auvtwin router {zid} running (Ctrl-C to stop)");
        stop.await;
        Ok::<(), auvtwin_node::NodeError>(())
    })
    .await?;
    Ok(())
}
