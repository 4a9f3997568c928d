//! End-to-end model signatures. TLS protects one hop; a router, or anyone
//! with put rights on a model key, could alter a payload on the way. The
//! identifier signs each model payload with its Ed25519 key
//! (`--sign-model-key`); a controller given the public key
//! (`--trust-model-key`) takes no model that is unsigned, signed by another
//! key, or signed for another vehicle ([`auvtwin_wire::signed_bytes`]
//! covers the vehicle id and the version; a version not newer than the one
//! in use is never taken, so a replayed old model cannot roll it back).

use std::path::Path;

use auvtwin_koopman::KoopmanModel;
use auvtwin_wire::{signed_bytes, ModelSignature};
use ed25519_dalek::pkcs8::{DecodePrivateKey, DecodePublicKey};
use ed25519_dalek::Signer;
pub use ed25519_dalek::{SigningKey, VerifyingKey};

/// A key file that cannot be used, or a model that does not verify.
#[derive(Debug, thiserror::Error)]
pub enum SigningError {
    #[error("reading the key file {file}")]
    Read {
        file: String,
        source: std::io::Error,
    },
    #[error("{file}: not an Ed25519 {what} in PEM (make one with: {how})")]
    Key {
        file: String,
        what: &'static str,
        how: &'static str,
    },
    #[error("the model is not signed")]
    Unsigned,
    #[error("the model is signed with algorithm {0:?}, not ed25519")]
    Algorithm(String),
    #[error("the model is signed by key {0}, not the trusted one")]
    OtherKey(String),
    #[error("the signature does not verify for vehicle {vehicle}, version {version}")]
    Invalid { vehicle: String, version: u64 },
    #[error("the model cannot be encoded to check its signature: {0}")]
    Encode(String),
}

fn read(path: &Path) -> Result<String, SigningError> {
    std::fs::read_to_string(path).map_err(|source| SigningError::Read {
        file: path.display().to_string(),
        source,
    })
}

/// The identifier's private key: PKCS#8 PEM (`openssl genpkey -algorithm ed25519`).
pub fn load_signing_key(path: &Path) -> Result<SigningKey, SigningError> {
    SigningKey::from_pkcs8_pem(&read(path)?).map_err(|_| SigningError::Key {
        file: path.display().to_string(),
        what: "private key",
        how: "openssl genpkey -algorithm ed25519 -out model-signing.key",
    })
}

/// The public key a controller trusts: SPKI PEM (`openssl pkey -pubout`).
pub fn load_verifying_key(path: &Path) -> Result<VerifyingKey, SigningError> {
    VerifyingKey::from_public_key_pem(&read(path)?).map_err(|_| SigningError::Key {
        file: path.display().to_string(),
        what: "public key",
        how: "openssl pkey -in model-signing.key -pubout -out model-signing.pub",
    })
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Lower-case hex only, the one spelling [`hex`] writes (`u8::from_str_radix`
/// alone would take `+f` and upper case).
fn unhex(s: &str) -> Option<Vec<u8>> {
    if !s.len().is_multiple_of(2) || !s.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f')) {
        return None;
    }
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(s.get(i..i + 2)?, 16).ok())
        .collect()
}

/// Signs `model` for `vehicle`.
pub fn sign(
    key: &SigningKey,
    vehicle: &str,
    model: &KoopmanModel,
) -> Result<ModelSignature, SigningError> {
    let bytes = signed_bytes(vehicle, model).map_err(|e| SigningError::Encode(e.to_string()))?;
    Ok(ModelSignature {
        alg: "ed25519".into(),
        key: hex(key.verifying_key().as_bytes()),
        sig: hex(&key.sign(&bytes).to_bytes()),
    })
}

/// Checks that `signature` is one of `trusted`'s, over `model` for `vehicle`
/// (a set of keys: a key rotated in beside the old one verifies too).
pub fn verify_any(
    trusted: &[VerifyingKey],
    vehicle: &str,
    model: &KoopmanModel,
    signature: Option<&ModelSignature>,
) -> Result<(), SigningError> {
    let s = signature.ok_or(SigningError::Unsigned)?;
    let key = unhex(&s.key);
    match trusted
        .iter()
        .find(|k| key.as_deref() == Some(k.as_bytes().as_slice()))
    {
        Some(k) => verify(k, vehicle, model, Some(s)),
        None => Err(SigningError::OtherKey(s.key.chars().take(16).collect())),
    }
}

/// Checks that `signature` is `trusted`'s, over `model` for `vehicle`.
pub fn verify(
    trusted: &VerifyingKey,
    vehicle: &str,
    model: &KoopmanModel,
    signature: Option<&ModelSignature>,
) -> Result<(), SigningError> {
    let s = signature.ok_or(SigningError::Unsigned)?;
    if s.alg != "ed25519" {
        return Err(SigningError::Algorithm(s.alg.clone()));
    }
    if unhex(&s.key).as_deref() != Some(trusted.as_bytes().as_slice()) {
        return Err(SigningError::OtherKey(s.key.chars().take(16).collect()));
    }
    let invalid = || SigningError::Invalid {
        vehicle: vehicle.to_string(),
        version: model.version,
    };
    let sig: [u8; 64] = unhex(&s.sig)
        .and_then(|b| b.try_into().ok())
        .ok_or_else(invalid)?;
    let bytes = signed_bytes(vehicle, model).map_err(|e| SigningError::Encode(e.to_string()))?;
    // Strict: no small-order key, no non-canonical signature (a second
    // valid spelling of the same signature).
    trusted
        .verify_strict(&bytes, &ed25519_dalek::Signature::from_bytes(&sig))
        .map_err(|_| invalid())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_byte_string_has_one_hex_spelling() {
        assert_eq!(unhex("00ff7a"), Some(vec![0, 255, 0x7a]));
        assert_eq!(unhex(&hex(&[1, 2, 254])), Some(vec![1, 2, 254]));
        // `u8::from_str_radix` alone takes each of these.
        for other in ["+f", "+f00", "FF", "0A", "-1", " f"] {
            assert_eq!(unhex(other), None, "{other}");
        }
        assert_eq!(unhex("abc"), None);
    }
}
