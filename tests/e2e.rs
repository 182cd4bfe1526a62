//! End to end across the crates: train a tiny policy -> `bex export` -> firmware-sim in closed
//! loop with MuJoCo, natively and on the emulated Cortex-M4 (processor in the loop, which needs
//! `qemu-system-arm` and the thumbv7em-none-eabihf target: `scripts/setup.sh` installs both).
//!
//! One SAC+BE run is trained per test binary (InvertedPendulum-v4, 300 steps, a 32-32 actor and
//! two 16-16 world models, seconds) and shared by the tests; what they check is the pipeline,
//! not the policy's skill.

use bex::config::{Algo, Config, Layers};
use bex::export::{
    ExportOptions, Exported, export, float_policy_path, parts_from_run, write_atomic,
};
use bex::run::RunDir;
use bex::train::{Options, Outcome, Progress, train};
use clap::Parser;
use firmware_sim::{Args, ExitCode, SimError};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const TASK: &str = "InvertedPendulum-v4";
/// InvertedPendulum's actuator range is [-3, 3].
const ACTION_RANGE: f32 = 6.0;
/// The claim: the int8 controller's deterministic action is within 1% of the action range of
/// the float actor's, on the same observations.
const ACTION_BOUND: f32 = 0.01 * ACTION_RANGE;

struct Trained {
    model: PathBuf,
    exported: Exported,
}

/// The shared run and its export (trained on first use).
fn trained() -> &'static Trained {
    static TRAINED: OnceLock<Trained> = OnceLock::new();
    TRAINED.get_or_init(|| {
        let root =
            Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("e2e-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let config = Config {
            task: TASK.into(),
            algo: Algo::SacBe,
            seed: 0,
            steps: 300,
            hidden: Layers(vec![32, 32]),
            batch_size: 32,
            eval_every: 300,
            eval_episodes: 1,
            checkpoint_every: 300,
            members: 2,
            model_hidden: Layers(vec![16, 16]),
            model_batch_size: 32,
            candidates: 8,
            ..Config::default()
        };
        let run = root.join("run");
        let dir = RunDir::create(&run, &config).unwrap();
        let options = Options::new(tch::Device::Cpu, Progress::Silent, None);
        assert!(matches!(
            train(&dir, &options).unwrap(),
            Outcome::Finished { step: 300, .. }
        ));
        let parts = parts_from_run(&run, None, false).unwrap();
        let exported = export(&parts, &ExportOptions::default()).unwrap();
        let model = root.join("policy.bexq");
        write_atomic(&model, &exported.bytes).unwrap();
        write_atomic(
            &float_policy_path(&model),
            &exported.float_policy.to_bytes(),
        )
        .unwrap();
        Trained { model, exported }
    })
}

fn args(extra: &[&str]) -> Args {
    let model = trained().model.to_str().unwrap().to_string();
    let mut argv = vec!["firmware-sim".to_string(), "--model".into(), model];
    argv.extend(extra.iter().map(|s| s.to_string()));
    Args::try_parse_from(argv).unwrap()
}

/// A copy of the exported file, damaged by `damage`, and the simulation's verdict on it.
fn run_damaged(name: &str, damage: impl FnOnce(&mut Vec<u8>)) -> SimError {
    let mut bytes = trained().exported.bytes.clone();
    damage(&mut bytes);
    let path = trained().model.with_file_name(name);
    std::fs::write(&path, &bytes).unwrap();
    let mut a = args(&["--max-steps", "5"]);
    a.model = path;
    firmware_sim::run(&a).expect_err("a damaged file must be rejected")
}

#[test]
fn tiny_policy_trains_exports_and_runs_in_closed_loop() {
    // `--compare` alone reads policy.bexf, beside the weights file.
    let report = firmware_sim::run(&args(&["--episodes", "2", "--compare"])).unwrap();
    assert_eq!(report.task.id, TASK);
    assert_eq!(report.episodes.len(), 2);
    let ticks: usize = report.episodes.iter().map(|e| e.steps).sum();
    assert_eq!(report.native.latency_us.count, ticks);
    assert!(
        report
            .episodes
            .iter()
            .all(|e| e.steps >= 1 && e.float_return.is_some())
    );
    assert_eq!(report.verdict().code, ExitCode::Ok);
}

