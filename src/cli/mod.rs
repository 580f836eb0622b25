//! Command-line arguments and dispatch.

mod compress;
mod demo;
mod eval;
mod export_relight;
mod info;
mod normals;
mod progress;
mod relight;
mod relight_bench;
mod render_olat;
mod sky;
mod web;

use clap::{Parser, Subcommand, ValueEnum};
use eigenlight::error::escaped;
use eigenlight::input::imageio::Encoding;

/// The value parser of every count option (frames, iterations, bins, grid,
/// memory, samples, ...): a whole number from `lo` to `hi`. Anything else is
/// refused before any work, by clap, naming the option, the value and the
/// range (`invalid value '0' for '--frames <FRAMES>': 0 is not in
/// 1..=100000`). The bounds come from the library's constants where the
/// library has the same rule; bounds that depend on the data (a model's P,
/// a grid's cells) are the library's errors.
pub fn count(lo: usize, hi: usize) -> clap::builder::RangedU64ValueParser<usize> {
    clap::builder::RangedU64ValueParser::<usize>::new().range(lo as u64..=hi as u64)
}

/// `--basis-bits`: 8 or 16.
pub fn basis_bits(text: &str) -> Result<u8, String> {
    match text.trim() {
        "8" => Ok(8),
        "16" => Ok(16),
        _ => Err(format!(
            "{text:?} is not a basis precision: give 8 or 16 (bits a basis value)"
        )),
    }
}

/// `--budget`: bytes per pixel of the whole model file, above 0 and at most
/// [`eigenlight::precompute::choose::MAX_BUDGET`] (fractions allowed).
pub fn budget(text: &str) -> Result<f64, String> {
    let max = eigenlight::precompute::choose::MAX_BUDGET as f64;
    match text.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 && v <= max => Ok(v),
        _ => Err(format!(
            "{text:?} is not a budget: give bytes per pixel of the model file above 0, at most {max}"
        )),
    }
}

/// `--memory`: MiB from the library's least to its largest budget.
pub fn memory_mib() -> clap::builder::RangedU64ValueParser<usize> {
    use eigenlight::input::dataset::{MAX_MEMORY_MIB, MIN_MEMORY_MIB};
    count(MIN_MEMORY_MIB, MAX_MEMORY_MIB)
}

/// eigenlight: PCA-compressed relightable images from OLAT image stacks.
#[derive(Debug, Parser)]
#[command(name = "eigenlight", version, about, long_about = None)]
pub struct Cli {
    /// Show no progress bars or notes (errors are still printed).
    #[arg(long, short, global = true)]
    pub quiet: bool,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Render an OLAT dataset of a built-in scene (images + .lp), or one image
    /// under a weighted set of lights (--light-map).
    RenderOlat(render_olat::Args),
    /// Describe a dataset (folder or .lp) or a model (.safetensors, or a
    /// legacy .ptm or HSH .rti).
    Info(info::Args),
    /// Compress a dataset into a relightable model (.safetensors).
    Compress(compress::Args),
    /// Relight a model (or a legacy .ptm or HSH .rti file) under an
    /// environment map, a sky or distant lights.
    Relight(relight::Args),
    /// Write the procedural sky as a lat-long environment map.
    Sky(sky::SkyArgs),
    /// Render the built-in scene, compress it, relight it under skies and a
    /// light, and print a Table-1-like summary (no input needed).
    Demo(demo::Args),
    /// Surface normals and albedo by photometric stereo (robust to shadows
    /// and highlights), as a normal map.
    Normals(normals::Args),
    /// Evaluate the method against plain PCA and the RTI bases: the paper's
    /// Table 1, leave-lights-out, a markdown report with pictures and plots.
    Eval(eval::Args),
    /// Export a model as a static web viewer folder (WebGL2).
    ExportWeb(web::ExportArgs),
    /// Export a model as a relight / OpenLIME web folder (info.json and
    /// JPEG planes, type bilinear, colour space mrgb).
    ExportRelight(export_relight::Args),
    /// Serve a model's web viewer on 127.0.0.1.
    View(web::ViewArgs),
}

/// Transfer function of 8/16-bit input images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Default)]
pub enum InputColor {
    /// sRGB-encoded (photographs; the default).
    #[default]
    Srgb,
    /// Already linear.
    Linear,
}

