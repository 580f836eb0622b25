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
use std::sync::Mutex;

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
            angle_bins: rotation::DEFAULT_BINS,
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

/// Pass 2's f32 coefficients of an 8-bit model read in bands: held in a
/// temporary file (in `TMPDIR`, removed when dropped) with the range of
/// every cluster's components, until the whole image's ranges give the
/// codes' scales. Memory: one band's values, then the codes.
struct CoefficientSpill {
    file: std::fs::File,
    /// Values a pixel (sets × P).
    per_pixel: usize,
    p: usize,
    /// Per cluster and component, the least and greatest value so far.
    lo: Vec<f32>,
    hi: Vec<f32>,
    /// The first value that was not finite.
    not_finite: Option<usize>,
}

/// Bytes of f32 values read back at a time when encoding.
const SPILL_READ_BYTES: usize = 32 << 20;

impl CoefficientSpill {
    fn new(per_pixel: usize, p: usize) -> Result<Self> {
        let file = tempfile::tempfile().map_err(|e| {
            Error::Invalid(format!(
                "cannot make a temporary file for the coefficients in {} ({e}): \
                 set TMPDIR to a folder with room for 4 bytes × {per_pixel} a pixel",
                std::env::temp_dir().display()
            ))
        })?;
        Ok(CoefficientSpill {
            file,
            per_pixel,
            p,
            lo: Vec::new(),
            hi: Vec::new(),
            not_finite: None,
        })
    }

    fn io(e: std::io::Error) -> Error {
        Error::Invalid(format!(
            "the coefficients' temporary file in {}: {e} (set TMPDIR to a folder with room)",
            std::env::temp_dir().display()
        ))
    }

    /// Stores the values of the pixels from `first_pixel` on, whose
    /// clusters are `clusters` (empty: all 0).
    fn put(&mut self, first_pixel: usize, values: &[f32], clusters: &[u16]) -> Result<()> {
        use std::io::{Seek, SeekFrom, Write};
        if self.not_finite.is_none()
            && let Some(i) = values.iter().position(|v| !v.is_finite())
        {
            self.not_finite = Some(first_pixel * self.per_pixel + i);
        }
        let groups = clusters.iter().map(|&c| c as usize + 1).max().unwrap_or(1) * self.p;
        if self.lo.len() < groups {
            self.lo.resize(groups, f32::INFINITY);
            self.hi.resize(groups, f32::NEG_INFINITY);
        }
        let sets = self.per_pixel / self.p;
        crate::model::widen_ranges(values, self.p, sets, clusters, &mut self.lo, &mut self.hi);
        self.file
            .seek(SeekFrom::Start((first_pixel * self.per_pixel * 4) as u64))
            .map_err(Self::io)?;
        self.file
            .write_all(bytemuck::cast_slice(values))
            .map_err(Self::io)
    }

    /// The ranges of `k` clusters.
    fn ranges(&self, k: usize) -> (Vec<f32>, Vec<f32>) {
        let mut lo = self.lo.clone();
        let mut hi = self.hi.clone();
        lo.resize(k * self.p, f32::INFINITY);
        hi.resize(k * self.p, f32::NEG_INFINITY);
        (lo, hi)
    }

    /// Reads the `len` values back in pieces of whole pixels, handing each
    /// piece and its first pixel to `f`.
    fn read_back(&mut self, len: usize, mut f: impl FnMut(usize, &[f32])) -> Result<()> {
        use std::io::{Read, Seek, SeekFrom};
        self.file.seek(SeekFrom::Start(0)).map_err(Self::io)?;
        let step = (SPILL_READ_BYTES / 4 / self.per_pixel).max(1) * self.per_pixel;
        let mut piece = vec![0.0f32; step.min(len)];
        let mut done = 0;
        while done < len {
            let n = step.min(len - done);
            self.file
                .read_exact(bytemuck::cast_slice_mut(&mut piece[..n]))
                .map_err(Self::io)?;
            f(done / self.per_pixel, &piece[..n]);
            done += n;
        }
        Ok(())
    }

    /// The 8-bit codes of all `len` values, with the scales of `lo`..`hi`.
    fn encode(
        mut self,
        len: usize,
        clusters: &[u16],
        lo: &[f32],
        hi: &[f32],
        uniform: Option<f64>,
    ) -> Result<Coefficients> {
        let (scale, offset) = if let Some(fineness) = uniform {
            crate::model::uniform_parameters(
                lo,
                hi,
                crate::model::plane_coding::CODE_LEVELS,
                fineness,
            )
        } else {
            crate::model::u8_parameters(lo, hi)
        };
        let mut codes: Vec<u8> = zeroed(len, "the coefficients")?;
        let (p, per_pixel) = (self.p, self.per_pixel);
        self.read_back(len, |px, values| {
            let out = &mut codes[px * per_pixel..px * per_pixel + values.len()];
            out.par_chunks_mut(CHUNK * per_pixel)
                .zip(values.par_chunks(CHUNK * per_pixel))
                .enumerate()
                .for_each(|(ci, (out, values))| {
                    let first = px + ci * CHUNK;
                    let own = if clusters.is_empty() {
                        &[][..]
                    } else {
                        &clusters[first..first + values.len() / per_pixel]
                    };
                    crate::model::encode_u8(values, p, per_pixel / p, own, &scale, &offset, out);
                });
        })?;
        Ok(Coefficients::U8 {
            codes,
            scale,
            offset,
        })
    }

    /// All `len` values (for a range too wide for 8-bit codes).
    fn into_f32(mut self, len: usize) -> Result<Vec<f32>> {
        let mut all: Vec<f32> = zeroed(len, "the coefficients")?;
        let per_pixel = self.per_pixel;
        self.read_back(len, |px, values| {
            all[px * per_pixel..px * per_pixel + values.len()].copy_from_slice(values)
        })?;
        Ok(all)
    }
}

/// Builds the three colour planes' reflection maps of pixel `px` of `band`
/// into `out` (3 × N: R plane, G plane, B plane).
#[inline]
pub fn pixel_maps(sampling: &CellSampling, band: &Band, px: usize, out: &mut [f32]) {
    let n = sampling.cells();
    for c in 0..3 {
        sampling.apply(|l| band.images[l][px * 3 + c], &mut out[c * n..(c + 1) * n]);
    }
}

// `pixel_maps` takes a band of linear values (it encodes as it goes);
// compress's own passes encode each band once (`read_band_for`).

/// Reads a band for `sampling`: with encoded interpolation its values are
/// encoded once here, and [`chunk_maps`] decodes the cell values.
fn read_band_for(
    ds: &Dataset,
    sampling: &CellSampling,
    (y0, rows): (usize, usize),
    decoders: usize,
    progress: &dyn Progress,
) -> Result<Band> {
    ds.read_band_as(
        y0,
        rows,
        decoders,
        sampling.space == InterpolationSpace::Encoded,
        progress,
    )
}

/// A band's values encoded in place when `sampling` interpolates encoded
/// values ([`chunk_maps`] decodes the cells).
fn encode_for(sampling: &CellSampling, band: &mut Band) {
    if sampling.space == InterpolationSpace::Encoded {
        band.images
            .par_iter_mut()
            .for_each(|img| crate::color::encode_extended_in_place(img));
    }
}

/// The reflection maps of pixels `p0 .. p0 + cnt` of `band`, cell-major:
/// `mt[cell · 3cnt + 3j + c]` is cell `cell` of colour plane c of pixel
/// p0 + j. Each cell is a weighted sum of contiguous runs of the band's
/// images, so the reads stream.
fn chunk_maps(sampling: &CellSampling, band: &Band, p0: usize, cnt: usize, mt: &mut Vec<f32>) {
    let m = 3 * cnt;
    mt.resize(sampling.cells() * m, 0.0);
    let lights = sampling.lights;
    if let Some(w) = dense_weights(sampling, band) {
        // Dense weights (an RBF spreads every light over many cells): the
        // cells as one matrix product, W (cells × lights) times the samples
        // (lights × 3·cnt), instead of an axpy per weight.
        let n = sampling.cells();
        let b = light_samples(band, p0, cnt);
        // SAFETY: W is n × lights, B lights × m, C = mt n × m, all
        // row-major and within their slices; mt aliases neither.
        unsafe {
            matrixmultiply::sgemm(
                n,
                lights,
                m,
                1.0,
                w.as_ptr(),
                lights as isize,
                1,
                b.as_ptr(),
                m as isize,
                1,
                0.0,
                mt.as_mut_ptr(),
                m as isize,
                1,
            );
        }
        if sampling.space == InterpolationSpace::Encoded {
            crate::color::decode_extended_in_place(mt);
        }
        return;
    }
    for (dst, row) in mt.chunks_exact_mut(m).zip(&sampling.rows) {
        match row.as_slice() {
            [(l, wt)] if *wt == 1.0 => {
                dst.copy_from_slice(&band.images[*l as usize][p0 * 3..p0 * 3 + m])
            }
            _ => {
                dst.iter_mut().for_each(|v| *v = 0.0);
                for &(l, wt) in row {
                    let src = &band.images[l as usize][p0 * 3..p0 * 3 + m];
                    for (d, &s) in dst.iter_mut().zip(src) {
                        *d += wt * s;
                    }
                }
            }
        }
        // The band holds encoded values when interpolating in them.
        if sampling.space == InterpolationSpace::Encoded {
            crate::color::decode_extended_in_place(dst);
        }
    }
}

/// The interpolation matrix W (cells × lights, row-major) when the weights
/// are dense (an RBF spreads every light over many cells: more than four
/// weights a cell) and the band holds every light; else `None` (an axpy per
/// weight is then cheaper).
fn dense_weights(sampling: &CellSampling, band: &Band) -> Option<Vec<f32>> {
    let (n, lights) = (sampling.cells(), sampling.lights);
    let weights: usize = sampling.rows.iter().map(Vec::len).sum();
    if lights == 0 || weights <= 4 * n || band.images.len() != lights {
        return None;
    }
    let mut w = vec![0.0f32; n * lights];
    for (i, row) in sampling.rows.iter().enumerate() {
        for &(l, wt) in row {
            w[i * lights + l as usize] += wt;
        }
    }
    Some(w)
}

