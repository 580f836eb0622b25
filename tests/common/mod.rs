//! Helpers shared by the integration tests: small rendered datasets.
#![allow(dead_code)]

use eigenlight::input::imageio::{WriteOptions, write_rgb};
use eigenlight::scene::{Renderer, SceneKind};
use std::path::Path;

/// Renders an OLAT dataset of `scene` at `w`×`h` for `lights` into `dir`
/// (PFM images + lights.lp), returning the directions.
pub fn render_dataset(dir: &Path, scene: SceneKind, w: usize, h: usize, lights: &[[f64; 3]]) {
    let r = Renderer::new(scene, w, h).unwrap();
    let mut names = Vec::new();
    for (i, &d) in lights.iter().enumerate() {
        let name = format!("l{i:03}.pfm");
        write_rgb(&dir.join(&name), &r.render(d), &WriteOptions::default()).unwrap();
        names.push(name);
    }
    let text = eigenlight::input::lp::format_lp(
        names.iter().map(String::as_str).zip(lights.iter().copied()),
    );
    std::fs::write(dir.join("lights.lp"), text).unwrap();
}

/// Cell-centre directions of the paper's grid.
pub fn paper_grid_lights() -> Vec<[f64; 3]> {
    eigenlight::precompute::grid::HemisphereGrid::paper()
        .cells()
        .iter()
        .map(|c| c.direction)
        .collect()
}
