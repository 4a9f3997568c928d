//! Every decoder against bad input: typed errors, never a panic.

use auvtwin_wire::{
    decode, decode_for, encode, error_chain, CommandMode, DecodeError, ModelMsg, ReferenceMsg,
    RpmMsg, StateMsg, StatusMsg, MAX_PAYLOAD, MAX_SMALL_PAYLOAD, SCHEMA,
};

fn state() -> StateMsg {
    StateMsg {
        schema: SCHEMA,
        vehicle: "auv1".into(),
        run_id: "r1".into(),
        k: 7,
        t: 0.07,
        dt: 0.01,
        v: 0.3,
        s: 2.0,
        events: vec![],
        failsafe: false,
        limits: None,
    }
}

fn rpm() -> RpmMsg {
    RpmMsg {
        schema: SCHEMA,
        vehicle: "auv1".into(),
        run_id: "r1".into(),
        k: 7,
        s: 2.5,
        ds: 0.5,
        solve_us: 1.0,
        model_version: 3,
        mode: CommandMode::Mpc,
        r: Some(0.5),
        predicted: vec![0.3, 0.31],
        source: "ctl-a".into(),
    }
}

#[test]
fn round_trips() {
    assert_eq!(
        decode::<StateMsg>(&encode(&state()).unwrap()).unwrap(),
        state()
    );
    assert_eq!(decode::<RpmMsg>(&encode(&rpm()).unwrap()).unwrap(), rpm());
    let r = ReferenceMsg {
        schema: SCHEMA,
        points: vec![(0.0, 0.5), (2.0, 1.0)],
        period: Some(4.0),
    };
    assert_eq!(decode::<ReferenceMsg>(&encode(&r).unwrap()).unwrap(), r);
}

/// A sample delivered on another vehicle's key (a misrouted or forged one)
/// is refused by the key's vehicle, naming both; one without a vehicle is
/// refused as invalid; a model file's model (no vehicle) is for any key.
#[test]
fn a_payload_for_another_vehicle_is_refused_on_this_vehicles_key() {
    let bytes = encode(&rpm()).unwrap();
    assert_eq!(decode_for::<RpmMsg>(&bytes, "auv1").unwrap(), rpm());
    let e = decode_for::<RpmMsg>(&bytes, "auv2").unwrap_err();
    assert!(matches!(e, DecodeError::WrongVehicle { .. }), "{e:?}");
    assert_eq!(
        e.to_string(),
        "rpm payload for vehicle `auv1` on the key of vehicle `auv2`"
    );
    let e = decode_for::<StateMsg>(&encode(&state()).unwrap(), "auv7").unwrap_err();
    assert!(e.to_string().contains("`auv7`"), "{e}");
    // A status on a command key (what a stale key mapping delivers) and a
    // command with no vehicle or a malformed one.
    let status =
        br#"{"schema":1,"service":"controller","state":"running","uptime_s":8.0,"counters":{}}"#;
    let e = error_chain(&decode_for::<RpmMsg>(status, "auv1").unwrap_err());
    assert!(e.contains("vehicle"), "{e}");
    let mut no_vehicle = rpm();
    no_vehicle.vehicle = String::new();
    assert!(encode(&no_vehicle).is_err());
    let e = decode_for::<RpmMsg>(&raw(&no_vehicle), "auv1").unwrap_err();
    assert!(e.to_string().contains("vehicle"), "{e}");
    let mut bad = rpm();
    bad.vehicle = "a/b".into();
    let e = decode::<RpmMsg>(&raw(&bad)).unwrap_err();
    assert!(e.to_string().contains("a/b"), "{e}");
    // Models: the identifier's name their vehicle, a model file's none.
    let model: auvtwin_koopman::KoopmanModel = serde_json::from_str(MODEL).unwrap();
    let mut m = ModelMsg {
        schema: SCHEMA,
        vehicle: String::new(),
        model,
        signature: None,
        not_after: None,
    };
    assert!(decode_for::<ModelMsg>(&encode(&m).unwrap(), "auv9").is_ok());
    m.vehicle = "auv1".into();
    let bytes = encode(&m).unwrap();
    assert!(decode_for::<ModelMsg>(&bytes, "auv1").is_ok());
    assert!(matches!(
        decode_for::<ModelMsg>(&bytes, "auv9"),
        Err(DecodeError::WrongVehicle { .. })
    ));
}

