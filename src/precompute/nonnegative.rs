//! Coefficients whose reflection maps hold no negative light.
//!
//! A reflection map r is light reflected towards the camera: r ≥ 0, and a
//! relit value Σ L·r is ≥ 0 under any non-negative light. The
//! least-squares coefficients κ₀ of a truncated basis reconstruct
//! μ + Bκ₀ with negative lobes where r is 0 (cast shadows, the far side of
//! a highlight): measured on `spheres` (16 clusters, joint colour,
//! P = 76), 87 % of pixels held a negative cell, 135 of 1047 on average,
//! down to −0.88 of the pixel's peak, and a sky relit 4.3 % of the pixels
//! negative while the uncompressed relight had none.
//!
//! The fix at the source: the coefficients nearest to κ₀ in the fit's own
//! metric whose reconstruction is non-negative at every cell,
//!
//! ```text
//! min ½‖B(κ − κ₀)‖²   subject to   μ + Bκ ≥ 0,
//! ```
//!
//! which is the least-squares fit under the constraint (B's columns are the
//! components, rotated for aligned pixels; κ₀ the unconstrained fit). It is
//! solved in its dual: one multiplier λᵢ ≥ 0 a cell, κ(λ) = κ₀ + B⁺λ, and
//! the dual's gradient is −y(λ) = −(μ + Bκ(λ)). B B⁺ is an orthogonal
//! projector (norm 1), so the projected gradient step λ ← max(0, λ − y) is
//! safe; Nesterov's momentum (FISTA, Beck and Teboulle 2009) speeds it up.
//! The mean map (κ = 0) is non-negative, so a solution always exists.

/// A pixel's reconstruction: y = μ + Bκ, and B's pseudo-inverse.
#[derive(Debug, Clone, Copy)]
pub struct Reconstruction<'a> {
    /// Bᵀ, P × D row-major: row k is component k as the pixel sees it.
    pub components: &'a [f32],
    /// B⁺, P × D row-major (Bᵀ itself when the components are orthonormal).
    pub pinv: &'a [f32],
    /// μ, D values (zeros when uncentred).
    pub mean: &'a [f32],
}

/// Iterations of the dual ascent at most. Measured on `spheres` (16
/// clusters, joint P = 76): 66 % of the pixels need some, 30 on average;
/// with 400 at most, all but 56 of 65 204 converge.
pub const MAX_ITERATIONS: usize = 200;

/// Negative values up to this fraction of the map's peak count as zero.
pub const TOLERANCE: f32 = 1e-3;

/// Scratch of [`refit`], reused between pixels.
#[derive(Debug, Default, Clone)]
pub struct Scratch {
    y: Vec<f32>,
    lambda: Vec<f32>,
    previous: Vec<f32>,
    z: Vec<f32>,
    kappa0: Vec<f32>,
}

/// y = μ + Bκ.
fn reconstruct(rec: &Reconstruction, kappa: &[f32], y: &mut [f32]) {
    let d = rec.mean.len();
    y.copy_from_slice(rec.mean);
    for (&k, row) in kappa.iter().zip(rec.components.chunks_exact(d)) {
        if k != 0.0 {
            for (v, &b) in y.iter_mut().zip(row) {
                *v += k * b;
            }
        }
    }
}