/// A band's dense interpolation weights ([`dense_weights`]) and, when the
/// samples are encoded values, their 16-bit fixed-point form (`None` where
/// that would be too coarse), made once a band instead of once a work item.
struct DenseWeights {
    w: Vec<f32>,
    fixed: Option<crate::precompute::fixed_cells::FixedWeights>,
}

impl DenseWeights {
    fn of(sampling: &CellSampling, band: &Band) -> Option<Self> {
        let w = dense_weights(sampling, band)?;
        let fixed = (sampling.space == InterpolationSpace::Encoded)
            .then(|| {
                crate::precompute::fixed_cells::FixedWeights::new(
                    &w,
                    sampling.cells(),
                    sampling.lights,
                )
            })
            .flatten();
        Some(Self { w, fixed })
    }
}

/// The light samples of pixels `p0 .. p0 + cnt` of the band, lights × 3·cnt
/// (row l: light l's R, G, B of each pixel in turn).
fn light_samples(band: &Band, p0: usize, cnt: usize) -> Vec<f32> {
    let m = 3 * cnt;
    let mut b = vec![0.0f32; band.images.len() * m];
    for (dst, img) in b.chunks_exact_mut(m).zip(&band.images) {
        dst.copy_from_slice(&img[p0 * 3..p0 * 3 + m]);
    }
    b
}

/// The vectors of pixels `p0 .. p0 + cnt` (as [`chunk_maps`] then
/// [`chunk_vectors`] give them: `x[(3j + c)·N + i]` is cell i of plane c of
/// pixel j) appended to `x`, for dense weights `w` ([`dense_weights`]): one
/// matrix product a colour plane, the samples (pixels × lights, strided)
/// times Wᵀ, written straight into the vectors, then decoded when
/// interpolating in encoded values. No cell-major copy, transpose or
/// append (on a 2000×1500 × 49 dome 9 % of pass 2 by perf).
fn append_dense_vectors(
    sampling: &CellSampling,
    band: &Band,
    dense: &DenseWeights,
    p0: usize,
    cnt: usize,
    x: &mut Vec<f32>,
) {
    let (n, lights, m) = (sampling.cells(), sampling.lights, 3 * cnt);
    let w = &dense.w;
    let at = x.len();
    x.resize(at + n * m, 0.0);
    if let Some(fw) = &dense.fixed {
        // Encoded samples of photographs lie in [0, 1]: the cells in 16-bit
        // fixed point (twice the multiply-adds an instruction; about
        // 2.5·10⁻⁴ RMS of a sample of 1 for a 49-light dome, `fixed_cells`).
        // Vector 3j + c is row 3j + c of the samples.
        use crate::precompute::fixed_cells::{cells_of_rows, in_unit_range, quantise_rows};
        let samples: Vec<&[f32]> = band
            .images
            .iter()
            .map(|img| &img[p0 * 3..p0 * 3 + m])
            .collect();
        if in_unit_range(&samples) {
            // A few rows at a time: their quantised samples and cells stay
            // in L1 while the cells are made and decoded.
            const ROWS: usize = 24;
            let mut q = Vec::new();
            for (r0, x) in (0..m).step_by(ROWS).zip(x[at..].chunks_mut(ROWS * n)) {
                let rows: Vec<&[f32]> = samples.iter().map(|s| &s[r0..r0 + x.len() / n]).collect();
                quantise_rows(fw, &rows, &mut q);
                cells_of_rows(fw, &q, x);
                crate::color::decode_extended_in_place(x);
            }
            return;
        }
    }
    let b = light_samples(band, p0, cnt);
    for c in 0..3 {
        // SAFETY: A = pixel j's samples of plane c under light l at
        // b[l·m + 3j + c] (cnt × lights: strides 3 and m), B = Wᵀ (lights ×
        // n: element (l, i) at w[i·lights + l]), C = x[at + (3j + c)·n + i]
        // (cnt × n: strides 3n and 1). All lie within their slices (b is
        // lights × m, w n × lights, x holds cnt·3n from at); x aliases
        // neither.
        unsafe {
            matrixmultiply::sgemm(
                cnt,
                lights,
                n,
                1.0,
                b.as_ptr().add(c),
                3,
                m as isize,
                w.as_ptr(),
                1,
                lights as isize,
                0.0,
                x.as_mut_ptr().add(at + c * n),
                3 * n as isize,
                1,
            );
        }
    }
    if sampling.space == InterpolationSpace::Encoded {
        crate::color::decode_extended_in_place(&mut x[at..]);
    }
}

/// The joint colour vectors of a chunk from [`chunk_maps`]'s cell-major
/// buffer `mt` of `cnt` pixels: `out[(c·N + i)·cnt + j]` is cell i of plane c
/// of pixel j, so that each column is one pixel's coloured map (3N values).
fn joint_columns(mt: &[f32], cnt: usize, out: &mut Vec<f32>) {
    let m = 3 * cnt;
    let n = mt.len() / m;
    out.resize(3 * n * cnt, 0.0);
    for (i, col) in mt.chunks_exact(m).enumerate() {
        for c in 0..3 {
            let dst = &mut out[(c * n + i) * cnt..(c * n + i + 1) * cnt];
            for (j, d) in dst.iter_mut().enumerate() {
                *d = col[j * 3 + c];
            }
        }
    }
}

/// Pixel j's three maps (3 × N: R, G, B planes) from [`chunk_maps`]'s
/// cell-major buffer of `m` = 3·count columns.
fn pixel_of_chunk(mt: &[f32], m: usize, j: usize, maps: &mut [f32]) {
    let n = mt.len() / m;
    for (i, col) in mt.chunks_exact(m).enumerate() {
        for c in 0..3 {
            maps[c * n + i] = col[j * 3 + c];
        }
    }
}

/// Unaligned projection of a chunk of pixels: κ = Φ(v − μ) for all their
/// maps as one matrix product, into `out` ([pixel][3][P], joint colour
/// [pixel][P]). `jt` is scratch for the joint colour vectors.
#[allow(clippy::too_many_arguments)]
fn project_chunk(
    sampling: &CellSampling,
    band: &Band,
    pr: &Projector,
    color: ColorBasis,
    p0: usize,
    cnt: usize,
    mt: &mut Vec<f32>,
    jt: &mut Vec<f32>,
    out: &mut [f32],
) {
    chunk_maps(sampling, band, p0, cnt, mt);
    project_built(pr, color, cnt, mt, jt, out);
}

/// [`project_chunk`] of maps already built by [`chunk_maps`] into `mt`
/// (`cnt` pixels; their values are changed).
fn project_built(
    pr: &Projector,
    color: ColorBasis,
    cnt: usize,
    mt: &mut Vec<f32>,
    jt: &mut Vec<f32>,
    out: &mut [f32],
) {
    // The vectors as the rows of a (dim × m) matrix: dim = N cells of one
    // plane, m = 3·cnt vectors; or dim = 3N, m = cnt for joint colour.
    let (v, m) = match color {
        ColorBasis::PerChannel => (&mut *mt, 3 * cnt),
        ColorBasis::Joint => {
            joint_columns(mt, cnt, jt);
            (&mut *jt, cnt)
        }
    };
    let dim = v.len() / m;
    let p = pr.matrix.len() / dim;
    for (row, &mu) in v.chunks_exact_mut(m).zip(&pr.mean) {
        row.iter_mut().for_each(|x| *x -= mu);
    }
    assert_eq!(out.len(), m * p);
    let n = dim;
    let mt = v;
    // SAFETY: A = vᵀ (m × dim: element (r, i) at v[i·m + r]), B = Φᵀ
    // (dim × p: element (i, k) at matrix[k·dim + i]), C = out (m × p,
    // row-major); the slices cover those extents and out aliases neither.
    unsafe {
        matrixmultiply::sgemm(
            m,
            n,
            p,
            1.0,
            mt.as_ptr(),
            1,
            m as isize,
            pr.matrix.as_ptr(),
            1,
            n as isize,
            0.0,
            out.as_mut_ptr(),
            p as isize,
            1,
        );
    }
}

/// The alignment bin of a pixel from its three maps.
#[inline]
fn pixel_bin(
    grid: &HemisphereGrid,
    maps: &[f32],
    threshold: f32,
    bins: AngleBins,
    scratch: &mut [f32],
) -> usize {
    let n = grid.len();
    for (i, s) in scratch.iter_mut().enumerate() {
        *s = maps[i] + maps[n + i] + maps[2 * n + i];
    }
    bins.bin(align::major_axis_angle(grid, scratch, threshold))
}

/// Per angle bin, the least-squares projector: κ = P_b · (v − μ_b).
#[derive(Debug, Clone)]
pub struct Projector {
    /// P × D, row-major (D = N, or 3N for joint colour).
    pub matrix: Vec<f32>,
    /// μ rotated to the bin (zeros when uncentred).
    pub mean: Vec<f32>,
    /// The rotated components Bᵀ (P × D) when they are not `matrix`
    /// itself (aligned bins: `matrix` is then B's pseudo-inverse).
    pub rotated: Option<Vec<f32>>,
    /// `matrix` packed for projecting chosen vectors in place, made on first
    /// use by [`Projector::packed`] (most projectors never need it).
    packed: std::sync::OnceLock<PackedComponents>,
}