#[test]
fn each_kind_of_bad_input_gets_its_error() {
    assert!(matches!(
        decode::<StateMsg>(b"{not json"),
        Err(DecodeError::Json(_))
    ));
    assert!(matches!(decode::<StateMsg>(b""), Err(DecodeError::Json(_))));
    // The parser's own error is kept as the cause, with its position.
    let e = decode::<StateMsg>(b"{not json").unwrap_err();
    let cause = std::error::Error::source(&e).expect("the parser's error");
    assert!(cause.to_string().contains("line 1"), "{cause}");
    let mut v = serde_json::to_value(state()).unwrap();
    v["schema"] = 99.into();
    let e = decode::<StateMsg>(&serde_json::to_vec(&v).unwrap()).unwrap_err();
    assert!(
        matches!(
            e,
            DecodeError::Schema {
                got: 99,
                expected: SCHEMA
            }
        ),
        "{e:?}"
    );
    assert!(e.to_string().contains("99"));
    v["schema"] = "1".into();
    assert!(decode::<StateMsg>(&serde_json::to_vec(&v).unwrap())
        .unwrap_err()
        .to_string()
        .contains("schema"));
    v.as_object_mut().unwrap().remove("schema");
    assert!(decode::<StateMsg>(&serde_json::to_vec(&v).unwrap())
        .unwrap_err()
        .to_string()
        .contains("missing `schema`"));
    // Non-finite: JSON has no NaN; overflowing literals and nulls are rejected.
    let text = String::from_utf8(encode(&state()).unwrap())
        .unwrap()
        .replace("\"v\":0.3", "\"v\":1e999");
    assert!(decode::<StateMsg>(text.as_bytes()).is_err());
    let text = String::from_utf8(encode(&state()).unwrap())
        .unwrap()
        .replace("\"v\":0.3", "\"v\":null");
    assert!(decode::<StateMsg>(text.as_bytes())
        .unwrap_err()
        .to_string()
        .contains("state"));
    // Semantic checks name the field.
    let mut bad = state();
    bad.dt = 0.0;
    assert!(decode::<StateMsg>(&raw(&bad))
        .unwrap_err()
        .to_string()
        .contains("dt"));
    let mut bad = rpm();
    bad.predicted = vec![0.0; 5000];
    assert!(decode::<RpmMsg>(&raw(&bad))
        .unwrap_err()
        .to_string()
        .contains("predictions"));
    let bad = ReferenceMsg {
        schema: SCHEMA,
        points: vec![(1.0, 0.5), (0.5, 1.0)],
        period: None,
    };
    assert!(decode::<ReferenceMsg>(&raw(&bad))
        .unwrap_err()
        .to_string()
        .contains("not after"));
    // Absurd sizes: a 10 MB payload, and a model of dimension 10^6.
    let big = vec![b' '; 10 * 1024 * 1024];
    assert!(matches!(
        decode::<ModelMsg>(&big),
        Err(DecodeError::TooLarge { what: "model", .. })
    ));
    // Every kind but the model stops at 64 KiB: a 100 kB state (valid
    // JSON padded with spaces) is refused by its size, naming the kind.
    let mut padded = raw(&state());
    padded.resize(100_000, b' ');
    assert_eq!(
        decode::<StateMsg>(&padded).unwrap_err().to_string(),
        "state payload of 100000 bytes exceeds the limit of 65536"
    );
    padded.truncate(MAX_SMALL_PAYLOAD);
    assert!(decode::<StateMsg>(&padded).is_ok());
    let centers = vec!["[0.5]"; 1_000_000].join(",");
    let model = format!(
        r#"{{"schema":1,"model":{{"version":1,"dt":0.01,"lifting":{{"state_dim":1,"centers":[{centers}],"sigma":1.0}},"input_map":"identity","a":[[1.0]],"b":[[0.1]],"c":[[1.0]],"provenance":{{"samples":1,"alpha":0.0}}}}}}"#
    );
    assert!(model.len() < MAX_PAYLOAD);
    let e = decode::<ModelMsg>(model.as_bytes())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("lifting.centers") && e.contains("1000001"),
        "{e}"
    );
    // A model whose matrices disagree with its lifting.
    let model = r#"{"schema":1,"model":{"version":1,"dt":0.01,"lifting":{"state_dim":1,"centers":[[0.5]],"sigma":1.0},"input_map":"identity","a":[[1.0]],"b":[[0.1]],"c":[[1.0]],"provenance":{"samples":1,"alpha":0.0}}}"#;
    assert!(decode::<ModelMsg>(model.as_bytes())
        .unwrap_err()
        .to_string()
        .contains("`a`"));
    assert!(decode::<StatusMsg>(b"{\"schema\":1}").is_err());
}

