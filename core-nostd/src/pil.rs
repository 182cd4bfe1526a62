//! The processor-in-the-loop (PIL) protocol between a host simulator and the firmware.
//!
//! Owns the wire format and, in [`serve`], the firmware's loop over it (one request, one tick,
//! one answer, weight pushes swapped in between two requests): [`serve::run`], the one entry
//! point the firmwares (`core-nostd/firmware`, binaries `pil` and `pil-uart`, and the board's in
//! `core-nostd/board-stm32f4`) run over their own transport, and which a host runs on a thread as
//! the reference of the same exchange. firmware-sim's host side drives it. It must never depend
//! on how bytes are transported.
//!
//! **Transport.** Build the server around a weights file, then run it under QEMU with
//! semihosting, in a working directory holding the two FIFOs:
//!
//! ```text
//! cd core-nostd/firmware && BEX_MODEL=/abs/model.bexq cargo build --release --bin pil
//! mkfifo bex-obs.fifo bex-act.fifo          # in QEMU's working directory
//! qemu-system-arm -machine mps2-an386 -cpu cortex-m4 -icount shift=0 -nographic \
//!     -semihosting-config enable=on,target=native \
//!     -kernel core-nostd/firmware/target/thumbv7em-none-eabihf/release/pil
//! ```
//!
//! The firmware opens [`OBS_PATH`] (`bex-obs.fifo`) for reading requests, then [`ACT_PATH`]
//! (`bex-act.fifo`) for writing responses, both relative to QEMU's working directory. A FIFO open
//! blocks until both ends are open, so the host opens them in the same order (obs for writing,
//! then act for reading), or, as `core-nostd/tests/qemu.rs` does, opens both read-write (which
//! never blocks on Linux) and reads responses with a timeout, so a QEMU that dies cannot hang it.
//! QEMU's own stdout carries only diagnostics (`bex-pil error: ...`); its exit status is 0 after
//! `Stop` and non-zero otherwise.
//!
//! Over a serial line (binary `pil-uart` under QEMU with `-serial pty`, or a board's UART, e.g.
//! `core-nostd/board-stm32f4` on the ST-LINK's virtual COM port) the same frames travel in the
//! same order on the one byte stream; `firmware-sim --hil <device>` is the host side.
//!
//! **Frames.** Each message is a 4-byte little-endian length `L` (`1 <= L <= MAX_FRAME`)
//! followed by `L` bytes of postcard encoding of a [`Request`] (host -> firmware) or a
//! [`Response`] (firmware -> host). Use [`encode`] and [`decode`] on both sides.
//!
//! **Exchange.** Strictly one response per request, in order:
//! - `Request::Tick { mode, obs }` -> `Response::Action { action, instructions }` (action in env
//!   units, `instructions` executed by `Controller::act`, counted by SysTick, which under
//!   `-icount shift=0` counts one per instruction) or `Response::Error { code }` with
//!   [`crate::Error::code`] (3 wrong observation length, 4 non-finite observation, 5 no
//!   ensemble, 6 selection failed).
//! - `Request::Reset { seed }` -> `Response::Ready { obs_dim, action_dim }`; reseeds the
//!   controller's PRNG (the firmware starts with seed 0, as if `Reset { seed: 0 }` had been sent).
//! - `Request::Stop` -> no response; the firmware exits QEMU with status 0.
//!
//! **Training sessions** (`bex train --explorer pil|hil`): the host learns while the firmware
//! explores, and pushes fresh weights without stopping it.
//! - `Request::Hello` -> `Response::Hello(Hello)`: the controller's capacities, the RAM slot's
//!   size and the live model's dims and version; the host refuses a model that cannot fit before
//!   training starts. Changes nothing.
//! - A push: `Begin { version, len, crc }` -> `Received { bytes: 0 }` (or [`UPLOAD_TOO_LARGE`]
//!   when `len` exceeds the slot), then `Chunk { offset, bytes }`s in order (each at most
//!   [`MAX_CHUNK`] bytes, `offset` the bytes received so far), each answered
//!   `Received { bytes }` (or [`UPLOAD_OUT_OF_ORDER`], which discards the upload); then
//!   `Commit { version }` -> `Committed { version }`. The firmware receives into the spare of its
//!   two RAM slots while the live model keeps ticking (the live bytes are never written), checks
//!   the whole file at `Commit`, in this order: all `len` bytes arrived and the version is the
//!   `Begin`'s ([`UPLOAD_INCOMPLETE`]), the CRC ([`UPLOAD_CRC`]), a valid weights file
//!   ([`crate::Error::code`] 1), the live model's `D` and `A` ([`UPLOAD_DIMS`]), the controller's
//!   capacities (code 2); only then does it answer `Committed` and swap, between two requests,
//!   never inside a tick. Either way the upload is over. A refused or interrupted upload leaves
//!   the live model and its version as they were; a new `Begin` discards any upload in progress.
//! - `Request::SetRng { state }` -> `Ready`: the sampler's state, so a resumed run continues the
//!   same draws ([`BAD_RNG_STATE`] for the all-zero state). A swap keeps the sampler's state.
//! - `Request::Explore { obs, budget }` -> `Response::Explored { action, instructions, scored,
//!   version }`: the bounded rule (`budget: None`: exactly a bounded `Tick`, `scored = N`; a
//!   budget in the clock's units: [`crate::Controller::act_within`], `scored = N'`), the tick's
//!   cost as `Tick` reports it, and the version of the model that chose the action, so no
//!   transition is stored without it. Errors are `Tick`'s. The budget trusts the controller's
//!   own measurements: the first budgeted tick after a session start or a swap (a fresh
//!   controller) scores its first group of four unchecked, so it may overrun by one group.
//!
//! **The slot.** A push may carry at most `Hello::slot_bytes` bytes, the shorter of the
//! firmware's two RAM slots (`BEX_SLOT_BYTES` at build time: 768 KiB each under QEMU, 40 KiB on
//! the NUCLEO-F446RE, whose 128 KiB of RAM also hold the controller and the stack; its README
//! lists which models fit). The pushed model must fit the firmware's compiled capacities, which
//! are those of its embedded model: build the firmware around a model of the architecture the
//! trainer pushes.
//!
//! **Sessions.** Every session (each [`serve::run`]) starts on the embedded model at version 0,
//! the sampler seeded 0, no upload. QEMU's firmware exits at its end; the board never exits:
//! after `Stop` (or a broken stream, drained first) it starts a new session on its flash model,
//! so a host pushes its weights at each session's start.
//!
//! A malformed frame gets `Response::Error { code: FRAME_ERROR }` and ends the session
//! ([`serve::Ended::Broken`]), since the stream can no longer be trusted: QEMU's firmware exits
//! with a non-zero status, the board drains its input and starts a new session.

