//! `eigenlight export-relight`: a model as a relight / OpenLIME web folder
//! (type bilinear, colour space mrgb; `eigenlight::web::relight_format`).

use super::progress::Bars;
use anyhow::{Context, Result};
use eigenlight::error::escaped;
use eigenlight::web::relight_format::{
    self, AUTO_MAX_PLANES, AUTO_PLANES_NODE_PSNR_DB, DEFAULT_QUALITY, DEFAULT_RESOLUTION,
    DEFAULT_SAMPLE_PIXELS, MAX_RESOLUTION, OPENLIME_ALL_MODES_MAX_PLANES, RelightLayout,
    RelightOptions, WEBGL2_UNIFORM_VECTORS,
};
use serde_json::json;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The model (.safetensors), or a legacy RTI file (.ptm, HSH .rti).
    pub model: PathBuf,
    /// Output folder (created if missing; info.json, plane_*.jpg,
    /// materials.bin and normals.jpg in it are replaced). OpenLIME and
    /// relight open it.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Coefficient planes (a multiple of 3, up to 81; three to a JPEG), or
    /// `auto`: the fewest (up to 48, what OpenLIME shows on every WebGL 2
    /// GPU) whose shared basis keeps the model's node values at 40 dB.
    #[arg(long, default_value = "auto", value_parser = parse_planes)]
    pub planes: Planes,
    /// Nodes a side of the octahedral light grid the basis samples, 2 to 33
    /// (odd puts a node on the zenith).
    #[arg(long, default_value_t = DEFAULT_RESOLUTION, value_parser = super::args::count(2, MAX_RESOLUTION))]
    pub resolution: usize,
    /// JPEG quality of the planes (1-100).
    #[arg(long, default_value_t = DEFAULT_QUALITY)]
    pub quality: u8,
    /// Pixels sampled for the shared basis: 0 (all), or at least 256 (fewer
    /// give a basis of a handful of pixels).
    #[arg(
        long,
        default_value_t = DEFAULT_SAMPLE_PIXELS,
        value_parser = super::args::count(0, eigenlight::image::MAX_PIXELS)
    )]
    pub sample_pixels: usize,
    /// How each plane (and normals.jpg) is stored: `image`, one JPEG
    /// (OpenLIME's layout image), or `deepzoom`, a Deep Zoom pyramid of
    /// 256-pixel tiles with 1 pixel of overlap, plane_N.dzi and
    /// plane_N_files/ (OpenLIME's layout deepzoom: big images, fetched tile
    /// by tile).
    #[arg(long, value_enum, default_value_t = Layout::Image)]
    pub layout: Layout,
    /// Memory budget in MiB for the export's work besides the model: the
    /// pictures are relit, encoded and written a band of pixels at a time
    /// within it, whatever the image's size.
    #[arg(
        long,
        default_value_t = relight_format::DEFAULT_MEMORY_BUDGET >> 20,
        value_parser = super::args::memory_mib()
    )]
    pub memory: usize,
    /// Project every pixel from every Nth node of the light grid a side
    /// (and the last), 1 to 4, or `auto`: 1 fits each pixel's planes to all
    /// resolution² nodes; more relights it under fewer nodes (a fourth at
    /// 2, the time falling with them) and predicts the same planes from
    /// them by a map fitted on the sampled pixels; auto takes the largest
    /// whose held-out error adds at most 15 % to the basis' own at the
    /// nodes.
    #[arg(long, default_value = "auto", value_parser = parse_stride)]
    pub node_stride: Stride,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

/// `--layout`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Layout {
    Image,
    Deepzoom,
}

/// `--node-stride`: a stride, or chosen from the model's data.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stride(Option<usize>);

fn parse_stride(s: &str) -> std::result::Result<Stride, String> {
    let most = relight_format::MAX_NODE_STRIDE;
    if s.eq_ignore_ascii_case("auto") {
        return Ok(Stride(None));
    }
    match s.parse() {
        Ok(n) if (1..=most).contains(&n) => Ok(Stride(Some(n))),
        _ => Err(format!(
            "{s:?}: give 1 to {most} (every Nth node a side) or auto"
        )),
    }
}

/// `--planes`: a count, or chosen from the model's data.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Planes(Option<usize>);