impl Projector {
    /// The components packed for [`project_rows`] (vectors projected where
    /// they lie), for unaligned projectors (whose `matrix` is the components
    /// themselves); `None` for aligned ones.
    pub fn packed(&self) -> Option<&PackedComponents> {
        if self.rotated.is_some() {
            return None;
        }
        let p = self.matrix.len() / self.mean.len().max(1);
        Some(
            self.packed
                .get_or_init(|| PackedComponents::new(&self.matrix, p)),
        )
    }

    /// The reconstruction y = μ + Bκ this projector fits.
    pub fn reconstruction(&self) -> Reconstruction<'_> {
        Reconstruction {
            components: self.rotated.as_deref().unwrap_or(&self.matrix),
            pinv: &self.matrix,
            mean: &self.mean,
        }
    }
}

/// (BᵀB)⁻¹Bᵀ by a Cholesky factor of BᵀB: a rotated orthonormal basis
/// stays nearly orthonormal, so the normal equations are well conditioned
/// and this is an order of magnitude cheaper than an SVD (which made most of
/// the time of compressing small aligned datasets: a projector per angle
/// bin, per candidate and fold of the cross-validation). `None` when BᵀB is
/// far from that (a condition number past 10⁸, as when the rotation pushes
/// a component off the disc), for the SVD to handle.
fn normal_pseudo_inverse(b: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let chol = (b.transpose() * b).cholesky()?;
    let d = chol.l_dirty().diagonal();
    let (lo, hi) = d.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &v| {
        (lo.min(v), hi.max(v))
    });
    if !(lo > 0.0 && (hi / lo).powi(2) < 1e8) {
        return None;
    }
    Some(chol.solve(&b.transpose()))
}

/// Builds the projector for rotation `rot` of the basis: with B = Rot·Φᵀ,
/// P = (BᵀB)⁻¹Bᵀ, by a pseudo-inverse that tolerates rank loss. Vectors
/// of `planes` colour planes (1, or 3 for joint colour) rotate plane by plane.
pub fn projector(pca: &Pca, rot: Option<&rotation::Rotation>, planes: usize) -> Projector {
    let n = pca.components[0].len();
    let p = pca.components.len();
    let cells = n / planes;
    let rotate = |v: &[f64]| -> Vec<f64> {
        match rot {
            Some(r) => {
                let mut out = vec![0.0; n];
                for (src, dst) in v.chunks_exact(cells).zip(out.chunks_exact_mut(cells)) {
                    r.apply_f64(src, dst);
                }
                out
            }
            None => v.to_vec(),
        }
    };
    let mean = pca
        .mean
        .as_ref()
        .map(|m| rotate(m).iter().map(|&v| v as f32).collect())
        .unwrap_or_else(|| vec![0.0; n]);
    if rot.is_none() {
        let matrix = pca.components.iter().flatten().map(|&v| v as f32).collect();
        return Projector {
            matrix,
            mean,
            rotated: None,
            packed: Default::default(),
        };
    }
    let mut b = DMatrix::<f64>::zeros(n, p);
    for (k, comp) in pca.components.iter().enumerate() {
        for (i, v) in rotate(comp).into_iter().enumerate() {
            b[(i, k)] = v;
        }
    }
    let pinv = normal_pseudo_inverse(&b).unwrap_or_else(|| {
        let svd = b.clone().svd(true, true);
        let tol = svd.singular_values.max() * 1e-9;
        svd.pseudo_inverse(tol).expect("U and V were computed")
    });
    let matrix = (0..p)
        .flat_map(|k| (0..n).map(move |i| (k, i)))
        .map(|(k, i)| pinv[(k, i)] as f32)
        .collect();
    let rotated = (0..p)
        .flat_map(|k| (0..n).map(move |i| (k, i)))
        .map(|(k, i)| b[(i, k)] as f32)
        .collect();
    Projector {
        matrix,
        mean,
        rotated: Some(rotated),
        packed: Default::default(),
    }
}

/// What [`project_pixels`] projects with: the band's maps, the colour
/// basis, P, and the projectors (`uniform` when every pixel uses it, else
/// `pick(px, list)`: the candidate projectors of pixel `px`, its index in
/// the band, with their slots, the first its own).
struct ProjectionJob<'a, 'p> {
    sampling: &'a CellSampling,
    band: &'a Band,
    color: ColorBasis,
    p: usize,
    uniform: Option<&'p Projector>,
    pick: &'a (dyn Fn(usize, &mut Candidates<'p>) + Sync),
    kernel: crate::synthesis::kernel::Kernel,
    /// The band's dense weights, if any ([`DenseWeights::of`]).
    dense: Option<&'a DenseWeights>,
    /// Folded projections: the pixels' sample vectors are projected
    /// instead of their maps.
    folded: Option<&'a FoldedJob>,
    /// Whether the band holds encoded values (the folded projections take
    /// linear ones).
    encoded: bool,
}

/// Pass 2's folded projections ([`crate::precompute::fold`]), one a
/// projector (the same slots), and the clustering features' when pass 2
/// assigns clusters.
struct FoldedJob {
    projectors: Vec<Folded>,
    features: Option<Folded>,
    /// The roughness ([`folding::roughness`]) up to which a pixel is
    /// folded (infinite: every pixel).
    limit: f32,
    /// Neighbouring lights, for the roughness.
    pairs: Vec<(u32, u32)>,
}

/// The vectors of [`chunk_maps`]'s cell-major buffer `mt` (N × `m`) one
/// after another, appended to `out`: `out[at + r·N + i] = mt[i·m + r]`. For
/// per-channel colour these are the 3 vectors of N a pixel, for joint colour
/// its one vector of 3N: the same bytes either way.
fn chunk_vectors(mt: &[f32], m: usize, out: &mut Vec<f32>) {
    let n = mt.len() / m.max(1);
    let at = out.len();
    out.resize(at + n * m, 0.0);
    let out = &mut out[at..];
    // Eight columns of mt at a time: one contiguous read of each row feeds
    // eight output vectors, whose cache lines stay in L1 while 16 rows pass.
    const W: usize = 8;
    let whole = m / W * W;
    for r0 in (0..whole).step_by(W) {
        let dst = &mut out[r0 * n..(r0 + W) * n];
        for (i, row) in mt.chunks_exact(m).enumerate() {
            let src: &[f32; W] = row[r0..r0 + W].try_into().expect("eight columns");
            for (q, &v) in src.iter().enumerate() {
                dst[q * n + i] = v;
            }
        }
    }
    for r in whole..m {
        for (i, d) in out[r * n..(r + 1) * n].iter_mut().enumerate() {
            *d = mt[i * m + r];
        }
    }
}

/// κ = Φ(v − μ) of `rows` vectors already less their mean (`centred`, one
/// vector after another) into `out` (`rows` × P).
fn project_centred(pr: &Projector, centred: &[f32], rows: usize, out: &mut [f32]) {
    let dim = pr.mean.len();
    let p = pr.matrix.len() / dim;
    assert_eq!(centred.len(), rows * dim);
    assert_eq!(out.len(), rows * p);
    if rows == 0 {
        return;
    }
    // SAFETY: A = centred (rows × dim, row-major), B = Φᵀ (dim × p: element
    // (i, k) at matrix[k·dim + i]), C = out (rows × p, row-major); the slices
    // cover those extents (checked above) and out aliases neither.
    unsafe {
        matrixmultiply::sgemm(
            rows,
            dim,
            p,
            1.0,
            centred.as_ptr(),
            dim as isize,
            1,
            pr.matrix.as_ptr(),
            1,
            dim as isize,
            0.0,
            out.as_mut_ptr(),
            p as isize,
            1,
        );
    }
}

/// Appends the vectors of `pixel` (its `sets` vectors, from
/// [`chunk_vectors`]) less the projector's mean to `centred`.
fn push_centred(pr: &Projector, pixel: &[f32], centred: &mut Vec<f32>) {
    for v in pixel.chunks_exact(pr.mean.len()) {
        centred.extend(v.iter().zip(&pr.mean).map(|(&x, &mu)| x - mu));
    }
}

/// Projects the pixels of [`chunk_vectors`]'s buffer `x` (`own.len()` of
/// them) each with its one projector `own[j]`: the pixels grouped by slot,
/// each group one product (pixel by pixel it took 4× as long); unaligned
/// (packed) projectors as Φv − Φμ. Writes `out`
/// ([pixel][sets][P]), each pixel's slot into `chosen` and, with
/// `nonnegative`, refits without negative light.
/// With `folded` (one a slot), `x` holds sample vectors
/// ([`folding::append_sample_vectors`]) and they project them.
#[allow(clippy::too_many_arguments)]
fn project_grouped(
    x: &[f32],
    own: &[(u32, &Projector)],
    color: ColorBasis,
    p: usize,
    out: &mut [f32],
    mut chosen: Option<&mut [u32]>,
    mut nonnegative: Option<&mut nonnegative::Scratch>,
    folded: Option<&[Folded]>,
) {
    let cnt = own.len();
    let sets = color.sets();
    let per_px = x.len() / cnt.max(1);
    // Pixels by slot, in pixel order within a slot.
    let mut order: Vec<usize> = (0..cnt).collect();
    order.sort_by_key(|&j| own[j].0);
    let (mut centred, mut kappa, mut rows) = (Vec::new(), Vec::new(), Vec::new());
    for group in order.chunk_by(|&a, &b| own[a].0 == own[b].0) {
        let (slot, pr) = own[group[0]];
        kappa.resize(group.len() * sets * p, 0.0);
        if let Some(folded) = folded {
            rows.clear();
            rows.extend(
                group
                    .iter()
                    .flat_map(|&j| (0..sets).map(move |s| (j * sets + s) as u32)),
            );
            folded[slot as usize].project(x, &rows, &mut kappa);
        } else if let Some(packed) = pr.packed() {
            // The group's vectors projected where they lie (a gathered copy
            // cost as much again to pack for a matrix product), as Φv − Φμ:
            // no pass centring them (4 % of a JPEG dome's compress).
            rows.clear();
            rows.extend(
                group
                    .iter()
                    .flat_map(|&j| (0..sets).map(move |s| (j * sets + s) as u32)),
            );
            project_rows(packed, x, &rows, &mut kappa);
            let mut projected_mean = vec![0.0f32; p];
            project_rows(packed, &pr.mean, &[0], &mut projected_mean);
            for k in kappa.chunks_exact_mut(p) {
                k.iter_mut()
                    .zip(&projected_mean)
                    .for_each(|(k, &m)| *k -= m);
            }
        } else {
            centred.clear();
            for &j in group {
                push_centred(pr, &x[j * per_px..(j + 1) * per_px], &mut centred);
            }
            project_centred(pr, &centred, group.len() * sets, &mut kappa);
        }
        for (&j, kp) in group.iter().zip(kappa.chunks_exact(sets * p)) {
            let px_out = &mut out[j * sets * p..(j + 1) * sets * p];
            px_out.copy_from_slice(kp);
            if let Some(c) = chosen.as_deref_mut() {
                c[j] = slot;
            }
            if let Some(s) = nonnegative.as_deref_mut() {
                let rec = pr.reconstruction();
                for kp in px_out.chunks_exact_mut(p) {
                    nonnegative::refit(&rec, kp, s);
                }
            }
        }
    }
}

