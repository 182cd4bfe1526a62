//! Runs on disk: a killed and resumed run equals an uninterrupted one; run directories are never
//! silently reused, never shared, and a corrupt checkpoint is an error, not a panic.
mod common;

use bex::config::{Algo, Config, Layers};
use bex::run::{RunDir, RunError, load_run};
use bex::train::{Outcome, train};

fn small() -> Config {
    Config {
        task: "InvertedPendulum-v4".into(),
        seed: 11,
        steps: 1_500,
        hidden: Layers(vec![32, 32]),
        batch_size: 64,
        eval_every: 500,
        eval_episodes: 2,
        checkpoint_every: 300,
        ..Config::default()
    }
}

/// Trains `config` once straight through and once killed at `kill_at` and resumed; both must
/// write the same curve and end with the same actor.
fn assert_resume_is_exact(name: &str, config: &Config, kill_at: u64) {
    tch::set_num_threads(1);
    let root = common::scratch("resume", name);
    let whole = root.join("whole");
    let run = RunDir::create(&whole, config).unwrap();
    assert!(matches!(
        train(&run, &common::options(None)).unwrap(),
        Outcome::Finished { .. }
    ));
    drop(run);

    // Stop mid-way without a final checkpoint (as a kill would), then resume.
    let killed = root.join("killed");
    let run = RunDir::create(&killed, config).unwrap();
    assert_eq!(
        train(&run, &common::options(Some(kill_at))).unwrap(),
        Outcome::Stopped { step: kill_at }
    );
    assert!(!run.is_done());
    drop(run);
    let run = RunDir::open(&killed, Some(config)).unwrap();
    assert!(matches!(
        train(&run, &common::options(None)).unwrap(),
        Outcome::Finished { .. }
    ));
    assert!(run.is_done());
    assert_eq!(
        train(&run, &common::options(None)).unwrap(),
        Outcome::AlreadyDone
    );
    drop(run);

    let expected = common::curve(&whole);
    assert_eq!(expected.len() as u64, config.steps / config.eval_every);
    assert_eq!(common::curve(&killed), expected);
    let (a, b) = (
        load_run(&whole, None).unwrap(),
        load_run(&killed, None).unwrap(),
    );
    assert_eq!((a.step, b.step), (config.steps, config.steps));
    assert!(a.actor.net.params.flat().equal(b.actor.net.params.flat()));
    assert_eq!(a.states.size()[0] as u64, config.steps);
    assert_eq!(a.ensemble.is_some(), config.algo.uses_model());
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn killed_and_resumed_run_matches_an_uninterrupted_one() {
    assert_resume_is_exact("sac", &small(), 1_130);
}

#[test]
fn killed_and_resumed_model_based_run_matches_an_uninterrupted_one() {
    let config = Config {
        algo: Algo::SacMveBe,
        steps: 900,
        eval_every: 300,
        members: 3,
        model_hidden: Layers(vec![16, 16]),
        model_batch_size: 32,
        candidates: 8,
        normaliser_refresh_every: 200,
        ..small()
    };
    assert_resume_is_exact("mve-be", &config, 640);
}

/// Every algo, rule and flag that draws random numbers: resume equality holds for each, so each
/// run is a function of its config and seed (the ensemble's initialisation, MVE's members and
/// sampled transitions included).
#[test]
fn every_algo_and_random_flag_resumes_exactly() {
    use bex::config::{Normalisation, RolloutModel, Selection};
    let tiny = Config {
        steps: 600,
        eval_every: 200,
        checkpoint_every: 150,
        hidden: Layers(vec![16, 16]),
        batch_size: 32,
        members: 3,
        model_hidden: Layers(vec![16]),
        model_batch_size: 32,
        candidates: 8,
        normaliser_refresh_every: 100,
        ..small()
    };
    let cases = [
        (
            "be",
            Config {
                algo: Algo::SacBe,
                ..tiny.clone()
            },
        ),
        (
            "be-authors",
            Config {
                algo: Algo::SacBe,
                selection: Selection::Authors,
                ..tiny.clone()
            },
        ),
        (
            "be-zscore",
            Config {
                algo: Algo::SacBe,
                normalisation: Normalisation::ZScore,
                draws: 1,
                ..tiny.clone()
            },
        ),
        (
            "qu",
            Config {
                algo: Algo::SacQu,
                ..tiny.clone()
            },
        ),
        (
            "mve-sampled-tdk",
            Config {
                algo: Algo::SacMve,
                sample_transitions: true,
                mve_td_k: true,
                ..tiny.clone()
            },
        ),
        (
            "mve-qu-mean-without-tdk",
            Config {
                algo: Algo::SacMveQu,
                rollout_model: RolloutModel::EnsembleMean,
                mve_td_k: false,
                ..tiny.clone()
            },
        ),
    ];
    for (name, config) in &cases {
        assert_resume_is_exact(name, config, 410);
    }
}

#[test]
fn a_status_probe_holding_the_lock_briefly_does_not_fail_a_starting_trainer() {
    use std::os::fd::AsRawFd;
    let root = common::scratch("resume", "probe");
    let dir = root.join("run");
    drop(RunDir::create(&dir, &small()).unwrap());
    // What `bex sweep status` does, but held for 50 ms instead of microseconds.
    let probe = std::fs::File::open(dir.join("LOCK")).unwrap();
    // SAFETY: flock on a descriptor this test owns.
    assert_eq!(
        unsafe { libc::flock(probe.as_raw_fd(), libc::LOCK_SH | libc::LOCK_NB) },
        0
    );
    let release = std::thread::spawn(move || {
        std::thread::sleep(std::time::Duration::from_millis(50));
        drop(probe);
    });
    assert!(RunDir::open(&dir, None).is_ok());
    release.join().unwrap();
}

#[test]
fn existing_run_directory_is_never_reused_or_shared() {
    let root = common::scratch("resume", "guard");
    let dir = root.join("run");
    let config = small();
    let run = RunDir::create(&dir, &config).unwrap();
    assert!(matches!(
        RunDir::create(&dir, &config),
        Err(RunError::Exists(_))
    ));
    assert!(matches!(RunDir::open(&dir, None), Err(RunError::InUse(_))));
    drop(run);
    let other = Config {
        gamma: 0.9,
        ..small()
    };
    let err = RunDir::open(&dir, Some(&other)).err().unwrap();
    assert!(err.to_string().contains("gamma"), "{err}");
    assert!(RunDir::open(&dir, Some(&config)).is_ok());
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn corrupt_checkpoint_is_a_clear_error() {
    let root = common::scratch("resume", "corrupt");
    let dir = root.join("run");
    let run = RunDir::create(&dir, &small()).unwrap();
    std::fs::write(run.checkpoint_path(300), b"not a checkpoint").unwrap();
    let err = train(&run, &common::options(None)).unwrap_err();
    assert!(err.to_string().contains("corrupt"), "{err}");
    assert!(load_run(&dir, None).is_err());
    assert!(!run.is_done());
    std::fs::remove_dir_all(&root).unwrap();
}