/// Bytes as serde_json writes them, without the encoder's checks.
fn raw<T: serde::Serialize>(m: &T) -> Vec<u8> {
    serde_json::to_vec(m).unwrap()
}

#[test]
fn wire_integers_and_implausible_values_are_bounded_and_nan_is_never_encoded() {
    // Step and version beyond 2^53 (where JSON integers stop being exact,
    // and where `k + 1` came close to wrapping).
    let mut st = state();
    st.k = u64::MAX;
    let e = decode::<StateMsg>(&raw(&st)).unwrap_err().to_string();
    assert!(e.contains("`k`") && e.contains("2^53"), "{e}");
    st.k = auvtwin_wire::MAX_WIRE_INT;
    assert!(decode::<StateMsg>(&raw(&st)).is_ok(), "2^53 itself is fine");
    let mut c = rpm();
    c.model_version = u64::MAX - 1;
    let e = decode::<RpmMsg>(&raw(&c)).unwrap_err().to_string();
    assert!(e.contains("model_version"), "{e}");
    let mut m = ModelMsg {
        schema: SCHEMA,
        vehicle: "auv1".into(),
        model: serde_json::from_str(MODEL).unwrap(),
        signature: None,
        not_after: None,
    };
    m.model.version = u64::MAX;
    let e = decode::<ModelMsg>(&raw(&m)).unwrap_err().to_string();
    assert!(e.contains("model.version"), "{e}");
    // A speed of 1e200 (it would overflow the identifier's Gram sums).
    let mut st = state();
    st.v = 1e200;
    let e = decode::<StateMsg>(&raw(&st)).unwrap_err().to_string();
    assert!(e.contains("`v`") && e.contains("implausible"), "{e}");
    st.v = 0.3;
    st.s = -1e7;
    let e = decode::<StateMsg>(&raw(&st)).unwrap_err().to_string();
    assert!(e.contains("`s`") && e.contains("implausible"), "{e}");
    // The encoder refuses what the decoder would: no `null` for a NaN.
    let mut c = rpm();
    c.predicted = vec![0.5, f64::NAN];
    let e = encode(&c).unwrap_err().to_string();
    assert!(e.contains("predicted") && e.contains("NaN"), "{e}");
    let mut status = StatusMsg {
        schema: SCHEMA,
        service: "controller".into(),
        state: "running".into(),
        uptime_s: 1.0,
        counters: Default::default(),
    };
    status.counters.insert("qp_clamped".into(), f64::NAN);
    let e = encode(&status).unwrap_err().to_string();
    assert!(e.contains("qp_clamped"), "{e}");
}

