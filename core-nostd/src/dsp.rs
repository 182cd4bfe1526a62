//! The crate's only `unsafe`: int8 and halfword dot products on the Armv7E-M DSP instructions
//! (feature `dsp`).
//!
//! CMSIS-NN's inner loop, in Rust: four int8 weights and four int8 activations are loaded as one
//! word each, sign-extended in pairs with `SXTB16` (bytes 0 and 2, then bytes 1 and 3 after a
//! rotate), and multiplied-accumulated two at a time with `SMLAD`. Pairing the same bytes of
//! weights and activations means no reordering of either is needed, so the weights file is
//! identical with or without this feature. Rust exposes these instructions only as unstable
//! intrinsics, hence inline assembly: the small `asm!` blocks are single register-only
//! instructions (no memory, no stack, no control flow), which is what their `SAFETY` notes rely
//! on; the loops (four candidates through a row, four rows through one input, the fused
//! row-and-requantisation loops) state their own contracts. Halfword weights (format version 3)
//! are stored in the same pairing ([`crate::quant::wide_slot`]: columns 0, 2, 1, 3 per group),
//! so their words go to `SMLAD` without the extension.
//!
//! The ensemble's kernel (`dot4_words`) runs four candidates through one row: the layers write
//! their outputs already as `SXTB16`-ordered halfword pairs ([`crate::quant::lane`]), so the row
//! loop loads and extends each weight word once, loads the four candidates' pairs with one `LDM`
//! and feeds eight `SMLAD`s (13 instructions per 16 MACs, against 12 per 8 for the former
//! two-candidate loop). It is one `asm!` block rather than intrinsics so that every one of its
//! twelve live values stays in a register.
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

/// One row against a widened input ([`crate::quant::widen`]'s `ext`): `sum_k w[k] x[k]` over
/// the whole words of `ext`, two `SMLAD`s per word of weights (the actor's rows past a multiple
/// of four, its heads' included).
#[inline(never)]
pub(crate) fn dot_ext(w: &[u8], ext: &[i16]) -> i32 {
    let mut acc = 0i32;
    for (w4, e) in w.chunks_exact(4).zip(ext.chunks_exact(4)) {
        let wv = word(w4);
        let lo = u32::from(e[0] as u16) | (u32::from(e[1] as u16) << 16);
        let hi = u32::from(e[2] as u16) | (u32::from(e[3] as u16) << 16);
        acc = smlad(sxtb16(wv), lo, acc);
        acc = smlad(sxtb16_ror8(wv), hi, acc);
    }
    acc
}

/// `acc + floor((a * b + 2^31) / 2^32)`: `SMMLAR`, the rounding most-significant-word multiply
/// accumulate ([`crate::quant::FastRow`]'s multiply).
#[inline(always)]
pub(crate) fn smmlar(a: i32, b: i32, acc: i32) -> i32 {
    let r: i32;
    // SAFETY: one ALU instruction on registers; touches no memory, stack or flags.
    unsafe {
        asm!("smmlar {r}, {a}, {b}, {acc}", r = lateout(reg) r, a = in(reg) a, b = in(reg) b, acc = in(reg) acc, options(pure, nomem, nostack, preserves_flags))
    };
    r
}

