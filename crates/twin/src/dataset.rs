//! Identification data sets generated on the plant, as the paper does.

use auvtwin_koopman::Episode;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::PlantConfig;
use crate::plant::Plant;

/// How random identification trajectories are drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RandomDesign {
    /// Number of trajectories.
    pub trajectories: usize,
    /// Steps per trajectory.
    pub steps: usize,
    /// `s` uniform in `[-s_amp, s_amp]`, drawn afresh at every step.
    pub s_amp: f64,
    /// `v0` uniform in `[-v0_amp, v0_amp]`.
    pub v0_amp: f64,
    /// Seed of the draws (the plant's own noise uses the config's seed).
    pub seed: u64,
}

impl RandomDesign {
    /// The paper's experiment: 1000 × 100 steps, s ∈ [−50, 50], v0 ∈ [−0.5, 0.5].
    pub fn paper(seed: u64) -> Self {
        RandomDesign {
            trajectories: 1000,
            steps: 100,
            s_amp: 50.0,
            v0_amp: 0.5,
            seed,
        }
    }
}

/// Simulates one trajectory under the given inputs from `v0`.
pub fn simulate(cfg: &PlantConfig, v0: f64, inputs: &[f64], id: &str) -> Episode {
    let mut c = cfg.clone();
    c.v0 = v0;
    let mut plant = Plant::new(c);
    let mut ep = Episode {
        id: id.to_string(),
        t: Vec::with_capacity(inputs.len() + 1),
        v: Vec::with_capacity(inputs.len() + 1),
        s: Vec::with_capacity(inputs.len() + 1),
    };
    ep.t.push(plant.t());
    ep.v.push(plant.v_measured());
    for &s in inputs {
        ep.s.push(s);
        let r = plant.step(s);
        ep.t.push(r.t);
        ep.v.push(r.v);
    }
    // The last row has no input after it; repeat the last one for the CSV.
    ep.s.push(inputs.last().copied().unwrap_or(0.0));
    ep
}

/// Random trajectories; `each` receives them one by one so that callers can
/// stream them into a fit without holding the set.
pub fn random_episodes(cfg: &PlantConfig, design: &RandomDesign, mut each: impl FnMut(Episode)) {
    let mut rng = ChaCha8Rng::seed_from_u64(design.seed);
    let mut inputs = vec![0.0; design.steps];
    let mut c = cfg.clone();
    for i in 0..design.trajectories {
        let v0 = rng.gen_range(-design.v0_amp..=design.v0_amp);
        for s in inputs.iter_mut() {
            *s = rng.gen_range(-design.s_amp..=design.s_amp);
        }
        // Each trajectory draws its own measurement noise and disturbance.
        c.seed = trajectory_seed(cfg.seed, i as u64);
        each(simulate(&c, v0, &inputs, &i.to_string()));
    }
}

/// The plant seed of trajectory `i` (splitmix64 of the config's seed and
/// `i`): distinct per trajectory, the same for the same seed.
pub fn trajectory_seed(seed: u64, i: u64) -> u64 {
    let mut z = seed ^ (i.wrapping_add(1)).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}
