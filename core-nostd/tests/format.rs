//! The weights file: round trip, and every kind of bad input gives its typed error, never a panic.
#![cfg(feature = "std")]

mod common;

use bex_core::weights::{FORMAT_VERSION, HEADER_LEN};
use bex_core::{Controller, Error, FormatError, HostController, Mode, Model, Rng};
use common::hopper_like;

fn rewrite_crc(bytes: &mut [u8]) {
    let crc = bex_core::crc::crc32(&bytes[HEADER_LEN..]);
    bytes[12..16].copy_from_slice(&crc.to_le_bytes());
}

#[test]
fn build_then_read_then_act_round_trips() {
    let fixture = hopper_like(1);
    let bytes = fixture.bytes();
    let model = Model::from_bytes(&bytes).unwrap();
    assert_eq!(model.task(), "Hopper-v5");
    assert_eq!(
        (model.obs_dim(), model.action_dim(), model.members()),
        (11, 3, 5)
    );
    assert_eq!(model.actor_hidden().collect::<Vec<_>>(), [32, 32]);
    assert_eq!(model.ensemble_hidden().collect::<Vec<_>>(), [32, 32]);
    assert_eq!(model.selection(), fixture.selection);
    assert_eq!(
        model.obs_mean().iter().collect::<Vec<_>>(),
        fixture.obs_mean
    );
    let mut controller = Box::new(HostController::new(model, 3).unwrap());
    let mut rng = Rng::new(4);
    for mode in [Mode::Mean, Mode::Bounded] {
        let obs = fixture.observation(&mut rng);
        let action = controller.act(&obs, mode).unwrap();
        assert_eq!(action.len(), 3);
        for (k, a) in action.iter().enumerate() {
            let (scale, bias) = (fixture.action_scale[k], fixture.action_bias[k]);
            assert!(
                (bias - scale..=bias + scale).contains(a),
                "{mode:?}: action {a} outside env bounds"
            );
        }
    }
}

#[test]
fn authors_rule_runs_from_the_file() {
    let mut fixture = hopper_like(13);
    fixture.selection.rule = bex_core::SelectionRule::Authors;
    let bytes = fixture.bytes();
    let model = Model::from_bytes(&bytes).unwrap();
    assert_eq!(model.selection().rule, bex_core::SelectionRule::Authors);
    let mut c = Box::new(HostController::new(model, 1).unwrap());
    let mut rng = Rng::new(14);
    for _ in 0..10 {
        let action = c
            .act(&fixture.observation(&mut rng), Mode::Bounded)
            .unwrap();
        assert!(action.iter().all(|a| a.is_finite()));
    }
}

