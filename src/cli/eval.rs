//! `eigenlight eval`: the paper's Table 1 and more, as a report.

use super::progress::Bars;
use anyhow::{Context, Result, bail};
use eigenlight::eval::{self, BuildOptions, Series, Variant};
use eigenlight::input::dataset::Dataset;
use eigenlight::input::imageio::{self, Encoding, RgbImage};
use eigenlight::precompute::grid::{HemisphereGrid, Projection};
use eigenlight::precompute::interpolate::CellSampling;
use eigenlight::precompute::interpolate::InterpolationSpace;
use eigenlight::precompute::model::Quantization;
use eigenlight::synthesis::light::sky::{Sky, SkyParams};
use eigenlight::synthesis::light::{EnvFormat, LightMap};
use eigenlight::synthesis::relight::{Relighter, uncompressed};
use serde_json::{Value, json};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The dataset: a folder holding one .lp file, or the .lp file.
    pub dataset: PathBuf,
    /// Lighting to relight under, several times: an HDR probe file, or
    /// `sky:morning`, `sky:noon`, `sky:sunset`, `sky:ELEVATION,AZIMUTH`.
    /// `light:X,Y,Z` is a directional light of unit intensity (where speckle
    /// and ghost shadows show). Default: the three built-in skies.
    #[arg(long)]
    pub env: Vec<String>,
    /// Layout of probe files: auto (2:1 is lat-long), latlong, fisheye, angular, mirror-ball.
    #[arg(long, default_value = "auto")]
    pub env_format: String,
    /// Numbers of components for the PCA variants.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3,5,10,25")]
    pub components: Vec<usize>,
    /// Variants: default (what `compress` makes: settings chosen by
    /// cross-validation within --budget), paper (major-axis aligned PCA),
    /// pca (plain), joint and joint-paper (joint colour basis, plain and
    /// aligned: P coefficients a pixel instead of 3P), ptm, hsh2, hsh3, sh4.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "default,paper,pca,ptm,hsh2,hsh3,sh4"
    )]
    pub variants: Vec<String>,
    /// Leave-lights-out: hold out the lights of this .lp (matched by
    /// direction), fit on the rest, compare relit and held-out images.
    #[arg(long)]
    pub holdout: Option<PathBuf>,
    /// Leave-lights-out: hold out every N-th light.
    #[arg(long)]
    pub holdout_every: Option<usize>,
    /// Grid size Q.
    #[arg(long, default_value_t = 21)]
    pub grid: usize,
    /// Coefficient storage of every variant.
    #[arg(long, default_value = "f16")]
    pub quantize: String,
    /// Report folder (report.md, results.json, pictures, plots).
    #[arg(short, long, default_value = "eval-report")]
    pub output: PathBuf,
    /// Report title.
    #[arg(long)]
    pub title: Option<String>,
    /// What the PCA variants interpolate between irregular lights: linear
    /// or encoded (sRGB) values (see `compress --interpolate-in`).
    #[arg(long, default_value = "linear")]
    pub interpolate_in: String,
    /// How the PCA variants lay irregular lights onto the cells: auto
    /// (direct or rbf), rbf, smooth-rbf, hsh2 or nearest (see `compress
    /// --interpolation`).
    #[arg(long, default_value = "auto")]
    pub interpolation: String,
    /// Bytes per pixel of the `default` variant's model (default: 27 for
    /// 8-bit images, 78 for float).
    #[arg(long)]
    pub budget: Option<usize>,
    /// Clusters of clustered PCA for the PCA variants (paper, pca, joint,
    /// joint-paper; see `compress --clusters`).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=256))]
    pub clusters: u16,
    /// Memory for decoded samples, MiB.
    #[arg(long, default_value_t = 1024)]
    pub memory: usize,
    /// Prefix for the links to pictures and plots in report.md (default:
    /// relative to report.md itself), for including the report elsewhere.
    #[arg(long, default_value = "")]
    pub link_prefix: String,
    /// Print the results as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub dataset_args: super::DatasetArgs,
}

/// A named lighting.
struct Env {
    name: String,
    map: LightMap,
}

