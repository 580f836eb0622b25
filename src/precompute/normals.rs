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
//! Eight pixels are fitted at once, one a vector lane: the
//! trimming and the median come from a sorting network, the same steps in
//! every lane, and a sample left out has weight 0 (the samples are finite:
//! datasets check their values), so no lane takes a branch of its own.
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
    let kept = kept_ranks(m, opts)?;
    check_light_spread(ds)?;
    let dirs = ds.directions();
    let (w, h) = (ds.width, ds.height);
    let plan = ds.band_plan(opts.memory_budget)?;
    let bands = ds.bands(&plan);
    progress.begin("normals", (bands.len() * m + h) as u64);
    let mut normals = vec![[0.0f32, 0.0, 1.0]; w * h];
    let mut albedo = vec![[0.0f32; 3]; w * h];
    let mut unsolved = 0;
    for &(y0, rows) in &bands {
        let band = ds.read_band(y0, rows, plan.decoders, progress)?;
        let at = y0 * w..y0 * w + band.pixels();
        let images: Vec<&[f32]> = band.images.iter().map(Vec::as_slice).collect();
        unsolved += fit_pixels(
            &dirs,
            &images,
            kept.clone(),
            opts.iterations,
            &mut normals[at.clone()],
            &mut albedo[at],
        );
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

/// [`estimate`] of pixels held in memory as one row: `images[i]` the
/// linear RGB (3 values a pixel) under `dirs[i]`, unit directions the
/// caller has checked for spread ([`check_light_spread`]). Errors: the
/// options' and fewer than three lights, as [`estimate`]'s, and images not
/// one a direction of one size.
pub(crate) fn estimate_pixels(
    dirs: &[[f64; 3]],
    images: &[&[f32]],
    opts: &NormalOptions,
) -> Result<NormalMap> {
    let kept = kept_ranks(dirs.len(), opts)?;
    let npx = images.first().map_or(0, |i| i.len() / 3);
    if images.len() != dirs.len() || images.iter().any(|i| i.len() != npx * 3) {
        return Err(Error::Invalid(format!(
            "photometric stereo of {} directions was given {} images of unequal or non-RGB \
             sizes",
            dirs.len(),
            images.len()
        )));
    }
    let mut normals = vec![[0.0f32, 0.0, 1.0]; npx];
    let mut albedo = vec![[0.0f32; 3]; npx];
    let unsolved = fit_pixels(
        dirs,
        images,
        kept,
        opts.iterations,
        &mut normals,
        &mut albedo,
    );
    Ok(NormalMap {
        width: npx,
        height: 1,
        normals,
        albedo,
        unsolved,
    })
}

/// The ranks kept of a pixel's `m` samples, the options checked.
fn kept_ranks(m: usize, opts: &NormalOptions) -> Result<std::ops::Range<usize>> {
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
    Ok(lo..hi)
}

/// Fits the pixels of `normals` (and `albedo`), `images[i]` their linear
/// RGB under `dirs[i]`, [`LANES`] at a time on the thread pool; a pixel
/// unsolved keeps its values. Returns how many were unsolved. Each pixel's
/// numbers are its own (no matter how the pixels are grouped or split).
fn fit_pixels(
    dirs: &[[f64; 3]],
    images: &[&[f32]],
    kept: std::ops::Range<usize>,
    iterations: usize,
    normals: &mut [[f32; 3]],
    albedo: &mut [[f32; 3]],
) -> usize {
    normals
        .par_chunks_mut(LANES)
        .zip(albedo.par_chunks_mut(LANES))
        .enumerate()
        // Tasks of some hundred pixels: a group alone is too little work.
        .with_min_len(32)
        .map_init(
            || Group::<LANES>::new(dirs),
            |group, (chunk, (normal, rho))| {
                let (px0, count) = (chunk * LANES, normal.len());
                for (rgb, img) in group.rgb.iter_mut().zip(images) {
                    let values = &img[px0 * 3..(px0 + count) * 3];
                    if count == LANES {
                        for k in 0..LANES {
                            for c in 0..3 {
                                rgb[c][k] = values[k * 3 + c] as f64;
                            }
                        }
                    } else {
                        for k in 0..LANES {
                            // A last group's spare lanes repeat its last pixel.
                            let px = k.min(count - 1);
                            for c in 0..3 {
                                rgb[c][k] = values[px * 3 + c] as f64;
                            }
                        }
                    }
                }
                let fits = fit_group(group, kept.clone(), iterations);
                let mut unsolved = 0;
                for (k, fit) in fits.into_iter().take(count).enumerate() {
                    match fit {
                        Some(fit) => (normal[k], rho[k]) = fit,
                        None => unsolved += 1,
                    }
                }
                unsolved
            },
        )
        .sum()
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

/// Pixels fitted together, one a lane: eight f64 lanes fill an AVX-512
/// register (two AVX2 ones). The fit is branch-free across the lanes (the
/// trimming's bounds and the median from a sorting network, each lane's
/// own decisions as selects), so it runs in vector lanes where a pixel's
/// selections and branches did not (4× faster on one core, `cargo bench
/// --bench precompute -- normals`); every lane's arithmetic is the
/// one-lane fit's, in the same order (tested bit for bit).
const LANES: usize = 8;

/// One group's buffers for [`fit_lanes`], per sample and lane, reused, and
/// what the lights give every group.
#[derive(Debug)]
struct Group<const L: usize> {
    /// The light directions, per sample.
    dirs: Vec<[f64; 3]>,
    /// Their products l_r·l_c for the normal matrix's entries
    /// ([`NORMAL_ENTRIES`]).
    products: Vec<[f64; 6]>,
    /// Linear RGB per sample, channel and lane (the input).
    rgb: Vec<[[f64; L]; 3]>,
    /// Luminance.
    y: Vec<[f64; L]>,
    /// The luminance as integer keys that order as `f64::total_cmp`.
    key: Vec<[i64; L]>,
    /// 1 for the samples the trimming kept, else 0.
    trimmed: Vec<[f64; L]>,
    /// Keys sorted: the luminance's, then the absolute residuals'.
    sorted: Vec<[i64; L]>,
    /// The comparators that sort `m` keys.
    network: Network,
    /// 1 for the kept samples facing the current normal, else 0.
    facing: Vec<[i64; L]>,
    /// Residuals y − l·g.
    residual: Vec<[f64; L]>,
    /// Current weight.
    weight: Vec<[f64; L]>,
}

/// The entries (r, c) of the symmetric normal matrix that are summed.
const NORMAL_ENTRIES: [(usize, usize); 6] = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)];

