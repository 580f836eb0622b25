//! Choices made by cross-validation on the user's own data.
//!
//! A model has settings no single default gets right on every dataset
//! (measured: alignment wins on grid-lit renders and loses on interpolated
//! domes at high P; encoded-value interpolation wins on most 8-bit
//! photographs and loses on linearly rendered sets). [`choose`] lets the
//! data decide: the candidates that fit a byte budget are each fitted on
//! all but one fold of the lights and scored at the held-out lights, in
//! the data's own encoding (8-bit codes for 8-bit photographs, linear
//! values otherwise), on a pixel sample; the best is then fitted on all
//! lights by the caller.

use crate::input::dataset::Dataset;
use crate::precompute::compress::{CompressOptions, SharedBases, compress, compress_sharing};
use crate::precompute::grid::HemisphereGrid;
use crate::precompute::interpolate::{Interpolation, InterpolationSpace};
use crate::precompute::model::{Alignment, ColorBasis, Quantization};
use crate::progress::{Progress, Silent};
use crate::synthesis::light::LightMap;
use crate::synthesis::relight::Relighter;
use crate::{Error, Result};
use rayon::prelude::*;

/// One set of settings scored by [`choose`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// Alignment (never `Auto`).
    pub alignment: Alignment,
    /// What is interpolated between lights.
    pub interpolation_space: InterpolationSpace,
    /// Coefficient storage.
    pub quantization: Quantization,
    /// Components P.
    pub components: usize,
    /// Grey components per colour plane, or coloured ones.
    pub color: ColorBasis,
    /// How samples become cells (`Auto`: direct on grid lights, else the
    /// spline).
    pub interpolation: Interpolation,
    /// Clusters of the final fit (K > 1 stores a 2-byte cluster id a pixel).
    pub clusters: usize,
}

