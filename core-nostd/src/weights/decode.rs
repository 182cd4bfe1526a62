//! The payload's postcard decoder, written out for the one type it reads.
//!
//! Owns the reading of [`Payload`]'s bytes: it accepts and returns exactly what
//! `postcard::take_from_bytes::<Payload>` does (the test below decodes files and mutations of
//! them both ways), without serde's generic visitors, which were 3 KiB of a 32 KiB controller
//! firmware. The encoding is postcard's: unsigned integers wider than a byte as varints (7 bits
//! per byte, low first, at most `ceil(bits / 7)` bytes, no bits past the type's in the last),
//! lengths as `usize` varints, `u8`/`i8` as one byte, `f32` as 4 little-endian bytes, byte
//! strings and strings as a length then the bytes (borrowed, strings checked for UTF-8), structs
//! as their fields in order, `Option` as a 0/1 byte, enums as a `u32` varint variant index,
//! sequences as a length then the elements. The writer stays serde's (`crate::export`), so a
//! field added to [`Payload`] must be added here too, which the test catches. A version 3
//! payload is the same without the ensemble's state residual (its shift then reads as 0 and
//! its block as empty), a version 2 one also without the layers' and heads' `weight_bits`
//! bytes, which then read as 8. A payload before version 5 has no selection `sampler`, which
//! then reads as [`Sampler::InverseCdf`] (the only one those files knew).

use super::{F32s, I32s, InputQuant, MAX_HIDDEN_LAYERS, Payload, QActor, QEnsemble, QHead, QLayer};
use crate::select::{Normalisation, Sampler, SelectionParams, SelectionRule};

/// The payload of a file of format `version` (2 to 5) and the bytes after it, or `None` for
/// any input postcard rejects.
pub(super) fn payload(bytes: &[u8], version: u16) -> Option<(Payload<'_>, &[u8])> {
    let mut r = Reader(bytes, version);
    let p = Payload {
        task: r.str()?,
        obs_dim: r.u16()?,
        action_dim: r.u16()?,
        selection: r.selection()?,
        obs_mean: r.f32s()?,
        obs_std: r.f32s()?,
        delta_mean: r.f32s()?,
        delta_std: r.f32s()?,
        action_scale: r.f32s()?,
        action_bias: r.f32s()?,
        actor: QActor {
            input: r.input()?,
            input_bits: r.byte()?,
            trunk: r.layers()?,
            mean: r.head()?,
            log_std: r.head()?,
        },
        ensemble: if r.flag()? {
            Some(QEnsemble {
                members: r.byte()?,
                input: r.input()?,
                input_bits: r.byte()?,
                action_shift: r.bytes()?,
                state_residual_shift: if version >= 4 { r.byte()? } else { 0 },
                state_residual: if version >= 4 { r.bytes()? } else { &[] },
                hidden: r.layers()?,
                output: r.head()?,
            })
        } else {
            None
        },
    };
    Some((p, r.0))
}

/// The bytes not read yet. Struct literals evaluate their fields in the order written, which is
/// the order postcard writes them.
/// The format version: from 3 on, layers and heads carry their weight width.
struct Reader<'a>(&'a [u8], u16);

