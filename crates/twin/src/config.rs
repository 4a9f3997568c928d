//! The plant's configuration: a preset, then any field overridden from TOML.

use std::path::Path;

use auvtwin_domain::Limits;
use serde::{Deserialize, Serialize};

/// Base parameter sets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// The paper's MATLAB experiment (100 Hz, s ∈ [−50, 50], Δs ∈ [−20, 20]).
    #[default]
    Paper,
    /// MBARI LRAUV/Tethys as in Gazebo (10 Hz, ω ∈ [−150, 150], Δω ∈ [−50, 50]).
    Lrauv,
}

/// A name that is not a preset.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown preset {0:?} (expected \"paper\" or \"lrauv\")")]
pub struct UnknownPreset(pub String);

impl std::str::FromStr for Preset {
    type Err = UnknownPreset;
    fn from_str(s: &str) -> Result<Self, UnknownPreset> {
        match s {
            "paper" => Ok(Preset::Paper),
            "lrauv" => Ok(Preset::Lrauv),
            other => Err(UnknownPreset(other.to_string())),
        }
    }
}

pub use auvtwin_domain::Vehicle;

/// White measurement noise on the published speed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Noise {
    /// Standard deviation of the speed measurement (m/s).
    pub speed_std: f64,
}

/// External force x_e(t) = constant + amplitude·sin(2πt/period) + white noise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Disturbance {
    /// Constant force (N), e.g. a current's drag.
    pub constant: f64,
    /// Amplitude of a sinusoidal force (N), e.g. waves.
    pub amplitude: f64,
    /// Period of the sinusoid (s).
    pub period: f64,
    /// Standard deviation of a white force held over each step (N).
    pub std: f64,
}

impl Default for Disturbance {
    fn default() -> Self {
        Disturbance {
            constant: 0.0,
            amplitude: 0.0,
            period: 10.0,
            std: 0.0,
        }
    }
}

/// What a scenario event scales.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EventParameter {
    /// Hull fouling: X_|v|v.
    Drag,
    /// Propeller wear: the whole thrust T.
    Thrust,
    /// Payload change: the mass m.
    Mass,
}

impl EventParameter {
    /// Name as in the TOML file and on the wire.
    pub fn name(self) -> &'static str {
        match self {
            EventParameter::Drag => "drag",
            EventParameter::Thrust => "thrust",
            EventParameter::Mass => "mass",
        }
    }
}

/// At time `at`, multiply `parameter` by `scale` (relative to its nominal value).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Event {
    /// Simulated time (s) from which the change holds.
    pub at: f64,
    pub parameter: EventParameter,
    pub scale: f64,
    /// The vehicles it applies to (None: every vehicle of the twin).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicles: Option<Vec<String>>,
}

/// Largest `spread` accepted: every factor stays positive.
pub const MAX_SPREAD: f64 = 0.9;

/// Everything the plant needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantConfig {
    /// The preset the other values started from (informational once loaded).
    pub preset: Preset,
    /// Seed of every random draw (noise, disturbance).
    pub seed: u64,
    /// Sample time Ts (s).
    pub dt: f64,
    /// Initial speed (m/s).
    pub v0: f64,
    pub vehicle: Vehicle,
    pub limits: Limits,
    #[serde(default)]
    pub noise: Noise,
    #[serde(default)]
    pub disturbance: Disturbance,
    #[serde(default)]
    pub events: Vec<Event>,
}

/// A configuration that is unreadable or makes no sense.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: {message}")]
    Read { path: String, message: String },
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    #[error("{path}: `{field}` = {value}: {why}")]
    Invalid {
        path: String,
        field: String,
        value: String,
        why: String,
    },
}

impl PlantConfig {
    /// The preset's values.
    pub fn preset(preset: Preset) -> Self {
        let paper_vehicle = Vehicle::PAPER;
        match preset {
            Preset::Paper => PlantConfig {
                preset,
                seed: 1,
                dt: 0.01,
                v0: 0.0,
                vehicle: paper_vehicle,
                limits: Limits::PAPER,
                noise: Noise::default(),
                disturbance: Disturbance::default(),
                events: Vec::new(),
            },
            Preset::Lrauv => PlantConfig {
                preset,
                seed: 1,
                dt: 0.1,
                v0: 0.0,
                vehicle: Vehicle {
                    thrust_deduction: 0.0,
                    alpha1: 0.004422,
                    alpha2: 0.0,
                    wake: 0.0,
                    ..paper_vehicle
                },
                limits: Limits::LRAUV,
                noise: Noise::default(),
                disturbance: Disturbance::default(),
                events: Vec::new(),
            },
        }
    }

