//! Payloads of every key, one codec, typed decode errors.
//!
//! Every payload is a JSON object with a `schema` field (currently
//! [`SCHEMA`]); the Zenoh encoding is `application/json`. Call sites use
//! [`encode`] and [`decode`] only.

use auvtwin_koopman::KoopmanModel;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// Version of every payload's layout.
pub const SCHEMA: u32 = 1;
/// Largest model payload (a model of N = 512 is about 6 MB).
pub const MAX_PAYLOAD: usize = 8 * 1024 * 1024;
/// Largest payload of every other kind (state, command, reference, status):
/// a command with the longest prediction is about 20 kB.
pub const MAX_SMALL_PAYLOAD: usize = 64 * 1024;
/// Largest horizon of predictions carried in a command.
pub const MAX_PREDICTED: usize = 1000;
/// Largest step index or model version on the wire: 2^53, where JSON
/// integers stop being exact (and far from wrapping when incremented).
pub const MAX_WIRE_INT: u64 = 1 << 53;
/// Largest plausible |v| (m/s): 100× any AUV's speed range. A state beyond
/// it is a broken sensor or a forged payload, and would overflow the
/// identifier's sums.
pub const MAX_ABS_SPEED: f64 = 100.0;
/// Largest plausible |s| (rpm or rad/s): 100× the largest preset's limit.
pub const MAX_ABS_PROPELLER: f64 = 15_000.0;

