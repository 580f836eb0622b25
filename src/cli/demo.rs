//! `eigenlight demo`: the whole pipeline on the built-in scene, no input.

use super::progress::Bars;
use anyhow::{Context, Result};
use eigenlight::color::auto_exposure_ev;
use eigenlight::compress::{CompressOptions, compress};
use eigenlight::dataset::{Dataset, OpenOptions};
use eigenlight::field::CellSampling;
use eigenlight::grid::HemisphereGrid;
use eigenlight::imageio::{self, Encoding, RgbImage, ToneMap, WriteOptions};
use eigenlight::light::LightMap;
use eigenlight::metrics::psnr_paper;
use eigenlight::progress::Silent;
use eigenlight::relight::{Relighter, uncompressed};
use eigenlight::render::SceneKind;
use eigenlight::sky::{Sky, SkyParams};
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Folder for everything the demo writes.
    #[arg(short, long, default_value = "eigenlight-demo")]
    pub output: PathBuf,
    /// Image size of the built-in scene.
    #[arg(long, default_value = "320x240", value_parser = super::parse_size)]
    pub size: (usize, usize),
    /// Eigencomponents stored (the table also shows fewer).
    #[arg(long, short = 'p', default_value_t = 25)]
    pub components: usize,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Frames per second of χ + per-pixel sum, timed over at least 0.25 s.
fn frames_per_second(r: &Relighter, map: &LightMap, k: usize, out: &mut RgbImage) -> Result<f64> {
    let start = Instant::now();
    let mut frames = 0u32;
    while frames < 3 || start.elapsed().as_secs_f64() < 0.25 {
        let e = r.eigen_numbers(map, k)?;
        r.render_into(&e, &mut out.pixels);
        frames += 1;
    }
    Ok(frames as f64 / start.elapsed().as_secs_f64())
}

pub fn run(args: Args, quiet: bool) -> Result<()> {
    let t_all = Instant::now();
    let dir = &args.output;
    let olat = dir.join("olat");
    std::fs::create_dir_all(&olat)
        .with_context(|| format!("cannot create folder {}", olat.display()))?;
    let (w, h) = args.size;
    let bars = Bars::new(quiet);
    let grid = HemisphereGrid::paper();
    let lights: Vec<[f64; 3]> = grid.cells().iter().map(|c| c.direction).collect();
    if !quiet {
        eprintln!(
            "1/3 rendering the spheres scene under {} lights at {w}×{h} …",
            lights.len()
        );
    }
    let t = Instant::now();
    let lp =
        super::render_olat::render_dataset(SceneKind::Spheres, w, h, &lights, &olat, "exr", &bars)?;
    let render_s = t.elapsed().as_secs_f64();

    let ds = Dataset::open(&lp, OpenOptions::default())?;
    let ks: Vec<usize> = [1, 5, 10, 25]
        .into_iter()
        .filter(|&k| k < args.components)
        .chain([args.components])
        .collect();
    // One model per P, as in the paper's Table 1 (aligned coefficients are
    // least-squares fits, so P = 5 is not the first 5 of P = 25).
    let mut models = Vec::new();
    let t = Instant::now();
    for &k in &ks {
        if !quiet {
            eprintln!("2/3 compressing to P = {k} …");
        }
        let opts = CompressOptions {
            components: k,
            ..Default::default()
        };
        models.push(compress(&ds, &opts, &bars)?);
    }
    let compress_s = t.elapsed().as_secs_f64();
    let model = models.last().expect("at least one P").clone();
    let model_path = dir.join("model.safetensors");
    model.save(&model_path)?;

    if !quiet {
        eprintln!("3/3 relighting …");
    }
    let sky = |elev: f64, az: f64| -> Result<LightMap> {
        Ok(LightMap::from_sky(
            &grid,
            &Sky::new(SkyParams::new(elev, az, 3.0)?),
            0.0,
        ))
    };
    let mut directional = LightMap::zero(grid.len());
    directional.add_directional(&grid, [0.5, -0.45, 0.74], [std::f64::consts::PI; 3], 0.0);
    let scenes: Vec<(&str, LightMap)> = vec![
        ("morning", sky(12.0, 100.0)?),
        ("noon", sky(62.0, 180.0)?),
        ("sunset", sky(3.0, 265.0)?),
        ("light", directional),
    ];
    let relighters = models
        .iter()
        .map(Relighter::new)
        .collect::<eigenlight::Result<Vec<_>>>()?;
    let sampling = CellSampling::new(&grid, &ds.directions(), model.info.interpolation)?
        .in_space(model.info.interpolation_space);
    let p = model.info.components;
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
        for (&k, relighter) in ks.iter().zip(&relighters) {
            let fps = frames_per_second(relighter, map, k, &mut img)?;
            let psnr = psnr_paper(&reference.pixels, &img.pixels);
            rows.push(json!({"light": name, "components": k, "fps": fps, "psnr_eq17_db": psnr}));
            if k == p {
                let out = dir.join(format!("{name}.png"));
                imageio::write_rgb(&out, &img, &write)?;
                pictures.push(out);
            }
        }
    }
    let summary = json!({
        "folder": dir,
        "size": [w, h],
        "lights": ds.len(),
        "model": model_path,
        "model_bytes_per_pixel": model.bytes_per_pixel(),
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
    if args.json {
        return super::print_json(&summary);
    }
    println!(
        "\nRelighting {w}×{h}, {} lights, alignment {}, {} coefficients ({} bytes/pixel at P = {p}), {} threads",
        ds.len(),
        model.info.alignment.name(),
        model.coefficients.quantization().name(),
        model.bytes_per_pixel(),
        rayon::current_num_threads()
    );
    println!(
        "PSNR (eq. 17) against the uncompressed image, and frames per second (χ + per-pixel sum):\n"
    );
    print!("{:>4} {:>9}", "P", "fps");
    for (name, _) in &scenes {
        print!(" {name:>10}");
    }
    println!();
    for &k in &ks {
        let of_k: Vec<&serde_json::Value> = rows.iter().filter(|r| r["components"] == k).collect();
        let fps = of_k
            .iter()
            .map(|r| r["fps"].as_f64().unwrap_or(0.0))
            .fold(f64::INFINITY, f64::min);
        print!("{k:>4} {fps:>9.0}");
        for r in &of_k {
            print!(
                " {:>7.2} dB",
                r["psnr_eq17_db"].as_f64().unwrap_or(f64::NAN)
            );
        }
        println!();
    }
    println!(
        "\n(the paper, 2005: 1.6 fps at P = 25, 320×240). Pictures and summary.json in {}; \
         took {:.0} s (render {:.0} s, compress {:.0} s).",
        dir.display(),
        t_all.elapsed().as_secs_f64(),
        render_s,
        compress_s
    );
    Ok(())
}
