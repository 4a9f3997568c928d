//! A fleet split into partitions: two trios on one router that each hear
//! only their own vehicles (the router's own statistics say what it sent
//! to whom), a mesh of two routers that carries a partition's traffic to
//! the other router only once someone there asks for it, and a standby on
//! the other router of a mesh taking over a killed controller.

use std::collections::BTreeSet;

use super::support::*;

/// The per-key statistics expression of a partition's vehicles.
fn part_key(p: &str) -> String {
    auvtwin_bench::partitions::stats_key(p)
}

/// A router on `port` counting both partitions' puts, connected to `peers`.
fn stats_router(port: u16, peers: &[u16]) -> Proc {
    let ep = endpoint(port);
    let (ka, kb) = (part_key("a"), part_key("b"));
    let mut args = vec!["router", "-l", &ep, "--stats-key", &ka, "--stats-key", &kb];
    let peers: Vec<String> = peers.iter().map(|p| endpoint(*p)).collect();
    for p in &peers {
        args.extend(["-e", p]);
    }
    let r = spawn(&args);
    wait_for_port(port);
    r
}

/// Two meshed routers counting both partitions' puts (B connected to A),
/// and a model fitted for the controllers.
struct Mesh {
    dir: std::path::PathBuf,
    model: std::path::PathBuf,
    ports: (u16, u16),
    routers: Routers,
}

/// Routers A and B.
struct Routers(Proc, Proc);

impl Routers {
    fn stop(&mut self) {
        assert_eq!(interrupt(&mut self.1).0, Some(0));
        assert_eq!(interrupt(&mut self.0).0, Some(0));
    }
}

impl Mesh {
    fn new(name: &str) -> Mesh {
        let dir = scratch(name);
        let model = fitted_model(&dir);
        let (pa, pb) = (free_port(), free_port());
        let ra = stats_router(pa, &[]);
        let rb = stats_router(pb, &[pa]);
        Mesh {
            dir,
            model,
            ports: (pa, pb),
            routers: Routers(ra, rb),
        }
    }
}

/// `auvtwin traffic` through the router on `port`: that router's reading
/// (the one that accepted the asking client there).
fn traffic(port: u16) -> auvtwin_node::traffic::RouterTraffic {
    let ep = endpoint(port);
    let all = cli_json(&["traffic", "--mode", "client", "-e", &ep, "--json"]);
    let all: Vec<auvtwin_node::traffic::RouterTraffic> =
        serde_json::from_value(all).expect("the routers' traffic");
    all.into_iter()
        .find(|r| r.accepted_on(&ep))
        .unwrap_or_else(|| panic!("no router answered for {ep}"))
}

/// Which partition a client session is (as the bench names it).
fn partition_of(s: &auvtwin_node::traffic::SessionTraffic) -> Option<&'static str> {
    let keys = [part_key("a"), part_key("b")];
    auvtwin_bench::partitions::partition_of(s, &keys).map(|i| ["a", "b"][i])
}

