//! Argument groups shared by several commands, so that one setting has one
//! flag everywhere, and the one precedence rule: built-in defaults < the
//! scenario file < flags typed on the command line. A flag that a scenario
//! can also set is an `Option` with no clap default: `Some` only when the
//! user typed it, so it is applied last.

use std::path::{Path, PathBuf};

use crate::scenario::{default_reference, Scenario};
use anyhow::{Context, Result};
use auvtwin_controller::MpcSettings;
use auvtwin_domain::Reference;
use auvtwin_identifier::IdentSettings;
use auvtwin_koopman::{InputMap, Ridge};
use auvtwin_sim::identify::{AlphaChoice, FitOptions};
use auvtwin_twin::{Clock, PlantConfig, Preset};
use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::Args;

/// Said in the `--help` of every command that takes `--scenario`.
pub const PRECEDENCE: &str =
    "Settings: built-in defaults < the --scenario file < flags typed on the \
command line. A flag you type always wins over the scenario; the defaults shown apply when \
neither sets a value.";

pub fn preset_parser() -> impl TypedValueParser<Value = Preset> {
    PossibleValuesParser::new(["paper", "lrauv"])
        .map(|s| s.parse::<Preset>().expect("a listed preset"))
}

/// The twin's phase-group spacing in µs (`--group-spacing-us`), its default
/// and its range, for `twin` and `bench fleet`.
pub const DEFAULT_GROUP_SPACING_US: u64 =
    auvtwin_services::twin::DEFAULT_GROUP_SPACING.as_micros() as u64;

pub fn group_spacing_parser() -> impl TypedValueParser<Value = u64> {
    clap::value_parser!(u64).range(50..=1_000_000)
}

/// `--msgdef TYPE=FILE`s: each file's text by the type it defines
/// (`pkg/msg/Type`).
pub fn msgdefs(args: &[String]) -> Result<std::collections::BTreeMap<String, String>> {
    let mut out = std::collections::BTreeMap::new();
    for a in args {
        let Some((ty, file)) = a.split_once('=') else {
            anyhow::bail!("--msgdef `{a}`: expected TYPE=FILE, e.g. my_msgs/msg/Speed=speed.msg");
        };
        let parts: Vec<&str> = ty.split('/').collect();
        let full = match parts.as_slice() {
            [pkg, "msg", name] if !pkg.is_empty() && !name.is_empty() => ty.to_string(),
            [pkg, name] if !pkg.is_empty() && !name.is_empty() => format!("{pkg}/msg/{name}"),
            _ => anyhow::bail!("--msgdef `{a}`: the type `{ty}` is not pkg/msg/Type"),
        };
        let text = std::fs::read_to_string(file)
            .map_err(|e| anyhow::anyhow!("--msgdef `{a}`: reading {file}: {e}"))?;
        auvtwin_bag::ros2msg::MsgDefs::parse(&full, &text)
            .map_err(|e| anyhow::anyhow!("--msgdef `{a}`: {e}"))?;
        out.insert(full, text);
    }
    Ok(out)
}

/// A fraction in [0, 1) (`fit --holdout`).
pub fn fraction_parser(arg: &str) -> Result<f64, String> {
    let x: f64 = arg.parse().map_err(|e| format!("`{arg}`: {e}"))?;
    match x.is_finite() && (0.0..1.0).contains(&x) {
        true => Ok(x),
        false => Err(format!("{x} is not in [0, 1)")),
    }
}

pub fn clock_parser() -> impl TypedValueParser<Value = Clock> {
    PossibleValuesParser::new(["lockstep", "realtime"])
        .map(|s| s.parse::<Clock>().expect("a listed clock"))
}

pub fn input_map_parser() -> impl TypedValueParser<Value = InputMap> {
    PossibleValuesParser::new(["identity", "signed-square"])
        .map(|s| s.parse::<InputMap>().expect("a listed input map"))
}

/// `--alpha`: a number or `auto`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AlphaArg {
    Auto,
    Value(f64),
}

fn alpha_parser(s: &str) -> Result<AlphaArg, String> {
    if s == "auto" {
        return Ok(AlphaArg::Auto);
    }
    match s.parse::<f64>() {
        Ok(a) if a.is_finite() && a >= 0.0 => Ok(AlphaArg::Value(a)),
        _ => Err(format!("{s:?} is neither `auto` nor a finite number >= 0")),
    }
}

