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

use crate::input::dataset::{Band, Dataset};
use crate::precompute::align::{self, AngleBins, RotationTable};
use crate::precompute::basis::{self, ColumnBatch, GramAccumulator, Pca};
use crate::precompute::fold::{self as folding, Folded};
use crate::precompute::grid::{HemisphereGrid, Projection};
use crate::precompute::interpolate::{CellSampling, Interpolation, InterpolationSpace};
use crate::precompute::model::{
    Alignment, Coefficients, ColorBasis, Model, ModelInfo, Quantization,
};
use crate::precompute::nonnegative::{self, Reconstruction};
use crate::precompute::project_rows::{PackedComponents, project_rows};
use crate::progress::Progress;
use crate::{Error, Result};
use nalgebra::DMatrix;
use rayon::prelude::*;
use std::sync::Mutex;

mod bands;
mod clusters;
mod fold_job;
mod projection;
mod shared_bases;
mod spill;

pub use bands::pixel_maps;
use bands::*;
use clusters::*;
use fold_job::*;
pub use fold_job::{FOLD_SHARE, FOLD_TOLERANCE};
use projection::*;
pub use projection::{Projector, projector};
pub use shared_bases::SharedBases;
use spill::*;

/// Settings of `compress`.
#[derive(Debug, Clone, PartialEq)]
pub struct CompressOptions {
    /// Grid size Q.
    pub q: usize,
    /// Grid projection.
    pub projection: Projection,
    /// Number of eigencomponents P.
    pub components: usize,
    /// Grey components shared by the colour planes, or coloured ones.
    pub color: ColorBasis,
    /// Alignment.
    pub alignment: Alignment,
    /// Alignment threshold, a fraction of each map's maximum of R+G+B.
    pub threshold: f32,
    /// Angle bins over the full circle for aligned models.
    pub angle_bins: usize,
    /// Subtract the mean map before PCA.
    pub centred: bool,
    /// Coefficient storage.
    pub quantization: Quantization,
    /// How light samples become cells.
    pub interpolation: Interpolation,
    /// What is interpolated between lights: linear or encoded values.
    pub interpolation_space: InterpolationSpace,
    /// Bytes of decoded samples held at once (sets the band height).
    pub memory_budget: usize,
    /// Clusters K of clustered PCA (1: one basis for all pixels).
    pub clusters: usize,
    /// Fit coefficients whose reflection maps hold no negative light
    /// ([`crate::precompute::nonnegative`]) instead of the plain least-squares ones.
    pub nonnegative: bool,
    /// Pixels the PCA statistics (the Gram matrices, global and per
    /// cluster) are gathered from at most: larger images contribute a
    /// deterministic random sample of about this many ([`StatisticsSample`]);
    /// every pixel is still projected. 0: every pixel.
    pub statistics_pixels: usize,
    /// WebP quality (0–100) of a coded model's planes
    /// ([`Quantization::Webp`]).
    pub plane_quality: u8,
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
            components: 25,
            color: ColorBasis::PerChannel,
            alignment: Alignment::Auto,
            threshold: align::DEFAULT_THRESHOLD,
            angle_bins: align::DEFAULT_BINS,
            centred: true,
            quantization: Quantization::F16,
            interpolation: Interpolation::Auto,
            interpolation_space: InterpolationSpace::Linear,
            memory_budget: 1 << 30,
            clusters: 1,
            nonnegative: false,
            statistics_pixels: STATISTICS_PIXELS,
            plane_quality: DEFAULT_PLANE_QUALITY,
            code_planes: true,
            fold: true,
            expected_mse: None,
        }
    }
}

