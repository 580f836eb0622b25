//! The compression, stage by stage: the options checked and the reading
//! planned ([`plan`]); the model's arrays allocated ([`Outputs`]); pass 1,
//! alignment angles and the Gram matrix ([`pass_1`]); the global basis
//! ([`global_basis`]) and with clusters each cluster's
//! ([`cluster_bases`]); the projectors of the (cluster, angle bin) slots in
//! use ([`projectors`]) and the folded projection ([`fold`]); pass 2, the
//! coefficients ([`pass_2`]); their storage ([`store`]); the model
//! ([`assemble`]).

use super::*;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};

/// [`compress`], taking the basis from `shared` when a fit like this one
/// made it (and leaving its own there).
pub fn compress_sharing(
    ds: &Dataset,
    opts: &CompressOptions,
    progress: &dyn Progress,
    shared: Option<&SharedBases>,
) -> Result<Model> {
    match compress_rows(ds, opts, progress, shared, Pass2Rows::All)? {
        Made::Model(model) => Ok(*model),
        Made::Tile(_) => Err(Error::Invalid(
            "a whole compression made a row tile instead of a model".into(),
        )),
    }
}

/// Which pixels pass 2 projects, and where its values go or come from.
#[derive(Debug, Clone, Copy)]
pub enum Pass2Rows<'a> {
    /// Every pixel, into the model: the usual compression.
    All,
    /// Only the rows `first_row .. first_row + rows`, into the row tile
    /// file `path` (no model is made).
    Tile {
        /// The tile's first row.
        first_row: usize,
        /// Its rows.
        rows: usize,
        /// The tile file to write.
        path: &'a Path,
    },
    /// None: every pixel's values read from the tile files, which cover the
    /// rows in order, made by [`Pass2Rows::Tile`] of the same fit.
    FromTiles(&'a [PathBuf]),
}

/// What [`compress_rows`] made: the model, or a row tile.
#[derive(Debug)]
pub enum Made {
    /// The model.
    Model(Box<Model>),
    /// A row tile's file was written.
    Tile(TileSummary),
}

/// A row tile written by [`compress_rows`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TileSummary {
    /// Its first row.
    pub first_row: usize,
    /// Its rows.
    pub rows: usize,
    /// Bytes of its file.
    pub bytes: u64,
}

/// The compression, with pass 2 over the pixels `rows` says: every pixel
/// (the model), a row tile's (its file), or none (the values read from the
/// tiles). Every process of a tiled compression makes the same fit (pass 1,
/// the bases, the clusters, the fold: deterministic from the same images
/// and options), so only pass 2, which is per pixel, is split.
pub fn compress_rows(
    ds: &Dataset,
    opts: &CompressOptions,
    progress: &dyn Progress,
    shared: Option<&SharedBases>,
    rows: Pass2Rows,
) -> Result<Made> {
    let mut plan = plan(ds, opts)?;
    let tile = match rows {
        Pass2Rows::Tile {
            first_row,
            rows,
            path,
        } => {
            if rows == 0
                || first_row
                    .checked_add(rows)
                    .is_none_or(|end| end > ds.height)
            {
                return Err(Error::parameter(
                    "rows",
                    format!("{first_row}..{}", first_row.saturating_add(rows)),
                    format!(
                        "give rows within the image's 0..{}, at least one",
                        ds.height
                    ),
                ));
            }
            Some((first_row, rows, path))
        }
        _ => None,
    };
    let from_tiles = matches!(rows, Pass2Rows::FromTiles(_));
    let mut out = Outputs::allocate(&plan, opts, tile.is_some(), from_tiles)?;
    // A basis another fit made, when the fit shares one (no clusters).
    let shared = shared.filter(|_| opts.settings.clusters == 1);
    let known_basis = shared.and_then(|s| s.get(opts, plan.alignment, plan.p));
    let Statistics {
        acc,
        sample,
        mut negatives,
    } = pass_1(
        &mut plan,
        opts,
        known_basis.is_none(),
        &mut out.pixel_bins,
        progress,
    )?;
    let pca = global_basis(&plan, opts, acc, known_basis, shared, progress)?;
    let mut bases = if opts.settings.clusters > 1 {
        let (pixel_cluster, pcas, assignment, sample_cluster) = cluster_bases(
            &plan.source,
            opts,
            &pca,
            &out.pixel_bins,
            plan.aligned.then_some(&plan.rotations),
            sample.as_ref(),
            progress,
        )?;
        Bases {
            pcas,
            pixel_cluster,
            assignment,
            sample_cluster,
        }
    } else {
        Bases {
            pcas: vec![pca],
            pixel_cluster: Vec::new(),
            assignment: None,
            sample_cluster: Vec::new(),
        }
    };
    let mut slots = projectors(&plan, &bases, &out.pixel_bins, progress);
    slots.folded = fold(&plan, opts, sample.as_ref(), &bases, &slots, progress);
    drop(sample);
    let fingerprint = tiles::fit_fingerprint(
        ds,
        opts,
        [plan.n, plan.p, plan.sets, plan.bins.0],
        &bases.pcas,
        &slots.pairs,
        slots.folded.is_some(),
    );
    let (chosen_slot, quantization) = match rows {
        Pass2Rows::FromTiles(paths) => read_tiles(
            &plan,
            opts,
            &mut out,
            &mut negatives,
            fingerprint,
            paths,
            progress,
        )?,
        _ => {
            if let Some((first_row, rows, path)) = tile {
                plan.source.keep_rows(first_row, rows);
                let header = tiles::TileHeader {
                    first_row,
                    rows,
                    width: ds.width,
                    per_pixel: plan.sets * plan.p,
                    fingerprint,
                };
                out.tile = Some(tiles::TileWriter::create(path, header)?);
                (out.first_pixel, out.pixels) = (first_row * ds.width, rows * ds.width);
            }
            pass_2(
                &mut plan,
                opts,
                &bases,
                &slots,
                &mut out,
                &mut negatives,
                progress,
            )?
        }
    };
    if let (Some((first_row, rows, _)), Some(file)) = (tile, out.tile.take()) {
        let clamped = if negatives.in_pass_2 {
            negatives.clamped
        } else {
            0
        };
        let bytes = file.finish(&chosen_slot, clamped)?;
        return Ok(Made::Tile(TileSummary {
            first_row,
            rows,
            bytes,
        }));
    }
    if bases.assignment.is_some() {
        bases.pixel_cluster = chosen_slot.iter().map(|&c| c as u16).collect();
    }
    let coefficients = store(ds, opts, &plan, out, &bases, quantization, progress)?;
    assemble(ds, opts, &plan, bases, &slots, &chosen_slot, coefficients)
        .map(|m| Made::Model(Box::new(m)))
}

