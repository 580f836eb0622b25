//! The paper's precomputing phase: reflection maps → alignment → PCA →
//! coefficients, streaming the dataset in bands of rows.
//!
//! Pass 1 builds every pixel's reflection maps (three colour planes), finds
//! its alignment angle, and accumulates the Gram matrix of the aligned maps in
//! f64. The eigencomponents follow. Pass 2 builds the maps again and fits the
//! coefficients: for unaligned models the projection κ = Φ(v − μ); for
//! aligned ones the least-squares fit of the untouched map v by the components
//! rotated to the pixel's angle bin, κ = argmin ‖v − Rot_θ(μ + Φᵀκ)‖, so the
//! data are never resampled. When the whole dataset fits the memory budget it
//! is read once and kept between the passes.
//!
//! Clustered PCA (Sloan et al. 2003; `clusters` K > 1): after pass 1, every
//! pixel's first D = 16 global PCA coefficients are its features; k-means
//! ([`crate::precompute::cluster`]) on a deterministic subsample of at most 2¹⁷
//! pixels gives K centres and every pixel joins the nearest. Each cluster
//! then accumulates its own Gram matrix (of the aligned maps, in pixel
//! order) and gets its own mean and P components; pass 2 projects every
//! pixel with its (cluster, angle bin) projector. 8-bit codes get a scale
//! and offset per cluster and component.
//!
//! Where things are: this file holds the options and the public calls;
//! `pipeline` the stages in order (plan, allocation, pass 1, the global
//! basis, projectors, fold, pass 2, storage, assembly); `bands` the band
//! source (the dataset's bands as the passes read them) and the pixels'
//! maps; `projection` the projectors and pass 2's projection; `clusters`
//! clustered PCA's stages; `fold_job` the folded projection fitted for one
//! model; `shared_bases` the bases cross-validation's fits share; `spill`
//! the temporary file of an 8-bit model's values read in bands; `tiles`
//! the file of a row tile, pass 2 of some rows only
//! ([`crate::precompute::tiles`] splits one capture between machines).

use crate::input::dataset::{Band, Dataset};
use crate::model::grid::{HemisphereGrid, Projection};
use crate::model::rotation::{self, AngleBins, RotationTable};
use crate::model::{Alignment, Coefficients, ColorBasis, Model, ModelInfo, Quantization};
use crate::model::{Interpolation, InterpolationSpace};
use crate::precompute::align;
use crate::precompute::basis::{self, ColumnBatch, GramAccumulator, Pca};
use crate::precompute::fold::{self as folding, Folded};
use crate::precompute::interpolate::CellSampling;
use crate::precompute::nonnegative::{self, Reconstruction};
use crate::precompute::project_rows::{PackedComponents, project_rows};
use crate::progress::Progress;
use crate::{Error, Result};
use nalgebra::DMatrix;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

mod bands;
mod clusters;
mod fold_job;
mod pipeline;
mod projection;
mod shared_bases;
mod spill;
mod tiles;

pub use bands::pixel_maps;
use bands::*;
use clusters::*;
use fold_job::*;
pub use fold_job::{FOLD_SHARE, FOLD_TOLERANCE};
pub use pipeline::{Made, Pass2Rows, TileSummary, compress_rows, compress_sharing};
use projection::*;
pub use projection::{Projector, projector};
pub use shared_bases::SharedBases;
use spill::*;

