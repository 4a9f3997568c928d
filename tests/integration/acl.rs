//! The router's access control and resource limits, case by case: every
//! identity of a `setup.sh` deployment tries every kind of message on every
//! key of three vehicles, and a listener with full read rights (a second
//! visualizer session) sees exactly what the rule table allows.

use std::collections::BTreeSet;
use std::sync::{Arc, Mutex};

use zenoh::Wait;

use super::security::Secrets;
use super::support::{free_port, interrupt, within, Duration, Instant, SERIAL};

const IDENTITIES: [&str; 6] = [
    "twin-auv1",
    "controller-auv1",
    "identifier-auv1",
    "controller-fleet",
    "visualizer",
    "operator",
];
const VEHICLES: [&str; 3] = ["auv1", "auv2", "auv3"];
/// Every key of a vehicle, after `auv/{v}/`.
const KEYS: [&str; 11] = [
    "state",
    "rpm",
    "reference",
    "model",
    "model/held",
    "drift",
    "health",
    "status/twin",
    "status/controller",
    "status/identifier",
    "status/visualizer",
];
const ROLES: [&str; 4] = ["twin", "controller", "identifier", "visualizer"];

/// The rule table of docs/SECURITY.md, written here apart from setup.sh:
/// an identity's role and the vehicles it serves (None: every vehicle of
/// the deployment, which is [`VEHICLES`]).
fn identity(name: &str) -> (&'static str, Option<&'static [&'static str]>) {
    match name {
        "twin-auv1" => ("twin", Some(&["auv1"])),
        "controller-auv1" => ("controller", Some(&["auv1"])),
        "identifier-auv1" => ("identifier", Some(&["auv1"])),
        "controller-fleet" => ("controller", Some(&["auv2", "auv3"])),
        "visualizer" => ("visualizer", None),
        "operator" => ("operator", None),
        _ => unreachable!("{name}"),
    }
}

fn serves(name: &str, v: &str) -> bool {
    identity(name).1.is_none_or(|l| l.contains(&v))
}

/// The keys (after `auv/{v}/`) a role may put on, or reply on.
fn own_keys(role: &str, reply: bool) -> &'static [&'static str] {
    match (role, reply) {
        ("twin", false) => &["state", "status/twin"],
        ("controller", false) => &["rpm", "status/controller"],
        ("controller", true) => &["model/held"],
        ("identifier", false) => &["model", "drift", "health", "status/identifier"],
        ("identifier", true) => &["model"],
        ("visualizer", false) => &["status/visualizer"],
        ("operator", false) => &["reference"],
        _ => &[],
    }
}

fn may_put(name: &str, v: &str, key: &str) -> bool {
    own_keys(identity(name).0, false).contains(&key) && serves(name, v)
}

fn may_reply(name: &str, v: &str, key: &str) -> bool {
    own_keys(identity(name).0, true).contains(&key) && serves(name, v)
}

/// Whether `name` may subscribe to, query and receive `v`'s data: a
/// vehicle-bound identity its own vehicles only, the visualizer and the
/// operator every vehicle.
fn may_read(name: &str, v: &str) -> bool {
    serves(name, v)
}

/// Whether `name` may subscribe or query with a wildcard over vehicles
/// (`auv/*/…`, `auv/**`).
fn reads_the_fleet(name: &str) -> bool {
    identity(name).1.is_none()
}

fn may_token(name: &str, v: &str, token_role: &str) -> bool {
    let (role, _) = identity(name);
    role != "operator" && role == token_role && serves(name, v)
}

#[test]
fn the_rule_table_has_the_cases_the_review_named() {
    assert!(!may_put("controller-auv1", "auv2", "rpm"));
    assert!(!may_put("twin-auv1", "auv2", "state"));
    assert!(!may_put("controller-auv1", "auv1", "model"));
    assert!(!may_reply("controller-auv1", "auv1", "model"));
    assert!(may_reply("controller-auv1", "auv1", "model/held"));
    assert!(!may_token("visualizer", "auv1", "controller"));
    for key in KEYS {
        assert_eq!(
            may_put("visualizer", "auv1", key),
            key == "status/visualizer"
        );
    }
    assert!(
        may_put("controller-fleet", "auv3", "rpm") && !may_put("controller-fleet", "auv1", "rpm")
    );
    assert!(!may_read("controller-auv1", "auv2") && !may_read("twin-auv1", "auv3"));
    assert!(may_read("controller-fleet", "auv2") && !may_read("controller-fleet", "auv1"));
    assert!(reads_the_fleet("visualizer") && !reads_the_fleet("controller-fleet"));
}

