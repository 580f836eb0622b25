//! Colour encodings: sRGB transfer function and display tone maps.

/// sRGB-encoded value in [0, 1] → linear.
#[inline]
pub fn srgb_to_linear(v: f32) -> f32 {
    if v <= 0.04045 {
        v / 12.92
    } else {
        ((v + 0.055) / 1.055).powf(2.4)
    }
}

/// Linear value → sRGB-encoded value, clamped to [0, 1].
#[inline]
pub fn linear_to_srgb(v: f32) -> f32 {
    let v = if v.is_nan() { 0.0 } else { v.clamp(0.0, 1.0) };
    if v <= 0.003_130_8 {
        v * 12.92
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

/// The sRGB curve extended to every real value, for interpolating in
/// encoded values: as [`linear_to_srgb`] on [0, 1], continued by the same
/// formula above 1 (HDR values) and mirrored for negative values (an odd
/// function, so a spline's undershoot stays smooth).
#[inline]
pub fn encode_extended(v: f32) -> f32 {
    let a = v.abs();
    let e = if a <= 0.003_130_8 {
        a * 12.92
    } else {
        1.055 * a.powf(1.0 / 2.4) - 0.055
    };
    e.copysign(v)
}

/// The power segment of [`encode_extended`], 1.055·a^(1/2.4) − 0.055, at
/// the start of every bucket of f32 values that share their top 16 bits
/// (sign clear: exponent and 7 mantissa bits), one past the last finite
/// bucket for the interpolation. (Below the segment's start the linear one
/// is computed, so no bucket straddles the kink.)
static ENCODE_BUCKETS: std::sync::LazyLock<Vec<f32>> = std::sync::LazyLock::new(|| {
    (0..=0x7F80u32)
        .map(|i| {
            // The end of the last finite bucket is 2¹²⁸ (as f32, infinity).
            let a = if i == 0x7F80 {
                2f64.powi(128)
            } else {
                f32::from_bits(i << 16) as f64
            };
            (1.055 * a.powf(1.0 / 2.4) - 0.055) as f32
        })
        .collect()
});

/// [`encode_extended`] of every value in place, by linear interpolation in
/// a table of the f32 values' top 16 bits (error ≤ 2·10⁻⁶ of |e| + 0.055,
/// at any magnitude: 10⁻⁷ at the low end, 3·10⁻⁵ of an 8-bit code step):
/// compress encodes every sample of every band it reads when interpolating
/// in encoded values, and `powf` there was a sixteenth of a JPEG dome's
/// time. Non-finite values go the exact way.
pub fn encode_extended_in_place(values: &mut [f32]) {
    let t = ENCODE_BUCKETS.as_slice();
    for v in values {
        let a = v.abs();
        if a <= 0.003_130_8 {
            *v = (a * 12.92).copysign(*v);
        } else if a < f32::INFINITY {
            let bits = a.to_bits();
            let i = (bits >> 16) as usize;
            let f = (bits & 0xFFFF) as f32 * (1.0 / 65536.0);
            // A finite value's bucket is below 0x7F80, so i + 1 is in the table.
            let e = t[i] + f * (t[i + 1] - t[i]);
            *v = e.copysign(*v);
        } else {
            *v = encode_extended(*v);
        }
    }
}

/// Pieces of [`decode_extended`]'s power segment over [0, 1], each 1/8 wide.
const DECODE_PIECES: usize = 8;

/// Terms of each piece's polynomial (degree 5).
const DECODE_TERMS: usize = 6;

/// `((x + 0.055) / 1.055)^2.4` on piece k = ⌊8x⌋ (x in [0.04045, 1]) as a
/// polynomial in u = x − k/8: `c[j][k]` is the coefficient of uʲ, the
/// interpolant at six Chebyshev nodes of the piece (solved in f64; relative
/// error ≤ 5·10⁻⁷ in f32, tested). Stored coefficient-major so that AVX2
/// picks a piece's coefficient for eight values by one permute.
static DECODE_POLY: std::sync::LazyLock<[[f32; DECODE_PIECES]; DECODE_TERMS]> =
    std::sync::LazyLock::new(|| {
        let f = |x: f64| ((x + 0.055) / 1.055).powf(2.4);
        let mut c = [[0.0f32; DECODE_PIECES]; DECODE_TERMS];
        for k in 0..DECODE_PIECES {
            let origin = k as f64 / DECODE_PIECES as f64;
            // Piece 0 is fitted where it is used, from the linear segment's end.
            let lo = if k == 0 { 0.04045 } else { origin };
            let hi = (k + 1) as f64 / DECODE_PIECES as f64;
            let nodes: Vec<f64> = (0..DECODE_TERMS)
                .map(|j| {
                    let t = ((2 * j + 1) as f64 * std::f64::consts::PI / (2 * DECODE_TERMS) as f64)
                        .cos();
                    (lo + hi) / 2.0 + (hi - lo) / 2.0 * t
                })
                .collect();
            let v = nalgebra::DMatrix::from_fn(DECODE_TERMS, DECODE_TERMS, |r, j| {
                (nodes[r] - origin).powi(j as i32)
            });
            let y = nalgebra::DVector::from_iterator(DECODE_TERMS, nodes.iter().map(|&x| f(x)));
            let sol = v.lu().solve(&y).expect("Chebyshev nodes are distinct");
            for j in 0..DECODE_TERMS {
                c[j][k] = sol[j] as f32;
            }
        }
        c
    });

/// The inverse of [`encode_extended`]. On [0.04045, 1] (every value an
/// 8-bit photograph's interpolation makes) by a piecewise polynomial
/// (relative error ≤ 5·10⁻⁷): compress decodes every interpolated cell
/// value of every pixel, and `powf` there took a third of the time on a JPEG
/// dome (a table with gathers, after it, a fifth).
#[inline]
pub fn decode_extended(e: f32) -> f32 {
    decode_in(&DECODE_POLY, e)
}

/// [`decode_extended`] of every value in place, the same values bit for
/// bit: sixteen at a time by AVX-512, or eight by AVX2 and FMA, where the
/// CPU has them.
pub fn decode_extended_in_place(values: &mut [f32]) {
    let c = &*DECODE_POLY;
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F.
        unsafe { decode_avx512(c, values) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has AVX2 and FMA.
        unsafe { decode_avx2(c, values) };
        return;
    }
    for v in values {
        *v = decode_in(c, *v);
    }
}

/// [`decode_extended_in_place`] on AVX2: each coefficient of eight values'
/// pieces picked by one permute, Horner's rule by fused multiply-adds; a
/// group holding a value past 1 or NaN goes the scalar way. The same
/// operations in the same order as [`decode_in`].
///
/// # Safety
/// The CPU has AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn decode_avx2(c: &[[f32; DECODE_PIECES]; DECODE_TERMS], values: &mut [f32]) {
    use std::arch::x86_64::*;
    let mut groups = values.chunks_exact_mut(8);
    let sign_bit = _mm256_set1_ps(-0.0);
    // SAFETY: each row of c holds eight values.
    let coef: [__m256; DECODE_TERMS] =
        std::array::from_fn(|j| unsafe { _mm256_loadu_ps(c[j].as_ptr()) });
    for g in &mut groups {
        // SAFETY: g holds eight values.
        unsafe {
            let e = _mm256_loadu_ps(g.as_ptr());
            let a = _mm256_andnot_ps(sign_bit, e);
            let past_one = _mm256_cmp_ps::<_CMP_NLE_UQ>(a, _mm256_set1_ps(1.0));
            if _mm256_movemask_ps(past_one) != 0 {
                for v in g {
                    *v = decode_in(c, *v);
                }
                continue;
            }
            let k = _mm256_min_epi32(
                _mm256_cvttps_epi32(_mm256_mul_ps(a, _mm256_set1_ps(DECODE_PIECES as f32))),
                _mm256_set1_epi32(DECODE_PIECES as i32 - 1),
            );
            let u = _mm256_sub_ps(
                a,
                _mm256_mul_ps(
                    _mm256_cvtepi32_ps(k),
                    _mm256_set1_ps(1.0 / DECODE_PIECES as f32),
                ),
            );
            let mut y = _mm256_permutevar8x32_ps(coef[DECODE_TERMS - 1], k);
            for j in (0..DECODE_TERMS - 1).rev() {
                y = _mm256_fmadd_ps(y, u, _mm256_permutevar8x32_ps(coef[j], k));
            }
            let linear = _mm256_mul_ps(a, _mm256_set1_ps(1.0 / 12.92));
            let low = _mm256_cmp_ps::<_CMP_LE_OQ>(a, _mm256_set1_ps(0.04045));
            let v = _mm256_blendv_ps(y, linear, low);
            _mm256_storeu_ps(g.as_mut_ptr(), _mm256_or_ps(v, _mm256_and_ps(e, sign_bit)));
        }
    }
    for v in groups.into_remainder() {
        *v = decode_in(c, *v);
    }
}

/// [`decode_avx2`] sixteen values at a time (the same operations: the
/// same bits).
///
/// # Safety
/// The CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn decode_avx512(c: &[[f32; DECODE_PIECES]; DECODE_TERMS], values: &mut [f32]) {
    use std::arch::x86_64::*;
    let mut groups = values.chunks_exact_mut(16);
    let sign_bit = _mm512_set1_ps(-0.0);
    // The eight pieces' coefficients in the low half (the indices are 0..8).
    let coef: [__m512; DECODE_TERMS] = std::array::from_fn(|j| {
        let mut wide = [0.0f32; 16];
        wide[..DECODE_PIECES].copy_from_slice(&c[j]);
        // SAFETY: wide holds sixteen values.
        unsafe { _mm512_loadu_ps(wide.as_ptr()) }
    });
    for g in &mut groups {
        // SAFETY: g holds sixteen values.
        unsafe {
            let e = _mm512_loadu_ps(g.as_ptr());
            let a = _mm512_abs_ps(e);
            let past_one = _mm512_cmp_ps_mask::<_CMP_NLE_UQ>(a, _mm512_set1_ps(1.0));
            if past_one != 0 {
                for v in g {
                    *v = decode_in(c, *v);
                }
                continue;
            }
            let k = _mm512_min_epi32(
                _mm512_cvttps_epi32(_mm512_mul_ps(a, _mm512_set1_ps(DECODE_PIECES as f32))),
                _mm512_set1_epi32(DECODE_PIECES as i32 - 1),
            );
            let u = _mm512_sub_ps(
                a,
                _mm512_mul_ps(
                    _mm512_cvtepi32_ps(k),
                    _mm512_set1_ps(1.0 / DECODE_PIECES as f32),
                ),
            );
            let mut y = _mm512_permutexvar_ps(k, coef[DECODE_TERMS - 1]);
            for j in (0..DECODE_TERMS - 1).rev() {
                y = _mm512_fmadd_ps(y, u, _mm512_permutexvar_ps(k, coef[j]));
            }
            let linear = _mm512_mul_ps(a, _mm512_set1_ps(1.0 / 12.92));
            let low = _mm512_cmp_ps_mask::<_CMP_LE_OQ>(a, _mm512_set1_ps(0.04045));
            let v = _mm512_mask_blend_ps(low, y, linear);
            let signed = _mm512_castsi512_ps(_mm512_or_si512(
                _mm512_castps_si512(v),
                _mm512_and_si512(_mm512_castps_si512(e), _mm512_castps_si512(sign_bit)),
            ));
            _mm512_storeu_ps(g.as_mut_ptr(), signed);
        }
    }
    for v in groups.into_remainder() {
        *v = decode_in(c, *v);
    }
}