use crate::controller::Mode;
use serde::{Deserialize, Serialize};

pub mod serve;

/// Request FIFO, read by the firmware (relative to QEMU's working directory).
pub const OBS_PATH: &str = "bex-obs.fifo";
/// Response FIFO, written by the firmware.
pub const ACT_PATH: &str = "bex-act.fifo";
/// Largest frame body in bytes.
pub const MAX_FRAME: usize = 1024;
/// Most observation or action values a frame carries.
pub const MAX_VALUES: usize = 128;
/// Most model bytes one [`Request::Chunk`] carries (its frame stays within [`MAX_FRAME`]).
pub const MAX_CHUNK: usize = 1000;
/// `Response::Error` code for a frame that does not decode.
pub const FRAME_ERROR: u8 = 100;
/// `Response::Error` code: the announced model is larger than the firmware's slot.
pub const UPLOAD_TOO_LARGE: u8 = 20;
/// `Response::Error` code: a chunk without a `Begin`, or not at the next offset, or past the end.
pub const UPLOAD_OUT_OF_ORDER: u8 = 21;
/// `Response::Error` code: `Commit` before every byte arrived, or with another version.
pub const UPLOAD_INCOMPLETE: u8 = 22;
/// `Response::Error` code: the received bytes fail the announced CRC.
pub const UPLOAD_CRC: u8 = 23;
/// `Response::Error` code: the model's `D` or `A` differ from the session's.
pub const UPLOAD_DIMS: u8 = 24;
/// `Response::Error` code: `SetRng` with the all-zero state.
pub const BAD_RNG_STATE: u8 = 25;

