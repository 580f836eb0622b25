//! The kernel's AVX2 path (x86-64 with AVX2 + FMA + F16C, chosen at run
//! time): the block layout of the [parent module](super) read eight lanes a
//! register, one broadcast χ per FMA, two blocks a step so that each
//! broadcast serves both; f16 codes widened by F16C, 8-bit codes summed by
//! `vpmaddwd` against 16-bit χ (or by AVX-512 VNNI's `vpdpwssd`, which adds
//! in the same instruction: 1.1–1.3× faster sums, the same results),
//! contiguous blocks stored by a 3 × 8 transpose.

use super::LANES;
use std::arch::x86_64::*;

/// How far ahead of the kernel the codes are fetched into cache.
const PREFETCH_BYTES: usize = 4096;

/// Asks for the `len` bytes from `p` in cache (a hint: addresses need
/// not be valid).
#[inline]
#[target_feature(enable = "avx2")]
fn prefetch(p: *const u8, len: usize) {
    let mut off = 0;
    while off < len {
        // SAFETY: a prefetch never faults, whatever the address.
        _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(off).cast());
        off += 64;
    }
}

/// Eight lanes of row `row` of a block, widened to f32. `Q`: 0 f32,
/// 1 f16, 2 u8 codes; `p` points at the block's first code.
#[inline]
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn load<const Q: u8>(p: *const u8, row: usize) -> __m256 {
    // SAFETY: the caller keeps `row` inside the block.
    unsafe {
        match Q {
            0 => _mm256_loadu_ps(p.cast::<f32>().add(row * LANES)),
            1 => _mm256_cvtph_ps(_mm_loadu_si128(p.cast::<u16>().add(row * LANES).cast())),
            _ => _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(_mm_loadl_epi64(
                p.add(row * LANES).cast(),
            ))),
        }
    }
}

