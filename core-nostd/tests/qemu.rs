//! Host and Cortex-M4 (QEMU mps2-an386) compute the same actions, bit for bit, over the PIL
//! protocol, and the firmware takes weight pushes as `bex_core::pil::serve::run` on the host
//! does. Fails when `qemu-system-arm` or the thumbv7em target is missing, unless
//! `BEX_SKIP_QEMU=1` is set, which skips it with a message saying so.
//!
//! Builds `core-nostd/firmware` (binary `pil`, release, its own target folder) around a random
//! model, serves it under QEMU in a temporary folder holding the two FIFOs, and compares every
//! response with a [`HostController`] given the same seed and observations, or with the host's
//! own server fed the same requests. The tests take turns ([`FIRMWARE`]): they build the same
//! ELF path.
#![cfg(all(feature = "std", unix))]

mod common;

use bex_core::pil::serve::{self, Clock, Ended, LinkError, Server};
use bex_core::pil::{self, ACT_PATH, MAX_FRAME, OBS_PATH, Request, Response};
use bex_core::{HostController, Mode, Model, Rng};
use std::io::{Read, Write};
use std::process::{Command, Stdio};
use std::sync::{Mutex, mpsc};
use std::time::Duration;

/// Held by each test for its whole run: every test builds the `pil` binary into one path.
static FIRMWARE: Mutex<()> = Mutex::new(());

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
    let _turn = FIRMWARE.lock().unwrap_or_else(|e| e.into_inner());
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

/// Whether QEMU and the target are there; if not, skips (`BEX_SKIP_QEMU=1`, returns false) or
/// fails saying what is missing.
fn qemu_present(test: &str) -> bool {
    if !common::firmware::tool_present("qemu-system-arm") || !common::firmware::target_installed() {
        let missing = "needs qemu-system-arm and `rustup target add thumbv7em-none-eabihf` (scripts/setup.sh installs both)";
        if std::env::var(SKIP_SWITCH).is_ok_and(|v| v == "1") {
            eprintln!("SKIPPED {test} because {SKIP_SWITCH}=1: {missing}");
            return false;
        }
        panic!("{test} {missing}; set {SKIP_SWITCH}=1 to skip it on a machine without them");
    }
    true
}