fn load_env(spec: &str, format: &str, grid: &HemisphereGrid) -> Result<Env> {
    if let Some(rest) = spec.strip_prefix("sky:") {
        let (elev, az) = match rest {
            "morning" => (12.0, 100.0),
            "noon" => (62.0, 180.0),
            "sunset" => (3.0, 265.0),
            other => {
                let (e, a) = other.split_once(',').with_context(|| {
                    format!("--env {spec}: use sky:morning, sky:noon, sky:sunset or sky:ELEV,AZ")
                })?;
                (
                    e.trim()
                        .parse()
                        .with_context(|| format!("--env {spec}: {e:?} is not a number"))?,
                    a.trim()
                        .parse()
                        .with_context(|| format!("--env {spec}: {a:?} is not a number"))?,
                )
            }
        };
        let sky = Sky::new(SkyParams::new(elev, az, 3.0)?);
        return Ok(Env {
            name: rest.replace(',', "_"),
            map: LightMap::from_sky(grid, &sky, 0.0),
        });
    }
    if let Some(rest) = spec.strip_prefix("light:") {
        // A directional light: where speckle and ghost shadows show.
        let v: Vec<f64> = rest
            .split(',')
            .map(|x| x.trim().parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .ok()
            .filter(|v: &Vec<f64>| v.len() == 3)
            .with_context(|| format!("--env {spec}: use light:X,Y,Z (a direction)"))?;
        let d = eigenlight::vec3::unit_direction([v[0], v[1], v[2]], 1e-9)
            .filter(|d| d[2] >= 0.0)
            .with_context(|| {
                format!("--env {spec}: give a direction on the upper hemisphere (z ≥ 0)")
            })?;
        let mut map = LightMap::zero(grid.len());
        map.add_directional(grid, d, [1.0; 3], 0.0);
        return Ok(Env {
            name: format!("light_{}", rest.replace([',', ' '], "_")),
            map,
        });
    }
    let path = Path::new(spec);
    let img = imageio::read_rgb(path, Encoding::Linear)
        .with_context(|| format!("cannot read probe {spec}"))?;
    let f = if format == "auto" {
        EnvFormat::guess(img.width, img.height).with_context(|| {
            format!("{spec}: a square probe needs --env-format fisheye, angular or mirror-ball")
        })?
    } else {
        EnvFormat::from_name(format).with_context(|| format!("unknown --env-format {format:?}"))?
    };
    let (map, _) = LightMap::from_probe(grid, &img, f, 0.0, path)?;
    let name = path
        .file_stem()
        .unwrap_or_default()
        .to_string_lossy()
        .into_owned();
    Ok(Env { name, map })
}

fn write_png(path: &Path, img: &RgbImage, reference: &RgbImage) -> Result<()> {
    imageio::write_rgb(path, img, &eval::display_options(reference))
        .with_context(|| format!("cannot write {}", path.display()))
}

pub fn run(args: Args, quiet: bool) -> Result<()> {
    let variants: Vec<Variant> = args
        .variants
        .iter()
        .map(|v| {
            Variant::from_name(v.trim()).with_context(|| {
                format!(
                    "unknown variant {v:?}: use default, paper, pca, joint, joint-paper, ptm, hsh2, hsh3 or sh4"
                )
            })
        })
        .collect::<Result<_>>()?;
    let quantization = Quantization::from_name(&args.quantize)
        .with_context(|| format!("unknown --quantize {:?}: use f32, f16 or u8", args.quantize))?;
    let grid = HemisphereGrid::new(args.grid, Projection::Equidistant)?;
    // Joint colour components are coloured maps: up to 3 × cells of them.
    let most = if variants
        .iter()
        .any(|v| matches!(v, Variant::Pca { joint: true, .. }))
    {
        3 * grid.len()
    } else {
        grid.len()
    };
    if let Some(&bad) = args.components.iter().find(|&&p| p == 0 || p > most) {
        bail!("--components {bad}: use 1 to {most} (the grid's cells, 3 × for joint colour)");
    }
    let ds_all = args.dataset_args.open(&args.dataset, quiet || args.json)?;
    // Refuse images too large for the memory budget before any work.
    ds_all
        .band_plan(args.memory.max(1) << 20)
        .with_context(|| format!("cannot evaluate {}", args.dataset.display()))?;
    // Leave-lights-out split.
    let held: Vec<usize> = match (&args.holdout, args.holdout_every) {
        (Some(_), Some(_)) => bail!("give --holdout or --holdout-every, not both"),
        (Some(lp), None) => {
            let f = eigenlight::input::lp::read_lp(lp, eigenlight::input::lp::BelowHorizon::Error)?;
            f.lights
                .iter()
                .map(|l| {
                    ds_all
                        .lights
                        .iter()
                        .position(|d| {
                            eigenlight::precompute::grid::angle_between(d.direction, l.direction)
                                < 1e-4
                        })
                        .with_context(|| {
                            format!(
                                "{}:{}: no light of the dataset has this direction",
                                lp.display(),
                                l.line
                            )
                        })
                })
                .collect::<Result<_>>()?
        }
        (None, Some(n)) => eval::holdout_every(ds_all.len(), n)?,
        (None, None) => Vec::new(),
    };
    let train: Vec<usize> = (0..ds_all.len()).filter(|i| !held.contains(i)).collect();
    let ds: Dataset = if held.is_empty() {
        ds_all.clone()
    } else {
        ds_all.subset(&train)?
    };
    let env_specs: Vec<String> = if args.env.is_empty() {
        ["sky:morning", "sky:noon", "sky:sunset"]
            .map(String::from)
            .to_vec()
    } else {
        args.env.clone()
    };
    let envs: Vec<Env> = env_specs
        .iter()
        .map(|s| load_env(s, &args.env_format, &grid))
        .collect::<Result<_>>()?;
    std::fs::create_dir_all(&args.output)
        .with_context(|| format!("cannot create {}", args.output.display()))?;
    let pics = args.output.join("pictures");
    std::fs::create_dir_all(&pics)?;
    let bars = Bars::new(quiet);
    let opts = BuildOptions {
        q: args.grid,
        projection: Projection::Equidistant,
        quantization,
        interpolation_space: InterpolationSpace::from_name(&args.interpolate_in).with_context(
            || {
                format!(
                    "unknown --interpolate-in {:?}: use linear or encoded",
                    args.interpolate_in
                )
            },
        )?,
        interpolation: eigenlight::precompute::interpolate::Interpolation::from_name(
            &args.interpolation,
        )
        .with_context(|| {
            format!(
                "unknown --interpolation {:?}: use auto, direct, nearest, rbf, smooth-rbf or hsh2",
                args.interpolation
            )
        })?,
        budget: args.budget,
        memory_budget: args.memory.max(1) << 20,
        clusters: args.clusters as usize,
    };

    // References: the uncompressed relighting of the fitted lights.
    let sampling = CellSampling::new(&grid, &ds.directions(), opts.interpolation)?
        .in_space(opts.interpolation_space);
    let references: Vec<RgbImage> = envs
        .iter()
        .map(|e| uncompressed(&ds, &sampling, &e.map, &bars))
        .collect::<eigenlight::Result<_>>()?;
    for (e, r) in envs.iter().zip(&references) {
        write_png(&pics.join(format!("{}_reference.png", e.name)), r, r)?;
    }
    // 8-bit photographs (PNG/JPEG, or TIFF of 8 bits) are also scored in
    // their own 8-bit codes, as RTI tools report held-out quality.
    let eight_bit = ds_all.integer_images();
    let held_images: Vec<RgbImage> = held
        .iter()
        .map(|&i| ds_all.read_image(i))
        .collect::<eigenlight::Result<_>>()?;

    let mut rows: Vec<Value> = Vec::new();
    for &v in &variants {
        let ps: Vec<usize> = match v.fixed_terms() {
            Some(j) => vec![j],
            None => args.components.clone(),
        };
        let max_p = *ps.iter().max().expect("components given");
        for &p in &ps {
            if !quiet {
                eprintln!("{} P = {p} …", v.name());
            }
            let built = std::time::Instant::now();
            let model = eval::build(&ds, v, p, &opts, &bars)
                .with_context(|| format!("variant {} with P = {p}", v.name()))?;
            let build_seconds = built.elapsed().as_secs_f64();
            let relighter = Relighter::new(&model)?;
            let k = model.info.components;
            let mut per_env = Vec::new();
            // A model whose maps were made otherwise (the default variant
            // may choose encoded values or the HSH fit) is scored against
            // the uncompressed relight of its own maps: the columns measure
            // compression; the held-out column measures everything.
            let own = (model.info.basis_kind == eigenlight::precompute::model::BasisKind::Pca
                && (model.info.interpolation_space != sampling.space
                    || (model.info.interpolation != sampling.method
                        && model.info.interpolation
                            != eigenlight::precompute::interpolate::Interpolation::Auto)))
                .then(|| -> Result<Vec<RgbImage>> {
                    let own = CellSampling::new(&grid, &ds.directions(), model.info.interpolation)?
                        .in_space(model.info.interpolation_space);
                    Ok(envs
                        .iter()
                        .map(|e| uncompressed(&ds, &own, &e.map, &bars))
                        .collect::<eigenlight::Result<_>>()?)
                })
                .transpose()?;
            let refs = own.as_ref().unwrap_or(&references);
            for (ei, (e, reference)) in envs.iter().zip(refs).enumerate() {
                let (fps, img) = eval::time_relight(&relighter, &e.map, k)?;
                let s = eval::score(reference, &img);
                // Pictures under the first lighting and every distant light
                // (where speckle and ghost shadows show) for every variant.
                let pictured = ei == 0 || e.name.starts_with("light");
                if p == max_p && (pictured || matches!(v, Variant::Pca { aligned: true, .. })) {
                    write_png(
                        &pics.join(format!("{}_{}.png", e.name, v.name())),
                        &img,
                        reference,
                    )?;
                    let heat = eval::heat_map(reference, &img);
                    imageio::write_rgb(
                        &pics.join(format!("{}_{}_error.png", e.name, v.name())),
                        &heat,
                        &imageio::WriteOptions {
                            encoding: Encoding::Linear,
                            ..Default::default()
                        },
                    )?;
                }
                per_env.push(json!({"env": e.name, "fps": fps, "psnr_eq17_db": s.psnr_eq17, "psnr_db": s.psnr, "ssim": s.ssim, "flip": s.flip, "outliers": s.outliers}));
            }
            let mut holdout = Value::Null;
            if !held.is_empty() {
                let mut scores = Vec::new();
                let mut psnr8 = Vec::new();
                for (&i, truth) in held.iter().zip(&held_images) {
                    let mut map = LightMap::zero(grid.len());
                    map.add_directional(&grid, ds_all.lights[i].direction, [1.0; 3], 0.0);
                    let img = relighter.render(&map, k)?;
                    scores.push(eval::score(truth, &img));
                    if eight_bit {
                        psnr8.push(eigenlight::eval::metrics::psnr_8bit(
                            &truth.pixels,
                            &img.pixels,
                            ds_all.integer_encoding == eigenlight::input::imageio::Encoding::Srgb,
                        ));
                    }
                }
                let n = scores.len() as f64;
                holdout = json!({
                    "lights": held.len(),
                    "psnr_eq17_db": scores.iter().map(|s| s.psnr_eq17).sum::<f64>() / n,
                    "psnr_db": scores.iter().map(|s| s.psnr).sum::<f64>() / n,
                    "ssim": scores.iter().map(|s| s.ssim).sum::<f64>() / n,
                    "flip": scores.iter().map(|s| s.flip).sum::<f64>() / n,
                    "outliers": scores.iter().map(|s| s.outliers).sum::<f64>() / n,
                });
                if eight_bit {
                    // The field's figure: PSNR of the 8-bit pictures, averaged over lights.
                    holdout["psnr_8bit_db"] = json!(psnr8.iter().sum::<f64>() / n);
                }
            }
            rows.push(json!({
                "variant": v.name(),
                "components": k,
                "clusters": model.clusters(),
                "bytes_per_pixel": model.bytes_per_pixel(),
                "build_seconds": build_seconds,
                "envs": per_env,
                "holdout": holdout,
            }));
        }
    }

    // Plots.
    let mean_psnr = |r: &Value| -> f64 {
        let e = r["envs"].as_array().map(Vec::as_slice).unwrap_or(&[]);
        e.iter()
            .filter_map(|x| x["psnr_eq17_db"].as_f64())
            .sum::<f64>()
            / e.len().max(1) as f64
    };
    let series = |x: &dyn Fn(&Value) -> f64, y: &dyn Fn(&Value) -> f64| -> Vec<Series> {
        variants
            .iter()
            .map(|v| Series {
                name: v.name(),
                points: rows
                    .iter()
                    .filter(|r| r["variant"] == v.name().as_str())
                    .map(|r| (x(r), y(r)))
                    .collect(),
            })
            .collect()
    };
    let p_of = |r: &Value| r["components"].as_f64().unwrap_or(0.0);
    let bytes_of = |r: &Value| r["bytes_per_pixel"].as_f64().unwrap_or(0.0);
    eval::plot_svg(
        &args.output.join("psnr_vs_components.svg"),
        "PSNR (eq. 17, mean over the lightings) against components",
        "components P (per colour channel)",
        "PSNR [dB]",
        &series(&p_of, &mean_psnr),
        true,
    )?;
    eval::plot_svg(
        &args.output.join("psnr_vs_bytes.svg"),
        "PSNR (eq. 17, mean over the lightings) against stored bytes per pixel",
        "bytes per pixel",
        "PSNR [dB]",
        &series(&bytes_of, &mean_psnr),
        true,
    )?;
    if !held.is_empty() {
        let h = |r: &Value| r["holdout"]["psnr_eq17_db"].as_f64().unwrap_or(f64::NAN);
        eval::plot_svg(
            &args.output.join("holdout_psnr.svg"),
            "Leave-lights-out PSNR (eq. 17) against stored bytes per pixel",
            "bytes per pixel",
            "PSNR [dB]",
            &series(&bytes_of, &h),
            true,
        )?;
    }

    let results = json!({
        "dataset": ds_all.lp_path,
        "width": ds.width, "height": ds.height,
        "lights_fitted": ds.len(), "lights_held_out": held.len(),
        "grid": args.grid, "quantization": quantization.name(),
        "threads": rayon::current_num_threads(),
        "envs": envs.iter().map(|e| e.name.clone()).collect::<Vec<_>>(),
        "rows": rows,
    });
    eigenlight::atomic::write_bytes_atomic(
        &args.output.join("results.json"),
        serde_json::to_string_pretty(&results)?.as_bytes(),
    )?;
    let md = markdown(&args, &results, &envs, &variants, !held.is_empty());
    eigenlight::atomic::write_bytes_atomic(&args.output.join("report.md"), md.as_bytes())?;
    if args.json {
        return super::print_json(&results);
    }
    print!("{}", table_text(&results, &envs));
    if !quiet {
        eprintln!("report: {}", args.output.join("report.md").display());
    }
    Ok(())
}

fn table_text(results: &Value, envs: &[Env]) -> String {
    let mut s = String::new();
    let _ = write!(
        s,
        "{:<8} {:>4} {:>9} {:>8}",
        "variant", "P", "bytes/px", "fps"
    );
    for e in envs {
        let _ = write!(s, " {:>12}", e.name);
    }
    let _ = writeln!(s, " {:>10}", "held-out");
    for r in results["rows"].as_array().into_iter().flatten() {
        let _ = write!(
            s,
            "{:<8} {:>4} {:>9} {:>8.0}",
            r["variant"].as_str().unwrap_or(""),
            r["components"].as_u64().unwrap_or(0),
            r["bytes_per_pixel"].as_f64().unwrap_or(0.0),
            r["envs"][0]["fps"].as_f64().unwrap_or(0.0)
        );
        for e in r["envs"].as_array().into_iter().flatten() {
            let _ = write!(
                s,
                " {:>9.2} dB",
                e["psnr_eq17_db"].as_f64().unwrap_or(f64::NAN)
            );
        }
        match r["holdout"]["psnr_eq17_db"].as_f64() {
            Some(h) => match r["holdout"]["psnr_8bit_db"].as_f64() {
                Some(h8) => {
                    let _ = writeln!(s, " {h:>7.2} dB (8-bit {h8:.2} dB)");
                }
                None => {
                    let _ = writeln!(s, " {h:>7.2} dB");
                }
            },
            None => {
                let _ = writeln!(s, " {:>10}", "-");
            }
        }
    }
    s
}

fn markdown(
    args: &Args,
    results: &Value,
    envs: &[Env],
    variants: &[Variant],
    holdout: bool,
) -> String {
    let mut s = String::new();
    let title = args
        .title
        .clone()
        .unwrap_or_else(|| "eigenlight evaluation".into());
    let _ = writeln!(s, "## {title}\n");
    let _ = writeln!(
        s,
        "Dataset `{}`: {}×{}, {} lights fitted{}; grid Q = {}; coefficients {}; {} threads. \
         PSNR is the paper's eq. 17 (MAX of the reference, squared error summed over the three \
         channels per pixel) against the uncompressed relighting of the same data; SSIM is on the \
         tone-mapped luminance. Frames per second: eigen-numbers + per-pixel sum, median frame.\n",
        results["dataset"].as_str().unwrap_or(""),
        results["width"],
        results["height"],
        results["lights_fitted"],
        if holdout {
            format!(", {} held out", results["lights_held_out"])
        } else {
            String::new()
        },
        results["grid"],
        results["quantization"].as_str().unwrap_or(""),
        results["threads"]
    );
    let _ = write!(s, "| variant | P | bytes/pixel | fps |");
    for e in envs {
        let _ = write!(s, " PSNR {0} | SSIM {0} | ꟻLIP {0} |", e.name);
    }
    if holdout {
        let _ = write!(
            s,
            " held-out PSNR | held-out 8-bit PSNR | held-out SSIM | held-out ꟻLIP |"
        );
    }
    let _ = writeln!(s);
    let cols = 4 + 3 * envs.len() + if holdout { 4 } else { 0 };
    let _ = writeln!(s, "|{}", "---|".repeat(cols));
    for r in results["rows"].as_array().into_iter().flatten() {
        let _ = write!(
            s,
            "| {} | {} | {} | {:.0} |",
            r["variant"].as_str().unwrap_or(""),
            r["components"],
            r["bytes_per_pixel"],
            r["envs"][0]["fps"].as_f64().unwrap_or(0.0)
        );
        for e in r["envs"].as_array().into_iter().flatten() {
            let _ = write!(
                s,
                " {:.2} dB | {:.4} | {:.4} |",
                e["psnr_eq17_db"].as_f64().unwrap_or(f64::NAN),
                e["ssim"].as_f64().unwrap_or(f64::NAN),
                e["flip"].as_f64().unwrap_or(f64::NAN)
            );
        }
        if holdout {
            let eight = match r["holdout"]["psnr_8bit_db"].as_f64() {
                Some(v) => format!("{v:.2} dB"),
                None => "–".into(),
            };
            let _ = write!(
                s,
                " {:.2} dB | {eight} | {:.4} | {:.4} |",
                r["holdout"]["psnr_eq17_db"].as_f64().unwrap_or(f64::NAN),
                r["holdout"]["ssim"].as_f64().unwrap_or(f64::NAN),
                r["holdout"]["flip"].as_f64().unwrap_or(f64::NAN)
            );
        }
        let _ = writeln!(s);
    }
    let dir = args.link_prefix.trim_end_matches('/');
    let dir = if dir.is_empty() {
        ".".to_string()
    } else {
        dir.to_string()
    };
    let _ = writeln!(
        s,
        "\n![PSNR against components]({dir}/psnr_vs_components.svg)\n![PSNR against bytes per pixel]({dir}/psnr_vs_bytes.svg)\n"
    );
    if holdout {
        let _ = writeln!(s, "![Leave-lights-out PSNR]({dir}/holdout_psnr.svg)\n");
    }
    let pictured = envs
        .iter()
        .enumerate()
        .filter(|(i, e)| *i == 0 || e.name.starts_with("light"));
    for (_, e0) in pictured {
        let _ = writeln!(
            s,
            "Under `{}` (left to right: uncompressed reference, relit, ꟻLIP error map):\n",
            e0.name
        );
        for v in variants {
            let n = v.name();
            let _ = writeln!(
                s,
                "{n}: ![reference]({dir}/pictures/{e}_reference.png) ![{n}]({dir}/pictures/{e}_{n}.png) ![error]({dir}/pictures/{e}_{n}_error.png)\n",
                e = e0.name
            );
        }
    }
    s
}