fn parse_planes(s: &str) -> std::result::Result<Planes, String> {
    if s.eq_ignore_ascii_case("auto") {
        return Ok(Planes(None));
    }
    s.parse()
        .map(|n| Planes(Some(n)))
        .map_err(|_| format!("{s:?}: give a multiple of 3 (e.g. 27) or auto"))
}

pub fn run(a: Args, quiet: bool) -> Result<()> {
    let opts = RelightOptions {
        planes: a.planes.0,
        resolution: a.resolution,
        quality: a.quality,
        sample_pixels: a.sample_pixels,
        layout: match a.layout {
            Layout::Image => RelightLayout::Image,
            Layout::Deepzoom => RelightLayout::DeepZoom,
        },
        memory_budget: eigenlight::input::dataset::memory_budget_bytes(a.memory)?,
        node_stride: a.node_stride.0,
    };
    // Option errors before the model is read.
    opts.check()?;
    super::check_io(
        std::slice::from_ref(&a.model),
        &[],
        Some((&a.output, &relight_format::RELIGHT_FOLDER)),
    )?;
    if let Some(p) = a.planes.0.filter(|&p| !quiet && p > AUTO_MAX_PLANES) {
        eprintln!(
            "note: {p} planes are {} JPEGs; OpenLIME samples them all at once and needs as many \
             texture units (most browsers give 16, i.e. {AUTO_MAX_PLANES} planes)",
            p / 3
        );
    }
    // Read by the export: a big coded model's codes go from its planes to
    // the relighter a row of tiles at a time.
    let bars = Bars::new(quiet);
    let summary = relight_format::export_relight_file(&a.model, &a.output, &opts, &bars)
        .with_context(|| {
            format!(
                "cannot export model {} as the relight folder {}",
                escaped(&a.model),
                escaped(&a.output)
            )
        })?;
    // Also after an automatic choice: the planes are known only now.
    if !quiet && summary.planes > OPENLIME_ALL_MODES_MAX_PLANES {
        eprintln!(
            "note: {} planes: OpenLIME relights them (mode light) but its normals, diffuse and \
             specular modes of a layer without normals: true need {} uniform vectors, over the \
             {WEBGL2_UNIFORM_VECTORS} WebGL 2 promises (they fail on small GPUs); \
             --planes {OPENLIME_ALL_MODES_MAX_PLANES} keeps every mode on every GPU",
            summary.planes,
            5 * (summary.planes + 1) + 2
        );
    }
    if a.json {
        return super::print_json(&json!({
            "output": a.output,
            "type": "bilinear",
            "colorspace": "mrgb",
            "layout": match a.layout { Layout::Image => "image", Layout::Deepzoom => "deepzoom" },
            "planes": summary.planes,
            "resolution": summary.resolution,
            "energy": summary.energy,
            "node_psnr_db": summary.node_psnr_db,
            "sampled_pixels": summary.sampled_pixels,
            "projection_nodes": summary.projection_nodes,
            "node_stride": summary.node_stride,
            "node_stride_errors": summary
                .node_stride_errors
                .iter()
                .map(|&(stride, error)| json!({"stride": stride, "error": error}))
                .collect::<Vec<_>>(),
            "bytes": summary.bytes(),
            "files": summary.files.iter().map(|(p, n)| json!({"path": p, "bytes": n})).collect::<Vec<_>>(),
        }));
    }
    if !quiet {
        eprintln!(
            "wrote {} (relight bilinear mrgb, {} planes{}, {}×{} light grid, {:.2}% of the \
             variance kept, {:.1} dB at the grid's nodes, each pixel projected from {} of them \
             (node stride {}), {:.1} MB); open it in OpenLIME or relight",
            escaped(&a.output),
            summary.planes,
            if a.planes.0.is_none() {
                format!(" (chosen for {AUTO_PLANES_NODE_PSNR_DB} dB)")
            } else {
                String::new()
            },
            summary.resolution,
            summary.resolution,
            100.0 * summary.energy,
            summary.node_psnr_db,
            summary.projection_nodes,
            summary.node_stride,
            summary.bytes() as f64 / 1e6
        );
    }
    Ok(())
}
