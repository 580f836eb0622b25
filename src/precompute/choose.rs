//! Choices made by cross-validation on the user's own data, within a
//! budget of real file bytes.
//!
//! A model has settings no single default gets right on every dataset
//! (measured: alignment wins on grid-lit renders and loses on interpolated
//! domes at high P; encoded-value interpolation wins on most 8-bit
//! photographs and loses on linearly rendered sets). [`choose`] lets the
//! data decide: the candidates whose file fits the byte budget
//! ([`Candidate::file_bytes_per_pixel`]: header, side information, planes)
//! are each fitted on all but one fold of the lights and scored at the
//! held-out lights, in the data's own encoding (8-bit codes for 8-bit
//! photographs, linear values otherwise), on a pixel sample, each also
//! with its first P′ components only (nested fits); among those within
//! noise of the best the one with the fewest bytes is fitted on all
//! lights by the caller. A coded model's P′ and plane quality are then
//! chosen on that fit's own planes by [`rate_distortion`], which codes it
//! and bounds its real file by the budget.

use crate::input::dataset::Dataset;
use crate::model::grid::HemisphereGrid;
use crate::model::{Alignment, ColorBasis, MapImages, Model, Quantization};
use crate::model::{Interpolation, InterpolationSpace};
use crate::precompute::compress::{
    CompressOptions, DEFAULT_PLANE_QUALITY, GivenSettings, Made, ModelSettings, Pass2Rows,
    SharedBases, TileSummary, compress_rows, compress_sharing,
};
use crate::progress::{Progress, Silent};
use crate::synthesis::light::LightMap;
use crate::synthesis::relight::Relighter;
use crate::{Error, Result};
use rayon::prelude::*;

/// One set of settings scored by [`choose`]: a model's settings, its
/// alignment never `Auto`, its interpolation `Auto` for direct on grid
/// lights and the spline else, its clusters those of the final fit (K > 1
/// stores a 2-byte cluster id a pixel; the scoring fits have one).
pub type Candidate = ModelSettings;

impl Candidate {
    /// The model file's bytes a pixel, estimated for an image of `pixels`
    /// pixels on a grid of `cells` cells: the header, the side information
    /// (K means and K·P components of `cells` values per colour plane, f16
    /// in a coded model, f32 else; the grid's tables), and per pixel 3·P
    /// coefficients (P for joint colour) with the angle bin when aligned
    /// and the cluster id when clustered. A coded model's planes take
    /// [`PLANE_BYTES`] a pixel each and its maps [`CODED_ANGLE_BYTES`] and
    /// [`CODED_CLUSTER_BYTES`] (measured; the chooser then measures the
    /// real bytes of the final model's planes). Exact but for the header
    /// for the raw storages.
    pub fn file_bytes_per_pixel(&self, pixels: usize, cells: usize) -> f64 {
        self.file_bytes_per_pixel_with(pixels, cells, PLANE_BYTES)
    }

    /// [`Candidate::file_bytes_per_pixel`] with an unaligned coded plane
    /// taking `plane_bytes` a pixel (see [`DENSE_PLANE_BYTES`]).
    pub fn file_bytes_per_pixel_with(&self, pixels: usize, cells: usize, plane_bytes: f64) -> f64 {
        let pixels = pixels.max(1) as f64;
        let coded = self.quantization == Quantization::Webp;
        let d = (cells * self.color.planes()) as f64;
        let side_value = if coded { 2.0 } else { 4.0 };
        let k = self.clusters.max(1) as f64;
        let side = k * (self.components as f64 + 1.0) * d * side_value
            + k * self.components as f64 * 8.0
            + cells as f64 * 17.0;
        let aligned = self.alignment == Alignment::MajorAxis;
        let per_pixel = if coded {
            self.color.sets() as f64
                * self.components as f64
                * if aligned {
                    ALIGNED_PLANE_BYTES
                } else {
                    plane_bytes
                }
                + if aligned { CODED_ANGLE_BYTES } else { 0.0 }
                + if self.clusters > 1 {
                    CODED_CLUSTER_BYTES
                } else {
                    0.0
                }
        } else {
            (self.color.sets() * self.components * self.quantization.bytes()) as f64
                + if aligned { ANGLE_BIN_BYTES as f64 } else { 0.0 }
                + if self.clusters > 1 {
                    CLUSTER_ID_BYTES as f64
                } else {
                    0.0
                }
        };
        (HEADER_BYTES + side) / pixels + per_pixel
    }

    /// A short text, e.g. `joint, major-axis, encoded, u8, P = 25` (and
    /// the interpolation when it is not the default spline).
    pub fn describe(&self) -> String {
        let interp = match self.interpolation {
            Interpolation::Auto => String::new(),
            m => format!(", {}", m.name()),
        };
        format!(
            "{}, {}, {}, {}, P = {}{interp}",
            self.color.name(),
            self.alignment.name(),
            self.interpolation_space.name(),
            self.quantization.name(),
            self.components
        )
    }
}

/// What may vary, and the budget.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Space {
    /// Bytes per pixel of the model file at most (the whole file over the
    /// pixels).
    pub budget: f64,
    /// The settings the user gave; those left `None` vary: alignment
    /// (`Some(Auto)` too), interpolation space (only for irregular lights),
    /// colour basis, and P (the most the budget allows). Storage left
    /// `None` is a coded model ([`Quantization::Webp`]). Interpolation,
    /// clusters and plane quality are the fit's (`base`'s settings, the
    /// given ones or their defaults).
    pub given: GivenSettings,
}

/// A candidate's cross-validation score.
#[derive(Debug, Clone, PartialEq)]
pub struct Scored {
    /// The settings.
    pub candidate: Candidate,
    /// Estimated file bytes a pixel ([`Candidate::file_bytes_per_pixel`]).
    pub bytes_per_pixel: f64,
    /// PSNR in dB over all held-out lights of all folds (MSE pooled).
    pub psnr_db: f64,
    /// Per fold, PSNR in dB.
    pub folds_db: Vec<f64>,
    /// The same fits scored with their first P′ components only (the
    /// PCA's components are nested), for the P′ of [`nested_components`]
    /// up to P: (P′, pooled PSNR, per-fold PSNR).
    pub nested: Vec<(usize, f64, Vec<f64>)>,
}

/// The outcome of [`choose`].
#[derive(Debug, Clone, PartialEq)]
pub struct Choice {
    /// The chosen candidate (see [`Choice::scored`]).
    pub best: Candidate,
    /// Every candidate scored: the chosen first (the best, or one scored
    /// earlier within one standard error of it), then by score.
    pub scored: Vec<Scored>,
    /// Number of folds.
    pub folds: usize,
    /// Pixels scored.
    pub pixels: usize,
    /// Whether scores are on 8-bit codes (else linear values).
    pub eight_bit: bool,
    /// The peak value of the scores' PSNR (255 for codes).
    pub peak: f64,
    /// Whether 8-bit codes are sRGB (else linear).
    pub srgb: bool,
}

/// Bytes a pixel's angle bin takes in an aligned model (u16).
const ANGLE_BIN_BYTES: usize = 2;
/// Bytes a pixel's cluster id takes in a clustered model (u16).
const CLUSTER_ID_BYTES: usize = 2;
/// A coded plane's bytes a pixel assumed before the final model's planes
/// are coded: measured 0.029 on the shared POV-Ray dome (joint, P = 60,
/// WebP q90: 0.86 B/px of planes for 60 planes, 0.02–0.05 on other
/// captures); the chooser then measures each plane.
pub const PLANE_BYTES: f64 = 0.03;
/// A coded plane's bytes a pixel assumed for a dense set (lights on every
/// cell, float images relit under skies: the chooser takes quality 100
/// and many components there, whose planes hold more detail), measured on
/// the HDR spheres at quality 100 (fineness 8): 0.12 a plane at P = 200,
/// 0.11 at 300, 0.10 at 500.
pub const DENSE_PLANE_BYTES: f64 = 0.11;
/// The most components a coded candidate of a dense set is fitted with
/// (joint colour): on the HDR spheres, eq. 17 under the skies (q100, one
/// cluster) 52.6 dB at P = 200, 54.4 at 300, 55.2 at 400, 55.4 at 500.
pub const DENSE_MAX_COMPONENTS: usize = 500;
/// A coded plane's bytes a pixel in an aligned model: its coefficients
/// change with each pixel's angle, so the planes code less well (measured
/// on the shared dome, per-channel P = 8 at quality 85: 0.077 B/px a plane).
pub const ALIGNED_PLANE_BYTES: f64 = 0.08;
/// A coded model's angle-bin map (16-bit PNG) a pixel, measured on the
/// shared dome: 1.1 B/px (angles vary from pixel to pixel).
pub const CODED_ANGLE_BYTES: f64 = 1.1;
/// A coded model's cluster map (8-bit PNG) a pixel, measured: 0.05–0.15.
pub const CODED_CLUSTER_BYTES: f64 = 0.15;
/// The header's bytes, estimated (metadata with the choice's scores).
const HEADER_BYTES: f64 = 8192.0;
/// The most components a coded candidate is fitted with (joint colour;
/// per channel a third): on the shared dome held-out PSNR gains 0.05 dB
/// from 60 to 100 components.
pub const CODED_MAX_COMPONENTS: usize = 60;
/// The most components of a coded candidate on images of more than
/// [`CODED_LARGE_PIXELS`]: the projection's time grows with P (25 was the
/// default before coded models), and held-out PSNR gains little past it
/// on real captures (P = 12 37.74, P = 25 37.73 dB on one).
pub const CODED_MAX_COMPONENTS_LARGE: usize = 30;
/// Pixels above which [`CODED_MAX_COMPONENTS_LARGE`] applies.
pub const CODED_LARGE_PIXELS: usize = 1 << 21;
/// Fewest lights for cross-validation (each fold holds out a fifth).
pub const MIN_LIGHTS: usize = 10;
/// Folds over the lights (light i is held out in fold i mod FOLDS).
pub const FOLDS: usize = 5;
/// Angle bins of the aligned scoring fits at most (5° steps).
pub const CV_ANGLE_BINS: usize = 72;
/// Pixels scored at most.
pub const SAMPLE_PIXELS: usize = 4096;

/// The most components P whose model file fits `budget` bytes per pixel
/// ([`Candidate::file_bytes_per_pixel`]) with `storage` and `color`,
/// leaving room for the angle bin unless `alignment` is `None` (`Auto` may
/// align); at most the vector length (cells, or 3 × cells for joint
/// colour), and for a coded model [`CODED_MAX_COMPONENTS`] (a third per
/// channel), or for a coded model of a dense set (`dense`: lights on every
/// cell) [`DENSE_MAX_COMPONENTS`] with planes of [`DENSE_PLANE_BYTES`].
/// 0 when none fits.
fn components_within(
    budget: f64,
    storage: Quantization,
    alignment: Alignment,
    color: ColorBasis,
    (pixels, cells): (usize, usize),
    clusters: usize,
    dense: bool,
) -> usize {
    let coded = storage == Quantization::Webp;
    let plane_bytes = if coded && dense {
        DENSE_PLANE_BYTES
    } else {
        PLANE_BYTES
    };
    let most = if coded {
        let cap = if dense {
            DENSE_MAX_COMPONENTS
        } else if pixels > CODED_LARGE_PIXELS {
            CODED_MAX_COMPONENTS_LARGE
        } else {
            CODED_MAX_COMPONENTS
        };
        (cap / color.sets()).min(cells * color.planes())
    } else {
        cells * color.planes()
    };
    let alignment = if alignment == Alignment::None {
        Alignment::None
    } else {
        Alignment::MajorAxis
    };
    let fits = |components: usize| {
        Candidate {
            alignment,
            interpolation_space: InterpolationSpace::Linear,
            quantization: storage,
            components,
            color,
            interpolation: Interpolation::Auto,
            clusters,
            plane_quality: DEFAULT_PLANE_QUALITY,
        }
        .file_bytes_per_pixel_with(pixels, cells, plane_bytes)
            <= budget
    };
    // The bytes grow with P: the largest that fits, by bisection.
    let (mut lo, mut hi) = (0usize, most);
    while lo < hi {
        let mid = (lo + hi).div_ceil(2);
        if fits(mid) {
            lo = mid;
        } else {
            hi = mid - 1;
        }
    }
    lo
}