/// The settings that shape a model and that `compress` may choose for the
/// data (by cross-validation within a byte budget, [`crate::precompute::choose`]):
/// P, the colour basis, alignment, storage, interpolation, clusters and a
/// coded model's plane quality. One struct, so a fit's options
/// ([`CompressOptions`]), a scored candidate
/// ([`Candidate`](crate::precompute::choose::Candidate)) and a request's
/// given settings ([`GivenSettings`]) never copy these fields one by one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelSettings {
    /// Number of eigencomponents P.
    pub components: usize,
    /// Grey components shared by the colour planes, or coloured ones.
    pub color: ColorBasis,
    /// Alignment.
    pub alignment: Alignment,
    /// Coefficient storage.
    pub quantization: Quantization,
    /// How light samples become cells.
    pub interpolation: Interpolation,
    /// What is interpolated between lights: linear or encoded values.
    pub interpolation_space: InterpolationSpace,
    /// Clusters K of clustered PCA (1: one basis for all pixels).
    pub clusters: usize,
    /// WebP quality (0–100) of a coded model's planes
    /// ([`Quantization::Webp`]).
    pub plane_quality: u8,
}

impl Default for ModelSettings {
    /// One fit's defaults: 25 per-channel components, alignment `Auto`,
    /// f16, interpolation `Auto` in linear values, one cluster (the
    /// `compress` command's own defaults are chosen per dataset,
    /// [`crate::precompute::choose::compress_request`]).
    fn default() -> Self {
        ModelSettings {
            components: 25,
            color: ColorBasis::PerChannel,
            alignment: Alignment::Auto,
            quantization: Quantization::F16,
            interpolation: Interpolation::Auto,
            interpolation_space: InterpolationSpace::Linear,
            clusters: 1,
            plane_quality: DEFAULT_PLANE_QUALITY,
        }
    }
}

/// The [`ModelSettings`] a user gives: `Some` fixes a setting, `None`
/// leaves it to be chosen (or defaulted) for the data.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct GivenSettings {
    /// Eigencomponents P, or `None` for the most the budget allows.
    pub components: Option<usize>,
    /// Colour basis, or `None` to choose.
    pub color: Option<ColorBasis>,
    /// Alignment (`Auto` and `None` are chosen).
    pub alignment: Option<Alignment>,
    /// Coefficient storage, or `None` to choose.
    pub quantization: Option<Quantization>,
    /// How samples become cells (`Auto` and `None`: direct on grid
    /// lights, else the spline, the other interpolants tried by the
    /// cross-validation).
    pub interpolation: Option<Interpolation>,
    /// Interpolation space, or `None` to choose.
    pub interpolation_space: Option<InterpolationSpace>,
    /// Clusters K, or `None` for
    /// [`default_clusters`](crate::precompute::choose::default_clusters).
    pub clusters: Option<usize>,
    /// WebP quality of a coded model's planes, or `None` to choose it with
    /// P ([`rate_distortion`](crate::precompute::choose::rate_distortion)).
    pub plane_quality: Option<u8>,
}

impl GivenSettings {
    /// The settings given, the others taken from `defaults`.
    pub fn unwrap_or(&self, defaults: &ModelSettings) -> ModelSettings {
        ModelSettings {
            components: self.components.unwrap_or(defaults.components),
            color: self.color.unwrap_or(defaults.color),
            alignment: self.alignment.unwrap_or(defaults.alignment),
            quantization: self.quantization.unwrap_or(defaults.quantization),
            interpolation: self.interpolation.unwrap_or(defaults.interpolation),
            interpolation_space: self
                .interpolation_space
                .unwrap_or(defaults.interpolation_space),
            clusters: self.clusters.unwrap_or(defaults.clusters),
            plane_quality: self.plane_quality.unwrap_or(defaults.plane_quality),
        }
    }
}

