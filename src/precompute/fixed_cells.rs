//! Dense interpolation weights applied in 16-bit fixed point: the cells of
//! many reflection maps at once, y = W s (W cells × lights, a sample row s
//! of one pixel's colour plane under every light), for samples in [0, 1]
//! (encoded values of 8/16-bit photographs).
//!
//! On a 4000×3000 × 49-light JPEG dome this product was a third of
//! `compress` (349 cells × 49 lights a plane, by f32 fused multiply-adds);
//! `vpmaddwd` does sixteen 16-bit multiply-adds an instruction against
//! eight for an f32 FMA. Samples are quantised to 1/32767 and weights to
//! 2⁻ˢ (s as large as keeps every sum within 32 bits: 13 for that dome's
//! weights, up to 1.07 with row sums up to 5): a cell moves by about
//! 2.5·10⁻⁴ RMS of a sample of 1, 0.06 of an 8-bit code step. The sums are
//! exact integers, so the AVX-512, AVX2 and scalar paths give the same
//! bits (the AVX-512 path does sixteen cells a register: on the dome's pass
//! 2 the cells are a sixth of the work).

/// The largest quantised sample (a sample of 1).
const SAMPLE_ONE: f32 = 32767.0;

/// The most a cell may move, RMS, by the rounding of weights and samples
/// (in units of a sample of 1): [`FixedWeights::new`].
const MAX_RMS_ERROR: f64 = 5e-4;

/// Cells a vector of the AVX2 path holds (eight 32-bit sums).
const LANES: usize = 8;
/// Cells a vector of the AVX-512 path holds.
const WIDE_LANES: usize = 16;

/// Dense weights W (cells × lights) in 16-bit fixed point, packed for
/// [`cells_of_rows`]: for each vector of eight cells and each pair of
/// lights, the eight cells' two weights interleaved (one `vpmaddwd`
/// operand).
#[derive(Debug, Clone)]
pub struct FixedWeights {
    packed: Vec<i16>,
    /// The same weights for vectors of sixteen cells (the AVX-512 path).
    packed_wide: Vec<i16>,
    cells: usize,
    lights: usize,
    /// Pairs of lights (the last padded with a zero weight).
    pairs: usize,
    /// A sum's value: 1 / (2ˢ · 32767).
    scale: f32,
}

impl FixedWeights {
    /// W (row-major, `cells` × `lights`) in fixed point; `None` when its
    /// weights are so large that rounding them would move a cell by more
    /// than 5·10⁻⁴ (RMS), or not finite (apply W in f32 then).
    pub fn new(w: &[f32], cells: usize, lights: usize) -> Option<Self> {
        assert_eq!(w.len(), cells * lights, "a cells × lights matrix");
        if cells == 0 || lights == 0 || w.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let max_abs = w.iter().fold(0.0f64, |m, &v| m.max(v.abs() as f64));
        let row_abs = w
            .chunks_exact(lights)
            .map(|r| r.iter().map(|v| v.abs() as f64).sum::<f64>())
            .fold(0.0f64, f64::max);
        if max_abs == 0.0 {
            return None;
        }
        // |w·2ˢ| ≤ 32767, and a row's Σ|round(w·2ˢ)|·32767 (every sample 1)
        // below 2³¹: Σ|w|·2ˢ plus half a unit a light for the rounding.
        let by_weight = (32767.0 / max_abs).log2().floor();
        let by_sum = ((2f64.powi(31) - 1.0) / 32767.0 - lights as f64 / 2.0).max(1.0) / row_abs;
        let by_sum = by_sum.log2();
        let s = by_weight.min(by_sum.floor()).min(24.0);
        // A weight of 1, quantised: 2ˢ.
        let weight_one = 2f64.powi(s as i32);
        // The rounding of weights (to 2⁻ˢ) and samples (to 1/32767) moves
        // a cell by about √(lights/12 · (2⁻²ˢ + (max|w|/32767)²)) (RMS):
        // above 5·10⁻⁴ (0.13 of an 8-bit code step) W stays f32 (a
        // spline extrapolating far past its lights has weights of 9 and
        // row sums of 36; a 49-light dome's are 1.07 and 5, s = 13, 2.5·10⁻⁴).
        let rms =
            (lights as f64 / 12.0 * (weight_one.powi(-2) + (max_abs / 32767.0).powi(2))).sqrt();
        if rms > MAX_RMS_ERROR {
            return None;
        }
        let pairs = lights.div_ceil(2);
        let vectors = cells.div_ceil(LANES);
        let mut packed = vec![0i16; vectors * pairs * 2 * LANES];
        let mut packed_wide = vec![0i16; cells.div_ceil(WIDE_LANES) * pairs * 2 * WIDE_LANES];
        for (i, row) in w.chunks_exact(lights).enumerate() {
            let (v, k) = (i / LANES, i % LANES);
            let (vw, kw) = (i / WIDE_LANES, i % WIDE_LANES);
            for (l, &wt) in row.iter().enumerate() {
                let q = (wt as f64 * weight_one).round().clamp(-32767.0, 32767.0) as i16;
                packed[((v * pairs + l / 2) * LANES + k) * 2 + l % 2] = q;
                packed_wide[((vw * pairs + l / 2) * WIDE_LANES + kw) * 2 + l % 2] = q;
            }
        }
        Some(Self {
            packed,
            packed_wide,
            cells,
            lights,
            pairs,
            scale: (1.0 / (weight_one * SAMPLE_ONE as f64)) as f32,
        })
    }
}