/// What a compression settles before it reads: the sizes, the alignment
/// as resolved, the statistics samples, and where the bands come from.
struct Plan<'a> {
    grid: HemisphereGrid,
    /// Cells of the grid, and eigencomponents P.
    n: usize,
    p: usize,
    color: ColorBasis,
    /// Values of one vector of the PCA, and vectors (coefficient sets) a pixel.
    dim: usize,
    sets: usize,
    alignment: Alignment,
    aligned: bool,
    bins: AngleBins,
    rotations: RotationTable,
    /// The statistics sample, and the part of it whose maps pass 1's Gram
    /// matrix sums (with clusters the global components are the clustering's
    /// features only; each cluster's own come from the whole sample).
    stats: StatisticsSample,
    gram_stats: StatisticsSample,
    /// Whether pass 1 gathers the statistics sample's light samples (for
    /// the clustering, without alignment, in several bands).
    gather: bool,
    source: BandSource<'a>,
    /// Coefficient values of the model: pixels × sets × P.
    len: usize,
}

/// The options checked against the dataset and its grid of `n` cells
/// (`dim` values a vector).
fn check_options(ds: &Dataset, opts: &CompressOptions, n: usize, dim: usize) -> Result<()> {
    let p = opts.settings.components;
    if p == 0 || p > dim {
        return Err(Error::parameter(
            "components",
            p,
            format!(
                "the Q = {} grid has {n} cells, use 1 to {dim} with {} colour",
                opts.q,
                opts.settings.color.name()
            ),
        ));
    }
    if opts.settings.clusters == 0 || opts.settings.clusters > u16::MAX as usize {
        return Err(Error::parameter(
            "clusters",
            opts.settings.clusters,
            format!("use 1 to {}", u16::MAX),
        ));
    }
    if opts.settings.clusters > ds.width * ds.height {
        return Err(Error::parameter(
            "clusters",
            opts.settings.clusters,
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
    check_statistics_sample(opts, ds.width * ds.height)
}

/// The plan of a compression of `ds` with `opts`.
fn plan<'a>(ds: &'a Dataset, opts: &CompressOptions) -> Result<Plan<'a>> {
    let grid = HemisphereGrid::new(opts.q, opts.projection)?;
    let n = grid.len();
    let p = opts.settings.components;
    let color = opts.settings.color;
    let dim = color.planes() * n;
    let sets = color.sets();
    check_options(ds, opts, n, dim)?;
    let sampling = CellSampling::new(&grid, &ds.directions(), opts.settings.interpolation)?
        .in_space(opts.settings.interpolation_space);
    let alignment = match opts.settings.alignment {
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
    let mut band_plan = ds.band_plan(opts.memory_budget)?;
    // Clustering without alignment, in several bands: pass 1 gathers the
    // statistics sample's light samples (within the memory budget: the
    // bands get what the sample leaves), the clustering is fitted on them,
    // and pass 2 assigns every pixel its cluster as it projects it. Else
    // the clustering reads the bands twice more (features, cluster sums).
    let sample_bytes = (w * h).min(opts.statistics_pixels) * ds.len() * 3 * 4 / 64 * 65;
    let mut gather = opts.settings.clusters > 1
        && !aligned
        && !stats.is_all()
        && ds.bands(&band_plan).len() > 1
        && sample_bytes <= opts.memory_budget / 4 * 3;
    if gather {
        match ds.band_plan(opts.memory_budget - sample_bytes) {
            Ok(p) => band_plan = p,
            Err(_) => gather = false,
        }
    }
    let bands = ds.bands(&band_plan);
    let len = w
        .checked_mul(h)
        .and_then(|px| px.checked_mul(sets * p))
        .ok_or_else(|| Error::Invalid(format!("{w}×{h} pixels × {p} components overflow")))?;
    let gram_stats = if opts.settings.clusters > 1 {
        StatisticsSample::new(w * h, opts.statistics_pixels.min(FEATURE_STATISTICS_PIXELS))
    } else {
        stats
    };
    Ok(Plan {
        grid,
        n,
        p,
        color,
        dim,
        sets,
        alignment,
        aligned,
        bins,
        rotations,
        stats,
        gram_stats,
        gather,
        source: BandSource {
            ds,
            sampling,
            bands,
            decoders: band_plan.decoders,
            kept: None,
        },
        len,
    })
}

/// The model's per-pixel arrays, allocated up front: a clear error instead
/// of an abort when they do not fit.
struct Outputs {
    /// Pass 1's angle bin of every pixel.
    pixel_bins: Vec<u16>,
    /// Pass 2's coefficients, in the storage they are made in: f16, or f32
    /// (8-bit codes are made from these), or the spill file.
    coefficients_f32: Vec<f32>,
    coefficients_f16: Vec<half::f16>,
    spill: Option<CoefficientSpill>,
    /// The first pixel and the pixels pass 2 stores: a row tile's (its f32
    /// values, whatever the storage, written to its file), or every pixel.
    first_pixel: usize,
    pixels: usize,
    tile: Option<tiles::TileWriter>,
}

impl Outputs {
    /// The arrays (none of the coefficients for a row tile, whose file is
    /// made when pass 2 starts).
    fn allocate(
        plan: &Plan,
        opts: &CompressOptions,
        tile: bool,
        from_tiles: bool,
    ) -> Result<Outputs> {
        let ds = plan.source.ds;
        let (sets, p) = (plan.sets, plan.p);
        let pixel_bins = zeroed(ds.width * ds.height, "the per-pixel angles")?;
        if tile {
            return Ok(Outputs {
                pixel_bins,
                coefficients_f32: Vec::new(),
                coefficients_f16: Vec::new(),
                spill: None,
                first_pixel: 0,
                pixels: 0,
                tile: None,
            });
        }
        // 8-bit codes need every value's range first: read in bands, pass 2's
        // f32 values wait in a temporary file (4 bytes × P a pixel, 8 GB at
        // 80 Mpx) and are encoded band by band when the ranges are known.
        let spilled = opts.settings.quantization.is_8bit() && plan.source.bands.len() != 1;
        // Row tiles are their own spill ([`read_tiles`]).
        let spill = if spilled && !from_tiles {
            Some(CoefficientSpill::new(sets * p, p)?)
        } else {
            None
        };
        let mut out = Outputs {
            pixel_bins,
            coefficients_f32: Vec::new(),
            coefficients_f16: Vec::new(),
            spill,
            first_pixel: 0,
            pixels: ds.width * ds.height,
            tile: None,
        };
        match opts.settings.quantization {
            Quantization::F16 => out.coefficients_f16 = zeroed(plan.len, "the coefficients")?,
            _ if spilled => {}
            _ => out.coefficients_f32 = zeroed(plan.len, "the coefficients")?,
        }
        Ok(out)
    }
}

/// Pass 1's results: the Gram sums, the gathered statistics sample, and the
/// negative sample values clamped so far.
struct Statistics {
    acc: GramAccumulator,
    sample: Option<Band>,
    negatives: Negatives,
}

/// The negative sample values clamped to 0: counted in pass 1, or in pass 2
/// when pass 1 did not read every value (a gathered sample).
struct Negatives {
    clamped: usize,
    in_pass_2: bool,
}

/// The note of the negative sample values clamped to 0.
fn note_negatives(progress: &dyn Progress, n: usize) {
    if n > 0 {
        progress.note(&format!(
            "{n} negative sample values (float images) were clamped to 0"
        ));
    }
}

/// Pass 1: every pixel's alignment angle into `pixel_bins` and the Gram
/// matrix of the statistics sample's maps (unaligned: only when `gram`, no
/// basis being known); the band kept when the image is one band.
fn pass_1(
    plan: &mut Plan,
    opts: &CompressOptions,
    gram: bool,
    pixel_bins: &mut [u16],
    progress: &dyn Progress,
) -> Result<Statistics> {
    let ds = plan.source.ds;
    let w = ds.width;
    let bands = plan.source.bands.clone();
    let single = bands.len() == 1;
    let passes = if opts.settings.clusters > 1 && !plan.gather {
        4
    } else {
        2
    };
    let reads = if single { 1 } else { passes * bands.len() };
    progress.begin("reading images", (reads * ds.len()) as u64);
    let mut acc = GramAccumulator::new(plan.dim);
    let mut negative_clamped = 0usize;
    let mut sample = plan.gather.then(|| Band::gathering(ds.len()));

    // A gathered sample of PFM or staged images is read straight from the
    // files (a few rows at a time: no band of the images in memory, 4.4 GB
    // of band copies fewer at 1024×1024 × 349), and pass 1's Gram matrix is made
    // from it band by band over the pixels and parts the bands would give:
    // the same sums. Negative values are then counted in pass 2, which reads
    // every value.
    let gathered = match &sample {
        Some(_) => {
            let pixels = plan.stats.offsets_in(0, w * ds.height);
            ds.gather_pixels(&pixels, progress)?.map(|g| (g, pixels))
        }
        None => None,
    };
    let negatives_in_pass_2 = gathered.is_some();
    let pass_1_bands: &[(usize, usize)] = if gathered.is_some() { &[] } else { &bands };
    if let Some((mut got, pixels)) = gathered {
        progress.advance(((bands.len() - 1) * ds.len()) as u64);
        encode_for(&plan.source.sampling, &mut got);
        for &(y0, rows) in &bands {
            let lo = pixels.partition_point(|&q| q < y0 * w);
            let hi = pixels.partition_point(|&q| q < (y0 + rows) * w);
            let sel: Vec<usize> = (lo..hi)
                .filter(|&i| plan.gram_stats.contains(pixels[i]))
                .collect();
            unaligned_gram(
                &plan.source.sampling,
                &got,
                Some(&sel),
                plan.color,
                &mut acc,
            );
        }
        sample = Some(got);
    }

    for &(y0, rows) in pass_1_bands {
        let band = plan.source.read((y0, rows), progress)?;
        negative_clamped += band.negative_clamped;
        let npx = band.pixels();
        if let Some(sample) = &mut sample {
            sample.append_pixels(&band, &plan.stats.offsets_in(y0 * w, npx));
        }
        if !plan.aligned && gram {
            let gs = plan.gram_stats;
            let sel = (!gs.is_all()).then(|| gs.offsets_in(y0 * w, npx));
            unaligned_gram(
                &plan.source.sampling,
                &band,
                sel.as_deref(),
                plan.color,
                &mut acc,
            );
        }
        if plan.aligned {
            aligned_gram(
                plan,
                opts,
                &band,
                y0,
                &mut pixel_bins[y0 * w..y0 * w + npx],
                &mut acc,
            );
        }
        if single {
            plan.source.kept = Some(band);
        }
    }
    progress.end();
    if !negatives_in_pass_2 {
        note_negatives(progress, negative_clamped);
    }
    Ok(Statistics {
        acc,
        sample,
        negatives: Negatives {
            clamped: negative_clamped,
            in_pass_2: negatives_in_pass_2,
        },
    })
}

/// The angle bins of a band's pixels (`y0` its first row) into `bins_out`,
/// and the Gram sums of the statistics sample's maps in the aligned frame
/// into `acc`. Partial sums over fixed runs of pixels are merged in order:
/// the same sums whatever the thread count (deterministic model bytes).
/// Partials are made a group at a time (a few per thread) so that memory
/// stays at a few N×N matrices; the merge order is the same.
fn aligned_gram(
    plan: &Plan,
    opts: &CompressOptions,
    band: &Band,
    y0: usize,
    bins_out: &mut [u16],
    acc: &mut GramAccumulator,
) {
    let per = GRAM_PART;
    let group = 2 * rayon::current_num_threads().max(1);
    for (g, group_bins) in bins_out.chunks_mut(per * group).enumerate() {
        let partial: Vec<GramAccumulator> = group_bins
            .par_chunks_mut(per)
            .enumerate()
            .map(|(t, out_bins)| {
                let start = (g * group + t) * per;
                aligned_gram_part(plan, opts, band, y0, start, out_bins)
            })
            .collect();
        for part in &partial {
            acc.merge(part);
        }
    }
}

/// [`aligned_gram`] of one run of pixels from `start` (in the band): the
/// maps of a chunk of pixels, built cell by cell from contiguous runs of
/// the band (cell-major) and rotated into the aligned frame, are the
/// columns of one Gram update.
fn aligned_gram_part(
    plan: &Plan,
    opts: &CompressOptions,
    band: &Band,
    y0: usize,
    start: usize,
    out_bins: &mut [u16],
) -> GramAccumulator {
    let (n, sets) = (plan.n, plan.sets);
    let joint = plan.color == ColorBasis::Joint;
    let w = plan.source.ds.width;
    let gram_stats = plan.gram_stats;
    let mut local = GramAccumulator::new(plan.dim);
    let mut mt = Vec::new();
    let mut cols = Vec::new();
    let mut batch = ColumnBatch::new(plan.dim, GRAM_BATCH);
    let mut maps = vec![0.0f32; 3 * n];
    let mut scratch = vec![0.0f32; n];
    let mut rot = vec![0.0f32; n];
    let end = start + out_bins.len();
    let mut chunk_bins = Vec::new();
    for p0 in (start..end).step_by(CHUNK) {
        let cnt = CHUNK.min(end - p0);
        // Every pixel's map gives its angle; only the statistics sample's
        // pixels enter the Gram sums.
        chunk_maps(&plan.source.sampling, band, p0, cnt, &mut mt);
        chunk_bins.clear();
        for j in 0..cnt {
            pixel_of_chunk(&mt, 3 * cnt, j, &mut maps);
            let b = pixel_bin(&plan.grid, &maps, opts.threshold, plan.bins, &mut scratch);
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
            let inv = plan.rotations.inverse(chunk_bins[j]);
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
}

/// The global PCA of pass 1's Gram sums `acc` (with clusters at least the
/// clustering's features), or the basis `known` that a like fit made
/// (then left in `shared`).
fn global_basis(
    plan: &Plan,
    opts: &CompressOptions,
    acc: GramAccumulator,
    known: Option<Pca>,
    shared: Option<&SharedBases>,
    progress: &dyn Progress,
) -> Result<Pca> {
    // Clustering wants at least the feature components from the global PCA.
    let global_p = if opts.settings.clusters > 1 {
        plan.p.max(CLUSTER_FEATURES.min(plan.dim))
    } else {
        plan.p
    };
    progress.begin("eigen-decomposition", 1);
    let pca = match known {
        Some(pca) => pca,
        None => {
            let pca = basis::pca(&acc, global_p, opts.centred)?;
            if let Some(s) = shared {
                s.put(opts, plan.alignment, &pca);
            }
            pca
        }
    };
    progress.advance(1);
    progress.end();
    Ok(pca)
}

/// The eigencomponents: one PCA, or each cluster's with every pixel's
/// cluster (or pass 2's assignment, with the gathered sample's clusters).
struct Bases {
    pcas: Vec<Pca>,
    pixel_cluster: Vec<u16>,
    assignment: Option<ClusterAssignment>,
    sample_cluster: Vec<u16>,
}

/// The (cluster, angle bin) pairs in use in order, their projectors, and
/// each pixel's slot among them (empty when one projector serves all, or
/// when pass 2 assigns the clusters: the slots are then the clusters);
/// with the projection folded into the interpolation where it is.
struct Slots {
    pairs: Vec<(u16, u16)>,
    projectors: Vec<Projector>,
    pixel_slot: Vec<u32>,
    folded: Option<FoldedJob>,
}

/// The projectors of the (cluster, bin) pairs in use.
fn projectors(plan: &Plan, bases: &Bases, pixel_bins: &[u16], progress: &dyn Progress) -> Slots {
    let px_total = pixel_bins.len();
    let cluster = |px: usize| bases.pixel_cluster.get(px).copied().unwrap_or(0);
    let pairs: Vec<(u16, u16)> = if bases.assignment.is_some() {
        (0..bases.pcas.len() as u16).map(|c| (c, 0)).collect()
    } else {
        let mut pairs: Vec<(u16, u16)> = pixel_bins
            .iter()
            .enumerate()
            .map(|(i, &b)| (cluster(i), b))
            .collect();
        pairs.sort_unstable();
        pairs.dedup();
        pairs
    };
    progress.begin("rotating eigencomponents", pairs.len() as u64);
    let projectors: Vec<Projector> = pairs
        .par_iter()
        .map(|&(c, b)| {
            let rot = plan.aligned.then(|| plan.rotations.forward(b as usize));
            let pr = projector(&bases.pcas[c as usize], rot, plan.color.planes());
            progress.advance(1);
            pr
        })
        .collect();
    progress.end();
    let pixel_slot: Vec<u32> = if pairs.len() > 1 && bases.assignment.is_none() {
        (0..px_total)
            .into_par_iter()
            .map(|px| {
                pairs
                    .binary_search(&(cluster(px), pixel_bins[px]))
                    .expect("every pair has a projector") as u32
            })
            .collect()
    } else {
        Vec::new()
    };
    Slots {
        pairs,
        projectors,
        pixel_slot,
        folded: None,
    }
}

/// Folded projections (unaligned models): exact where the cells are linear
/// in the samples; for encoded values fitted on sample pixels at hand (the
/// gathered `sample`, or the one band kept) and kept only where they check
/// out on others.
fn fold(
    plan: &Plan,
    opts: &CompressOptions,
    sample: Option<&Band>,
    bases: &Bases,
    slots: &Slots,
    progress: &dyn Progress,
) -> Option<FoldedJob> {
    if !opts.fold || plan.aligned {
        return None;
    }
    let ds = plan.source.ds;
    let px_total = ds.width * ds.height;
    let source = match (sample, &plan.source.kept) {
        (Some(band), _) => Some(FoldSource {
            band,
            global: plan.stats.offsets_in(0, px_total),
            slots: bases.sample_cluster.iter().map(|&c| c as u32).collect(),
        }),
        (None, Some(band)) => Some(FoldSource {
            band,
            global: (0..px_total).collect(),
            slots: if slots.pixel_slot.is_empty() {
                vec![0; px_total]
            } else {
                slots.pixel_slot.clone()
            },
        }),
        _ => None,
    };
    progress.begin("folding the projection", 1);
    let units = match (ds.integer_images(), ds.integer_encoding) {
        (false, _) => Units::Linear,
        (true, crate::image::Encoding::Srgb) => Units::Srgb8,
        (true, _) => Units::Linear8,
    };
    let job = make_fold(
        &plan.source.sampling,
        &ds.directions(),
        opts.expected_mse.map(|mse| (mse, units)),
        plan.color,
        plan.p,
        &slots.projectors,
        bases.assignment.as_ref(),
        source,
    );
    progress.advance(1);
    progress.end();
    job
}

/// What pass 2 reads: the plan, the options, the bases and the slots.
struct Pass2<'a, 'd> {
    plan: &'a Plan<'d>,
    opts: &'a CompressOptions,
    bases: &'a Bases,
    slots: &'a Slots,
    kernel: crate::synthesis::kernel::Kernel,
    progress: &'a dyn Progress,
}

/// What pass 2 writes besides the coefficients: each pixel's chosen slot,
/// a band's values on their way to the spill file, and whether a value
/// went past the f16 range (with the largest).
struct Pass2State {
    chosen_slot: Vec<u32>,
    band_values: Vec<f32>,
    overflow: AtomicBool,
    largest: AtomicU32,
}

/// Pass 2: the coefficients, stored as they are made when the storage is
/// f32 or f16 (8-bit codes need every value's range first). Values past the
/// f16 range (very bright HDR data) are found as they are made; the pass is
/// then repeated into f32, so no stored value is infinite. Each pixel's
/// slot as pass 2 chooses it among its neighbours' angles, or its cluster
/// as pass 2 assigns it; and the storage used.
fn pass_2(
    plan: &mut Plan,
    opts: &CompressOptions,
    bases: &Bases,
    slots: &Slots,
    out: &mut Outputs,
    negatives: &mut Negatives,
    progress: &dyn Progress,
) -> Result<(Vec<u32>, Quantization)> {
    let px_total = out.pixels;
    let mut state = Pass2State {
        chosen_slot: if plan.aligned || bases.assignment.is_some() {
            zeroed(px_total, "the chosen angles")?
        } else {
            vec![0; px_total]
        },
        band_values: Vec::new(),
        overflow: AtomicBool::new(false),
        largest: AtomicU32::new(0),
    };
    let pass = Pass2 {
        plan,
        opts,
        bases,
        slots,
        kernel: crate::synthesis::kernel::Kernel::Auto.resolve(),
        progress,
    };
    let mut quantization = opts.settings.quantization;
    for attempt in 0..2 {
        if attempt == 1 {
            if !state.overflow.load(Ordering::Relaxed) {
                break;
            }
            out.coefficients_f16 = Vec::new();
            out.coefficients_f32 = zeroed(plan.len, "the coefficients")?;
        }
        progress.begin("projecting", px_total as u64);
        plan.source.each(progress, |y0, band| {
            if attempt == 0 && negatives.in_pass_2 {
                negatives.clamped += band.negative_clamped;
            }
            let f16 = attempt == 0 && quantization == Quantization::F16 && out.tile.is_none();
            pass.project_band(out, &mut state, f16, y0, band)
        })?;
        progress.end();
        if attempt == 0 && negatives.in_pass_2 {
            note_negatives(progress, negatives.clamped);
        }
        if attempt == 0 && state.overflow.load(Ordering::Relaxed) {
            progress.note(&format!(
                "coefficients reach {:.4e}, past the f16 range (±65504): stored as f32 instead \
                 (or scale the input images down)",
                f32::from_bits(state.largest.load(Ordering::Relaxed))
            ));
            quantization = Quantization::F32;
        }
    }
    plan.source.kept = None;
    Ok((state.chosen_slot, quantization))
}

impl Pass2<'_, '_> {
    /// The candidate projectors of pixel `g` (in the image) into `list`, its
    /// own first. Aligned, the angles of its 8 neighbours are candidates
    /// too: a near-isotropic map's major axis is unstable, and an angle
    /// that fits it worse than its neighbours' shows as an isolated outlier
    /// pixel (speckle).
    fn candidates<'s>(&'s self, pixel_bins: &[u16], g: usize, list: &mut Candidates<'s>) {
        let slots = self.slots;
        if slots.pixel_slot.is_empty() {
            list.push((0, &slots.projectors[0]));
            return;
        }
        let own = slots.pixel_slot[g];
        list.push((own, &slots.projectors[own as usize]));
        if !self.plan.aligned {
            return;
        }
        let (w, h) = (self.plan.source.ds.width, self.plan.source.ds.height);
        let cluster = slots.pairs[own as usize].0;
        let (x, y) = (g % w, g / w);
        for yy in y.saturating_sub(1)..(y + 2).min(h) {
            for xx in x.saturating_sub(1)..(x + 2).min(w) {
                let key = (cluster, pixel_bins[yy * w + xx]);
                let Ok(slot) = slots.pairs.binary_search(&key) else {
                    continue;
                };
                let slot = slot as u32;
                if list.iter().all(|&(s, _)| s != slot) {
                    list.push((slot, &slots.projectors[slot as usize]));
                }
            }
        }
    }

    /// Pass 2 on one band (`y0` its first row): its pixels' coefficients
    /// into the f16 array (`f16`), the f32 one or the spill file.
    fn project_band(
        &self,
        out: &mut Outputs,
        state: &mut Pass2State,
        f16: bool,
        y0: usize,
        band: &Band,
    ) -> Result<()> {
        let (plan, opts, bases, slots) = (self.plan, self.opts, self.bases, self.slots);
        let w = plan.source.ds.width;
        let (sets, p) = (plan.sets, plan.p);
        let npx = band.pixels();
        // Pixels from the first that `out` stores (a row tile's own).
        let at = y0 * w - out.first_pixel;
        let range = at * sets * p..(at + npx) * sets * p;
        // Pixels a work item projects: clusters assigned here take larger
        // items, so that each cluster's matrix product has enough pixels to
        // pay for packing its projector.
        let item = if bases.assignment.is_some() {
            ASSIGNED_CHUNK
        } else {
            CHUNK
        };
        // One projector for all (unaligned, unclustered), else each pixel's own.
        let uniform = (!plan.aligned && opts.settings.clusters == 1).then(|| &slots.projectors[0]);
        let pixel_bins = &out.pixel_bins;
        let pick = candidates(|px, list| self.candidates(pixel_bins, y0 * w + px, list));
        // project_assigned makes the vectors from dense weights.
        let dense = bases
            .assignment
            .is_some()
            .then(|| DenseWeights::of(&plan.source.sampling, band))
            .flatten();
        let job = ProjectionJob {
            sampling: &plan.source.sampling,
            band,
            color: plan.color,
            p,
            uniform,
            pick: &pick,
            kernel: self.kernel,
            dense: dense.as_ref(),
            folded: slots.folded.as_ref(),
            encoded: plan.source.sampling.space == InterpolationSpace::Encoded,
        };
        let project = |ci: usize,
                       out: &mut [f32],
                       chosen: &mut [u32],
                       mt: &mut Vec<f32>,
                       maps: &mut Vec<f32>,
                       nn: &mut nonnegative::Scratch| {
            let nn = opts.nonnegative.then_some(nn);
            match &bases.assignment {
                Some(a) => {
                    project_assigned(&job, a, &slots.projectors, ci * item, out, chosen, mt, nn)
                }
                None => project_pixels(
                    &job,
                    ci * item,
                    out,
                    mt,
                    maps,
                    nn,
                    plan.aligned.then_some(chosen),
                ),
            }
            self.progress.advance((out.len() / (sets * p)) as u64);
        };
        let chosen = &mut state.chosen_slot[at..at + npx];
        if f16 {
            let (overflow, largest) = (&state.overflow, &state.largest);
            out.coefficients_f16[range]
                .par_chunks_mut(item * sets * p)
                .zip(chosen.par_chunks_mut(item))
                .enumerate()
                .for_each_init(
                    || (Vec::new(), Vec::new(), Vec::new(), Default::default()),
                    |(mt, maps, tmp, nn), (ci, (chunk, chosen))| {
                        tmp.resize(chunk.len(), 0.0f32);
                        project(ci, tmp, chosen, mt, maps, nn);
                        if let Some(big) = past_f16(tmp) {
                            overflow.store(true, Ordering::Relaxed);
                            largest.fetch_max(big.to_bits(), Ordering::Relaxed);
                        }
                        use half::slice::HalfFloatSliceExt;
                        chunk.convert_from_f32_slice(tmp);
                    },
                );
            return Ok(());
        }
        // 8-bit codes of an image read in bands: the band's values go to the
        // spill file; a row tile's to its file; else straight into the image's.
        let values: &mut [f32] = if out.spill.is_some() || out.tile.is_some() {
            state.band_values.clear();
            state.band_values.resize(npx * sets * p, 0.0);
            &mut state.band_values
        } else {
            &mut out.coefficients_f32[range]
        };
        values
            .par_chunks_mut(item * sets * p)
            .zip(chosen.par_chunks_mut(item))
            .enumerate()
            .for_each_init(
                || (Vec::new(), Vec::new(), Default::default()),
                |(mt, maps, nn), (ci, (chunk, chosen))| project(ci, chunk, chosen, mt, maps, nn),
            );
        if let Some(spill) = out.spill.as_mut() {
            let clusters = band_clusters(bases, chosen, y0 * w);
            spill.put(y0 * w, &mut state.band_values, clusters)?;
        }
        if let Some(tile) = out.tile.as_mut() {
            let clusters = band_clusters(bases, chosen, y0 * w);
            tile.append(y0 * w, &state.band_values, &clusters, p)?;
        }
        Ok(())
    }
}

/// The clusters of pixels from `first` whose pass 2 slots are `chosen`
/// (for the spill's ranges): pass 2's own when it assigns them, else the
/// clustering's; empty when there is one.
fn band_clusters(bases: &Bases, chosen: &[u32], first: usize) -> Vec<u16> {
    if bases.assignment.is_some() {
        chosen.iter().map(|&c| c as u16).collect()
    } else if bases.pixel_cluster.is_empty() {
        Vec::new()
    } else {
        bases.pixel_cluster[first..first + chosen.len()].to_vec()
    }
}

/// Pass 2's place taken by row tiles: each pixel's slot and values read
/// from the tile files `paths` (in order, covering every row once, made by
/// this fit: `fingerprint`) into `out` as pass 2 would have stored them (f16
/// with the same fall-back to f32 past its range, f32, or the spill). The
/// negative samples the tiles counted are noted when pass 2 counts them.
#[allow(clippy::too_many_arguments)]
fn read_tiles(
    plan: &Plan,
    opts: &CompressOptions,
    out: &mut Outputs,
    negatives: &mut Negatives,
    fingerprint: u64,
    paths: &[PathBuf],
    progress: &dyn Progress,
) -> Result<(Vec<u32>, Quantization)> {
    let ds = plan.source.ds;
    let (w, h) = (ds.width, ds.height);
    let per_pixel = plan.sets * plan.p;
    let mut chosen_slot: Vec<u32> = zeroed(w * h, "the chosen slots")?;
    let mut quantization = opts.settings.quantization;
    let mut values = Vec::new();
    // An 8-bit model read in bands: the tiles are its spill.
    let spilled = quantization.is_8bit() && plan.source.bands.len() != 1;
    let (mut segments, mut scans) = (Vec::new(), Vec::new());
    for attempt in 0..2 {
        let f16 = attempt == 0 && quantization == Quantization::F16;
        let (mut overflow, mut largest) = (false, 0.0f32);
        let mut next_row = 0usize;
        let mut clamped = 0usize;
        progress.begin("reading row tiles", (w * h) as u64);
        for path in paths {
            let mut r = tiles::TileReader::open(path)?;
            let t = r.header;
            let shown = crate::error::escaped(path);
            if t.width != w || t.per_pixel != per_pixel || t.fingerprint != fingerprint {
                return Err(Error::Invalid(format!(
                    "row tile {shown} was made by another fit ({} pixels a row, {} values a \
                     pixel; this fit makes {w} and {per_pixel}, or other bases): make every \
                     tile with the same dataset, options and eigenlight build",
                    t.width, t.per_pixel
                )));
            }
            if t.first_row != next_row || t.rows == 0 || t.first_row + t.rows > h {
                return Err(Error::Invalid(format!(
                    "row tile {shown} holds rows {}..{}, but the next rows are {next_row}..: \
                     give the tiles of rows 0..{h} in order, each row once",
                    t.first_row,
                    t.first_row + t.rows
                )));
            }
            let first = t.first_row * w;
            let npx = t.rows * w;
            r.slots(path, &mut chosen_slot[first..first + npx])?;
            next_row = t.first_row + t.rows;
            clamped += r.negatives;
            if spilled {
                // Read in place by the encoding, its ranges from the trailer.
                scans.push(r.scan.clone());
                segments.push(r.into_segment(first * per_pixel));
                progress.advance(npx as u64);
                continue;
            }
            // The values a piece of rows at a time (a spill's band, or a
            // slice of the image's arrays).
            let piece_rows = (SPILL_READ_BYTES / (w * per_pixel * 4).max(1)).clamp(1, t.rows);
            for y in (t.first_row..t.first_row + t.rows).step_by(piece_rows) {
                progress.checkpoint()?;
                let n = piece_rows.min(t.first_row + t.rows - y) * w;
                let range = y * w * per_pixel..(y * w + n) * per_pixel;
                if f16 {
                    values.resize(n * per_pixel, 0.0f32);
                    r.values(path, &mut values)?;
                    if let Some(big) = past_f16(&values) {
                        overflow = true;
                        largest = largest.max(big);
                    }
                    use half::slice::HalfFloatSliceExt;
                    out.coefficients_f16[range].convert_from_f32_slice(&values);
                } else {
                    r.values(path, &mut out.coefficients_f32[range])?;
                }
                progress.advance(n as u64);
            }
        }
        progress.end();
        if next_row != h {
            return Err(Error::Invalid(format!(
                "the row tiles cover rows 0..{next_row} of {h}: give the tiles of every row"
            )));
        }
        if attempt == 0 && negatives.in_pass_2 {
            negatives.clamped = clamped;
            note_negatives(progress, clamped);
        }
        if spilled {
            out.spill = Some(CoefficientSpill::over_tiles(
                per_pixel,
                plan.p,
                std::mem::take(&mut segments),
                &scans,
            ));
        }
        if !overflow {
            break;
        }
        progress.note(&format!(
            "coefficients reach {largest:.4e}, past the f16 range (±65504): stored as f32 instead \
             (or scale the input images down)"
        ));
        quantization = Quantization::F32;
        out.coefficients_f16 = Vec::new();
        out.coefficients_f32 = zeroed(plan.len, "the coefficients")?;
    }
    Ok((chosen_slot, quantization))
}

/// The coefficients as the model stores them: 8-bit codes (a coded
/// model's with their quantiser steps), f16 or f32.
fn store(
    ds: &Dataset,
    opts: &CompressOptions,
    plan: &Plan,
    out: Outputs,
    bases: &Bases,
    mut quantization: Quantization,
    progress: &dyn Progress,
) -> Result<Coefficients> {
    let (p, sets, len) = (plan.p, plan.sets, plan.len);
    let k_clusters = bases.pcas.len();
    let pixel_cluster = &bases.pixel_cluster;
    let fineness = crate::model::coded_step_fineness(ds.integer_images());
    if let Some(mut spill) = out.spill {
        if let Some(bad) = spill.first_not_finite()? {
            return Err(not_finite(bad));
        }
        let (lo, hi) = spill.ranges(k_clusters)?;
        if !u8_range_fits(&lo, &hi) {
            progress.note(TOO_WIDE_FOR_U8);
            return Ok(Coefficients::F32(spill.into_f32(len)?));
        }
        let coded = (opts.settings.quantization == Quantization::Webp).then_some(fineness);
        return spill.encode(len, pixel_cluster, &lo, &hi, coded);
    }
    let coefficients_f32 = out.coefficients_f32;
    if let Some(bad) = coefficients_f32.iter().position(|v| !v.is_finite()) {
        return Err(not_finite(bad));
    }
    if quantization.is_8bit() {
        let (lo, hi) =
            crate::model::group_ranges(&coefficients_f32, p, sets, pixel_cluster, k_clusters);
        if !u8_range_fits(&lo, &hi) {
            progress.note(TOO_WIDE_FOR_U8);
            quantization = Quantization::F32;
        }
    }
    Ok(match quantization {
        Quantization::F16 => Coefficients::F16(out.coefficients_f16),
        q => Coefficients::quantize_coded(
            coefficients_f32,
            (p, sets),
            pixel_cluster,
            k_clusters,
            q,
            fineness,
        ),
    })
}

/// The share of variance each of the `p` components captures: for
/// clusters, of the variance within the clusters, weighted by their sizes.
fn energy(pcas: &[Pca], pixel_cluster: &[u16], p: usize) -> Vec<f64> {
    if pcas.len() == 1 {
        return pcas[0].energy();
    }
    let mut sizes = vec![0.0f64; pcas.len()];
    for &c in pixel_cluster {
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
}

/// The model, with a coded model's planes (not when the range fell back to
/// f32).
fn assemble(
    ds: &Dataset,
    opts: &CompressOptions,
    plan: &Plan,
    bases: Bases,
    slots: &Slots,
    chosen_slot: &[u32],
    coefficients: Coefficients,
) -> Result<Model> {
    let angle_bins = if plan.aligned {
        chosen_slot
            .iter()
            .map(|&s| slots.pairs[s as usize].1)
            .collect()
    } else {
        Vec::new()
    };
    let pcas = &bases.pcas;
    let sampling = &plan.source.sampling;
    let mut model = Model {
        info: ModelInfo {
            width: ds.width,
            height: ds.height,
            q: opts.q,
            projection: opts.projection,
            components: plan.p,
            color: plan.color,
            alignment: plan.alignment,
            angle_bins: plan.bins.0,
            threshold: opts.threshold,
            centred: opts.centred,
            interpolation: sampling.method,
            interpolation_space: sampling.space,
            input_encoding: ds.integer_encoding,
            lights: ds.len(),
            energy: energy(pcas, &bases.pixel_cluster, plan.p),
            basis_kind: crate::model::BasisKind::Pca,
            selection: None,
            clusters: pcas.len(),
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
        cluster: bases.pixel_cluster,
        covered: sampling.covered.clone(),
        coded: None,
    };
    if opts.settings.quantization == Quantization::Webp
        && opts.code_planes
        && matches!(model.coefficients, Coefficients::U8 { .. })
    {
        model.code_planes(opts.settings.plane_quality)?;
    }
    Ok(model)
}
