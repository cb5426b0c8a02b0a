//! Small deterministic pseudo-random number generator.
//!
//! RANSAC must give the same answer for the same input and seed (reproducible evaluation,
//! debuggable field reports), must not allocate, and must not pull in `rand`. xoshiro256**
//! seeded through SplitMix64 is fast, has a 2^256 period and passes BigCrush, which is far
//! more than minimal-sample drawing needs.

/// xoshiro256** generator, seeded via SplitMix64 so that any `u64` seed (including 0)
/// yields a well-mixed, non-zero state.
#[derive(Debug, Clone)]
pub struct Rng {
    state: [u64; 4],
}

/// One SplitMix64 step: advances `state` and returns a mixed output.
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Rng {
    /// Creates a generator whose whole output sequence is determined by `seed`.
    pub fn new(seed: u64) -> Self {
        let mut sm = seed;
        let state = [
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
        ];
        Self { state }
    }

    /// Restarts the sequence as if freshly created with `seed` (lets a reused workspace
    /// stay deterministic per call).
    pub fn reseed(&mut self, seed: u64) {
        *self = Self::new(seed);
    }

    /// Next 64 uniformly distributed bits.
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.state;
        let result = s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform `f64` in `[0, 1)` with 53 bits of precision.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform integer in `[0, n)`, without modulo bias (Lemire's multiply-and-reject).
    /// Returns 0 when `n == 0` so callers never see a panic on an empty range.
    pub fn below(&mut self, n: usize) -> usize {
        if n <= 1 {
            return 0;
        }
        let n = n as u64;
        let mut product = u128::from(self.next_u64()) * u128::from(n);
        let mut low = product as u64;
        if low < n {
            // Reject the few values that would over-represent small results.
            let threshold = n.wrapping_neg() % n;
            while low < threshold {
                product = u128::from(self.next_u64()) * u128::from(n);
                low = product as u64;
            }
        }
        (product >> 64) as usize
    }

    /// Uniform `f64` in `[low, high)`.
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        low + (high - low) * self.next_f64()
    }

    /// `K` distinct indices drawn uniformly from `[0, n)`, in random order, without
    /// allocating (Floyd's algorithm, then a Fisher-Yates shuffle of the `K` slots).
    /// Returns `None` when `n < K`, since no such sample exists.
    pub fn sample_distinct<const K: usize>(&mut self, n: usize) -> Option<[usize; K]> {
        if n < K {
            return None;
        }
        let mut picked = [0usize; K];
        for (slot, j) in (n - K..n).enumerate() {
            let candidate = self.below(j + 1);
            // Floyd: if `candidate` was already taken, `j` itself cannot have been (all
            // earlier picks are < j), so take `j`; this keeps every K-subset equally likely.
            picked[slot] = if picked[..slot].contains(&candidate) {
                j
            } else {
                candidate
            };
        }
        for i in (1..K).rev() {
            let k = self.below(i + 1);
            picked.swap(i, k);
        }
        Some(picked)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_gives_same_sequence_and_different_seeds_differ() {
        let mut a = Rng::new(42);
        let mut b = Rng::new(42);
        let mut c = Rng::new(43);
        let sa: Vec<u64> = (0..16).map(|_| a.next_u64()).collect();
        let sb: Vec<u64> = (0..16).map(|_| b.next_u64()).collect();
        let sc: Vec<u64> = (0..16).map(|_| c.next_u64()).collect();
        assert_eq!(sa, sb);
        assert_ne!(sa, sc);
    }

    #[test]
    fn reseed_restarts_the_sequence() {
        let mut a = Rng::new(7);
        let first = a.next_u64();
        a.next_u64();
        a.reseed(7);
        assert_eq!(a.next_u64(), first);
    }

    #[test]
    fn zero_seed_is_not_degenerate() {
        let mut r = Rng::new(0);
        let values: Vec<u64> = (0..8).map(|_| r.next_u64()).collect();
        assert!(values.iter().all(|&v| v != 0));
    }

    #[test]
    fn next_f64_stays_in_unit_interval_with_mean_near_half() {
        let mut r = Rng::new(1);
        let mut sum = 0.0;
        let count = 100_000;
        for _ in 0..count {
            let x = r.next_f64();
            assert!((0.0..1.0).contains(&x));
            sum += x;
        }
        let mean = sum / f64::from(count);
        assert!((mean - 0.5).abs() < 0.01, "mean {mean}");
    }

    #[test]
    fn below_is_in_range_and_roughly_uniform() {
        let mut r = Rng::new(3);
        let mut histogram = [0u32; 7];
        for _ in 0..70_000 {
            let v = r.below(7);
            histogram[v] += 1;
        }
        for &h in &histogram {
            assert!((9_000..11_000).contains(&h), "{histogram:?}");
        }
        assert_eq!(r.below(0), 0);
        assert_eq!(r.below(1), 0);
    }

    #[test]
    fn sample_distinct_returns_distinct_indices_in_range() {
        let mut r = Rng::new(5);
        for n in 3..40 {
            for _ in 0..200 {
                let s = r.sample_distinct::<3>(n).unwrap_or([usize::MAX; 3]);
                assert!(s.iter().all(|&i| i < n));
                assert!(s[0] != s[1] && s[0] != s[2] && s[1] != s[2]);
            }
        }
    }

    #[test]
    fn sample_distinct_covers_all_subsets_uniformly() {
        // 4 choose 2 = 6 subsets; each must appear about 1/6 of the time.
        let mut r = Rng::new(11);
        let mut counts = [[0u32; 4]; 4];
        for _ in 0..60_000 {
            let s = r.sample_distinct::<2>(4).unwrap_or([0, 0]);
            let (a, b) = (s[0].min(s[1]), s[0].max(s[1]));
            counts[a][b] += 1;
        }
        for a in 0..4 {
            for b in a + 1..4 {
                assert!((9_000..11_000).contains(&counts[a][b]), "{counts:?}");
            }
        }
    }

    #[test]
    fn sample_distinct_of_whole_range_is_a_permutation() {
        let mut r = Rng::new(9);
        let mut s = r.sample_distinct::<5>(5).unwrap_or([0; 5]);
        s.sort_unstable();
        assert_eq!(s, [0, 1, 2, 3, 4]);
    }

    #[test]
    fn sample_distinct_refuses_too_small_range() {
        let mut r = Rng::new(9);
        assert!(r.sample_distinct::<3>(2).is_none());
    }
}
