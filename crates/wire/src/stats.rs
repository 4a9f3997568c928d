//! Typed statistics: each core keeps a struct of counters (like quinn's
//! `ConnectionStats`), its status payload lists them by name, and a fleet's
//! totals are their field-by-field sum. A counter is added in one place,
//! the struct; the status, the report and the totals follow.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::{DecodeError, Kind, Role, StatusMsg, SCHEMA};

/// A core's counters: summable field by field, listed by name.
pub trait Stats {
    /// Adds `other`'s counts to these (fleet totals).
    fn merge(&mut self, other: &Self);
    /// Each counter by name, for status payloads.
    fn fields(&self) -> Vec<(&'static str, u64)>;
}

/// Declares a struct of `u64` counters with [`Stats`] (merge and the list
/// of fields), `Default`, `Serialize` and `Deserialize` (every field
/// required: a report missing one, or naming one differently, does not
/// parse). The declaring crate depends on `serde`.
#[macro_export]
macro_rules! stats {
    (
        $(#[$meta:meta])*
        $vis:vis struct $name:ident {
            $( $(#[$fmeta:meta])* $field:ident ),* $(,)?
        }
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
        $vis struct $name {
            $( $(#[$fmeta])* pub $field: u64, )*
        }

        impl $crate::Stats for $name {
            fn merge(&mut self, other: &Self) {
                $( self.$field += other.$field; )*
            }
            fn fields(&self) -> Vec<(&'static str, u64)> {
                vec![ $( (stringify!($field), self.$field), )* ]
            }
        }
    };
}

/// Payloads refused, by the kind of key they came on, and those of them
/// that named another vehicle than their key's. Each refusal is logged:
/// the first of each kind at warn, then every 1000th.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rejections {
    by_kind: BTreeMap<Kind, u64>,
    misrouted: u64,
}

impl Rejections {
    /// Counts and logs a payload of `kind` for `vehicle` that was refused.
    pub fn count(&mut self, vehicle: &str, kind: Kind, err: &DecodeError) {
        let n = self.by_kind.entry(kind).or_default();
        *n += 1;
        let n = *n;
        if matches!(err, DecodeError::WrongVehicle { .. }) {
            self.misrouted += 1;
        }
        if n == 1 || n.is_multiple_of(1000) {
            tracing::warn!(
                key = %kind.key(vehicle),
                count = n,
                error = %crate::error_chain(err),
                "rejected payload"
            );
        }
    }

    /// Every refusal.
    pub fn total(&self) -> u64 {
        self.by_kind.values().sum()
    }

    /// Refusals of payloads of `kind`.
    pub fn of(&self, kind: Kind) -> u64 {
        self.by_kind.get(&kind).copied().unwrap_or(0)
    }

    /// Refusals of payloads naming another vehicle than their key's.
    pub fn misrouted(&self) -> u64 {
        self.misrouted
    }

    pub fn merge(&mut self, other: &Rejections) {
        for (k, n) in &other.by_kind {
            *self.by_kind.entry(*k).or_default() += n;
        }
        self.misrouted += other.misrouted;
    }

    /// `rejected`, `rejected.{kind}` and `misrouted`, for status payloads.
    pub fn fields(&self) -> Vec<(String, u64)> {
        let mut out = vec![("rejected".to_string(), self.total())];
        for (k, n) in &self.by_kind {
            out.push((format!("rejected.{}", k.as_str()), *n));
        }
        out.push(("misrouted".to_string(), self.misrouted));
        out
    }
}

/// A service's status for one vehicle: `state` (`running`, `stopping`),
/// its uptime, `stats` and the rejections by name, and `extra` gauges
/// (the step, the model version, …).
pub fn status_of<S: Stats>(
    role: Role,
    state: &str,
    uptime_s: f64,
    stats: &S,
    rejected: &Rejections,
    extra: &[(&str, f64)],
) -> StatusMsg {
    let mut counters: BTreeMap<String, f64> = stats
        .fields()
        .into_iter()
        .map(|(k, v)| (k.to_string(), v as f64))
        .collect();
    for (k, v) in rejected.fields() {
        counters.insert(k, v as f64);
    }
    for (k, v) in extra {
        counters.insert(k.to_string(), *v);
    }
    StatusMsg {
        schema: SCHEMA,
        service: role.as_str().to_string(),
        state: state.to_string(),
        uptime_s,
        counters,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    stats! {
        /// Two counters.
        struct Two {
            /// One.
            a,
            b,
        }
    }

    #[test]
    fn totals_are_the_sum_and_the_status_names_every_counter() {
        let mut x = Two { a: 1, b: 2 };
        x.merge(&Two { a: 10, b: 20 });
        assert_eq!(x, Two { a: 11, b: 22 });
        assert_eq!(x.fields(), [("a", 11), ("b", 22)]);
        let mut r = Rejections::default();
        let bad = DecodeError::WrongVehicle {
            what: "state",
            got: "b".into(),
            key: "a".into(),
        };
        r.count("a", Kind::State, &bad);
        r.count("a", Kind::Rpm, &bad);
        r.count("a", Kind::Rpm, &bad);
        assert_eq!((r.total(), r.of(Kind::Rpm), r.misrouted()), (3, 2, 3));
        let st = status_of(Role::Twin, "running", 1.5, &x, &r, &[("step", 7.0)]);
        assert_eq!(st.counters["a"], 11.0);
        assert_eq!(st.counters["rejected"], 3.0);
        assert_eq!(st.counters["rejected.rpm"], 2.0);
        assert_eq!(st.counters["misrouted"], 3.0);
        assert_eq!(st.counters["step"], 7.0);
        assert_eq!(st.service, "twin");
        // A report missing a counter does not parse.
        assert!(serde_json::from_str::<Two>(r#"{"a": 1}"#).is_err());
    }
}