#[test]
fn a_model_file_is_read_enveloped_or_bare_and_written_in_one_form() {
    use auvtwin_wire::{model_file_bytes, parse_model, read_model_file, write_model_file};
    let model: auvtwin_koopman::KoopmanModel = serde_json::from_str(MODEL).unwrap();
    // Bare, and in the envelope the writer, the history and the wire use.
    assert_eq!(parse_model(MODEL.as_bytes()).unwrap(), model);
    let bytes = model_file_bytes(&model).unwrap();
    assert_eq!(
        bytes,
        encode(&ModelMsg {
            schema: SCHEMA,
            vehicle: String::new(),
            model: model.clone(),
            signature: None,
            not_after: None,
        })
        .unwrap()
    );
    assert_eq!(parse_model(&bytes).unwrap(), model);
    // Validated either way: a bare model with a NaN, an envelope of another
    // schema, and not JSON.
    let nan = MODEL.replace("0.9", "NaN");
    assert!(parse_model(nan.as_bytes()).is_err());
    let bad = MODEL.replace("[[0.9,0.0],[0.0,0.5]]", "[[0.9],[0.0,0.5]]");
    let e = error_chain(&parse_model(bad.as_bytes()).unwrap_err());
    assert!(e.contains("row 0"), "{e}");
    let other = format!(r#"{{"schema":9,"model":{MODEL}}}"#);
    let e = parse_model(other.as_bytes()).unwrap_err().to_string();
    assert!(e.contains('9'), "{e}");
    assert!(parse_model(b"model").is_err());
    // The file functions name the file.
    let dir = std::env::temp_dir().join(format!("auvtwin-model-file-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.json");
    write_model_file(&path, &model).unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), bytes);
    assert_eq!(read_model_file(&path).unwrap(), model);
    let e = read_model_file(&dir.join("none.json"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("none.json"), "{e}");
    std::fs::write(&path, b"{}").unwrap();
    let e = read_model_file(&path).unwrap_err().to_string();
    assert!(e.contains("m.json") && e.contains("invalid model"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A valid one-RBF model.
const MODEL: &str = r#"{"version":1,"dt":0.01,"lifting":{"state_dim":1,"centers":[[0.5]],"sigma":1.0},"input_map":"identity","a":[[0.9,0.0],[0.0,0.5]],"b":[[0.1],[0.0]],"c":[[1.0,0.0]],"provenance":{"samples":1,"alpha":0.0}}"#;

/// A seeded generator for the never-panic properties.
fn rng(seed: u64) -> rand_chacha::ChaCha8Rng {
    use rand::SeedableRng;
    rand_chacha::ChaCha8Rng::seed_from_u64(seed)
}

/// Any f64: the special values first, then random bit patterns (NaNs,
/// infinities and subnormals among them) and ordinary numbers.
fn any_f64(rng: &mut impl rand::Rng, i: usize) -> f64 {
    const SPECIAL: [f64; 9] = [
        f64::NAN,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::MAX,
        f64::MIN,
        f64::MIN_POSITIVE,
        f64::EPSILON,
        0.0,
        -0.0,
    ];
    match i {
        i if i < SPECIAL.len() => SPECIAL[i],
        i if i % 2 == 0 => f64::from_bits(rng.gen()),
        _ => rng.gen_range(-1e6..1e6),
    }
}

#[test]
fn arbitrary_bytes_never_panic() {
    use rand::Rng;
    let mut rng = rng(1);
    for _ in 0..2000 {
        let len = rng.gen_range(0..512);
        let bytes: Vec<u8> = (0..len).map(|_| rng.gen()).collect();
        let _ = decode::<StateMsg>(&bytes);
        let _ = decode::<RpmMsg>(&bytes);
        let _ = decode::<ReferenceMsg>(&bytes);
        let _ = decode::<ModelMsg>(&bytes);
        let _ = decode::<StatusMsg>(&bytes);
    }
}

#[test]
fn mutated_valid_payloads_never_panic() {
    use rand::Rng;
    let mut rng = rng(2);
    let valid = [encode(&state()).unwrap(), encode(&rpm()).unwrap()];
    for _ in 0..2000 {
        let mut bytes = valid[rng.gen_range(0..2)].clone();
        let i = rng.gen_range(0..bytes.len());
        bytes[i] = rng.gen();
        let _ = decode::<StateMsg>(&bytes);
        let _ = decode::<RpmMsg>(&bytes);
    }
}

#[test]
fn decoded_states_are_always_finite() {
    let mut rng = rng(3);
    for i in 0..2000 {
        let mut st = state();
        st.v = any_f64(&mut rng, i);
        st.s = any_f64(&mut rng, i / 3);
        st.t = any_f64(&mut rng, i / 9);
        // serde_json writes non-finite numbers as null: never accepted.
        if let Ok(d) = decode::<StateMsg>(&raw(&st)) {
            assert!(
                d.v.is_finite() && d.s.is_finite() && d.t.is_finite(),
                "{st:?}"
            );
        }
    }
}

#[test]
fn a_check_names_the_field_it_refuses() {
    use auvtwin_wire::Message;
    let mut m = state();
    m.dt = 0.0;
    let e = m.check().unwrap_err();
    assert_eq!(e.field, "dt");
    assert!(e.to_string().contains("`dt` = 0 must be > 0"), "{e}");
    let mut m = state();
    m.v = f64::NAN;
    assert_eq!(m.check().unwrap_err().field, "v");
    let mut m = state();
    m.run_id.clear();
    assert_eq!(m.check().unwrap_err().field, "run_id");
}

/// A model payload is read as far as its signature with its model left as
/// the bytes received: the signed bytes are those bytes exactly, the model
/// is parsed and validated only by `decode`.
#[test]
fn a_model_payload_is_read_to_its_signature_without_parsing_the_model() {
    use auvtwin_wire::{encode_model, signed_bytes, ModelSignature, ModelView};
    let model: auvtwin_koopman::KoopmanModel = serde_json::from_str(MODEL).unwrap();
    // The unsigned payload is the one `encode` writes.
    let msg = ModelMsg {
        schema: SCHEMA,
        vehicle: "auv1".into(),
        model: model.clone(),
        signature: None,
        not_after: None,
    };
    assert_eq!(
        encode_model("auv1", &model, None, |_| None).unwrap(),
        encode(&msg).unwrap()
    );
    // The signature is asked for over the model's bytes as they stand in
    // the payload.
    let sig = ModelSignature {
        alg: "ed25519".into(),
        key: "ab".repeat(32),
        sig: "cd".repeat(64),
    };
    let mut asked = Vec::new();
    let bytes = encode_model("auv1", &model, None, |b| {
        asked = b.to_vec();
        Some(sig.clone())
    })
    .unwrap();
    let view = ModelView::read_for(&bytes, "auv1").unwrap();
    assert_eq!(view.signed_bytes("auv1"), asked);
    assert_eq!(view.signature.as_ref(), Some(&sig));
    assert_eq!(view.decode().unwrap().model, model);
    // Any spelling of the model: the bytes as received, not a re-encoding.
    let pretty = serde_json::to_string_pretty(&model).unwrap();
    let spelled = format!(r#"{{"schema":{SCHEMA},"vehicle":"auv1","model":{pretty}}}"#);
    let view = ModelView::read_for(spelled.as_bytes(), "auv1").unwrap();
    assert_eq!(
        view.signed_bytes("auv1"),
        signed_bytes("auv1", None, pretty.as_bytes())
    );
    assert_ne!(
        view.signed_bytes("auv2"),
        signed_bytes("auv1", None, pretty.as_bytes())
    );
    // Its end of life is signed too, and read with the envelope.
    let ending = encode_model("auv1", &model, Some(1_700_000_000), |_| None).unwrap();
    let view = ModelView::read_for(&ending, "auv1").unwrap();
    assert_eq!(view.not_after, Some(1_700_000_000));
    assert_ne!(
        view.signed_bytes("auv1"),
        signed_bytes("auv1", None, view.model_json)
    );
    assert!(view.expired(1_700_000_001) && !view.expired(1_700_000_000));
    assert_eq!(view.decode().unwrap().not_after, Some(1_700_000_000));
    // A model that is no model is found out by `decode` only; the envelope
    // still names another vehicle, a bad schema, an oversize payload.
    let junk = format!(r#"{{"schema":{SCHEMA},"vehicle":"auv1","model":{{"a":"no matrix"}}}}"#);
    let view = ModelView::read_for(junk.as_bytes(), "auv1").unwrap();
    assert!(matches!(view.decode(), Err(DecodeError::Fields { .. })));
    assert!(matches!(
        ModelView::read_for(&bytes, "auv9"),
        Err(DecodeError::WrongVehicle { .. })
    ));
    let old = format!(r#"{{"schema":99,"vehicle":"auv1","model":{pretty}}}"#);
    assert!(matches!(
        ModelView::read_for(old.as_bytes(), "auv1"),
        Err(DecodeError::Schema { got: 99, .. })
    ));
    let huge = vec![b' '; MAX_PAYLOAD + 1];
    assert!(matches!(
        ModelView::read_for(&huge, "auv1"),
        Err(DecodeError::TooLarge { .. })
    ));
    assert!(ModelView::read_for(b"{\"schema\":1,\"vehicle\":\"auv1\"}", "auv1").is_err());
}
