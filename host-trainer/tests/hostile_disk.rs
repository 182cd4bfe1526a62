//! `bex` on a disk that is, or becomes, full: every writer (checkpoints, the world model's file,
//! `metrics.csv`, `config.toml`, `machine.toml`, exported `.bexq`/`.bexf` and reports, plots,
//! tables, rollouts, sweep markers) meets `ENOSPC` on a small tmpfs the test mounts itself. The
//! contract: no abort (libtorch's file writer used to abort the process from a destructor), one
//! line `bex: disk full: <path> (no space left on device)`, exit code 11, the old file or none
//! left where it was (never a part, never a temporary), and a run that resumes from its last good
//! checkpoint to the uninterrupted run's curve.
//!
//! Needs root to mount (CI runs the tests as root); elsewhere each test says `SKIPPED`.
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;

mod small_disk;
use small_disk::SmallDisk;

/// The flags of a tiny SAC+BE run (with a world model, so both tensor writers run).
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
    "200",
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
    "--steps",
    "600",
    "--checkpoint-every",
    "200",
];

const DISK_FULL: i32 = 11;

fn roomy(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("bex-disk-{}-roomy-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn bex(args: &[&str], dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bex"))
        .args(args)
        .current_dir(dir)
        .env("RUST_BACKTRACE", "1")
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn s(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// Exit 11 (no signal, no panic), and one `disk full` line, the last, naming a file below `under`
/// (`exactly`: that file).
fn assert_disk_full(out: &Output, what: &str, under: &Path, exactly: Option<&Path>) -> PathBuf {
    let err = stderr(out);
    assert_eq!(out.status.signal(), None, "{what} died of a signal: {err}");
    assert!(!err.contains("panicked"), "{what} panicked: {err}");
    assert_eq!(out.status.code(), Some(DISK_FULL), "{what}: {err}");
    let full: Vec<&str> = err.lines().filter(|l| l.contains("disk full")).collect();
    assert_eq!(full.len(), 1, "{what}: one disk-full line, got {err}");
    assert_eq!(Some(full[0]), err.lines().last(), "{what}: {err}");
    let path = full[0]
        .strip_prefix("bex: disk full: ")
        .and_then(|rest| rest.strip_suffix(" (no space left on device)"))
        .unwrap_or_else(|| panic!("{what}: not the disk-full message: {err}"));
    let path = PathBuf::from(path);
    assert!(
        path.starts_with(under),
        "{what}: {path:?} is not below {under:?}"
    );
    if let Some(exactly) = exactly {
        assert_eq!(path, exactly, "{what}");
    }
    path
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

/// Every column of a run's metrics.csv but the wall-clock rate.
fn curve(run: &Path) -> Vec<String> {
    std::fs::read_to_string(run.join("metrics.csv"))
        .unwrap()
        .lines()
        .map(|l| l.rsplit_once(',').unwrap().0.to_string())
        .collect()
}

/// The uninterrupted run, trained once on a roomy disk.
fn whole() -> &'static Path {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = roomy("whole");
        let out = bex(&[&["train", "--name", "whole"], TINY].concat(), &dir);
        assert!(out.status.success(), "{}", stderr(&out));
        dir.join("runs/whole")
    })
}