impl<const L: usize> Group<L> {
    fn new(dirs: &[[f64; 3]]) -> Self {
        let m = dirs.len();
        Group {
            dirs: dirs.to_vec(),
            products: dirs
                .iter()
                .map(|l| NORMAL_ENTRIES.map(|(r, c)| l[r] * l[c]))
                .collect(),
            rgb: vec![[[0.0; L]; 3]; m],
            y: vec![[0.0; L]; m],
            key: vec![[0; L]; m],
            trimmed: vec![[0.0; L]; m],
            sorted: vec![[0; L]; m],
            network: Network::new(m),
            facing: vec![[0; L]; m],
            residual: vec![[0.0; L]; m],
            weight: vec![[0.0; L]; m],
        }
    }
}

/// A key of `v` that orders as `f64::total_cmp` does (its own transformation
/// of the bits: negative values' magnitude bits flipped).
#[inline(always)]
fn total_order_key(v: f64) -> i64 {
    let bits = v.to_bits() as i64;
    bits ^ (((bits >> 63) as u64) >> 1) as i64
}

/// A network that sorts `values` values (Batcher's odd–even merge sort,
/// O(m log² m)): each comparator (a, b), a < b < values, puts the smaller
/// value at a.
#[derive(Debug)]
struct Network {
    pairs: Vec<(u32, u32)>,
    values: usize,
}

impl Network {
    /// The network for `m` values: made for the next power of two and
    /// pruned of the comparators that reach past `m` (those would only meet
    /// the +∞ padding, which stays where it is, so they do nothing).
    fn new(m: usize) -> Self {
        Network {
            pairs: batcher_pairs(m),
            values: m,
        }
    }
}

/// [`Network::new`]'s comparators.
fn batcher_pairs(m: usize) -> Vec<(u32, u32)> {
    let n = m.next_power_of_two();
    let mut pairs = Vec::new();
    let mut p = 1;
    while p < n {
        let mut k = p;
        while k >= 1 {
            let mut j = k % p;
            while j + k < n {
                for i in 0..k.min(n - j - k) {
                    let (a, b) = (i + j, i + j + k);
                    if a / (2 * p) == b / (2 * p) && b < m {
                        pairs.push((a as u32, b as u32));
                    }
                }
                j += 2 * k;
            }
            k /= 2;
        }
        p *= 2;
    }
    pairs
}