/// Options of `compress`: the model's [`settings`](CompressOptions::settings)
/// and how the fit is made. `S` is [`ModelSettings`] for a fit; a request
/// ([`Request`](crate::precompute::choose::Request)) holds
/// [`GivenSettings`], some settings left to be chosen.
#[derive(Debug, Clone, PartialEq)]
pub struct CompressOptions<S = ModelSettings> {
    /// Grid size Q.
    pub q: usize,
    /// Grid projection.
    pub projection: Projection,
    /// The settings that shape the model (P, colour basis, alignment,
    /// storage, interpolation, clusters, plane quality).
    pub settings: S,
    /// Alignment threshold, a fraction of each map's maximum of R+G+B.
    pub threshold: f32,
    /// Angle bins over the full circle for aligned models.
    pub angle_bins: usize,
    /// Subtract the mean map before PCA.
    pub centred: bool,
    /// Bytes of decoded samples held at once (sets the band height).
    pub memory_budget: usize,
    /// Fit coefficients whose reflection maps hold no negative light
    /// ([`crate::precompute::nonnegative`]) instead of the plain least-squares ones.
    pub nonnegative: bool,
    /// Pixels the PCA statistics (the Gram matrices, global and per
    /// cluster) are gathered from at most: larger images contribute a
    /// deterministic random sample of about this many ([`StatisticsSample`]);
    /// every pixel is still projected. 0: every pixel.
    pub statistics_pixels: usize,
    /// Whether a [`Quantization::Webp`] fit codes its planes (else its
    /// 8-bit codes are left as they are, for the chooser to code).
    pub code_planes: bool,
    /// Whether an unaligned model projects pixels' light samples directly
    /// ([`crate::precompute::fold`]): every pixel's, exactly, where the
    /// cells are linear in the samples; with encoded interpolation, by a
    /// fitted projection, only the smoothest pixels', as many as keep the
    /// added error within [`FOLD_SHARE`] (or [`FOLD_TOLERANCE`]). Else
    /// every pixel's map is made and projected.
    pub fold: bool,
    /// The squared error a value that relighting at lights the fit has not
    /// seen is expected to leave (the cross-validation's estimate, in its
    /// units: 8-bit codes for 8-bit images, linear values otherwise), if
    /// known: a fitted fold may add [`FOLD_SHARE`] of it. Unknown, it may
    /// add [`FOLD_TOLERANCE`] of the basis's own error on its pixels.
    pub expected_mse: Option<f64>,
}

impl Default for CompressOptions {
    fn default() -> Self {
        CompressOptions {
            q: 21,
            projection: Projection::Equidistant,
            settings: ModelSettings::default(),
            threshold: align::DEFAULT_THRESHOLD,
            angle_bins: rotation::DEFAULT_BINS,
            centred: true,
            memory_budget: 1 << 30,
            nonnegative: false,
            statistics_pixels: STATISTICS_PIXELS,
            code_planes: true,
            fold: true,
            expected_mse: None,
        }
    }
}

impl<S> CompressOptions<S> {
    /// The same options with other settings (a request's given settings
    /// settled into a fit's, or the other way).
    pub fn with_settings<T>(self, settings: T) -> CompressOptions<T> {
        CompressOptions {
            q: self.q,
            projection: self.projection,
            settings,
            threshold: self.threshold,
            angle_bins: self.angle_bins,
            centred: self.centred,
            memory_budget: self.memory_budget,
            nonnegative: self.nonnegative,
            statistics_pixels: self.statistics_pixels,
            code_planes: self.code_planes,
            fold: self.fold,
            expected_mse: self.expected_mse,
        }
    }
}

/// Default of [`ModelSettings::plane_quality`] (the rate–distortion
/// chooser of `compress` picks its own).
pub const DEFAULT_PLANE_QUALITY: u8 = 90;

/// Default of [`CompressOptions::statistics_pixels`]: images up to 2¹⁷
/// pixels (e.g. 320×240, 512×256) use every pixel; a joint colour Gram
/// matrix costs some 640 k multiply-adds a pixel, so a 1024×1024 image's
/// would cost 0.7 T: a sample of 2¹⁷ pixels estimates 76 components of
/// 1047 values with the sampling error of the whole 320×240 image, which
/// measured no loss there (docs/results.md).
pub const STATISTICS_PIXELS: usize = 1 << 17;