#[test]
fn two_trios_on_one_router_each_hear_only_their_own_vehicles() {
    let _serial = SERIAL.blocking_lock();
    let dir = scratch("two-trios");
    let model = fitted_model(&dir);
    let m = model.to_str().unwrap();
    let port = free_port();
    let ep = endpoint(port);
    let mut router = stats_router(port, &[]);
    let client = ["--mode", "client", "-e", ep.as_str()];
    let run = |head: &[&str]| {
        let a: Vec<&str> = head.iter().chain(client.iter()).copied().collect();
        spawn(&a)
    };
    let mut trios = Vec::new();
    for p in ["a", "b"] {
        let set = format!("{p}{{1..20}}");
        let ctl = run(&["controller", "--vehicles", &set, "--model", m, "--json"]);
        let ident = run(&["identifier", "--vehicles", &set, "--no-drift", "--json"]);
        let twin = run(&strs(&realtime_twin(&set, 400)));
        trios.push((p, twin, ctl, ident));
    }
    wait_state(port, "a1", 200);
    wait_state(port, "b1", 200);
    let t = traffic(port);
    eprintln!("{}", serde_json::to_string_pretty(&t).unwrap());
    let mut heard = std::collections::BTreeMap::<&str, usize>::new();
    for s in t.sessions.iter().filter(|s| s.whatami == "client") {
        let Some(p) = partition_of(s) else { continue };
        let other = if p == "a" { "b" } else { "a" };
        assert_eq!(
            s.key(&part_key(other)).tx_puts,
            0,
            "the router sent partition {other}'s puts to a process of partition {p}: {s:?}"
        );
        if s.key(&part_key(p)).tx_puts > 0 {
            *heard.entry(p).or_default() += 1;
        }
    }
    // Each partition's twin (commands), controller and identifier (states)
    // were sent their own vehicles' puts.
    assert_eq!(heard.get("a"), Some(&3), "{heard:?}");
    assert_eq!(heard.get("b"), Some(&3), "{heard:?}");
    for (p, mut twin, mut ctl, mut ident) in trios {
        assert_eq!(wait_exit(&mut twin, 60.0), Some(0), "{p}: twin exit status");
        let tw = json_of(twin);
        assert_eq!(interrupt(&mut ctl).0, Some(0));
        assert_eq!(interrupt(&mut ident).0, Some(0));
        let (c, _) = (json_of(ctl), json_of(ident));
        let own = |r: &serde_json::Value| -> BTreeSet<String> {
            r["per_vehicle"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v["vehicle"].as_str().unwrap().to_string())
                .collect()
        };
        let expected: BTreeSet<String> = (1..=20).map(|i| format!("{p}{i}")).collect();
        assert_eq!(own(&tw), expected, "{p}: the twin's vehicles");
        assert_eq!(own(&c), expected, "{p}: the controller's vehicles");
        // The twin's commands are its own controller's: none of the other
        // partition's (at most one a vehicle is still on its way at the end).
        let (got, sent) = (
            tw["commands"].as_u64().unwrap(),
            c["commands"].as_u64().unwrap(),
        );
        assert!(
            got <= sent && got + 20 >= sent && got >= 20 * 300,
            "{p}: the twin received {got} commands, its controller sent {sent}"
        );
        assert_eq!(tw["conflicts"], 0, "{p}");
        eprintln!("{p}: twin received {got} commands of {sent} sent");
    }
    assert_eq!(interrupt(&mut router).0, Some(0));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_mesh_carries_a_partition_to_the_other_router_only_once_someone_there_asks() {
    let _serial = SERIAL.blocking_lock();
    let Mesh {
        dir,
        model,
        ports: (pa, pb),
        mut routers,
    } = Mesh::new("mesh");
    let m = model.to_str().unwrap();
    let (ea, eb) = (endpoint(pa), endpoint(pb));
    let mut procs = Vec::new();
    for (p, ep) in [("a", &ea), ("b", &eb)] {
        let set = format!("{p}{{1..10}}");
        let client = ["--mode", "client", "-e", ep.as_str()];
        let run = |head: &[&str]| {
            let a: Vec<&str> = head.iter().chain(client.iter()).copied().collect();
            spawn(&a)
        };
        let ctl = run(&["controller", "--vehicles", &set, "--model", m, "--json"]);
        let twin = run(&strs(&realtime_twin(&set, 700)));
        procs.push((p, twin, ctl));
    }
    wait_state(pa, "a1", 100);
    wait_state(pb, "b1", 100);
    let router_link = |port: u16| {
        let t = traffic(port);
        let links: Vec<_> = t
            .sessions
            .iter()
            .filter(|s| s.whatami == "router")
            .cloned()
            .collect();
        assert_eq!(links.len(), 1, "one link to the other router: {t:?}");
        links[0].clone()
    };
    let (ab, ba) = (router_link(pa), router_link(pb));
    eprintln!("before: A->B {ab:?}\nB->A {ba:?}");
    assert_eq!(
        (
            ab.key(&part_key("a")).tx_puts,
            ab.key(&part_key("b")).tx_puts
        ),
        (0, 0),
        "router A sent vehicle puts to router B with no subscriber there"
    );
    assert_eq!(
        (
            ba.key(&part_key("a")).tx_puts,
            ba.key(&part_key("b")).tx_puts
        ),
        (0, 0),
        "router B sent vehicle puts to router A with no subscriber there"
    );
    // A fleet-wide recorder on B's side, added mid-run, gets both.
    let mcap = dir.join("fleet.mcap");
    let mut rec = spawn(&[
        "record",
        "--mcap",
        mcap.to_str().unwrap(),
        "--json",
        "--mode",
        "client",
        "-e",
        &eb,
    ]);
    wait_state(pb, "a1", 300);
    std::thread::sleep(std::time::Duration::from_millis(500));
    let ab = router_link(pa);
    assert_eq!(interrupt(&mut rec).0, Some(0));
    let recorded = json_of(rec);
    eprintln!("after: A->B {ab:?}\nrecorded {recorded}");
    assert!(
        ab.key(&part_key("a")).tx_puts >= 10 * 50,
        "router A did not carry partition a to the recorder on B: {ab:?}"
    );
    assert_eq!(
        ab.key(&part_key("b")).tx_puts,
        0,
        "B's own vehicles never go to A and back"
    );
    let per_key = &recorded["per_key"];
    for v in ["a1", "a10", "b1", "b10"] {
        let n = per_key[format!("auv/{v}/state")].as_u64().unwrap_or(0);
        assert!(
            n >= 30,
            "the recorder on B has {n} states of {v}: {per_key}"
        );
    }
    for (p, mut twin, mut ctl) in procs {
        assert_eq!(wait_exit(&mut twin, 60.0), Some(0), "{p}: twin exit status");
        let tw = json_of(twin);
        assert_eq!(interrupt(&mut ctl).0, Some(0));
        let _ = json_of(ctl);
        assert_eq!(tw["conflicts"], 0, "{p}");
        assert!(tw["commands"].as_u64().unwrap() >= 10 * 600, "{p}: {tw}");
    }
    routers.stop();
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_standby_on_the_other_router_of_a_mesh_takes_over_a_killed_controller() {
    let _serial = SERIAL.blocking_lock();
    let Mesh {
        dir,
        model,
        ports: (pa, pb),
        mut routers,
    } = Mesh::new("mesh-failover");
    let m = model.to_str().unwrap();
    let (ea, eb) = (endpoint(pa), endpoint(pb));
    let on = |ep: &str, head: &[&str]| {
        let a: Vec<&str> = head
            .iter()
            .copied()
            .chain(["--mode", "client", "-e", ep])
            .collect();
        spawn(&a)
    };
    // Host A: the twin of four vehicles and two controllers splitting them.
    let mut twin = on(&ea, &strs(&realtime_twin("auv{1..4}", 800)));
    let mut ctl_a = on(
        &ea,
        &[
            "controller",
            "--vehicles",
            "auv1,auv2",
            "--model",
            m,
            "--json",
        ],
    );
    let mut ctl_b = on(
        &ea,
        &[
            "controller",
            "--vehicles",
            "auv{3..4}",
            "--model",
            m,
            "--json",
        ],
    );
    wait_alive(pa, "auv/*/alive/controller", 4);
    // Host B: a fleet-wide standby with no model of its own (it asks for
    // them, through the mesh).
    let mut standby = on(
        &eb,
        &["controller", "--vehicles", "*", "--standby", "--json"],
    );
    wait_state(pa, "auv1", 400);
    ctl_a.kill().unwrap();
    ctl_a.wait().unwrap();
    assert_eq!(wait_exit(&mut twin, 60.0), Some(0), "twin exit status");
    let tw = json_of(twin);
    for c in [&mut ctl_b, &mut standby] {
        assert_eq!(interrupt(c).0, Some(0));
    }
    let (_, report_s) = (json_of(ctl_b), json_of(standby));
    routers.stop();
    eprintln!("twin {tw}\nstandby {report_s}");
    assert_eq!(tw["conflicts"], 0, "two controllers commanded one vehicle");
    assert_took_over(&report_s, &["auv1", "auv2"], 300);
    // As on one router: the load's failsafe steps are those of the
    // vehicles no takeover touched; a takeover through the mesh adds at
    // most two periods.
    let failsafe_of = |i: usize| tw["per_vehicle"][i]["failsafe_steps"].as_u64().unwrap();
    let load = failsafe_of(2).max(failsafe_of(3));
    for i in 0..2 {
        let f = failsafe_of(i);
        assert!(
            f <= 2 + load,
            "auv{}: {f} failsafe steps (two periods at most beyond the load's {load})",
            i + 1
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
