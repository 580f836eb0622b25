//! Synthetic models for the benchmarks: the real model's shapes (Q = 21,
//! 349 cells, 360 angle bins) with the library's synthetic coefficients and an angle
//! map with the statistics of a real aligned model (one large region of one
//! bin, smooth regions whose bins come in runs, and regions where the bin
//! changes from pixel to pixel). `bench/numpy_kernel.py` builds the same map.

#![allow(dead_code)]

use eigenlight::model::grid::HemisphereGrid;
use eigenlight::model::{Alignment, Coefficients, Model, Quantization};
use eigenlight::synthesis::light::{EnvFormat, LightMap, latlong_of};
use std::path::Path;

/// Angle bins of aligned models.
pub const BINS: usize = 360;

/// A 32-bit mixing hash (the numpy script has the same one).
pub fn mix(mut h: u32) -> u32 {
    h ^= h >> 16;
    h = h.wrapping_mul(0x7feb_352d);
    h ^= h >> 15;
    h = h.wrapping_mul(0x846c_a68b);
    h ^= h >> 16;
    h
}

/// The angle bin of pixel (x, y): 32 × 32 regions, 35 % of one bin, 30 %
/// smooth (the bin is the direction from the region's centre), 35 % noise.
pub fn bin_of(x: usize, y: usize) -> u16 {
    let (cx, cy) = (x / 32, y / 32);
    let kind = mix((cx as u32).wrapping_mul(7919) ^ (cy as u32).wrapping_mul(104_729)) % 100;
    if kind < 35 {
        0
    } else if kind < 65 {
        let dx = x as f64 - (cx * 32) as f64 - 15.5;
        let dy = y as f64 - (cy * 32) as f64 - 15.5;
        let deg = dy.atan2(dx).to_degrees().rem_euclid(360.0);
        (deg.round() as usize % BINS) as u16
    } else {
        (mix((x as u32).wrapping_mul(0x9e37_79b1) ^ (y as u32).wrapping_mul(0x85eb_ca77))
            % BINS as u32) as u16
    }
}

/// A model of `w × h` pixels, `p` components, stored as `q` (the library's
/// synthetic fixture on the paper's Q = 21 grid, with the angle map above).
pub fn model(w: usize, h: usize, p: usize, q: Quantization, aligned: bool) -> Model {
    let alignment = if aligned {
        Alignment::MajorAxis
    } else {
        Alignment::None
    };
    eigenlight::model::synthetic((w, h), 21, p, q, alignment, bin_of)
}

/// The model's coefficient bytes as stored (what "reading them once" reads).
pub fn coefficient_bytes(m: &Model) -> Vec<u8> {
    match &m.coefficients {
        Coefficients::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        Coefficients::F16(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        Coefficients::U8 { codes, .. } => codes.clone(),
    }
}

/// A sky-like environment (bright spot, blue gradient) turned by `deg`.
pub fn environment(deg: f64) -> LightMap {
    let grid = HemisphereGrid::paper();
    let probe = latlong_of(128, 64, |d| {
        let sun = [0.6f64, 0.0, 0.8];
        let c = (d[0] * sun[0] + d[1] * sun[1] + d[2] * sun[2]).max(0.0);
        let s = c.powi(64) as f32 * 40.0;
        let z = d[2].max(0.0) as f32;
        [
            0.3 + s + 0.2 * z,
            0.4 + s + 0.3 * z,
            0.6 + s * 0.9 + 0.5 * z,
        ]
    });
    LightMap::from_probe(
        &grid,
        &probe,
        EnvFormat::LatLong,
        deg.to_radians(),
        Path::new("bench"),
    )
    .expect("a valid probe")
    .0
}

/// `320x240` and `1024x1024`, or what `EIGENLIGHT_BENCH_SIZES` lists.
pub fn sizes() -> Vec<(usize, usize)> {
    let spec =
        std::env::var("EIGENLIGHT_BENCH_SIZES").unwrap_or_else(|_| "320x240,1024x1024".into());
    spec.split(',')
        .filter_map(|s| {
            let (w, h) = s.trim().split_once('x')?;
            Some((w.parse().ok()?, h.parse().ok()?))
        })
        .collect()
}

/// A comma-separated list from the environment, or the default.
pub fn list(var: &str, default: &str) -> Vec<String> {
    std::env::var(var)
        .unwrap_or_else(|_| default.into())
        .split(',')
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .collect()
}
