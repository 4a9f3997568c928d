//! Several hosts, as network namespaces: twin, controller and identifier
//! each in its own namespace, joined by a veth link to a router in the
//! root namespace. The controller's link is cut and restored mid-run.
//! Needs root and `ip netns`; skips, saying so, where they are missing.

use std::process::Command;
use std::time::Duration;

use super::support::*;

/// The namespaces and links of one test; removed on drop.
struct Hosts {
    names: Vec<String>,
    links: Vec<String>,
}

impl Hosts {
    /// `n` namespaces, host i at 10.213.i.2 and the router side at 10.213.i.1.
    fn make(n: usize) -> Result<Hosts, String> {
        remove_stale();
        let tag = std::process::id() % 100_000;
        let mut hosts = Hosts {
            names: Vec::new(),
            links: Vec::new(),
        };
        for i in 0..n {
            let ns = format!("auvt{tag}n{i}");
            let (outer, inner) = (format!("av{tag}r{i}"), format!("av{tag}h{i}"));
            ip(&["netns", "add", &ns])?;
            hosts.names.push(ns.clone());
            ip(&[
                "link", "add", &outer, "type", "veth", "peer", "name", &inner,
            ])?;
            hosts.links.push(outer.clone());
            ip(&["link", "set", &inner, "netns", &ns])?;
            ip(&["addr", "add", &format!("10.213.{i}.1/24"), "dev", &outer])?;
            ip(&["link", "set", &outer, "up"])?;
            let inside = |args: &[&str]| {
                let mut a = vec!["netns", "exec", &ns, "ip"];
                a.extend_from_slice(args);
                ip(&a)
            };
            inside(&["addr", "add", &format!("10.213.{i}.2/24"), "dev", &inner])?;
            inside(&["link", "set", &inner, "up"])?;
            inside(&["link", "set", "lo", "up"])?;
        }
        Ok(hosts)
    }

    /// Takes host i's link down (`up` false) or up again.
    fn link(&self, i: usize, up: bool) {
        ip(&[
            "link",
            "set",
            &self.links[i],
            if up { "up" } else { "down" },
        ])
        .expect("ip link set");
    }

    /// Waits until host i opens a TCP connection to the router's `port` on
    /// its side of the link (10.213.i.1), for at most `secs` seconds: a
    /// service started before its link carries traffic gives up after
    /// Zenoh's 10 s open timeout, which would fail the test for the network
    /// set-up, not for the loop.
    fn wait_reachable(&self, i: usize, port: u16, secs: f64) {
        let probe = format!("exec 3<>/dev/tcp/10.213.{i}.1/{port}");
        let t0 = std::time::Instant::now();
        loop {
            let ok = Command::new("ip")
                .args([
                    "netns",
                    "exec",
                    &self.names[i],
                    "timeout",
                    "1",
                    "bash",
                    "-c",
                ])
                .arg(&probe)
                .stderr(Stdio::null())
                .status()
                .is_ok_and(|s| s.success());
            if ok {
                return;
            }
            assert!(
                t0.elapsed().as_secs_f64() < secs,
                "host {i} ({}) cannot reach the router at 10.213.{i}.1:{port} after {secs} s",
                self.names[i]
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Waits until something listens on `port` of host i's loopback.
    fn wait_local_port(&self, i: usize, port: u16) {
        let probe = format!("exec 3<>/dev/tcp/127.0.0.1/{port}");
        poll_until(
            30.0,
            &format!("a listener on {port} in {}", self.names[i]),
            || {
                self.run(i, &["timeout", "1", "bash", "-c", &probe])
                    .is_some_and(|(ok, _)| ok)
            },
        );
    }

    /// Runs a command inside host i's namespace: (success, stdout).
    fn run(&self, i: usize, args: &[&str]) -> Option<(bool, String)> {
        let out = Command::new("ip")
            .args(["netns", "exec", &self.names[i]])
            .args(args)
            .stderr(Stdio::null())
            .output()
            .ok()?;
        Some((
            out.status.success(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
        ))
    }

    /// Runs the binary inside host i's namespace.
    fn spawn(&self, i: usize, args: &[&str]) -> super::support::Proc {
        Command::new("ip")
            .args(["netns", "exec", &self.names[i]])
            .arg(binary())
            .args(args)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map(super::support::Proc::new)
            .expect("spawn in a namespace")
    }
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for l in &self.links {
            let _ = ip(&["link", "del", l]);
        }
        for ns in &self.names {
            let _ = ip(&["netns", "del", ns]);
        }
    }
}

/// Namespaces (and with them their veth pairs) left by an earlier run of
/// this test that was killed before its `Drop`: their router-side addresses
/// would shadow this run's routes and no client could reach the router.
fn remove_stale() {
    let Ok(out) = Command::new("ip").args(["netns", "list"]).output() else {
        return;
    };
    let own = std::process::id() % 100_000;
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let Some(name) = line.split_whitespace().next() else {
            continue;
        };
        let Some(tag) = name
            .strip_prefix("auvt")
            .and_then(|rest| rest.split_once('n'))
            .and_then(|(tag, _)| tag.parse::<u32>().ok())
        else {
            continue;
        };
        if tag != own && !std::path::Path::new(&format!("/proc/{tag}")).exists() {
            for i in 0..8 {
                let _ = ip(&["link", "del", &format!("av{tag}r{i}")]);
            }
            let _ = ip(&["netns", "del", name]);
        }
    }
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip {}: {e}", args.join(" ")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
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
        hosts.wait_reachable(i, port, 20.0);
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
    let mut twin = hosts.spawn(0, &strs(&twin_args));
    let ctl_args = with(&["controller", "--json"], 1);
    let mut ctl = hosts.spawn(1, &strs(&ctl_args));
    let ident_args = with(&["identifier"], 2);
    let mut ident = hosts.spawn(2, &strs(&ident_args));

    // Tracking by t = 30 s (7.5 s of wall clock); then the controller's
    // host drops off the network for 2 s and comes back.
    wait_state(port, "auv1", 3000);
    hosts.link(1, false);
    std::thread::sleep(Duration::from_millis(2_000));
    hosts.link(1, true);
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
    let mut router = hosts.spawn(0, &["router"]);
    hosts.wait_local_port(0, 7447);
    let mut ctl = hosts.spawn(0, &["controller", "--json"]);
    let mut ident = hosts.spawn(0, &["identifier"]);
    let mut twin = hosts.spawn(0, &["twin", "--steps", "3000", "--json"]);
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
