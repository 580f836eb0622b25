//! Helpers for the unit tests.

/// A linear congruential generator (Knuth's MMIX constants): its state
/// after each step, a reproducible sequence of test values from `seed`.
pub fn lcg(seed: u64) -> impl FnMut() -> u64 {
    let mut state = seed;
    move || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        state
    }
}

/// A reproducible pseudo-random sequence in [0, 1): [`lcg`]'s top 24 bits.
pub fn uniform(seed: u64) -> impl FnMut() -> f32 {
    let mut next = lcg(seed);
    move || (next() >> 40) as f32 / (1u64 << 24) as f32
}
