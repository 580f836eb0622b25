//! `eigenlight demo`: the whole pipeline on a built-in scene, no input.

use super::progress::Bars;
use anyhow::{Context, Result};
use eigenlight::color::auto_exposure_ev;
use eigenlight::error::escaped;
use eigenlight::eval::reference::uncompressed;
use eigenlight::input::dataset::{Dataset, OpenOptions};
use eigenlight::input::imageio::{self, Encoding, RgbImage, ToneMap, WriteOptions};
use eigenlight::metrics::psnr_paper;
use eigenlight::model::grid::HemisphereGrid;
use eigenlight::precompute::compress::{CompressOptions, compress};
use eigenlight::precompute::interpolate::CellSampling;
use eigenlight::progress::Silent;
use eigenlight::scene::SceneKind;
use eigenlight::synthesis::light::LightMap;
use eigenlight::synthesis::light::sky::{Sky, built_in_skies};
use eigenlight::synthesis::relight::Relighter;
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Folder for everything the demo writes.
    #[arg(short, long, default_value = "eigenlight-demo")]
    pub output: PathBuf,
    /// The built-in scene: `spheres` (the paper's kind of scene: glossy,
    /// mirror and diffuse spheres on a checkered plane, seen in
    /// perspective) or `tabletop` (objects on a table seen from above, hard
    /// cast shadows, a sharp highlight, metal and a printed card); both lit
    /// from the 349 cells of the grid, in floats.
    #[arg(long, default_value = "spheres")]
    pub scene: String,
    /// Image size of the built-in scene.
    #[arg(long, default_value = "320x240", value_parser = super::parse_size)]
    pub size: (usize, usize),
    /// Eigencomponents of the paper's method (the table also shows fewer):
    /// 1 to the 349 cells of its grid.
    #[arg(long, short = 'p', default_value_t = 25, value_parser = super::count(1, paper_cells()))]
    pub components: usize,
    /// Bytes per pixel of the default model's file (what `compress` makes:
    /// the whole file over the pixels); plain PCA gets P = budget/3 of the
    /// 349 cells in 8-bit codes (at least 1). Default: `compress`'s, 24 for
    /// the float scenes (more on tiny images, whose bases are shared by few
    /// pixels).
    #[arg(long, value_parser = super::budget)]
    pub budget: Option<f64>,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Cells of the paper's grid (Q = 21), which every model of the demo has:
/// the bound of its components (checked before the minute of rendering).
fn paper_cells() -> usize {
    HemisphereGrid::paper().len()
}

/// Frames per second of χ + per-pixel sum: the whole-frame figure of
/// `relight --bench` (frame by frame, fastest pass of 30 frames within
/// 0.25 s).
fn frames_per_second(r: &Relighter, map: &LightMap, k: usize, out: &mut RgbImage) -> Result<f64> {
    let maps = vec![map.clone(); 30];
    Ok(1.0 / super::relight_bench::whole_frames(r, &maps, k, &mut out.pixels, 0.25)?)
}

/// The folder the demo writes (and may replace).
const DEMO_FOLDER: eigenlight::atomic::FolderKind = eigenlight::atomic::FolderKind {
    what: "demo folder",
    owns: |name| {
        matches!(name, "olat" | "model.safetensors" | "summary.json") || name.ends_with(".png")
    },
};

pub fn run(args: Args, quiet: bool) -> Result<()> {
    let scene = match args.scene.as_str() {
        "spheres" => SceneKind::Spheres,
        "tabletop" => SceneKind::Tabletop,
        other => anyhow::bail!("unknown --scene {other:?}: use spheres or tabletop"),
    };
    // The render is the demo's largest allocation: sizes that cannot fit
    // are refused before the folder is made.
    super::render_olat::check_size_memory(
        args.size,
        eigenlight::scene::RENDER_BYTES_PER_PIXEL,
        (None, false),
        "render the scene",
    )?;
    super::check_io(&[], &[], Some((&args.output, &DEMO_FOLDER)))?;
    // The folder whole or not at all.
    let (summary, table) = eigenlight::atomic::write_folder(&args.output, &DEMO_FOLDER, |dir| {
        demo_in(dir, scene, &args, quiet)
            .map_err(|e| eigenlight::Error::Invalid(super::describe(&e)))
    })?;
    if args.json {
        return super::print_json(&summary);
    }
    print!("{table}");
    Ok(())
}

