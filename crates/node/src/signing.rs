//! End-to-end model signatures. TLS protects one hop; a router, or anyone
//! with put rights on a model key, could alter a payload on the way. The
//! identifier signs each model payload with its Ed25519 key
//! (`--sign-model-key`); a controller given the public key
//! (`--trust-model-key`) takes no model that is unsigned, signed by another
//! key, or signed for another vehicle ([`auvtwin_wire::signed_bytes`]
//! covers the vehicle id and the model's bytes exactly as the payload
//! carries them, version included; a version not newer than the one in use
//! is never taken, so a replayed old model cannot roll it back). The
//! signature is checked first, over the bytes received: a payload that does
//! not verify is never parsed beyond its envelope.

use std::path::Path;

use auvtwin_koopman::KoopmanModel;
use auvtwin_wire::{encode_model, ModelSignature, ModelView, Vehicles};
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
    #[error("the model is signed by key {key}, which is not trusted for vehicle {vehicle} (--trust-model-key VEHICLES=FILE)")]
    NotForVehicle { key: String, vehicle: String },
    #[error("--trust-model-key {arg}: {why}")]
    Spec { arg: String, why: String },
    #[error(
        "the signature does not verify for vehicle {vehicle} (over the model's bytes as received)"
    )]
    Invalid { vehicle: String },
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

/// Signs a model for a vehicle: `signed` is [`auvtwin_wire::signed_bytes`] of the
/// vehicle and the model's bytes as the payload carries them.
pub fn sign(key: &SigningKey, signed: &[u8]) -> ModelSignature {
    ModelSignature {
        alg: "ed25519".into(),
        key: hex(key.verifying_key().as_bytes()),
        sig: hex(&key.sign(signed).to_bytes()),
    }
}

/// The payload of `model` for `vehicle`, not to be taken after `not_after`
/// (Unix seconds) if set, signed with `key` when there is one.
pub fn signed_payload(
    key: Option<&SigningKey>,
    vehicle: &str,
    model: &KoopmanModel,
    not_after: Option<u64>,
) -> Result<Vec<u8>, auvtwin_wire::EncodeError> {
    encode_model(vehicle, model, not_after, |signed| {
        key.map(|k| sign(k, signed))
    })
}

/// Checks the signature of a model payload that arrived on a key of
/// `vehicle` before its model is parsed: one of `trusted`'s, over the
/// vehicle and the model's bytes as received (a set of keys: a key rotated
/// in beside the old one verifies too).
pub fn verify_any(
    trusted: &[TrustedKey],
    vehicle: &str,
    view: &ModelView<'_>,
) -> Result<(), SigningError> {
    let s = view.signature.as_ref().ok_or(SigningError::Unsigned)?;
    let key = unhex(&s.key);
    let short = || s.key.chars().take(16).collect::<String>();
    let mut known = false;
    for t in trusted {
        if key.as_deref() != Some(t.key.as_bytes().as_slice()) {
            continue;
        }
        if t.serves(vehicle) {
            return verify(&t.key, vehicle, view);
        }
        known = true;
    }
    Err(if known {
        SigningError::NotForVehicle {
            key: short(),
            vehicle: vehicle.to_string(),
        }
    } else {
        SigningError::OtherKey(short())
    })
}

/// A key a controller trusts, and the vehicles it may sign for: each
/// identifier its own key for its own vehicles, so a key taken from one
/// identifier host signs for no other host's vehicles.
#[derive(Debug, Clone)]
pub struct TrustedKey {
    /// None: every vehicle.
    pub vehicles: Option<Vehicles>,
    pub key: VerifyingKey,
}

impl TrustedKey {
    /// Whether it may sign for `vehicle`.
    pub fn serves(&self, vehicle: &str) -> bool {
        self.vehicles.as_ref().is_none_or(|s| s.contains(vehicle))
    }

    /// `FILE` (a key for every vehicle) or `VEHICLES=FILE` (VEHICLES as the
    /// services' --vehicles: `auv{1..50}`, `west*`, `auv1,auv2`).
    pub fn parse(arg: &str) -> Result<Self, SigningError> {
        let whole = Path::new(arg);
        let (vehicles, file) = match arg.split_once('=') {
            Some((spec, file)) if !whole.exists() => {
                let set = Vehicles::parse(spec).map_err(|e| SigningError::Spec {
                    arg: arg.to_string(),
                    why: e.to_string(),
                })?;
                (Some(set), Path::new(file))
            }
            _ => (None, whole),
        };
        Ok(TrustedKey {
            vehicles,
            key: load_verifying_key(file)?,
        })
    }
}