#[test]
fn same_seed_and_observations_give_identical_actions() {
    let bytes = hopper_like(2).bytes();
    let run = || {
        let mut c = Box::new(HostController::new(Model::from_bytes(&bytes).unwrap(), 9).unwrap());
        let mut rng = Rng::new(1);
        let fixture = hopper_like(2);
        (0..20)
            .flat_map(|_| {
                c.act(&fixture.observation(&mut rng), Mode::Bounded)
                    .unwrap()
                    .to_vec()
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(run(), run());
}

#[test]
fn corrupt_crc_is_rejected() {
    let mut bytes = hopper_like(3).bytes();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x40;
    assert!(matches!(
        Model::from_bytes(&bytes),
        Err(FormatError::CrcMismatch { .. })
    ));
}

#[test]
fn truncated_file_is_rejected() {
    let bytes = hopper_like(4).bytes();
    for len in [
        0,
        3,
        HEADER_LEN - 1,
        HEADER_LEN,
        bytes.len() / 2,
        bytes.len() - 1,
    ] {
        match Model::from_bytes(&bytes[..len]) {
            Err(FormatError::Truncated { got, .. }) => assert_eq!(got, len),
            Err(FormatError::BadMagic) if len < 4 => {}
            other => panic!("length {len}: {other:?}"),
        }
    }
}

/// A version 1 file (int8 activations everywhere) is refused with the version error, whose message
/// says to export again.
#[test]
fn a_version_1_file_is_rejected_and_the_message_says_to_export_again() {
    let mut bytes = hopper_like(5).bytes();
    bytes[4..6].copy_from_slice(&1u16.to_le_bytes());
    let error = Model::from_bytes(&bytes).unwrap_err();
    assert_eq!(error, FormatError::UnsupportedVersion { found: 1 });
    let message = error.to_string();
    assert!(message.contains("export the model again"), "{message}");
}

/// A row whose worst-case dot product over wide inputs could reach 2^29 is refused: here the
/// ensemble's output head of 600 columns over 16-bit activations (each row's sum of |w| times
/// 2^15), written by the exporter when forced to 16 bits and caught by its own read-back.
#[test]
fn a_wide_row_that_could_overflow_its_accumulator_is_rejected() {
    let mut rng = bex_core::Rng::new(3);
    let (d, a) = (5, 2);
    let actor = bex_core::export::FloatActor::random(d, &[16], a, &mut rng);
    let ensemble = bex_core::export::FloatEnsemble::random(2, d, &[8, 600], a, &mut rng);
    let calibration: Vec<f32> = (0..64 * d).map(|_| rng.normal()).collect();
    let (zeros, ones) = (vec![0.0; d], vec![1.0; d]);
    let spec = bex_core::export::ModelSpec {
        task: "t",
        obs_dim: d,
        action_dim: a,
        actor: &actor,
        ensemble: Some(&ensemble),
        obs_mean: &zeros,
        obs_std: &ones,
        delta_mean: &zeros,
        delta_std: &ones,
        action_scale: &ones[..a],
        action_bias: &zeros[..a],
        selection: bex_core::SelectionParams::default(),
        calibration: &calibration,
    };
    match bex_core::export::build_with_activation_bits(&spec, 16) {
        Err(bex_core::export::BuildError::ReadBack(FormatError::RowOverflow {
            what: "ensemble output",
            layer: 2,
            row: 0,
        })) => {}
        other => panic!("{:?}", other.map(|b| b.bytes.len())),
    }
    // The exporter's own choice (12 bits: 600 * 127 * 2^11 < 2^29) fits, and the file reads.
    let built = bex_core::export::build(&spec).expect("the default widths fit");
    Model::from_bytes(&built.bytes).expect("and read back");
}

#[test]
fn wrong_version_is_rejected() {
    let mut bytes = hopper_like(5).bytes();
    bytes[4..6].copy_from_slice(&(FORMAT_VERSION + 1).to_le_bytes());
    assert_eq!(
        Model::from_bytes(&bytes).unwrap_err(),
        FormatError::UnsupportedVersion {
            found: FORMAT_VERSION + 1
        }
    );
}

#[test]
fn bad_magic_is_rejected() {
    let mut bytes = hopper_like(6).bytes();
    bytes[0] = b'X';
    assert_eq!(
        Model::from_bytes(&bytes).unwrap_err(),
        FormatError::BadMagic
    );
    assert_eq!(
        Model::from_bytes(b"not a model at all").unwrap_err(),
        FormatError::BadMagic
    );
}

#[test]
fn trailing_bytes_are_inconsistent() {
    let mut bytes = hopper_like(7).bytes();
    bytes.push(0);
    assert!(matches!(
        Model::from_bytes(&bytes),
        Err(FormatError::Inconsistent { .. })
    ));
}

#[test]
fn over_capacity_model_is_rejected_by_the_controller() {
    let bytes = hopper_like(8).bytes();
    let model = || Model::from_bytes(&bytes).unwrap();
    let err = |e: Result<(), Error>| e.unwrap_err();
    let obs = Controller::<'_, 8, 64, 8, 32, 8>::new(model(), 0).map(drop);
    assert_eq!(
        err(obs),
        Error::Capacity {
            what: "OBS",
            needed: 11,
            capacity: 8
        }
    );
    let hidden = Controller::<'_, 16, 16, 8, 32, 8>::new(model(), 0).map(drop);
    assert_eq!(
        err(hidden),
        Error::Capacity {
            what: "HIDDEN",
            needed: 32,
            capacity: 16
        }
    );
    let members = Controller::<'_, 16, 64, 4, 32, 8>::new(model(), 0).map(drop);
    assert_eq!(
        err(members),
        Error::Capacity {
            what: "MEMBERS",
            needed: 5,
            capacity: 4
        }
    );
    let candidates = Controller::<'_, 16, 64, 8, 8, 8>::new(model(), 0).map(drop);
    assert_eq!(
        err(candidates),
        Error::Capacity {
            what: "CANDIDATES",
            needed: 16,
            capacity: 8
        }
    );
    let actions = Controller::<'_, 16, 64, 8, 32, 2>::new(model(), 0).map(drop);
    assert_eq!(
        err(actions),
        Error::Capacity {
            what: "ACTIONS",
            needed: 3,
            capacity: 2
        }
    );
    assert!(Controller::<'_, 11, 32, 5, 16, 3>::new(model(), 0).is_ok());
}

#[test]
fn bad_observations_are_errors_not_actions() {
    let bytes = hopper_like(9).bytes();
    let mut c = Box::new(HostController::new(Model::from_bytes(&bytes).unwrap(), 0).unwrap());
    assert_eq!(
        c.act(&[0.0; 10], Mode::Mean).unwrap_err(),
        Error::ObservationLength {
            expected: 11,
            got: 10
        }
    );
    let mut obs = [0.0; 11];
    obs[4] = f32::NAN;
    assert_eq!(
        c.act(&obs, Mode::Bounded).unwrap_err(),
        Error::NonFiniteObservation
    );
    obs[4] = f32::INFINITY;
    assert_eq!(
        c.act(&obs, Mode::Mean).unwrap_err(),
        Error::NonFiniteObservation
    );
    // Huge but finite observations saturate the int8 input; the action stays finite.
    let action = c.act(&[1e30; 11], Mode::Bounded).unwrap();
    assert!(action.iter().all(|a| a.is_finite()));
}

#[test]
fn bounded_mode_without_ensemble_is_an_error() {
    let fixture = hopper_like(10);
    let spec = bex_core::export::ModelSpec {
        ensemble: None,
        ..fixture.spec()
    };
    let bytes = bex_core::export::build(&spec).unwrap().bytes;
    let model = Model::from_bytes(&bytes).unwrap();
    assert_eq!(model.members(), 0);
    let mut c = Box::new(HostController::new(model, 0).unwrap());
    assert!(c.act(&[0.0; 11], Mode::Mean).is_ok());
    assert_eq!(
        c.act(&[0.0; 11], Mode::Bounded).unwrap_err(),
        Error::NoEnsemble
    );
}

/// 100 000 inputs: random byte strings, and mutations of a valid file of this version or of
/// version 2 (bit flips, byte overwrites, truncations, insertions), half of them with the CRC recomputed so the postcard
/// decoder and the validator see them. Every one must be a model or an error; every model must
/// survive a tick.
#[test]
fn random_and_mutated_inputs_never_panic() {
    let fixture = bex_core::export::build(&bex_core::export::ModelSpec {
        ..common::Fixture::new(
            11,
            3,
            2,
            &[4, 4],
            2,
            bex_core::SelectionParams {
                candidates: 4,
                ..Default::default()
            },
        )
        .spec()
    })
    .unwrap()
    .bytes;
    // Every fourth mutation starts from the committed format version 2 file, which reads
    // through the version 2 layout (no weight widths).
    let v2 = std::fs::read(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/golden-v2.bexq"),
    )
    .expect("tests/fixtures/golden-v2.bexq");
    let mut rng = Rng::new(12);
    let mut accepted = 0;
    let mut input = Vec::with_capacity(fixture.len() + 64);
    for i in 0..100_000u32 {
        input.clear();
        if i % 10 == 0 {
            let len = rng.below(fixture.len() as u32 + 32) as usize;
            input.extend((0..len).map(|_| rng.next_u32() as u8));
            if len >= 4 && rng.below(2) == 0 {
                input[..4].copy_from_slice(b"BEXQ");
            }
        } else {
            input.extend_from_slice(if i % 4 == 3 { &v2 } else { &fixture });
            for _ in 0..=rng.below(4) {
                match rng.below(4) {
                    0 => {
                        let at = rng.below(input.len() as u32) as usize;
                        input[at] ^= 1 << rng.below(8);
                    }
                    1 => {
                        let at = rng.below(input.len() as u32) as usize;
                        input[at] = rng.next_u32() as u8;
                    }
                    2 => {
                        let len = rng.below(input.len() as u32 + 1) as usize;
                        input.truncate(len.max(1));
                    }
                    _ => {
                        let at = rng.below(input.len() as u32 + 1) as usize;
                        input.insert(at, rng.next_u32() as u8);
                    }
                }
            }
            if i % 2 == 1 && input.len() >= HEADER_LEN {
                let payload_len = (input.len() - HEADER_LEN) as u32;
                input[8..12].copy_from_slice(&payload_len.to_le_bytes());
                rewrite_crc(&mut input);
            }
        }
        if let Ok(model) = Model::from_bytes(&input) {
            accepted += 1;
            if let Ok(mut c) = Controller::<'_, 8, 16, 4, 8, 4>::new(model, 0) {
                let obs = [0.5; 8];
                let d = c.model().obs_dim();
                let _ = c.act(&obs[..d.min(8)], Mode::Mean);
                let _ = c.act(&obs[..d.min(8)], Mode::Bounded);
            }
        }
    }
    // Mutations that only touch weight bytes (and fix the CRC) leave a valid model: the
    // decoder must accept those, not just reject everything.
    assert!(
        accepted > 100,
        "only {accepted} mutated inputs were accepted"
    );
}

#[test]
fn the_unmeasured_build_writes_the_same_bytes() {
    for seed in [1, 2] {
        let fixture = hopper_like(seed);
        let spec = fixture.spec();
        let measured = bex_core::export::build(&spec).unwrap();
        assert!(!measured.report.layers.is_empty());
        assert_eq!(
            bex_core::export::build_unmeasured(&spec).unwrap(),
            measured.bytes
        );
    }
}