/// The AVX2 path of `Layout::blocks` for f32 (`Q` = 0) and f16 (1)
/// codes in `S` sets (3, or 1 for joint colour, whose one load per
/// component serves the three channels): `codes` points at `nb` blocks
/// of `block_len` codes. Two blocks a step share each broadcast χ.
///
/// # Safety
/// The CPU has AVX2, FMA and F16C; `codes` covers `nb · block_len`
/// codes; `k · S ≤ block_len / LANES`; `chi.len() ≥ 3k`; `res.len() ≥ 24·nb`.
#[target_feature(enable = "avx2,fma,f16c")]
pub(super) unsafe fn blocks<const Q: u8, const S: usize>(
    codes: *const u8,
    block_len: usize,
    nb: usize,
    k: usize,
    chi: &[f32],
    base: [f32; 3],
    res: &mut [f32],
) {
    assert!(chi.len() >= 3 * k && res.len() >= nb * 3 * LANES && S * k * LANES <= block_len);
    let bytes = block_len * if Q == 0 { 4 } else { 2 };
    // Row of component kk, channel ch.
    let row = |kk: usize, ch: usize| kk * S + if S == 3 { ch } else { 0 };
    let c = chi.as_ptr();
    let o = res.as_mut_ptr();
    let mut b = 0;
    // SAFETY: within the caller's guarantees (b + 1 < nb in the loop).
    unsafe {
        while b + 2 <= nb {
            let x = codes.add(b * bytes);
            let y = x.add(bytes);
            prefetch(x.wrapping_add(PREFETCH_BYTES), 2 * bytes);
            let mut a0 = _mm256_set1_ps(base[0]);
            let mut a1 = _mm256_set1_ps(base[1]);
            let mut a2 = _mm256_set1_ps(base[2]);
            let (mut b0, mut b1, mut b2) = (a0, a1, a2);
            for kk in 0..k {
                let r = kk * 3;
                let (c0, c1, c2) = (
                    _mm256_set1_ps(*c.add(r)),
                    _mm256_set1_ps(*c.add(r + 1)),
                    _mm256_set1_ps(*c.add(r + 2)),
                );
                if S == 3 {
                    a0 = _mm256_fmadd_ps(load::<Q>(x, r), c0, a0);
                    a1 = _mm256_fmadd_ps(load::<Q>(x, r + 1), c1, a1);
                    a2 = _mm256_fmadd_ps(load::<Q>(x, r + 2), c2, a2);
                    b0 = _mm256_fmadd_ps(load::<Q>(y, r), c0, b0);
                    b1 = _mm256_fmadd_ps(load::<Q>(y, r + 1), c1, b1);
                    b2 = _mm256_fmadd_ps(load::<Q>(y, r + 2), c2, b2);
                } else {
                    let (u, v) = (load::<Q>(x, kk), load::<Q>(y, kk));
                    a0 = _mm256_fmadd_ps(u, c0, a0);
                    a1 = _mm256_fmadd_ps(u, c1, a1);
                    a2 = _mm256_fmadd_ps(u, c2, a2);
                    b0 = _mm256_fmadd_ps(v, c0, b0);
                    b1 = _mm256_fmadd_ps(v, c1, b1);
                    b2 = _mm256_fmadd_ps(v, c2, b2);
                }
            }
            let ob = o.add(b * 3 * LANES);
            _mm256_storeu_ps(ob, a0);
            _mm256_storeu_ps(ob.add(LANES), a1);
            _mm256_storeu_ps(ob.add(2 * LANES), a2);
            _mm256_storeu_ps(ob.add(3 * LANES), b0);
            _mm256_storeu_ps(ob.add(4 * LANES), b1);
            _mm256_storeu_ps(ob.add(5 * LANES), b2);
            b += 2;
        }
        if b < nb {
            let x = codes.add(b * bytes);
            let mut a0 = _mm256_set1_ps(base[0]);
            let mut a1 = _mm256_set1_ps(base[1]);
            let mut a2 = _mm256_set1_ps(base[2]);
            let mut z0 = _mm256_setzero_ps();
            let mut z1 = _mm256_setzero_ps();
            let mut z2 = _mm256_setzero_ps();
            let mut kk = 0;
            // Two components a step: six independent sums hide the FMA latency.
            let fma = |acc, kk: usize, ch: usize| {
                _mm256_fmadd_ps(
                    load::<Q>(x, row(kk, ch)),
                    _mm256_set1_ps(*c.add(kk * 3 + ch)),
                    acc,
                )
            };
            while kk + 2 <= k {
                a0 = fma(a0, kk, 0);
                a1 = fma(a1, kk, 1);
                a2 = fma(a2, kk, 2);
                z0 = fma(z0, kk + 1, 0);
                z1 = fma(z1, kk + 1, 1);
                z2 = fma(z2, kk + 1, 2);
                kk += 2;
            }
            if kk < k {
                a0 = fma(a0, kk, 0);
                a1 = fma(a1, kk, 1);
                a2 = fma(a2, kk, 2);
            }
            let ob = o.add(b * 3 * LANES);
            _mm256_storeu_ps(ob, _mm256_add_ps(a0, z0));
            _mm256_storeu_ps(ob.add(LANES), _mm256_add_ps(a1, z1));
            _mm256_storeu_ps(ob.add(2 * LANES), _mm256_add_ps(a2, z2));
        }
    }
}

/// [`blocks`] for `sets` (3, or 1 for joint colour) chosen at run time.
///
/// # Safety
/// As [`blocks`].
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma,f16c")]
pub(super) unsafe fn blocks_of<const Q: u8>(
    codes: *const u8,
    sets: usize,
    block_len: usize,
    nb: usize,
    k: usize,
    chi: &[f32],
    base: [f32; 3],
    res: &mut [f32],
) {
    // SAFETY: the caller's guarantees, passed on.
    unsafe {
        match sets {
            3 => blocks::<Q, 3>(codes, block_len, nb, k, chi, base, res),
            _ => blocks::<Q, 1>(codes, block_len, nb, k, chi, base, res),
        }
    }
}

/// The 8-bit AVX2 path (see the module docs): `codes` holds `nb` blocks
/// of `p · sets · 8` codes, `chi_q` the packed 16-bit χ ([⌈k/2⌉][3]).
///
/// `vnni`: multiply and add by AVX-512 VNNI's `vpdpwssd` (same results).
///
/// # Safety
/// The CPU has AVX2 (and AVX-512 VNNI + VL with `vnni`); `1 ≤ k ≤ p`;
/// `sets` is 1 or 3.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn blocks_u8(
    vnni: bool,
    codes: &[u8],
    p: usize,
    sets: usize,
    nb: usize,
    k: usize,
    chi_q: &[i32],
    base: [f32; 3],
    step: [f32; 3],
    res: &mut [f32],
) {
    assert!(sets == 1 || sets == 3);
    // SAFETY: the caller's guarantees, passed on.
    unsafe {
        match (vnni, sets) {
            (false, 3) => blocks_u8_sets::<3>(codes, p, nb, k, chi_q, base, step, res),
            (false, _) => blocks_u8_sets::<1>(codes, p, nb, k, chi_q, base, step, res),
            (true, 3) => blocks_u8_sets_vnni::<3>(codes, p, nb, k, chi_q, base, step, res),
            (true, _) => blocks_u8_sets_vnni::<1>(codes, p, nb, k, chi_q, base, step, res),
        }
    }
}

