//! The episode's random stream: ChaCha8 keyed by the combination and the seed, so the same
//! `(observation, action, instruction, seed)` gives the same episode on every machine, run and
//! thread count.
//!
//! Bounded draws use Lemire's multiply-and-reject method written here rather than `rand`'s
//! distributions, whose algorithms may change between versions: the datasets must not.

use rand_chacha::ChaCha8Rng;
use rand_core::{Rng, SeedableRng};

use crate::spaces::Combination;

/// Seeds of the training split are `0..EVAL_SEED_BASE`; evaluation seeds start here, so the
/// two never meet.
pub const EVAL_SEED_BASE: u64 = 1 << 32;

pub struct EpisodeRng(ChaCha8Rng);

impl EpisodeRng {
    pub fn for_episode(combo: Combination, seed: u64) -> EpisodeRng {
        let mut key = [0u8; 32];
        key[..8].copy_from_slice(b"COINENV1");
        key[8..16].copy_from_slice(&(combo.index() as u64).to_le_bytes());
        key[16..24].copy_from_slice(&seed.to_le_bytes());
        EpisodeRng(ChaCha8Rng::from_seed(key))
    }

    /// Uniform in `0..n` (`n > 0`), without bias.
    pub fn below(&mut self, n: usize) -> usize {
        assert!(n > 0, "below(0)");
        let n = n as u64;
        let mut m = self.0.next_u64() as u128 * n as u128;
        if (m as u64) < n {
            let threshold = n.wrapping_neg() % n;
            while (m as u64) < threshold {
                m = self.0.next_u64() as u128 * n as u128;
            }
        }
        (m >> 64) as usize
    }

    /// Uniform in `lo..=hi`.
    pub fn between(&mut self, lo: usize, hi: usize) -> usize {
        lo + self.below(hi - lo + 1)
    }

    /// One element, uniformly.
    pub fn choose<T: Copy>(&mut self, xs: &[T]) -> T {
        xs[self.below(xs.len())]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_uniform_and_in_range() {
        let combo = Combination::from_index(7);
        let mut r = EpisodeRng::for_episode(combo, 3);
        let mut counts = [0usize; 7];
        for _ in 0..70_000 {
            counts[r.below(7)] += 1;
        }
        for c in counts {
            assert!((9_000..11_000).contains(&c), "{counts:?}");
        }
        for _ in 0..1000 {
            assert!((2..=4).contains(&r.between(2, 4)));
        }
    }

    const PINNED: [usize; 8] = [161, 628, 488, 87, 387, 83, 89, 35];

    #[test]
    fn streams_depend_on_combination_and_seed_only() {
        let draw = |c: usize, s: u64| {
            let mut r = EpisodeRng::for_episode(Combination::from_index(c), s);
            (0..8).map(|_| r.below(1000)).collect::<Vec<_>>()
        };
        assert_eq!(draw(5, 9), draw(5, 9));
        assert_ne!(draw(5, 9), draw(5, 10));
        assert_ne!(draw(5, 9), draw(6, 9));
        // Pinned: a change here changes every dataset ever generated.
        assert_eq!(draw(0, 0), PINNED);
    }
}
