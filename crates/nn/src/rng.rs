//! A seeded random source whose stream is fixed across machines and
//! versions (ChaCha8), with the draws initialisation and sampling need.

use rand_chacha::rand_core::{Rng as _, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Seeded random numbers (ChaCha8: the same stream on every machine).
#[derive(Clone, Debug)]
pub struct Rng(ChaCha8Rng);

impl Rng {
    /// A generator seeded with `seed`.
    pub fn new(seed: u64) -> Rng {
        Rng(ChaCha8Rng::seed_from_u64(seed))
    }

    /// Uniform in `[0, 1)`, 24 random bits.
    pub fn uniform(&mut self) -> f32 {
        (self.0.next_u32() >> 8) as f32 * (1.0 / 16_777_216.0)
    }

    /// Uniform in `[lo, hi)`.
    pub fn uniform_in(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.uniform()
    }

    /// Standard normal (Box-Muller, in f64).
    pub fn normal(&mut self) -> f32 {
        let u1 = (f64::from(self.0.next_u32()) + 1.0) / 4_294_967_297.0;
        let u2 = f64::from(self.0.next_u32()) / 4_294_967_296.0;
        ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    }

    /// Uniform integer in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        ((u64::from(self.0.next_u32()) * n as u64) >> 32) as usize
    }

    /// The raw generator state, for checkpoints: the seed words and the
    /// stream position.
    pub fn state(&self) -> ([u8; 32], u128) {
        (self.0.get_seed(), self.0.get_word_pos())
    }

    /// Restores a state from [`Rng::state`].
    pub fn from_state(seed: [u8; 32], word_pos: u128) -> Rng {
        let mut r = ChaCha8Rng::from_seed(seed);
        r.set_word_pos(word_pos);
        Rng(r)
    }
}