/// One row's three channel sums into `acc` with `$madd` (acc + pairs of
/// 16-bit products): a joint row (`$s` = 1) is widened once, a per-channel
/// model's three rows each once. (A macro: a closure taking the row loader
/// as `&dyn Fn` was not inlined.)
macro_rules! madd3 {
    ($madd:ident, $s:expr, $acc:expr, |$ch:ident| $row:expr, $w:expr) => {{
        let acc: &mut [__m256i; 3] = $acc;
        let w: &[__m256i; 3] = $w;
        if $s == 1 {
            let $ch = 0;
            let r = $row;
            for c in 0..3 {
                acc[c] = $madd(acc[c], r, w[c]);
            }
        } else {
            for $ch in 0..3 {
                acc[$ch] = $madd(acc[$ch], $row, w[$ch]);
            }
        }
    }};
}

/// acc + `vpmaddwd`(a, b): AVX2's two instructions.
#[inline]
#[target_feature(enable = "avx2")]
fn madd_add(acc: __m256i, a: __m256i, b: __m256i) -> __m256i {
    _mm256_add_epi32(acc, _mm256_madd_epi16(a, b))
}

/// acc + `vpmaddwd`(a, b) in one `vpdpwssd` (AVX-512 VNNI on 256 bits):
/// the same wrapping i32 sums, so the same results bit for bit.
#[inline]
#[target_feature(enable = "avx2,avx512vnni,avx512vl")]
fn madd_vnni(acc: __m256i, a: __m256i, b: __m256i) -> __m256i {
    _mm256_dpwssd_epi32(acc, a, b)
}

/// [`blocks_u8`] for `S` sets known at compile time (a joint model's
/// (S = 1) row of codes is loaded and widened once for its three
/// channels), once per way of multiplying and adding.
macro_rules! blocks_u8_sets {
    ($name:ident, $features:literal, $madd:ident) => {
        #[allow(clippy::too_many_arguments)]
        #[target_feature(enable = $features)]
        unsafe fn $name<const S: usize>(
            codes: &[u8],
            p: usize,
            nb: usize,
            k: usize,
            chi_q: &[i32],
            base: [f32; 3],
            step: [f32; 3],
            res: &mut [f32],
        ) {
            let bl = p * S * LANES;
            assert!(k >= 1 && k <= p && codes.len() >= nb * bl && res.len() >= nb * 3 * LANES);
            assert!(chi_q.len() >= k.div_ceil(2) * 3);
            let pairs = p / 2;
            // Components 0..2·full come from whole pairs; an odd k uses one more
            // row: half a pair (its partner's χ is 0) or the odd last component.
            let full = k / 2;
            let tail_pair = k % 2 == 1 && k - 1 < 2 * pairs;
            let tail_single = k % 2 == 1 && !tail_pair;
            let rows = full + tail_pair as usize;
            let q = chi_q.as_ptr();
            let finish = |acc: __m256i, ch: usize| {
                // base + step·acc, as the scalar path rounds it.
                _mm256_add_ps(
                    _mm256_set1_ps(base[ch]),
                    _mm256_mul_ps(_mm256_set1_ps(step[ch]), _mm256_cvtepi32_ps(acc)),
                )
            };
            let set = |ch: usize| if S == 3 { ch } else { 0 };
            let o = res.as_mut_ptr();
            let mut b = 0;
            // SAFETY: every row read lies in blocks b, b + 1 < nb; chi_q holds
            // ⌈k/2⌉·3 values.
            unsafe {
                let pair_row = |blk: *const u8, j: usize, ch: usize| {
                    let at = (j * S + set(ch)) * 16;
                    _mm256_cvtepu8_epi16(_mm_loadu_si128(blk.add(at).cast()))
                };
                let single_row = |blk: *const u8, ch: usize| {
                    let at = pairs * 16 * S + set(ch) * 8;
                    _mm256_cvtepu8_epi32(_mm_loadl_epi64(blk.add(at).cast()))
                };
                let weights = |j: usize| [0, 1, 2].map(|ch| _mm256_set1_epi32(*q.add(j * 3 + ch)));
                let cp = codes.as_ptr();
                while b + 2 <= nb {
                    let x = cp.add(b * bl);
                    let y = x.add(bl);
                    prefetch(x.wrapping_add(PREFETCH_BYTES), 2 * bl);
                    let mut a = [_mm256_setzero_si256(); 3];
                    let mut c = [_mm256_setzero_si256(); 3];
                    for j in 0..rows {
                        let w = weights(j);
                        madd3!($madd, S, &mut a, |ch| pair_row(x, j, ch), &w);
                        madd3!($madd, S, &mut c, |ch| pair_row(y, j, ch), &w);
                    }
                    if tail_single {
                        let w = weights(full);
                        madd3!($madd, S, &mut a, |ch| single_row(x, ch), &w);
                        madd3!($madd, S, &mut c, |ch| single_row(y, ch), &w);
                    }
                    let ob = o.add(b * 3 * LANES);
                    for ch in 0..3 {
                        _mm256_storeu_ps(ob.add(ch * LANES), finish(a[ch], ch));
                        _mm256_storeu_ps(ob.add((3 + ch) * LANES), finish(c[ch], ch));
                    }
                    b += 2;
                }
                if b < nb {
                    let x = cp.add(b * bl);
                    let mut a = [_mm256_setzero_si256(); 3];
                    for j in 0..rows {
                        madd3!($madd, S, &mut a, |ch| pair_row(x, j, ch), &weights(j));
                    }
                    if tail_single {
                        madd3!($madd, S, &mut a, |ch| single_row(x, ch), &weights(full));
                    }
                    let ob = o.add(b * 3 * LANES);
                    for ch in 0..3 {
                        _mm256_storeu_ps(ob.add(ch * LANES), finish(a[ch], ch));
                    }
                }
            }
        }
    };
}