/// Default of [`CompressOptions::plane_quality`] (the rate–distortion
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
        .clusters
        .saturating_mul(opts.components.saturating_add(1));
    let needed = maps.div_ceil(opts.color.sets());
    if sample != 0 && sample < pixels && sample < needed {
        return Err(Error::parameter(
            "statistics_pixels",
            sample,
            format!(
                "{} cluster(s) of {} components ({} colour) need at least {needed} sampled \
                 pixels; give at least {needed}, or 0 for every pixel",
                opts.clusters,
                opts.components,
                opts.color.name()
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
/// [`group_ranges`]: crate::precompute::model::group_ranges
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

/// [`compress`], taking the basis from `shared` when a fit like this one
/// made it (and leaving its own there).
pub fn compress_sharing(
    ds: &Dataset,
    opts: &CompressOptions,
    progress: &dyn Progress,
    shared: Option<&SharedBases>,
) -> Result<Model> {
    let grid = HemisphereGrid::new(opts.q, opts.projection)?;
    let n = grid.len();
    let p = opts.components;
    let color = opts.color;
    let joint = color == ColorBasis::Joint;
    // Values of one vector of the PCA, and vectors (coefficient sets) a pixel.
    let dim = color.planes() * n;
    let sets = color.sets();
    if p == 0 || p > dim {
        return Err(Error::parameter(
            "components",
            p,
            format!(
                "the Q = {} grid has {n} cells, use 1 to {dim} with {} colour",
                opts.q,
                color.name()
            ),
        ));
    }
    if opts.clusters == 0 || opts.clusters > u16::MAX as usize {
        return Err(Error::parameter(
            "clusters",
            opts.clusters,
            format!("use 1 to {}", u16::MAX),
        ));
    }
    if opts.clusters > ds.width * ds.height {
        return Err(Error::parameter(
            "clusters",
            opts.clusters,
            format!("the images have only {} pixels", ds.width * ds.height),
        ));
    }
    if !(0.0..1.0).contains(&opts.threshold) {
        return Err(Error::parameter(
            "threshold",
            opts.threshold,
            "use a fraction in [0, 1)",
        ));
    }
    align::check_bins(opts.angle_bins)?;
    check_statistics_sample(opts, ds.width * ds.height)?;
    let sampling = CellSampling::new(&grid, &ds.directions(), opts.interpolation)?
        .in_space(opts.interpolation_space);
    let alignment = match opts.alignment {
        // Measured (docs/results.md): alignment wins on grid-lit data at
        // every P, and on interpolated data up to P = 10 (and on held-out
        // lights); above that plain PCA relights interpolated data better.
        Alignment::Auto if sampling.method == Interpolation::Direct || p <= 10 => {
            Alignment::MajorAxis
        }
        Alignment::Auto => Alignment::None,
        a => a,
    };
    let aligned = alignment == Alignment::MajorAxis;
    let bins = AngleBins(if aligned { opts.angle_bins } else { 1 });
    let rotations = RotationTable::new(&grid, bins);
    let (w, h) = (ds.width, ds.height);
    let stats = StatisticsSample::new(w * h, opts.statistics_pixels);
    let mut plan = ds.band_plan(opts.memory_budget)?;
    // Clustering without alignment, in several bands: pass 1 gathers the
    // statistics sample's light samples (within the memory budget: the
    // bands get what the sample leaves), the clustering is fitted on them,
    // and pass 2 assigns every pixel its cluster as it projects it. Else
    // the clustering reads the bands twice more (features, cluster sums).
    let sample_bytes = (w * h).min(opts.statistics_pixels) * ds.len() * 3 * 4 / 64 * 65;
    let mut gather = opts.clusters > 1
        && !aligned
        && !stats.is_all()
        && ds.bands(&plan).len() > 1
        && sample_bytes <= opts.memory_budget / 4 * 3;
    if gather {
        match ds.band_plan(opts.memory_budget - sample_bytes) {
            Ok(p) => plan = p,
            Err(_) => gather = false,
        }
    }
    let bands = ds.bands(&plan);
    let single = bands.len() == 1;
    let passes = if opts.clusters > 1 && !gather { 4 } else { 2 };
    let reads = if single { 1 } else { passes * bands.len() };
    // Everything the model holds is allocated up front, with a clear error
    // instead of an abort when it does not fit.
    let len = w
        .checked_mul(h)
        .and_then(|px| px.checked_mul(sets * p))
        .ok_or_else(|| Error::Invalid(format!("{w}×{h} pixels × {p} components overflow")))?;
    let mut pixel_bins: Vec<u16> = zeroed(w * h, "the per-pixel angles")?;
    let mut coefficients_f32: Vec<f32> = Vec::new();
    let mut coefficients_f16: Vec<half::f16> = Vec::new();
    // 8-bit codes need every value's range first: read in bands, pass 2's
    // f32 values wait in a temporary file (4 bytes × P a pixel, 8 GB at
    // 80 Mpx) and are encoded band by band when the ranges are known.
    let mut spill = if opts.quantization.is_8bit() && !single {
        Some(CoefficientSpill::new(sets * p, p)?)
    } else {
        None
    };
    match opts.quantization {
        Quantization::F16 => coefficients_f16 = zeroed(len, "the coefficients")?,
        _ if spill.is_some() => {}
        _ => coefficients_f32 = zeroed(len, "the coefficients")?,
    }
    // A basis another fit made, when the fit shares one (no clusters).
    let shared = shared.filter(|_| opts.clusters == 1);
    let known_basis = shared.and_then(|s| s.get(opts, alignment, p));
    progress.begin("reading images", (reads * ds.len()) as u64);
    let mut kept: Option<Band> = None;
    let mut acc = GramAccumulator::new(dim);
    let mut negative_clamped = 0usize;
    let mut sample = gather.then(|| Band::gathering(ds.len()));
    // The pixels of pass 1's Gram matrix: the statistics sample, or with
    // clusters a part of it (the global components are then the clustering's
    // features only; each cluster's own come from the whole sample).
    let gram_stats = if opts.clusters > 1 {
        StatisticsSample::new(w * h, opts.statistics_pixels.min(FEATURE_STATISTICS_PIXELS))
    } else {
        stats
    };

    // A gathered sample of PFM or staged images is read straight from the
    // files (a few rows at a time: no band of the images in memory, 4.4 GB
    // of band copies fewer at 1024×1024 × 349), and pass 1's Gram matrix is made
    // from it band by band over the pixels and parts the bands would give:
    // the same sums. Negative values are then counted in pass 2, which reads
    // every value.
    let gathered = match &sample {
        Some(_) => {
            let pixels = stats.offsets_in(0, w * h);
            ds.gather_pixels(&pixels, progress)?.map(|g| (g, pixels))
        }
        None => None,
    };
    let negatives_in_pass_2 = gathered.is_some();
    let pass_1_bands: &[(usize, usize)] = if gathered.is_some() { &[] } else { &bands };
    if let Some((mut got, pixels)) = gathered {
        progress.advance(((bands.len() - 1) * ds.len()) as u64);
        encode_for(&sampling, &mut got);
        for &(y0, rows) in &bands {
            let lo = pixels.partition_point(|&q| q < y0 * w);
            let hi = pixels.partition_point(|&q| q < (y0 + rows) * w);
            let sel: Vec<usize> = (lo..hi)
                .filter(|&i| gram_stats.contains(pixels[i]))
                .collect();
            unaligned_gram(&sampling, &got, Some(&sel), color, &mut acc);
        }
        sample = Some(got);
    }

    // Pass 1: alignment angles and the Gram matrix.
    for &(y0, rows) in pass_1_bands {
        let band = read_band_for(ds, &sampling, (y0, rows), plan.decoders, progress)?;
        negative_clamped += band.negative_clamped;
        let npx = band.pixels();
        if let Some(sample) = &mut sample {
            sample.append_pixels(&band, &stats.offsets_in(y0 * w, npx));
        }
        if !aligned && known_basis.is_none() {
            let sel = (!gram_stats.is_all()).then(|| gram_stats.offsets_in(y0 * w, npx));
            unaligned_gram(&sampling, &band, sel.as_deref(), color, &mut acc);
        }
        if aligned {
            let bins_out = &mut pixel_bins[y0 * w..y0 * w + npx];
            // Partial Gram sums over fixed runs of pixels, merged in order: the
            // same sums whatever the thread count (deterministic model bytes).
            // Partials are made a group at a time (a few per thread) so that
            // memory stays at a few N×N matrices; the merge order is the same.
            let per = GRAM_PART;
            let group = 2 * rayon::current_num_threads().max(1);
            for (g, group_bins) in bins_out.chunks_mut(per * group).enumerate() {
                let partial: Vec<GramAccumulator> = group_bins
                    .par_chunks_mut(per)
                    .enumerate()
                    .map(|(t, out_bins)| {
                        let t = g * group + t;
                        let mut local = GramAccumulator::new(dim);
                        // The maps of a chunk of pixels, built cell by cell from
                        // contiguous runs of the band (cell-major), rotated into the
                        // aligned frame when aligning, are the columns of one Gram
                        // update.
                        let mut mt = Vec::new();
                        let mut cols = Vec::new();
                        let mut batch = ColumnBatch::new(dim, GRAM_BATCH);
                        let mut maps = vec![0.0f32; 3 * n];
                        let mut scratch = vec![0.0f32; n];
                        let mut rot = vec![0.0f32; n];
                        let (start, end) = (t * per, t * per + out_bins.len());
                        let mut chunk_bins = Vec::new();
                        for p0 in (start..end).step_by(CHUNK) {
                            let cnt = CHUNK.min(end - p0);
                            // Every pixel's map gives its angle; only the
                            // statistics sample's pixels enter the Gram sums.
                            chunk_maps(&sampling, &band, p0, cnt, &mut mt);
                            chunk_bins.clear();
                            for j in 0..cnt {
                                pixel_of_chunk(&mt, 3 * cnt, j, &mut maps);
                                let b = pixel_bin(&grid, &maps, opts.threshold, bins, &mut scratch);
                                out_bins[p0 - start + j] = b as u16;
                                chunk_bins.push(b);
                            }
                            let cnt = if gram_stats.is_all() {
                                cnt
                            } else {
                                let sel = gram_stats.offsets_in(y0 * w + p0, cnt);
                                if sel.len() < cnt {
                                    compact_chunk(&mut mt, cnt, &sel);
                                    chunk_bins = sel.iter().map(|&j| chunk_bins[j]).collect();
                                }
                                sel.len()
                            };
                            if cnt == 0 {
                                continue;
                            }
                            let m = 3 * cnt;
                            // Vectors in this chunk: 3 a pixel, or 1 (joint).
                            let count = sets * cnt;
                            cols.clear();
                            cols.resize(n * m, 0.0f32);
                            for j in 0..cnt {
                                pixel_of_chunk(&mt, m, j, &mut maps);
                                let inv = rotations.inverse(chunk_bins[j]);
                                for c in 0..3 {
                                    inv.apply(&maps[c * n..(c + 1) * n], &mut rot);
                                    for (i, &v) in rot.iter().enumerate() {
                                        let at = if joint {
                                            (c * n + i) * cnt + j
                                        } else {
                                            i * m + j * 3 + c
                                        };
                                        cols[at] = v;
                                    }
                                }
                            }
                            batch.push(&cols, count, &mut local);
                        }
                        batch.flush(&mut local);
                        local
                    })
                    .collect();
                for part in &partial {
                    acc.merge(part);
                }
            }
        }
        if single {
            kept = Some(band);
        }
    }
    progress.end();
    let note_negatives = |n: usize| {
        if n > 0 {
            progress.note(&format!(
                "{n} negative sample values (float images) were clamped to 0"
            ));
        }
    };
    if !negatives_in_pass_2 {
        note_negatives(negative_clamped);
    }

    let clusters = opts.clusters;
    // Clustering wants at least the feature components from the global PCA.
    let global_p = if clusters > 1 {
        p.max(CLUSTER_FEATURES.min(dim))
    } else {
        p
    };
    progress.begin("eigen-decomposition", 1);
    let pca = match known_basis {
        Some(pca) => pca,
        None => {
            let pca = basis::pca(&acc, global_p, opts.centred)?;
            if let Some(s) = shared {
                s.put(opts, alignment, &pca);
            }
            pca
        }
    };
    progress.advance(1);
    progress.end();
    drop(acc);

    // Clustered PCA: each pixel's cluster and every cluster's basis.
    let (mut pixel_cluster, pcas, assignment, sample_cluster) = if clusters > 1 {
        cluster_bases(
            ds,
            &sampling,
            opts,
            &pca,
            &pixel_bins,
            aligned.then_some(&rotations),
            &bands,
            plan.decoders,
            kept.as_ref(),
            sample.as_ref(),
            progress,
        )?
    } else {
        (Vec::new(), vec![pca], None, Vec::new())
    };

    // Projectors for the (cluster, bin) pairs in use, in the order of the
    // pairs; `slot_of` gives a pixel's. Clusters assigned in pass 2: every
    // cluster (their slots are then the cluster numbers).
    let pairs: Vec<(u16, u16)> = if assignment.is_some() {
        (0..pcas.len() as u16).map(|c| (c, 0)).collect()
    } else {
        let mut pairs: Vec<(u16, u16)> = pixel_bins
            .iter()
            .enumerate()
            .map(|(i, &b)| (pixel_cluster.get(i).copied().unwrap_or(0), b))
            .collect();
        pairs.sort_unstable();
        pairs.dedup();
        pairs
    };
    progress.begin("rotating eigencomponents", pairs.len() as u64);
    let projectors: Vec<Projector> = pairs
        .par_iter()
        .map(|&(c, b)| {
            let rot = aligned.then(|| rotations.forward(b as usize));
            let pr = projector(&pcas[c as usize], rot, color.planes());
            progress.advance(1);
            pr
        })
        .collect();
    progress.end();
    let slot_of = |px: usize| -> usize {
        let key = (pixel_cluster.get(px).copied().unwrap_or(0), pixel_bins[px]);
        pairs
            .binary_search(&key)
            .expect("every pair has a projector")
    };
    let pixel_slot: Vec<u32> = if pairs.len() > 1 && assignment.is_none() {
        (0..w * h)
            .into_par_iter()
            .map(|px| slot_of(px) as u32)
            .collect()
    } else {
        Vec::new()
    };

    // Folded projections (unaligned models): exact where the cells are
    // linear in the samples; for encoded values fitted on sample pixels at
    // hand (the gathered sample, or the one band kept) and kept only where
    // they check out on others.
    let fold_job: Option<FoldedJob> = if opts.fold && !aligned {
        let source = match (&sample, &kept) {
            (Some(band), _) => Some(FoldSource {
                band,
                global: stats.offsets_in(0, w * h),
                slots: sample_cluster.iter().map(|&c| c as u32).collect(),
            }),
            (None, Some(band)) => Some(FoldSource {
                band,
                global: (0..w * h).collect(),
                slots: if pixel_slot.is_empty() {
                    vec![0; w * h]
                } else {
                    pixel_slot.clone()
                },
            }),
            _ => None,
        };
        progress.begin("folding the projection", 1);
        let units = match (ds.integer_images(), ds.integer_encoding) {
            (false, _) => Units::Linear,
            (true, crate::input::imageio::Encoding::Srgb) => Units::Srgb8,
            (true, _) => Units::Linear8,
        };
        let job = make_fold(
            &sampling,
            &ds.directions(),
            opts.expected_mse.map(|mse| (mse, units)),
            color,
            p,
            &projectors,
            assignment.as_ref(),
            source,
        );
        progress.advance(1);
        progress.end();
        job
    } else {
        None
    };
    drop(sample);
    // Pass 2's bands hold encoded values when interpolating in them (the
    // folded pixels' samples are decoded, the others' maps made as ever).
    let band_encoded = sampling.space == InterpolationSpace::Encoded;

    // Each pixel's slot as pass 2 chooses it among its neighbours' angles,
    // or its cluster as pass 2 assigns it.
    let mut chosen_slot: Vec<u32> = if aligned || assignment.is_some() {
        zeroed(w * h, "the chosen angles")?
    } else {
        vec![0; w * h]
    };
    // Pass 2: coefficients, stored as they are made when the storage is
    // f32 or f16 (8-bit codes need every value's range first). Values past
    // the f16 range (very bright HDR data) are found as they are made; the
    // pass is then repeated into f32, so no stored value is infinite.
    let kernel = crate::synthesis::kernel::Kernel::Auto.resolve();
    let mut quantization = opts.quantization;
    let overflow = std::sync::atomic::AtomicBool::new(false);
    let largest = std::sync::atomic::AtomicU32::new(0);
    let mut band_values: Vec<f32> = Vec::new();
    for attempt in 0..2 {
        if attempt == 1 {
            if !overflow.load(std::sync::atomic::Ordering::Relaxed) {
                break;
            }
            coefficients_f16 = Vec::new();
            coefficients_f32 = zeroed(len, "the coefficients")?;
        }
        progress.begin("projecting", (w * h) as u64);
        with_bands(
            ds,
            &sampling,
            &bands,
            plan.decoders,
            kept.as_ref(),
            progress,
            |y0, band| {
                if attempt == 0 && negatives_in_pass_2 {
                    negative_clamped += band.negative_clamped;
                }
                let npx = band.pixels();
                let range = y0 * w * sets * p..(y0 * w + npx) * sets * p;
                // Pixels a work item projects: clusters assigned here take
                // larger items, so that each cluster's matrix product has
                // enough pixels to pay for packing its projector.
                let item = if assignment.is_some() {
                    ASSIGNED_CHUNK
                } else {
                    CHUNK
                };
                // One projector for all (unaligned, unclustered), else each
                // pixel's own.
                let uniform = (!aligned && clusters == 1).then(|| &projectors[0]);
                let pick = candidates(|px, list| {
                    if pixel_slot.is_empty() {
                        list.push((0, &projectors[0]));
                        return;
                    }
                    let g = y0 * w + px;
                    let own = pixel_slot[g];
                    list.push((own, &projectors[own as usize]));
                    if aligned {
                        // The angles of the 8 neighbours are candidates too: a
                        // near-isotropic map's major axis is unstable, and an
                        // angle that fits it worse than its neighbours' shows
                        // as an isolated outlier pixel (speckle).
                        let cluster = pairs[own as usize].0;
                        let (x, y) = (g % w, g / w);
                        for yy in y.saturating_sub(1)..(y + 2).min(h) {
                            for xx in x.saturating_sub(1)..(x + 2).min(w) {
                                let key = (cluster, pixel_bins[yy * w + xx]);
                                if let Ok(slot) = pairs.binary_search(&key) {
                                    let slot = slot as u32;
                                    if list.iter().all(|&(s, _)| s != slot) {
                                        list.push((slot, &projectors[slot as usize]));
                                    }
                                }
                            }
                        }
                    }
                });
                // project_assigned makes the vectors from dense weights.
                let dense = assignment
                    .is_some()
                    .then(|| DenseWeights::of(&sampling, band))
                    .flatten();
                let job = ProjectionJob {
                    sampling: &sampling,
                    band,
                    color,
                    p,
                    uniform,
                    pick: &pick,
                    kernel,
                    dense: dense.as_ref(),
                    folded: fold_job.as_ref(),
                    encoded: band_encoded,
                };
                let project = |ci: usize,
                               out: &mut [f32],
                               chosen: &mut [u32],
                               mt: &mut Vec<f32>,
                               maps: &mut Vec<f32>,
                               nn: &mut nonnegative::Scratch| {
                    if let Some(a) = &assignment {
                        project_assigned(
                            &job,
                            a,
                            &projectors,
                            ci * item,
                            out,
                            chosen,
                            mt,
                            opts.nonnegative.then_some(nn),
                        );
                    } else {
                        project_pixels(
                            &job,
                            ci * item,
                            out,
                            mt,
                            maps,
                            opts.nonnegative.then_some(nn),
                            aligned.then_some(chosen),
                        );
                    }
                    progress.advance((out.len() / (sets * p)) as u64);
                };
                let chosen = &mut chosen_slot[y0 * w..y0 * w + npx];
                if attempt == 0 && quantization == Quantization::F16 {
                    coefficients_f16[range]
                        .par_chunks_mut(item * sets * p)
                        .zip(chosen.par_chunks_mut(item))
                        .enumerate()
                        .for_each_init(
                            || (Vec::new(), Vec::new(), Vec::new(), Default::default()),
                            |(mt, maps, tmp, nn), (ci, (chunk, chosen))| {
                                tmp.resize(chunk.len(), 0.0f32);
                                project(ci, tmp, chosen, mt, maps, nn);
                                let big = tmp.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                                if big.is_nan() || big > F16_LARGEST {
                                    overflow.store(true, std::sync::atomic::Ordering::Relaxed);
                                    largest.fetch_max(
                                        if big.is_finite() { big } else { f32::MAX }.to_bits(),
                                        std::sync::atomic::Ordering::Relaxed,
                                    );
                                }
                                use half::slice::HalfFloatSliceExt;
                                chunk.convert_from_f32_slice(tmp);
                            },
                        );
                } else {
                    // 8-bit codes of an image read in bands: the band's values
                    // go to the spill file; else straight into the image's.
                    let out: &mut [f32] = if spill.is_some() {
                        band_values.clear();
                        band_values.resize(npx * sets * p, 0.0);
                        &mut band_values
                    } else {
                        &mut coefficients_f32[range]
                    };
                    out.par_chunks_mut(item * sets * p)
                        .zip(chosen.par_chunks_mut(item))
                        .enumerate()
                        .for_each_init(
                            || (Vec::new(), Vec::new(), Default::default()),
                            |(mt, maps, nn), (ci, (chunk, chosen))| {
                                project(ci, chunk, chosen, mt, maps, nn)
                            },
                        );
                    if let Some(spill) = spill.as_mut() {
                        // Each pixel's cluster: pass 2's own when it assigns them.
                        let band_clusters: Vec<u16> = if assignment.is_some() {
                            chosen.iter().map(|&c| c as u16).collect()
                        } else if pixel_cluster.is_empty() {
                            Vec::new()
                        } else {
                            pixel_cluster[y0 * w..y0 * w + npx].to_vec()
                        };
                        spill.put(y0 * w, &band_values, &band_clusters)?;
                    }
                }
                Ok(())
            },
        )?;
        progress.end();
        if attempt == 0 && negatives_in_pass_2 {
            note_negatives(negative_clamped);
        }
        if attempt == 0 && overflow.load(std::sync::atomic::Ordering::Relaxed) {
            progress.note(&format!(
                "coefficients reach {:.4e}, past the f16 range (±65504): stored as f32 instead \
                 (or scale the input images down)",
                f32::from_bits(largest.load(std::sync::atomic::Ordering::Relaxed))
            ));
            quantization = Quantization::F32;
        }
    }
    drop(kept);
    drop(band_values);
    if assignment.is_some() {
        pixel_cluster = chosen_slot.iter().map(|&c| c as u16).collect();
    }
    let k_clusters = pcas.len();
    let fineness = crate::precompute::model::coded_step_fineness(ds.integer_images());
    let coefficients = if let Some(spill) = spill {
        if let Some(bad) = spill.not_finite {
            return Err(not_finite(bad));
        }
        let (lo, hi) = spill.ranges(k_clusters);
        if u8_range_fits(&lo, &hi) {
            spill.encode(
                len,
                &pixel_cluster,
                &lo,
                &hi,
                (opts.quantization == Quantization::Webp).then_some(fineness),
            )?
        } else {
            progress.note(TOO_WIDE_FOR_U8);
            Coefficients::F32(spill.into_f32(len)?)
        }
    } else {
        if let Some(bad) = coefficients_f32.iter().position(|v| !v.is_finite()) {
            return Err(not_finite(bad));
        }
        if quantization.is_8bit() {
            let (lo, hi) = crate::precompute::model::group_ranges(
                &coefficients_f32,
                p,
                sets,
                &pixel_cluster,
                k_clusters,
            );
            if !u8_range_fits(&lo, &hi) {
                progress.note(TOO_WIDE_FOR_U8);
                quantization = Quantization::F32;
            }
        }
        match quantization {
            Quantization::F16 => Coefficients::F16(coefficients_f16),
            q => Coefficients::quantize_coded(
                coefficients_f32,
                (p, sets),
                &pixel_cluster,
                k_clusters,
                q,
                fineness,
            ),
        }
    };
    // The share of variance each component captures: for clusters, of the
    // variance within the clusters, weighted by their sizes.
    let energy = if k_clusters == 1 {
        pcas[0].energy()
    } else {
        let mut sizes = vec![0.0f64; k_clusters];
        for &c in &pixel_cluster {
            sizes[c as usize] += 1.0;
        }
        let total: f64 = pcas.iter().zip(&sizes).map(|(q, s)| q.total * s).sum();
        (0..p)
            .map(|kk| {
                let part: f64 = pcas
                    .iter()
                    .zip(&sizes)
                    .map(|(q, s)| q.eigenvalues.get(kk).map_or(0.0, |v| v.max(0.0)) * s)
                    .sum();
                if total > 0.0 { part / total } else { 0.0 }
            })
            .collect()
    };

    let angle_bins = if aligned {
        chosen_slot.iter().map(|&s| pairs[s as usize].1).collect()
    } else {
        Vec::new()
    };
    let mut model = Model {
        info: ModelInfo {
            width: w,
            height: h,
            q: opts.q,
            projection: opts.projection,
            components: p,
            color,
            alignment,
            angle_bins: bins.0,
            threshold: opts.threshold,
            centred: opts.centred,
            interpolation: sampling.method,
            interpolation_space: sampling.space,
            input_encoding: ds.integer_encoding,
            lights: ds.len(),
            energy,
            basis_kind: crate::precompute::model::BasisKind::Pca,
            selection: None,
            clusters: k_clusters,
        },
        basis: pcas
            .iter()
            .flat_map(|q| q.components.iter().flatten())
            .map(|&v| v as f32)
            .collect(),
        mean: opts.centred.then(|| {
            pcas.iter()
                .flat_map(|q| q.mean.iter().flatten())
                .map(|&v| v as f32)
                .collect()
        }),
        coefficients,
        angle_bins,
        cluster: pixel_cluster,
        covered: sampling.covered.clone(),
        coded: None,
    };
    // A coded model's planes (not when the range fell back to f32).
    if opts.quantization == Quantization::Webp
        && opts.code_planes
        && matches!(model.coefficients, Coefficients::U8 { .. })
    {
        model.code_planes(opts.plane_quality)?;
    }
    Ok(model)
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
