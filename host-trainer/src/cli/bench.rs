//! `bex bench`: throughput measurements, printed as tables.
//!
//! `bex bench env` measures every task's steps per second (random actions, resets included, as a
//! training loop drives it) next to bare MuJoCo stepping (`mj_step` x frame_skip) of the same
//! model along the same trajectory, so the ratio is the task code's overhead over the physics.
use crate::tasks::{self, BarePhysics, Task};
use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use std::time::{Duration, Instant};

#[derive(clap::Subcommand)]
pub enum Bench {
    /// Steps per second of every task next to bare MuJoCo stepping of its model.
    Env(EnvArgs),
    /// Environment steps per second of each algo's training loop (one update per step).
    Train(super::bench_train::TrainArgs),
}

#[derive(clap::Args)]
pub struct EnvArgs {
    /// Task steps to time per task.
    #[arg(long, default_value_t = 20_000)]
    steps: usize,
    /// Only these tasks (Gymnasium ids; repeat the flag); all 14 by default.
    #[arg(long = "task")]
    tasks: Vec<String>,
    /// Seed of the random actions and the resets.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn run(bench: Bench) -> Result<()> {
    match bench {
        Bench::Env(args) => env(args),
        Bench::Train(args) => super::bench_train::run(args),
    }
}

/// One task's measurement.
struct EnvRow {
    id: &'static str,
    task_rate: f64,
    bare_rate: f64,
    episodes: usize,
}

fn env(args: EnvArgs) -> Result<()> {
    anyhow::ensure!(args.steps > 0, "--steps must be at least 1");
    let ids: Vec<String> = if args.tasks.is_empty() {
        tasks::ids().iter().map(|&id| id.to_owned()).collect()
    } else {
        args.tasks
    };
    let mut rows = Vec::with_capacity(ids.len());
    for id in &ids {
        rows.push(measure(id, args.steps, args.seed)?);
        eprint!(".");
    }
    eprintln!();
    println!(
        "{:<27} {:>12} {:>12} {:>7} {:>9}",
        "task", "steps/s", "bare steps/s", "ratio", "episodes"
    );
    for row in &rows {
        println!(
            "{:<27} {:>12.0} {:>12.0} {:>6.1}% {:>9}",
            row.id,
            row.task_rate,
            row.bare_rate,
            100.0 * row.task_rate / row.bare_rate,
            row.episodes
        );
    }
    Ok(())
}

/// An episode's start as the task run saw it, replayed by the bare run.
struct Episode {
    first_step: usize,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
}

fn measure(id: &str, steps: usize, seed: u64) -> Result<EnvRow> {
    let mut task = tasks::make(id)?;
    let actions = random_actions(&task, steps, seed);

    let mut episodes = Vec::new();
    let start = Instant::now();
    task.reset(Some(seed));
    episodes.push(Episode {
        first_step: 0,
        qpos: task.qpos().to_vec(),
        qvel: task.qvel().to_vec(),
    });
    for (i, action) in actions.iter().enumerate() {
        let step = task.step(action)?;
        if step.terminated || step.truncated {
            task.reset(None);
            let (qpos, qvel) = (task.qpos().to_vec(), task.qvel().to_vec());
            episodes.push(Episode {
                first_step: i + 1,
                qpos,
                qvel,
            });
        }
    }
    let task_time = start.elapsed();

    // The bare run follows the same trajectory; only its stepping is timed.
    let mut bare = BarePhysics::new(id)?;
    let mut bare_time = Duration::ZERO;
    for (k, episode) in episodes.iter().enumerate() {
        let end = episodes.get(k + 1).map_or(steps, |next| next.first_step);
        bare.set_state(&episode.qpos, &episode.qvel);
        let start = Instant::now();
        for action in &actions[episode.first_step..end] {
            bare.step(action);
        }
        bare_time += start.elapsed();
    }
    Ok(EnvRow {
        id: task.info().id,
        task_rate: steps as f64 / task_time.as_secs_f64(),
        bare_rate: steps as f64 / bare_time.as_secs_f64(),
        episodes: episodes.len(),
    })
}

/// Uniform random actions within the task's bounds, drawn before timing starts.
fn random_actions(task: &Task, steps: usize, seed: u64) -> Vec<Vec<f32>> {
    let info = task.info();
    let mut rng = Pcg64::seed_from_u64(seed);
    (0..steps)
        .map(|_| {
            info.action_low
                .iter()
                .zip(&info.action_high)
                .map(|(&low, &high)| rng.random_range(low..high) as f32)
                .collect()
        })
        .collect()
}