impl From<InputColor> for Encoding {
    fn from(c: InputColor) -> Encoding {
        match c {
            InputColor::Srgb => Encoding::Srgb,
            InputColor::Linear => Encoding::Linear,
        }
    }
}

/// Dataset-reading options shared by the commands that read OLAT data.
#[derive(Debug, Clone, clap::Args)]
pub struct DatasetArgs {
    /// Transfer function of 8/16-bit images (float images are always linear).
    #[arg(long, value_enum, default_value_t = InputColor::Srgb)]
    pub input_color: InputColor,
    /// Leave out lights below the horizon instead of refusing the file.
    #[arg(long)]
    pub drop_below_horizon: bool,
}

impl DatasetArgs {
    /// Opens `path` with these options, printing warnings unless `quiet`.
    pub fn open(
        &self,
        path: &std::path::Path,
        quiet: bool,
    ) -> anyhow::Result<eigenlight::input::dataset::Dataset> {
        let ds = eigenlight::input::dataset::Dataset::open(
            path,
            eigenlight::input::dataset::OpenOptions {
                integer_encoding: self.input_color.into(),
                below_horizon: if self.drop_below_horizon {
                    eigenlight::input::lp::BelowHorizon::Drop
                } else {
                    eigenlight::input::lp::BelowHorizon::Error
                },
            },
        )
        .map_err(|e| {
            // The library names no flag: say which one drops such lights.
            let hint = if !self.drop_below_horizon && eigenlight::input::lp::is_below_horizon(&e) {
                " (--drop-below-horizon leaves lights below the horizon out)"
            } else {
                ""
            };
            anyhow::Error::new(e).context(format!("cannot open dataset {}{hint}", escaped(path)))
        })?;
        if !quiet {
            let lp = escaped(&ds.lp_path);
            if !ds.moved_to_horizon.is_empty() {
                eprintln!(
                    "note: moved {} light(s) a hair below the horizon (within {}°) onto it ({lp} lines {:?})",
                    ds.moved_to_horizon.len(),
                    eigenlight::input::lp::HORIZON_TOLERANCE_DEG,
                    ds.moved_to_horizon
                );
            }
            if !ds.dropped_below_horizon.is_empty() {
                eprintln!(
                    "note: left out {} light(s) below the horizon ({lp} lines {:?})",
                    ds.dropped_below_horizon.len(),
                    ds.dropped_below_horizon
                );
            }
            // One image on two lines (with one direction: else the file
            // was refused) counts twice; the pair is not also reported as
            // two lights of one direction.
            for &(a, b) in ds.duplicate_images.iter().take(10) {
                eprintln!(
                    "warning: {lp} lines {} and {} both name image {} (with the same direction): \
                     it counts twice; remove one of the lines",
                    ds.lights[a].line,
                    ds.lights[b].line,
                    escaped(&ds.lights[b].image)
                );
            }
            if ds.duplicate_images.len() > 10 {
                eprintln!(
                    "warning: {} more lines name an image named before",
                    ds.duplicate_images.len() - 10
                );
            }
            let directions: Vec<_> = ds
                .duplicate_directions
                .iter()
                .filter(|&&(a, b)| ds.lights[a].image != ds.lights[b].image)
                .collect();
            for &&(a, b) in directions.iter().take(10) {
                eprintln!(
                    "warning: {lp} lines {} and {} have the same light direction",
                    ds.lights[a].line, ds.lights[b].line
                );
            }
            if directions.len() > 10 {
                let more = if ds.duplicate_directions.len()
                    == eigenlight::input::dataset::MAX_DUPLICATE_PAIRS
                {
                    " (or more)"
                } else {
                    ""
                };
                eprintln!(
                    "warning: {} more pairs of duplicate light directions{more}",
                    directions.len() - 10
                );
            }
        }
        Ok(ds)
    }
}

/// The files a dataset is read from: its light file and its images.
pub fn dataset_files(ds: &eigenlight::input::dataset::Dataset) -> Vec<std::path::PathBuf> {
    std::iter::once(ds.lp_path.clone())
        .chain(ds.lights.iter().map(|l| l.image.clone()))
        .collect()
}

