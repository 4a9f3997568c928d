//! Tools on the wire, like `ros2 topic echo`: `echo` prints samples decoded,
//! `status` prints every live service's status per vehicle, `set-reference`
//! gives a vehicle a new reference.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use auvtwin_wire::{
    decode, decode_for, keys, DecodeError, ModelMsg, ReferenceMsg, RpmMsg, StateMsg, StatusMsg,
    Vehicles, SCHEMA,
};

/// One sample as a line: the key, then the message's fields decoded by the
/// key's kind (`--json`: the payload as received).
pub fn describe(key: &str, bytes: &[u8], json: bool) -> String {
    if json {
        return format!("{key} {}", String::from_utf8_lossy(bytes));
    }
    let (vehicle, kind) = keys::parse(key).map_or(("", ""), |k| (k.vehicle, k.kind));
    let body = match kind {
        "state" => decode_for::<StateMsg>(bytes, vehicle).map(|m| {
            let mut line = format!(
                "run {} k {} t {:.3} v {:.4} s {:.3}",
                m.run_id, m.k, m.t, m.v, m.s
            );
            if m.failsafe {
                line.push_str(" failsafe");
            }
            for e in &m.events {
                line.push_str(&format!(" event {}×{}", e.parameter, e.scale));
            }
            line
        }),
        "rpm" => decode_for::<RpmMsg>(bytes, vehicle).map(|m| {
            let r = m.r.map_or(String::new(), |r| format!(" r {r:.3}"));
            format!(
                "run {} k {} s {:.3} ds {:.3} model v{} {:?}{r} solve {:.1} us",
                m.run_id, m.k, m.s, m.ds, m.model_version, m.mode, m.solve_us
            )
        }),
        "model" => decode_for::<ModelMsg>(bytes, vehicle).map(|m| {
            format!(
                "model v{} N = {} input map {} dt {} samples {}",
                m.model.version,
                m.model.lifted_dim(),
                m.model.input_map,
                m.model.dt,
                m.model.provenance.samples
            )
        }),
        "reference" => decode::<ReferenceMsg>(bytes).map(|m| {
            let pts: Vec<String> = m.points.iter().map(|(t, v)| format!("{t}:{v}")).collect();
            let period = m.period.map_or(String::new(), |p| format!(" period {p}"));
            format!("reference {}{period}", pts.join(","))
        }),
        "status" => decode::<StatusMsg>(bytes).map(|m| {
            let counters: Vec<String> =
                m.counters.iter().map(|(k, v)| format!("{k}={v}")).collect();
            format!(
                "{} {} up {:.1} s {}",
                m.service,
                m.state,
                m.uptime_s,
                counters.join(" ")
            )
        }),
        _ => Ok(format!(
            "{} bytes {}",
            bytes.len(),
            String::from_utf8_lossy(bytes)
        )),
    };
    match body {
        Ok(b) => format!("{key} {b}"),
        Err(e) => format!("{key} undecodable: {e}"),
    }
}

