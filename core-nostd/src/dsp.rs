//! The crate's only `unsafe`: an int8 dot product on the Armv7E-M DSP instructions (feature `dsp`).
//!
//! CMSIS-NN's inner loop, in Rust: four int8 weights and four int8 activations are loaded as one
//! word each, sign-extended in pairs with `SXTB16` (bytes 0 and 2, then bytes 1 and 3 after a
//! rotate), and multiplied-accumulated two at a time with `SMLAD`. Pairing the same bytes of
//! weights and activations means no reordering of either is needed, so the weights file is
//! identical with or without this feature. Rust exposes these instructions only as unstable
//! intrinsics, hence inline assembly: each `asm!` block is one register-only instruction
//! (no memory, no stack, no control flow), which is what the `SAFETY` notes rely on.
//!
//! The ensemble's pair kernel (`widen_pair`, `dot_pair`) runs two candidates through one row:
//! their activations are widened once per layer output into `SXTB16`-ordered halfword pairs, so
//! the row loop loads and extends each weight word once and feeds it to four `SMLAD`s (12
//! instructions per 8 MACs in the compiled loop against `dot2`'s 16). A single-pass 2 rows x 2
//! candidates loop was tried and is slower: its live values exceed the core's registers.
//!
//! Integer results are exactly those of [`crate::quant::dot`]'s portable loop (the sum cannot
//! overflow for the dims the format allows, so wrapping `SMLAD` never wraps); only the
//! instruction count differs. Requires a core with the DSP extension (Cortex-M4, M7, M33 with DSP):
//! enable the feature only for such targets (e.g. `thumbv7em-none-eabihf`).
#![allow(unsafe_code)]

use core::arch::asm;

/// Bytes 0 and 2 of `x`, sign-extended to two halfwords.
#[inline(always)]
fn sxtb16(x: u32) -> u32 {
    let r: u32;
    // SAFETY: one ALU instruction on registers; touches no memory, stack or flags.
    unsafe {
        asm!("sxtb16 {r}, {x}", r = lateout(reg) r, x = in(reg) x, options(pure, nomem, nostack, preserves_flags))
    };
    r
}

/// Bytes 1 and 3 of `x`, sign-extended to two halfwords.
#[inline(always)]
fn sxtb16_ror8(x: u32) -> u32 {
    let r: u32;
    // SAFETY: one ALU instruction on registers; touches no memory, stack or flags.
    unsafe {
        asm!("sxtb16 {r}, {x}, ror #8", r = lateout(reg) r, x = in(reg) x, options(pure, nomem, nostack, preserves_flags))
    };
    r
}

/// `acc + a.lo * b.lo + a.hi * b.hi` on signed halfwords.
#[inline(always)]
fn smlad(a: u32, b: u32, acc: i32) -> i32 {
    let r: i32;
    // SAFETY: one ALU instruction on registers; touches no memory or stack. It may set the
    // sticky Q flag on overflow, which nothing in this crate reads (and which cannot happen).
    unsafe {
        asm!("smlad {r}, {a}, {b}, {acc}", r = lateout(reg) r, a = in(reg) a, b = in(reg) b, acc = in(reg) acc, options(pure, nomem, nostack))
    };
    r
}

#[inline(always)]
fn word(bytes: &[u8]) -> u32 {
    u32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]])
}

#[inline(always)]
fn word_i8(bytes: &[i8]) -> u32 {
    u32::from_le_bytes([
        bytes[0] as u8,
        bytes[1] as u8,
        bytes[2] as u8,
        bytes[3] as u8,
    ])
}

/// Splits `s` into its whole words (a multiple of 4 bytes, at most `n`) and the rest up to `n`.
#[inline(always)]
fn words<T>(s: &[T], n: usize) -> (&[T], &[T]) {
    let s = s.get(..n).unwrap_or(s);
    s.split_at(n & !3)
}

#[inline(always)]
fn scalar(w: &[u8], x: &[i8]) -> i32 {
    w.iter()
        .zip(x)
        .map(|(&w, &x)| i32::from(w as i8) * i32::from(x))
        .sum()
}