/// A payload that is rejected, saying why (the parser's own error kept as
/// the cause).
#[derive(Debug, Clone, thiserror::Error)]
pub enum DecodeError {
    #[error("{what} payload of {len} bytes exceeds the limit of {max}")]
    TooLarge {
        what: &'static str,
        len: usize,
        max: usize,
    },
    #[error("malformed JSON")]
    Json(#[source] std::sync::Arc<serde_json::Error>),
    #[error("unknown schema version {got} (this build reads {expected})")]
    Schema { got: u64, expected: u32 },
    #[error("invalid {what}: {why}")]
    Invalid { what: &'static str, why: String },
    /// A payload whose fields do not parse as the message (a missing
    /// field, a string where a number belongs).
    #[error("invalid {what}")]
    Fields {
        what: &'static str,
        #[source]
        source: std::sync::Arc<serde_json::Error>,
    },
    /// A payload that names another vehicle than the key it came on: a
    /// misrouted or forged sample, never applied to the key's vehicle.
    #[error("{what} payload for vehicle `{got}` on the key of vehicle `{key}`")]
    WrongVehicle {
        what: &'static str,
        got: String,
        key: String,
    },
}

/// A message this process would send that a receiver would refuse: never
/// put on the wire.
#[derive(Debug, Clone, thiserror::Error)]
pub enum EncodeError {
    #[error("{what} not sent: {why}")]
    Invalid { what: &'static str, why: String },
    #[error("{what} not sent: {len} bytes exceed the limit of {max}")]
    TooLarge {
        what: &'static str,
        len: usize,
        max: usize,
    },
    #[error("{what} not sent: it does not serialise")]
    Json {
        what: &'static str,
        #[source]
        source: std::sync::Arc<serde_json::Error>,
    },
}

/// An error and its causes on one line, `outer: cause: cause`, for logs.
pub fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut text = e.to_string();
    let mut next = e.source();
    while let Some(cause) = next {
        text.push_str(": ");
        text.push_str(&cause.to_string());
        next = cause.source();
    }
    text
}

fn json_error(e: serde_json::Error) -> DecodeError {
    DecodeError::Json(std::sync::Arc::new(e))
}

/// A message type with its validation.
pub trait Message: Serialize + DeserializeOwned {
    /// Name used in errors and logs.
    const WHAT: &'static str;
    /// Largest payload of this kind, in bytes (the routers' and services'
    /// Zenoh configs drop larger messages before they are reassembled).
    const MAX_BYTES: usize = MAX_SMALL_PAYLOAD;
    /// Semantic checks after parsing (finite numbers, sizes).
    fn check(&self) -> Result<(), CheckError>;
    /// The vehicle the payload says it is for, if it says ([`decode_for`]
    /// holds it against the key).
    fn vehicle(&self) -> Option<&str> {
        None
    }
}

/// A message that parses but does not make sense: the field, and what is
/// wrong with it (the text names the value).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{why}")]
pub struct CheckError {
    pub field: &'static str,
    pub why: String,
}

/// A payload's `vehicle`: a valid vehicle id.
fn vehicle_field(v: &str) -> Result<(), CheckError> {
    crate::keys::check_vehicle(v).map_err(|e| bad("vehicle", e.to_string()))
}

fn bad(field: &'static str, why: impl Into<String>) -> CheckError {
    CheckError {
        field,
        why: why.into(),
    }
}

#[derive(Deserialize)]
struct Envelope {
    schema: Option<serde_json::Value>,
}

/// Encodes a message as JSON bytes, after the same checks [`decode`]
/// applies: a payload never carries `null` where a number belongs (JSON
/// has no NaN) or a value a receiver would reject.
pub fn encode<T: Message>(msg: &T) -> Result<Vec<u8>, EncodeError> {
    msg.check().map_err(|e| EncodeError::Invalid {
        what: T::WHAT,
        why: e.to_string(),
    })?;
    let bytes = serde_json::to_vec(msg).map_err(|e| EncodeError::Json {
        what: T::WHAT,
        source: std::sync::Arc::new(e),
    })?;
    within_limit::<T>(bytes)
}

/// An encoded payload of kind `T`, if within its kind's limit.
fn within_limit<T: Message>(bytes: Vec<u8>) -> Result<Vec<u8>, EncodeError> {
    if bytes.len() > T::MAX_BYTES {
        return Err(EncodeError::TooLarge {
            what: T::WHAT,
            len: bytes.len(),
            max: T::MAX_BYTES,
        });
    }
    Ok(bytes)
}

/// A payload of `len` bytes within the limit of its kind ([`Message::MAX_BYTES`]).
pub(crate) fn check_size<T: Message>(len: usize) -> Result<(), DecodeError> {
    if len > T::MAX_BYTES {
        return Err(DecodeError::TooLarge {
            what: T::WHAT,
            len,
            max: T::MAX_BYTES,
        });
    }
    Ok(())
}

/// Decodes and validates a message that arrived on a key of `vehicle`: one
/// that names another vehicle is rejected ([`DecodeError::WrongVehicle`]),
/// so a sample delivered on the wrong key never reaches another vehicle's
/// plant, MPC or fit.
pub fn decode_for<T: Message>(bytes: &[u8], vehicle: &str) -> Result<T, DecodeError> {
    let msg = decode::<T>(bytes)?;
    match msg.vehicle() {
        Some(got) if got != vehicle => Err(DecodeError::WrongVehicle {
            what: T::WHAT,
            // `check` has bounded it: a vehicle id, at most 64 characters.
            got: got.to_string(),
            key: vehicle.to_string(),
        }),
        _ => Ok(msg),
    }
}

/// The payload's `schema` is this protocol's.
fn check_schema<T: Message>(bytes: &[u8]) -> Result<(), DecodeError> {
    let env: Envelope = serde_json::from_slice(bytes).map_err(json_error)?;
    schema_is_ours::<T>(env.schema)
}

/// A `schema` field read as a JSON value is this protocol's.
fn schema_is_ours<T: Message>(schema: Option<serde_json::Value>) -> Result<(), DecodeError> {
    match schema {
        Some(serde_json::Value::Number(n)) if n.as_u64() == Some(SCHEMA as u64) => {}
        Some(serde_json::Value::Number(n)) => {
            return Err(DecodeError::Schema {
                got: n.as_u64().unwrap_or(u64::MAX),
                expected: SCHEMA,
            })
        }
        Some(other) => {
            return Err(DecodeError::Invalid {
                what: T::WHAT,
                why: format!("`schema` must be a number, got {other}"),
            })
        }
        None => {
            return Err(DecodeError::Invalid {
                what: T::WHAT,
                why: "missing `schema`".into(),
            })
        }
    }
    Ok(())
}

/// Decodes and validates a message.
pub fn decode<T: Message>(bytes: &[u8]) -> Result<T, DecodeError> {
    check_size::<T>(bytes.len())?;
    check_schema::<T>(bytes)?;
    let msg: T = serde_json::from_slice(bytes).map_err(|e| DecodeError::Fields {
        what: T::WHAT,
        source: std::sync::Arc::new(e),
    })?;
    checked(msg)
}

/// A parsed message, if its semantic checks pass.
fn checked<T: Message>(msg: T) -> Result<T, DecodeError> {
    msg.check().map_err(|e| DecodeError::Invalid {
        what: T::WHAT,
        why: e.to_string(),
    })?;
    Ok(msg)
}

fn wire_int(name: &'static str, v: u64) -> Result<(), CheckError> {
    if v <= MAX_WIRE_INT {
        Ok(())
    } else {
        Err(bad(name, format!("`{name}` = {v} exceeds 2^53")))
    }
}

fn plausible(name: &'static str, v: f64, max: f64) -> Result<(), CheckError> {
    finite(name, v)?;
    if v.abs() <= max {
        Ok(())
    } else {
        Err(bad(
            name,
            format!("`{name}` = {v} is implausible (|{name}| <= {max})"),
        ))
    }
}

fn finite(name: &'static str, v: f64) -> Result<(), CheckError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(bad(name, format!("`{name}` = {v} is not finite")))
    }
}

fn schema() -> u32 {
    SCHEMA
}

/// A scenario event that took effect during the step that led to a state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EventMsg {
    /// `drag`, `thrust` or `mass`.
    pub parameter: String,
    /// Multiplier on the nominal value.
    pub scale: f64,
}

