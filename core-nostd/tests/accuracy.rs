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

/// The largest post-ReLU activation of each of the actor's trunk layers on `obs`.
fn trunk_peaks(actor: &bex_core::export::FloatActor, obs: &[f32]) -> Vec<f32> {
    let mut x = obs.to_vec();
    let mut peaks = Vec::new();
    for layer in &actor.trunk.layers {
        x = layer.forward(&x).into_iter().map(|v| v.max(0.0)).collect();
        peaks.push(x.iter().copied().fold(0.0, f32::max));
    }
    peaks
}

#[test]
fn a_rare_calibration_state_outside_the_subsample_is_not_clipped() {
    // More rows than the quantiser's evenly spaced subsample (GPTQ's) takes, so that row 1 is
    // not in it; row 1 is a rare state whose activations pass every subsampled row's. The
    // activation ranges come from every row, so its action is as faithful as a typical one's.
    let mut fixture = Fixture::new(
        3,
        11,
        3,
        &[64, 64],
        5,
        SelectionParams {
            candidates: 16,
            ..Default::default()
        },
    );
    let d = fixture.obs_dim;
    let mut rng = Rng::new(5);
    let rows = 2 * bex_core::export::MAX_CALIBRATION + 2;
    fixture.calibration = (0..rows)
        .flat_map(|_| fixture.observation(&mut rng))
        .collect();
    // The quantiser's subsample: every `step`-th row from row 0.
    let step = rows.div_ceil(bex_core::export::MAX_CALIBRATION);
    assert!(step >= 2, "row 1 must be outside the subsample");
    let sub_rows = |calibration: &[f32]| -> Vec<Vec<f32>> {
        calibration
            .chunks_exact(d)
            .step_by(step)
            .map(<[f32]>::to_vec)
            .collect()
    };
    let subsample = sub_rows(&fixture.calibration);
    // The rare state: the subsample's row of the highest last-layer peak, pushed 1.22x further
    // from the centre of the subsample's input ranges: inside the inputs' headroom (1.25x), past
    // the subsample's activation peaks.
    let (mut lo, mut hi) = (vec![f32::INFINITY; d], vec![f32::NEG_INFINITY; d]);
    for row in &subsample {
        for k in 0..d {
            lo[k] = lo[k].min(row[k]);
            hi[k] = hi[k].max(row[k]);
        }
    }
    let last = |row: &[f32]| *trunk_peaks(&fixture.actor, row).last().unwrap();
    let peak_row = subsample
        .iter()
        .max_by(|a, b| last(a).total_cmp(&last(b)))
        .unwrap();
    let rare: Vec<f32> = (0..d)
        .map(|k| {
            let centre = (lo[k] + hi[k]) / 2.0;
            centre + 1.22 * (peak_row[k] - centre)
        })
        .collect();
    fixture.calibration[d..2 * d].copy_from_slice(&rare);
    let mut peaks = vec![0.0f32; fixture.actor.trunk.layers.len()];
    for row in &sub_rows(&fixture.calibration) {
        for (p, v) in peaks.iter_mut().zip(trunk_peaks(&fixture.actor, row)) {
            *p = p.max(v);
        }
    }
    let rare_peaks = trunk_peaks(&fixture.actor, &rare);
    assert!(
        rare_peaks.iter().zip(&peaks).any(|(r, p)| *r > 1.1 * p),
        "the rare state must pass the subsample's peaks: {rare_peaks:?} vs {peaks:?}"
    );

    let built = build(&fixture.spec()).unwrap();
    let model = Model::from_bytes(&built.bytes).unwrap();
    let mut controller = Box::new(HostController::new(model, 0).unwrap());
    let action = controller.act(&rare, Mode::Mean).unwrap();
    let (mu, _) = fixture.actor.forward(&rare);
    for k in 0..fixture.action_dim {
        let reference = mu[k].tanh() * fixture.action_scale[k] + fixture.action_bias[k];
        let error = (action[k] - reference).abs() / fixture.action_scale[k];
        assert!(
            error <= 0.02,
            "action {k}: int8 {} vs f32 {reference}: {error} of the half-range",
            action[k]
        );
    }
}