/// The whole words of [`crate::quant::dot4`]: four candidates' sums over the first
/// `4 * groups` columns of `w` (`groups` = whole words of `w` that `lanes` covers), and the
/// number of columns done (0 when `lanes` is not word-aligned, which `LDM` needs).
///
/// Per group of four columns: `LDR` the weight word (unaligned is fine on the M4), `SXTB16` its
/// bytes 0 and 2, `LDM` the four candidates' `[x[k], x[k+2]]` words into r0-r3, four `SMLAD`s,
/// then `SXTB16 ROR 8` for bytes 1 and 3, `LDM` the `[x[k+1], x[k+3]]` words, four `SMLAD`s:
/// 13 instructions per 16 MACs. The groups past a multiple of eight run one at a time first,
/// then the rest eight per loop trip. Its live values fill every register the compiler may hand
/// out (r0-r3 for the `LDM` list, which must ascend, plus eight), so the two loop bounds wait on
/// the stack and the extension register, free by then, loads each for the trip's compare: three
/// instructions of loop overhead per trip.
#[inline(always)]
pub(crate) fn dot4_words(w: &[u8], lanes: &[i16]) -> ([i32; 4], usize) {
    let groups = (w.len() / 4).min(lanes.len() / 16);
    let (mut a0, mut a1, mut a2, mut a3) = (0i32, 0i32, 0i32, 0i32);
    if groups == 0 || lanes.as_ptr() as usize % 4 != 0 {
        return ([0; 4], 0);
    }
    let wp = w.as_ptr();
    // One past the single-group trips, and one past the last group: both inside `w` or at its end.
    let mid = wp.wrapping_add(4 * (groups % 8));
    let end = wp.wrapping_add(4 * groups);
    // SAFETY: the block reads `4 * groups <= w.len()` bytes from `w` (LDR, any alignment) and
    // `32 * groups <= 2 * lanes.len()` bytes from `lanes` (LDM, word-aligned: checked above), in
    // order, never past either; it writes only the registers it declares (the pointers and bounds
    // are consumed, r0-r3 are clobbered) and 8 bytes below the stack pointer, which it pops
    // before it ends; it sets flags, which are not declared preserved.
    unsafe {
        asm!(
            "str {t}, [sp, #-4]!",
            "str {w}, [sp, #-4]!",
            "cmp {wp}, {w}",
            "beq 2f",
            "1:",
            "ldr {w}, [{wp}], #4",
            "ldm {ep}!, {{r0, r1, r2, r3}}",
            "sxtb16 {t}, {w}",
            "smlad {a0}, {t}, r0, {a0}",
            "smlad {a1}, {t}, r1, {a1}",
            "smlad {a2}, {t}, r2, {a2}",
            "smlad {a3}, {t}, r3, {a3}",
            "ldm {ep}!, {{r0, r1, r2, r3}}",
            "sxtb16 {w}, {w}, ror #8",
            "smlad {a0}, {w}, r0, {a0}",
            "smlad {a1}, {w}, r1, {a1}",
            "smlad {a2}, {w}, r2, {a2}",
            "smlad {a3}, {w}, r3, {a3}",
            "ldr {t}, [sp]",
            "cmp {wp}, {t}",
            "bne 1b",
            "2:",
            "ldr {t}, [sp, #4]",
            "cmp {wp}, {t}",
            "beq 4f",
            "3:",
            ".rept 8",
            "ldr {w}, [{wp}], #4",
            "ldm {ep}!, {{r0, r1, r2, r3}}",
            "sxtb16 {t}, {w}",
            "smlad {a0}, {t}, r0, {a0}",
            "smlad {a1}, {t}, r1, {a1}",
            "smlad {a2}, {t}, r2, {a2}",
            "smlad {a3}, {t}, r3, {a3}",
            "ldm {ep}!, {{r0, r1, r2, r3}}",
            "sxtb16 {w}, {w}, ror #8",
            "smlad {a0}, {w}, r0, {a0}",
            "smlad {a1}, {w}, r1, {a1}",
            "smlad {a2}, {w}, r2, {a2}",
            "smlad {a3}, {w}, r3, {a3}",
            ".endr",
            "ldr {t}, [sp, #4]",
            "cmp {wp}, {t}",
            "bne 3b",
            "4:",
            "add sp, sp, #8",
            wp = inout(reg) wp => _,
            ep = inout(reg) lanes.as_ptr() => _,
            w = inout(reg) mid => _,
            t = inout(reg) end => _,
            a0 = inout(reg) a0,
            a1 = inout(reg) a1,
            a2 = inout(reg) a2,
            a3 = inout(reg) a3,
            out("r0") _,
            out("r1") _,
            out("r2") _,
            out("r3") _,
            options(readonly),
        )
    };
    ([a0, a1, a2, a3], 4 * groups)
}

/// The row loop of [`dot4_rows16`] around one group of four columns (`$group`: [`group16`]):
/// per row the single groups first (until the lanes pointer reaches
/// [sp, #4]), then `$rept` groups per trip (until [sp, #8]), the row's four sums stored to its
/// `acc` entry, the weight pointer stepped by [sp, #12] to the next row, until the `acc`
/// pointer reaches [sp, #20]. `$inputs`: the lanes base, the single groups' end, the lanes end,
/// the bytes from one row's groups to the next row's, `acc` and its end.
macro_rules! dot4_rows_asm {
    ($group:expr, $rept:literal, $wp:expr, $inputs:expr) => {
        asm!(
            "push {{r0, r1, r2, r3, r4, r5}}",
            "5:",
            "movs r4, #0",
            "movs r5, #0",
            "mov.w r8, #0",
            "mov.w r9, #0",
            "ldr {ep}, [sp]",
            "ldr {t}, [sp, #4]",
            "cmp {ep}, {t}",
            "beq 2f",
            "1:",
            $group,
            "ldr {t}, [sp, #4]",
            "cmp {ep}, {t}",
            "bne 1b",
            "2:",
            "ldr {t}, [sp, #8]",
            "cmp {ep}, {t}",
            "beq 4f",
            "3:",
            $rept,
            $group,
            ".endr",
            "ldr {t}, [sp, #8]",
            "cmp {ep}, {t}",
            "bne 3b",
            "4:",
            "ldr {t}, [sp, #16]",
            "stm {t}!, {{r4, r5, r8, r9}}",
            "str {t}, [sp, #16]",
            "ldr {w}, [sp, #12]",
            "add {wp}, {wp}, {w}",
            "ldr {w}, [sp, #20]",
            "cmp {t}, {w}",
            "bne 5b",
            "add sp, sp, #24",
            wp = inout(reg) $wp => _,
            ep = out(reg) _,
            w = out(reg) _,
            t = out(reg) _,
            inout("r0") $inputs.0 => _,
            inout("r1") $inputs.1 => _,
            inout("r2") $inputs.2 => _,
            inout("r3") $inputs.3 => _,
            inout("r4") $inputs.4 => _,
            inout("r5") $inputs.5 => _,
            out("r8") _,
            out("r9") _,
        )
    };
}

