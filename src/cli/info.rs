//! `eigenlight info`: describe a dataset or a model.

use anyhow::{Context, Result};
use eigenlight::error::escaped;
use eigenlight::model::Model;
use eigenlight::model::{ModelFormat, load_model};
use serde_json::json;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// A dataset (folder holding one .lp file, or the .lp itself) or a model
    /// (.safetensors, or a legacy .ptm or HSH .rti file).
    pub path: PathBuf,
    /// Print a JSON object on stdout instead of text.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub dataset: super::args::DatasetArgs,
}

pub fn run(args: Args, quiet: bool) -> Result<()> {
    // A model is told by its content (a model named `.bin` is still one);
    // a `.lp`, a folder, or a file that is no model is a dataset.
    let has_ext = |exts: &[&str]| {
        args.path
            .extension()
            .is_some_and(|e| exts.iter().any(|m| e.eq_ignore_ascii_case(m)))
    };
    let is_model = args.path.is_file()
        && !has_ext(&["lp"])
        && (has_ext(&["safetensors", "ptm", "rti"])
            || ModelFormat::of_file(&args.path)
                .with_context(|| format!("cannot read {}", eigenlight::error::escaped(&args.path)))?
                .is_some());
    if is_model {
        let m = load_model(&args.path)
            .with_context(|| format!("cannot read model {}", escaped(&args.path)))?;
        return model_info(&args, &m);
    }
    let ds = args.dataset.open(&args.path, quiet || args.json)?;
    let (lo, hi) = ds.elevation_range_deg();
    let grid = ds.grid_match();
    let formats: Vec<&str> = ds.formats.iter().map(|f| f.name()).collect();
    if args.json {
        return super::print_json(&json!({
            "kind": "dataset",
            "lp": ds.lp_path,
            "images": ds.len(),
            "width": ds.width,
            "height": ds.height,
            "formats": formats,
            "elevation_deg": {"min": lo, "max": hi},
            "grid": grid.as_ref().map(|g| json!({
                "q": g.q, "projection": g.projection.name(),
                "cells_covered": g.cells_covered, "cells": g.cells,
            })),
            "dropped_below_horizon": ds.dropped_below_horizon,
            "moved_to_horizon": ds.moved_to_horizon,
            "duplicate_directions": ds.duplicate_directions.len(),
            "duplicate_images": ds.duplicate_images.len(),
        }));
    }
    println!("dataset      {}", escaped(&ds.lp_path));
    println!("images       {}", ds.len());
    println!("size         {}×{}", ds.width, ds.height);
    println!("format       {}", formats.join(", "));
    println!("elevation    {lo:.1}° to {hi:.1}°");
    match grid {
        Some(g) => println!(
            "grid         lights on the cell centres of Q = {} ({}), {} of {} cells",
            g.q,
            g.projection.name(),
            g.cells_covered,
            g.cells
        ),
        None => println!(
            "grid         irregular (not on a grid's cell centres): interpolated when compressed"
        ),
    }
    if !ds.duplicate_directions.is_empty() {
        let n = ds.duplicate_directions.len();
        // The pairs are counted up to a bound (10⁶ lights of one direction
        // are 5·10¹¹ pairs).
        let at_least = if n == eigenlight::input::dataset::MAX_DUPLICATE_PAIRS {
            "at least "
        } else {
            ""
        };
        println!("duplicates   {at_least}{n} pairs of lights share a direction");
    }
    if !ds.duplicate_images.is_empty() {
        println!(
            "duplicates   {} lines name an image an earlier line names",
            ds.duplicate_images.len()
        );
    }
    Ok(())
}

