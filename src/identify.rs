//! The identification experiment of `auvtwin fit` (the paper's section 5.1).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use auvtwin_bag::{median_period, read_series, resample, TimeSource, TopicField};
use auvtwin_koopman::{
    check_usable, predict, read_csv_log, rel_rmse, write_csv, Episode, GramAccumulator, InputMap,
    KoopmanModel, Lifting,
};
use auvtwin_twin::{random_episodes, simulate, PlantConfig, RandomDesign};
use serde::Serialize;

/// Default Tikhonov weight. The regularised normal equations are
/// `(G + αI)`, with `G` summed (not averaged) over samples, so α = 1e-6 only
/// guards against rank deficiency; the paper's data is well conditioned.
pub const DEFAULT_ALPHA: f64 = 1e-6;

/// What to fit and how.
#[derive(Debug, Clone)]
pub struct FitOptions {
    pub plant: PlantConfig,
    pub input_map: InputMap,
    pub rbf: usize,
    pub sigma: f64,
    pub alpha: f64,
    pub seed: u64,
    pub trajectories: usize,
    pub steps: usize,
    /// Amplitude of the random s in the identification data (None: preset default).
    pub s_amp: Option<f64>,
    pub csv: Option<PathBuf>,
    /// A ROS 2 bag (`.mcap` or a rosbag2 folder) and the two fields to fit.
    pub mcap: Option<McapSource>,
    /// With `csv` or `mcap`: the fraction of episodes, the last ones, held out to
    /// validate the model on the user's own data (0: none).
    pub holdout: f64,
    pub progress: bool,
}

