//! `bex record` end to end: a tiny trained run (deterministic and exploring), its exported files,
//! a grid of them, and every input it must refuse with one message, a non-zero exit and no file
//! left behind.
use bex_core::Rng;
use bex_core::export::{ActionMap, FloatActor, FloatPolicy};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;

/// A tiny SAC+BE run on InvertedPendulum-v4 (seconds to train).
const TINY: &[&str] = &[
    "--task",
    "InvertedPendulum-v4",
    "--algo",
    "sac-be",
    "--steps",
    "300",
    "--hidden",
    "16,16",
    "--batch-size",
    "32",
    "--eval-every",
    "300",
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

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("bex-record-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn bex(args: &[&str], dir: &Path) -> Output {
    bex_with(args, dir, &[])
}

fn bex_with(args: &[&str], dir: &Path, env: &[(&str, &str)]) -> Output {
    let mut command = Command::new(env!("CARGO_BIN_EXE_bex"));
    command
        .args(args)
        .current_dir(dir)
        .env("RUST_BACKTRACE", "1")
        .stdin(Stdio::null());
    for (k, v) in env {
        command.env(k, v);
    }
    command.output().unwrap()
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The shared trained run and its exported files, made once.
fn trained() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = scratch("trained");
        let mut args = vec!["train", "--name", "ip", "--runs-dir", "."];
        args.extend_from_slice(TINY);
        let out = bex(&args, &dir);
        assert!(out.status.success(), "training failed: {}", stderr(&out));
        let out = bex(&["export", "--run", "ip", "--out", "ip.bexq"], &dir);
        assert!(out.status.success(), "export failed: {}", stderr(&out));
        dir
    })
}

fn frames_of(gif: &Path) -> usize {
    let mut options = gif::DecodeOptions::new();
    options.set_color_output(gif::ColorOutput::Indexed);
    let mut decoder = options
        .read_info(std::fs::File::open(gif).unwrap())
        .unwrap();
    let mut n = 0;
    while decoder.read_next_frame().unwrap().is_some() {
        n += 1;
    }
    n
}

