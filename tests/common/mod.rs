//! Helpers shared by the integration tests: small rendered datasets.
#![allow(dead_code)]

use eigenlight::input::dataset::{ImageFiles, write_dataset};
use eigenlight::progress::Silent;
use eigenlight::scene::{Renderer, SceneKind};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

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
    eigenlight::model::grid::HemisphereGrid::paper()
        .cells()
        .iter()
        .map(|c| c.direction)
        .collect()
}

/// `eigenlight --quiet ARGS` run in `dir`.
pub fn eigenlight(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_eigenlight"))
        .current_dir(dir)
        .arg("--quiet")
        .args(args)
        .env_remove("RUST_BACKTRACE")
        .output()
        .unwrap()
}

/// [`eigenlight`], which must succeed; its stdout.
pub fn ok(dir: &Path, args: &[&str]) -> String {
    let out = eigenlight(dir, args);
    assert!(
        out.status.success(),
        "eigenlight {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// A temporary folder in which some commands ran, for a test binary's
/// fixture (made once, in a `OnceLock`).
pub struct Made {
    _dir: tempfile::TempDir,
    /// The folder.
    pub root: PathBuf,
}

/// A new temporary folder in which each of `commands` ran ([`ok`]).
pub fn made(commands: &[&[&str]]) -> Made {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    for args in commands {
        ok(&root, args);
    }
    Made { _dir: dir, root }
}

pub mod browser;
pub mod corpus;
