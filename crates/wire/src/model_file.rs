//! Model files: one format written, one reader for every `--model`.
//!
//! A model file is the wire's `ModelMsg` (`{"schema": 1, "model": {…}}`), so
//! what `fit --model-out` writes, the identifier's history files and a model payload
//! copied off the wire are the same bytes. The reader also takes a bare model
//! (the object inside `model`), as older `fit --model-out` files and hand-written
//! models are. Every model read is validated.

use std::path::{Path, PathBuf};

use auvtwin_koopman::KoopmanModel;

use crate::messages::{check_size, decode, encode, DecodeError, EncodeError, ModelMsg, SCHEMA};

/// Why a model file could not be read or written, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum ModelFileError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {source}", path.display())]
    Invalid {
        path: PathBuf,
        #[source]
        source: DecodeError,
    },
    #[error("{}: {source}", path.display())]
    Unwritable {
        path: PathBuf,
        #[source]
        source: EncodeError,
    },
}

/// The bytes of a model file for `model` (validated first).
pub fn model_file_bytes(model: &KoopmanModel) -> Result<Vec<u8>, EncodeError> {
    encode(&ModelMsg {
        schema: SCHEMA,
        vehicle: String::new(),
        model: model.clone(),
        signature: None,
        not_after: None,
    })
}

/// A model from a file's bytes: a `ModelMsg` envelope (schema checked), or a
/// bare model; validated either way.
pub fn parse_model(bytes: &[u8]) -> Result<KoopmanModel, DecodeError> {
    check_size::<ModelMsg>(bytes.len())?;
    let value: serde_json::Value =
        serde_json::from_slice(bytes).map_err(|e| DecodeError::Json(std::sync::Arc::new(e)))?;
    let enveloped = value
        .as_object()
        .is_some_and(|o| o.contains_key("model") && !o.contains_key("a"));
    if enveloped {
        return decode::<ModelMsg>(bytes).map(|m| m.model);
    }
    let model: KoopmanModel = serde_json::from_value(value).map_err(|e| DecodeError::Fields {
        what: "model",
        source: std::sync::Arc::new(e),
    })?;
    model.validate().map_err(|e| DecodeError::Invalid {
        what: "model",
        why: e.to_string(),
    })?;
    Ok(model)
}

/// Reads and validates a model file (see [`parse_model`]).
pub fn read_model_file(path: &Path) -> Result<KoopmanModel, ModelFileError> {
    let bytes = std::fs::read(path).map_err(|source| ModelFileError::Io {
        path: path.to_owned(),
        source,
    })?;
    parse_model(&bytes).map_err(|source| ModelFileError::Invalid {
        path: path.to_owned(),
        source,
    })
}

/// Writes `model` as a model file: into a temporary file of a name no
/// other writer uses, flushed to the disk, then renamed into place and the
/// folder flushed, so that a reader never sees half a file and a crash or
/// a full disk leaves either the old file or the new one (and no
/// temporary file behind an error).
pub fn write_model_file(path: &Path, model: &KoopmanModel) -> Result<(), ModelFileError> {
    let bytes = model_file_bytes(model).map_err(|source| ModelFileError::Unwritable {
        path: path.to_owned(),
        source,
    })?;
    write_atomically(path, &bytes).map_err(|source| ModelFileError::Io {
        path: path.to_owned(),
        source,
    })
}

/// Writes `bytes` to `path` through a uniquely named temporary file in the
/// same folder (fsync, rename, fsync of the folder); on an error the
/// temporary file is removed.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    static SEQ: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = SEQ.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(format!(".{}.{n}.tmp", std::process::id()));
    let tmp = PathBuf::from(tmp);
    let written = (|| {
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}
