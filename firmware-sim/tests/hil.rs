//! `firmware-sim --hil` over real serial ports: pseudo-terminals, as a board's USB serial port
//! is a terminal device too. One test runs the whole path a board user takes, against the PIL
//! firmware's UART build under QEMU (`-serial pty`); the others put a scripted fake board on a
//! pty to check every failure a real one can show: silence, garbage, a late answer, a port that
//! is busy or not there.

mod common;

use bex_core::Mode;
use bex_core::pil::{self as wire, Request, Response};
use common::Scratch;
use firmware_sim::synthetic::{Shape, model};
use nix::pty::openpty;
use nix::sys::termios;
use std::fs::File;
use std::io::{Read, Write};
use std::os::fd::{AsFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

const TASK: &str = "InvertedPendulum-v4";

fn write_model(dir: &Path) -> PathBuf {
    let info = bex_tasks::make(TASK).unwrap().info().clone();
    let mut shape = Shape::for_task(&info);
    shape.actor_hidden = vec![16, 16];
    shape.ensemble = Some((3, vec![16]));
    shape.selection.candidates = 8;
    let path = dir.join("model.bex");
    std::fs::write(&path, model(&shape, 7).unwrap()).unwrap();
    path
}

fn sim(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_firmware-sim"))
        .args(args)
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn report(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

#[test]
fn hil_against_qemu_on_a_pty_returns_equal_native_and_counts_cycles() {
    let dir = Scratch::new("hil", "qemu");
    let model = write_model(&dir.0);
    let image = firmware_sim::pil::build_image(&model, "pil-uart").expect("firmware builds");
    let qemu = firmware_sim::pil::check_qemu().expect("scripts/setup.sh installs qemu-system-arm");
    let mut qemu = firmware_sim::pil::UartQemu::start(&qemu, &image).expect("QEMU starts on a pty");
    let pts = qemu.pty.clone();

    let json = dir.0.join("report.json");
    let out = sim(&[
        "--model",
        model.to_str().unwrap(),
        "--episodes",
        "2",
        "--max-steps",
        "30",
        "--mode",
        "bounded",
        "--hil",
        &pts,
        "--baud",
        "921600",
        // QEMU notices a new reader of its pty within a second; CI machines are slow.
        "--hil-timeout-ms",
        "20000",
        "--report",
        json.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("board return"), "{text}");
    assert!(text.contains("round trip, us (921600 Bd)"), "{text}");
    let json = report(&json);
    let hil = &json["hil"];
    assert_eq!(hil["device"], pts.as_str());
    assert_eq!(hil["action_mismatches"], 0, "{hil}");
    assert_eq!(hil["returns_equal"], true, "{hil}");
    let returns: Vec<f64> = json["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["return"].as_f64().unwrap())
        .collect();
    let board: Vec<f64> = hil["returns"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r.as_f64().unwrap())
        .collect();
    assert_eq!(board, returns);
    // A bounded tick runs the actor and N x M ensemble passes: thousands of instructions at least.
    let cycles = hil["cycles"]["p50"].as_f64().unwrap();
    assert!(cycles > 1000.0, "{hil}");
    let board_us = hil["board_us"]["p50"].as_f64().unwrap();
    assert!((board_us * 168.0 - cycles).abs() < 1e-6, "{hil}");
    assert!(hil["round_trip_us"]["p50"].as_f64().unwrap() > 0.0, "{hil}");
    assert_eq!(hil["cycles"]["count"], hil["round_trip_us"]["count"]);
    // firmware-sim ended the session with Stop: the firmware exits QEMU with status 0.
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(status) = qemu.try_wait().unwrap() {
            break status;
        }
        assert!(Instant::now() < deadline, "QEMU did not exit after Stop");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "QEMU exited with {status}");
}

/// What the scripted board does.
#[derive(Clone, Copy)]
enum Script {
    /// Reads every request, answers none.
    Silent,
    /// Answers Reset, then answers tick 0 with bytes that are not a frame.
    Garbage,
    /// Answers Reset and ticks 0..3 at once, then tick 3 after `delay`.
    LateAtTick3 { delay: Duration },
}

/// A fake board on the master side of a pseudo-terminal; the slave's path is what firmware-sim
/// opens. It serves until told to stop or the test's time is up.
struct FakeBoard {
    path: String,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    /// Held open so the master never sees a hang-up between firmware-sim runs.
    _slave: OwnedFd,
}

impl FakeBoard {
    fn start(script: Script) -> Self {
        let pty = openpty(None, None).unwrap();
        let path = nix::unistd::ttyname(pty.slave.as_fd())
            .unwrap()
            .display()
            .to_string();
        let mut raw = termios::tcgetattr(pty.slave.as_fd()).unwrap();
        termios::cfmakeraw(&mut raw);
        termios::tcsetattr(pty.slave.as_fd(), termios::SetArg::TCSANOW, &raw).unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let master = File::from(pty.master);
        let thread = std::thread::spawn(move || serve(master, script, &flag));
        Self {
            path,
            stop,
            thread: Some(thread),
            _slave: pty.slave,
        }
    }
}

impl Drop for FakeBoard {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// Reads exactly `buf` from the master, polling the stop flag; false when stopped.
fn read_exact(master: &mut File, buf: &mut [u8], stop: &AtomicBool) -> bool {
    let mut filled = 0;
    while filled < buf.len() {
        if stop.load(Ordering::SeqCst) {
            return false;
        }
        let mut fds = [nix::poll::PollFd::new(
            master.as_fd(),
            nix::poll::PollFlags::POLLIN,
        )];
        if nix::poll::poll(&mut fds, nix::poll::PollTimeout::from(20u16)).unwrap_or(0) == 0 {
            continue;
        }
        match master.read(&mut buf[filled..]) {
            Ok(n) if n > 0 => filled += n,
            // EIO while no slave is open: wait for firmware-sim.
            _ => std::thread::sleep(Duration::from_millis(5)),
        }
    }
    true
}

fn send(master: &mut File, response: &Response) {
    let mut frame = [0u8; 4 + wire::MAX_FRAME];
    let n = wire::encode(response, &mut frame).unwrap();
    master.write_all(&frame[..n]).unwrap();
}

fn serve(mut master: File, script: Script, stop: &AtomicBool) {
    let mut ticks = 0usize;
    loop {
        let mut prefix = [0u8; 4];
        if !read_exact(&mut master, &mut prefix, stop) {
            return;
        }
        let mut body = vec![0u8; wire::body_len(prefix).unwrap()];
        if !read_exact(&mut master, &mut body, stop) {
            return;
        }
        let response = match wire::decode::<Request>(&body).unwrap() {
            Request::Stop => continue,
            Request::Reset { .. } => Response::Ready {
                obs_dim: 4,
                action_dim: 1,
            },
            Request::Tick { mode, obs } => {
                assert_eq!((mode, obs.len()), (Mode::Mean, 4));
                ticks += 1;
                Response::Action {
                    action: heapless::Vec::from_slice(&[0.0]).unwrap(),
                    instructions: 1234,
                }
            }
            // A training session's requests; firmware-sim's closed loop never sends them.
            other => panic!("unexpected request {other:?}"),
        };
        match script {
            Script::Silent => {}
            Script::Garbage if ticks > 0 => master.write_all(b"\xff\xfe garbage").unwrap(),
            Script::LateAtTick3 { delay } if ticks == 4 => {
                std::thread::sleep(delay);
                send(&mut master, &response);
            }
            _ => send(&mut master, &response),
        }
    }
}

fn run_against(board: &FakeBoard, timeout_ms: &str) -> Output {
    let dir = Scratch::new("hil", &format!("fake-{}", board.path.replace('/', "-")));
    let model = write_model(&dir.0);
    sim(&[
        "--model",
        model.to_str().unwrap(),
        "--max-steps",
        "20",
        "--hil",
        &board.path,
        "--hil-timeout-ms",
        timeout_ms,
    ])
}

#[test]
fn a_board_that_never_answers_is_a_timeout_at_the_handshake() {
    let board = FakeBoard::start(Script::Silent);
    let started = Instant::now();
    let out = run_against(&board, "300");
    assert_eq!(out.status.code(), Some(9), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("the board did not answer Reset before episode 0 within 300 ms"),
        "{}",
        stderr(&out)
    );
    assert!(started.elapsed() < Duration::from_secs(30));
}

#[test]
fn garbage_from_the_board_is_a_framing_error_naming_the_tick() {
    let board = FakeBoard::start(Script::Garbage);
    let out = run_against(&board, "2000");
    assert_eq!(out.status.code(), Some(10), "{}", stderr(&out));
    assert!(
        stderr(&out).contains(
            "framing error in the answer to tick 0 of episode 0: PIL frame length prefix out of range"
        ),
        "{}",
        stderr(&out)
    );
}

#[test]
fn a_late_answer_is_a_timeout_naming_the_tick() {
    let board = FakeBoard::start(Script::LateAtTick3 {
        delay: Duration::from_millis(1500),
    });
    let out = run_against(&board, "400");
    assert_eq!(out.status.code(), Some(9), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("the board did not answer tick 3 of episode 0 within 400 ms"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn a_busy_port_is_one_clear_message() {
    let board = FakeBoard::start(Script::Silent);
    // Another program (here: this test, as firmware-sim would) holds the port.
    let _held = firmware_sim::hil::open_port(Path::new(&board.path), 115_200).unwrap();
    let out = run_against(&board, "300");
    assert_eq!(out.status.code(), Some(8), "{}", stderr(&out));
    let message = stderr(&out);
    assert!(message.contains("is busy"), "{message}");
    assert_eq!(message.lines().count(), 1, "{message}");
}

#[test]
fn a_missing_port_or_a_file_that_is_not_one_is_one_clear_message() {
    let dir = Scratch::new("hil", "missing");
    let model = write_model(&dir.0);
    for (device, expected) in [
        (
            "/dev/ttyACM-bex-absent",
            "no serial device at /dev/ttyACM-bex-absent: is the board plugged in?",
        ),
        ("/dev/null", "/dev/null is not a serial port"),
    ] {
        let out = sim(&["--model", model.to_str().unwrap(), "--hil", device]);
        assert_eq!(out.status.code(), Some(8), "{}", stderr(&out));
        assert!(stderr(&out).contains(expected), "{}", stderr(&out));
        assert_eq!(stderr(&out).lines().count(), 1, "{}", stderr(&out));
    }
}

#[test]
fn a_baud_rate_a_port_cannot_take_is_a_usage_error() {
    let out = sim(&[
        "--model",
        "m.bex",
        "--hil",
        "/dev/ttyACM0",
        "--baud",
        "12345",
    ]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("12345 baud cannot be set on a serial port"),
        "{}",
        stderr(&out)
    );
}