/// The numbers of components P′ ≤ `p` whose nested fits are scored: every
/// P′ up to 8, then steps of about an eighth.
pub fn nested_components(p: usize) -> Vec<usize> {
    let mut out = Vec::new();
    let mut k = 1;
    while k < p {
        out.push(k);
        k = if k < 8 { k + 1 } else { k + k.div_ceil(8) };
    }
    out.push(p);
    out
}

/// Whether `ds` is a dense set: a light on the centre of every cell of a
/// grid of `cells` cells (relit under skies; see [`rate_distortion`]).
fn dense_set(ds: &Dataset, cells: usize) -> bool {
    ds.grid_match()
        .is_some_and(|g| g.cells == cells && g.cells_covered == g.cells)
}

/// Whether every cell of `base`'s grid has a light on its centre (the
/// lights are not interpolated then).
fn lights_on_grid(ds: &Dataset, base: &CompressOptions) -> bool {
    ds.grid_match()
        .is_some_and(|g| g.q == base.q && g.cells_covered == g.cells)
}

/// The candidates of `space` for `ds` on the grid of `base`: every
/// combination of the free settings, each with the most components the
/// budget allows (at most the grid's cells). Empty when none fits.
pub fn candidates(ds: &Dataset, base: &CompressOptions, space: &Space) -> Result<Vec<Candidate>> {
    let cells = HemisphereGrid::new(base.q, base.projection)?.len();
    let on_grid = lights_on_grid(ds, base);
    let alignments = match space.given.alignment {
        // Inside clusters alignment was measured to gain nothing held-out
        // (16 clusters, joint u8 at 27 B/px: 25.43 against 25.44 dB on the
        // tabletop dome, 34.50 against 34.49 on the relief coin) while it
        // costs 2 B/px and multiplies the eigen-numbers of a frame by the
        // angle bins in use (per cluster): clustered defaults are unaligned.
        Some(Alignment::Auto) | None if base.settings.clusters > 1 => vec![Alignment::None],
        // A coded model is unaligned unless asked: the angle map costs
        // about 1.1 B/px and the rotated planes code 2.5× larger; on the
        // shared POV-Ray dome at 4 B/px the folds preferred per-channel
        // aligned P = 11 (20.13 against 19.95 dB on the sample), which held
        // out scored 21.39 dB coded against 22.19 for joint unaligned.
        Some(Alignment::Auto) | None
            if space.given.quantization.unwrap_or(Quantization::Webp) == Quantization::Webp =>
        {
            vec![Alignment::None]
        }
        Some(Alignment::Auto) | None => vec![Alignment::None, Alignment::MajorAxis],
        Some(a) => vec![a],
    };
    let spaces = match space.given.interpolation_space {
        Some(s) => vec![s],
        // Lights on every cell centre are not interpolated.
        None if on_grid => vec![InterpolationSpace::Linear],
        None => vec![InterpolationSpace::Linear, InterpolationSpace::Encoded],
    };
    let storages = match space.given.quantization {
        Some(q) => vec![q],
        None => vec![Quantization::Webp],
    };
    let pixels = ds.width * ds.height;
    let colors = match space.given.color {
        Some(c) => vec![c],
        // A coded model is joint colour unless asked: its three planes a
        // component code each about as large as a joint plane, and on the
        // shared POV-Ray dome at 3.35 B/px the folds' pick by estimated
        // bytes, per-channel P = 13, held out 21.68 dB at 3.28 B/px
        // against joint P = 17's 21.88 at 1.83.
        None if space.given.quantization.unwrap_or(Quantization::Webp) == Quantization::Webp => {
            vec![ColorBasis::Joint]
        }
        None => vec![ColorBasis::Joint, ColorBasis::PerChannel],
    };
    let mut out = Vec::new();
    for &color in &colors {
        for &alignment in &alignments {
            for &interpolation_space in &spaces {
                for &quantization in &storages {
                    let components = space.given.components.unwrap_or_else(|| {
                        components_within(
                            space.budget,
                            quantization,
                            alignment,
                            color,
                            (pixels, cells),
                            base.settings.clusters,
                            on_grid,
                        )
                    });
                    let c = Candidate {
                        alignment,
                        interpolation_space,
                        quantization,
                        components,
                        color,
                        ..base.settings
                    };
                    // A P the user fixed is kept whatever the budget.
                    if components >= 1
                        && components <= cells * color.planes()
                        && (space.given.components.is_some()
                            || c.file_bytes_per_pixel(pixels, cells) <= space.budget)
                    {
                        out.push(c);
                    }
                }
            }
        }
    }
    Ok(out)
}

/// Scores every candidate of `space` by leave-lights-out cross-validation
/// on a pixel sample of `ds` and returns them, best first. `base` gives the
/// grid and the other settings. Errors: no candidate fits the budget, fewer
/// than [`MIN_LIGHTS`] lights, and any error reading or fitting.
pub fn choose(
    ds: &Dataset,
    base: &CompressOptions,
    space: &Space,
    progress: &dyn Progress,
) -> Result<Choice> {
    let list = candidates(ds, base, space)?;
    if list.is_empty() {
        return Err(no_model_fits(ds, base, space));
    }
    if ds.len() < MIN_LIGHTS {
        return Err(Error::Invalid(format!(
            "cross-validation needs at least {MIN_LIGHTS} lights; the dataset has {}",
            ds.len()
        )));
    }
    let eight_bit = ds.integer_images();
    let srgb = ds.integer_encoding == crate::image::Encoding::Srgb;
    progress.begin("sampling pixels for cross-validation", ds.len() as u64);
    let sample = ds.pixel_sample(SAMPLE_PIXELS, base.memory_budget, progress)?;
    progress.end();
    // Peak of the scores: 255 for codes, else the sample's largest value.
    let peak = if eight_bit {
        255.0
    } else {
        sample
            .in_memory
            .iter()
            .flatten()
            .flat_map(|img| img.iter())
            .fold(0.0f32, |m, &v| m.max(v)) as f64
    };
    let grid = HemisphereGrid::new(base.q, base.projection)?;
    let folds: Vec<(Vec<usize>, Vec<usize>)> = (0..FOLDS)
        .map(|f| {
            let (held, train): (Vec<usize>, Vec<usize>) =
                (0..ds.len()).partition(|i| i % FOLDS == f);
            (train, held)
        })
        .collect();
    let cv = CrossValidation {
        base,
        pixels: ds.width * ds.height,
        sample: &sample,
        grid: &grid,
        // Candidates that differ only in storage and P share a fold's basis.
        shared: (0..FOLDS).map(|_| SharedBases::default()).collect(),
        folds,
        eight_bit,
        srgb,
        peak,
        progress,
    };
    let score = |c: &Candidate| cv.score(c);
    // Irregular lights and the interpolation left to choose: the best of
    // the spline candidates is also tried with the smoothing spline and
    // with the 9-term HSH fit as the interpolant (two more candidates, not
    // every combination again).
    let try_hsh = base.settings.interpolation == Interpolation::Auto
        && ds.len() - ds.len().div_ceil(FOLDS)
            >= crate::model::rti::terms(crate::model::BasisKind::Hsh(2))
        && !lights_on_grid(ds, base);
    // In two stages when the storage is free: every other combination with
    // 8-bit codes first, then the best of them with the other storages (the
    // same bytes hold about twice as many 8-bit components; measured on the
    // tabletop dome, u8 beat f16 in all eight combinations by 0.2–0.9 dB),
    // so the cost grows with the other settings only.
    let staged = space.given.quantization.is_none()
        && list.iter().any(|c| c.quantization == Quantization::U8);
    let (first, second): (Vec<Candidate>, Vec<Candidate>) = list
        .iter()
        .partition(|c| !staged || c.quantization == Quantization::U8);
    let same_but_storage = |a: &Candidate, b: &Candidate| {
        (a.color, a.alignment, a.interpolation_space)
            == (b.color, b.alignment, b.interpolation_space)
    };
    let best_of = |scored: &[Scored]| {
        scored
            .iter()
            .max_by(|a, b| a.psnr_db.total_cmp(&b.psnr_db))
            .expect("at least one candidate")
            .candidate
    };
    let later = |best: &Candidate| second.iter().filter(|c| same_but_storage(c, best)).count();
    progress.begin(
        "cross-validating",
        ((first.len() + 2 * try_hsh as usize + staged as usize) * FOLDS) as u64,
    );
    let mut scored = Vec::with_capacity(first.len() + 2);
    for c in &first {
        scored.push(score(c)?);
    }
    let best = best_of(&scored);
    if staged && later(&best) == 0 {
        progress.advance(FOLDS as u64);
    }
    for c in second.iter().filter(|c| same_but_storage(c, &best)) {
        scored.push(score(c)?);
    }
    if try_hsh {
        // The interpolants on the candidate the rule would take (within
        // noise of the best, the fewest bytes), not merely the top score.
        let best = scored[fewest_bytes_within_noise(&scored)].candidate;
        for interpolation in [Interpolation::SmoothRbf, Interpolation::Hsh2] {
            scored.push(score(&Candidate {
                interpolation,
                ..best
            })?);
        }
    }
    progress.end();
    let chosen = fewest_bytes_within_noise(&scored);
    let first = scored.remove(chosen);
    scored.sort_by(|a, b| b.psnr_db.total_cmp(&a.psnr_db));
    scored.insert(0, first);
    Ok(Choice {
        best: scored[0].candidate,
        scored,
        folds: FOLDS,
        pixels: sample.width,
        eight_bit,
        peak,
        srgb,
    })
}

/// One cross-validation's setting: the pixel sample, its folds (train and
/// held-out lights) with the bases their fits share, and the scores' units.
struct CrossValidation<'a> {
    base: &'a CompressOptions,
    /// Pixels of the whole image (for the candidates' bytes).
    pixels: usize,
    sample: &'a Dataset,
    grid: &'a HemisphereGrid,
    folds: Vec<(Vec<usize>, Vec<usize>)>,
    shared: Vec<SharedBases>,
    eight_bit: bool,
    srgb: bool,
    peak: f64,
    progress: &'a dyn Progress,
}

