//! Surface normals and albedo from the OLAT samples (photometric stereo,
//! Woodham 1980), robust to cast shadows and highlights.
//!
//! A Lambertian pixel under a distant light l of unit irradiance shows
//! I = (ρ/π)·max(0, n·l) per channel. With the pixel's luminance samples
//! Y_i under lights l_i, g = (ρ_Y/π)·n solves the least-squares problem
//! min Σ w_i (Y_i − l_i·g)²; n = g/|g|. Real samples break the model in two
//! ways, and the fit discards both:
//!
//! - **Cast and attached shadows** are darker than the model: the darkest
//!   [`NormalOptions::dark`] share of a pixel's samples is left out, and so
//!   is every sample whose light is behind the current estimate (n·l ≤ 0).
//! - **Highlights** are brighter: the brightest [`NormalOptions::bright`]
//!   share is left out.
//!
//! The kept samples are then refitted a few times with Tukey's biweight
//! on the residuals (iteratively reweighted least squares, the scale the
//! median absolute residual), which down-weights what the trimming missed.
//! Albedo per channel is the weighted least-squares ρ_c/π for the final
//! normal: Σ w I_c (n·l) / Σ w (n·l)², times π.
//!
//! Normals are in the frame of the light directions: for RTI data x image
//! right, y image up, z towards the camera (`docs/design.md`).

use crate::error::escaped;
use crate::input::dataset::Dataset;
use crate::progress::Progress;
use crate::{Error, Result};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

/// How [`estimate`] fits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalOptions {
    /// Share of each pixel's samples, the darkest, left out as shadowed
    /// (0 to below 1; with `bright`, at least three samples must remain).
    pub dark: f64,
    /// Share of each pixel's samples, the brightest, left out as highlights.
    pub bright: f64,
    /// Reweighting passes after the first fit (0: plain trimmed least
    /// squares; at most [`MAX_ITERATIONS`]).
    pub iterations: usize,
    /// Bytes the decoded samples of one band may hold.
    pub memory_budget: usize,
}

impl Default for NormalOptions {
    fn default() -> Self {
        NormalOptions {
            dark: 0.25,
            bright: 0.1,
            iterations: 3,
            memory_budget: 1 << 30,
        }
    }
}

/// Normals and albedo of every pixel, row-major, row 0 at the top.
#[derive(Debug, Clone, PartialEq)]
pub struct NormalMap {
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Unit normal per pixel.
    pub normals: Vec<[f32; 3]>,
    /// Diffuse albedo ρ per pixel and channel (the Lambertian reflectance,
    /// 1 for a white surface, in the data's linear units).
    pub albedo: Vec<[f32; 3]>,
    /// Pixels the fit could not solve (too dark, or their kept lights span
    /// no plane); they get the normal (0, 0, 1) and albedo 0.
    pub unsolved: usize,
}

/// Luminance weights of linear RGB (Rec. 709).
const LUMA: [f64; 3] = [0.2126, 0.7152, 0.0722];

/// Tukey's biweight tuning constant (95 % efficiency at the normal law).
const TUKEY_C: f64 = 4.685;

/// The most reweighting passes ([`NormalOptions::iterations`]): the
/// biweight settles in a few (the default is 3); more only cost time.
pub const MAX_ITERATIONS: usize = 100;

/// The least spread of the light directions out of any plane through the
/// scene: the smallest eigenvalue of Σ l lᵀ over its largest. Lights in one
/// plane (one direction, a great circle, the horizon) leave the normal's
/// component across that plane undetermined, and every pixel unsolved: a
/// constant map. 1e-4 is lights leaving their best plane by about 0.4° rms,
/// below a dome's calibration error; a single ring at 5° elevation has 0.015.
pub const MIN_LIGHT_SPREAD: f64 = 1e-4;

