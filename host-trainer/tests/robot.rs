//! The controller in the training loop (`--explorer int8|pil`): pushes happen, every stored
//! action is the controller's choice for that observation under the model that was live, a
//! corrupted push is refused while the old model keeps ticking, the faults of a session (a dead
//! controller, a garbled frame, a link lost mid-push) lose and duplicate no transition, a
//! deadline missed on every tick is never silent, and a killed run resumes exactly.
mod common;

use std::path::Path;

use bex::config::{Algo, Config, Layers};
use bex::robot::{
    Explorer, Fault, OnMiss, PushRecord, RobotFailure, RobotSpec, model_path, read_pushes,
};
use bex::run::{CheckpointFile, RunDir};
use bex::train::{Options, Outcome, TrainError, train};
use tch::Device;

fn small() -> Config {
    Config {
        task: "InvertedPendulum-v4".into(),
        algo: Algo::SacBe,
        seed: 5,
        steps: 500,
        hidden: Layers(vec![16, 16]),
        model_hidden: Layers(vec![16, 16]),
        members: 3,
        candidates: 8,
        batch_size: 32,
        model_batch_size: 32,
        eval_every: 250,
        eval_episodes: 1,
        checkpoint_every: 200,
        normaliser_refresh_every: 100,
        ..Config::default()
    }
}

/// Every tick checked (so the host sets the sampler before each: the test can follow it).
fn spec(explorer: Explorer) -> RobotSpec {
    RobotSpec {
        push_every: 100,
        check_every: 1,
        ..RobotSpec::new(explorer)
    }
}

fn options(spec: &RobotSpec, faults: Vec<Fault>, stop_after: Option<u64>) -> Options {
    let mut options = common::options(stop_after);
    options.robot = Some(spec.clone());
    options.faults = faults;
    options
}

fn run(root: &Path, name: &str, spec: &RobotSpec, faults: Vec<Fault>) -> std::path::PathBuf {
    let dir = root.join(name);
    let run = RunDir::create(&dir, &small()).unwrap();
    let outcome = train(&run, &options(spec, faults, None)).unwrap();
    assert!(matches!(outcome, Outcome::Finished { .. }), "{outcome:?}");
    dir
}

/// One stored transition: observation, action, next observation.
type Transition = (Vec<f32>, Vec<f32>, Vec<f32>);

/// The replay buffer of the run's last checkpoint, in order.
fn transitions(dir: &Path) -> Vec<Transition> {
    let run = RunDir::open(dir, None).unwrap();
    let path = run.latest_checkpoint().unwrap().unwrap();
    let file = CheckpointFile::read(&path, Device::Cpu).unwrap();
    let rows = file.need("replay").unwrap();
    let (n, width) = (rows.size()[0] as usize, rows.size()[1] as usize);
    let flat: Vec<f32> = Vec::<f32>::try_from(rows.reshape([-1])).unwrap();
    let (d, a) = (4, 1);
    assert_eq!(width, d + a + 2 + d);
    (0..n)
        .map(|t| {
            let row = &flat[t * width..(t + 1) * width];
            (
                row[..d].to_vec(),
                row[d..d + a].to_vec(),
                row[d + a + 2..].to_vec(),
            )
        })
        .collect()
}

/// Sessions the run in `dir` re-established, from its metrics.
fn restarts(dir: &Path) -> u64 {
    bex::metrics::read_robot(&dir.join("metrics.csv"))
        .unwrap()
        .iter()
        .map(|c| c.restarts)
        .sum()
}

/// A run of `spec` killed at step 370 and resumed without the explorer flags (its
/// `explorer.toml` says how it explores) writes the same curve and transitions as `whole`.
fn assert_killed_and_resumed_equals(root: &Path, spec: &RobotSpec, whole: &Path) {
    let killed = root.join("killed");
    let run_dir = RunDir::create(&killed, &small()).unwrap();
    let stopped = train(&run_dir, &options(spec, vec![], Some(370)));
    assert_eq!(stopped.unwrap(), Outcome::Stopped { step: 370 });
    drop(run_dir);
    let run_dir = RunDir::open(&killed, None).unwrap();
    assert!(matches!(
        train(&run_dir, &common::options(None)).unwrap(),
        Outcome::Finished { .. }
    ));
    drop(run_dir);
    assert_eq!(common::curve(&killed), common::curve(whole));
    assert_eq!(transitions(&killed), transitions(whole));
}

/// The committed pushes: (step from which it chose, version).
fn live_versions(pushes: &[PushRecord]) -> Vec<(u64, u32)> {
    pushes
        .iter()
        .filter(|p| p.outcome == "ok")
        .map(|p| (p.step, p.version))
        .collect()
}

