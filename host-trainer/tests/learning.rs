//! SAC learns: InvertedPendulum-v4, 30 000 steps, three seeds fixed before looking at results.
//!
//! SAC is bimodal on this task (Stable-Baselines3's SAC solved it by 15 000 steps for 3 of 4 seeds
//! here), so one seed is a coin toss; two of three reaching 900 is the claim. The networks are the
//! demo's (64-64, α starting at 0.1), a thirteenth of the multiply-adds of SB3's 256-256: on an
//! AMD EPYC seeds 1 and 3 evaluate at 1000 from step 20 000 on (about 300 at 18 000) and seed 2
//! reaches 1000 at 30 000, so the claim has a seed to spare. (With SB3's 256-256 and α = 1 at 20 000 steps the
//! test took six times as long, most of the suite's time.)
use bex::config::{Config, Layers};
use bex::metrics;
use bex::run::RunDir;
use bex::train::{Options, Outcome, Progress, train};
use tch::Device;

const SEEDS: [u64; 3] = [1, 2, 3];

/// The best deterministic evaluation mean of one run.
fn best_evaluation(seed: u64, root: &std::path::Path) -> f64 {
    let config = Config {
        task: "InvertedPendulum-v4".into(),
        seed,
        steps: 30_000,
        eval_every: 2_000,
        checkpoint_every: 30_000,
        hidden: Layers(vec![64, 64]),
        initial_alpha: 0.1,
        ..Config::default()
    };
    let dir = root.join(format!("seed-{seed}"));
    let run = RunDir::create(&dir, &config).unwrap();
    let options = Options::new(Device::Cpu, Progress::Silent, None);
    assert!(matches!(
        train(&run, &options).unwrap(),
        Outcome::Finished { step: 30_000, .. }
    ));
    let rows = metrics::read(&dir.join("metrics.csv")).unwrap();
    assert_eq!(rows.len(), 15);
    rows.iter()
        .map(|r| r.eval_return_mean)
        .fold(f64::NEG_INFINITY, f64::max)
}

#[test]
fn sac_balances_the_inverted_pendulum_for_two_of_three_seeds() {
    tch::set_num_threads(1);
    let root = std::env::temp_dir().join(format!("bex-learning-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let best: Vec<f64> = std::thread::scope(|s| {
        let handles: Vec<_> = SEEDS
            .iter()
            .map(|&seed| {
                s.spawn({
                    let root = root.clone();
                    move || best_evaluation(seed, &root)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    std::fs::remove_dir_all(&root).unwrap();
    let solved = best.iter().filter(|&&r| r >= 900.0).count();
    assert!(solved >= 2, "best evaluation per seed {SEEDS:?}: {best:?}");
}