fn names(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

#[test]
fn a_run_and_its_exports_record_alone_and_side_by_side() {
    let run = trained();
    let out = scratch("ok");
    let video = |name: &str| out.join(name).display().to_string();
    // The run, deterministic, then exploring with its own rule (SAC+BE: bounded selection).
    for mode in ["deterministic", "exploring"] {
        let path = video(&format!("{mode}.gif"));
        let o = bex(
            &[
                "record",
                "ip",
                "--mode",
                mode,
                "--out",
                &path,
                "--width",
                "64",
                "--height",
                "64",
                "--max-steps",
                "20",
            ],
            run,
        );
        assert!(o.status.success(), "{mode}: {}", stderr(&o));
        let printed = String::from_utf8_lossy(&o.stdout);
        let frames: usize = printed
            .split(": ")
            .nth(1)
            .unwrap()
            .split(' ')
            .next()
            .unwrap()
            .parse()
            .unwrap();
        assert_eq!(frames_of(Path::new(&path)), frames, "{printed}");
    }
    // The run, its int8 and float files, in one grid from one seed: the deterministic panels
    // run the same actor, so the float file's return is the run's.
    let grid = video("grid.gif");
    let o = bex(
        &[
            "record",
            "ip",
            "ip.bexq",
            "ip.bexf",
            "--out",
            &grid,
            "--width",
            "48",
            "--height",
            "40",
            "--max-steps",
            "30",
            "--seed",
            "3",
        ],
        run,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let printed = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(printed.contains("of 96 x 80"), "{printed}");
    let returns: Vec<&str> = printed
        .lines()
        .skip(1)
        .map(|l| l.rsplit(": ").next().unwrap())
        .collect();
    assert_eq!(returns.len(), 3, "{printed}");
    assert_eq!(returns[0], returns[2], "{printed}");
    // MP4 through ffmpeg, when it is installed.
    if Command::new("ffmpeg")
        .arg("-version")
        .stdout(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
    {
        let mp4 = video("a.mp4");
        let o = bex(
            &[
                "record",
                "ip.bexq",
                "--out",
                &mp4,
                "--width",
                "64",
                "--height",
                "48",
                "--max-steps",
                "10",
            ],
            run,
        );
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(std::fs::metadata(&mp4).unwrap().len() > 0);
    }
    std::fs::remove_dir_all(&out).unwrap();
}

/// Arguments, environment, and a part of the one-line message expected.
type Case<'a> = (Vec<&'a str>, Vec<(&'a str, &'a str)>, &'a str);

#[test]
fn bad_inputs_are_one_message_a_failure_and_no_file() {
    let run = trained();
    let out = scratch("bad");
    std::fs::write(out.join("corrupt.bexq"), b"BEXQ this is not a weights file").unwrap();
    std::fs::write(out.join("noise.bexf"), [7u8; 64]).unwrap();
    let mut rng = Rng::new(1);
    let wrong_task = FloatPolicy {
        task: "NoSuchTask-v9".into(),
        actor: FloatActor::random(4, &[8], 1, &mut rng),
        actions: ActionMap::from_bounds(&[-3.0], &[3.0]),
    };
    std::fs::write(out.join("wrong.bexf"), wrong_task.to_bytes()).unwrap();
    let corrupt = out.join("corrupt.bexq").display().to_string();
    let noise = out.join("noise.bexf").display().to_string();
    let wrong = out.join("wrong.bexf").display().to_string();
    let gif = out.join("v.gif").display().to_string();
    let mp4 = out.join("v.mp4").display().to_string();
    let missing_run = out.join("no-such-run").display().to_string();
    let no_dir = out.join("no/dir/v.gif").display().to_string();
    let before = names(&out);
    let cases: Vec<Case> = vec![
        (
            vec!["record", &missing_run, "--out", &gif],
            vec![],
            "no such run directory or model file",
        ),
        (
            vec!["record", &corrupt, "--out", &gif],
            vec![],
            "corrupt.bexq",
        ),
        (vec!["record", &noise, "--out", &gif], vec![], "noise.bexf"),
        (
            vec!["record", &wrong, "--out", &gif],
            vec![],
            "unknown task 'NoSuchTask-v9'",
        ),
        (
            vec!["record", "ip", "--out", "/proc/bex-record-test.gif"],
            vec![],
            "cannot write",
        ),
        (
            vec!["record", "ip", "--out", &no_dir],
            vec![],
            "does not exist",
        ),
        (
            vec!["record", "ip", "--out", &gif, "--width", "0"],
            vec![],
            "1 to 4096",
        ),
        (
            vec!["record", "ip", "--out", &gif, "--height", "100000"],
            vec![],
            "1 to 4096",
        ),
        (
            vec!["record", "ip", "--out", &gif, "--camera", "nope"],
            vec![],
            "no camera 'nope'",
        ),
        (
            vec!["record", "ip", "--out", &gif, "--fps", "nan"],
            vec![],
            "frame rate",
        ),
        (
            vec!["record", "ip", "--out", &mp4],
            vec![("BEX_FFMPEG", "/nonexistent/ffmpeg")],
            "needs ffmpeg",
        ),
        (
            vec!["record", "ip.bexf", "--mode", "exploring", "--out", &gif],
            vec![],
            "deterministic actor",
        ),
        (
            vec!["record", "ip", "--out", &gif],
            vec![("MUJOCO_GL", "glfw")],
            "headless only",
        ),
    ];
    for (args, env, expected) in cases {
        let o = bex_with(&args, run, &env);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {err}");
        assert!(
            err.contains(expected),
            "{args:?}: expected '{expected}' in: {err}"
        );
        assert_eq!(
            err.trim().lines().count(),
            1,
            "{args:?}: not one line: {err}"
        );
        assert!(
            !err.contains("panicked") && !err.contains("backtrace"),
            "{err}"
        );
        assert_eq!(names(&out), before, "{args:?} left a file");
    }
    // Without ffmpeg a GIF still works.
    let o = bex_with(
        &[
            "record",
            "ip",
            "--out",
            &gif,
            "--width",
            "32",
            "--height",
            "32",
            "--max-steps",
            "3",
        ],
        run,
        &[("BEX_FFMPEG", "/nonexistent/ffmpeg")],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(Path::new(&gif).is_file());
    std::fs::remove_dir_all(&out).unwrap();
}
