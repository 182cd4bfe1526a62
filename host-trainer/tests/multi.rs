//! `bex train --seeds` (every algo): seed k of a K-seed process writes what a single run of seed k
//! writes, and a killed multi-seed process resumes exactly.
//!
//! Every seed keeps its own agent and computes with its single run's kernels, so "what a single run
//! writes" is bit for bit on every machine: every metrics column but the wall-clock rate and
//! every tensor of the final checkpoints.
mod common;

use std::path::Path;

use bex::config::{Algo, Config, Exploration, Layers, Normalisation};
use bex::run::{CheckpointFile, RunDir, load_run};
use bex::train::{Outcome, train, train_seeds};
use tch::{Device, Tensor};

/// Swimmer never terminates, so every seed's checkpoints fall on the same steps.
fn small(seed: u64) -> Config {
    Config {
        task: "Swimmer-v4".into(),
        seed,
        steps: 1_150,
        hidden: Layers(vec![32, 32]),
        batch_size: 32,
        eval_every: 250,
        eval_episodes: 1,
        checkpoint_every: 500,
        ..Config::default()
    }
}

fn create(dir: &Path, seeds: &[u64]) -> Vec<RunDir> {
    seeds
        .iter()
        .map(|&s| RunDir::create(&dir.join(format!("s{s}")), &small(s)).unwrap())
        .collect()
}

/// With a world model: tiny ensembles and few candidates, the normaliser refreshed before and
/// after the resume point.
fn with_model(seed: u64, algo: Algo) -> Config {
    Config {
        algo,
        members: 3,
        model_hidden: Layers(vec![16, 16]),
        model_batch_size: 16,
        normaliser_refresh_every: 200,
        candidates: 8,
        ..small(seed)
    }
}

/// The tensors of the final checkpoint pair that must match: the agent's and replay (`state` and
/// `metrics` hold the wall-clock rate), and every tensor of the ensemble's file.
fn final_checkpoint(dir: &Path) -> Vec<(String, Tensor)> {
    let run = RunDir::open(dir, None).unwrap();
    let path = run.latest_checkpoint().unwrap().unwrap();
    let file = CheckpointFile::read(&path, Device::Cpu).unwrap();
    assert!(file.get("state").is_some() && file.get("metrics").is_some());
    let mut tensors: Vec<(String, Tensor)> = [
        "actor",
        "critic",
        "critic_target",
        "actor_adam_m",
        "actor_adam_v",
        "critic_adam_m",
        "critic_adam_v",
        "replay",
    ]
    .iter()
    .map(|name| (name.to_string(), file.need(name).unwrap()))
    .collect();
    let model = run.model_checkpoint_path(load_run(dir, None).unwrap().step);
    if model.exists() {
        let mut named = Tensor::load_multi(&model).unwrap();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        tensors.extend(named.into_iter().map(|(n, t)| (format!("model/{n}"), t)));
    }
    tensors
}

