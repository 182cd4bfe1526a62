//! `bex` against a hostile user: every command fed truncated, bit-flipped, wrong-typed, empty,
//! huge and non-finite inputs, closed pipes, concurrent runs and kills at random moments. The
//! contract under all of them: no panic, no abort, no hang; one clear error and a non-zero exit;
//! no file lost, corrupted or left half-written.
//!
//! One tiny SAC+BE run (InvertedPendulum-v4, 300 steps, 32-32 networks) is trained through the
//! CLI and shared; every test works on its own copy. The whole file runs in well under a minute.
use std::io::Read;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// The flags of a tiny run (seconds to train), but for `--steps` and `--checkpoint-every`.
const TINY: &[&str] = &[
    "--task",
    "InvertedPendulum-v4",
    "--algo",
    "sac-be",
    "--hidden",
    "32,32",
    "--batch-size",
    "32",
    "--eval-every",
    "100",
    "--eval-episodes",
    "1",
    "--members",
    "2",
    "--model-hidden",
    "16,16",
    "--model-batch-size",
    "32",
    "--candidates",
    "8",
    "--threads",
    "1",
    "--quiet",
];

/// A private folder for one test, removed when the test ends.
struct Scratch(PathBuf);

impl Scratch {
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("bex-hostile-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }

    fn write(&self, name: &str, bytes: impl AsRef<[u8]>) -> PathBuf {
        let path = self.0.join(name);
        std::fs::write(&path, bytes).unwrap();
        path
    }

    /// A copy of the shared trained run, as `<scratch>/<name>`.
    fn run_copy(&self, name: &str) -> PathBuf {
        let to = self.0.join(name);
        copy_dir(trained(), &to);
        to
    }
}

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else if entry.file_name() != "LOCK" {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

fn command(args: &[&str], dir: &Path) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_bex"));
    command
        .args(args)
        .current_dir(dir)
        // Developer machines often set it; user errors must still be one line.
        .env("RUST_BACKTRACE", "1");
    command
}

/// Runs bex to completion (at most 60 s: a hang is a failure, not a stuck CI job).
fn bex(args: &[&str], dir: &Path) -> Output {
    finish(command(args, dir).stdout(Stdio::piped()), args)
}

/// Runs bex with its stdout a pipe nobody reads (`bex ... | true`).
fn bex_into_closed_pipe(args: &[&str], dir: &Path) -> Output {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    finish(command(args, dir).stdout(writer), args)
}

fn finish(command: &mut Command, args: &[&str]) -> Output {
    let child = command
        .stdin(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id() as libc::pid_t;
    let (send, receive) = std::sync::mpsc::channel();
    std::thread::spawn(move || send.send(child.wait_with_output().unwrap()));
    match receive.recv_timeout(Duration::from_secs(60)) {
        Ok(output) => output,
        Err(_) => {
            // SAFETY: kill(2) on the child this function started; no memory is involved.
            unsafe { libc::kill(pid, libc::SIGKILL) };
            panic!("bex {args:?} hung for 60 s");
        }
    }
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Neither a panic nor an abort nor a signal other than SIGPIPE, and no backtrace.
fn assert_no_crash(out: &Output, what: &str) {
    let err = stderr(out);
    assert_ne!(out.status.code(), Some(101), "{what} panicked: {err}");
    assert!(!err.contains("panicked"), "{what} panicked: {err}");
    assert!(
        !err.to_lowercase().contains("stack backtrace"),
        "{what} printed a backtrace: {err}"
    );
    if let Some(signal) = out.status.signal() {
        assert_eq!(
            signal,
            libc::SIGPIPE,
            "{what} died of signal {signal}: {err}"
        );
    }
}

/// A clean refusal: non-zero exit, one error line naming `expected`.
fn assert_refused(out: &Output, what: &str, expected: &str) {
    assert_no_crash(out, what);
    let err = stderr(out);
    assert!(
        !out.status.success() && out.status.code().is_some(),
        "{what} should fail: {err}"
    );
    assert_eq!(
        err.trim_end().lines().count(),
        1,
        "{what}: one line, got {err}"
    );
    assert!(
        err.contains(expected),
        "{what}: expected `{expected}` in {err}"
    );
}

/// The shared trained run (trained on first use through the CLI).
fn trained() -> &'static Path {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| {
        let root = std::env::temp_dir().join(format!("bex-hostile-{}-shared", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let args = [&["train", "--name", "ip"], TINY, &["--steps", "300"]].concat();
        let out = bex(&[&args[..], &["--checkpoint-every", "100"]].concat(), &root);
        assert!(out.status.success(), "{}", stderr(&out));
        root.join("runs/ip")
    })
}

fn s(path: &Path) -> &str {
    path.to_str().unwrap()
}

#[test]
fn a_closed_stdout_ends_quietly_after_every_output_file_is_written() {
    let dir = Scratch::new("pipe");
    let run = dir.run_copy("ip");
    let cases: [(&[&str], Option<&str>); 5] = [
        (
            &["export", "--run", s(&run), "--out", "m.bexq"],
            Some("m.bexq"),
        ),
        (&["eval", "--run", s(&run), "--episodes", "1"], None),
        (
            &["table", "--runs", s(&run), "--csv", "t.csv"],
            Some("t.csv"),
        ),
        (
            &["plot", "--runs", s(&run), "--out", "c.svg"],
            Some("c.svg"),
        ),
        (&["--help"], None),
    ];
    for (args, file) in cases {
        let out = bex_into_closed_pipe(args, &dir);
        assert_no_crash(&out, &format!("{args:?}"));
        assert!(stderr(&out).is_empty(), "{args:?}: {}", stderr(&out));
        if let Some(file) = file {
            assert!(dir.join(file).is_file(), "{args:?} did not write {file}");
        }
    }
    let actions = dir.write("a.csv", "0.1\n0.2\n");
    let out = bex_into_closed_pipe(
        &[
            "rollout",
            "--task",
            "InvertedPendulum-v4",
            "--actions",
            s(&actions),
        ],
        &dir,
    );
    assert_no_crash(&out, "rollout");
}

#[test]
fn a_damaged_metrics_file_is_restored_on_resume_never_padded() {
    let dir = Scratch::new("metrics");
    let train = |extra: &[&str]| {
        let tiny = [TINY, &["--checkpoint-every", "100", "--steps", "600"]].concat();
        bex(
            &[&["train", "--name", "m"], &tiny[..], extra].concat(),
            &dir,
        )
    };
    let out = train(&["--stop-after", "450"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let metrics = dir.join("runs/m/metrics.csv");
    let before = std::fs::read(&metrics).unwrap();
    for damage in [
        Vec::new(),
        before[..before.len() / 2].to_vec(),
        b"garbage\n".to_vec(),
    ] {
        std::fs::write(&metrics, &damage).unwrap();
        let out = train(&["--resume", "--stop-after", "1"]);
        assert!(out.status.success(), "{}", stderr(&out));
        let after = std::fs::read(&metrics).unwrap();
        assert!(!after.contains(&0), "NUL bytes in metrics.csv");
        // The checkpoint (step 400) had seen the header and four rows.
        assert_eq!(after, before[..after.len()], "not a prefix of the original");
        assert_eq!(after.iter().filter(|&&b| b == b'\n').count(), 5);
    }
    let out = train(&["--resume"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let table = bex(&["table", "--runs", "runs/m"], &dir);
    assert!(table.status.success(), "{}", stderr(&table));
}

#[test]
fn temporary_files_of_a_killed_write_are_removed_at_start_and_resume() {
    let dir = Scratch::new("tmp");
    let run = dir.run_copy("ip");
    std::fs::remove_file(run.join("DONE")).unwrap();
    let left = [
        "checkpoints/.step-0000000400.pt.tmp-4242",
        "checkpoints/model-0000000400.pt.tmp",
        ".config.toml.tmp-4242",
    ];
    for name in left {
        std::fs::write(run.join(name), b"half a checkpoint").unwrap();
    }
    let resume = [
        "train",
        "--runs-dir",
        s(&dir),
        "--name",
        "ip",
        "--resume",
        "--steps",
        "300",
    ];
    let out = bex(
        &[&resume[..], TINY, &["--checkpoint-every", "100"]].concat(),
        &dir,
    );
    assert!(out.status.success(), "{}", stderr(&out));
    for name in left {
        assert!(!run.join(name).exists(), "{name} was left behind");
    }
}

#[test]
fn plot_finishes_or_fails_for_any_values() {
    let dir = Scratch::new("plot");
    let header = std::fs::read_to_string(trained().join("metrics.csv")).unwrap();
    let header = header.lines().next().unwrap().to_string();
    let config = std::fs::read_to_string(trained().join("config.toml")).unwrap();
    let write = |name: &str, seed: u64, rows: &[(&str, &str)]| {
        let run = dir.join(name);
        std::fs::create_dir_all(&run).unwrap();
        let config = config.replace("seed = 0", &format!("seed = {seed}"));
        std::fs::write(run.join("config.toml"), config).unwrap();
        let mut text = format!("{header}\n");
        for (step, value) in rows {
            text += &format!("{step},{value},0,0,,,,,,,,,,,,,1\n");
        }
        std::fs::write(run.join("metrics.csv"), text).unwrap();
        run
    };
    // Two seeds at +-1e308: the spread over seeds overflows; an axis cannot be drawn.
    let a = write("a", 0, &[("100", "1e308")]);
    let b = write("b", 1, &[("100", "-1e308")]);
    let out = bex(&["plot", "--runs", s(&a), s(&b), "--out", "o.svg"], &dir);
    assert_refused(&out, "plot 1e308", "span more than an axis can draw");
    assert!(!dir.join("o.svg").exists());
    // Extreme but drawable, non-finite (skipped), huge steps, one point: all finish.
    let cases: [&[(&str, &str)]; 4] = [
        &[("100", "4e299"), ("200", "-4e299")],
        &[
            ("100", "NaN"),
            ("200", "inf"),
            ("300", "-inf"),
            ("400", "1"),
        ],
        &[("18446744073709551615", "1e-300"), ("0", "-1e-300")],
        &[("5", "0")],
    ];
    for (i, rows) in cases.iter().enumerate() {
        let run = write(&format!("c{i}"), 0, rows);
        for out_name in ["o.svg", "o.png"] {
            let out = bex(&["plot", "--runs", s(&run), "--out", out_name], &dir);
            assert!(out.status.success(), "{rows:?}: {}", stderr(&out));
        }
        let out = bex(&["table", "--runs", s(&run)], &dir);
        assert_no_crash(&out, &format!("table {rows:?}"));
    }
}

#[test]
fn absurd_sizes_are_refused_with_the_number_and_leave_no_run_folder() {
    let dir = Scratch::new("sizes");
    let cases: [&[&str]; 5] = [
        &["--hidden", "4,100000000000"],
        &[
            "--batch-size",
            "100000000000",
            "--buffer-size",
            "100000000000",
        ],
        &["--algo", "sac-be", "--members", "1000000000"],
        &["--steps", "100000000000", "--buffer-size", "100000000000"],
        &[
            "--algo",
            "sac-mve",
            "--model-hidden",
            "18446744073709551615",
        ],
    ];
    for args in cases {
        let out = bex(
            &[
                &["train", "--task", "InvertedPendulum-v4", "--name", "x"],
                args,
            ]
            .concat(),
            &dir,
        );
        assert_refused(&out, &format!("{args:?}"), "this run needs about");
        assert!(
            stderr(&out).contains("this machine has"),
            "{}",
            stderr(&out)
        );
        assert!(!dir.join("runs/x").exists(), "{args:?} left a run folder");
    }
}

#[test]
fn non_finite_and_wrong_typed_values_are_refused_by_name() {
    let dir = Scratch::new("values");
    let floats = [
        "learning-rate",
        "gamma",
        "tau",
        "initial-alpha",
        "target-entropy",
        "log-std-min",
        "log-std-max",
        "model-learning-rate",
        "gibbs-temperature",
        "mix",
        "qu-beta",
    ];
    for flag in floats {
        // 1e999 overflows to inf as it parses.
        for value in ["NaN", "-inf", "1e999"] {
            let arg = format!("--{flag}={value}");
            let out = bex(&["train", "--task", "InvertedPendulum-v4", &arg], &dir);
            assert_no_crash(&out, &arg);
            assert!(!out.status.success(), "{arg} was accepted");
            let key = flag.replace('-', "_");
            let err = stderr(&out);
            assert!(err.contains(&key) || err.contains(flag), "{arg}: {err}");
        }
    }
    assert!(
        !dir.join("runs").exists() || std::fs::read_dir(dir.join("runs")).unwrap().count() == 0
    );
    // The same through a config file, plus wrong types, empty, huge and binary files.
    let files: [(&str, &[u8]); 12] = [
        ("nan", b"log_std_max = nan\n"),
        ("inf", b"gamma = inf\n"),
        ("string", b"hidden = \"big\"\n"),
        ("negative", b"steps = -1\n"),
        ("fraction", b"steps = 1.5\n"),
        ("huge-int", b"steps = 100000000000000000000000000000\n"),
        ("algo-int", b"algo = 3\n"),
        ("table", b"[task]\nid = 1\n"),
        ("unknown", b"gama = 0.9\n"),
        ("truncated", b"hidden = [256, \n"),
        ("binary", b"\x00\xff\xfe\x01steps"),
        ("empty-list", b"hidden = []\n"),
    ];
    for (name, text) in files {
        let path = dir.write(&format!("{name}.toml"), text);
        let out = bex(
            &[
                "train",
                "--config",
                s(&path),
                "--name",
                "c",
                "--steps",
                "10",
            ],
            &dir,
        );
        assert_no_crash(&out, name);
        assert!(!out.status.success(), "{name} was accepted");
        assert_eq!(
            stderr(&out).trim_end().lines().count(),
            1,
            "{name}: {}",
            stderr(&out)
        );
        assert!(!dir.join("runs/c").exists(), "{name} left a run folder");
    }
    // An empty config file is every default: valid (a short run proves it).
    let empty = dir.write("empty.toml", "");
    let out = bex(
        &[
            &["train", "--config", s(&empty), "--name", "e"],
            TINY,
            &["--steps", "20"],
        ]
        .concat(),
        &dir,
    );
    assert!(out.status.success(), "{}", stderr(&out));
}

#[test]
fn endless_and_oversized_inputs_are_refused_without_reading_them_whole() {
    let dir = Scratch::new("endless");
    let run = dir.run_copy("ip");
    let cases: [(&[&str], &str); 4] = [
        (
            &["train", "--config", "/dev/zero"],
            "cannot read config file /dev/zero",
        ),
        (
            &[
                "rollout",
                "--task",
                "InvertedPendulum-v4",
                "--actions",
                "/dev/zero",
            ],
            "could not read the actions file /dev/zero",
        ),
        (
            &["rollout", "--task", "InvertedPendulum-v4", "--actions", "/"],
            "is a directory",
        ),
        (
            &[
                "export",
                "--run",
                s(&run),
                "--out",
                "m.bexq",
                "--calibration",
                "/dev/zero",
            ],
            "calibration file /dev/zero",
        ),
    ];
    for (args, expected) in cases {
        let out = bex(args, &dir);
        assert_refused(&out, &format!("{args:?}"), expected);
    }
    assert!(!dir.join("m.bexq").exists());
}

#[test]
fn every_output_path_is_checked_before_anything_is_written() {
    let dir = Scratch::new("outputs");
    let run = dir.run_copy("ip");
    let out = bex(
        &[
            "export",
            "--run",
            s(&run),
            "--out",
            "m.bexq",
            "--report",
            "nodir/r.json",
        ],
        &dir,
    );
    assert_refused(&out, "export --report nodir", "nodir/r.json");
    assert!(!dir.join("m.bexq").exists(), "the .bexq was written anyway");
    let out = bex(&["plot", "--runs", s(&run), "--out", "nodir/c.svg"], &dir);
    assert_refused(&out, "plot --out nodir", "nodir/c.svg");
    assert!(!stderr(&out).contains(".tmp"), "{}", stderr(&out));
    let out = bex(&["table", "--runs", s(&run), "--csv", "nodir/t.csv"], &dir);
    assert_refused(&out, "table --csv nodir", "nodir/t.csv");
    assert!(
        out.stdout.is_empty(),
        "the table was printed before the failure"
    );
    let out = bex(&["export", "--run", s(&run), "--out", s(&dir)], &dir);
    assert_refused(&out, "export --out <a directory>", "is a directory");
    // No temporary file is left anywhere.
    let left: Vec<_> = std::fs::read_dir(&*dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("tmp"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

/// `bytes` with one byte changed at each of `count` positions spread over the file.
fn mutations(bytes: &[u8], count: usize) -> impl Iterator<Item = Vec<u8>> + '_ {
    (0..count).map(move |k| {
        let mut b = bytes.to_vec();
        let at = (k * 7919 + 13) % b.len();
        b[at] ^= 1 << (k % 8);
        b
    })
}

#[test]
fn truncated_flipped_and_empty_run_files_are_errors_for_eval_export_table_and_plot() {
    let dir = Scratch::new("damage");
    // Which commands read which file.
    let (loads, reports, all) = (&[0, 1][..], &[2, 3][..], &[0, 1, 2, 3][..]);
    let files = [
        ("checkpoints/step-0000000300.pt", loads),
        ("checkpoints/model-0000000300.pt", loads),
        ("config.toml", all),
        ("metrics.csv", reports),
    ];
    let mut case = 0;
    for (file, readers) in files {
        let original = std::fs::read(trained().join(file)).unwrap();
        let mut damaged: Vec<Vec<u8>> = vec![Vec::new(), original[..original.len() / 2].to_vec()];
        damaged.extend(mutations(&original, 1));
        for bytes in damaged {
            case += 1;
            let run = dir.run_copy(&format!("r{case}"));
            std::fs::write(run.join(file), &bytes).unwrap();
            let commands: [&[&str]; 4] = [
                &["eval", "--run", s(&run), "--episodes", "1"],
                &["export", "--run", s(&run), "--out", "m.bexq"],
                &["table", "--runs", s(&run)],
                &["plot", "--runs", s(&run), "--out", "c.svg"],
            ];
            for args in readers.iter().map(|&i| commands[i]) {
                // A flipped bit may land in a float's digits and leave the file valid: then
                // success is right. What must never happen is a crash or a stray file.
                let out = bex(args, &dir);
                assert_no_crash(&out, &format!("{file} damaged, {args:?}"));
                if !out.status.success() {
                    assert_eq!(
                        stderr(&out).trim_end().lines().count(),
                        1,
                        "{}",
                        stderr(&out)
                    );
                }
            }
        }
    }
}

#[test]
fn two_trainers_never_share_a_run_and_readers_are_not_blocked() {
    let dir = Scratch::new("concurrent");
    let tiny = [TINY, &["--steps", "1500", "--checkpoint-every", "100"]].concat();
    let args = [&["train", "--name", "c"], &tiny[..]].concat();
    let mut first = command(&args, &dir).stderr(Stdio::piped()).spawn().unwrap();
    // Wait until the first trainer holds the lock and has written a checkpoint.
    let deadline = Instant::now() + Duration::from_secs(60);
    while !dir
        .join("runs/c/checkpoints")
        .read_dir()
        .is_ok_and(|mut d| {
            d.any(|e| {
                e.unwrap()
                    .file_name()
                    .to_string_lossy()
                    .starts_with("step-")
            })
        })
    {
        assert!(Instant::now() < deadline, "no checkpoint after 60 s");
        std::thread::sleep(Duration::from_millis(50));
    }
    let resumed = [&["train", "--name", "c", "--resume"], &tiny[..]].concat();
    let second = bex(&resumed, &dir);
    assert_refused(&second, "a second trainer", "in use by another process");
    let fresh = bex(&args, &dir);
    assert_refused(&fresh, "a second fresh start", "already exists");
    let eval = bex(&["eval", "--run", "runs/c", "--episodes", "1"], &dir);
    assert!(eval.status.success(), "{}", stderr(&eval));
    let status = first.wait().unwrap();
    let mut err = String::new();
    first
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    assert!(status.success(), "{err}");
}

/// A small deterministic generator for the kill times (the test must be repeatable).
fn next(state: &mut u64) -> u64 {
    *state = state
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    *state >> 33
}

/// Whether another process holds the run's lock (the trainer is past start-up).
fn locked(run: &Path) -> bool {
    let Ok(file) = std::fs::File::open(run.join("LOCK")) else {
        return false;
    };
    use std::os::fd::AsRawFd;
    // SAFETY: flock on a descriptor this function owns; released when `file` drops.
    unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) != 0 }
}

#[test]
fn a_run_killed_at_random_moments_resumes_to_the_uninterrupted_curve() {
    let dir = Scratch::new("kill");
    fn args(name: &str) -> Vec<&str> {
        [
            &["train", "--name", name, "--resume"],
            TINY,
            &["--steps", "500", "--checkpoint-every", "50"],
        ]
        .concat()
    }
    let out = bex(&args("whole"), &dir);
    assert!(out.status.success(), "{}", stderr(&out));
    let run = dir.join("runs/killed");
    let mut seed = 12;
    for kill in 0..8 {
        let mut child: Child = command(&args("killed"), &dir)
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        // Every other kill lands in start-up; the rest once training runs, anywhere in a step,
        // an evaluation or a checkpoint write.
        if kill % 2 == 1 {
            let deadline = Instant::now() + Duration::from_secs(30);
            while !locked(&run) && child.try_wait().unwrap().is_none() {
                assert!(Instant::now() < deadline, "the trainer never started");
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        std::thread::sleep(Duration::from_millis(next(&mut seed) % 1200));
        let _ = child.kill();
        child.wait().unwrap();
    }
    let out = bex(&args("killed"), &dir);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(run.join("DONE").exists());
    // Every column but the wall-clock rate is the uninterrupted run's.
    let curve = |name: &str| -> Vec<String> {
        std::fs::read_to_string(dir.join(format!("runs/{name}/metrics.csv")))
            .unwrap()
            .lines()
            .map(|l| l.rsplit_once(',').unwrap().0.to_string())
            .collect()
    };
    assert_eq!(curve("killed"), curve("whole"));
    let left: Vec<_> = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("tmp"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn user_errors_print_no_backtrace_even_with_rust_backtrace_set() {
    let dir = Scratch::new("backtrace");
    let cases: [&[&str]; 4] = [
        &["eval", "--run", "missing"],
        &["export", "--run", "missing", "--out", "m.bexq"],
        &["table", "--runs", "missing"],
        &["train", "--task", "Nope-v0"],
    ];
    for args in cases {
        let out = bex(args, &dir);
        assert_refused(&out, &format!("{args:?}"), "");
        assert!(stderr(&out).starts_with("bex: "), "{}", stderr(&out));
        assert_eq!(out.status.code(), Some(1));
    }
    let usage = bex(&["train", "--steps", "many"], &dir);
    assert_eq!(usage.status.code(), Some(2), "{}", stderr(&usage));
}

/// The exit codes the README's table gives a program (`column` 1: bex, 2: firmware-sim).
fn readme_exit_codes(column: usize) -> Vec<u32> {
    let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../README.md"))
        .expect("the workspace README");
    let section = readme
        .split("\n## Exit codes\n")
        .nth(1)
        .expect("an `## Exit codes` section");
    let section = section.split("\n## ").next().unwrap_or_default();
    section
        .lines()
        .filter_map(|line| {
            let cells: Vec<String> = line
                .replace("\\|", "")
                .split('|')
                .map(|c| c.trim().to_string())
                .collect();
            let code = cells.get(1)?.parse::<u32>().ok()?;
            (!cells.get(column + 1)?.is_empty()).then_some(code)
        })
        .collect()
}

/// The exit codes `--help` lists after "Exit codes:".
fn help_exit_codes(help: &str) -> Vec<u32> {
    let list = help
        .split("Exit codes:")
        .nth(1)
        .expect("--help lists its exit codes");
    list.split(';')
        .map_while(|item| {
            let digits: String = item
                .trim()
                .chars()
                .take_while(char::is_ascii_digit)
                .collect();
            digits.parse().ok()
        })
        .collect()
}

#[test]
fn the_readme_exit_code_table_and_help_agree() {
    let out = bex(&["--help"], Path::new("."));
    assert!(out.status.success());
    let help = String::from_utf8(out.stdout).unwrap();
    assert_eq!(help_exit_codes(&help), readme_exit_codes(1), "{help}");
}

#[test]
fn huge_counts_are_refused_before_anything_is_allocated() {
    let dir = Scratch::new("counts");
    let max = "18446744073709551615";
    let cases: [(&[&str], &str); 5] = [
        (
            &["bench", "train", "--algo", "sac", "--seeds", max],
            "--seeds must be in",
        ),
        (
            &[
                "bench",
                "env",
                "--task",
                "InvertedPendulum-v4",
                "--steps",
                max,
            ],
            "--steps must be in",
        ),
        (
            &[
                "bench",
                "train",
                "--task",
                "InvertedPendulum-v4",
                "--warmup",
                max,
            ],
            "overflows",
        ),
        (
            &[
                "train",
                "--task",
                "InvertedPendulum-v4",
                "--threads",
                "100000",
            ],
            "--threads",
        ),
        (
            &[
                "train",
                "--task",
                "InvertedPendulum-v4",
                "--steps",
                max,
                "--buffer-size",
                max,
            ],
            "this run needs about",
        ),
    ];
    for (args, expected) in cases {
        let out = bex(args, &dir);
        assert_refused(&out, &format!("{args:?}"), expected);
    }
    let run = dir.run_copy("ip");
    let out = bex(&["table", "--runs", s(&run), "--last", max], &dir);
    assert!(out.status.success(), "{}", stderr(&out));
}