/// `BEX_REQUANT off` of the fused row loops ([`dot4_rows_requant16`],
/// [`dot4_rows_requant16_window`]): row r's four outputs from
/// the sums in r4, r5, r8, r9, stored at `off`, `off + 4`, `off + 8`, `off + 12` bytes past the
/// quad's output base at [sp, #28]; it steps the frame's pre, multiplier and shift pointers; its
/// nudge is `(1 - 2^bits) << r >> 1` from the frame's `1 - 2^bits` at [sp, #36], its clamp
/// `SSAT #bits`. It purges the block's macros at the end, so every copy defines its own.
macro_rules! requant_macro {
    () => {
        concat!(
            ".macro BEX_REQUANT off\n",
            "ldr {t}, [sp, #16]\n",
            "ldr r0, [{t}], #4\n",
            "str {t}, [sp, #16]\n",
            "ldr {t}, [sp, #20]\n",
            "ldr r1, [{t}], #4\n",
            "str {t}, [sp, #20]\n",
            "ldr {t}, [sp, #24]\n",
            "ldrsb r2, [{t}], #1\n",
            "str {t}, [sp, #24]\n",
            "rsbs r2, r2, #0\n",
            "ldr r3, [sp, #36]\n",
            "lsls r3, r3, r2\n",
            "asrs r3, r3, #1\n",
            "lsls r0, r0, #1\n",
            "ldr {ep}, [sp, #28]\n",
            "add.w {w}, r0, r4, lsl #1\n",
            "smmlar {w}, {w}, r1, r3\n",
            "asr {w}, {w}, r2\n",
            "ssat {w}, #{bits}, {w}\n",
            "strh {w}, [{ep}, #(\\off)]\n",
            "add.w {w}, r0, r5, lsl #1\n",
            "smmlar {w}, {w}, r1, r3\n",
            "asr {w}, {w}, r2\n",
            "ssat {w}, #{bits}, {w}\n",
            "strh {w}, [{ep}, #(\\off + 4)]\n",
            "add.w {w}, r0, r8, lsl #1\n",
            "smmlar {w}, {w}, r1, r3\n",
            "asr {w}, {w}, r2\n",
            "ssat {w}, #{bits}, {w}\n",
            "strh {w}, [{ep}, #(\\off + 8)]\n",
            "add.w {w}, r0, r9, lsl #1\n",
            "smmlar {w}, {w}, r1, r3\n",
            "asr {w}, {w}, r2\n",
            "ssat {w}, #{bits}, {w}\n",
            "strh {w}, [{ep}, #(\\off + 12)]\n",
            ".endm\n",
        )
    };
}

/// One group of four columns of halfword weights for four candidates: the weight words
/// `[w[k], w[k+2]]` and `[w[k+1], w[k+3]]` as stored ([`crate::quant::wide_slot`]), each
/// against the `LDM` of the four candidates' matching lane words, into r4, r5, r8, r9: two
/// `LDR`s, two `LDM`s and eight `SMLAD`s, 12 instructions per 16 MACs (no extension).
macro_rules! group16 {
    () => {
        concat!(
            "ldr {t}, [{wp}], #4\n",
            "ldm {ep}!, {{r0, r1, r2, r3}}\n",
            "smlad r4, {t}, r0, r4\n",
            "smlad r5, {t}, r1, r5\n",
            "smlad r8, {t}, r2, r8\n",
            "smlad r9, {t}, r3, r9\n",
            group16_odd!(),
        )
    };
}

