//! `eigenlight normals`: photometric stereo, dataset → normal map (and albedo).

use super::common::{check_picture_output, write_normal_picture};
use super::progress::Bars;
use anyhow::{Context, Result, bail};
use eigenlight::error::escaped;
use eigenlight::image::Encoding;
use eigenlight::input::imageio::{self, WriteOptions};
use eigenlight::precompute::normals::{self, NormalOptions};
use serde_json::json;
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The dataset: a folder holding one .lp file, or the .lp file.
    pub dataset: PathBuf,
    /// The normal map to write: .png (or .tif, .jpg) holds (n+1)/2 per
    /// channel, x red, y green, z blue, unencoded; .exr or .pfm the
    /// components themselves. Normals are in the lights' frame: for RTI
    /// data x image right, y image up, z towards the camera.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Also write the diffuse albedo (linear; PNG/JPEG sRGB-encoded).
    #[arg(long, value_name = "FILE")]
    pub albedo: Option<PathBuf>,
    /// Share of each pixel's samples, the darkest, left out as shadowed.
    #[arg(long, default_value_t = NormalOptions::default().dark)]
    pub dark: f64,
    /// Share of each pixel's samples, the brightest, left out as highlights.
    #[arg(long, default_value_t = NormalOptions::default().bright)]
    pub bright: f64,
    /// Reweighting passes (Tukey's biweight) after the trimmed fit; 0 for
    /// plain trimmed least squares; at most 100.
    #[arg(
        long,
        default_value_t = NormalOptions::default().iterations,
        value_parser = super::args::count(0, normals::MAX_ITERATIONS)
    )]
    pub iterations: usize,
    /// A true normal map to score against (as written by
    /// `render-olat --normals`): prints the median and mean angular error.
    #[arg(long, value_name = "FILE")]
    pub truth: Option<PathBuf>,
    /// Memory for decoded samples held at once, in MiB (16 to 16777216).
    #[arg(long, default_value_t = 1024, value_parser = super::args::memory_mib())]
    pub memory: usize,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub dataset_args: super::args::DatasetArgs,
}

/// Reads a normal map written by [`write_normal_picture`](super::common::write_normal_picture) back as unit normals.
fn read_normal_picture(path: &Path) -> Result<(usize, usize, Vec<[f32; 3]>)> {
    let img = imageio::read_rgb(path, Encoding::Linear)
        .with_context(|| format!("cannot read the normal map {}", escaped(path)))?;
    let raw = super::common::holds_components(path);
    let normals = img
        .pixels
        .chunks_exact(3)
        .map(|p| {
            let v = [p[0], p[1], p[2]].map(|x| if raw { x } else { x * 2.0 - 1.0 });
            eigenlight::vec3::unit_direction(v.map(f64::from), 1e-6)
                .map_or([0.0, 0.0, 1.0], |u| u.map(|x| x as f32))
        })
        .collect();
    Ok((img.width, img.height, normals))
}

pub fn run(args: Args, quiet: bool) -> Result<()> {
    check_picture_output(&args.output, "-o")?;
    if let Some(a) = &args.albedo {
        check_picture_output(a, "--albedo")?;
    }
    let truth = match &args.truth {
        Some(t) => Some(read_normal_picture(t)?),
        None => None,
    };
    let ds = args.dataset_args.open(&args.dataset, quiet || args.json)?;
    let mut inputs = super::dataset_files(&ds);
    inputs.extend(args.truth.clone());
    let outputs: Vec<&Path> = std::iter::once(args.output.as_path())
        .chain(args.albedo.as_deref())
        .collect();
    super::check_io(&inputs, &outputs, None)?;
    if let Some((w, h, _)) = &truth
        && (*w, *h) != (ds.width, ds.height)
    {
        bail!(
            "--truth {} is {w}×{h} but the dataset's images are {}×{}",
            args.truth
                .as_ref()
                .map(|p| escaped(p).to_string())
                .unwrap_or_default(),
            ds.width,
            ds.height
        );
    }
    let opts = NormalOptions {
        dark: args.dark,
        bright: args.bright,
        iterations: args.iterations,
        memory_budget: eigenlight::input::dataset::memory_budget_bytes(args.memory)?,
    };
    let started = std::time::Instant::now();
    let map = normals::estimate(&ds, &opts, &Bars::new(quiet || args.json))
        .with_context(|| format!("cannot estimate normals of {}", escaped(&args.dataset)))?;
    let seconds = started.elapsed().as_secs_f64();
    write_normal_picture(&args.output, map.width, map.height, &map.normals)?;
    if let Some(a) = &args.albedo {
        imageio::write_rgb(a, &normals::albedo_image(&map), &WriteOptions::default())
            .with_context(|| format!("cannot write the albedo {}", escaped(a)))?;
    }
    let error = truth
        .as_ref()
        .map(|(_, _, t)| normals::angular_error(&map.normals, t));
    if args.json {
        println!(
            "{}",
            json!({
                "output": args.output,
                "width": map.width, "height": map.height, "lights": ds.len(),
                "unsolved_pixels": map.unsolved,
                "seconds": seconds,
                "median_angular_error_deg": error.map(|e| e.0),
                "mean_angular_error_deg": error.map(|e| e.1),
            })
        );
    } else if !quiet {
        eprintln!(
            "wrote {}: {}×{} normals from {} lights in {seconds:.1} s",
            escaped(&args.output),
            map.width,
            map.height,
            ds.len()
        );
        if map.unsolved > 0 {
            eprintln!(
                "note: {} pixels could not be solved (black, or their kept lights lie in one plane): \
                 they hold (0, 0, 1)",
                map.unsolved
            );
        }
        if let Some((median, mean)) = error {
            eprintln!("angular error against the truth: median {median:.2}°, mean {mean:.2}°");
        }
    }
    Ok(())
}
