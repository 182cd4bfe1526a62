//! libm vs micromath on the Cortex-M4: accuracy against libm's f64 routines and instructions
//! per call, for the transcendental functions of a control tick (exp, tanh, ln, sqrt).
//!
//! micromath has no `tanh`; its candidate is `1 - 2 / (exp(2x) + 1)` on micromath's `exp`.
#![no_std]
#![no_main]

use bex_firmware::{counter, exit};
use cortex_m_rt::entry;
use cortex_m_semihosting::hprintln;
use micromath::F32Ext;

/// Points per function, evenly spaced over its range in a tick.
const POINTS: u32 = 1000;

struct Case {
    name: &'static str,
    lo: f32,
    hi: f32,
    /// Relative (true) or absolute (false) error.
    relative: bool,
    reference: fn(f64) -> f64,
    libm: fn(f32) -> f32,
    micromath: fn(f32) -> f32,
}

fn micromath_tanh(x: f32) -> f32 {
    1.0 - 2.0 / ((2.0 * x).exp() + 1.0)
}

/// Largest error over the grid, and instructions per call.
fn measure(case: &Case, f: fn(f32) -> f32, per_count: u64) -> (f64, u64) {
    let mut worst = 0.0f64;
    let step = (case.hi - case.lo) / (POINTS - 1) as f32;
    for i in 0..POINTS {
        let x = case.lo + step * i as f32;
        let want = (case.reference)(f64::from(x));
        let got = f64::from(f(x));
        let err = if case.relative {
            libm::fabs((got - want) / want)
        } else {
            libm::fabs(got - want)
        };
        worst = worst.max(err);
    }
    let t0 = counter::now();
    let mut sink = 0.0f32;
    for i in 0..POINTS {
        sink += f(core::hint::black_box(case.lo + step * i as f32));
    }
    let t1 = counter::now();
    core::hint::black_box(sink);
    (worst, (t1 - t0) * per_count / u64::from(POINTS))
}

#[entry]
fn main() -> ! {
    let Some(peripherals) = cortex_m::Peripherals::take() else {
        exit(false)
    };
    counter::start(peripherals.SYST);
    let per_count = counter::instructions_per_count();
    let cases = [
        Case {
            name: "exp",
            lo: -20.0,
            hi: 2.0,
            relative: true,
            reference: libm::exp,
            libm: libm::expf,
            micromath: |x| x.exp(),
        },
        Case {
            name: "tanh",
            lo: -8.0,
            hi: 8.0,
            relative: false,
            reference: libm::tanh,
            libm: libm::tanhf,
            micromath: micromath_tanh,
        },
        Case {
            name: "ln",
            lo: 1e-6,
            hi: 1.0,
            relative: false,
            reference: libm::log,
            libm: libm::logf,
            micromath: |x| x.ln(),
        },
        Case {
            name: "sqrt",
            lo: 1e-3,
            hi: 30.0,
            relative: true,
            reference: libm::sqrt,
            libm: libm::sqrtf,
            micromath: |x| x.sqrt(),
        },
    ];
    // The loop overhead (grid arithmetic, accumulation) is included in both columns alike.
    for case in &cases {
        let (libm_err, libm_instr) = measure(case, case.libm, per_count);
        let (mm_err, mm_instr) = measure(case, case.micromath, per_count);
        let kind = if case.relative {
            "relative"
        } else {
            "absolute"
        };
        hprintln!(
            "bex-math fn={} range=[{},{}] error={} libm_max_error={:e} libm_instructions={} micromath_max_error={:e} micromath_instructions={}",
            case.name,
            case.lo,
            case.hi,
            kind,
            libm_err,
            libm_instr,
            mm_err,
            mm_instr
        );
    }
    exit(true)
}
