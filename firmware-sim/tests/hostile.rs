//! firmware-sim against a hostile user: closed pipes, non-finite and wrong-typed flags, endless,
//! oversized, empty, truncated and bit-flipped model files, absurd episode counts, concurrent
//! writers of one report and kills at random moments. The contract: no panic, abort or hang;
//! the documented exit code; a report file that is complete or absent, never partial.
mod common;
#[path = "../../host-trainer/tests/small_disk/mod.rs"]
mod small_disk;

use common::Scratch;
use firmware_sim::synthetic::{Shape, model};
use firmware_sim::{Args, ExitCode};
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const TASK: &str = "InvertedPendulum-v4";

fn model_bytes() -> Vec<u8> {
    let info = bex_tasks::make(TASK).unwrap().info().clone();
    let mut shape = Shape::for_task(&info);
    shape.actor_hidden = vec![16, 16];
    shape.ensemble = Some((3, vec![16]));
    shape.selection.candidates = 8;
    model(&shape, 7).unwrap()
}

fn write_model(dir: &Path) -> PathBuf {
    let path = dir.join("model.bexq");
    std::fs::write(&path, model_bytes()).unwrap();
    path
}

fn command(args: &[&str]) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_firmware-sim"));
    command.args(args).env("RUST_BACKTRACE", "1");
    command
}