/// The demo, written into folder `dir` (a temporary one, renamed to
/// `args.output` when whole): the summary and the table to print.
fn demo_in(
    dir: &std::path::Path,
    scene: SceneKind,
    args: &Args,
    quiet: bool,
) -> Result<(serde_json::Value, String)> {
    use std::fmt::Write;
    let t_all = Instant::now();
    // Paths as they will be once the folder is in place.
    let shown = |name: &str| args.output.join(name);
    let olat = dir.join("olat");
    let (w, h) = args.size;
    let bars = Bars::new(quiet);
    let grid = HemisphereGrid::paper();
    let lights: Vec<[f64; 3]> = grid.cells().iter().map(|c| c.direction).collect();
    if !quiet {
        eprintln!(
            "1/3 rendering the {} scene under {} lights at {w}×{h} …",
            scene.name(),
            lights.len()
        );
    }
    let t = Instant::now();
    let lp = super::render_olat::render_dataset(scene, w, h, &lights, &olat, "exr", &bars)
        .with_context(|| {
            format!(
                "cannot render into {}",
                eigenlight::error::escaped(&shown("olat"))
            )
        })?;
    let render_s = t.elapsed().as_secs_f64();

    let ds = Dataset::open(&lp, OpenOptions::default())?;
    let ks: Vec<usize> = [1, 5, 10, 25]
        .into_iter()
        .filter(|&k| k < args.components)
        .chain([args.components])
        .collect();
    // The paper's method, one model per P as in its Table 1 (aligned
    // coefficients are least-squares fits, so P = 5 is not the first 5 of
    // P = 25), then the default model within the budget.
    let mut cases: Vec<(&str, eigenlight::model::Model)> = Vec::new();
    let t = Instant::now();
    for &k in &ks {
        if !quiet {
            eprintln!("2/3 compressing with the paper's method to P = {k} …");
        }
        let opts = CompressOptions {
            components: k,
            alignment: eigenlight::model::Alignment::MajorAxis,
            ..Default::default()
        };
        cases.push(("paper", compress(&ds, &opts, &bars)?));
    }
    let budget = args.budget.unwrap_or_else(|| {
        eigenlight::precompute::choose::default_budget_for(&ds, grid.len(), None)
    });
    if !quiet {
        eprintln!(
            "2/3 compressing with the default settings (chosen by cross-validation within {} B/px) …",
            budget
        );
    }
    // Plain PCA (per-channel, unaligned, one basis) in the same bytes.
    let plain = CompressOptions {
        components: ((budget / 3.0) as usize).clamp(1, paper_cells()),
        alignment: eigenlight::model::Alignment::None,
        quantization: eigenlight::model::Quantization::U8,
        ..Default::default()
    };
    if !quiet {
        eprintln!(
            "2/3 compressing with plain PCA to P = {} (8-bit, {} B/px) …",
            plain.components,
            3 * plain.components
        );
    }
    cases.push(("plain", compress(&ds, &plain, &bars)?));
    let model = eigenlight::precompute::choose::default_model(
        &ds,
        &CompressOptions::default(),
        budget,
        &bars,
    )?;
    cases.push(("default", model.clone()));
    let compress_s = t.elapsed().as_secs_f64();
    let model_path = dir.join("model.safetensors");
    model.save(&model_path)?;

    if !quiet {
        eprintln!("3/3 relighting …");
    }
    let mut directional = LightMap::zero(grid.len());
    directional.add_directional(&grid, [0.5, -0.45, 0.74], [std::f64::consts::PI; 3], 0.0);
    let mut scenes: Vec<(&str, LightMap)> = built_in_skies()
        .map(|(name, params)| (name, LightMap::from_sky(&grid, &Sky::new(params), 0.0)))
        .collect();
    scenes.push(("light", directional));
    let relighters = cases
        .iter()
        .map(|(_, m)| Relighter::new(m))
        .collect::<eigenlight::Result<Vec<_>>>()?;
    // Lights on the cell centres: every model's maps are the samples.
    let sampling = CellSampling::new(&grid, &ds.directions(), model.info.interpolation)?
        .in_space(model.info.interpolation_space);
    let mut img = RgbImage::new(w, h);
    let mut rows = Vec::new();
    let mut pictures = Vec::new();
    for (name, map) in &scenes {
        let reference = uncompressed(&ds, &sampling, map, &Silent)?;
        let write = WriteOptions {
            exposure_ev: auto_exposure_ev(&reference.pixels),
            tonemap: ToneMap::Aces,
            encoding: Encoding::Srgb,
        };
        let ref_path = dir.join(format!("{name}_reference.png"));
        imageio::write_rgb(&ref_path, &reference, &write)?;
        for ((case, m), relighter) in cases.iter().zip(&relighters) {
            let k = m.info.components;
            let fps = frames_per_second(relighter, map, k, &mut img)?;
            let psnr = psnr_paper(&reference.pixels, &img.pixels);
            let flip = eigenlight::eval::flip_score(&reference, &img);
            rows.push(json!({
                "case": case, "light": name, "components": k,
                "bytes_per_pixel": m.file_bytes_per_pixel()?, "fps": fps,
                "psnr_eq17_db": psnr, "flip": flip,
            }));
            // Pictures of the default model, plain PCA and the paper's at its largest P.
            let largest = *case == "paper" && k == *ks.last().expect("at least one P");
            if *case != "paper" || largest {
                let out = dir.join(format!("{name}_{case}.png"));
                imageio::write_rgb(&out, &img, &write)?;
                let heat = dir.join(format!("{name}_{case}_error.png"));
                imageio::write_rgb(
                    &heat,
                    &eigenlight::eval::heat_map(&reference, &img),
                    &WriteOptions {
                        encoding: Encoding::Linear,
                        ..Default::default()
                    },
                )?;
                pictures.push(shown(&format!("{name}_{case}.png")));
                pictures.push(shown(&format!("{name}_{case}_error.png")));
            }
        }
    }
    let summary = json!({
        "folder": args.output,
        "scene": scene.name(),
        "size": [w, h],
        "lights": ds.len(),
        "model": shown("model.safetensors"),
        "model_bytes_per_pixel": model.file_bytes_per_pixel()?,
        "model_settings": model.info.selection.as_deref().and_then(|t| serde_json::from_str::<serde_json::Value>(t).ok()),
        "alignment": model.info.alignment.name(),
        "seconds": {"render": render_s, "compress": compress_s, "total": t_all.elapsed().as_secs_f64()},
        "threads": rayon::current_num_threads(),
        "table": rows,
        "pictures": pictures,
    });
    eigenlight::atomic::write_bytes_atomic(
        &dir.join("summary.json"),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    let mut t = String::new();
    writeln!(
        t,
        "\nRelighting {} at {w}×{h}, {} lights, {} threads. `paper`: the paper's method (major-axis aligned, \
         per-channel, f16); `plain`: plain PCA (unaligned, per-channel, 8-bit); `default`: what \
         `compress` makes within {} B/px ({}, {} cluster{}, {}, {}).",
        scene.name(),
        ds.len(),
        rayon::current_num_threads(),
        budget,
        model.info.color.name(),
        model.clusters(),
        if model.clusters() == 1 { "" } else { "s" },
        model.info.alignment.name(),
        model.quantization().name(),
    )?;
    writeln!(
        t,
        "PSNR (eq. 17) and ꟻLIP (0 = no visible difference) against the uncompressed image, \
         frames per second (χ + per-pixel sum):\n"
    )?;
    write!(t, "{:<8} {:>4} {:>5} {:>7}", "case", "P", "B/px", "fps")?;
    for (name, _) in &scenes {
        write!(t, " {:>17}", name)?;
    }
    writeln!(t)?;
    for (ci, (case, m)) in cases.iter().enumerate() {
        let of_case: Vec<&serde_json::Value> = rows.iter().skip(ci).step_by(cases.len()).collect();
        let fps = of_case
            .iter()
            .map(|r| r["fps"].as_f64().unwrap_or(0.0))
            .fold(f64::INFINITY, f64::min);
        write!(
            t,
            "{case:<8} {:>4} {:>5.1} {fps:>7.0}",
            m.info.components,
            m.file_bytes_per_pixel()?
        )?;
        for r in &of_case {
            write!(
                t,
                " {:>6.2} dB {:>6.4}",
                r["psnr_eq17_db"].as_f64().unwrap_or(f64::NAN),
                r["flip"].as_f64().unwrap_or(f64::NAN)
            )?;
        }
        writeln!(t)?;
    }
    writeln!(
        t,
        "\n(the paper, 2005: 1.6 fps at P = 25, 320×240). Pictures and summary.json in {}; \
         took {:.0} s (render {:.0} s, compress {:.0} s).",
        escaped(&args.output),
        t_all.elapsed().as_secs_f64(),
        render_s,
        compress_s
    )?;
    Ok((summary, t))
}
