//! The transcendental functions of a control tick (`tanh`, `exp`, `ln`, `sqrt`), in one place so the
//! library choice is one line: the forward passes, the PRNG and the selection rule call these.
//!
//! `libm` (Rust's port of musl) is used: it is pure Rust, so host and target compute the same
//! bits, and on the Cortex-M4 it is both more accurate and, for `exp`, faster than `micromath`.
//! Measured under QEMU mps2-an386 (`core-nostd/firmware`, binary `mathbench`; max error over
//! 1000 points against libm's f64 routines, instructions per call including the loop):
//!
//! | fn | range | libm error | libm instr | micromath error | micromath instr |
//! |---|---|---|---|---|---|
//! | exp | [-20, 2] | 6.1e-8 rel | 71 | 2.4e-3 rel | 101 |
//! | tanh | [-8, 8] | 5.4e-8 abs | 119 | 1.0e-3 abs (via exp) | 108 |
//! | ln | [1e-6, 1] | 2.2e-7 abs | 69 | 1.2e-1 abs | 54 |
//! | sqrt | [1e-3, 30] | 5.6e-8 rel | 62 | 6.0e-2 rel | 23 |
//!
//! micromath's few saved instructions on `tanh`/`ln`/`sqrt` are noise next to the int8 layers
//! (thousands of instructions per tick), while its errors are up to a million times larger.

// `tanh` and `exp` stay out of line: inlined, LLVM copies libm's kernels into every loop over
// the action dims (kilobytes of flash for a call's few instructions).
#[inline(never)]
pub(crate) fn tanh(x: f32) -> f32 {
    libm::tanhf(x)
}

#[inline(never)]
pub(crate) fn exp(x: f32) -> f32 {
    libm::expf(x)
}

// `ln` too: the polar method's and the Gumbel race's loops would each hold a copy.
#[inline(never)]
pub(crate) fn ln(x: f32) -> f32 {
    libm::logf(x)
}

#[inline]
pub(crate) fn sqrt(x: f32) -> f32 {
    libm::sqrtf(x)
}