/// Checks [`CompressOptions::statistics_pixels`] for a fit of `opts` on an
/// image of `pixels`: 0 or at least
/// [`crate::precompute::basis::MIN_SAMPLE_PIXELS`], and, where it is a
/// sample, room for every basis (each cluster's) to see more maps than it
/// has components (a basis of P components learnt from fewer than P + 1
/// maps holds components no pixel showed it; a pixel gives one map a colour
/// set).
pub fn check_statistics_sample(opts: &CompressOptions, pixels: usize) -> Result<()> {
    crate::precompute::basis::check_sample_pixels("statistics_pixels", opts.statistics_pixels)?;
    let sample = opts.statistics_pixels;
    let maps = opts
        .settings
        .clusters
        .saturating_mul(opts.settings.components.saturating_add(1));
    let needed = maps.div_ceil(opts.settings.color.sets());
    if sample != 0 && sample < pixels && sample < needed {
        return Err(Error::parameter(
            "statistics_pixels",
            sample,
            format!(
                "{} cluster(s) of {} components ({} colour) need at least {needed} sampled \
                 pixels; give at least {needed}, or 0 for every pixel",
                opts.settings.clusters,
                opts.settings.components,
                opts.settings.color.name()
            ),
        ));
    }
    Ok(())
}

/// Which pixels feed the PCA statistics: a Bernoulli sample of rate
/// `max / count` decided by a hash of the pixel index, so it is the same
/// for every band plan and thread count, and has no stride that could
/// alias with image columns or a checkerboard.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StatisticsSample {
    /// Hash values below this are in (u64::MAX: every pixel).
    below: u64,
}

impl StatisticsSample {
    /// About `max` of `count` pixels (every pixel when `max` is 0 or
    /// `count ≤ max`).
    pub fn new(count: usize, max: usize) -> Self {
        let below = if max == 0 || count <= max {
            u64::MAX
        } else {
            (max as f64 / count as f64 * u64::MAX as f64) as u64
        };
        StatisticsSample { below }
    }

    /// Every pixel is in.
    pub fn is_all(&self) -> bool {
        self.below == u64::MAX
    }

    /// Whether pixel `px` (row-major index) is in.
    #[inline]
    pub fn contains(&self, px: usize) -> bool {
        if self.below == u64::MAX {
            return true;
        }
        crate::input::dataset::splitmix64(px as u64) < self.below
    }

    /// The offsets `j < count` of the pixels `first + j` that are in.
    pub fn offsets_in(&self, first: usize, count: usize) -> Vec<usize> {
        (0..count).filter(|&j| self.contains(first + j)).collect()
    }
}

/// Keeps the pixels `sel` of [`chunk_maps`]'s cell-major buffer `mt` of
/// `cnt` pixels, in order, as a buffer of `sel.len()` pixels.
fn compact_chunk(mt: &mut Vec<f32>, cnt: usize, sel: &[usize]) {
    let (m, ms) = (3 * cnt, 3 * sel.len());
    let n = mt.len() / m.max(1);
    let mut out = vec![0.0f32; n * ms];
    if ms == 0 {
        *mt = out;
        return;
    }
    for (src, dst) in mt.chunks_exact(m).zip(out.chunks_exact_mut(ms)) {
        for (jj, &j) in sel.iter().enumerate() {
            dst[3 * jj..3 * jj + 3].copy_from_slice(&src[3 * j..3 * j + 3]);
        }
    }
    *mt = out;
}

/// Pixels per work item.
const CHUNK: usize = 256;

/// Pixels a partial Gram sum covers: fixed, so the sums (and the model's
/// bytes) do not depend on the thread count.
const GRAM_PART: usize = 16 * CHUNK;

/// Pixels a work item of pass 2 projects when it assigns clusters: a
/// cluster's share of 256 pixels was a matrix product too short to pay for
/// packing its projector (packing was 28 % of pass 2).
const ASSIGNED_CHUNK: usize = 8 * CHUNK;

/// Columns (vectors) a Gram matrix's f32 products take at once
/// ([`ColumnBatch`]).
const GRAM_BATCH: usize = 1024;

