//! End-to-end model signatures: a controller that trusts the identifier's
//! key refuses a model signed by another key, an unsigned one, one signed
//! for another vehicle, an altered one and an older version replayed, and
//! keeps commanding on the model it has. The signature covers the model's
//! bytes as received and is checked before they are parsed.

use auvtwin_koopman::KoopmanModel;
use auvtwin_node::signing::{sign, SigningKey, TrustedKey};
use auvtwin_wire::{
    decode, encode, encode_model, signed_bytes, ModelSignature, ModelView, RpmMsg, StateMsg,
    StatusMsg, SCHEMA,
};

use super::support::*;
use zenoh::Wait;

fn fitted(version: u64) -> KoopmanModel {
    let mut o = auvtwin_sim::identify::FitOptions::paper(PlantConfig::preset(Preset::Paper));
    o.trajectories = 50;
    let mut m = auvtwin_sim::identify::fit(&o, &mut auvtwin_sim::identify::NoProgress)
        .unwrap()
        .model;
    m.version = version;
    m
}

/// A payload of `model` for auv1 carrying `signature`.
fn payload(model: &KoopmanModel, signature: Option<ModelSignature>) -> Vec<u8> {
    encode_model("auv1", model, None, |_| signature).unwrap()
}

/// `key`'s signature of `model` for `vehicle`, as a payload carries it.
fn signature(key: &SigningKey, vehicle: &str, model: &KoopmanModel) -> ModelSignature {
    let json = serde_json::to_string(model).unwrap();
    sign(key, &signed_bytes(vehicle, None, json.as_bytes()))
}

/// A payload for auv1 whose model is `model_json` as it stands, signed by
/// `key` over exactly those bytes.
fn raw_payload(key: &SigningKey, model_json: &str) -> Vec<u8> {
    let sig = sign(key, &signed_bytes("auv1", None, model_json.as_bytes()));
    format!(
        r#"{{"schema":{SCHEMA},"vehicle":"auv1","model":{model_json},"signature":{}}}"#,
        serde_json::to_string(&sig).unwrap()
    )
    .into_bytes()
}

/// The test's side of a controller of auv1: states in, the model version
/// of each command out.
struct Loop {
    s: zenoh::Session,
    rpm: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    k: u64,
    /// Every command's model version, in order.
    versions: Vec<u64>,
}

impl Loop {
    async fn new(s: &zenoh::Session) -> Self {
        Loop {
            rpm: s.declare_subscriber("auv/auv1/rpm").await.unwrap(),
            s: s.clone(),
            k: 0,
            versions: Vec::new(),
        }
    }

    /// One state, its command's model version.
    async fn step(&mut self) -> u64 {
        let k = self.k;
        let st = StateMsg::plain("auv1", "signing", k, 0.01, 0.2, 0.0);
        self.s
            .put("auv/auv1/state", encode(&st).unwrap())
            .await
            .unwrap();
        let rpm = &self.rpm;
        let v = within(5.0, "a command", async {
            loop {
                let s = rpm.recv_async().await.unwrap();
                let m: RpmMsg = decode(&s.payload().to_bytes()).unwrap();
                if m.k == k {
                    return m.model_version;
                }
            }
        })
        .await;
        self.k += 1;
        self.versions.push(v);
        v
    }

    /// Steps until the commands come from model `version`.
    async fn until(&mut self, version: u64) {
        within(10.0, &format!("model v{version} in use"), async {
            while self.step().await != version {}
        })
        .await;
    }

    async fn put(&self, bytes: Vec<u8>) {
        self.s.put("auv/auv1/model", bytes).await.unwrap()
    }
}

