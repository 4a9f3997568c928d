//! The identifier's model history on disk: every published model, one file
//! each (`model-{version:010}.json`, the wire's `ModelMsg`), written to a
//! temporary file, synced and renamed so a crash leaves no half-written model.
//! A restarted identifier starts from the newest valid file.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use auvtwin_koopman::KoopmanModel;
use auvtwin_wire::{model_file_bytes, read_model_file, EncodeError};
use tracing::warn;

/// A history that cannot be opened, read or written: the directory or the
/// file, and the I/O cause.
#[derive(Debug, thiserror::Error)]
pub enum HistoryError {
    #[error("creating the model history {}", dir.display())]
    Create {
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("reading the model history {}", dir.display())]
    Read {
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("encoding model version {version}")]
    Encode {
        version: u64,
        #[source]
        source: EncodeError,
    },
    #[error("writing model {version} to {}", path.display())]
    Write {
        version: u64,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// A directory of published models.
#[derive(Debug, Clone)]
pub struct ModelHistory {
    dir: PathBuf,
}

/// What a scan of the directory found.
#[derive(Debug, Default)]
pub struct Scan {
    /// The newest valid model, if any.
    pub newest: Option<KoopmanModel>,
    /// Valid model files.
    pub models: usize,
    /// Files named like models that did not read back (path, what was wrong).
    pub unreadable: Vec<(PathBuf, String)>,
}

impl ModelHistory {
    /// Opens (creating if needed) the history in `dir`.
    pub fn open(dir: impl Into<PathBuf>) -> Result<Self, HistoryError> {
        let dir = dir.into();
        match fs::create_dir_all(&dir) {
            Ok(()) => Ok(ModelHistory { dir }),
            Err(source) => Err(HistoryError::Create { dir, source }),
        }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The file of `version`.
    pub fn path_of(&self, version: u64) -> PathBuf {
        self.dir.join(format!("model-{version:010}.json"))
    }

    /// Reads every model file; the newest valid one is where to start.
    pub fn scan(&self) -> Result<Scan, HistoryError> {
        let mut scan = Scan::default();
        let failed = |source| HistoryError::Read {
            dir: self.dir.clone(),
            source,
        };
        for entry in fs::read_dir(&self.dir).map_err(failed)? {
            let path = entry.map_err(failed)?.path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
            if !(name.starts_with("model-") && name.ends_with(".json")) {
                continue;
            }
            match read_model_file(&path) {
                Ok(m) => {
                    scan.models += 1;
                    if scan.newest.as_ref().is_none_or(|n| m.version > n.version) {
                        scan.newest = Some(m);
                    }
                }
                Err(e) => {
                    warn!(file = %path.display(), error = %e, "model history: unreadable file skipped");
                    scan.unreadable.push((path, e.to_string()));
                }
            }
        }
        Ok(scan)
    }

    /// Writes `model` durably (temporary file, fsync, rename): a process
    /// killed inside the write leaves only the temporary file, which
    /// [`ModelHistory::scan`] does not read.
    pub fn record(&self, model: &KoopmanModel) -> Result<PathBuf, HistoryError> {
        let version = model.version;
        let path = self.path_of(version);
        let tmp = path.with_extension("json.tmp");
        let bytes =
            model_file_bytes(model).map_err(|source| HistoryError::Encode { version, source })?;
        let write = || -> std::io::Result<()> {
            let mut f = fs::File::create(&tmp)?;
            match auvtwin_domain::fault::pause_of(WRITE_PAUSE) {
                Some(pause) => {
                    // Fault injection: half the file on disk, then a pause in
                    // which a test can kill the process inside the write.
                    let half = bytes.len() / 2;
                    f.write_all(&bytes[..half])?;
                    f.sync_all()?;
                    std::thread::sleep(pause);
                    f.write_all(&bytes[half..])?;
                }
                None => f.write_all(&bytes)?,
            }
            f.sync_all()?;
            fs::rename(&tmp, &path)?;
            if let Ok(d) = fs::File::open(&self.dir) {
                let _ = d.sync_all();
            }
            Ok(())
        };
        match write() {
            Ok(()) => Ok(path),
            Err(source) => {
                // A full or failing disk: nothing half written stays behind.
                let _ = fs::remove_file(&tmp);
                Err(HistoryError::Write {
                    version,
                    path,
                    source,
                })
            }
        }
    }
}

/// Fault injection: with this variable set to N, every history write pauses
/// N ms with half of the file written (see [`auvtwin_domain::fault`]).
pub const WRITE_PAUSE: &str = "AUVTWIN_FAULT_HISTORY_WRITE_PAUSE_MS";
