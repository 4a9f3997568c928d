//! A mutation fuzzer over the committed corpus (`fuzz/corpus/{target}/`):
//! every wire decoder, the model's validation and prediction, and the CSV
//! reader of user logs. Each input is a corpus entry mutated a few times
//! (bit flips, byte edits, splices, truncation, numbers swapped for NaN,
//! overflow, negative and huge values, types swapped). Each run takes its
//! seed from the clock and prints it; `AUVTWIN_FUZZ_SEED=N` runs that seed
//! again (the same seed gives the same inputs). A failing input — a panic,
//! or a check that takes longer than the per-input limit (a hang fails
//! instead of stalling CI) — is written to `target/fuzz-failures/` and
//! named, with the seed, in the panic.
//!
//! `AUVTWIN_FUZZ_ITERS` sets the inputs per target (default 50 000, the short
//! CI run); `AUVTWIN_FUZZ_INPUT_MS` the per-input limit (default 2 000 ms).

use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};

use auvtwin_wire::{decode, encode, Message, ModelMsg, ReferenceMsg, RpmMsg, StateMsg, StatusMsg};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn corpus_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/corpus")
}

fn corpus(target: &str) -> Vec<Vec<u8>> {
    let dir = corpus_dir().join(target);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("corpus {}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    let entries: Vec<Vec<u8>> = files.iter().map(|p| std::fs::read(p).unwrap()).collect();
    assert!(!entries.is_empty(), "empty corpus {}", dir.display());
    entries
}

const SWAPS: &[&str] = &[
    "NaN",
    "-inf",
    "1e999",
    "-1e999",
    "-0",
    "0",
    "1e308",
    "-1",
    "18446744073709551616",
    "4294967296",
    "1000000",
    "null",
    "true",
    "\"x\"",
    "[]",
    "{}",
    "[1e308,1e308]",
];

fn is_num(b: u8) -> bool {
    b.is_ascii_digit() || matches!(b, b'.' | b'e' | b'E' | b'+' | b'-')
}

/// One mutation of `x` (others: the rest of the corpus, for splices).
fn mutate(rng: &mut ChaCha8Rng, x: &mut Vec<u8>, others: &[Vec<u8>]) {
    if x.is_empty() {
        x.push(rng.gen());
        return;
    }
    let len = x.len();
    match rng.gen_range(0..9) {
        0 => {
            let i = rng.gen_range(0..len);
            x[i] ^= 1 << rng.gen_range(0..8);
        }
        1 => {
            let i = rng.gen_range(0..len);
            x[i] = rng.gen();
        }
        2 => {
            let i = rng.gen_range(0..=len);
            let b = *b"{}[],:\"0-e.".get(rng.gen_range(0..11)).unwrap();
            x.insert(i, b);
        }
        3 => {
            let a = rng.gen_range(0..len);
            let b = (a + rng.gen_range(1..=16)).min(len);
            x.drain(a..b);
        }
        4 => {
            let a = rng.gen_range(0..len);
            let b = (a + rng.gen_range(1..=64)).min(len);
            let chunk = x[a..b].to_vec();
            let at = rng.gen_range(0..=x.len());
            x.splice(at..at, chunk);
        }
        5 => x.truncate(rng.gen_range(0..len)),
        6 => {
            // Splice: a head of this entry, a tail of another.
            let o = &others[rng.gen_range(0..others.len())];
            let a = rng.gen_range(0..=len);
            let b = rng.gen_range(0..=o.len());
            x.truncate(a);
            x.extend_from_slice(&o[b..]);
        }
        _ => {
            // A number token swapped for something else.
            let starts: Vec<usize> = (0..len)
                .filter(|&i| {
                    (x[i].is_ascii_digit() || x[i] == b'-') && (i == 0 || !is_num(x[i - 1]))
                })
                .collect();
            if starts.is_empty() {
                return;
            }
            let a = starts[rng.gen_range(0..starts.len())];
            let mut b = a + 1;
            while b < len && is_num(x[b]) {
                b += 1;
            }
            let with = SWAPS[rng.gen_range(0..SWAPS.len())];
            x.splice(a..b, with.bytes());
        }
    }
}

/// Decodes as `T`: either a typed error with a message, or a message that
/// passes its own checks and survives a round trip.
fn wire<T: Message + PartialEq + std::fmt::Debug>(bytes: &[u8]) -> bool {
    match decode::<T>(bytes) {
        Ok(m) => {
            assert!(m.check().is_ok(), "decoded but fails its checks: {m:?}");
            let again: T =
                decode(&encode(&m).expect("a decoded message re-encodes")).expect("and decodes");
            assert_eq!(again, m, "round trip changed the message");
            true
        }
        Err(e) => {
            assert!(!e.to_string().is_empty());
            false
        }
    }
}

/// A model that decodes is valid, and predicting with it does not panic.
fn model(bytes: &[u8]) -> bool {
    if !wire::<ModelMsg>(bytes) {
        return false;
    }
    let m = decode::<ModelMsg>(bytes).unwrap().model;
    assert!(m.validate().is_ok());
    let x0 = vec![0.3; m.state_dim()];
    let y = auvtwin_koopman::predict(&m, &x0, &[10.0, -20.0, 0.0, 50.0]);
    assert_eq!(y.len(), 4 * m.state_dim());
    true
}

/// The CSV reader of user logs: an error names the source, or episodes.
fn csv(bytes: &[u8]) -> bool {
    match auvtwin_koopman::read_csv(bytes, "fuzz.csv") {
        Ok(eps) => {
            for ep in &eps {
                let _ = ep.samples();
            }
            true
        }
        Err(e) => {
            assert!(
                e.to_string().contains("fuzz.csv"),
                "error without the source: {e}"
            );
            false
        }
    }
}

fn iters() -> usize {
    std::env::var("AUVTWIN_FUZZ_ITERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(50_000)
}

fn input_limit() -> std::time::Duration {
    let ms = std::env::var("AUVTWIN_FUZZ_INPUT_MS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2_000u64);
    std::time::Duration::from_millis(ms)
}

/// `AUVTWIN_FUZZ_SEED`, else one from the clock.
fn seed() -> u64 {
    std::env::var("AUVTWIN_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(1, |d| d.as_nanos() as u64)
        })
}

fn save_failure(target: &str, seed: u64, i: usize, x: &[u8]) -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../target/fuzz-failures");
    let _ = std::fs::create_dir_all(&dir);
    let path = dir.join(format!("{target}-{seed}-{i}"));
    let _ = std::fs::write(&path, x);
    path
}

fn fuzz(target: &str, check: fn(&[u8]) -> bool) {
    fuzz_with(target, check, input_limit(), iters());
}

fn fuzz_with(target: &str, check: fn(&[u8]) -> bool, limit: std::time::Duration, n: usize) {
    let entries = corpus(target);
    // Every corpus entry itself must be handled (most decode).
    let valid = entries.iter().filter(|e| check(e)).count();
    assert!(valid > 0, "no corpus entry of {target} decodes");
    let seed = seed();
    eprintln!("fuzz {target}: seed {seed} (AUVTWIN_FUZZ_SEED={seed} runs it again)");
    let tag = target
        .bytes()
        .fold(0u64, |h, b| h.wrapping_mul(31) ^ b as u64);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ tag);
    // The checks run on a worker thread, so that one that hangs is seen.
    let (to_worker, inputs) = std::sync::mpsc::channel::<Vec<u8>>();
    let (to_main, results) = std::sync::mpsc::channel::<Option<bool>>();
    std::thread::spawn(move || {
        for x in inputs {
            let r = std::panic::catch_unwind(AssertUnwindSafe(|| check(&x))).ok();
            if to_main.send(r).is_err() {
                break;
            }
        }
    });
    let mut accepted = 0usize;
    for i in 0..n {
        let mut x = entries[rng.gen_range(0..entries.len())].clone();
        for _ in 0..rng.gen_range(1..=4) {
            mutate(&mut rng, &mut x, &entries);
        }
        to_worker
            .send(x.clone())
            .expect("the fuzz worker is running");
        match results.recv_timeout(limit) {
            Ok(Some(ok)) => accepted += ok as usize,
            Ok(None) => {
                let path = save_failure(target, seed, i, &x);
                panic!(
                    "{target}: input {i} (seed {seed}) panicked; saved to {}",
                    path.display()
                );
            }
            Err(_) => {
                let path = save_failure(target, seed, i, &x);
                panic!(
                    "{target}: input {i} (seed {seed}) took longer than {} ms; saved to {}",
                    limit.as_millis(),
                    path.display()
                );
            }
        }
    }
    eprintln!(
        "fuzz {target}: {n} inputs, {accepted} decoded, {} rejected",
        n - accepted
    );
}

/// A check that returns at once for its first 200 calls (the corpus), then
/// hangs.
fn hangs_after_the_corpus(_: &[u8]) -> bool {
    static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    if CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed) >= 200 {
        std::thread::sleep(std::time::Duration::from_secs(3600));
    }
    true
}

#[test]
#[should_panic(expected = "took longer than 50 ms")]
fn a_check_that_hangs_fails_within_the_limit() {
    fuzz_with(
        "state",
        hangs_after_the_corpus,
        std::time::Duration::from_millis(50),
        1_000,
    );
}

#[test]
fn fuzz_state() {
    fuzz("state", wire::<StateMsg>);
}

#[test]
fn fuzz_rpm() {
    fuzz("rpm", wire::<RpmMsg>);
}

#[test]
fn fuzz_reference() {
    fuzz("reference", wire::<ReferenceMsg>);
}

#[test]
fn fuzz_status() {
    fuzz("status", wire::<StatusMsg>);
}

#[test]
fn fuzz_model() {
    fuzz("model", model);
}

#[test]
fn fuzz_csv() {
    fuzz("csv", csv);
}