/// The largest finite f16 value.
const F16_LARGEST: f32 = 65504.0;

/// How far `values` reach past f16 when they do not fit it: their largest
/// magnitude, or `f32::MAX` for one that is not finite (NaN included,
/// which `f32::max` alone would pass over: stored as f16 it would go
/// unnoticed, while the f32 fall-back's check names it).
fn past_f16(values: &[f32]) -> Option<f32> {
    let mut big = 0.0f32;
    for v in values {
        if !v.is_finite() {
            return Some(f32::MAX);
        }
        big = big.max(v.abs());
    }
    (big > F16_LARGEST).then_some(big)
}

/// A zeroed vector of `len` values, or an error naming `what` when the
/// memory cannot be had (instead of aborting the process).
fn zeroed<T: Clone + Default>(len: usize, what: &str) -> Result<Vec<T>> {
    let mut v = Vec::new();
    v.try_reserve_exact(len).map_err(|_| {
        Error::Invalid(format!(
            "not enough memory for {what} ({:.1} GB): use smaller images or fewer components",
            (len as f64 * std::mem::size_of::<T>() as f64) / 1e9
        ))
    })?;
    v.resize(len, T::default());
    Ok(v)
}

/// Global PCA components that make a pixel's clustering features.
pub const CLUSTER_FEATURES: usize = 16;

/// Pixels whose maps give a clustered model's global components, from
/// which the clustering's features are made (a part of the statistics
/// sample). 2¹⁵ saved 1–2 s at 1024×1024 but moved the 2000×1500 dome's
/// clustering to a fit 0.3 dB lower (mean of three relit lights); the
/// clustering is that sensitive to its features' basis.
pub const FEATURE_STATISTICS_PIXELS: usize = 1 << 17;

/// Pixels k-means sees at most (the rest are assigned to the nearest
/// centre): the whole statistics sample by default. Measured on a 2000×1500
/// × 49 JPEG dome read in bands, four statistics samples (2¹⁷ pixels and
/// three near sizes): mean 8-bit PSNR of three relit dataset lights 39.87,
/// 39.59, 38.66, 39.98 dB against 38.69, 37.61, 38.64, 38.62 with 65,536
/// (k-means 1.9–2.6 → 4.7–5.6 s).
pub const CLUSTER_SAMPLE: usize = 1 << 17;

/// Pixels whose aligned maps are held at once for the per-cluster Gram sums.
const CLUSTER_SEGMENT: usize = 8192;

/// Whether every group's range of values ([`group_ranges`]) gives a finite
/// 8-bit scale.
///
/// [`group_ranges`]: crate::model::group_ranges
fn u8_range_fits(lo: &[f32], hi: &[f32]) -> bool {
    lo.iter()
        .zip(hi)
        .all(|(&l, &h)| ((h as f64 - l as f64) / 255.0) < f32::MAX as f64)
}

/// The note of coefficients whose range is too wide for 8-bit codes.
const TOO_WIDE_FOR_U8: &str =
    "the coefficients' range is too wide for 8-bit codes with an f32 scale: stored as f32";

/// The error of a coefficient (index `at`, P innermost) that is not finite.
fn not_finite(at: usize) -> Error {
    Error::Invalid(format!(
        "coefficient {at} is not finite: the input values are too large for f32 sums; \
         scale the input images down"
    ))
}

/// Compresses a dataset into a model.
pub fn compress(ds: &Dataset, opts: &CompressOptions, progress: &dyn Progress) -> Result<Model> {
    compress_sharing(ds, opts, progress, None)
}

