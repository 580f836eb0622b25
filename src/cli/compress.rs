//! `eigenlight compress`: dataset → model.

use super::args::named;
use super::progress::Bars;
use anyhow::{Context, Result, bail};
use eigenlight::error::escaped;
use eigenlight::image::MAX_PIXELS;
use eigenlight::input::dataset::{Dataset, StageValues};
use eigenlight::model::grid::{self, Projection};
use eigenlight::model::rotation;
use eigenlight::model::{Alignment, ColorBasis, Quantization};
use eigenlight::model::{Interpolation, InterpolationSpace};
use eigenlight::precompute::choose;
use eigenlight::precompute::compress::{CompressOptions, GivenSettings};
use eigenlight::precompute::tiles;
use serde_json::json;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The dataset: a folder holding one .lp file, or the .lp file.
    pub dataset: PathBuf,
    /// The model file to write (.safetensors); with --tile, the row tile's
    /// file.
    #[arg(short, long, required_unless_present = "stage_part")]
    pub output: Option<PathBuf>,
    /// Grid size Q of the reflection maps (Q×Q raster, inscribed disc), 3 to 255.
    #[arg(long, default_value_t = 21, value_parser = super::args::count(grid::MIN_Q, grid::MAX_Q))]
    pub grid: usize,
    /// Grid projection: equidistant (the paper's) or equal-area.
    #[arg(long, default_value = Projection::Equidistant.name(), value_parser = named::<Projection>())]
    pub projection: Projection,
    /// Number of eigencomponents P (default: the most the --budget allows).
    #[arg(long, short = 'p')]
    pub components: Option<usize>,
    /// Colour basis: joint (each eigencomponent a coloured map, P
    /// coefficients a pixel) or per-channel (grey components shared by the
    /// colour planes, 3P coefficients a pixel, the paper's). Default: chosen
    /// by cross-validation (joint with --choose off).
    #[arg(long, value_parser = named::<ColorBasis>())]
    pub color: Option<ColorBasis>,
    /// Alignment: major-axis (the paper's), none (plain PCA), or auto
    /// (chosen by cross-validation; with --choose off, major-axis when the
    /// lights sit on the cell centres or P ≤ 10, else none). Default auto.
    #[arg(long, value_parser = named::<Alignment>())]
    pub align: Option<Alignment>,
    /// Alignment threshold: cells with R+G+B at least this fraction of the map's maximum.
    #[arg(long, default_value_t = eigenlight::precompute::align::DEFAULT_THRESHOLD)]
    pub threshold: f32,
    /// Alignment angle bins over the full circle (360: 1° steps), 1 to 65535.
    #[arg(long, default_value_t = rotation::DEFAULT_BINS, value_parser = super::args::count(1, rotation::MAX_BINS))]
    pub angle_bins: usize,
    /// Do not subtract the mean map before PCA (the paper's plain PCA).
    #[arg(long)]
    pub uncentred: bool,
    /// Clustered PCA (Sloan et al. 2003): group the pixels into K clusters
    /// (k-means on their first 16 global PCA coefficients), each with its
    /// own mean and P components; a pixel stores its cluster (2 bytes).
    /// 1: one basis for all pixels. Default: 16 where the image has 4096
    /// pixels a cluster or more (fewer clusters on smaller images); the
    /// cluster id counts in the budget. Cross-validation keeps this K.
    /// 1 to 256.
    #[arg(long, value_parser = super::args::count(1, super::args::MAX_CLUSTERS))]
    pub clusters: Option<usize>,
    /// Gather the PCA statistics (the Gram matrices, global and per
    /// cluster) from a deterministic random sample of about this many
    /// pixels; every pixel is still projected. Images up to this size use
    /// every pixel; 0: every pixel whatever the size (slower on big images:
    /// a joint colour Gram costs ~640 k multiply-adds a pixel). A sample
    /// holds at least 256 pixels, and P + 1 maps a cluster.
    #[arg(
        long,
        default_value_t = eigenlight::precompute::compress::STATISTICS_PIXELS,
        value_parser = super::args::count(0, MAX_PIXELS)
    )]
    pub statistics_pixels: usize,
    /// Refit each pixel's coefficients so that its reflection maps, and so
    /// every relight under non-negative light, hold no negative light (the
    /// plain least-squares maps ring below zero where the data are 0:
    /// shadows, beside highlights). Measured on `spheres`, it costs 4 dB
    /// (eq. 17) and raises ꟻLIP, so by default `relight` clamps and counts
    /// the negative pixels instead.
    #[arg(long)]
    pub nonnegative: bool,
    /// Coefficient storage: webp (a coded model: 8-bit codes of one
    /// quantiser step, each plane a WebP image, side information in f16),
    /// u8 (8-bit with per-component scale and offset), f16 or f32.
    /// Default: webp.
    #[arg(long, value_parser = named::<Quantization>())]
    pub quantize: Option<Quantization>,
    /// WebP quality of a coded model's planes (`--quantize webp`), 0 to
    /// 100. Default: chosen with P by the rate–distortion chooser.
    #[arg(long, value_parser = super::args::count(0, 100))]
    pub plane_quality: Option<usize>,
    /// Bits of a coded model's basis values: 16 (f16) or 8 (a code with an
    /// offset and scale per cluster and component: half the side
    /// information's bytes). Default: chosen with P by the rate–distortion
    /// chooser (16 where P is fixed without a --budget).
    #[arg(long, value_parser = super::args::basis_bits)]
    pub basis_bits: Option<u8>,
    /// How lights become grid cells: direct (lights on the cell centres),
    /// rbf (spline, exact at the lights), smooth-rbf (a smoothing spline:
    /// follows noise and shadow edges less), hsh2 (9-term
    /// hemispherical-harmonics fit), nearest, or auto (direct or rbf; with
    /// --choose auto, smooth-rbf and hsh2 are tried too).
    #[arg(long, default_value = Interpolation::Auto.name(), value_parser = named::<Interpolation>())]
    pub interpolation: Interpolation,
    /// What is interpolated between irregular lights: `linear` values, or
    /// the images' `encoded` (sRGB) values, decoded to linear afterwards
    /// (often better for 8-bit photographs; the model stays linear).
    /// Default: chosen (linear with --choose off).
    #[arg(long, value_parser = named::<InterpolationSpace>())]
    pub interpolate_in: Option<InterpolationSpace>,
    /// Bytes per pixel of the whole model file (header, side information,
    /// every plane, over the pixels), e.g. 3.5. Default: 4 for 8-bit images
    /// (CNR relight writes 2.5–8.7 B/px for its best basis on real domes),
    /// 24 for float images. A coded model (the default storage) is cut to
    /// the components and plane quality that fit by the rate–distortion
    /// chooser; raw storages to the components that fit.
    #[arg(long, value_parser = super::args::budget)]
    pub budget: Option<f64>,
    /// `auto`: the settings not given (alignment, interpolation space,
    /// storage, P within the budget) are chosen by cross-validation over
    /// the lights (5 folds, every 5th light held out, scored in the data's
    /// own encoding on a sample of 4096 pixels), then fitted on all lights;
    /// `off`: fixed defaults.
    #[arg(long, value_enum, default_value_t = Choose::Auto)]
    pub choose: Choose,
    /// Memory for decoded samples held at once, in MiB (larger datasets are
    /// streamed in bands of rows, each image decoded once per band and
    /// pass); 16 to 16777216.
    #[arg(long, default_value_t = 1024, value_parser = super::args::memory_mib())]
    pub memory: usize,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
    /// One capture on many machines (a job array on a shared file
    /// system): the images decoded once into this shared stage file, which
    /// every step then reads (`--stage-part`, `--tile`, `--from-tiles`; the
    /// same dataset and options in each). The model is the bytes this
    /// command makes on one machine.
    #[arg(long, help_heading = "Row tiles")]
    pub stage: Option<PathBuf>,
    /// Step 1: decode part K of N of the images (K = 0 to N-1) into
    /// `--stage`; the N parts may run at once on different machines.
    #[arg(long, value_name = "K/N", value_parser = part_of, requires = "stage", conflicts_with = "output", help_heading = "Row tiles")]
    pub stage_part: Option<(usize, usize)>,
    /// How the stage holds a value: codes (8-bit images), f16 (16-bit) or
    /// f32 (float). Default: codes for 8/16-bit images (a part that meets a
    /// 16-bit image says to stage again as f16), f32 for float ones.
    #[arg(long, value_parser = stage_values, requires = "stage", help_heading = "Row tiles")]
    pub stage_values: Option<StageValues>,
    /// Step 2: fit the model and project only row tile K of N (K = 0 to
    /// N-1) into the tile file `--output`; the N tiles may run at once.
    #[arg(long, value_name = "K/N", value_parser = part_of, conflicts_with_all = ["stage_part", "from_tiles"], help_heading = "Row tiles")]
    pub tile: Option<(usize, usize)>,
    /// Step 3: the model `--output` from the row tiles' files, given in
    /// order (tile 0 of N first).
    #[arg(long, num_args = 1.., value_name = "TILE", conflicts_with = "stage_part", help_heading = "Row tiles")]
    pub from_tiles: Vec<PathBuf>,
    #[command(flatten)]
    pub dataset_args: super::args::DatasetArgs,
}

