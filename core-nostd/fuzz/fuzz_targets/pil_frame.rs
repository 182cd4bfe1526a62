//! The PIL/HIL frame decoder (`bex_core::pil`, both ends of the serial line and the FIFOs): any
//! byte stream, cut into frames by their length prefixes, decodes to a `Request`, a `Response` or
//! an error, never a panic; and whatever decodes re-encodes to a frame that decodes to the same
//! bytes again (no message the host or the firmware can receive that it cannot send).
//!
//! Run from `core-nostd/`: `cargo +nightly fuzz run pil_frame -- -max_total_time=60`
//! (`scripts/fuzz.sh` runs every target).
#![no_main]

use bex_core::pil::{MAX_FRAME, Request, Response, body_len, decode, encode};
use libfuzzer_sys::fuzz_target;
use serde::{Serialize, de::DeserializeOwned};

fn round_trip<T: Serialize + DeserializeOwned>(body: &[u8]) {
    let Ok(message) = decode::<T>(body) else {
        return;
    };
    let mut frame = [0u8; 4 + MAX_FRAME];
    let len = encode(&message, &mut frame).expect("a decoded message fits a frame");
    let prefix: [u8; 4] = frame[..4].try_into().unwrap();
    assert_eq!(body_len(prefix), Ok(len - 4));
    let again: T = decode(&frame[4..len]).expect("an encoded message decodes");
    let mut second = [0u8; 4 + MAX_FRAME];
    let len2 = encode(&again, &mut second).unwrap();
    assert_eq!(&frame[..len], &second[..len2]);
}

fuzz_target!(|data: &[u8]| {
    let mut rest = data;
    while let Some((prefix, after)) = rest.split_first_chunk::<4>() {
        let Ok(len) = body_len(*prefix) else {
            // The stream cannot be trusted past a bad prefix; try the bytes as one body instead.
            round_trip::<Request>(after);
            round_trip::<Response>(after);
            return;
        };
        let Some((body, after)) = after.split_at_checked(len) else {
            return;
        };
        round_trip::<Request>(body);
        round_trip::<Response>(body);
        rest = after;
    }
});
