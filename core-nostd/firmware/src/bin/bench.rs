//! Fixed benchmark: instructions per tick in both modes, the int8 matrix-vector kernel's and
//! the ensemble's four-candidate kernel's instructions per MAC,
//! the stack high-water mark and a checksum of every action, printed over semihosting.
//!
//! Observations are `Rng::new(OBS_SEED).normal()` per dimension and the controller is seeded
//! with `CONTROLLER_SEED`; `cargo run -p bex-core --features std --example bench_host` replays
//! the same ticks on the host and prints the same checksum when the bits agree.
#![no_std]
#![no_main]

use bex_core::{Mode, Model, Rng};
use bex_firmware::{ACTIONS, Ctl, FNV_OFFSET, HIDDEN, MODEL, OBS, counter, exit, fnv1a, stack};
use cortex_m_rt::entry;
use cortex_m_semihosting::hprintln;

/// Ticks measured per mode (after one warm-up tick).
const TICKS: u32 = 8;
/// Seed of the observation stream (shared with the host benchmark).
const OBS_SEED: u64 = 7;
/// Seed of the controller's PRNG (shared with the host benchmark).
const CONTROLLER_SEED: u64 = 0;
/// Repetitions of the kernel measurement.
const KERNEL_REPS: u32 = 4;

/// Four candidates' activations, word-aligned as the DSP kernel's `LDM` needs.
#[repr(align(4))]
struct Lanes([i16; 4 * HIDDEN]);

/// Pseudo-random int8 weights for the kernel measurement, generated at compile time (in flash).
static KERNEL_WEIGHTS: [u8; HIDDEN * HIDDEN] = {
    let mut w = [0u8; HIDDEN * HIDDEN];
    let mut state = 0x1234_5678u32;
    let mut i = 0;
    while i < w.len() {
        state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        w[i] = (state >> 24) as u8;
        i += 1;
    }
    w
};