blocks_u8_sets!(blocks_u8_sets, "avx2,fma", madd_add);
blocks_u8_sets!(
    blocks_u8_sets_vnni,
    "avx2,fma,avx512vnni,avx512vl",
    madd_vnni
);

/// Writes one block's results, planar `[channel][lane]` (24 floats at
/// `r`), to eight consecutive RGB pixels at `o` (24 interleaved floats):
/// a 3 × 8 transpose by three lane permutes and two blends per vector.
///
/// # Safety
/// The CPU has AVX2; `r` and `o` each cover 24 floats.
#[inline]
#[target_feature(enable = "avx2")]
pub(super) unsafe fn store_rgb8(r: *const f32, o: *mut f32) {
    // SAFETY: the caller's guarantee.
    unsafe {
        let (a, b, c) = (
            _mm256_loadu_ps(r),
            _mm256_loadu_ps(r.add(LANES)),
            _mm256_loadu_ps(r.add(2 * LANES)),
        );
        // Output vector j holds the pixel lanes idx_j, alternating R G B
        // from channel (j·2) mod 3 on (R0 G0 B0 R1 …, B2 R3 G3 …, G5 B5 R6 …).
        let i0 = _mm256_setr_epi32(0, 0, 0, 1, 1, 1, 2, 2);
        let i1 = _mm256_setr_epi32(2, 3, 3, 3, 4, 4, 4, 5);
        let i2 = _mm256_setr_epi32(5, 5, 6, 6, 6, 7, 7, 7);
        let p = |i| {
            (
                _mm256_permutevar8x32_ps(a, i),
                _mm256_permutevar8x32_ps(b, i),
                _mm256_permutevar8x32_ps(c, i),
            )
        };
        let (r0, g0, b0) = p(i0);
        let (r1, g1, b1) = p(i1);
        let (r2, g2, b2) = p(i2);
        // Blend masks: bit i set takes the second operand at position i.
        let v0 = _mm256_blend_ps::<0x24>(_mm256_blend_ps::<0x92>(r0, g0), b0);
        let v1 = _mm256_blend_ps::<0x49>(_mm256_blend_ps::<0x24>(r1, g1), b1);
        let v2 = _mm256_blend_ps::<0x92>(_mm256_blend_ps::<0x49>(r2, g2), b2);
        _mm256_storeu_ps(o, v0);
        _mm256_storeu_ps(o.add(LANES), v1);
        _mm256_storeu_ps(o.add(2 * LANES), v2);
    }
}

