//! Hosts as network namespaces (Linux, root, `ip netns`): each host a
//! namespace with a veth link, either to the root namespace
//! ([`Hosts::make`]: host i at 10.213.i.2, the root side at 10.213.i.1) or
//! to one LAN, a bridge in the root namespace ([`Hosts::make_lan`]: the
//! root at `10.{subnet}.0.1`, host i at `10.{subnet}.0.(i + 2)`). Used by
//! `bench fleet --routers hosts` and the network-namespace tests; removed
//! on drop, and a killed run's are removed by the next.

use std::process::{Command, Stdio};

/// The namespaces and links of one run; removed on drop.
#[derive(Debug)]
pub struct Hosts {
    names: Vec<String>,
    links: Vec<String>,
    /// The LAN's bridge ([`Hosts::make_lan`]), removed after the links.
    bridge: Option<String>,
    /// The LAN's second octet ([`Hosts::make_lan`]).
    subnet: Option<u8>,
}

impl Hosts {
    /// `n` namespaces, host i at 10.213.i.2 and the root side at 10.213.i.1.
    pub fn make(n: usize) -> Result<Hosts, String> {
        remove_stale();
        let tag = std::process::id() % 100_000;
        let mut hosts = Hosts::empty(None, None);
        for i in 0..n {
            let outer = hosts.add(tag, i, &format!("10.213.{i}.2/24"))?;
            ip(&["addr", "add", &format!("10.213.{i}.1/24"), "dev", &outer])?;
            ip(&["link", "set", &outer, "up"])?;
        }
        Ok(hosts)
    }

    /// `n` namespaces on one LAN: a bridge in the root namespace at
    /// `10.{subnet}.0.1/24`, host i at `10.{subnet}.0.(i + 2)`.
    pub fn make_lan(n: usize, subnet: u8) -> Result<Hosts, String> {
        remove_stale();
        let tag = std::process::id() % 100_000;
        let bridge = format!("av{tag}br");
        ip(&["link", "add", &bridge, "type", "bridge"])?;
        let mut hosts = Hosts::empty(Some(bridge.clone()), Some(subnet));
        ip(&[
            "addr",
            "add",
            &format!("10.{subnet}.0.1/24"),
            "dev",
            &bridge,
        ])?;
        ip(&["link", "set", &bridge, "up"])?;
        for i in 0..n {
            let outer = hosts.add(tag, i, &format!("10.{subnet}.0.{}/24", i + 2))?;
            ip(&["link", "set", &outer, "master", &bridge])?;
            ip(&["link", "set", &outer, "up"])?;
        }
        Ok(hosts)
    }

    fn empty(bridge: Option<String>, subnet: Option<u8>) -> Hosts {
        Hosts {
            names: Vec::new(),
            links: Vec::new(),
            bridge,
            subnet,
        }
    }

    /// Host i: its namespace, and a veth pair whose inner end is in it at
    /// `addr` (up, with the namespace's loopback); the outer end's name,
    /// for the caller to attach.
    fn add(&mut self, tag: u32, i: usize, addr: &str) -> Result<String, String> {
        let ns = format!("auvt{tag}n{i}");
        let (outer, inner) = (format!("av{tag}r{i}"), format!("av{tag}h{i}"));
        ip(&["netns", "add", &ns])?;
        self.names.push(ns.clone());
        ip(&[
            "link", "add", &outer, "type", "veth", "peer", "name", &inner,
        ])?;
        self.links.push(outer.clone());
        ip(&["link", "set", &inner, "netns", &ns])?;
        let inside = |args: &[&str]| {
            let mut a = vec!["netns", "exec", &ns, "ip"];
            a.extend_from_slice(args);
            ip(&a)
        };
        inside(&["addr", "add", addr, "dev", &inner])?;
        inside(&["link", "set", &inner, "up"])?;
        inside(&["link", "set", "lo", "up"])?;
        Ok(outer)
    }

    /// Host i's namespace.
    pub fn name(&self, i: usize) -> &str {
        &self.names[i]
    }

    /// Host i's address on the LAN ([`Hosts::make_lan`]) or on its link.
    pub fn addr(&self, i: usize) -> String {
        match self.subnet {
            Some(s) => format!("10.{s}.0.{}", i + 2),
            None => format!("10.213.{i}.2"),
        }
    }

    /// Takes host i's link down (`up` false) or up again.
    pub fn link(&self, i: usize, up: bool) -> Result<(), String> {
        ip(&[
            "link",
            "set",
            &self.links[i],
            if up { "up" } else { "down" },
        ])
    }

    /// A command run inside host i's namespace: `ip netns exec NS program`.
    pub fn command(&self, i: usize, program: impl AsRef<std::ffi::OsStr>) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.names[i]]).arg(program);
        c
    }

    /// Runs a command inside host i's namespace: (success, stdout).
    pub fn run(&self, i: usize, args: &[&str]) -> Option<(bool, String)> {
        let (program, rest) = args.split_first()?;
        let out = self
            .command(i, program)
            .args(rest)
            .stderr(Stdio::null())
            .output()
            .ok()?;
        Some((
            out.status.success(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
        ))
    }

    /// Whether host i can open a TCP connection to `addr:port` now (within
    /// a second).
    pub fn reaches(&self, i: usize, addr: &str, port: u16) -> bool {
        let probe = format!("exec 3<>/dev/tcp/{addr}/{port}");
        self.run(i, &["timeout", "1", "bash", "-c", &probe])
            .is_some_and(|(ok, _)| ok)
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for l in &self.links {
            let _ = ip(&["link", "del", l]);
        }
        for ns in &self.names {
            let _ = ip(&["netns", "del", ns]);
        }
        if let Some(b) = &self.bridge {
            let _ = ip(&["link", "del", b]);
        }
    }
}

/// Namespaces (and with them their veth pairs) left by an earlier run that
/// was killed before its `Drop`: their addresses would shadow this run's
/// routes and no client could reach its router.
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
            for i in 0..32 {
                let _ = ip(&["link", "del", &format!("av{tag}r{i}")]);
            }
            let _ = ip(&["link", "del", &format!("av{tag}br")]);
            let _ = ip(&["netns", "del", name]);
        }
    }
}

/// Runs `ip ARGS`; an error names the command and what it said.
pub fn ip(args: &[&str]) -> Result<(), String> {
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
