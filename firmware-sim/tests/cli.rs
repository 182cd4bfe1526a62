//! firmware-sim as a user runs it: the binary, its exit codes, its messages and its report.
//! Models are synthetic (random weights of small shapes): these tests are about the tool, not
//! about a trained policy (tests/e2e.rs at the workspace root covers that).

mod common;

use common::Scratch;
use firmware_sim::synthetic::{Shape, model};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const TASK: &str = "InvertedPendulum-v4";

fn small_shape(task: &str) -> Shape {
    let info = bex_tasks::make(task).unwrap().info().clone();
    let mut shape = Shape::for_task(&info);
    shape.actor_hidden = vec![16, 16];
    shape.ensemble = Some((3, vec![16]));
    shape.selection.candidates = 8;
    shape
}

fn write_model(dir: &Path, task: &str) -> PathBuf {
    let path = dir.join("model.bexq");
    std::fs::write(&path, model(&small_shape(task), 7).unwrap()).unwrap();
    path
}

fn sim(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_firmware-sim"))
        .args(args)
        .output()
        .unwrap()
}

/// `firmware-sim --model MODEL ARGS.. --report REPORT`, and the report it wrote (JSON null when
/// it wrote none).
fn sim_report(model: &Path, args: &[&str], report: &Path) -> (Output, serde_json::Value) {
    let mut all = vec!["--model", model.to_str().unwrap()];
    all.extend_from_slice(args);
    all.extend(["--report", report.to_str().unwrap()]);
    let out = sim(&all);
    let json = std::fs::read(report)
        .map(|bytes| serde_json::from_slice(&bytes).unwrap())
        .unwrap_or(serde_json::Value::Null);
    (out, json)
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn stdout(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn native_run_prints_the_table_and_writes_the_report() {
    let dir = Scratch::new("cli", "native");
    let model = write_model(&dir, TASK);
    let args = ["--episodes", "2", "--max-steps", "30", "--mode", "bounded"];
    let (out, json) = sim_report(&model, &args, &dir.join("report.json"));
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let table = stdout(&out);
    assert!(table.contains("native, us (this host)"), "{table}");
    let episodes = json["episodes"].as_array().unwrap();
    assert_eq!(episodes.len(), 2);
    let ticks: u64 = episodes.iter().map(|e| e["steps"].as_u64().unwrap()).sum();
    assert!(ticks >= 2);
    assert_eq!(json["native"]["latency_us"]["count"].as_u64(), Some(ticks));
    assert_eq!(json["task"]["id"], TASK);
    assert_eq!(json["mode"], "bounded");
    // The default deadline is the task's control period (InvertedPendulum: 2 x 0.02 s).
    assert!((json["deadline_us"].as_f64().unwrap() - 40_000.0).abs() < 1e-6);
}

#[test]
fn truncated_model_is_rejected_as_invalid() {
    let dir = Scratch::new("cli", "truncated");
    let model = write_model(&dir, TASK);
    let bytes = std::fs::read(&model).unwrap();
    std::fs::write(&model, &bytes[..bytes.len() / 2]).unwrap();
    let out = sim(&["--model", model.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(3));
    assert!(stderr(&out).contains("truncated"), "{}", stderr(&out));
}

#[test]
fn bit_flipped_model_is_rejected_as_corrupt() {
    let dir = Scratch::new("cli", "flipped");
    let model = write_model(&dir, TASK);
    let mut bytes = std::fs::read(&model).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0x10;
    std::fs::write(&model, &bytes).unwrap();
    let out = sim(&["--model", model.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(3));
    assert!(stderr(&out).contains("CRC"), "{}", stderr(&out));
}

#[test]
fn wrong_version_model_is_rejected_with_its_version() {
    let dir = Scratch::new("cli", "version");
    let model = write_model(&dir, TASK);
    let mut bytes = std::fs::read(&model).unwrap();
    bytes[4..6].copy_from_slice(&99u16.to_le_bytes());
    std::fs::write(&model, &bytes).unwrap();
    let out = sim(&["--model", model.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(3));
    assert!(stderr(&out).contains("version 99"), "{}", stderr(&out));
}

#[test]
fn model_for_another_tasks_dims_is_rejected() {
    let dir = Scratch::new("cli", "dims");
    let model = write_model(&dir, "Hopper-v4");
    let out = sim(&["--model", model.to_str().unwrap(), "--task", TASK]);
    assert_eq!(out.status.code(), Some(4));
    let message = stderr(&out);
    assert!(
        message.contains("does not fit InvertedPendulum-v4") && message.contains("Hopper-v4"),
        "{message}"
    );
}

#[test]
fn missed_deadline_exits_with_its_code_and_keeps_the_report() {
    let dir = Scratch::new("cli", "deadline");
    let model = write_model(&dir, TASK);
    let args = ["--max-steps", "5", "--deadline-us", "0.001"];
    let (out, json) = sim_report(&model, &args, &dir.join("report.json"));
    assert_eq!(out.status.code(), Some(5));
    assert!(stderr(&out).contains("missed the"), "{}", stderr(&out));
    assert!(json["native"]["missed_ticks"].as_u64().unwrap() >= 1);
}

#[test]
fn bounded_mode_needs_the_ensemble() {
    let dir = Scratch::new("cli", "actor-only");
    let mut shape = small_shape(TASK);
    shape.ensemble = None;
    let path = dir.join("actor.bexq");
    std::fs::write(&path, model(&shape, 1).unwrap()).unwrap();
    let out = sim(&["--model", path.to_str().unwrap(), "--mode", "bounded"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(stderr(&out).contains("ensemble"), "{}", stderr(&out));
}

#[test]
fn missing_model_file_is_one_clear_sentence() {
    let out = sim(&["--model", "/nonexistent/model.bexq"]);
    // 3: every problem with the --model file has one code (the README's exit-code table).
    assert_eq!(out.status.code(), Some(3));
    assert!(
        stderr(&out).contains("cannot read the model file /nonexistent/model.bexq"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn pil_without_qemu_says_how_to_install_it() {
    let dir = Scratch::new("cli", "no-qemu");
    let model = write_model(&dir, TASK);
    let empty = dir.join("empty-path");
    std::fs::create_dir_all(&empty).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_firmware-sim"))
        .args([
            "--model",
            model.to_str().unwrap(),
            "--max-steps",
            "3",
            "--pil",
        ])
        .env("PATH", &empty)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(6));
    assert!(
        stderr(&out).contains("apt-get install qemu-system-arm"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn same_seed_gives_the_same_bounded_returns() {
    let dir = Scratch::new("cli", "seed");
    let model = write_model(&dir, TASK);
    let run = |name: &str| {
        let args = [
            "--mode",
            "bounded",
            "--episodes",
            "2",
            "--seed",
            "11",
            "--max-steps",
            "40",
        ];
        let (out, json) = sim_report(&model, &args, &dir.join(name));
        assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
        json["episodes"].clone()
    };
    assert_eq!(run("a.json"), run("b.json"));
}

#[test]
fn pil_returns_equal_native_and_instructions_are_counted() {
    let dir = Scratch::new("cli", "pil");
    let model = write_model(&dir, TASK);
    let args = [
        "--episodes",
        "2",
        "--max-steps",
        "25",
        "--mode",
        "bounded",
        "--pil",
    ];
    let (out, json) = sim_report(&model, &args, &dir.join("report.json"));
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    for episode in json["episodes"].as_array().unwrap() {
        assert_eq!(episode["pil_return"], episode["return"]);
    }
    let pil = &json["pil"];
    assert_eq!(pil["action_mismatches"], 0);
    assert_eq!(pil["returns_equal"], true);
    // A bounded tick runs the actor and N x M ensemble passes: thousands of instructions at least.
    assert!(
        pil["instructions"]["p50"].as_f64().unwrap() > 1000.0,
        "{pil}"
    );
    let implied = pil["implied_us"]["p50"].as_f64().unwrap() * 168.0;
    assert!((implied - pil["instructions"]["p50"].as_f64().unwrap()).abs() < 1e-6);
}

#[test]
fn compare_reads_the_float_policy_beside_the_model() {
    let dir = Scratch::new("cli", "compare");
    let model = write_model(&dir, TASK);
    let policy = firmware_sim::synthetic::float_policy(&small_shape(TASK), 7);
    std::fs::write(dir.join("model.bexf"), policy.to_bytes()).unwrap();
    let args = ["--max-steps", "20", "--compare"];
    let (out, json) = sim_report(&model, &args, &dir.join("report.json"));
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let float = &json["float"];
    // Every observation of the quantised episode is compared.
    assert_eq!(float["ticks"], json["episodes"][0]["steps"], "{json}");
    assert!(json["episodes"][0]["float_return"].is_number(), "{json}");
    // The same actor, int8 against f32: close on the action range of 6, but not bit-equal.
    let max = float["action_diff_max"].as_f64().unwrap();
    assert!(max > 0.0 && max < 0.1, "{float}");
}

#[test]
fn compare_with_a_run_folder_says_what_it_takes() {
    let dir = Scratch::new("cli", "compare-dir");
    let model = write_model(&dir, TASK);
    let out = sim(&[
        "--model",
        model.to_str().unwrap(),
        "--compare",
        dir.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(1));
    let message = stderr(&out);
    assert!(
        message.contains("a folder") && message.contains(".bexf"),
        "{message}"
    );
}

#[test]
fn a_bounded_deadline_cuts_candidates_and_reports_how_many() {
    let dir = Scratch::new("cli", "deadline-bounded");
    let model = write_model(&dir, TASK);
    let report = dir.join("report.json");
    let deadline = |us: &str| {
        let args = ["--mode", "bounded", "--max-steps", "5", "--deadline-us", us];
        sim_report(&model, &args, &report)
    };
    // A deadline far below one group of candidates: every tick scores none and returns the
    // policy mean, within budget except for the actor itself.
    let (out, json) = deadline("0.001");
    assert!(
        stdout(&out).contains("candidates scored under the deadline"),
        "{}",
        stdout(&out)
    );
    let counts = &json["native"]["candidates"];
    assert_eq!(counts["max"].as_u64(), Some(0), "{counts}");
    assert_eq!(counts["ticks"][0][1].as_u64(), Some(5), "{counts}");
    // A generous deadline scores every candidate on every tick.
    let (out, json) = deadline("10000000");
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let counts = &json["native"]["candidates"];
    assert_eq!(counts["min"], counts["of"], "{counts}");
}
