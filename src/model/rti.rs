//! The classical RTI bases over the light direction, as fixed bases of a
//! model: polynomial texture maps (PTM), hemispherical harmonics (HSH) and
//! spherical harmonics (SH), their least-squares solver, and the builder of
//! a model from a fixed basis ([`fixed_basis_model`]), which both the RTI
//! fits of [`crate::eval::rti`] and the legacy files of
//! [`crate::model::legacy`] use.
//!
//! A fixed basis B_j(l) makes a [`Model`] whose basis is
//! `basis[j][cell] = B_j(d_cell)` (no mean, no alignment); it relights
//! through [`crate::synthesis::relight::Relighter`] unchanged: the
//! eigen-numbers χ_j are the basis functions integrated against the light
//! map.
//!
//! Bases, over the unit light direction d = (x, y, z), z ≥ 0, with polar
//! angle θ (cos θ = z) and azimuth φ = atan2(y, x) (from +x towards +y):
//! - **PTM** (Malzbender, Gelb, Wolters 2001), the RGB PTM: 6 terms per
//!   channel, in the order u², v², uv, u, v, 1 with (u, v) = (x, y).
//! - **HSH** of order n (Gautron, Křivánek, Pattanaik, Bouatouch 2004):
//!   (n+1)² terms, index j = l² + l + m for l = 0..n, m = −l..l,
//!   H_l^m = K_l^m · P_l^|m|(2cos θ − 1) · {√2 cos(mφ) m > 0; 1 m = 0;
//!   √2 sin(|m|φ) m < 0}, K_l^m = √((2l+1)(l−|m|)! / (2π(l+|m|)!)):
//!   orthonormal on the upper hemisphere.
//! - **SH** of order n: the standard real spherical harmonics, same index
//!   and azimuthal factors, Y_l^m = K_l^m · P_l^|m|(cos θ) · {…} with
//!   K_l^m = √((2l+1)(l−|m|)! / (4π(l+|m|)!)): orthonormal on the sphere.
//!
//! The associated Legendre functions P_l^m are taken *without* the
//! Condon–Shortley phase (−1)^m, for both HSH and SH.
//!
//! The least-squares [`solver`] uses a tiny ridge: with the design matrix A
//! (M × J) of basis values at the lights, c = (AᵀA + λI)⁻¹Aᵀs with
//! λ = 10⁻⁶·trace(AᵀA)/J ([`RIDGE`]). SH on a hemisphere of lights is badly
//! conditioned (the lower hemisphere is unconstrained) and a PTM on lights
//! of few elevations can be rank deficient (u² + v² = 1 − z²); the ridge
//! keeps the coefficients bounded there and changes well-posed fits by about
//! 10⁻⁶ × the condition number of AᵀA. The J × M solution matrix is computed
//! once from the SVD of A, so each pixel and channel costs J·M multiply-adds.

use crate::image::Encoding;
use crate::model::grid::HemisphereGrid;
use crate::model::{
    Alignment, BasisKind, Coefficients, ColorBasis, Interpolation, InterpolationSpace, Model,
    ModelInfo,
};
use nalgebra::DMatrix;
use std::f64::consts::PI;

/// Relative size of the ridge: λ = `RIDGE`·trace(AᵀA)/J.
pub const RIDGE: f64 = 1e-6;

/// Number of terms J of `kind` per colour channel: 6 for PTM, (order+1)² for
/// HSH and SH, and 0 for PCA (whose size is chosen at compression, not by
/// the basis).
pub fn terms(kind: BasisKind) -> usize {
    match kind {
        BasisKind::Pca => 0,
        BasisKind::Ptm => 6,
        BasisKind::Hsh(o) | BasisKind::Sh(o) => (o as usize + 1).pow(2),
    }
}

/// Values of the J basis functions at unit direction `d`, per `kind`, in the
/// order given in the module docs ([`terms`] values; empty for PCA).
///
/// RTI uses z ≥ 0. PTM reads only x and y; SH is defined on the whole sphere;
/// HSH is meant for the upper hemisphere (below it, 2cos θ − 1 < −1 and the
/// values are an extrapolation). `d` is normalised first; a zero vector is
/// taken as the pole +z.
pub fn basis_values(kind: BasisKind, d: [f64; 3]) -> Vec<f64> {
    let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let d = if norm > 0.0 && norm.is_finite() {
        [d[0] / norm, d[1] / norm, d[2] / norm]
    } else {
        [0.0, 0.0, 1.0]
    };
    match kind {
        BasisKind::Pca => Vec::new(),
        BasisKind::Ptm => {
            let (u, v) = (d[0], d[1]);
            vec![u * u, v * v, u * v, u, v, 1.0]
        }
        BasisKind::Hsh(o) => {
            let z = d[2].clamp(-1.0, 1.0);
            // x = 2z − 1, 1 − x² = 4z(1 − z).
            let x = 2.0 * z - 1.0;
            let s = (4.0 * z * (1.0 - z)).max(0.0).sqrt();
            harmonics(o as usize, x, s, d[1].atan2(d[0]), 2.0 * PI)
        }
        BasisKind::Sh(o) => {
            let z = d[2].clamp(-1.0, 1.0);
            let s = (1.0 - z * z).max(0.0).sqrt();
            harmonics(o as usize, z, s, d[1].atan2(d[0]), 4.0 * PI)
        }
    }
}