/// `auv/{v}/state`: the twin's state at step `k`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateMsg {
    #[serde(default = "schema")]
    pub schema: u32,
    /// The vehicle, as in the key (a sample on another vehicle's key is
    /// rejected).
    pub vehicle: String,
    /// Identifies one run of the twin; a restart gets a new one.
    pub run_id: String,
    /// Step index (0 at the start of the run).
    pub k: u64,
    /// Simulated time (s) = k · dt.
    pub t: f64,
    /// Sample time (s).
    pub dt: f64,
    /// Measured surge speed (m/s).
    pub v: f64,
    /// Propeller speed applied over the step that led here (0 at k = 0).
    pub s: f64,
    /// Events that took effect during that step.
    #[serde(default)]
    pub events: Vec<EventMsg>,
    /// Whether that step ran on the failsafe (no command in time).
    #[serde(default)]
    pub failsafe: bool,
    /// The actuator limits, sent at k = 0 and every 100 steps.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub limits: Option<auvtwin_domain::Limits>,
}

impl StateMsg {
    /// A plain state at step `k` of a run sampled every `dt` (t = k·dt; no
    /// event, no failsafe, no limits).
    pub fn plain(vehicle: &str, run_id: &str, k: u64, dt: f64, v: f64, s: f64) -> Self {
        StateMsg {
            schema: SCHEMA,
            vehicle: vehicle.to_string(),
            run_id: run_id.to_string(),
            k,
            t: k as f64 * dt,
            dt,
            v,
            s,
            events: Vec::new(),
            failsafe: false,
            limits: None,
        }
    }
}

impl Message for StateMsg {
    const WHAT: &'static str = "state";
    fn vehicle(&self) -> Option<&str> {
        Some(&self.vehicle)
    }
    fn check(&self) -> Result<(), CheckError> {
        vehicle_field(&self.vehicle)?;
        wire_int("k", self.k)?;
        finite("t", self.t)?;
        plausible("v", self.v, MAX_ABS_SPEED)?;
        plausible("s", self.s, MAX_ABS_PROPELLER)?;
        finite("dt", self.dt)?;
        if self.dt <= 0.0 {
            return Err(bad("dt", format!("`dt` = {} must be > 0", self.dt)));
        }
        if self.run_id.is_empty() || self.run_id.len() > 128 {
            return Err(bad("run_id", "`run_id` must have 1 to 128 characters"));
        }
        if self.events.len() > 16 {
            return Err(bad(
                "events",
                format!("{} events in one step", self.events.len()),
            ));
        }
        for e in &self.events {
            finite("events.scale", e.scale)?;
        }
        if let Some(l) = &self.limits {
            l.validate().map_err(|e| bad("limits", e.to_string()))?;
        }
        Ok(())
    }
}

/// How a command was produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CommandMode {
    /// Before any model: bounded random excitation.
    Excite,
    /// The MPC (shortcut or clarabel).
    Mpc,
    /// The MPC's fallback after a solver failure.
    Fallback,
}

