//! The model history on disk, and an identifier starting from it.

use auvtwin_identifier::{IdentSettings, Identifier, ModelHistory};

mod common;

use common::{feed as feed_drag, rollout_rel_rmse, DRAG};

/// Feeds `n` states of run `run` from step `k0` (see `common::feed`).
fn feed(id: &mut Identifier, run: &str, k0: u64, n: u64) -> Vec<auvtwin_koopman::KoopmanModel> {
    feed_drag(id, run, k0, n, DRAG)
}

/// Small windows, and every candidate accepted (margin −1), so a short run
/// publishes several models.
fn quick() -> IdentSettings {
    IdentSettings {
        margin: -1.0,
        ..common::quick()
    }
}

fn temp_dir(tag: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("auvtwin-history-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn every_recorded_model_reads_back_and_the_newest_wins() {
    let dir = temp_dir("roundtrip");
    let h = ModelHistory::open(&dir).unwrap();
    assert!(h.scan().unwrap().newest.is_none(), "a new history is empty");
    let mut id = Identifier::new(quick());
    let models = feed(&mut id, "r", 0, 1500);
    assert!(models.len() >= 3, "{} models", models.len());
    for m in &models {
        let p = h.record(m).unwrap();
        assert!(p.exists());
    }
    let scan = h.scan().unwrap();
    assert_eq!(scan.models, models.len());
    assert!(scan.unreadable.is_empty());
    let newest = scan.newest.unwrap();
    assert_eq!(newest, *models.last().unwrap());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn unreadable_files_are_skipped_and_named() {
    let dir = temp_dir("corrupt");
    let h = ModelHistory::open(&dir).unwrap();
    let mut id = Identifier::new(quick());
    let m = feed(&mut id, "r", 0, 600).remove(0);
    h.record(&m).unwrap();
    // A truncated write, garbage, a model with a NaN, and an unrelated file.
    let good = std::fs::read_to_string(h.path_of(m.version)).unwrap();
    std::fs::write(h.path_of(90), &good[..good.len() / 2]).unwrap();
    std::fs::write(h.path_of(91), b"\xff\xfe not json").unwrap();
    std::fs::write(
        h.path_of(92),
        good.replacen("\"version\":1", "\"version\":92", 1)
            .replacen("\"alpha\":", "\"alpha\":NaN,\"x\":", 1),
    )
    .unwrap();
    std::fs::write(dir.join("notes.txt"), "not a model").unwrap();
    let scan = h.scan().unwrap();
    assert_eq!(scan.models, 1);
    assert_eq!(scan.newest.unwrap().version, m.version);
    let named: Vec<String> = scan
        .unreadable
        .iter()
        .map(|(p, _)| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(named.len(), 3, "{named:?}");
    for v in [90, 91, 92] {
        assert!(
            named.iter().any(|n| n.contains(&format!("{v:010}"))),
            "{named:?}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_resumed_identifier_continues_the_versions_and_waits_for_data() {
    let mut first = Identifier::new(quick());
    let models = feed(&mut first, "r", 0, 1200);
    let last = models.last().unwrap().clone();
    let mut second = Identifier::new(quick());
    // An older model offered after the newest does not replace it.
    second.resume_after(last.clone()).unwrap();
    second.resume_after(models[0].clone()).unwrap();
    assert_eq!(second.current().unwrap().version, last.version);
    // No refit from a handful of samples: the first one comes after as
    // much data as a first fit.
    let early = feed(&mut second, "r2", 0, 450);
    assert!(early.is_empty(), "refitted from too little data");
    let later = feed(&mut second, "r2", 450, 600);
    assert!(!later.is_empty());
    assert!(later.iter().all(|m| m.version > last.version));
    // Fitted on correctly paired samples, every model predicts the plant.
    for m in models.iter().chain(&later) {
        let e = rollout_rel_rmse(m, DRAG);
        assert!(
            e <= 0.2,
            "model {}: rollout relative RMSE {e}, held out {:?}, samples {}",
            m.version,
            m.provenance.validation_rel_rmse,
            m.provenance.samples
        );
    }
}
