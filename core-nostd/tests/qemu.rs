//! Host and Cortex-M4 (QEMU mps2-an386) compute the same actions, bit for bit, over the PIL
//! protocol. Fails when `qemu-system-arm` or the thumbv7em target is missing, unless
//! `BEX_SKIP_QEMU=1` is set, which skips it with a message saying so.
//!
//! Builds `core-nostd/firmware` (binary `pil`, release, its own target folder) around a random
//! model, serves it under QEMU in a temporary folder holding the two FIFOs, and compares every
//! response with a [`HostController`] given the same seed and observations.
#![cfg(all(feature = "std", unix))]

mod common;

use bex_core::pil::{self, ACT_PATH, MAX_FRAME, OBS_PATH, Request, Response};
use bex_core::{HostController, Mode, Model, Rng};
use std::io::{Read, Write};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

fn send(obs: &mut std::fs::File, request: &Request) {
    let mut frame = [0u8; MAX_FRAME + 4];
    let n = pil::encode(request, &mut frame).unwrap();
    obs.write_all(&frame[..n]).unwrap();
    obs.flush().unwrap();
}

/// Set to 1 to skip the test where QEMU or the target cannot be installed (never in CI).
const SKIP_SWITCH: &str = "BEX_SKIP_QEMU";

/// The Hopper-sized fixture, then widths that miss the kernels' fast shapes: the ensemble's
/// halfword layer of 20 columns (not a multiple of 16: no fused loop, the four-candidate loop's
/// single groups), its head of 36 columns (nine groups), the actor's 11-column first layer (tail
/// columns) and 3-row mean head (rows past a multiple of four); every fallback must give the
/// host's bits too. One test, so the two firmware builds (one ELF path) do not race.
#[test]
fn qemu_and_host_actions_are_bit_identical() {
    run(&common::hopper_like(31), "hopper");
    let selection = bex_core::SelectionParams {
        candidates: 8,
        ..bex_core::SelectionParams::default()
    };
    run(
        &common::Fixture::new(37, 11, 3, &[20, 36], 3, selection),
        "uneven",
    );
}

/// Serves `fixture`'s model under QEMU and checks 24 ticks and two errors against the host.
fn run(fixture: &common::Fixture, name: &str) {
    if !common::firmware::tool_present("qemu-system-arm") || !common::firmware::target_installed() {
        let missing = "needs qemu-system-arm and `rustup target add thumbv7em-none-eabihf` (scripts/setup.sh installs both)";
        if std::env::var(SKIP_SWITCH).is_ok_and(|v| v == "1") {
            eprintln!(
                "SKIPPED qemu_and_host_actions_are_bit_identical because {SKIP_SWITCH}=1: {missing}"
            );
            return;
        }
        panic!(
            "qemu_and_host_actions_are_bit_identical {missing}; set {SKIP_SWITCH}=1 to skip it on a machine without them"
        );
    }
    let bytes = fixture.bytes();
    let work = std::env::temp_dir().join(format!("bex-qemu-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&work).unwrap();
    let model_path = work.join("model.bexq");
    std::fs::write(&model_path, &bytes).unwrap();
    let elf = common::firmware::build("pil", &model_path);
    for fifo in [OBS_PATH, ACT_PATH] {
        let _ = std::fs::remove_file(work.join(fifo));
        assert!(
            Command::new("mkfifo")
                .arg(work.join(fifo))
                .status()
                .unwrap()
                .success(),
            "mkfifo failed"
        );
    }
    let mut qemu = Command::new("qemu-system-arm")
        .args([
            "-machine",
            "mps2-an386",
            "-cpu",
            "cortex-m4",
            "-icount",
            "shift=0",
            "-nographic",
        ])
        .args(["-semihosting-config", "enable=on,target=native", "-kernel"])
        .arg(&elf)
        .current_dir(&work)
        .stdout(Stdio::piped())
        .spawn()
        .expect("qemu-system-arm starts");
    // Read-write opens of a FIFO do not block, so a QEMU that dies early cannot hang the test;
    // the reader thread plus a timeout catches a firmware that stops answering.
    let open = |name: &str| {
        std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(work.join(name))
            .unwrap()
    };
    let mut obs_fifo = open(OBS_PATH);
    let mut act_fifo = open(ACT_PATH);
    let (tx, rx) = mpsc::channel::<Response>();
    std::thread::spawn(move || {
        let mut body = vec![0u8; MAX_FRAME];
        loop {
            let mut prefix = [0u8; 4];
            if act_fifo.read_exact(&mut prefix).is_err() {
                return;
            }
            let len = pil::body_len(prefix).unwrap();
            act_fifo.read_exact(&mut body[..len]).unwrap();
            if tx.send(pil::decode(&body[..len]).unwrap()).is_err() {
                return;
            }
        }
    });
    let receive = |qemu: &mut std::process::Child| match rx.recv_timeout(Duration::from_secs(60)) {
        Ok(r) => r,
        Err(_) => {
            let _ = qemu.kill();
            panic!("the firmware did not answer within 60 s");
        }
    };

    let seed = 5;
    send(&mut obs_fifo, &Request::Reset { seed });
    assert_eq!(
        receive(&mut qemu),
        Response::Ready {
            obs_dim: 11,
            action_dim: 3
        }
    );
    let mut host = Box::new(HostController::new(Model::from_bytes(&bytes).unwrap(), seed).unwrap());
    let mut rng = Rng::new(32);
    let mut instructions = Vec::new();
    for tick in 0..24 {
        let mode = if tick % 3 == 0 {
            Mode::Mean
        } else {
            Mode::Bounded
        };
        let obs = fixture.observation(&mut rng);
        send(&mut obs_fifo, &Request::tick(mode, &obs).unwrap());
        let expected = host.act(&obs, mode).unwrap();
        match receive(&mut qemu) {
            Response::Action {
                action,
                instructions: n,
            } => {
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(
                    bits(&action),
                    bits(expected),
                    "tick {tick} ({mode:?}): {action:?} vs host {expected:?}"
                );
                instructions.push((mode, n));
            }
            other => panic!("tick {tick}: {other:?}"),
        }
    }
    // Errors travel as codes, the same ones the host returns.
    send(
        &mut obs_fifo,
        &Request::tick(Mode::Mean, &[0.0; 4]).unwrap(),
    );
    assert_eq!(
        receive(&mut qemu),
        Response::Error {
            code: host.act(&[0.0; 4], Mode::Mean).unwrap_err().code()
        }
    );
    let mut nan = [0.0f32; 11];
    nan[0] = f32::NAN;
    send(&mut obs_fifo, &Request::tick(Mode::Bounded, &nan).unwrap());
    assert_eq!(receive(&mut qemu), Response::Error { code: 4 });
    send(&mut obs_fifo, &Request::Stop);
    let status = qemu.wait().unwrap();
    assert!(status.success(), "QEMU exited with {status}");
    assert!(instructions.iter().all(|&(_, n)| n > 0));
    eprintln!("instructions per tick on the Cortex-M4: {instructions:?}");
    let _ = std::fs::remove_dir_all(&work);
}
