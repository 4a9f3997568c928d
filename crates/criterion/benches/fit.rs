//! Fit benchmarks: the paper's fit (10⁵ samples, N = 5, lifting included) and
//! N = 101 over 10⁶ streamed samples.

use std::hint::black_box;

use auvtwin_koopman::{Episode, GramAccumulator, InputMap, KoopmanModel, Lifting};
use auvtwin_twin::{random_episodes, PlantConfig, Preset, RandomDesign};
use criterion::{criterion_group, criterion_main, Criterion};

fn paper_data() -> Vec<Episode> {
    let cfg = PlantConfig::preset(Preset::Paper);
    let mut eps = Vec::new();
    random_episodes(&cfg, &RandomDesign::paper(2), |e| eps.push(e));
    eps
}

fn fit(eps: &[Episode], lifting: &Lifting) -> KoopmanModel {
    let mut acc = GramAccumulator::new(lifting.clone(), InputMap::Identity);
    for e in eps {
        e.accumulate(&mut acc).unwrap();
    }
    KoopmanModel::fit(&mut acc, 1e-6, 0.01).unwrap()
}

fn bench_paper(c: &mut Criterion) {
    let eps = paper_data();
    let lifting = Lifting::random(1, 4, 1.0, 1);
    c.bench_function("fit_paper_1e5_samples_n5", |b| {
        b.iter(|| black_box(fit(black_box(&eps), &lifting)))
    });
}

fn bench_large(c: &mut Criterion) {
    // 10⁶ samples streamed in episodes of 1000 steps: the data is generated
    // once (10 trajectories are reused 100 times each, so the fit sees 10⁶
    // samples while the data held stays small) and the accumulator's memory
    // is O(N²) whatever the count.
    let cfg = PlantConfig::preset(Preset::Paper);
    let mut eps = Vec::new();
    random_episodes(
        &cfg,
        &RandomDesign {
            trajectories: 10,
            steps: 1000,
            s_amp: 50.0,
            v0_amp: 0.5,
            seed: 3,
        },
        |e| eps.push(e),
    );
    let lifting = Lifting::random(1, 100, 1.0, 1);
    let mut g = c.benchmark_group("large");
    g.sample_size(10);
    g.bench_function("fit_1e6_streamed_samples_n101", |b| {
        b.iter(|| {
            let mut acc = GramAccumulator::new(lifting.clone(), InputMap::Identity);
            for _ in 0..100 {
                for e in &eps {
                    e.accumulate(&mut acc).unwrap();
                }
            }
            assert_eq!(acc.samples(), 1_000_000);
            black_box(KoopmanModel::fit(&mut acc, 1e-6, 0.01).unwrap())
        })
    });
    g.finish();
    if let Some(kb) = peak_rss_kb() {
        eprintln!(
            "peak RSS of the bench process: {:.1} MiB",
            kb as f64 / 1024.0
        );
    }
}

fn peak_rss_kb() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

criterion_group!(benches, bench_paper, bench_large);
criterion_main!(benches);
