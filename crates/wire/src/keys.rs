//! Key expressions, all under `auv/{vehicle}/`, their typed parsing, and the
//! vehicle sets a service serves (`--vehicle ID`, `--vehicles SPEC`).

use crate::{Kind, Role};

/// `auv/{v}/state`
pub fn state(v: &str) -> String {
    Kind::State.key(v)
}
/// `auv/{v}/rpm`
pub fn rpm(v: &str) -> String {
    Kind::Rpm.key(v)
}
/// `auv/{v}/reference`
pub fn reference(v: &str) -> String {
    Kind::Reference.key(v)
}
/// `auv/{v}/model`
pub fn model(v: &str) -> String {
    Kind::Model.key(v)
}
/// `auv/{v}/model/held`: a controller's replies to model queries with the
/// model it holds (the identifier's own are on `auv/{v}/model`), a key of
/// its own so that access control can tell them apart.
pub fn model_held(v: &str) -> String {
    Kind::ModelHeld.key(v)
}
/// `auv/{v}/model/**`: what a model query asks, answered on `auv/{v}/model`
/// (the identifier) and `auv/{v}/model/held` (controllers).
pub fn model_query(v: &str) -> String {
    format!("auv/{v}/model/**")
}
/// `auv/{v}/drift`
pub fn drift(v: &str) -> String {
    Kind::Drift.key(v)
}
/// `auv/{v}/health`
pub fn health(v: &str) -> String {
    Kind::Health.key(v)
}
/// `auv/{v}/status/{service}`
pub fn status(v: &str, role: Role) -> String {
    format!("auv/{v}/status/{role}")
}
/// Liveliness token `auv/{v}/alive/{service}`
pub fn alive(v: &str, role: Role) -> String {
    format!("auv/{v}/alive/{role}")
}

/// The vehicle chunk of a key expression covering every vehicle whose id
/// starts with `prefix`: `*` (every vehicle) or `{prefix}$*`.
pub fn vehicle_chunk(prefix: &str) -> String {
    match prefix {
        "" => "*".to_string(),
        p => format!("{p}$*"),
    }
}

/// Every vehicle's key of one kind, or those of the vehicles whose id
/// starts with `prefix`: `auv/*/state`, `auv/a$*/state`.
pub fn every(prefix: &str, kind: Kind) -> String {
    format!("auv/{}/{}", vehicle_chunk(prefix), kind.as_str())
}

/// Liveliness tokens of `role` of every vehicle (whose id starts with
/// `prefix`): `auv/*/alive/{service}`.
pub fn every_alive(prefix: &str, role: Role) -> String {
    format!("auv/{}/alive/{role}", vehicle_chunk(prefix))
}

/// A model query for every vehicle (whose id starts with `prefix`):
/// `auv/*/model/**`.
pub fn every_model_query(prefix: &str) -> String {
    format!("auv/{}/model/**", vehicle_chunk(prefix))
}

/// A key split into its vehicle, its kind and what follows it (the service
/// of a status key or a token): `auv/{vehicle}/{kind}[/{rest}]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Key<'a> {
    pub vehicle: &'a str,
    pub kind: Kind,
    /// What follows the kind (`twin` in `auv/v/alive/twin`), empty if nothing.
    pub rest: &'a str,
}

impl Key<'_> {
    /// The service a status key or a token names.
    pub fn role(&self) -> Option<Role> {
        match self.kind {
            Kind::Status | Kind::Alive => self.rest.parse().ok(),
            _ => None,
        }
    }
}

/// Parses `auv/{vehicle}/{kind}[/{rest}]`; None if the key is not of that
/// shape, its kind is unknown or the vehicle id is not valid.
pub fn parse(key: &str) -> Option<Key<'_>> {
    let after = key.strip_prefix("auv/")?;
    let (vehicle, after) = after.split_once('/')?;
    check_vehicle(vehicle).ok()?;
    let (kind, rest) = after.split_once('/').unwrap_or((after, ""));
    let (kind, rest) = Kind::split(kind, rest)?;
    Some(Key {
        vehicle,
        kind,
        rest,
    })
}

/// A vehicle id or vehicle set that cannot be used, naming it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum VehicleError {
    #[error("vehicle id {0:?} must be 1 to 64 characters of letters, digits, '_' or '-'")]
    Id(String),
    #[error("vehicle set {spec:?}: {why}")]
    Spec { spec: String, why: String },
    #[error("no vehicle to serve")]
    Empty,
}

/// Checks a vehicle id: non-empty, at most 64 characters of `[A-Za-z0-9_-]`
/// (no key-expression wildcards or separators).
pub fn check_vehicle(v: &str) -> Result<(), VehicleError> {
    if v.is_empty()
        || v.len() > 64
        || !v
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    {
        return Err(VehicleError::Id(v.to_string()));
    }
    Ok(())
}