/// Reconstructs pixel `px`'s three reflection maps (3 × N) from a model:
/// Rot_θ(μ + Σ κ_k φ_k) per colour plane, with the mean and components of
/// the pixel's cluster. `coefficients` is the model's dequantised
/// coefficients ([`Model::coefficients_f32`]).
pub fn reconstruct_maps(
    model: &Model,
    coefficients: &[f32],
    rotations: &RotationTable,
    px: usize,
    out: &mut [f32],
) {
    let n = model.covered.len();
    let p = model.info.components;
    let joint = model.info.color == ColorBasis::Joint;
    let d = model.component_len();
    let bin = model.angle_bins.get(px).map_or(0, |&b| b as usize);
    let cluster = model.cluster.get(px).map_or(0, |&c| c as usize);
    let basis = &model.basis[cluster * p * d..(cluster + 1) * p * d];
    let mean = model
        .mean
        .as_ref()
        .map(|m| &m[cluster * d..(cluster + 1) * d]);
    let mut plain = vec![0.0f32; n];
    for c in 0..3 {
        // Plane c's coefficients and the offset of its cells in a component.
        let (k0, off) = if joint {
            (px * p, c * n)
        } else {
            ((px * 3 + c) * p, 0)
        };
        for (i, v) in plain.iter_mut().enumerate() {
            let mean = mean.map_or(0.0, |m| m[off + i]);
            *v = mean
                + (0..p)
                    .map(|k| coefficients[k0 + k] * basis[k * d + off + i])
                    .sum::<f32>();
        }
        let dst = &mut out[c * n..(c + 1) * n];
        if model.angle_bins.is_empty() {
            dst.copy_from_slice(&plain);
        } else {
            rotations.forward(bin).apply(&plain, dst);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_past_f16_include_the_ones_not_finite() {
        assert_eq!(past_f16(&[1.0, -65504.0, 0.0]), None);
        assert_eq!(past_f16(&[]), None);
        assert_eq!(past_f16(&[1.0, -7.0e4]), Some(7.0e4));
        // NaN first, after a value, or last: f32::max alone passes it over.
        for values in [[f32::NAN, 1.0], [1.0, f32::NAN], [f32::INFINITY, 2.0]] {
            assert_eq!(past_f16(&values), Some(f32::MAX), "{values:?}");
        }
    }

    #[test]
    fn a_pfm_sample_gathered_from_the_files_fits_the_model_of_the_bands() {
        use crate::image::RgbImage;
        use crate::input::dataset::splitmix64;
        use crate::input::dataset::staged_tests::write_patterned_set;
        use crate::input::imageio::{WriteOptions, write_rgb};
        use crate::progress::Silent;
        // Clusters without alignment in several bands: pass 1 gathers the
        // statistics sample, straight from PFM files, from bands for the
        // same images in memory. The same model, byte for byte.
        let dir = tempfile::tempdir().unwrap();
        let (n, w, h) = (12, 120, 100);
        let files = write_patterned_set(dir.path(), n, w, h, "pfm");
        // Pixels of their own (a hash): k-means then depends on the global
        // components, so a different Gram matrix shows in the model.
        for i in 0..n {
            let mut img = RgbImage::new(w, h);
            for (k, v) in img.pixels.iter_mut().enumerate() {
                let u = splitmix64((i * 7919 + k / 3) as u64) >> 40;
                *v = u as f32 / (1u64 << 24) as f32 * (1.0 + (k % 3) as f32) - 0.1;
            }
            let path = dir.path().join(format!("img{i}.pfm"));
            write_rgb(&path, &img, &WriteOptions::default()).unwrap();
        }
        let images: Vec<Vec<f32>> = (0..n)
            .map(|i| files.read_image(i).unwrap().pixels)
            .collect();
        let dirs: Vec<[f64; 3]> = (0..n)
            .map(|i| [(i as f64).cos() * 0.3, (i as f64).sin() * 0.3, 1.0])
            .collect();
        let memory = Dataset::from_memory(images.clone(), &dirs, w, h, None).unwrap();
        let opts = CompressOptions {
            settings: ModelSettings {
                components: 4,
                color: ColorBasis::Joint,
                alignment: Alignment::None,
                quantization: Quantization::U8,
                clusters: 3,
                ..ModelSettings::default()
            },
            statistics_pixels: 3000,
            memory_budget: 1400 << 10,
            ..CompressOptions::default()
        };
        assert!(
            files
                .bands(&files.band_plan(opts.memory_budget).unwrap())
                .len()
                > 1
        );
        let px: Vec<usize> = (0..w * h).step_by(7).collect();
        assert!(files.gather_pixels(&px, &Silent).unwrap().is_some());
        assert!(memory.gather_pixels(&px, &Silent).unwrap().is_none());
        // Every negative value is counted once (pass 2 counts them when
        // pass 1 read only the sample).
        #[derive(Default)]
        struct Notes(std::sync::Mutex<Vec<String>>);
        impl Progress for Notes {
            fn begin(&self, _: &str, _: u64) {}
            fn advance(&self, _: u64) {}
            fn end(&self) {}
            fn note(&self, text: &str) {
                self.0.lock().unwrap().push(text.to_owned());
            }
        }
        let negatives = images.iter().flatten().filter(|v| **v < 0.0).count();
        assert!(negatives > 0);
        let made = |ds: &Dataset| {
            let notes = Notes::default();
            let model = compress(ds, &opts, &notes).unwrap().to_bytes().unwrap();
            let notes = notes.0.into_inner().unwrap();
            let said = format!("{negatives} negative sample values");
            assert_eq!(
                notes.iter().filter(|n| n.starts_with(&said)).count(),
                1,
                "{notes:?}"
            );
            model
        };
        assert!(made(&files) == made(&memory), "the models differ");
    }

    #[test]
    fn chunk_vectors_are_the_transpose_of_the_cell_major_maps() {
        // 5 cells × 3·7 columns (21: two blocks of eight and a rest).
        let (n, m) = (5, 21);
        let mt: Vec<f32> = (0..n * m).map(|v| v as f32).collect();
        // Appended after what the buffer holds.
        let mut out = vec![9.0; 3];
        chunk_vectors(&mt, m, &mut out);
        assert_eq!(out.len(), 3 + n * m);
        assert_eq!(out[..3], [9.0; 3]);
        for r in 0..m {
            for i in 0..n {
                assert_eq!(out[3 + r * n + i], mt[i * m + r], "vector {r}, cell {i}");
            }
        }
    }

    #[test]
    fn the_normal_equations_give_the_pseudo_inverse_or_leave_it_to_the_svd() {
        // A nearly orthonormal 6×3 basis: the same as the SVD's pseudo-inverse.
        let b = DMatrix::<f64>::from_fn(6, 3, |i, k| {
            let e = if i == 2 * k { 1.0 } else { 0.0 };
            e + 0.01 * ((i * 7 + k * 3) % 5) as f64
        });
        let fast = normal_pseudo_inverse(&b).expect("well conditioned");
        let svd = b.clone().svd(true, true).pseudo_inverse(1e-12).unwrap();
        assert!((&fast - &svd).abs().max() < 1e-12, "{fast} vs {svd}");
        // Rank-deficient (two equal columns): left to the SVD.
        let mut bad = b.clone();
        let c0 = bad.column(0).clone_owned();
        bad.set_column(1, &c0);
        assert!(normal_pseudo_inverse(&bad).is_none());
        // Badly conditioned (a column 10⁻⁵ of the others): also the SVD's.
        let mut weak = b;
        weak.column_mut(2).scale_mut(1e-5);
        assert!(normal_pseudo_inverse(&weak).is_none());
    }

    #[test]
    fn dense_interpolation_weights_give_the_maps_of_the_definition() {
        let grid = HemisphereGrid::new(9, Projection::Equidistant).unwrap();
        // 30 lights in three uneven rings up to 55°: the RBF spreads each
        // over many cells and extrapolates far to the top ones (weights of
        // 9, too large for fixed point); a dome's even rings and zenith keep
        // it tame, and the encoded samples take fixed point.
        let ring = |i: usize| {
            let (el, az) = ((15.0 + 20.0 * (i / 10) as f64).to_radians(), i as f64 * 0.9);
            [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()]
        };
        let low: Vec<[f64; 3]> = (0..30).map(ring).collect();
        // Evenly spaced rings at 10°–70° and the zenith, as a dome's.
        let mut full: Vec<[f64; 3]> = [(10.0f64, 12), (30.0, 10), (50.0, 8), (70.0, 6)]
            .iter()
            .flat_map(|&(el, k)| {
                (0..k).map(move |a| {
                    let (el, az) = (
                        el.to_radians(),
                        (a as f64 + 0.5) * std::f64::consts::TAU / k as f64,
                    );
                    [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()]
                })
            })
            .collect();
        full.push([0.0, 0.0, 1.0]);
        for (lights, fixed) in [(low, false), (full, true)] {
            let (w, rows) = (7, 3);
            let band = Band {
                y0: 0,
                rows,
                width: w,
                images: (0..lights.len())
                    .map(|l| {
                        (0..w * rows * 3)
                            .map(|k| ((l * 31 + k * 7) % 97) as f32 / 97.0)
                            .collect()
                    })
                    .collect(),
                negative_clamped: 0,
            };
            for space in [InterpolationSpace::Linear, InterpolationSpace::Encoded] {
                let sampling = CellSampling::new(&grid, &lights, Interpolation::Rbf)
                    .unwrap()
                    .in_space(space);
                let weights: usize = sampling.rows.iter().map(Vec::len).sum();
                assert!(weights > 4 * sampling.cells(), "the dense path runs");
                let (p0, cnt) = (2, 15);
                let mut mt = Vec::new();
                chunk_maps(&sampling, &band, p0, cnt, &mut mt);
                // Straight into pixel-major vectors: the same values.
                let mut vectors = Vec::new();
                chunk_vectors(&mt, 3 * cnt, &mut vectors);
                let dense = DenseWeights::of(&sampling, &band).expect("dense weights");
                let mut x = vec![7.0; 4];
                append_dense_vectors(&sampling, &band, &dense, p0, cnt, &mut x);
                assert_eq!(&x[..4], &[7.0; 4], "appended after what x held");
                // Fixed point for encoded samples under tame weights only.
                assert_eq!(
                    dense.fixed.is_some(),
                    fixed && space == InterpolationSpace::Encoded
                );
                if dense.fixed.is_none() {
                    assert_eq!(&x[4..], &vectors[..]);
                } else {
                    // Encoded samples in [0, 1] take 16-bit fixed point
                    // (`fixed_cells`): here within 3·10⁻⁴ of the f32 cells
                    // (6·10⁻⁵ RMS), in linear values.
                    let (mut worst, mut sq) = (0.0f64, 0.0f64);
                    for (&a, &b) in x[4..].iter().zip(&vectors) {
                        let d = (a as f64 - b as f64).abs();
                        worst = worst.max(d);
                        sq += d * d;
                    }
                    let rms = (sq / vectors.len() as f64).sqrt();
                    assert!(worst <= 1e-3 && rms <= 2e-4, "worst {worst:e}, rms {rms:e}");
                    assert!(x[4..] != vectors[..], "the fixed-point path ran");
                }
                for j in 0..cnt {
                    for c in 0..3 {
                        for (i, row) in sampling.rows.iter().enumerate() {
                            let v: f32 = row
                                .iter()
                                .map(|&(l, wt)| wt * band.images[l as usize][(p0 + j) * 3 + c])
                                .sum();
                            let want = sampling.decode(v);
                            let got = mt[i * 3 * cnt + 3 * j + c];
                            assert!(
                                (got - want).abs() <= 1e-5 * want.abs().max(1.0),
                                "{got} vs {want}"
                            );
                        }
                    }
                }
            }
        }
    }
}