/// Whether every sample lies in [0, 1] (the range [`quantise_rows`]
/// takes); false for NaN.
pub fn in_unit_range(samples: &[&[f32]]) -> bool {
    samples
        .iter()
        .all(|s| s.iter().fold(true, |ok, v| ok & (0.0..=1.0).contains(v)))
}

/// The quantised samples of sample rows into `out`, `samples[l][r]` row
/// r's sample under light l (every slice as long, and in [0, 1]: see
/// [`in_unit_range`]; others are clamped), pair-major: `out[p·rows + r]`
/// holds row r's samples of lights 2p and 2p + 1 as one 32-bit word (low
/// half the first), so each pair's words are written in a run.
pub fn quantise_rows(fw: &FixedWeights, samples: &[&[f32]], out: &mut Vec<u32>) {
    assert_eq!(samples.len(), fw.lights, "one sample slice a light");
    let rows = samples[0].len();
    out.clear();
    out.resize(rows * fw.pairs, 0);
    let q = |v: f32| {
        // max/min take the number over NaN (clamp would keep the NaN): v
        // lies in [0, 1] after them.
        #[allow(clippy::manual_clamp)]
        let v = v.max(0.0).min(1.0) * SAMPLE_ONE + 0.5;
        // SAFETY: v is finite and within [0.5, 32767.5], an i32's range;
        // truncation of v·32767 + ½ (≥ 0) rounds to nearest. (The checked
        // conversion kept this loop scalar: 3 % of a dome's compress.)
        unsafe { v.to_int_unchecked::<i32>() as u32 }
    };
    for (pair, o) in samples.chunks(2).zip(out.chunks_exact_mut(rows.max(1))) {
        let first = &pair[0][..rows];
        match pair.get(1) {
            Some(second) => {
                for ((o, &a), &b) in o.iter_mut().zip(first).zip(&second[..rows]) {
                    *o = q(a) | q(b) << 16;
                }
            }
            None => o.iter_mut().zip(first).for_each(|(o, &a)| *o = q(a)),
        }
    }
}

/// `out[r·N + i]` = `Σₗ W[i][l] · s_r[l]` for every row r of `q` (from
/// [`quantise_rows`]; N = the cells), as exact integer sums times one
/// scale, so every path gives the same bits.
pub fn cells_of_rows(fw: &FixedWeights, q: &[u32], out: &mut [f32]) {
    let rows = q.len() / fw.pairs.max(1);
    assert_eq!(q.len(), rows * fw.pairs, "whole rows of light pairs");
    assert_eq!(out.len(), rows * fw.cells, "N cells a row");
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512bw") {
        // SAFETY: the CPU has AVX-512BW (and so F); the lengths were checked
        // above and the wide packed weights hold whole vectors of every pair.
        unsafe { avx512::cells_of_rows(fw, q, out) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2; the lengths were checked above and the
        // packed weights hold whole vectors of every pair.
        unsafe { avx2::cells_of_rows(fw, q, out) };
        return;
    }
    cells_of_rows_scalar(fw, q, out);
}