/// Sorts each lane of `v` (ascending) by `network`'s comparators: the same
/// steps in every lane, so they run in vector lanes where a sort's or a
/// selection's branches would not.
#[inline(always)]
fn sort_lanes<const L: usize>(v: &mut [[i64; L]], network: &Network) {
    for &(a, b) in &network.pairs {
        let (x, y) = (v[a as usize], v[b as usize]);
        let (mut low, mut high) = ([0i64; L], [0i64; L]);
        for k in 0..L {
            let less = x[k] < y[k];
            low[k] = if less { x[k] } else { y[k] };
            high[k] = if less { y[k] } else { x[k] };
        }
        v[a as usize] = low;
        v[b as usize] = high;
    }
}

/// `trimmed`: 1 for the samples a stable sort by `key` (ties by the
/// sample's index) puts at ranks `kept`, 0 for the others, in each lane.
/// The kept keys' least and greatest come from a sorted copy (`sorted`);
/// of the samples equal to either, their order by index says which are in.
#[inline(always)]
fn trim_lanes<const L: usize>(
    key: &[[i64; L]],
    sorted: &mut [[i64; L]],
    sort: impl Fn(&mut [[i64; L]]),
    kept: std::ops::Range<usize>,
    trimmed: &mut [[f64; L]],
) {
    debug_assert!(kept.start < kept.end && kept.end <= key.len());
    sorted.copy_from_slice(key);
    sort(sorted);
    let (least, most) = (sorted[kept.start], sorted[kept.end - 1]);
    // How many keys fall below each bound, and so how many equal to it
    // (by index) come before the kept ranks, or fit within them.
    let (mut below_least, mut below_most) = ([0i64; L], [0i64; L]);
    for kj in key {
        for k in 0..L {
            below_least[k] += (kj[k] < least[k]) as i64;
            below_most[k] += (kj[k] < most[k]) as i64;
        }
    }
    let skip: [i64; L] = std::array::from_fn(|k| kept.start as i64 - below_least[k]);
    let room: [i64; L] = std::array::from_fn(|k| kept.end as i64 - below_most[k]);
    let (mut seen_least, mut seen_most) = ([0i64; L], [0i64; L]);
    for (kj, t) in key.iter().zip(trimmed.iter_mut()) {
        for k in 0..L {
            let (at_least, at_most) = (kj[k] == least[k], kj[k] == most[k]);
            let keep = (kj[k] >= least[k])
                & (kj[k] <= most[k])
                & (!at_least | (seen_least[k] >= skip[k]))
                & (!at_most | (seen_most[k] < room[k]));
            t[k] = keep as u8 as f64;
            seen_least[k] += at_least as i64;
            seen_most[k] += at_most as i64;
        }
    }
}

/// Weighted least squares g = argmin Σ w (y − l·g)² in each lane (samples
/// of weight ≤ 0 left out); a lane is false where its kept lights span no
/// plane.
#[inline(always)]
fn solve_lanes<const L: usize>(
    dirs: &[[f64; 3]],
    products: &[[f64; 6]],
    y: &[[f64; L]],
    weight: &[[f64; L]],
) -> ([[f64; L]; 3], [bool; L]) {
    // The normal matrix's six entries a00 a01 a02 a11 a12 a22, and Σ w y l.
    // Weights and samples are finite (the datasets' values are checked)
    // and weights ≥ 0, so a weight 0 adds a zero: the sample is left out
    // without a branch.
    let mut a = [[0.0f64; L]; 6];
    let mut b = [[0.0f64; L]; 3];
    for (((l, ll), yi), wi) in dirs.iter().zip(products).zip(y).zip(weight) {
        for (e, &p) in ll.iter().enumerate() {
            for k in 0..L {
                a[e][k] += wi[k] * p;
            }
        }
        let wy: [f64; L] = std::array::from_fn(|k| wi[k] * yi[k]);
        for (r, &lr) in l.iter().enumerate() {
            for k in 0..L {
                b[r][k] += wy[k] * lr;
            }
        }
    }
    let mut g = [[0.0f64; L]; 3];
    let mut ok = [false; L];
    for k in 0..L {
        let [a00, a01, a02, a11, a12, a22] = a.map(|v| v[k]);
        // Cofactors of the symmetric matrix: its inverse is them / det.
        let c00 = a11 * a22 - a12 * a12;
        let c01 = a02 * a12 - a01 * a22;
        let c02 = a01 * a12 - a02 * a11;
        let c11 = a00 * a22 - a02 * a02;
        let c12 = a01 * a02 - a00 * a12;
        let c22 = a00 * a11 - a01 * a01;
        let det = a00 * c00 + a01 * c01 + a02 * c02;
        let trace = a00 + a11 + a22;
        // Lights in (nearly) one plane leave the normal undetermined.
        ok[k] = trace > 0.0 && det > 1e-9 * (trace * trace * trace);
        let (b0, b1, b2) = (b[0][k], b[1][k], b[2][k]);
        g[0][k] = (c00 * b0 + c01 * b1 + c02 * b2) / det;
        g[1][k] = (c01 * b0 + c11 * b1 + c12 * b2) / det;
        g[2][k] = (c02 * b0 + c12 * b1 + c22 * b2) / det;
    }
    (g, ok)
}

