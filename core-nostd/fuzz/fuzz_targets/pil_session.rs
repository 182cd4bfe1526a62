//! The firmware's PIL server with live pushes (`bex_core::pil::serve::run`, what the QEMU and
//! board firmwares run): any sequence of requests, valid or not, is answered one response each
//! (until a frame breaks the stream), never a panic, and the live model changes only through a
//! `Commit` that is answered `Committed`: every `Explore` and `Hello` names the version of the last
//! committed push (0 before any), whatever came between.
//!
//! The input is a script of operations over two small valid models (so pushes can get through the
//! CRC and format checks) and arbitrary bytes: Hello, Begin (of model 0, 1 or a made-up length and
//! CRC), Chunk (the right piece, or a wrong offset, or flipped bytes), Commit, SetRng, Explore,
//! Tick, Reset, Stop, and raw bytes.
//!
//! Run from `core-nostd/`: `cargo +nightly fuzz run pil_session -- -max_total_time=60`
//! (`scripts/fuzz.sh` runs every target).
#![no_main]

use bex_core::export::{FloatActor, FloatEnsemble, ModelSpec, build};
use bex_core::pil::serve::{self, Clock};
use bex_core::pil::{MAX_FRAME, Request, Response, body_len, decode, encode};
use bex_core::{Mode, Rng, SelectionParams};
use libfuzzer_sys::fuzz_target;
use std::sync::OnceLock;

const D: usize = 3;
const A: usize = 2;

/// Two valid models of one architecture (different weights), built once.
fn models() -> &'static [Vec<u8>; 2] {
    static MODELS: OnceLock<[Vec<u8>; 2]> = OnceLock::new();
    MODELS.get_or_init(|| {
        [1, 2].map(|seed| {
            let mut rng = Rng::new(seed);
            let actor = FloatActor::random(D, &[8], A, &mut rng);
            let ensemble = FloatEnsemble::random(2, D, &[8], A, &mut rng);
            let selection = SelectionParams {
                candidates: 4,
                ..Default::default()
            };
            let calibration = [0.25; D * 4];
            let spec = ModelSpec::unit("Fuzz-v0", &actor, Some(&ensemble), selection, &calibration);
            build(&spec).expect("a fuzz model builds").bytes
        })
    })
}

struct Ticks(u64);
impl Clock for Ticks {
    fn now(&mut self) -> u64 {
        self.0 += 3;
        self.0
    }
}

/// The script's next byte (0 once it is used up).
fn next(data: &mut &[u8]) -> u8 {
    match data.split_first() {
        Some((&b, rest)) => {
            *data = rest;
            b
        }
        None => 0,
    }
}

fuzz_target!(|data: &[u8]| {
    let models = models();
    let mut script = data;
    let mut frames: Vec<u8> = Vec::new();
    let mut frame = [0u8; 4 + MAX_FRAME];
    let mut push = |frames: &mut Vec<u8>, request: &Request| {
        if let Ok(n) = encode(request, &mut frame) {
            frames.extend_from_slice(&frame[..n]);
        }
    };
    // What an upload holds: which model, how far.
    let (mut model, mut offset) = (0usize, 0usize);
    for _ in 0..64 {
        if script.is_empty() {
            break;
        }
        match next(&mut script) % 10 {
            0 => push(&mut frames, &Request::Hello),
            1 => {
                let which = next(&mut script);
                model = usize::from(which & 1);
                offset = 0;
                let file = &models[model];
                let (len, crc) = if which & 2 == 0 {
                    (file.len() as u32, bex_core::crc::crc32(file))
                } else {
                    (
                        u32::from(next(&mut script)) << 8,
                        u32::from(next(&mut script)),
                    )
                };
                let version = u32::from(next(&mut script) % 4);
                push(&mut frames, &Request::Begin { version, len, crc });
            }
            2 => {
                // The next chunks of the upload, as they are or damaged.
                let file = &models[model];
                for _ in 0..1 + next(&mut script) % 64 {
                    let mut chunk = Request::chunk(file, offset);
                    if let Request::Chunk { offset: at, bytes } = &mut chunk {
                        match next(&mut script) % 8 {
                            0 => *at = at.wrapping_add(1),
                            1 => {
                                if let Some(b) = bytes.first_mut() {
                                    *b ^= 1;
                                }
                            }
                            _ => {}
                        }
                        offset += bytes.len();
                    }
                    push(&mut frames, &chunk);
                    if offset >= file.len() {
                        break;
                    }
                }
            }
            3 => {
                let version = u32::from(next(&mut script) % 4);
                push(&mut frames, &Request::Commit { version });
            }
            4 => {
                let state = [
                    u64::from(next(&mut script)),
                    u64::from(next(&mut script) % 2),
                ];
                push(&mut frames, &Request::SetRng { state });
            }
            5 | 6 => {
                let obs: Vec<f32> = (0..D + usize::from(next(&mut script) % 8 == 0))
                    .map(|_| match next(&mut script) {
                        255 => f32::NAN,
                        b => f32::from(b) / 64.0 - 2.0,
                    })
                    .collect();
                let budget = match next(&mut script) % 3 {
                    0 => None,
                    _ => Some(u64::from(next(&mut script))),
                };
                let request = if next(&mut script) % 2 == 0 {
                    Request::explore(&obs, budget)
                } else {
                    Request::tick(Mode::Bounded, &obs)
                };
                if let Ok(request) = request {
                    push(&mut frames, &request);
                }
            }
            7 => push(
                &mut frames,
                &Request::Reset {
                    seed: u64::from(next(&mut script)),
                },
            ),
            8 => {
                let n = usize::from(next(&mut script) % 16);
                let raw: Vec<u8> = (0..n).map(|_| next(&mut script)).collect();
                frames.extend_from_slice(&raw);
            }
            _ => push(&mut frames, &Request::Stop),
        }
    }
    let mut link = serve::Script::new(frames);
    let (mut a, mut b) = (vec![0u8; 8192], vec![0u8; 8192]);
    let mut server = serve::Server::new();
    let ended = serve::run::<4, 8, 2, 4, 2>(
        &mut server,
        &models[0],
        [&mut a, &mut b],
        &mut link,
        &mut Ticks(0),
    );
    // Every answer is a whole frame of a response; the live version moves only at Committed.
    let mut live = 0u32;
    let mut at = 0;
    let out = &link.output;
    while at < out.len() {
        let prefix: [u8; 4] = out[at..at + 4].try_into().expect("a whole prefix");
        let len = body_len(prefix).expect("a valid length prefix");
        let response: Response = decode(&out[at + 4..at + 4 + len]).expect("a response");
        match response {
            Response::Committed { version } => live = version,
            Response::Explored { version, .. } => assert_eq!(version, live),
            Response::Hello(hello) => assert_eq!(hello.version, live),
            _ => {}
        }
        at += 4 + len;
    }
    assert!(
        !matches!(ended, serve::Ended::Initial(_) | serve::Ended::Rebuild(_)),
        "{ended:?}"
    );
});