/// Most vehicles one set may list.
pub const MAX_VEHICLES: usize = 100_000;

/// The vehicles a service serves.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Vehicles {
    /// These, in this order.
    List(Vec<String>),
    /// Every vehicle whose id starts with this prefix (`''`: every
    /// vehicle) and whose twin or ROS 2 bridge is alive, joining and
    /// leaving while the service runs (`'*'`, `'a*'`).
    Alive(String),
}

impl Vehicles {
    /// One vehicle.
    pub fn one(v: &str) -> Result<Self, VehicleError> {
        check_vehicle(v)?;
        Ok(Vehicles::List(vec![v.to_string()]))
    }

    /// Parses a SPEC: `*`, or ids separated by commas where an id may carry
    /// one brace range of integers, e.g. `auv{1..100}`, `a1,b{1..3}`,
    /// `x{01..12}` (zero-padded to the width of the first bound).
    pub fn parse(spec: &str) -> Result<Self, VehicleError> {
        let bad = |why: String| VehicleError::Spec {
            spec: spec.to_string(),
            why,
        };
        let trimmed = spec.trim();
        if let Some(prefix) = trimmed.strip_suffix('*') {
            if prefix.is_empty() {
                return Ok(Vehicles::Alive(String::new()));
            }
            if !prefix.contains([',', '{', '}', '*']) {
                check_vehicle(prefix).map_err(|e| bad(format!("the prefix before '*': {e}")))?;
                return Ok(Vehicles::Alive(prefix.to_string()));
            }
        }
        if trimmed.is_empty() {
            return Err(bad("no vehicle listed".into()));
        }
        let mut out: Vec<String> = Vec::new();
        for (i, item) in trimmed.split(',').enumerate() {
            let item = item.trim();
            if item.is_empty() {
                return Err(bad(format!("item {} is empty", i + 1)));
            }
            if item == "*" {
                return Err(bad(
                    "'*' stands alone (every vehicle whose twin is alive), or ends one prefix ('a*')"
                        .into(),
                ));
            }
            match item.find('{') {
                None => {
                    if item.contains('}') {
                        return Err(bad(format!("{item:?} has '}}' without '{{'")));
                    }
                    check_vehicle(item).map_err(|e| bad(e.to_string()))?;
                    out.push(item.to_string());
                }
                Some(open) => {
                    let close = item[open..]
                        .find('}')
                        .map(|c| open + c)
                        .ok_or_else(|| bad(format!("{item:?}: '{{' is not closed")))?;
                    let (prefix, range, suffix) =
                        (&item[..open], &item[open + 1..close], &item[close + 1..]);
                    if suffix.contains('{') || suffix.contains('}') || prefix.contains('}') {
                        return Err(bad(format!("{item:?}: at most one brace range per id")));
                    }
                    let (lo, hi) = range.split_once("..").ok_or_else(|| {
                        bad(format!(
                            "{item:?}: the range {{{range}}} must be {{FIRST..LAST}}"
                        ))
                    })?;
                    let parse_bound = |b: &str| -> Result<u64, VehicleError> {
                        if b.is_empty() || !b.bytes().all(|c| c.is_ascii_digit()) {
                            return Err(bad(format!(
                                "{item:?}: range bound {b:?} is not a non-negative integer"
                            )));
                        }
                        b.parse::<u64>()
                            .map_err(|_| bad(format!("{item:?}: range bound {b:?} is too large")))
                    };
                    let (a, b) = (parse_bound(lo)?, parse_bound(hi)?);
                    if a > b {
                        return Err(bad(format!(
                            "{item:?}: the range runs backwards ({a} > {b})"
                        )));
                    }
                    if b - a >= MAX_VEHICLES as u64 {
                        return Err(bad(format!(
                            "{item:?}: {} vehicles (at most {MAX_VEHICLES})",
                            b - a + 1
                        )));
                    }
                    let width = if lo.len() > 1 && lo.starts_with('0') {
                        lo.len()
                    } else {
                        0
                    };
                    for n in a..=b {
                        let id = format!("{prefix}{n:0width$}{suffix}");
                        check_vehicle(&id).map_err(|e| bad(e.to_string()))?;
                        out.push(id);
                    }
                }
            }
            if out.len() > MAX_VEHICLES {
                return Err(bad(format!("more than {MAX_VEHICLES} vehicles")));
            }
        }
        let mut seen = std::collections::HashSet::with_capacity(out.len());
        for id in &out {
            if !seen.insert(id.as_str()) {
                return Err(bad(format!("{id:?} is listed twice")));
            }
        }
        Ok(Vehicles::List(out))
    }

    /// Whether `v` is in the set (for [`Vehicles::Alive`], whether its id
    /// has the prefix).
    pub fn contains(&self, v: &str) -> bool {
        match self {
            Vehicles::List(l) => l.iter().any(|x| x == v),
            Vehicles::Alive(prefix) => v.starts_with(prefix.as_str()),
        }
    }

