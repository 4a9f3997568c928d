//! Model files: one format written, one reader for every `--model`.
//!
//! A model file is the wire's `ModelMsg` (`{"schema": 1, "model": {…}}`), so
//! what `fit --model-out` writes, the identifier's history files and a model payload
//! copied off the wire are the same bytes. The reader also takes a bare model
//! (the object inside `model`), as older `fit --model-out` files and hand-written
//! models are. Every model read is validated.

use std::path::{Path, PathBuf};

use auvtwin_koopman::KoopmanModel;

use crate::messages::{check_size, decode, encode, DecodeError, ModelMsg, SCHEMA};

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
}

/// The bytes of a model file for `model` (validated first).
pub fn model_file_bytes(model: &KoopmanModel) -> Result<Vec<u8>, DecodeError> {
    encode(&ModelMsg {
        schema: SCHEMA,
        vehicle: String::new(),
        model: model.clone(),
        signature: None,
    })
}

/// A model from a file's bytes: a `ModelMsg` envelope (schema checked), or a
/// bare model; validated either way.
pub fn parse_model(bytes: &[u8]) -> Result<KoopmanModel, DecodeError> {
    check_size::<ModelMsg>(bytes.len())?;
    let value: serde_json::Value =
        serde_json::from_slice(bytes).map_err(|e| DecodeError::Json(e.to_string()))?;
    let enveloped = value
        .as_object()
        .is_some_and(|o| o.contains_key("model") && !o.contains_key("a"));
    if enveloped {
        return decode::<ModelMsg>(bytes).map(|m| m.model);
    }
    let model: KoopmanModel = serde_json::from_value(value).map_err(|e| DecodeError::Invalid {
        what: "model",
        why: e.to_string(),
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

/// Writes `model` as a model file (a temporary file renamed into place, so
/// a reader never sees half a file).
pub fn write_model_file(path: &Path, model: &KoopmanModel) -> Result<(), ModelFileError> {
    let bytes = model_file_bytes(model).map_err(|source| ModelFileError::Invalid {
        path: path.to_owned(),
        source,
    })?;
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let io = |source| ModelFileError::Io {
        path: path.to_owned(),
        source,
    };
    std::fs::write(&tmp, &bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}