/// Projects the pixels `p0 ..` of the band into `out` ([pixel][sets][P]),
/// each with the projector of its cluster, found as it goes: the features
/// of its maps (the global components' projection) and the nearest centre.
/// Writes each pixel's cluster into `clusters` (its slot: `projectors`
/// holds one a cluster, in order).
#[allow(clippy::too_many_arguments)]
fn project_assigned(
    job: &ProjectionJob,
    assignment: &ClusterAssignment,
    projectors: &[Projector],
    p0: usize,
    out: &mut [f32],
    clusters: &mut [u32],
    mt: &mut Vec<f32>,
    nonnegative: Option<&mut nonnegative::Scratch>,
) {
    let (color, p) = (job.color, job.p);
    let cnt = out.len() / (color.sets() * p);
    if let Some(folded) = job.folded {
        let split = split_folded(folded, job.band, p0, cnt, job.encoded);
        let exact = exact_vectors(job, p0, &split.exact, mt);
        // Features: folded for the folded pixels, of the maps for the rest.
        let fl = assignment.km.dim;
        let per_px = |n: usize| (0..(n * color.sets()) as u32).collect::<Vec<u32>>();
        let mut features = vec![0.0f32; cnt * fl];
        let mut part = vec![0.0f32; split.fold.len() * fl];
        folded
            .features
            .as_ref()
            .expect("folded features where pass 2 assigns clusters")
            .project(&split.samples, &per_px(split.fold.len()), &mut part);
        for (&j, f) in split.fold.iter().zip(part.chunks_exact(fl)) {
            features[j * fl..(j + 1) * fl].copy_from_slice(f);
        }
        part.resize(split.exact.len() * fl, 0.0);
        let packed = assignment.features.packed().expect("unaligned");
        project_rows(packed, &exact, &per_px(split.exact.len()), &mut part);
        for (&j, f) in split.exact.iter().zip(part.chunks_exact(fl)) {
            for ((d, &v), &m) in features[j * fl..(j + 1) * fl]
                .iter_mut()
                .zip(f)
                .zip(&assignment.projected_mean)
            {
                *d = v - m;
            }
        }
        let own: Vec<(u32, &Projector)> = crate::precompute::cluster::assign(
            &features,
            assignment.km.dim,
            &assignment.km.centres,
        )
        .into_iter()
        .map(|c| (c as u32, &projectors[c as usize]))
        .collect();
        project_split(
            &split,
            &exact,
            &own,
            color,
            p,
            out,
            Some(clusters),
            nonnegative,
            &folded.projectors,
        );
        return;
    }
    // The maps a piece of CHUNK pixels at a time (a cell-major piece stays
    // in L2 while it is turned into vectors).
    let dense = job.dense;
    // With dense weights the thread's scratch (`chunk_maps`' otherwise)
    // holds the vectors: no fresh 8 MB a work item to fault in.
    let mut x = if dense.is_some() {
        std::mem::take(mt)
    } else {
        Vec::with_capacity(cnt * 3 * job.sampling.cells())
    };
    x.clear();
    if let Some(dense) = dense {
        append_dense_vectors(job.sampling, job.band, dense, p0, cnt, &mut x);
    } else {
        for q0 in (0..cnt).step_by(CHUNK) {
            let q = CHUNK.min(cnt - q0);
            chunk_maps(job.sampling, job.band, p0 + q0, q, mt);
            chunk_vectors(mt, 3 * q, &mut x);
        }
    }
    // The features Φ(v − μ) as Φv − Φμ, of the vectors where they lie in
    // `x` (as the clusters' projections below); they only choose clusters.
    let fp = &assignment.features;
    let mut features = vec![0.0f32; cnt * assignment.km.dim];
    let rows: Vec<u32> = (0..(cnt * color.sets()) as u32).collect();
    let packed = fp.packed().expect("an unaligned projector is packed");
    project_rows(packed, &x, &rows, &mut features);
    for f in features.chunks_exact_mut(assignment.projected_mean.len()) {
        for (f, &m) in f.iter_mut().zip(&assignment.projected_mean) {
            *f -= m;
        }
    }
    let own: Vec<(u32, &Projector)> =
        crate::precompute::cluster::assign(&features, assignment.km.dim, &assignment.km.centres)
            .into_iter()
            .map(|c| (c as u32, &projectors[c as usize]))
            .collect();
    project_grouped(&x, &own, color, p, out, Some(clusters), nonnegative, None);
    if mt.is_empty() {
        *mt = x;
    }
}

/// A chunk's pixels split between the folded projections and the maps'.
struct Split {
    /// Chunk offsets of the folded pixels, rising.
    fold: Vec<usize>,
    /// Their sample vectors (linear), one pixel after another.
    samples: Vec<f32>,
    /// Chunk offsets of the pixels whose maps are projected, rising.
    exact: Vec<usize>,
}

/// Splits pixels `p0 .. p0 + cnt` of `band`: a pixel is folded when its
/// roughness ([`folding::roughness`]) is within the job's limit (every
/// pixel where the cells are linear in the samples).
fn split_folded(folded: &FoldedJob, band: &Band, p0: usize, cnt: usize, encoded: bool) -> Split {
    let mut x = Vec::new();
    folding::append_sample_vectors(band, p0, cnt, false, &mut x);
    let per_px = x.len() / cnt.max(1);
    let (mut fold, mut exact) = (Vec::with_capacity(cnt), Vec::new());
    if folded.limit.is_infinite() {
        fold.extend(0..cnt);
    } else {
        for j in 0..cnt {
            let r = folding::roughness(&x[j * per_px..(j + 1) * per_px], &folded.pairs);
            if r <= folded.limit {
                fold.push(j)
            } else {
                exact.push(j)
            }
        }
        if !exact.is_empty() {
            let mut kept = 0;
            for &j in &fold {
                x.copy_within(j * per_px..(j + 1) * per_px, kept * per_px);
                kept += 1;
            }
            x.truncate(kept * per_px);
        }
    }
    if encoded {
        crate::color::decode_extended_in_place(&mut x);
    }
    Split {
        fold,
        samples: x,
        exact,
    }
}

/// The map vectors (as [`chunk_vectors`] gives them) of the chunk's pixels
/// `p0 + j` for `j` in `exact`, one pixel after another.
fn exact_vectors(job: &ProjectionJob, p0: usize, exact: &[usize], mt: &mut Vec<f32>) -> Vec<f32> {
    let mut x = Vec::new();
    if exact.is_empty() {
        return x;
    }
    let band = job.band.pick_pixels(exact.iter().map(|&j| p0 + j));
    match job.dense {
        Some(dense) => append_dense_vectors(job.sampling, &band, dense, 0, exact.len(), &mut x),
        None => {
            for q0 in (0..exact.len()).step_by(CHUNK) {
                let q = CHUNK.min(exact.len() - q0);
                chunk_maps(job.sampling, &band, q0, q, mt);
                chunk_vectors(mt, 3 * q, &mut x);
            }
        }
    }
    x
}

/// Projects a [`Split`] chunk: its folded pixels' samples by `folded`, the
/// rest's map vectors `exact` by their projectors, `own` giving every
/// pixel's slot and projector; writes `out` ([pixel][sets][P]) and each
/// pixel's slot into `chosen`.
#[allow(clippy::too_many_arguments)]
fn project_split(
    split: &Split,
    exact: &[f32],
    own: &[(u32, &Projector)],
    color: ColorBasis,
    p: usize,
    out: &mut [f32],
    mut chosen: Option<&mut [u32]>,
    mut nonnegative: Option<&mut nonnegative::Scratch>,
    folded: &[Folded],
) {
    let per = color.sets() * p;
    for (pixels, x, fold) in [
        (&split.fold, &split.samples[..], Some(folded)),
        (&split.exact, exact, None),
    ] {
        if pixels.is_empty() {
            continue;
        }
        let mine: Vec<(u32, &Projector)> = pixels.iter().map(|&j| own[j]).collect();
        let mut part = vec![0.0f32; pixels.len() * per];
        let mut slots = vec![0u32; pixels.len()];
        project_grouped(
            x,
            &mine,
            color,
            p,
            &mut part,
            Some(&mut slots),
            nonnegative.as_deref_mut(),
            fold,
        );
        for ((&j, k), &slot) in pixels.iter().zip(part.chunks_exact(per)).zip(&slots) {
            out[j * per..(j + 1) * per].copy_from_slice(k);
            if let Some(c) = chosen.as_deref_mut() {
                c[j] = slot;
            }
        }
    }
}

