//! Major-axis alignment (the paper's section 2.3).
//!
//! The intensity map I = R + G + B is thresholded; the second moments of what
//! remains give the major axis, and its angle θ about the pole is kept per
//! pixel. Maps whose major axes coincide compress better (one PCA basis serves
//! a lobe pointing any way).
//!
//! The axis has no sign by itself; we point it towards the side that holds
//! more of the thresholded intensity (the third moment along the axis), so a
//! lobe ends up on one side after alignment and angles span the full circle.
//! Nearly round maps have no defined axis: they use the direction of their
//! centroid, or 0 when that too is at the centre.
//!
//! Rotation must not blur: [`crate::model::rotation::Rotation`] is
//! band-limited and unitary on a padded raster. On top of that the *data* are never resampled
//! for the coefficients: the eigencomponents are rotated instead, per angle
//! bin, and each pixel's coefficients are the least-squares fit of its own,
//! untouched reflection map by the rotated components (see
//! [`crate::precompute::compress`]). Rotated data serve only to learn the basis.

use crate::model::grid::HemisphereGrid;
use std::f64::consts::TAU;

/// Default threshold: cells with I ≥ this fraction of the map's maximum count.
pub const DEFAULT_THRESHOLD: f32 = 0.5;

/// Anisotropy (λ₁ − λ₂)/(λ₁ + λ₂) below which a map counts as round.
const MIN_ANISOTROPY: f64 = 0.05;

/// The alignment angle of one reflection map, in radians in [0, 2π):
/// rotating the map by −angle brings its major axis onto +x.
/// `intensity` holds I per cell of `grid`.
pub fn major_axis_angle(grid: &HemisphereGrid, intensity: &[f32], threshold: f32) -> f64 {
    let max = intensity.iter().copied().fold(f32::MIN, f32::max);
    if max.is_nan() || max <= 0.0 {
        return 0.0;
    }
    let t = max * threshold;
    let (mut w, mut mx, mut my) = (0.0f64, 0.0f64, 0.0f64);
    for (c, &v) in grid.cells().iter().zip(intensity) {
        if v >= t {
            let v = v as f64;
            w += v;
            mx += v * c.map[0];
            my += v * c.map[1];
        }
    }
    let (cx, cy) = (mx / w, my / w);
    let (mut sxx, mut syy, mut sxy) = (0.0f64, 0.0f64, 0.0f64);
    for (c, &v) in grid.cells().iter().zip(intensity) {
        if v >= t {
            let (dx, dy, v) = (c.map[0] - cx, c.map[1] - cy, v as f64);
            sxx += v * dx * dx;
            syy += v * dy * dy;
            sxy += v * dx * dy;
        }
    }
    let trace = sxx + syy;
    let diff = ((sxx - syy).powi(2) + 4.0 * sxy * sxy).sqrt();
    let centroid_r = cx.hypot(cy);
    let angle = if trace > 0.0 && diff / trace >= MIN_ANISOTROPY {
        let axis = 0.5 * (2.0 * sxy).atan2(sxx - syy);
        let (ux, uy) = (axis.cos(), axis.sin());
        // Orient the axis: towards the centroid if it is off centre, else by
        // the skew of the intensity along the axis.
        let along_centroid = cx * ux + cy * uy;
        let sign = if along_centroid.abs() > 1e-3 {
            along_centroid
        } else {
            grid.cells()
                .iter()
                .zip(intensity)
                .filter(|(_, v)| **v >= t)
                .map(|(c, &v)| v as f64 * ((c.map[0] - cx) * ux + (c.map[1] - cy) * uy).powi(3))
                .sum::<f64>()
        };
        if sign < 0.0 {
            axis + std::f64::consts::PI
        } else {
            axis
        }
    } else if centroid_r > 1e-3 {
        cy.atan2(cx)
    } else {
        0.0
    };
    angle.rem_euclid(TAU)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::rotation::tests::lobe;
    use crate::model::rotation::{AngleBins, RotationTable};

    #[test]
    fn finds_the_axis_of_an_elongated_lobe() {
        let g = HemisphereGrid::paper();
        for deg in [0.0f64, 30.0, 100.0, 200.0, 290.0] {
            let a = deg.to_radians();
            let got = major_axis_angle(&g, &lobe(&g, a, 0.4), DEFAULT_THRESHOLD);
            let err =
                ((got - a + std::f64::consts::PI).rem_euclid(TAU) - std::f64::consts::PI).abs();
            assert!(err < 4f64.to_radians(), "{deg}: {}", got.to_degrees());
        }
    }

    #[test]
    fn round_centred_map_gets_zero_and_empty_map_too() {
        let g = HemisphereGrid::paper();
        let round: Vec<f32> = g
            .cells()
            .iter()
            .map(|c| (-(c.map[0].powi(2) + c.map[1].powi(2)) / 0.1).exp() as f32)
            .collect();
        assert_eq!(major_axis_angle(&g, &round, 0.5), 0.0);
        assert_eq!(major_axis_angle(&g, &vec![0.0; g.len()], 0.5), 0.0);
    }

    #[test]
    fn aligning_moves_the_axis_to_x() {
        let g = HemisphereGrid::paper();
        let t = RotationTable::new(&g, AngleBins(360));
        let m = lobe(&g, 1.2, 0.45);
        let bin = t.bins().bin(major_axis_angle(&g, &m, 0.5));
        let mut aligned = vec![0.0; g.len()];
        t.inverse(bin).apply(&m, &mut aligned);
        let a = major_axis_angle(&g, &aligned, 0.5);
        let err = ((a + std::f64::consts::PI).rem_euclid(TAU) - std::f64::consts::PI).abs();
        assert!(err < 5f64.to_radians(), "{}", a.to_degrees());
    }
}