/// Estimates normals and albedo from the dataset's images, band by band.
///
/// Errors: `dark` or `bright` outside [0, 1) or leaving fewer than three
/// samples a pixel, `iterations` over [`MAX_ITERATIONS`], fewer than three
/// lights or lights in one plane ([`check_light_spread`]), and any error
/// reading images.
pub fn estimate(ds: &Dataset, opts: &NormalOptions, progress: &dyn Progress) -> Result<NormalMap> {
    let m = ds.len();
    for (name, v) in [("dark", opts.dark), ("bright", opts.bright)] {
        if !(0.0..1.0).contains(&v) {
            return Err(Error::parameter(
                name,
                v,
                "give a share of the samples from 0 to below 1",
            ));
        }
    }
    if opts.iterations > MAX_ITERATIONS {
        return Err(Error::parameter(
            "iterations",
            opts.iterations,
            format!("use 0 to {MAX_ITERATIONS} reweighting passes (the default is 3)"),
        ));
    }
    if m < 3 {
        return Err(Error::Invalid(format!(
            "photometric stereo needs at least 3 lights; the dataset has {m}"
        )));
    }
    check_light_spread(ds)?;
    let (lo, hi) = kept_range(m, opts.dark, opts.bright);
    if hi - lo < 3 {
        return Err(Error::parameter(
            "dark",
            opts.dark,
            format!(
                "with bright {} it leaves {} of the {m} samples a pixel; at least 3 are needed: \
                 leave out fewer",
                opts.bright,
                hi - lo
            ),
        ));
    }
    let dirs: Vec<Vector3<f64>> = ds.directions().iter().map(|&d| d.into()).collect();
    let (w, h) = (ds.width, ds.height);
    let plan = ds.band_plan(opts.memory_budget)?;
    let bands = ds.bands(&plan);
    progress.begin("normals", (bands.len() * m + h) as u64);
    let mut normals = vec![[0.0f32, 0.0, 1.0]; w * h];
    let mut albedo = vec![[0.0f32; 3]; w * h];
    let mut unsolved = 0;
    for &(y0, rows) in &bands {
        let band = ds.read_band(y0, rows, plan.decoders, progress)?;
        let npx = band.pixels();
        let at = y0 * w..y0 * w + npx;
        unsolved += normals[at.clone()]
            .par_iter_mut()
            .zip(albedo[at].par_iter_mut())
            .enumerate()
            .map_init(
                || (vec![[0.0f64; 3]; m], Scratch::default()),
                |(rgb, scratch), (px, (normal, rho))| {
                    for (i, img) in band.images.iter().enumerate() {
                        rgb[i] = [0, 1, 2].map(|c| img[px * 3 + c] as f64);
                    }
                    match fit_pixel(&dirs, rgb, scratch, lo..hi, opts.iterations) {
                        Some((n, a)) => {
                            (*normal, *rho) = (n, a);
                            0
                        }
                        None => 1,
                    }
                },
            )
            .sum::<usize>();
        progress.advance(rows as u64);
    }
    progress.end();
    Ok(NormalMap {
        width: w,
        height: h,
        normals,
        albedo,
        unsolved,
    })
}

