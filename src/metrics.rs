//! Image quality metrics: the measures of how a picture differs from a
//! reference, used by the cross-validated choice of [`crate::precompute::choose`]
//! and by the evaluation ([`crate::eval`]).

/// The paper's PSNR (Olsson et al. 2005, eq. 17–18): MAX is the maximum of
/// the reference; MSE is the squared error summed over the three colour
/// channels and divided by the pixel count (not by 3× the pixel count).
/// `reference` and `test` are interleaved RGB of equal length.
pub fn psnr_paper(reference: &[f32], test: &[f32]) -> f64 {
    let (max, sse) = peak_and_squared_error(reference, test);
    psnr_from(max, sse / (reference.len() / 3).max(1) as f64)
}

/// The maximum of `reference` and the squared error of `test` against it,
/// summed over every value: what both PSNRs are made of.
fn peak_and_squared_error(reference: &[f32], test: &[f32]) -> (f64, f64) {
    assert_eq!(reference.len(), test.len());
    let max = reference.iter().copied().fold(0.0f32, f32::max) as f64;
    let sse: f64 = reference
        .iter()
        .zip(test)
        .map(|(&a, &b)| (a as f64 - b as f64).powi(2))
        .sum();
    (max, sse)
}

/// Conventional PSNR: MAX of the reference, MSE per sample (all channels).
pub fn psnr(reference: &[f32], test: &[f32]) -> f64 {
    let (max, sse) = peak_and_squared_error(reference, test);
    psnr_from(max, sse / reference.len().max(1) as f64)
}

/// The RTI field's PSNR of 8-bit pictures: both images (linear values) are
/// encoded as the 8-bit photographs were (sRGB, or linear ×255), rounded to
/// codes 0–255, and PSNR = 10·log10(255² / MSE) with the MSE over all
/// values (every pixel and channel). This is the figure held-out
/// comparisons of RTI tools report.
pub fn psnr_8bit(reference: &[f32], test: &[f32], srgb: bool) -> f64 {
    assert_eq!(reference.len(), test.len());
    let sse = squared_error_8bit(reference, test, srgb);
    psnr_from(255.0, sse / reference.len().max(1) as f64)
}