impl Candidate {
    /// Bytes a pixel of a model with these settings stores: 3·P
    /// coefficients (P for joint colour), and a 2-byte angle bin when aligned.
    pub fn bytes_per_pixel(&self) -> usize {
        self.color.sets() * self.components * self.quantization.bytes()
            + if self.alignment == Alignment::MajorAxis {
                ANGLE_BIN_BYTES
            } else {
                0
            }
            + if self.clusters > 1 {
                CLUSTER_ID_BYTES
            } else {
                0
            }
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

/// What may vary, and the budget: `None` fields are chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Space {
    /// Bytes per pixel of the stored model at most.
    pub budget: usize,
    /// Alignment, or `None`/`Some(Auto)` to choose.
    pub alignment: Option<Alignment>,
    /// Interpolation space, or `None` to choose (only for irregular lights).
    pub interpolation_space: Option<InterpolationSpace>,
    /// Storage, or `None` to choose between u8 and f16.
    pub quantization: Option<Quantization>,
    /// Components, or `None` for the most the budget allows.
    pub components: Option<usize>,
    /// Colour basis, or `None` to choose.
    pub color: Option<ColorBasis>,
}

/// A candidate's cross-validation score.
#[derive(Debug, Clone, PartialEq)]
pub struct Scored {
    /// The settings.
    pub candidate: Candidate,
    /// PSNR in dB over all held-out lights of all folds (MSE pooled).
    pub psnr_db: f64,
    /// Per fold, PSNR in dB.
    pub folds_db: Vec<f64>,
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
}

/// Bytes a pixel's angle bin takes in an aligned model (u16).
const ANGLE_BIN_BYTES: usize = 2;
/// Bytes a pixel's cluster id takes in a clustered model (u16).
const CLUSTER_ID_BYTES: usize = 2;
/// Fewest lights for cross-validation (each fold holds out a fifth).
pub const MIN_LIGHTS: usize = 10;
/// Folds over the lights (light i is held out in fold i mod FOLDS).
pub const FOLDS: usize = 5;
/// Angle bins of the aligned scoring fits at most (5° steps).
pub const CV_ANGLE_BINS: usize = 72;
/// Pixels scored at most.
pub const SAMPLE_PIXELS: usize = 4096;

/// The most components P whose model fits `budget` bytes per pixel with
/// `storage` and `color`, leaving room for the angle bin unless `alignment`
/// is `None` (`Auto` may align); at most the vector length (cells, or 3 ×
/// cells for joint colour).
fn components_within(
    budget: usize,
    storage: Quantization,
    alignment: Alignment,
    color: ColorBasis,
    cells: usize,
    clusters: usize,
) -> usize {
    let extra = if alignment == Alignment::None {
        0
    } else {
        ANGLE_BIN_BYTES
    } + if clusters > 1 { CLUSTER_ID_BYTES } else { 0 };
    (budget.saturating_sub(extra) / (color.sets() * storage.bytes())).min(cells * color.planes())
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
    let alignments = match space.alignment {
        // Inside clusters alignment was measured to gain nothing held-out
        // (16 clusters, joint u8 at 27 B/px: 25.43 against 25.44 dB on the
        // tabletop dome, 34.50 against 34.49 on the relief coin) while it
        // costs 2 B/px and multiplies the eigen-numbers of a frame by the
        // angle bins in use (per cluster): clustered defaults are unaligned.
        Some(Alignment::Auto) | None if base.clusters > 1 => vec![Alignment::None],
        Some(Alignment::Auto) | None => vec![Alignment::None, Alignment::MajorAxis],
        Some(a) => vec![a],
    };
    let spaces = match space.interpolation_space {
        Some(s) => vec![s],
        // Lights on every cell centre are not interpolated.
        None if on_grid => vec![InterpolationSpace::Linear],
        None => vec![InterpolationSpace::Linear, InterpolationSpace::Encoded],
    };
    let storages = match space.quantization {
        Some(q) => vec![q],
        None => vec![Quantization::U8, Quantization::F16],
    };
    let colors = match space.color {
        Some(c) => vec![c],
        None => vec![ColorBasis::Joint, ColorBasis::PerChannel],
    };
    let mut out = Vec::new();
    for &color in &colors {
        for &alignment in &alignments {
            for &interpolation_space in &spaces {
                for &quantization in &storages {
                    let components = space.components.unwrap_or_else(|| {
                        components_within(
                            space.budget,
                            quantization,
                            alignment,
                            color,
                            cells,
                            base.clusters,
                        )
                    });
                    let c = Candidate {
                        alignment,
                        interpolation_space,
                        quantization,
                        components,
                        color,
                        interpolation: base.interpolation,
                        clusters: base.clusters,
                    };
                    // A P the user fixed is kept whatever the budget.
                    if components >= 1
                        && components <= cells * color.planes()
                        && (space.components.is_some() || c.bytes_per_pixel() <= space.budget)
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
        return Err(Error::Invalid(format!(
            "no model fits a budget of {} bytes per pixel: the smallest needs 3 (one 8-bit coefficient a channel)",
            space.budget
        )));
    }
    if ds.len() < MIN_LIGHTS {
        return Err(Error::Invalid(format!(
            "cross-validation needs at least {MIN_LIGHTS} lights; the dataset has {}",
            ds.len()
        )));
    }
    let eight_bit = ds.integer_images();
    let srgb = ds.integer_encoding == crate::input::imageio::Encoding::Srgb;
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
    let psnr = |sse: f64, n: usize| crate::eval::metrics::psnr_from(peak, sse / n.max(1) as f64);
    let grid = HemisphereGrid::new(base.q, base.projection)?;
    let folds: Vec<(Vec<usize>, Vec<usize>)> = (0..FOLDS)
        .map(|f| {
            let (held, train): (Vec<usize>, Vec<usize>) =
                (0..ds.len()).partition(|i| i % FOLDS == f);
            (train, held)
        })
        .collect();
    // Candidates that differ only in storage and P share a fold's basis.
    let shared: Vec<SharedBases> = (0..FOLDS).map(|_| SharedBases::default()).collect();
    let score = |c: &Candidate| -> Result<Scored> {
        let opts = CompressOptions {
            components: c.components,
            color: c.color,
            alignment: c.alignment,
            quantization: c.quantization,
            interpolation_space: c.interpolation_space,
            interpolation: c.interpolation,
            // Scoring fits use at most CV_ANGLE_BINS bins: most of an aligned
            // fit's cost is per bin (projectors, rotated components).
            angle_bins: base.angle_bins.min(CV_ANGLE_BINS),
            // …and one basis: the sample's 4096 pixels are too few to fit a
            // basis per cluster as the whole image would (the clusters'
            // gain is measured on whole images, see `default_clusters`).
            clusters: 1,
            ..base.clone()
        };
        // The folds in parallel: a fit of a few thousand pixels keeps few
        // threads busy. Their sums are added in fold order (deterministic).
        let per_fold = folds
            .par_iter()
            .enumerate()
            .map(|(fold, (train, held))| -> Result<(f64, usize)> {
                let fit = sample.subset(train)?;
                let model = compress_sharing(&fit, &opts, &Silent, Some(&shared[fold]))?;
                let relighter = Relighter::new(&model)?;
                let (mut sse, mut n) = (0.0f64, 0usize);
                for &i in held {
                    let mut map = LightMap::zero(grid.len());
                    map.add_directional(&grid, sample.lights[i].direction, [1.0; 3], 0.0);
                    let img = relighter.render(&map, c.components)?;
                    let truth = sample.read_image(i)?;
                    let (e, m) = squared_error(&truth.pixels, &img.pixels, eight_bit, srgb);
                    sse += e;
                    n += m;
                }
                progress.advance(1);
                Ok((sse, n))
            })
            .collect::<Result<Vec<_>>>()?;
        let (mut sse_all, mut n_all) = (0.0f64, 0usize);
        let mut folds_db = Vec::with_capacity(FOLDS);
        for &(sse, n) in &per_fold {
            folds_db.push(psnr(sse, n));
            sse_all += sse;
            n_all += n;
        }
        Ok(Scored {
            candidate: *c,
            psnr_db: psnr(sse_all, n_all),
            folds_db,
        })
    };
    // Irregular lights and the interpolation left to choose: the best of
    // the spline candidates is also tried with the smoothing spline and
    // with the 9-term HSH fit as the interpolant (two more candidates, not
    // every combination again).
    let try_hsh = base.interpolation == Interpolation::Auto
        && ds.len() - ds.len().div_ceil(FOLDS)
            >= crate::eval::rti::terms(crate::precompute::model::BasisKind::Hsh(2))
        && !lights_on_grid(ds, base);
    // In two stages when the storage is free: every other combination with
    // 8-bit codes first, then the best of them with the other storages (the
    // same bytes hold about twice as many 8-bit components; measured on the
    // tabletop dome, u8 beat f16 in all eight combinations by 0.2–0.9 dB),
    // so the cost grows with the other settings only.
    let staged =
        space.quantization.is_none() && list.iter().any(|c| c.quantization == Quantization::U8);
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
        let best = best_of(&scored);
        for interpolation in [Interpolation::SmoothRbf, Interpolation::Hsh2] {
            scored.push(score(&Candidate {
                interpolation,
                ..best
            })?);
        }
    }
    progress.end();
    let chosen = one_standard_error(&scored);
    let first = scored.remove(chosen);
    scored.sort_by(|a, b| b.psnr_db.total_cmp(&a.psnr_db));
    scored.insert(0, first);
    Ok(Choice {
        best: scored[0].candidate,
        scored,
        folds: FOLDS,
        pixels: sample.width,
        eight_bit,
    })
}

/// The one-standard-error rule (Hastie, Tibshirani & Friedman, *The
/// Elements of Statistical Learning*, §7.10): of the candidates whose mean
/// fold score is within one standard error of the best's (the error of the
/// mean of their paired per-fold differences), the first in the order they
/// were scored, which lists the settings measured best on whole images
/// first (joint colour, unaligned, linear, 8-bit codes; then storages and
/// interpolants tried on the best). Differences smaller than the folds
/// disagree by are noise of a 4096-pixel sample: on the tabletop dome's 49
/// lights it ranked per-channel P = 8 0.04 dB above joint P = 25, which
/// scored 0.8 dB higher held-out on the whole image. An interpolant that
/// does not pass through the samples (the smoothing spline, the HSH fit)
/// must win by two standard errors: on the relief dome at 4000×3000 the
/// folds put the smoothing spline 0.05 dB above the exact one with one
/// 4096-pixel sample and 0.01 dB below with another, while 20 held-out
/// lights put it 1.9 dB behind (1000×750, 49 dome lights; 1.6 dB on the
/// rings protocol of `bench/choose-vs-fixed.sh`). Returns an index.
fn one_standard_error(scored: &[Scored]) -> usize {
    let best = (0..scored.len())
        .max_by(|&a, &b| scored[a].psnr_db.total_cmp(&scored[b].psnr_db))
        .expect("at least one candidate");
    let errors = match scored[best].candidate.interpolation {
        Interpolation::SmoothRbf | Interpolation::Hsh2 => 2.0,
        _ => 1.0,
    };
    let b = &scored[best].folds_db;
    (0..scored.len())
        .find(|&i| {
            let d: Vec<f64> = b
                .iter()
                .zip(&scored[i].folds_db)
                .map(|(x, y)| x - y)
                .collect();
            let n = d.len() as f64;
            if n < 2.0 {
                return i == best;
            }
            let mean = d.iter().sum::<f64>() / n;
            let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
            mean <= errors * (var / n).sqrt()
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
        let b = c.best;
        opts.components = b.components;
        opts.color = b.color;
        opts.alignment = b.alignment;
        opts.quantization = b.quantization;
        opts.interpolation_space = b.interpolation_space;
        opts.interpolation = b.interpolation;
        return Ok((opts, Ok(c)));
    };
    let storage = space.quantization.unwrap_or(Quantization::F16);
    // Unaligned inside clusters (see `candidates`).
    let alignment = space.alignment.unwrap_or(if base.clusters > 1 {
        Alignment::None
    } else {
        Alignment::Auto
    });
    // Joint colour: at the same bytes it beat per-channel on every dataset
    // measured (bench/README.md), by 0.5–2 dB held-out on the RTI domes.
    let color = space.color.unwrap_or(ColorBasis::Joint);
    opts.color = color;
    opts.quantization = storage;
    opts.alignment = alignment;
    opts.interpolation_space = space.interpolation_space.unwrap_or_default();
    opts.components = match space.components {
        Some(p) => p,
        None => {
            let cells = HemisphereGrid::new(base.q, base.projection)?.len();
            components_within(
                space.budget,
                storage,
                alignment,
                color,
                cells,
                base.clusters,
            )
            .max(1)
        }
    };
    Ok((opts, Err(why)))
}

/// The choice as JSON (for `--json` and the model's `selection` metadata).
pub fn choice_json(c: &Choice, budget: usize) -> serde_json::Value {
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
            "bytes_per_pixel": s.candidate.bytes_per_pixel(),
            "psnr_db": s.psnr_db,
            "folds_db": s.folds_db,
        })).collect::<Vec<_>>(),
    })
}