impl CrossValidation<'_> {
    /// The options a candidate is fitted with on the sample.
    fn options(&self, c: &Candidate) -> CompressOptions {
        CompressOptions {
            settings: ModelSettings {
                // A coded model's coding error is measured on the final
                // model's planes (a sample of scattered pixels is no picture).
                quantization: if c.quantization == Quantization::Webp {
                    Quantization::F32
                } else {
                    c.quantization
                },
                // …and one basis: the sample's 4096 pixels are too few to fit a
                // basis per cluster as the whole image would (the clusters'
                // gain is measured on whole images, see `default_clusters`).
                clusters: 1,
                ..*c
            },
            // Scoring fits use at most CV_ANGLE_BINS bins: most of an aligned
            // fit's cost is per bin (projectors, rotated components).
            angle_bins: self.base.angle_bins.min(CV_ANGLE_BINS),
            // The maps projected: a fold fitted on a few thousand scattered
            // pixels would be checked on fewer (and the sample's projection
            // is cheap); the final fit folds where its check allows.
            fold: false,
            ..self.base.clone()
        }
    }

    /// Per fold, the squared error and count of each nested P′ of `ks`
    /// (the last is P itself) at the fold's held-out lights.
    fn fold_errors(
        &self,
        fold: usize,
        opts: &CompressOptions,
        ks: &[usize],
    ) -> Result<Vec<(f64, usize)>> {
        self.progress.checkpoint()?;
        let (train, held) = &self.folds[fold];
        let fit = self.sample.subset(train)?;
        let model = compress_sharing(&fit, opts, &Silent, Some(&self.shared[fold]))?;
        let relighter = Relighter::new(&model)?;
        let mut sums = vec![(0.0f64, 0usize); ks.len()];
        for &i in held {
            let mut map = LightMap::zero(self.grid.len());
            map.add_directional(self.grid, self.sample.lights[i].direction, [1.0; 3], 0.0);
            let truth = self.sample.read_image(i)?;
            for (sum, &k) in sums.iter_mut().zip(ks) {
                let img = relighter.render(&map, k)?;
                let (e, m) = squared_error(&truth.pixels, &img.pixels, self.eight_bit, self.srgb);
                sum.0 += e;
                sum.1 += m;
            }
        }
        self.progress.advance(1);
        Ok(sums)
    }

    /// A candidate's score: its held-out PSNR, per fold and pooled, at P
    /// and at each nested P′.
    fn score(&self, c: &Candidate) -> Result<Scored> {
        let opts = self.options(c);
        let psnr = |sse: f64, n: usize| crate::metrics::psnr_from(self.peak, sse / n.max(1) as f64);
        let ks = nested_components(c.components);
        // The folds in parallel: a fit of a few thousand pixels keeps few
        // threads busy. Their sums are added in fold order (deterministic).
        let per_fold = (0..self.folds.len())
            .into_par_iter()
            .map(|fold| self.fold_errors(fold, &opts, &ks))
            .collect::<Result<Vec<_>>>()?;
        let mut nested = Vec::with_capacity(ks.len());
        for (j, &k) in ks.iter().enumerate() {
            let (mut sse_all, mut n_all) = (0.0f64, 0usize);
            let mut folds_db = Vec::with_capacity(FOLDS);
            for sums in &per_fold {
                let (sse, n) = sums[j];
                folds_db.push(psnr(sse, n));
                sse_all += sse;
                n_all += n;
            }
            nested.push((k, psnr(sse_all, n_all), folds_db));
        }
        let (_, psnr_db, folds_db) = nested.last().cloned().expect("P ≥ 1");
        Ok(Scored {
            candidate: *c,
            bytes_per_pixel: c.file_bytes_per_pixel(self.pixels, self.grid.len()),
            psnr_db,
            folds_db,
            nested,
        })
    }
}

/// The error of a budget no candidate fits, with the smallest file a
/// model of one component takes.
fn no_model_fits(ds: &Dataset, base: &CompressOptions, space: &Space) -> Error {
    let cells = HemisphereGrid::new(base.q, base.projection).map_or(0, |g| g.len());
    let smallest = Candidate {
        alignment: Alignment::None,
        interpolation_space: InterpolationSpace::Linear,
        quantization: space.given.quantization.unwrap_or(Quantization::Webp),
        components: 1,
        color: ColorBasis::Joint,
        clusters: 1,
        ..base.settings
    }
    .file_bytes_per_pixel(ds.width * ds.height, cells);
    Error::Invalid(format!(
        "no model fits a budget of {} bytes per pixel for {}×{} pixels: the smallest \
         (one component, one cluster) needs about {smallest:.2}; give a larger budget",
        space.budget, ds.width, ds.height
    ))
}

/// Whether scores `a` are within noise of the better `b`: the mean of their
/// paired per-fold differences (b − a, dB) is at most `errors` standard
/// errors of that mean.
fn within_noise(b: &[f64], a: &[f64], errors: f64) -> bool {
    let d: Vec<f64> = b.iter().zip(a).map(|(x, y)| x - y).collect();
    let n = d.len() as f64;
    if n < 2.0 {
        return d.iter().all(|&x| x <= 0.0);
    }
    let mean = d.iter().sum::<f64>() / n;
    let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    mean <= errors * (var / n).sqrt()
}

/// The one-standard-error rule (Hastie, Tibshirani & Friedman, *The
/// Elements of Statistical Learning*, §7.10) with parsimony in bytes: of
/// the candidates whose fold scores are within one standard error of the
/// best's (the error of the mean of their paired per-fold differences),
/// the one whose file takes the fewest bytes; among equal bytes (within
/// 1 %) the better score. Differences smaller than the folds disagree by
/// are noise of a 4096-pixel sample, so they buy no bytes; but a rule that
/// prefers anything else among them is arbitrary: the rule before this
/// took the first candidate scored within the error (on one capture rbf,
/// where the folds ranked the smoothing spline first: −1.2 dB held out).
/// Returns an index.
fn fewest_bytes_within_noise(scored: &[Scored]) -> usize {
    let best = (0..scored.len())
        .max_by(|&a, &b| scored[a].psnr_db.total_cmp(&scored[b].psnr_db))
        .expect("at least one candidate");
    let b = &scored[best].folds_db;
    (0..scored.len())
        .filter(|&i| i == best || within_noise(b, &scored[i].folds_db, 1.0))
        .min_by(|&x, &y| {
            let (a, c) = (&scored[x], &scored[y]);
            if (a.bytes_per_pixel - c.bytes_per_pixel).abs()
                <= 0.01 * a.bytes_per_pixel.max(c.bytes_per_pixel)
            {
                c.psnr_db.total_cmp(&a.psnr_db)
            } else {
                a.bytes_per_pixel.total_cmp(&c.bytes_per_pixel)
            }
        })
        .unwrap_or(best)
}

/// Why [`settle`] did not cross-validate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Skipped {
    /// Every setting was given (one candidate).
    NothingToChoose,
    /// Choosing was turned off.
    Off,
    /// Fewer than [`MIN_LIGHTS`] lights.
    TooFewLights,
}

/// The settings `compress` uses for `ds`: those given in `space`, the rest
/// chosen by [`choose`] when `enabled` (and there is something to choose
/// and lights enough), else fixed defaults (joint colour, f16, alignment
/// `Auto`, linear interpolation) with P the most the budget allows. Returns the options
/// and either the choice or why there was none.
pub fn settle(
    ds: &Dataset,
    base: &CompressOptions,
    space: &Space,
    enabled: bool,
    progress: &dyn Progress,
) -> Result<(CompressOptions, std::result::Result<Choice, Skipped>)> {
    let list = candidates(ds, base, space)?;
    let mut opts = base.clone();
    let why = if list.len() <= 1 {
        Skipped::NothingToChoose
    } else if !enabled {
        Skipped::Off
    } else if ds.len() < MIN_LIGHTS {
        Skipped::TooFewLights
    } else {
        let c = choose(ds, base, space, progress)?;
        opts.settings = c.best;
        return Ok((opts, Ok(c)));
    };
    let storage = space.given.quantization.unwrap_or(Quantization::Webp);
    // Unaligned inside clusters (see `candidates`).
    let alignment = space.given.alignment.unwrap_or(
        if base.settings.clusters > 1 || storage == Quantization::Webp {
            Alignment::None
        } else {
            Alignment::Auto
        },
    );
    // Joint colour: at the same bytes it beat per-channel on every dataset
    // measured (bench/README.md), by 0.5–2 dB held-out on the RTI domes.
    let color = space.given.color.unwrap_or(ColorBasis::Joint);
    let components = match space.given.components {
        Some(p) => p,
        None => {
            let cells = HemisphereGrid::new(base.q, base.projection)?.len();
            components_within(
                space.budget,
                storage,
                alignment,
                color,
                (ds.width * ds.height, cells),
                base.settings.clusters,
                lights_on_grid(ds, base),
            )
            .max(1)
        }
    };
    opts.settings = ModelSettings {
        components,
        color,
        alignment,
        quantization: storage,
        interpolation_space: space.given.interpolation_space.unwrap_or_default(),
        ..base.settings
    };
    Ok((opts, Err(why)))
}

/// The choice as JSON (for `--json` and the model's `selection` metadata).
pub fn choice_json(c: &Choice, budget: f64) -> serde_json::Value {
    serde_json::json!({
        "budget_bytes_per_pixel": budget,
        "folds": c.folds,
        "pixels": c.pixels,
        "score": if c.eight_bit { "8-bit PSNR at held-out lights" } else { "PSNR at held-out lights" },
        "chosen": c.best.describe(),
        "candidates": c.scored.iter().map(|s| serde_json::json!({
            "settings": s.candidate.describe(),
            "color_basis": s.candidate.color.name(),
            "alignment": s.candidate.alignment.name(),
            "interpolation_space": s.candidate.interpolation_space.name(),
            "quantization": s.candidate.quantization.name(),
            "components": s.candidate.components,
            "interpolation": s.candidate.interpolation.name(),
            "estimated_bytes_per_pixel": s.bytes_per_pixel,
            "psnr_db": s.psnr_db,
            "folds_db": s.folds_db,
        })).collect::<Vec<_>>(),
    })
}

/// What a user asks of `compress`: the options in `base`, whose settings
/// are each `Some` to fix it or `None` to leave it to [`settle`] (and P's
/// plane quality to [`rate_distortion`]), and the choice's own terms. The
/// command line and the Python package both fill one, so that the same
/// request gives the same model byte for byte.
#[derive(Debug, Clone, PartialEq)]
pub struct Request {
    /// The options and the settings given.
    pub base: CompressOptions<GivenSettings>,
    /// Bits of a coded model's basis values (8 or 16), or `None` to choose
    /// them with P by [`rate_distortion`].
    pub basis_bits: Option<u8>,
    /// Bytes per pixel of the whole model file, or `None` for
    /// [`default_budget`].
    pub budget: Option<f64>,
    /// Whether to choose by cross-validation (else fixed defaults).
    pub choose: bool,
}

impl Default for Request {
    fn default() -> Self {
        Request {
            base: CompressOptions::default().with_settings(GivenSettings::default()),
            basis_bits: None,
            budget: None,
            choose: true,
        }
    }
}

/// What [`compress_request`] made.
#[derive(Debug, Clone)]
pub struct Compressed {
    /// The model, with the choice in its `selection` metadata.
    pub model: crate::model::Model,
    /// The choice, or why there was none.
    pub choice: std::result::Result<Choice, Skipped>,
    /// The budget in bytes per pixel it was made under.
    pub budget: f64,
    /// The coding chosen by [`rate_distortion`] (JSON), for coded models.
    pub coding: Option<serde_json::Value>,
    /// The settings it was fitted with.
    pub options: CompressOptions,
}

/// `compress` as a user asks for it: the dataset staged when it takes more
/// than one band ([`Dataset::staged`]), the budget and clusters defaulted,
/// the settings settled ([`settle`]), the model fitted on all lights and the
/// choice recorded in its `selection` metadata.
pub fn compress_request(
    ds: &Dataset,
    request: &Request,
    progress: &dyn Progress,
) -> Result<Compressed> {
    match compress_request_rows(ds, request, Pass2Rows::All, progress)? {
        RequestMade::Compressed(c) => Ok(*c),
        RequestMade::Tile(_) => Err(Error::Invalid(
            "a whole compression made a row tile instead of a model".into(),
        )),
    }
}

/// What [`compress_request_rows`] made: the compressed model, or a row tile.
#[derive(Debug)]
pub enum RequestMade {
    /// The model and its choice.
    Compressed(Box<Compressed>),
    /// A row tile's file ([`Pass2Rows::Tile`]).
    Tile(TileSummary),
}

