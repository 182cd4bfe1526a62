//! Host side of the benchmark: the firmware `bench` binary's ticks, timed on this machine.
//!
//! `cargo run --release -p bex-core --features std --example bench_host -- MODEL [ticks=200]`
//!
//! Prints `bex-host mode=... us_per_tick=... checksum=...`; the checksum covers the first
//! 9 ticks (the firmware's warm-up tick plus its 8 measured ones) with the firmware's seeds, so
//! equal checksums mean bit-identical actions.

use bex_core::{HostController, Mode, Model, Rng};
use std::process::ExitCode;
use std::time::Instant;

/// Seeds and tick count of `core-nostd/firmware/src/bin/bench.rs`.
const OBS_SEED: u64 = 7;
const CONTROLLER_SEED: u64 = 0;
const FIRMWARE_TICKS: usize = 9;

fn fnv1a(hash: u32, values: &[f32]) -> u32 {
    values
        .iter()
        .flat_map(|v| v.to_bits().to_le_bytes())
        .fold(hash, |h, b| (h ^ u32::from(b)).wrapping_mul(0x0100_0193))
}

fn main() -> ExitCode {
    let mut args = std::env::args().skip(1);
    let Some(path) = args.next() else {
        eprintln!("usage: bench_host MODEL [ticks=200]");
        return ExitCode::FAILURE;
    };
    let ticks: usize = args
        .next()
        .and_then(|a| a.strip_prefix("ticks=").and_then(|t| t.parse().ok()))
        .unwrap_or(200);
    let bytes = match std::fs::read(&path) {
        Ok(b) => b,
        Err(e) => {
            eprintln!("bench_host: {path}: {e}");
            return ExitCode::FAILURE;
        }
    };
    let model = match Model::from_bytes(&bytes) {
        Ok(m) => m,
        Err(e) => {
            eprintln!("bench_host: {path}: {e}");
            return ExitCode::FAILURE;
        }
    };
    let mut controller = match HostController::new(model, CONTROLLER_SEED) {
        Ok(c) => Box::new(c),
        Err(e) => {
            eprintln!("bench_host: {e}");
            return ExitCode::FAILURE;
        }
    };
    let d = controller.model().obs_dim();
    let modes: &[(Mode, &str)] = if controller.model().members() > 0 {
        &[(Mode::Mean, "mean"), (Mode::Bounded, "bounded")]
    } else {
        &[(Mode::Mean, "mean")]
    };
    // Checksums first, replaying exactly the firmware's sequence (one observation stream across
    // both modes, one controller).
    let mut obs_rng = Rng::new(OBS_SEED);
    let mut obs = vec![0.0f32; d];
    for &(mode, name) in modes {
        let mut hash = 0x811C_9DC5;
        for _ in 0..FIRMWARE_TICKS {
            obs.iter_mut().for_each(|x| *x = obs_rng.normal());
            match controller.act(&obs, mode) {
                Ok(action) => hash = fnv1a(hash, action),
                Err(e) => {
                    eprintln!("bench_host: {e}");
                    return ExitCode::FAILURE;
                }
            }
        }
        println!("bex-host mode={name} checksum={hash:#010x}");
    }
    for &(mode, name) in modes {
        let observations: Vec<Vec<f32>> = (0..ticks)
            .map(|_| (0..d).map(|_| obs_rng.normal()).collect())
            .collect();
        let start = Instant::now();
        for o in &observations {
            if let Err(e) = controller.act(std::hint::black_box(o), mode) {
                eprintln!("bench_host: {e}");
                return ExitCode::FAILURE;
            }
        }
        let us = start.elapsed().as_secs_f64() * 1e6 / ticks as f64;
        println!("bex-host mode={name} ticks={ticks} us_per_tick={us:.2}");
    }
    ExitCode::SUCCESS
}