/// What a user asks of `compress`: the fixed settings in `base` (grid,
/// threshold, interpolation, memory, statistics sample, non-negative refit;
/// its `components`, `color`, `alignment`, `quantization`,
/// `interpolation_space` and `clusters` are ignored), and for each setting
/// that may be chosen, `Some` to fix it or `None` to leave it to [`settle`].
/// The command line and the Python package both fill one, so that the same
/// request gives the same model byte for byte.
#[derive(Debug, Clone, PartialEq)]
pub struct Request {
    /// The fixed settings.
    pub base: CompressOptions,
    /// Eigencomponents P, or `None` for the most the budget allows.
    pub components: Option<usize>,
    /// Colour basis, or `None` to choose.
    pub color: Option<ColorBasis>,
    /// Alignment (`Auto` and `None` are chosen).
    pub alignment: Option<Alignment>,
    /// Coefficient storage, or `None` to choose.
    pub quantization: Option<Quantization>,
    /// Interpolation space, or `None` to choose.
    pub interpolation_space: Option<InterpolationSpace>,
    /// Clusters K, or `None` for [`default_clusters`].
    pub clusters: Option<usize>,
    /// Bytes per pixel, or `None` for [`default_budget`].
    pub budget: Option<usize>,
    /// Whether to choose by cross-validation (else fixed defaults).
    pub choose: bool,
}

