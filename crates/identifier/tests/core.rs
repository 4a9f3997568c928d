//! One vehicle's identifier core without a network: a standby keeps the data
//! but publishes nothing, a takeover fits at once, versions continue after
//! models seen elsewhere.

use std::time::Instant;

use auvtwin_identifier::{IdentSettings, IdentifierCore, IdentifierInput, IdentifierOutput};
use auvtwin_wire::{StateMsg, VehicleCore};

fn plant_step(v: f64, s: f64) -> f64 {
    v + 0.01 * (0.0019 * s.abs() * s - 0.04 * v.abs() * v)
}

fn quick() -> IdentSettings {
    IdentSettings {
        first_fit: 300,
        refit_every: 100,
        holdout: 200,
        val_horizon: 50,
        margin: -1.0,
        ..IdentSettings::default()
    }
}

/// Feeds states k0..k0+n, each with the input that led to it; returns the
/// versions published.
fn feed(c: &mut IdentifierCore, k0: u64, n: u64) -> Vec<u64> {
    models(c, k0, n).iter().map(|m| m.version).collect()
}

/// A serving core.
fn serving(cfg: IdentSettings) -> IdentifierCore {
    let mut c = IdentifierCore::new("auv1", cfg);
    c.handle_input(IdentifierInput::Activate, Instant::now());
    c
}

fn models(c: &mut IdentifierCore, k0: u64, n: u64) -> Vec<auvtwin_koopman::KoopmanModel> {
    let mut v = 0.0;
    let mut out = Vec::new();
    for k in k0..k0 + n {
        // s applied from k-1 to k: the state carries it.
        let s = (((k * 7919) % 101) as f64 - 50.0) * 0.8;
        v = plant_step(v, s);
        let st = StateMsg::plain("auv1", "r", k, 0.01, v, s);
        c.handle_input(IdentifierInput::State(st), Instant::now());
        while let Some(o) = c.poll_output() {
            if let IdentifierOutput::Publish(m) = o {
                out.push(m);
            }
        }
    }
    out
}

#[test]
fn a_standby_keeps_the_data_and_fits_at_once_when_it_takes_over() {
    let mut c = IdentifierCore::new("auv1", quick());
    assert!(
        feed(&mut c, 0, 1000).is_empty(),
        "standby publishes nothing"
    );
    // Another identifier published v4 meanwhile.
    let mut other = serving(quick());
    let mut m = models(&mut other, 0, 600).pop().expect("a model");
    let now = Instant::now();
    m.version = 4;
    c.handle_input(IdentifierInput::Seen(m.clone()), now);
    m.version = 2;
    c.handle_input(IdentifierInput::Seen(m), now);
    assert_eq!(c.current().map(|m| m.version), Some(4));
    // Taking over: the data is there, a refit comes within one refit period.
    c.handle_input(IdentifierInput::Activate, now);
    let published = feed(&mut c, 1000, 101);
    assert_eq!(published.first(), Some(&5), "{published:?}");
    let r = c.report();
    assert_eq!(r.stats.samples, 1100);
    assert_eq!(r.stats.models, published.len() as u64);
    assert_eq!(r.resumed_from, None);
}

#[test]
fn a_frozen_core_publishes_once() {
    let mut c = serving(IdentSettings {
        freeze_after_first: true,
        ..quick()
    });
    let published = feed(&mut c, 0, 2000);
    assert_eq!(published, vec![1]);
}

#[test]
fn a_version_jump_on_the_wire_is_not_followed_and_an_untrusted_model_is_counted() {
    let mut c = serving(quick());
    let first = models(&mut c, 0, 800);
    let m = first.last().expect("a model").clone();
    // An outside put at version 900 001: not followed, the numbering goes on.
    let mut foreign = m.clone();
    foreign.version = 900_001;
    c.handle_input(IdentifierInput::Seen(foreign), Instant::now());
    assert_eq!(c.current().unwrap().version, m.version);
    assert_eq!(c.stats().version_jumps_refused, 1);
    // A model within the bound (a second identifier of the vehicle) is.
    let mut peer = m.clone();
    peer.version = m.version + 5;
    c.handle_input(IdentifierInput::Seen(peer), Instant::now());
    assert_eq!(c.current().unwrap().version, m.version + 5);
    let next = feed(&mut c, 800, 200);
    assert_eq!(next.first(), Some(&(m.version + 6)), "{next:?}");
    // A model this identifier did not sign is counted, and changes nothing.
    c.handle_input(
        IdentifierInput::Untrusted {
            why: "the model is not signed".into(),
        },
        Instant::now(),
    );
    assert_eq!(c.stats().models_untrusted, 1);
    assert!(c.current().unwrap().version < 5_000);
}
