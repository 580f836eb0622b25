//! Scores models of a dense set (lights on every cell of the grid) the way
//! `eigenlight demo` does: eq. 17 PSNR and ꟻLIP of the three built-in skies
//! and one light against the uncompressed relight, with the model file's
//! bytes per pixel.
//!
//! `cargo run --release --example dense -- DATASET MODEL...`
//! (used by `bench/dense-coded.sh`).

use eigenlight::eval::reference::uncompressed;
use eigenlight::input::dataset::{Dataset, OpenOptions};
use eigenlight::metrics::psnr_paper;
use eigenlight::model::Model;
use eigenlight::precompute::interpolate::CellSampling;
use eigenlight::progress::Silent;
use eigenlight::synthesis::light::LightMap;
use eigenlight::synthesis::light::sky::{Sky, built_in_skies};
use eigenlight::synthesis::relight::Relighter;
use std::path::Path;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        return Err("usage: dense DATASET MODEL...".into());
    }
    let ds = Dataset::open(Path::new(&args[1]), OpenOptions::default())?;
    let mut references: Vec<(String, LightMap, eigenlight::image::RgbImage)> = Vec::new();
    for path in &args[2..] {
        let model = Model::load(Path::new(path))?;
        let grid = model.grid()?;
        if references.is_empty() {
            let sampling = CellSampling::new(&grid, &ds.directions(), model.info.interpolation)?
                .in_space(model.info.interpolation_space);
            let mut scenes: Vec<(String, LightMap)> = built_in_skies()
                .map(|(name, p)| {
                    (
                        name.to_string(),
                        LightMap::from_sky(&grid, &Sky::new(p), 0.0),
                    )
                })
                .collect();
            let mut light = LightMap::zero(grid.len());
            light.add_directional(&grid, [0.5, -0.45, 0.74], [std::f64::consts::PI; 3], 0.0);
            scenes.push(("light".into(), light));
            for (name, map) in scenes {
                let reference = uncompressed(&ds, &sampling, &map, &Silent)?;
                references.push((name, map, reference));
            }
        }
        let relighter = Relighter::new(&model)?;
        let mut row = String::new();
        let (mut sum_db, mut sum_flip) = (0.0, 0.0);
        for (name, map, reference) in &references {
            let img = relighter.render(map, model.info.components)?;
            let db = psnr_paper(&reference.pixels, &img.pixels);
            let flip = eigenlight::eval::flip_score(reference, &img);
            sum_db += db;
            sum_flip += flip;
            row.push_str(&format!("  {name} {db:.2} dB {flip:.4}"));
        }
        let n = references.len() as f64;
        println!(
            "{path}: {:.2} B/px  P = {} K = {} {} q{}  mean {:.2} dB ꟻLIP {:.4}{row}",
            model.file_bytes_per_pixel()?,
            model.info.components,
            model.clusters(),
            model.quantization().name(),
            model.coded.as_ref().map_or(0, |c| c.quality),
            sum_db / n,
            sum_flip / n,
        );
    }
    Ok(())
}