#[entry]
fn main() -> ! {
    let Some(peripherals) = cortex_m::Peripherals::take() else {
        exit(false)
    };
    counter::start(peripherals.SYST);
    let (nops, counts) = counter::sled_counts();
    let per_count = counter::instructions_per_count();
    hprintln!(
        "bex-bench calibration nops={} counts={} instructions_per_count={}",
        nops,
        counts,
        per_count
    );

    let model = match Model::from_bytes(MODEL) {
        Ok(m) => m,
        Err(e) => {
            hprintln!("bex-bench error: {}", e);
            exit(false)
        }
    };
    let members = model.members();
    let n = usize::from(model.selection().candidates);
    hprintln!(
        "bex-bench model task={} obs={} actions={} hidden={} members={} candidates={} bytes={}",
        model.task(),
        model.obs_dim(),
        model.action_dim(),
        model.max_hidden(),
        members,
        n,
        MODEL.len()
    );
    let macs = [
        model.macs_per_tick(Mode::Mean),
        model.macs_per_tick(Mode::Bounded),
    ];
    let controller = cortex_m::singleton!(: Ctl = match Ctl::new(model, CONTROLLER_SEED) {
        Ok(c) => c,
        Err(e) => {
            hprintln!("bex-bench error: {}", e);
            exit(false)
        }
    });
    let Some(controller) = controller else {
        exit(false)
    };

    stack::paint();
    let modes: &[(Mode, &str, usize)] = if members > 0 {
        &[
            (Mode::Mean, "mean", macs[0]),
            (Mode::Bounded, "bounded", macs[1]),
        ]
    } else {
        &[(Mode::Mean, "mean", macs[0])]
    };
    let mut obs_rng = Rng::new(OBS_SEED);
    let mut obs = [0.0f32; OBS];
    let d = controller.model().obs_dim();
    for &(mode, name, macs) in modes {
        let mut hash = FNV_OFFSET;
        let (mut min, mut max, mut total) = (u64::MAX, 0u64, 0u64);
        for tick in 0..=TICKS {
            obs[..d].iter_mut().for_each(|x| *x = obs_rng.normal());
            let t0 = counter::now();
            let result = controller.act(&obs[..d], mode);
            let t1 = counter::now();
            match result {
                Ok(action) => hash = fnv1a(hash, action),
                Err(e) => {
                    hprintln!("bex-bench error: {}", e);
                    exit(false)
                }
            }
            let instructions = (t1 - t0) * per_count;
            if tick > 0 {
                min = min.min(instructions);
                max = max.max(instructions);
                total += instructions;
            }
        }
        hprintln!(
            "bex-bench mode={} ticks={} instructions_min={} instructions_mean={} instructions_max={} macs={} checksum={:#010x}",
            name,
            TICKS,
            min,
            total / u64::from(TICKS),
            max,
            macs,
            hash
        );
    }
    hprintln!("bex-bench stack_high_water={}", stack::high_water());

    // Never late: bounded ticks under a budget of half the unlimited tick, on the same
    // instruction counter; the controller scores as many candidates as fit.
    if members > 0 {
        let t0 = counter::now();
        if controller.act(&obs[..d], Mode::Bounded).is_err() {
            exit(false)
        }
        let whole = counter::now() - t0;
        let budget = whole / 2;
        let (mut used_min, mut used_max, mut worst) = (usize::MAX, 0usize, 0u64);
        for _ in 0..TICKS {
            obs[..d].iter_mut().for_each(|x| *x = obs_rng.normal());
            let mut deadline = bex_core::Deadline {
                clock: counter::now,
                budget,
                group_cost_hint: 0,
            };
            let t0 = counter::now();
            let used = match controller.act_within(&obs[..d], &mut deadline) {
                Ok(tick) => tick.candidates,
                Err(e) => {
                    hprintln!("bex-bench error: {}", e);
                    exit(false)
                }
            };
            worst = worst.max(counter::now() - t0);
            used_min = used_min.min(used);
            used_max = used_max.max(used);
        }
        hprintln!(
            "bex-bench deadline budget={} instructions_max={} candidates_min={} candidates_max={} of={}",
            budget * per_count,
            worst * per_count,
            used_min,
            used_max,
            n
        );
    }

    // The int8 kernel alone: a HIDDEN x HIDDEN matrix-vector product from flash, two rows per
    // `dot2` as in the layers, without bias or requantisation.
    let mut activations = [0i8; HIDDEN];
    let mut fill = Rng::new(3);
    activations
        .iter_mut()
        .for_each(|x| *x = fill.next_u32() as i8);
    let weights: &[u8] = &KERNEL_WEIGHTS;
    let t0 = counter::now();
    let mut sink = 0i32;
    for _ in 0..KERNEL_REPS {
        let x = core::hint::black_box(&activations);
        for pair in weights.chunks_exact(2 * HIDDEN) {
            let (r0, r1) = pair.split_at(HIDDEN);
            let (a, b) = bex_core::quant::dot2(r0, r1, x);
            sink = sink.wrapping_add(a ^ b);
        }
    }
    let t1 = counter::now();
    core::hint::black_box(sink);
    hprintln!(
        "bex-bench kernel length={} reps={} instructions={} actions={}",
        HIDDEN * HIDDEN,
        KERNEL_REPS,
        (t1 - t0) * per_count,
        ACTIONS
    );

    // The ensemble's four-candidate kernel alone: the same matrix against four candidates, one
    // `dot4` per row, the candidates in the `lane` layout the ensemble's layers write.
    let mut lanes = Lanes([0i16; 4 * HIDDEN]);
    lanes
        .0
        .iter_mut()
        .for_each(|x| *x = i16::from(fill.next_u32() as i8));
    let t0 = counter::now();
    for _ in 0..KERNEL_REPS {
        let x = core::hint::black_box(&lanes.0[..]);
        for row in weights.chunks_exact(HIDDEN) {
            let acc = bex_core::quant::dot4(row, x);
            sink = sink.wrapping_add(acc[0] ^ acc[1] ^ acc[2] ^ acc[3]);
        }
    }
    let t1 = counter::now();
    core::hint::black_box(sink);
    hprintln!(
        "bex-bench quad_kernel macs={} reps={} instructions={}",
        4 * HIDDEN * HIDDEN,
        KERNEL_REPS,
        (t1 - t0) * per_count
    );
    exit(true)
}