fn model_info(args: &Args, m: &Model) -> Result<()> {
    let i = &m.info;
    let cumulative: f64 = i.energy.iter().sum();
    let file_bytes = std::fs::metadata(&args.path)
        .map(|md| md.len())
        .unwrap_or(0);
    let file_bpp = file_bytes as f64 / (i.width * i.height).max(1) as f64;
    // A legacy RTI file has no eigenlight format version.
    let version = eigenlight::model::format_version(&args.path).ok();
    let plane_quality = m.coded.as_ref().map(|c| c.quality);
    // Tiles of a coded plane: past one, export-web writes a tile pyramid.
    let plane_tile = m
        .coded
        .as_ref()
        .filter(|c| c.tile < i.width.max(i.height))
        .map(|c| c.tile);
    // A coded model's basis values: f16, or 8-bit codes with a scale.
    let basis_bits = m
        .coded
        .as_ref()
        .map(|c| if c.basis_8bit.is_some() { 8 } else { 16 });
    if args.json {
        return super::print_json(&json!({
            "kind": "model",
            "path": args.path,
            "width": i.width,
            "height": i.height,
            "q": i.q,
            "projection": i.projection.name(),
            "cells": m.covered.len(),
            "components": i.components,
            "color_basis": i.color.name(),
            "clusters": m.clusters(),
            "basis": i.basis_kind.name(),
            "alignment": i.alignment.name(),
            "angle_bins": i.angle_bins,
            "threshold": i.threshold,
            "centred": i.centred,
            "interpolation": i.interpolation.name(),
            "interpolation_space": i.interpolation_space.name(),
            "quantization": m.quantization().name(),
            "plane_quality": plane_quality,
            "plane_tile": plane_tile,
            "basis_bits": basis_bits,
            "format_version": version,
            "lights": i.lights,
            "bytes_per_pixel": file_bpp,
            "coefficient_bytes_per_pixel": m.bytes_per_pixel(),
            "file_bytes": file_bytes,
            "energy": i.energy,
            "energy_total": cumulative,
            "selection": i
                .selection
                .as_deref()
                .and_then(|t| serde_json::from_str::<serde_json::Value>(t).ok()),
        }));
    }
    println!("model        {}", escaped(&args.path));
    println!("size         {}×{}", i.width, i.height);
    if i.lights == 0 {
        // A legacy RTI file: a fitted basis, but no record of its lights.
        println!(
            "grid         Q = {} ({}), {} cells, the basis evaluated at each (the file records no lights)",
            i.q,
            i.projection.name(),
            m.covered.len()
        );
    } else {
        println!(
            "grid         Q = {} ({}), {} cells, {} covered by the {} input lights ({})",
            i.q,
            i.projection.name(),
            m.covered.len(),
            m.covered.iter().filter(|&&c| c).count(),
            i.lights,
            match i.interpolation_space {
                eigenlight::model::InterpolationSpace::Linear => i.interpolation.name().to_string(),
                s => format!("{}, in {} values", i.interpolation.name(), s.name()),
            }
        );
    }
    println!(
        "components   P = {} {} ({}, {}), {}",
        i.components,
        i.basis_kind.name(),
        match i.color {
            eigenlight::model::ColorBasis::Joint => "joint colour",
            eigenlight::model::ColorBasis::PerChannel => "per channel",
        },
        if i.centred { "centred" } else { "uncentred" },
        match plane_quality {
            Some(q) => format!(
                "coded: WebP planes at quality {q}{}, {} bases",
                match plane_tile {
                    Some(t) => format!(" in {t}-pixel tiles"),
                    None => String::new(),
                },
                if basis_bits == Some(8) {
                    "8-bit"
                } else {
                    "f16"
                }
            ),
            None => m.quantization().name().to_string(),
        }
    );
    println!(
        "alignment    {}{}",
        i.alignment.name(),
        if i.angle_bins > 1 {
            format!(", {} angle bins, threshold {}", i.angle_bins, i.threshold)
        } else {
            String::new()
        }
    );
    if m.clusters() > 1 {
        println!(
            "clusters     {} (clustered PCA: a mean and P components each)",
            m.clusters()
        );
    }
    println!("file         {file_bytes} bytes, {file_bpp:.3} bytes/pixel");
    if let Some(v) = version {
        println!("format       eigenlight-model version {v}");
    }
    let shown: Vec<String> = i
        .energy
        .iter()
        .take(10)
        .map(|e| format!("{:.4}", e))
        .collect();
    println!(
        "energy       {:.6} captured; first components {}{}",
        cumulative,
        shown.join(" "),
        if i.energy.len() > 10 { " …" } else { "" }
    );
    Ok(())
}
