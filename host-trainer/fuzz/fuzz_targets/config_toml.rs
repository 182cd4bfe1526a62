//! Any text is a config or a `ConfigError`, never a panic: read as a saved `config.toml` (every key)
//! and as a partial `--config` file merged over the defaults. Every config that validates saves and
//! reads back equal, and its memory estimate is computed without overflow or panic.
//!
//! Run (needs `cargo install cargo-fuzz` and a nightly toolchain), from `host-trainer/`:
//!
//! ```text
//! cargo +nightly fuzz run config_toml -- -max_total_time=60
//! ```
//!
//! Seed the corpus with real configs, e.g. `cp studies/*.toml runs/*/config.toml
//! host-trainer/fuzz/corpus/config_toml/`.
#![no_main]

use bex::config::Config;
use libfuzzer_sys::fuzz_target;

fn exercise(config: &Config) {
    let text = config.to_toml();
    let back = Config::from_toml(&text, "saved.toml").expect("a saved config reads back");
    assert_eq!(&back, config, "{text}");
    let estimate = bex::budget::estimate(config, 376, 17);
    assert!(estimate.total() >= 0.0, "{estimate:?}");
}

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(config) = Config::from_toml(text, "config.toml") {
        exercise(&config);
    }
    if let Ok(merged) = Config::default().merge_toml(text, "given.toml") {
        if merged.validate().is_ok() {
            exercise(&merged);
        }
    }
});