/// Serves `fixture`'s model under QEMU and checks 24 ticks and two errors against the host.
fn run(fixture: &common::Fixture, name: &str) {
    if !qemu_present("qemu_and_host_actions_are_bit_identical") {
        return;
    }
    let bytes = fixture.bytes();
    let mut firmware = Firmware::start(&bytes, name);
    let seed = 5;
    firmware.send(&Request::Reset { seed });
    assert_eq!(
        firmware.receive(),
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
        firmware.send(&Request::tick(mode, &obs).unwrap());
        let expected = host.act(&obs, mode).unwrap();
        match firmware.receive() {
            Response::Action {
                action,
                instructions: n,
            } => {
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
    firmware.send(&Request::tick(Mode::Mean, &[0.0; 4]).unwrap());
    assert_eq!(
        firmware.receive(),
        Response::Error {
            code: host.act(&[0.0; 4], Mode::Mean).unwrap_err().code()
        }
    );
    let mut nan = [0.0f32; 11];
    nan[0] = f32::NAN;
    firmware.send(&Request::tick(Mode::Bounded, &nan).unwrap());
    assert_eq!(firmware.receive(), Response::Error { code: 4 });
    firmware.stop();
    assert!(instructions.iter().all(|&(_, n)| n > 0));
    eprintln!("instructions per tick on the Cortex-M4: {instructions:?}");
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The `pil` firmware built around one model, running under QEMU in its own folder.
struct Firmware {
    qemu: std::process::Child,
    obs: std::fs::File,
    responses: mpsc::Receiver<Response>,
    work: std::path::PathBuf,
}

impl Firmware {
    /// Builds `pil` around `model` and starts it in a fresh folder holding the two FIFOs.
    fn start(model: &[u8], name: &str) -> Self {
        let work = std::env::temp_dir().join(format!("bex-qemu-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&work).unwrap();
        let model_path = work.join("model.bexq");
        std::fs::write(&model_path, model).unwrap();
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
        let qemu = Command::new("qemu-system-arm")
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
        // Read-write opens of a FIFO do not block, so a QEMU that dies early cannot hang the
        // test; the reader thread plus a timeout catches a firmware that stops answering.
        let open = |name: &str| {
            std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .open(work.join(name))
                .unwrap()
        };
        let obs = open(OBS_PATH);
        let mut act_fifo = open(ACT_PATH);
        let (tx, responses) = mpsc::channel::<Response>();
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
        Self {
            qemu,
            obs,
            responses,
            work,
        }
    }

    fn send(&mut self, request: &Request) {
        send(&mut self.obs, request);
    }

    fn receive(&mut self) -> Response {
        match self.responses.recv_timeout(Duration::from_secs(60)) {
            Ok(r) => r,
            Err(_) => {
                let _ = self.qemu.kill();
                panic!("the firmware did not answer within 60 s");
            }
        }
    }

    /// Sends `Stop` and checks that QEMU exits with status 0.
    fn stop(mut self) {
        self.send(&Request::Stop);
        let status = self.qemu.wait().unwrap();
        assert!(status.success(), "QEMU exited with {status}");
        let _ = std::fs::remove_dir_all(&self.work);
    }
}

/// Nanoseconds since the server started, the host's clock.
struct Nanos(std::time::Instant);

impl Clock for Nanos {
    fn now(&mut self) -> u64 {
        self.0.elapsed().as_nanos() as u64
    }
}

/// `requests` through `serve::run` on a std thread with `HostController`'s capacities, as the
/// host trainer runs it: its responses, and how it ended.
fn host_server(initial: &[u8], requests: &[Request]) -> (Ended, Vec<Response>) {
    let mut input = Vec::new();
    let mut frame = [0u8; MAX_FRAME + 4];
    for r in requests {
        let n = pil::encode(r, &mut frame).unwrap();
        input.extend_from_slice(&frame[..n]);
    }
    let initial = initial.to_vec();
    std::thread::Builder::new()
        .stack_size(8 << 20)
        .spawn(move || {
            let mut link = serve::Script::new(input);
            let (mut a, mut b) = (vec![0u8; 1 << 20], vec![0u8; 1 << 20]);
            let mut server = Box::new(Server::new());
            let end = serve::run::<128, 256, 8, 128, 16>(
                &mut server,
                &initial,
                [&mut a, &mut b],
                &mut link,
                &mut Nanos(std::time::Instant::now()),
            );
            let mut responses = Vec::new();
            let mut at = 0;
            while at < link.output.len() {
                let prefix = link.output[at..at + 4].try_into().unwrap();
                let len = pil::body_len(prefix).unwrap();
                responses.push(pil::decode(&link.output[at + 4..at + 4 + len]).unwrap());
                at += 4 + len;
            }
            (end, responses)
        })
        .unwrap()
        .join()
        .unwrap()
}

/// The whole push of `file` as `version`: `Begin`, the chunks, `Commit`.
fn push(file: &[u8], version: u32) -> Vec<Request> {
    bex_core::pil::upload(file, version).collect()
}

/// A training session against the firmware: `Hello`, a push of a second model (same dims,
/// other weights) that goes live as version 1, a push with one flipped byte that is refused with
/// `UPLOAD_CRC`, and explorations before, between and after, each equal to the host server's
/// answer to the same requests (the action bits, `N'` and the version).
#[test]
fn qemu_takes_a_pushed_model_and_explores_as_the_host_server_does() {
    let _turn = FIRMWARE.lock().unwrap_or_else(|e| e.into_inner());
    if !qemu_present("qemu_takes_a_pushed_model_and_explores_as_the_host_server_does") {
        return;
    }
    let fixture = common::hopper_like(31);
    let (initial, pushed) = (fixture.bytes(), common::hopper_like(43).bytes());
    assert_ne!(initial, pushed);
    let mut rng = Rng::new(8);
    let mut explore = |budget| Request::explore(&fixture.observation(&mut rng), budget).unwrap();
    let mut requests = vec![
        Request::Hello,
        Request::SetRng {
            state: [0x0123_4567_89ab_cdef, 0xfeed_beef],
        },
        explore(None),
    ];
    for (k, r) in push(&pushed, 1).into_iter().enumerate() {
        requests.push(r);
        // The old model explores between the chunks.
        if k % 8 == 1 {
            requests.push(explore(None));
        }
    }
    requests.extend([explore(None), explore(Some(u64::MAX / 2)), Request::Hello]);
    let mut flipped = push(&pushed, 2);
    if let Some(Request::Chunk { bytes, .. }) = flipped.get_mut(2) {
        bytes[17] ^= 0x10;
    }
    requests.extend(flipped);
    requests.extend([explore(None), explore(None)]);

    let (end, want) = host_server(&initial, &requests);
    assert_eq!(end, Ended::Link(LinkError::Closed));
    let mut firmware = Firmware::start(&initial, "push");
    let mut versions = Vec::new();
    for (k, (request, want)) in requests.iter().zip(&want).enumerate() {
        firmware.send(request);
        let got = firmware.receive();
        match (&got, want) {
            (Response::Hello(got), Response::Hello(host)) => {
                // The firmware's controller is sized exactly for the model; its slots are
                // `BEX_SLOT_BYTES` (default 768 KiB).
                assert_eq!(got.capacities, [11, 32, 5, 16, 3], "request {k}");
                assert_eq!(got.slot_bytes, 768 * 1024, "request {k}");
                let dims = |h: &bex_core::pil::Hello| (h.obs_dim, h.action_dim, h.version);
                assert_eq!(dims(got), dims(host), "request {k}");
            }
            (
                Response::Explored {
                    action,
                    instructions,
                    scored,
                    version,
                },
                Response::Explored {
                    action: host_action,
                    scored: host_scored,
                    version: host_version,
                    ..
                },
            ) => {
                assert_eq!(
                    (bits(action), scored, version),
                    (bits(host_action), host_scored, host_version),
                    "request {k}"
                );
                assert!(*instructions > 0);
                versions.push(*version);
            }
            _ => assert_eq!(&got, want, "request {k}: {request:?}"),
        }
    }
    firmware.stop();
    // Both pushes were answered as intended: version 1 went live, the flipped one was refused.
    assert!(want.contains(&Response::Committed { version: 1 }));
    assert!(want.contains(&Response::Error {
        code: pil::UPLOAD_CRC
    }));
    assert_eq!(versions.first(), Some(&0));
    assert_eq!(versions.last(), Some(&1));
    assert!(versions.iter().filter(|&&v| v == 1).count() >= 4);
}