/// |g| per lane.
#[inline(always)]
fn norm_lanes<const L: usize>(g: &[[f64; L]; 3]) -> [f64; L] {
    std::array::from_fn(|k| (g[0][k] * g[0][k] + g[1][k] * g[1][k] + g[2][k] * g[2][k]).sqrt())
}

/// l·v per lane.
#[inline(always)]
fn dot_lanes<const L: usize>(l: &[f64; 3], v: &[[f64; L]; 3], k: usize) -> f64 {
    l[0] * v[0][k] + l[1] * v[1][k] + l[2] * v[2][k]
}

/// The pixels of `group.rgb`, one a lane: trimmed, then reweighted least
/// squares on the luminance; albedo per channel for the final normal. None:
/// unsolvable. `sort` is [`sort_lanes`] or a vector unit's own.
#[inline(always)]
fn fit_lanes<const L: usize>(
    group: &mut Group<L>,
    kept: std::ops::Range<usize>,
    iterations: usize,
    sort: impl Fn(&mut [[i64; L]], &Network),
) -> [Option<([f32; 3], [f32; 3])>; L] {
    let Group {
        dirs,
        products,
        rgb,
        y,
        key,
        trimmed,
        sorted,
        network,
        facing,
        residual,
        weight,
    } = group;
    for ((c, yi), ki) in rgb.iter().zip(y.iter_mut()).zip(key.iter_mut()) {
        for k in 0..L {
            yi[k] = c[0][k] * LUMA[0] + c[1][k] * LUMA[1] + c[2][k] * LUMA[2];
            ki[k] = total_order_key(yi[k]);
        }
    }
    trim_lanes(key, sorted, |v| sort(v, network), kept, trimmed);
    weight.copy_from_slice(trimmed);
    let (mut g, solved) = solve_lanes(dirs, products, y, weight);
    let mut live = solved;
    for _ in 0..iterations {
        if !live.contains(&true) {
            break;
        }
        let norm = norm_lanes(&g);
        let n: [[f64; L]; 3] = std::array::from_fn(|c| std::array::from_fn(|k| g[c][k] / norm[k]));
        let mut count = [0i64; L];
        for (i, l) in dirs.iter().enumerate() {
            let (t, f, yi) = (&trimmed[i], &mut facing[i], &y[i]);
            let (r, s) = (&mut residual[i], &mut sorted[i]);
            for k in 0..L {
                let face = (t[k] > 0.0) & (dot_lanes(l, &n, k) > 0.0);
                f[k] = face as i64;
                count[k] += face as i64;
                r[k] = yi[k] - dot_lanes(l, &g, k);
                // Absolute values' bits order as the values (sign clear);
                // the others sort after every facing sample.
                s[k] = if face {
                    r[k].abs().to_bits() as i64
                } else {
                    i64::MAX
                };
            }
        }
        // The median of the facing samples' absolute residuals: the one at
        // count/2 of them sorted.
        sort(sorted, network);
        let median: [f64; L] =
            std::array::from_fn(|k| f64::from_bits(sorted[(count[k] / 2) as usize][k] as u64));
        // Lanes with fewer than three facing samples stop as they are.
        let update: [bool; L] = std::array::from_fn(|k| live[k] && count[k] >= 3);
        let scale: [f64; L] =
            std::array::from_fn(|k| (median[k] / 0.6745).max(1e-6 * norm[k]) * TUKEY_C);
        for ((r, f), w) in residual.iter().zip(facing.iter()).zip(weight.iter_mut()) {
            for k in 0..L {
                let u = r[k] / scale[k];
                let t = 1.0 - u * u;
                let new = if (f[k] != 0) & (u.abs() < 1.0) {
                    t * t
                } else {
                    0.0
                };
                w[k] = if update[k] { new } else { w[k] };
            }
        }
        let (next, ok) = solve_lanes(dirs, products, y, weight);
        for k in 0..L {
            let take = update[k] && ok[k];
            for c in 0..3 {
                g[c][k] = if take { next[c][k] } else { g[c][k] };
            }
            live[k] = take;
        }
    }
    let norm = norm_lanes(&g);
    let n: [[f64; L]; 3] = std::array::from_fn(|c| std::array::from_fn(|k| g[c][k] / norm[k]));
    let mut num = [[0.0f64; L]; 3];
    let mut den = [0.0f64; L];
    for ((l, w), c) in dirs.iter().zip(weight.iter()).zip(rgb.iter()) {
        // The weight where the sample faces the normal, else 0 (finite
        // values: a zero weight adds zeros).
        let ws: [f64; L] = std::array::from_fn(|k| w[k] * dot_lanes(l, &n, k).max(0.0));
        for k in 0..L {
            let s = dot_lanes(l, &n, k);
            for ch in 0..3 {
                num[ch][k] += ws[k] * c[ch][k];
            }
            den[k] += ws[k] * s;
        }
    }
    std::array::from_fn(|k| {
        if !solved[k] || !norm[k].is_finite() || norm[k] <= 0.0 {
            return None;
        }
        let normal = [0, 1, 2].map(|c| n[c][k] as f32);
        let albedo = [0, 1, 2].map(|c| {
            if den[k] > 0.0 {
                (std::f64::consts::PI * num[c][k] / den[k]) as f32
            } else {
                0.0
            }
        });
        Some((normal, albedo))
    })
}

