//! Scenario files (`scenarios/*.toml`): a plant with its events, a reference,
//! the identification policy and the dither, for `auvtwin demo --scenario`.

use std::path::Path;

use anyhow::{bail, Context, Result};
use auvtwin_domain::Reference;
use auvtwin_identifier::IdentSettings;
use auvtwin_twin::PlantConfig;

/// The scenarios shipped in `scenarios/`, usable by name.
pub const SHIPPED: [(&str, &str); 3] = [
    ("drift", include_str!("../scenarios/drift.toml")),
    ("payload", include_str!("../scenarios/payload.toml")),
    ("lrauv-wear", include_str!("../scenarios/lrauv-wear.toml")),
];

/// The reference a plant's runs use by default: the paper's (0.5, 1.0, 0.2,
/// −0.4 m/s, 2 s each, repeating every 8 s) for the paper's 100 Hz vehicle;
/// for the LRAUV's 10 Hz one, whose speeds are lower and slower to reach,
/// (0.2, 0.3, 0.1, −0.2 m/s) held 20 s each, repeating every 80 s.
pub fn default_reference(plant: &PlantConfig) -> Reference {
    match plant.preset {
        auvtwin_twin::Preset::Paper => Reference {
            period: Some(8.0),
            ..Reference::paper()
        },
        auvtwin_twin::Preset::Lrauv => Reference {
            points: vec![(0.0, 0.2), (20.0, 0.3), (40.0, 0.1), (60.0, -0.2)],
            period: Some(80.0),
        },
    }
}

/// The identification policy a plant's runs use by default: the
/// identifier's defaults for the paper's vehicle (first fit after 10 s at
/// 100 Hz); for the LRAUV's 10 Hz one, the first fit after 30 s, a refit every
/// 20 s, validated on the newest 10 s in windows of 5 s.
pub fn default_ident(plant: &PlantConfig) -> IdentSettings {
    match plant.preset {
        auvtwin_twin::Preset::Paper => IdentSettings::default(),
        auvtwin_twin::Preset::Lrauv => IdentSettings {
            first_fit: 300,
            refit_every: 200,
            holdout: 100,
            val_horizon: 50,
            ..IdentSettings::default()
        },
    }
}

/// A loaded scenario. What the file does not set is None (the plant's and
/// the commands' defaults apply); flags typed on the command line win over
/// all of it.
#[derive(Debug, Clone)]
pub struct Scenario {
    pub name: String,
    pub duration_s: Option<f64>,
    pub dither: Option<f64>,
    /// The MPC's offset-free correction gain.
    pub disturbance_gain: Option<f64>,
    pub reference: Option<Reference>,
    /// The identifier's defaults for the scenario's plant, with the file's
    /// `[identifier]` keys over them.
    pub ident: IdentSettings,
    /// The scenario's plant (the paper's preset without a `[plant]` table).
    pub plant: PlantConfig,
}

impl Scenario {
    /// A shipped scenario by name, or a TOML file by path.
    pub fn load(name_or_path: &str) -> Result<Self> {
        if let Some((_, text)) = SHIPPED.iter().find(|(n, _)| *n == name_or_path) {
            return Self::parse(text, &format!("scenarios/{name_or_path}.toml"));
        }
        let path = Path::new(name_or_path);
        if !path.exists() {
            let names: Vec<&str> = SHIPPED.iter().map(|(n, _)| *n).collect();
            bail!("unknown scenario {name_or_path:?}: not a file, nor one of {names:?}");
        }
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {name_or_path}"))?;
        Self::parse(&text, name_or_path)
    }

    /// Parses scenario TOML; `origin` labels errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self> {
        let mut table: toml::Table = text
            .parse()
            .with_context(|| format!("{origin}: not TOML"))?;
        let allowed = [
            "name",
            "duration",
            "dither",
            "disturbance_gain",
            "reference",
            "identifier",
            "plant",
        ];
        if let Some(k) = table.keys().find(|k| !allowed.contains(&k.as_str())) {
            bail!("{origin}: unknown key `{k}` (expected one of {allowed:?})");
        }
        let name = match table.remove("name") {
            Some(toml::Value::String(s)) => s,
            None => origin.to_string(),
            Some(v) => bail!("{origin}: `name` must be a string, got {v}"),
        };
        let num = |t: &mut toml::Table, key: &str| -> Result<Option<f64>> {
            match t.remove(key) {
                None => Ok(None),
                Some(toml::Value::Float(f)) => Ok(Some(f)),
                Some(toml::Value::Integer(i)) => Ok(Some(i as f64)),
                Some(v) => bail!("{origin}: `{key}` must be a number, got {v}"),
            }
        };
        let duration_s = num(&mut table, "duration")?;
        if let Some(d) = duration_s.filter(|d| !(d.is_finite() && *d > 0.0)) {
            bail!("{origin}: `duration` = {d} must be > 0");
        }
        let dither = num(&mut table, "dither")?;
        if let Some(d) = dither.filter(|d| !(d.is_finite() && *d >= 0.0)) {
            bail!("{origin}: `dither` = {d} must be >= 0");
        }
        let disturbance_gain = num(&mut table, "disturbance_gain")?;
        if let Some(g) = disturbance_gain.filter(|g| !(0.0..=1.0).contains(g)) {
            bail!("{origin}: `disturbance_gain` = {g} must be in [0, 1]");
        }
        let plant = match table.remove("plant") {
            Some(toml::Value::Table(t)) => {
                PlantConfig::from_toml_str(&toml::to_string(&t)?, &format!("{origin} [plant]"))?
            }
            None => PlantConfig::preset(auvtwin_twin::Preset::Paper),
            Some(v) => bail!("{origin}: [plant] must be a table, got {v}"),
        };
        let reference: Option<Reference> = match table.remove("reference") {
            Some(v) => {
                let r: Reference = v
                    .try_into()
                    .with_context(|| format!("{origin}: [reference]"))?;
                r.validate()
                    .with_context(|| format!("{origin}: [reference]"))?;
                Some(r)
            }
            None => None,
        };
        let mut ident_table = toml::Table::try_from(default_ident(&plant))?;
        match table.remove("identifier") {
            Some(toml::Value::Table(t)) => ident_table.extend(t),
            None => {}
            Some(v) => bail!("{origin}: [identifier] must be a table, got {v}"),
        }
        let ident: IdentSettings = toml::Value::Table(ident_table)
            .try_into()
            .with_context(|| format!("{origin}: [identifier]"))?;
        ident
            .validate()
            .with_context(|| format!("{origin}: [identifier]"))?;
        Ok(Scenario {
            name,
            duration_s,
            dither,
            disturbance_gain,
            reference,
            ident,
            plant,
        })
    }

    /// Time of the first plant event, if any.
    pub fn event_t(&self) -> Option<f64> {
        self.plant
            .events
            .iter()
            .map(|e| e.at)
            .min_by(f64::total_cmp)
    }
}
