//! `bex rollout` as a user runs it: the JSON Lines it prints reproduce Gymnasium's recorded
//! trajectory exactly, and every input mistake is one error line and a non-zero exit.
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A scratch folder of this test, removed when dropped.
struct Scratch(PathBuf);

impl Scratch {
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("bex-rollout-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }
    fn write(&self, name: &str, text: &str) -> PathBuf {
        let path = self.0.join(name);
        std::fs::write(&path, text).unwrap();
        path
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn bex(args: &[&str], dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bex"))
        .args(args)
        .current_dir(dir)
        .env_remove("RUST_BACKTRACE")
        .env_remove("RUST_LIB_BACKTRACE")
        .output()
        .unwrap()
}

fn fixture(id: &str) -> Value {
    let path = format!(
        "{}/tasks/tests/fixtures/gymnasium/{id}.json",
        env!("CARGO_MANIFEST_DIR")
    );
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Writes the fixture's initial state and actions as `bex rollout` takes them.
fn inputs(scratch: &Scratch, fixture: &Value) -> (PathBuf, PathBuf) {
    let state = serde_json::json!({ "qpos": fixture["qpos"], "qvel": fixture["qvel"] });
    let init = scratch.write("state.json", &state.to_string());
    let lines: Vec<String> = fixture["actions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|action| {
            let values: Vec<String> = action
                .as_array()
                .unwrap()
                .iter()
                .map(Value::to_string)
                .collect();
            values.join(",")
        })
        .collect();
    let actions = scratch.write("actions.csv", &(lines.join("\n") + "\n"));
    (init, actions)
}

fn single_error_line(output: &Output) -> String {
    assert!(!output.status.success(), "must fail");
    assert!(output.stdout.is_empty(), "nothing on stdout on failure");
    let stderr = String::from_utf8(output.stderr.clone()).unwrap();
    assert_eq!(
        stderr.trim_end().lines().count(),
        1,
        "one error line, got:\n{stderr}"
    );
    stderr
}

#[test]
fn rollout_prints_gymnasiums_trajectory_with_exact_floats_and_steps_on_after_termination() {
    let scratch = Scratch::new("exact");
    let fixture = fixture("Hopper-v5");
    let (init, actions) = inputs(&scratch, &fixture);
    let out = scratch.0.join("steps.jsonl");
    let args = [
        "rollout",
        "--task",
        "Hopper-v5",
        "--init",
        init.to_str().unwrap(),
    ];
    let output = bex(
        &[
            &args[..],
            &[
                "--actions",
                actions.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
        ]
        .concat(),
        &scratch.0,
    );
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(output.stdout.is_empty(), "--out keeps stdout empty");
    let text = std::fs::read_to_string(&out).unwrap();
    let lines: Vec<Value> = text
        .lines()
        .map(|line| serde_json::from_str(line).unwrap())
        .collect();
    let recorded = fixture["steps"].as_array().unwrap();
    assert_eq!(lines.len(), recorded.len());
    assert!(
        recorded.iter().any(|s| s["terminated"] == true),
        "the fixture terminates"
    );
    // serde_json's float_roundtrip parses both sides exactly, so Value equality is bit equality.
    for (i, (ours, gymnasium)) in lines.iter().zip(recorded).enumerate() {
        assert_eq!(ours, gymnasium, "step {i}");
    }
    assert!(!scratch.0.join("MUJOCO_LOG.TXT").exists());
}

#[test]
fn rollout_without_init_resets_with_the_seed() {
    let scratch = Scratch::new("seed");
    let actions = scratch.write("actions.csv", "0.5\n-0.5\n");
    let run = |seed: &str| {
        let output = bex(
            &[
                "rollout",
                "--task",
                "InvertedPendulum-v4",
                "--actions",
                "actions.csv",
                "--seed",
                seed,
            ],
            &scratch.0,
        );
        assert!(
            output.status.success(),
            "{}",
            String::from_utf8_lossy(&output.stderr)
        );
        String::from_utf8(output.stdout).unwrap()
    };
    assert_eq!(run("3").lines().count(), 2);
    assert_eq!(run("3"), run("3"));
    assert_ne!(run("3"), run("4"));
    drop(actions);
}

#[test]
fn an_action_of_the_wrong_width_is_one_error_line() {
    let scratch = Scratch::new("width");
    scratch.write("actions.csv", "0,0,0\n0,0\n");
    let output = bex(
        &["rollout", "--task", "Hopper-v4", "--actions", "actions.csv"],
        &scratch.0,
    );
    let error = single_error_line(&output);
    assert!(
        error.contains("actions.csv line 2: Hopper-v4 takes actions of 3 values, got 2"),
        "{error}"
    );
}

#[test]
fn an_unknown_task_is_one_error_line_listing_the_known_ones() {
    let scratch = Scratch::new("unknown");
    scratch.write("actions.csv", "0\n");
    let output = bex(
        &[
            "rollout",
            "--task",
            "Pendulum-v1",
            "--actions",
            "actions.csv",
        ],
        &scratch.0,
    );
    let error = single_error_line(&output);
    assert!(
        error.contains("unknown task 'Pendulum-v1'") && error.contains("InvertedPendulum-v5"),
        "{error}"
    );
}

#[test]
fn malformed_files_are_one_error_line_each() {
    let scratch = Scratch::new("malformed");
    scratch.write("actions.csv", "0,0,0\n0,zero,0\n");
    scratch.write("good.csv", "0,0,0\n");
    scratch.write("truncated.json", "{\"qpos\": [1.25, 0, 0");
    scratch.write(
        "short.json",
        "{\"qpos\": [0, 1.25, 0, 0, 0], \"qvel\": [0, 0, 0, 0, 0, 0]}",
    );
    let cases = [
        (
            &["--actions", "actions.csv"][..],
            "actions.csv line 2: 'zero' is not a finite number",
        ),
        (
            &["--actions", "missing.csv"][..],
            "could not read the actions file missing.csv",
        ),
        (
            &["--actions", "good.csv", "--init", "truncated.json"][..],
            "truncated.json is not a state file",
        ),
        (
            &["--actions", "good.csv", "--init", "short.json"][..],
            "Hopper-v4 has 6 qpos values, got 5",
        ),
    ];
    for (args, expected) in cases {
        let output = bex(
            &[&["rollout", "--task", "Hopper-v4"][..], args].concat(),
            &scratch.0,
        );
        let error = single_error_line(&output);
        assert!(error.contains(expected), "{args:?}: {error}");
    }
}