/// Seed k of `seeds` trained in one process (uninterrupted, and killed at 1 100 steps and resumed
/// from the checkpoint at 1 000) equals a single run of seed k: every metrics column but the rate,
/// every tensor of the final checkpoints; and `bex train --resume` of one seed's multi-seed
/// checkpoint continues it as its single run does.
fn multi_seed_runs_equal_single_runs(
    name: &str,
    config: impl Fn(u64) -> Config,
    seeds: &[u64],
    workers: usize,
) {
    tch::set_num_threads(1);
    let root = common::scratch("multi", name);
    let create = |dir: &Path| -> Vec<RunDir> {
        seeds
            .iter()
            .map(|&s| RunDir::create(&dir.join(format!("s{s}")), &config(s)).unwrap())
            .collect()
    };

    let whole = root.join("whole");
    let outcomes = train_seeds(&create(&whole), &common::options(None), workers).unwrap();
    assert!(
        outcomes
            .iter()
            .all(|o| matches!(o, Outcome::Finished { step: 1_150, .. }))
    );

    let killed = root.join("killed");
    let outcomes = train_seeds(&create(&killed), &common::options(Some(1_100)), workers).unwrap();
    assert!(
        outcomes
            .iter()
            .all(|o| *o == Outcome::Stopped { step: 1_100 })
    );
    // One seed's run, as the kill left it, resumed alone by the single-run trainer.
    let alone = root.join(format!("alone-s{}", seeds[0]));
    copy_dir(&killed.join(format!("s{}", seeds[0])), &alone);
    train(&RunDir::open(&alone, None).unwrap(), &common::options(None)).unwrap();
    let reopened: Vec<RunDir> = seeds
        .iter()
        .map(|s| RunDir::open(&killed.join(format!("s{s}")), None).unwrap())
        .collect();
    train_seeds(&reopened, &common::options(None), workers).unwrap();
    drop(reopened);

    for &seed in seeds {
        let single = root.join(format!("single-s{seed}"));
        let run = RunDir::create(&single, &config(seed)).unwrap();
        train(&run, &common::options(None)).unwrap();
        drop(run);
        let expected = common::curve(&single);
        assert_eq!(expected.len(), 4);
        let algo = config(seed).algo;
        if algo != Algo::Sac {
            // The rows check the model's loss and the selection's diagnostics too.
            let selects = algo.exploration() != Exploration::Policy;
            assert!(
                expected
                    .iter()
                    .all(|r| r.model_loss.is_some() && r.u_percentile.is_some() == selects)
            );
        }
        let expected_tensors = final_checkpoint(&single);
        let mut dirs = vec![
            whole.join(format!("s{seed}")),
            killed.join(format!("s{seed}")),
        ];
        if seed == seeds[0] {
            dirs.push(alone.clone());
        }
        for dir in dirs {
            assert_eq!(
                common::curve(&dir),
                expected,
                "seed {seed}: {}",
                dir.display()
            );
            assert_eq!(load_run(&dir, None).unwrap().step, 1_150);
            let got = final_checkpoint(&dir);
            assert_eq!(got.len(), expected_tensors.len(), "{}", dir.display());
            for ((name, x), (got_name, y)) in expected_tensors.iter().zip(&got) {
                assert_eq!(name, got_name);
                assert!(x.equal(y), "seed {seed}: `{name}` of {}", dir.display());
            }
        }
    }
    std::fs::remove_dir_all(&root).unwrap();
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let path = entry.unwrap().path();
        let target = to.join(path.file_name().unwrap());
        if path.is_dir() {
            copy_dir(&path, &target);
        } else {
            std::fs::copy(&path, &target).unwrap();
        }
    }
}

#[test]
fn sac_seeds_of_one_process_equal_their_single_runs_and_resume_exactly() {
    multi_seed_runs_equal_single_runs("sac", small, &[3, 8], 1);
}

#[test]
fn sac_be_seeds_of_one_process_equal_their_single_runs_and_resume_exactly() {
    multi_seed_runs_equal_single_runs("be", |s| with_model(s, Algo::SacBe), &[3, 8], 1);
}

#[test]
fn sac_be_z_score_single_draw_seeds_equal_their_single_runs() {
    let config = |s| Config {
        normalisation: Normalisation::ZScore,
        draws: 1,
        ..with_model(s, Algo::SacBe)
    };
    multi_seed_runs_equal_single_runs("be-z1", config, &[5, 6], 1);
}

#[test]
fn sac_qu_seeds_of_one_process_equal_their_single_runs_and_resume_exactly() {
    // Two model steps per env step: the ensemble's steps run in a loop too.
    let config = |s| Config {
        model_updates_per_step: 2,
        ..with_model(s, Algo::SacQu)
    };
    multi_seed_runs_equal_single_runs("qu", config, &[3, 8], 1);
}

/// `--threads 2` with three seeds: two groups ([3, 8] and [9]) on two threads, each seed still its
/// single run.
#[test]
fn sac_be_seeds_in_two_groups_on_two_threads_equal_their_single_runs_and_resume_exactly() {
    multi_seed_runs_equal_single_runs("be-groups", |s| with_model(s, Algo::SacBe), &[3, 8, 9], 2);
}

/// Value expansion trains with `--seeds` too.
#[test]
fn sac_mve_seeds_of_one_process_equal_their_single_runs_and_resume_exactly() {
    multi_seed_runs_equal_single_runs("mve", |s| with_model(s, Algo::SacMve), &[3, 8], 1);
}

#[test]
fn seeds_with_different_configs_are_refused() {
    let root = common::scratch("multi", "refused");
    let mut runs = create(&root, &[1]);
    let other = Config {
        batch_size: 16,
        ..small(2)
    };
    runs.push(RunDir::create(&root.join("s2"), &other).unwrap());
    // Two workers would train the two in separate groups: the check spans the groups.
    let err = train_seeds(&runs, &common::options(None), 2)
        .unwrap_err()
        .to_string();
    assert!(err.contains("batch_size"), "{err}");
    std::fs::remove_dir_all(&root).unwrap();
}
