//! The standard normal noise `Sac::update` draws, in the order it draws it, for the differential
//! test against Stable-Baselines3 (`scripts/record-sb3-fixture.sh` feeds it to SB3's own
//! `SAC.train`, `host-trainer/tests/sb3_update.rs` replays it through bex's).
//!
//! `cargo run -p host-trainer --example sac_noise -- SEED UPDATES BATCH ACTIONS OUT` writes
//! `UPDATES x 2 x BATCH x ACTIONS` little-endian f32 to OUT: per update, the draw behind the
//! actor's fresh actions at s (SB3's first `rsample`), then the one behind a' at s' (its second),
//! each row-major `[BATCH, ACTIONS]`, from `bex::nn::rng(SEED, bex::train::stream::TRAIN)`.
use std::io::Write;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: sac_noise SEED UPDATES BATCH ACTIONS OUT";
    let [seed, updates, batch, actions, out] = args.as_slice() else {
        eprintln!("{usage}");
        std::process::exit(2);
    };
    let number = |text: &str, what: &str| -> u64 {
        text.parse().unwrap_or_else(|_| {
            eprintln!("sac_noise: {what} must be a non-negative integer, not `{text}`\n{usage}");
            std::process::exit(2)
        })
    };
    let seed = number(seed, "SEED");
    let [updates, batch, actions] = [(updates, "UPDATES"), (batch, "BATCH"), (actions, "ACTIONS")]
        .map(|(t, w)| number(t, w) as usize);
    let mut rng = bex::nn::rng(seed, bex::train::stream::TRAIN);
    let mut values = vec![0f32; batch * actions];
    let mut bytes = Vec::with_capacity(updates * 2 * values.len() * 4);
    for _ in 0..2 * updates {
        bex::nn::fill_normal(&mut rng, &mut values);
        bytes.extend(values.iter().flat_map(|v| v.to_le_bytes()));
    }
    if let Err(e) = std::fs::File::create(out).and_then(|mut f| f.write_all(&bytes)) {
        eprintln!("sac_noise: cannot write {out}: {e}");
        std::process::exit(1);
    }
}