/// A linear value as the 8-bit code a photograph would store (sRGB or
/// linear ×255, clamped, rounded); non-finite values give 0.
#[inline]
pub fn code_8bit(v: f32, srgb: bool) -> f64 {
    let v = if v.is_finite() {
        v.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let e = if srgb {
        crate::color::linear_to_srgb(v)
    } else {
        v
    };
    (e * 255.0).round() as f64
}

/// Σ (code(a) − code(b))² over all values (see [`code_8bit`]).
pub fn squared_error_8bit(reference: &[f32], test: &[f32], srgb: bool) -> f64 {
    reference
        .iter()
        .zip(test)
        .map(|(&a, &b)| (code_8bit(a, srgb) - code_8bit(b, srgb)).powi(2))
        .sum()
}

/// Mean ꟻLIP (Andersson et al. 2020, NVIDIA's implementation through the
/// `nv-flip` crate) of two 8-bit sRGB `width × height` RGB pictures: the
/// perceived difference per pixel in [0, 1] (0: none), averaged; at the
/// crate's default 67 pixels per degree (a 0.7 m viewing distance from a
/// 24-inch 4K monitor). Unlike PSNR it weighs what the eye sees: speckle and
/// lost edges count, a faint error in a highlight does not. Sizes must agree.
pub fn flip(reference: &[u8], test: &[u8], width: usize, height: usize) -> f64 {
    flip_with_map(reference, test, width, height).0
}

/// [`flip`] and its error map in ꟻLIP's own colours (the magma colour
/// map: black for no difference to pale yellow for the largest), RGB bytes.
pub fn flip_with_map(reference: &[u8], test: &[u8], width: usize, height: usize) -> (f64, Vec<u8>) {
    assert_eq!(reference.len(), width * height * 3);
    assert_eq!(test.len(), width * height * 3);
    let (w, h) = (width as u32, height as u32);
    let error = nv_flip::flip(
        nv_flip::FlipImageRgb8::with_data(w, h, reference),
        nv_flip::FlipImageRgb8::with_data(w, h, test),
        nv_flip::DEFAULT_PIXELS_PER_DEGREE,
    );
    let mean = nv_flip::FlipPool::from_image(&error).mean() as f64;
    (mean, error.apply_color_lut(&nv_flip::magma_lut()).to_vec())
}

/// The share of isolated outlier pixels of `test` against `reference`
/// (interleaved RGB, `width × height`): pixels whose error (the largest of
/// their three channels' absolute errors) exceeds 4× the median error of
/// their 3×3 neighbourhood (edge pixels use the neighbours they have) and
/// is above `floor` (so that exact images do not count). Speckle from
/// per-pixel alignment angles shows here while PSNR hardly moves.
pub fn isolated_outliers(
    reference: &[f32],
    test: &[f32],
    width: usize,
    height: usize,
    floor: f32,
) -> f64 {
    assert_eq!(reference.len(), width * height * 3);
    assert_eq!(test.len(), width * height * 3);
    let err: Vec<f32> = reference
        .chunks_exact(3)
        .zip(test.chunks_exact(3))
        .map(|(a, b)| (0..3).fold(0.0f32, |m, c| m.max((a[c] - b[c]).abs())))
        .collect();
    let mut count = 0usize;
    let mut near = Vec::with_capacity(9);
    for y in 0..height {
        for x in 0..width {
            let e = err[y * width + x];
            if e <= floor {
                continue;
            }
            near.clear();
            for yy in y.saturating_sub(1)..(y + 2).min(height) {
                for xx in x.saturating_sub(1)..(x + 2).min(width) {
                    near.push(err[yy * width + xx]);
                }
            }
            near.sort_by(f32::total_cmp);
            if e > 4.0 * near[near.len() / 2] {
                count += 1;
            }
        }
    }
    count as f64 / (width * height).max(1) as f64
}

/// Mean SSIM (Wang et al. 2004) of two single-channel `width × height`
/// images with values in [0, 1]: 11-tap Gaussian window (σ = 1.5),
/// K1 = 0.01, K2 = 0.03, averaged over the positions where the window fits
/// (edges clamped for images smaller than the window).
pub fn ssim(a: &[f32], b: &[f32], width: usize, height: usize) -> f64 {
    assert_eq!(a.len(), width * height);
    assert_eq!(b.len(), width * height);
    const R: isize = 5;
    let kernel: Vec<f64> = (-R..=R)
        .map(|i| (-(i * i) as f64 / (2.0 * 1.5 * 1.5)).exp())
        .collect();
    let ksum: f64 = kernel.iter().sum();
    let kernel: Vec<f64> = kernel.iter().map(|k| k / ksum).collect();
    let (w, h) = (width as isize, height as isize);
    let at =
        |img: &[f64], x: isize, y: isize| img[(y.clamp(0, h - 1) * w + x.clamp(0, w - 1)) as usize];
    let blur = |img: &[f64]| -> Vec<f64> {
        let mut tmp = vec![0.0; img.len()];
        for y in 0..h {
            for x in 0..w {
                tmp[(y * w + x) as usize] = (-R..=R)
                    .map(|i| kernel[(i + R) as usize] * at(img, x + i, y))
                    .sum();
            }
        }
        let mut out = vec![0.0; img.len()];
        for y in 0..h {
            for x in 0..w {
                out[(y * w + x) as usize] = (-R..=R)
                    .map(|i| kernel[(i + R) as usize] * at(&tmp, x, y + i))
                    .sum();
            }
        }
        out
    };
    let a: Vec<f64> = a.iter().map(|&v| v as f64).collect();
    let b: Vec<f64> = b.iter().map(|&v| v as f64).collect();
    let prod = |p: &[f64], q: &[f64]| p.iter().zip(q).map(|(x, y)| x * y).collect::<Vec<f64>>();
    let (ma, mb) = (blur(&a), blur(&b));
    let (saa, sbb, sab) = (
        blur(&prod(&a, &a)),
        blur(&prod(&b, &b)),
        blur(&prod(&a, &b)),
    );
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let (x0, x1) = if w > 2 * R { (R, w - R) } else { (0, w) };
    let (y0, y1) = if h > 2 * R { (R, h - R) } else { (0, h) };
    let mut sum = 0.0;
    let mut count = 0usize;
    for y in y0..y1 {
        for x in x0..x1 {
            let i = (y * w + x) as usize;
            let (mx, my) = (ma[i], mb[i]);
            let (vx, vy, cxy) = (saa[i] - mx * mx, sbb[i] - my * my, sab[i] - mx * my);
            sum += ((2.0 * mx * my + c1) * (2.0 * cxy + c2))
                / ((mx * mx + my * my + c1) * (vx + vy + c2));
            count += 1;
        }
    }
    sum / count.max(1) as f64
}

/// PSNR of a mean squared error for peak value `max` (∞ for no error).
pub fn psnr_from(max: f64, mse: f64) -> f64 {
    if mse <= 0.0 {
        f64::INFINITY
    } else {
        10.0 * (max * max / mse).log10()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn isolated_outliers_count_speckle_not_smooth_error() {
        let (w, h) = (20, 10);
        let reference: Vec<f32> = (0..w * h * 3).map(|i| (i % 13) as f32 * 0.05).collect();
        assert_eq!(isolated_outliers(&reference, &reference, w, h, 1e-6), 0.0);
        // A smooth error (the same everywhere) has no outliers.
        let shifted: Vec<f32> = reference.iter().map(|v| v + 0.1).collect();
        assert_eq!(isolated_outliers(&reference, &shifted, w, h, 1e-6), 0.0);
        // Five single pixels far off: five outliers of 200 pixels.
        let mut speckled = shifted.clone();
        for px in [0, 23, 77, 150, 199] {
            speckled[px * 3 + 1] += 2.0;
        }
        let share = isolated_outliers(&reference, &speckled, w, h, 1e-6);
        assert!((share - 5.0 / 200.0).abs() < 1e-12, "{share}");
    }

    #[test]
    fn ssim_is_one_for_equal_images_and_falls_with_noise() {
        let (w, h) = (32, 24);
        let a: Vec<f32> = (0..w * h)
            .map(|i| ((i % w) as f32 / w as f32) * 0.8 + 0.1)
            .collect();
        assert!((ssim(&a, &a, w, h) - 1.0).abs() < 1e-12);
        let noisy: Vec<f32> = a
            .iter()
            .enumerate()
            .map(|(i, v)| v + if i % 2 == 0 { 0.05 } else { -0.05 })
            .collect();
        let very: Vec<f32> = a
            .iter()
            .enumerate()
            .map(|(i, v)| v + if i % 2 == 0 { 0.2 } else { -0.2 })
            .collect();
        let (s1, s2) = (ssim(&a, &noisy, w, h), ssim(&a, &very, w, h));
        assert!(s1 < 0.99 && s2 < s1 && s2 > -1.0, "{s1} {s2}");
    }

    #[test]
    fn paper_psnr_is_conventional_minus_4_77_db() {
        let a = [1.0, 0.5, 0.25, 0.0, 0.1, 0.2];
        let b = [0.9, 0.5, 0.25, 0.1, 0.1, 0.2];
        let d = psnr(&a, &b) - psnr_paper(&a, &b);
        assert!((d - 10.0 * 3f64.log10()).abs() < 1e-9);
        assert_eq!(psnr_paper(&a, &a), f64::INFINITY);
        // MSE (sum over channels / pixels) = (0.01 + 0.01) / 2 = 0.01 → 20 dB.
        assert!((psnr_paper(&a, &b) - 20.0).abs() < 1e-5);
    }

    #[test]
    fn psnr_8bit_counts_codes() {
        // One code off in every value: MSE 1, 48.13 dB.
        let a: Vec<f32> = (0..30).map(|i| i as f32 / 255.0).collect();
        let b: Vec<f32> = a.iter().map(|v| v + 1.0 / 255.0).collect();
        assert!((psnr_8bit(&a, &b, false) - 20.0 * 255f64.log10()).abs() < 1e-9);
        assert!(psnr_8bit(&a, &a, true).is_infinite());
        // sRGB: dark linear differences weigh more than in linear codes.
        let d = [0.001f32, 0.001, 0.001];
        let e = [0.002f32, 0.002, 0.002];
        assert!(psnr_8bit(&d, &e, true) < psnr_8bit(&d, &e, false));
    }
}
