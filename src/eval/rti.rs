//! Classical RTI bases, fitted per pixel, as relightable models: polynomial
//! texture maps (PTM), hemispherical harmonics (HSH) and spherical harmonics
//! (SH), so the evaluation can set the paper's PCA method against them.
//!
//! An RTI fit approximates each pixel's reflection function per colour
//! channel by f(l) ≈ Σ_j c_j B_j(l), the coefficients found by least squares
//! over the M input light directions l_i. Relighting under a light map is then
//!
//! ```text
//! C = Σ_cells f(d_cell)·Lmap(cell) = Σ_j c_j Σ_cells B_j(d_cell)·Lmap(cell)
//! ```
//!
//! so a fit *is* a [`Model`] whose basis is `basis[j][cell] = B_j(d_cell)`
//! (no mean, no alignment), and it relights through
//! [`crate::synthesis::relight::Relighter`] unchanged: the eigen-numbers χ_j are the
//! basis functions integrated against the light map.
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
//! The least-squares fit uses a tiny ridge: with the design matrix A (M × J)
//! of basis values at the lights, c = (AᵀA + λI)⁻¹Aᵀs with
//! λ = 10⁻⁶·trace(AᵀA)/J. SH on a hemisphere of lights is badly conditioned
//! (the lower hemisphere is unconstrained) and a PTM on lights of few
//! elevations can be rank deficient (u² + v² = 1 − z²); the ridge keeps the
//! coefficients bounded there and changes well-posed fits by about
//! 10⁻⁶ × the condition number of AᵀA. The J × M solution matrix is computed
//! once from the SVD of A, so each pixel and channel costs J·M multiply-adds.

use crate::input::dataset::{Dataset, ON_CENTRE_TOLERANCE_RAD};
use crate::precompute::grid::{HemisphereGrid, Projection};
use crate::precompute::interpolate::{CellSampling, Interpolation};
use crate::precompute::model::{
    Alignment, BasisKind, Coefficients, Model, ModelInfo, Quantization,
};
use crate::progress::Progress;
use crate::{Error, Result};
use nalgebra::DMatrix;
use rayon::prelude::*;
use std::f64::consts::PI;

/// Relative size of the ridge: λ = `RIDGE`·trace(AᵀA)/J.
pub const RIDGE: f64 = 1e-6;

