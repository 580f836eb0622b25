//! Reflection maps: each pixel's light samples laid onto the hemisphere grid.
//!
//! A pixel's reflection map R(cell) is its response to a unit distant light
//! from the cell's direction. Lights on the cell centres go straight in;
//! irregular light sets (RTI domes) are interpolated onto every cell. All
//! methods are linear in the samples, so they are one matrix, [`CellSampling`],
//! from light samples to cells, applied to every pixel and colour plane.
//!
//! Coverage: a cell farther from every light than the lights' typical spacing
//! (the median angle between a light and its nearest neighbour) has no data
//! near it; [`CellSampling::covered`] records which cells had data, as
//! information only. The spline is evaluated at every cell, covered or not:
//! it is smooth everywhere and extrapolates linearly towards the pole and
//! the horizon. Taking the nearest light's value there instead (constant
//! extrapolation, what this module did first) was measured on real dome
//! captures to cost up to 6.5 dB at held-out lights, which sit between the
//! rings and near the pole and horizon, exactly in those cells.

use crate::model::grid::{HemisphereGrid, Projection, angle_between};
use crate::model::{Interpolation, InterpolationSpace};
use crate::{Error, Result};
use nalgebra::DMatrix;
use std::collections::VecDeque;
use std::sync::Mutex;

/// The map from a pixel's light samples to its reflection map: linear in
/// the samples, or in their encoded values ([`InterpolationSpace`]).
#[derive(Debug, Clone, PartialEq)]
pub struct CellSampling {
    /// The method used (never `Auto`).
    pub method: Interpolation,
    /// What is interpolated: linear values, or encoded ones.
    pub space: InterpolationSpace,
    /// Per cell, (light index, weight) pairs.
    pub rows: Vec<Vec<(u32, f32)>>,
    /// Per cell, whether a light lies within the lights' typical spacing.
    pub covered: Vec<bool>,
    /// Number of lights.
    pub lights: usize,
}

/// Angle within which a light counts as sitting on a cell centre.
const CENTRE_TOLERANCE_RAD: f64 = 1e-3;

impl CellSampling {
    /// Builds the sampling of `lights` (unit directions, z ≥ 0) onto `grid`.
    ///
    /// The last few samplings made are remembered by (grid, lights, method):
    /// cross-validation fits every candidate to the same folds of lights, and
    /// a spline's weights take an eigen-decomposition of the lights' distance
    /// matrix (a tenth of the cross-validation's time at 280 lights).
    pub fn new(grid: &HemisphereGrid, lights: &[[f64; 3]], method: Interpolation) -> Result<Self> {
        type Key = (usize, Projection, Interpolation, Vec<u64>);
        const REMEMBERED: usize = 16;
        static MADE: Mutex<VecDeque<(Key, CellSampling)>> = Mutex::new(VecDeque::new());
        let key: Key = (
            grid.q(),
            grid.projection(),
            method,
            lights.iter().flatten().map(|v| v.to_bits()).collect(),
        );
        let known = |made: &VecDeque<(Key, CellSampling)>| {
            made.iter().find(|(k, _)| *k == key).map(|(_, s)| s.clone())
        };
        if let Some(s) = known(&MADE.lock().unwrap_or_else(|e| e.into_inner())) {
            return Ok(s);
        }
        let sampling = Self::build(grid, lights, method)?;
        let mut made = MADE.lock().unwrap_or_else(|e| e.into_inner());
        if known(&made).is_none() {
            if made.len() == REMEMBERED {
                made.pop_front();
            }
            made.push_back((key, sampling.clone()));
        }
        Ok(sampling)
    }

