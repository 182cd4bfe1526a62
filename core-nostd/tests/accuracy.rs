//! int8 forward passes against the f32 reference, on random networks.
//!
//! Bound (documented in the crate README): on 500 fresh observations from the calibration
//! distribution, the int8 deterministic action's RMS error is at most `ACTION_RMS_BOUND` and its
//! largest error at most `ACTION_MAX_BOUND` of the action half-range, and every layer's RMS error
//! on the calibration set is at most `LAYER_RMS_BOUND` of that layer's largest f32 output.
//! (Measured on these seeds: RMS about 0.2-0.5 %, worst case 2.5-12 % of the half-range; the
//! worst cases are fresh draws in the tails, past the calibration range, where inputs clip.)
#![cfg(feature = "std")]

mod common;

use bex_core::export::build;
use bex_core::{HostController, Mode, Model, Rng, SelectionParams};
use common::Fixture;

/// RMS int8-vs-f32 deterministic action error, as a fraction of the action half-range.
const ACTION_RMS_BOUND: f32 = 0.02;
/// Largest int8-vs-f32 deterministic action error, as a fraction of the action half-range.
const ACTION_MAX_BOUND: f32 = 0.2;
/// Largest per-layer RMS error, as a fraction of the layer's largest f32 output.
const LAYER_RMS_BOUND: f32 = 0.02;

fn check(fixture: &Fixture) {
    let built = build(&fixture.spec()).unwrap();
    println!("{}", built.report);
    for layer in &built.report.layers {
        assert!(
            layer.rms_error <= LAYER_RMS_BOUND * layer.max_abs_reference,
            "{}: rms {} vs max |f32| {}",
            layer.layer,
            layer.rms_error,
            layer.max_abs_reference
        );
    }
    let model = Model::from_bytes(&built.bytes).unwrap();
    let mut controller = Box::new(HostController::new(model, 0).unwrap());
    let mut rng = Rng::new(99);
    let (mut worst, mut sum_sq, mut count) = (0.0f32, 0.0f64, 0);
    for _ in 0..500 {
        let obs = fixture.observation(&mut rng);
        let (mu, _) = fixture.actor.forward(&obs);
        let action = controller.act(&obs, Mode::Mean).unwrap();
        for k in 0..fixture.action_dim {
            let reference = mu[k].tanh() * fixture.action_scale[k] + fixture.action_bias[k];
            let error = (action[k] - reference).abs() / fixture.action_scale[k];
            worst = worst.max(error);
            sum_sq += f64::from(error * error);
            count += 1;
        }
    }
    let rms = (sum_sq / f64::from(count)).sqrt() as f32;
    println!("action error / half-range: rms {rms:.5}, worst {worst:.5}");
    assert!(
        rms <= ACTION_RMS_BOUND,
        "rms action error {rms} of the half-range"
    );
    assert!(
        worst <= ACTION_MAX_BOUND,
        "worst action error {worst} of the half-range"
    );
}

#[test]
fn int8_actor_and_ensemble_track_f32_on_hopper_sized_networks() {
    for seed in 0..3 {
        check(&Fixture::new(
            seed,
            11,
            3,
            &[64, 64],
            5,
            SelectionParams {
                candidates: 16,
                ..Default::default()
            },
        ));
    }
}

#[test]
fn int8_tracks_f32_on_wide_and_deep_networks() {
    check(&Fixture::new(
        7,
        17,
        6,
        &[256, 256],
        2,
        SelectionParams::default(),
    ));
    check(&Fixture::new(
        8,
        27,
        8,
        &[128, 128, 128],
        3,
        SelectionParams::default(),
    ));
}