#[test]
fn a_disk_that_fills_during_training_stops_it_with_disk_full_and_it_resumes_to_the_whole_curve() {
    // Each size runs out in another writer (measured on Linux tmpfs, 4 KiB pages): config.toml
    // (a full disk), machine.toml,
    // the first world-model file, the first checkpoint, the second world-model file, the
    // second checkpoint; 48 KiB is the report.
    for kib in [4u64, 8, 16, 48, 128, 160] {
        let Some(disk) = SmallDisk::mount(&format!("train-{kib}"), kib * 1024) else {
            return;
        };
        if kib == 4 {
            // Full from the start: config.toml, named where the run would be.
            disk.fill();
        }
        let runs = disk.join("runs");
        let what = format!("train on {kib} KiB");
        let args = [&["train", "--name", "full", "--runs-dir", s(&runs)], TINY].concat();
        let out = bex(&args, &disk);
        let failed = assert_disk_full(&out, &what, &runs, None);
        if kib == 4 {
            assert_eq!(failed, runs.join("full/config.toml"));
        }
        let run = runs.join("full");
        assert!(
            SmallDisk::temporaries(&disk).is_empty(),
            "{what}: temporaries left: {:?}",
            SmallDisk::temporaries(&disk)
        );
        if !run.exists() {
            // Failed before the run's first file was in place: a fresh start is all there is.
            continue;
        }
        if let Ok(rows) = std::fs::read_to_string(run.join("metrics.csv")) {
            assert!(
                rows.is_empty() || rows.ends_with('\n'),
                "{what}: half a row"
            );
        }
        // Resume on a roomy disk: the uninterrupted run's curve.
        let dir = roomy(&format!("resume-{kib}"));
        copy_dir(&run, &dir.join("runs/full"));
        let out = bex(
            &[&["train", "--name", "full", "--resume"], TINY].concat(),
            &dir,
        );
        assert!(out.status.success(), "{what}, resumed: {}", stderr(&out));
        assert_eq!(
            curve(&dir.join("runs/full")),
            curve(whole()),
            "{what} (full at {failed:?})"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn a_checkpoint_or_metrics_write_on_a_full_disk_is_an_error_and_keeps_the_old_file() {
    let Some(disk) = SmallDisk::mount("library", 64 * 1024) else {
        return;
    };
    // Checkpoints (and the world model's file, the same writer): an error, not an abort.
    let path = disk.join("step.pt");
    let tensors = vec![("x".to_string(), tch::Tensor::from_slice(&[1.0f32, 2.0]))];
    bex::run::save_tensors(&tensors, &path).unwrap();
    let old = std::fs::read(&path).unwrap();
    disk.fill();
    let big = vec![(
        "x".to_string(),
        tch::Tensor::zeros([64 * 1024], (tch::Kind::Float, tch::Device::Cpu)),
    )];
    let error = bex::run::save_tensors(&big, &path).unwrap_err();
    let full = bex::fsio::disk_full_in(&error).unwrap_or_else(|| panic!("not disk full: {error}"));
    assert_eq!(full.path, path);
    assert_eq!(std::fs::read(&path).unwrap(), old);
    let back = bex::fsio::read_tensors(&path, tch::Device::Cpu).unwrap();
    assert_eq!(back[0].1.size(), [2]);
    assert!(SmallDisk::temporaries(&disk).is_empty());

    // metrics.csv: the failed row is cut off again, the file keeps whole rows.
    std::fs::remove_file(disk.join(".filler")).unwrap();
    let metrics = disk.join("metrics.csv");
    let rows = bex::metrics::read(&whole().join("metrics.csv")).unwrap();
    let mut writer = bex::metrics::MetricsWriter::open(&metrics, None).unwrap();
    writer.write(&rows[0]).unwrap();
    let before = std::fs::read(&metrics).unwrap();
    disk.fill();
    let mut failed = None;
    for row in rows.iter().cycle().take(2000) {
        if let Err(e) = writer.write(row) {
            failed = Some(e);
            break;
        }
    }
    let error = failed.expect("a full disk fails a row");
    let full = bex::fsio::disk_full_in(&error).unwrap_or_else(|| panic!("not disk full: {error}"));
    assert_eq!(full.path, metrics);
    let after = std::fs::read(&metrics).unwrap();
    assert!(after.starts_with(&before) && after.ends_with(b"\n"));
    assert_eq!(after, writer.contents());
}

/// A trained run on a roomy disk, for the readers' outputs.
fn trained() -> &'static Path {
    whole()
}

#[test]
fn exports_plots_tables_and_rollouts_on_a_full_disk_name_the_file_and_keep_the_old_one() {
    let run = trained();
    let work = roomy("outputs");
    let actions = work.join("a.csv");
    std::fs::write(&actions, "0.1\n0.2\n0.3\n").unwrap();
    let Some(disk) = SmallDisk::mount("outputs", 64 * 1024) else {
        return;
    };
    let good = disk.join("good");
    std::fs::create_dir_all(&good).unwrap();
    let out = |name: &str| good.join(name);
    let cases: Vec<(Vec<String>, PathBuf)> = vec![
        (
            vec!["export", "--run", s(run), "--out", s(&out("m.bexq"))]
                .into_iter()
                .map(String::from)
                .collect(),
            out("m.bexq"),
        ),
        (
            vec![
                "export",
                "--run",
                s(run),
                "--out",
                s(&work.join("m.bexq")),
                "--report",
                s(&out("r.json")),
            ]
            .into_iter()
            .map(String::from)
            .collect(),
            out("r.json"),
        ),
        (
            vec!["plot", "--runs", s(run), "--out", s(&out("c.png"))]
                .into_iter()
                .map(String::from)
                .collect(),
            out("c.png"),
        ),
        (
            vec!["plot", "--runs", s(run), "--out", s(&out("c.svg"))]
                .into_iter()
                .map(String::from)
                .collect(),
            out("c.svg"),
        ),
        (
            vec!["table", "--runs", s(run), "--csv", s(&out("t.csv"))]
                .into_iter()
                .map(String::from)
                .collect(),
            out("t.csv"),
        ),
        (
            vec![
                "rollout",
                "--task",
                "InvertedPendulum-v4",
                "--actions",
                s(&actions),
                "--out",
                s(&out("steps.jsonl")),
            ]
            .into_iter()
            .map(String::from)
            .collect(),
            out("steps.jsonl"),
        ),
    ];
    // The good files first, then no room.
    for (_, file) in &cases {
        std::fs::write(file, b"the good file").unwrap();
    }
    disk.fill();
    for (args, file) in &cases {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let what = format!("{args:?}");
        let got = bex(&args, &work);
        assert_disk_full(&got, &what, &disk, Some(file));
        assert_eq!(std::fs::read(file).unwrap(), b"the good file", "{what}");
        assert!(
            got.stdout.is_empty() || !args.contains(&"table"),
            "{what}: printed before failing"
        );
    }
    assert!(
        SmallDisk::temporaries(&disk).is_empty(),
        "{:?}",
        SmallDisk::temporaries(&disk)
    );

    // The float policy (.bexf) written after the .bexq: room for the one, not the other.
    std::fs::remove_file(disk.join(".filler")).unwrap();
    let bexq = std::fs::metadata(work.join("m.bexq")).unwrap().len();
    let bexf = out("m2.bexf");
    std::fs::write(&bexf, b"the good file").unwrap();
    disk.leave_free(bexq);
    let bexq_out = out("m2.bexq");
    let args = ["export", "--run", s(run), "--out", s(&bexq_out)];
    let got = bex(&args, &work);
    assert_disk_full(&got, "export's .bexf", &disk, Some(&bexf));
    assert_eq!(std::fs::read(&bexf).unwrap(), b"the good file");
    assert!(SmallDisk::temporaries(&disk).is_empty());
    let _ = std::fs::remove_dir_all(&work);
}

#[test]
fn a_sweep_on_a_disk_that_fills_stops_with_disk_full_and_a_rerun_on_room_finishes_it() {
    let Some(disk) = SmallDisk::mount("sweep", 48 * 1024) else {
        return;
    };
    let runs = disk.join("runs");
    let study = |runs: &Path| {
        format!(
            "runs_dir = \"{}\"\nthreads = 1\n[base]\ntask = \"InvertedPendulum-v4\"\nsteps = 600\n\
             hidden = [32, 32]\nbatch_size = 32\neval_every = 200\neval_episodes = 1\n\
             checkpoint_every = 200\n[grid]\nalgo = [\"sac\"]\nseed = [0, 1]\n",
            runs.display()
        )
    };
    let work = roomy("sweep");
    let file = work.join("study.toml");
    std::fs::write(&file, study(&runs)).unwrap();
    let out = bex(&["sweep", "run", s(&file), "--jobs", "1"], &work);
    // The run's training (its checkpoints, its log) met the full disk: the sweep names the run.
    assert_disk_full(&out, "sweep run", &runs, None);
    assert!(
        SmallDisk::temporaries(&disk).is_empty(),
        "{:?}",
        SmallDisk::temporaries(&disk)
    );
    // The sbatch script on the full disk: named, not half-written.
    disk.fill();
    let out = bex(&["sweep", "slurm", s(&file)], &work);
    let script = assert_disk_full(&out, "sweep slurm", &runs, None);
    assert!(!script.exists(), "{script:?}");
    assert!(SmallDisk::temporaries(&disk).is_empty());
    // On a roomy disk the sweep continues every run to the end.
    let moved = work.join("runs");
    copy_dir(&runs, &moved);
    std::fs::write(&file, study(&moved)).unwrap();
    let out = bex(&["sweep", "run", s(&file), "--jobs", "1"], &work);
    assert!(out.status.success(), "{}", stderr(&out));
    let done = std::fs::read_dir(&moved)
        .unwrap()
        .filter(|e| e.as_ref().unwrap().path().join("DONE").exists())
        .count();
    assert_eq!(done, 2);
    let _ = std::fs::remove_dir_all(&work);
}