/// Runs firmware-sim to completion; 60 s without an exit is a hang and fails the test.
fn run_bounded(command: &mut Command, args: &[&str]) -> Output {
    let child = command
        .stdin(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id() as libc::pid_t;
    let (send, receive) = std::sync::mpsc::channel();
    std::thread::spawn(move || send.send(child.wait_with_output().unwrap()));
    receive
        .recv_timeout(Duration::from_secs(60))
        .unwrap_or_else(|_| {
            // SAFETY: kill(2) on the child this function started.
            unsafe { libc::kill(pid, libc::SIGKILL) };
            panic!("firmware-sim {args:?} hung for 60 s")
        })
}

fn sim(args: &[&str]) -> Output {
    run_bounded(command(args).stdout(Stdio::piped()), args)
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Exited (no signal) with `code`, no panic, no backtrace.
fn assert_exit(out: &Output, code: ExitCode, what: &str) {
    let err = stderr(out);
    assert!(!err.contains("panicked"), "{what} panicked: {err}");
    assert!(!err.to_lowercase().contains("backtrace"), "{what}: {err}");
    assert_eq!(out.status.signal(), None, "{what} died of a signal: {err}");
    assert_eq!(
        out.status.code(),
        Some(i32::from(code.code())),
        "{what}: {err}"
    );
}

#[test]
fn a_closed_stdout_still_writes_the_report_and_keeps_the_exit_code() {
    let dir = Scratch::new("hostile", "pipe");
    let model = write_model(&dir);
    let report = dir.join("r.json");
    let args = [
        "--model",
        model.to_str().unwrap(),
        "--max-steps",
        "20",
        "--report",
        report.to_str().unwrap(),
    ];
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = run_bounded(command(&args).stdout(writer), &args);
    assert_exit(&out, ExitCode::Ok, "| true");
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(json["task"]["id"], TASK);
}

#[test]
fn flags_that_cannot_mean_anything_are_usage_errors() {
    let dir = Scratch::new("hostile", "flags");
    let model = write_model(&dir);
    let m = model.to_str().unwrap();
    let bad: [&[&str]; 14] = [
        &["--deadline-us", "NaN"],
        &["--deadline-us=-5"],
        &["--deadline-us", "inf"],
        &["--deadline-us", "0"],
        &["--deadline-us", "1e999"],
        &["--mcu-mhz", "nan"],
        &["--mcu-mhz", "0"],
        &["--episodes", "0"],
        &["--episodes=-1"],
        &["--episodes", "1.5"],
        &["--episodes", "18446744073709551616"],
        &["--max-steps", "0"],
        &["--mode", "wild"],
        &["--seed", "x"],
    ];
    for extra in bad {
        let args = [&["--model", m][..], extra].concat();
        let out = sim(&args);
        assert_exit(&out, ExitCode::Usage, &format!("{extra:?}"));
    }
}

#[test]
fn unreadable_endless_oversized_and_empty_model_files_exit_3() {
    let dir = Scratch::new("hostile", "files");
    let empty = dir.join("empty.bexq");
    std::fs::write(&empty, b"").unwrap();
    let model = write_model(&dir);
    let size = std::fs::metadata(&model).unwrap().len();
    let limit = (size - 1).to_string();
    let cases: [(&[&str], &str); 6] = [
        (&["--model", "/dev/zero"], "more than the limit"),
        (&["--model", "/"], "is a directory"),
        (&["--model", "no-such.bexq"], "No such file"),
        (
            &["--model", empty.to_str().unwrap()],
            "not a valid bex model",
        ),
        (
            &[
                "--model",
                model.to_str().unwrap(),
                "--max-model-bytes",
                &limit,
            ],
            "more than the limit",
        ),
        (
            &["--model", "/dev/zero", "--max-model-bytes", "0"],
            "more than the limit",
        ),
    ];
    for (args, expected) in cases {
        let started = Instant::now();
        let out = sim(args);
        assert_exit(&out, ExitCode::InvalidModel, &format!("{args:?}"));
        assert!(
            stderr(&out).contains(expected),
            "{args:?}: {}",
            stderr(&out)
        );
        assert_eq!(
            stderr(&out).trim_end().lines().count(),
            1,
            "{}",
            stderr(&out)
        );
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "{args:?} took too long"
        );
    }
}

#[test]
fn every_truncation_and_many_bit_flips_are_errors_or_valid_runs_never_crashes() {
    let dir = Scratch::new("hostile", "mutations");
    let original = model_bytes();
    let path = dir.join("m.bexq");
    let args = |extra: &[&str]| {
        let mut argv = vec![
            "firmware-sim",
            "--model",
            path.to_str().unwrap(),
            "--max-steps",
            "3",
        ];
        argv.extend_from_slice(extra);
        clap::Parser::parse_from(argv)
    };
    let (plain, bounded): (Args, Args) = (args(&[]), args(&["--mode", "bounded"]));
    let mut cases: Vec<Vec<u8>> = (0..original.len())
        .step_by(original.len().div_ceil(150))
        .map(|n| original[..n].to_vec())
        .collect();
    cases.extend((0..300).map(|k| {
        let mut b = original.clone();
        let at = (k * 7919 + 1) % b.len();
        b[at] ^= 1 << (k % 8);
        b
    }));
    let mut rejected = 0;
    for bytes in &cases {
        std::fs::write(&path, bytes).unwrap();
        for args in [&plain, &bounded] {
            match firmware_sim::run(args) {
                Ok(report) => assert!(report.episodes.iter().all(|e| e.ret.is_finite())),
                Err(e) => {
                    rejected += 1;
                    assert!(
                        matches!(
                            e.exit_code(),
                            ExitCode::InvalidModel | ExitCode::TaskMismatch | ExitCode::Failure
                        ),
                        "{e}"
                    );
                }
            }
        }
    }
    // The CRC catches every flip and every truncation.
    assert_eq!(rejected, 2 * cases.len());
}

/// Whether process `pid` has a handler for SIGINT installed (bit 2 of /proc's SigCgt mask).
fn catches_sigint(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|status| {
            let mask = status.lines().find_map(|l| l.strip_prefix("SigCgt:"))?;
            u64::from_str_radix(mask.trim(), 16).ok()
        })
        .is_some_and(|mask| mask & (1 << (libc::SIGINT - 1)) != 0)
}