/// A controller of auv1 that trusts `key` (and keeps its floor in `floor`),
/// running on `s` until the trigger fires, once the test sees it alive.
async fn trusting_controller(
    s: &zenoh::Session,
    test_s: &zenoh::Session,
    key: &SigningKey,
    floor: Option<PathBuf>,
) -> (
    Trigger,
    tokio::task::JoinHandle<
        Result<
            auvtwin_services::controller::ControllerReport,
            auvtwin_services::controller::ControllerError,
        >,
    >,
) {
    let (stop, sd) = shutdown_pair();
    let mut core = paper_controller();
    core.model_queries = None;
    let mut cfg = ControllerServiceSettings::new("auv1", core);
    cfg.trust_model_keys = vec![TrustedKey {
        vehicles: None,
        key: key.verifying_key(),
    }];
    cfg.model_floor = floor;
    let task = tokio::spawn({
        let s = s.clone();
        async move { auvtwin_services::controller::run(cfg, &s, sd.wait()).await }
    });
    let found = auvtwin_node::fleet::wait_alive(
        test_s,
        Role::Controller,
        &["auv1".to_string()],
        Duration::from_secs(10),
    )
    .await;
    assert!(found.contains("auv1"));
    (stop, task)
}

fn swaps(report: &auvtwin_services::controller::ControllerReport) -> Vec<u64> {
    report.per_vehicle[0]
        .model_swaps
        .iter()
        .map(|(_, v)| *v)
        .collect()
}

#[test]
fn a_controller_that_trusts_the_identifiers_key_refuses_every_other_model() {
    let _serial = SERIAL.blocking_lock();
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let ours = SigningKey::from_bytes(&[7; 32]);
        let theirs = SigningKey::from_bytes(&[9; 32]);
        let port = free_port();
        let ctl_s = listener(port).await;
        let test_s = connector(port).await;
        let (stop, ctl) = trusting_controller(&ctl_s, &test_s, &ours, None).await;
        let mut lp = Loop::new(&test_s).await;
        assert_eq!(lp.step().await, 0, "no model yet");
        let base = fitted(2);
        let good = |version: u64| {
            let mut m = base.clone();
            m.version = version;
            payload(&m, Some(signature(&ours, "auv1", &m)))
        };
        lp.put(good(2)).await;
        lp.until(2).await;
        // Signed by another key; unsigned; signed for auv2; altered after
        // signing; an older version, validly signed (a replay).
        let mut m = base.clone();
        m.version = 3;
        lp.put(payload(&m, Some(signature(&theirs, "auv1", &m))))
            .await;
        m.version = 4;
        lp.put(payload(&m, None)).await;
        m.version = 5;
        lp.put(payload(&m, Some(signature(&ours, "auv2", &m))))
            .await;
        m.version = 6;
        let sig = signature(&ours, "auv1", &m);
        m.a[(0, 0)] += 1e-3;
        lp.put(payload(&m, Some(sig))).await;
        lp.put(good(1)).await;
        // A foreign-signed payload whose model would not even validate (A
        // of the wrong size): refused for its signature, never parsed into
        // a model (a check after the parse would count it as malformed).
        m.version = 8;
        let mut bad = serde_json::to_value(&m).unwrap();
        bad["a"] = serde_json::json!([[1.0]]);
        lp.put(raw_payload(&theirs, &serde_json::to_string(&bad).unwrap()))
            .await;
        // A model whose life ended (validly signed, `not_after` an hour
        // ago): refused as expired; the same with its end moved on after
        // signing: refused for its signature.
        m = base.clone();
        m.version = 9;
        let ago = auvtwin_domain::unix_secs() - 3600;
        let ended = encode_model("auv1", &m, Some(ago), |b| Some(sign(&ours, b))).unwrap();
        lp.put(ended.clone()).await;
        let moved = String::from_utf8(ended).unwrap().replace(
            &format!("\"not_after\":{ago}"),
            &format!("\"not_after\":{}", ago + 7200),
        );
        assert!(moved.contains(&format!("{}", ago + 7200)));
        lp.put(moved.into_bytes()).await;
        // Then a good one, its model spelled otherwise than the codec writes
        // it (pretty-printed): the signature is over the bytes received, not
        // over a re-encoding. The worker takes models in order, so once v7
        // is in use every refusal above has been decided.
        m = base.clone();
        m.version = 7;
        lp.put(raw_payload(
            &ours,
            &serde_json::to_string_pretty(&m).unwrap(),
        ))
        .await;
        lp.until(7).await;
        for _ in 0..20 {
            assert_eq!(lp.step().await, 7);
        }
        stop.fire();
        let report = ctl.await.unwrap().unwrap();
        assert_eq!(report.totals.signatures_rejected, 6, "{report:?}");
        assert_eq!(report.totals.models_expired, 1, "{report:?}");
        assert_eq!(report.per_vehicle[0].rejected, 0, "{report:?}");
        assert_eq!(swaps(&report), vec![2, 7]);
        let versions = &lp.versions;
        assert!(
            versions.iter().all(|v| [0, 2, 7].contains(v)),
            "{versions:?}"
        );
        assert!(versions.contains(&2));
    });
}