/// [`decode_extended`] with its polynomial pieces `c`.
#[inline(always)]
fn decode_in(c: &[[f32; DECODE_PIECES]; DECODE_TERMS], e: f32) -> f32 {
    let a = e.abs();
    let v = if a <= 0.04045 {
        a * (1.0 / 12.92)
    } else if a <= 1.0 {
        let k = ((a * DECODE_PIECES as f32) as usize).min(DECODE_PIECES - 1);
        let u = a - k as f32 * (1.0 / DECODE_PIECES as f32);
        let mut y = c[DECODE_TERMS - 1][k];
        for j in (0..DECODE_TERMS - 1).rev() {
            y = y.mul_add(u, c[j][k]);
        }
        y
    } else {
        ((a + 0.055) / 1.055).powf(2.4)
    };
    v.copysign(e)
}

/// The ACES filmic curve (Narkowicz 2015 fit), linear → display-linear [0, 1].
#[inline]
pub fn aces_filmic(v: f32) -> f32 {
    let v = v.max(0.0);
    let (a, b, c, d, e) = (2.51, 0.03, 2.43, 0.59, 0.14);
    ((v * (a * v + b)) / (v * (c * v + d) + e)).clamp(0.0, 1.0)
}

/// Rec.709 luminance of linear RGB.
#[inline]
pub fn luminance(rgb: &[f32]) -> f32 {
    0.2126 * rgb[0] + 0.7152 * rgb[1] + 0.0722 * rgb[2]
}

