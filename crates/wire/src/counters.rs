//! Counters every service reports in its status, and rate-limited logging of
//! rejected payloads.

use std::collections::BTreeMap;

/// Named counters, published in `auv/{v}/status/{service}`.
#[derive(Debug, Clone, Default)]
pub struct Counters {
    values: BTreeMap<String, f64>,
}

impl Counters {
    pub fn add(&mut self, name: &str, by: f64) {
        *self.values.entry(name.to_string()).or_insert(0.0) += by;
    }
    pub fn inc(&mut self, name: &str) {
        self.add(name, 1.0);
    }
    pub fn set(&mut self, name: &str, v: f64) {
        self.values.insert(name.to_string(), v);
    }
    pub fn get(&self, name: &str) -> f64 {
        self.values.get(name).copied().unwrap_or(0.0)
    }
    pub fn map(&self) -> &BTreeMap<String, f64> {
        &self.values
    }

    /// Counts a rejected payload on `key` and logs it: the first of each key
    /// at warn level, later ones every 1000th.
    pub fn reject(&mut self, key: &str, err: &crate::DecodeError) {
        let name = format!("rejected.{}", key.rsplit('/').next().unwrap_or(key));
        self.inc(&name);
        self.inc("rejected");
        if matches!(err, crate::DecodeError::WrongVehicle { .. }) {
            self.inc("misrouted");
        }
        let n = self.get(&name) as u64;
        if n == 1 || n.is_multiple_of(1000) {
            tracing::warn!(key = %key, count = n, error = %err, "rejected payload");
        }
    }
}

/// The status message of a service.
pub fn status_msg(service: &str, state: &str, uptime_s: f64, c: &Counters) -> crate::StatusMsg {
    crate::StatusMsg {
        schema: crate::SCHEMA,
        service: service.to_string(),
        state: state.to_string(),
        uptime_s,
        counters: c.map().clone(),
    }
}