/// `--tile K/N` and `--stage-part K/N`: part K (from 0) of N.
fn part_of(text: &str) -> Result<(usize, usize), String> {
    let bad = || format!("{text:?} is not a part: give K/N with 0 <= K < N, e.g. 0/8");
    let (k, n) = text.split_once('/').ok_or_else(bad)?;
    let (k, n) = (
        k.trim().parse::<usize>().map_err(|_| bad())?,
        n.trim().parse::<usize>().map_err(|_| bad())?,
    );
    if k >= n {
        return Err(bad());
    }
    Ok((k, n))
}

/// `--stage-values`.
fn stage_values(text: &str) -> Result<StageValues, String> {
    StageValues::from_name(text).ok_or_else(|| format!("{text:?}: give codes, f16 or f32"))
}

/// Whether `--choose` cross-validates (the library's `Request::choose`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Choose {
    // No docs on the values: clap would list them in `--help` as well.
    Auto,
    Off,
}

pub fn run(args: Args, quiet: bool) -> Result<()> {
    let request = choose::Request {
        base: CompressOptions {
            q: args.grid,
            projection: args.projection,
            threshold: args.threshold,
            angle_bins: args.angle_bins,
            centred: !args.uncentred,
            memory_budget: eigenlight::input::dataset::memory_budget_bytes(args.memory)?,
            nonnegative: args.nonnegative,
            statistics_pixels: args.statistics_pixels,
            ..CompressOptions::default()
        }
        .with_settings(GivenSettings {
            components: args.components,
            color: args.color,
            alignment: args.align,
            quantization: args.quantize,
            interpolation: Some(args.interpolation),
            interpolation_space: args.interpolate_in,
            clusters: args.clusters,
            plane_quality: args.plane_quality.map(|q| q as u8),
        }),
        basis_bits: args.basis_bits,
        budget: args.budget,
        choose: args.choose == Choose::Auto,
    };
    let ds = args.dataset_args.open(&args.dataset, quiet || args.json)?;
    let bars = Bars::new(quiet);
    let started = std::time::Instant::now();
    let ds = match &args.stage {
        Some(stage) => {
            let staged = staged(&args, &ds, stage, &request, &bars, quiet)?;
            match staged {
                Some(ds) => ds,
                None => return Ok(()),
            }
        }
        None => ds,
    };
    let Some(output) = args.output.clone() else {
        bail!("give the file to write with --output");
    };
    // What this step reads: the images, the stage and the tiles.
    let mut inputs = super::dataset_files(&ds);
    inputs.extend(args.stage.iter().cloned());
    inputs.extend(args.from_tiles.iter().cloned());
    if let Some((k, n)) = args.tile {
        super::check_output_file(&output)?;
        super::check_io(&inputs, &[&output], None)?;
        if n > ds.height {
            bail!(
                "--tile {k}/{n}: the images have {} rows: give N up to {}",
                ds.height,
                ds.height
            );
        }
        let (first_row, rows) = tiles::row_tiles(ds.height, n)[k];
        let t = tiles::compress_tile(&ds, &request, first_row, rows, &output, &bars)
            .with_context(|| format!("cannot compress {}", escaped(&args.dataset)))?;
        let seconds = started.elapsed().as_secs_f64();
        if args.json {
            return super::print_json(&json!({
                "tile": output, "part": k, "parts": n,
                "first_row": t.first_row, "rows": t.rows, "bytes": t.bytes,
                "seconds": seconds,
            }));
        }
        if !quiet {
            eprintln!(
                "wrote row tile {k} of {n} (rows {}..{}) to {}: {} bytes, in {seconds:.1} s",
                t.first_row,
                t.first_row + t.rows,
                escaped(&output),
                t.bytes
            );
        }
        return Ok(());
    }
    // Refuse an output that cannot be written before the work, not after.
    check_model_extension(&output)?;
    super::check_output_file(&output)?;
    super::check_io(&inputs, &[&output], None)?;
    let made = if args.from_tiles.is_empty() {
        choose::compress_request(&ds, &request, &bars)
    } else {
        tiles::compress_from_tiles(&ds, &request, &args.from_tiles, &bars)
    }
    .with_context(|| format!("cannot compress {}", escaped(&args.dataset)))?;
    let (model, budget) = (made.model, made.budget);
    let mut choice_json = serde_json::Value::Null;
    match &made.choice {
        Ok(c) => {
            choice_json = choose::choice_json(c, budget);
            if !quiet && !args.json {
                eprintln!(
                    "chose {} by {}-fold cross-validation over the lights on {} pixels (a {budget} B/px budget):",
                    c.best.describe(),
                    c.folds,
                    c.pixels
                );
                for s in &c.scored {
                    let folds: Vec<String> = s.folds_db.iter().map(|f| format!("{f:.2}")).collect();
                    eprintln!(
                        "  {:>7.2} dB  {:<40} ~{:>5.2} B/px  folds {}",
                        s.psnr_db,
                        s.candidate.describe(),
                        s.bytes_per_pixel,
                        folds.join(" ")
                    );
                }
            }
        }
        Err(choose::Skipped::TooFewLights) if !quiet && !args.json => eprintln!(
            "note: {} lights are too few to choose settings by cross-validation (at least {}): defaults used",
            ds.len(),
            choose::MIN_LIGHTS
        ),
        Err(_) => {}
    }
    if let Some(coding) = &made.coding
        && !quiet
        && !args.json
    {
        eprintln!(
            "coded P = {} at WebP quality {}: estimated {:.2} dB, {:.2} B/px of file",
            coding["components"],
            coding["plane_quality"],
            coding["estimated_psnr_db"].as_f64().unwrap_or(f64::NAN),
            coding["file_bytes_per_pixel"].as_f64().unwrap_or(f64::NAN)
        );
    }
    let seconds = started.elapsed().as_secs_f64();
    model
        .save(&output)
        .with_context(|| format!("cannot write model {}", escaped(&output)))?;
    let i = &model.info;
    let energy_total: f64 = i.energy.iter().sum();
    let file_bytes = std::fs::metadata(&output)
        .map(|m| m.len())
        .with_context(|| format!("cannot read back {}", escaped(&output)))?;
    let file_bpp = file_bytes as f64 / (i.width * i.height) as f64;
    if args.json {
        return super::print_json(&json!({
            "model": output,
            "dataset": ds.lp_path,
            "width": i.width, "height": i.height, "lights": i.lights,
            "q": i.q, "cells": model.covered.len(), "components": i.components,
            "color_basis": i.color.name(),
            "clusters": model.clusters(),
            "alignment": i.alignment.name(), "centred": i.centred,
            "interpolation": i.interpolation.name(),
            "interpolation_space": i.interpolation_space.name(),
            "quantization": model.quantization().name(),
            "plane_quality": model.coded.as_ref().map(|c| c.quality),
            "file_bytes": file_bytes,
            "bytes_per_pixel": file_bpp,
            "budget_bytes_per_pixel": budget,
            "energy": i.energy, "energy_total": energy_total,
            "seconds": seconds,
            "choice": choice_json,
            "coding": made.coding,
        }));
    }
    if !quiet {
        eprintln!(
            "wrote {}: {}×{}, P = {} ({}{}), {} ({}), {:.6} of the energy, {} bytes ({:.2} B/px), in {:.1} s",
            escaped(&output),
            i.width,
            i.height,
            i.components,
            i.color.name(),
            if model.clusters() > 1 {
                format!(", {} clusters", model.clusters())
            } else {
                String::new()
            },
            i.alignment.name(),
            model.quantization().name(),
            energy_total,
            file_bytes,
            file_bpp,
            seconds
        );
    }
    Ok(())
}