/// `auvtwin echo`: prints each sample on `keyexpr` until `count` samples,
/// `duration` or `stop`.
pub async fn echo(
    session: &zenoh::Session,
    keyexpr: &str,
    json: bool,
    count: Option<u64>,
    duration: Option<f64>,
    stop: impl std::future::Future<Output = ()>,
) -> Result<u64> {
    let sub = session
        .declare_subscriber(keyexpr.to_string())
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to {keyexpr:?}: {e}"))?;
    let deadline = duration.map(|d| tokio::time::Instant::now() + Duration::from_secs_f64(d));
    let mut seen = 0u64;
    tokio::pin!(stop);
    loop {
        if count.is_some_and(|c| seen >= c) {
            break;
        }
        let sleep = async {
            match deadline {
                Some(d) => tokio::time::sleep_until(d).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            s = sub.recv_async() => {
                let Ok(s) = s else { break };
                let bytes = s.payload().to_bytes();
                println!("{}", describe(s.key_expr().as_str(), &bytes, json));
                seen += 1;
            }
            _ = sleep => break,
            _ = &mut stop => break,
        }
    }
    Ok(seen)
}

/// The newest status of each (vehicle, service) seen.
pub type Statuses = BTreeMap<(String, String), StatusMsg>;

/// `auvtwin status`: the statuses of the vehicles in `vehicles` published
/// within `wait` (services publish theirs every second).
pub async fn status(session: &zenoh::Session, vehicles: &Vehicles, wait: f64) -> Result<Statuses> {
    let sub = session
        .declare_subscriber("auv/*/status/*")
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to statuses: {e}"))?;
    let mut out = Statuses::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(wait);
    loop {
        tokio::select! {
            s = sub.recv_async() => {
                let Ok(s) = s else { break };
                let key = s.key_expr().as_str().to_string();
                let Some(k) = keys::parse(&key) else { continue };
                if !vehicles.contains(k.vehicle) {
                    continue;
                }
                if let Ok(m) = decode::<StatusMsg>(&s.payload().to_bytes()) {
                    out.insert((k.vehicle.to_string(), m.service.clone()), m);
                }
            }
            _ = tokio::time::sleep_until(deadline) => break,
        }
    }
    Ok(out)
}

/// `auvtwin status` as a table: one line per vehicle and service.
pub fn status_table(statuses: &Statuses) -> String {
    let mut out = String::new();
    for ((vehicle, service), m) in statuses {
        let pick = |k: &str| m.counters.get(k).map(|v| format!(" {k}={v}"));
        let wanted = [
            "step",
            "model_version",
            "commands",
            "failsafe_steps",
            "late_commands",
            "models",
            "samples",
            "qp_clamped",
            "fallbacks",
            "rejected",
        ];
        let counters: String = wanted.iter().filter_map(|k| pick(k)).collect();
        out.push_str(&format!(
            "{vehicle:<10} {service:<11} {:<8} up {:>8.1} s{counters}\n",
            m.state, m.uptime_s
        ));
    }
    out
}

/// `auvtwin set-reference`: puts `reference` on the vehicle's reference key
/// once a subscriber (the vehicle's controller) matches it, within
/// `wait` seconds. With `from_now`, the times are relative to the vehicle's
/// current `t` (read from its next state).
pub async fn set_reference(
    session: &zenoh::Session,
    vehicle: &str,
    mut points: Vec<(f64, f64)>,
    period: Option<f64>,
    from_now: bool,
    wait: f64,
) -> Result<ReferenceMsg> {
    keys::check_vehicle(vehicle)?;
    let started = Instant::now();
    let budget = Duration::from_secs_f64(wait);
    if from_now {
        let sub = session
            .declare_subscriber(keys::state(vehicle))
            .await
            .map_err(|e| anyhow::anyhow!("subscribing to {vehicle}'s state: {e}"))?;
        let t = loop {
            let left = budget.saturating_sub(started.elapsed());
            let s = tokio::time::timeout(left, sub.recv_async())
                .await
                .map_err(|_| anyhow::anyhow!("--from-now: no state of {vehicle} within {wait} s"))?
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            match decode_for::<StateMsg>(&s.payload().to_bytes(), vehicle) {
                Ok(m) => break m.t,
                Err(DecodeError::Schema { .. }) => bail!("{vehicle}'s state has another schema"),
                Err(_) => continue,
            }
        };
        for p in &mut points {
            p.0 += t;
        }
    }
    let msg = ReferenceMsg {
        schema: SCHEMA,
        points,
        period,
    };
    let bytes = auvtwin_wire::encode(&msg).context("the reference")?;
    let key = keys::reference(vehicle);
    let publisher = session
        .declare_publisher(key.clone())
        .await
        .map_err(|e| anyhow::anyhow!("declaring {key}: {e}"))?;
    // The vehicle's controller must be alive (its liveliness token: a
    // fleet's controller subscribes to every vehicle's reference key, so a
    // matching subscriber alone says nothing of this vehicle), and its
    // subscription known here: a put before that goes nowhere.
    let alive = keys::alive(vehicle, "controller");
    loop {
        let replies = session
            .liveliness()
            .get(alive.clone())
            .timeout(Duration::from_millis(500))
            .await
            .map_err(|e| anyhow::anyhow!("{alive}: {e}"))?;
        let mut found = false;
        while let Ok(r) = replies.recv_async().await {
            found |= r.result().is_ok();
        }
        let matching = publisher
            .matching_status()
            .await
            .map_err(|e| anyhow::anyhow!("{key}: {e}"))?
            .matching();
        if found && matching {
            break;
        }
        if started.elapsed() >= budget {
            bail!("no controller serves {vehicle} (no {alive} within {wait} s)");
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    publisher
        .put(bytes)
        .await
        .map_err(|e| anyhow::anyhow!("putting {key}: {e}"))?;
    Ok(msg)
}

/// `auvtwin echo`.
#[derive(clap::Args, Debug)]
pub struct EchoArgs {
    #[command(flatten)]
    pub zenoh: auvtwin_node::ZenohArgs,
    /// Key expression, e.g. `auv/auv1/state`, `auv/*/rpm`, `auv/**`.
    pub keyexpr: String,
    /// Print each payload as received (JSON) instead of decoded.
    #[arg(long)]
    pub json: bool,
    /// Exit after this many samples.
    #[arg(long)]
    pub count: Option<u64>,
    /// Exit after this many seconds.
    #[arg(long)]
    pub duration: Option<f64>,
}

/// `auvtwin status`.
#[derive(clap::Args, Debug)]
pub struct StatusArgs {
    #[command(flatten)]
    pub zenoh: auvtwin_node::ZenohArgs,
    /// The vehicles to show (default: every vehicle heard from).
    #[command(flatten)]
    pub vehicles: auvtwin_node::VehicleArgs,
    /// Seconds to listen (services publish their status every second).
    #[arg(long, default_value_t = 2.5)]
    pub wait: f64,
    /// One JSON object: `{vehicle: {service: status}}`.
    #[arg(long)]
    pub json: bool,
}

/// `auvtwin set-reference`.
#[derive(clap::Args, Debug)]
pub struct SetReferenceArgs {
    #[command(flatten)]
    pub zenoh: auvtwin_node::ZenohArgs,
    /// The vehicle.
    #[arg(long, value_name = "ID", default_value = "auv1")]
    pub vehicle: String,
    /// Setpoints `t:v,t:v,…` (simulated seconds, m/s).
    pub points: String,
    /// Repeat the schedule with this period (s).
    #[arg(long)]
    pub period: Option<f64>,
    /// Times are relative to the vehicle's current `t` (read from its next state).
    #[arg(long)]
    pub from_now: bool,
    /// Seconds to wait for the vehicle's controller (and, with --from-now, its state).
    #[arg(long, default_value_t = 5.0)]
    pub wait: f64,
}

/// Runs `auvtwin echo`.
pub async fn run_echo(a: EchoArgs, stop: impl std::future::Future<Output = ()>) -> Result<()> {
    if let Some(d) = a.duration {
        if !(d.is_finite() && d > 0.0) {
            bail!("--duration must be > 0, got {d}");
        }
    }
    let session = a.zenoh.open().await?;
    let r = echo(&session, &a.keyexpr, a.json, a.count, a.duration, stop).await;
    let _ = session.close().await;
    r.map(|_| ())
}

/// Runs `auvtwin status`.
pub async fn run_status(a: StatusArgs) -> Result<()> {
    if !(a.wait.is_finite() && a.wait > 0.0) {
        bail!("--wait must be > 0, got {}", a.wait);
    }
    let vehicles = if a.vehicles.vehicle.is_none() && a.vehicles.vehicles.is_none() {
        Vehicles::Alive
    } else {
        a.vehicles.resolve()?
    };
    let session = a.zenoh.open().await?;
    let statuses = status(&session, &vehicles, a.wait).await;
    let _ = session.close().await;
    let statuses = statuses?;
    if a.json {
        let mut doc: BTreeMap<&str, BTreeMap<&str, &StatusMsg>> = BTreeMap::new();
        for ((v, s), m) in &statuses {
            doc.entry(v).or_default().insert(s, m);
        }
        println!("{}", serde_json::to_string(&doc)?);
    } else if statuses.is_empty() {
        bail!("no service status heard within {} s", a.wait);
    } else {
        print!("{}", status_table(&statuses));
    }
    Ok(())
}

/// Runs `auvtwin set-reference`.
pub async fn run_set_reference(a: SetReferenceArgs) -> Result<()> {
    let parsed = auvtwin_domain::Reference::parse_inline(&a.points)
        .with_context(|| format!("set-reference {:?}", a.points))?;
    let checked = auvtwin_domain::Reference {
        period: a.period,
        ..parsed
    };
    checked.validate().context("set-reference")?;
    let session = a.zenoh.open().await?;
    let r = set_reference(
        &session,
        &a.vehicle,
        checked.points,
        a.period,
        a.from_now,
        a.wait,
    )
    .await;
    let _ = session.close().await;
    let msg = r?;
    let pts: Vec<String> = msg
        .points
        .iter()
        .map(|(t, v)| format!("{t:.3}:{v}"))
        .collect();
    eprintln!(
        "{}: reference {}",
        keys::reference(&a.vehicle),
        pts.join(",")
    );
    Ok(())
}