/// The plant: a preset or a TOML file.
#[derive(Args, Debug, Clone, Default)]
pub struct PlantArgs {
    /// Parameter preset: paper (100 Hz) or lrauv (10 Hz) [default: paper,
    /// or the scenario's plant; with a scenario its events still apply].
    #[arg(long, value_parser = preset_parser())]
    pub preset: Option<Preset>,
    /// Plant TOML file (see configs/plant-*.toml), instead of --preset.
    #[arg(long, value_name = "FILE", conflicts_with = "preset")]
    pub plant: Option<PathBuf>,
}

impl PlantArgs {
    /// The plant typed on the command line over the scenario's (whose
    /// events stay), over the paper's preset.
    pub fn resolve(&self, scenario: Option<&PlantConfig>) -> Result<PlantConfig> {
        let typed = match (&self.plant, self.preset) {
            (Some(p), _) => Some(PlantConfig::from_toml_file(p)?),
            (None, Some(preset)) => Some(PlantConfig::preset(preset)),
            (None, None) => None,
        };
        Ok(match (typed, scenario) {
            (Some(mut p), Some(sc)) => {
                p.events = sc.events.clone();
                p
            }
            (Some(p), None) => p,
            (None, Some(sc)) => sc.clone(),
            (None, None) => PlantConfig::preset(Preset::Paper),
        })
    }
}

/// The EDMD model: shared by `fit` and `identifier`.
#[derive(Args, Debug, Clone, Default)]
pub struct EdmdArgs {
    /// How s enters the model: identity (the paper) or signed-square
    /// (u = |s|s) [default: identity].
    #[arg(long, value_parser = input_map_parser())]
    pub input_map: Option<InputMap>,
    /// Gaussian RBFs K; the lifted dimension is N = 1 + K [default: 4].
    #[arg(long)]
    pub rbf: Option<usize>,
    /// RBF width σ [default: 1].
    #[arg(long)]
    pub sigma: Option<f64>,
    /// Tikhonov weight α, the paper's (G + αI), or `auto` (fit and sim):
    /// the relative weight (G + α diag G, the same for any units) chosen on
    /// held-out episodes over 1e-13 … 1e-5 [default: auto; the identifier
    /// 1e-6].
    #[arg(long, value_parser = alpha_parser)]
    pub alpha: Option<AlphaArg>,
    /// Seed of the RBF centres (fit: and of the generated data) [default: 1].
    #[arg(long)]
    pub seed: Option<u64>,
}

impl EdmdArgs {
    pub fn apply_fit(&self, o: &mut FitOptions) {
        o.input_map = self.input_map.unwrap_or(o.input_map);
        o.rbf = self.rbf.unwrap_or(o.rbf);
        o.sigma = self.sigma.unwrap_or(o.sigma);
        match self.alpha {
            Some(AlphaArg::Auto) => o.alpha = AlphaChoice::Auto,
            Some(AlphaArg::Value(a)) => o.alpha = AlphaChoice::Fixed(Ridge::Absolute(a)),
            None => {}
        }
        o.seed = self.seed.unwrap_or(o.seed);
    }

    pub fn apply_ident(&self, c: &mut IdentSettings) -> anyhow::Result<()> {
        c.input_map = self.input_map.unwrap_or(c.input_map);
        c.rbf = self.rbf.unwrap_or(c.rbf);
        c.sigma = self.sigma.unwrap_or(c.sigma);
        match self.alpha {
            Some(AlphaArg::Auto) => anyhow::bail!(
                "--alpha auto: the online identifier refits on a fixed schedule and takes a number (auto is for `fit`)"
            ),
            Some(AlphaArg::Value(a)) => c.alpha = a,
            None => {}
        }
        c.seed = self.seed.unwrap_or(c.seed);
        Ok(())
    }
}

/// The online identification policy: shared by `identifier` and `demo`.
#[derive(Args, Debug, Clone, Default)]
pub struct PolicyArgs {
    /// Samples before the first fit [default: 1000; lrauv 300].
    #[arg(long)]
    pub first_fit: Option<u64>,
    /// New samples between refits [default: 500; lrauv 200].
    #[arg(long)]
    pub refit_every: Option<u64>,
    /// Exponential forgetting per sample, in (0, 1] [default: 1, none].
    #[arg(long)]
    pub forgetting: Option<f64>,
    /// Sliding window in samples [default: all data, or forgetting].
    #[arg(long)]
    pub window: Option<u64>,
}

