//! `bex train --seeds`: seed k of a K-seed process writes what a single run of seed k writes, and
//! a killed multi-seed process resumes exactly.
use std::path::{Path, PathBuf};

use bex::config::{Config, Layers};
use bex::metrics;
use bex::multi::train_seeds;
use bex::run::{CheckpointFile, RunDir, load_run};
use bex::train::{Options, Outcome, Progress, train};
use tch::Device;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("bex-multi-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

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

fn options(stop_after: Option<u64>) -> Options {
    Options {
        device: Device::Cpu,
        progress: Progress::Silent,
        stop_after,
    }
}

/// Every metrics column except the wall-clock rate.
fn curve(dir: &Path) -> Vec<metrics::Row> {
    metrics::read(&dir.join("metrics.csv"))
        .unwrap()
        .into_iter()
        .map(|row| metrics::Row {
            steps_per_s: 0.0,
            ..row
        })
        .collect()
}

fn create(dir: &Path, seeds: &[u64]) -> Vec<RunDir> {
    seeds
        .iter()
        .map(|&s| RunDir::create(&dir.join(format!("s{s}")), &small(s)).unwrap())
        .collect()
}

#[test]
fn each_seed_of_a_multi_seed_process_equals_its_single_run_and_resumes_exactly() {
    tch::set_num_threads(1);
    let root = scratch("equal");
    let seeds = [3, 8];

    let whole = root.join("whole");
    let outcomes = train_seeds(create(&whole, &seeds), &options(None)).unwrap();
    assert!(
        outcomes
            .iter()
            .all(|o| matches!(o, Outcome::Finished { step: 1_150, .. }))
    );

    // Killed after 1 100 steps (last checkpoint at the episode end at 1 000), then resumed.
    let killed = root.join("killed");
    let outcomes = train_seeds(create(&killed, &seeds), &options(Some(1_100))).unwrap();
    assert!(
        outcomes
            .iter()
            .all(|o| *o == Outcome::Stopped { step: 1_100 })
    );
    let reopened: Vec<RunDir> = seeds
        .iter()
        .map(|s| RunDir::open(&killed.join(format!("s{s}")), None).unwrap())
        .collect();
    train_seeds(reopened, &options(None)).unwrap();

    for &seed in &seeds {
        let single = root.join(format!("single-s{seed}"));
        let run = RunDir::create(&single, &small(seed)).unwrap();
        train(&run, &options(None)).unwrap();
        drop(run);
        let name = format!("s{seed}");
        let expected = curve(&single);
        assert_eq!(expected.len(), 4);
        assert_eq!(curve(&whole.join(&name)), expected, "seed {seed}: metrics");
        assert_eq!(curve(&killed.join(&name)), expected, "seed {seed}: resumed");
        let a = load_run(&single, None).unwrap();
        let last = |dir: &Path| {
            let path = RunDir::open(dir, None)
                .unwrap()
                .latest_checkpoint()
                .unwrap();
            CheckpointFile::read(&path.unwrap(), Device::Cpu).unwrap()
        };
        let expected_file = last(&single);
        for multi in [whole.join(&name), killed.join(&name)] {
            let b = load_run(&multi, None).unwrap();
            assert_eq!(b.step, 1_150);
            // Every tensor of the final checkpoint; `state` and `metrics` hold the wall-clock rate.
            let file = last(&multi);
            for tensor in [
                "actor",
                "critic",
                "critic_target",
                "actor_adam_m",
                "actor_adam_v",
                "critic_adam_m",
                "critic_adam_v",
                "replay",
            ] {
                let (x, y) = (
                    expected_file.need(tensor).unwrap(),
                    file.need(tensor).unwrap(),
                );
                assert!(
                    x.equal(&y),
                    "seed {seed}: `{tensor}` of {}",
                    multi.display()
                );
            }
            assert!(file.get("state").is_some() && file.get("metrics").is_some());
            assert!(
                a.actor.net.params.flat().equal(b.actor.net.params.flat()),
                "seed {seed}: final actor of {}",
                multi.display()
            );
        }
    }
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn seeds_with_different_configs_or_algos_are_refused() {
    let root = scratch("refused");
    let mut runs = create(&root, &[1]);
    let other = Config {
        batch_size: 16,
        ..small(2)
    };
    runs.push(RunDir::create(&root.join("s2"), &other).unwrap());
    let err = train_seeds(runs, &options(None)).unwrap_err().to_string();
    assert!(err.contains("batch_size"), "{err}");
    let be = Config {
        algo: bex::config::Algo::SacBe,
        ..small(4)
    };
    let runs = vec![RunDir::create(&root.join("be"), &be).unwrap()];
    let err = train_seeds(runs, &options(None)).unwrap_err().to_string();
    assert!(err.contains("sac"), "{err}");
    std::fs::remove_dir_all(&root).unwrap();
}