/// `auv/{v}/rpm`: the controller's command for one step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RpmMsg {
    #[serde(default = "schema")]
    pub schema: u32,
    /// The vehicle, as in the key (a command on another vehicle's key is
    /// rejected).
    pub vehicle: String,
    /// Run of the twin whose state this answers.
    pub run_id: String,
    /// Step it answers (apply over [k, k+1]).
    pub k: u64,
    /// Propeller speed.
    pub s: f64,
    /// s minus the applied speed the state reported.
    pub ds: f64,
    /// Time spent computing the command (µs).
    pub solve_us: f64,
    /// Version of the model used (0 before the first model).
    pub model_version: u64,
    pub mode: CommandMode,
    /// The setpoint (m/s) the command tracks at step k (absent while exciting).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub r: Option<f64>,
    /// The MPC's predicted speeds for steps k+1 … k+Nh (empty when exciting).
    #[serde(default)]
    pub predicted: Vec<f64>,
    /// Which controller sent it (an id per controller process); the twin
    /// counts steps answered by more than one source as conflicts.
    #[serde(default)]
    pub source: String,
}

impl Message for RpmMsg {
    const WHAT: &'static str = "rpm";
    fn vehicle(&self) -> Option<&str> {
        Some(&self.vehicle)
    }
    fn check(&self) -> Result<(), CheckError> {
        vehicle_field(&self.vehicle)?;
        wire_int("k", self.k)?;
        wire_int("model_version", self.model_version)?;
        plausible("s", self.s, MAX_ABS_PROPELLER)?;
        finite("ds", self.ds)?;
        finite("solve_us", self.solve_us)?;
        if let Some(r) = self.r {
            finite("r", r)?;
        }
        if self.predicted.len() > MAX_PREDICTED {
            return Err(bad(
                "predicted",
                format!(
                    "{} predictions (at most {MAX_PREDICTED})",
                    self.predicted.len()
                ),
            ));
        }
        for p in &self.predicted {
            finite("predicted", *p)?;
        }
        if self.source.len() > 128 {
            return Err(bad(
                "source",
                format!("`source` of {} characters (at most 128)", self.source.len()),
            ));
        }
        Ok(())
    }
}

/// `auv/{v}/reference`: a setpoint schedule on the twin's clock.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReferenceMsg {
    #[serde(default = "schema")]
    pub schema: u32,
    /// `[t, v]`: from simulated time t (s) the setpoint is v (m/s).
    pub points: Vec<(f64, f64)>,
    /// Repeat period (s), if the schedule repeats.
    #[serde(default)]
    pub period: Option<f64>,
}

impl Message for ReferenceMsg {
    const WHAT: &'static str = "reference";
    fn check(&self) -> Result<(), CheckError> {
        auvtwin_domain::Reference::check(&self.points, self.period)
            .map_err(|e| bad("points", e.to_string()))
    }
}

impl From<ReferenceMsg> for auvtwin_domain::Reference {
    fn from(m: ReferenceMsg) -> Self {
        auvtwin_domain::Reference {
            points: m.points,
            period: m.period,
        }
    }
}

/// `auv/{v}/model`: a model, published by the identifier and returned by its queryable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelMsg {
    #[serde(default = "schema")]
    pub schema: u32,
    /// The vehicle, as in the key; empty in a model file, which is for
    /// whichever vehicle it is given to.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub vehicle: String,
    pub model: KoopmanModel,
    /// The identifier's signature over [`signed_bytes`] (with
    /// `--sign-model-key`); a controller given `--trust-model-key` takes no
    /// model without a valid one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub signature: Option<ModelSignature>,
    /// The model is not to be taken after this time (Unix seconds), if set:
    /// the identifier's `--model-lifetime`. Covered by the signature, so a
    /// replayed old model cannot outlive it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub not_after: Option<u64>,
}

/// An Ed25519 signature of a model for one vehicle, hex-encoded.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelSignature {
    /// `ed25519`.
    pub alg: String,
    /// The signer's public key (32 bytes, hex).
    pub key: String,
    /// The signature (64 bytes, hex).
    pub sig: String,
}

