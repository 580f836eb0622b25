//! Image quality metrics.

/// The paper's PSNR (Olsson et al. 2005, eq. 17–18): MAX is the maximum of
/// the reference; MSE is the squared error summed over the three colour
/// channels and divided by the pixel count (not by 3× the pixel count).
/// `reference` and `test` are interleaved RGB of equal length.
pub fn psnr_paper(reference: &[f32], test: &[f32]) -> f64 {
    assert_eq!(reference.len(), test.len());
    let pixels = (reference.len() / 3).max(1) as f64;
    let max = reference.iter().copied().fold(0.0f32, f32::max) as f64;
    let sse: f64 = reference
        .iter()
        .zip(test)
        .map(|(&a, &b)| (a as f64 - b as f64).powi(2))
        .sum();
    psnr_from(max, sse / pixels)
}

/// Conventional PSNR: MAX of the reference, MSE per sample (all channels).
pub fn psnr(reference: &[f32], test: &[f32]) -> f64 {
    assert_eq!(reference.len(), test.len());
    let max = reference.iter().copied().fold(0.0f32, f32::max) as f64;
    let sse: f64 = reference
        .iter()
        .zip(test)
        .map(|(&a, &b)| (a as f64 - b as f64).powi(2))
        .sum();
    psnr_from(max, sse / reference.len().max(1) as f64)
}

fn psnr_from(max: f64, mse: f64) -> f64 {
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
    fn paper_psnr_is_conventional_minus_4_77_db() {
        let a = [1.0, 0.5, 0.25, 0.0, 0.1, 0.2];
        let b = [0.9, 0.5, 0.25, 0.1, 0.1, 0.2];
        let d = psnr(&a, &b) - psnr_paper(&a, &b);
        assert!((d - 10.0 * 3f64.log10()).abs() < 1e-9);
        assert_eq!(psnr_paper(&a, &a), f64::INFINITY);
        // MSE (sum over channels / pixels) = (0.01 + 0.01) / 2 = 0.01 → 20 dB.
        assert!((psnr_paper(&a, &b) - 20.0).abs() < 1e-5);
    }
}
