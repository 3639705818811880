//! SplitMix64 (Steele, Lea & Flood 2014): the seeded generator of RANSAC sampling and of the
//! vocabulary's k-means++ seeding. Small, fast, and the same stream on every platform, so
//! seeded results are reproducible without a random-number crate.

#[derive(Clone, Debug)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// A generator whose state starts at `state`.
    pub fn new(state: u64) -> Self {
        SplitMix64(state)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (n > 0) by Lemire's multiply-shift: one draw, bias below 2⁻³² for
    /// n < 2³² (sampling).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }

    /// Uniform in `0..n` (n > 0) without bias, by rejection (weighted seeding).
    pub fn below_exact(&mut self, n: u64) -> u64 {
        let limit = u64::MAX - u64::MAX % n;
        loop {
            let x = self.next_u64();
            if x < limit {
                return x % n;
            }
        }
    }

    /// `K` distinct indices in `0..n` (n ≥ K).
    pub fn sample<const K: usize>(&mut self, n: usize) -> [usize; K] {
        let mut out = [0usize; K];
        let mut k = 0;
        while k < K {
            let c = self.below(n);
            if !out[..k].contains(&c) {
                out[k] = c;
                k += 1;
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reproducible_in_range_and_distinct() {
        let (mut a, mut b) = (SplitMix64::new(7), SplitMix64::new(7));
        for _ in 0..1000 {
            let s = a.sample::<3>(10);
            assert_eq!(s, b.sample::<3>(10));
            assert!(s.iter().all(|&i| i < 10) && s[0] != s[1] && s[1] != s[2] && s[0] != s[2]);
            let e = a.below_exact(7);
            assert_eq!(e, b.below_exact(7));
            assert!(e < 7);
        }
    }

    #[test]
    fn first_outputs_match_the_reference_stream() {
        // SplitMix64 seeded with 0: the published first outputs.
        let mut r = SplitMix64::new(0);
        assert_eq!(r.next_u64(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(r.next_u64(), 0x6E78_9E6A_A1B9_65F4);
    }
}