/// Every stored action from the first controller tick on is what the host's own int8 controller
/// chooses for that observation, with the model live at that step and the sampler as the
/// protocol leaves it: set by the host (the next state of the SELECT stream) at every episode
/// start and every `check_every`-th tick, carried on by the controller in between (across
/// pushes too), the ticks in between sent ahead while the host learned; and at the ticks of
/// `restarts` (a re-established session, whose sampler the host sets again).
fn assert_stored_actions_are_the_controllers(
    dir: &Path,
    config: &Config,
    check_every: u64,
    restarts: &[u64],
) {
    let pushes = read_pushes(dir).unwrap();
    let live = live_versions(&pushes);
    assert!(live.len() >= 3, "pushes: {pushes:?}");
    let first = live[0].0;
    let mut select = bex_core::Rng::new(config.seed ^ bex::train::stream::SELECT);
    let (scale, bias) = (3.0f32, 0.0f32);
    let stored = transitions(dir);
    let (mut rng, mut since_check, mut reseed) = ([0u64; 2], 0u64, true);
    for (t, (obs, action, _)) in stored.iter().enumerate() {
        let episode_start = t == 0 || stored[t - 1].2 != *obs;
        let t = t as u64;
        if t < first {
            continue;
        }
        reseed |= episode_start || restarts.contains(&t);
        since_check += 1;
        if reseed || since_check >= check_every {
            let seed = (u64::from(select.next_u32()) << 32) | u64::from(select.next_u32());
            rng = bex_core::Rng::new(seed).state();
            (reseed, since_check) = (false, 0);
        }
        let version = live.iter().rev().find(|(s, _)| *s <= t).unwrap().1;
        let file = std::fs::read(model_path(dir, version)).unwrap();
        let model = bex_core::Model::from_bytes(&file).unwrap();
        let mut controller = Box::new(bex_core::HostController::new(model, 0).unwrap());
        *controller.rng_mut() = bex_core::Rng::from_state(rng).unwrap();
        let env = controller
            .act(obs, bex_core::Mode::Bounded)
            .unwrap()
            .to_vec();
        rng = controller.rng_mut().state();
        let expected = ((env[0] - bias) / scale).clamp(-1.0, 1.0);
        assert_eq!(
            action[0].to_bits(),
            expected.to_bits(),
            "step {t}: stored {} but model {version} chose {expected}",
            action[0]
        );
    }
}

