//! `eigenlight compress`: dataset → model.

use super::progress::Bars;
use anyhow::{Context, Result, bail};
use eigenlight::compress::{self as comp, CompressOptions};
use eigenlight::field::{Interpolation, InterpolationSpace};
use eigenlight::grid::Projection;
use eigenlight::model::{Alignment, Quantization};
use serde_json::json;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The dataset: a folder holding one .lp file, or the .lp file.
    pub dataset: PathBuf,
    /// The model file to write (.safetensors).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Grid size Q of the reflection maps (Q×Q raster, inscribed disc).
    #[arg(long, default_value_t = 21)]
    pub grid: usize,
    /// Grid projection: equidistant (the paper's) or equal-area.
    #[arg(long, default_value = "equidistant")]
    pub projection: String,
    /// Number of eigencomponents P.
    #[arg(long, short = 'p', default_value_t = 25)]
    pub components: usize,
    /// Alignment: auto (major-axis when the lights sit on the cell centres,
    /// none when they are interpolated — the better one in our measurements),
    /// major-axis (the paper's) or none (plain PCA).
    #[arg(long, default_value = "auto")]
    pub align: String,
    /// Alignment threshold: cells with R+G+B at least this fraction of the map's maximum.
    #[arg(long, default_value_t = eigenlight::align::DEFAULT_THRESHOLD)]
    pub threshold: f32,
    /// Alignment angle bins over the full circle (360: 1° steps).
    #[arg(long, default_value_t = eigenlight::align::DEFAULT_BINS)]
    pub angle_bins: usize,
    /// Do not subtract the mean map before PCA (the paper's plain PCA).
    #[arg(long)]
    pub uncentred: bool,
    /// Coefficient storage: f32, f16 or u8 (8-bit with per-component scale and offset).
    #[arg(long, default_value = "f16")]
    pub quantize: String,
    /// How lights become grid cells: auto, direct, nearest or rbf.
    #[arg(long, default_value = "auto")]
    pub interpolation: String,
    /// What is interpolated between irregular lights: `linear` values, or
    /// the images' `encoded` (sRGB) values, decoded to linear afterwards
    /// (often better for 8-bit photographs; the model stays linear).
    #[arg(long, default_value = "linear")]
    pub interpolate_in: String,
    /// Memory for decoded samples held at once, in MiB (larger datasets are
    /// streamed in bands of rows, each image decoded once per band and pass).
    #[arg(long, default_value_t = 1024)]
    pub memory: usize,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub dataset_args: super::DatasetArgs,
}

pub fn run(args: Args, quiet: bool) -> Result<()> {
    let opts = CompressOptions {
        q: args.grid,
        projection: Projection::from_name(&args.projection).with_context(|| {
            format!(
                "unknown --projection {:?}: use equidistant or equal-area",
                args.projection
            )
        })?,
        components: args.components,
        alignment: Alignment::from_name(&args.align).with_context(|| {
            format!(
                "unknown --align {:?}: use auto, major-axis or none",
                args.align
            )
        })?,
        threshold: args.threshold,
        angle_bins: args.angle_bins,
        centred: !args.uncentred,
        quantization: Quantization::from_name(&args.quantize).with_context(|| {
            format!("unknown --quantize {:?}: use f32, f16 or u8", args.quantize)
        })?,
        interpolation: Interpolation::from_name(&args.interpolation).with_context(|| {
            format!(
                "unknown --interpolation {:?}: use auto, direct, nearest or rbf",
                args.interpolation
            )
        })?,
        interpolation_space: InterpolationSpace::from_name(&args.interpolate_in).with_context(
            || {
                format!(
                    "unknown --interpolate-in {:?}: use linear or encoded",
                    args.interpolate_in
                )
            },
        )?,
        memory_budget: args.memory.max(1) << 20,
    };
    if args.angle_bins == 0 {
        bail!("--angle-bins must be at least 1");
    }
    // Refuse an output that cannot be written before the work, not after.
    super::check_output_file(&args.output)?;
    let ds = args.dataset_args.open(&args.dataset, quiet || args.json)?;
    let started = std::time::Instant::now();
    let bars = Bars::new(quiet);
    let model = comp::compress(&ds, &opts, &bars)
        .with_context(|| format!("cannot compress {}", args.dataset.display()))?;
    let seconds = started.elapsed().as_secs_f64();
    model
        .save(&args.output)
        .with_context(|| format!("cannot write model {}", args.output.display()))?;
    let i = &model.info;
    let energy_total: f64 = i.energy.iter().sum();
    if args.json {
        return super::print_json(&json!({
            "model": args.output,
            "dataset": ds.lp_path,
            "width": i.width, "height": i.height, "lights": i.lights,
            "q": i.q, "cells": model.covered.len(), "components": i.components,
            "alignment": i.alignment.name(), "centred": i.centred,
            "interpolation": i.interpolation.name(),
            "interpolation_space": i.interpolation_space.name(),
            "quantization": model.coefficients.quantization().name(),
            "bytes_per_pixel": model.bytes_per_pixel(),
            "energy": i.energy, "energy_total": energy_total,
            "seconds": seconds,
        }));
    }
    if !quiet {
        eprintln!(
            "wrote {}: {}×{}, P = {}, {} ({}), {:.6} of the energy, {} bytes/pixel, in {:.1} s",
            args.output.display(),
            i.width,
            i.height,
            i.components,
            i.alignment.name(),
            model.coefficients.quantization().name(),
            energy_total,
            model.bytes_per_pixel(),
            seconds
        );
    }
    Ok(())
}
