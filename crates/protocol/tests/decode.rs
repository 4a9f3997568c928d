//! Every decoder against bad input: typed errors, never a panic.

use auvtwin_protocol::{
    decode, encode, CommandMode, DecodeError, ModelMsg, ReferenceMsg, RpmMsg, StateMsg, StatusMsg,
    MAX_PAYLOAD, SCHEMA,
};
use proptest::prelude::*;

fn state() -> StateMsg {
    StateMsg {
        schema: SCHEMA,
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
    assert_eq!(decode::<StateMsg>(&encode(&state())).unwrap(), state());
    assert_eq!(decode::<RpmMsg>(&encode(&rpm())).unwrap(), rpm());
    let r = ReferenceMsg {
        schema: SCHEMA,
        points: vec![(0.0, 0.5), (2.0, 1.0)],
        period: Some(4.0),
    };
    assert_eq!(decode::<ReferenceMsg>(&encode(&r)).unwrap(), r);
}

#[test]
fn each_kind_of_bad_input_gets_its_error() {
    assert!(matches!(
        decode::<StateMsg>(b"{not json"),
        Err(DecodeError::Json(_))
    ));
    assert!(matches!(decode::<StateMsg>(b""), Err(DecodeError::Json(_))));
    let mut v = serde_json::to_value(state()).unwrap();
    v["schema"] = 99.into();
    let e = decode::<StateMsg>(&serde_json::to_vec(&v).unwrap()).unwrap_err();
    assert_eq!(
        e,
        DecodeError::Schema {
            got: 99,
            expected: SCHEMA
        }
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
    let text = String::from_utf8(encode(&state()))
        .unwrap()
        .replace("\"v\":0.3", "\"v\":1e999");
    assert!(decode::<StateMsg>(text.as_bytes()).is_err());
    let text = String::from_utf8(encode(&state()))
        .unwrap()
        .replace("\"v\":0.3", "\"v\":null");
    assert!(decode::<StateMsg>(text.as_bytes())
        .unwrap_err()
        .to_string()
        .contains("state"));
    // Semantic checks name the field.
    let mut bad = state();
    bad.dt = 0.0;
    assert!(decode::<StateMsg>(&encode(&bad))
        .unwrap_err()
        .to_string()
        .contains("dt"));
    let mut bad = rpm();
    bad.predicted = vec![0.0; 5000];
    assert!(decode::<RpmMsg>(&encode(&bad))
        .unwrap_err()
        .to_string()
        .contains("predictions"));
    let bad = ReferenceMsg {
        schema: SCHEMA,
        points: vec![(1.0, 0.5), (0.5, 1.0)],
        period: None,
    };
    assert!(decode::<ReferenceMsg>(&encode(&bad))
        .unwrap_err()
        .to_string()
        .contains("not after"));
    // Absurd sizes: a 10 MB payload, and a model of dimension 10^6.
    let big = vec![b' '; 10 * 1024 * 1024];
    assert!(matches!(
        decode::<StateMsg>(&big),
        Err(DecodeError::TooLarge { .. })
    ));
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

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        let _ = decode::<StateMsg>(&bytes);
        let _ = decode::<RpmMsg>(&bytes);
        let _ = decode::<ReferenceMsg>(&bytes);
        let _ = decode::<ModelMsg>(&bytes);
        let _ = decode::<StatusMsg>(&bytes);
    }

    #[test]
    fn mutated_valid_payloads_never_panic(pos in 0usize..400, byte in any::<u8>(), which in 0u8..2) {
        let mut bytes = if which == 0 { encode(&state()) } else { encode(&rpm()) };
        let i = pos % bytes.len();
        bytes[i] = byte;
        let _ = decode::<StateMsg>(&bytes);
        let _ = decode::<RpmMsg>(&bytes);
    }

    #[test]
    fn decoded_states_are_always_finite(v in any::<f64>(), s in any::<f64>(), t in any::<f64>()) {
        let mut st = state();
        st.v = v;
        st.s = s;
        st.t = t;
        // serde_json writes non-finite numbers as null: never accepted.
        if let Ok(d) = decode::<StateMsg>(&encode(&st)) {
            prop_assert!(d.v.is_finite() && d.s.is_finite() && d.t.is_finite());
        }
    }
}
