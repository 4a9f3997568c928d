//! Several hosts, as network namespaces: twin, controller and identifier
//! each in its own namespace, joined by a veth link to a router in the
//! root namespace, the controller's link cut and restored mid-run; and
//! four hosts on one LAN (a bridge), each with its own router, meshed, and
//! its own partition of the fleet, one host cut off and back. Needs root
//! and `ip netns`; skips, saying so, where they are missing.

use std::time::Duration;

use super::support::*;

use auvtwin_bench::netns::Hosts;

/// Waits until host i opens a TCP connection to the router's `port` on its
/// side of the link (10.213.i.1), for at most `secs` seconds: a service
/// started before its link carries traffic gives up after Zenoh's 10 s
/// open timeout, which would fail the test for the network set-up, not
/// for the loop.
fn wait_reachable(hosts: &Hosts, i: usize, port: u16, secs: f64) {
    let t0 = std::time::Instant::now();
    while !hosts.reaches(i, &format!("10.213.{i}.1"), port) {
        assert!(
            t0.elapsed().as_secs_f64() < secs,
            "host {i} ({}) cannot reach the router at 10.213.{i}.1:{port} after {secs} s",
            hosts.name(i)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Waits until something listens on `port` of host i's loopback.
fn wait_local_port(hosts: &Hosts, i: usize, port: u16) {
    poll_until(
        30.0,
        &format!("a listener on {port} in {}", hosts.name(i)),
        || hosts.reaches(i, "127.0.0.1", port),
    );
}

/// Runs the binary inside host i's namespace.
fn spawn_on(hosts: &Hosts, i: usize, args: &[&str]) -> Proc {
    hosts
        .command(i, binary())
        .args(args)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .map(Proc::new)
        .expect("spawn in a namespace")
}

#[test]
fn three_hosts_over_a_router_ride_out_a_cut_link() {
    let _serial = SERIAL.blocking_lock();
    let hosts = match Hosts::make(3) {
        Ok(h) => h,
        Err(e) => {
            skipped(
                "three_hosts_over_a_router_ride_out_a_cut_link",
                &format!("cannot make network namespaces here (needs root and `ip netns`): {e}"),
            );
            return;
        }
    };
    let port = free_port();
    let listen: Vec<String> = (0..3).map(|i| format!("tcp/10.213.{i}.1:{port}")).collect();
    // The router also listens on loopback, for this test's own session.
    let local = endpoint(port);
    let mut router_args = vec![
        "router",
        "--no-multicast-scouting",
        "--insecure",
        "-l",
        local.as_str(),
    ];
    for l in &listen {
        router_args.extend(["-l", l.as_str()]);
    }
    let mut router = spawn(&router_args);
    wait_for_port(port);
    for i in 0..3 {
        wait_reachable(&hosts, i, port, 20.0);
    }
    let dir = std::env::temp_dir().join(format!("auvtwin-netns-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("twin.csv");
    let client = |i: usize| {
        vec![
            "--mode".to_string(),
            "client".into(),
            // Plain TCP to another host: allowed, on this test's own links.
            "--insecure".into(),
            "-e".into(),
            listen[i].clone(),
        ]
    };
    let with = |head: &[&str], i: usize| -> Vec<String> {
        head.iter()
            .map(|s| s.to_string())
            .chain(client(i))
            .collect()
    };
    // The twin paced at 4x real time (400 Hz), failsafe after 100 ms.
    let twin_args = with(
        &[
            "twin",
            "--clock",
            "realtime",
            "--speedup",
            "4",
            "--steps",
            "7000",
            "--timeout-ms",
            "100",
            "--log-out",
            log.to_str().unwrap(),
            "--json",
        ],
        0,
    );
    // The twin waits for its controller's token: the order of starts is free.
    let mut twin = spawn_on(&hosts, 0, &strs(&twin_args));
    let ctl_args = with(&["controller", "--json"], 1);
    let mut ctl = spawn_on(&hosts, 1, &strs(&ctl_args));
    let ident_args = with(&["identifier"], 2);
    let mut ident = spawn_on(&hosts, 2, &strs(&ident_args));

    // Tracking by t = 30 s (7.5 s of wall clock); then the controller's
    // host drops off the network for 2 s and comes back.
    wait_state(port, "auv1", 3000);
    hosts.link(1, false).expect("ip link set");
    std::thread::sleep(Duration::from_millis(2_000));
    hosts.link(1, true).expect("ip link set");
    assert_eq!(wait_exit(&mut twin, 60.0), Some(0), "twin exit status");
    let report = json_of(twin);
    assert_eq!(interrupt(&mut ctl).0, Some(0));
    assert_eq!(interrupt(&mut ident).0, Some(0));
    assert_eq!(interrupt(&mut router).0, Some(0));
    let ctl_report = json_of(ctl);

    let rows = twin_csv(&log);
    assert_eq!(rows.len(), 7000);
    // The failsafe held while the link was down: a run of failsafe steps,
    // each within the limits and never speeding the propeller up.
    let limits = auvtwin_domain::Limits::PAPER;
    let cut_failsafe = rows.iter().filter(|r| r.t >= 28.0 && r.failsafe).count();
    assert!(
        cut_failsafe >= 100,
        "failsafe steps during the cut: {cut_failsafe} ({report})"
    );
    for w in rows.windows(2) {
        assert!(limits.admits(w[1].s, w[0].s), "{} -> {}", w[0].s, w[1].s);
        if w[1].failsafe {
            assert!(w[1].s.abs() <= w[0].s.abs() + 1e-12);
        }
    }
    // The loop came back: no failsafe in the last 10 s, and it tracks.
    let tail: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r.t >= 60.0)
        .map(|r| (r.t, r.v))
        .collect();
    let tail_failsafe = rows.iter().filter(|r| r.t >= 60.0 && r.failsafe).count();
    assert_eq!(
        tail_failsafe, 0,
        "still on the failsafe after the link came back"
    );
    let rmse = settled_after(&paper_reference(), &tail, 60.0);
    assert!(rmse <= 0.05, "tracking after the cut: rmse_settled {rmse}");
    assert_eq!(
        (
            ctl_report["qp_clamped"].as_u64(),
            ctl_report["fallbacks"].as_u64()
        ),
        (Some(0), Some(0))
    );
    eprintln!(
        "netns: failsafe steps {} (during the cut {cut_failsafe}), late {}, tail rmse_settled {rmse:.4}",
        report["failsafe_steps"], report["late_commands"]
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The sockets of a namespace from its `/proc/net/{udp,udp6,tcp,tcp6}`:
/// (protocol, local address:port, remote address:port), in the kernel's hex.
fn sockets(hosts: &Hosts, i: usize) -> Vec<(String, String, String)> {
    let mut out = Vec::new();
    for proto in ["udp", "udp6", "tcp", "tcp6"] {
        let (_, text) = hosts
            .run(i, &["cat", &format!("/proc/net/{proto}")])
            .expect("cat /proc/net");
        for line in text.lines().skip(1) {
            let f: Vec<&str> = line.split_whitespace().collect();
            if f.len() > 2 {
                out.push((proto.to_string(), f[1].to_string(), f[2].to_string()));
            }
        }
    }
    out
}

/// Whether a `/proc/net` address (hex, host byte order for IPv4) is a
/// loopback or unspecified one.
fn on_host(addr: &str) -> bool {
    let ip = addr.split(':').next().unwrap_or("");
    match ip.len() {
        // 127.x.x.x is stored little-endian: its last byte is 7F.
        8 => ip.ends_with("7F") || ip == "00000000",
        // ::1, ::, or ::ffff:127.x.x.x.
        32 => {
            ip == "00000000000000000000000001000000"
                || ip == "00000000000000000000000000000000"
                || (ip.starts_with("0000000000000000FFFF0000") && ip.ends_with("7F"))
        }
        _ => false,
    }
}

#[test]
fn services_with_no_flags_meet_at_the_hosts_router_and_nothing_leaves_the_host() {
    let _serial = SERIAL.blocking_lock();
    // A host of its own (a namespace with a link to the root one, so that
    // there is a network to leak to): port 7447 is free there, and its
    // sockets are only this test's.
    let hosts = match Hosts::make(1) {
        Ok(h) => h,
        Err(e) => {
            skipped(
                "services_with_no_flags_meet_at_the_hosts_router_and_nothing_leaves_the_host",
                &format!("cannot make network namespaces here (needs root and `ip netns`): {e}"),
            );
            return;
        }
    };
    // No Zenoh flag anywhere: the router on loopback 7447, the services
    // peers that meet there.
    let mut router = spawn_on(&hosts, 0, &["router"]);
    wait_local_port(&hosts, 0, 7447);
    let mut ctl = spawn_on(&hosts, 0, &["controller", "--json"]);
    let mut ident = spawn_on(&hosts, 0, &["identifier"]);
    let mut twin = spawn_on(&hosts, 0, &["twin", "--steps", "3000", "--json"]);
    std::thread::sleep(Duration::from_millis(1500));
    let open = sockets(&hosts, 0);
    assert_eq!(wait_exit(&mut twin, 60.0), Some(0), "twin exit status");
    let report = json_of(twin);
    assert_eq!(interrupt(&mut ctl).0, Some(0));
    assert_eq!(interrupt(&mut ident).0, Some(0));
    assert_eq!(interrupt(&mut router).0, Some(0));
    // They found each other: the twin was commanded and a model came.
    assert_eq!(report["steps"].as_u64(), Some(3000), "{report}");
    let failsafe = report["failsafe_steps"].as_u64().unwrap();
    assert!(failsafe <= 5, "{failsafe} failsafe steps: {report}");
    // Nothing beyond the host: no UDP socket at all (Zenoh's multicast
    // scouting binds 7446, 0x1D16, and joins 224.0.0.224), every TCP
    // socket on loopback at both ends.
    assert!(open.iter().any(|(p, ..)| p.starts_with("tcp")), "{open:?}");
    for (proto, local, remote) in &open {
        assert!(
            !proto.starts_with("udp"),
            "a UDP socket {local} -> {remote}"
        );
        assert!(
            on_host(local) && on_host(remote),
            "{proto} socket {local} -> {remote} beyond loopback"
        );
    }
}

/// Waits until a state of `vehicle` of step `k` or later reaches a session
/// in the root namespace connected over the LAN to `ep` (a router of the
/// mesh); returns the step seen. Fails after 60 s.
fn lan_state(ep: &str, vehicle: &str, k: u64) -> u64 {
    let rt = runtime();
    rt.block_on(async {
        let args = auvtwin_node::ZenohArgs {
            connect: vec![ep.to_string()],
            mode: Some(auvtwin_node::Mode::Client),
            insecure: true,
            ..Default::default()
        };
        let session = args.open().await.expect("a session on the LAN");
        let sub = session
            .declare_subscriber(format!("auv/{vehicle}/state"))
            .await
            .expect("a subscriber");
        let seen = within(
            60.0,
            &format!("{vehicle} at step {k} through {ep}"),
            async {
                while let Ok(s) = sub.recv_async().await {
                    let st: auvtwin_wire::StateMsg =
                        auvtwin_wire::decode(&s.payload().to_bytes()).expect("a state");
                    if st.k >= k {
                        return st.k;
                    }
                }
                panic!("the subscriber closed");
            },
        )
        .await;
        drop(sub);
        session.close().await.expect("close");
        seen
    })
}

#[test]
fn four_hosts_each_with_its_router_and_partition_ride_out_a_host_cut_off() {
    let _serial = SERIAL.blocking_lock();
    let name = "four_hosts_each_with_its_router_and_partition_ride_out_a_host_cut_off";
    let hosts = match Hosts::make_lan(4, 214) {
        Ok(h) => h,
        Err(e) => {
            skipped(
                name,
                &format!("cannot make network namespaces here (needs root and `ip netns`): {e}"),
            );
            return;
        }
    };
    let dir = scratch("netns-mesh");
    let model = fitted_model(&dir);
    let m = model.to_str().unwrap();
    let port = free_port();
    let lan = |i: usize| format!("tcp/10.214.0.{}:{port}", i + 2);
    let local = endpoint(port);
    // A router per host, on the LAN and on the host's loopback, each
    // connected to those before it: a full mesh.
    let mut routers = Vec::new();
    for i in 0..4 {
        let mut args = vec![
            "router".to_string(),
            "--insecure".into(),
            "-l".into(),
            local.clone(),
            "-l".into(),
            lan(i),
        ];
        for j in 0..i {
            args.extend(["-e".to_string(), lan(j)]);
        }
        routers.push(spawn_on(&hosts, i, &strs(&args)));
    }
    for i in 0..4 {
        wait_local_port(&hosts, i, port);
    }
    // Each host's partition: its twin and controller, clients of its own
    // router; the controllers start with a model, so every vehicle is on
    // the MPC from its first step.
    let parts = ["a", "b", "c", "d"];
    let mut loops = Vec::new();
    for (i, p) in parts.iter().enumerate() {
        let set = format!("{p}{{1..3}}");
        let client = ["--mode", "client", "-e", local.as_str()];
        let with = |head: &[&str]| -> Vec<String> {
            head.iter()
                .chain(client.iter())
                .map(|s| s.to_string())
                .collect()
        };
        let ctl = spawn_on(
            &hosts,
            i,
            &strs(&with(&[
                "controller",
                "--vehicles",
                &set,
                "--model",
                m,
                "--json",
            ])),
        );
        let mut twin_args = realtime_twin(&set, 1000);
        twin_args.extend(["--wait-for".into(), "controller".into()]);
        twin_args.extend(client.iter().map(|s| s.to_string()));
        let twin = spawn_on(&hosts, i, &strs(&twin_args));
        loops.push((*p, twin, ctl));
    }
    // Host 3's vehicles, seen through host 0's router: across the mesh.
    let before = lan_state(&lan(0), "d1", 200);
    // Host 3 drops off the LAN for 2 s: its routers' links to the others
    // are cut; its own loop runs on.
    hosts.link(3, false).expect("ip link set");
    std::thread::sleep(Duration::from_millis(2_000));
    hosts.link(3, true).expect("ip link set");
    // The mesh carries host 3's states to host 0 again.
    let after = lan_state(&lan(0), "d1", before + 300);
    eprintln!("netns mesh: d1 seen on host 0 at k = {before} before the cut, {after} after it");
    for (p, mut twin, mut ctl) in loops {
        assert_eq!(wait_exit(&mut twin, 60.0), Some(0), "{p}: twin exit status");
        let tw = json_of(twin);
        assert_eq!(interrupt(&mut ctl).0, Some(0));
        let c = json_of(ctl);
        assert_eq!(tw["conflicts"], 0, "{p}");
        // Every vehicle on the MPC from its first step, the whole run,
        // the cut host's too: its loop never left the host.
        for v in c["per_vehicle"].as_array().unwrap() {
            let first = v["first_mpc_step"].as_u64();
            assert!(first.is_some_and(|k| k <= 5), "{p}: {v}");
            assert_eq!(v["excite_steps"], 0, "{p}: {v}");
        }
        // A loop through another host would lose the 200 steps of the 2 s
        // cut. Twenty a vehicle allow the first step and the stalls of a
        // loaded host (CI ran these 12 processes on 2 cores and gave 8 on
        // one vehicle; 0–2 here); fifty where the twin's own clock stalled
        // (a tick 10 ms late).
        let stalled = tw["late_by_second"]
            .as_array()
            .unwrap()
            .iter()
            .any(|s| s["tick_lag_us_max"].as_f64().unwrap_or(0.0) >= 10_000.0);
        let bound = if stalled { 50 } else { 20 };
        for v in tw["per_vehicle"].as_array().unwrap() {
            let f = v["failsafe_steps"].as_u64().unwrap();
            assert!(
                f <= bound,
                "{p}: {f} failsafe steps on {} (host stalled: {stalled})",
                v["vehicle"]
            );
            assert_eq!(v["steps"], 1000, "{p}: {v}");
        }
        eprintln!(
            "netns mesh, partition {p}: failsafe {}, late {}, p99 {:.0} us",
            tw["failsafe_steps"], tw["late_commands"], tw["latency_us_p99"]
        );
    }
    for mut r in routers {
        assert_eq!(interrupt(&mut r).0, Some(0));
    }
    let _ = std::fs::remove_dir_all(&dir);
}