/// [`group16`] starting the sums: its first word pair with `SMUAD` (no accumulator to read).
macro_rules! group16_first {
    () => {
        concat!(
            "ldr {t}, [{wp}], #4\n",
            "ldm {ep}!, {{r0, r1, r2, r3}}\n",
            "smuad r4, {t}, r0\n",
            "smuad r5, {t}, r1\n",
            "smuad r8, {t}, r2\n",
            "smuad r9, {t}, r3\n",
            group16_odd!(),
        )
    };
}

/// The second half of [`group16`] and [`group16_first`]: the weight word `[w[k+1], w[k+3]]`
/// against the four candidates' matching lane words, accumulated.
macro_rules! group16_odd {
    () => {
        concat!(
            "ldr {w}, [{wp}], #4\n",
            "ldm {ep}!, {{r0, r1, r2, r3}}\n",
            "smlad r4, {w}, r0, r4\n",
            "smlad r5, {w}, r1, r5\n",
            "smlad r8, {w}, r2, r8\n",
            "smlad r9, {w}, r3, r9\n",
        )
    };
}

/// The assembler macros of the fused halfword row loops ([`dot4_rows_requant16`],
/// [`dot4_rows_requant16_window`]): `BEX_GROUP` is [`group16`], `BEX_FIRST` [`group16_first`]
/// (the first layer's two-group window) and `BEX_REQUANT off` ([`requant_macro`]).
macro_rules! fused_macros16 {
    () => {
        concat!(
            ".macro BEX_GROUP\n",
            group16!(),
            ".endm\n",
            ".macro BEX_FIRST\n",
            group16_first!(),
            ".endm\n",
            requant_macro!(),
        )
    };
}

/// The quad loop of the fused row loops around a `BEX_ROW off` macro the caller defines: four
/// rows with their outputs at halfwords `[0, 8, 1, 9][j] + 2 c` of the quad (bytes 0, 16, 2,
/// 18), then the quad base steps 32 bytes, until it reaches the end at [sp, #32]. At entry `{w}`
/// holds `1 - 2^bits`, stored at [sp, #36].
macro_rules! fused_quads {
    () => {
        concat!(
            "sub sp, sp, #40\n",
            "stm sp, {{r0, r1, r2, r3, r4, r5, r8, r9}}\n",
            "str {t}, [sp, #32]\n",
            "str {w}, [sp, #36]\n",
            "5:\n",
            "BEX_ROW 0\n",
            "BEX_ROW 16\n",
            "BEX_ROW 2\n",
            "BEX_ROW 18\n",
            "ldr {t}, [sp, #28]\n",
            "adds {t}, {t}, #32\n",
            "str {t}, [sp, #28]\n",
            "ldr {w}, [sp, #32]\n",
            "cmp {t}, {w}\n",
            "bne 5b\n",
            "add sp, sp, #40\n",
            ".purgem BEX_ROW\n",
            ".purgem BEX_REQUANT\n",
            ".purgem BEX_FIRST\n",
            ".purgem BEX_GROUP\n",
        )
    };
}

/// The `asm!` block of the fused row loops: the assembler macros [`fused_macros16`], `BEX_ROW
/// off` as `$row` (one row's sums into r4, r5, r8, r9, leaving the
/// weight pointer at the next row) then `BEX_REQUANT off`, and [`fused_quads`] around it; `$wp`
/// the first row's weights, `$lanes` the input lanes (`$groups` groups), `$skip` the bytes from
/// one row's window end to the next row's start, `$bits` the output width, then the rows' pre,
/// multiplier, shift and output slices (their checks are the caller's).
macro_rules! fused_asm {
    ($row:expr, $wp:expr, ($lanes:expr, $groups:expr, $skip:expr, $bits:ident), ($pre:expr, $multipliers:expr, $shifts:expr, $out:expr)) => {{
        let base = $lanes.as_ptr();
        let end = base.wrapping_add(16 * $groups);
        let out_end = $out.as_mut_ptr().wrapping_add(4 * $shifts.len());
        let nudge_base = 1 - (1i32 << $bits.clamp(8, 16));
        asm!(
            fused_macros16!(),
            ".macro BEX_ROW off",
            $row,
            "BEX_REQUANT \\off",
            ".endm",
            fused_quads!(),
            wp = inout(reg) $wp => _,
            ep = out(reg) _,
            w = inout(reg) nudge_base => _,
            t = inout(reg) out_end => _,
            bits = const $bits,
            inout("r0") base => _,
            inout("r1") 0usize => _,
            inout("r2") end => _,
            inout("r3") $skip => _,
            inout("r4") $pre.as_ptr() => _,
            inout("r5") $multipliers.as_ptr() => _,
            inout("r8") $shifts.as_ptr() => _,
            inout("r9") $out.as_mut_ptr() => _,
        )
    }};
}

