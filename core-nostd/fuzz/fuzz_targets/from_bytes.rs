//! Any byte string is a model or a `FormatError`, never a panic; and any model that loads runs
//! a tick in both modes without panicking. Each input is tried as a whole file and, wrapped in a
//! valid header (length and CRC), as a payload, so the fuzzer reaches the postcard decoder and
//! the validator without having to forge CRCs.
//!
//! Run (needs `cargo install cargo-fuzz` and a nightly toolchain), from `core-nostd/`:
//!
//! ```text
//! cargo +nightly fuzz run from_bytes -- -max_total_time=60
//! ```
//!
//! Seed the corpus with real files for deeper coverage, e.g.
//! `cargo run -p bex-core --features std --example make_model -- fuzz/corpus/from_bytes/seed.bexq hidden=8 candidates=4`.
#![no_main]

use bex_core::weights::{FORMAT_VERSION, HEADER_LEN, MAGIC};
use bex_core::{Controller, Mode, Model};
use libfuzzer_sys::fuzz_target;

fn exercise(bytes: &[u8]) {
    if let Ok(model) = Model::from_bytes(bytes) {
        if let Ok(mut controller) = Controller::<'_, 32, 64, 8, 32, 16>::new(model, 0) {
            let obs = [0.25f32; 32];
            let d = controller.model().obs_dim();
            let _ = controller.act(&obs[..d], Mode::Mean);
            let _ = controller.act(&obs[..d], Mode::Bounded);
        }
    }
}

fuzz_target!(|data: &[u8]| {
    exercise(data);
    let mut framed = Vec::with_capacity(HEADER_LEN + data.len());
    framed.extend_from_slice(&MAGIC);
    framed.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    framed.extend_from_slice(&[0, 0]);
    framed.extend_from_slice(&(data.len() as u32).to_le_bytes());
    framed.extend_from_slice(&bex_core::crc::crc32(data).to_le_bytes());
    framed.extend_from_slice(data);
    exercise(&framed);
});