/// The scalar path of [`cells_of_rows`] (also its reference in the tests).
fn cells_of_rows_scalar(fw: &FixedWeights, q: &[u32], out: &mut [f32]) {
    let rows = q.len() / fw.pairs.max(1);
    for (r, o) in out.chunks_exact_mut(fw.cells).enumerate() {
        for (i, o) in o.iter_mut().enumerate() {
            let (v, k) = (i / LANES, i % LANES);
            let mut acc = 0i32;
            for (p, &pair) in q.iter().skip(r).step_by(rows).enumerate() {
                let at = ((v * fw.pairs + p) * LANES + k) * 2;
                let (w0, w1) = (fw.packed[at] as i32, fw.packed[at + 1] as i32);
                let (s0, s1) = ((pair & 0xFFFF) as i32, (pair >> 16) as i32);
                acc += w0 * s0 + w1 * s1;
            }
            *o = acc as f32 * fw.scale;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{FixedWeights, LANES};
    use std::arch::x86_64::*;

    /// Rows a step (each pair's samples broadcast from memory, once for
    /// the step's vectors).
    const ROWS: usize = 6;
    /// Vectors of eight cells a step: 6 × 2 accumulators, 2 weight vectors
    /// and a broadcast stay within the 16 registers.
    const VECTORS: usize = 2;

    /// See [`super::cells_of_rows`].
    ///
    /// # Safety
    /// The CPU has AVX2; `q` holds `fw.pairs` words a row (pair-major) and
    /// `out` `fw.cells` values a row.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn cells_of_rows(fw: &FixedWeights, q: &[u32], out: &mut [f32]) {
        let (n, pairs) = (fw.cells, fw.pairs);
        let rows = q.len() / pairs;
        let vectors = n.div_ceil(LANES);
        for r0 in (0..rows).step_by(ROWS) {
            // A short last step repeats its last row and stores only its own.
            let own = ROWS.min(rows - r0);
            let row: [usize; ROWS] = std::array::from_fn(|r| r0 + r.min(own - 1));
            let mut v0 = 0;
            while v0 < vectors {
                if vectors - v0 == 1 {
                    unsafe { step::<1>(fw, q, out, row, own, v0) };
                } else {
                    unsafe { step::<VECTORS>(fw, q, out, row, own, v0) };
                }
                v0 += VECTORS;
            }
        }
    }

    /// Cells of vectors v0 .. v0 + C for the rows `row` (the first `own`
    /// distinct and stored).
    ///
    /// # Safety
    /// As [`cells_of_rows`]; v0 + C ≤ the cells' vectors.
    #[target_feature(enable = "avx2")]
    unsafe fn step<const C: usize>(
        fw: &FixedWeights,
        q: &[u32],
        out: &mut [f32],
        row: [usize; ROWS],
        own: usize,
        v0: usize,
    ) {
        let (n, pairs) = (fw.cells, fw.pairs);
        // SAFETY: vectors v0 .. v0 + C hold every pair's 16 weights, and q
        // holds pairs × rows words (pair p of row r at p·rows + r).
        let w: [*const __m256i; C] = std::array::from_fn(|c| unsafe {
            fw.packed.as_ptr().add((v0 + c) * pairs * 2 * LANES) as *const __m256i
        });
        let rows = q.len() / pairs;
        let qr: [*const i32; ROWS] =
            std::array::from_fn(|r| unsafe { q.as_ptr().add(row[r]) as *const i32 });
        let mut acc = [[_mm256_setzero_si256(); C]; ROWS];
        for p in 0..pairs {
            // SAFETY: p < pairs (see above).
            let wv: [__m256i; C] =
                std::array::from_fn(|c| unsafe { _mm256_loadu_si256(w[c].add(p)) });
            for r in 0..ROWS {
                let s = _mm256_set1_epi32(unsafe { *qr[r].add(p * rows) });
                for c in 0..C {
                    acc[r][c] = _mm256_add_epi32(acc[r][c], _mm256_madd_epi16(wv[c], s));
                }
            }
        }
        let scale = _mm256_set1_ps(fw.scale);
        for r in 0..own {
            let dst = &mut out[row[r] * n..(row[r] + 1) * n];
            for c in 0..C {
                let y = _mm256_mul_ps(_mm256_cvtepi32_ps(acc[r][c]), scale);
                let at = (v0 + c) * LANES;
                if at + LANES <= n {
                    // SAFETY: cells at .. at + 8 lie in the row.
                    unsafe { _mm256_storeu_ps(dst.as_mut_ptr().add(at), y) };
                } else {
                    let mut lanes = [0.0f32; LANES];
                    // SAFETY: lanes holds eight values.
                    unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), y) };
                    dst[at..].copy_from_slice(&lanes[..n - at]);
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{FixedWeights, WIDE_LANES};
    use std::arch::x86_64::*;

    /// Rows a step (each pair's samples broadcast from memory, once for
    /// the step's vectors).
    const ROWS: usize = 6;
    /// Vectors of sixteen cells a step: 6 × 2 accumulators.
    const VECTORS: usize = 2;

    /// See [`super::cells_of_rows`]; the AVX2 path's steps with sixteen
    /// cells a vector.
    ///
    /// # Safety
    /// The CPU has AVX-512BW; `q` holds `fw.pairs` words a row (pair-major)
    /// and `out` `fw.cells` values a row.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub(super) unsafe fn cells_of_rows(fw: &FixedWeights, q: &[u32], out: &mut [f32]) {
        let (n, pairs) = (fw.cells, fw.pairs);
        let rows = q.len() / pairs;
        let vectors = n.div_ceil(WIDE_LANES);
        for r0 in (0..rows).step_by(ROWS) {
            // A short last step repeats its last row and stores only its own.
            let own = ROWS.min(rows - r0);
            let row: [usize; ROWS] = std::array::from_fn(|r| r0 + r.min(own - 1));
            let mut v0 = 0;
            while v0 < vectors {
                if vectors - v0 == 1 {
                    unsafe { step::<1>(fw, q, out, row, own, v0) };
                } else {
                    unsafe { step::<VECTORS>(fw, q, out, row, own, v0) };
                }
                v0 += VECTORS;
            }
        }
    }

    /// Cells of vectors v0 .. v0 + C for the rows `row` (the first `own`
    /// distinct and stored).
    ///
    /// # Safety
    /// As [`cells_of_rows`]; v0 + C ≤ the cells' vectors.
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn step<const C: usize>(
        fw: &FixedWeights,
        q: &[u32],
        out: &mut [f32],
        row: [usize; ROWS],
        own: usize,
        v0: usize,
    ) {
        let (n, pairs) = (fw.cells, fw.pairs);
        // SAFETY: vectors v0 .. v0 + C hold every pair's 32 weights, and q
        // holds pairs × rows words (pair p of row r at p·rows + r).
        let w: [*const __m512i; C] = std::array::from_fn(|c| unsafe {
            fw.packed_wide
                .as_ptr()
                .add((v0 + c) * pairs * 2 * WIDE_LANES) as *const __m512i
        });
        let rows = q.len() / pairs;
        let qr: [*const i32; ROWS] =
            std::array::from_fn(|r| unsafe { q.as_ptr().add(row[r]) as *const i32 });
        let mut acc = [[_mm512_setzero_si512(); C]; ROWS];
        for p in 0..pairs {
            // SAFETY: p < pairs (see above).
            let wv: [__m512i; C] =
                std::array::from_fn(|c| unsafe { _mm512_loadu_si512(w[c].add(p)) });
            for r in 0..ROWS {
                let s = _mm512_set1_epi32(unsafe { *qr[r].add(p * rows) });
                for c in 0..C {
                    acc[r][c] = _mm512_add_epi32(acc[r][c], _mm512_madd_epi16(wv[c], s));
                }
            }
        }
        let scale = _mm512_set1_ps(fw.scale);
        for r in 0..own {
            let dst = &mut out[row[r] * n..(row[r] + 1) * n];
            for c in 0..C {
                let y = _mm512_mul_ps(_mm512_cvtepi32_ps(acc[r][c]), scale);
                let at = (v0 + c) * WIDE_LANES;
                let keep = WIDE_LANES.min(n - at);
                // SAFETY: cells at .. at + keep lie in the row; the mask
                // stores only those.
                unsafe {
                    _mm512_mask_storeu_ps(
                        dst.as_mut_ptr().add(at),
                        ((1u32 << keep) - 1) as __mmask16,
                        y,
                    )
                };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::uniform;

    #[test]
    fn fixed_point_cells_match_the_f64_sums_and_every_path_agrees() {
        // Odd sizes: a last vector of five cells, an unpaired light, a
        // short last step of rows; weights of both signs as a spline's.
        for (cells, lights, rows) in [(349, 49, 11), (13, 3, 4), (8, 2, 1), (21, 50, 7)] {
            let mut u = uniform(cells as u64 * 31 + lights as u64);
            let w: Vec<f32> = (0..cells * lights)
                .map(|_| (0.3 * u() - 0.1) * 4.0 / lights as f32)
                .collect();
            let s: Vec<f32> = (0..rows * lights).map(|_| u()).collect();
            let fw = FixedWeights::new(&w, cells, lights).expect("weights fit");
            let by_light: Vec<Vec<f32>> = (0..lights)
                .map(|l| (0..rows).map(|r| s[r * lights + l]).collect())
                .collect();
            let slices: Vec<&[f32]> = by_light.iter().map(Vec::as_slice).collect();
            assert!(in_unit_range(&slices));
            let mut q = Vec::new();
            quantise_rows(&fw, &slices, &mut q);
            let mut fast = vec![0.0f32; rows * cells];
            let mut slow = vec![0.0f32; rows * cells];
            cells_of_rows(&fw, &q, &mut fast);
            cells_of_rows_scalar(&fw, &q, &mut slow);
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                let mut narrow = vec![0.0f32; rows * cells];
                // SAFETY: the CPU has AVX2; the lengths as above.
                unsafe { avx2::cells_of_rows(&fw, &q, &mut narrow) };
                assert_eq!(
                    narrow.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    slow.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    "AVX2: {cells} cells, {lights} lights"
                );
            }
            assert_eq!(
                fast.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                slow.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "{cells} cells, {lights} lights"
            );
            for r in 0..rows {
                for i in 0..cells {
                    let exact: f64 = (0..lights)
                        .map(|l| w[i * lights + l] as f64 * s[r * lights + l] as f64)
                        .sum();
                    let got = fast[r * cells + i] as f64;
                    // Each weight within half its unit 2⁻ˢ (= scale · 32767)
                    // and each sample within 1/65534.
                    let unit = fw.scale as f64 * 32767.0;
                    let bound = lights as f64 * (unit / 2.0 + 0.8 / 65534.0) + 1e-6;
                    assert!((got - exact).abs() <= bound, "{got} vs {exact}");
                }
            }
        }
    }

    #[test]
    fn samples_outside_the_unit_range_and_huge_weights_are_told() {
        assert!(FixedWeights::new(&[0.5f32; 6], 3, 2).is_some());
        let inside = |a: f32, b: f32| in_unit_range(&[&[0.5, a], &[b, 0.5]]);
        assert!(!inside(0.2, 1.5));
        assert!(!inside(0.2, -0.1));
        assert!(!inside(f32::NAN, 0.1));
        assert!(inside(0.0, 1.0));
        // Outside it, quantise_rows clamps (NaN to 0) rather than wrap.
        let mut q = Vec::new();
        let fw = FixedWeights::new(&[0.5f32; 4], 1, 4).unwrap();
        quantise_rows(&fw, &[&[f32::NAN], &[1.5], &[-2.0], &[0.5]], &mut q);
        assert_eq!(q, vec![32767 << 16, 16384 << 16]);
        assert!(FixedWeights::new(&[1e3, 0.0], 1, 2).is_none());
        // Row sums of 72 over 30 lights (a spline far past its lights).
        let wild: Vec<f32> = (0..60)
            .map(|i| if i % 2 == 0 { 2.4 } else { -2.4 })
            .collect();
        assert!(FixedWeights::new(&wild, 2, 30).is_none());
        assert!(FixedWeights::new(&[f32::INFINITY, 0.0], 1, 2).is_none());
        assert!(FixedWeights::new(&[0.0, 0.0], 1, 2).is_none());
    }

    #[test]
    fn a_sample_of_one_under_weights_of_one_sums_to_one() {
        // The scale undoes both quantisations exactly at the ends.
        let fw = FixedWeights::new(&[1.0, 0.0, 0.0, 1.0], 2, 2).unwrap();
        let mut q = Vec::new();
        quantise_rows(&fw, &[&[1.0], &[0.0]], &mut q);
        let mut out = vec![0.0f32; 2];
        cells_of_rows(&fw, &q, &mut out);
        assert!((out[0] - 1.0).abs() < 1e-6 && out[1] == 0.0, "{out:?}");
    }
}