/// [`compress_request`] with the final fit's pass 2 over the pixels `rows`
/// says ([`compress_rows`]): the settings are settled and the model fitted
/// as a whole compression does (the same in every process, deterministic),
/// then a row tile is written, or the model is assembled from the tiles.
pub fn compress_request_rows(
    ds: &Dataset,
    request: &Request,
    rows: Pass2Rows,
    progress: &dyn Progress,
) -> Result<RequestMade> {
    if let Some(b) = request.budget
        && !(b.is_finite() && b > 0.0 && b <= MAX_BUDGET as f64)
    {
        return Err(Error::parameter(
            "budget",
            b,
            format!("give bytes per pixel above 0, at most {MAX_BUDGET}"),
        ));
    }
    let given = request.base.settings;
    if let Some(q) = given.plane_quality
        && q > 100
    {
        return Err(Error::parameter("plane_quality", q, "give 0 to 100"));
    }
    if let Some(b) = request.basis_bits
        && !BASIS_BITS.contains(&b)
    {
        return Err(Error::parameter("basis_bits", b, "give 8 or 16"));
    }
    // Refused before the images are staged, not when the first fit starts.
    crate::model::rotation::check_bins(request.base.angle_bins)?;
    crate::precompute::basis::check_sample_pixels(
        "statistics_pixels",
        request.base.statistics_pixels,
    )?;
    // Images too big for one band are decoded once, not once per band and pass.
    let ds = ds.staged(request.base.memory_budget, progress)?;
    let cells = HemisphereGrid::new(request.base.q, request.base.projection)?.len();
    let budget = request
        .budget
        .unwrap_or_else(|| default_budget_for(&ds, cells, given.quantization));
    let coded = given.quantization.unwrap_or(Quantization::Webp) == Quantization::Webp;
    // The settings the fits start from; those not given are chosen by
    // `settle` (these values are the starting point, not the choice).
    let defaults = ModelSettings {
        components: 25,
        color: ColorBasis::default(),
        alignment: Alignment::Auto,
        quantization: Quantization::Webp,
        interpolation: Interpolation::Auto,
        interpolation_space: InterpolationSpace::default(),
        clusters: 1,
        plane_quality: DEFAULT_PLANE_QUALITY,
    };
    let base = request.base.clone().with_settings(ModelSettings {
        clusters: given
            .clusters
            .unwrap_or_else(|| default_clusters(&ds, budget, cells, coded)),
        ..given.unwrap_or(&defaults)
    });
    let space = Space { budget, given };
    if given.components.is_none() && candidates(&ds, &base, &space)?.is_empty() {
        return Err(no_model_fits(&ds, &base, &space));
    }
    let (mut options, choice) = settle(&ds, &base, &space, request.choose, progress)?;
    // The chosen fit's error at held-out lights bounds what a fitted fold
    // of its projection may add (`CompressOptions::expected_mse`).
    if let Ok(c) = &choice {
        options.expected_mse = c.scored.first().map(|s| db_to_mse(c.peak, s.psnr_db));
    }
    let selection = choice.as_ref().ok().map(|c| choice_json(c, budget));
    let mut coding = None;
    let model = if options.settings.quantization == Quantization::Webp {
        // The final fit's 8-bit codes, coded once P and the quality are
        // chosen on its own planes.
        let fit = CompressOptions {
            code_planes: false,
            ..options.clone()
        };
        let exact = match compress_rows(&ds, &fit, progress, None, rows)? {
            Made::Model(m) => *m,
            Made::Tile(t) => return Ok(RequestMade::Tile(t)),
        };
        // A P the user fixed without a budget: coded at the quality given
        // (or the default), whatever the bytes.
        let free = given.components.is_some() && request.budget.is_none();
        let (model, json) = rate_distortion(
            &ds,
            exact,
            choice.as_ref().ok(),
            selection,
            if free { f64::INFINITY } else { budget },
            if free {
                Some(given.plane_quality.unwrap_or(DEFAULT_PLANE_QUALITY))
            } else {
                given.plane_quality
            },
            if free {
                Some(request.basis_bits.unwrap_or(16))
            } else {
                request.basis_bits
            },
            given.components.is_some(),
            progress,
        )?;
        coding = Some(json);
        model
    } else {
        let mut model = match compress_rows(&ds, &options, progress, None, rows)? {
            Made::Model(m) => *m,
            Made::Tile(t) => return Ok(RequestMade::Tile(t)),
        };
        model.info.selection = selection.map(|s| s.to_string());
        within_budget(model, budget, given.components.is_some())?
    };
    Ok(RequestMade::Compressed(Box::new(Compressed {
        model,
        choice,
        budget,
        options,
        coding,
    })))
}

/// A raw (not coded) model cut to the most components whose file fits
/// `budget` bytes a pixel (the estimate it was fitted by leaves out the
/// header's exact size); a P the user fixed is kept.
fn within_budget(model: Model, budget: f64, fixed: bool) -> Result<Model> {
    let limit = budget * (model.info.width * model.info.height) as f64;
    let mut model = model;
    while !fixed && model.info.components > 1 && model.file_bytes()? as f64 > limit {
        let p = model.info.components - 1;
        model = model.truncated(p)?;
    }
    let real = model.file_bytes_per_pixel()?;
    if !fixed && real > budget {
        return Err(over_budget(
            budget,
            real,
            model.info.width,
            model.info.height,
        ));
    }
    Ok(model)
}

/// The error of a budget that even the smallest model (`real` bytes a
/// pixel) does not fit.
fn over_budget(budget: f64, real: f64, w: usize, h: usize) -> Error {
    Error::Invalid(format!(
        "no model fits a budget of {budget} bytes per pixel for {w}×{h} pixels: the smallest \
         made takes {real:.2} (its bases and header are shared by few pixels); give a larger \
         budget or fewer clusters"
    ))
}

/// Standard errors within which the rate–distortion chooser takes the
/// fewest bytes: half of one. The nested fits of one candidate differ by
/// less than whole candidates do, and their folds agree closely: with one
/// error, on the shared POV-Ray dome at 3.35 B/px, it took P′ = 17 (21.98
/// dB held out at 2.38 B/px) where P′ = 60 at quality 85 scores 22.20 dB at
/// 2.06 B/px.
pub const RD_ERRORS: f64 = 0.5;

/// WebP qualities the rate–distortion chooser tries.
pub const PLANE_QUALITIES: [u8; 4] = [50, 70, 85, 95];
/// WebP qualities the rate–distortion chooser tries on a dense set (float
/// images relit under skies, where quality 100 pays: on the HDR spheres at
/// P = 200 and the step of fineness 1, 49.5 dB eq. 17 at 13.8 B/px
/// against 48.5 at 10.1 for q95).
pub const DENSE_PLANE_QUALITIES: [u8; 4] = [70, 85, 95, 100];
/// Side of the crop whose planes are coded to measure rates and coding
/// errors (the whole image when smaller).
pub const RATE_CROP: usize = 512;
/// Side of the crop (at the centre of the rate crop) relit to measure
/// coding errors.
pub const ERROR_CROP: usize = 128;
/// Lights the coding error is measured under at most (spread over the
/// dataset's).
pub const CODING_LIGHTS: usize = 8;

/// Bits a coded model's basis values may take: 16 (f16) or 8 (a code with
/// an offset and scale per cluster and component). On the shared POV-Ray
/// dome at P = 60 the f16 basis is 0.82 of 3.33 B/px.
pub const BASIS_BITS: [u8; 2] = [16, 8];

/// The most an 8-bit basis may lower a (P′, quality)'s estimated PSNR, dB,
/// for the chooser to take it over f16: measured 0.001 dB on the shared
/// POV-Ray dome and 0.009 on the relief coin, for 10–11 % fewer bytes.
/// (The loss is the same in every fold, so the folds' spread cannot call
/// it noise; it is far below what they promise of the final fit: on the
/// RTI domes their scores and the held-out ones differ by 1–2 dB.)
pub const BASIS_8BIT_LOSS_DB: f64 = 0.02;

/// One (P′, quality, basis bits) the chooser measured.
#[derive(Debug, Clone, PartialEq)]
pub struct Coding {
    /// Components kept.
    pub components: usize,
    /// WebP quality.
    pub quality: u8,
    /// Bits of the basis values ([`BASIS_BITS`]).
    pub basis_bits: u8,
    /// Estimated file bytes a pixel.
    pub bytes_per_pixel: f64,
    /// Estimated PSNR (the held-out error of P′ plus the coding error).
    pub psnr_db: f64,
    /// Per fold, the same (empty without cross-validation).
    pub folds_db: Vec<f64>,
}

