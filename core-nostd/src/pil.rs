//! The processor-in-the-loop (PIL) protocol between a host simulator and the firmware.
//!
//! Owns the wire format and, in [`serve`], the firmware's loop over it (one request, one tick,
//! one answer); the firmwares (`core-nostd/firmware`, binaries `pil` and `pil-uart`, and the
//! board's in `core-nostd/board-stm32f4`) run that loop over their own transport and
//! firmware-sim's host side drives it. It must never depend on how bytes are transported.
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
//! A malformed frame gets `Response::Error { code: FRAME_ERROR }` and the firmware exits with a
//! non-zero status, since the stream can no longer be trusted.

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
/// `Response::Error` code for a frame that does not decode.
pub const FRAME_ERROR: u8 = 100;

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
}

impl Request {
    /// A tick request for `obs` (at most [`MAX_VALUES`] values, else [`PilError::TooLong`]).
    pub fn tick(mode: Mode, obs: &[f32]) -> Result<Self, PilError> {
        let obs = heapless::Vec::from_slice(obs).map_err(|()| PilError::TooLong)?;
        Ok(Self::Tick { mode, obs })
    }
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
    /// Answer to `Reset`.
    Ready {
        /// The model's observation dimension.
        obs_dim: u16,
        /// The model's action dimension.
        action_dim: u16,
    },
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
