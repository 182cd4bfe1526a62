//! `bex bench`: throughput measurements, printed as tables.
//!
//! `bex bench env` measures every task's steps per second (random actions, resets included, as a
//! training loop drives it) next to bare MuJoCo stepping (`mj_step` x frame_skip) of the same
//! model along the same trajectory, so the ratio is the task code's overhead over the physics.
//! Times are this thread's CPU time, so time the scheduler gives to other processes on a shared
//! machine does not count; each kind is timed `--repeats` times, alternating, and the fastest
//! run counts.
use crate::tasks::{self, BarePhysics, Task};
use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use std::time::Duration;

#[derive(clap::Subcommand)]
pub enum Bench {
    /// Steps per second of every task next to bare MuJoCo stepping of its model.
    Env(EnvArgs),
    /// Environment steps per second of each algo's training loop (one update per step, G with
    /// `--preset paper`), with CPU time and SAC updates per second.
    Train(super::bench_train::TrainArgs),
    /// Seconds to render and encode one recorded episode headless, as GIF and MP4.
    Video(super::bench_video::VideoArgs),
    /// Steps per second with the controller in the training loop (float, int8, pil), and what
    /// each push costs, measured and on serial and USB links.
    Explorer(super::bench_explorer::ExplorerArgs),
}

#[derive(clap::Args)]
pub struct EnvArgs {
    /// Task steps per timed run.
    #[arg(long, default_value_t = 5_000)]
    steps: usize,
    /// Timed runs of each kind per task; the fastest counts.
    #[arg(long, default_value_t = 5)]
    repeats: usize,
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
        Bench::Video(args) => super::bench_video::run(args),
        Bench::Explorer(args) => super::bench_explorer::run(args),
    }
}

/// The most task steps one timed run may take (their actions are drawn up front).
const MAX_STEPS: usize = 10_000_000;

/// One task's measurement.
struct EnvRow {
    id: &'static str,
    task_rate: f64,
    bare_rate: f64,
    episodes: usize,
}

fn env(args: EnvArgs) -> Result<()> {
    // The random actions are drawn before timing starts, so --steps is held in memory.
    anyhow::ensure!(
        (1..=MAX_STEPS).contains(&args.steps),
        "--steps must be in [1, {MAX_STEPS}]"
    );
    anyhow::ensure!(args.repeats > 0, "--repeats must be at least 1");
    let ids: Vec<String> = if args.tasks.is_empty() {
        tasks::ids().iter().map(|&id| id.to_owned()).collect()
    } else {
        args.tasks
    };
    let mut rows = Vec::with_capacity(ids.len());
    for id in &ids {
        rows.push(measure(id, args.steps, args.repeats, args.seed)?);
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

fn measure(id: &str, steps: usize, repeats: usize, seed: u64) -> Result<EnvRow> {
    let mut task = tasks::make(id)?;
    let actions = random_actions(&task, steps, seed);
    let episodes = episodes(&mut task, &actions, seed)?;
    let mut bare = BarePhysics::new(id)?;
    let mut task_time = Duration::MAX;
    let mut bare_time = Duration::MAX;
    for _ in 0..repeats {
        task_time = task_time.min(run_task(&mut task, &actions, seed)?);
        bare_time = bare_time.min(run_bare(&mut bare, &actions, &episodes));
    }
    Ok(EnvRow {
        id: task.info().id,
        task_rate: steps as f64 / task_time.as_secs_f64(),
        bare_rate: steps as f64 / bare_time.as_secs_f64(),
        episodes: episodes.len(),
    })
}

/// Drives the task as a training loop does, resetting when an episode ends; the resets are
/// seeded, so every run follows the same trajectory.
fn run_task(task: &mut Task, actions: &[Vec<f32>], seed: u64) -> Result<Duration> {
    let start = cpu_time();
    task.reset(Some(seed));
    for action in actions {
        let step = task.step(action)?;
        if step.terminated || step.truncated {
            task.reset(None);
        }
    }
    Ok(cpu_time() - start)
}

/// Where and in which state each episode of [`run_task`]'s trajectory starts (untimed).
fn episodes(task: &mut Task, actions: &[Vec<f32>], seed: u64) -> Result<Vec<Episode>> {
    task.reset(Some(seed));
    let mut episodes = vec![Episode {
        first_step: 0,
        qpos: task.qpos().to_vec(),
        qvel: task.qvel().to_vec(),
    }];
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
    Ok(episodes)
}

/// Steps the bare physics along the task's trajectory; only the stepping is timed.
fn run_bare(bare: &mut BarePhysics, actions: &[Vec<f32>], episodes: &[Episode]) -> Duration {
    let mut time = Duration::ZERO;
    for (k, episode) in episodes.iter().enumerate() {
        let end = episodes
            .get(k + 1)
            .map_or(actions.len(), |next| next.first_step);
        bare.set_state(&episode.qpos, &episode.qvel);
        let start = cpu_time();
        for action in &actions[episode.first_step..end] {
            bare.step(action);
        }
        time += cpu_time() - start;
    }
    time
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

/// CPU time consumed by the calling thread.
fn cpu_time() -> Duration {
    clock(libc::CLOCK_THREAD_CPUTIME_ID)
}

/// CPU time consumed by the whole process (every torch thread included).
pub(super) fn process_cpu_time() -> Duration {
    clock(libc::CLOCK_PROCESS_CPUTIME_ID)
}

fn clock(id: libc::clockid_t) -> Duration {
    let mut now = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `now` is a valid timespec to write to; both CPU-time clocks exist on every Linux,
    // so the call cannot fail.
    let status = unsafe { libc::clock_gettime(id, &mut now) };
    assert_eq!(status, 0, "clock_gettime({id}) failed");
    Duration::new(now.tv_sec as u64, now.tv_nsec as u32)
}
