//! `bench fleet --partitions P`: a fleet split into P partitions (vehicles
//! `a1…`, `b1…`, …), each a twin, a controller and an identifier process,
//! on one router, on a mesh of one router per partition on loopback, or
//! on a mesh of network-namespace hosts (each partition and its router a
//! host of one LAN, [`crate::netns`]), all at once; where each router's puts went, per session, from its
//! statistics; and (`--baseline`) the single trio of the whole fleet in
//! the same run.

use std::collections::BTreeMap;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use auvtwin_node::traffic::{Flow, RouterTraffic, SessionTraffic};
use serde::Serialize;

use crate::fleet::{self, FleetBench, FleetFigures};

/// How the partitions' routers are laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Routers {
    /// Every partition a client of one router.
    One,
    /// A router per partition, each connected to those before it.
    Mesh,
    /// As `Mesh`, each partition and its router in a network namespace
    /// of its own on one LAN (a bridge): a host each (root, `ip netns`).
    Hosts,
}

/// What `bench fleet --partitions` runs.
#[derive(Debug, Clone)]
pub struct PartitionBench {
    /// The whole fleet (its `vehicles` split among the partitions).
    pub fleet: FleetBench,
    pub partitions: usize,
    pub routers: Routers,
}

/// One session of a router, named by what is at its other end.
#[derive(Debug, Clone, Serialize)]
pub struct LinkFigures {
    /// `partition a` (a client whose puts are of partition a's vehicles),
    /// `router 1`, or `other`.
    pub to: String,
    pub tx_puts: u64,
    pub rx_puts: u64,
    /// Puts the router sent on this session, by the partition whose
    /// vehicle the key names.
    pub tx_puts_by_partition: BTreeMap<String, u64>,
}

/// One router's traffic.
#[derive(Debug, Clone, Serialize)]
pub struct RouterFigures {
    pub name: String,
    pub zid: String,
    pub cpu_s: f64,
    pub links: Vec<LinkFigures>,
}

/// One partition's figures.
#[derive(Debug, Clone, Serialize)]
pub struct PartFigures {
    pub name: String,
    pub vehicles: String,
    /// Puts the routers sent to this partition's processes: of its own
    /// vehicles, and of other partitions' (0 when each service hears only
    /// what it serves).
    pub own_puts_received: u64,
    pub foreign_puts_received: u64,
    /// `--routers hosts`: the host's CPU, its services' and its router's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub host_cpu_s: Option<f64>,
    pub fleet: FleetFigures,
}

/// The figures of a partitioned run.
#[derive(Debug, Clone, Serialize)]
pub struct PartitionFigures {
    pub setup: String,
    pub vehicles: usize,
    pub partitions: Vec<PartFigures>,
    pub routers: Vec<RouterFigures>,
    /// Over every partition.
    pub late_commands: u64,
    pub failsafe_steps: u64,
    pub conflicts: u64,
    /// The worst partition's.
    pub latency_us_p99: f64,
    /// Every partition's twin, controller and identifier together.
    pub cpu_s_services: f64,
    /// Puts of one partition's vehicles sent on a router-to-router link.
    pub puts_between_routers: u64,
    /// The whole machine's busy cores over the mission (every process of
    /// every partition and router; the mean of the partitions' probes),
    /// and that per partition: with `--routers hosts`, the cost of a host.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub machine_busy_cores: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub busy_cores_per_partition: Option<f64>,
    /// The single trio of the whole fleet, run after, in the same run.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub baseline: Option<FleetFigures>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cpu_vs_baseline: Option<f64>,
}