    fn build(grid: &HemisphereGrid, lights: &[[f64; 3]], method: Interpolation) -> Result<Self> {
        if lights.is_empty() {
            return Err(Error::Invalid(
                "no lights to build reflection maps from".into(),
            ));
        }
        let direct = direct_rows(grid, lights);
        let method = match method {
            Interpolation::Auto if direct.is_some() => Interpolation::Direct,
            Interpolation::Auto => Interpolation::Rbf,
            m => m,
        };
        let spacing = typical_spacing(lights);
        let nearest: Vec<(usize, f64)> = grid
            .cells()
            .iter()
            .map(|c| nearest_light(lights, c.direction))
            .collect();
        let covered: Vec<bool> = nearest
            .iter()
            .map(|&(_, a)| a <= spacing.max(CENTRE_TOLERANCE_RAD) * 1.0001)
            .collect();
        let rows = match method {
            Interpolation::Direct => direct.ok_or_else(|| {
                Error::parameter(
                    "interpolation",
                    "direct",
                    format!(
                        "needs a light on every one of the grid's {} cell centres; \
                         use rbf or nearest for these lights",
                        grid.len()
                    ),
                )
            })?,
            Interpolation::Nearest => nearest
                .iter()
                .map(|&(l, _)| vec![(l as u32, 1.0)])
                .collect(),
            Interpolation::Rbf => rbf_rows(grid, lights, &nearest, 0.0)?,
            Interpolation::SmoothRbf => {
                // r³ on the chord of the typical angular spacing.
                let chord = 2.0 * (spacing / 2.0).sin();
                rbf_rows(grid, lights, &nearest, SMOOTHING * chord.powi(3))?
            }
            Interpolation::Hsh2 => hsh_rows(grid, lights)?,
            Interpolation::Auto => unreachable!("resolved above"),
        };
        Ok(CellSampling {
            method,
            space: InterpolationSpace::Linear,
            rows,
            covered,
            lights: lights.len(),
        })
    }

    /// This sampling interpolating in `space`.
    pub fn in_space(mut self, space: InterpolationSpace) -> Self {
        self.space = space;
        self
    }

    /// Number of cells.
    pub fn cells(&self) -> usize {
        self.rows.len()
    }

    /// A linear sample as the values this sampling interpolates.
    #[inline]
    pub fn encode(&self, v: f32) -> f32 {
        match self.space {
            InterpolationSpace::Linear => v,
            InterpolationSpace::Encoded => crate::color::encode_extended(v),
        }
    }

    /// An interpolated value back to linear.
    #[inline]
    pub fn decode(&self, v: f32) -> f32 {
        match self.space {
            InterpolationSpace::Linear => v,
            InterpolationSpace::Encoded => crate::color::decode_extended(v),
        }
    }

    /// Writes the reflection map of one colour plane: `out[cell] = Σ w·sample`
    /// (in the sampling's space: decode(Σ w·encode(sample))), where
    /// `sample(light)` gives the pixel's linear value under that light.
    #[inline]
    pub fn apply(&self, sample: impl Fn(usize) -> f32, out: &mut [f32]) {
        for (o, row) in out.iter_mut().zip(&self.rows) {
            let v: f32 = row
                .iter()
                .map(|&(l, w)| w * self.encode(sample(l as usize)))
                .sum();
            *o = self.decode(v);
        }
    }
}

/// Per cell, the lights on its centre (averaged if several), if every cell has one.
fn direct_rows(grid: &HemisphereGrid, lights: &[[f64; 3]]) -> Option<Vec<Vec<(u32, f32)>>> {
    let mut rows: Vec<Vec<(u32, f32)>> = vec![Vec::new(); grid.len()];
    for (i, &d) in lights.iter().enumerate() {
        rows[grid.cell_at_centre(d, CENTRE_TOLERANCE_RAD)?].push((i as u32, 1.0));
    }
    for row in &mut rows {
        if row.is_empty() {
            return None;
        }
        let w = 1.0 / row.len() as f32;
        row.iter_mut().for_each(|p| p.1 = w);
    }
    Some(rows)
}

fn nearest_light(lights: &[[f64; 3]], d: [f64; 3]) -> (usize, f64) {
    lights
        .iter()
        .enumerate()
        .map(|(i, &l)| (i, angle_between(l, d)))
        .fold((0, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a })
}

/// Median angle from a light to its nearest other light (ignoring duplicates).
fn typical_spacing(lights: &[[f64; 3]]) -> f64 {
    if lights.len() < 2 {
        return std::f64::consts::PI;
    }
    let mut nn: Vec<f64> = lights
        .iter()
        .enumerate()
        .map(|(i, &a)| {
            lights
                .iter()
                .enumerate()
                .filter(|&(j, _)| j != i)
                .map(|(_, &b)| angle_between(a, b))
                .filter(|&x| x > 1e-6)
                .fold(f64::INFINITY, f64::min)
        })
        .filter(|x| x.is_finite())
        .collect();
    if nn.is_empty() {
        return std::f64::consts::PI;
    }
    nn.sort_by(f64::total_cmp);
    nn[nn.len() / 2]
}