#[test]
fn an_endless_episode_count_allocates_nothing_up_front_and_stops_on_ctrl_c() {
    let dir = Scratch::new("hostile", "episodes");
    let model = write_model(&dir);
    for episodes in ["18446744073709551615", "1000000000000"] {
        let args = [
            "--model",
            model.to_str().unwrap(),
            "--episodes",
            episodes,
            "--max-steps",
            "1",
        ];
        let child = command(&args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // Once the Ctrl-C handler is in place, let it run (a real allocation per episode up
        // front would have aborted by now), then interrupt it.
        let started = Instant::now();
        while !catches_sigint(child.id()) {
            assert!(started.elapsed() < Duration::from_secs(30), "no handler");
            std::thread::sleep(Duration::from_millis(10));
        }
        std::thread::sleep(Duration::from_millis(500));
        // SAFETY: kill(2) on the child this test started.
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
        let out = child.wait_with_output().unwrap();
        assert_exit(&out, ExitCode::Interrupted, episodes);
    }
}

#[test]
fn concurrent_and_killed_writers_leave_a_complete_report_or_none() {
    let dir = Scratch::new("hostile", "writers");
    let model = write_model(&dir);
    let report = dir.join("r.json");
    let args = [
        "--model",
        model.to_str().unwrap(),
        "--episodes",
        "3",
        "--max-steps",
        "200",
        "--report",
        report.to_str().unwrap(),
    ];
    let children: Vec<_> = (0..3)
        .map(|_| command(&args).stdout(Stdio::null()).spawn().unwrap())
        .collect();
    for mut child in children {
        assert!(child.wait().unwrap().success());
    }
    serde_json::from_slice::<serde_json::Value>(&std::fs::read(&report).unwrap()).unwrap();
    let mut state = 5u64;
    for _ in 0..6 {
        std::fs::remove_file(&report).ok();
        let mut child = command(&args).stdout(Stdio::null()).spawn().unwrap();
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1);
        std::thread::sleep(Duration::from_millis(50 + (state >> 33) % 1000));
        let _ = child.kill();
        child.wait().unwrap();
        if let Ok(bytes) = std::fs::read(&report) {
            serde_json::from_slice::<serde_json::Value>(&bytes).expect("a partial report");
        }
    }
}

#[test]
fn the_readme_exit_code_table_and_help_agree() {
    let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../README.md"))
        .expect("the workspace README");
    let section = readme
        .split("\n## Exit codes\n")
        .nth(1)
        .expect("an `## Exit codes` section");
    let section = section.split("\n## ").next().unwrap_or_default();
    // The table's firmware-sim column: codes whose cell is not empty and not "never".
    let table: Vec<u32> = section
        .lines()
        .filter_map(|line| {
            let cells: Vec<String> = line
                .replace("\\|", "")
                .split('|')
                .map(|c| c.trim().to_string())
                .collect();
            let code = cells.get(1)?.parse::<u32>().ok()?;
            let cell = cells.get(3)?;
            (!cell.is_empty() && !cell.starts_with("never")).then_some(code)
        })
        .collect();
    let out = sim(&["--help"]);
    let help = String::from_utf8(out.stdout).unwrap();
    let list = help
        .split("Exit codes:")
        .nth(1)
        .expect("--help lists its exit codes");
    let listed: Vec<u32> = list
        .split(';')
        .map_while(|item| {
            let digits: String = item
                .trim()
                .chars()
                .take_while(char::is_ascii_digit)
                .collect();
            digits.parse().ok()
        })
        .collect();
    assert_eq!(listed, table, "{help}");
    // Every code the program can return is in both.
    let codes = [
        ExitCode::Ok,
        ExitCode::Failure,
        ExitCode::Usage,
        ExitCode::InvalidModel,
        ExitCode::TaskMismatch,
        ExitCode::DeadlineMissed,
        ExitCode::PilUnavailable,
        ExitCode::PilMismatch,
        ExitCode::SerialDevice,
        ExitCode::HilTimeout,
        ExitCode::HilFrame,
        ExitCode::DiskFull,
        ExitCode::Interrupted,
    ];
    let codes: Vec<u32> = codes.iter().map(|c| u32::from(c.code())).collect();
    assert_eq!(listed, codes);
}

#[test]
fn a_report_on_a_full_disk_is_exit_11_naming_it_and_keeps_the_old_report() {
    let dir = Scratch::new("hostile", "full");
    let model = write_model(&dir);
    let Some(disk) = small_disk::SmallDisk::mount("firmware-sim-report", 16 * 1024) else {
        return;
    };
    let report = disk.join("r.json");
    std::fs::write(&report, b"the good report").unwrap();
    disk.fill();
    let args = [
        "--model",
        model.to_str().unwrap(),
        "--max-steps",
        "20",
        "--report",
        report.to_str().unwrap(),
    ];
    let out = sim(&args);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.signal(), None, "{err}");
    assert_eq!(out.status.code(), Some(11), "{err}");
    assert_eq!(
        err.trim_end(),
        format!(
            "firmware-sim: disk full: {} (no space left on device)",
            report.display()
        )
    );
    assert_eq!(std::fs::read(&report).unwrap(), b"the good report");
    assert!(small_disk::SmallDisk::temporaries(&disk).is_empty());
}
