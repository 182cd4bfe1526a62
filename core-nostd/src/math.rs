//! The transcendental functions of a control tick, in one place so the library choice is one line.
//!
//! `libm` (a port of musl's correctly-rounded-in-practice routines) is used for `exp`, `tanh`,
//! `ln` and `sqrt`: it is pure Rust, so host and target compute the same bits. `micromath` was
//! measured against it on the Cortex-M4 (see the crate README's table) and rejected: its
//! approximations are several orders of magnitude less accurate for `exp`/`tanh` at a speed
//! advantage that does not matter next to the int8 layers.

#[inline]
pub(crate) fn tanh(x: f32) -> f32 {
    libm::tanhf(x)
}

#[inline]
pub(crate) fn exp(x: f32) -> f32 {
    libm::expf(x)
}

#[inline]
pub(crate) fn ln(x: f32) -> f32 {
    libm::logf(x)
}
