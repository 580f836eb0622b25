//! Helpers shared by the integration tests: small rendered datasets.
#![allow(dead_code)]

use eigenlight::input::dataset::{ImageFiles, write_dataset};
use eigenlight::progress::Silent;
use eigenlight::scene::{Renderer, SceneKind};
use std::path::Path;

/// Renders an OLAT dataset of `scene` at `w`×`h` for `lights` into `dir`
/// (PFM images `l000.pfm`, ... + lights.lp).
pub fn render_dataset(dir: &Path, scene: SceneKind, w: usize, h: usize, lights: &[[f64; 3]]) {
    let r = Renderer::new(scene, w, h).unwrap();
    let files = ImageFiles {
        prefix: "l",
        ext: "pfm",
        jpeg_quality: eigenlight::input::imageio::JPEG_QUALITY,
    };
    write_dataset(dir, lights, &files, |d| r.render(d), &Silent).unwrap();
}

/// Cell-centre directions of the paper's grid.
pub fn paper_grid_lights() -> Vec<[f64; 3]> {
    eigenlight::precompute::grid::HemisphereGrid::paper()
        .cells()
        .iter()
        .map(|c| c.direction)
        .collect()
}

pub mod browser;
pub mod corpus;