    /// Reads a TOML file: `preset` picks the base values, every other key
    /// overrides one of them. Unknown keys are errors.
    pub fn from_toml_file(path: &Path) -> Result<Self, ConfigError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
            path: p.clone(),
            message: e.to_string(),
        })?;
        Self::from_toml_str(&text, &p)
    }

    /// As [`Self::from_toml_file`], from text; `origin` labels errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let parse_err = |message: String| ConfigError::Parse {
            path: origin.to_string(),
            message,
        };
        let user: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| parse_err(e.to_string()))?;
        let preset = match user.get("preset") {
            None => Preset::Paper,
            Some(toml::Value::String(s)) => s
                .parse()
                .map_err(|e: UnknownPreset| parse_err(e.to_string()))?,
            Some(other) => {
                return Err(parse_err(format!("`preset` must be a string, got {other}")))
            }
        };
        let base =
            toml::Table::try_from(Self::preset(preset)).map_err(|e| parse_err(e.to_string()))?;
        let merged = merge(base, user);
        let cfg: PlantConfig = toml::Value::Table(merged)
            .try_into()
            .map_err(|e: toml::de::Error| parse_err(e.to_string()))?;
        cfg.validate(origin)?;
        Ok(cfg)
    }

    /// Rejects nonsense before anything runs.
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let bad = |field: &str, value: f64, why: &str| ConfigError::Invalid {
            path: origin.to_string(),
            field: field.to_string(),
            value: value.to_string(),
            why: why.to_string(),
        };
        let v = &self.vehicle;
        let finite = [
            ("dt", self.dt),
            ("v0", self.v0),
            ("vehicle.mass", v.mass),
            ("vehicle.added_mass", v.added_mass),
            ("vehicle.drag", v.drag),
            ("vehicle.thrust_deduction", v.thrust_deduction),
            ("vehicle.rho", v.rho),
            ("vehicle.diameter", v.diameter),
            ("vehicle.alpha1", v.alpha1),
            ("vehicle.alpha2", v.alpha2),
            ("vehicle.wake", v.wake),
            ("noise.speed_std", self.noise.speed_std),
            ("disturbance.constant", self.disturbance.constant),
            ("disturbance.amplitude", self.disturbance.amplitude),
            ("disturbance.period", self.disturbance.period),
            ("disturbance.std", self.disturbance.std),
        ];
        for (f, x) in finite {
            if !x.is_finite() {
                return Err(bad(f, x, "must be finite"));
            }
        }
        if self.dt <= 0.0 {
            return Err(bad("dt", self.dt, "must be > 0"));
        }
        if v.mass <= 0.0 {
            return Err(bad("vehicle.mass", v.mass, "must be > 0"));
        }
        if v.mass - v.added_mass <= 0.0 {
            return Err(bad(
                "vehicle.added_mass",
                v.added_mass,
                "m - X_vdot must be > 0",
            ));
        }
        if v.drag > 0.0 {
            return Err(bad(
                "vehicle.drag",
                v.drag,
                "X_|v|v must be <= 0 (drag opposes motion)",
            ));
        }
        if v.rho <= 0.0 {
            return Err(bad("vehicle.rho", v.rho, "must be > 0"));
        }
        if v.diameter <= 0.0 {
            return Err(bad("vehicle.diameter", v.diameter, "must be > 0"));
        }
        if self.noise.speed_std < 0.0 {
            return Err(bad("noise.speed_std", self.noise.speed_std, "must be >= 0"));
        }
        if self.disturbance.std < 0.0 {
            return Err(bad("disturbance.std", self.disturbance.std, "must be >= 0"));
        }
        if self.disturbance.period <= 0.0 {
            return Err(bad(
                "disturbance.period",
                self.disturbance.period,
                "must be > 0",
            ));
        }
        self.limits.validate().map_err(|e| ConfigError::Invalid {
            path: origin.to_string(),
            field: format!("limits.{}", e.field),
            value: e.value.to_string(),
            why: e.why.to_string(),
        })?;
        for (i, e) in self.events.iter().enumerate() {
            if !(e.at.is_finite() && e.at >= 0.0) {
                return Err(bad(
                    &format!("events[{i}].at"),
                    e.at,
                    "must be finite and >= 0",
                ));
            }
            if !(e.scale.is_finite() && e.scale > 0.0) {
                return Err(bad(
                    &format!("events[{i}].scale"),
                    e.scale,
                    "must be finite and > 0",
                ));
            }
            for v in e.vehicles.iter().flatten() {
                auvtwin_wire::keys::check_vehicle(v).map_err(|err| ConfigError::Invalid {
                    path: origin.to_string(),
                    field: format!("events[{i}].vehicles"),
                    value: format!("{v:?}"),
                    why: err.to_string(),
                })?;
            }
        }
        Ok(())
    }

    /// The plant of one vehicle of a fleet: its own seed (mixed from `seed`
    /// and the id, so each vehicle draws its own noise), drag, thrust and
    /// mass scaled by factors drawn uniformly in `[1 − spread, 1 + spread]`
    /// from the seed and the id, and the events that apply to it.
    pub fn for_vehicle(&self, vehicle: &str, spread: f64) -> PlantConfig {
        use auvtwin_domain::vehicle_seed;
        use rand::{Rng, SeedableRng};
        let mut c = self.clone();
        c.seed = vehicle_seed(self.seed, vehicle);
        if spread > 0.0 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(vehicle_seed(
                self.seed ^ 0x5eed_5a1e,
                vehicle,
            ));
            let mut factor = || rng.gen_range(1.0 - spread..=1.0 + spread);
            let (drag, thrust, mass) = (factor(), factor(), factor());
            c.vehicle.drag *= drag;
            c.vehicle.alpha1 *= thrust;
            c.vehicle.alpha2 *= thrust;
            c.vehicle.mass *= mass;
        }
        c.events.retain(|e| {
            e.vehicles
                .as_ref()
                .is_none_or(|l| l.iter().any(|x| x == vehicle))
        });
        c
    }

    /// Checks a fleet spread: finite, in `[0, MAX_SPREAD]`.
    pub fn check_spread(spread: f64) -> Result<(), ConfigError> {
        if !(spread.is_finite() && (0.0..=MAX_SPREAD).contains(&spread)) {
            return Err(ConfigError::Invalid {
                path: "twin".into(),
                field: "spread".into(),
                value: spread.to_string(),
                why: format!("must be in [0, {MAX_SPREAD}]"),
            });
        }
        Ok(())
    }
}

/// Deep-merges `over` onto `base` (tables merge, everything else replaces).
fn merge(mut base: toml::Table, over: toml::Table) -> toml::Table {
    for (k, v) in over {
        match (base.remove(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => {
                base.insert(k, toml::Value::Table(merge(b, o)));
            }
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
    base
}
