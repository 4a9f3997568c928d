//! End-to-end model signatures: a controller that trusts the identifier's
//! key refuses a model signed by another key, an unsigned one, one signed
//! for another vehicle, an altered one and an older version replayed, and
//! keeps commanding on the model it has.

use auvtwin_koopman::KoopmanModel;
use auvtwin_node::signing::{sign, SigningKey};
use auvtwin_wire::{decode, encode, ModelMsg, ModelSignature, RpmMsg, StateMsg, SCHEMA};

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

fn payload(model: KoopmanModel, signature: Option<ModelSignature>) -> Vec<u8> {
    encode(&ModelMsg {
        schema: SCHEMA,
        vehicle: "auv1".into(),
        model,
        signature,
    })
    .unwrap()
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
        let (stop, sd) = shutdown_pair();
        let ctl = tokio::spawn({
            let s = ctl_s.clone();
            let mut core = paper_controller();
            core.model_queries = None;
            let mut cfg = ControllerServiceSettings::new("auv1", core);
            cfg.trust_model_keys = vec![ours.verifying_key()];
            async move { auvtwin_services::controller::run(cfg, &s, sd.wait()).await }
        });
        let found = auvtwin_node::fleet::wait_alive(
            &test_s,
            Role::Controller,
            &["auv1".to_string()],
            Duration::from_secs(10),
        )
        .await;
        assert!(found.contains("auv1"));
        let rpm = test_s.declare_subscriber("auv/auv1/rpm").await.unwrap();
        let mut k = 0u64;
        let mut versions = Vec::new();
        // One state, its command's model version.
        let mut step = async || {
            let st = StateMsg::plain("auv1", "signing", k, 0.01, 0.2, 0.0);
            test_s
                .put("auv/auv1/state", encode(&st).unwrap())
                .await
                .unwrap();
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
            k += 1;
            versions.push(v);
            v
        };
        let put = |bytes: Vec<u8>| {
            let s = test_s.clone();
            async move { s.put("auv/auv1/model", bytes).await.unwrap() }
        };
        assert_eq!(step().await, 0, "no model yet");
        let base = fitted(2);
        let good = |version: u64| {
            let mut m = base.clone();
            m.version = version;
            let sig = sign(&ours, "auv1", &m).unwrap();
            payload(m, Some(sig))
        };
        put(good(2)).await;
        within(10.0, "model v2 in use", async {
            while step().await != 2 {}
        })
        .await;
        // Signed by another key; unsigned; signed for auv2; altered after
        // signing; an older version, validly signed (a replay).
        let mut m = base.clone();
        m.version = 3;
        let sig = sign(&theirs, "auv1", &m).unwrap();
        put(payload(m.clone(), Some(sig))).await;
        m.version = 4;
        put(payload(m.clone(), None)).await;
        m.version = 5;
        let sig = sign(&ours, "auv2", &m).unwrap();
        put(payload(m.clone(), Some(sig))).await;
        m.version = 6;
        let sig = sign(&ours, "auv1", &m).unwrap();
        m.a[(0, 0)] += 1e-3;
        put(payload(m.clone(), Some(sig))).await;
        put(good(1)).await;
        // Then a good one: the worker takes models in order, so once v7 is
        // in use every refusal above has been decided.
        put(good(7)).await;
        within(10.0, "model v7 in use", async {
            while step().await != 7 {}
        })
        .await;
        for _ in 0..20 {
            assert_eq!(step().await, 7);
        }
        stop.fire();
        let report = ctl.await.unwrap().unwrap();
        assert_eq!(report.totals.signatures_rejected, 4, "{report:?}");
        let swaps: Vec<u64> = report.per_vehicle[0]
            .model_swaps
            .iter()
            .map(|(_, v)| *v)
            .collect();
        assert_eq!(swaps, vec![2, 7]);
        assert!(
            versions.iter().all(|v| [0, 2, 7].contains(v)),
            "{versions:?}"
        );
        assert!(versions.contains(&2));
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
            let sig = sign(key, "auv1", &m).unwrap();
            payload(m, Some(sig))
        };
        let unsigned = |version: u64| {
            let mut m = base.clone();
            m.version = version;
            payload(m, None)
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
            let m: ModelMsg = decode(&sample.payload().to_bytes()).unwrap();
            let key = ours.verifying_key();
            auvtwin_node::signing::verify(&key, "auv1", &m.model, m.signature.as_ref())
                .ok()
                .map(|()| m.model.version)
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