/// Checks that a model payload's signature is `trusted`'s, over `vehicle`
/// and the model's bytes as received.
pub fn verify(
    trusted: &VerifyingKey,
    vehicle: &str,
    view: &ModelView<'_>,
) -> Result<(), SigningError> {
    let s = view.signature.as_ref().ok_or(SigningError::Unsigned)?;
    if s.alg != "ed25519" {
        return Err(SigningError::Algorithm(s.alg.clone()));
    }
    if unhex(&s.key).as_deref() != Some(trusted.as_bytes().as_slice()) {
        return Err(SigningError::OtherKey(s.key.chars().take(16).collect()));
    }
    let invalid = || SigningError::Invalid {
        vehicle: vehicle.to_string(),
    };
    let sig: [u8; 64] = unhex(&s.sig)
        .and_then(|b| b.try_into().ok())
        .ok_or_else(invalid)?;
    // Strict: no small-order key, no non-canonical signature (a second
    // valid spelling of the same signature).
    trusted
        .verify_strict(
            &view.signed_bytes(vehicle),
            &ed25519_dalek::Signature::from_bytes(&sig),
        )
        .map_err(|_| invalid())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> KoopmanModel {
        use auvtwin_koopman::{GramAccumulator, InputMap, Lifting};
        let mut acc = GramAccumulator::new(Lifting::random(1, 4, 1.0, 1), InputMap::Identity);
        let v: Vec<f64> = (0..60).map(|k| (k as f64 * 0.1).sin()).collect();
        let u: Vec<f64> = (0..59).map(|k| (k as f64 * 0.3).cos()).collect();
        acc.push_episode(&v, &u).unwrap();
        KoopmanModel::fit(&mut acc, 1e-6, 0.01).unwrap()
    }

    #[test]
    fn a_key_trusted_for_some_vehicles_signs_for_those_only() {
        let west = SigningKey::from_bytes(&[3; 32]);
        let east = SigningKey::from_bytes(&[4; 32]);
        let trusted = [
            TrustedKey {
                vehicles: Some(Vehicles::parse("west{1..3}").unwrap()),
                key: west.verifying_key(),
            },
            TrustedKey {
                vehicles: Some(Vehicles::parse("east*").unwrap()),
                key: east.verifying_key(),
            },
        ];
        let m = model();
        let check = |key: &SigningKey, vehicle: &str| {
            let bytes = signed_payload(Some(key), vehicle, &m, None).unwrap();
            let view = ModelView::read_for(&bytes, vehicle).unwrap();
            verify_any(&trusted, vehicle, &view)
        };
        assert!(check(&west, "west2").is_ok());
        assert!(check(&east, "east9").is_ok());
        // west's key, stolen from its host, signs for no east vehicle.
        assert!(matches!(
            check(&west, "east1"),
            Err(SigningError::NotForVehicle { .. })
        ));
        assert!(matches!(
            check(&east, "west1"),
            Err(SigningError::NotForVehicle { .. })
        ));
        assert!(matches!(
            check(&west, "west4"),
            Err(SigningError::NotForVehicle { .. })
        ));
        let other = SigningKey::from_bytes(&[5; 32]);
        assert!(matches!(
            check(&other, "west1"),
            Err(SigningError::OtherKey(_))
        ));
        // A key for every vehicle.
        let all = [TrustedKey {
            vehicles: None,
            key: west.verifying_key(),
        }];
        let bytes = signed_payload(Some(&west), "east1", &m, None).unwrap();
        let view = ModelView::read_for(&bytes, "east1").unwrap();
        assert!(verify_any(&all, "east1", &view).is_ok());
    }

    #[test]
    fn a_trusted_key_argument_names_a_file_or_vehicles_and_a_file() {
        let dir = std::env::temp_dir().join(format!("auvtwin-trust-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let key = SigningKey::from_bytes(&[3; 32]);
        use ed25519_dalek::pkcs8::{spki::der::pem::LineEnding, EncodePublicKey};
        let pem = key
            .verifying_key()
            .to_public_key_pem(LineEnding::LF)
            .unwrap();
        let file = dir.join("id.pub");
        std::fs::write(&file, pem).unwrap();
        let plain = TrustedKey::parse(file.to_str().unwrap()).unwrap();
        assert!(plain.vehicles.is_none() && plain.serves("any"));
        let scoped = TrustedKey::parse(&format!("a{{1..2}},b7={}", file.display())).unwrap();
        assert!(scoped.serves("a2") && scoped.serves("b7") && !scoped.serves("a3"));
        assert_eq!(scoped.key, key.verifying_key());
        let bad = TrustedKey::parse(&format!("a{{2..1}}={}", file.display())).unwrap_err();
        assert!(bad.to_string().contains("a{2..1}"), "{bad}");
        let missing = TrustedKey::parse("a1=/nonexistent/key.pub").unwrap_err();
        assert!(
            missing.to_string().contains("/nonexistent/key.pub"),
            "{missing}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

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