impl std::fmt::Display for PartitionFigures {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "{}", self.setup)?;
        for p in &self.partitions {
            writeln!(
                f,
                "partition {} ({}): late {}, failsafe {}, conflicts {}, p99 {:.0} us, on the MPC {}/{}, cpu_s {:.1}; puts received: {} its own, {} of other partitions",
                p.name,
                p.vehicles,
                p.fleet.late_commands,
                p.fleet.failsafe_steps,
                p.fleet.conflicts,
                p.fleet.latency_us_p99,
                p.fleet.vehicles_on_mpc,
                p.fleet.vehicles,
                p.fleet.cpu_s_services,
                p.own_puts_received,
                p.foreign_puts_received
            )?;
            if let Some(c) = p.host_cpu_s {
                writeln!(
                    f,
                    "  its host: cpu_s {c:.1} (services and router), {:.1} ms per vehicle",
                    1e3 * c / p.fleet.vehicles.max(1) as f64
                )?;
            }
        }
        for r in &self.routers {
            writeln!(f, "{} ({}), cpu_s {:.1}:", r.name, r.zid, r.cpu_s)?;
            for l in &r.links {
                let by: Vec<String> = l
                    .tx_puts_by_partition
                    .iter()
                    .map(|(p, n)| format!("{p} {n}"))
                    .collect();
                writeln!(
                    f,
                    "  to {:<12} sent {:>9} puts ({}), received {:>9}",
                    l.to,
                    l.tx_puts,
                    by.join(", "),
                    l.rx_puts
                )?;
            }
        }
        write!(
            f,
            "all partitions: late {}, failsafe {}, conflicts {}, worst p99 {:.0} us, services cpu_s {:.1}; puts of a partition between routers {}",
            self.late_commands,
            self.failsafe_steps,
            self.conflicts,
            self.latency_us_p99,
            self.cpu_s_services,
            self.puts_between_routers
        )?;
        if let (Some(all), Some(each)) = (self.machine_busy_cores, self.busy_cores_per_partition) {
            write!(
                f,
                "\nthe machine over the mission: {all:.2} cores busy, {each:.3} a partition ({:.2} ms of CPU a vehicle-second)",
                1e3 * all / self.vehicles.max(1) as f64
            )?;
        }
        if let (Some(b), Some(x)) = (&self.baseline, self.cpu_vs_baseline) {
            write!(
                f,
                "\nbaseline, one trio of {} vehicles: late {}, failsafe {}, p99 {:.0} us, services cpu_s {:.1}; the partitions' CPU {x:.3}x",
                b.vehicles, b.late_commands, b.failsafe_steps, b.latency_us_p99, b.cpu_s_services
            )?;
        }
        Ok(())
    }
}

/// The partitions' names: a, b, …
/// The hosts' LAN, `10.LAN.0.0/24` (the tests' are 10.213 and 10.214).
const LAN: u8 = 215;

fn names(p: usize) -> Vec<String> {
    (0..p)
        .map(|i| ((b'a' + i as u8) as char).to_string())
        .collect()
}

/// The per-key statistics expression of a partition's vehicles.
pub fn stats_key(name: &str) -> String {
    format!("auv/{name}$*/**")
}

/// Which of the partitions (by their statistics keys) a client session is:
/// the one whose vehicles' keys it puts most, or, putting nothing, is sent
/// most; None if neither.
pub fn partition_of(s: &SessionTraffic, keys: &[String]) -> Option<usize> {
    let most = |f: &dyn Fn(Flow) -> u64| {
        keys.iter()
            .map(|k| f(s.key(k)))
            .enumerate()
            .filter(|(_, n)| *n > 0)
            .max_by_key(|(_, n)| *n)
            .map(|(i, _)| i)
    };
    most(&|f| f.rx_puts).or_else(|| most(&|f| f.tx_puts))
}