/// [`fit_lanes`] of [`LANES`] pixels with the widest vector unit the CPU
/// has; the same numbers on every path (no fused multiply-adds: the
/// compiler does not contract, and the rest is IEEE exact).
fn fit_group(
    group: &mut Group<LANES>,
    kept: std::ops::Range<usize>,
    iterations: usize,
) -> [Option<([f32; 3], [f32; 3])>; LANES] {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512vl") {
            // SAFETY: the CPU has AVX-512F and VL.
            return unsafe { x86::fit_group_avx512(group, kept, iterations) };
        }
        if is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2.
            return unsafe { x86::fit_group_avx2(group, kept, iterations) };
        }
    }
    fit_lanes(group, kept, iterations, sort_lanes)
}

/// The fit compiled for AVX-512 and AVX2, with their own sorts: the
/// compiler does not turn [`sort_lanes`]' 64-bit minima and maxima into
/// vector instructions.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Group, LANES, Network, fit_lanes};
    use std::arch::x86_64::*;

    /// Sorts each lane of `v` by `network`'s comparators, a row's 8 lanes
    /// as two halves of 4, `min_max` giving a half's least and greatest.
    /// 256-bit, not 512: whole-row stores were not forwarded to the next
    /// layer's loads (the sort 1.5× slower). Panics when an index of
    /// `network` is for more values than `v` holds: the rows are read and
    /// written unchecked.
    #[inline(always)]
    fn sort_halves(
        v: &mut [[i64; LANES]],
        network: &Network,
        min_max: impl Fn(__m256i, __m256i) -> (__m256i, __m256i),
    ) {
        assert!(network.values <= v.len(), "a network for more values");
        let p = v.as_mut_ptr();
        for &(a, b) in &network.pairs {
            for half in 0..2 {
                // SAFETY: a < b < network.values ≤ v.len() (the network's
                // making, checked above), each half 4 of the row's 8 values;
                // unaligned loads and stores.
                unsafe {
                    let pa = p.add(a as usize).cast::<__m256i>().add(half);
                    let pb = p.add(b as usize).cast::<__m256i>().add(half);
                    let (least, most) = min_max(_mm256_loadu_si256(pa), _mm256_loadu_si256(pb));
                    _mm256_storeu_si256(pa, least);
                    _mm256_storeu_si256(pb, most);
                }
            }
        }
    }

    /// # Safety
    /// The CPU has AVX-512F and AVX-512VL.
    #[target_feature(enable = "avx512f,avx512vl")]
    pub(super) unsafe fn fit_group_avx512(
        group: &mut Group<LANES>,
        kept: std::ops::Range<usize>,
        iterations: usize,
    ) -> [Option<([f32; 3], [f32; 3])>; LANES] {
        let sort = |v: &mut [[i64; LANES]], network: &Network| {
            // AVX-512F and VL, this function's (closures inherit them).
            sort_halves(v, network, |x, y| {
                (_mm256_min_epi64(x, y), _mm256_max_epi64(x, y))
            })
        };
        fit_lanes(group, kept, iterations, sort)
    }

    /// # Safety
    /// The CPU has AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn fit_group_avx2(
        group: &mut Group<LANES>,
        kept: std::ops::Range<usize>,
        iterations: usize,
    ) -> [Option<([f32; 3], [f32; 3])>; LANES] {
        let sort = |v: &mut [[i64; LANES]], network: &Network| {
            // AVX2, this function's (closures inherit it).
            sort_halves(v, network, |x, y| {
                let greater = _mm256_cmpgt_epi64(x, y);
                (
                    _mm256_blendv_epi8(x, y, greater),
                    _mm256_blendv_epi8(y, x, greater),
                )
            })
        };
        fit_lanes(group, kept, iterations, sort)
    }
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

    /// One pixel fitted alone (one lane).
    fn fit_pixel(
        dirs: &[[f64; 3]],
        rgb: &[[f64; 3]],
        kept: std::ops::Range<usize>,
        iterations: usize,
    ) -> Option<([f32; 3], [f32; 3])> {
        let mut group = Group::<1>::new(dirs);
        for (g, v) in group.rgb.iter_mut().zip(rgb) {
            *g = v.map(|c| [c]);
        }
        fit_lanes(&mut group, kept, iterations, sort_lanes)[0]
    }

    /// The fit as first written, a pixel at a time with nalgebra and a
    /// sort: what the lanes must agree with.
    fn reference_fit(
        dirs: &[[f64; 3]],
        rgb: &[[f64; 3]],
        kept: std::ops::Range<usize>,
        iterations: usize,
    ) -> Option<([f32; 3], [f32; 3])> {
        let dirs: Vec<Vector3<f64>> = dirs.iter().map(|&v| v.into()).collect();
        let solve = |weight: &[f64], y: &[f64]| {
            let mut ata = Matrix3::<f64>::zeros();
            let mut aty = Vector3::<f64>::zeros();
            for ((l, &yi), &wi) in dirs.iter().zip(y).zip(weight) {
                if wi > 0.0 {
                    ata += wi * l * l.transpose();
                    aty += wi * yi * l;
                }
            }
            let trace = ata.trace();
            if trace <= 0.0 || ata.determinant() <= 1e-9 * trace.powi(3) {
                return None;
            }
            ata.try_inverse().map(|inv| inv * aty)
        };
        let m = dirs.len();
        let y: Vec<f64> = rgb
            .iter()
            .map(|c| c.iter().zip(LUMA).map(|(v, l)| v * l).sum::<f64>())
            .collect();
        let mut order: Vec<usize> = (0..m).collect();
        order.sort_by(|&a, &b| y[a].total_cmp(&y[b]).then(a.cmp(&b)));
        let mut weight = vec![0.0; m];
        for &i in &order[kept] {
            weight[i] = 1.0;
        }
        let trimmed = weight.clone();
        let mut g = solve(&weight, &y)?;
        for _ in 0..iterations {
            let n = g.normalize();
            let residuals: Vec<(usize, f64)> = (0..m)
                .filter(|&i| trimmed[i] > 0.0 && n.dot(&dirs[i]) > 0.0)
                .map(|i| (i, y[i] - dirs[i].dot(&g)))
                .collect();
            let mut abs: Vec<f64> = residuals.iter().map(|r| r.1.abs()).collect();
            if abs.len() < 3 {
                break;
            }
            abs.sort_by(f64::total_cmp);
            let scale = (abs[abs.len() / 2] / 0.6745).max(1e-6 * g.norm());
            weight.iter_mut().for_each(|w| *w = 0.0);
            for &(i, r) in &residuals {
                let u = r / (TUKEY_C * scale);
                if u.abs() < 1.0 {
                    weight[i] = (1.0 - u * u).powi(2);
                }
            }
            match solve(&weight, &y) {
                Some(next) => g = next,
                None => break,
            }
        }
        let norm = g.norm();
        if !norm.is_finite() || norm <= 0.0 {
            return None;
        }
        let n = g / norm;
        let albedo = [0, 1, 2].map(|c| {
            let (mut num, mut den) = (0.0f64, 0.0f64);
            for i in 0..m {
                let s = n.dot(&dirs[i]);
                if weight[i] > 0.0 && s > 0.0 {
                    num += weight[i] * rgb[i][c] * s;
                    den += weight[i] * s * s;
                }
            }
            if den > 0.0 {
                (std::f64::consts::PI * num / den) as f32
            } else {
                0.0
            }
        });
        Some(([n.x as f32, n.y as f32, n.z as f32], albedo))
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
        for n in [[0.0, 0.0, 1.0], [0.4, -0.3, 0.8], [-0.6, 0.2, 0.5]] {
            let n = unit(n);
            let rho = [0.8, 0.5, 0.2];
            let rgb: Vec<[f64; 3]> = dirs.iter().map(|&l| lambert(n, rho, l)).collect();
            let (lo, hi) = kept_range(dirs.len(), 0.25, 0.1);
            let (est, a) = fit_pixel(&dirs, &rgb, lo..hi, 3).unwrap();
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
        let m = dirs.len();
        let plain = fit_pixel(&dirs, &rgb, 0..m, 0).unwrap().0;
        let (lo, hi) = kept_range(m, 0.25, 0.1);
        let robust = fit_pixel(&dirs, &rgb, lo..hi, 3).unwrap().0;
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
        let black = vec![[0.0; 3]; dirs.len()];
        assert!(fit_pixel(&dirs, &black, 0..dirs.len(), 3).is_none());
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
        assert!(fit_pixel(&plane, &rgb, 0..9, 3).is_none());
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
    fn pixels_in_memory_fit_as_a_dataset_and_mismatched_images_are_refused() {
        let dirs = dome();
        let pixels = pixels(&dirs, 21);
        let images: Vec<Vec<f32>> = (0..dirs.len())
            // Not below 0: a dataset's bands clamp negative values to 0.
            .map(|i| {
                pixels
                    .iter()
                    .flat_map(|p| p[i].map(|v| v.max(0.0) as f32))
                    .collect()
            })
            .collect();
        let opts = NormalOptions::default();
        let slices: Vec<&[f32]> = images.iter().map(Vec::as_slice).collect();
        let alone = estimate_pixels(&dirs, &slices, &opts).unwrap();
        let ds = Dataset::from_memory(images.clone(), &dirs, 21, 1, None).unwrap();
        let whole = estimate(&ds, &opts, &crate::progress::Silent).unwrap();
        assert_eq!(
            (alone.width, alone.height, alone.unsolved),
            (21, 1, whole.unsolved)
        );
        assert_eq!(
            (&alone.normals, &alone.albedo),
            (&whole.normals, &whole.albedo)
        );
        let short = [&slices[..3], &[&images[3][..30]], &slices[4..]].concat();
        for bad in [&slices[..dirs.len() - 1], &short[..]] {
            let e = estimate_pixels(&dirs, bad, &opts).unwrap_err().to_string();
            assert!(e.contains("35 directions") && e.contains("unequal"), "{e}");
        }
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

    /// Test values of 31 bits from [`crate::testing::lcg`].
    fn numbers(seed: u64) -> impl FnMut() -> u32 {
        let mut next = crate::testing::lcg(seed);
        move || (next() >> 33) as u32
    }

    #[test]
    fn the_network_sorts() {
        // Every 0/1 sequence up to 12 values (the 0–1 principle), and random
        // keys of every length to 70 and of 349.
        for m in 1..=12usize {
            let net = Network::new(m);
            for bits in 0u32..1 << m {
                let mut v: Vec<[i64; 1]> = (0..m).map(|i| [(bits >> i & 1) as i64]).collect();
                sort_lanes(&mut v, &net);
                assert!(v.windows(2).all(|w| w[0] <= w[1]), "{m} {bits:b}");
            }
        }
        let mut next = numbers(3);
        for m in (1..=70).chain([349]) {
            let net = Network::new(m);
            let mut v: Vec<[i64; 2]> = (0..m)
                .map(|_| [next() as i64 % 9 - 4, (next() as i64) << 20])
                .collect();
            let mut want: [Vec<i64>; 2] = [0, 1].map(|k| v.iter().map(|x| x[k]).collect());
            want.iter_mut().for_each(|w| w.sort());
            sort_lanes(&mut v, &net);
            for (k, want) in want.iter().enumerate() {
                assert_eq!(&v.iter().map(|x| x[k]).collect::<Vec<_>>(), want, "{m}");
            }
        }
        // 268 comparators for 36 values, where rank counts take 1,260 pairs.
        assert_eq!(Network::new(36).pairs.len(), 268);
    }

    #[test]
    fn the_kept_samples_are_those_of_a_sort() {
        // Ties, signs, zeros of both signs, NaN: the set a stable sort by
        // total_cmp (then index) puts at the ranks kept.
        let mut next = numbers(7);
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
            let lo = next() as usize % m;
            let hi = lo + 1 + next() as usize % (m - lo);
            let mut sorted: Vec<usize> = (0..m).collect();
            sorted.sort_by(|&a, &b| y[a].total_cmp(&y[b]).then(a.cmp(&b)));
            let mut want = vec![0.0; m];
            for &i in &sorted[lo..hi] {
                want[i] = 1.0;
            }
            let key: Vec<[i64; 1]> = y.iter().map(|&v| [total_order_key(v)]).collect();
            let mut trimmed = vec![[0.0]; m];
            let net = Network::new(m);
            let sort = |v: &mut [[i64; 1]]| sort_lanes(v, &net);
            trim_lanes(&key, &mut vec![[0]; m], sort, lo..hi, &mut trimmed);
            assert_eq!(trimmed.concat(), want, "{y:?} {lo}..{hi}");
        }
    }

    /// Pixels of every kind: Lambertian under shadows and highlights with
    /// noise, black, a single lit sample, negative values, huge values.
    fn pixels(dirs: &[[f64; 3]], count: usize) -> Vec<Vec<[f64; 3]>> {
        let mut next = numbers(11);
        let mut unif = move || next() as f64 / (1u64 << 31) as f64;
        (0..count)
            .map(|p| {
                let n = unit([unif() - 0.5, unif() - 0.5, 0.2 + unif()]);
                let rho = [unif(), unif(), unif()];
                dirs.iter()
                    .enumerate()
                    .map(|(i, &l)| match p % 7 {
                        0 => [0.0; 3],
                        1 => [if i == 3 { 0.5 } else { 0.0 }; 3],
                        2 => lambert(n, rho, l).map(|v| v - 0.05),
                        3 => lambert(n, rho, l).map(|v| v * 1e30),
                        _ => {
                            let shadow = if l[0] * n[1] - l[1] * n[0] > 0.3 {
                                0.1
                            } else {
                                1.0
                            };
                            let h = unit([l[0], l[1], l[2] + 1.0]);
                            let nh = (n[0] * h[0] + n[1] * h[1] + n[2] * h[2]).max(0.0);
                            lambert(n, rho, l)
                                .map(|v| v * shadow + nh.powi(60) + 0.01 * (unif() - 0.5))
                        }
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn lanes_fit_as_one_pixel_alone_and_as_the_first_fit() {
        let dirs = dome();
        let m = dirs.len();
        let (lo, hi) = kept_range(m, 0.25, 0.1);
        let all = pixels(&dirs, 8 * 13);
        let mut group = Group::<LANES>::new(&dirs);
        let (mut solved, mut worst) = (0, 0.0f64);
        for chunk in all.chunks(LANES) {
            for i in 0..m {
                for (k, px) in chunk.iter().enumerate() {
                    for c in 0..3 {
                        group.rgb[i][c][k] = px[i][c];
                    }
                }
            }
            // The dispatched path (AVX-512 here, where the CPU has it).
            let lanes = fit_group(&mut group, lo..hi, 3);
            for (px, lane) in chunk.iter().zip(lanes) {
                let alone = fit_pixel(&dirs, px, lo..hi, 3);
                assert_eq!(
                    lane.map(|(n, a)| (n.map(f32::to_bits), a.map(f32::to_bits))),
                    alone.map(|(n, a)| (n.map(f32::to_bits), a.map(f32::to_bits)))
                );
                let first = reference_fit(&dirs, px, lo..hi, 3);
                assert_eq!(lane.is_some(), first.is_some(), "{px:?}");
                if let (Some((n, a)), Some((n0, a0))) = (lane, first) {
                    solved += 1;
                    // Components, not angles: acos near 1 turns an f32
                    // rounding into 0.01°.
                    for c in 0..3 {
                        worst = worst.max((n[c] - n0[c]).abs() as f64);
                    }
                    for c in 0..3 {
                        assert!(
                            (a[c] - a0[c]).abs() <= 1e-5 * a0[c].abs().max(1.0),
                            "{a:?} {a0:?}"
                        );
                    }
                }
            }
        }
        assert!(solved > 60 && worst < 1e-6, "{solved} solved, {worst}");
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