impl<'a> Reader<'a> {
    fn byte(&mut self) -> Option<u8> {
        let (&b, rest) = self.0.split_first()?;
        self.0 = rest;
        Some(b)
    }

    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let head = self.0.get(..n)?;
        self.0 = self.0.get(n..)?;
        Some(head)
    }

    /// A varint of a `bits`-bit unsigned integer, as postcard reads it. This and [`Self::bytes`]
    /// stay out of line: inlined, every field would get its own unrolled copy.
    #[inline(never)]
    fn varint(&mut self, bits: u32) -> Option<u64> {
        let max_bytes = bits.div_ceil(7);
        let last_max = (1u64 << (bits % 7)) - 1;
        let mut out = 0u64;
        for i in 0..max_bytes {
            let b = self.byte()?;
            out |= u64::from(b & 0x7F) << (7 * i);
            if b & 0x80 == 0 {
                return (i + 1 < max_bytes || u64::from(b) <= last_max).then_some(out);
            }
        }
        None
    }

    fn u16(&mut self) -> Option<u16> {
        u16::try_from(self.varint(u16::BITS)?).ok()
    }

    /// A length: postcard reads `usize`, so 5 bytes at most on the Cortex-M4 and 10 on a 64-bit
    /// host; lengths past the input fail either way.
    fn len(&mut self) -> Option<usize> {
        usize::try_from(self.varint(usize::BITS)?).ok()
    }

    fn f32(&mut self) -> Option<f32> {
        Some(f32::from_le_bytes(self.take(4)?.try_into().ok()?))
    }

    #[inline(never)]
    fn bytes(&mut self) -> Option<&'a [u8]> {
        let n = self.len()?;
        self.take(n)
    }

    fn str(&mut self) -> Option<&'a str> {
        core::str::from_utf8(self.bytes()?).ok()
    }

    fn f32s(&mut self) -> Option<F32s<'a>> {
        Some(F32s(self.bytes()?))
    }

    fn i32s(&mut self) -> Option<I32s<'a>> {
        Some(I32s(self.bytes()?))
    }

    /// An `Option`'s tag.
    fn flag(&mut self) -> Option<bool> {
        match self.byte()? {
            0 => Some(false),
            1 => Some(true),
            _ => None,
        }
    }

    /// An enum's variant index, below `count`.
    fn variant(&mut self, count: u64) -> Option<u64> {
        self.varint(u32::BITS).filter(|&v| v < count)
    }

    fn selection(&mut self) -> Option<SelectionParams> {
        Some(SelectionParams {
            candidates: self.u16()?,
            draws: self.u16()?,
            temperature: self.f32()?,
            normalisation: match self.variant(3)? {
                0 => Normalisation::MinMax,
                1 => Normalisation::ZScore,
                _ => Normalisation::None,
            },
            rule: match self.variant(2)? {
                0 => SelectionRule::Paper,
                _ => SelectionRule::Authors,
            },
            mix: self.f32()?,
            sampler: if self.1 >= 5 {
                match self.variant(2)? {
                    0 => Sampler::InverseCdf,
                    _ => Sampler::Gumbel,
                }
            } else {
                Sampler::InverseCdf
            },
        })
    }

    fn input(&mut self) -> Option<InputQuant<'a>> {
        Some(InputQuant {
            offset: self.f32s()?,
            gain: self.f32s()?,
        })
    }

    fn layers(&mut self) -> Option<heapless::Vec<QLayer<'a>, MAX_HIDDEN_LAYERS>> {
        let mut layers = heapless::Vec::new();
        for _ in 0..self.len()? {
            let layer = QLayer {
                in_dim: self.u16()?,
                out_dim: self.u16()?,
                weights: self.bytes()?,
                bias: self.i32s()?,
                multiplier: self.i32s()?,
                shift: self.bytes()?,
                output_bits: self.byte()?,
                weight_bits: self.weight_bits()?,
            };
            layers.push(layer).ok()?;
        }
        Some(layers)
    }

    fn head(&mut self) -> Option<QHead<'a>> {
        Some(QHead {
            in_dim: self.u16()?,
            out_dim: self.u16()?,
            weights: self.bytes()?,
            bias: self.i32s()?,
            scale: self.f32s()?,
            weight_bits: self.weight_bits()?,
        })
    }

    /// A layer's or head's weight width: its byte from version 3 on, int8 before.
    fn weight_bits(&mut self) -> Option<u8> {
        if self.1 >= 3 { self.byte() } else { Some(8) }
    }
}

#[cfg(all(test, feature = "std"))]
mod tests {
    use super::*;
    use crate::Rng;
    use crate::export::{FloatActor, FloatEnsemble, ModelSpec, build};
    use crate::weights::HEADER_LEN;
    use std::format;
    use std::string::String;
    use std::vec::Vec;

    /// A decoder's verdict: the payload as its `Debug` text and the bytes left after it.
    type Verdict = Option<(String, usize)>;