/// What a model signature covers: a domain tag, the vehicle id, the time
/// after which the model is not to be taken (Unix seconds, u64 little
/// endian; 0 for none) and the model's bytes exactly as they stand in the
/// payload (its `model` value, which holds the version). So a signed model
/// cannot be put on another vehicle's key, given another version or a
/// longer life, and a receiver checks the signature before it parses the
/// model, over the bytes it received (not over a re-encoding of what it
/// parsed).
pub fn signed_bytes(vehicle: &str, not_after: Option<u64>, model_json: &[u8]) -> Vec<u8> {
    let tag = b"auvtwin model signature v2\0";
    let mut out = Vec::with_capacity(tag.len() + vehicle.len() + 9 + model_json.len());
    out.extend_from_slice(tag);
    out.extend_from_slice(vehicle.as_bytes());
    out.push(0);
    out.extend_from_slice(&not_after.unwrap_or(0).to_le_bytes());
    out.extend_from_slice(model_json);
    out
}

/// A model payload read as far as its signature, its model still raw
/// bytes: what a receiver checks before the heavy work (parsing up to
/// 8 MiB of matrices, validating them).
#[derive(Debug)]
pub struct ModelView<'a> {
    /// The vehicle the payload names (empty: a model file's, for any).
    pub vehicle: String,
    /// The `model` value's bytes as received.
    pub model_json: &'a [u8],
    pub signature: Option<ModelSignature>,
    /// Not to be taken after this time (Unix seconds).
    pub not_after: Option<u64>,
}

#[derive(Deserialize)]
struct RawModelMsg<'a> {
    schema: Option<serde_json::Value>,
    #[serde(default)]
    vehicle: String,
    #[serde(borrow)]
    model: &'a serde_json::value::RawValue,
    #[serde(default)]
    signature: Option<ModelSignature>,
    #[serde(default)]
    not_after: Option<u64>,
}

#[derive(Serialize)]
struct RawModelOut<'a> {
    schema: u32,
    #[serde(skip_serializing_if = "no_vehicle")]
    vehicle: &'a str,
    model: &'a serde_json::value::RawValue,
    #[serde(skip_serializing_if = "Option::is_none")]
    signature: Option<&'a ModelSignature>,
    #[serde(skip_serializing_if = "Option::is_none")]
    not_after: Option<u64>,
}

fn no_vehicle(v: &&str) -> bool {
    v.is_empty()
}

impl<'a> ModelView<'a> {
    /// Reads a model payload that arrived on a key of `vehicle` as far as
    /// its signature: its size, schema and vehicle are checked (a payload
    /// that names another vehicle is [`DecodeError::WrongVehicle`]), its
    /// model is not parsed.
    pub fn read_for(bytes: &'a [u8], vehicle: &str) -> Result<Self, DecodeError> {
        check_size::<ModelMsg>(bytes.len())?;
        let raw: RawModelMsg<'a> = serde_json::from_slice(bytes).map_err(json_error)?;
        schema_is_ours::<ModelMsg>(raw.schema)?;
        if !raw.vehicle.is_empty() {
            vehicle_field(&raw.vehicle).map_err(|e| DecodeError::Invalid {
                what: ModelMsg::WHAT,
                why: e.to_string(),
            })?;
            if raw.vehicle != vehicle {
                return Err(DecodeError::WrongVehicle {
                    what: ModelMsg::WHAT,
                    got: raw.vehicle,
                    key: vehicle.to_string(),
                });
            }
        }
        Ok(ModelView {
            vehicle: raw.vehicle,
            model_json: raw.model.get().as_bytes(),
            signature: raw.signature,
            not_after: raw.not_after,
        })
    }

    /// What the signature must cover, for the vehicle of the key.
    pub fn signed_bytes(&self, vehicle: &str) -> Vec<u8> {
        signed_bytes(vehicle, self.not_after, self.model_json)
    }

    /// Whether the model's life has ended at `now` (Unix seconds).
    pub fn expired(&self, now: u64) -> bool {
        self.not_after.is_some_and(|t| now > t)
    }

    /// Parses and validates the model (after the signature was checked).
    pub fn decode(self) -> Result<ModelMsg, DecodeError> {
        let model: KoopmanModel =
            serde_json::from_slice(self.model_json).map_err(|e| DecodeError::Fields {
                what: ModelMsg::WHAT,
                source: std::sync::Arc::new(e),
            })?;
        checked(ModelMsg {
            schema: SCHEMA,
            vehicle: self.vehicle,
            model,
            signature: self.signature,
            not_after: self.not_after,
        })
    }
}