/// Runs the partitions at once; then, with `baseline`, the whole fleet
/// as one trio.
pub fn partitions(b: &PartitionBench, baseline: bool) -> Result<PartitionFigures> {
    fleet::check(&b.fleet)?;
    if !(1..=26).contains(&b.partitions) {
        bail!(
            "bench fleet: --partitions must be 1 to 26, got {}",
            b.partitions
        );
    }
    if b.fleet.vehicles < b.partitions {
        bail!(
            "bench fleet: {} vehicles cannot fill {} partitions",
            b.fleet.vehicles,
            b.partitions
        );
    }
    let names = names(b.partitions);
    let keys: Vec<String> = names.iter().map(|n| stats_key(n)).collect();
    let n_routers = match b.routers {
        Routers::One => 1,
        Routers::Mesh | Routers::Hosts => b.partitions,
    };
    let hosts =
        match b.routers {
            Routers::Hosts => Some(crate::netns::Hosts::make_lan(b.partitions, LAN).map_err(
                |e| anyhow::anyhow!("bench fleet --routers hosts (needs root and ip netns): {e}"),
            )?),
            _ => None,
        };
    let on = |i: usize| hosts.as_ref().map(|h| (h, i));
    let mut eps = Vec::new();
    let mut routers = Vec::new();
    for i in 0..n_routers {
        let ep = match &hosts {
            Some(h) => format!("tcp/{}:7447", h.addr(i)),
            None => fleet::free_endpoint()?,
        };
        routers.push(fleet::router(on(i), &ep, &eps, &keys)?);
        eps.push(ep);
    }
    std::thread::sleep(Duration::from_millis(500));
    let monitor = Monitor::start(&eps)?;
    let sizes: Vec<usize> = (0..b.partitions)
        .map(|i| b.fleet.vehicles / b.partitions + usize::from(i < b.fleet.vehicles % b.partitions))
        .collect();
    let specs: Vec<String> = names
        .iter()
        .zip(&sizes)
        .map(|(n, k)| format!("{n}{{1..{k}}}"))
        .collect();
    let together = fleet::Together::new(specs.join(","), b.partitions);
    let figures: Vec<Result<FleetFigures>> = std::thread::scope(|sc| {
        let runs: Vec<_> = (0..b.partitions)
            .map(|i| {
                let ep = &eps[i.min(n_routers - 1)];
                let (spec, n) = (&specs[i], sizes[i]);
                let together = &together;
                let on = on(i);
                sc.spawn(move || fleet::trio(on, &b.fleet, ep, spec, n, Some(together)))
            })
            .collect();
        runs.into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("bench fleet: a partition panicked")))
            })
            .collect()
    });
    let traffic = monitor.stop();
    let cpu: Vec<f64> = routers
        .iter()
        .map(|r| fleet::cpu_seconds(r.child.id()))
        .collect();
    drop(routers);
    let figures = figures.into_iter().collect::<Result<Vec<_>>>()?;
    let traffic = traffic?;
    let router_zids: Vec<String> = traffic.iter().map(|(_, t)| t.zid.clone()).collect();
    let mut own = vec![0u64; b.partitions];
    let mut foreign = vec![0u64; b.partitions];
    let mut between = 0;
    let mut router_figures = Vec::new();
    for (i, (query_zid, t)) in traffic.iter().enumerate() {
        let mut links = Vec::new();
        for s in &t.sessions {
            if &s.peer == query_zid {
                continue;
            }
            let tx_by: BTreeMap<String, u64> = names
                .iter()
                .zip(&keys)
                .map(|(n, k)| (n.clone(), s.key(k).tx_puts))
                .collect();
            let to = if let Some(j) = router_zids.iter().position(|z| z == &s.peer) {
                between += tx_by.values().sum::<u64>();
                format!("router {}", j + 1)
            } else {
                match partition_of(s, &keys) {
                    Some(p) => {
                        for (q, (_, sent)) in tx_by.iter().enumerate() {
                            match q == p {
                                true => own[p] += sent,
                                false => foreign[p] += sent,
                            }
                        }
                        format!("partition {}", names[p])
                    }
                    None => "other".to_string(),
                }
            };
            links.push(LinkFigures {
                to,
                tx_puts: s.puts.tx_puts,
                rx_puts: s.puts.rx_puts,
                tx_puts_by_partition: tx_by,
            });
        }
        links.sort_by(|a, b| a.to.cmp(&b.to));
        router_figures.push(RouterFigures {
            name: format!("router {}", i + 1),
            zid: t.zid.clone(),
            cpu_s: cpu.get(i).copied().unwrap_or(f64::NAN),
            links,
        });
    }
    let parts: Vec<PartFigures> = figures
        .into_iter()
        .enumerate()
        .map(|(i, fleet)| PartFigures {
            name: names[i].clone(),
            vehicles: specs[i].clone(),
            own_puts_received: own[i],
            foreign_puts_received: foreign[i],
            host_cpu_s: hosts
                .as_ref()
                .map(|_| fleet.cpu_s_services + cpu.get(i).copied().unwrap_or(f64::NAN)),
            fleet,
        })
        .collect();
    let cpu_s_services = parts.iter().map(|p| p.fleet.cpu_s_services).sum();
    let busy: Vec<f64> = parts
        .iter()
        .filter_map(|p| p.fleet.host_busy_cores)
        .collect();
    let machine_busy_cores =
        (busy.len() == parts.len()).then(|| busy.iter().sum::<f64>() / busy.len() as f64);
    let baseline = match baseline {
        true => Some(fleet::fleet(&b.fleet).context("the baseline: one trio of the whole fleet")?),
        false => None,
    };
    Ok(PartitionFigures {
        setup: format!(
            "fleet in {} partitions, {}: {}",
            b.partitions,
            match b.routers {
                Routers::One => "one router".to_string(),
                Routers::Mesh => format!("a mesh of {} routers on loopback", b.partitions),
                Routers::Hosts => format!(
                    "{} network-namespace hosts on one LAN, a router each, meshed",
                    b.partitions
                ),
            },
            parts
                .first()
                .map_or(String::new(), |p| p.fleet.setup.clone())
        ),
        vehicles: b.fleet.vehicles,
        late_commands: parts.iter().map(|p| p.fleet.late_commands).sum(),
        failsafe_steps: parts.iter().map(|p| p.fleet.failsafe_steps).sum(),
        conflicts: parts.iter().map(|p| p.fleet.conflicts).sum(),
        latency_us_p99: parts
            .iter()
            .map(|p| p.fleet.latency_us_p99)
            .fold(0.0, f64::max),
        cpu_vs_baseline: baseline
            .as_ref()
            .map(|bl| cpu_s_services / bl.cpu_s_services),
        cpu_s_services,
        puts_between_routers: between,
        machine_busy_cores,
        busy_cores_per_partition: machine_busy_cores.map(|c| c / b.partitions as f64),
        partitions: parts,
        routers: router_figures,
        baseline,
    })
}