/// Projects the pixels `p0 ..` of the band into `out` ([pixel][sets][P], as
/// many pixels as `out` holds): by one matrix product with the uniform
/// projector, else pixel by pixel; with several candidates, the one that
/// fits the pixel's maps best is used and its slot written to `chosen` (one
/// a pixel of `out`). Then the coefficients are refitted without negative
/// light when `nonnegative` holds scratch for it. `mt` and `maps` are scratch.
fn project_pixels(
    job: &ProjectionJob,
    p0: usize,
    out: &mut [f32],
    mt: &mut Vec<f32>,
    maps: &mut Vec<f32>,
    mut nonnegative: Option<&mut nonnegative::Scratch>,
    mut chosen: Option<&mut [u32]>,
) {
    let ProjectionJob {
        sampling,
        band,
        color,
        p,
        uniform,
        pick,
        kernel,
        dense: _,
        folded,
        encoded,
    } = *job;
    let n = sampling.cells();
    let joint = color == ColorBasis::Joint;
    let (sets, dim) = (color.sets(), color.planes() * n);
    let cnt = out.len() / (sets * p);
    if let Some(folded) = folded {
        // Unaligned: one candidate a pixel.
        let split = split_folded(folded, band, p0, cnt, encoded);
        let exact = exact_vectors(job, p0, &split.exact, mt);
        let mut candidates: Candidates = Vec::new();
        let own: Vec<(u32, &Projector)> = (0..cnt)
            .map(|j| match uniform {
                Some(pr) => (0, pr),
                None => {
                    candidates.clear();
                    pick(p0 + j, &mut candidates);
                    assert_eq!(candidates.len(), 1, "an unaligned pixel has one projector");
                    candidates[0]
                }
            })
            .collect();
        project_split(
            &split,
            &exact,
            &own,
            color,
            p,
            out,
            chosen,
            nonnegative,
            &folded.projectors,
        );
        return;
    }
    if let Some(pr) = uniform {
        // `maps` serves as the joint colour scratch here.
        project_chunk(sampling, band, pr, color, p0, cnt, mt, maps, out);
        if let Some(s) = nonnegative {
            let rec = pr.reconstruction();
            for kappa in out.chunks_exact_mut(p) {
                nonnegative::refit(&rec, kappa, s);
            }
        }
        return;
    }
    maps.resize(3 * n, 0.0);
    chunk_maps(sampling, band, p0, cnt, mt);
    let mut candidates: Candidates = Vec::new();
    // One candidate a pixel (clusters without alignment): grouped by slot.
    let mut own = Vec::with_capacity(cnt);
    for j in 0..cnt {
        candidates.clear();
        pick(p0 + j, &mut candidates);
        if candidates.len() != 1 {
            break;
        }
        own.push(candidates[0]);
    }
    if own.len() == cnt {
        let mut x = Vec::new();
        chunk_vectors(mt, 3 * cnt, &mut x);
        project_grouped(&x, &own, color, p, out, chosen, nonnegative, None);
        return;
    }
    let mut raw = vec![0.0f32; 3 * n];
    let mut trial = vec![0.0f32; sets * p];
    let mut recon = vec![0.0f32; dim];
    for (j, px_out) in out.chunks_exact_mut(sets * p).enumerate() {
        pixel_of_chunk(mt, 3 * cnt, j, &mut raw);
        candidates.clear();
        pick(p0 + j, &mut candidates);
        let mut best = (f32::INFINITY, 0usize);
        for (ci, &(_, pr)) in candidates.iter().enumerate() {
            // The rotated mean: one grey map for every plane, or the
            // coloured map's own planes.
            for (i, (v, &r)) in maps.iter_mut().zip(&raw).enumerate() {
                *v = r - pr.mean[if joint { i } else { i % n }];
            }
            for k in 0..p {
                if joint {
                    let row = &pr.matrix[k * dim..(k + 1) * dim];
                    trial[k] = crate::synthesis::kernel::dot(kernel, row, maps);
                } else {
                    let row = &pr.matrix[k * n..(k + 1) * n];
                    let x = crate::synthesis::kernel::dot3(kernel, row, maps);
                    for c in 0..3 {
                        trial[c * p + k] = x[c];
                    }
                }
            }
            // With several candidate angles, the one whose fit of this
            // pixel's own maps leaves the least error.
            let err = if candidates.len() == 1 {
                0.0
            } else {
                fit_error(&pr.reconstruction(), &trial, maps, &mut recon)
            };
            if err < best.0 || ci == 0 {
                best = (err, ci);
                px_out.copy_from_slice(&trial);
            }
        }
        let pr = candidates[best.1].1;
        if let Some(c) = chosen.as_deref_mut() {
            c[j] = candidates[best.1].0;
        }
        if let Some(s) = nonnegative.as_deref_mut() {
            let rec = pr.reconstruction();
            for kappa in px_out.chunks_exact_mut(p) {
                nonnegative::refit(&rec, kappa, s);
            }
        }
    }
}

/// A pixel's candidate projectors with their slots, its own first.
type Candidates<'a> = Vec<(u32, &'a Projector)>;

/// Gives a candidate list closure of [`project_pixels`] its projectors'
/// lifetime (a closure's own annotations cannot name one).
fn candidates<'a, F: Fn(usize, &mut Candidates<'a>) + Sync>(f: F) -> F {
    f
}

/// ‖v − Bκ‖² over a pixel's coefficient sets (`kappa` holds `sets` of P,
/// `centred` the maps less the mean: one vector of D, or three of D for
/// per-channel sets). `recon` is scratch of D values.
fn fit_error(rec: &Reconstruction, kappa: &[f32], centred: &[f32], recon: &mut [f32]) -> f32 {
    let d = rec.mean.len();
    let p = rec.components.len() / d;
    let mut err = 0.0f32;
    for (set, v) in kappa.chunks_exact(p).zip(centred.chunks_exact(d)) {
        recon.fill(0.0);
        for (&k, row) in set.iter().zip(rec.components.chunks_exact(d)) {
            for (r, &b) in recon.iter_mut().zip(row) {
                *r += k * b;
            }
        }
        err += recon
            .iter()
            .zip(v)
            .map(|(r, v)| (v - r) * (v - r))
            .sum::<f32>();
    }
    err
}

/// The maps of pixels `p0 ..` of `band` in the aligned frame (rotated back
/// by their angle bin `bins[px]` when `rotations` is given) into `out`,
/// 3N values a pixel in plane order: a pixel's 3 vectors of N (per-channel)
/// or its one vector of 3N (joint colour).
fn aligned_maps(
    sampling: &CellSampling,
    band: &Band,
    rotations: Option<(&RotationTable, &[u16])>,
    p0: usize,
    out: &mut [f32],
    mt: &mut Vec<f32>,
) {
    let n = sampling.cells();
    let cnt = out.len() / (3 * n);
    chunk_maps(sampling, band, p0, cnt, mt);
    let mut maps = vec![0.0f32; 3 * n];
    for (j, dst) in out.chunks_exact_mut(3 * n).enumerate() {
        match rotations {
            None => pixel_of_chunk(mt, 3 * cnt, j, dst),
            Some((rot, bins)) => {
                pixel_of_chunk(mt, 3 * cnt, j, &mut maps);
                let inv = rot.inverse(bins[p0 + j] as usize);
                for (src, d) in maps.chunks_exact(n).zip(dst.chunks_exact_mut(n)) {
                    inv.apply(src, d);
                }
            }
        }
    }
}

/// The bands of `ds` handed to `f` in order, from `kept` when it holds the
/// only one. Each band is read as two halves, the next half read while `f`
/// works on the last: no more memory than one band, and the reading (a
/// staged file's rows through a table into fresh pages, or PFM rows) runs
/// beside the arithmetic instead of between it.
fn with_bands(
    ds: &Dataset,
    sampling: &CellSampling,
    bands: &[(usize, usize)],
    decoders: usize,
    kept: Option<&Band>,
    progress: &dyn Progress,
    mut f: impl FnMut(usize, &Band) -> Result<()>,
) -> Result<()> {
    if let Some(band) = kept {
        for &(y0, _) in bands {
            progress.checkpoint()?;
            f(y0, band)?;
        }
        return Ok(());
    }
    let halves: Vec<(usize, usize)> = bands
        .iter()
        .flat_map(|&(y0, rows)| {
            let first = rows.div_ceil(2);
            [(y0, first), (y0 + first, rows - first)]
        })
        .filter(|&(_, rows)| rows > 0)
        .collect();
    let read = |half: (usize, usize)| read_band_for(ds, sampling, half, decoders, progress);
    std::thread::scope(|scope| {
        let mut next = halves.first().map(|&h| scope.spawn(move || read(h)));
        for (i, &(y0, _)) in halves.iter().enumerate() {
            let band = next
                .take()
                .expect("the half being read")
                .join()
                .unwrap_or_else(|panic| std::panic::resume_unwind(panic))?;
            next = halves.get(i + 1).map(|&h| scope.spawn(move || read(h)));
            progress.checkpoint()?;
            f(y0, &band)?;
        }
        Ok(())
    })
}

/// How pass 2 finds a pixel's cluster when the clustering was fitted on
/// the statistics sample alone: its features, the projection on the global
/// components `features`, and the nearest of `km`'s centres.
struct ClusterAssignment {
    km: crate::precompute::cluster::KMeans,
    features: Projector,
    /// Φμ of `features` (in f64, then f32): pass 2 makes the features as
    /// Φv − Φμ.
    projected_mean: Vec<f32>,
}

impl ClusterAssignment {
    fn new(km: crate::precompute::cluster::KMeans, features: Projector) -> Self {
        let dim = features.mean.len();
        let projected_mean = features
            .matrix
            .chunks_exact(dim)
            .map(|row| {
                let dot: f64 = row
                    .iter()
                    .zip(&features.mean)
                    .map(|(&a, &m)| a as f64 * m as f64)
                    .sum();
                dot as f32
            })
            .collect();
        Self {
            km,
            features,
            projected_mean,
        }
    }
}