#[test]
fn int8_in_the_loop_pushes_and_stores_the_controllers_choices() {
    tch::set_num_threads(1);
    let root = common::scratch("robot", "int8");
    // Checked every 7th tick: the ticks between are sent ahead while the host learns.
    let sparse = RobotSpec {
        check_every: 7,
        push_every: 130,
        ..spec(Explorer::Int8)
    };
    let dir = run(&root, "int8", &sparse, vec![]);
    assert_stored_actions_are_the_controllers(&dir, &small(), 7, &[]);
    let columns = bex::metrics::read_robot(&dir.join("metrics.csv")).unwrap();
    assert_eq!(columns.len(), 2);
    let ticks: u64 = columns.iter().map(|c| c.ticks).sum();
    assert!(ticks > 300, "{columns:?}");
    assert!(
        columns.iter().all(|c| c.twin_mismatches == 0),
        "{columns:?}"
    );
    assert!(columns.iter().map(|c| c.checks).sum::<u64>() > 40);
    let same = columns[1].same_candidate.unwrap();
    assert!((0.0..=1.0).contains(&same));
    let pushed = columns[1].same_candidate_pushed.unwrap();
    assert!((0.0..=1.0).contains(&pushed));
    // On the schedule and only on it: a push at the first tick, then every `push_every` steps
    // (an unchecked tick must leave the live model in place, or every later step pushes again).
    let steps: Vec<u64> = live_versions(&read_pushes(&dir).unwrap())
        .iter()
        .map(|(step, _)| *step)
        .collect();
    let schedule: Vec<u64> = (0..4).map(|k| steps[0] + k * sparse.push_every).collect();
    assert_eq!(steps, schedule);
    assert_eq!(columns.iter().map(|c| c.pushes).sum::<u64>(), 4);

    // A session's faults lose and duplicate nothing: the run equals the clean one bit for bit
    // (every tick checked, so a re-established session's sampler is set as the clean run's).
    let clean = run(&root, "clean", &spec(Explorer::Int8), vec![]);
    assert_stored_actions_are_the_controllers(&clean, &small(), 1, &[]);
    let faulty = run(
        &root,
        "faults",
        &spec(Explorer::Int8),
        vec![
            Fault::KillAt(230),
            Fault::GarbleAt(333),
            Fault::DropDuringPush(3),
        ],
    );
    assert_eq!(common::curve(&faulty), common::curve(&clean));
    assert_eq!(transitions(&faulty), transitions(&clean));
    assert_eq!(restarts(&faulty), 3);

    // A corrupted push is refused, the old model keeps choosing, and the next step pushes again.
    let corrupt = run(
        &root,
        "corrupt",
        &spec(Explorer::Int8),
        vec![Fault::CorruptPush(2)],
    );
    let pushes = read_pushes(&corrupt).unwrap();
    let refused: Vec<&PushRecord> = pushes.iter().filter(|p| p.outcome != "ok").collect();
    assert_eq!(refused.len(), 1, "{pushes:?}");
    assert!(refused[0].outcome.contains("CRC"), "{}", refused[0].outcome);
    let retried = pushes
        .iter()
        .find(|p| p.version == refused[0].version && p.outcome == "ok");
    assert_eq!(retried.map(|p| p.step), Some(refused[0].step + 1));
    assert_stored_actions_are_the_controllers(&corrupt, &small(), 1, &[]);

    // Killed and resumed: the same run.
    assert_killed_and_resumed_equals(&root, &sparse, &dir);
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn a_deadline_missed_on_every_tick_stops_or_is_counted_never_silent() {
    tch::set_num_threads(1);
    let root = common::scratch("robot", "deadline");
    let mut tight = spec(Explorer::Int8);
    tight.deadline_us = Some(0.001);
    tight.on_deadline_miss = OnMiss::Stop;
    let run_dir = RunDir::create(&root.join("stop"), &small()).unwrap();
    let err = train(&run_dir, &options(&tight, vec![], None)).unwrap_err();
    let TrainError::Robot(failure @ RobotFailure::Deadline { .. }) = &err else {
        panic!("{err}");
    };
    assert_eq!(failure.exit_code(), bex::robot::EXIT_DEADLINE);
    assert!(err.to_string().contains("deadline"), "{err}");
    drop(run_dir);

    tight.on_deadline_miss = OnMiss::Warn;
    let dir = run(&root, "warn", &tight, vec![]);
    let columns = bex::metrics::read_robot(&dir.join("metrics.csv")).unwrap();
    for c in &columns[1..] {
        assert_eq!(c.ticks_missed, c.ticks, "{c:?}");
        // Nothing fits 1 ns: the anytime rule runs the policy mean.
        assert_eq!(c.scored_mean, Some(0.0), "{c:?}");
    }
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn a_controller_explorer_needs_a_bounded_algo_and_a_model_that_fits() {
    tch::set_num_threads(1);
    let root = common::scratch("robot", "refused");
    let config = Config {
        algo: Algo::SacQu,
        ..small()
    };
    let run_dir = RunDir::create(&root.join("qu"), &config).unwrap();
    let err = train(&run_dir, &options(&spec(Explorer::Int8), vec![], None)).unwrap_err();
    assert!(err.to_string().contains("BE algo"), "{err}");
    std::fs::remove_dir_all(&root).unwrap();
}

/// The same run with the controller firmware on the emulated Cortex-M4: every stored action is
/// the firmware's choice (equal to the in-process controller's, bit for bit), and a corrupted push
/// is refused while the old model keeps ticking.
#[test]
fn pil_in_the_loop_on_qemu_equals_int8_refuses_a_corrupted_push_and_survives_a_restart() {
    if firmware_sim::pil::check_qemu().is_err() {
        eprintln!("skipped: qemu-system-arm is not installed (scripts/setup.sh installs it)");
        return;
    }
    tch::set_num_threads(1);
    let root = common::scratch("robot", "pil");
    // Every 7th tick checked: the others are sent ahead over the FIFOs while the host learns.
    let sparse = |explorer| RobotSpec {
        check_every: 7,
        ..spec(explorer)
    };
    // QEMU killed at step 250: restarted, the live model re-sent, the tick retried; the same
    // fault in process leaves the same run.
    let faults = vec![Fault::CorruptPush(2), Fault::KillAt(250)];
    let pil = run(&root, "pil", &sparse(Explorer::Pil), faults.clone());
    let int8 = run(&root, "int8", &sparse(Explorer::Int8), faults);
    assert_stored_actions_are_the_controllers(&pil, &small(), 7, &[250]);
    assert_eq!(transitions(&pil), transitions(&int8));
    assert_eq!(common::curve(&pil), common::curve(&int8));
    let refused = read_pushes(&pil)
        .unwrap()
        .into_iter()
        .filter(|p| p.outcome != "ok")
        .count();
    assert_eq!(refused, 1);
    assert_eq!(restarts(&pil), 1);

    // Killed and resumed (a fresh QEMU, the checkpoint's model re-sent): the same run as an
    // uninterrupted one.
    let whole = run(&root, "whole", &sparse(Explorer::Pil), vec![]);
    assert_killed_and_resumed_equals(&root, &sparse(Explorer::Pil), &whole);
    std::fs::remove_dir_all(&root).unwrap();
}

/// The QEMU firmware's UART build on a pseudo-terminal, as a board on its USB serial port: a
/// training session over `--explorer hil:/dev/pts/N` explores exactly as the in-process
/// controller does (the board path, without a board: nothing of it has run on hardware here).
#[test]
fn hil_in_the_loop_over_a_serial_line_equals_int8() {
    if firmware_sim::pil::check_qemu().is_err() {
        eprintln!("skipped: qemu-system-arm is not installed (scripts/setup.sh installs it)");
        return;
    }
    tch::set_num_threads(1);
    let root = common::scratch("robot", "hil");
    // The firmware is sized for a model of the run's architecture (any weights).
    let info = bex::tasks::make("InvertedPendulum-v4")
        .unwrap()
        .info()
        .clone();
    let mut shape = firmware_sim::synthetic::Shape::for_task(&info);
    shape.actor_hidden = vec![16, 16];
    shape.ensemble = Some((3, vec![16, 16]));
    shape.selection.candidates = 8;
    let model = root.join("architecture.bexq");
    std::fs::write(&model, firmware_sim::synthetic::model(&shape, 1).unwrap()).unwrap();
    let image = firmware_sim::pil::build_image(&model, "pil-uart").unwrap();
    let qemu = firmware_sim::pil::check_qemu().unwrap();
    let board = firmware_sim::pil::UartQemu::start(&qemu, &image).unwrap();
    let hil = RobotSpec {
        check_every: 7,
        baud: 921_600,
        // QEMU notices a new reader of its pty within a second; CI machines are slow.
        timeout_ms: 20_000,
        ..spec(Explorer::Hil(board.pty.clone().into()))
    };
    let hil = run(&root, "hil", &hil, vec![]);
    drop(board);
    let int8 = RobotSpec {
        check_every: 7,
        ..spec(Explorer::Int8)
    };
    let native = run(&root, "int8", &int8, vec![]);
    assert_stored_actions_are_the_controllers(&hil, &small(), 7, &[]);
    assert_eq!(transitions(&hil), transitions(&native));
    assert_eq!(common::curve(&hil), common::curve(&native));
    std::fs::remove_dir_all(&root).unwrap();
}

/// `bex train`'s own exit codes for a controller that cannot be used, and no run folder left.
#[test]
fn the_cli_refuses_a_controller_it_cannot_reach_with_code_15_and_bad_flags_before_any_folder() {
    let root = common::scratch("robot", "cli");
    let bex = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_bex"))
            .args(["train", "--task", "InvertedPendulum-v4", "--algo", "sac-be"])
            .args(["--steps", "300", "--quiet", "--runs-dir"])
            .arg(&root)
            .args(args)
            .output()
            .unwrap()
    };
    let out = bex(&["--explorer", "hil:/dev/bex-no-such-port"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(15), "{stderr}");
    assert!(
        stderr.contains("no serial device at /dev/bex-no-such-port"),
        "{stderr}"
    );
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    let out = bex(&["--push-every", "10"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("need --explorer"), "{stderr}");
    assert_eq!(std::fs::read_dir(&root).unwrap().count(), 0);
    std::fs::remove_dir_all(&root).unwrap();
}

/// A controller lost for good stops the run with code 12, one that refuses every push with code
/// 13; each run then resumes from its last checkpoint and finishes.
#[test]
fn a_lost_controller_and_refused_pushes_stop_with_their_codes_and_the_run_resumes() {
    tch::set_num_threads(1);
    let root = common::scratch("robot", "stops");
    let int8 = spec(Explorer::Int8);
    for (name, faults, code) in [
        ("lost", vec![Fault::UnplugAt(260)], bex::robot::EXIT_LOST),
        (
            "refused",
            vec![
                Fault::CorruptPush(2),
                Fault::CorruptPush(3),
                Fault::CorruptPush(4),
            ],
            bex::robot::EXIT_REFUSED,
        ),
    ] {
        let dir = root.join(name);
        let run_dir = RunDir::create(&dir, &small()).unwrap();
        let err = train(&run_dir, &options(&int8, faults, None)).unwrap_err();
        let TrainError::Robot(failure) = &err else {
            panic!("{err}");
        };
        assert_eq!(failure.exit_code(), code, "{err}");
        assert!(err.to_string().contains("--resume"), "{err}");
        drop(run_dir);
        let run_dir = RunDir::open(&dir, None).unwrap();
        assert!(matches!(
            train(&run_dir, &common::options(None)).unwrap(),
            Outcome::Finished { .. }
        ));
    }
    std::fs::remove_dir_all(&root).unwrap();
}
