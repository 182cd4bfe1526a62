//! Any byte string is a model or a `FormatError`, never a panic; and any model that loads runs
//! a tick in both modes without panicking.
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

use bex_core::{Controller, Mode, Model};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(model) = Model::from_bytes(data) {
        if let Ok(mut controller) = Controller::<'_, 32, 64, 8, 32, 16>::new(model, 0) {
            let obs = [0.25f32; 32];
            let d = controller.model().obs_dim();
            let _ = controller.act(&obs[..d], Mode::Mean);
            let _ = controller.act(&obs[..d], Mode::Bounded);
        }
    }
});