    /// The listed vehicles (None for [`Vehicles::Alive`]).
    pub fn list(&self) -> Option<&[String]> {
        match self {
            Vehicles::List(l) => Some(l),
            Vehicles::Alive(_) => None,
        }
    }

    /// The prefix of a set of every live vehicle with it (None for a list).
    pub fn prefix(&self) -> Option<&str> {
        match self {
            Vehicles::List(_) => None,
            Vehicles::Alive(p) => Some(p),
        }
    }

    /// The first listed vehicle.
    pub fn first(&self) -> Option<&str> {
        self.list().and_then(|l| l.first()).map(String::as_str)
    }

    /// A set a service can serve: `'*'`, or a non-empty list of valid ids
    /// (a list built in code, not parsed, is checked here).
    pub fn check(&self) -> Result<(), VehicleError> {
        match self {
            Vehicles::List(l) if l.is_empty() => Err(VehicleError::Empty),
            Vehicles::List(l) => l.iter().try_for_each(|v| check_vehicle(v)),
            Vehicles::Alive(p) if p.is_empty() => Ok(()),
            Vehicles::Alive(p) => check_vehicle(p),
        }
    }
}

impl std::fmt::Display for Vehicles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Vehicles::Alive(p) => write!(f, "{p}*"),
            Vehicles::List(l) if l.len() <= 4 => f.write_str(&l.join(",")),
            Vehicles::List(l) => write!(f, "{},… ({} vehicles)", l[..3].join(","), l.len()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn list(spec: &str) -> Vec<String> {
        match Vehicles::parse(spec).unwrap() {
            Vehicles::List(l) => l,
            Vehicles::Alive(_) => panic!("{spec} is not a list"),
        }
    }

    #[test]
    fn specs_expand_ranges_lists_and_padding() {
        assert_eq!(list("auv1"), ["auv1"]);
        assert_eq!(list("a1,b{1..3}"), ["a1", "b1", "b2", "b3"]);
        assert_eq!(list("auv{1..100}").len(), 100);
        assert_eq!(list("auv{1..100}")[99], "auv100");
        assert_eq!(list("x{08..10}-s"), ["x08-s", "x09-s", "x10-s"]);
        assert_eq!(list(" a , b "), ["a", "b"]);
        assert_eq!(Vehicles::parse("*").unwrap(), Vehicles::Alive("".into()));
        assert_eq!(Vehicles::parse("a*").unwrap(), Vehicles::Alive("a".into()));
        assert!(Vehicles::parse("a*").unwrap().contains("a17"));
        assert!(!Vehicles::parse("a*").unwrap().contains("b1"));
        assert_eq!(every("a", Kind::State), "auv/a$*/state");
        assert_eq!(every("", Kind::Rpm), "auv/*/rpm");
    }

    #[test]
    fn bad_specs_name_the_spec_and_the_fault() {
        for (spec, needle) in [
            ("", "no vehicle"),
            ("a,,b", "item 2 is empty"),
            ("a,*", "stands alone"),
            ("auv{1..", "not closed"),
            ("auv{1-3}", "{FIRST..LAST}"),
            ("auv{3..1}", "backwards"),
            ("auv{a..3}", "not a non-negative integer"),
            ("a{1..2}{1..2}", "one brace range"),
            ("a/b", "letters, digits"),
            ("auv/*", "letters, digits"),
            ("a*b", "letters, digits"),
            ("a,b,a", "listed twice"),
            ("v{0..100000}", "at most 100000"),
        ] {
            let e = Vehicles::parse(spec).expect_err(spec).to_string();
            assert!(e.contains(needle), "{spec:?}: {e}");
            assert!(e.contains(&format!("{spec:?}")), "{spec:?}: {e}");
        }
    }

    #[test]
    fn keys_parse_into_vehicle_and_kind() {
        let k = parse("auv/auv7/state").unwrap();
        assert_eq!((k.vehicle, k.kind, k.rest), ("auv7", Kind::State, ""));
        let k = parse("auv/a-1/alive/twin").unwrap();
        assert_eq!((k.vehicle, k.kind, k.rest), ("a-1", Kind::Alive, "twin"));
        assert_eq!(k.role(), Some(Role::Twin));
        let k = parse("auv/a-1/model/held").unwrap();
        assert_eq!((k.kind, k.rest), (Kind::ModelHeld, ""));
        for bad in [
            "auv",
            "auv/",
            "auv/x",
            "auv//state",
            "x/a/state",
            "auv/a*/state",
            "auv/a/telemetry",
            "auv/a/state/x",
        ] {
            assert!(parse(bad).is_none(), "{bad}");
        }
    }
}