/// `sum_k w[k] * x[k]` over the common length of `w` and `x`.
// The iterators are zipped by value (not `&mut`), which lets LLVM drive the loop with a
// single counter.
#[inline(always)]
pub(crate) fn dot(w: &[u8], x: &[i8]) -> i32 {
    let n = w.len().min(x.len());
    let ((wq, wt), (xq, xt)) = (words(w, n), words(x, n));
    let mut acc = 0i32;
    for (w4, x4) in wq.chunks_exact(4).zip(xq.chunks_exact(4)) {
        let (wv, xv) = (word(w4), word_i8(x4));
        acc = smlad(sxtb16(wv), sxtb16(xv), acc);
        acc = smlad(sxtb16_ror8(wv), sxtb16_ror8(xv), acc);
    }
    acc + scalar(wt, xt)
}

/// Two rows against one input: `(w0 . x, w1 . x)`, sharing each activation load and extension.
#[inline(always)]
pub(crate) fn dot2(w0: &[u8], w1: &[u8], x: &[i8]) -> (i32, i32) {
    let n = w0.len().min(w1.len()).min(x.len());
    let ((q0, t0), (q1, t1), (xq, xt)) = (words(w0, n), words(w1, n), words(x, n));
    let (mut a0, mut a1) = (0i32, 0i32);
    for ((r0, r1), x4) in q0
        .chunks_exact(4)
        .zip(q1.chunks_exact(4))
        .zip(xq.chunks_exact(4))
    {
        let xv = word_i8(x4);
        let (x02, x13) = (sxtb16(xv), sxtb16_ror8(xv));
        let (u, v) = (word(r0), word(r1));
        a0 = smlad(sxtb16(u), x02, a0);
        a0 = smlad(sxtb16_ror8(u), x13, a0);
        a1 = smlad(sxtb16(v), x02, a1);
        a1 = smlad(sxtb16_ror8(v), x13, a1);
    }
    (a0 + scalar(t0, xt), a1 + scalar(t1, xt))
}

/// [`crate::quant::widen_pair`] on the DSP: per four columns, `SXTB16` and `SXTB16 ROR 8` of
/// each candidate's activation word.
#[inline(always)]
pub(crate) fn widen_pair(x0: &[i8], x1: &[i8], ext: &mut [u32]) {
    let n = x0.len().min(x1.len());
    let ((q0, _), (q1, _)) = (words(x0, n), words(x1, n));
    for ((e, u4), v4) in ext
        .chunks_exact_mut(4)
        .zip(q0.chunks_exact(4))
        .zip(q1.chunks_exact(4))
    {
        let (u, v) = (word_i8(u4), word_i8(v4));
        e[0] = sxtb16(u);
        e[1] = sxtb16_ror8(u);
        e[2] = sxtb16(v);
        e[3] = sxtb16_ror8(v);
    }
}

/// One row against two pre-extended candidates (`ext` from [`widen_pair`]); the columns past the
/// last whole word come from the bytes.
#[inline(always)]
pub(crate) fn dot_pair(w: &[u8], x0: &[i8], x1: &[i8], ext: &[u32]) -> (i32, i32) {
    let n = w.len().min(x0.len()).min(x1.len());
    // Whole words as far as `ext` covers them (all of them when it comes from `widen_pair`),
    // the rest from the bytes, so a short `ext` costs speed, never correctness.
    let split = (n & !3).min(ext.len() & !3);
    let (wq, wt) = w.get(..n).unwrap_or(&[]).split_at(split);
    let t0 = x0.get(split..n).unwrap_or(&[]);
    let t1 = x1.get(split..n).unwrap_or(&[]);
    let (mut a0, mut a1) = (0i32, 0i32);
    for (w4, e) in wq.chunks_exact(4).zip(ext.chunks_exact(4)) {
        let wv = word(w4);
        let (w02, w13) = (sxtb16(wv), sxtb16_ror8(wv));
        a0 = smlad(w13, e[1], smlad(w02, e[0], a0));
        a1 = smlad(w13, e[3], smlad(w02, e[2], a1));
    }
    (a0 + scalar(wt, t0), a1 + scalar(wt, t1))
}
