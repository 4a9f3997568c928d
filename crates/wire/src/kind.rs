//! The kinds of key under `auv/{vehicle}/` and the services that speak on
//! them, as enums: a new kind or service is a compile error at every match
//! that must handle it, not a string nobody checks.

use serde::{Deserialize, Serialize};

/// What a key under `auv/{vehicle}/` carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kind {
    /// `auv/{v}/state`: the vehicle's state (twin or ROS 2 bridge).
    State,
    /// `auv/{v}/rpm`: the controller's command.
    Rpm,
    /// `auv/{v}/reference`: the setpoint schedule.
    Reference,
    /// `auv/{v}/model`: the identifier's model (and its queryable).
    Model,
    /// `auv/{v}/model/held`: a controller's reply with the model it holds.
    ModelHeld,
    /// `auv/{v}/status/{service}`: a service's health and counters.
    Status,
    /// Liveliness `auv/{v}/alive/{service}`.
    Alive,
    /// `auv/{v}/drift`: the identifier's change detector.
    Drift,
    /// `auv/{v}/health`: the vehicle's physics fitted back, as ratios.
    Health,
}

impl Kind {
    /// Every kind, in key order.
    pub const ALL: [Kind; 9] = [
        Kind::State,
        Kind::Rpm,
        Kind::Reference,
        Kind::Model,
        Kind::ModelHeld,
        Kind::Status,
        Kind::Alive,
        Kind::Drift,
        Kind::Health,
    ];

    /// The key's chunks after the vehicle: `state`, `model/held`, …
    pub fn as_str(self) -> &'static str {
        match self {
            Kind::State => "state",
            Kind::Rpm => "rpm",
            Kind::Reference => "reference",
            Kind::Model => "model",
            Kind::ModelHeld => "model/held",
            Kind::Status => "status",
            Kind::Alive => "alive",
            Kind::Drift => "drift",
            Kind::Health => "health",
        }
    }

    /// The kind named by the chunks after the vehicle (`kind` and what
    /// follows it), and what is left after the kind's own chunks.
    pub fn split<'a>(kind: &str, rest: &'a str) -> Option<(Kind, &'a str)> {
        Some(match (kind, rest) {
            ("state", "") => (Kind::State, ""),
            ("rpm", "") => (Kind::Rpm, ""),
            ("reference", "") => (Kind::Reference, ""),
            ("model", "") => (Kind::Model, ""),
            ("model", "held") => (Kind::ModelHeld, ""),
            ("status", r) if !r.is_empty() => (Kind::Status, r),
            ("alive", r) if !r.is_empty() => (Kind::Alive, r),
            ("drift", "") => (Kind::Drift, ""),
            ("health", "") => (Kind::Health, ""),
            _ => return None,
        })
    }

    /// `auv/{v}/{kind}` (for status and liveliness, the service follows).
    pub fn key(self, vehicle: &str) -> String {
        format!("auv/{vehicle}/{}", self.as_str())
    }

    /// The kinds that carry a payload a vehicle's service reads (a JSON
    /// message with a schema).
    pub fn has_payload(self) -> bool {
        !matches!(self, Kind::Alive)
    }
}

impl std::fmt::Display for Kind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// An unknown kind or service name, naming it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {what} {name:?} (expected one of: {expected})")]
pub struct UnknownName {
    pub what: &'static str,
    pub name: String,
    pub expected: String,
}

impl std::str::FromStr for Kind {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, UnknownName> {
        Kind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| UnknownName {
                what: "kind",
                name: s.to_string(),
                expected: Kind::ALL.map(Kind::as_str).join(", "),
            })
    }
}

/// A service of the system: the last chunk of its status key and of its
/// liveliness token.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// The simulated vehicle: publishes states, takes commands.
    Twin,
    /// The MPC.
    Controller,
    /// The online Koopman fit.
    Identifier,
    /// The rerun plots.
    Visualizer,
    /// The bridge to a vehicle that speaks ROS 2: it stands where the twin
    /// stands.
    Ros2,
}

impl Role {
    pub const ALL: [Role; 5] = [
        Role::Twin,
        Role::Controller,
        Role::Identifier,
        Role::Visualizer,
        Role::Ros2,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Role::Twin => "twin",
            Role::Controller => "controller",
            Role::Identifier => "identifier",
            Role::Visualizer => "visualizer",
            Role::Ros2 => "ros2",
        }
    }

    /// Whether this service is where a vehicle's states come from (the
    /// vehicles `--vehicles '*'` serves are those with a live source).
    pub fn is_source(self) -> bool {
        matches!(self, Role::Twin | Role::Ros2)
    }

    /// Whether several instances of it may serve one vehicle, one active
    /// and standbys (which then watch each other's tokens).
    pub fn has_instances(self) -> bool {
        matches!(self, Role::Controller | Role::Identifier)
    }
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Role {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, UnknownName> {
        Role::ALL
            .into_iter()
            .find(|r| r.as_str() == s)
            .ok_or_else(|| UnknownName {
                what: "service",
                name: s.to_string(),
                expected: Role::ALL.map(Role::as_str).join(", "),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_and_role_reads_back_from_its_name() {
        for k in Kind::ALL {
            assert_eq!(k.as_str().parse::<Kind>(), Ok(k));
        }
        for r in Role::ALL {
            assert_eq!(r.as_str().parse::<Role>(), Ok(r));
        }
        let e = "rmp".parse::<Kind>().unwrap_err().to_string();
        assert!(e.contains("\"rmp\"") && e.contains("rpm"), "{e}");
        assert_eq!(Kind::split("model", "held"), Some((Kind::ModelHeld, "")));
        assert_eq!(Kind::split("status", "twin"), Some((Kind::Status, "twin")));
        assert_eq!(Kind::split("status", ""), None);
        assert_eq!(Kind::split("state", "x"), None);
    }
}
