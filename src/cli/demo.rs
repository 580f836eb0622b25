//! `eigenlight demo`: the whole pipeline on a built-in scene, no input.

use super::progress::Bars;
use anyhow::{Context, Result};
use eigenlight::error::escaped;
use eigenlight::eval::experiment::{self, Case, Lighting, Pictures, Plan, Results, Row, Timing};
use eigenlight::eval::{BuildOptions, Variant};
use eigenlight::input::dataset::{Dataset, OpenOptions};
use eigenlight::input::imageio::ToneMap;
use eigenlight::model::grid::HemisphereGrid;
use eigenlight::model::{Model, Quantization};
use eigenlight::scene::SceneKind;
use eigenlight::synthesis::light::LightMap;
use eigenlight::synthesis::light::sky::{Sky, built_in_skies};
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
    #[arg(long, default_value = "320x240", value_parser = super::args::parse_size)]
    pub size: (usize, usize),
    /// Eigencomponents of the paper's method (the table also shows fewer):
    /// 1 to the 349 cells of its grid.
    #[arg(long, short = 'p', default_value_t = 25, value_parser = super::args::count(1, paper_cells()))]
    pub components: usize,
    /// Bytes per pixel of the default model's file (what `compress` makes:
    /// the whole file over the pixels); plain PCA gets P = budget/3 of the
    /// 349 cells in 8-bit codes (at least 1). Default: `compress`'s, 24 for
    /// the float scenes (more on tiny images, whose bases are shared by few
    /// pixels).
    #[arg(long, value_parser = super::args::budget)]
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
    super::common::check_size_memory(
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
            "1/2 rendering the {} scene under {} lights at {w}×{h} …",
            scene.name(),
            lights.len()
        );
    }
    let t = Instant::now();
    let lp = super::common::render_dataset(scene, w, h, &lights, &olat, "exr", &bars)
        .with_context(|| {
            format!(
                "cannot render into {}",
                eigenlight::error::escaped(&shown("olat"))
            )
        })?;
    let render_s = t.elapsed().as_secs_f64();

    let ds = Dataset::open(&lp, OpenOptions::default())?;
    let budget = args.budget.unwrap_or_else(|| {
        eigenlight::precompute::choose::default_budget_for(&ds, grid.len(), None)
    });
    let plan = plan(args.components, budget);
    if !quiet {
        eprintln!("2/2 compressing, relighting under skies and a light, scoring …");
    }
    let lightings = lightings(&grid);
    // The default model is kept and written.
    let mut default = None;
    let results = experiment::run_plan(&ds, &lightings, &plan, dir, &bars, &mut |case, m| {
        if case.variant == Variant::Default {
            m.save(&dir.join("model.safetensors"))?;
            default = Some(m.clone());
        }
        Ok(())
    })?;
    let model = default.expect("the plan has the default model");
    let compress_s: f64 = results.rows.iter().map(|r| r.build_seconds).sum();
    let cases: Vec<(&Case, &Row)> = plan.cases.iter().zip(&results.rows).collect();
    let mut rows = Vec::new();
    let mut pictures = Vec::new();
    for (li, l) in lightings.iter().enumerate() {
        for (case, row) in &cases {
            let s = &row.lightings[li];
            rows.push(json!({
                "case": case.name, "light": l.name, "components": row.components,
                "bytes_per_pixel": row.bytes_per_pixel, "fps": s.fps,
                "psnr_eq17_db": s.score.psnr_eq17, "flip": s.score.flip,
            }));
            if case.pictures.under(li, &l.name) {
                pictures.push(shown(&format!("{}_{}.png", l.name, case.name)));
                pictures.push(shown(&format!("{}_{}_error.png", l.name, case.name)));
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
    let table = table(
        scene,
        &results,
        &cases,
        &model,
        budget,
        (render_s, compress_s, t_all),
        &args.output,
    )?;
    Ok((summary, table))
}

/// The demo's models: the paper's method, one model per P as in its Table 1
/// (aligned coefficients are least-squares fits, so P = 5 is not the first
/// 5 of P = 25); plain PCA (per-channel, unaligned, one basis) in the
/// budget's bytes; the default model within the budget. Pictured: the
/// paper's at its largest P, the others, under every lighting; timed as
/// `relight --bench`'s whole frames; pictures in the ACES tone map.
fn plan(components: usize, budget: f64) -> Plan {
    let build = BuildOptions {
        budget: Some(budget),
        ..BuildOptions::default()
    };
    let ks: Vec<usize> = [1, 5, 10, 25]
        .into_iter()
        .filter(|&k| k < components)
        .chain([components])
        .collect();
    let mut cases: Vec<Case> = ks
        .iter()
        .map(|&k| Case {
            name: "paper".into(),
            variant: Variant::Pca {
                aligned: true,
                joint: false,
            },
            components: k,
            quantization: build.quantization,
            pictures: if k == components {
                Pictures::All
            } else {
                Pictures::None
            },
            note: format!("compressing with the paper's method to P = {k} …"),
        })
        .collect();
    let plain = ((budget / 3.0) as usize).clamp(1, paper_cells());
    cases.push(Case {
        name: "plain".into(),
        variant: Variant::Pca {
            aligned: false,
            joint: false,
        },
        components: plain,
        quantization: Quantization::U8,
        pictures: Pictures::All,
        note: format!(
            "compressing with plain PCA to P = {plain} (8-bit, {} B/px) …",
            3 * plain
        ),
    });
    cases.push(Case {
        name: "default".into(),
        variant: Variant::Default,
        components: 0,
        quantization: build.quantization,
        pictures: Pictures::All,
        note: format!(
            "compressing with the default settings (chosen by cross-validation within {budget} B/px) …"
        ),
    });
    Plan {
        cases,
        build,
        held_out: Vec::new(),
        tonemap: ToneMap::Aces,
        timing: Timing::FastestPass,
    }
}

/// The demo's lightings: the three built-in skies and a distant light of
/// intensity π.
fn lightings(grid: &HemisphereGrid) -> Vec<Lighting> {
    let mut directional = LightMap::zero(grid.len());
    directional.add_directional(grid, [0.5, -0.45, 0.74], [std::f64::consts::PI; 3], 0.0);
    built_in_skies()
        .map(|(name, params)| Lighting {
            name: name.into(),
            map: LightMap::from_sky(grid, &Sky::new(params), 0.0),
        })
        .chain([Lighting {
            name: "light".into(),
            map: directional,
        }])
        .collect()
}

/// The table the demo prints: one row a case, its scores under each
/// lighting, the slowest lighting's frames per second.
fn table(
    scene: SceneKind,
    results: &Results,
    cases: &[(&Case, &Row)],
    model: &Model,
    budget: f64,
    (render_s, compress_s, t_all): (f64, f64, Instant),
    output: &std::path::Path,
) -> Result<String> {
    use std::fmt::Write;
    let mut t = String::new();
    writeln!(
        t,
        "\nRelighting {} at {}×{}, {} lights, {} threads. `paper`: the paper's method (major-axis aligned, \
         per-channel, f16); `plain`: plain PCA (unaligned, per-channel, 8-bit); `default`: what \
         `compress` makes within {} B/px ({}, {} cluster{}, {}, {}).",
        scene.name(),
        results.width,
        results.height,
        results.lights_fitted,
        results.threads,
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
    for name in &results.lightings {
        write!(t, " {:>17}", name)?;
    }
    writeln!(t)?;
    for (case, row) in cases {
        let fps = row
            .lightings
            .iter()
            .map(|l| l.fps)
            .fold(f64::INFINITY, f64::min);
        write!(
            t,
            "{:<8} {:>4} {:>5.1} {fps:>7.0}",
            case.name, row.components, row.bytes_per_pixel
        )?;
        for l in &row.lightings {
            write!(t, " {:>6.2} dB {:>6.4}", l.score.psnr_eq17, l.score.flip)?;
        }
        writeln!(t)?;
    }
    writeln!(
        t,
        "\n(the paper, 2005: 1.6 fps at P = 25, 320×240). Pictures and summary.json in {}; \
         took {:.0} s (render {:.0} s, compress {:.0} s).",
        escaped(output),
        t_all.elapsed().as_secs_f64(),
        render_s,
        compress_s
    )?;
    Ok(t)
}