/// Real harmonics up to `order` with Legendre argument `x` (and
/// s = √(1 − x²)), azimuth `phi`, and normalising domain measure `measure`
/// (4π for SH, 2π for HSH).
fn harmonics(order: usize, x: f64, s: f64, phi: f64, measure: f64) -> Vec<f64> {
    let p = legendre(order, x, s);
    let mut out = vec![0.0; (order + 1) * (order + 1)];
    for l in 0..=order {
        for m in 0..=l {
            // (l − m)! / (l + m)!
            let ratio: f64 = ((l - m + 1)..=(l + m)).map(|k| 1.0 / k as f64).product();
            let k = ((2 * l + 1) as f64 * ratio / measure).sqrt();
            let base = k * p[l * (order + 1) + m];
            let centre = l * l + l;
            if m == 0 {
                out[centre] = base;
            } else {
                let mf = m as f64;
                out[centre + m] = std::f64::consts::SQRT_2 * base * (mf * phi).cos();
                out[centre - m] = std::f64::consts::SQRT_2 * base * (mf * phi).sin();
            }
        }
    }
    out
}

/// Associated Legendre functions P_l^m(x), 0 ≤ m ≤ l ≤ order, without the
/// Condon–Shortley phase, as a table `[l * (order + 1) + m]`; `s` = √(1 − x²).
fn legendre(order: usize, x: f64, s: f64) -> Vec<f64> {
    let w = order + 1;
    let mut p = vec![0.0; w * w];
    let mut pmm = 1.0; // P_m^m = (2m − 1)!! s^m
    for m in 0..=order {
        if m > 0 {
            pmm *= (2 * m - 1) as f64 * s;
        }
        p[m * w + m] = pmm;
        if m < order {
            p[(m + 1) * w + m] = x * (2 * m + 1) as f64 * pmm;
        }
        for l in (m + 2)..=order {
            p[l * w + m] = ((2 * l - 1) as f64 * x * p[(l - 1) * w + m]
                - (l + m - 1) as f64 * p[(l - 2) * w + m])
                / (l - m) as f64;
        }
    }
    p
}

/// The J × M (row-major) matrix that takes a pixel's M samples to its J
/// coefficients: (AᵀA + λI)⁻¹Aᵀ with the ridge of the module docs, computed
/// from the SVD of A as V·diag(σ/(σ² + λ))·Uᵀ.
pub fn solver(design: &DMatrix<f64>) -> Vec<f64> {
    let (m, j) = design.shape();
    let svd = design.clone().svd(true, true);
    let u = svd.u.as_ref().expect("U was computed");
    let vt = svd.v_t.as_ref().expect("Vᵀ was computed");
    let sigma = &svd.singular_values;
    let trace: f64 = sigma.iter().map(|s| s * s).sum();
    let lambda = RIDGE * trace / j as f64;
    let gain: Vec<f64> = sigma
        .iter()
        .map(|&s| if s > 0.0 { s / (s * s + lambda) } else { 0.0 })
        .collect();
    let mut out = vec![0.0; j * m];
    for a in 0..j {
        for i in 0..m {
            out[a * m + i] = (0..gain.len())
                .map(|r| vt[(r, a)] * gain[r] * u[(i, r)])
                .sum();
        }
    }
    out
}

/// Where a fixed-basis model's data came from, as the model records it.
#[derive(Debug, Clone, PartialEq)]
pub struct FixedBasisSource {
    /// How the lights sat on the grid (`Direct` when nothing was
    /// interpolated).
    pub interpolation: Interpolation,
    /// The integer images' encoding.
    pub input_encoding: Encoding,
    /// The number of input lights (0 when there were none, as for a legacy
    /// file).
    pub lights: usize,
    /// The cells the lights covered, one flag a cell of the grid.
    pub covered: Vec<bool>,
}

/// The `terms` functions of `basis_at` (a cell direction to its J values)
/// at every cell of `grid`: J × N values, row j term j.
pub fn basis_on_grid(
    grid: &HemisphereGrid,
    terms: usize,
    basis_at: impl Fn([f64; 3]) -> Vec<f64>,
) -> Vec<f32> {
    let n = grid.len();
    let mut basis = vec![0.0f32; terms * n];
    for (c, cell) in grid.cells().iter().enumerate() {
        for (a, v) in basis_at(cell.direction).into_iter().enumerate() {
            basis[a * n + c] = v as f32;
        }
    }
    basis
}

