//! Repeats a model's pixels to a bigger image: a model of a museum
//! capture's size without a capture to compress (for the export
//! benchmarks, `bench/big-export.sh`). Pixel (x, y) of the new model is
//! pixel (x mod w, y mod h) of the old one; a coded model's planes are
//! dropped (the new model stores its decoded codes as 8-bit values), or
//! with `--coded` coded again at its plane quality, as `compress` codes an
//! image of the new size (in tiles past 2048 px a side: the web viewer's
//! pyramid, `bench/big-view.sh`).
//!
//! `cargo run --release --example tile_model -- MODEL WIDTHxHEIGHT OUT [--coded]`

use eigenlight::model::{Coefficients, Model};
use std::path::Path;

fn tiled<T: Copy>(v: &[T], per: usize, (w, h): (usize, usize), (nw, nh): (usize, usize)) -> Vec<T> {
    if v.is_empty() {
        return Vec::new();
    }
    let mut out = Vec::with_capacity(nw * nh * per);
    for y in 0..nh {
        let row = &v[(y % h) * w * per..(y % h + 1) * w * per];
        for x in 0..nw {
            let x = x % w;
            out.extend_from_slice(&row[x * per..(x + 1) * per]);
        }
    }
    out
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let size = args.get(2).and_then(|s| s.split_once('x'));
    let (Some((nw, nh)), Some(out)) = (size, args.get(3)) else {
        return Err("usage: tile_model MODEL WIDTHxHEIGHT OUT".into());
    };
    let (nw, nh): (usize, usize) = (nw.parse()?, nh.parse()?);
    let recode = match args.get(4).map(String::as_str) {
        None => false,
        Some("--coded") => true,
        Some(other) => return Err(format!("unknown option {other}").into()),
    };
    let model = Model::load(Path::new(&args[1]))?;
    let quality = model.coded.as_ref().map(|c| c.quality);
    if recode && quality.is_none() {
        return Err("--coded needs a coded model".into());
    }
    let old = (model.info.width, model.info.height);
    let new = (nw, nh);
    let per = model.coefficients_per_pixel();
    let mut big = model.without_values();
    big.info.width = nw;
    big.info.height = nh;
    big.coefficients = match &model.coefficients {
        Coefficients::F32(v) => Coefficients::F32(tiled(v, per, old, new)),
        Coefficients::F16(v) => Coefficients::F16(tiled(v, per, old, new)),
        Coefficients::U8 {
            codes,
            scale,
            offset,
        } => Coefficients::U8 {
            codes: tiled(codes, per, old, new),
            scale: scale.clone(),
            offset: offset.clone(),
        },
    };
    big.angle_bins = tiled(&model.angle_bins, 1, old, new);
    big.cluster = tiled(&model.cluster, 1, old, new);
    drop(model);
    if let (true, Some(q)) = (recode, quality) {
        big.code_planes(q)?;
    }
    big.save(Path::new(out))?;
    Ok(())
}