/// Encodes `model` for `vehicle` (not to be taken after `not_after`, Unix
/// seconds, if set), signed by `sign` over the model's bytes exactly as the
/// payload carries them ([`signed_bytes`]); `None` from `sign` leaves it
/// unsigned. The same checks as [`encode`].
pub fn encode_model(
    vehicle: &str,
    model: &KoopmanModel,
    not_after: Option<u64>,
    sign: impl FnOnce(&[u8]) -> Option<ModelSignature>,
) -> Result<Vec<u8>, EncodeError> {
    check_model_parts(vehicle, not_after, model).map_err(|e| EncodeError::Invalid {
        what: ModelMsg::WHAT,
        why: e.to_string(),
    })?;
    let json = |e| EncodeError::Json {
        what: ModelMsg::WHAT,
        source: std::sync::Arc::new(e),
    };
    let model_json = serde_json::to_string(model).map_err(json)?;
    let signature = sign(&signed_bytes(vehicle, not_after, model_json.as_bytes()));
    let raw = serde_json::value::RawValue::from_string(model_json).map_err(json)?;
    let bytes = serde_json::to_vec(&RawModelOut {
        schema: SCHEMA,
        vehicle,
        model: &raw,
        signature: signature.as_ref(),
        not_after,
    })
    .map_err(json)?;
    within_limit::<ModelMsg>(bytes)
}

impl Message for ModelMsg {
    const WHAT: &'static str = "model";
    const MAX_BYTES: usize = MAX_PAYLOAD;
    fn vehicle(&self) -> Option<&str> {
        (!self.vehicle.is_empty()).then_some(self.vehicle.as_str())
    }
    fn check(&self) -> Result<(), CheckError> {
        check_model_parts(&self.vehicle, self.not_after, &self.model)
    }
}

/// [`ModelMsg`]'s checks on its parts (a payload encoded from borrowed
/// parts is checked without building the message).
fn check_model_parts(
    vehicle: &str,
    not_after: Option<u64>,
    model: &KoopmanModel,
) -> Result<(), CheckError> {
    if !vehicle.is_empty() {
        vehicle_field(vehicle)?;
    }
    if let Some(t) = not_after {
        wire_int("not_after", t)?;
    }
    wire_int("model.version", model.version)?;
    if let Some(k) = model.provenance.last_step {
        wire_int("model.provenance.last_step", k)?;
    }
    model.validate().map_err(|e| bad("model", e.to_string()))
}

/// `auv/{v}/status/{service}`: health and counters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusMsg {
    #[serde(default = "schema")]
    pub schema: u32,
    pub service: String,
    /// `starting`, `running`, `stopping`.
    pub state: String,
    /// Seconds since the service started (wall clock).
    pub uptime_s: f64,
    /// Service-specific counters (steps, rejected payloads, …).
    pub counters: std::collections::BTreeMap<String, f64>,
}

impl Message for StatusMsg {
    const WHAT: &'static str = "status";
    fn check(&self) -> Result<(), CheckError> {
        finite("uptime_s", self.uptime_s)?;
        if self.counters.len() > 256 {
            return Err(bad("counters", "too many counters"));
        }
        for (name, v) in &self.counters {
            if !v.is_finite() {
                return Err(bad(
                    "counters",
                    format!("counter `{name}` = {v} is not finite"),
                ));
            }
        }
        Ok(())
    }
}

/// `auv/{v}/drift`: the identifier's change detector on the model in use
/// (a two-sided CUSUM of its one-step and Nh-step prediction errors, each
/// in units of the model's own held-out residual scale).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriftMsg {
    #[serde(default = "schema")]
    pub schema: u32,
    pub vehicle: String,
    /// Step of the newest state seen.
    pub k: u64,
    /// Its time on the vehicle's clock (s).
    pub t: f64,
    /// The largest of the detector's CUSUM statistics (residual scales).
    pub statistic: f64,
    /// The alarm threshold it is compared with (set by the run length).
    pub threshold: f64,
    /// The model in use no longer fits the vehicle (until a new model).
    pub alarm: bool,
    /// The estimated change point (step) while alarmed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub change_k: Option<u64>,
    /// Version of the model watched.
    pub model_version: u64,
    /// Where the residual scale came from: `held_out` (the model's own) or
    /// `estimated` (the model carried none: measured on its first steps).
    pub scale: String,
}