/// The model of a fixed basis `kind`: `basis` (J × N on `grid`, from
/// [`basis_on_grid`]), per-channel `coefficients` [H, W, 3, J] of a
/// `width` × `height` picture, no mean, no alignment (`angle_bins` = 1),
/// `centred` false, linear interpolation space. `energy[j]` (term j's share
/// of the signal, however the caller weighs it) is normalised to sum to 1,
/// or set to zeros when it has no finite positive total.
pub fn fixed_basis_model(
    (width, height): (usize, usize),
    grid: &HemisphereGrid,
    kind: BasisKind,
    basis: Vec<f32>,
    coefficients: Coefficients,
    mut energy: Vec<f64>,
    source: FixedBasisSource,
) -> Model {
    let total: f64 = energy.iter().sum();
    if total > 0.0 && total.is_finite() {
        energy.iter_mut().for_each(|e| *e /= total);
    } else {
        energy.iter_mut().for_each(|e| *e = 0.0);
    }
    Model {
        info: ModelInfo {
            width,
            height,
            q: grid.q(),
            projection: grid.projection(),
            components: terms(kind),
            color: ColorBasis::PerChannel,
            alignment: Alignment::None,
            angle_bins: 1,
            threshold: 0.0,
            centred: false,
            interpolation: source.interpolation,
            interpolation_space: InterpolationSpace::Linear,
            input_encoding: source.input_encoding,
            lights: source.lights,
            energy,
            basis_kind: kind,
            selection: None,
            clusters: 1,
        },
        basis,
        mean: None,
        coefficients,
        angle_bins: Vec::new(),
        cluster: Vec::new(),
        covered: source.covered,
        coded: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Gram matrix of `kind` by midpoint quadrature over θ ∈ [0, θmax].
    fn gram(kind: BasisKind, theta_max: f64, nt: usize, np: usize) -> Vec<Vec<f64>> {
        let j = terms(kind);
        let mut g = vec![vec![0.0; j]; j];
        let (dt, dp) = (theta_max / nt as f64, 2.0 * PI / np as f64);
        for it in 0..nt {
            let t = (it as f64 + 0.5) * dt;
            let wgt = t.sin() * dt * dp;
            for ip in 0..np {
                let p = (ip as f64 + 0.5) * dp;
                let b = basis_values(kind, [t.sin() * p.cos(), t.sin() * p.sin(), t.cos()]);
                for a in 0..j {
                    for c in a..j {
                        g[a][c] += wgt * b[a] * b[c];
                    }
                }
            }
        }
        g
    }

    fn assert_orthonormal(kind: BasisKind, g: &[Vec<f64>]) {
        for a in 0..g.len() {
            for c in a..g.len() {
                let want = if a == c { 1.0 } else { 0.0 };
                assert!(
                    (g[a][c] - want).abs() < 1e-3,
                    "{}: <B{a}, B{c}> = {}",
                    kind.name(),
                    g[a][c]
                );
            }
        }
    }

    #[test]
    fn term_counts() {
        assert_eq!(terms(BasisKind::Ptm), 6);
        assert_eq!(terms(BasisKind::Hsh(2)), 9);
        assert_eq!(terms(BasisKind::Hsh(3)), 16);
        assert_eq!(terms(BasisKind::Sh(4)), 25);
        assert_eq!(terms(BasisKind::Pca), 0);
        for kind in [
            BasisKind::Ptm,
            BasisKind::Hsh(2),
            BasisKind::Hsh(3),
            BasisKind::Sh(4),
        ] {
            assert_eq!(basis_values(kind, [0.3, -0.2, 0.9]).len(), terms(kind));
        }
        let b = basis_values(BasisKind::Ptm, [0.6, 0.0, 0.8]);
        assert_eq!(b, vec![0.36, 0.0, 0.0, 0.6, 0.0, 1.0]);
    }

    #[test]
    fn hsh_is_orthonormal_on_the_hemisphere() {
        for order in [2u8, 3] {
            let kind = BasisKind::Hsh(order);
            assert_orthonormal(kind, &gram(kind, PI / 2.0, 200, 160));
        }
    }

    #[test]
    fn sh_is_orthonormal_on_the_sphere() {
        let kind = BasisKind::Sh(4);
        assert_orthonormal(kind, &gram(kind, PI, 300, 160));
        // Y_0^0 = 1/√(4π); Y_1^0 = √(3/4π)·z (no Condon–Shortley phase).
        let b = basis_values(kind, [0.0, 0.6, 0.8]);
        assert!((b[0] - (0.25 / PI).sqrt()).abs() < 1e-12);
        assert!((b[2] - (0.75 / PI).sqrt() * 0.8).abs() < 1e-12);
        assert!((b[1] - (0.75 / PI).sqrt() * 0.6).abs() < 1e-12);
    }
}
