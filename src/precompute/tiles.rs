//! One capture's compression split into row tiles, for the machines of a
//! cluster (the Python package's `eigenlight.dask.compress_tiled`, or any
//! job scheduler through `eigenlight compress --tile` / `--from-tiles`).
//!
//! ```text
//! stage (map: images)   Dataset::stage_images_into — each machine decodes some
//!                       of the images into one shared stage file
//! tiles (map: rows)     compress_tile — every machine fits the same model
//!                       (settings, statistics, bases, clusters, fold: the
//!                       same bits from the same images and options) and
//!                       projects only its rows into a tile file
//! assemble (one)        compress_from_tiles — the same fit once more, pass 2's
//!                       values read from the tiles in row order, then the
//!                       8-bit codes, the rate–distortion choice and the coded
//!                       planes as one machine makes them
//! ```
//!
//! The model is byte for byte the one [`compress_request`] makes of the
//! whole capture: pass 2 is per pixel, so where its rows are projected
//! does not change a value, and the fit is made from the statistics sample
//! alone, which every machine reads from the shared stage. What the tiles
//! save is pass 2 (the projection, the largest stage of a big dome) and the
//! decoding (shared by the stage's tasks); every machine pays the fit.
//!
//! [`compress_request`]: crate::precompute::choose::compress_request

use crate::input::dataset::Dataset;
use crate::precompute::choose::{Compressed, Request, RequestMade, compress_request_rows};
use crate::precompute::compress::{Pass2Rows, TileSummary};
use crate::progress::Progress;
use crate::{Error, Result};
use std::path::{Path, PathBuf};

/// `count` row tiles of an image `height` rows high, as (first row, rows):
/// as even as whole rows allow, none empty (fewer when there are fewer
/// rows than `count`).
pub fn row_tiles(height: usize, count: usize) -> Vec<(usize, usize)> {
    let count = count.clamp(1, height.max(1));
    (0..count)
        .map(|i| {
            (
                i * height / count,
                (i + 1) * height / count - i * height / count,
            )
        })
        .filter(|&(_, rows)| rows > 0)
        .collect()
}

/// Writes the row tile of rows `first_row .. first_row + rows` of the model
/// `request` makes of `ds` into `path` (atomically): every process of a
/// tiled compression calls this with the same dataset (best read from one
/// shared stage, [`Dataset::with_stage`]) and request.
pub fn compress_tile(
    ds: &Dataset,
    request: &Request,
    first_row: usize,
    rows: usize,
    path: &Path,
    progress: &dyn Progress,
) -> Result<TileSummary> {
    let tile = Pass2Rows::Tile {
        first_row,
        rows,
        path,
    };
    match compress_request_rows(ds, request, tile, progress)? {
        RequestMade::Tile(t) => Ok(t),
        RequestMade::Compressed(_) => Err(Error::Invalid(
            "a row tile's compression made a whole model".into(),
        )),
    }
}