impl PolicyArgs {
    pub fn apply(&self, c: &mut IdentSettings) {
        c.first_fit = self.first_fit.unwrap_or(c.first_fit);
        c.refit_every = self.refit_every.unwrap_or(c.refit_every);
        c.forgetting = self.forgetting.unwrap_or(c.forgetting);
        if self.window.is_some() {
            c.window = self.window;
        }
    }
}

/// The MPC: shared by `sim`, `controller` and `demo`.
#[derive(Args, Debug, Clone, Default)]
pub struct MpcArgs {
    /// Prediction horizon Nh [default: 10].
    #[arg(long)]
    pub horizon: Option<usize>,
    /// Stage weight Q on the speed error [default: 2000].
    #[arg(long)]
    pub q: Option<f64>,
    /// Terminal weight Q_N [default: Q].
    #[arg(long)]
    pub qn: Option<f64>,
    /// Weight R on Δu² [default: 0.01].
    #[arg(long)]
    pub r: Option<f64>,
    /// Soft bounds on the predicted speed (m/s) [default: none].
    #[arg(long, value_name = "MIN:MAX", value_parser = parse_bounds, allow_hyphen_values = true)]
    pub output_bounds: Option<(f64, f64)>,
    /// Uniform dither on MPC commands (units of s), inside the bounds
    /// [default: 0, or the scenario's].
    #[arg(long)]
    pub dither: Option<f64>,
    /// Offset-free correction gain in [0, 1], 0 turns it off [default: 0.5,
    /// or the scenario's].
    #[arg(long)]
    pub disturbance_gain: Option<f64>,
    /// Let the MPC see the reference schedule over its horizon (default: the
    /// paper's constant setpoint, the current one held over the horizon).
    #[arg(long)]
    pub preview: bool,
}

impl MpcArgs {
    /// The typed settings over `base` (defaults, with a scenario's over
    /// them), checked.
    fn settings(&self, base: MpcSettings) -> Result<MpcSettings> {
        let q = self.q.unwrap_or(base.q);
        let s = MpcSettings {
            horizon: self.horizon.unwrap_or(base.horizon),
            q,
            q_terminal: self.qn.or(self.q).unwrap_or(base.q_terminal),
            r: self.r.unwrap_or(base.r),
            output_bounds: self.output_bounds.or(base.output_bounds),
            disturbance_gain: self.disturbance_gain.unwrap_or(base.disturbance_gain),
            ..base
        };
        s.validate()?;
        Ok(s)
    }

    /// The MPC settings for `limits` with a scenario's correction gain, then the typed flags.
    pub fn resolve(
        &self,
        limits: auvtwin_domain::Limits,
        sc: Option<&Scenario>,
    ) -> Result<MpcSettings> {
        let mut base = MpcSettings {
            limits,
            ..MpcSettings::default()
        };
        if let Some(g) = sc.and_then(|s| s.disturbance_gain) {
            base.disturbance_gain = g;
        }
        self.settings(base)
    }

    /// The typed dither over the scenario's, over none; checked.
    pub fn dither(&self, sc: Option<&Scenario>) -> Result<f64> {
        let d = self.dither.or(sc.and_then(|s| s.dither)).unwrap_or(0.0);
        if !(d.is_finite() && d >= 0.0) {
            anyhow::bail!("--dither {d}: must be >= 0");
        }
        Ok(d)
    }
}

/// Zenoh's runtimes in this process: `twin` (realtime) and `controller`.
#[derive(Args, Debug, Clone, Default)]
pub struct HandoverArgs {
    /// Run Zenoh's tx, acc and app runtimes on its rx threads
    /// (ZENOH_RUNTIME handover), so what a received sample makes leaves on
    /// the thread that received it, without waking Zenoh's tx thread.
    /// Realtime loops only: the loop's puts are then `Drop` (a put that
    /// waited for queue room there would hold the thread that drains the
    /// queue), so a command a full queue refuses is lost and the twin's
    /// failsafe counts the step. A ZENOH_RUNTIME already set is kept.
    #[arg(long)]
    pub handover: bool,
}