impl Message for DriftMsg {
    const WHAT: &'static str = "drift";
    fn vehicle(&self) -> Option<&str> {
        Some(&self.vehicle)
    }
    fn check(&self) -> Result<(), CheckError> {
        vehicle_field(&self.vehicle)?;
        wire_int("k", self.k)?;
        wire_int("model_version", self.model_version)?;
        finite("t", self.t)?;
        finite("statistic", self.statistic)?;
        finite("threshold", self.threshold)?;
        if let Some(c) = self.change_k {
            wire_int("change_k", c)?;
        }
        if self.scale.len() > 32 {
            return Err(bad("scale", "`scale` of more than 32 characters"));
        }
        Ok(())
    }
}

/// A 95 % confidence interval `[low, high]`.
pub type Interval = [f64; 2];

/// The 95 % intervals of a [`HealthMsg`]'s ratios.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HealthIntervals {
    pub drag: Interval,
    pub thrust: Interval,
    pub mass: Interval,
}

/// `auv/{v}/health`: the vehicle's physics fitted back from its stream,
/// as ratios to the nominal plant. From speed and propeller speed alone,
/// only drag and thrust per effective mass are identifiable: `drag_ratio`
/// and `thrust_ratio` are fitted with the mass nominal, `mass_ratio` with
/// drag and thrust nominal, and `explanation` is the simplest reading the
/// data allow (`mass`, `thrust` or `drag` alone, else `drag_thrust`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HealthMsg {
    #[serde(default = "schema")]
    pub schema: u32,
    pub vehicle: String,
    /// Step and time (s, vehicle's clock) of the newest sample.
    pub k: u64,
    pub t: f64,
    pub drag_ratio: f64,
    pub thrust_ratio: f64,
    pub mass_ratio: f64,
    pub ci95: HealthIntervals,
    /// Samples in the window fitted.
    pub samples: u64,
    /// `drag_thrust`, `mass`, `thrust` or `drag`.
    pub explanation: String,
    /// Whether the grey-box family fits the stream: false when the fit's
    /// residuals are correlated (an unmodelled force, another thrust law);
    /// the intervals are then widened by the correlation.
    pub in_family: bool,
    /// What the fit says of itself, in words (empty when nothing to say).
    #[serde(default)]
    pub note: String,
}

impl std::fmt::Display for HealthMsg {
    /// `at T s: drag xR [L, H], thrust …, mass …; read as …` (and the note
    /// when the vehicle is outside the family).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let ratio = |name: &str, r: f64, iv: Interval| {
            format!("{name} x{r:.3} [{:.3}, {:.3}]", iv[0], iv[1])
        };
        write!(
            f,
            "at {:.1} s: {}, {}, {}; read as {}",
            self.t,
            ratio("drag", self.drag_ratio, self.ci95.drag),
            ratio("thrust", self.thrust_ratio, self.ci95.thrust),
            ratio("mass", self.mass_ratio, self.ci95.mass),
            match self.explanation.as_str() {
                "mass" => "a mass change",
                "thrust" => "a thrust change",
                "drag" => "a drag change",
                _ => "drag and thrust changes",
            }
        )?;
        if !self.in_family {
            write!(f, " ({})", self.note)?;
        }
        Ok(())
    }
}

impl Message for HealthMsg {
    const WHAT: &'static str = "health";
    fn vehicle(&self) -> Option<&str> {
        Some(&self.vehicle)
    }
    fn check(&self) -> Result<(), CheckError> {
        vehicle_field(&self.vehicle)?;
        wire_int("k", self.k)?;
        wire_int("samples", self.samples)?;
        finite("t", self.t)?;
        finite("drag_ratio", self.drag_ratio)?;
        finite("thrust_ratio", self.thrust_ratio)?;
        finite("mass_ratio", self.mass_ratio)?;
        for (name, iv) in [
            ("ci95.drag", self.ci95.drag),
            ("ci95.thrust", self.ci95.thrust),
            ("ci95.mass", self.ci95.mass),
        ] {
            finite(name, iv[0])?;
            finite(name, iv[1])?;
            if iv[0] > iv[1] {
                return Err(bad(name, format!("`{name}` = {iv:?} is not an interval")));
            }
        }
        if self.explanation.len() > 32 || self.note.len() > 512 {
            return Err(bad("note", "`explanation` or `note` too long"));
        }
        Ok(())
    }
}