/// The smoothing of [`Interpolation::SmoothRbf`], relative to the kernel at
/// the lights' typical spacing. Measured held-out (8-bit PSNR) against the
/// exact spline for λ = 0.1, 0.3, 1, 3: +0.15 dB at best on the tabletop
/// dome and +0.4 dB on the POV-Ray dome (both best near 1), −1.5 dB on the
/// smooth relief coin at 1; so it is a candidate cross-validation tries,
/// not the default.
pub const SMOOTHING: f64 = 1.0;

/// Polyharmonic spline interpolation weights: for every cell, the row of the
/// interpolation operator [φ(cell, lights) p(cell)] · A⁺ restricted to the
/// lights, A = [[Φ + λI, P], [Pᵀ, 0]] (λ = 0: exact at the lights). The
/// pseudo-inverse tolerates duplicate lights.
fn rbf_rows(
    grid: &HemisphereGrid,
    lights: &[[f64; 3]],
    nearest: &[(usize, f64)],
    lambda: f64,
) -> Result<Vec<Vec<(u32, f32)>>> {
    let m = lights.len();
    if m < 4 {
        // Too few lights for the linear term: fall back to nearest.
        return Ok(nearest
            .iter()
            .map(|&(l, _)| vec![(l as u32, 1.0)])
            .collect());
    }
    let phi = |a: [f64; 3], b: [f64; 3]| {
        let r = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
        r * r * r
    };
    let n = m + 4;
    let mut a = DMatrix::<f64>::zeros(n, n);
    for i in 0..m {
        for j in 0..m {
            a[(i, j)] = phi(lights[i], lights[j]);
        }
        a[(i, i)] += lambda;
        let p = [1.0, lights[i][0], lights[i][1], lights[i][2]];
        for k in 0..4 {
            a[(i, m + k)] = p[k];
            a[(m + k, i)] = p[k];
        }
    }
    // A is symmetric: its pseudo-inverse from the symmetric eigensolver
    // (V Λ⁺ Vᵀ, |λ| past the tolerance) is the SVD's, at a fraction of the
    // cost (the SVD was a third of a cross-validation's time on 349 lights).
    let eig = nalgebra::SymmetricEigen::new(a);
    let tol = eig.eigenvalues.amax() * 1e-10;
    let inv: Vec<f64> = eig
        .eigenvalues
        .iter()
        .map(|&l| if l.abs() > tol { 1.0 / l } else { 0.0 })
        .collect();
    if inv.iter().any(|v| !v.is_finite()) {
        return Err(Error::Invalid(
            "light interpolation failed: the lights' distance matrix is not finite".into(),
        ));
    }
    let v = &eig.eigenvectors;
    // Weights over the lights for every cell: B (cells × n) · V Λ⁺ Vᵀ[:, 0..m],
    // as two matrix products.
    let cells = grid.cells();
    let b = DMatrix::<f64>::from_fn(cells.len(), n, |c, k| {
        let d = cells[c].direction;
        if k < m {
            phi(d, lights[k])
        } else {
            [1.0, d[0], d[1], d[2]][k - m]
        }
    });
    let mut vl = v.rows(0, m).transpose();
    for (k, mut row) in vl.row_iter_mut().enumerate() {
        row *= inv[k];
    }
    let weights = (&b * v) * vl;
    let mut rows = Vec::with_capacity(cells.len());
    for c in 0..cells.len() {
        let mut row = Vec::with_capacity(m);
        for j in 0..m {
            let w = weights[(c, j)];
            if w.abs() > 1e-7 {
                row.push((j as u32, w as f32));
            }
        }
        rows.push(row);
    }
    Ok(rows)
}