/// Chooses a coded model's components P′ ≤ P and its planes' WebP quality
/// by their real bytes and errors, and codes it. `exact` is the final fit
/// with 8-bit codes not yet coded. For each quality of [`PLANE_QUALITIES`]
/// (or the one given) the planes of a crop of at most [`RATE_CROP`]²
/// pixels at the image's centre are coded: their bytes, scaled to the
/// image, give each plane's rate (exact when the crop is the image), and
/// relighting the crop from exact and decoded codes under up to
/// [`CODING_LIGHTS`] of the dataset's lights gives the coding error of
/// each P′ (in the scores' own units: 8-bit codes, or linear values). The
/// error of a (P′, quality) is the held-out error of P′ measured by
/// cross-validation (the nested fits of `choice`'s chosen candidate) plus
/// that coding error (independent errors add), and its bytes are the side
/// information of P′ (exact) plus its planes' rates. Each (P′, quality)
/// takes 8-bit bases where their error (measured on the same crop and
/// lights, added likewise) costs at most [`BASIS_8BIT_LOSS_DB`], else f16
/// (f16 without cross-validation; `basis_bits` fixes them). Within the budget the
/// best is found, then among those within one standard error of it (paired
/// fold differences) the one with the fewest bytes. Without cross-
/// validation, the most components the budget allows at the best quality.
/// The coded model is then checked against the budget in real bytes and
/// stepped down (quality, then P′) while it is over, unless P was fixed.
/// The model's `selection` metadata is `selection` (the choice's JSON)
/// with the coding chosen added (`coding`), set before its bytes are
/// counted. Returns the coded model and the measurements as JSON (every
/// option measured, which the metadata leaves out).
#[allow(clippy::too_many_arguments)]
pub fn rate_distortion(
    ds: &Dataset,
    exact: Model,
    choice: Option<&Choice>,
    selection: Option<serde_json::Value>,
    budget: f64,
    quality: Option<u8>,
    basis_bits: Option<u8>,
    fixed_components: bool,
    progress: &dyn Progress,
) -> Result<(Model, serde_json::Value)> {
    let p = exact.info.components;
    let grid = exact.grid()?;
    // A dense set (lights on every cell centre) is relit under skies and
    // probes, which a held-out light's error does not measure (it saturates
    // at a few components where the skies' error keeps falling): there the
    // error of each (P′, quality) is measured against the fit at all its P
    // under the built-in skies and the lights, truncation and coding
    // together.
    let dense = dense_set(ds, grid.len());
    let qualities: Vec<u8> = match quality {
        Some(q) => vec![q],
        None if dense => DENSE_PLANE_QUALITIES.to_vec(),
        None => PLANE_QUALITIES.to_vec(),
    };
    let ks: Vec<usize> = if fixed_components {
        vec![p]
    } else {
        nested_components(p)
    };
    let bits: Vec<u8> = match basis_bits {
        Some(b) => vec![b],
        None => BASIS_BITS.to_vec(),
    };
    // (The references relit by Measurements::new are part of the stage: at
    // 12 Mpx 2 s that no timing line counted.)
    progress.begin("choosing P and the plane quality", qualities.len() as u64);
    let m = Measurements::new(ds, &exact, choice, &ks, dense, &grid)?;
    let basis_mse = m.basis_errors(&ks, &bits)?;
    let (rates, coding_mse, whole) = m.plane_rates(&ks, &qualities, progress)?;
    // The maps' PNG images, coded once for every file counted (at 12 Mpx
    // some 0.2 s each, for each P′ and basis precision).
    let maps = m.shell.map_images()?;
    let side: Vec<Vec<f64>> = bits
        .iter()
        .map(|&b| {
            ks.iter()
                .map(|&k| side_bytes(&m.shell, k, b, &maps))
                .collect::<Result<_>>()
        })
        .collect::<Result<_>>()?;
    progress.end();
    // The held-out error of each P′ (per fold), from the chosen candidate's
    // nested fits (not for a dense set, see above).
    let nested = choice.filter(|_| !dense).and_then(|c| {
        c.scored
            .iter()
            .find(|s| s.candidate == c.best)
            .map(|s| s.nested.clone())
    });
    let peak = m.peak;
    let heldout = |k: usize| -> Option<(f64, Vec<f64>)> {
        let n = nested.as_ref()?;
        let (_, db, folds) = n.iter().find(|(kk, _, _)| *kk == k)?;
        Some((
            db_to_mse(peak, *db),
            folds.iter().map(|&f| db_to_mse(peak, f)).collect(),
        ))
    };
    let pixels = (exact.info.width * exact.info.height) as f64;
    let sets = exact.info.color.sets();
    let mut options = Vec::new();
    for (qi, &q) in qualities.iter().enumerate() {
        for (j, &k) in ks.iter().enumerate() {
            for (bi, &b) in bits.iter().enumerate() {
                // Planes of set s, component c are at s·P + c.
                let planes: f64 = (0..sets)
                    .flat_map(|s| (0..k).map(move |c| s * p + c))
                    .map(|i| rates[qi][i])
                    .sum();
                let bytes = (side[bi][j] + planes) / pixels;
                let code = coding_mse[qi][j] + if b == 8 { basis_mse[j] } else { 0.0 };
                let (psnr_db, folds_db) = match heldout(k) {
                    Some((mse, folds)) => (
                        crate::metrics::psnr_from(peak, mse + code),
                        folds
                            .iter()
                            .map(|&f| crate::metrics::psnr_from(peak, f + code))
                            .collect(),
                    ),
                    None if dense => (crate::metrics::psnr_from(peak, code), Vec::new()),
                    // Without held-out scores: the most components, then the
                    // best quality, that fit.
                    None => (k as f64 + q as f64 / 1000.0, Vec::new()),
                };
                options.push(Coding {
                    components: k,
                    quality: q,
                    basis_bits: b,
                    bytes_per_pixel: bytes,
                    psnr_db,
                    folds_db,
                });
            }
        }
    }
    // Each (P′, quality) with one basis precision: 8 bits where they cost
    // at most BASIS_8BIT_LOSS_DB (options come in twins, 16 then 8 bits);
    // f16 where nothing was scored (no cross-validation).
    if bits.len() == 2 {
        let scored = dense || nested.is_some();
        options = options
            .chunks_exact(2)
            .map(|t| {
                if scored && t[0].psnr_db - t[1].psnr_db <= BASIS_8BIT_LOSS_DB {
                    t[1].clone()
                } else {
                    t[0].clone()
                }
            })
            .collect();
    }
    let fix = (fixed_components, quality.is_some());
    // Coding every plane of the whole image is a stage of its own (on an
    // 80 Mpx dome some 170 s, as long as the projection).
    progress.begin("coding planes", 1);
    let coded = Coded {
        qualities: &qualities,
        whole: &whole,
        maps: &maps,
    };
    let (model, chosen, real) =
        code_within_budget(exact, &options, selection, budget, fix, &coded)?;
    progress.advance(1);
    progress.end();
    let (cw, ch) = (m.crop.info.width, m.crop.info.height);
    let json = serde_json::json!({
        "components": chosen.components,
        "plane_quality": chosen.quality,
        "basis_bits": chosen.basis_bits,
        "estimated_psnr_db": chosen.psnr_db,
        "estimated_bytes_per_pixel": chosen.bytes_per_pixel,
        "file_bytes_per_pixel": real,
        "rate_crop": [cw, ch],
        "options": options.iter().map(|o| serde_json::json!({
            "components": o.components,
            "plane_quality": o.quality,
            "basis_bits": o.basis_bits,
            "bytes_per_pixel": o.bytes_per_pixel,
            "psnr_db": o.psnr_db,
        })).collect::<Vec<_>>(),
    });
    Ok((model, json))
}

/// What [`rate_distortion`] measures its codings on: the rate crop, the
/// error crop within it, the lights (and skies) relit, the exact fit's
/// relit references, and the side information's shell.
struct Measurements {
    /// The rate crop, its share of the image, and the error crop at its centre.
    crop: Model,
    scale: f64,
    error_at: (usize, usize, usize, usize),
    small: Model,
    maps: Vec<LightMap>,
    /// The exact error crop relit per P′ of the chooser's (one, at all P,
    /// for a dense set).
    references: Vec<Vec<crate::image::RgbImage>>,
    dense: bool,
    /// The scores' units: 8-bit codes (in sRGB or linear) or linear values.
    eight_bit: bool,
    srgb: bool,
    peak: f64,
    /// The model's file without its values (a coded file holds no
    /// coefficients: no second copy of every pixel's codes).
    shell: Model,
}

impl Measurements {
    fn new(
        ds: &Dataset,
        exact: &Model,
        choice: Option<&Choice>,
        ks: &[usize],
        dense: bool,
        grid: &HemisphereGrid,
    ) -> Result<Measurements> {
        let (w, h) = (exact.info.width, exact.info.height);
        let p = exact.info.components;
        let (cw, ch) = (w.min(RATE_CROP), h.min(RATE_CROP));
        let crop = exact.crop((w - cw) / 2, (h - ch) / 2, cw, ch)?;
        let scale = (w * h) as f64 / (cw * ch) as f64;
        let (ew, eh) = (cw.min(ERROR_CROP), ch.min(ERROR_CROP));
        let error_at = ((cw - ew) / 2, (ch - eh) / 2, ew, eh);
        let small = crop.crop(error_at.0, error_at.1, ew, eh)?;
        let (eight_bit, srgb, peak) = match choice {
            Some(c) => (c.eight_bit, c.srgb, c.peak),
            None => (
                ds.integer_images(),
                ds.integer_encoding == crate::image::Encoding::Srgb,
                255.0,
            ),
        };
        // The lights the coding error is measured under.
        let step = ds.len().div_ceil(CODING_LIGHTS).max(1);
        let mut maps: Vec<LightMap> = ds
            .lights
            .iter()
            .step_by(step)
            .map(|l| {
                let mut m = LightMap::zero(grid.len());
                m.add_directional(grid, l.direction, [1.0; 3], 0.0);
                m
            })
            .collect();
        if dense {
            maps.extend(
                crate::synthesis::light::sky::built_in_skies().map(|(_, params)| {
                    LightMap::from_sky(grid, &crate::synthesis::light::sky::Sky::new(params), 0.0)
                }),
            );
        }
        let exact_relighter = Relighter::new(&small)?;
        // Dense: one reference, the fit with all its components.
        let reference_ks = if dense { vec![p] } else { ks.to_vec() };
        let references = reference_ks
            .iter()
            .map(|&k| maps.iter().map(|m| exact_relighter.render(m, k)).collect())
            .collect::<Result<_>>()?;
        Ok(Measurements {
            crop,
            scale,
            error_at,
            small,
            maps,
            references,
            dense,
            eight_bit,
            srgb,
            peak,
            shell: exact.without_values(),
        })
    }

    /// The squared error of `a` against `b` summed over `maps`, and the
    /// values counted.
    fn relit_error(&self, a: &Relighter, b: &Relighter, k: usize) -> Result<f64> {
        let (mut sse, mut n) = (0.0f64, 0usize);
        for m in &self.maps {
            let x = a.render(m, k)?;
            let y = b.render(m, k)?;
            sse += coding_error(&x.pixels, &y.pixels, self.eight_bit, self.srgb);
            n += x.pixels.len();
        }
        Ok(sse / n.max(1) as f64)
    }

    /// The error 8-bit basis values add to each P′ of `ks` (against f16
    /// ones, the codes exact): independent of the planes' coding, so the
    /// two add. Zero where `bits` has no 8.
    fn basis_errors(&self, ks: &[usize], bits: &[u8]) -> Result<Vec<f64>> {
        if !bits.contains(&8) {
            return Ok(vec![0.0; ks.len()]);
        }
        let row = self.small.basis_row();
        let mut half = self.small.clone();
        half.basis
            .iter_mut()
            .for_each(|v| *v = half::f16::from_f32(*v).to_f32());
        let mut eight = half.clone();
        crate::model::round_basis_8bit(&mut eight.basis, row);
        let (half, eight) = (Relighter::new(&half)?, Relighter::new(&eight)?);
        ks.iter()
            .map(|&k| self.relit_error(&half, &eight, k))
            .collect()
    }

    /// Per quality: each plane's bytes (scaled to the image) and the coding
    /// error of each P′ of `ks`; and where the crop is the whole image, its
    /// coded planes (the final model's at that quality: not coded again).
    #[allow(clippy::type_complexity)]
    fn plane_rates(
        &self,
        ks: &[usize],
        qualities: &[u8],
        progress: &dyn Progress,
    ) -> Result<(Vec<Vec<f64>>, Vec<Vec<f64>>, Vec<Vec<Vec<u8>>>)> {
        let mut rates: Vec<Vec<f64>> = Vec::with_capacity(qualities.len());
        let mut coding_mse: Vec<Vec<f64>> = Vec::with_capacity(qualities.len());
        let whole_image = (self.crop.info.width, self.crop.info.height)
            == (self.shell.info.width, self.shell.info.height);
        let mut whole = Vec::new();
        let (x, y, ew, eh) = self.error_at;
        // The crop coded as the whole image's planes will be (a big image's
        // at a faster effort, with more bytes).
        let method =
            crate::model::plane_coding::plane_method(self.shell.info.width, self.shell.info.height);
        for &q in qualities {
            progress.checkpoint()?;
            let mut coded = self.crop.clone();
            let images = coded.encode_planes_at(q, method)?;
            coded.set_coded_planes(q, images)?;
            let images = coded.coded.take().expect("coded").images;
            rates.push(images.iter().map(|i| i.len() as f64 * self.scale).collect());
            if whole_image {
                whole.push(images);
            }
            let relighter = Relighter::new(&coded.crop(x, y, ew, eh)?)?;
            let mut per_k = Vec::with_capacity(ks.len());
            for (j, &k) in ks.iter().enumerate() {
                let (mut sse, mut n) = (0.0f64, 0usize);
                let reference = &self.references[if self.dense { 0 } else { j }];
                for (m, reference) in self.maps.iter().zip(reference) {
                    let img = relighter.render(m, k)?;
                    sse += coding_error(&reference.pixels, &img.pixels, self.eight_bit, self.srgb);
                    n += img.pixels.len();
                }
                per_k.push(sse / n.max(1) as f64);
            }
            coding_mse.push(per_k);
            progress.advance(1);
        }
        Ok((rates, coding_mse, whole))
    }
}

