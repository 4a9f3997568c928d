//! One vehicle's identifier core without a network: a standby keeps the data
//! but publishes nothing, a takeover fits at once, versions continue after
//! models seen elsewhere.

use auvtwin_identifier::{IdentConfig, IdentifierCore};
use auvtwin_wire::{StateMsg, SCHEMA};

fn plant_step(v: f64, s: f64) -> f64 {
    v + 0.01 * (0.0019 * s.abs() * s - 0.04 * v.abs() * v)
}

fn quick() -> IdentConfig {
    IdentConfig {
        first_fit: 300,
        refit_every: 100,
        holdout: 200,
        val_horizon: 50,
        margin: -1.0,
        ..IdentConfig::default()
    }
}

/// Feeds states k0..k0+n, each with the input that led to it; returns the
/// versions published.
fn feed(c: &mut IdentifierCore, k0: u64, n: u64, fit: bool) -> Vec<u64> {
    models(c, k0, n, fit).iter().map(|m| m.version).collect()
}

fn models(
    c: &mut IdentifierCore,
    k0: u64,
    n: u64,
    fit: bool,
) -> Vec<auvtwin_koopman::KoopmanModel> {
    let mut v = 0.0;
    let mut out = Vec::new();
    for k in k0..k0 + n {
        // s applied from k-1 to k: the state carries it.
        let s = (((k * 7919) % 101) as f64 - 50.0) * 0.8;
        v = plant_step(v, s);
        let st = StateMsg {
            schema: SCHEMA,
            vehicle: "auv1".into(),
            run_id: "r".into(),
            k,
            t: k as f64 * 0.01,
            dt: 0.01,
            v,
            s,
            events: vec![],
            failsafe: false,
            limits: None,
        };
        if let Some(m) = c.on_state(&st, fit) {
            out.push(m);
        }
    }
    out
}

#[test]
fn a_standby_keeps_the_data_and_fits_at_once_when_it_takes_over() {
    let mut c = IdentifierCore::new("auv1", quick(), false);
    assert!(
        feed(&mut c, 0, 1000, false).is_empty(),
        "standby publishes nothing"
    );
    // Another identifier published v4 meanwhile.
    let mut other = IdentifierCore::new("auv1", quick(), false);
    let mut m = models(&mut other, 0, 600, true).pop().expect("a model");
    m.version = 4;
    c.seen(m.clone());
    m.version = 2;
    c.seen(m);
    assert_eq!(c.current().map(|m| m.version), Some(4));
    // Taking over: the data is there, a refit comes within one refit period.
    let published = feed(&mut c, 1000, 101, true);
    assert_eq!(published.first(), Some(&5), "{published:?}");
    let r = c.report();
    assert_eq!(r.samples, 1100);
    assert_eq!(r.resumed_from, None);
}

#[test]
fn a_frozen_core_publishes_once() {
    let mut c = IdentifierCore::new("auv1", quick(), true);
    let published = feed(&mut c, 0, 2000, true);
    assert_eq!(published, vec![1]);
}