    /// Both decoders' verdicts.
    fn both(bytes: &[u8]) -> (Verdict, Verdict) {
        let ours = payload(bytes, crate::weights::FORMAT_VERSION)
            .map(|(p, rest)| (format!("{p:?}"), rest.len()));
        let theirs = postcard::take_from_bytes::<Payload<'_>>(bytes)
            .ok()
            .map(|(p, rest)| (format!("{p:?}"), rest.len()));
        (ours, theirs)
    }

    fn payloads() -> Vec<Vec<u8>> {
        let golden = include_bytes!("../../tests/fixtures/golden.bexq");
        let mut files = std::vec![golden.to_vec()];
        let mut rng = Rng::new(11);
        for (members, rule, sampler) in [
            (0, SelectionRule::Paper, Sampler::InverseCdf),
            (3, SelectionRule::Authors, Sampler::Gumbel),
        ] {
            let (d, a) = (5, 2);
            let actor = FloatActor::random(d, &[8, 8, 8], a, &mut rng);
            let ensemble = FloatEnsemble::random(members.max(1), d, &[8], a, &mut rng);
            let calibration: Vec<f32> = (0..32 * d).map(|_| rng.normal()).collect();
            let selection = SelectionParams {
                candidates: 300,
                normalisation: Normalisation::ZScore,
                rule,
                sampler,
                ..SelectionParams::default()
            };
            let ensemble = (members > 0).then_some(&ensemble);
            let spec = ModelSpec::unit("décodé", &actor, ensemble, selection, &calibration);
            files.push(build(&spec).unwrap().bytes);
        }
        files.iter().map(|f| f[HEADER_LEN..].to_vec()).collect()
    }

    #[test]
    fn decodes_every_payload_as_postcard_does() {
        for p in payloads() {
            let (ours, theirs) = both(&p);
            assert!(ours.is_some(), "a written payload decodes");
            assert_eq!(ours, theirs);
        }
    }

    #[test]
    fn rejects_and_accepts_the_mutations_postcard_does() {
        let mut rng = Rng::new(12);
        let mut accepted = 0;
        for p in payloads() {
            for trial in 0..4000 {
                let mut m = p.clone();
                match trial % 4 {
                    // Flip bytes near the front, where the varints and tags are.
                    0 => {
                        let at = rng.next_u32() as usize % m.len().min(64);
                        m[at] = rng.next_u32() as u8;
                    }
                    1 => {
                        let at = rng.next_u32() as usize % m.len();
                        m[at] ^= 1 << (rng.next_u32() % 8);
                    }
                    2 => m.truncate(rng.next_u32() as usize % m.len()),
                    _ => {
                        let at = rng.next_u32() as usize % m.len().min(64);
                        m.insert(at, [0x80, 0x00, 0x01, 0xFF][trial / 4 % 4]);
                    }
                }
                let (ours, theirs) = both(&m);
                accepted += usize::from(ours.is_some());
                assert_eq!(ours, theirs, "trial {trial}");
            }
        }
        // Both outcomes are exercised, not only rejection.
        assert!(accepted > 1000, "{accepted} mutations decoded");
    }

    #[test]
    #[cfg(target_pointer_width = "64")]
    fn varints_follow_postcards_limits() {
        let read = |bytes: &[u8]| Reader(bytes, 4).u16();
        assert_eq!(read(&[0x05]), Some(5));
        assert_eq!(read(&[0x80, 0x01]), Some(128));
        assert_eq!(read(&[0xFF, 0xFF, 0x03]), Some(u16::MAX));
        assert_eq!(read(&[0xFF, 0xFF, 0x04]), None, "bits past u16");
        assert_eq!(read(&[0x80, 0x80, 0x80, 0x00]), None, "too long");
        assert_eq!(read(&[0x80]), None, "truncated");
        // A usize's last byte: at most 1 bit on a 64-bit host (10 bytes), 4 bits on the target.
        let mut long = [0xFF; 10];
        long[9] = 0x01;
        assert_eq!(Reader(&long, 4).len(), Some(usize::MAX), "on a 64-bit host");
        long[9] = 0x02;
        assert_eq!(Reader(&long, 4).len(), None, "bits past usize");
    }
}