/// Four rows against one input (the actor's matrix-vector products): `acc[r] = row r . x` over
/// the first `4 groups` columns, for `acc.len()` rows (a multiple of 4) of `stride` bytes, `ext`
/// holding `x` widened: per group of four columns the words `[x[k], x[k+2]]`, `[x[k+1],
/// x[k+3]]` ([`crate::quant::widen`]). Returns the columns done (0 when a precondition fails:
/// rows a positive multiple of four, the rows inside `block`, `ext` word-aligned).
///
/// Per group: one `LDRD` of the input pair, then per row `LDR`, `SXTB16`, `SMLAD`,
/// `SXTB16 ROR 8`, `SMLAD` (21 instructions per 16 MACs); rows 1 and 3 are addressed from rows
/// 0 and 2 by the stride register. The group loop's bound and the block bookkeeping wait on the
/// stack (five words), as in [`dot4_rows16`].
#[inline(always)]
pub(crate) fn dot_rows4(
    block: &[u8],
    stride: usize,
    width: usize,
    ext: &[i16],
    acc: &mut [i32],
) -> usize {
    rows4(block, stride, width, ext, acc, (false, false))
}

/// [`dot_rows4`] for halfword weights ([`crate::quant::wide_slot`]'s order, `ext`'s): rows of
/// `stride` columns of 2 bytes. Per group and row two `LDR`s of the weight words and two
/// `SMLAD`s, no extension (17 instructions per 16 MACs).
#[inline(always)]
pub(crate) fn dot_rows4_16(
    block: &[u8],
    stride: usize,
    width: usize,
    ext: &[i16],
    acc: &mut [i32],
) -> usize {
    rows4(block, stride, width, ext, acc, (true, false))
}

/// One row of halfword weights (`block`'s first `stride` columns) against one input, through
/// [`dot_rows4_16`]'s loop with a row step of 0: all four of `acc` get the row's sum (the rows of
/// the actor's wide layers past a multiple of four). Returns the columns done, as it does.
#[inline(always)]
pub(crate) fn dot_row16(
    block: &[u8],
    stride: usize,
    width: usize,
    ext: &[i16],
    acc: &mut [i32; 4],
) -> usize {
    rows4(block, stride, width, ext, acc, (true, true))
}

/// One group of four columns of rows `{r}` (accumulator `$lo`) and `{r} + stride` (`$hi`) in
/// [`rows4`]'s loop: int8 weights extended by `SXTB16`, or halfword weights as they are.
macro_rules! rows4_group {
    (int8, $r:literal, $lo:literal, $hi:literal) => {
        concat!(
            "ldr r2, [{",
            $r,
            "}, {s}]\n",
            "sxtb16 r3, r2\n",
            "smlad ",
            $hi,
            ", r3, r0, ",
            $hi,
            "\n",
            "sxtb16 r2, r2, ror #8\n",
            "smlad ",
            $hi,
            ", r2, r1, ",
            $hi,
            "\n",
            "ldr r2, [{",
            $r,
            "}], #4\n",
            "sxtb16 r3, r2\n",
            "smlad ",
            $lo,
            ", r3, r0, ",
            $lo,
            "\n",
            "sxtb16 r2, r2, ror #8\n",
            "smlad ",
            $lo,
            ", r2, r1, ",
            $lo,
            "\n",
        )
    };
    (wide, $r:literal, $lo:literal, $hi:literal) => {
        concat!(
            "ldr r2, [{",
            $r,
            "}, {s}]\n",
            "ldr r3, [{",
            $r,
            "}], #4\n",
            "smlad ",
            $hi,
            ", r2, r0, ",
            $hi,
            "\n",
            "smlad ",
            $lo,
            ", r3, r0, ",
            $lo,
            "\n",
            "ldr r2, [{",
            $r,
            "}, {s}]\n",
            "ldr r3, [{",
            $r,
            "}], #4\n",
            "smlad ",
            $hi,
            ", r2, r1, ",
            $hi,
            "\n",
            "smlad ",
            $lo,
            ", r3, r1, ",
            $lo,
            "\n",
        )
    };
}