/// See `super::scalar::clamp_blocks` (the same counts and values): a
/// block is let through by two unsigned maxima, a minimum and a comparison
/// of its 24 values' bits; only blocks that hold a value outside
/// [0, f32::MAX] are looked at lane by lane.
///
/// # Safety
/// The CPU has AVX2; `res` holds whole blocks; `1 ≤ last_lanes ≤ 8`.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn clamp_blocks(res: &mut [f32], last_lanes: usize) -> (usize, f32, usize) {
    let nb = res.len() / (3 * LANES);
    let zero = _mm256_setzero_ps();
    // As unsigned integers, the bits of the values in [0, f32::MAX] are
    // exactly those up to f32::MAX's: negatives have the sign bit, +∞ and
    // NaN lie above.
    let max_bits = _mm256_set1_epi32(f32::MAX.to_bits() as i32);
    let abs_mask = _mm256_set1_epi32(0x7fff_ffff);
    let mut least = zero;
    let mut pixels = 0u32;
    let mut non_finite = 0u32;
    let p = res.as_mut_ptr();
    // SAFETY: every access lies in the nb whole blocks.
    unsafe {
        for b in 0..nb {
            let r = p.add(b * 3 * LANES);
            let mut v = [0, 1, 2].map(|ch| _mm256_loadu_ps(r.add(ch * LANES)));
            let bits = v.map(|x| _mm256_castps_si256(x));
            let top = _mm256_max_epu32(_mm256_max_epu32(bits[0], bits[1]), bits[2]);
            let fine = _mm256_cmpeq_epi32(_mm256_min_epu32(top, max_bits), top);
            if _mm256_movemask_ps(_mm256_castsi256_ps(fine)) == 0xFF {
                continue;
            }
            let lt = [0, 1, 2].map(|ch| _mm256_cmp_ps::<_CMP_LT_OQ>(v[ch], zero));
            let lt = _mm256_or_ps(_mm256_or_ps(lt[0], lt[1]), lt[2]);
            let mut mask = _mm256_movemask_ps(lt) as u32;
            // Lanes with a NaN or ±∞: magnitude bits above f32::MAX's.
            let nf = bits.map(|x| _mm256_cmpgt_epi32(_mm256_and_si256(x, abs_mask), max_bits));
            let nf = _mm256_or_si256(_mm256_or_si256(nf[0], nf[1]), nf[2]);
            let mut nf_mask = _mm256_movemask_ps(_mm256_castsi256_ps(nf)) as u32;
            if b + 1 == nb {
                // Padding lanes neither count nor lower the least value.
                mask &= (1u32 << last_lanes) - 1;
                nf_mask &= (1u32 << last_lanes) - 1;
                let real = _mm256_castsi256_ps(_mm256_cmpgt_epi32(
                    _mm256_set1_epi32(last_lanes as i32),
                    _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
                ));
                for x in &mut v {
                    let m = _mm256_and_ps(*x, real);
                    least = _mm256_min_ps(m, least);
                }
            } else {
                // min(x, least) keeps `least` where x is NaN, as f32::min.
                for x in &v {
                    least = _mm256_min_ps(*x, least);
                }
            }
            pixels += mask.count_ones();
            non_finite += nf_mask.count_ones();
            for (ch, x) in v.iter().enumerate() {
                // max(x, 0) is 0 where x is NaN, as f32::max.
                _mm256_storeu_ps(r.add(ch * LANES), _mm256_max_ps(*x, zero));
            }
        }
        let mut lanes = [0.0f32; LANES];
        _mm256_storeu_ps(lanes.as_mut_ptr(), least);
        (
            pixels as usize,
            lanes.iter().fold(0.0f32, |a, &b| a.min(b)),
            non_finite as usize,
        )
    }
}