/// The floor of versions outlives the controller: restarted with the same
/// `--model-floor`, it refuses a validly signed older model replayed to it;
/// a model whose floor cannot be written is refused, never taken unkept.
#[test]
fn a_restarted_controller_takes_no_model_below_the_floor_it_kept() {
    let _serial = SERIAL.blocking_lock();
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let ours = SigningKey::from_bytes(&[7; 32]);
        let dir = scratch("model-floor");
        let port = free_port();
        let ctl_s = listener(port).await;
        let test_s = connector(port).await;
        let base = fitted(2);
        let good = |version: u64| {
            let mut m = base.clone();
            m.version = version;
            payload(&m, Some(signature(&ours, "auv1", &m)))
        };
        let (stop, ctl) = trusting_controller(&ctl_s, &test_s, &ours, Some(dir.clone())).await;
        let mut lp = Loop::new(&test_s).await;
        lp.put(good(5)).await;
        lp.until(5).await;
        stop.fire();
        assert_eq!(swaps(&ctl.await.unwrap().unwrap()), vec![5]);
        assert_eq!(
            auvtwin_services::controller::read_floor(&dir, "auv1").unwrap(),
            5
        );

        // Restarted: v3, signed and once valid, is replayed; then v6.
        let (stop, ctl) = trusting_controller(&ctl_s, &test_s, &ours, Some(dir.clone())).await;
        let mut lp = Loop::new(&test_s).await;
        lp.put(good(3)).await;
        lp.put(good(6)).await;
        lp.until(6).await;
        // The floor file cannot be replaced (a folder stands in its place):
        // v7 is refused, as the controller's status says. The folder gone,
        // v8 is taken.
        let floor = dir.join("auv1.floor");
        std::fs::remove_file(&floor).unwrap();
        std::fs::create_dir(&floor).unwrap();
        std::fs::write(floor.join("in-the-way"), b"").unwrap();
        let status = test_s
            .declare_subscriber("auv/auv1/status/controller")
            .await
            .unwrap();
        lp.put(good(7)).await;
        within(10.0, "floor_writes_failed in the status", async {
            loop {
                assert_eq!(lp.step().await, 6);
                if let Ok(Some(s)) = status.try_recv() {
                    let st: StatusMsg = decode(&s.payload().to_bytes()).unwrap();
                    if st.counters.get("floor_writes_failed") == Some(&1.0) {
                        return;
                    }
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
        .await;
        std::fs::remove_dir_all(&floor).unwrap();
        lp.put(good(8)).await;
        lp.until(8).await;
        stop.fire();
        let report = ctl.await.unwrap().unwrap();
        assert_eq!(swaps(&report), vec![6, 8], "{report:?}");
        assert_eq!(report.totals.floor_writes_failed, 1, "{report:?}");
        assert!(
            lp.versions.iter().all(|v| [0, 6, 8].contains(v)),
            "{:?}",
            lp.versions
        );
        assert_eq!(
            auvtwin_services::controller::read_floor(&dir, "auv1").unwrap(),
            8
        );
        let _ = std::fs::remove_dir_all(&dir);
    });
}

/// An identifier that signs takes, follows and re-serves only what it
/// signed: at start a hostile responder offers a foreign-signed and an
/// unsigned held model of far higher versions beside a controller's
/// genuine one; on the wire higher unsigned and foreign-signed versions are
/// put as the identifier's own. Its models continue after the genuine one,
/// one version at a time.
#[test]
fn an_identifier_that_signs_follows_only_the_models_it_signed() {
    let _serial = SERIAL.blocking_lock();
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let ours = SigningKey::from_bytes(&[7; 32]);
        let theirs = SigningKey::from_bytes(&[9; 32]);
        let base = fitted(41);
        let signed_by = |key: &SigningKey, version: u64| {
            let mut m = base.clone();
            m.version = version;
            payload(&m, Some(signature(key, "auv1", &m)))
        };
        let unsigned = |version: u64| {
            let mut m = base.clone();
            m.version = version;
            payload(&m, None)
        };
        let port = free_port();
        let id_s = listener(port).await;
        let test_s = connector(port).await;
        // The held replies: a controller's genuine v41, a forged v900 000
        // and an unsigned v800 000.
        let replies = vec![
            signed_by(&theirs, 900_000),
            signed_by(&ours, 41),
            unsigned(800_000),
        ];
        let _held = test_s
            .declare_queryable("auv/auv1/model/held")
            .callback(move |q| {
                for r in &replies {
                    let _ = q.reply("auv/auv1/model/held", r.clone()).wait();
                }
            })
            .await
            .unwrap();
        let models = test_s.declare_subscriber("auv/auv1/model").await.unwrap();
        // The responder is known on the identifier's session before it starts
        // (its start-up query must reach it).
        within(
            10.0,
            "the held queryable seen from the identifier's session",
            async {
                loop {
                    let got = auvtwin_node::fleet::ask_models(
                        &id_s,
                        "auv/auv1/model/**",
                        Duration::from_millis(200),
                    )
                    .await;
                    if got.len() == 3 {
                        return;
                    }
                }
            },
        )
        .await;
        let (stop, sd) = shutdown_pair();
        let id = tokio::spawn({
            let s = id_s.clone();
            let mut cfg = IdentifierServiceSettings::new(
                "auv1",
                IdentSettings {
                    first_fit: 300,
                    refit_every: 100,
                    holdout: 200,
                    val_horizon: 50,
                    margin: 0.0,
                    input_map: auvtwin_koopman::InputMap::SignedSquare,
                    ..IdentSettings::default()
                },
            );
            cfg.sign_key = Some(std::sync::Arc::new(ours.clone()));
            async move { auvtwin_services::identifier::run(cfg, &s, sd.wait()).await }
        });
        let found = auvtwin_node::fleet::wait_alive(
            &test_s,
            Role::Identifier,
            &["auv1".to_string()],
            Duration::from_secs(10),
        )
        .await;
        assert!(found.contains("auv1"));
        // The version of a model the identifier published (signed with its
        // key; the test's own puts are not).
        let mine = |sample: &zenoh::sample::Sample| {
            let bytes = sample.payload().to_bytes();
            let view = ModelView::read_for(&bytes, "auv1").unwrap();
            let key = ours.verifying_key();
            auvtwin_node::signing::verify(&key, "auv1", &view).ok()?;
            Some(view.decode().unwrap().model.version)
        };
        // A plant the identifier can fit, fed as the twin sends it.
        let mut v = 0.0;
        let mut published = Vec::new();
        for k in 0..2000u64 {
            let s = (((k / 5 * 7919) % 101) as f64 - 50.0) * 0.16;
            if k == 900 {
                // On the wire, as the identifier's own: not followed.
                for bytes in [unsigned(600), signed_by(&theirs, 700)] {
                    test_s.put("auv/auv1/model", bytes).await.unwrap();
                }
            }
            let st = StateMsg::plain("auv1", "signing", k, 0.01, v, s);
            test_s
                .put("auv/auv1/state", encode(&st).unwrap())
                .await
                .unwrap();
            v += 0.1 * (0.0019 * s.abs() * s - 0.04 * v.abs() * v);
            while let Ok(Some(sample)) = models.try_recv() {
                published.extend(mine(&sample));
            }
            if k % 50 == 0 {
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        while let Ok(Some(sample)) = models.try_recv() {
            published.extend(mine(&sample));
        }
        stop.fire();
        let report = id.await.unwrap().unwrap();
        let r = &report.per_vehicle[0];
        assert!(published.len() >= 2, "{published:?} {r:?}");
        // After the genuine v41, one at a time.
        let want: Vec<u64> = (42..42 + published.len() as u64).collect();
        assert_eq!(published, want, "{r:?}");
        assert_eq!(r.resumed_from, Some(41), "{r:?}");
        // Two held replies and two puts, each refused for its signature.
        assert_eq!(r.stats.models_untrusted, 4, "{r:?}");
    });
}