/// Pixels per work item.
const CHUNK: usize = 256;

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
pub(crate) fn solver(design: &DMatrix<f64>) -> Vec<f64> {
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

/// Fits `kind` per pixel and colour channel by least squares on the
/// dataset's own light samples, and returns a relightable [`Model`] on the
/// grid (`q`, `projection`).
///
/// The dataset is streamed in bands of rows that fit `memory_budget` bytes
/// of decoded samples ([`Dataset::band_plan`]); pixels are fitted in
/// parallel. The model has `basis[j][cell] = B_j(d_cell)` (J × N, at every
/// cell, as RTI viewers evaluate the fit at any direction),
/// coefficients [H, W, 3, J] stored per `quantization`, no mean, no
/// alignment (`angle_bins` = 1), `centred` false and `basis_kind` = `kind`.
/// `interpolation` only records how the lights sit on the grid (`Direct`
/// when a light is on every cell centre, else `Rbf`, as
/// [`Interpolation::Auto`] would choose for a PCA model of the same data);
/// `covered` marks the cells with a light within the lights' typical
/// spacing. `energy[j]` is term j's share of the fitted signal's energy
/// counted without cross terms: Σ_pixels,channels c_j²·Σ_i B_j(l_i)²,
/// normalised to sum to 1 (the terms are not orthogonal at the lights, so
/// this is a guide, not a variance decomposition).
///
/// Errors: PCA (use `compress`), fewer lights than terms (the message says
/// how many the basis needs), a grid with fewer cells than terms, and any
/// error reading the images.
pub fn fit(
    ds: &Dataset,
    kind: BasisKind,
    q: usize,
    projection: Projection,
    quantization: Quantization,
    memory_budget: usize,
    progress: &dyn Progress,
) -> Result<Model> {
    let j = terms(kind);
    if j == 0 {
        return Err(Error::Invalid(format!(
            "basis {}: PCA models are made by compress, not by an RTI fit",
            kind.name()
        )));
    }
    let m = ds.len();
    if m < j {
        return Err(Error::Invalid(format!(
            "basis {} has {j} terms and needs at least {j} lights; the dataset has {m}: \
             use a basis with fewer terms",
            kind.name()
        )));
    }
    let grid = HemisphereGrid::new(q, projection)?;
    let n = grid.len();
    if n < j {
        return Err(Error::Invalid(format!(
            "basis {} has {j} terms but the Q = {q} grid has only {n} cells: use a larger Q",
            kind.name()
        )));
    }
    let dirs = ds.directions();

    // Design matrix and its regularised solution matrix.
    let mut design = DMatrix::<f64>::zeros(m, j);
    for (i, &d) in dirs.iter().enumerate() {
        for (a, v) in basis_values(kind, d).into_iter().enumerate() {
            design[(i, a)] = v;
        }
    }
    let solve = solver(&design);
    let column_energy: Vec<f64> = (0..j)
        .map(|a| design.column(a).iter().map(|v| v * v).sum())
        .collect();

    // The basis evaluated at every cell, as RTI viewers evaluate the fitted
    // functions at any light direction (the honest baseline: no constant
    // extrapolation beyond the lights, as PCA models no longer get either).
    let covered = CellSampling::new(&grid, &dirs, Interpolation::Nearest)?.covered;
    let mut basis = vec![0.0f32; j * n];
    for (c, cell) in grid.cells().iter().enumerate() {
        let d = cell.direction;
        for (a, v) in basis_values(kind, d).into_iter().enumerate() {
            basis[a * n + c] = v as f32;
        }
    }
    let interpolation = if lights_on_every_centre(&grid, &dirs) {
        Interpolation::Direct
    } else {
        Interpolation::Rbf
    };

    let (w, h) = (ds.width, ds.height);
    let plan = ds.band_plan(memory_budget)?;
    let bands = ds.bands(&plan);
    progress.begin(
        &format!("fitting {}", kind.name()),
        (bands.len() * m + h) as u64,
    );
    let mut coeffs = vec![0.0f32; w * h * 3 * j];
    let mut energy = vec![0.0f64; j];
    for &(y0, rows) in &bands {
        let band = ds.read_band(y0, rows, plan.decoders, progress)?;
        let npx = band.pixels();
        let out = &mut coeffs[y0 * w * 3 * j..(y0 * w + npx) * 3 * j];
        let part = out
            .par_chunks_mut(CHUNK * 3 * j)
            .enumerate()
            .map(|(ci, chunk)| {
                let mut samples = vec![0.0f64; 3 * m];
                let mut local = vec![0.0f64; j];
                for (k, px_out) in chunk.chunks_exact_mut(3 * j).enumerate() {
                    let px = ci * CHUNK + k;
                    for (i, img) in band.images.iter().enumerate() {
                        for c in 0..3 {
                            samples[c * m + i] = img[px * 3 + c] as f64;
                        }
                    }
                    for c in 0..3 {
                        let s = &samples[c * m..(c + 1) * m];
                        for a in 0..j {
                            let v: f64 = solve[a * m..(a + 1) * m]
                                .iter()
                                .zip(s)
                                .map(|(x, y)| x * y)
                                .sum();
                            px_out[c * j + a] = v as f32;
                            local[a] += v * v;
                        }
                    }
                }
                local
            })
            .reduce(
                || vec![0.0f64; j],
                |mut a, b| {
                    a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                    a
                },
            );
        for a in 0..j {
            energy[a] += part[a] * column_energy[a];
        }
        progress.advance(rows as u64);
    }
    progress.end();
    let total: f64 = energy.iter().sum();
    if total > 0.0 && total.is_finite() {
        energy.iter_mut().for_each(|e| *e /= total);
    } else {
        energy.iter_mut().for_each(|e| *e = 0.0);
    }

    Ok(Model {
        info: ModelInfo {
            width: w,
            height: h,
            q,
            projection,
            components: j,
            color: crate::precompute::model::ColorBasis::PerChannel,
            alignment: Alignment::None,
            angle_bins: 1,
            threshold: 0.0,
            centred: false,
            interpolation,
            interpolation_space: crate::precompute::interpolate::InterpolationSpace::Linear,
            input_encoding: ds.integer_encoding,
            lights: m,
            energy,
            basis_kind: kind,
            selection: None,
            clusters: 1,
        },
        basis,
        mean: None,
        coefficients: Coefficients::quantize(coeffs, j, quantization),
        angle_bins: Vec::new(),
        cluster: Vec::new(),
        covered,
        coded: None,
    })
}

/// Whether every cell of `grid` has a light on its centre and every light
/// sits on a centre (the condition for direct cell sampling).
fn lights_on_every_centre(grid: &HemisphereGrid, dirs: &[[f64; 3]]) -> bool {
    let mut hit = vec![false; grid.len()];
    for &d in dirs {
        match grid.cell_at_centre(d, ON_CENTRE_TOLERANCE_RAD) {
            Some(c) => hit[c] = true,
            None => return false,
        }
    }
    hit.iter().all(|&h| h)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::dataset::OpenOptions;
    use crate::input::imageio::RgbImage;
    use crate::progress::Silent;
    use crate::synthesis::light::LightMap;
    use crate::synthesis::relight::Relighter;
    use std::path::Path;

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

    /// Writes a PFM dataset with one image per light into `dir`.
    fn write_dataset(dir: &Path, lights: &[[f64; 3]], image: impl Fn([f64; 3]) -> RgbImage) {
        let files = crate::input::dataset::ImageFiles {
            prefix: "l",
            ext: "pfm",
            jpeg_quality: crate::input::imageio::JPEG_QUALITY,
        };
        crate::input::dataset::write_dataset(dir, lights, &files, image, &Silent).unwrap();
    }

    fn open(dir: &Path) -> Dataset {
        Dataset::open(&dir.join("lights.lp"), OpenOptions::default()).unwrap()
    }

    /// Σ_j c_j B_j(l) for pixel `px`, channel `c`.
    fn evaluate(kind: BasisKind, coeffs: &[f32], px: usize, c: usize, l: [f64; 3]) -> f64 {
        let j = terms(kind);
        basis_values(kind, l)
            .iter()
            .zip(&coeffs[(px * 3 + c) * j..(px * 3 + c + 1) * j])
            .map(|(b, &k)| b * k as f64)
            .sum()
    }

    /// RMS over pixels, channels and lights of fit − data, relative to the
    /// data's RMS.
    fn relative_residual(ds: &Dataset, model: &Model) -> f64 {
        let kind = model.info.basis_kind;
        let coeffs = model.coefficients.to_f32(model.info.components);
        let (mut err, mut sig) = (0.0, 0.0);
        for (i, l) in ds.lights.iter().enumerate() {
            let img = ds.read_image(i).unwrap();
            for px in 0..ds.width * ds.height {
                for c in 0..3 {
                    let v = img.pixels[px * 3 + c] as f64;
                    err += (evaluate(kind, &coeffs, px, c, l.direction) - v).powi(2);
                    sig += v * v;
                }
            }
        }
        (err / sig).sqrt()
    }

    #[test]
    fn ptm_reproduces_a_ptm_dataset() {
        let grid = HemisphereGrid::new(7, Projection::Equidistant).unwrap();
        let lights: Vec<[f64; 3]> = grid.cells().iter().map(|c| c.direction).collect();
        let (w, h) = (5, 4);
        // Per pixel and channel a positive biquadratic in (u, v).
        let truth = |px: usize, c: usize| -> [f64; 6] {
            let t = (px * 3 + c) as f64;
            [
                -0.3 + 0.1 * (t * 0.7).sin(),
                -0.2 + 0.1 * (t * 1.3).cos(),
                0.15 * (t * 0.4).sin(),
                0.3 * (t * 0.9).cos(),
                0.25 * (t * 1.7).sin(),
                1.0 + 0.2 * (t * 0.3).cos(),
            ]
        };
        let value = |px: usize, c: usize, l: [f64; 3]| -> f64 {
            basis_values(BasisKind::Ptm, l)
                .iter()
                .zip(truth(px, c))
                .map(|(b, k)| b * k)
                .sum()
        };
        let dir = tempfile::tempdir().unwrap();
        write_dataset(dir.path(), &lights, |l| {
            let mut img = RgbImage::new(w, h);
            for px in 0..w * h {
                for c in 0..3 {
                    img.pixels[px * 3 + c] = value(px, c, l) as f32;
                }
            }
            img
        });
        let ds = open(dir.path());
        // A small memory budget: several bands.
        let budget = ds.len() * w * 3 * 4;
        let model = fit(
            &ds,
            BasisKind::Ptm,
            7,
            Projection::Equidistant,
            Quantization::F32,
            budget,
            &Silent,
        )
        .unwrap();
        assert_eq!(model.info.components, 6);
        assert_eq!(model.info.interpolation, Interpolation::Direct);
        assert!(model.covered.iter().all(|&c| c));
        assert!((model.info.energy.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        let coeffs = model.coefficients.to_f32(6);
        let relighter = Relighter::new(&model).unwrap();
        for (i, &l) in lights.iter().enumerate().step_by(5) {
            let img = ds.read_image(i).unwrap();
            let mut map = LightMap::zero(grid.len());
            map.add_directional(&grid, l, [1.0; 3], 0.0);
            let relit = relighter.render(&map, 6).unwrap();
            for px in 0..w * h {
                for c in 0..3 {
                    let want = img.pixels[px * 3 + c] as f64;
                    let fitted = evaluate(BasisKind::Ptm, &coeffs, px, c, l);
                    assert!(
                        (fitted - want).abs() <= 1e-4 * want.abs(),
                        "light {i} pixel {px}: {fitted} vs {want}"
                    );
                    let r = relit.pixels[px * 3 + c] as f64;
                    assert!(
                        (r - want).abs() <= 1e-4 * want.abs(),
                        "relit light {i} pixel {px}: {r} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn hsh3_beats_hsh2_on_a_relief_and_round_trips() {
        let renderer = crate::scene::Renderer::new(crate::scene::SceneKind::Relief, 12, 9).unwrap();
        let lights = crate::precompute::interpolate::dome_directions(40);
        let dir = tempfile::tempdir().unwrap();
        write_dataset(dir.path(), &lights, |l| renderer.render(l));
        let ds = open(dir.path());
        let fit_kind = |kind| {
            fit(
                &ds,
                kind,
                21,
                Projection::Equidistant,
                Quantization::F32,
                1 << 20,
                &Silent,
            )
            .unwrap()
        };
        let (m2, m3) = (fit_kind(BasisKind::Hsh(2)), fit_kind(BasisKind::Hsh(3)));
        let (r2, r3) = (relative_residual(&ds, &m2), relative_residual(&ds, &m3));
        assert!(r3 < r2, "HSH3 residual {r3} not below HSH2's {r2}");
        assert!(r2 < 1.0, "HSH2 residual {r2}");
        assert_eq!(m3.info.interpolation, Interpolation::Rbf);

        let grid = m3.grid().unwrap();
        for quant in [Quantization::F16, Quantization::U8] {
            let model = fit(
                &ds,
                BasisKind::Sh(4),
                21,
                Projection::Equidistant,
                quant,
                1 << 20,
                &Silent,
            )
            .unwrap();
            let back = Model::from_bytes(&model.to_bytes().unwrap(), Path::new("m")).unwrap();
            // Energies go through JSON text (within an ulp); all else is exact.
            for (a, b) in back.info.energy.iter().zip(&model.info.energy) {
                assert!((a - b).abs() <= 1e-12 * b.abs().max(1e-300), "{a} vs {b}");
            }
            let mut same = back.clone();
            same.info.energy = model.info.energy.clone();
            assert!(same == model, "{quant:?} model changed in the round trip");
            let mut map = LightMap::zero(grid.len());
            map.add_directional(&grid, lights[7], [1.0; 3], 0.0);
            let relit = Relighter::new(&back).unwrap().render(&map, 25).unwrap();
            assert!(relit.pixels.iter().all(|v| v.is_finite()));
        }
        let back = Model::from_bytes(&m3.to_bytes().unwrap(), Path::new("m")).unwrap();
        assert_eq!(back.info.basis_kind, BasisKind::Hsh(3));
        let mut map = LightMap::zero(grid.len());
        map.add_directional(&grid, [0.3, 0.2, 0.93], [1.0; 3], 0.1);
        let relit = Relighter::new(&back).unwrap().render(&map, 16).unwrap();
        assert!(relit.pixels.iter().all(|v| v.is_finite()));
        assert!(relit.pixels.iter().any(|&v| v > 0.0));
    }

    #[test]
    fn too_few_lights_is_an_error() {
        let lights = crate::precompute::interpolate::dome_directions(12);
        let dir = tempfile::tempdir().unwrap();
        write_dataset(dir.path(), &lights, |_| RgbImage::new(2, 2));
        let ds = open(dir.path());
        let e = fit(
            &ds,
            BasisKind::Hsh(3),
            21,
            Projection::Equidistant,
            Quantization::F16,
            1 << 20,
            &Silent,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("16") && e.contains("12"), "{e}");
        // PTM's 6 terms fit in 12 lights.
        assert!(
            fit(
                &ds,
                BasisKind::Ptm,
                21,
                Projection::Equidistant,
                Quantization::F16,
                1 << 20,
                &Silent
            )
            .is_ok()
        );
        let e = fit(
            &ds,
            BasisKind::Pca,
            21,
            Projection::Equidistant,
            Quantization::F16,
            1 << 20,
            &Silent,
        )
        .unwrap_err();
        assert!(e.to_string().contains("compress"), "{e}");
    }
}
