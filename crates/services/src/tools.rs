//! Tools on the wire, like `ros2 topic echo`: `echo` prints samples decoded,
//! `status` prints every live service's status per vehicle, `set-reference`
//! gives a vehicle a new reference.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use auvtwin_node::NodeError;
use auvtwin_wire::{
    decode, decode_for, keys, DecodeError, Kind, ModelMsg, ReferenceMsg, Role, RpmMsg, StateMsg,
    StatusMsg, Vehicles, SCHEMA,
};

/// What a tool could not do, naming the vehicle, the key or the wait.
#[derive(Debug, thiserror::Error)]
pub enum ToolError {
    #[error(transparent)]
    Node(#[from] NodeError),
    #[error(transparent)]
    Vehicle(#[from] auvtwin_wire::VehicleError),
    #[error("no state of {vehicle} within {wait_s} s")]
    NoState { vehicle: String, wait_s: f64 },
    #[error("{vehicle}'s state has another schema")]
    OtherSchema { vehicle: String },
    #[error("no controller serves {vehicle} (no {token} within {wait_s} s)")]
    NoController {
        vehicle: String,
        token: String,
        wait_s: f64,
    },
    #[error("the reference")]
    Encode(#[from] auvtwin_wire::EncodeError),
}

type Result<T, E = ToolError> = std::result::Result<T, E>;

/// One sample as a line: the key, then the message's fields decoded by the
/// key's kind (`--json`: the payload as received).
pub fn describe(key: &str, bytes: &[u8], json: bool) -> String {
    if json {
        return format!("{key} {}", String::from_utf8_lossy(bytes));
    }
    let parsed = keys::parse(key);
    let vehicle = parsed.map_or("", |k| k.vehicle);
    let body = match parsed.map(|k| k.kind) {
        Some(Kind::State) => decode_for::<StateMsg>(bytes, vehicle).map(|m| {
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
        Some(Kind::Rpm) => decode_for::<RpmMsg>(bytes, vehicle).map(|m| {
            let r = m.r.map_or(String::new(), |r| format!(" r {r:.3}"));
            format!(
                "run {} k {} s {:.3} ds {:.3} model v{} {:?}{r} solve {:.1} us",
                m.run_id, m.k, m.s, m.ds, m.model_version, m.mode, m.solve_us
            )
        }),
        Some(Kind::Model | Kind::ModelHeld) => decode_for::<ModelMsg>(bytes, vehicle).map(|m| {
            format!(
                "model v{} N = {} input map {} dt {} samples {}",
                m.model.version,
                m.model.lifted_dim(),
                m.model.input_map,
                m.model.dt,
                m.model.provenance.samples
            )
        }),
        Some(Kind::Reference) => decode::<ReferenceMsg>(bytes).map(|m| {
            let pts: Vec<String> = m.points.iter().map(|(t, v)| format!("{t}:{v}")).collect();
            let period = m.period.map_or(String::new(), |p| format!(" period {p}"));
            format!("reference {}{period}", pts.join(","))
        }),
        Some(Kind::Status) => decode::<StatusMsg>(bytes).map(|m| {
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
        Some(Kind::Drift) => decode_for::<auvtwin_wire::DriftMsg>(bytes, vehicle).map(|m| {
            let change = m
                .change_k
                .map_or(String::new(), |c| format!(" change at k {c}"));
            format!(
                "drift k {} t {:.2} statistic {:.2} threshold {:.2}{}{change} model v{}",
                m.k,
                m.t,
                m.statistic,
                m.threshold,
                if m.alarm { " ALARM" } else { "" },
                m.model_version
            )
        }),
        Some(Kind::Health) => decode_for::<auvtwin_wire::HealthMsg>(bytes, vehicle)
            .map(|m| format!("health {m}, {} samples", m.samples)),
        Some(Kind::Alive) | None => Ok(format!(
            "{} bytes {}",
            bytes.len(),
            String::from_utf8_lossy(bytes)
        )),
    };
    match body {
        Ok(b) => format!("{key} {b}"),
        Err(e) => format!("{key} undecodable: {}", auvtwin_wire::error_chain(&e)),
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
        .map_err(NodeError::zenoh("subscribing", keyexpr))?;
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
        .map_err(NodeError::zenoh("subscribing", "auv/*/status/*"))?;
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
        let pick = |k: &str| {
            m.counters.get(k).map(|v| {
                if v.fract() == 0.0 {
                    format!(" {k}={v}")
                } else {
                    format!(" {k}={v:.3}")
                }
            })
        };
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
            "drift_alarm",
            "drift_statistic",
            "drift_alarms",
            "drag_ratio",
            "thrust_ratio",
            "mass_ratio",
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
            .map_err(NodeError::zenoh("subscribing", keys::state(vehicle)))?;
        let t = loop {
            let left = budget.saturating_sub(started.elapsed());
            let no_state = || ToolError::NoState {
                vehicle: vehicle.to_string(),
                wait_s: wait,
            };
            let s = tokio::time::timeout(left, sub.recv_async())
                .await
                .map_err(|_| no_state())?
                .map_err(|_| no_state())?;
            match decode_for::<StateMsg>(&s.payload().to_bytes(), vehicle) {
                Ok(m) => break m.t,
                Err(DecodeError::Schema { .. }) => {
                    return Err(ToolError::OtherSchema {
                        vehicle: vehicle.to_string(),
                    })
                }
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
    let bytes = auvtwin_wire::encode(&msg)?;
    let key = keys::reference(vehicle);
    let publisher = session
        .declare_publisher(key.clone())
        .await
        .map_err(NodeError::zenoh("declaring the publisher", key.clone()))?;
    // The vehicle's controller must be alive (its liveliness token: a
    // fleet's controller subscribes to every vehicle's reference key, so a
    // matching subscriber alone says nothing of this vehicle), and its
    // subscription known here: a put before that goes nowhere.
    let alive = format!("{}/**", keys::alive(vehicle, Role::Controller));
    loop {
        let replies = session
            .liveliness()
            .get(alive.clone())
            .timeout(Duration::from_millis(500))
            .await
            .map_err(NodeError::zenoh("asking for the token", alive.clone()))?;
        let mut found = false;
        while let Ok(r) = replies.recv_async().await {
            found |= r.result().is_ok();
        }
        let matching = publisher
            .matching_status()
            .await
            .map_err(NodeError::zenoh("matching", key.clone()))?
            .matching();
        if found && matching {
            break;
        }
        if started.elapsed() >= budget {
            return Err(ToolError::NoController {
                vehicle: vehicle.to_string(),
                token: alive,
                wait_s: wait,
            });
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    publisher
        .put(bytes)
        .await
        .map_err(NodeError::zenoh("putting", key))?;
    Ok(msg)
}