/// The side information's bytes of a coded model of `k` components with
/// `bits`-bit bases: the file of `shell` (the model without its values)
/// truncated to `k`, with its planes left out (exact but for the planes'
/// offsets).
fn side_bytes(shell: &Model, k: usize, bits: u8, maps: &MapImages) -> Result<f64> {
    let info = &shell.info;
    let mut m = if k == info.components {
        shell.clone()
    } else {
        shell.truncated(k)?
    };
    let tile = crate::model::plane_coding::plane_tile(info.width, info.height);
    let tiles = crate::model::plane_coding::tiles(info.width, info.height, tile);
    let planes = info.color.sets() * k * tiles.len();
    let basis_8bit =
        (bits == 8).then(|| crate::model::basis_8bit_parameters(&m.basis, m.basis_row()));
    m.coded = Some(crate::model::CodedPlanes {
        quality: 100,
        tile,
        images: vec![Vec::new(); planes],
        basis_8bit,
    });
    // The side information a coded file holds.
    Ok(m.file_bytes_with(maps)? as f64 + 16.0 * planes as f64)
}

/// The best of `options` within `limit` bytes a pixel, then among those
/// within noise of it (paired fold differences) the fewest bytes.
fn pick_coding(options: &[Coding], limit: f64) -> Option<Coding> {
    let fit: Vec<&Coding> = options
        .iter()
        .filter(|o| o.bytes_per_pixel <= limit)
        .collect();
    let best = fit.iter().max_by(|a, b| a.psnr_db.total_cmp(&b.psnr_db))?;
    if best.folds_db.is_empty() {
        return Some((*best).clone());
    }
    fit.iter()
        .filter(|o| within_noise(&best.folds_db, &o.folds_db, RD_ERRORS))
        .min_by(|a, b| a.bytes_per_pixel.total_cmp(&b.bytes_per_pixel))
        .map(|o| (*o).clone())
}

/// What the chooser coded before the final coding: the maps' images, and
/// where its rate crop was the whole image, the planes of all P at each of
/// `qualities` (`whole`, empty otherwise).
struct Coded<'a> {
    qualities: &'a [u8],
    whole: &'a [Vec<Vec<u8>>],
    maps: &'a MapImages,
}

impl Coded<'_> {
    /// The coded planes of `model` (the fit's first `k` components, out of
    /// `p`) at `quality`: those the chooser coded of the whole image where
    /// it did (the same codes, the same coder: the same bytes), else coded.
    fn planes(&self, model: &Model, p: usize, quality: u8) -> Result<Vec<Vec<u8>>> {
        let Some(all) = self
            .qualities
            .iter()
            .position(|&q| q == quality)
            .and_then(|i| self.whole.get(i))
        else {
            return model.encode_planes(quality);
        };
        let (w, h) = (model.info.width, model.info.height);
        let parts =
            crate::model::plane_coding::tiles(w, h, crate::model::plane_coding::plane_tile(w, h))
                .len();
        let k = model.info.components;
        // Planes of set s, component c are at s·P + c, each in `parts` tiles.
        Ok((0..model.info.color.sets())
            .flat_map(|s| (0..k).map(move |c| s * p + c))
            .flat_map(|i| all[i * parts..(i + 1) * parts].iter().cloned())
            .collect())
    }
}

/// Codes the choice of `options` within `budget`; while its real file is
/// over the budget, chooses again under a budget shrunk by the estimate's
/// error (unless P and the quality were both fixed, `fix`). The coded
/// model, the coding and its real bytes a pixel (the file counted with the
/// maps' images of `coded`, made once; the planes taken from `coded`
/// where the chooser coded the whole image).
fn code_within_budget(
    exact: Model,
    options: &[Coding],
    selection: Option<serde_json::Value>,
    budget: f64,
    (fixed_components, fixed_quality): (bool, bool),
    coded: &Coded,
) -> Result<(Model, Coding, f64)> {
    let p = exact.info.components;
    let (w, h) = (exact.info.width, exact.info.height);
    let smallest = options
        .iter()
        .min_by(|a, b| a.bytes_per_pixel.total_cmp(&b.bytes_per_pixel))
        .cloned()
        .expect("at least one coding");
    let mut limit = budget;
    let mut chosen = pick_coding(options, limit).unwrap_or_else(|| smallest.clone());
    let mut model;
    let mut attempts = 0;
    // All P: the fit itself, its codes replaced only once its file fits
    // (no second copy of every pixel's codes); it is given back when not.
    let mut exact = Some(exact);
    loop {
        let fit = exact.as_ref().expect("the fit, given back");
        model = if chosen.components == p {
            exact.take().expect("the fit")
        } else {
            fit.truncated(chosen.components)?
        };
        model.coded = Some(crate::model::CodedPlanes {
            quality: chosen.quality,
            tile: crate::model::plane_coding::plane_tile(w, h),
            images: coded.planes(&model, p, chosen.quality)?,
            // (Of the basis before its f16 rounding: the same bytes.)
            basis_8bit: (chosen.basis_bits == 8)
                .then(|| crate::model::basis_8bit_parameters(&model.basis, model.basis_row())),
        });
        let mut meta = selection.clone().unwrap_or_else(|| serde_json::json!({}));
        meta["coding"] = serde_json::json!({
            "components": chosen.components,
            "plane_quality": chosen.quality,
            "basis_bits": chosen.basis_bits,
            "estimated_psnr_db": chosen.psnr_db,
            "estimated_bytes_per_pixel": chosen.bytes_per_pixel,
        });
        model.info.selection = Some(meta.to_string());
        let real = model.file_bytes_with(coded.maps)? as f64 / (w * h).max(1) as f64;
        attempts += 1;
        if real <= budget
            || attempts >= 8
            || fixed_components && fixed_quality
            || chosen == smallest
        {
            let images = model.coded.take().expect("coded above").images;
            model.set_coded_planes(chosen.quality, images)?;
            if chosen.basis_bits == 8 {
                model.set_basis_8bit()?;
            }
            break;
        }
        if chosen.components == p {
            model.coded = None;
            exact = Some(model);
        }
        limit = (limit * budget / real).min(chosen.bytes_per_pixel * 0.98);
        chosen = pick_coding(options, limit).unwrap_or_else(|| smallest.clone());
    }
    let real = model.file_bytes_per_pixel()?;
    if real > budget && !fixed_components {
        return Err(over_budget(budget, real, w, h));
    }
    Ok((model, chosen, real))
}

/// The MSE of a PSNR in dB with peak `peak`.
fn db_to_mse(peak: f64, db: f64) -> f64 {
    peak * peak / 10f64.powf(db / 10.0)
}

/// Squared error between relit values `a` and `b` in the scores' units,
/// without rounding to codes (a coding error below half a code still adds
/// to the held-out error): 255 × the encoded value for 8-bit data.
fn coding_error(a: &[f32], b: &[f32], eight_bit: bool, srgb: bool) -> f64 {
    if !eight_bit {
        return a
            .iter()
            .zip(b)
            .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
            .sum();
    }
    let enc = |v: f32| -> f64 {
        let v = v.clamp(0.0, 1.0);
        255.0
            * if srgb {
                crate::color::linear_to_srgb(v) as f64
            } else {
                v as f64
            }
    };
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (enc(x) - enc(y)).powi(2))
        .sum()
}

/// The default model of `ds` under `budget` bytes per pixel of file: the
/// settings not given in `base` (with [`GivenSettings::default`], every
/// one) chosen by [`settle`], with [`default_clusters`], fitted on all
/// lights, coded by [`rate_distortion`], with the choice recorded in its
/// `selection` metadata.
pub fn default_model(
    ds: &Dataset,
    base: &CompressOptions<GivenSettings>,
    budget: f64,
    progress: &dyn Progress,
) -> Result<crate::model::Model> {
    let request = Request {
        base: base.clone(),
        budget: Some(budget),
        ..Request::default()
    };
    Ok(compress_request(ds, &request, progress)?.model)
}

/// Clusters the default model uses: as many as keep their side
/// information (a mean and [`SIDE_COMPONENTS`] components each, f16 in a
/// coded model) within [`SIDE_SHARE`] of the budget's bytes, at most 16
/// and at most one per 4096 pixels. Measured with joint colour: 16 clusters
/// gain +6 dB eq. 17 on the HDR spheres at 78 B/px and +0.2 to +0.35 dB
/// held out on the RTI domes at 27 B/px of coefficients, but a cluster's
/// side information is 54 KB in f16 at P = 25 on the 349-cell grid: on the
/// shared 480×320 dome at 4 B/px, 16 clusters would take 1.4× the whole
/// budget (there 1 cluster, P = 60: 22.22 dB at 2.55 B/px, against 16
/// clusters, P = 8: 21.90 dB at 3.60 B/px).
///
/// A coded model of a dense set (lights on every cell) holds many more
/// components (see [`DENSE_MAX_COMPONENTS`]): there the clusters'
/// side information of [`DENSE_CLUSTER_COMPONENTS`] components each may
/// take [`DENSE_SIDE_SHARE`] of the budget.
pub fn default_clusters(ds: &Dataset, budget: f64, cells: usize, coded: bool) -> usize {
    let dense = dense_set(ds, cells);
    let (components, share) = if coded && dense {
        (DENSE_CLUSTER_COMPONENTS, DENSE_SIDE_SHARE)
    } else {
        (SIDE_COMPONENTS, SIDE_SHARE)
    };
    let per_cluster = (components + 1) as f64 * 3.0 * cells as f64 * if coded { 2.0 } else { 4.0 };
    let share = share * budget * (ds.width * ds.height) as f64;
    ((share / per_cluster) as usize)
        .min(ds.width * ds.height / 4096)
        .clamp(1, 16)
}

/// The share of the budget the default clusters' side information may take.
/// Measured on the spheres (dense, float) at 24 B/px: 16 clusters (half
/// the budget) gave 43.9 dB eq. 17 in the morning, 3 (a tenth) 45.3.
pub const SIDE_SHARE: f64 = 0.1;
/// Components a cluster is assumed to hold when its side cost is counted.
pub const SIDE_COMPONENTS: usize = 25;
/// The share of the budget a dense set's default clusters' side
/// information may take, at [`DENSE_CLUSTER_COMPONENTS`] components each.
/// Measured on the HDR spheres (320×240, coded, q100, eq. 17 under the
/// three skies and directional ꟻLIP): at 24 B/px 1 cluster (P = 155: 51.2
/// dB) against 3 (P = 120: 45.9 dB at 18.6); at 78 B/px 3 clusters (P =
/// 250: 54.6 dB, ꟻLIP 0.061 at 76.8 B/px) against 1 (P = 500: 55.4 dB,
/// ꟻLIP 0.066 at 62.9) and 5 (P = 250 at q95: 54.0 dB, 0.065).
pub const DENSE_SIDE_SHARE: f64 = 0.3;
/// Components a dense set's cluster is assumed to hold when its side cost
/// is counted.
pub const DENSE_CLUSTER_COMPONENTS: usize = 250;

/// The largest byte budget a pixel (1 MiB): more than any model stores
/// (f32 coefficients of 3 colour planes × every cell of the largest grid,
/// Q = 255, some 610 KB), so a larger one only hides a typing slip.
pub const MAX_BUDGET: usize = 1 << 20;

/// The default budget in bytes per pixel of the whole file: 4 for 8-bit
/// images (CNR relight writes 2.5–8.7 B/px for its best basis on real
/// domes), 24 for float images.
pub fn default_budget(ds: &Dataset) -> f64 {
    if ds.integer_images() { 4.0 } else { 24.0 }
}

/// Components a small image's default budget always holds.
pub const SMALL_IMAGE_COMPONENTS: usize = 8;

