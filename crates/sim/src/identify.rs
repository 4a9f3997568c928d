//! The identification experiment of `auvtwin fit` (the paper's section
//! 5.1): generated data, a CSV log or a ROS 2 bag, fitted and validated.

use std::path::PathBuf;
use std::time::Instant;

use auvtwin_bag::{median_period, read_series, resample, BagError, BagOptions, TopicField};
use auvtwin_koopman::{
    check_usable, hold_out, holdout_rel_rmse, median_dt, predict, read_csv_log, rel_rmse,
    split_at_gaps, write_csv, CsvError, Episode, FitError, GramAccumulator, InputMap, KoopmanModel,
    Lifting, ModelError, Ridge,
};
use auvtwin_twin::{random_episodes, simulate, PlantConfig, RandomDesign};
use serde::Serialize;

/// A fit that cannot run, naming the setting, the file or the data.
#[derive(Debug, thiserror::Error)]
pub enum IdentifyError {
    #[error("fit setting `{field}` = {value}: {why}")]
    Setting {
        field: &'static str,
        value: String,
        why: String,
    },
    #[error("a CSV log and a bag are two sources of data: give one")]
    TwoSources,
    #[error("opening {file}")]
    Open {
        file: String,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Csv(#[from] CsvError),
    #[error(transparent)]
    Bag(#[from] BagError),
    #[error("{0}: no time steps")]
    NoSteps(String),
    #[error("{file}: topic {topic} has {samples} samples: too few to find its period (give the grid step)")]
    NoPeriod {
        file: String,
        topic: String,
        samples: usize,
    },
    #[error(transparent)]
    Fit(#[from] FitError),
    #[error("the fitted model is not valid")]
    Model(#[from] ModelError),
    #[error("writing {file}")]
    Write {
        file: String,
        #[source]
        source: std::io::Error,
    },
}

type Result<T, E = IdentifyError> = std::result::Result<T, E>;

fn setting(field: &'static str, value: impl ToString, why: &str) -> IdentifyError {
    IdentifyError::Setting {
        field,
        value: value.to_string(),
        why: why.to_string(),
    }
}

/// How a long fit shows its progress: a stage starts with its total, each
/// unit done, the stage finished. [`NoProgress`] shows nothing.
pub trait Progress {
    fn start(&mut self, stage: &str, total: u64);
    fn inc(&mut self);
    fn finish(&mut self);
}

/// Shows no progress.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoProgress;

impl Progress for NoProgress {
    fn start(&mut self, _stage: &str, _total: u64) {}
    fn inc(&mut self) {}
    fn finish(&mut self) {}
}

/// What to fit and how.
#[derive(Debug, Clone)]
pub struct FitOptions {
    pub plant: PlantConfig,
    pub input_map: InputMap,
    pub rbf: usize,
    pub sigma: f64,
    pub alpha: AlphaChoice,
    pub seed: u64,
    pub trajectories: usize,
    pub steps: usize,
    /// Amplitude of the random s in the identification data (None: preset default).
    pub s_amp: Option<f64>,
    pub csv: Option<PathBuf>,
    /// A ROS 2 bag (`.mcap`, `.db3` or a rosbag2 folder) and the two fields to fit.
    pub bag: Option<BagSource>,
    /// With `csv` or `mcap`: the fraction of episodes, the last ones, held out to
    /// validate the model on the user's own data (0: none).
    pub holdout: f64,
    /// With `csv` or a bag: the data comes from `plant` (named on the
    /// command line), so the model is also scored on fresh trajectories of
    /// it. Generated data always is; a user's vehicle is not the built-in
    /// plant, and its score there would mean nothing.
    pub data_from_plant: bool,
    /// The bound on ρ(A) (None: the unconstrained fit).
    pub max_spectral_radius: Option<f64>,
}

/// How the fit's Tikhonov weight is set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AlphaChoice {
    /// This term.
    Fixed(Ridge),
    /// Chosen on held-out data over [`ALPHA_GRID`] of the relative
    /// (scale-invariant) term: the fit's training episodes are split, the
    /// last [`ALPHA_VALIDATION`] of them scoring each α by the held-out
    /// metric, and the α that scores best is refitted on all of them.
    Auto,
}

/// The relative αs `--alpha auto` tries: 1e-13 … 1e-5, a decade apart.
pub const ALPHA_GRID: std::ops::RangeInclusive<i32> = -13..=-5;
/// The fraction of the training episodes `--alpha auto` scores on.
pub const ALPHA_VALIDATION: f64 = 0.2;

/// The bound on ρ(A) a fit meets by default: every mode decays or holds.
pub const DEFAULT_MAX_SPECTRAL_RADIUS: f64 = 1.0;

/// One point of the α curve `--alpha auto` reports.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct AlphaPoint {
    /// The relative α.
    pub alpha: f64,
    /// The held-out metric of the fit with it (None: the fit failed).
    pub rel_rmse: Option<f64>,
}

/// The fit without the bound on ρ(A), scored as the bounded one is.
#[derive(Debug, Clone, Serialize)]
pub struct UnconstrainedFit {
    pub spectral_radius: f64,
    /// The bounded fit's work: Newton steps of its barrier method over
    /// the metrics (slices) it solved.
    pub newton_steps: usize,
    pub metrics: usize,
    pub holdout_rel_rmse: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub random_rel_rmse_median: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub square_wave_rel_rmse: Option<[f64; 2]>,
}

impl FitOptions {
    /// The paper's experiment on `plant`.
    pub fn paper(plant: PlantConfig) -> Self {
        FitOptions {
            plant,
            input_map: InputMap::Identity,
            rbf: 4,
            sigma: 1.0,
            alpha: AlphaChoice::Auto,
            seed: 1,
            trajectories: 1000,
            steps: 100,
            s_amp: None,
            csv: None,
            bag: None,
            holdout: DEFAULT_HOLDOUT,
            data_from_plant: false,
            max_spectral_radius: Some(DEFAULT_MAX_SPECTRAL_RADIUS),
        }
    }

    /// Amplitude of identification inputs: the paper's ±50 (the full range)
    /// for `paper`, ±10 for `lrauv` as in the paper's Gazebo run.
    pub fn s_amp(&self) -> f64 {
        self.s_amp.unwrap_or(match self.plant.preset {
            auvtwin_twin::Preset::Paper => self.plant.limits.s_max,
            auvtwin_twin::Preset::Lrauv => 10.0,
        })
    }

    fn design(&self, trajectories: usize, seed: u64) -> RandomDesign {
        RandomDesign {
            trajectories,
            steps: self.steps,
            s_amp: self.s_amp(),
            v0_amp: 0.5,
            seed,
        }
    }
}

/// Where `fit --bag` takes its data.
#[derive(Debug, Clone)]
pub struct BagSource {
    pub path: PathBuf,
    /// The vehicle's surge speed (m/s).
    pub speed: TopicField,
    /// The propeller command (times `input_scale`, in the model's s).
    pub input: TopicField,
    /// The grid step; None: the median period of the speed topic, snapped
    /// to the plant's period when within [`DT_SNAP`] of it.
    pub dt: Option<f64>,
    pub input_scale: f64,
    /// The time of a sample, and the definitions of types the bag lacks.
    pub read: BagOptions,
}

/// A bag's measured period within this relative difference of the
/// vehicle's nominal one is the nominal one (stamp jitter, not a different
/// rate): the controller takes models within the same tolerance
/// ([`auvtwin_controller::DT_TOLERANCE`]).
pub const DT_SNAP: f64 = auvtwin_controller::DT_TOLERANCE;

/// The figures `fit` prints.
#[derive(Debug, Clone, Serialize)]
pub struct FitReport {
    pub source: String,
    pub samples: u64,
    pub episodes: usize,
    pub lifted_dim: usize,
    pub input_map: String,
    pub alpha: f64,
    /// Whether `alpha` is relative (each regressor's weight by its energy).
    pub alpha_relative: bool,
    /// With `--alpha auto`: the held-out metric of each relative α tried.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub alpha_curve: Vec<AlphaPoint>,
    /// The bound on ρ(A) the fit met (None: unconstrained).
    pub max_spectral_radius: Option<f64>,
    /// cond(D G D), the Gram matrix scaled to a unit diagonal.
    pub gram_condition_scaled: f64,
    /// Where the bound was active: the unconstrained fit at the same α,
    /// scored the same way, beside the bounded one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub unconstrained: Option<UnconstrainedFit>,
    pub seed: u64,
    pub fit_ms: f64,
    /// On the plant (generated data, or `--csv`/`--bag` with the plant
    /// named): a square wave (period 10 steps, amplitude 0.8 · s_amp, 100
    /// steps) from v0 = 0, then v0 = −0.1. Absent for a user's data.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub square_wave_rel_rmse: Option<[f64; 2]>,
    /// On the plant, as above: median multi-step relative RMSE over 200
    /// fresh random trajectories.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub random_rel_rmse_median: Option<f64>,
    pub spectral_radius: f64,
    /// With `--csv` or a bag: episodes held out (the last ones), and the
    /// validation metric (multi-step relative RMSE pooled over windows of
    /// 1 s or the episode's length) on them; None without held-out data.
    pub holdout_episodes: usize,
    pub holdout_rel_rmse: Option<f64>,
    /// Time gaps larger than 1.5 dt inside an episode: samples are never
    /// paired across one (the episode is split there).
    pub gaps: usize,
    /// With `--csv`: the line of a part of a last line that was dropped (a
    /// twin killed while it wrote its `--log-out`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub partial_last_line: Option<u64>,
    /// The sample period of the data (the grid step of a bag).
    pub dt: f64,
    /// With a bag: the period its stamps measured, when the grid took the
    /// plant's nominal period instead (within [`DT_SNAP`] of it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dt_measured: Option<f64>,
    /// With `--mcap`: the speed and input `TOPIC:FIELD`s.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub topics: Vec<String>,
}

/// Default fraction of a CSV's episodes held out for validation.
pub const DEFAULT_HOLDOUT: f64 = 0.2;

/// The data and the model of one fit.
#[derive(Debug)]
pub struct Fitted {
    pub model: KoopmanModel,
    pub episodes: Vec<Episode>,
    pub report: FitReport,
}

impl FitOptions {
    /// Rejects settings the fit cannot run with, naming them.
    pub fn validate(&self) -> Result<()> {
        if self.rbf + 1 > auvtwin_koopman::MAX_LIFTED_DIM {
            return Err(setting(
                "rbf",
                self.rbf,
                &format!(
                    "exceeds the largest lifted dimension ({})",
                    auvtwin_koopman::MAX_LIFTED_DIM
                ),
            ));
        }
        if !(self.sigma.is_finite() && self.sigma > 0.0) {
            return Err(setting("sigma", self.sigma, "must be finite and > 0"));
        }
        if let AlphaChoice::Fixed(r) = self.alpha {
            let a = r.value();
            if !(a.is_finite() && a >= 0.0) {
                return Err(setting("alpha", a, "must be finite and >= 0"));
            }
        }
        if let Some(r) = self.max_spectral_radius {
            if !(r.is_finite() && r > 0.0) {
                return Err(setting("max_spectral_radius", r, "must be finite and > 0"));
            }
            if self.rbf + 1 > auvtwin_koopman::MAX_STABLE_DIM {
                return Err(setting(
                    "rbf",
                    self.rbf,
                    &format!(
                        "a lifted dimension beyond {} cannot be fitted with a bound on the spectral radius (fit unconstrained)",
                        auvtwin_koopman::MAX_STABLE_DIM
                    ),
                ));
            }
        }
        if !(self.holdout.is_finite() && (0.0..1.0).contains(&self.holdout)) {
            return Err(setting("holdout", self.holdout, "must be in [0, 1)"));
        }
        if let Some(bag) = &self.bag {
            if !(bag.input_scale.is_finite() && bag.input_scale != 0.0) {
                return Err(setting(
                    "input_scale",
                    bag.input_scale,
                    "must be finite and non-zero",
                ));
            }
            if let Some(dt) = bag.dt.filter(|dt| !(dt.is_finite() && *dt > 0.0)) {
                return Err(setting("dt", dt, "must be finite and > 0"));
            }
        }
        if self.csv.is_none() && self.bag.is_none() && (self.trajectories == 0 || self.steps == 0) {
            return Err(setting(
                "trajectories",
                format!("{} x {} steps", self.trajectories, self.steps),
                "both must be >= 1",
            ));
        }
        Ok(())
    }
}

/// Generates (or reads) the data, fits, and evaluates.
pub fn fit(opts: &FitOptions, progress: &mut dyn Progress) -> Result<Fitted> {
    opts.validate()?;
    let lifting = Lifting::random(1, opts.rbf, opts.sigma, opts.seed);
    let (mut gaps, mut held, mut topics) = (0, Vec::new(), Vec::new());
    let (mut partial_last_line, mut dt_measured) = (None, None);
    let (episodes, source, dt) = match (&opts.csv, &opts.bag) {
        (Some(_), Some(_)) => return Err(IdentifyError::TwoSources),
        (Some(path), None) => {
            let name = path.display().to_string();
            let file = std::fs::File::open(path).map_err(|source| IdentifyError::Open {
                file: name.clone(),
                source,
            })?;
            let log = read_csv_log(std::io::BufReader::new(file), &name)?;
            partial_last_line = log.partial_last_line;
            let eps = log.episodes;
            let dt = median_dt(&eps).ok_or_else(|| IdentifyError::NoSteps(name.clone()))?;
            let (eps, h) = hold_out(eps, opts.holdout, false);
            held = h;
            let (eps, g) = split_at_gaps(eps, dt);
            gaps = g;
            check_usable(&eps, lifting.dim(), &name)?;
            (eps, name, dt)
        }
        (None, Some(bag)) => {
            let name = bag.path.display().to_string();
            let series = read_series(
                &bag.path,
                &[bag.speed.clone(), bag.input.clone()],
                &bag.read,
            )?;
            let dt = match bag.dt {
                Some(dt) => dt,
                None => {
                    let measured =
                        median_period(&series[0].t).ok_or_else(|| IdentifyError::NoPeriod {
                            file: name.clone(),
                            topic: bag.speed.topic.clone(),
                            samples: series[0].t.len(),
                        })?;
                    let nominal = opts.plant.dt;
                    match ((measured - nominal) / nominal).abs() <= DT_SNAP {
                        true => {
                            dt_measured = Some(measured);
                            nominal
                        }
                        false => measured,
                    }
                }
            };
            let r = resample(
                &series[0],
                &series[1],
                dt,
                bag.input_scale,
                opts.input_map,
                &name,
            );
            gaps = r.gaps;
            let (eps, h) = hold_out(r.episodes, opts.holdout, true);
            held = h;
            topics = vec![bag.speed.to_string(), bag.input.to_string()];
            let what = format!(
                "{name}: {} ({} samples) and {} ({} samples) on a {dt:.6} s grid",
                bag.speed,
                series[0].t.len(),
                bag.input,
                series[1].t.len()
            );
            check_usable(&eps, lifting.dim(), &what)?;
            (eps, what, dt)
        }
        (None, None) => {
            progress.start("generate", opts.trajectories as u64);
            let mut eps = Vec::with_capacity(opts.trajectories);
            random_episodes(
                &opts.plant,
                &opts.design(opts.trajectories, opts.seed + 1),
                |e| {
                    eps.push(e);
                    progress.inc();
                },
            );
            progress.finish();
            check_usable(&eps, lifting.dim(), "generated data")?;
            (
                eps,
                format!(
                    "{:?} preset: {} random trajectories x {} steps, s in [-{a}, {a}]",
                    opts.plant.preset,
                    opts.trajectories,
                    opts.steps,
                    a = opts.s_amp()
                ),
                opts.plant.dt,
            )
        }
    };

    progress.start("fit", episodes.len() as u64);
    let t0 = Instant::now();
    let mut acc = GramAccumulator::new(lifting, opts.input_map);
    for e in &episodes {
        e.accumulate(&mut acc)?;
        progress.inc();
    }
    let (ridge, alpha_curve) = match opts.alpha {
        AlphaChoice::Fixed(r) => (r, Vec::new()),
        AlphaChoice::Auto => select_alpha(&episodes, acc.lifting(), opts, dt)?,
    };
    let (mut model, stabilised) =
        KoopmanModel::fit_with(&mut acc, ridge, opts.max_spectral_radius, dt)?;
    let unconstrained = match stabilised {
        Some(s) if s.constrained => Some((KoopmanModel::fit_with(&mut acc, ridge, None, dt)?.0, s)),
        _ => None,
    };
    let gram_condition_scaled = acc.scaled_condition();
    let fit_ms = t0.elapsed().as_secs_f64() * 1e3;
    progress.finish();
    model.version = 1;
    model.provenance.source = source.clone();
    model.provenance.fit_ms = fit_ms;
    model.validate()?;

    let (held, held_gaps) = split_at_gaps(held, dt);
    gaps += held_gaps;
    let window = ((1.0 / dt).round() as usize).max(1);
    let holdout_rel_rmse = holdout_rel_rmse(&model, &held, window);
    let generated = opts.csv.is_none() && opts.bag.is_none();
    let on_plant = generated || opts.data_from_plant;
    let square = on_plant.then(|| square_wave_rmse(&model, opts));
    let random = on_plant.then(|| random_rmse_median(&model, opts));
    let unconstrained = unconstrained.map(|(m, s)| UnconstrainedFit {
        spectral_radius: m.spectral_radius(),
        newton_steps: s.iterations,
        metrics: s.metrics,
        holdout_rel_rmse: auvtwin_koopman::holdout_rel_rmse(&m, &held, window),
        random_rel_rmse_median: on_plant.then(|| random_rmse_median(&m, opts)),
        square_wave_rel_rmse: on_plant.then(|| square_wave_rmse(&m, opts)),
    });
    model.provenance.validation_rel_rmse = if generated { random } else { holdout_rel_rmse };
    let report = FitReport {
        source,
        samples: acc.samples(),
        episodes: episodes.len(),
        lifted_dim: model.lifted_dim(),
        input_map: model.input_map.name().to_string(),
        alpha: ridge.value(),
        alpha_relative: matches!(ridge, Ridge::Relative(_)),
        alpha_curve,
        max_spectral_radius: opts.max_spectral_radius,
        gram_condition_scaled,
        unconstrained,
        seed: opts.seed,
        fit_ms,
        square_wave_rel_rmse: square,
        random_rel_rmse_median: random,
        spectral_radius: model.spectral_radius(),
        holdout_episodes: held.len(),
        holdout_rel_rmse,
        gaps,
        partial_last_line,
        dt,
        dt_measured,
        topics,
    };
    Ok(Fitted {
        model,
        episodes,
        report,
    })
}

/// `--alpha auto`: each relative α of [`ALPHA_GRID`] fitted on the first
/// episodes and scored on the last [`ALPHA_VALIDATION`] of them (the fit's
/// held-out metric); the best, and the curve.
fn select_alpha(
    episodes: &[Episode],
    lifting: &Lifting,
    opts: &FitOptions,
    dt: f64,
) -> Result<(Ridge, Vec<AlphaPoint>)> {
    let (train, val) = hold_out(episodes.to_vec(), ALPHA_VALIDATION, true);
    let (val, _) = split_at_gaps(val, dt);
    let window = ((1.0 / dt).round() as usize).max(1);
    let mut acc = GramAccumulator::new(lifting.clone(), opts.input_map);
    for e in &train {
        e.accumulate(&mut acc)?;
    }
    let score = |acc: &mut GramAccumulator, k: i32| {
        let alpha = 10f64.powi(k);
        let fitted =
            KoopmanModel::fit_with(acc, Ridge::Relative(alpha), opts.max_spectral_radius, dt);
        let rel_rmse = fitted
            .ok()
            .and_then(|(m, _)| holdout_rel_rmse(&m, &val, window))
            .filter(|e| e.is_finite());
        AlphaPoint { alpha, rel_rmse }
    };
    // The grid's fits are independent (a bounded one takes ~0.2 s): in
    // order, in contiguous runs over the machine's cores, each on its own
    // copy of the sums, so the curve is the same on any machine.
    let grid: Vec<i32> = ALPHA_GRID.collect();
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let run = grid.len().div_ceil(threads.clamp(1, grid.len()));
    let curve: Vec<AlphaPoint> = std::thread::scope(|sc| {
        let handles: Vec<_> = grid
            .chunks(run)
            .map(|ks| {
                let mut acc = acc.clone();
                let score = &score;
                sc.spawn(move || ks.iter().map(|&k| score(&mut acc, k)).collect::<Vec<_>>())
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
            .collect()
    });
    let best = curve
        .iter()
        .filter_map(|p| p.rel_rmse.map(|e| (e, p.alpha)))
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .ok_or_else(|| {
            setting(
                "alpha",
                "auto",
                &format!(
                    "no α of 1e-13 … 1e-5 gave a model that could be scored on the last {:.0} % of the {} episodes (too little data: pass a number)",
                    ALPHA_VALIDATION * 100.0,
                    episodes.len()
                ),
            )
        })?;
    Ok((Ridge::Relative(best.1), curve))
}

/// The paper's Fig. 1 test: a square wave of period 10 steps (0.1 s at
/// 100 Hz) and amplitude 0.8 · s_amp (40 for `paper`), 100 steps, from
/// v0 = 0 and v0 = −0.1.
pub fn square_wave_rmse(model: &KoopmanModel, opts: &FitOptions) -> [f64; 2] {
    let amp = 0.8 * opts.s_amp();
    let inputs: Vec<f64> = (0..100)
        .map(|k| if k % 10 < 5 { amp } else { -amp })
        .collect();
    [0.0, -0.1].map(|v0| {
        let truth = simulate(&opts.plant, v0, &inputs, "square");
        let pred = predict(model, &[v0], &inputs);
        rel_rmse(&truth.v[1..], &pred)
    })
}

/// Median relative RMSE of the multi-step prediction over 200 fresh random
/// trajectories of the identification design (a different seed).
pub fn random_rmse_median(model: &KoopmanModel, opts: &FitOptions) -> f64 {
    let mut errs = Vec::with_capacity(200);
    random_episodes(&opts.plant, &opts.design(200, opts.seed + 1_000_003), |e| {
        let inputs = &e.s[..e.s.len() - 1];
        let pred = predict(model, &e.v[..1], inputs);
        errs.push(rel_rmse(&e.v[1..], &pred));
    });
    errs.sort_by(f64::total_cmp);
    let n = errs.len();
    if n % 2 == 1 {
        errs[n / 2]
    } else {
        0.5 * (errs[n / 2 - 1] + errs[n / 2])
    }
}

/// Writes the data set as CSV (the format `--csv` reads).
pub fn write_data(path: &std::path::Path, episodes: &[Episode]) -> Result<()> {
    let failed = |source| IdentifyError::Write {
        file: path.display().to_string(),
        source,
    };
    let f = std::fs::File::create(path).map_err(failed)?;
    write_csv(episodes, std::io::BufWriter::new(f)).map_err(failed)
}

impl std::fmt::Display for FitReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let r = self;
        writeln!(f, "data          {}", r.source)?;
        writeln!(f, "samples       {} in {} episodes", r.samples, r.episodes)?;
        writeln!(
            f,
            "model         N = {} (state + {} RBFs), input map {}, alpha {:e}{}",
            r.lifted_dim,
            r.lifted_dim - 1,
            r.input_map,
            r.alpha,
            if r.alpha_relative { " (relative)" } else { "" }
        )?;
        if !r.alpha_curve.is_empty() {
            let pts: Vec<String> = r
                .alpha_curve
                .iter()
                .map(|p| match p.rel_rmse {
                    Some(e) => format!("{:.0e}: {e:.4}", p.alpha),
                    None => format!("{:.0e}: -", p.alpha),
                })
                .collect();
            writeln!(f, "alpha curve   {}", pts.join(", "))?;
        }
        writeln!(
            f,
            "Gram          cond {:.2e} scaled to a unit diagonal",
            r.gram_condition_scaled
        )?;
        writeln!(
            f,
            "fit           {:.2} ms (lifting + Gram accumulation + solve)",
            r.fit_ms
        )?;
        match (r.max_spectral_radius, &r.unconstrained) {
            (Some(b), Some(u)) => writeln!(
                f,
                "spectral rad. {:.6} (bound {b}; unconstrained {:.6})",
                r.spectral_radius, u.spectral_radius
            )?,
            (Some(b), None) => writeln!(
                f,
                "spectral rad. {:.6} (bound {b}, not active)",
                r.spectral_radius
            )?,
            (None, _) => writeln!(f, "spectral rad. {:.6} (unconstrained)", r.spectral_radius)?,
        }
        if let Some(e) = r.holdout_rel_rmse {
            writeln!(
                f,
                "held out      rel. RMSE {e:.4} (pooled over 1 s windows of the last {} episodes)",
                r.holdout_episodes
            )?;
        }
        if !r.topics.is_empty() {
            writeln!(
                f,
                "topics        {} (speed), {} (input), grid {:.6} s",
                r.topics[0], r.topics[1], r.dt
            )?;
            if let Some(m) = r.dt_measured {
                writeln!(
                    f,
                    "period        the stamps measured {m:.7} s, within {:.1} % of the plant's {} s: the grid takes the plant's",
                    DT_SNAP * 100.0,
                    r.dt
                )?;
            }
        }
        if r.gaps > 0 {
            writeln!(f, "gaps          {} (no sample paired across one)", r.gaps)?;
        }
        if let Some(line) = r.partial_last_line {
            writeln!(
                f,
                "dropped       line {line}: a part of a line at the end (its writer stopped in it)"
            )?;
        }
        if let Some([a, b]) = r.square_wave_rel_rmse {
            writeln!(
                f,
                "square wave   rel. RMSE {a:.4} (v0 = 0), {b:.4} (v0 = -0.1)"
            )?;
        }
        if let Some(e) = r.random_rel_rmse_median {
            writeln!(
                f,
                "random test   median rel. RMSE {e:.4} over 200 fresh trajectories of the plant"
            )?;
        }
        if let Some(u) = &r.unconstrained {
            let mut parts = Vec::new();
            if let Some(e) = u.holdout_rel_rmse {
                parts.push(format!("held out {e:.4}"));
            }
            if let Some(e) = u.random_rel_rmse_median {
                parts.push(format!("random test {e:.4}"));
            }
            if !parts.is_empty() {
                writeln!(f, "unconstrained {}", parts.join(", "))?;
            }
        }
        Ok(())
    }
}
