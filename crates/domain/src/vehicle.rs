//! Per-vehicle seeds: every vehicle of a fleet draws its own numbers from
//! the run's seed and its id.

/// A stable 64-bit hash of a vehicle id (FNV-1a), to derive per-vehicle seeds.
pub fn vehicle_hash(v: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in v.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// `seed` mixed with a vehicle id: each vehicle's draws differ, and the same
/// seed and id give the same draws.
pub fn vehicle_seed(seed: u64, v: &str) -> u64 {
    // splitmix64 of the combination, so nearby seeds and ids spread out.
    let mut z = seed ^ vehicle_hash(v).rotate_left(17);
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}