impl Default for Request {
    fn default() -> Self {
        Request {
            base: CompressOptions::default(),
            components: None,
            color: None,
            alignment: None,
            quantization: None,
            interpolation_space: None,
            clusters: None,
            budget: None,
            choose: true,
        }
    }
}

/// What [`compress_request`] made.
#[derive(Debug, Clone)]
pub struct Compressed {
    /// The model, with the choice in its `selection` metadata.
    pub model: crate::precompute::model::Model,
    /// The choice, or why there was none.
    pub choice: std::result::Result<Choice, Skipped>,
    /// The budget in bytes per pixel it was made under.
    pub budget: usize,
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
    if let Some(b) = request.budget
        && !(1..=MAX_BUDGET).contains(&b)
    {
        return Err(Error::parameter(
            "budget",
            b,
            format!("give bytes per pixel from 1 to {MAX_BUDGET}"),
        ));
    }
    // Refused before the images are staged, not when the first fit starts.
    crate::precompute::align::check_bins(request.base.angle_bins)?;
    crate::precompute::basis::check_sample_pixels(
        "statistics_pixels",
        request.base.statistics_pixels,
    )?;
    // Images too big for one band are decoded once, not once per band and pass.
    let ds = ds.staged(request.base.memory_budget, progress)?;
    let budget = request.budget.unwrap_or(default_budget(&ds));
    let base = CompressOptions {
        components: request.components.unwrap_or(25),
        color: request.color.unwrap_or_default(),
        alignment: request.alignment.unwrap_or(Alignment::Auto),
        quantization: request.quantization.unwrap_or(Quantization::F16),
        interpolation_space: request.interpolation_space.unwrap_or_default(),
        clusters: request.clusters.unwrap_or_else(|| default_clusters(&ds)),
        ..request.base.clone()
    };
    let space = Space {
        budget,
        alignment: request.alignment,
        interpolation_space: request.interpolation_space,
        quantization: request.quantization,
        components: request.components,
        color: request.color,
    };
    let (options, choice) = settle(&ds, &base, &space, request.choose, progress)?;
    let mut model = compress(&ds, &options, progress)?;
    if let Ok(c) = &choice {
        model.info.selection = Some(choice_json(c, budget).to_string());
    }
    Ok(Compressed {
        model,
        choice,
        budget,
        options,
    })
}