/// The budget `compress` uses when none is given: [`default_budget`], or
/// on an image so small that the side information of a few components
/// alone passes it, the bytes of a one-cluster model of
/// [`SMALL_IMAGE_COMPONENTS`] joint components in `storage` (default:
/// coded), aligned: a default never refuses.
pub fn default_budget_for(ds: &Dataset, cells: usize, storage: Option<Quantization>) -> f64 {
    let small = Candidate {
        alignment: Alignment::MajorAxis,
        interpolation_space: InterpolationSpace::Linear,
        quantization: storage.unwrap_or(Quantization::Webp),
        components: SMALL_IMAGE_COMPONENTS,
        color: ColorBasis::Joint,
        interpolation: Interpolation::Auto,
        clusters: 1,
        plane_quality: DEFAULT_PLANE_QUALITY,
    }
    .file_bytes_per_pixel(ds.width * ds.height, cells);
    default_budget(ds).max((small * 1.25).ceil())
}

/// Squared error and count of values, on 8-bit codes or linear values.
fn squared_error(truth: &[f32], test: &[f32], eight_bit: bool, srgb: bool) -> (f64, usize) {
    let sse = if eight_bit {
        crate::metrics::squared_error_8bit(truth, test, srgb)
    } else {
        truth
            .iter()
            .zip(test)
            .map(|(&a, &b)| (a as f64 - b as f64).powi(2))
            .sum()
    };
    (sse, truth.len())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::Encoding;
    use crate::input::imageio::Format;
    use crate::input::lp::LightEntry;
    use crate::precompute::compress::compress;

    #[test]
    fn images_in_memory_compress_as_the_same_files_do() {
        use crate::progress::Silent;
        let dir = tempfile::tempdir().unwrap();
        crate::input::dataset::tests::write_set(dir.path(), 12, 6, 5);
        let files =
            Dataset::open(dir.path(), crate::input::dataset::OpenOptions::default()).unwrap();
        let images: Vec<Vec<f32>> = (0..files.len())
            .map(|i| files.read_image(i).unwrap().pixels)
            .collect();
        // Directions of any length are made unit.
        let long: Vec<[f64; 3]> = files
            .directions()
            .iter()
            .map(|d| [d[0] * 3.0, d[1] * 3.0, d[2] * 3.0])
            .collect();
        let scaled = Dataset::from_memory(images.clone(), &long, 6, 5, None).unwrap();
        for (a, b) in scaled.lights.iter().zip(&files.lights) {
            for k in 0..3 {
                assert!((a.direction[k] - b.direction[k]).abs() < 1e-15);
            }
        }
        // The numbers the light file holds (normalising a unit vector again
        // may change its last bit, and so the model's).
        let dirs: Vec<[f64; 3]> = (0..12)
            .map(|i| [(i as f64).cos() * 0.3, (i as f64).sin() * 0.3, 1.0])
            .collect();
        let memory = Dataset::from_memory(images.clone(), &dirs, 6, 5, None).unwrap();
        assert!(!memory.integer_images());
        let request = Request::default();
        let made = |ds: &Dataset| {
            compress_request(ds, &request, &Silent)
                .unwrap()
                .model
                .to_bytes()
                .unwrap()
        };
        assert!(made(&memory) == made(&files), "the models differ");
        let eight = Dataset::from_memory(images.clone(), &dirs, 6, 5, Some(Encoding::Srgb));
        assert!(eight.unwrap().integer_images());
    }

    /// An in-memory dataset of `w` pixels under a 30-light dome, pixel x
    /// colour c under light d given by `f(x, c, d)`.
    fn synthetic(w: usize, format: Format, f: impl Fn(usize, usize, [f64; 3]) -> f32) -> Dataset {
        synthetic_at(w, format, crate::input::dome::dome_directions(30), f)
    }

    /// [`synthetic`] under the lights `dirs`.
    fn synthetic_at(
        w: usize,
        format: Format,
        dirs: Vec<[f64; 3]>,
        f: impl Fn(usize, usize, [f64; 3]) -> f32,
    ) -> Dataset {
        let images = dirs
            .iter()
            .map(|&d| {
                std::sync::Arc::new(
                    (0..w)
                        .flat_map(|x| (0..3).map(move |c| (x, c)))
                        .map(|(x, c)| f(x, c, d))
                        .collect::<Vec<f32>>(),
                )
            })
            .collect();
        Dataset {
            lp_path: "synthetic.lp".into(),
            lights: dirs
                .iter()
                .enumerate()
                .map(|(i, &direction)| LightEntry {
                    image: format!("{i}.x").into(),
                    direction,
                    line: i + 2,
                })
                .collect(),
            width: w,
            height: 1,
            formats: vec![format],
            integer_encoding: Encoding::Srgb,
            dropped_below_horizon: Vec::new(),
            moved_to_horizon: Vec::new(),
            duplicate_directions: Vec::new(),
            duplicate_images: Vec::new(),
            in_memory: Some(images),
            staged: None,
        }
    }

    #[test]
    fn fits_that_differ_in_storage_and_components_share_one_basis() {
        let ds = synthetic(300, Format::Png, |x, c, d| {
            (linear_in_direction(x, c, d) + 0.2 * (x as f64 * 0.11 + d[0] * 3.0).sin().powi(2))
                as f32
        });
        let wide = CompressOptions {
            settings: ModelSettings {
                components: 8,
                color: ColorBasis::Joint,
                alignment: Alignment::None,
                quantization: Quantization::U8,
                clusters: 1,
                ..ModelSettings::default()
            },
            ..CompressOptions::default()
        };
        let shared = SharedBases::default();
        let first = compress_sharing(&ds, &wide, &Silent, Some(&shared)).unwrap();
        assert_eq!(
            first,
            compress(&ds, &wide, &Silent).unwrap(),
            "the first fit is its own"
        );
        let narrow = CompressOptions {
            settings: ModelSettings {
                components: 3,
                quantization: Quantization::F16,
                ..wide.settings
            },
            ..wide.clone()
        };
        let second = compress_sharing(&ds, &narrow, &Silent, Some(&shared)).unwrap();
        let dim = first.basis.len() / 8;
        assert_eq!(
            second.basis,
            first.basis[..3 * dim],
            "the wide fit's leading components"
        );
        assert_eq!(second.mean, first.mean);
        // …as a fit of its own finds them (to the iteration's tolerance).
        let alone = compress(&ds, &narrow, &Silent).unwrap();
        for (a, b) in second.basis.iter().zip(&alone.basis) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
        // Another colour basis is another basis.
        let per_channel = CompressOptions {
            settings: ModelSettings {
                color: ColorBasis::PerChannel,
                ..narrow.settings
            },
            ..narrow
        };
        assert_eq!(
            compress_sharing(&ds, &per_channel, &Silent, Some(&shared)).unwrap(),
            compress(&ds, &per_channel, &Silent).unwrap()
        );
    }

    /// Per pixel and channel, a function linear in the light direction.
    fn linear_in_direction(x: usize, c: usize, d: [f64; 3]) -> f64 {
        let t = x as f64 * 0.37 + c as f64;
        0.15 + 0.1 * t.sin() + 0.3 * d[2] + 0.1 * t.cos() * d[0] + 0.05 * (2.0 * t).sin() * d[1]
    }

    fn space_chosen(ds: &Dataset) -> InterpolationSpace {
        let base = CompressOptions::default();
        let space = Space {
            budget: default_budget(ds),
            given: GivenSettings {
                alignment: Some(Alignment::None),
                quantization: Some(Quantization::F32),
                components: Some(8),
                color: Some(ColorBasis::PerChannel),
                ..GivenSettings::default()
            },
        };
        let c = choose(ds, &base, &space, &Silent).unwrap();
        // Two spaces, and the better one with the smoothing spline and the HSH interpolant.
        assert_eq!(c.scored.len(), 4);
        assert!(
            c.scored[1..]
                .windows(2)
                .all(|w| w[0].psnr_db >= w[1].psnr_db)
        );
        assert_eq!(c.scored[0].folds_db.len(), FOLDS);
        c.best.interpolation_space
    }

    #[test]
    fn cross_validation_picks_the_space_the_data_are_smooth_in() {
        // Rendered in linear light: linear interpolation is exact.
        let linear = synthetic(48, Format::Exr, |x, c, d| {
            linear_in_direction(x, c, d) as f32
        });
        assert_eq!(space_chosen(&linear), InterpolationSpace::Linear);
        // Photograph-like: smooth in the encoded values, stored as 8-bit codes.
        let photo = synthetic(48, Format::Jpeg, |x, c, d| {
            let code = (linear_in_direction(x, c, d) * 2.0 * 255.0)
                .round()
                .clamp(0.0, 255.0);
            crate::color::srgb_to_linear(code as f32 / 255.0)
        });
        assert_eq!(space_chosen(&photo), InterpolationSpace::Encoded);
    }

    #[test]
    fn candidates_fill_the_budget() {
        let ds = synthetic(8, Format::Jpeg, |_, _, d| d[2] as f32);
        let base = CompressOptions::default();
        let cells = HemisphereGrid::new(base.q, base.projection).unwrap().len();
        // 8 pixels: the side information is most of the file.
        let all = Space {
            budget: 40_000.0,
            given: GivenSettings::default(),
        };
        let list = candidates(&ds, &base, &all).unwrap();
        // Coded: joint colour, unaligned (see `candidates`), both spaces.
        assert_eq!(list.len(), 2);
        let raw = Space {
            given: GivenSettings {
                quantization: Some(Quantization::U8),
                ..all.given
            },
            ..all
        };
        assert_eq!(candidates(&ds, &base, &raw).unwrap().len(), 8);
        for c in &list {
            assert_eq!(c.quantization, Quantization::Webp);
            assert!(c.file_bytes_per_pixel(8, cells) <= all.budget);
            // The most that fit: one more does not (or the cap is reached).
            let more = Candidate {
                components: c.components + 1,
                ..*c
            };
            assert!(
                more.file_bytes_per_pixel(8, cells) > all.budget
                    || c.components == CODED_MAX_COMPONENTS / c.color.sets(),
                "{c:?}"
            );
        }
        assert!(
            list.iter()
                .any(|c| c.color == ColorBasis::Joint && c.components > 1)
        );
        // Raw 8-bit codes: the same rule with 1 byte a coefficient.
        let raw = Space {
            budget: 20_000.0,
            ..raw
        };
        for c in candidates(&ds, &base, &raw).unwrap() {
            assert!(c.file_bytes_per_pixel(8, cells) <= raw.budget);
        }
        // Too small for any: no candidate, and compress says what it needs.
        let tiny = Space {
            budget: 10.0,
            ..all
        };
        assert!(candidates(&ds, &base, &tiny).unwrap().is_empty());
        let e = no_model_fits(&ds, &base, &tiny).to_string();
        assert!(
            e.contains("budget of 10") && e.contains("larger budget"),
            "{e}"
        );
        // Everything given: one candidate, nothing to choose.
        let fixed = Space {
            given: GivenSettings {
                alignment: Some(Alignment::None),
                interpolation_space: Some(InterpolationSpace::Linear),
                quantization: Some(Quantization::F16),
                components: Some(3),
                color: Some(ColorBasis::Joint),
                ..all.given
            },
            ..all
        };
        let (opts, why) = settle(&ds, &base, &fixed, true, &Silent).unwrap();
        assert_eq!(why, Err(Skipped::NothingToChoose));
        assert_eq!(opts.settings.components, 3);
        // Too few lights for folds: defaults within the budget.
        let few = ds.subset(&[0, 1, 2, 3, 4]).unwrap();
        let (opts, why) = settle(&few, &base, &all, true, &Silent).unwrap();
        assert_eq!(why, Err(Skipped::TooFewLights));
        assert_eq!(
            (opts.settings.color, opts.settings.quantization),
            (ColorBasis::Joint, Quantization::Webp)
        );
        assert!(opts.settings.components >= 1);
    }

    #[test]
    fn a_dense_set_gets_many_components_and_its_own_clusters() {
        let grid = HemisphereGrid::paper();
        let dirs: Vec<[f64; 3]> = grid.cells().iter().map(|c| c.direction).collect();
        let w = 76_800;
        let dense = synthetic_at(w, Format::Exr, dirs, |x, c, d| {
            (d[2] as f32) * (1.0 + (x % 7) as f32 * 0.1 + c as f32 * 0.01)
        });
        let sparse = synthetic(w, Format::Exr, |_, _, d| d[2] as f32);
        let cells = grid.len();
        let base = CompressOptions::default();
        let at = |ds: &Dataset, budget: f64| {
            components_within(
                budget,
                Quantization::Webp,
                Alignment::None,
                ColorBasis::Joint,
                (ds.width * ds.height, cells),
                1,
                lights_on_grid(ds, &base),
            )
        };
        assert!(lights_on_grid(&dense, &base) && !lights_on_grid(&sparse, &base));
        // The sparse cap; a dense set buys components with its budget, up
        // to its own cap.
        assert_eq!(at(&sparse, 78.0), CODED_MAX_COMPONENTS);
        let (p24, p78) = (at(&dense, 24.0), at(&dense, 78.0));
        assert!(p24 > CODED_MAX_COMPONENTS && p24 < p78, "{p24} {p78}");
        assert!(p78 <= DENSE_MAX_COMPONENTS);
        // Clusters: the dense set's side information counted at its many
        // components (one at 24 B/px where the sparse count would give 3).
        assert_eq!(default_clusters(&dense, 24.0, cells, true), 1);
        assert!(default_clusters(&dense, 78.0, cells, true) > 1);
        assert!(default_clusters(&sparse, 24.0, cells, true) > 1);
    }

    #[test]
    fn within_noise_the_fewest_bytes_win() {
        let c = Candidate {
            alignment: Alignment::None,
            interpolation_space: InterpolationSpace::Linear,
            quantization: Quantization::Webp,
            components: 8,
            color: ColorBasis::Joint,
            interpolation: Interpolation::Auto,
            clusters: 1,
            plane_quality: DEFAULT_PLANE_QUALITY,
        };
        let s = |folds: [f64; 5], bytes: f64| Scored {
            candidate: c,
            bytes_per_pixel: bytes,
            psnr_db: folds.iter().sum::<f64>() / 5.0,
            folds_db: folds.to_vec(),
            nested: Vec::new(),
        };
        // The second is 0.04 dB better on average, the folds disagree by
        // more: the one with fewer bytes, whichever was scored first.
        let a = [23.05, 23.20, 23.55, 23.20, 22.77];
        let b = [23.21, 23.36, 23.48, 23.13, 22.79];
        assert_eq!(fewest_bytes_within_noise(&[s(a, 3.0), s(b, 2.0)]), 1);
        assert_eq!(fewest_bytes_within_noise(&[s(a, 2.0), s(b, 3.0)]), 0);
        // Equal bytes: the better score, in either order.
        assert_eq!(fewest_bytes_within_noise(&[s(a, 2.0), s(b, 2.0)]), 1);
        assert_eq!(fewest_bytes_within_noise(&[s(b, 2.0), s(a, 2.0)]), 0);
        // Better in every fold by 0.3 dB: the better one, though larger.
        let low = [23.0, 23.1, 23.2, 23.3, 23.4];
        let high = [23.3, 23.45, 23.5, 23.55, 23.7];
        assert_eq!(fewest_bytes_within_noise(&[s(low, 2.0), s(high, 3.0)]), 1);
        // The smoothing spline ranked first by the folds at equal bytes is
        // taken (the rule before took the first scored).
        let mut smooth = s(b, 2.0);
        smooth.candidate.interpolation = Interpolation::SmoothRbf;
        assert_eq!(fewest_bytes_within_noise(&[s(a, 2.0), smooth]), 1);
    }

    /// Pixel x's value under light d of a `w`-pixel picture with some
    /// texture (a coded plane has structure to code).
    fn textured(x: usize, c: usize, d: [f64; 3]) -> f32 {
        let t = ((x as f64 * 0.37).sin() * 0.3 + 0.6) * (1.0 + 0.2 * c as f64);
        (t * (0.2 + 0.8 * d[2].max(0.0) + 0.3 * d[0] * ((x / 7) % 2) as f64)).clamp(0.0, 1.0) as f32
    }

    #[test]
    fn the_budget_bounds_the_file() {
        // Image sizes from a handful of pixels to thousands, budgets from
        // below the smallest model to plenty, coded and raw storages: the
        // file is within the budget, or compress refuses saying so.
        for (w, budgets) in [
            (16usize, vec![50.0, 2_000.0, 60_000.0]),
            (700, vec![3.0, 40.0, 400.0]),
            (6000, vec![1.0, 4.0, 24.0]),
        ] {
            let ds = synthetic(w, Format::Jpeg, textured);
            for budget in budgets {
                for quantization in [None, Some(Quantization::U8)] {
                    let mut request = Request {
                        budget: Some(budget),
                        choose: false,
                        ..Request::default()
                    };
                    request.base.settings.quantization = quantization;
                    match compress_request(&ds, &request, &Silent) {
                        Ok(made) => {
                            let bytes = made.model.to_bytes().unwrap().len() as f64;
                            assert!(
                                bytes <= budget * w as f64,
                                "{w} px, budget {budget}, {quantization:?}: {} B/px",
                                bytes / w as f64
                            );
                        }
                        Err(e) => {
                            let e = e.to_string();
                            assert!(
                                e.contains("no model fits a budget"),
                                "{w} px, {budget}: {e}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn the_default_chooser_codes_within_the_budget() {
        // With cross-validation: the chosen P and quality, the file within
        // the budget, the choice and the coding in the metadata.
        let ds = synthetic(3000, Format::Jpeg, textured);
        let made = compress_request(
            &ds,
            &Request {
                budget: Some(8.0),
                ..Request::default()
            },
            &Silent,
        )
        .unwrap();
        let m = &made.model;
        assert!(m.coded.is_some());
        assert!(m.to_bytes().unwrap().len() as f64 <= 8.0 * 3000.0);
        let sel: serde_json::Value =
            serde_json::from_str(m.info.selection.as_ref().unwrap()).unwrap();
        assert_eq!(sel["coding"]["components"], m.info.components);
        assert!(sel["candidates"].as_array().is_some_and(|c| !c.is_empty()));
        // Scored fits carry their nested curves, ending at their P.
        let c = made.choice.as_ref().unwrap();
        for s in &c.scored {
            assert_eq!(s.nested.last().unwrap().0, s.candidate.components);
        }
        // The basis precision recorded is the model's; every option
        // measured names one, 8 bits only where they cost at most
        // BASIS_8BIT_LOSS_DB against their f16 twin.
        let bits = sel["coding"]["basis_bits"].as_u64().unwrap();
        assert_eq!(
            bits == 8,
            m.coded.as_ref().unwrap().basis_8bit.is_some(),
            "{bits}"
        );
        let json = made.coding.as_ref().unwrap();
        assert!(json["options"].as_array().unwrap().iter().all(|o| {
            let b = o["basis_bits"].as_u64().unwrap();
            b == 8 || b == 16
        }));
        // Fixed at 16 bits: never an 8-bit basis.
        let sixteen = compress_request(
            &ds,
            &Request {
                budget: Some(8.0),
                basis_bits: Some(16),
                ..Request::default()
            },
            &Silent,
        )
        .unwrap();
        assert!(sixteen.model.coded.as_ref().unwrap().basis_8bit.is_none());
        // Fixed at 8: the bases are 8-bit, the file within the budget.
        let eight = compress_request(
            &ds,
            &Request {
                budget: Some(8.0),
                basis_bits: Some(8),
                ..Request::default()
            },
            &Silent,
        )
        .unwrap();
        assert!(eight.model.coded.as_ref().unwrap().basis_8bit.is_some());
        assert!(eight.model.to_bytes().unwrap().len() as f64 <= 8.0 * 3000.0);
        // Bits other than 8 and 16 are refused, naming the parameter.
        let e = compress_request(
            &ds,
            &Request {
                basis_bits: Some(12),
                ..Request::default()
            },
            &Silent,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("basis_bits"), "{e}");
    }

    #[test]
    fn planes_the_chooser_coded_of_the_whole_image_are_the_final_ones() {
        // A crop that is the whole image: the chooser's codings of all P,
        // cut to P′, are the planes the final model's coding gives, for
        // joint and per-channel colour.
        let ds = synthetic(300, Format::Jpeg, textured);
        for color in [ColorBasis::Joint, ColorBasis::PerChannel] {
            let made = compress_request(
                &ds,
                &Request {
                    base: CompressOptions::default().with_settings(GivenSettings {
                        color: Some(color),
                        components: Some(6),
                        ..GivenSettings::default()
                    }),
                    budget: Some(200.0),
                    ..Request::default()
                },
                &Silent,
            )
            .unwrap();
            let mut fit = made.model;
            fit.coded = None;
            let p = fit.info.components;
            let q = 70;
            let whole = vec![fit.encode_planes(q).unwrap()];
            let maps = fit.map_images().unwrap();
            let coded = Coded {
                qualities: &[q],
                whole: &whole,
                maps: &maps,
            };
            for k in [1, 4, p] {
                let cut = if k == p {
                    fit.clone()
                } else {
                    fit.truncated(k).unwrap()
                };
                let reused = coded.planes(&cut, p, q).unwrap();
                assert_eq!(reused.len(), color.sets() * k);
                assert!(
                    reused == cut.encode_planes(q).unwrap(),
                    "{color:?} P′ = {k}"
                );
            }
            // Another quality is coded anew.
            let cut = fit.truncated(4).unwrap();
            assert!(coded.planes(&cut, p, 95).unwrap() == cut.encode_planes(95).unwrap());
        }
    }

    #[test]
    fn nested_components_end_at_p() {
        assert_eq!(nested_components(1), vec![1]);
        assert_eq!(nested_components(5), vec![1, 2, 3, 4, 5]);
        let n = nested_components(60);
        assert_eq!(n.last(), Some(&60));
        assert!(n.windows(2).all(|w| w[0] < w[1]));
        assert!(n.len() < 25, "{n:?}");
    }

    #[test]
    fn file_bytes_of_candidates() {
        let c = Candidate {
            alignment: Alignment::MajorAxis,
            interpolation_space: InterpolationSpace::Linear,
            quantization: Quantization::U8,
            components: 8,
            color: ColorBasis::PerChannel,
            interpolation: Interpolation::Auto,
            clusters: 1,
            plane_quality: DEFAULT_PLANE_QUALITY,
        };
        // Per pixel 3·8 codes and the angle bin, plus the side information
        // spread over the pixels.
        let big = 1 << 30;
        assert!((c.file_bytes_per_pixel(big, 349) - 26.0).abs() < 0.01);
        let small = c.file_bytes_per_pixel(10_000, 349);
        let side = (HEADER_BYTES + 9.0 * 349.0 * 4.0 + 8.0 * 8.0 + 349.0 * 17.0) / 10_000.0;
        assert!((small - 26.0 - side).abs() < 1e-9, "{small}");
        // Clusters multiply the side information; coded planes cost
        // PLANE_BYTES each and f16 side information.
        let coded = Candidate {
            quantization: Quantization::Webp,
            alignment: Alignment::None,
            color: ColorBasis::Joint,
            components: 60,
            clusters: 2,
            ..c
        };
        let expect = 60.0 * PLANE_BYTES
            + CODED_CLUSTER_BYTES
            + (HEADER_BYTES + 2.0 * 61.0 * 1047.0 * 2.0 + 2.0 * 60.0 * 8.0 + 349.0 * 17.0)
                / 153_600.0;
        assert!((coded.file_bytes_per_pixel(153_600, 349) - expect).abs() < 1e-9);
    }
}