/// Checks, before any work, a command's outputs: none is one of its
/// `inputs` or another output (by file identity, see
/// [`eigenlight::files::check_outputs`]), each output file can be written
/// ([`check_output_file`]), and the output folder, if any, can be written
/// as its kind ([`eigenlight::atomic::check_folder_output`]).
pub fn check_io(
    inputs: &[std::path::PathBuf],
    files: &[&std::path::Path],
    folder: Option<(&std::path::Path, &eigenlight::atomic::FolderKind)>,
) -> anyhow::Result<()> {
    use eigenlight::files::Output;
    let outputs: Vec<Output> = files
        .iter()
        .map(|f| Output::File(f))
        .chain(folder.map(|(f, _)| Output::Folder(f)))
        .collect();
    eigenlight::files::check_outputs(inputs, &outputs)?;
    // A sequence's frames share a folder: it is tried once.
    let mut tried = std::collections::HashSet::new();
    for f in files {
        check_output_place(f, &mut tried)?;
    }
    if let Some((f, kind)) = folder {
        eigenlight::atomic::check_folder_output(f, kind)?;
    }
    Ok(())
}

/// Checks, before any work, that an output file can be written at `path`
/// (or, when it is a symbolic link, at its target): not a folder, its
/// folder exists and takes new files (a temporary file is made and removed
/// there). The error names the path and what to do.
pub fn check_output_file(path: &std::path::Path) -> anyhow::Result<()> {
    check_output_place(path, &mut std::collections::HashSet::new())
}

/// [`check_output_file`], trying a folder only when it is not in `tried`
/// (and adding it).
fn check_output_place(
    path: &std::path::Path,
    tried: &mut std::collections::HashSet<std::path::PathBuf>,
) -> anyhow::Result<()> {
    use anyhow::bail;
    if path.is_dir() {
        bail!(
            "{} is a folder: give a file name for the output",
            escaped(path)
        );
    }
    let target = eigenlight::files::write_target(path)?;
    let dir = match target.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => std::path::Path::new("."),
    };
    if !dir.is_dir() {
        bail!(
            "cannot write {}: the folder {} does not exist; create it first",
            escaped(path),
            escaped(dir)
        );
    }
    if !tried.insert(dir.to_path_buf()) {
        return Ok(());
    }
    if let Err(e) = tempfile::Builder::new()
        .prefix(".eigenlight-")
        .suffix(".tmp")
        .tempfile_in(dir)
    {
        bail!(
            "cannot write {}: the folder {} does not take new files ({}); choose another output",
            escaped(path),
            escaped(dir),
            e.kind()
        );
    }
    Ok(())
}

/// Parses `WxH`.
pub fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("size {s:?} should be WIDTHxHEIGHT, e.g. 320x240"))?;
    let w: usize = w
        .trim()
        .parse()
        .map_err(|_| format!("width {w:?} is not a number"))?;
    let h: usize = h
        .trim()
        .parse()
        .map_err(|_| format!("height {h:?} is not a number"))?;
    if w == 0 || h == 0 || w > 16384 || h > 16384 {
        return Err(format!("size {w}x{h} is out of range (1 to 16384 each)"));
    }
    Ok((w, h))
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::RenderOlat(a) => render_olat::run(a, cli.quiet),
        Command::Info(a) => info::run(a, cli.quiet),
        Command::Compress(a) => compress::run(a, cli.quiet),
        Command::Normals(a) => normals::run(a, cli.quiet),
        Command::Relight(a) => relight::run(a, cli.quiet),
        Command::Sky(a) => sky::run(a, cli.quiet),
        Command::Demo(a) => demo::run(a, cli.quiet),
        Command::Eval(a) => eval::run(a, cli.quiet),
        Command::ExportWeb(a) => web::run_export(a, cli.quiet),
        Command::ExportRelight(a) => export_relight::run(a, cli.quiet),
        Command::View(a) => web::run_view(a, cli.quiet),
    }
}

/// Prints a JSON value on stdout.
pub fn print_json(v: &serde_json::Value) -> anyhow::Result<()> {
    println!("{}", serde_json::to_string_pretty(v)?);
    Ok(())
}

/// An error chain as `error: a: b: c`, with the library's parameter names
/// given back their option: a library error names the parameter
/// (`components 0: …`), the command line says which option that was
/// (`--components 0: …`).
pub fn describe(e: &anyhow::Error) -> String {
    e.chain()
        .map(|cause| match cause.downcast_ref::<eigenlight::Error>() {
            Some(eigenlight::Error::Parameter {
                name,
                value,
                detail,
            }) => format!("--{} {value}: {detail}", name.replace('_', "-")),
            _ => cause.to_string(),
        })
        .collect::<Vec<_>>()
        .join(": ")
}
