//! Seeded random streams. Every stochastic model draws from one of these so that the same
//! seed gives the same run, bit for bit.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// A PCG64 stream with a buffer of single random bits (the void walk needs one per step).
#[derive(Clone, Debug)]
pub struct Stream {
    rng: Pcg64,
    bits: u64,
    nbits: u32,
    seed: u64,
    /// Generator calls so far (with `bits`/`nbits`, restores the stream from its seed).
    draws: u64,
}

/// Where a [`Stream`] is: its seed, generator calls so far and the unused coin bits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StreamState {
    pub seed: u64,
    pub draws: u64,
    pub bits: u64,
    pub nbits: u32,
}

impl Stream {
    pub fn new(seed: u64) -> Self {
        Stream { rng: Pcg64::seed_from_u64(seed), bits: 0, nbits: 0, seed, draws: 0 }
    }

    pub fn state(&self) -> StreamState {
        StreamState { seed: self.seed, draws: self.draws, bits: self.bits, nbits: self.nbits }
    }

    /// The stream at `s`: seeded afresh and advanced past its draws (exact, O(log draws)).
    pub fn from_state(s: StreamState) -> Self {
        let mut out = Stream::new(s.seed);
        out.rng.advance(s.draws as u128);
        out.draws = s.draws;
        out.bits = s.bits;
        out.nbits = s.nbits.min(64);
        out
    }

    #[inline]
    fn next(&mut self) -> u64 {
        self.draws += 1;
        self.rng.next_u64()
    }

    /// One fair coin flip; 64 flips per generator call.
    #[inline]
    pub fn coin(&mut self) -> bool {
        if self.nbits == 0 {
            self.bits = self.next();
            self.nbits = 64;
        }
        let b = self.bits & 1 == 1;
        self.bits >>= 1;
        self.nbits -= 1;
        b
    }

    /// Uniform integer in `0..n` (n > 0), by Lemire's nearly-divisionless method.
    #[inline]
    pub fn below(&mut self, n: u64) -> u64 {
        debug_assert!(n > 0);
        loop {
            let m = (self.next() as u128) * (n as u128);
            let lo = m as u64;
            if lo >= n.wrapping_neg() % n {
                return (m >> 64) as u64;
            }
        }
    }

    /// Uniform double in [0, 1) with 53 random bits.
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        (self.next() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// A pair of independent standard normal deviates (Box–Muller).
    #[inline]
    pub fn normal_pair(&mut self) -> (f64, f64) {
        let u = 1.0 - self.uniform(); // (0, 1]: keeps the log finite
        let r = (-2.0 * u.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * self.uniform()).sin_cos();
        (r * c, r * s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream() {
        let (mut a, mut b) = (Stream::new(7), Stream::new(7));
        for _ in 0..1000 {
            assert_eq!(a.coin(), b.coin());
            assert_eq!(a.below(13), b.below(13));
        }
    }

    #[test]
    fn restored_stream_continues_exactly() {
        let mut a = Stream::new(11);
        for _ in 0..77 {
            a.coin();
            a.below(9);
        }
        a.uniform();
        let mut b = Stream::from_state(a.state());
        for _ in 0..500 {
            assert_eq!(a.coin(), b.coin());
            assert_eq!(a.uniform(), b.uniform());
        }
    }

    #[test]
    fn coin_and_below_are_fair() {
        // 4 sigma bounds on counts from 200k draws.
        let mut s = Stream::new(3);
        let n = 200_000;
        let heads = (0..n).filter(|_| s.coin()).count() as f64;
        assert!((heads - n as f64 / 2.0).abs() < 4.0 * (n as f64 / 4.0).sqrt());
        let mut counts = [0usize; 5];
        for _ in 0..n {
            counts[s.below(5) as usize] += 1;
        }
        let p = 0.2;
        for c in counts {
            assert!((c as f64 - n as f64 * p).abs() < 4.0 * (n as f64 * p * (1.0 - p)).sqrt());
        }
        let u: f64 = (0..n).map(|_| s.uniform()).sum::<f64>() / n as f64;
        assert!((u - 0.5).abs() < 4.0 * (1.0f64 / 12.0 / n as f64).sqrt());
    }

    #[test]
    fn normal_pairs_have_unit_variance_and_no_correlation() {
        let mut s = Stream::new(5);
        let n = 100_000;
        let (mut m, mut v, mut c) = (0.0, 0.0, 0.0);
        for _ in 0..n {
            let (a, b) = s.normal_pair();
            m += a + b;
            v += a * a + b * b;
            c += a * b;
        }
        let n2 = 2.0 * n as f64;
        assert!((m / n2).abs() < 4.0 / n2.sqrt());
        assert!((v / n2 - 1.0).abs() < 4.0 * (2.0 / n2).sqrt());
        assert!((c / n as f64).abs() < 4.0 / (n as f64).sqrt());
    }
}