/// Exposure in stops that brings the 99th percentile of the luminance of
/// `pixels` (interleaved RGB) to 0.8: a sensible default for previews of
/// scene-referred images. 0 for a black image.
pub fn auto_exposure_ev(pixels: &[f32]) -> f32 {
    let mut lum: Vec<f32> = luminance_sample(pixels, 1).collect();
    exposure_for_luminances(&mut lum)
}

/// Every `stride`-th pixel's luminance (interleaved RGB), the finite
/// positive ones: a sample for [`exposure_for_luminances`], e.g. pooled
/// over the frames of a sequence.
pub fn luminance_sample(pixels: &[f32], stride: usize) -> impl Iterator<Item = f32> + '_ {
    pixels
        .chunks_exact(3)
        .step_by(stride.max(1))
        .map(luminance)
        .filter(|v| v.is_finite() && *v > 0.0)
}

/// [`auto_exposure_ev`] of a luminance sample (reordered in place).
pub fn exposure_for_luminances(lum: &mut [f32]) -> f32 {
    if lum.is_empty() {
        return 0.0;
    }
    let k = ((lum.len() - 1) as f64 * 0.99) as usize;
    let (_, p99, _) = lum.select_nth_unstable_by(k, f32::total_cmp);
    (0.8 / *p99).log2()
}

