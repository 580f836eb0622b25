//! Command-line arguments and dispatch.

mod args;
mod common;
mod compress;
mod demo;
mod eval;
mod export_relight;
mod info;
mod normals;
mod progress;
mod relight;
mod render_olat;
mod sky;
mod web;

use clap::{Parser, Subcommand};
use eigenlight::error::escaped;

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
