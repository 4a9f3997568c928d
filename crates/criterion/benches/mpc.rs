//! One MPC step (lift + update + solve) at the paper's size, the N × Nh grid,
//! and the set-up cost paid when a new model arrives.

use std::hint::black_box;

use auvtwin_controller::{Mpc, MpcSettings, Outcome, QpPath};
use auvtwin_koopman::{GramAccumulator, InputMap, KoopmanModel, Lifting};
use auvtwin_twin::{random_episodes, PlantConfig, Preset, RandomDesign};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};

fn model(rbf: usize) -> KoopmanModel {
    let cfg = PlantConfig::preset(Preset::Paper);
    let mut acc = GramAccumulator::new(Lifting::random(1, rbf, 1.0, 1), InputMap::Identity);
    random_episodes(
        &cfg,
        &RandomDesign {
            trajectories: 200,
            ..RandomDesign::paper(2)
        },
        |e| e.accumulate(&mut acc).unwrap(),
    );
    KoopmanModel::fit(&mut acc, 1e-6, 0.01).unwrap()
}

/// A closed-loop-like sequence of (v, s_prev, r) that keeps bounds active
/// part of the time: step changes of the reference.
fn run(mpc: &mut Mpc, state: &mut (f64, f64, u64)) -> Outcome {
    let (v, s_prev, k) = state;
    let r = if (*k / 100) % 2 == 0 { 1.0 } else { -0.4 };
    let preview = [r; 100];
    let cmd = mpc.step(*v, *s_prev, &preview[..mpc.horizon()]);
    // Crude plant so the state moves: first-order response to s.
    *v += 0.01 * (0.0019 * cmd.s.abs() * cmd.s - 0.04 * v.abs() * *v);
    *s_prev = cmd.s;
    *k += 1;
    black_box(cmd).outcome
}

fn bench_step(c: &mut Criterion) {
    let m = model(4);
    for shortcut in [true, false] {
        let settings = MpcSettings {
            unconstrained_shortcut: shortcut,
            ..MpcSettings::default()
        };
        let mut mpc = Mpc::new(m.clone(), settings).unwrap();
        let mut st = (0.0, 0.0, 0u64);
        let name = if shortcut {
            "mpc_step_n5_nh10"
        } else {
            "mpc_step_n5_nh10_always_clarabel"
        };
        c.bench_function(name, |b| b.iter(|| run(&mut mpc, &mut st)));
    }
}

fn bench_grid(c: &mut Criterion) {
    let mut g = c.benchmark_group("grid_step_always_clarabel");
    g.sample_size(20);
    for rbf in [4usize, 20, 50] {
        let m = model(rbf);
        for nh in [10usize, 50, 100] {
            let settings = MpcSettings {
                horizon: nh,
                unconstrained_shortcut: false,
                ..MpcSettings::default()
            };
            let mut mpc = Mpc::new(m.clone(), settings).unwrap();
            let mut st = (0.0, 0.0, 0u64);
            g.bench_with_input(
                BenchmarkId::new(format!("n{}", rbf + 1), nh),
                &nh,
                |b, _| b.iter(|| run(&mut mpc, &mut st)),
            );
        }
    }
    g.finish();
    let mut g = c.benchmark_group("grid_setup");
    g.sample_size(10);
    for rbf in [4usize, 20, 50] {
        let m = model(rbf);
        for nh in [10usize, 50, 100] {
            let settings = MpcSettings {
                horizon: nh,
                ..MpcSettings::default()
            };
            g.bench_with_input(
                BenchmarkId::new(format!("n{}", rbf + 1), nh),
                &nh,
                |b, _| b.iter(|| black_box(Mpc::new(m.clone(), settings.clone()).unwrap())),
            );
        }
    }
    g.finish();
}

/// The constrained steps of a closed loop at each horizon, replayed: the
/// certified active-set path against clarabel on the same QPs.
fn bench_constrained(c: &mut Criterion) {
    let m = model(4);
    let mut g = c.benchmark_group("constrained_qp");
    g.sample_size(10);
    for nh in [10usize, 50, 100] {
        let settings = MpcSettings {
            horizon: nh,
            ..MpcSettings::default()
        };
        let mut mpc = Mpc::new(m.clone(), settings).unwrap();
        let mut st = (0.0, 0.0, 0u64);
        let mut qps = Vec::new();
        while qps.len() < 50 && st.2 < 100_000 {
            if matches!(run(&mut mpc, &mut st), Outcome::ActiveSet | Outcome::Solved) {
                let (q, b, c0) = mpc.last_qp_vectors();
                qps.push((q.to_vec(), b.to_vec(), c0));
            }
        }
        assert!(!qps.is_empty(), "no constrained step at Nh = {nh}");
        for (name, path) in [
            ("active_set", QpPath::ActiveSet),
            ("clarabel", QpPath::Clarabel),
        ] {
            let mut i = 0;
            g.bench_with_input(BenchmarkId::new(name, nh), &nh, |b, _| {
                b.iter(|| {
                    let (q, bb, c0) = &qps[i % qps.len()];
                    i += 1;
                    mpc.load_qp(q, bb, *c0).unwrap();
                    black_box(mpc.resolve(path))
                })
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench_step, bench_grid, bench_constrained);
criterion_main!(benches);