/// Per-frame exposures smoothed in time: the mean of each frame's own
/// exposure and its neighbours' within `radius` frames (a box filter in
/// stops), so a time-lapse brightens and darkens without flicker.
pub fn smoothed_exposures(per_frame_ev: &[f32], radius: usize) -> Vec<f32> {
    (0..per_frame_ev.len())
        .map(|i| {
            let lo = i.saturating_sub(radius);
            let hi = (i + radius + 1).min(per_frame_ev.len());
            let w = &per_frame_ev[lo..hi];
            w.iter().sum::<f32>() / w.len() as f32
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tabulated_encoding_follows_the_formula() {
        let mut values: Vec<f32> = (0..200_000)
            .map(|i| {
                // Every magnitude from 1e-9 to 1e3, both signs, and the ends.
                let x = 10f32.powf(-9.0 + 12.0 * i as f32 / 200_000.0);
                if i % 2 == 0 { x } else { -x }
            })
            .chain([0.0, -0.0, 0.003_130_8, 1.0, f32::MAX, f32::INFINITY])
            .collect();
        let want: Vec<f32> = values.iter().map(|&v| encode_extended(v)).collect();
        encode_extended_in_place(&mut values);
        for (&got, &w) in values.iter().zip(&want) {
            assert!(
                got == w || (got - w).abs() <= 2e-6 * (w.abs() + 0.055),
                "{got} vs {w}"
            );
        }
        let mut nan = [f32::NAN];
        encode_extended_in_place(&mut nan);
        assert!(nan[0].is_nan());
        // And back, as the in-place decoding does it (eight at a time on
        // AVX2: groups with values past 1 and a tail of 5 included).
        let mut encoded = want.clone();
        encoded
            .extend((0..4101).map(|i| (i as f32 / 4096.0) * if i % 3 == 0 { -1.0 } else { 1.0 }));
        let mut back = encoded.clone();
        decode_extended_in_place(&mut back);
        for (&b, &w) in back.iter().zip(&encoded) {
            assert_eq!(b.to_bits(), decode_extended(w).to_bits(), "{w}");
        }
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            // The AVX2 path too where the AVX-512 one is taken.
            let mut narrow = encoded.clone();
            // SAFETY: the CPU has AVX2 and FMA.
            unsafe { decode_avx2(&DECODE_POLY, &mut narrow) };
            for (&b, &w) in narrow.iter().zip(&encoded) {
                assert_eq!(b.to_bits(), decode_extended(w).to_bits(), "AVX2: {w}");
            }
        }
        let mut odd = [f32::NAN, 0.5, -0.01, 2.0, 0.3, 0.2, 0.1, 0.04];
        let want_odd = odd.map(decode_extended);
        decode_extended_in_place(&mut odd);
        assert!(odd[0].is_nan());
        assert_eq!(
            odd[1..].iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            want_odd[1..]
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>()
        );
    }

    #[test]
    fn srgb_round_trip() {
        for i in 0..=255 {
            let e = i as f32 / 255.0;
            let back = linear_to_srgb(srgb_to_linear(e));
            assert!((back - e).abs() < 1e-5, "{e} -> {back}");
        }
        assert!((srgb_to_linear(0.5) - 0.214_041).abs() < 1e-5);
    }

    #[test]
    fn auto_exposure_maps_the_99th_percentile_to_0_8() {
        let px: Vec<f32> = (0..300).map(|i| (i / 3) as f32 * 0.1).collect();
        let ev = auto_exposure_ev(&px);
        assert!((9.8 * 2f32.powf(ev) - 0.8).abs() < 1e-4, "{ev}");
        assert_eq!(auto_exposure_ev(&[0.0; 6]), 0.0);
    }

    #[test]
    fn aces_is_monotone_and_bounded() {
        let mut last = -1.0;
        for i in 0..1000 {
            let y = aces_filmic(i as f32 * 0.02);
            assert!(y >= last && (0.0..=1.0).contains(&y));
            last = y;
        }
    }

    #[test]
    fn extended_encoding_round_trips_everywhere() {
        for v in [-3.0f32, -0.5, -0.001, 0.0, 0.002, 0.2, 0.9, 1.0, 4.0, 1e4] {
            let back = decode_extended(encode_extended(v));
            assert!((back - v).abs() <= 1e-5 * v.abs().max(1.0), "{v} -> {back}");
        }
        assert!((encode_extended(0.5) - linear_to_srgb(0.5)).abs() < 1e-7);
    }

    #[test]
    fn pooled_and_smoothed_exposures() {
        // A dark frame and a bright one: pooled, the bright one decides.
        let dark = vec![0.001f32; 300];
        let bright = vec![10.0f32; 300];
        let mut lum: Vec<f32> = luminance_sample(&dark, 1)
            .chain(luminance_sample(&bright, 1))
            .collect();
        let ev = exposure_for_luminances(&mut lum);
        assert!((ev - (0.8f32 / 10.0).log2()).abs() < 1e-4, "{ev}");
        assert_eq!(luminance_sample(&bright, 10).count(), 10);
        let s = smoothed_exposures(&[0.0, 3.0, 0.0, 3.0], 1);
        assert_eq!(s, vec![1.5, 1.0, 2.0, 1.5]);
    }

    #[test]
    fn the_decoding_polynomial_matches_the_curve() {
        // Every 8-bit code and 10⁵ values between, against the curve in f64.
        let exact = |e: f64| ((e + 0.055) / 1.055).powf(2.4);
        let mut worst = 0.0f64;
        for i in 0..=100_000 {
            let e = 0.04046 + (1.0 - 0.04046) * i as f64 / 100_000.0;
            let got = decode_extended(e as f32) as f64;
            worst = worst.max((got - exact(e as f32 as f64)).abs() / exact(e as f32 as f64));
        }
        assert!(worst < 5e-7, "worst relative error {worst}");
        for code in 0..=255u8 {
            let e = code as f32 / 255.0;
            let want = srgb_to_linear(e);
            assert!(
                (decode_extended(e) - want).abs() <= 5e-7 * want.max(1e-3),
                "code {code}"
            );
        }
        // Past 1, the formula.
        assert_eq!(decode_extended(2.0), ((2.0f32 + 0.055) / 1.055).powf(2.4));
        assert_eq!(decode_extended(-0.5), -decode_extended(0.5));
    }
}
