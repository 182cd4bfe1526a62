//! `bex train --seeds` (`sac`, `sac-be`, `sac-qu`): seed k of a K-seed process writes what a single
//! run of seed k writes, and a killed multi-seed process resumes exactly.
//!
//! "What a single run writes" is bit for bit where libtorch's batched matmul rounds a batch of
//! 2K matrices as it rounds each of them in a batch of 2 (measured: this libtorch's MKL on an
//! Intel Xeon, AVX-512). Where it does not (MKL on an AMD EPYC, AVX2: the first row differs from
//! the 8th significant digit), the two runs start apart by rounding and then diverge as two seeds
//! do; there the first training window's losses and diagnostics must agree to a relative 1e-6
//! and the multi-seed runs must still equal each other (killed and resumed against
//! uninterrupted) bit for bit. [`batched_matmul_rounds_alike`] tells which case this machine is.
mod common;

use std::path::Path;

use bex::config::{Algo, Config, Layers, Normalisation};
use bex::multi::train_seeds;
use bex::run::{CheckpointFile, RunDir, load_run};
use bex::train::{Outcome, train};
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
    let outcomes = train_seeds(create(&whole), &common::options(None), workers).unwrap();
    assert!(
        outcomes
            .iter()
            .all(|o| matches!(o, Outcome::Finished { step: 1_150, .. }))
    );

    let killed = root.join("killed");
    let outcomes = train_seeds(create(&killed), &common::options(Some(1_100)), workers).unwrap();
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
    train_seeds(reopened, &common::options(None), workers).unwrap();

    let exact = batched_matmul_rounds_alike();
    for &seed in seeds {
        let single = root.join(format!("single-s{seed}"));
        let run = RunDir::create(&single, &config(seed)).unwrap();
        train(&run, &common::options(None)).unwrap();
        drop(run);
        let mut expected = common::curve(&single);
        assert_eq!(expected.len(), 4);
        if config(seed).algo != Algo::Sac {
            // The rows check the model's loss and the selection's diagnostics too.
            assert!(
                expected
                    .iter()
                    .all(|r| r.model_loss.is_some() && r.u_percentile.is_some())
            );
        }
        let mut expected_tensors = final_checkpoint(&single);
        let mut dirs = vec![
            whole.join(format!("s{seed}")),
            killed.join(format!("s{seed}")),
        ];
        if seed == seeds[0] {
            dirs.push(alone.clone());
        }
        if !exact {
            // The single run starts where the stacked one does, to rounding; from then on the
            // uninterrupted multi-seed run is the reference (every row of `alone` was written
            // by the multi-seed process before the kill, its last 50 steps ran alone).
            let whole_rows = common::curve(&dirs[0]);
            assert_first_window_close(&whole_rows[0], &expected[0], seed);
            expected = whole_rows;
            expected_tensors = final_checkpoint(&dirs[0]);
            if seed == seeds[0] {
                dirs.retain(|d| *d != alone);
                let rows = common::curve(&alone);
                assert_eq!(rows, expected, "seed {seed}: {}", alone.display());
            }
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

/// Whether this machine's batched matmul rounds a stack as the single run's kernels round its
/// parts, forward and backward: an actor layer (a stack of two seeds' `baddbmm` against each
/// seed's `linear`) and a critic layer (a stack of four against two stacks of two, a two-seed
/// process's critics against a single run's twin critics).
fn batched_matmul_rounds_alike() -> bool {
    let mut rng = bex::nn::rng(11, 0);
    let mut draw = |shape: &[i64]| {
        let n = shape.iter().product::<i64>() as usize;
        bex::nn::normal(&mut rng, n, 1, Device::Cpu).view(shape)
    };
    // out = f(x, w, b) and d(sum(out * g))/d(w, b, x), every input a fresh leaf.
    let with_grads = |f: &dyn Fn(&Tensor, &Tensor, &Tensor) -> Tensor,
                      x: &Tensor,
                      w: &Tensor,
                      b: &Tensor,
                      g: &Tensor|
     -> Vec<Tensor> {
        let leaf = |t: &Tensor| t.detach().copy().set_requires_grad(true);
        let (x, w, b) = (leaf(x), leaf(w), leaf(b));
        let out = f(&x, &w, &b);
        let grads = Tensor::run_backward(
            &[(&out * g).sum(tch::Kind::Float)],
            &[&x, &w, &b],
            false,
            false,
        );
        std::iter::once(out.detach()).chain(grads).collect()
    };
    // Element for element, whatever the shapes (a stacked bias gradient is `[1, out]`, a
    // single one `[out]`).
    let same = |a: Vec<Tensor>, b: Vec<Tensor>| {
        a.len() == b.len()
            && a.iter()
                .zip(&b)
                .all(|(a, b)| a.flatten(0, -1).equal(&b.flatten(0, -1)))
    };

    // Actor layer: two seeds, [B, in] = [32, 8] -> 32, weights [out, in].
    let (x, w, b, g) = (
        draw(&[2, 32, 8]),
        draw(&[2, 32, 8]),
        draw(&[2, 1, 32]),
        draw(&[2, 32, 32]),
    );
    let stacked = with_grads(
        &|x, w, b| b.baddbmm(x, &w.transpose(1, 2), 1, 1),
        &x,
        &w,
        &b,
        &g,
    );
    let actor_alike = (0..2).all(|k| {
        let single = with_grads(
            &|x, w, b| x.linear(w, Some(b)),
            &x.get(k),
            &w.get(k),
            &b.get(k).view([-1]),
            &g.get(k),
        );
        same(stacked.iter().map(|t| t.get(k)).collect(), single)
    });

    // Critic layer: [4, 32, 10] -> 32 against two stacks of two, weights [in, out].
    let (x, w, b, g) = (
        draw(&[4, 32, 10]),
        draw(&[4, 10, 32]),
        draw(&[4, 1, 32]),
        draw(&[4, 32, 32]),
    );
    let layer = |x: &Tensor, w: &Tensor, b: &Tensor| b.baddbmm(x, w, 1, 1);
    let stacked = with_grads(&layer, &x, &w, &b, &g);
    let critic_alike = [0, 2].iter().all(|&k| {
        let part = |t: &Tensor| t.narrow(0, k, 2);
        let pair = with_grads(&layer, &part(&x), &part(&w), &part(&b), &part(&g));
        same(stacked.iter().map(part).collect(), pair)
    });
    actor_alike && critic_alike
}

/// The first training window of a multi-seed run and of the single run agree to rounding: every
/// loss and selection diagnostic to a relative 1e-6 (the evaluation return is left out: a
/// 1 000-step episode of a chaotic system amplifies a last-digit difference in the policy).
fn assert_first_window_close(multi: &bex::metrics::Row, single: &bex::metrics::Row, seed: u64) {
    let pairs = [
        ("critic_loss", multi.critic_loss, single.critic_loss),
        ("actor_loss", multi.actor_loss, single.actor_loss),
        ("alpha", multi.alpha, single.alpha),
        ("alpha_loss", multi.alpha_loss, single.alpha_loss),
        ("model_loss", multi.model_loss, single.model_loss),
        ("u_percentile", multi.u_percentile, single.u_percentile),
        (
            "executed_distance",
            multi.executed_distance,
            single.executed_distance,
        ),
        (
            "policy_distance",
            multi.policy_distance,
            single.policy_distance,
        ),
        ("u_visited", multi.u_visited, single.u_visited),
    ];
    assert_eq!(multi.step, single.step);
    for (name, m, s) in pairs {
        match (m, s) {
            (Some(m), Some(s)) => assert!(
                (m - s).abs() <= 1e-6 * s.abs().max(1e-3),
                "seed {seed}: first window's {name}: {m} (multi-seed) against {s} (single run)"
            ),
            (None, None) => {}
            _ => panic!("seed {seed}: {name} is in one run's first row only"),
        }
    }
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
    // Two model steps per env step: the stacked ensemble's step runs in a loop too.
    let config = |s| Config {
        model_updates_per_step: 2,
        ..with_model(s, Algo::SacQu)
    };
    multi_seed_runs_equal_single_runs("qu", config, &[3, 8], 1);
}

/// `--threads 2` with three seeds: two groups ([3, 8] and [9]) on two threads, each seed still its
/// single run (and a group of one is a stack of one).
#[test]
fn sac_be_seeds_in_two_groups_on_two_threads_equal_their_single_runs_and_resume_exactly() {
    multi_seed_runs_equal_single_runs("be-groups", |s| with_model(s, Algo::SacBe), &[3, 8, 9], 2);
}

#[test]
fn seeds_with_different_configs_or_algos_are_refused() {
    let root = common::scratch("multi", "refused");
    let mut runs = create(&root, &[1]);
    let other = Config {
        batch_size: 16,
        ..small(2)
    };
    runs.push(RunDir::create(&root.join("s2"), &other).unwrap());
    // Two workers would train the two in separate groups: the check spans the groups.
    let err = train_seeds(runs, &common::options(None), 2)
        .unwrap_err()
        .to_string();
    assert!(err.contains("batch_size"), "{err}");
    let mve = Config {
        algo: Algo::SacMve,
        ..small(4)
    };
    let runs = vec![RunDir::create(&root.join("mve"), &mve).unwrap()];
    let err = train_seeds(runs, &common::options(None), 1)
        .unwrap_err()
        .to_string();
    assert!(err.contains("sac-mve one seed per process"), "{err}");
    std::fs::remove_dir_all(&root).unwrap();
}