/// Adds to `acc` the Gram sums of the unaligned maps of the band's pixels
/// `sel` (offsets in the band, rising; `None`: every pixel). Partial sums
/// over fixed runs of [`GRAM_PART`] selected pixels are merged in order: the
/// same sums whatever the thread count (deterministic model bytes); every
/// run is a whole part of work however sparse the selection (runs of pixel
/// offsets allocated an N×N matrix for a few dozen sampled pixels each).
/// Partials are made a group at a time (a few per thread), so memory stays
/// at a few N×N matrices.
fn unaligned_gram(
    sampling: &CellSampling,
    band: &Band,
    sel: Option<&[usize]>,
    color: ColorBasis,
    acc: &mut GramAccumulator,
) {
    let n = sampling.cells();
    let dim = color.planes() * n;
    let count = sel.map_or(band.pixels(), <[usize]>::len);
    let pixel = |q: usize| sel.map_or(q, |s| s[q]);
    let group = 2 * rayon::current_num_threads().max(1);
    for g0 in (0..count).step_by(GRAM_PART * group) {
        let parts: Vec<usize> = (g0..count.min(g0 + GRAM_PART * group))
            .step_by(GRAM_PART)
            .collect();
        let partial: Vec<GramAccumulator> = parts
            .par_iter()
            .map(|&q0| {
                let mut local = GramAccumulator::new(dim);
                let (mut mt, mut jt) = (Vec::new(), Vec::new());
                let mut batch = ColumnBatch::new(dim, GRAM_BATCH);
                let end = count.min(q0 + GRAM_PART);
                for r0 in (q0..end).step_by(CHUNK) {
                    let cnt = CHUNK.min(end - r0);
                    let (first, last) = (pixel(r0), pixel(r0 + cnt - 1));
                    if last - first + 1 == cnt {
                        chunk_maps(sampling, band, first, cnt, &mut mt);
                    } else {
                        let picked = band.pick_pixels((r0..r0 + cnt).map(pixel));
                        chunk_maps(sampling, &picked, 0, cnt, &mut mt);
                    }
                    match color {
                        ColorBasis::PerChannel => {
                            batch.push(&mt[..3 * n * cnt], 3 * cnt, &mut local)
                        }
                        ColorBasis::Joint => {
                            joint_columns(&mt, cnt, &mut jt);
                            batch.push(&jt, cnt, &mut local);
                        }
                    }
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

/// Clustered PCA's per-cluster bases: features from the global `pca`,
/// k-means, one Gram matrix and PCA per cluster. Returns each pixel's
/// cluster and the clusters' PCAs (P components each).
///
/// With `sample` (unaligned models: the statistics sample's light samples,
/// gathered in pass 1) the features, k-means and cluster sums are of the
/// sample alone, no band is read, and instead of each pixel's cluster the
/// assignment pass 2 applies to every pixel is returned, with the sample's
/// own clusters.
#[allow(clippy::too_many_arguments)]
fn cluster_bases(
    ds: &Dataset,
    sampling: &CellSampling,
    opts: &CompressOptions,
    pca: &Pca,
    bins_px: &[u16],
    rotations: Option<&RotationTable>,
    bands: &[(usize, usize)],
    decoders: usize,
    kept: Option<&Band>,
    sample: Option<&Band>,
    progress: &dyn Progress,
) -> Result<ClusterBases> {
    assert!(
        sample.is_none() || rotations.is_none(),
        "a gathered sample serves unaligned models"
    );
    let k = opts.clusters;
    let p = opts.components;
    let color = opts.color;
    let n = sampling.cells();
    let (sets, dim) = (color.sets(), color.planes() * n);
    let w = ds.width;
    let px_total = ds.width * ds.height;
    let stats = StatisticsSample::new(px_total, opts.statistics_pixels);
    let kernel = crate::synthesis::kernel::Kernel::Auto.resolve();
    // Features: the first D global components, projected per angle bin.
    let nd = CLUSTER_FEATURES.min(pca.components.len());
    let feature_pca = Pca {
        mean: pca.mean.clone(),
        components: pca.components[..nd].to_vec(),
        eigenvalues: pca.eigenvalues.clone(),
        total: pca.total,
    };
    let nbins = rotations.map_or(1, |r| r.bins().0);
    let mut used = vec![false; nbins];
    for &b in bins_px {
        used[b as usize] = true;
    }
    let feature_projectors: Vec<Option<Projector>> = (0..nbins)
        .into_par_iter()
        .map(|b| {
            used[b].then(|| {
                projector(
                    &feature_pca,
                    rotations.map(|r| r.forward(b)),
                    color.planes(),
                )
            })
        })
        .collect();
    let fl = sets * nd;
    // Pixels whose features are made: every pixel, or the gathered sample's.
    let source_px = sample.map_or(px_total, Band::pixels);
    let mut features: Vec<f32> = zeroed(source_px * fl, "the clustering features")?;
    progress.begin("clustering features", source_px as u64);
    let mut feature_band = |y0: usize, band: &Band| -> Result<()> {
        let npx = band.pixels();
        let bins = match sample {
            Some(_) => &[][..],
            None => &bins_px[y0 * w..y0 * w + npx],
        };
        let uniform = rotations.is_none().then(|| {
            feature_projectors[0]
                .as_ref()
                .expect("the unaligned feature projector")
        });
        let pick = candidates(|px, list| {
            list.push((
                0,
                feature_projectors[bins[px] as usize]
                    .as_ref()
                    .expect("feature projector for every used bin"),
            ));
        });
        let job = ProjectionJob {
            sampling,
            band,
            color,
            p: nd,
            uniform,
            pick: &pick,
            kernel,
            dense: None,
            folded: None,
            encoded: sampling.space == InterpolationSpace::Encoded,
        };
        features[y0 * w * fl..(y0 * w + npx) * fl]
            .par_chunks_mut(CHUNK * fl)
            .enumerate()
            .for_each_init(
                || (Vec::new(), Vec::new()),
                |(mt, maps), (ci, out)| {
                    project_pixels(&job, ci * CHUNK, out, mt, maps, None, None);
                    progress.advance((out.len() / fl) as u64);
                },
            );
        Ok(())
    };
    match sample {
        Some(band) => feature_band(0, band)?,
        None => with_bands(ds, sampling, bands, decoders, kept, progress, feature_band)?,
    }
    progress.end();
    if let Some(i) = features.iter().position(|v| !v.is_finite()) {
        return Err(Error::Invalid(format!(
            "clustering feature {i} is not finite: scale the input images down"
        )));
    }

    progress.begin("k-means", 1);
    let picked = crate::precompute::cluster::subsample(source_px, CLUSTER_SAMPLE);
    let mut points = Vec::with_capacity(picked.len() * fl);
    for &i in &picked {
        points.extend_from_slice(&features[i * fl..(i + 1) * fl]);
    }
    let km = crate::precompute::cluster::kmeans(&points, fl, k)?;
    drop(points);
    let cluster = km.assign(&features);
    drop(features);
    progress.advance(1);
    progress.end();

    // Per-cluster Gram matrices of the aligned maps, each in pixel order.
    let mut accs = Vec::with_capacity(k);
    for _ in 0..k {
        accs.push(GramAccumulator::try_new(dim).ok_or_else(|| {
            Error::parameter(
                "clusters",
                k,
                format!(
                    "not enough memory for {k} Gram matrices of {dim}² values ({:.1} GB): \
                     use fewer clusters or a smaller grid",
                    (k * dim * dim * 8) as f64 / 1e9
                ),
            )
        })?);
    }
    progress.begin("cluster statistics", source_px as u64);
    let mut seg: Vec<f32> = Vec::new();
    let mut statistics_band = |y0: usize, band: &Band| -> Result<()> {
        let all = band.pixels();
        let (bins, ids) = match sample {
            Some(_) => (&[][..], &cluster[..]),
            None => (
                &bins_px[y0 * w..y0 * w + all],
                &cluster[y0 * w..y0 * w + all],
            ),
        };
        // Only the statistics sample's pixels enter the sums: only their
        // maps are made, from the band's sampled pixels picked out (a
        // gathered sample is all in).
        let picked = (!stats.is_all() && sample.is_none()).then(|| {
            let sel = stats.offsets_in(y0 * w, all);
            let pick = |v: &[u16]| sel.iter().map(|&j| v[j]).collect::<Vec<u16>>();
            (band.pick_pixels(sel.iter().copied()), pick(bins), pick(ids))
        });
        let (band, bins, ids) = match &picked {
            Some((b, bi, id)) => (b, &bi[..], &id[..]),
            None => (band, bins, ids),
        };
        let npx = band.pixels();
        progress.advance((all - npx) as u64);
        for s0 in (0..npx).step_by(CLUSTER_SEGMENT) {
            let cnt = CLUSTER_SEGMENT.min(npx - s0);
            seg.resize(cnt * 3 * n, 0.0);
            seg.par_chunks_mut(CHUNK * 3 * n).enumerate().for_each_init(
                Vec::new,
                |mt, (ci, out)| {
                    aligned_maps(
                        sampling,
                        band,
                        rotations.map(|r| (r, bins)),
                        s0 + ci * CHUNK,
                        out,
                        mt,
                    )
                },
            );
            let seg = &seg;
            accs.par_iter_mut().enumerate().for_each(|(c, acc)| {
                let mine: Vec<usize> = (0..cnt).filter(|&j| ids[s0 + j] as usize == c).collect();
                // A pixel's maps are its `sets` vectors one after another.
                let mut rows = Vec::new();
                for run in mine.chunks(GRAM_BATCH / sets) {
                    rows.clear();
                    for &j in run {
                        rows.extend_from_slice(&seg[j * 3 * n..(j + 1) * 3 * n]);
                    }
                    acc.add_rows_f32(&mut rows);
                }
            });
            progress.advance(cnt as u64);
        }
        Ok(())
    };
    match sample {
        Some(band) => statistics_band(0, band)?,
        None => with_bands(
            ds,
            sampling,
            bands,
            decoders,
            kept,
            progress,
            statistics_band,
        )?,
    }
    progress.end();

    progress.begin("eigen-decomposition of the clusters", k as u64);
    let pcas: Vec<Result<Pca>> = accs
        .par_iter()
        .map(|acc| {
            let r = if acc.count() == 0 {
                // No pixel joined it: the global basis stands in.
                Ok(Pca {
                    mean: pca.mean.clone(),
                    components: pca.components[..p].to_vec(),
                    eigenvalues: pca.eigenvalues.clone(),
                    total: pca.total,
                })
            } else {
                basis::pca(acc, p, opts.centred)
            };
            progress.advance(1);
            r
        })
        .collect();
    progress.end();
    let pcas = pcas.into_iter().collect::<Result<Vec<_>>>()?;
    Ok(match sample {
        Some(_) => (
            Vec::new(),
            pcas,
            Some(ClusterAssignment::new(
                km,
                feature_projectors[0]
                    .clone()
                    .expect("the unaligned feature projector"),
            )),
            cluster,
        ),
        None => (cluster, pcas, None, Vec::new()),
    })
}

/// What [`cluster_bases`] gives: each pixel's cluster (none when pass 2
/// assigns them), the clusters' PCAs, pass 2's assignment, and the
/// gathered sample's clusters.
type ClusterBases = (Vec<u16>, Vec<Pca>, Option<ClusterAssignment>, Vec<u16>);

/// Sample pixels an encoded fold is fitted on ([`make_fold`]), at most.
const FOLD_FIT_PIXELS: usize = 1 << 15;

/// Sample pixels (others) an encoded fold is checked on, at most.
const FOLD_CHECK_PIXELS: usize = 1 << 14;

/// Light samples a vector past which no fold is fitted (the fit's normal
/// equations grow as their square, and a fit needs some pixels a sample).
const FOLD_MAX_INPUTS: usize = 512;

/// Mixed into the pixel index to split the sample into fit and check
/// pixels independently of the statistics sample's own hash.
const FOLD_SALT: u64 = 0x5EED_F01D_0000_0037;

/// How much more squared error a fitted fold may leave than the exact
/// projection on the check pixels (the maps less their reconstruction,
/// summed) where the error at unseen lights is not known: the smoothest
/// pixels are folded up to this, the rest projected exactly.
pub const FOLD_TOLERANCE: f64 = 0.01;

/// The share of the expected error at unseen lights
/// ([`CompressOptions::expected_mse`]) a fitted fold may add, measured as
/// the change of the relit values (in the same units) on the check pixels
/// (0.5 %: 0.02 dB if the errors add). Measured held out on the RTI
/// protocol's domes (bench/rti-protocol.sh's relief, tabletop and noisy
/// tabletop, and the shared POV-Ray dome; encoded interpolation, chosen by
/// cross-validation): folding every pixel cost 0.09–0.75 dB (the check's
/// estimate of the added error was 2–8 % of the expected, the rest the
/// chooser's P moving); 2 % folded 30–100 % of the pixels and cost 0.09
/// and 0.11 dB where P stayed, 0.5–0.75 dB where P moved; 0.5 % folds 50 %
/// and 17 % of the relief's and POV-Ray dome's pixels at −0.01 dB and
/// none of the tabletops' (under a tenth of the pixels: too few to pay for the split).
pub const FOLD_SHARE: f64 = 0.005;

/// A fold serves at least one pixel in this many of the check's, or the
/// maps of every pixel are projected (a chunk split between the two costs
/// copies).
const FOLD_LEAST_SHARE: usize = 10;

/// The units of [`CompressOptions::expected_mse`].
#[derive(Debug, Clone, Copy, PartialEq)]
enum Units {
    /// Linear values.
    Linear,
    /// 8-bit codes of linear values.
    Linear8,
    /// 8-bit sRGB codes.
    Srgb8,
}

impl Units {
    /// A relit linear value in these units.
    fn of(self, v: f32) -> f64 {
        match self {
            Units::Linear => v as f64,
            Units::Linear8 => 255.0 * v.clamp(0.0, 1.0) as f64,
            Units::Srgb8 => 255.0 * crate::color::linear_to_srgb(v.clamp(0.0, 1.0)) as f64,
        }
    }
}

/// Sample pixels a fold is fitted and checked on: a band of them, their
/// pixel indices in the image (for the split) and their projector slots.
struct FoldSource<'a> {
    band: &'a Band,
    global: Vec<usize>,
    slots: Vec<u32>,
}

/// `f(slot, rows, out)` for each slot's vectors (`slots[r]` vector r's),
/// P results a vector, gathered back in vector order.
fn by_slot(slots: &[u32], p: usize, mut f: impl FnMut(usize, &[u32], &mut [f32])) -> Vec<f32> {
    let mut order: Vec<usize> = (0..slots.len()).collect();
    order.sort_by_key(|&r| slots[r]);
    let mut out = vec![0.0f32; slots.len() * p];
    let (mut rows, mut tmp) = (Vec::new(), Vec::new());
    for group in order.chunk_by(|&a, &b| slots[a] == slots[b]) {
        rows.clear();
        rows.extend(group.iter().map(|&r| r as u32));
        tmp.resize(rows.len() * p, 0.0);
        f(slots[group[0]] as usize, &rows, &mut tmp);
        for (&r, k) in group.iter().zip(tmp.chunks_exact(p)) {
            out[r * p..(r + 1) * p].copy_from_slice(k);
        }
    }
    out
}

/// Pass 2's folded projections ([`crate::precompute::fold`]) of unaligned
/// `projectors` (and of `assignment`'s features): exact folds where the
/// cells are linear in the samples; for encoded interpolation, folds fitted
/// on some of `source`'s pixels and, checked on others (clusters assigned
/// as pass 2 would), kept for the smoothest pixels (least
/// [`folding::roughness`]), as many as keep the relit values' change within
/// [`FOLD_SHARE`] of `expected` (the error at unseen lights, and its units)
/// or, without it, the maps' squared error within [`FOLD_TOLERANCE`] of
/// the exact projection's. `None`: project every pixel's maps.
#[allow(clippy::too_many_arguments)]
fn make_fold(
    sampling: &CellSampling,
    directions: &[[f64; 3]],
    expected: Option<(f64, Units)>,
    color: ColorBasis,
    p: usize,
    projectors: &[Projector],
    assignment: Option<&ClusterAssignment>,
    source: Option<FoldSource>,
) -> Option<FoldedJob> {
    let planes = color.planes();
    let sets = color.sets();
    // As many lights as cells (a light on every cell centre): a pixel's
    // samples are as many values as its map, and folding saves nothing.
    if sampling.lights >= sampling.cells() {
        return None;
    }
    let w = folding::interpolation_matrix(sampling);
    if folding::is_linear(sampling) {
        return Some(FoldedJob {
            projectors: projectors
                .par_iter()
                .map(|pr| Folded::linear(&pr.matrix, &pr.mean, &w, planes))
                .collect(),
            features: assignment
                .map(|a| Folded::linear(&a.features.matrix, &a.features.mean, &w, planes)),
            limit: f32::INFINITY,
            pairs: Vec::new(),
        });
    }
    let pairs = folding::light_pairs(directions);
    let source = source?;
    let din = planes * sampling.lights;
    if din > FOLD_MAX_INPUTS {
        return None;
    }
    let encoded = sampling.space == InterpolationSpace::Encoded;
    let n = source.global.len();
    let rf = (FOLD_FIT_PIXELS as f64 / n.max(1) as f64).min(0.5);
    let rc = (FOLD_CHECK_PIXELS as f64 / n.max(1) as f64).min(0.5);
    let (mut fit_px, mut check_px) = (Vec::new(), Vec::new());
    for (j, &g) in source.global.iter().enumerate() {
        let u = (crate::input::dataset::splitmix64(g as u64 ^ FOLD_SALT) >> 11) as f64
            / (1u64 << 53) as f64;
        if u < rf {
            fit_px.push(j);
        } else if u < rf + rc {
            check_px.push(j);
        }
    }
    if fit_px.is_empty() || check_px.is_empty() {
        return None;
    }
    let packed = |t: usize| projectors[t].packed().expect("unaligned projectors");
    // A chunk of the source's pixels: sample vectors, maps' vectors, the
    // vectors' slots, the pixels' roughness.
    let pieces = |chunk: &[usize]| {
        let band = source.band.pick_pixels(chunk.iter().copied());
        let cnt = chunk.len();
        let (mut s, mut mt, mut x) = (Vec::new(), Vec::new(), Vec::new());
        folding::append_sample_vectors(&band, 0, cnt, false, &mut s);
        let per_px = s.len() / cnt.max(1);
        let rough: Vec<f32> = s
            .chunks_exact(per_px.max(1))
            .map(|e| folding::roughness(e, &pairs))
            .collect();
        if encoded {
            crate::color::decode_extended_in_place(&mut s);
        }
        chunk_maps(sampling, &band, 0, cnt, &mut mt);
        chunk_vectors(&mt, 3 * cnt, &mut x);
        let slots: Vec<u32> = chunk
            .iter()
            .flat_map(|&j| std::iter::repeat_n(source.slots[j], sets))
            .collect();
        (s, x, slots, rough)
    };
    let all_rows = |count: usize| (0..count as u32).collect::<Vec<u32>>();
    // Fit: every vector's Φv for its own basis (and the features' basis).
    let nd = assignment.map_or(0, |a| a.features.matrix.len() / a.features.mean.len());
    // Per chunk: samples, Φv of the own basis, Φv of the features', slots.
    type Part = (Vec<f32>, Vec<f32>, Vec<f32>, Vec<u32>);
    let parts: Vec<Part> = fit_px
        .par_chunks(CHUNK)
        .map(|chunk| {
            let (s, x, slots, _) = pieces(chunk);
            let y = by_slot(&slots, p, |t, rows, out| {
                project_rows(packed(t), &x, rows, out)
            });
            let mut yf = vec![0.0f32; slots.len() * nd];
            if let Some(a) = assignment {
                let rows = all_rows(slots.len());
                project_rows(a.features.packed().expect("unaligned"), &x, &rows, &mut yf);
            }
            (s, y, yf, slots)
        })
        .collect();
    let mut s_all = Vec::new();
    let mut y_all = Vec::new();
    let mut yf_all = Vec::new();
    let mut slots_all = Vec::new();
    for (s, y, yf, slots) in parts {
        s_all.extend_from_slice(&s);
        y_all.extend_from_slice(&y);
        yf_all.extend_from_slice(&yf);
        slots_all.extend_from_slice(&slots);
    }
    let targets: Vec<folding::Target> = projectors
        .iter()
        .map(|pr| folding::Target {
            matrix: &pr.matrix,
            mean: &pr.mean,
        })
        .collect();
    let fitted = folding::fit(&targets, &w, planes, &s_all, &y_all, &slots_all, p);
    let fitted_features = assignment.map(|a| {
        let zeros = vec![0u32; slots_all.len()];
        let target = folding::Target {
            matrix: &a.features.matrix,
            mean: &a.features.mean,
        };
        folding::fit(&[target], &w, planes, &s_all, &yf_all, &zeros, nd)
            .pop()
            .expect("one target")
    });
    drop((s_all, y_all, yf_all, slots_all));
    // Check: the error the exact projection leaves, and the fold's.
    let means: Vec<Vec<f32>> = projectors
        .iter()
        .map(|pr| folding::projected_mean(&pr.matrix, &pr.mean))
        .collect();
    let checked: Vec<Vec<(f32, f64, f64)>> = check_px
        .par_chunks(CHUNK)
        .map(|chunk| {
            let (s, x, slots, rough) = pieces(chunk);
            let exact = |slots: &[u32]| {
                by_slot(slots, p, |t, rows, out| {
                    project_rows(packed(t), &x, rows, out);
                    for k in out.chunks_exact_mut(p) {
                        k.iter_mut().zip(&means[t]).for_each(|(k, &m)| *k -= m);
                    }
                })
            };
            let folded_slots: Vec<u32> = match (assignment, &fitted_features) {
                (Some(a), Some(ff)) => {
                    let mut feat = vec![0.0f32; slots.len() * nd];
                    ff.project(&s, &all_rows(slots.len()), &mut feat);
                    crate::precompute::cluster::assign(&feat, a.km.dim, &a.km.centres)
                        .into_iter()
                        .flat_map(|c| std::iter::repeat_n(c as u32, sets))
                        .collect()
                }
                _ => slots.clone(),
            };
            let kappa = by_slot(&folded_slots, p, |t, rows, out| {
                fitted[t].project(&s, rows, out)
            });
            let k_exact = exact(&slots);
            let k_there = if folded_slots == slots {
                k_exact.clone()
            } else {
                exact(&folded_slots)
            };
            let d = x.len() / slots.len().max(1);
            let residual = |r: usize, t: usize, k: &[f32]| -> f64 {
                let v = &x[r * d..(r + 1) * d];
                let mean = &projectors[t].mean;
                let total: f64 = v
                    .iter()
                    .zip(mean)
                    .map(|(&a, &m)| (a as f64 - m as f64).powi(2))
                    .sum();
                total - k.iter().map(|&c| (c as f64).powi(2)).sum::<f64>()
            };
            // The map a vector's coefficients `k` of projector `t` give.
            let mut recon = vec![0.0f32; d];
            let mut rebuild = |t: usize, k: &[f32], out: &mut Vec<f32>| {
                let pr = &projectors[t];
                recon.copy_from_slice(&pr.mean);
                for (&c, row) in k.iter().zip(pr.matrix.chunks_exact(d)) {
                    recon.iter_mut().zip(row).for_each(|(r, &b)| *r += c * b);
                }
                out.clear();
                out.extend_from_slice(&recon);
            };
            let (mut a, mut b) = (Vec::new(), Vec::new());
            // Per pixel: its roughness, and the exact projection's error and
            // the fold's (or, where the error at unseen lights is known, 0
            // and the change of the relit values in its units).
            (0..chunk.len())
                .map(|j| {
                    let (mut e_exact, mut e_fold) = (0.0f64, 0.0f64);
                    for r in j * sets..(j + 1) * sets {
                        let (t, u) = (slots[r] as usize, folded_slots[r] as usize);
                        if let Some((_, units)) = expected {
                            rebuild(t, &k_exact[r * p..(r + 1) * p], &mut a);
                            rebuild(u, &kappa[r * p..(r + 1) * p], &mut b);
                            e_fold += a
                                .iter()
                                .zip(&b)
                                .map(|(&x, &y)| (units.of(x) - units.of(y)).powi(2))
                                .sum::<f64>();
                            continue;
                        }
                        e_exact += residual(r, t, &k_exact[r * p..(r + 1) * p]);
                        let there = &k_there[r * p..(r + 1) * p];
                        let off: f64 = kappa[r * p..(r + 1) * p]
                            .iter()
                            .zip(there)
                            .map(|(&a, &b)| (a as f64 - b as f64).powi(2))
                            .sum();
                        e_fold += residual(r, u, there) + off;
                    }
                    (rough[j], e_exact, e_fold)
                })
                .collect()
        })
        .collect();
    // The smoothest pixels are folded, as many as keep the fold's added
    // error within the tolerance of the exact projection's.
    let mut checked: Vec<(f32, f64, f64)> = checked.into_iter().flatten().collect();
    let e_exact: f64 = checked.iter().map(|c| c.1).sum();
    let allowed = match expected {
        // Every relit value of the check pixels (3 planes of N cells).
        Some((mse, _)) => FOLD_SHARE * mse * (checked.len() * 3 * sampling.cells()) as f64,
        None => FOLD_TOLERANCE * e_exact,
    };
    checked.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (mut added, mut folded, mut limit) = (0.0f64, 0usize, f32::NEG_INFINITY);
    // (The added error is not monotone in the roughness: the longest
    // prefix within the allowance.)
    for (i, &(r, e, f)) in checked.iter().enumerate() {
        added += f - e;
        if added <= allowed {
            (folded, limit) = (i + 1, r);
        }
    }
    if folded * FOLD_LEAST_SHARE < checked.len() {
        return None;
    }
    Some(FoldedJob {
        projectors: fitted,
        features: fitted_features,
        limit,
        pairs,
    })
}

/// Compresses a dataset into a model.
pub fn compress(ds: &Dataset, opts: &CompressOptions, progress: &dyn Progress) -> Result<Model> {
    compress_sharing(ds, opts, progress, None)
}

/// The bases of fits of one dataset that differ only in their storage and
/// number of components (cross-validation's candidates on one fold: 8-bit
/// codes at P = 76, f16 at P = 38 …): one Gram matrix and PCA, at the
/// largest P asked for first, serves them all (its leading components,
/// converged as tightly). Single-basis fits only (no clusters).
#[derive(Debug, Default)]
pub struct SharedBases {
    made: Mutex<Vec<(CompressOptions, Pca)>>,
}

impl SharedBases {
    /// The options with what the basis does not depend on set aside, and
    /// the alignment as resolved (`Auto` depends on P).
    fn key(opts: &CompressOptions, alignment: Alignment) -> CompressOptions {
        CompressOptions {
            components: 0,
            quantization: Quantization::F32,
            plane_quality: 0,
            code_planes: true,
            alignment,
            ..opts.clone()
        }
    }

    /// The basis made for options like `opts`, truncated to `p`
    /// components, if one of at least `p` was made.
    fn get(&self, opts: &CompressOptions, alignment: Alignment, p: usize) -> Option<Pca> {
        let key = Self::key(opts, alignment);
        let made = self.made.lock().unwrap_or_else(|e| e.into_inner());
        let (_, pca) = made
            .iter()
            .find(|(k, pca)| *k == key && pca.components.len() >= p)?;
        Some(Pca {
            mean: pca.mean.clone(),
            components: pca.components[..p].to_vec(),
            eigenvalues: pca.eigenvalues.clone(),
            total: pca.total,
        })
    }

    fn put(&self, opts: &CompressOptions, alignment: Alignment, pca: &Pca) {
        let key = Self::key(opts, alignment);
        let mut made = self.made.lock().unwrap_or_else(|e| e.into_inner());
        match made.iter_mut().find(|(k, _)| *k == key) {
            Some((_, known)) if known.components.len() >= pca.components.len() => {}
            Some((_, known)) => *known = pca.clone(),
            None => made.push((key, pca.clone())),
        }
    }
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
    rotation::check_bins(opts.angle_bins)?;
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
    let fineness = crate::model::coded_step_fineness(ds.integer_images());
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
            let (lo, hi) =
                crate::model::group_ranges(&coefficients_f32, p, sets, &pixel_cluster, k_clusters);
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
            basis_kind: crate::model::BasisKind::Pca,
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
    fn a_pfm_sample_gathered_from_the_files_fits_the_model_of_the_bands() {
        use crate::input::dataset::splitmix64;
        use crate::input::dataset::staged_tests::write_patterned_set;
        use crate::input::imageio::{RgbImage, WriteOptions, write_rgb};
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
            components: 4,
            color: ColorBasis::Joint,
            alignment: Alignment::None,
            quantization: Quantization::U8,
            clusters: 3,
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
