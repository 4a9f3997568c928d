//! Where the traffic goes: a router's puts per session (per link), read
//! from its admin space (`@/{zid}/router?_stats=true`), for a router
//! started with statistics (`auvtwin router --stats-key EXPR`).

use std::time::Duration;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::NodeError;

/// The config a router needs for its traffic to be read: its admin space
/// (read only) and a per-key count for each expression of `keys`.
pub fn router_overrides(keys: &[String]) -> Result<Vec<(&'static str, String)>, NodeError> {
    for k in keys {
        zenoh::key_expr::OwnedKeyExpr::autocanonize(k.clone()).map_err(|source| {
            NodeError::StatsKey {
                key: k.clone(),
                source,
            }
        })?;
    }
    let filters: Vec<Value> = keys
        .iter()
        .map(|k| serde_json::json!({ "key": k }))
        .collect();
    Ok(vec![
        ("adminspace/enabled", "true".into()),
        ("adminspace/permissions/read", "true".into()),
        ("adminspace/permissions/write", "false".into()),
        ("stats/filters", Value::from(filters).to_string()),
    ])
}

/// Puts and bytes one way (`tx`: the router sent them on this session).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Flow {
    pub tx_puts: u64,
    pub rx_puts: u64,
}

/// The puts of keys matching one `--stats-key` expression on a session.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct KeyFlow {
    pub key: String,
    #[serde(flatten)]
    pub flow: Flow,
}

/// One link of a session, as the router sees it: its own end, the other.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Link {
    pub src: String,
    pub dst: String,
}

/// One session of a router: a client, a peer or another router.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SessionTraffic {
    /// The other end's Zenoh id.
    pub peer: String,
    /// `client`, `peer` or `router`.
    pub whatami: String,
    pub links: Vec<Link>,
    /// User puts (the admin space's own are not counted).
    #[serde(flatten)]
    pub puts: Flow,
    pub by_key: Vec<KeyFlow>,
}

impl SessionTraffic {
    /// The flow of keys matching `key` (a `--stats-key` expression).
    pub fn key(&self, key: &str) -> Flow {
        self.by_key
            .iter()
            .find(|k| k.key == key)
            .map_or(Flow::default(), |k| k.flow)
    }
}

/// A router's traffic.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RouterTraffic {
    pub zid: String,
    pub sessions: Vec<SessionTraffic>,
}

impl RouterTraffic {
    /// The session with the router (or client) whose id is `peer`.
    pub fn session(&self, peer: &str) -> Option<&SessionTraffic> {
        self.sessions.iter().find(|s| s.peer == peer)
    }

    /// Whether a link of this router has its own end on `endpoint`
    /// (`tcp/127.0.0.1:7447`): it accepted a session there.
    pub fn accepted_on(&self, endpoint: &str) -> bool {
        self.sessions
            .iter()
            .any(|s| s.links.iter().any(|l| l.src == endpoint))
    }
}

/// The user count of a `{admin, user}` figure (or a plain number).
fn user(stats: &Value, field: &str) -> u64 {
    match stats.get(field) {
        Some(Value::Object(o)) => o.get("user").and_then(Value::as_u64).unwrap_or(0),
        Some(v) => v.as_u64().unwrap_or(0),
        None => 0,
    }
}

fn flow(stats: &Value) -> Flow {
    Flow {
        tx_puts: user(stats, "tx_z_put_msgs"),
        rx_puts: user(stats, "rx_z_put_msgs"),
    }
}