/// `--stage`: with `--stage-part`, that part of the images decoded into
/// the stage file (`None`: nothing more to do); else the dataset reading
/// its images from the stage.
fn staged(
    args: &Args,
    ds: &Dataset,
    stage: &std::path::Path,
    request: &choose::Request,
    bars: &Bars,
    quiet: bool,
) -> Result<Option<Dataset>> {
    let budget = request.base.memory_budget;
    let Some(first) = ds.stage_values(budget) else {
        bail!(
            "{} is read as it is (all PFM, or its images fit --memory {} in one band): it needs no \
             stage; leave out --stage (and --stage-part)",
            escaped(&args.dataset),
            args.memory
        );
    };
    let values = args.stage_values.unwrap_or(first);
    let Some((k, n)) = args.stage_part else {
        return ds
            .with_stage(stage, values)
            .map(Some)
            .with_context(|| format!("cannot read the stage of {}", escaped(&args.dataset)));
    };
    super::check_io(&super::dataset_files(ds), &[stage], None)?;
    if n > ds.len() {
        bail!(
            "--stage-part {k}/{n}: the dataset has {} images: give N up to {}",
            ds.len(),
            ds.len()
        );
    }
    let (first_image, count) = tiles::row_tiles(ds.len(), n)[k];
    let images: Vec<usize> = (first_image..first_image + count).collect();
    let whole = ds
        .stage_images_into(stage, values, &images, budget, bars)
        .with_context(|| format!("cannot stage {}", escaped(&args.dataset)))?;
    if !whole {
        bail!(
            "an image of {} is not 8-bit: stage every part again with --stage-values f16, into a \
             new stage file",
            escaped(&args.dataset)
        );
    }
    if args.json {
        super::print_json(&json!({
            "stage": stage, "part": k, "parts": n, "values": values.name(),
            "images": images, "stage_bytes": ds.stage_file_bytes(values),
        }))?;
    } else if !quiet {
        eprintln!(
            "staged images {first_image}..{} of {} ({}) into {}",
            first_image + count,
            ds.len(),
            values.name(),
            escaped(stage)
        );
    }
    Ok(None)
}

/// Refuses a model file name whose extension names another format (a
/// picture, a light file, a legacy RTI file, JSON): the model would be
/// mistaken for that format by every tool that goes by the name. Other
/// names (`.safetensors`, `.bin`, none) are fine: readers tell a model by
/// its content.
fn check_model_extension(path: &std::path::Path) -> Result<()> {
    const OTHERS: [&str; 15] = [
        "png", "jpg", "jpeg", "tif", "tiff", "exr", "hdr", "pfm", "lp", "ptm", "rti", "json",
        "html", "txt", "md",
    ];
    if let Some(ext) = path.extension()
        && OTHERS.iter().any(|o| ext.eq_ignore_ascii_case(o))
    {
        bail!(
            "{}: a model is a safetensors file, not .{}; name it .safetensors",
            escaped(path),
            ext.to_string_lossy()
        );
    }
    Ok(())
}