/// The default model of `ds` under `budget` bytes per pixel: every setting
/// chosen ([`settle`] with nothing given) with [`default_clusters`], fitted
/// on all lights, with the choice recorded in its `selection` metadata.
pub fn default_model(
    ds: &Dataset,
    base: &CompressOptions,
    budget: usize,
    progress: &dyn Progress,
) -> Result<crate::precompute::model::Model> {
    let request = Request {
        base: base.clone(),
        budget: Some(budget),
        ..Request::default()
    };
    Ok(compress_request(ds, &request, progress)?.model)
}

/// Clusters the default model uses: 16 (measured with joint colour at the
/// default budgets: +6 dB eq. 17 on the HDR spheres at 78 B/px, +0.2 to
/// +0.35 dB held-out and lower ꟻLIP on the RTI domes at 27 B/px), fewer
/// where the image has fewer than 4096 pixels a cluster, 1 below that.
pub fn default_clusters(ds: &Dataset) -> usize {
    (ds.width * ds.height / 4096).clamp(1, 16)
}

/// The largest byte budget a pixel (1 MiB): more than any model stores
/// (f32 coefficients of 3 colour planes × every cell of the largest grid,
/// Q = 255, some 610 KB), so a larger one only hides a typing slip.
pub const MAX_BUDGET: usize = 1 << 20;

/// The default budget in bytes per pixel: 27 for 8-bit images, 78 for float.
pub fn default_budget(ds: &Dataset) -> usize {
    if ds.integer_images() { 27 } else { 78 }
}