/// `ZENOH_RUNTIME` for `--handover`: every runtime that would wake another
/// thread for a send runs on rx.
pub const HANDOVER_RUNTIME: &str = "(tx: (handover: rx), acc: (handover: rx), app: (handover: rx))";

impl HandoverArgs {
    /// Sets `ZENOH_RUNTIME` for `--handover`, unless the user set it. Must
    /// run before the first Zenoh call and before any thread is started.
    pub fn apply(&self) {
        if self.handover && std::env::var_os(ZENOH_RUNTIME_ENV).is_none() {
            std::env::set_var(ZENOH_RUNTIME_ENV, HANDOVER_RUNTIME);
        }
    }
}

/// Zenoh's runtime variable (read once, at its first use).
const ZENOH_RUNTIME_ENV: &str = "ZENOH_RUNTIME";

/// How the twin keeps time: shared by `twin`, `demo` and the loop benches.
#[derive(Args, Debug, Clone, Default)]
pub struct ClockArgs {
    /// lockstep: advance on each command (as fast as the loop goes);
    /// realtime: a timer at Ts [default: lockstep].
    #[arg(long, value_parser = clock_parser())]
    pub clock: Option<Clock>,
    /// The same as --clock realtime.
    #[arg(long, hide = true, conflicts_with = "clock")]
    pub realtime: bool,
}

impl ClockArgs {
    pub fn clock(&self) -> Clock {
        match (self.clock, self.realtime) {
            (Some(c), _) => c,
            (None, true) => Clock::Realtime,
            (None, false) => Clock::Lockstep,
        }
    }
}

/// A scenario by name or path, if one was given.
pub fn load_scenario(name: Option<&str>) -> Result<Option<Scenario>> {
    name.map(Scenario::load).transpose()
}

/// The reference: typed `--reference` (a TOML or JSON file, or
/// `t:v,t:v,…`) over the scenario's, over the plant's default.
pub fn reference(
    typed: Option<&str>,
    sc: Option<&Scenario>,
    plant: &PlantConfig,
) -> Result<Reference> {
    match (typed, sc.and_then(|s| s.reference.as_ref())) {
        (Some(arg), _) => parse_reference(arg),
        (None, Some(r)) => Ok(r.clone()),
        (None, None) => Ok(default_reference(plant)),
    }
}

fn parse_reference(arg: &str) -> Result<Reference> {
    let path = Path::new(arg);
    if path.exists() {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {arg}"))?;
        let r: Reference = if arg.ends_with(".json") {
            serde_json::from_str(&text).with_context(|| format!("parsing {arg}"))?
        } else {
            toml::from_str(&text).with_context(|| format!("parsing {arg}"))?
        };
        r.validate().with_context(|| arg.to_string())?;
        Ok(r)
    } else {
        Ok(Reference::parse_inline(arg).with_context(|| format!("--reference {arg:?}"))?)
    }
}

/// `MIN:MAX`.
fn parse_bounds(arg: &str) -> Result<(f64, f64), String> {
    let (lo, hi) = arg
        .split_once(':')
        .ok_or_else(|| format!("{arg:?}: expected MIN:MAX"))?;
    let num = |x: &str, what: &str| {
        x.trim()
            .parse::<f64>()
            .map_err(|e| format!("{arg:?}: {what} {x:?}: {e}"))
    };
    Ok((num(lo, "min")?, num(hi, "max")?))
}

#[cfg(test)]
mod tests {
    use clap::{CommandFactory, Parser};

    use super::super::controller::ControllerArgs;
    use super::super::demo::DemoArgs;
    use super::super::identifier::IdentifierArgs;
    use auvtwin_twin::{EventParameter, Preset};

    #[derive(Parser, Debug)]
    struct Controller {
        #[command(flatten)]
        a: ControllerArgs,
    }

    #[derive(Parser, Debug)]
    struct Identifier {
        #[command(flatten)]
        a: IdentifierArgs,
    }

    #[test]
    fn without_typed_flags_the_scenario_sets_the_demo() {
        let o = DemoArgs::parse_from(["demo", "--scenario", "drift"])
            .options()
            .unwrap()
            .mission;
        // scenarios/drift.toml: dither 0.5, gain 0, window 1000, refit 200.
        assert_eq!(o.dither, 0.5);
        assert_eq!(o.mpc.disturbance_gain, 0.0);
        assert_eq!((o.ident.window, o.ident.refit_every), (Some(1000), 200));
        assert_eq!(o.duration_s, 90.0);
        assert_eq!(o.plant.preset, Preset::Paper);
    }