/// The block loop of [`rows4`] around its group (`int8` or `wide`): per block of four rows the
/// sums zeroed, the groups until the input pointer reaches [sp, #4], the four sums stored to
/// `acc` (pointer at [sp, #8]), the row pointer stepped by [sp, #12], until `acc` reaches
/// [sp, #16].
macro_rules! rows4_asm {
    ($kind:ident, $p:expr, $s:expr, $inputs:expr) => {
        asm!(
            "sub sp, sp, #20",
            "stm sp, {{r0, r1, r2, r3, r4}}",
            "5:",
            "movs r4, #0",
            "movs r5, #0",
            "mov.w r8, #0",
            "mov.w r9, #0",
            "ldr {xp}, [sp]",
            "add {q}, {p}, {s}, lsl #1",
            "1:",
            "ldrd r0, r1, [{xp}], #8",
            rows4_group!($kind, "p", "r4", "r5"),
            rows4_group!($kind, "q", "r8", "r9"),
            "ldr r2, [sp, #4]",
            "cmp {xp}, r2",
            "bne 1b",
            "ldr r2, [sp, #8]",
            "stm r2!, {{r4, r5, r8, r9}}",
            "str r2, [sp, #8]",
            "ldr r3, [sp, #12]",
            "add {p}, {p}, r3",
            "ldr r3, [sp, #16]",
            "cmp r2, r3",
            "bne 5b",
            "add sp, sp, #20",
            p = inout(reg) $p => _,
            q = out(reg) _,
            s = in(reg) $s,
            xp = out(reg) _,
            inout("r0") $inputs.0 => _,
            inout("r1") $inputs.1 => _,
            inout("r2") $inputs.2 => _,
            inout("r3") $inputs.3 => _,
            inout("r4") $inputs.4 => _,
            out("r5") _,
            out("r8") _,
            out("r9") _,
        )
    };
}

/// [`dot_rows4`] (`wide` false: int8 rows of `stride` bytes), [`dot_rows4_16`] (`wide`:
/// halfword rows of `2 stride` bytes) and [`dot_row16`] (`repeat`: every row is the first):
/// one copy of the checks and both loops.
#[inline(never)]
fn rows4(
    block: &[u8],
    stride: usize,
    width: usize,
    ext: &[i16],
    acc: &mut [i32],
    (wide, repeat): (bool, bool),
) -> usize {
    let rows = acc.len();
    let size = if wide { 2 } else { 1 };
    let groups = (width / 4).min(ext.len() / 4);
    let bytes = if repeat { 0 } else { size * stride };
    let fits = groups > 0
        && ext.as_ptr() as usize % 4 == 0
        && rows > 0
        && rows % 4 == 0
        && 4 * groups <= stride
        && (rows - 1)
            .checked_mul(bytes)
            .and_then(|x| x.checked_add(4 * size * groups))
            .is_some_and(|end| end <= block.len());
    if !fits {
        return 0;
    }
    let ext_end = ext.as_ptr().wrapping_add(4 * groups);
    // From one block's row 0 (or 2) after its groups to the next block's (wrapping: a repeated
    // row has one block, after which the step is not used).
    let skip = (4 * bytes).wrapping_sub(4 * size * groups);
    let acc_end = acc.as_mut_ptr().wrapping_add(rows);
    let inputs = (ext.as_ptr(), ext_end, acc.as_mut_ptr(), skip, acc_end);
    // SAFETY: block b reads bytes `4b bytes + j bytes .. + 4 size groups` (j < 4; `bytes` is the
    // row step, 0 for a repeated row) of `block`,
    // inside it (checked above; LDR, any alignment), and the first `8 groups` bytes of `ext`
    // (LDRD, word-aligned: checked above); it writes `acc[4b..4b + 4]` (STM, `i32`s are
    // word-aligned) for each of the `rows / 4 >= 1` blocks, and 20 bytes below the stack
    // pointer, released before it ends. Registers: r0-r5, r8, r9 are declared clobbered (r0-r4
    // carry inputs stored to the frame at entry), the allocated ones consumed or (the stride)
    // only read; flags are not declared preserved.
    unsafe {
        if wide {
            rows4_asm!(wide, block.as_ptr(), bytes, inputs)
        } else {
            rows4_asm!(int8, block.as_ptr(), bytes, inputs)
        }
    };
    4 * groups
}