/// What the listener saw: (sender, vehicle, key) per kind of message.
#[derive(Default)]
struct Seen {
    puts: BTreeSet<(String, String, String)>,
    deletes: Vec<String>,
    wildcard: Vec<String>,
    markers: BTreeSet<String>,
}

/// `auv/{v}/{key}` → (v, key).
fn split(k: &str) -> Option<(String, String)> {
    let rest = k.strip_prefix("auv/")?;
    let (v, key) = rest.split_once('/')?;
    Some((v.to_string(), key.to_string()))
}

/// Waits up to `secs` for `cond`, polling.
async fn until(secs: f64, what: &str, cond: impl Fn() -> bool) {
    let t0 = Instant::now();
    while !cond() {
        assert!(
            t0.elapsed().as_secs_f64() < secs,
            "timed out waiting for {what}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_identity_may_do_exactly_what_the_rule_table_allows_on_every_key() {
    let _serial = SERIAL.lock().await;
    let port = free_port();
    let sec = Secrets::make("acl", port);
    let mut router = sec.router();

    // The listener: a visualizer session (reads everything).
    let listener = within(10.0, "listener", sec.args("visualizer").open())
        .await
        .expect("the listener joins");
    let seen = Arc::new(Mutex::new(Seen::default()));
    let s2 = seen.clone();
    let _sub = listener
        .declare_subscriber("auv/**")
        .callback(move |sample| {
            let from = sample
                .attachment()
                .and_then(|a| a.try_to_string().ok().map(|s| s.into_owned()))
                .unwrap_or_default();
            let key = sample.key_expr().as_str().to_string();
            let mut seen = s2.lock().unwrap();
            match sample.kind() {
                zenoh::sample::SampleKind::Delete => seen.deletes.push(format!("{from} {key}")),
                zenoh::sample::SampleKind::Put => {
                    let body = sample.payload().try_to_string().unwrap_or_default();
                    if let Some(who) = body.strip_prefix("wild|") {
                        seen.wildcard.push(format!("{who} {key}"));
                    } else if let Some(who) = body.strip_prefix("done|") {
                        seen.markers.insert(who.to_string());
                    } else if let (Some(who), Some((v, k))) =
                        (body.strip_prefix("put|"), split(&key))
                    {
                        seen.puts.insert((who.to_string(), v, k));
                    }
                }
            }
        })
        .await
        .unwrap();
    let mut senders = Vec::new();
    for name in IDENTITIES {
        let s = within(10.0, name, sec.args(name).open())
            .await
            .unwrap_or_else(|e| panic!("{name} joins: {e}"));
        senders.push((name, s));
    }
    // Let the listener's subscription reach every sender's router link.
    tokio::time::sleep(Duration::from_millis(300)).await;

    // Puts, deletes and wildcard puts on every key, then a marker on a key
    // the identity may put on (one link is in order: once the marker is
    // here, everything the router let through before it is too).
    let mut expected = BTreeSet::new();
    for (name, s) in &senders {
        for v in VEHICLES {
            for key in KEYS {
                let k = format!("auv/{v}/{key}");
                s.put(&k, format!("put|{name}")).await.unwrap();
                s.delete(&k).attachment(name.to_string()).await.unwrap();
                if may_put(name, v, key) {
                    expected.insert((name.to_string(), v.to_string(), key.to_string()));
                }
            }
        }
        for key in KEYS.iter().chain(&["**"]) {
            // A client may refuse to send a wildcard put itself; either way
            // it must never arrive.
            let _ = s.put(format!("auv/*/{key}"), format!("wild|{name}")).await;
        }
        s.put("auv/**", format!("wild|{name}")).await.ok();
        let (v, key) = VEHICLES
            .iter()
            .flat_map(|v| KEYS.iter().map(move |k| (*v, *k)))
            .find(|(v, k)| may_put(name, v, k))
            .expect("every identity may put somewhere");
        // Past the router's put-rate window of that key (statuses,
        // references: 50 ms), so the marker is not dropped for its rate.
        tokio::time::sleep(Duration::from_millis(100)).await;
        s.put(format!("auv/{v}/{key}"), format!("done|{name}"))
            .await
            .unwrap();
    }
    until(10.0, "every sender's marker", || {
        seen.lock().unwrap().markers.len() == IDENTITIES.len()
    })
    .await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    {
        let seen = seen.lock().unwrap();
        let missing: Vec<_> = expected.difference(&seen.puts).collect();
        let extra: Vec<_> = seen.puts.difference(&expected).collect();
        assert!(
            missing.is_empty() && extra.is_empty(),
            "puts allowed but not delivered: {missing:?}; denied but delivered: {extra:?}"
        );
        assert!(
            seen.deletes.is_empty(),
            "deletes got through: {:?}",
            seen.deletes
        );
        assert!(
            seen.wildcard.is_empty(),
            "wildcard puts got through: {:?}",
            seen.wildcard
        );
        eprintln!(
            "acl puts: {} allowed delivered, {} denied dropped, {} deletes and {} wildcard puts dropped",
            expected.len(),
            IDENTITIES.len() * VEHICLES.len() * KEYS.len() - expected.len(),
            IDENTITIES.len() * VEHICLES.len() * KEYS.len(),
            IDENTITIES.len() * (KEYS.len() + 2)
        );
    }

    // Reading: every identity subscribes to each vehicle's keys and to
    // wildcards over vehicles; a second visualizer session puts on each
    // vehicle's visualizer status. Each subscription receives exactly the
    // vehicles its identity may read.
    type Got = Arc<Mutex<BTreeSet<(String, String, String)>>>;
    let got: Got = Arc::default();
    let mut subs = Vec::new();
    let mut exprs: Vec<String> = VEHICLES.iter().map(|v| format!("auv/{v}/**")).collect();
    exprs.push("auv/*/status/visualizer".into());
    exprs.push("auv/**".into());
    for (name, s) in &senders {
        for expr in &exprs {
            let (got, who, declared) = (got.clone(), name.to_string(), expr.clone());
            let sub = s
                .declare_subscriber(expr)
                .callback(move |sample| {
                    let body = sample.payload().try_to_string().unwrap_or_default();
                    if let Some(v) = body.strip_prefix("read|") {
                        got.lock()
                            .unwrap()
                            .insert((who.clone(), declared.clone(), v.to_string()));
                    }
                })
                .await
                .unwrap();
            subs.push(sub);
        }
    }
    let writer = within(10.0, "writer", sec.args("visualizer").open())
        .await
        .expect("a second visualizer session joins");
    // `expected`: what each subscription must receive; `allowed`: what it
    // may. A wildcard subscription of a vehicle-bound identity is dropped
    // at the router, but its session hands it the samples its own
    // vehicles' subscriptions bring (Zenoh delivers a sample to every
    // matching subscriber of the session): those, and nothing else.
    let mut expected = BTreeSet::new();
    let mut allowed = BTreeSet::new();
    for (name, _) in &senders {
        for expr in &exprs {
            for v in VEHICLES {
                let wildcard = matches!(
                    expr.strip_prefix("auv/").and_then(|e| e.split('/').next()),
                    Some("*" | "**")
                );
                let key = (name.to_string(), expr.clone(), v.to_string());
                if wildcard {
                    if reads_the_fleet(name) {
                        expected.insert(key.clone());
                    }
                    if may_read(name, v) {
                        allowed.insert(key);
                    }
                } else if expr == &format!("auv/{v}/**") && may_read(name, v) {
                    expected.insert(key.clone());
                    allowed.insert(key);
                }
            }
        }
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    // Put until the allowed subscriptions have it all (a subscription
    // reaches the router's links a little after it is declared), then once
    // more and a pause for anything denied to show up.
    let t0 = Instant::now();
    while !expected.is_subset(&got.lock().unwrap()) {
        assert!(
            t0.elapsed().as_secs_f64() < 10.0,
            "allowed reads missing: {:?}",
            expected
                .difference(&got.lock().unwrap())
                .collect::<Vec<_>>()
        );
        for v in VEHICLES {
            writer
                .put(format!("auv/{v}/status/visualizer"), format!("read|{v}"))
                .await
                .unwrap();
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    {
        let got = got.lock().unwrap();
        let extra: Vec<_> = got.difference(&allowed).collect();
        assert!(extra.is_empty(), "reads denied but delivered: {extra:?}");
        eprintln!(
            "acl reads: {} allowed delivered, {} denied unseen",
            expected.len(),
            senders.len() * exprs.len() * VEHICLES.len() - allowed.len()
        );
    }
    drop(subs);
    // The router takes at most 20 statuses a second per vehicle from one
    // client link: of a burst of 50, about one per 50 ms of the burst
    // arrives.
    let bursts = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let b2 = bursts.clone();
    let _count = listener
        .declare_subscriber("auv/auv1/status/visualizer")
        .callback(move |sample| {
            let body = sample.payload().try_to_string().unwrap_or_default();
            if body.starts_with("burst|") {
                b2.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
        })
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let t0 = Instant::now();
    for i in 0..50 {
        writer
            .put("auv/auv1/status/visualizer", format!("burst|{i}"))
            .await
            .unwrap();
    }
    let sent_in = t0.elapsed().as_secs_f64();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let arrived = bursts.load(std::sync::atomic::Ordering::Relaxed);
    let bound = 2 + (sent_in / 0.05) as usize;
    assert!(
        (1..=bound).contains(&arrived) && arrived < 50,
        "{arrived} of 50 statuses put in {sent_in:.3} s arrived (at most {bound})"
    );
    eprintln!("acl put rate: {arrived} of a burst of 50 statuses arrived");
    writer.close().await.unwrap();

    // Replies: every identity declares model queryables for every vehicle
    // and answers any query on all of the vehicle's reply-able keys.
    let mut queryables = Vec::new();
    for (name, s) in &senders {
        for v in VEHICLES {
            for declared in ["model", "model/held"] {
                let (who, v) = (name.to_string(), v.to_string());
                let q = s
                    .declare_queryable(format!("auv/{v}/{declared}"))
                    .callback(move |query| {
                        for key in ["model", "model/held", "state"] {
                            let _ = query
                                .reply(format!("auv/{v}/{key}"), format!("reply|{who}"))
                                .wait();
                        }
                    })
                    .await
                    .unwrap();
                queryables.push(q);
            }
        }
    }
    let mut expected = BTreeSet::new();
    for name in IDENTITIES {
        for v in VEHICLES {
            for key in ["model", "model/held", "state"] {
                if may_reply(name, v, key) {
                    expected.insert((name.to_string(), v.to_string(), key.to_string()));
                }
            }
        }
    }
    // Asked again until every allowed answer is there (the queryables
    // reach the router's links a little after they are declared; a loaded
    // machine takes longer), then compared whole.
    let mut replies = BTreeSet::new();
    let t0 = Instant::now();
    loop {
        tokio::time::sleep(Duration::from_millis(300)).await;
        for v in VEHICLES {
            let got = listener
                .get(format!("auv/{v}/**"))
                .target(zenoh::query::QueryTarget::All)
                .timeout(Duration::from_millis(1500))
                .await
                .unwrap();
            while let Ok(reply) = got.recv_async().await {
                if let Ok(sample) = reply.result() {
                    let body = sample.payload().try_to_string().unwrap_or_default();
                    if let (Some(who), Some((v, k))) = (
                        body.strip_prefix("reply|"),
                        split(sample.key_expr().as_str()),
                    ) {
                        replies.insert((who.to_string(), v, k));
                    }
                }
            }
        }
        if expected.is_subset(&replies) || t0.elapsed() > Duration::from_secs(10) {
            break;
        }
    }
    assert_eq!(
        replies, expected,
        "replies delivered (left) and allowed (right) differ"
    );
    // Every identity queries each vehicle's model keys: it hears every
    // other identity allowed to answer there, on the vehicles it may read,
    // and nothing on the others (all asked first, then the answers read: a
    // denied query waits out its timeout).
    let mut asked = Vec::new();
    for (name, s) in &senders {
        for v in VEHICLES {
            let got = s
                .get(format!("auv/{v}/model/**"))
                .target(zenoh::query::QueryTarget::All)
                // Not its own queryables (each sender declared some above).
                .allowed_destination(zenoh::sample::Locality::Remote)
                .timeout(Duration::from_millis(1500))
                .await
                .unwrap();
            asked.push((*name, v, got));
        }
    }
    let mut from = BTreeSet::new();
    let mut want = BTreeSet::new();
    for (name, v, got) in asked {
        while let Ok(reply) = got.recv_async().await {
            if let Ok(sample) = reply.result() {
                let body = sample.payload().try_to_string().unwrap().into_owned();
                if let Some(who) = body.strip_prefix("reply|") {
                    from.insert((
                        name,
                        who.to_string(),
                        sample.key_expr().as_str().to_string(),
                    ));
                }
            }
        }
        for a in IDENTITIES.iter().filter(|a| **a != name) {
            for k in ["model", "model/held"] {
                if may_read(name, v) && may_reply(a, v, k) {
                    want.insert((name, a.to_string(), format!("auv/{v}/{k}")));
                }
            }
        }
    }
    assert_eq!(
        from, want,
        "queries: answered (left), allowed (right), as (asker, answerer, key)"
    );
    // The router takes at most 20 queries a second per vehicle from one
    // client: of a burst of 20 from the operator, about one per 50 ms of
    // the burst is answered.
    let (_, operator) = senders.iter().find(|(n, _)| *n == "operator").unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    let t0 = Instant::now();
    let mut burst = Vec::new();
    for _ in 0..20 {
        burst.push(
            operator
                .get("auv/auv2/model/held")
                .allowed_destination(zenoh::sample::Locality::Remote)
                .timeout(Duration::from_millis(1000))
                .await
                .unwrap(),
        );
    }
    let sent_in = t0.elapsed().as_secs_f64();
    let mut answered = 0;
    for got in burst {
        let mut any = false;
        while let Ok(reply) = got.recv_async().await {
            any |= reply.result().is_ok();
        }
        answered += usize::from(any);
    }
    let bound = 2 + (sent_in / 0.05) as usize;
    assert!(
        (1..=bound).contains(&answered) && answered < 20,
        "{answered} of 20 queries sent in {sent_in:.3} s were answered (at most {bound})"
    );
    drop(queryables);
    // A queryable over every vehicle (a service declares one per vehicle it
    // serves): never reached, whatever it would answer. Declared alone in
    // each session (a session hands a query to every matching queryable of
    // its own, so beside an allowed one it would answer through it).
    let mut wild = Vec::new();
    for (name, s) in &senders {
        for declared in ["model", "model/held"] {
            let who = name.to_string();
            let q = s
                .declare_queryable(format!("auv/*/{declared}"))
                .callback(move |query| {
                    if let Some((v, _)) = split(query.key_expr().as_str()) {
                        for key in ["model", "model/held"] {
                            let _ = query
                                .reply(format!("auv/{v}/{key}"), format!("wildq|{who}"))
                                .wait();
                        }
                    }
                })
                .await
                .unwrap();
            wild.push(q);
        }
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut wild_replies = Vec::new();
    for v in VEHICLES {
        let got = listener
            .get(format!("auv/{v}/**"))
            .target(zenoh::query::QueryTarget::All)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(Duration::from_millis(1000))
            .await
            .unwrap();
        while let Ok(reply) = got.recv_async().await {
            if let Ok(sample) = reply.result() {
                let body = sample.payload().try_to_string().unwrap_or_default();
                wild_replies.push(format!("{body} {}", sample.key_expr()));
            }
        }
    }
    assert!(
        wild_replies.is_empty(),
        "queryables over every vehicle answered: {wild_replies:?}"
    );
    drop(wild);
    eprintln!(
        "acl replies: {} allowed delivered; query burst: {answered} of 20 answered",
        expected.len()
    );

    // Liveliness tokens, one identity at a time (a token names no sender).
    let alive = Arc::new(Mutex::new(BTreeSet::<String>::new()));
    let a2 = alive.clone();
    let _watch = listener
        .liveliness()
        .declare_subscriber("auv/**")
        .history(true)
        .callback(move |sample| {
            let key = sample.key_expr().as_str().to_string();
            let mut a = a2.lock().unwrap();
            match sample.kind() {
                zenoh::sample::SampleKind::Put => a.insert(key),
                zenoh::sample::SampleKind::Delete => a.remove(&key),
            };
        })
        .await
        .unwrap();
    let mut allowed_tokens = 0;
    for (name, s) in &senders {
        let mut tokens = Vec::new();
        let mut want = BTreeSet::new();
        for v in VEHICLES {
            for role in ROLES {
                // The service's own token, a standby's and an announced
                // active instance's below it, and one that only starts
                // like the role's (never allowed).
                for tail in ["", "/standby/z1", "/pending/z1"] {
                    let key = format!("auv/{v}/alive/{role}{tail}");
                    tokens.push(s.liveliness().declare_token(&key).await.unwrap());
                    if may_token(name, v, role) {
                        want.insert(key);
                    }
                }
                let forged = format!("auv/{v}/alive/{role}x");
                tokens.push(s.liveliness().declare_token(&forged).await.unwrap());
            }
        }
        allowed_tokens += want.len();
        until(5.0, &format!("{name}'s allowed tokens {want:?}"), || {
            want.is_subset(&alive.lock().unwrap())
        })
        .await;
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert_eq!(
            *alive.lock().unwrap(),
            want,
            "{name}: tokens seen (left), allowed (right)"
        );
        drop(tokens);
        until(5.0, &format!("{name}'s tokens to go"), || {
            alive.lock().unwrap().is_empty()
        })
        .await;
    }
    eprintln!(
        "acl tokens: {allowed_tokens} allowed seen, {} denied unseen",
        IDENTITIES.len() * VEHICLES.len() * ROLES.len() * 4 - allowed_tokens
    );
    for (_, s) in senders {
        s.close().await.unwrap();
    }
    listener.close().await.unwrap();
    assert_eq!(interrupt(&mut router).0, Some(0));
}

/// `identity`'s config without its resource limits: a client that does not
/// hold itself to them (the router must).
fn without_limits(sec: &Secrets, identity: &str) -> auvtwin_node::ZenohArgs {
    let text = std::fs::read_to_string(sec.config(identity)).unwrap();
    let start = text.find("  low_pass_filter: [").expect("the limits block");
    let end = start + text[start..].find("\n  ],\n").expect("its end") + "\n  ],\n".len();
    let mut cut = format!("{}{}", &text[..start], &text[end..]);
    cut = cut.replace("rx: { max_message_size: 9437184 },", "");
    let path = sec.dir.join(format!("{identity}-unlimited.json5"));
    std::fs::write(&path, cut).unwrap();
    auvtwin_node::ZenohArgs {
        config: Some(path),
        ..auvtwin_node::ZenohArgs::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_message_over_its_keys_size_limit_is_dropped_at_the_router() {
    let _serial = SERIAL.lock().await;
    let port = free_port();
    let sec = Secrets::make("size", port);
    let mut router = sec.router();
    // Neither end holds itself to the limits: only the router can drop.
    let listener = within(10.0, "listener", without_limits(&sec, "visualizer").open())
        .await
        .unwrap();
    let got = Arc::new(Mutex::new(Vec::<(String, usize)>::new()));
    let g2 = got.clone();
    let _sub = listener
        .declare_subscriber("auv/**")
        .callback(move |s| {
            g2.lock()
                .unwrap()
                .push((s.key_expr().as_str().to_string(), s.payload().len()))
        })
        .await
        .unwrap();
    let twin = within(10.0, "twin", without_limits(&sec, "twin-auv1").open())
        .await
        .unwrap();
    let ident = within(
        10.0,
        "identifier",
        without_limits(&sec, "identifier-auv1").open(),
    )
    .await
    .unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let sizes = [
        (&twin, "auv/auv1/state", 60 * 1024),
        (&twin, "auv/auv1/state", 100 * 1024),
        (&ident, "auv/auv1/model", 7 * 1024 * 1024),
        (&ident, "auv/auv1/model", 8 * 1024 * 1024 + 4096),
        (&ident, "auv/auv1/model", 20 * 1024 * 1024),
        (&twin, "auv/auv1/state", 1024),
    ];
    for (s, key, len) in sizes {
        s.put(key, vec![b'x'; len]).await.unwrap();
    }
    until(30.0, "the last small state", || {
        got.lock().unwrap().iter().any(|(_, n)| *n == 1024)
    })
    .await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let got = got.lock().unwrap().clone();
    assert_eq!(
        got,
        [
            ("auv/auv1/state".to_string(), 60 * 1024),
            ("auv/auv1/model".to_string(), 7 * 1024 * 1024),
            ("auv/auv1/state".to_string(), 1024)
        ],
        "only the payloads within their key's limit arrive, in order"
    );
    eprintln!(
        "size limits: state 100 KiB, model 8 MiB + 4 KiB and model 20 MiB dropped at the router; 60 KiB, 7 MiB and 1 KiB delivered"
    );
    for s in [twin, ident, listener] {
        s.close().await.unwrap();
    }
    assert_eq!(interrupt(&mut router).0, Some(0));
}