/// Hemispherical-harmonics fit weights: row c = B(cell c) · S, with S the
/// 9 × M least-squares solver of the design matrix B(lights).
fn hsh_rows(grid: &HemisphereGrid, lights: &[[f64; 3]]) -> Result<Vec<Vec<(u32, f32)>>> {
    use crate::model::BasisKind;
    let kind = BasisKind::Hsh(2);
    let j = crate::model::rti::terms(kind);
    let m = lights.len();
    if m < j {
        return Err(Error::Invalid(format!(
            "the hsh2 interpolation fits {j} terms and needs at least {j} lights; there are {m}: use rbf"
        )));
    }
    let mut design = DMatrix::<f64>::zeros(m, j);
    for (i, &d) in lights.iter().enumerate() {
        for (a, v) in crate::model::rti::basis_values(kind, d)
            .into_iter()
            .enumerate()
        {
            design[(i, a)] = v;
        }
    }
    let solve = crate::model::rti::solver(&design);
    Ok(grid
        .cells()
        .iter()
        .map(|cell| {
            let b = crate::model::rti::basis_values(kind, cell.direction);
            (0..m)
                .filter_map(|i| {
                    let w: f64 = (0..j).map(|a| b[a] * solve[a * m + i]).sum();
                    (w.abs() > 1e-9).then_some((i as u32, w as f32))
                })
                .collect()
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::dome::dome_directions;

    #[test]
    fn remembered_samplings_are_the_samplings_built() {
        let g = HemisphereGrid::paper();
        let lights = dome_directions(30);
        for method in [
            Interpolation::Rbf,
            Interpolation::SmoothRbf,
            Interpolation::Hsh2,
        ] {
            let first = CellSampling::new(&g, &lights, method).unwrap();
            assert_eq!(first, CellSampling::build(&g, &lights, method).unwrap());
            assert_eq!(CellSampling::new(&g, &lights, method).unwrap(), first);
        }
        // Other lights are other samplings.
        let fewer = CellSampling::new(&g, &lights[..29], Interpolation::Rbf).unwrap();
        assert_eq!(fewer.lights, 29);
    }
    use crate::model::grid::Projection;

    fn grid_lights(g: &HemisphereGrid) -> Vec<[f64; 3]> {
        g.cells().iter().map(|c| c.direction).collect()
    }

    #[test]
    fn direct_on_cell_centres() {
        let g = HemisphereGrid::new(7, Projection::Equidistant).unwrap();
        let mut lights = grid_lights(&g);
        lights.reverse();
        let s = CellSampling::new(&g, &lights, Interpolation::Auto).unwrap();
        assert_eq!(s.method, Interpolation::Direct);
        let n = lights.len();
        for (c, row) in s.rows.iter().enumerate() {
            assert_eq!(row, &vec![((n - 1 - c) as u32, 1.0)]);
        }
        assert!(s.covered.iter().all(|&c| c));
    }

    #[test]
    fn direct_refused_for_irregular_lights() {
        let g = HemisphereGrid::new(7, Projection::Equidistant).unwrap();
        let e = CellSampling::new(&g, &dome_directions(20), Interpolation::Direct).unwrap_err();
        assert!(e.to_string().contains("rbf"));
    }

    #[test]
    fn rbf_is_exact_at_lights_and_reproduces_linear_functions() {
        let g = HemisphereGrid::paper();
        // A dome covering the cap above 30° elevation only.
        let lights: Vec<[f64; 3]> = dome_directions(60)
            .into_iter()
            .filter(|d| d[2] > 0.5)
            .collect();
        let s = CellSampling::new(&g, &lights, Interpolation::Auto).unwrap();
        assert_eq!(s.method, Interpolation::Rbf);
        let f = |d: [f64; 3]| (0.3 + 0.5 * d[0] - 0.2 * d[1] + 0.7 * d[2]) as f32;
        let samples: Vec<f32> = lights.iter().map(|&d| f(d)).collect();
        let mut out = vec![0.0; g.len()];
        s.apply(|l| samples[l], &mut out);
        // Everywhere, also in cells far from every light (towards the
        // horizon): no constant extrapolation.
        assert!(s.covered.iter().any(|c| !c));
        for (c, cell) in g.cells().iter().enumerate() {
            assert!((out[c] - f(cell.direction)).abs() < 1e-3, "cell {c}");
        }
        // Lights on the zenith cell centre reproduce their own sample.
        let zen = g.cell_of_direction([0.0, 0.0, 1.0]).unwrap();
        let only: Vec<f32> = (0..lights.len())
            .map(|i| (i == lights.len() - 1) as u8 as f32)
            .collect();
        s.apply(|l| only[l], &mut out);
        assert!((out[zen] - 1.0).abs() < 1e-4);
    }

    #[test]
    fn rbf_weights_are_those_of_the_svd_pseudo_inverse() {
        // The operator's definition: b(cell) · A⁺ by nalgebra's SVD, on a
        // dome with a light given twice (A singular: the pseudo-inverse
        // matters).
        let g = HemisphereGrid::paper();
        let mut lights = dome_directions(49);
        lights.push(lights[7]);
        let nearest: Vec<(usize, f64)> = g
            .cells()
            .iter()
            .map(|c| nearest_light(&lights, c.direction))
            .collect();
        let rows = rbf_rows(&g, &lights, &nearest, 0.0).unwrap();
        let (m, n) = (lights.len(), lights.len() + 4);
        let phi = |a: [f64; 3], b: [f64; 3]| {
            let r = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
            r * r * r
        };
        let a = DMatrix::<f64>::from_fn(n, n, |i, j| match (i < m, j < m) {
            (true, true) => phi(lights[i], lights[j]),
            (true, false) => [1.0, lights[i][0], lights[i][1], lights[i][2]][j - m],
            (false, true) => [1.0, lights[j][0], lights[j][1], lights[j][2]][i - m],
            (false, false) => 0.0,
        });
        let svd = a.svd(true, true);
        let tol = svd.singular_values.max() * 1e-10;
        let pinv = svd.pseudo_inverse(tol).unwrap();
        let mut worst = 0.0f64;
        for (cell, row) in g.cells().iter().zip(&rows) {
            let d = cell.direction;
            let mut dense = vec![0.0f64; m];
            for &(l, w) in row {
                dense[l as usize] = w as f64;
            }
            for (j, &got) in dense.iter().enumerate() {
                let b = |k: usize| {
                    if k < m {
                        phi(d, lights[k])
                    } else {
                        [1.0, d[0], d[1], d[2]][k - m]
                    }
                };
                let want: f64 = (0..n).map(|k| b(k) * pinv[(k, j)]).sum();
                worst = worst.max((got - want).abs());
            }
        }
        assert!(worst < 1e-5, "largest weight difference {worst}");
    }

    #[test]
    fn nearest_takes_one_light_and_coverage_is_reported() {
        let g = HemisphereGrid::paper();
        // A dome that covers only the cap above 45° elevation.
        let lights: Vec<[f64; 3]> = dome_directions(60)
            .into_iter()
            .filter(|d| d[2] > 0.7)
            .collect();
        let s = CellSampling::new(&g, &lights, Interpolation::Nearest).unwrap();
        assert!(s.rows.iter().all(|r| r.len() == 1 && r[0].1 == 1.0));
        // Near-horizon cells lie outside it.
        let low = g
            .cells()
            .iter()
            .position(|c| c.direction[2] < 0.05)
            .unwrap();
        assert!(!s.covered[low]);
        assert!(s.covered[g.cell_of_direction([0.0, 0.0, 1.0]).unwrap()]);
    }

    #[test]
    fn dome_has_n_lights_above_horizon() {
        for n in [1, 2, 12, 50, 97] {
            let d = dome_directions(n);
            assert_eq!(d.len(), n);
            assert!(d.iter().all(
                |v| v[2] > 0.2 && (v[0] * v[0] + v[1] * v[1] + v[2] * v[2] - 1.0).abs() < 1e-12
            ));
        }
    }

    #[test]
    fn smoothing_spline_keeps_linear_functions_and_damps_noise() {
        let g = HemisphereGrid::paper();
        let lights = dome_directions(50);
        let exact = CellSampling::new(&g, &lights, Interpolation::Rbf).unwrap();
        let smooth = CellSampling::new(&g, &lights, Interpolation::SmoothRbf).unwrap();
        assert_eq!(smooth.method, Interpolation::SmoothRbf);
        // A linear function is in the spline's polynomial part: kept exactly.
        let f = |d: [f64; 3]| (0.3 + 0.2 * d[0] - 0.1 * d[1] + 0.4 * d[2]) as f32;
        let mut out = vec![0.0; g.len()];
        smooth.apply(|l| f(lights[l]), &mut out);
        for (c, cell) in g.cells().iter().enumerate() {
            assert!((out[c] - f(cell.direction)).abs() < 1e-4, "cell {c}");
        }
        // Alternating noise on the lights: the smoothing spline's cells vary
        // less from cell to cell than the exact spline's.
        let noise: Vec<f32> = (0..lights.len()).map(|i| (i % 2) as f32).collect();
        let roughness = |s: &CellSampling| {
            let mut out = vec![0.0; g.len()];
            s.apply(|l| noise[l], &mut out);
            let cells = g.cells();
            let mut sum = 0.0f32;
            for (c, a) in cells.iter().enumerate() {
                for (d, b) in cells.iter().enumerate() {
                    if a.col.abs_diff(b.col) + a.row.abs_diff(b.row) == 1 {
                        sum += (out[c] - out[d]).abs();
                    }
                }
            }
            sum
        };
        let (r_exact, r_smooth) = (roughness(&exact), roughness(&smooth));
        assert!(r_smooth < 0.8 * r_exact, "{r_smooth} vs {r_exact}");
    }

    #[test]
    fn rbf_is_smooth_and_bounded_on_rough_data() {
        // Rough samples in [0, 1] at dome lights: neighbouring cells never
        // jump by more than the data's range, and extrapolation towards the
        // horizon stays within a bounded overshoot of it.
        let g = HemisphereGrid::paper();
        for lights in [dome_directions(50), dome_directions(40)] {
            let s = CellSampling::new(&g, &lights, Interpolation::Rbf).unwrap();
            let mut state = 0x1234_5678_9ABC_DEF1u64;
            for _ in 0..20 {
                let samples: Vec<f32> = lights
                    .iter()
                    .map(|_| {
                        state ^= state << 13;
                        state ^= state >> 7;
                        state ^= state << 17;
                        (state % 1000) as f32 / 999.0
                    })
                    .collect();
                let mut out = vec![0.0; g.len()];
                s.apply(|l| samples[l], &mut out);
                let q = g.q();
                let mut worst = 0.0f32;
                for (c, cell) in g.cells().iter().enumerate() {
                    for (d, e) in g.cells().iter().enumerate() {
                        let (dx, dy) = (cell.col.abs_diff(e.col), cell.row.abs_diff(e.row));
                        if dx + dy == 1 {
                            worst = worst.max((out[c] - out[d]).abs());
                        }
                    }
                }
                assert!(worst <= 1.0, "neighbouring cells jump by {worst} (Q = {q})");
                let (lo, hi) = out
                    .iter()
                    .fold((f32::MAX, f32::MIN), |a, &v| (a.0.min(v), a.1.max(v)));
                assert!(
                    lo > -1.0 && hi < 2.0,
                    "values {lo}..{hi} for data in [0, 1]"
                );
            }
        }
    }

    #[test]
    fn encoded_interpolation_leaves_lights_on_centres_and_interpolates_encoded_values() {
        let g = HemisphereGrid::new(7, Projection::Equidistant).unwrap();
        let lights = grid_lights(&g);
        let s = CellSampling::new(&g, &lights, Interpolation::Auto)
            .unwrap()
            .in_space(InterpolationSpace::Encoded);
        let samples: Vec<f32> = (0..lights.len()).map(|i| i as f32 * 0.01).collect();
        let mut out = vec![0.0; g.len()];
        s.apply(|l| samples[l], &mut out);
        for (o, r) in out.iter().zip(&s.rows) {
            assert!((o - samples[r[0].0 as usize]).abs() < 1e-5);
        }
        // Between two lights: the mean of the encoded values, decoded.
        let two = CellSampling {
            method: Interpolation::Rbf,
            space: InterpolationSpace::Encoded,
            rows: vec![vec![(0, 0.5), (1, 0.5)]],
            covered: vec![true],
            lights: 2,
        };
        let mut one = [0.0f32];
        two.apply(|l| [0.01f32, 0.5][l], &mut one);
        let e = 0.5 * (crate::color::encode_extended(0.01) + crate::color::encode_extended(0.5));
        assert!((one[0] - crate::color::decode_extended(e)).abs() < 1e-6);
        assert!(one[0] < 0.255, "below the linear mean");
    }

    #[test]
    fn hsh2_interpolation_fits_the_harmonics_and_smooths() {
        let g = HemisphereGrid::paper();
        let lights = dome_directions(40);
        let s = CellSampling::new(&g, &lights, Interpolation::Hsh2).unwrap();
        assert_eq!(s.method, Interpolation::Hsh2);
        // A function in the span of the 9 terms comes back in every cell
        // (up to the light ridge).
        let kind = crate::model::BasisKind::Hsh(2);
        let f = |d: [f64; 3]| {
            let b = crate::model::rti::basis_values(kind, d);
            (0.5 * b[0] + 0.2 * b[2] - 0.1 * b[5] + 0.05 * b[8]) as f32
        };
        let samples: Vec<f32> = lights.iter().map(|&d| f(d)).collect();
        let mut out = vec![0.0; g.len()];
        s.apply(|l| samples[l], &mut out);
        for (c, cell) in g.cells().iter().enumerate() {
            assert!(
                (out[c] - f(cell.direction)).abs() < 2e-2,
                "cell {c}: {} vs {}",
                out[c],
                f(cell.direction)
            );
        }
        assert_eq!(Interpolation::from_name("hsh2"), Some(Interpolation::Hsh2));
        assert!(CellSampling::new(&g, &lights[..5], Interpolation::Hsh2).is_err());
    }
}
