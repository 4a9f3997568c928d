//! Liveliness as host events.

use super::*;
/// The liveliness watches a service needs, as host events: the vehicles'
/// sources (for `'*'`), and the other instances of the service.
pub(super) async fn watch(
    session: &zenoh::Session,
    role: Role,
    vehicles: &Vehicles,
    tx: mpsc::UnboundedSender<HostEvent>,
) -> Result<Vec<zenoh::pubsub::Subscriber<()>>, NodeError> {
    let mut exprs = Vec::new();
    match vehicles {
        Vehicles::Alive(prefix) => {
            for source in Role::ALL.into_iter().filter(|r| r.is_source()) {
                exprs.push(keys::every_alive(prefix, source));
            }
            if role.has_instances() {
                exprs.push(format!("{}/**", keys::every_alive(prefix, role)));
            }
        }
        Vehicles::List(list) if role.has_instances() => {
            for v in list {
                exprs.push(format!("{}/**", keys::alive(v, role)));
            }
        }
        Vehicles::List(_) => {}
    }
    let mut subs = Vec::with_capacity(exprs.len());
    for expr in exprs {
        let tx = tx.clone();
        let sub = fleet::watch_tokens(session, &expr, move |key, up| {
            if let Some(ev) = presence(role, key, up) {
                let _ = tx.send(ev);
            }
        })
        .await
        .map_err(NodeError::zenoh("watching liveliness", expr))?;
        subs.push(sub);
    }
    Ok(subs)
}

/// The host event a token of `key` appearing (`up`) or leaving is.
pub(crate) fn presence(role: Role, key: &str, up: bool) -> Option<HostEvent> {
    let k = keys::parse(key)?;
    if k.kind != Kind::Alive {
        return None;
    }
    let v = k.vehicle.to_string();
    let mut rest = k.rest.split('/');
    let who: Role = rest.next()?.parse().ok()?;
    Some(match (who == role, rest.next(), rest.next(), up) {
        (false, None, _, true) if who.is_source() => HostEvent::SourceUp(v),
        (false, None, _, false) if who.is_source() => HostEvent::SourceDown(v),
        (true, None, _, true) => HostEvent::ActiveUp(v),
        (true, None, _, false) => HostEvent::ActiveDown(v),
        (true, Some("standby"), Some(owner), true) => HostEvent::StandbyUp {
            vehicle: v,
            owner: owner.to_string(),
        },
        (true, Some("standby"), Some(owner), false) => HostEvent::StandbyDown {
            vehicle: v,
            owner: owner.to_string(),
        },
        (true, Some("pending"), Some(owner), true) => HostEvent::PendingUp {
            vehicle: v,
            owner: owner.to_string(),
        },
        (true, Some("pending"), Some(owner), false) => HostEvent::PendingDown {
            vehicle: v,
            owner: owner.to_string(),
        },
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    pub(super) fn tokens_read_as_host_events() {
        let r = Role::Controller;
        assert_eq!(
            presence(r, "auv/a1/alive/twin", true),
            Some(HostEvent::SourceUp("a1".into()))
        );
        assert_eq!(
            presence(r, "auv/a1/alive/ros2", false),
            Some(HostEvent::SourceDown("a1".into()))
        );
        assert_eq!(
            presence(r, "auv/a1/alive/controller/pending/z3", true),
            Some(HostEvent::PendingUp {
                vehicle: "a1".into(),
                owner: "z3".into()
            })
        );
        // Another role's pending token is nothing to this one.
        assert_eq!(presence(r, "auv/a1/alive/twin/pending/z3", true), None);
        assert_eq!(
            presence(r, "auv/a1/alive/controller", true),
            Some(HostEvent::ActiveUp("a1".into()))
        );
        assert_eq!(
            presence(r, "auv/a1/alive/controller/standby/z9", false),
            Some(HostEvent::StandbyDown {
                vehicle: "a1".into(),
                owner: "z9".into()
            })
        );
        assert_eq!(presence(r, "auv/a1/alive/identifier", true), None);
        assert_eq!(presence(r, "auv/a1/state", true), None);
    }
}
