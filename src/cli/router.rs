//! `auvtwin router`: a Zenoh router, no zenohd needed.

use anyhow::Result;
use auvtwin_node::ZenohArgs;
use clap::Args;

#[derive(Args, Debug)]
pub struct RouterArgs {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// Count the puts of keys matching this expression on each session
    /// (repeatable), beside every session's total, and answer
    /// `@/{zid}/router?_stats=true` with them (`auvtwin traffic` reads
    /// them): e.g. `--stats-key 'auv/a$*/**'` for the vehicles a….
    #[arg(long, value_name = "EXPR")]
    pub stats_key: Vec<String>,
    /// Answer `@/{zid}/router?_stats=true` with each session's puts (no
    /// per-key counts): the admin space, read only.
    #[arg(long)]
    pub stats: bool,
}

pub async fn run(mut a: RouterArgs) -> Result<()> {
    if a.zenoh.mode.is_none() {
        a.zenoh.mode = Some(auvtwin_node::net::Mode::Router);
    }
    if a.stats || !a.stats_key.is_empty() {
        a.zenoh
            .overrides
            .extend(auvtwin_node::traffic::router_overrides(&a.stats_key)?);
    }
    let listen = a.zenoh.listen.clone();
    auvtwin_node::serve(&a.zenoh, async |session, stop| {
        let zid = session.zid();
        tracing::info!(%zid, ?listen, stats_keys = ?a.stats_key, "router running");
        eprintln!("auvtwin router {zid} running (Ctrl-C to stop)");
        stop.await;
        Ok::<(), auvtwin_node::NodeError>(())
    })
    .await?;
    Ok(())
}