impl FitOptions {
    /// The paper's experiment on `plant`.
    pub fn paper(plant: PlantConfig) -> Self {
        FitOptions {
            plant,
            input_map: InputMap::Identity,
            rbf: 4,
            sigma: 1.0,
            alpha: DEFAULT_ALPHA,
            seed: 1,
            trajectories: 1000,
            steps: 100,
            s_amp: None,
            csv: None,
            mcap: None,
            holdout: DEFAULT_HOLDOUT,
            progress: false,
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

/// Where `fit --mcap` takes its data.
#[derive(Debug, Clone)]
pub struct McapSource {
    pub path: PathBuf,
    /// The vehicle's surge speed (m/s).
    pub speed: TopicField,
    /// The propeller command (times `input_scale`, in the model's s).
    pub input: TopicField,
    /// The grid step; None: the median period of the speed topic.
    pub dt: Option<f64>,
    pub input_scale: f64,
    pub time: TimeSource,
}

/// The figures `fit` prints.
#[derive(Debug, Clone, Serialize)]
pub struct FitReport {
    pub source: String,
    pub samples: u64,
    pub episodes: usize,
    pub lifted_dim: usize,
    pub input_map: String,
    pub alpha: f64,
    pub seed: u64,
    pub fit_ms: f64,
    /// Square wave (period 10 steps, amplitude 0.8 · s_amp, 100 steps) from v0 = 0, then v0 = −0.1.
    pub square_wave_rel_rmse: [f64; 2],
    /// Median multi-step relative RMSE over 200 fresh random trajectories.
    pub random_rel_rmse_median: f64,
    pub spectral_radius: f64,
    /// With `--csv`: episodes held out (the last ones), and the median
    /// relative RMSE of the model's multi-step prediction over windows of
    /// 1 s (or the episode's length) of them; None without held-out data.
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

/// Generates (or reads) the data, fits, and evaluates.
pub fn fit(opts: &FitOptions) -> Result<Fitted> {
    if opts.rbf + 1 > auvtwin_koopman::MAX_LIFTED_DIM {
        bail!(
            "--rbf {} exceeds the largest lifted dimension ({})",
            opts.rbf,
            auvtwin_koopman::MAX_LIFTED_DIM
        );
    }
    if !(opts.sigma.is_finite() && opts.sigma > 0.0) {
        bail!("--sigma must be finite and > 0, got {}", opts.sigma);
    }
    if !(opts.alpha.is_finite() && opts.alpha >= 0.0) {
        bail!("--alpha must be finite and >= 0, got {}", opts.alpha);
    }
    let lifting = Lifting::random(1, opts.rbf, opts.sigma, opts.seed);
    if !(opts.holdout.is_finite() && (0.0..1.0).contains(&opts.holdout)) {
        bail!("--holdout must be in [0, 1), got {}", opts.holdout);
    }
    let (mut gaps, mut held, mut topics) = (0, Vec::new(), Vec::new());
    let mut partial_last_line = None;
    let (episodes, source, dt) = match (&opts.csv, &opts.mcap) {
        (Some(_), Some(_)) => bail!("--csv and --mcap are two sources of data: give one"),
        (Some(path), None) => {
            let name = path.display().to_string();
            let file = std::fs::File::open(path).with_context(|| format!("opening {name}"))?;
            let log = read_csv_log(std::io::BufReader::new(file), &name)?;
            partial_last_line = log.partial_last_line;
            let eps = log.episodes;
            let dt = median_dt(&eps).with_context(|| format!("{name}: no time steps"))?;
            let (eps, h) = hold_out(eps, opts.holdout, false);
            held = h;
            let (eps, g) = split_at_gaps(eps, dt);
            gaps = g;
            check_usable(&eps, lifting.dim(), &name)?;
            (eps, name, dt)
        }
        (None, Some(bag)) => {
            let name = bag.path.display().to_string();
            let series = read_series(&bag.path, &[bag.speed.clone(), bag.input.clone()], bag.time)?;
            let dt = match bag.dt {
                Some(dt) if dt.is_finite() && dt > 0.0 => dt,
                Some(dt) => bail!("--dt must be finite and > 0, got {dt}"),
                None => median_period(&series[0].t).with_context(|| {
                    format!(
                        "{name}: topic {} has {} samples: too few to find its period (give --dt)",
                        bag.speed.topic,
                        series[0].t.len()
                    )
                })?,
            };
            if !(bag.input_scale.is_finite() && bag.input_scale != 0.0) {
                bail!(
                    "--input-scale must be finite and non-zero, got {}",
                    bag.input_scale
                );
            }
            let r = resample(&series[0], &series[1], dt, bag.input_scale, &name);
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
            if opts.trajectories == 0 || opts.steps == 0 {
                bail!(
                    "--trajectories ({}) and --steps ({}) must be >= 1",
                    opts.trajectories,
                    opts.steps
                );
            }
            let pb = crate::progress::bar(opts.trajectories as u64, opts.progress, "generate");
            let mut eps = Vec::with_capacity(opts.trajectories);
            random_episodes(
                &opts.plant,
                &opts.design(opts.trajectories, opts.seed + 1),
                |e| {
                    eps.push(e);
                    pb.inc(1);
                },
            );
            pb.finish_and_clear();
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

    let pb = crate::progress::bar(episodes.len() as u64, opts.progress, "fit");
    let t0 = Instant::now();
    let mut acc = GramAccumulator::new(lifting, opts.input_map);
    for e in &episodes {
        e.accumulate(&mut acc)?;
        pb.inc(1);
    }
    let mut model = KoopmanModel::fit(&mut acc, opts.alpha, dt)?;
    let fit_ms = t0.elapsed().as_secs_f64() * 1e3;
    pb.finish_and_clear();
    model.version = 1;
    model.provenance.source = source.clone();
    model.provenance.fit_ms = fit_ms;
    model.validate().context("the fitted model is not valid")?;

    let (held, held_gaps) = split_at_gaps(held, dt);
    gaps += held_gaps;
    let holdout_rel_rmse = holdout_rmse(&model, &held);
    let square = square_wave_rmse(&model, opts);
    let random = random_rmse_median(&model, opts);
    model.provenance.validation_rel_rmse = Some(random);
    let report = FitReport {
        source,
        samples: acc.samples(),
        episodes: episodes.len(),
        lifted_dim: model.lifted_dim(),
        input_map: model.input_map.name().to_string(),
        alpha: opts.alpha,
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
        topics,
    };
    Ok(Fitted {
        model,
        episodes,
        report,
    })
}

/// Holds the last `fraction` of the episodes out for validation (at least
/// one when the fraction is > 0 and there are two or more). With
/// `split_one`, a single episode (one long recording) is cut instead: its
/// last `fraction` of samples validates.
fn hold_out(mut eps: Vec<Episode>, fraction: f64, split_one: bool) -> (Vec<Episode>, Vec<Episode>) {
    if fraction <= 0.0 {
        return (eps, Vec::new());
    }
    if eps.len() >= 2 {
        let n = ((eps.len() as f64 * fraction).floor() as usize).max(1);
        let held = eps.split_off(eps.len() - n);
        return (eps, held);
    }
    match eps.pop() {
        Some(e) if split_one && e.t.len() >= 4 => {
            let cut =
                ((e.t.len() as f64 * (1.0 - fraction)).round() as usize).clamp(2, e.t.len() - 2);
            let piece = |r: std::ops::Range<usize>, id: String| Episode {
                id,
                t: e.t[r.clone()].to_vec(),
                v: e.v[r.clone()].to_vec(),
                s: e.s[r].to_vec(),
            };
            let tail = piece(cut..e.t.len(), format!("{}@{}", e.id, e.t[cut]));
            let head = piece(0..cut, e.id.clone());
            (vec![head], vec![tail])
        }
        Some(e) => (vec![e], Vec::new()),
        None => (Vec::new(), Vec::new()),
    }
}

/// Splits each episode where consecutive samples are more than 1.5 dt
/// apart (a logger that dropped samples, a pause): no sample pairs across
/// such a gap. Returns the pieces and the number of gaps.
pub fn split_at_gaps(eps: Vec<Episode>, dt: f64) -> (Vec<Episode>, usize) {
    let mut out = Vec::with_capacity(eps.len());
    let mut gaps = 0;
    for e in eps {
        let mut start = 0;
        for i in 1..=e.t.len() {
            let cut = i == e.t.len() || e.t[i] - e.t[i - 1] > 1.5 * dt;
            if cut {
                if i < e.t.len() {
                    gaps += 1;
                }
                let piece = Episode {
                    id: if start == 0 && i == e.t.len() {
                        e.id.clone()
                    } else {
                        format!("{}@{}", e.id, e.t[start])
                    },
                    t: e.t[start..i].to_vec(),
                    v: e.v[start..i].to_vec(),
                    s: e.s[start..i].to_vec(),
                };
                out.push(piece);
                start = i;
            }
        }
    }
    (out, gaps)
}

/// Median relative RMSE of the multi-step prediction over windows of 1 s
/// (or an episode's whole length) of the held-out episodes: from each
/// window's first speed, under the recorded propeller speeds.
pub fn holdout_rmse(model: &KoopmanModel, held: &[Episode]) -> Option<f64> {
    let h = ((1.0 / model.dt).round() as usize).max(1);
    let mut errs = Vec::new();
    for e in held {
        let n = e.samples();
        let mut i = 0;
        while i < n {
            let len = h.min(n - i);
            let pred = predict(model, &[e.v[i]], &e.s[i..i + len]);
            errs.push(rel_rmse(&e.v[i + 1..=i + len], &pred));
            i += len;
        }
    }
    if errs.is_empty() {
        return None;
    }
    errs.sort_by(f64::total_cmp);
    Some(errs[errs.len() / 2])
}

fn median_dt(eps: &[Episode]) -> Option<f64> {
    let mut d: Vec<f64> = eps
        .iter()
        .flat_map(|e| e.t.windows(2).map(|w| w[1] - w[0]))
        .collect();
    if d.is_empty() {
        return None;
    }
    d.sort_by(f64::total_cmp);
    Some(d[d.len() / 2])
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
    let f = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    write_csv(episodes, std::io::BufWriter::new(f))
        .with_context(|| format!("writing {}", path.display()))
}

impl std::fmt::Display for FitReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let r = self;
        writeln!(f, "data          {}", r.source)?;
        writeln!(f, "samples       {} in {} episodes", r.samples, r.episodes)?;
        writeln!(
            f,
            "model         N = {} (state + {} RBFs), input map {}, alpha {:e}",
            r.lifted_dim,
            r.lifted_dim - 1,
            r.input_map,
            r.alpha
        )?;
        writeln!(
            f,
            "fit           {:.2} ms (lifting + Gram accumulation + solve)",
            r.fit_ms
        )?;
        writeln!(f, "spectral rad. {:.6}", r.spectral_radius)?;
        if let Some(e) = r.holdout_rel_rmse {
            writeln!(
                f,
                "held out      rel. RMSE {e:.4} (median over 1 s windows of the last {} episodes)",
                r.holdout_episodes
            )?;
        }
        if !r.topics.is_empty() {
            writeln!(
                f,
                "topics        {} (speed), {} (input), grid {:.6} s",
                r.topics[0], r.topics[1], r.dt
            )?;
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
        writeln!(
            f,
            "square wave   rel. RMSE {:.4} (v0 = 0), {:.4} (v0 = -0.1)",
            r.square_wave_rel_rmse[0], r.square_wave_rel_rmse[1]
        )?;
        writeln!(
            f,
            "random test   median rel. RMSE {:.4} over 200 fresh trajectories",
            r.random_rel_rmse_median
        )
    }
}