#[test]
fn quantised_actions_stay_within_one_percent_of_the_action_range_of_the_float_actors() {
    // Held-out replay states, measured by the exporter ...
    let held_out = &trained().exported.held_out;
    assert!(held_out.samples > 0);
    assert!(
        held_out.action_max_abs_error <= ACTION_BOUND,
        "{held_out:?}"
    );
    // ... and every observation of a closed-loop episode, measured by firmware-sim.
    let float = float_policy_path(&trained().model);
    let report = firmware_sim::run(&args(&["--compare", float.to_str().unwrap()])).unwrap();
    let float = report.float.unwrap();
    assert!(float.ticks >= 1);
    assert!(
        float.action_diff_max <= f64::from(ACTION_BOUND),
        "{float:?}"
    );
}

#[test]
fn export_keeps_the_ensemble_and_the_runs_selection() {
    let e = &trained().exported;
    assert_eq!(
        (e.members, e.ensemble_hidden.as_slice()),
        (2, &[16, 16][..])
    );
    // N as the run set it, S, T and the normalisation the trainer's defaults, the draws by the
    // exporter's default sampler (the Gumbel race; the trainer draws by inverse CDF).
    let run = Config {
        candidates: 8,
        ..Config::default()
    };
    let expected = bex_core::SelectionParams {
        sampler: bex::config::Sampler::default().into(),
        ..run.selection_params()
    };
    assert_eq!(e.selection, expected);
    assert_eq!(e.selection.sampler, bex_core::Sampler::Gumbel);
    assert_eq!(e.selection.candidates, 8);
}

#[test]
fn bounded_mode_runs_in_closed_loop() {
    let report = firmware_sim::run(&args(&["--mode", "bounded", "--episodes", "2"])).unwrap();
    assert_eq!(report.model.members, 2);
    assert!(report.episodes.iter().all(|e| e.steps >= 1));
    assert_eq!(report.verdict().code, ExitCode::Ok);
}

#[test]
fn emulated_firmware_returns_equal_the_native_ones() {
    let report =
        firmware_sim::run(&args(&["--episodes", "2", "--mode", "bounded", "--pil"])).unwrap();
    let pil = report.pil.as_ref().unwrap();
    assert!(pil.returns_equal && pil.action_mismatches == 0, "{pil:?}");
    for episode in &report.episodes {
        assert_eq!(episode.pil_return, Some(episode.ret));
    }
    assert!(pil.instructions.p50 > 0.0);
    assert_eq!(report.verdict().code, ExitCode::Ok);
}

#[test]
fn truncated_file_is_rejected_as_invalid() {
    let error = run_damaged("truncated.bexq", |b| b.truncate(b.len() - 7));
    assert_eq!(error.exit_code(), ExitCode::InvalidModel);
    assert!(error.to_string().contains("truncated"), "{error}");
}

#[test]
fn bit_flipped_file_is_rejected_as_corrupt() {
    let error = run_damaged("flipped.bexq", |b| {
        let last = b.len() - 1;
        b[last] ^= 0x01;
    });
    assert_eq!(error.exit_code(), ExitCode::InvalidModel);
    assert!(error.to_string().contains("CRC"), "{error}");
}

#[test]
fn wrong_version_file_is_rejected_with_its_version() {
    let error = run_damaged("version.bexq", |b| {
        b[4..6].copy_from_slice(&99u16.to_le_bytes())
    });
    assert_eq!(error.exit_code(), ExitCode::InvalidModel);
    assert!(error.to_string().contains("format version 99"), "{error}");
}

#[test]
fn model_for_another_tasks_dims_is_rejected() {
    let error = firmware_sim::run(&args(&["--task", "Hopper-v4"]))
        .expect_err("4 observations cannot drive Hopper");
    assert_eq!(error.exit_code(), ExitCode::TaskMismatch);
    let message = error.to_string();
    assert!(
        message.contains("does not fit Hopper-v4") && message.contains("4 observations"),
        "{message}"
    );
}