/// [`crate::quant::dot4_rows16`] fused with [`crate::quant::FastRow`]'s requantisation, for the
/// ensemble's hidden layers past the first (halfword weights, stored as
/// [`crate::quant::wide_slot`] orders them) whose every row is in its domain
/// ([`crate::weights::QLayer`]'s `all_rows_fast`) and whose outputs are `BITS` wide: row `r`'s
/// four sums `a_c` become `ssat_BITS(SMMLAR(2 pre_r + 2 a_c, M_r, nudge_r) >> right_r)`, stored
/// straight into `out` in the [`crate::quant::lane`] layout, so accumulators never go through
/// memory. The saturation width is an immediate, so each `BITS` is its own copy of the code: the
/// controller instantiates only [`crate::weights::ENSEMBLE_ACTIVATION_BITS`], the exporter's
/// width.
///
/// The rows of `block` are `stride` columns of 2 bytes each, taken whole; `pre` holds the rows'
/// biases as 4 little-endian bytes, `multipliers` the Q31 multipliers likewise, `shifts` the
/// shift bytes (-20..=-1); `out` gets 16 halfwords per four rows, each row's outputs at constant
/// offsets. Per group of four columns [`group16`] (12 instructions per 16 MACs), four groups per
/// loop trip (eight cost 0.7 KiB of a 32 KiB firmware for 3 instructions per 128 MACs). Returns
/// false, doing nothing, when a precondition fails (the caller then takes the portable path):
/// rows a positive multiple of 4, `stride` a positive multiple of 16, every slice long enough,
/// `lanes` word-aligned.
///
/// Frame (40 bytes below the stack pointer): lanes base, (unused), lanes end, (unused), the
/// pre, multiplier and shift pointers, the current quad's output base, the output end and
/// `1 - 2^BITS` (the nudge's base).
#[allow(clippy::too_many_arguments)]
#[inline(never)]
pub(crate) fn dot4_rows_requant16<const BITS: u32>(
    block: &[u8],
    stride: usize,
    lanes: &[i16],
    pre: &[u8],
    multipliers: &[u8],
    shifts: &[u8],
    out: &mut [i16],
) -> bool {
    let rows = shifts.len();
    let groups = stride / 4;
    let fits = (8..=16).contains(&BITS)
        && rows > 0
        && rows % 4 == 0
        && stride > 0
        && stride % 16 == 0
        && 16 * groups <= lanes.len()
        && pre.len() >= 4 * rows
        && multipliers.len() >= 4 * rows
        && out.len() >= 4 * rows
        && rows
            .checked_mul(2 * stride)
            .is_some_and(|end| end <= block.len());
    if !fits || lanes.as_ptr() as usize % 4 != 0 {
        return false;
    }
    // SAFETY: row r reads bytes `2 r stride .. 2 (r + 1) stride` of `block` (inside it, checked
    // above; LDR, any alignment), the first `32 groups <= 2 lanes.len()` bytes of `lanes` (LDM,
    // word-aligned: checked above), `pre[4r..4r + 4]`, `multipliers[4r..4r + 4]` (LDR) and
    // `shifts[r]`, all in bounds (checked above), and writes the 4 halfwords of row r inside
    // `out[..4 rows]` (STRH at 0-30 bytes from its quad's base, which steps 32 bytes per four
    // rows). The frame is 40 bytes below the stack pointer, released before the block ends.
    // Registers: r0-r5, r8, r9 are declared clobbered (they carry the inputs stored to the frame
    // at entry), the four allocated ones consumed; flags are not declared preserved. The
    // assembler macros are purged at the end, so every copy of the block defines its own.
    unsafe {
        fused_asm!(
            concat!(
                "movs r4, #0\n",
                "movs r5, #0\n",
                "mov.w r8, #0\n",
                "mov.w r9, #0\n",
                "ldr {ep}, [sp]\n",
                "3:\n",
                ".rept 4\n",
                "BEX_GROUP\n",
                ".endr\n",
                "ldr {t}, [sp, #8]\n",
                "cmp {ep}, {t}\n",
                "bne 3b\n",
            ),
            block.as_ptr(),
            (lanes, groups, 0usize, BITS),
            (pre, multipliers, shifts, out)
        )
    };
    true
}