/// Host -> firmware.
// One message exists at a time and there is no heap to box into: the size difference is free.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Request {
    /// Run one control tick on this raw observation.
    Tick {
        /// Mean or bounded.
        mode: Mode,
        /// Raw observation, `D` values.
        obs: heapless::Vec<f32, MAX_VALUES>,
    },
    /// Exit QEMU.
    Stop,
    /// Reseed the controller's PRNG.
    Reset {
        /// The new seed.
        seed: u64,
    },
    /// Start of a training session: answered with [`Response::Hello`] (the firmware's
    /// capacities, its model slot and the live model). Changes nothing.
    Hello,
    /// Start receiving a model of `len` bytes (its CRC-32 over all `len` bytes is `crc`) into
    /// the spare slot, to become model `version`. Discards any upload in progress; the live model
    /// keeps ticking. Answered with [`Response::Received`] `{ bytes: 0 }`, or `Error` with
    /// [`UPLOAD_TOO_LARGE`] when `len` exceeds the slot.
    Begin {
        /// Version the model will carry once committed (chosen by the host, never 0).
        version: u32,
        /// File length in bytes.
        len: u32,
        /// [`crate::crc::crc32`] of the whole file.
        crc: u32,
    },
    /// The next piece of the upload, starting at byte `offset` (which must equal the bytes
    /// received so far). Answered with [`Response::Received`], or `Error` with
    /// [`UPLOAD_OUT_OF_ORDER`] (no upload begun, a gap, an overlap or past `len`; the upload is
    /// then discarded).
    Chunk {
        /// Where these bytes go in the file.
        offset: u32,
        /// At most [`MAX_CHUNK`] bytes.
        bytes: heapless::Vec<u8, MAX_CHUNK>,
    },
    /// Verify the upload (all `len` bytes, the CRC, a valid weights file, the session's `D`
    /// and `A`, the firmware's capacities) and, if it passes, make it the live model at this
    /// tick boundary. The sampler's state carries over. Answered with [`Response::Committed`];
    /// otherwise `Error` with [`UPLOAD_INCOMPLETE`], [`UPLOAD_CRC`], [`UPLOAD_DIMS`],
    /// [`crate::Error::code`] 1 (not a weights file) or 2 (exceeds a capacity), and the old model
    /// keeps running. Either way the upload is over.
    Commit {
        /// Must equal the `Begin`'s version.
        version: u32,
    },
    /// Set the sampler's state (a training session's start and resume; [`crate::Rng::state`]).
    /// Answered with [`Response::Ready`]; an all-zero state is `Error` with [`BAD_RNG_STATE`].
    SetRng {
        /// The xoshiro state.
        state: [u64; 2],
    },
    /// One exploration tick of a training session: the bounded rule on this raw observation,
    /// scoring as many candidates as fit `budget` clock counts (`None`: all `N`; see
    /// [`crate::Controller::act_within`]). Answered with [`Response::Explored`].
    Explore {
        /// Raw observation, `D` values.
        obs: heapless::Vec<f32, MAX_VALUES>,
        /// Tick budget in the clock's units (instructions under QEMU, cycles on a board).
        budget: Option<u64>,
    },
}

impl Request {
    /// A tick request for `obs` (at most [`MAX_VALUES`] values, else [`PilError::TooLong`]).
    pub fn tick(mode: Mode, obs: &[f32]) -> Result<Self, PilError> {
        let obs = heapless::Vec::from_slice(obs).map_err(|()| PilError::TooLong)?;
        Ok(Self::Tick { mode, obs })
    }

    /// An exploration tick for `obs` (at most [`MAX_VALUES`] values, else [`PilError::TooLong`]).
    pub fn explore(obs: &[f32], budget: Option<u64>) -> Result<Self, PilError> {
        let obs = heapless::Vec::from_slice(obs).map_err(|()| PilError::TooLong)?;
        Ok(Self::Explore { obs, budget })
    }

    /// The upload chunk of `file` at `offset` (at most [`MAX_CHUNK`] bytes of it).
    pub fn chunk(file: &[u8], offset: usize) -> Self {
        let end = file.len().min(offset.saturating_add(MAX_CHUNK));
        let piece = file.get(offset..end).unwrap_or(&[]);
        Self::Chunk {
            offset: offset as u32,
            // Never longer than MAX_CHUNK, so this cannot fail.
            bytes: heapless::Vec::from_slice(piece).unwrap_or_default(),
        }
    }
}

/// The requests of one whole push of `file` as model `version`, in order: `Begin` (its length and
/// CRC), every [`Request::chunk`], `Commit`. What a host sends for a push, one frame each.
pub fn upload(file: &[u8], version: u32) -> impl Iterator<Item = Request> + '_ {
    let begin = Request::Begin {
        version,
        len: file.len() as u32,
        crc: crate::crc::crc32(file),
    };
    let chunks = (0..file.len())
        .step_by(MAX_CHUNK)
        .map(|offset| Request::chunk(file, offset));
    core::iter::once(begin)
        .chain(chunks)
        .chain(core::iter::once(Request::Commit { version }))
}

/// Firmware -> host.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Response {
    /// The action for the last tick.
    Action {
        /// Action in env units, `A` values.
        action: heapless::Vec<f32, MAX_VALUES>,
        /// What the firmware's clock counted over `act`: instructions under QEMU (SysTick with
        /// `-icount shift=0`), core clock cycles on a board (the DWT cycle counter).
        instructions: u64,
    },
    /// The tick failed; see [`crate::Error::code`] and [`FRAME_ERROR`].
    Error {
        /// Error code.
        code: u8,
    },
    /// Answer to `Reset` and `SetRng`.
    Ready {
        /// The model's observation dimension.
        obs_dim: u16,
        /// The model's action dimension.
        action_dim: u16,
    },
    /// Answer to `Hello`.
    Hello(Hello),
    /// Answer to `Begin` and `Chunk`: the upload holds its first `bytes` bytes.
    Received {
        /// Bytes received so far.
        bytes: u32,
    },
    /// Answer to `Commit`: model `version` is live from the next tick on.
    Committed {
        /// The live model's version.
        version: u32,
    },
    /// Answer to `Explore`.
    Explored {
        /// Action in env units, `A` values.
        action: heapless::Vec<f32, MAX_VALUES>,
        /// The tick's cost, as in [`Response::Action`].
        instructions: u64,
        /// `N'`, the candidates scored (0: the budget fit none and the policy mean ran).
        scored: u16,
        /// The version of the model that chose it (0: the firmware's embedded model).
        version: u32,
    },
}