/// Reads one reply of a router's admin space.
pub fn parse_router(key: &str, json: &Value) -> Result<RouterTraffic, NodeError> {
    let bad = |why: &str| NodeError::AdminReply {
        key: key.to_string(),
        why: why.to_string(),
    };
    let zid = json
        .get("zid")
        .and_then(Value::as_str)
        .ok_or_else(|| bad("no zid"))?
        .to_string();
    let sessions = json
        .get("sessions")
        .and_then(Value::as_array)
        .ok_or_else(|| bad("no sessions"))?;
    let mut out = Vec::new();
    for s in sessions {
        let stats = s.get("stats").ok_or_else(|| {
            bad("a session without statistics (the router was started without them)")
        })?;
        let text = |f: &str| s.get(f).and_then(Value::as_str).unwrap_or("").to_string();
        let by_key = s
            .get("stats_filtered")
            .and_then(Value::as_array)
            .map(|a| {
                a.iter()
                    .map(|e| KeyFlow {
                        key: e.get("key").and_then(Value::as_str).unwrap_or("").into(),
                        flow: e.get("stats").map_or(Flow::default(), flow),
                    })
                    .collect()
            })
            .unwrap_or_default();
        let links = s
            .get("links")
            .and_then(Value::as_array)
            .map(|a| {
                a.iter()
                    .map(|l| {
                        let end = |f: &str| l.get(f).and_then(Value::as_str).unwrap_or("").into();
                        Link {
                            src: end("src"),
                            dst: end("dst"),
                        }
                    })
                    .collect()
            })
            .unwrap_or_default();
        out.push(SessionTraffic {
            peer: text("peer"),
            whatami: text("whatami"),
            links,
            puts: flow(stats),
            by_key,
        });
    }
    out.sort_by(|a, b| a.peer.cmp(&b.peer));
    Ok(RouterTraffic { zid, sessions: out })
}

/// Every router's traffic that answers `session` within `timeout`
/// (routers of a mesh answer through it), sorted by id.
pub async fn routers(
    session: &zenoh::Session,
    timeout: Duration,
) -> Result<Vec<RouterTraffic>, NodeError> {
    let key = "@/*/router?_stats=true";
    let replies = session
        .get(key)
        .timeout(timeout)
        .await
        .map_err(NodeError::zenoh("querying", key))?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        let Ok(sample) = reply.result() else { continue };
        let bytes = sample.payload().to_bytes();
        let at = sample.key_expr().as_str();
        let json: Value = serde_json::from_slice(&bytes).map_err(|e| NodeError::AdminReply {
            key: at.to_string(),
            why: format!("not JSON: {e}"),
        })?;
        out.push(parse_router(at, &json)?);
    }
    out.sort_by(|a, b| a.zid.cmp(&b.zid));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reply_reads_back_per_session_and_per_key() {
        let json = serde_json::json!({
            "zid": "aa",
            "sessions": [
                {"peer": "c2", "whatami": "client", "links": [{"src": "x", "dst": "tcp/127.0.0.1:5"}],
                 "stats": {"tx_z_put_msgs": {"admin": 3, "user": 40}, "rx_z_put_msgs": {"admin": 0, "user": 7}},
                 "stats_filtered": [{"key": "auv/a$*/**", "stats": {"tx_z_put_msgs": {"admin": 0, "user": 40}, "rx_z_put_msgs": {"admin": 0, "user": 0}}}]},
                {"peer": "b1", "whatami": "router", "links": [], "stats": {}}
            ]
        });
        let r = parse_router("@/aa/router", &json).unwrap();
        assert_eq!(r.zid, "aa");
        assert_eq!(r.sessions[0].peer, "b1");
        let c = r.session("c2").unwrap();
        assert_eq!(
            c.puts,
            Flow {
                tx_puts: 40,
                rx_puts: 7
            }
        );
        assert_eq!(c.key("auv/a$*/**").tx_puts, 40);
        assert_eq!(c.key("auv/b$*/**"), Flow::default());
        assert_eq!(c.links[0].dst, "tcp/127.0.0.1:5");
        assert!(r.accepted_on("x") && !r.accepted_on("tcp/127.0.0.1:5"));
    }

    #[test]
    fn a_router_without_statistics_says_so() {
        let json =
            serde_json::json!({"zid": "aa", "sessions": [{"peer": "c2", "whatami": "client"}]});
        let e = parse_router("@/aa/router", &json).unwrap_err().to_string();
        assert!(
            e.contains("without statistics") && e.contains("@/aa/router"),
            "{e}"
        );
    }

    #[test]
    fn a_bad_stats_key_is_named() {
        let e = router_overrides(&["auv/**/a/**/#".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("auv/**/a/**/#"), "{e}");
    }
}