/// The model `request` makes of `ds`, its pass 2 read from the row tiles
/// `tiles` ([`compress_tile`] of the same dataset and request, covering
/// every row once, in order): the same bytes as [`compress_request`]
/// of the whole capture. Tiles of another fit, out of order, missing or
/// truncated are refused, naming the file.
///
/// [`compress_request`]: crate::precompute::choose::compress_request
pub fn compress_from_tiles(
    ds: &Dataset,
    request: &Request,
    tiles: &[PathBuf],
    progress: &dyn Progress,
) -> Result<Compressed> {
    if tiles.is_empty() {
        return Err(Error::Invalid(
            "no row tiles given: give the tile files of every row, in order".into(),
        ));
    }
    match compress_request_rows(ds, request, Pass2Rows::FromTiles(tiles), progress)? {
        RequestMade::Compressed(c) => Ok(*c),
        RequestMade::Tile(_) => Err(Error::Invalid(
            "an assembly from row tiles made a tile".into(),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::RgbImage;
    use crate::input::dataset::{ImageFiles, OpenOptions, StageValues, write_dataset};
    use crate::model::{Alignment, Quantization};
    use crate::precompute::choose::compress_request;
    use crate::progress::Silent;

    /// A bumpy, glossy, textured surface at `w × h` under a dome of
    /// `lights`, as `ext` files: Lambert plus a Blinn–Phong lobe on a
    /// height field of ripples, so neighbours' angles and clusters differ
    /// across the image (the scene renderer lives in a higher layer).
    fn dome(dir: &Path, w: usize, h: usize, lights: usize, ext: &str) -> Dataset {
        let files = ImageFiles {
            prefix: "img_",
            ext,
            jpeg_quality: 90,
        };
        let render = |l: [f64; 3]| {
            let mut img = RgbImage::new(w, h);
            for y in 0..h {
                for x in 0..w {
                    let (u, v) = (x as f64 / w as f64, y as f64 / h as f64);
                    let (gx, gy) = (
                        0.6 * (9.0 * u + 4.0 * v).cos() + 0.3 * (23.0 * u).sin(),
                        0.5 * (7.0 * v - 3.0 * u).sin() + 0.3 * (19.0 * v).cos(),
                    );
                    let len = (gx * gx + gy * gy + 1.0f64).sqrt();
                    let n = [-gx / len, -gy / len, 1.0 / len];
                    let lambert = (n[0] * l[0] + n[1] * l[1] + n[2] * l[2]).max(0.0);
                    let half = [l[0], l[1], l[2] + 1.0];
                    let hl = (half[0] * half[0] + half[1] * half[1] + half[2] * half[2]).sqrt();
                    let nh = ((n[0] * half[0] + n[1] * half[1] + n[2] * half[2]) / hl).max(0.0);
                    let gloss = if u + v > 1.0 { 0.5 * nh.powi(30) } else { 0.0 };
                    let albedo = [0.7 - 0.4 * u, 0.3 + 0.4 * v, 0.5];
                    for c in 0..3 {
                        img.pixels[(y * w + x) * 3 + c] =
                            (albedo[c] * lambert + gloss * lambert.min(1.0) * 2.0) as f32 * 0.8;
                    }
                }
            }
            img
        };
        let dirs = crate::input::dome::dome_directions(lights);
        write_dataset(dir, &dirs, &files, render, &Silent).unwrap();
        Dataset::open(dir, OpenOptions::default()).unwrap()
    }

    /// The model of `request` made in `tiles` row tiles (staged into a
    /// shared file by two "machines" when it stages) against the whole
    /// compression's: the same file bytes.
    fn assert_tiles_give_the_whole(ds: &Dataset, request: &Request, tiles: usize) -> Compressed {
        let whole = compress_request(ds, request, &Silent).unwrap();
        let work = tempfile::tempdir().unwrap();
        let budget = request.base.memory_budget;
        let ds = match ds.stage_values(budget) {
            Some(values) => {
                let stage = work.path().join("stage");
                let half = ds.len() / 2;
                let a: Vec<usize> = (0..half).collect();
                let b: Vec<usize> = (half..ds.len()).collect();
                for part in [b, a] {
                    assert!(
                        ds.stage_images_into(&stage, values, &part, budget, &Silent)
                            .unwrap()
                    );
                }
                ds.with_stage(&stage, values).unwrap()
            }
            None => ds.clone(),
        };
        let mut paths = Vec::new();
        for (i, (r0, rows)) in row_tiles(ds.height, tiles).into_iter().enumerate() {
            let path = work.path().join(format!("tile{i}"));
            let t = compress_tile(&ds, request, r0, rows, &path, &Silent).unwrap();
            assert_eq!((t.first_row, t.rows), (r0, rows));
            assert_eq!(std::fs::metadata(&path).unwrap().len(), t.bytes);
            paths.push(path);
        }
        let made = compress_from_tiles(&ds, request, &paths, &Silent).unwrap();
        assert_eq!(
            made.model.to_bytes().unwrap(),
            whole.model.to_bytes().unwrap(),
            "{tiles} tiles"
        );
        made
    }

    #[test]
    fn row_tiles_cover_every_row_once() {
        assert_eq!(row_tiles(10, 3), vec![(0, 3), (3, 3), (6, 4)]);
        assert_eq!(row_tiles(2, 5), vec![(0, 1), (1, 1)]);
        assert_eq!(row_tiles(7, 0), vec![(0, 7)]);
    }

    #[test]
    fn a_staged_dome_in_bands_compressed_in_tiles_is_the_whole_model() {
        // JPEGs past the memory budget: staged as codes, read in bands, the
        // statistics sample gathered, 8 clusters assigned in pass 2, a coded
        // model (the default request, cross-validation included).
        let dir = tempfile::tempdir().unwrap();
        let ds = dome(dir.path(), 96, 72, 24, "jpg");
        let mut request = Request::default();
        request.base.memory_budget = 1_200_000;
        request.base.statistics_pixels = 2000;
        request.base.settings.clusters = Some(8);
        assert_eq!(ds.stage_values(1_200_000), Some(StageValues::Codes));
        let made = assert_tiles_give_the_whole(&ds, &request, 3);
        assert_eq!(made.model.info.alignment, Alignment::None);
        assert!(made.model.info.clusters > 1);
        assert!(made.model.coded.is_some());
    }

    #[test]
    fn one_band_aligned_and_f16_models_in_tiles_are_the_whole_models() {
        let dir = tempfile::tempdir().unwrap();
        let ds = dome(dir.path(), 40, 30, 16, "png");
        // One band kept between the passes; aligned (neighbours' angles
        // across the tiles' edges), clustered by the clustering's own pass.
        let mut request = Request {
            choose: false,
            ..Request::default()
        };
        request.base.settings.alignment = Some(Alignment::MajorAxis);
        request.base.settings.components = Some(6);
        request.base.settings.clusters = Some(3);
        request.base.settings.quantization = Some(Quantization::U8);
        assert_tiles_give_the_whole(&ds, &request, 4);
        // f16 in bands.
        request.base.settings.quantization = Some(Quantization::F16);
        request.base.memory_budget = 60_000;
        assert_tiles_give_the_whole(&ds, &request, 2);
        // Unaligned clusters in bands, each pixel's cluster from the
        // clustering's own passes (no gathered sample: the whole image is it).
        request.base.settings.alignment = Some(Alignment::None);
        request.base.settings.quantization = Some(Quantization::U8);
        assert_tiles_give_the_whole(&ds, &request, 3);
    }

    #[test]
    fn tiles_of_another_fit_out_of_order_or_cut_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let ds = dome(dir.path(), 32, 24, 12, "png");
        let mut request = Request {
            choose: false,
            ..Request::default()
        };
        request.base.settings.components = Some(5);
        request.base.settings.clusters = Some(1);
        let work = tempfile::tempdir().unwrap();
        let tile = |i: usize, (r0, rows): (usize, usize), request: &Request| {
            let path = work.path().join(format!("t{i}"));
            compress_tile(&ds, request, r0, rows, &path, &Silent).unwrap();
            path
        };
        let a = tile(0, (0, 10), &request);
        let b = tile(1, (10, 14), &request);
        let err = |paths: &[PathBuf]| {
            compress_from_tiles(&ds, &request, paths, &Silent)
                .unwrap_err()
                .to_string()
        };
        assert!(
            err(&[b.clone(), a.clone()]).contains("in order"),
            "{}",
            err(&[b.clone(), a.clone()])
        );
        assert!(err(std::slice::from_ref(&a)).contains("cover rows 0..10 of 24"));
        assert!(err(&[]).contains("no row tiles"));
        let mut other = request.clone();
        other.base.settings.components = Some(4);
        let c = tile(2, (10, 14), &other);
        assert!(err(&[a.clone(), c]).contains("another fit"));
        let bytes = std::fs::read(&b).unwrap();
        std::fs::write(&b, &bytes[..bytes.len() - 1]).unwrap();
        assert!(err(&[a.clone(), b.clone()]).contains("make the tile again"));
        std::fs::write(&b, [b'x'; 100]).unwrap();
        assert!(err(&[a.clone(), b.clone()]).contains("not a row tile"));
        let e = compress_tile(&ds, &request, 20, 5, &b, &Silent).unwrap_err();
        assert!(e.to_string().contains("0..24"), "{e}");
        assert!(compress_from_tiles(&ds, &request, &[a, b], &Silent).is_err());
    }

    #[test]
    fn a_stage_is_checked_and_refuses_what_it_cannot_hold() {
        let dir = tempfile::tempdir().unwrap();
        let ds = dome(dir.path(), 32, 24, 6, "png");
        let work = tempfile::tempdir().unwrap();
        let stage = work.path().join("stage");
        assert!(
            ds.stage_images_into(&stage, StageValues::Codes, &[0, 1], 1 << 20, &Silent)
                .unwrap()
        );
        // The file is whole-length from the first part on: its length says
        // nothing of which images are in it (the caller knows).
        assert_eq!(
            std::fs::metadata(&stage).unwrap().len(),
            ds.stage_file_bytes(StageValues::Codes)
        );
        let e = ds.with_stage(&stage, StageValues::Half).unwrap_err();
        assert!(e.to_string().contains("stage the dataset again"), "{e}");
        let e = ds
            .stage_images_into(&stage, StageValues::Codes, &[6], 1 << 20, &Silent)
            .unwrap_err();
        assert!(e.to_string().contains("0 to 5"), "{e}");
        // Read before every part has ended: refused, naming the first
        // image missing.
        let e = ds.with_stage(&stage, StageValues::Codes).unwrap_err();
        assert!(
            e.to_string().contains("4 of 6 missing (the first: image 2"),
            "{e}"
        );
        // Staged values read back as decoding gives them.
        assert!(
            ds.stage_images_into(&stage, StageValues::Codes, &[2, 3, 4, 5], 1 << 20, &Silent)
                .unwrap()
        );
        let staged = ds.with_stage(&stage, StageValues::Codes).unwrap();
        // Another file, or a folder, is never written as a stage.
        let other = work.path().join("notes.txt");
        std::fs::write(&other, "a file of the user's").unwrap();
        let e = ds
            .stage_images_into(&other, StageValues::Codes, &[0], 1 << 20, &Silent)
            .unwrap_err();
        assert!(e.to_string().contains("left as it is"), "{e}");
        assert_eq!(std::fs::read(&other).unwrap(), b"a file of the user's");
        let e = ds
            .stage_images_into(work.path(), StageValues::Codes, &[0], 1 << 20, &Silent)
            .unwrap_err();
        assert!(e.to_string().contains("not a plain file"), "{e}");
        // A stage sized as codes is not taken for f16.
        let e = ds
            .stage_images_into(&stage, StageValues::Half, &[0], 1 << 20, &Silent)
            .unwrap_err();
        assert!(e.to_string().contains("as f16"), "{e}");
        assert_eq!(
            staged.read_band(3, 5, 1, &Silent).unwrap().images,
            ds.read_band(3, 5, 1, &Silent).unwrap().images
        );
    }
}