/// What a firmware tells the host at a training session's start.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Hello {
    /// The controller's compiled capacities: obs, hidden, members, candidates, actions.
    pub capacities: [u16; 5],
    /// Largest model file a push may carry (one RAM slot), bytes; 0: no slot (pushes refused).
    pub slot_bytes: u32,
    /// The live model's `D`.
    pub obs_dim: u16,
    /// The live model's `A`.
    pub action_dim: u16,
    /// The live model's version (0: embedded in flash).
    pub version: u32,
}

impl Hello {
    /// The capacities as the controller's own type.
    pub fn capacities(&self) -> crate::Capacities {
        let [obs, hidden, members, candidates, actions] = self.capacities.map(usize::from);
        crate::Capacities {
            obs,
            hidden,
            members,
            candidates,
            actions,
        }
    }
}

/// Why a frame could not be encoded or decoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum PilError {
    /// The frame buffer is too small, or the body would exceed [`MAX_FRAME`].
    TooLong,
    /// The length prefix is 0 or above [`MAX_FRAME`].
    BadLength,
    /// The body is not a postcard message of the expected type (or has trailing bytes).
    Malformed,
}

impl core::fmt::Display for PilError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            Self::TooLong => "PIL frame too long",
            Self::BadLength => "PIL frame length prefix out of range",
            Self::Malformed => "PIL frame does not decode",
        })
    }
}

impl core::error::Error for PilError {}

/// Writes `message` as one frame (length prefix + body) into `frame`; returns the frame's length.
pub fn encode<T: Serialize>(message: &T, frame: &mut [u8]) -> Result<usize, PilError> {
    let (prefix, body) = frame.split_at_mut_checked(4).ok_or(PilError::TooLong)?;
    let limit = body.len().min(MAX_FRAME);
    let body = &mut body[..limit];
    let len = postcard::to_slice(message, body)
        .map_err(|_| PilError::TooLong)?
        .len();
    prefix.copy_from_slice(&(len as u32).to_le_bytes());
    Ok(4 + len)
}

/// The body length announced by a frame's 4-byte prefix.
pub fn body_len(prefix: [u8; 4]) -> Result<usize, PilError> {
    let len = u32::from_le_bytes(prefix) as usize;
    if (1..=MAX_FRAME).contains(&len) {
        Ok(len)
    } else {
        Err(PilError::BadLength)
    }
}

/// Decodes one frame body (without its prefix).
pub fn decode<'a, T: Deserialize<'a>>(body: &'a [u8]) -> Result<T, PilError> {
    match postcard::take_from_bytes(body) {
        Ok((message, [])) => Ok(message),
        _ => Err(PilError::Malformed),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn request_and_response_round_trip_through_frames() {
        let mut buf = [0u8; MAX_FRAME + 4];
        let request = Request::tick(Mode::Bounded, &[1.0, -2.5, 3.25]).unwrap();
        let n = encode(&request, &mut buf).unwrap();
        let len = body_len([buf[0], buf[1], buf[2], buf[3]]).unwrap();
        assert_eq!(len + 4, n);
        assert_eq!(decode::<Request>(&buf[4..n]).unwrap(), request);

        let response = Response::Action {
            action: heapless::Vec::from_slice(&[0.5]).unwrap(),
            instructions: 12_345,
        };
        let n = encode(&response, &mut buf).unwrap();
        assert_eq!(decode::<Response>(&buf[4..n]).unwrap(), response);
    }

    #[test]
    fn bad_frames_are_errors() {
        assert_eq!(body_len([0; 4]), Err(PilError::BadLength));
        assert_eq!(
            body_len((MAX_FRAME as u32 + 1).to_le_bytes()),
            Err(PilError::BadLength)
        );
        assert_eq!(decode::<Request>(&[9]), Err(PilError::Malformed));
        assert_eq!(decode::<Request>(&[1, 0]), Err(PilError::Malformed));
        let mut tiny = [0u8; 3];
        assert_eq!(encode(&Request::Stop, &mut tiny), Err(PilError::TooLong));
        assert_eq!(
            Request::tick(Mode::Mean, &[0.0; MAX_VALUES + 1]),
            Err(PilError::TooLong)
        );
    }
}