/// Refuses lights that lie in one plane through the scene (their Gram
/// matrix Σ l lᵀ nearly singular, [`MIN_LIGHT_SPREAD`]): photometric stereo
/// needs three directions that span space, else it writes a constant map.
/// The error names the light file, the lights and what to do.
pub fn check_light_spread(ds: &Dataset) -> Result<()> {
    let mut gram = Matrix3::<f64>::zeros();
    for l in &ds.lights {
        let v = Vector3::from(l.direction);
        gram += v * v.transpose();
    }
    let eig = nalgebra::SymmetricEigen::new(gram);
    let mut order = [0, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let value = |k: usize| eig.eigenvalues[order[k]].max(0.0);
    let vector = |k: usize| {
        let v = eig.eigenvectors.column(order[k]);
        // The sign that makes the largest component positive; rounded, and
        // + 0.0 turns a −0 into 0.
        let big = v
            .iter()
            .copied()
            .fold(0.0f64, |a, b| if b.abs() > a.abs() { b } else { a });
        let c = |x: f64| (x * big.signum() * 1000.0).round() / 1000.0 + 0.0;
        format!("({:.3}, {:.3}, {:.3})", c(v[0]), c(v[1]), c(v[2]))
    };
    let largest = value(0);
    if largest > 0.0 && value(2) >= MIN_LIGHT_SPREAD * largest {
        return Ok(());
    }
    let lines: Vec<String> = ds
        .lights
        .iter()
        .take(6)
        .map(|l| l.line.to_string())
        .collect();
    let named = format!(
        "{} (lines {}{})",
        escaped(&ds.lp_path),
        lines.join(", "),
        if ds.len() > 6 { ", …" } else { "" }
    );
    let layout = if value(1) < MIN_LIGHT_SPREAD * largest {
        format!(
            "all {} lights of {named} share one direction {}",
            ds.len(),
            vector(0)
        )
    } else {
        format!(
            "the {} lights of {named} lie in one plane through the scene (its normal {}: \
             one great circle, or the horizon)",
            ds.len(),
            vector(2)
        )
    };
    Err(Error::Invalid(format!(
        "{layout}; photometric stereo needs lights from at least three directions that are \
         not in one plane, else no normal can be solved: add lights off that plane (an RTI \
         dome's rings at several elevations), or fix the directions in the light file"
    )))
}

/// The ranks of a pixel's samples (darkest first) kept by the trimming.
fn kept_range(m: usize, dark: f64, bright: f64) -> (usize, usize) {
    let lo = (dark * m as f64).floor() as usize;
    let hi = m - (bright * m as f64).floor() as usize;
    (lo.min(m), hi.max(lo))
}

/// Weighted least squares g = argmin Σ w (y − l·g)²; None when the kept
/// lights span no plane.
fn solve(dirs: &[Vector3<f64>], y: &[f64], weight: &[f64]) -> Option<Vector3<f64>> {
    let mut ata = Matrix3::<f64>::zeros();
    let mut aty = Vector3::<f64>::zeros();
    for ((l, &yi), &wi) in dirs.iter().zip(y).zip(weight) {
        if wi <= 0.0 {
            continue;
        }
        ata += wi * l * l.transpose();
        aty += wi * yi * l;
    }
    // Lights in (nearly) one plane leave the normal undetermined.
    let trace = ata.trace();
    if trace <= 0.0 || ata.determinant() <= 1e-9 * trace.powi(3) {
        return None;
    }
    ata.try_inverse().map(|inv| inv * aty)
}

/// `weight`: 1 for the samples of ranks `kept` of `y` (darkest first, by
/// `f64::total_cmp`, ties by index), 0 for the others. Two selections, not
/// a sort: only the set is used (the sort was a fifth of an export's
/// normals).
fn mark_kept(
    y: &[f64],
    kept: std::ops::Range<usize>,
    order: &mut Vec<(i64, u32)>,
    weight: &mut Vec<f64>,
) {
    let m = y.len();
    // Keys that order as `total_cmp` does (its own transformation of the bits).
    order.clear();
    order.extend(y.iter().enumerate().map(|(i, v)| {
        let bits = v.to_bits() as i64;
        (bits ^ (((bits >> 63) as u64) >> 1) as i64, i as u32)
    }));
    let start = kept.start.min(m);
    if start > 0 && start < m {
        order.select_nth_unstable(start);
    }
    let rest = &mut order[start..];
    let len = kept.end.saturating_sub(start).min(rest.len());
    if len > 0 && len < rest.len() {
        rest.select_nth_unstable(len);
    }
    weight.clear();
    weight.resize(m, 0.0);
    for &(_, i) in &rest[..len] {
        weight[i as usize] = 1.0;
    }
}

/// One thread's buffers for [`fit_pixel`], reused from pixel to pixel.
#[derive(Debug, Default)]
struct Scratch {
    /// Luminance per sample.
    y: Vec<f64>,
    /// (luminance key, sample) of each sample: ordered as the luminance by
    /// `total_cmp`, ties by the sample's index.
    order: Vec<(i64, u32)>,
    /// Current weight per sample.
    weight: Vec<f64>,
    /// 1 for the samples the trimming kept.
    trimmed: Vec<f64>,
    /// (sample, residual) of the kept samples facing the surface.
    residuals: Vec<(usize, f64)>,
    /// Their absolute residuals, for the median.
    abs: Vec<f64>,
}

/// One pixel: trimmed, then reweighted least squares on the luminance;
/// albedo per channel for the final normal. None: unsolvable.
fn fit_pixel(
    dirs: &[Vector3<f64>],
    rgb: &[[f64; 3]],
    scratch: &mut Scratch,
    kept: std::ops::Range<usize>,
    iterations: usize,
) -> Option<([f32; 3], [f32; 3])> {
    let m = dirs.len();
    let Scratch {
        y,
        order,
        weight,
        trimmed,
        residuals,
        abs,
    } = scratch;
    y.clear();
    y.extend(
        rgb.iter()
            .map(|c| c.iter().zip(LUMA).map(|(v, l)| v * l).sum::<f64>()),
    );
    mark_kept(y, kept, order, weight);
    trimmed.clone_from(weight);
    let mut g = solve(dirs, y, weight)?;
    for _ in 0..iterations {
        let n = g.normalize();
        residuals.clear();
        residuals.extend(
            (0..m)
                .filter(|&i| trimmed[i] > 0.0 && n.dot(&dirs[i]) > 0.0)
                .map(|i| (i, y[i] - dirs[i].dot(&g))),
        );
        abs.clear();
        abs.extend(residuals.iter().map(|r| r.1.abs()));
        if abs.len() < 3 {
            break;
        }
        let mid = abs.len() / 2;
        let (_, median, _) = abs.select_nth_unstable_by(mid, f64::total_cmp);
        let scale = (*median / 0.6745).max(1e-6 * g.norm());
        weight.iter_mut().for_each(|w| *w = 0.0);
        for &(i, r) in residuals.iter() {
            let u = r / (TUKEY_C * scale);
            if u.abs() < 1.0 {
                weight[i] = (1.0 - u * u).powi(2);
            }
        }
        match solve(dirs, y, weight) {
            Some(next) => g = next,
            None => break,
        }
    }
    let norm = g.norm();
    if !norm.is_finite() || norm <= 0.0 {
        return None;
    }
    let n = g / norm;
    let mut albedo = [0.0f32; 3];
    for (c, a) in albedo.iter_mut().enumerate() {
        let (mut num, mut den) = (0.0f64, 0.0f64);
        for i in 0..m {
            let s = n.dot(&dirs[i]);
            if weight[i] > 0.0 && s > 0.0 {
                num += weight[i] * rgb[i][c] * s;
                den += weight[i] * s * s;
            }
        }
        *a = if den > 0.0 {
            (std::f64::consts::PI * num / den) as f32
        } else {
            0.0
        };
    }
    Some(([n.x as f32, n.y as f32, n.z as f32], albedo))
}

/// Angle in degrees between two unit normals.
pub fn angle_deg(a: [f32; 3], b: [f32; 3]) -> f64 {
    crate::model::grid::angle_between(a.map(f64::from), b.map(f64::from)).to_degrees()
}

/// Median and mean angular error in degrees of `estimated` against `truth`.
pub fn angular_error(estimated: &[[f32; 3]], truth: &[[f32; 3]]) -> (f64, f64) {
    let mut e: Vec<f64> = estimated
        .iter()
        .zip(truth)
        .map(|(a, b)| angle_deg(*a, *b))
        .collect();
    if e.is_empty() {
        return (0.0, 0.0);
    }
    let mean = e.iter().sum::<f64>() / e.len() as f64;
    let mid = e.len() / 2;
    let (_, median, _) = e.select_nth_unstable_by(mid, f64::total_cmp);
    (*median, mean)
}

/// Normals as a picture, `width × height`: with `raw`, the components
/// themselves (−1 to 1, for float formats); else the usual encoding
/// (n + 1)/2 per channel (x red, y green, z blue), to be written linear (no
/// sRGB curve), as normal-map tools read it.
pub fn normal_picture(
    width: usize,
    height: usize,
    normals: &[[f32; 3]],
    raw: bool,
) -> crate::image::RgbImage {
    let f = |v: f32| if raw { v } else { (v + 1.0) * 0.5 };
    crate::image::RgbImage {
        width,
        height,
        pixels: normals.iter().flat_map(|n| n.map(f)).collect(),
    }
}

/// The albedo as a linear picture.
pub fn albedo_image(map: &NormalMap) -> crate::image::RgbImage {
    crate::image::RgbImage {
        width: map.width,
        height: map.height,
        pixels: map.albedo.iter().flatten().copied().collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vectors(d: &[[f64; 3]]) -> Vec<Vector3<f64>> {
        d.iter().map(|&v| v.into()).collect()
    }

    /// Lights on rings, like an RTI dome.
    fn dome() -> Vec<[f64; 3]> {
        let mut d = Vec::new();
        for (elev, count) in [(15.0f64, 12), (35.0, 10), (55.0, 8), (75.0, 5)] {
            for j in 0..count {
                let az = (j as f64 + 0.3 * elev / 15.0) * std::f64::consts::TAU / count as f64;
                let e = elev.to_radians();
                d.push([e.cos() * az.cos(), e.cos() * az.sin(), e.sin()]);
            }
        }
        d
    }

    fn lambert(n: [f64; 3], rho: [f64; 3], l: [f64; 3]) -> [f64; 3] {
        let s = (n[0] * l[0] + n[1] * l[1] + n[2] * l[2]).max(0.0);
        rho.map(|r| r / std::f64::consts::PI * s)
    }

    fn unit(v: [f64; 3]) -> [f64; 3] {
        let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        v.map(|x| x / l)
    }

    #[test]
    fn lambertian_pixels_give_their_normal_and_albedo_back() {
        let dirs = dome();
        let mut scratch = Scratch::default();
        for n in [[0.0, 0.0, 1.0], [0.4, -0.3, 0.8], [-0.6, 0.2, 0.5]] {
            let n = unit(n);
            let rho = [0.8, 0.5, 0.2];
            let rgb: Vec<[f64; 3]> = dirs.iter().map(|&l| lambert(n, rho, l)).collect();
            let (lo, hi) = kept_range(dirs.len(), 0.25, 0.1);
            let (est, a) = fit_pixel(&vectors(&dirs), &rgb, &mut scratch, lo..hi, 3).unwrap();
            let nf = n.map(|v| v as f32);
            assert!(angle_deg(est, nf) < 0.01, "{est:?} vs {n:?}");
            for c in 0..3 {
                assert!((a[c] as f64 - rho[c]).abs() < 1e-4, "{a:?}");
            }
        }
    }

    #[test]
    fn shadows_and_highlights_are_left_out() {
        let dirs = dome();
        let n = unit([0.3, 0.2, 0.9]);
        let rho = [0.6, 0.6, 0.6];
        // A cast shadow from one side and a specular highlight near the
        // mirror direction of the view (+z).
        let rgb: Vec<[f64; 3]> = dirs
            .iter()
            .map(|&l| {
                let mut c = lambert(n, rho, l);
                if l[0] < -0.6 {
                    c = [0.0; 3];
                }
                let h = unit([l[0], l[1], l[2] + 1.0]);
                let nh = (n[0] * h[0] + n[1] * h[1] + n[2] * h[2]).max(0.0);
                c.map(|v| v + 2.0 * nh.powi(200))
            })
            .collect();
        let mut scratch = Scratch::default();
        let m = dirs.len();
        let plain = fit_pixel(&vectors(&dirs), &rgb, &mut scratch, 0..m, 0)
            .unwrap()
            .0;
        let (lo, hi) = kept_range(m, 0.25, 0.1);
        let robust = fit_pixel(&vectors(&dirs), &rgb, &mut scratch, lo..hi, 3)
            .unwrap()
            .0;
        let nf = n.map(|v| v as f32);
        let (e_plain, e_robust) = (angle_deg(plain, nf), angle_deg(robust, nf));
        eprintln!("plain {e_plain}°, robust {e_robust}°");
        assert!(e_robust < 2.0, "robust {e_robust}°");
        assert!(
            e_robust < e_plain / 3.0,
            "robust {e_robust}° vs plain {e_plain}°"
        );
    }

    #[test]
    fn black_pixels_and_coplanar_lights_are_unsolved() {
        let dirs = dome();
        let mut scratch = Scratch::default();
        let black = vec![[0.0; 3]; dirs.len()];
        assert!(fit_pixel(&vectors(&dirs), &black, &mut scratch, 0..dirs.len(), 3).is_none());
        // All lights on one great circle through the pole (the xz plane).
        let plane: Vec<[f64; 3]> = (0..9)
            .map(|i| {
                let a = 0.2 + 0.3 * i as f64;
                [a.cos(), 0.0, a.sin()]
            })
            .collect();
        let rgb: Vec<[f64; 3]> = plane
            .iter()
            .map(|&l| lambert([0.0, 0.0, 1.0], [1.0; 3], l))
            .collect();
        assert!(fit_pixel(&vectors(&plane), &rgb, &mut scratch, 0..9, 3).is_none());
    }

    /// A dataset of 1×1 grey images lit from `dirs`.
    fn lit_from(dirs: &[[f64; 3]]) -> Dataset {
        Dataset::from_memory(vec![vec![0.5; 3]; dirs.len()], dirs, 1, 1, None).unwrap()
    }

    #[test]
    fn lights_in_one_plane_are_refused_before_any_pixel() {
        let opts = NormalOptions::default();
        let err = |dirs: &[[f64; 3]]| {
            estimate(&lit_from(dirs), &opts, &crate::progress::Silent)
                .unwrap_err()
                .to_string()
        };
        // Every light from one direction: a constant map, once.
        let e = err(&[[0.3, 0.0, 0.9]; 8]);
        assert!(
            e.contains("all 8 lights") && e.contains("one direction") && e.contains("in memory"),
            "{e}"
        );
        assert!(
            e.contains("(0.316, 0.000, 0.949)") && e.contains("add lights"),
            "{e}"
        );
        // One great circle through the pole, and the horizon.
        let circle: Vec<[f64; 3]> = (0..9)
            .map(|i| {
                let a = 0.2 + 0.3 * i as f64;
                [a.cos(), 0.0, a.sin()]
            })
            .collect();
        let e = err(&circle);
        assert!(
            e.contains("one plane") && e.contains("(0.000, 1.000, 0.000)"),
            "{e}"
        );
        let horizon: Vec<[f64; 3]> = (0..12)
            .map(|i| {
                let a = std::f64::consts::TAU * i as f64 / 12.0;
                [a.cos(), a.sin(), 0.0]
            })
            .collect();
        let e = err(&horizon);
        assert!(
            e.contains("one plane") && e.contains("(0.000, 0.000, 1.000)"),
            "{e}"
        );
        // A dome, and one low ring (a circle not through the scene), pass.
        assert!(check_light_spread(&lit_from(&dome())).is_ok());
        let ring: Vec<[f64; 3]> = (0..12)
            .map(|i| {
                let (a, e) = (std::f64::consts::TAU * i as f64 / 12.0, 5f64.to_radians());
                [e.cos() * a.cos(), e.cos() * a.sin(), e.sin()]
            })
            .collect();
        assert!(check_light_spread(&lit_from(&ring)).is_ok());
    }

    #[test]
    fn reweighting_passes_are_bounded() {
        let opts = NormalOptions {
            iterations: MAX_ITERATIONS + 1,
            ..NormalOptions::default()
        };
        let e = estimate(&lit_from(&dome()), &opts, &crate::progress::Silent)
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("iterations 101: ") && e.contains("0 to 100"),
            "{e}"
        );
    }

    #[test]
    fn the_kept_samples_are_those_of_a_sort() {
        // Ties, signs, zeros of both signs, NaN: the set a stable sort by
        // total_cmp (then index) puts at the ranks kept.
        let mut state = 7u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 33) as u32
        };
        let (mut order, mut weight) = (Vec::new(), Vec::new());
        for case in 0..400 {
            let m = 1 + case % 50;
            let y: Vec<f64> = (0..m)
                .map(|_| match next() % 8 {
                    0 => 0.0,
                    1 => -0.0,
                    2 => f64::NAN,
                    3 => -1.5,
                    _ => (next() % 5) as f64 * 0.25,
                })
                .collect();
            let lo = next() as usize % (m + 1);
            let hi = lo + next() as usize % (m + 1 - lo);
            let mut sorted: Vec<usize> = (0..m).collect();
            sorted.sort_by(|&a, &b| y[a].total_cmp(&y[b]).then(a.cmp(&b)));
            let mut want = vec![0.0; m];
            for &i in &sorted[lo..hi] {
                want[i] = 1.0;
            }
            mark_kept(&y, lo..hi, &mut order, &mut weight);
            assert_eq!(weight, want, "{y:?} {lo}..{hi}");
        }
    }

    #[test]
    fn the_trimming_keeps_the_middle_ranks() {
        assert_eq!(kept_range(49, 0.25, 0.1), (12, 45));
        assert_eq!(kept_range(10, 0.0, 0.0), (0, 10));
        assert_eq!(
            angular_error(&[[0.0, 0.0, 1.0]], &[[0.0, 1.0, 0.0]])
                .0
                .round(),
            90.0
        );
    }
}