    #[test]
    fn a_typed_flag_wins_over_the_scenario() {
        let o = DemoArgs::parse_from([
            "demo",
            "--scenario",
            "drift",
            "--dither",
            "0",
            "--disturbance-gain",
            "0.3",
            "--refit-every",
            "100",
            "--duration",
            "20",
            "--preset",
            "lrauv",
            "--horizon",
            "20",
        ])
        .options()
        .unwrap()
        .mission;
        assert_eq!(o.dither, 0.0);
        assert_eq!(o.mpc.disturbance_gain, 0.3);
        assert_eq!(o.mpc.horizon, 20);
        // Typed over the scenario's; the rest of its policy stays.
        assert_eq!((o.ident.refit_every, o.ident.window), (100, Some(1000)));
        assert_eq!(o.duration_s, 20.0);
        // The typed preset replaces the plant; the scenario's events stay,
        // and the MPC keeps the typed plant's limits.
        assert_eq!(o.plant.preset, Preset::Lrauv);
        let scaled: Vec<EventParameter> = o.plant.events.iter().map(|e| e.parameter).collect();
        assert_eq!(scaled, [EventParameter::Drag, EventParameter::Thrust]);
        assert_eq!(o.mpc.limits, o.plant.limits);
        assert_ne!(o.plant.limits, auvtwin_domain::Limits::PAPER);
        // The scenario's reference stays (it sets one).
        assert_eq!(o.reference.period, Some(8.0));
    }

    #[test]
    fn controller_and_identifier_take_the_same_rule() {
        let c = Controller::parse_from(["c", "--scenario", "drift"])
            .a
            .service()
            .unwrap();
        assert_eq!((c.core.dither, c.core.mpc.disturbance_gain), (0.5, 0.0));
        let c = Controller::parse_from([
            "c",
            "--scenario",
            "drift",
            "--dither",
            "0.1",
            "--disturbance-gain",
            "0.7",
            "--reference",
            "0:0.3",
            "--q",
            "100",
        ])
        .a
        .service()
        .unwrap();
        assert_eq!((c.core.dither, c.core.mpc.disturbance_gain), (0.1, 0.7));
        assert_eq!((c.core.mpc.q, c.core.mpc.q_terminal), (100.0, 100.0));
        assert_eq!(c.core.reference.points, vec![(0.0, 0.3)]);

        let i = Identifier::parse_from(["i", "--scenario", "drift"])
            .a
            .config()
            .unwrap();
        assert_eq!((i.refit_every, i.window, i.rbf), (200, Some(1000), 4));
        let i = Identifier::parse_from([
            "i",
            "--scenario",
            "drift",
            "--window",
            "2000",
            "--rbf",
            "6",
            "--input-map",
            "signed-square",
        ])
        .a
        .config()
        .unwrap();
        assert_eq!((i.refit_every, i.window, i.rbf), (200, Some(2000), 6));
        assert_eq!(i.input_map, auvtwin_koopman::InputMap::SignedSquare);
    }

    #[test]
    fn a_bad_typed_value_is_an_error_naming_it() {
        let e = Identifier::parse_from(["i", "--forgetting", "1.5"])
            .a
            .config()
            .unwrap_err();
        assert!(format!("{e:#}").contains("forgetting` = 1.5"), "{e:#}");
        let e = DemoArgs::parse_from(["demo", "--horizon", "0"])
            .options()
            .unwrap_err();
        assert!(format!("{e:#}").contains("horizon` = 0"), "{e:#}");
        let e = DemoArgs::try_parse_from(["demo", "--preset", "lrauvv"]).unwrap_err();
        assert!(e.to_string().contains("lrauvv"), "{e}");
    }

    #[test]
    fn help_states_the_rule_and_lists_the_possible_values() {
        let help = DemoArgs::command().render_long_help().to_string();
        assert!(help.contains("A flag you type always wins"), "{help}");
        assert!(help.contains("possible values: paper, lrauv"), "{help}");
        assert!(
            help.contains("possible values: identity, signed-square"),
            "{help}"
        );
        let help = Identifier::command().render_long_help().to_string();
        assert!(
            help.contains("possible values: identity, signed-square"),
            "{help}"
        );
    }
}