/// [`dot4_rows_requant16`] for the ensemble's first layer with halfword weights (format 6): the
/// window of its rows' columns `start..start + 8` (two whole groups of four in the lanes'
/// order, [`crate::quant::wide_slot`]; `start` a multiple of four), `pre` each row's `bias +
/// state part` in RAM as `i32`s ([`crate::mlp`]'s `fold_state_part`), the rest as there: row
/// `r`'s four sums `a_c` become `ssat_BITS(SMMLAR(2 pre_r + 2 a_c, M_r, nudge_r) >> right_r)`,
/// stored into `out` in the [`crate::quant::lane`] layout. Per row [`group16`] twice, the first
/// starting the sums with `SMUAD` (24 instructions per 32 MACs, no extension, against the int8
/// window's 26 of format 5's int8 kernel). Returns false, doing nothing, when a precondition
/// fails (the caller then takes the portable path): rows a positive multiple of 4, `start` a
/// multiple of 4 with the window inside `stride` columns, every slice long enough, `lanes`
/// word-aligned and holding the window's two groups.
///
/// Frame (40 bytes below the stack pointer): lanes base, (unused), lanes end, bytes from one
/// row's window end to the next row's start, the pre, multiplier and shift pointers, the current
/// quad's output base, the output end and `1 - 2^BITS` (the nudge's base).
#[allow(clippy::too_many_arguments)]
#[inline(never)]
pub(crate) fn dot4_rows_requant16_window<const BITS: u32>(
    block: &[u8],
    stride: usize,
    start: usize,
    lanes: &[i16],
    pre: &[i32],
    multipliers: &[u8],
    shifts: &[u8],
    out: &mut [i16],
) -> bool {
    const GROUPS: usize = 2;
    let rows = shifts.len();
    let fits = (8..=16).contains(&BITS)
        && rows > 0
        && rows % 4 == 0
        && start % 4 == 0
        && start + 4 * GROUPS <= stride
        && 16 * GROUPS <= lanes.len()
        && pre.len() >= rows
        && multipliers.len() >= 4 * rows
        && out.len() >= 4 * rows
        && (rows - 1)
            .checked_mul(2 * stride)
            .and_then(|x| x.checked_add(2 * start + 8 * GROUPS))
            .is_some_and(|end| end <= block.len());
    if !fits || lanes.as_ptr() as usize % 4 != 0 {
        return false;
    }
    let skip = 2 * stride - 8 * GROUPS;
    // SAFETY: row r reads bytes `2 (start + r stride) .. + 8 groups` of `block` (inside it,
    // checked above; LDR, any alignment), the first `32 groups <= 2 lanes.len()` bytes of
    // `lanes` (LDM, word-aligned: checked above), `pre[r]` (its 4 bytes, LDR), `multipliers[4r..4r
    // + 4]` (LDR) and `shifts[r]`, all in bounds (checked above), and writes the 4 halfwords of
    // row r inside `out[..4 rows]` (STRH at 0-30 bytes from its quad's base, which steps 32 bytes
    // per four rows). The frame is 40 bytes below the stack pointer, released before the block
    // ends. Registers: r0-r5, r8, r9 are declared clobbered (they carry the inputs stored to the
    // frame at entry), the four allocated ones consumed; flags are not declared preserved. The
    // assembler macros are purged at the end, so every copy of the block defines its own.
    unsafe {
        fused_asm!(
            concat!(
                "ldr {ep}, [sp]\n",
                "BEX_FIRST\n",
                "BEX_GROUP\n",
                "ldr {t}, [sp, #12]\n",
                "add {wp}, {wp}, {t}\n",
            ),
            block.as_ptr().wrapping_add(2 * start),
            (lanes, GROUPS, skip, BITS),
            (pre, multipliers, shifts, out)
        )
    };
    true
}

/// [`crate::quant::dot4_rows16`] on the DSP: `acc[r] = row r . x_c` for the four candidates of
/// `lanes`, over the first `4 (width / 4)` columns of `acc.len()` rows of `stride` halfword
/// columns, in one block (single groups first, then four per trip; per group
/// [`group16`]). Returns the columns done (0, doing nothing, when `lanes` is not word-aligned,
/// the rows do not fit in `block`, there are none or `width > stride`).
#[inline(always)]
pub(crate) fn dot4_rows16(
    block: &[u8],
    stride: usize,
    width: usize,
    lanes: &[i16],
    acc: &mut [[i32; 4]],
) -> usize {
    let rows = acc.len();
    let groups = (width / 4).min(lanes.len() / 16);
    let fits = rows > 0
        && groups > 0
        && width <= stride
        && (rows - 1)
            .checked_mul(2 * stride)
            .and_then(|x| x.checked_add(8 * groups))
            .is_some_and(|end| end <= block.len());
    if !fits || lanes.as_ptr() as usize % 4 != 0 {
        return 0;
    }
    let base = lanes.as_ptr();
    let mid = base.wrapping_add(16 * (groups % 4));
    let end = base.wrapping_add(16 * groups);
    let skip = 2 * stride - 8 * groups;
    let acc_end = acc.as_mut_ptr().wrapping_add(rows);
    // SAFETY: row r reads bytes `2 r stride .. 2 r stride + 8 groups` of `block` (inside it,
    // checked above; LDR, any alignment) and the first `32 groups <= 2 lanes.len()` bytes of
    // `lanes` (LDM, word-aligned: checked above); it writes `acc[r]` (16 bytes, STM, `[i32; 4]`
    // is word-aligned) for each of the `rows >= 1` rows and 24 bytes below the stack pointer,
    // popped before it ends. Registers: r0-r5, r8, r9 are declared clobbered (r0-r5 carry the
    // inputs pushed at entry), the four allocated ones consumed; flags are not declared
    // preserved.
    unsafe {
        dot4_rows_asm!(
            group16!(),
            ".rept 4",
            block.as_ptr(),
            (base, mid, end, skip, acc.as_mut_ptr(), acc_end)
        )
    };
    4 * groups
}
