//! The kernel's scalar path: plain Rust on any CPU, the same sums as the
//! AVX2 path over the same block layout (see the [parent module](super)),
//! lane by lane. It is the reference the tests hold the SIMD path to; the
//! 8-bit sums are exactly the SIMD path's integer sums.

use super::{LANES, code_at, set_of};

/// The scalar path: the same sums as the SIMD path, lane by lane.
#[allow(clippy::too_many_arguments)]
pub(super) fn blocks<T: Copy>(
    codes: &[T],
    block_len: usize,
    sets: usize,
    k: usize,
    chi: &[f32],
    base: [f32; 3],
    res: &mut [f32],
    widen: impl Fn(T) -> f32,
) {
    for (blk, r) in codes
        .chunks_exact(block_len)
        .zip(res.chunks_exact_mut(3 * LANES))
    {
        for ch in 0..3 {
            let mut acc = [base[ch]; LANES];
            for kk in 0..k {
                let x = chi[kk * 3 + ch];
                let at = kk * sets + set_of(sets, ch);
                let row = &blk[at * LANES..(at + 1) * LANES];
                for (a, &c) in acc.iter_mut().zip(row) {
                    *a += widen(c) * x;
                }
            }
            r[ch * LANES..(ch + 1) * LANES].copy_from_slice(&acc);
        }
    }
}

/// The scalar 8-bit path: exactly the integer sums of the SIMD path.
#[allow(clippy::too_many_arguments)]
pub(super) fn blocks_u8(
    codes: &[u8],
    p: usize,
    sets: usize,
    k: usize,
    chi_q: &[i32],
    base: [f32; 3],
    step: [f32; 3],
    res: &mut [f32],
) {
    for (blk, r) in codes
        .chunks_exact(p * sets * LANES)
        .zip(res.chunks_exact_mut(3 * LANES))
    {
        for ch in 0..3 {
            let set = set_of(sets, ch);
            for lane in 0..LANES {
                let mut acc = 0i32;
                for kk in 0..k {
                    let packed = chi_q[(kk / 2) * 3 + ch];
                    let q = if kk % 2 == 0 {
                        packed as i16 as i32
                    } else {
                        packed >> 16
                    };
                    acc += blk[code_at(true, p, sets, kk, set, lane)] as i32 * q;
                }
                r[ch * LANES + lane] = base[ch] + step[ch] * acc as f32;
            }
        }
    }
}

/// `[Σ a·l₀, Σ a·l₁, Σ a·l₂]` in eight partial sums a channel (see
/// [`super::dot3`]).
pub(super) fn dot3(a: &[f32], planes: &[f32]) -> [f32; 3] {
    let n = a.len();
    assert_eq!(planes.len(), 3 * n);
    let mut acc = [[0.0f32; 8]; 3];
    let (ca, rest) = a.split_at(n / 8 * 8);
    for (i, x) in ca.chunks_exact(8).enumerate() {
        for ch in 0..3 {
            let l = &planes[ch * n + i * 8..ch * n + i * 8 + 8];
            for j in 0..8 {
                acc[ch][j] += x[j] * l[j];
            }
        }
    }
    let mut out = [0.0f32; 3];
    for ch in 0..3 {
        out[ch] = acc[ch].iter().sum::<f32>()
            + rest
                .iter()
                .zip(&planes[ch * n + n / 8 * 8..(ch + 1) * n])
                .map(|(x, l)| x * l)
                .sum::<f32>();
    }
    out
}

/// `Σ a·b` in eight partial sums (see [`super::dot`]).
pub(super) fn dot(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let mut acc = [0.0f32; 8];
    let (ca, ra) = a.split_at(a.len() / 8 * 8);
    let (cb, rb) = b.split_at(ca.len());
    for (x, y) in ca.chunks_exact(8).zip(cb.chunks_exact(8)) {
        for j in 0..8 {
            acc[j] += x[j] * y[j];
        }
    }
    acc.iter().sum::<f32>() + ra.iter().zip(rb).map(|(x, y)| x * y).sum::<f32>()
}

/// `Σ a·b` of one row and one light plane in eight partial sums, as the
/// AVX2 path's lanes hold them (`npad` is a multiple of 8: no tail),
/// widening the row as it goes.
fn dot8<T: super::RowValue>(a: &[T], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    for (x, y) in a.chunks_exact(8).zip(b.chunks_exact(8)) {
        for j in 0..8 {
            acc[j] += x[j].to_f32() * y[j];
        }
    }
    acc.iter().sum::<f32>()
}

/// See [`super::row_dots`].
pub(super) fn row_dots<T: super::RowValue>(
    rows: &[T],
    m: usize,
    npad: usize,
    lights: &[f32],
    out: &mut [f32],
) {
    for r in 0..m {
        let a = &rows[r * npad..(r + 1) * npad];
        for l in 0..3 {
            out[r * 3 + l] = dot8(a, &lights[l * npad..(l + 1) * npad]);
        }
    }
}

/// See `super::coloured_row_dots`.
pub(super) fn coloured_row_dots<T: super::RowValue>(
    rows: &[T],
    m: usize,
    npad: usize,
    lights: &[f32],
    out: &mut [f32],
) {
    for r in 0..m {
        let l = r % 3;
        out[r] = dot8(
            &rows[r * npad..(r + 1) * npad],
            &lights[l * npad..(l + 1) * npad],
        );
    }
}

/// Clamps blocks of results (`[block][channel][lane]`, whole blocks) at 0
/// (NaN too) and returns how many pixels had a channel below 0, the least
/// such value (0 when none), and how many pixels had a channel that is not
/// finite (NaN or ±∞: an overflow, which the relighter reports as an error;
/// +∞ is left as it is). Lanes past `last_lanes` of the last block are
/// padding: clamped but not counted.
pub(crate) fn clamp_blocks(res: &mut [f32], last_lanes: usize) -> (usize, f32, usize) {
    let nb = res.len() / (3 * LANES);
    let (mut pixels, mut least, mut non_finite) = (0usize, 0.0f32, 0usize);
    for (bi, r) in res.chunks_exact_mut(3 * LANES).enumerate() {
        // Most blocks hold only values in [0, f32::MAX]: nothing to do.
        if r.iter().all(|v| (0.0..=f32::MAX).contains(v)) {
            continue;
        }
        let lanes = if bi + 1 == nb { last_lanes } else { LANES };
        for lane in 0..lanes {
            let px = [r[lane], r[LANES + lane], r[2 * LANES + lane]];
            let m = px[0].min(px[1]).min(px[2]);
            if m < 0.0 {
                pixels += 1;
                least = least.min(m);
            }
            if !px.iter().all(|v| v.is_finite()) {
                non_finite += 1;
            }
        }
        r.iter_mut().for_each(|v| *v = v.max(0.0));
    }
    (pixels, least, non_finite)
}

/// A wrapping sum of the bytes as 64-bit little-endian words (the tail
/// byte by byte): what [`super::read_once`] reads without AVX2.
pub(crate) fn sum_words(c: &[u8]) -> u64 {
    let mut acc = [0u64; 4];
    let words = c.chunks_exact(32);
    let tail: u64 = words.remainder().iter().map(|&b| b as u64).sum();
    for w in words {
        for j in 0..4 {
            let v = u64::from_le_bytes(w[j * 8..j * 8 + 8].try_into().expect("8 bytes"));
            acc[j] = acc[j].wrapping_add(v);
        }
    }
    acc.iter().fold(tail, |a, &b| a.wrapping_add(b))
}
