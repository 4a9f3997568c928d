//! A JSON Schema (draft 2020-12) for each payload kind, for tools that read
//! the wire's JSON outside this code: the MCAP recorder stores them with
//! its channels, Foxglove shows them. Tests check that every message the
//! codec writes is valid against its schema.

use crate::Kind;

/// The payload kinds with a schema (a model held by a controller is a
/// model payload).
pub const KINDS: [Kind; 7] = [
    Kind::State,
    Kind::Rpm,
    Kind::Reference,
    Kind::Model,
    Kind::Status,
    Kind::Drift,
    Kind::Health,
];

const NUM: &str = r#"{"type": "number"}"#;
const INTERVAL: &str = r#"{"type": "array", "prefixItems": [{"type": "number"}, {"type": "number"}], "minItems": 2, "maxItems": 2}"#;

/// The schema name (`auvtwin/{kind}`) and text for a key kind; None for a
/// kind that has none.
pub fn json_schema(kind: Kind) -> Option<(String, String)> {
    let kind = match kind {
        Kind::ModelHeld => Kind::Model,
        k => k,
    };
    let body = match kind {
        Kind::State => format!(
            r#"{{
  "type": "object",
  "required": ["vehicle", "run_id", "k", "t", "dt", "v", "s"],
  "properties": {{
    "schema": {{"type": "integer"}},
    "vehicle": {{"type": "string"}},
    "run_id": {{"type": "string"}},
    "k": {{"type": "integer", "minimum": 0}},
    "t": {NUM},
    "dt": {NUM},
    "v": {NUM},
    "s": {NUM},
    "events": {{"type": "array", "items": {{"type": "object", "required": ["parameter", "scale"],
      "properties": {{"parameter": {{"type": "string"}}, "scale": {NUM}}}}}}},
    "failsafe": {{"type": "boolean"}},
    "limits": {{"type": "object", "required": ["s_min", "s_max", "ds_min", "ds_max"],
      "properties": {{"s_min": {NUM}, "s_max": {NUM}, "ds_min": {NUM}, "ds_max": {NUM}}}}}
  }}
}}"#
        ),
        Kind::Rpm => format!(
            r#"{{
  "type": "object",
  "required": ["vehicle", "run_id", "k", "s", "ds", "solve_us", "model_version", "mode"],
  "properties": {{
    "schema": {{"type": "integer"}},
    "vehicle": {{"type": "string"}},
    "run_id": {{"type": "string"}},
    "k": {{"type": "integer", "minimum": 0}},
    "s": {NUM},
    "ds": {NUM},
    "solve_us": {NUM},
    "model_version": {{"type": "integer", "minimum": 0}},
    "mode": {{"enum": ["excite", "mpc", "fallback"]}},
    "r": {NUM},
    "predicted": {{"type": "array", "items": {NUM}}},
    "source": {{"type": "string"}}
  }}
}}"#
        ),
        Kind::Reference => format!(
            r#"{{
  "type": "object",
  "required": ["points"],
  "properties": {{
    "schema": {{"type": "integer"}},
    "points": {{"type": "array", "items": {{"type": "array", "prefixItems": [{NUM}, {NUM}], "minItems": 2, "maxItems": 2}}}},
    "period": {{"type": ["number", "null"]}}
  }}
}}"#
        ),
        Kind::Model => format!(
            r#"{{
  "type": "object",
  "required": ["model"],
  "properties": {{
    "schema": {{"type": "integer"}},
    "vehicle": {{"type": "string"}},
    "model": {{
      "type": "object",
      "required": ["version", "dt", "lifting", "input_map", "a", "b", "c", "provenance"],
      "properties": {{
        "version": {{"type": "integer", "minimum": 0}},
        "dt": {NUM},
        "lifting": {{"type": "object", "required": ["state_dim", "centers", "sigma"],
          "properties": {{"state_dim": {{"type": "integer"}},
            "centers": {{"type": "array", "items": {{"type": "array", "items": {NUM}}}}},
            "sigma": {NUM}}}}},
        "input_map": {{"enum": ["identity", "signed-square"]}},
        "a": {{"type": "array", "items": {{"type": "array", "items": {NUM}}}}},
        "b": {{"type": "array", "items": {{"type": "array", "items": {NUM}}}}},
        "c": {{"type": "array", "items": {{"type": "array", "items": {NUM}}}}},
        "provenance": {{"type": "object", "required": ["samples", "alpha"],
          "properties": {{"samples": {{"type": "integer"}}, "alpha": {NUM},
            "source": {{"type": "string"}}, "fit_ms": {NUM},
            "validation_rel_rmse": {{"type": ["number", "null"]}},
            "last_step": {{"type": ["integer", "null"]}},
            "residual_scale": {{"type": ["object", "null"], "required": ["one_step", "horizon", "horizon_steps", "samples"],
              "properties": {{"one_step": {NUM}, "one_step_rel": {NUM}, "horizon": {NUM}, "horizon_rel": {NUM},
                "horizon_steps": {{"type": "integer"}},
                "samples": {{"type": "integer"}}}}}}}}}}
      }}
    }},
    "not_after": {{"type": "integer", "minimum": 0}},
    "signature": {{"type": "object", "required": ["alg", "key", "sig"],
      "properties": {{"alg": {{"const": "ed25519"}}, "key": {{"type": "string"}}, "sig": {{"type": "string"}}}}}}
  }}
}}"#
        ),
        Kind::Status => format!(
            r#"{{
  "type": "object",
  "required": ["service", "state", "uptime_s", "counters"],
  "properties": {{
    "schema": {{"type": "integer"}},
    "service": {{"type": "string"}},
    "state": {{"type": "string"}},
    "uptime_s": {NUM},
    "counters": {{"type": "object", "additionalProperties": {NUM}}}
  }}
}}"#
        ),
        Kind::Drift => format!(
            r#"{{
  "type": "object",
  "required": ["vehicle", "k", "t", "statistic", "threshold", "alarm", "model_version", "scale"],
  "properties": {{
    "schema": {{"type": "integer"}},
    "vehicle": {{"type": "string"}},
    "k": {{"type": "integer", "minimum": 0}},
    "t": {NUM},
    "statistic": {NUM},
    "threshold": {NUM},
    "alarm": {{"type": "boolean"}},
    "change_k": {{"type": "integer", "minimum": 0}},
    "model_version": {{"type": "integer", "minimum": 0}},
    "scale": {{"enum": ["held_out", "estimated"]}}
  }}
}}"#
        ),
        Kind::Health => format!(
            r#"{{
  "type": "object",
  "required": ["vehicle", "k", "t", "drag_ratio", "thrust_ratio", "mass_ratio", "ci95", "samples", "explanation", "in_family"],
  "properties": {{
    "schema": {{"type": "integer"}},
    "vehicle": {{"type": "string"}},
    "k": {{"type": "integer", "minimum": 0}},
    "t": {NUM},
    "drag_ratio": {NUM},
    "thrust_ratio": {NUM},
    "mass_ratio": {NUM},
    "ci95": {{"type": "object", "required": ["drag", "thrust", "mass"],
      "properties": {{"drag": {INTERVAL}, "thrust": {INTERVAL}, "mass": {INTERVAL}}}}},
    "samples": {{"type": "integer", "minimum": 0}},
    "explanation": {{"enum": ["drag_thrust", "mass", "thrust", "drag"]}},
    "in_family": {{"type": "boolean"}},
    "note": {{"type": "string"}}
  }}
}}"#
        ),
        _ => return None,
    };
    let name = format!("auvtwin/{kind}");
    let text = format!(
        "{{\n\"$schema\": \"https://json-schema.org/draft/2020-12/schema\",\n\"title\": \"{name}\",\n{}",
        body.trim_start().trim_start_matches('{').trim_start()
    );
    Some((name, text))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::Value;

    /// The part of JSON Schema these schemas use: type, required,
    /// properties, items, prefixItems, enum, additionalProperties.
    fn valid(schema: &Value, v: &Value) -> Result<(), String> {
        if let Some(types) = schema.get("type") {
            let types: Vec<&str> = match types {
                Value::String(t) => vec![t.as_str()],
                Value::Array(ts) => ts.iter().filter_map(Value::as_str).collect(),
                _ => return Err("bad type".into()),
            };
            let ok = types.iter().any(|t| match *t {
                "object" => v.is_object(),
                "array" => v.is_array(),
                "string" => v.is_string(),
                "number" => v.is_number(),
                "integer" => v.is_u64() || v.is_i64(),
                "boolean" => v.is_boolean(),
                "null" => v.is_null(),
                _ => false,
            });
            if !ok {
                return Err(format!("{v} is not {types:?}"));
            }
        }
        if let Some(Value::Array(e)) = schema.get("enum") {
            if !e.contains(v) {
                return Err(format!("{v} not in {e:?}"));
            }
        }
        if let Some(Value::Array(req)) = schema.get("required") {
            for r in req {
                if v.get(r.as_str().unwrap()).is_none() {
                    return Err(format!("missing {r}"));
                }
            }
        }
        if let (Some(Value::Object(props)), Value::Object(o)) = (schema.get("properties"), v) {
            for (k, x) in o {
                match props.get(k) {
                    Some(s) => valid(s, x).map_err(|e| format!("{k}: {e}"))?,
                    None => {
                        if let Some(extra) = schema.get("additionalProperties") {
                            valid(extra, x)?;
                        } else {
                            return Err(format!("property {k} is not in the schema"));
                        }
                    }
                }
            }
        }
        if let (Some(extra), None, Value::Object(o)) = (
            schema.get("additionalProperties"),
            schema.get("properties"),
            v,
        ) {
            for x in o.values() {
                valid(extra, x)?;
            }
        }
        if let (Some(Value::Array(pre)), Value::Array(a)) = (schema.get("prefixItems"), v) {
            for (s, x) in pre.iter().zip(a) {
                valid(s, x)?;
            }
        }
        if let (Some(items), Value::Array(a)) = (schema.get("items"), v) {
            for x in a {
                valid(items, x)?;
            }
        }
        Ok(())
    }

    fn check(kind: Kind, payload: Vec<u8>) {
        let (name, text) = json_schema(kind).unwrap();
        assert_eq!(name, format!("auvtwin/{kind}"));
        let schema: Value = serde_json::from_str(&text).expect("the schema is JSON");
        let v: Value = serde_json::from_slice(&payload).unwrap();
        valid(&schema, &v).unwrap_or_else(|e| panic!("{kind}: {e}\n{v}"));
    }

    #[test]
    fn every_payload_the_codec_writes_is_valid_against_its_schema() {
        use crate::*;
        let state = StateMsg {
            schema: SCHEMA,
            vehicle: "auv1".into(),
            run_id: "r1".into(),
            k: 3,
            t: 0.03,
            dt: 0.01,
            v: 0.5,
            s: 10.0,
            events: vec![EventMsg {
                parameter: "drag".into(),
                scale: 1.5,
            }],
            failsafe: true,
            limits: Some(auvtwin_domain::Limits::PAPER),
        };
        check(Kind::State, encode(&state).unwrap());
        let rpm = RpmMsg {
            schema: SCHEMA,
            vehicle: "auv1".into(),
            run_id: "r1".into(),
            k: 3,
            s: 1.0,
            ds: 0.5,
            solve_us: 2.0,
            model_version: 2,
            mode: CommandMode::Mpc,
            r: Some(1.0),
            predicted: vec![0.5, 0.6],
            source: "c1".into(),
        };
        check(Kind::Rpm, encode(&rpm).unwrap());
        let reference = ReferenceMsg {
            schema: SCHEMA,
            points: vec![(0.0, 0.5), (2.0, 1.0)],
            period: Some(4.0),
        };
        check(Kind::Reference, encode(&reference).unwrap());
        use auvtwin_koopman::{GramAccumulator, InputMap, KoopmanModel, Lifting};
        let mut acc = GramAccumulator::new(Lifting::random(1, 4, 1.0, 1), InputMap::Identity);
        let v: Vec<f64> = (0..60).map(|k| (k as f64 * 0.1).sin()).collect();
        let u: Vec<f64> = (0..59).map(|k| (k as f64 * 0.3).cos()).collect();
        acc.push_episode(&v, &u).unwrap();
        let mut model = KoopmanModel::fit(&mut acc, 1e-6, 0.01).unwrap();
        model.provenance.last_step = Some(59);
        model.provenance.validation_rel_rmse = Some(0.1);
        model.provenance.residual_scale = Some(auvtwin_koopman::ResidualScale {
            one_step: 0.002,
            one_step_rel: 0.05,
            horizon: 0.004,
            horizon_rel: 0.05,
            horizon_steps: 10,
            samples: 300,
        });
        check(
            Kind::Model,
            encode(&ModelMsg {
                schema: SCHEMA,
                vehicle: "auv1".into(),
                model: model.clone(),
                signature: None,
                not_after: None,
            })
            .unwrap(),
        );
        check(
            Kind::Model,
            encode(&ModelMsg {
                schema: SCHEMA,
                vehicle: "auv1".into(),
                model,
                signature: Some(ModelSignature {
                    alg: "ed25519".into(),
                    key: "ab".repeat(32),
                    sig: "cd".repeat(64),
                }),
                not_after: Some(1_800_000_000),
            })
            .unwrap(),
        );
        let status = crate::StatusMsg {
            schema: SCHEMA,
            service: "twin".into(),
            state: "running".into(),
            uptime_s: 1.5,
            counters: [("step".to_string(), 3.0)].into_iter().collect(),
        };
        check(Kind::Status, encode(&status).unwrap());
        let drift = DriftMsg {
            schema: SCHEMA,
            vehicle: "auv1".into(),
            k: 3001,
            t: 30.01,
            statistic: 25.0,
            threshold: 20.2,
            alarm: true,
            change_k: Some(3001),
            model_version: 7,
            scale: "held_out".into(),
        };
        check(Kind::Drift, encode(&drift).unwrap());
        let health = HealthMsg {
            schema: SCHEMA,
            vehicle: "auv1".into(),
            k: 4000,
            t: 40.0,
            drag_ratio: 1.6,
            thrust_ratio: 0.7,
            mass_ratio: 1.0,
            ci95: HealthIntervals {
                drag: [1.55, 1.65],
                thrust: [0.68, 0.72],
                mass: [0.9, 1.1],
            },
            samples: 1000,
            explanation: "drag_thrust".into(),
            in_family: true,
            note: String::new(),
        };
        check(Kind::Health, encode(&health).unwrap());
        let mut bad = health.clone();
        bad.ci95.drag = [1.7, 1.5];
        assert!(encode(&bad).is_err(), "an interval upside down is refused");
        assert!(json_schema(Kind::Alive).is_none());
        assert_eq!(json_schema(Kind::ModelHeld), json_schema(Kind::Model));
        for k in KINDS {
            assert!(json_schema(k).is_some());
        }
    }
}