/// Writes one full block's results, planar `[channel][lane]` (24 floats at
/// `r`), to the eight pixels `o + 3·idx[lane]` (any order, no two alike):
/// the block's values are read once, regrouped by pixel in registers
/// (`[R G B ·]` in each 128-bit half, four unpacks and four shuffles), and
/// each pixel takes an 8-byte and a 4-byte store (no 16-byte store: the
/// fourth float would overwrite a pixel another block writes).
///
/// # Safety
/// The CPU has AVX2; `r` covers 24 floats, `o + 3·i .. + 3` lies in one
/// buffer for every `i` of `idx`.
#[inline]
#[target_feature(enable = "avx2")]
pub(super) unsafe fn scatter_rgb8(r: *const f32, o: *mut f32, base: usize, idx: &[u16; LANES]) {
    // SAFETY: the caller's guarantee.
    unsafe {
        let (red, green, blue) = (
            _mm256_loadu_ps(r),
            _mm256_loadu_ps(r.add(LANES)),
            _mm256_loadu_ps(r.add(2 * LANES)),
        );
        // [r0 g0 r1 g1 | r4 g4 r5 g5], [r2 g2 r3 g3 | r6 g6 r7 g7], and b doubled.
        let rg_lo = _mm256_unpacklo_ps(red, green);
        let rg_hi = _mm256_unpackhi_ps(red, green);
        let bb_lo = _mm256_unpacklo_ps(blue, blue);
        let bb_hi = _mm256_unpackhi_ps(blue, blue);
        // Pixel pairs (j, j + 4) as [R G B B] halves.
        let q = [
            _mm256_shuffle_ps::<0b01_00_01_00>(rg_lo, bb_lo),
            _mm256_shuffle_ps::<0b11_10_11_10>(rg_lo, bb_lo),
            _mm256_shuffle_ps::<0b01_00_01_00>(rg_hi, bb_hi),
            _mm256_shuffle_ps::<0b11_10_11_10>(rg_hi, bb_hi),
        ];
        let put = |x: __m128, i: u16| {
            let px = o.add(3 * (base + i as usize));
            _mm_storel_pd(px.cast(), _mm_castps_pd(x));
            *px.add(2).cast::<i32>() = _mm_extract_ps::<2>(x);
        };
        for (j, v) in q.iter().enumerate() {
            put(_mm256_castps256_ps128(*v), idx[j]);
            put(_mm256_extractf128_ps::<1>(*v), idx[j + 4]);
        }
    }
}

#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn hsum(v: __m256) -> f32 {
    let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
    _mm_cvtss_f32(s)
}

/// See `super::dot3`.
///
/// # Safety
/// The CPU has AVX2 and FMA; `planes.len() == 3 · a.len()`.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn dot3(a: &[f32], planes: &[f32]) -> [f32; 3] {
    let n = a.len();
    assert_eq!(planes.len(), 3 * n);
    let (pa, pl) = (a.as_ptr(), planes.as_ptr());
    let mut acc = [_mm256_setzero_ps(); 3];
    let mut i = 0;
    // SAFETY: i + 8 ≤ n in the loop; the planes hold 3n values.
    unsafe {
        while i + 8 <= n {
            let x = _mm256_loadu_ps(pa.add(i));
            acc[0] = _mm256_fmadd_ps(x, _mm256_loadu_ps(pl.add(i)), acc[0]);
            acc[1] = _mm256_fmadd_ps(x, _mm256_loadu_ps(pl.add(n + i)), acc[1]);
            acc[2] = _mm256_fmadd_ps(x, _mm256_loadu_ps(pl.add(2 * n + i)), acc[2]);
            i += 8;
        }
        let mut out = [hsum(acc[0]), hsum(acc[1]), hsum(acc[2])];
        for j in i..n {
            for ch in 0..3 {
                out[ch] += a[j] * planes[ch * n + j];
            }
        }
        out
    }
}