/// Squared error and count of values, on 8-bit codes or linear values.
fn squared_error(truth: &[f32], test: &[f32], eight_bit: bool, srgb: bool) -> (f64, usize) {
    let sse = if eight_bit {
        crate::eval::metrics::squared_error_8bit(truth, test, srgb)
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
    use crate::input::imageio::{Encoding, Format};
    use crate::input::lp::LightEntry;

    /// An in-memory dataset of `w` pixels under a 30-light dome, pixel x
    /// colour c under light d given by `f(x, c, d)`.
    fn synthetic(w: usize, format: Format, f: impl Fn(usize, usize, [f64; 3]) -> f32) -> Dataset {
        let dirs = crate::precompute::interpolate::dome_directions(30);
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
            components: 8,
            color: ColorBasis::Joint,
            alignment: Alignment::None,
            quantization: Quantization::U8,
            clusters: 1,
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
            components: 3,
            quantization: Quantization::F16,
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
            color: ColorBasis::PerChannel,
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
            alignment: Some(Alignment::None),
            interpolation_space: None,
            quantization: Some(Quantization::F32),
            components: Some(8),
            color: Some(ColorBasis::PerChannel),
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
            crate::input::imageio::color::srgb_to_linear(code as f32 / 255.0)
        });
        assert_eq!(space_chosen(&photo), InterpolationSpace::Encoded);
    }

    #[test]
    fn candidates_fill_the_budget() {
        let ds = synthetic(8, Format::Jpeg, |_, _, d| d[2] as f32);
        let base = CompressOptions::default();
        let all = Space {
            budget: 27,
            alignment: None,
            interpolation_space: None,
            quantization: None,
            components: None,
            color: None,
        };
        let list = candidates(&ds, &base, &all).unwrap();
        assert_eq!(list.len(), 16);
        assert!(list.iter().all(|c| c.bytes_per_pixel() <= 27));
        assert!(list.contains(&Candidate {
            alignment: Alignment::None,
            interpolation_space: InterpolationSpace::Encoded,
            quantization: Quantization::U8,
            components: 9,
            color: ColorBasis::PerChannel,
            interpolation: Interpolation::Auto,
            clusters: 1,
        }));
        assert!(list.contains(&Candidate {
            alignment: Alignment::MajorAxis,
            interpolation_space: InterpolationSpace::Encoded,
            quantization: Quantization::U8,
            components: 25,
            color: ColorBasis::Joint,
            interpolation: Interpolation::Auto,
            clusters: 1,
        }));
        // Everything given: one candidate, nothing to choose.
        let fixed = Space {
            alignment: Some(Alignment::None),
            interpolation_space: Some(InterpolationSpace::Linear),
            quantization: Some(Quantization::F16),
            components: Some(3),
            color: Some(ColorBasis::Joint),
            ..all
        };
        let (opts, why) = settle(&ds, &base, &fixed, true, &Silent).unwrap();
        assert_eq!(why, Err(Skipped::NothingToChoose));
        assert_eq!(opts.components, 3);
        // Too few lights for folds: defaults within the budget.
        let few = ds.subset(&[0, 1, 2, 3, 4]).unwrap();
        let (opts, why) = settle(&few, &base, &all, true, &Silent).unwrap();
        assert_eq!(why, Err(Skipped::TooFewLights));
        assert_eq!(
            (opts.color, opts.quantization, opts.components),
            (ColorBasis::Joint, Quantization::F16, 12)
        );
    }

    #[test]
    fn within_one_standard_error_the_first_scored_wins() {
        let c = Candidate {
            alignment: Alignment::None,
            interpolation_space: InterpolationSpace::Linear,
            quantization: Quantization::U8,
            components: 8,
            color: ColorBasis::Joint,
            interpolation: Interpolation::Auto,
            clusters: 1,
        };
        let s = |folds: [f64; 5]| Scored {
            candidate: c,
            psnr_db: folds.iter().sum::<f64>() / 5.0,
            folds_db: folds.to_vec(),
        };
        // The second is 0.04 dB better on average, the folds disagree by more.
        let close = [
            s([23.05, 23.20, 23.55, 23.20, 22.77]),
            s([23.21, 23.36, 23.48, 23.13, 22.79]),
        ];
        assert_eq!(one_standard_error(&close), 0);
        // Better in every fold by 0.3 dB: the better one.
        let clear = [
            s([23.0, 23.1, 23.2, 23.3, 23.4]),
            s([23.3, 23.45, 23.5, 23.55, 23.7]),
        ];
        assert_eq!(one_standard_error(&clear), 1);
        // The smoothing spline ahead of the exact one by 1.5 standard
        // errors (the 4000×3000 relief dome's folds): the exact one; by
        // 0.3 dB in every fold: the smoothing spline.
        let smooth = |mut x: Scored| {
            x.candidate.interpolation = Interpolation::SmoothRbf;
            x
        };
        let edge = [
            s([31.80, 31.83, 31.81, 31.79, 31.48]),
            smooth(s([31.76, 31.90, 31.81, 31.86, 31.65])),
        ];
        assert_eq!(one_standard_error(&edge), 0);
        assert_eq!(
            one_standard_error(&[
                edge[0].clone(),
                s(edge[1].folds_db.clone().try_into().unwrap())
            ]),
            1
        );
        let ahead = [clear[0].clone(), smooth(clear[1].clone())];
        assert_eq!(one_standard_error(&ahead), 1);
    }

    #[test]
    fn bytes_per_pixel_of_candidates() {
        let c = Candidate {
            alignment: Alignment::MajorAxis,
            interpolation_space: InterpolationSpace::Linear,
            quantization: Quantization::U8,
            components: 8,
            color: ColorBasis::PerChannel,
            interpolation: Interpolation::Auto,
            clusters: 1,
        };
        assert_eq!(c.bytes_per_pixel(), 26);
        let joint = Candidate {
            color: ColorBasis::Joint,
            components: 25,
            ..c
        };
        assert_eq!(joint.bytes_per_pixel(), 27);
        let clustered = Candidate {
            clusters: 16,
            components: 23,
            ..joint
        };
        assert_eq!(clustered.bytes_per_pixel(), 27);
        let c = Candidate {
            alignment: Alignment::None,
            quantization: Quantization::F16,
            components: 13,
            ..c
        };
        assert_eq!(c.bytes_per_pixel(), 78);
    }
}