/// Replaces `kappa` (the least-squares fit) by the nearest coefficients
/// whose reconstruction has no cell below −[`TOLERANCE`] × its peak.
/// Returns the iterations used (0 when the fit was already non-negative).
pub fn refit(rec: &Reconstruction, kappa: &mut [f32], s: &mut Scratch) -> usize {
    let d = rec.mean.len();
    let p = kappa.len();
    debug_assert_eq!(rec.components.len(), p * d);
    debug_assert_eq!(rec.pinv.len(), p * d);
    s.y.resize(d, 0.0);
    reconstruct(rec, kappa, &mut s.y);
    let peak = s.y.iter().fold(0.0f32, |m, &v| m.max(v));
    let floor = -TOLERANCE * peak;
    if s.y.iter().all(|&v| v >= floor) {
        return 0;
    }
    s.kappa0.clear();
    s.kappa0.extend_from_slice(kappa);
    for v in [&mut s.lambda, &mut s.previous, &mut s.z] {
        v.clear();
        v.resize(d, 0.0);
    }
    let mut t = 1.0f32;
    for it in 1..=MAX_ITERATIONS {
        // κ(z) = κ₀ + B⁺z, y = μ + Bκ(z).
        for ((k, &k0), row) in kappa
            .iter_mut()
            .zip(&s.kappa0)
            .zip(rec.pinv.chunks_exact(d))
        {
            *k = k0 + row.iter().zip(&s.z).map(|(a, b)| a * b).sum::<f32>();
        }
        reconstruct(rec, kappa, &mut s.y);
        if s.y.iter().all(|&v| v >= floor) {
            return it;
        }
        std::mem::swap(&mut s.previous, &mut s.lambda);
        for ((l, &z), &y) in s.lambda.iter_mut().zip(&s.z).zip(&s.y) {
            *l = (z - y).max(0.0);
        }
        let t_next = (1.0 + (1.0 + 4.0 * t * t).sqrt()) / 2.0;
        let beta = (t - 1.0) / t_next;
        for ((z, &l), &l0) in s.z.iter_mut().zip(&s.lambda).zip(&s.previous) {
            *z = l + beta * (l - l0);
        }
        t = t_next;
    }
    // Not converged: the coefficients of the last multipliers (feasible up
    // to what is left of the negative cells).
    for ((k, &k0), row) in kappa
        .iter_mut()
        .zip(&s.kappa0)
        .zip(rec.pinv.chunks_exact(d))
    {
        *k = k0 + row.iter().zip(&s.lambda).map(|(a, b)| a * b).sum::<f32>();
    }
    MAX_ITERATIONS
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An orthonormal basis of `p` smooth (cosine) components over `d` cells.
    fn cosines(p: usize, d: usize) -> Vec<f32> {
        let mut rows = Vec::new();
        for k in 0..p {
            let row: Vec<f64> = (0..d)
                .map(|i| (std::f64::consts::PI * k as f64 * (i as f64 + 0.5) / d as f64).cos())
                .collect();
            let norm = row.iter().map(|v| v * v).sum::<f64>().sqrt();
            rows.extend(row.iter().map(|v| (v / norm) as f32));
        }
        rows
    }

    #[test]
    fn a_sharp_lobe_loses_its_ringing_and_stays_close() {
        // A narrow bump (a highlight) on zeros: its truncated cosine series
        // rings below zero.
        let (p, d) = (8, 64);
        let b = cosines(p, d);
        let target: Vec<f32> = (0..d)
            .map(|i| (-(((i as f32) - 20.0) / 2.0).powi(2)).exp())
            .collect();
        let mean = vec![0.0f32; d];
        let rec = Reconstruction {
            components: &b,
            pinv: &b,
            mean: &mean,
        };
        let mut kappa: Vec<f32> = b
            .chunks_exact(d)
            .map(|row| row.iter().zip(&target).map(|(a, t)| a * t).sum())
            .collect();
        let mut y = vec![0.0; d];
        reconstruct(&rec, &kappa, &mut y);
        let before = y.iter().cloned().fold(0.0f32, f32::min);
        let err = |y: &[f32]| -> f32 { y.iter().zip(&target).map(|(a, t)| (a - t).powi(2)).sum() };
        let err_before = err(&y);
        assert!(before < -0.02, "the plain fit rings: {before}");
        let iterations = refit(&rec, &mut kappa, &mut Scratch::default());
        assert!(
            iterations > 0 && iterations < MAX_ITERATIONS,
            "{iterations}"
        );
        reconstruct(&rec, &kappa, &mut y);
        let peak = y.iter().cloned().fold(0.0f32, f32::max);
        let after = y.iter().cloned().fold(0.0f32, f32::min);
        assert!(after >= -TOLERANCE * peak, "{after} (peak {peak})");
        // The constrained fit costs some error, not a different map.
        assert!(
            err(&y) < 3.0 * err_before + 1e-3,
            "{} vs {err_before}",
            err(&y)
        );
    }

    #[test]
    fn a_non_negative_fit_is_left_alone() {
        let (p, d) = (4, 32);
        let b = cosines(p, d);
        let mean = vec![1.0f32; d];
        let rec = Reconstruction {
            components: &b,
            pinv: &b,
            mean: &mean,
        };
        let mut kappa = vec![0.5, -0.3, 0.2, 0.1];
        let before = kappa.clone();
        assert_eq!(refit(&rec, &mut kappa, &mut Scratch::default()), 0);
        assert_eq!(kappa, before);
    }
}
