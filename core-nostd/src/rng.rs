//! A small, fast, seedable PRNG and Gaussian sampling.
//!
//! Owns the random numbers of the on-robot core (candidate noise `eps_n`, the `S` draws of
//! bounded selection) and of the trainer's bounded exploration, so both draw from the same
//! generator. The generator is xoshiro128++ (Blackman and Vigna): four 32-bit words of state,
//! a handful of 32-bit operations per number, which is the cheapest good generator on a
//! Cortex-M4 (no 64-bit multiply). It is not cryptographic and must never be used as such.
//!
//! Everything here is integer or IEEE single-precision arithmetic plus `libm`, so a given seed
//! gives the same numbers, bit for bit, on the host and on the target.

/// xoshiro128++ generator. Copy it to fork a stream; export it with [`Rng::state`].
#[derive(Clone, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Rng {
    s: [u32; 4],
}

/// SplitMix64, the seeding function the xoshiro authors recommend: it spreads any `u64`
/// (including 0) over the whole state, so nearby seeds give unrelated streams.
fn splitmix64(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Rng {
    /// A generator seeded from any `u64`.
    pub fn new(seed: u64) -> Self {
        let mut x = seed;
        let a = splitmix64(&mut x);
        let b = splitmix64(&mut x);
        // SplitMix64 is a bijection of its counter, so two consecutive outputs are never both
        // zero: the all-zero state (a fixed point of xoshiro) cannot arise.
        Self {
            s: [a as u32, (a >> 32) as u32, b as u32, (b >> 32) as u32],
        }
    }

    /// The full generator state, for checkpoints. [`Rng::from_state`] restores it exactly.
    pub fn state(&self) -> [u64; 2] {
        [
            u64::from(self.s[0]) | (u64::from(self.s[1]) << 32),
            u64::from(self.s[2]) | (u64::from(self.s[3]) << 32),
        ]
    }

    /// Restores a state saved with [`Rng::state`]. `None` for the all-zero state, which is not
    /// a valid xoshiro state (the generator would output zeros forever) and which `state()`
    /// never returns.
    pub fn from_state(state: [u64; 2]) -> Option<Self> {
        if state == [0, 0] {
            return None;
        }
        Some(Self {
            s: [
                state[0] as u32,
                (state[0] >> 32) as u32,
                state[1] as u32,
                (state[1] >> 32) as u32,
            ],
        })
    }

    /// The next 32 uniformly distributed bits.
    pub fn next_u32(&mut self) -> u32 {
        let s = &mut self.s;
        let result = s[0].wrapping_add(s[3]).rotate_left(7).wrapping_add(s[0]);
        let t = s[1] << 9;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(11);
        result
    }

    /// Uniform on `[0, 1)`, with the 24 bits an `f32` mantissa holds (every value is exact).
    pub fn uniform(&mut self) -> f32 {
        (self.next_u32() >> 8) as f32 * (1.0 / 16_777_216.0)
    }

    /// Uniform integer in `0..n` (`n > 0`), by Lemire's multiply-shift; the bias is below
    /// `n / 2^32`, far under anything a control loop could notice. Returns 0 when `n == 0`.
    pub fn below(&mut self, n: u32) -> u32 {
        ((u64::from(self.next_u32()) * u64::from(n)) >> 32) as u32
    }

    /// Standard normal sample, by Marsaglia's polar method: single-precision `ln` and `sqrt`
    /// only (no trigonometry, whose `libm` kernels run in double precision, which a Cortex-M4F
    /// emulates in software). One of each accepted pair is returned, so the state holds no
    /// cached spare and [`Rng::state`] is complete; a pair is accepted with probability pi/4.
    #[inline(never)]
    pub fn normal(&mut self) -> f32 {
        loop {
            let u = 2.0 * self.uniform() - 1.0;
            let v = 2.0 * self.uniform() - 1.0;
            let s = u * u + v * v;
            if s > 0.0 && s < 1.0 {
                return u * crate::math::sqrt(-2.0 * crate::math::ln(s) / s);
            }
        }
    }

    /// Fills `out` with independent standard normal samples.
    pub fn fill_normal(&mut self, out: &mut [f32]) {
        for x in out {
            *x = self.normal();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_gives_same_stream_and_different_seeds_differ() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        let mut c = Rng::new(8);
        let xs: [u32; 8] = core::array::from_fn(|_| a.next_u32());
        let ys: [u32; 8] = core::array::from_fn(|_| b.next_u32());
        let zs: [u32; 8] = core::array::from_fn(|_| c.next_u32());
        assert_eq!(xs, ys);
        assert_ne!(xs, zs);
    }

    #[test]
    fn state_round_trip_resumes_the_stream() {
        let mut a = Rng::new(42);
        a.next_u32();
        let mut b = Rng::from_state(a.state()).unwrap();
        for _ in 0..100 {
            assert_eq!(a.next_u32(), b.next_u32());
        }
        assert!(Rng::from_state([0, 0]).is_none());
    }

    #[test]
    fn zero_seed_is_a_valid_stream() {
        let mut r = Rng::new(0);
        assert!((0..16).any(|_| r.next_u32() != 0));
    }

    #[test]
    fn uniform_stays_in_unit_interval_with_mean_one_half() {
        let mut r = Rng::new(1);
        let n = 100_000;
        let mut sum = 0.0f64;
        for _ in 0..n {
            let u = r.uniform();
            assert!((0.0..1.0).contains(&u));
            sum += f64::from(u);
        }
        // Standard error of the mean is 1/sqrt(12 n) ~ 0.0009; 5 sigma.
        assert!((sum / f64::from(n) - 0.5).abs() < 0.0046);
    }

    #[test]
    fn normal_has_zero_mean_and_unit_variance() {
        let mut r = Rng::new(2);
        let n = 100_000;
        let (mut s1, mut s2) = (0.0f64, 0.0f64);
        for _ in 0..n {
            let x = f64::from(r.normal());
            assert!(x.is_finite());
            s1 += x;
            s2 += x * x;
        }
        let mean = s1 / f64::from(n);
        let var = s2 / f64::from(n) - mean * mean;
        // Standard errors: 1/sqrt(n) ~ 0.0032 for the mean, sqrt(2/n) ~ 0.0045 for the variance.
        assert!(mean.abs() < 0.016, "mean {mean}");
        assert!((var - 1.0).abs() < 0.023, "variance {var}");
    }

    #[test]
    fn below_covers_its_range_uniformly() {
        let mut r = Rng::new(3);
        let mut counts = [0u32; 7];
        for _ in 0..70_000 {
            counts[r.below(7) as usize] += 1;
        }
        // Each count ~ Binomial(70000, 1/7): mean 10000, sd ~ 93.
        assert!(
            counts.iter().all(|&c| (c as i32 - 10_000).abs() < 500),
            "{counts:?}"
        );
    }
}