/// Reads each router's traffic every 0.1 s while the partitions run (a
/// session that closes takes its counts with it: its last reading is
/// kept, short of at most its last 0.1 s).
struct Monitor {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: std::thread::JoinHandle<Result<Vec<(String, RouterTraffic)>>>,
}

impl Monitor {
    fn start(eps: &[String]) -> Result<Self> {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let eps = eps.to_vec();
        let flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name("traffic".into())
            .spawn(move || watch(&eps, &flag))
            .context("starting the traffic monitor thread")?;
        Ok(Monitor { stop, thread })
    }

    /// One last reading, then the merged traffic of each router (with the
    /// id of the monitor's own session on it).
    fn stop(self) -> Result<Vec<(String, RouterTraffic)>> {
        self.stop.store(true, std::sync::atomic::Ordering::Release);
        self.thread
            .join()
            .unwrap_or_else(|_| Err(anyhow::anyhow!("the traffic monitor panicked")))
    }
}

fn watch(
    eps: &[String],
    stop: &std::sync::atomic::AtomicBool,
) -> Result<Vec<(String, RouterTraffic)>> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .context("a runtime to read the routers' statistics")?;
    rt.block_on(async {
        let mut sessions = Vec::new();
        for ep in eps {
            let args = auvtwin_node::ZenohArgs {
                connect: vec![ep.clone()],
                mode: Some(auvtwin_node::Mode::Client),
                insecure: !auvtwin_node::net::listen_is_safe(ep),
                ..Default::default()
            };
            sessions.push(args.open().await?);
        }
        let mut merged: Vec<Option<RouterTraffic>> = vec![None; eps.len()];
        loop {
            let last = stop.load(std::sync::atomic::Ordering::Acquire);
            for (i, session) in sessions.iter().enumerate() {
                let me = session.zid().to_string();
                let all = auvtwin_node::traffic::routers(session, Duration::from_secs(1)).await?;
                let Some(now) = all.into_iter().find(|r| r.session(&me).is_some()) else {
                    continue;
                };
                merged[i] = Some(match merged[i].take() {
                    None => now,
                    Some(mut old) => {
                        for s in now.sessions {
                            match old.sessions.iter_mut().find(|o| o.peer == s.peer) {
                                Some(o) => *o = s,
                                None => old.sessions.push(s),
                            }
                        }
                        old
                    }
                });
            }
            if last {
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let mut out = Vec::new();
        for ((session, ep), t) in sessions.into_iter().zip(eps).zip(merged) {
            let me = session.zid().to_string();
            let _ = session.close().await;
            let t = t.with_context(|| format!("the router on {ep} gave no statistics"))?;
            out.push((me, t));
        }
        Ok(out)
    })
}
