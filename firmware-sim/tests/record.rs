//! `firmware-sim --record`: the closed loop it ran, as a video, and the videos it must refuse
//! before running anything. Models are synthetic (random weights): the replay must still be the
//! run, frame for step.

mod common;

use common::Scratch;
use firmware_sim::synthetic::{Shape, model};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const TASK: &str = "InvertedPendulum-v4";

fn write_model(dir: &Path) -> PathBuf {
    let info = bex_tasks::make(TASK).unwrap().info().clone();
    let mut shape = Shape::for_task(&info);
    shape.actor_hidden = vec![16, 16];
    shape.ensemble = Some((3, vec![16]));
    shape.selection.candidates = 8;
    let path = dir.join("model.bexq");
    std::fs::write(&path, model(&shape, 7).unwrap()).unwrap();
    path
}

fn sim(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut command = Command::new(env!("CARGO_BIN_EXE_firmware-sim"));
    command.args(args);
    for (k, v) in env {
        command.env(k, v);
    }
    command.output().unwrap()
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn gif_frames(path: &Path) -> usize {
    let mut options = gif::DecodeOptions::new();
    options.set_color_output(gif::ColorOutput::Indexed);
    let mut decoder = options
        .read_info(std::fs::File::open(path).unwrap())
        .unwrap();
    let mut n = 0;
    while decoder.read_next_frame().unwrap().is_some() {
        n += 1;
    }
    n
}

#[test]
fn the_closed_loop_is_recorded_frame_for_step() {
    let dir = Scratch::new("record", "ok");
    let model = write_model(&dir);
    let video = dir.join("loop.gif");
    let report = dir.join("r.json");
    for mode in ["mean", "bounded"] {
        let out = sim(
            &[
                "--model",
                model.to_str().unwrap(),
                "--mode",
                mode,
                "--episodes",
                "2",
                "--max-steps",
                "12",
                "--record",
                video.to_str().unwrap(),
                "--record-width",
                "64",
                "--record-height",
                "48",
                "--report",
                report.to_str().unwrap(),
            ],
            &[],
        );
        assert!(out.status.success(), "{mode}: {}", stderr(&out));
        assert!(stderr(&out).contains("wrote"), "{}", stderr(&out));
        // InvertedPendulum renders at 25 fps, one frame a 40 ms step: each episode is its reset
        // frame and one per step.
        let json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
        let steps: u64 = json["episodes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["steps"].as_u64().unwrap() + 1)
            .sum();
        assert_eq!(gif_frames(&video) as u64, steps, "{mode}");
    }
}

/// Extra flags, environment, and a part of the message expected.
type Case<'a> = (Vec<&'a str>, Vec<(&'a str, &'a str)>, &'a str);

#[test]
fn a_video_that_cannot_be_made_fails_before_the_run() {
    let dir = Scratch::new("record", "bad");
    let model = write_model(&dir);
    let model = model.to_str().unwrap();
    let out_dir = dir.join("out");
    std::fs::create_dir_all(&out_dir).unwrap();
    let gif = out_dir.join("v.gif").display().to_string();
    let mp4 = out_dir.join("v.mp4").display().to_string();
    let cases: Vec<Case> = vec![
        (
            vec!["--record", "/proc/fs-record.gif"],
            vec![],
            "cannot write",
        ),
        (
            vec!["--record", &gif, "--record-width", "0"],
            vec![],
            "1 to 4096",
        ),
        (
            vec!["--record", &gif, "--record-height", "100000"],
            vec![],
            "1 to 4096",
        ),
        (
            vec!["--record", &gif, "--record-camera", "nope"],
            vec![],
            "no camera 'nope'",
        ),
        (
            vec!["--record", &mp4],
            vec![("BEX_FFMPEG", "/nonexistent/ffmpeg")],
            "needs ffmpeg",
        ),
        (
            vec!["--record", &gif],
            vec![("MUJOCO_GL", "glfw")],
            "headless only",
        ),
    ];
    for (extra, env, expected) in cases {
        let mut args = vec!["--model", model, "--max-steps", "3"];
        args.extend(extra.iter().copied());
        let out = sim(&args, &env);
        let err = stderr(&out);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
        assert!(
            err.contains(expected),
            "{args:?}: expected '{expected}' in {err}"
        );
        assert!(!err.contains("panicked"), "{err}");
        assert_eq!(
            std::fs::read_dir(&out_dir).unwrap().count(),
            0,
            "{args:?} left a file"
        );
    }
}