/// See `super::row_dots`: rows four at a time, so each load of a light
/// plane serves four FMAs.
///
/// # Safety
/// The CPU has AVX2 and FMA; `npad` is a multiple of 8; `rows` covers
/// `m·npad` values, `lights` `3·npad`, `out` `3m`.
#[target_feature(enable = "avx2,fma,f16c")]
pub(super) unsafe fn row_dots<T: super::RowValue>(
    rows: &[T],
    m: usize,
    npad: usize,
    lights: &[f32],
    out: &mut [f32],
) {
    assert!(npad.is_multiple_of(8) && lights.len() >= 3 * npad && out.len() >= 3 * m);
    assert!(rows.len() >= m * npad);
    let (pr, pl) = (rows.as_ptr(), lights.as_ptr());
    let mut r = 0;
    // SAFETY: every load lies in the extents asserted above.
    unsafe {
        while r + 4 <= m {
            let mut acc = [[_mm256_setzero_ps(); 3]; 4];
            let mut i = 0;
            while i < npad {
                let x = [0, 1, 2, 3].map(|j| T::load8(pr.add((r + j) * npad + i)));
                for l in 0..3 {
                    let y = _mm256_loadu_ps(pl.add(l * npad + i));
                    for j in 0..4 {
                        acc[j][l] = _mm256_fmadd_ps(x[j], y, acc[j][l]);
                    }
                }
                i += 8;
            }
            for j in 0..4 {
                for l in 0..3 {
                    out[(r + j) * 3 + l] = hsum(acc[j][l]);
                }
            }
            r += 4;
        }
        while r < m {
            let mut acc = [_mm256_setzero_ps(); 3];
            let mut i = 0;
            while i < npad {
                let x = T::load8(pr.add(r * npad + i));
                for (l, a) in acc.iter_mut().enumerate() {
                    *a = _mm256_fmadd_ps(x, _mm256_loadu_ps(pl.add(l * npad + i)), *a);
                }
                i += 8;
            }
            for l in 0..3 {
                out[r * 3 + l] = hsum(acc[l]);
            }
            r += 1;
        }
    }
}

/// See `super::coloured_row_dots`: twelve rows (four components' R, G, B)
/// a step, each of the three plane loads serving four FMAs.
///
/// # Safety
/// The CPU has AVX2, FMA and F16C; `npad` is a multiple of 8; `m` of 3;
/// `rows` covers `m·npad` values, `lights` `3·npad`, `out` `m`.
#[target_feature(enable = "avx2,fma,f16c")]
pub(super) unsafe fn coloured_row_dots<T: super::RowValue>(
    rows: &[T],
    m: usize,
    npad: usize,
    lights: &[f32],
    out: &mut [f32],
) {
    assert!(npad.is_multiple_of(8) && m.is_multiple_of(3));
    assert!(lights.len() >= 3 * npad && out.len() >= m && rows.len() >= m * npad);
    let (pr, pl) = (rows.as_ptr(), lights.as_ptr());
    let mut r = 0;
    // SAFETY: every load lies in the extents asserted above.
    unsafe {
        while r + 12 <= m {
            let mut acc = [_mm256_setzero_ps(); 12];
            let mut i = 0;
            while i < npad {
                for l in 0..3 {
                    let y = _mm256_loadu_ps(pl.add(l * npad + i));
                    for c in 0..4 {
                        let j = c * 3 + l;
                        let x = T::load8(pr.add((r + j) * npad + i));
                        acc[j] = _mm256_fmadd_ps(x, y, acc[j]);
                    }
                }
                i += 8;
            }
            for (j, a) in acc.iter().enumerate() {
                out[r + j] = hsum(*a);
            }
            r += 12;
        }
        while r < m {
            let mut acc = [_mm256_setzero_ps(); 3];
            let mut i = 0;
            while i < npad {
                for (l, a) in acc.iter_mut().enumerate() {
                    let x = T::load8(pr.add((r + l) * npad + i));
                    *a = _mm256_fmadd_ps(x, _mm256_loadu_ps(pl.add(l * npad + i)), *a);
                }
                i += 8;
            }
            for (l, a) in acc.iter().enumerate() {
                out[r + l] = hsum(*a);
            }
            r += 3;
        }
    }
}

/// See `super::read_once`.
///
/// # Safety
/// The CPU has AVX2.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn sum_bytes(c: &[u8]) -> u64 {
    let mut acc = [_mm256_setzero_si256(); 4];
    let blocks = c.len() / 128;
    let p = c.as_ptr();
    // SAFETY: every load lies within the first blocks·128 bytes.
    unsafe {
        for b in 0..blocks {
            for j in 0..4 {
                let v = _mm256_loadu_si256(p.add(b * 128 + j * 32).cast());
                acc[j] = _mm256_add_epi64(acc[j], v);
            }
        }
        let mut lanes = [0u64; 4];
        let s = _mm256_add_epi64(
            _mm256_add_epi64(acc[0], acc[1]),
            _mm256_add_epi64(acc[2], acc[3]),
        );
        _mm256_storeu_si256(lanes.as_mut_ptr().cast(), s);
        let tail = super::scalar::sum_words(&c[blocks * 128..]);
        lanes.iter().fold(tail, |a, &b| a.wrapping_add(b))
    }
}
