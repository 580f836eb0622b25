//! OLAT datasets: a `.lp` light file and the images it names.
//!
//! Opening a dataset reads only the light file and each image's header.
//! Pixels are read in bands of rows ([`Dataset::read_band`]): each image is
//! decoded once per band and only the band's rows are kept, so memory is
//! bounded by the band size plus one decoded image, whatever the dataset's
//! size.
//!
//! [`write_dataset`] writes one (images, then the light file), for the
//! built-in ray tracer and for tests.
//!
//! Where things are: this file holds the dataset and what opens one (a
//! light file and its images, or images in memory), subsets, reading an
//! image whole and the checks of what is read; `staging` the images
//! decoded once into a temporary file ([`Dataset::staged`]); `bands` the
//! memory budget, band planning and reading a band ([`Band`]); `sampling`
//! pixel samples and pixels gathered straight from the files
//! ([`lattice_sample`], [`splitmix64`]); `grid_match` the lights matched to
//! a grid's cell centres; `write` writing a dataset.

use crate::error::escaped;
use crate::image::{Encoding, RgbImage};
use crate::input::imageio::{self, Format};
use crate::input::lp::{self, BelowHorizon, LightEntry};
use crate::model::grid::{self, HemisphereGrid, Projection};
use crate::progress::Progress;
use crate::{Error, Result};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

mod bands;
mod grid_match;
mod sampling;
mod staging;
mod write;

pub use bands::{
    Band, BandPlan, DECODE_BYTES_PER_PIXEL, MAX_MEMORY_MIB, MIN_MEMORY_MIB, memory_budget_bytes,
};
pub use grid_match::{GridMatch, ON_CENTRE_TOLERANCE_RAD, grid_match};
pub use sampling::{lattice_sample, splitmix64};
pub use staging::{STAGING_BYTES_PER_PIXEL, StageValues, StagedImages};
pub use write::{ImageFiles, LIGHT_FILE, write_dataset};

/// How to open a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct OpenOptions {
    /// Transfer function of 8/16-bit images (float images are always linear).
    pub integer_encoding: Encoding,
    /// What to do with lights below the horizon.
    pub below_horizon: BelowHorizon,
}

/// An opened OLAT dataset.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// The `.lp` file.
    pub lp_path: PathBuf,
    /// The lights, in file order, with their images.
    pub lights: Vec<LightEntry>,
    /// Image width in pixels.
    pub width: usize,
    /// Image height in pixels.
    pub height: usize,
    /// The images' formats (one entry per distinct format).
    pub formats: Vec<Format>,
    /// How 8/16-bit images are decoded.
    pub integer_encoding: Encoding,
    /// `.lp` lines left out for being below the horizon.
    pub dropped_below_horizon: Vec<usize>,
    /// `.lp` lines whose light was a hair below the horizon and was moved
    /// onto it.
    pub moved_to_horizon: Vec<usize>,
    /// Pairs of lights (indices) with the same direction within
    /// [`lp::SAME_DIRECTION_DEG`], the first [`MAX_DUPLICATE_PAIRS`] at most
    /// ([`lp::duplicate_directions`]).
    pub duplicate_directions: Vec<(usize, usize)>,
    /// Pairs of lights (indices) naming one image, each later light with the
    /// first ([`lp::same_images`]); such lights share their direction (else
    /// the `.lp` is refused).
    pub duplicate_images: Vec<(usize, usize)>,
    /// Images held in memory instead of files (per light, linear RGB of
    /// width × height), as [`Dataset::pixel_sample`] makes them.
    pub in_memory: Option<Vec<std::sync::Arc<Vec<f32>>>>,
    /// Images decoded once into a temporary file ([`Dataset::staged`]),
    /// and per light its image's place there.
    pub staged: Option<(std::sync::Arc<StagedImages>, Vec<usize>)>,
}

/// At most this many pairs of duplicate directions are kept
/// ([`Dataset::duplicate_directions`]): enough to warn and count, and a
/// bound on the time and memory of 10⁶ lights of one direction.
pub const MAX_DUPLICATE_PAIRS: usize = 1000;

/// [`Dataset::duplicate_directions`] of `lights`.
fn same_directions(lights: &[LightEntry]) -> Vec<(usize, usize)> {
    lp::duplicate_directions(
        lights,
        lp::SAME_DIRECTION_DEG.to_radians(),
        MAX_DUPLICATE_PAIRS,
    )
}

impl Dataset {
    /// Opens a dataset: `path` is a `.lp` file, or a folder holding exactly
    /// one. Checks that every image exists, that its format is known and that
    /// all share one size.
    pub fn open(path: &Path, opts: OpenOptions) -> Result<Dataset> {
        let lp_path = find_lp(path)?;
        let lf = lp::read_lp(&lp_path, opts.below_horizon)?;
        if lf.lights.is_empty() {
            return Err(Error::format(
                &lp_path,
                "the light file lists no usable lights",
            ));
        }
        // The light file's own checks (in memory, linear) before one image
        // is looked at.
        let duplicate_directions = same_directions(&lf.lights);
        let mut formats = Vec::new();
        for l in &lf.lights {
            let f = Format::from_path(&l.image).ok_or_else(|| Error::Line {
                path: lp_path.clone(),
                line: l.line,
                detail: format!(
                    "{}: unknown image format; use .exr, .hdr, .pfm, .png, .jpg or .tif",
                    escaped(&l.image)
                ),
            })?;
            if !formats.contains(&f) {
                formats.push(f);
            }
            if let Some(problem) = not_a_file(&l.image) {
                return Err(Error::Line {
                    path: lp_path.clone(),
                    line: l.line,
                    detail: format!("image {} {problem}", escaped(&l.image)),
                });
            }
        }
        let dims: Vec<Result<(usize, usize)>> = lf
            .lights
            .par_iter()
            .map(|l| imageio::read_dimensions(&l.image))
            .collect();
        let mut size = None;
        for (l, d) in lf.lights.iter().zip(dims) {
            let d = d?;
            match size {
                None => size = Some((d, &l.image)),
                Some((s, first)) if s != d => {
                    return Err(Error::format(
                        &l.image,
                        format!(
                            "image is {}×{} but {} is {}×{}; all images of a dataset must share one size",
                            d.0,
                            d.1,
                            escaped(first),
                            s.0,
                            s.1
                        ),
                    ));
                }
                _ => {}
            }
        }
        let ((width, height), _) = size.expect("at least one light");
        // A TIFF may hold floats, which its name does not tell: such images
        // are linear data, staged and scored as floats.
        if formats.contains(&Format::Tiff) {
            formats.clear();
            for l in &lf.lights {
                let f = imageio::sample_format(&l.image)?;
                if !formats.contains(&f) {
                    formats.push(f);
                }
            }
        }
        Ok(Dataset {
            lp_path,
            lights: lf.lights,
            width,
            height,
            formats,
            integer_encoding: opts.integer_encoding,
            dropped_below_horizon: lf.dropped_below_horizon,
            moved_to_horizon: lf.moved_to_horizon,
            duplicate_directions,
            duplicate_images: lf.duplicate_images,
            in_memory: None,
            staged: None,
        })
    }

    /// A dataset of images held in memory (for callers with arrays, such as
    /// the Python package): `images[i]` is the linear RGB of `width ×
    /// height` pixels lit from `directions[i]` (any length; made unit, and
    /// moved onto the horizon when a hair below, as `.lp` files are read).
    /// `eight_bit`: `Some(encoding)` when the images were decoded from 8-bit
    /// or 16-bit codes with that transfer function (they are then treated as
    /// photographs: 8-bit budget and scores, as for PNG or JPEG files),
    /// `None` for float data. Errors name the light (0-based) and pixel.
    pub fn from_memory(
        images: Vec<Vec<f32>>,
        directions: &[[f64; 3]],
        width: usize,
        height: usize,
        eight_bit: Option<Encoding>,
    ) -> Result<Dataset> {
        if images.len() != directions.len() {
            return Err(Error::Invalid(format!(
                "{} images but {} light directions: give one direction per image",
                images.len(),
                directions.len()
            )));
        }
        if images.is_empty() {
            return Err(Error::Invalid("a dataset needs at least one light".into()));
        }
        if width == 0 || height == 0 {
            return Err(Error::Invalid(format!(
                "images of {width}×{height} pixels: give at least one pixel"
            )));
        }
        let len = width * height * 3;
        let mut lights = Vec::with_capacity(images.len());
        let mut moved_to_horizon = Vec::new();
        for (i, (img, &d)) in images.iter().zip(directions).enumerate() {
            if img.len() != len {
                return Err(Error::Invalid(format!(
                    "image {i} holds {} values, not {width}×{height}×3 = {len}",
                    img.len()
                )));
            }
            if let Some(k) = img.iter().position(|v| !v.is_finite()) {
                let p = k / 3;
                return Err(Error::Invalid(format!(
                    "image {i} pixel (x {}, y {}) channel {} is {} (not finite): fix or leave out that image",
                    p % width,
                    p / width,
                    ["R", "G", "B"][k % 3],
                    img[k]
                )));
            }
            let Some(mut direction) = lp::unit_light_direction(d) else {
                return Err(Error::Invalid(format!(
                    "light direction {i} ({}, {}, {}) is not finite or is a zero vector: \
                     give the direction towards the light",
                    d[0], d[1], d[2]
                )));
            };
            if let Some(h) = lp::onto_horizon(direction) {
                direction = h;
                moved_to_horizon.push(i);
            }
            if direction[2] < 0.0 {
                return Err(Error::Invalid(format!(
                    "light direction {i} ({:.4}, {:.4}, {:.4}) is {:.1}° below the horizon \
                     (more than {}°): no such light lights the scene's upper hemisphere; \
                     fix the direction or leave that image out",
                    direction[0],
                    direction[1],
                    direction[2],
                    -direction[2].asin().to_degrees(),
                    lp::HORIZON_TOLERANCE_DEG
                )));
            }
            lights.push(LightEntry {
                image: PathBuf::from(format!("image {i}")),
                direction,
                line: i,
            });
        }
        let duplicate_directions = same_directions(&lights);
        Ok(Dataset {
            lp_path: PathBuf::from("(images in memory)"),
            lights,
            width,
            height,
            // The readers' formats whose samples these are: what decides
            // the 8-bit budget and scores.
            formats: vec![if eight_bit.is_some() {
                Format::Png
            } else {
                Format::Exr
            }],
            integer_encoding: eight_bit.unwrap_or_default(),
            dropped_below_horizon: Vec::new(),
            moved_to_horizon,
            duplicate_directions,
            duplicate_images: Vec::new(),
            in_memory: Some(images.into_iter().map(std::sync::Arc::new).collect()),
            staged: None,
        })
    }

    /// Number of lights (images).
    pub fn len(&self) -> usize {
        self.lights.len()
    }

    /// Whether the dataset has no lights (never, once opened).
    pub fn is_empty(&self) -> bool {
        self.lights.is_empty()
    }

    /// The dataset with only the lights at `indices` (in that order), e.g.
    /// to fit on some lights and test on the others.
    pub fn subset(&self, indices: &[usize]) -> Result<Dataset> {
        if let Some(&bad) = indices.iter().find(|&&i| i >= self.len()) {
            return Err(Error::Invalid(format!(
                "light {bad} does not exist: the dataset has {} lights",
                self.len()
            )));
        }
        if indices.is_empty() {
            return Err(Error::Invalid("a dataset needs at least one light".into()));
        }
        let lights: Vec<LightEntry> = indices.iter().map(|&i| self.lights[i].clone()).collect();
        let duplicate_directions = same_directions(&lights);
        let duplicate_images = lp::same_images(&lights);
        let in_memory = self
            .in_memory
            .as_ref()
            .map(|m| indices.iter().map(|&i| m[i].clone()).collect());
        let staged = self
            .staged
            .as_ref()
            .map(|(f, slot)| (f.clone(), indices.iter().map(|&i| slot[i]).collect()));
        Ok(Dataset {
            lights,
            duplicate_directions,
            duplicate_images,
            in_memory,
            staged,
            ..self.clone()
        })
    }

    /// Light directions.
    pub fn directions(&self) -> Vec<[f64; 3]> {
        self.lights.iter().map(|l| l.direction).collect()
    }

    /// Reads image `i` whole, checking its size and that it is finite.
    pub fn read_image(&self, i: usize) -> Result<RgbImage> {
        if let Some(m) = &self.in_memory {
            return Ok(RgbImage {
                width: self.width,
                height: self.height,
                pixels: m[i].to_vec(),
            });
        }
        let path = &self.lights[i].image;
        let img = imageio::read_rgb(path, self.integer_encoding)?;
        if (img.width, img.height) != (self.width, self.height) {
            return Err(self.wrong_size(path, img.width, img.height));
        }
        check_finite(path, &img)?;
        Ok(img)
    }

    /// Reads image `i` whole as its file stores it ([`imageio::read_stored`]:
    /// 8/16-bit codes undecoded, float values linear), checking its size
    /// and that float values are finite. Images held in memory are given
    /// as their linear values.
    pub fn read_stored(&self, i: usize) -> Result<imageio::StoredImage> {
        if self.in_memory.is_some() {
            let img = self.read_image(i)?;
            return Ok(imageio::StoredImage {
                width: img.width,
                height: img.height,
                samples: imageio::StoredSamples::F32(img.pixels),
            });
        }
        let path = &self.lights[i].image;
        let img = imageio::read_stored(path)?;
        if (img.width, img.height) != (self.width, self.height) {
            return Err(self.wrong_size(path, img.width, img.height));
        }
        if let imageio::StoredSamples::F32(values) = &img.samples {
            check_finite_rows(path, img.width, 0, values)?;
        }
        Ok(img)
    }

    /// The error of image `path`, `w`×`h`, in a dataset of another size.
    fn wrong_size(&self, path: &Path, w: usize, h: usize) -> Error {
        Error::format(
            path,
            format!(
                "image is {w}×{h}, the dataset {}×{}",
                self.width, self.height
            ),
        )
    }

    /// The error of an image that takes `decode` bytes to decode, more than
    /// its share (1: all, 2: half) of a budget of `budget_bytes`.
    fn too_big_to_decode(&self, decode: usize, budget_bytes: usize, share: usize) -> Error {
        let need_mib = (decode.saturating_mul(share) >> 20) + 1;
        Error::Invalid(format!(
            "one {}×{} image takes {} MiB to decode, more than {}the memory budget \
             of {} MiB: raise the budget (--memory) to at least {need_mib} MiB, or use smaller images",
            self.width,
            self.height,
            decode >> 20,
            if share == 1 { "" } else { "half of " },
            budget_bytes >> 20,
        ))
    }

    /// Whether every image is 8/16-bit (photographs), none float: such data
    /// are scored in 8-bit codes and get the 8-bit byte budget.
    pub fn integer_images(&self) -> bool {
        self.formats.iter().all(|f| !f.is_float())
    }

    /// Elevation range of the lights above the horizon, in degrees.
    pub fn elevation_range_deg(&self) -> (f64, f64) {
        self.lights.iter().fold((90.0f64, -90.0f64), |(lo, hi), l| {
            let e = l.direction[2].clamp(-1.0, 1.0).asin().to_degrees();
            (lo.min(e), hi.max(e))
        })
    }
}

/// Why `path` cannot be read as an image file, or `None` when it is a
/// regular file (following links; [`crate::files::classify`]).
pub fn not_a_file(path: &Path) -> Option<String> {
    crate::files::classify(path)
        .err()
        .map(|n| n.describe("an image file"))
}

/// The error for channel `channel` of pixel (x, y) of the image at `path`
/// holding `value`, which is not finite.
fn not_finite(path: &Path, x: usize, y: usize, channel: usize, value: f32) -> Error {
    Error::format(
        path,
        format!(
            "pixel ({x}, {y}) channel {} is {value} (not finite); fix or re-export the image",
            ["R", "G", "B"][channel]
        ),
    )
}

/// Checks that rows from `y0` of an image `width` wide (interleaved RGB) are
/// finite, naming the first pixel that is not.
fn check_finite_rows(path: &Path, width: usize, y0: usize, px: &[f32]) -> Result<()> {
    // Every pass over a big float dataset checks gigabytes: a branch-free
    // test of the exponent bits a run of values at a time (vectorised),
    // and the first bad value looked up only when a run has one.
    const RUN: usize = 256;
    let bad = |v: &f32| (v.to_bits() & 0x7f80_0000) == 0x7f80_0000;
    let first_run = px
        .chunks(RUN)
        .position(|run| run.iter().fold(false, |any, v| any | bad(v)));
    let found = first_run.and_then(|r| {
        px[r * RUN..]
            .iter()
            .position(|v| !v.is_finite())
            .map(|i| r * RUN + i)
    });
    if let Some(i) = found {
        let p = i / 3;
        return Err(not_finite(path, p % width, y0 + p / width, i % 3, px[i]));
    }
    Ok(())
}

/// Checks that every value of `img` is finite, naming the first that is not.
fn check_finite(path: &Path, img: &RgbImage) -> Result<()> {
    check_finite_rows(path, img.width, 0, &img.pixels)
}

/// The `.lp` file named by `path`: the file itself, or the only `.lp` in a folder.
pub fn find_lp(path: &Path) -> Result<PathBuf> {
    if path.is_dir() {
        let entries = std::fs::read_dir(path).map_err(|e| Error::io(path, e))?;
        let mut found: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file() && p.extension().is_some_and(|e| e.eq_ignore_ascii_case("lp")))
            .collect();
        found.sort();
        match found.len() {
            1 => Ok(found.pop().expect("one")),
            0 => Err(Error::format(
                path,
                "no .lp light file in this folder; name the .lp file itself or add one",
            )),
            _ => Err(Error::format(
                path,
                format!(
                    "{} .lp files in this folder ({}); name the one to use",
                    found.len(),
                    found
                        .iter()
                        .map(|p| escaped(Path::new(p.file_name().unwrap_or_default())).to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            )),
        }
    } else if path.exists() {
        Ok(path.to_path_buf())
    } else {
        Err(Error::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or folder"),
        ))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::input::imageio::{WriteOptions, write_rgb};

    #[test]
    fn the_first_value_that_is_not_finite_is_named() {
        let path = Path::new("x.pfm");
        let mut px = vec![0.5f32; 3 * 10 * 40];
        assert!(check_finite_rows(path, 10, 0, &px).is_ok());
        // Past the first runs the check looks at, and two bad values: the
        // first is named, with its pixel and channel.
        px[3 * 37 + 2] = f32::NAN;
        px[3 * 38] = f32::INFINITY;
        let e = check_finite_rows(path, 10, 5, &px).unwrap_err().to_string();
        assert!(
            e.contains("(7, 8)") && e.contains("channel B") && e.contains("NaN"),
            "{e}"
        );
        let mut px = vec![1.0f32; 300];
        px[0] = f32::NEG_INFINITY;
        let e = check_finite_rows(path, 100, 0, &px)
            .unwrap_err()
            .to_string();
        assert!(e.contains("(0, 0)") && e.contains("-inf"), "{e}");
        // Huge and tiny finite values pass.
        assert!(check_finite_rows(path, 1, 0, &[f32::MAX, f32::MIN_POSITIVE, -0.0]).is_ok());
    }

    pub(crate) fn write_set(dir: &Path, n: usize, w: usize, h: usize) {
        let mut lp = format!("{n}\n");
        for i in 0..n {
            let mut img = RgbImage::new(w, h);
            for (k, v) in img.pixels.iter_mut().enumerate() {
                *v = (i * 1000 + k) as f32 * 1e-3;
            }
            let name = format!("img {i}.pfm");
            write_rgb(&dir.join(&name), &img, &WriteOptions::default()).unwrap();
            let a = i as f64;
            lp.push_str(&format!("{name} {} {} 1\n", a.cos() * 0.3, a.sin() * 0.3));
        }
        std::fs::write(dir.join("set.lp"), lp).unwrap();
    }

    #[test]
    fn images_in_memory_are_checked() {
        let img = || vec![0.5f32; 2 * 2 * 3];
        let up = [0.0, 0.0, 1.0];
        let err = |images: Vec<Vec<f32>>, dirs: &[[f64; 3]]| {
            Dataset::from_memory(images, dirs, 2, 2, None)
                .unwrap_err()
                .to_string()
        };
        assert!(err(vec![img(), img()], &[up]).contains("2 images but 1 light directions"));
        assert!(err(vec![vec![0.5; 5]], &[up]).contains("image 0 holds 5 values"));
        let mut nan = img();
        nan[4] = f32::NAN;
        let e = err(vec![img(), nan], &[up, up]);
        assert!(
            e.contains("image 1 pixel (x 1, y 0) channel G is NaN"),
            "{e}"
        );
        let e = err(vec![img()], &[[0.0, 0.0, 0.0]]);
        assert!(
            e.contains("light direction 0") && e.contains("zero vector"),
            "{e}"
        );
        let e = err(vec![img()], &[[f64::NAN, 0.0, 1.0]]);
        assert!(e.contains("not finite"), "{e}");
        let e = err(vec![img(), img()], &[up, [0.0, 0.8, -0.6]]);
        assert!(
            e.contains("light direction 1") && e.contains("below the horizon"),
            "{e}"
        );
        // A hair below is moved onto the horizon, as in `.lp` files.
        let ds =
            Dataset::from_memory(vec![img(), img()], &[up, [1.0, 0.0, -0.01]], 2, 2, None).unwrap();
        assert_eq!(ds.moved_to_horizon, vec![1]);
        assert_eq!(ds.lights[1].direction, [1.0, 0.0, 0.0]);
        assert!(err(vec![], &[]).contains("at least one light"));
    }

    #[test]
    fn mixed_sizes_name_the_image() {
        let dir = tempfile::tempdir().unwrap();
        write_set(dir.path(), 3, 4, 5);
        write_rgb(
            &dir.path().join("img 2.pfm"),
            &RgbImage::new(5, 5),
            &WriteOptions::default(),
        )
        .unwrap();
        let e = Dataset::open(dir.path(), OpenOptions::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("img 2.pfm") && e.contains("5×5") && e.contains("4×5"),
            "{e}"
        );
    }

    #[test]
    fn missing_image_names_the_line() {
        let dir = tempfile::tempdir().unwrap();
        write_set(dir.path(), 2, 4, 5);
        std::fs::remove_file(dir.path().join("img 1.pfm")).unwrap();
        let e = Dataset::open(dir.path(), OpenOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("set.lp:3") && e.contains("img 1.pfm"), "{e}");
    }

    #[test]
    fn folder_without_or_with_two_lp_files() {
        let dir = tempfile::tempdir().unwrap();
        assert!(
            find_lp(dir.path())
                .unwrap_err()
                .to_string()
                .contains("no .lp")
        );
        std::fs::write(dir.path().join("a.lp"), "0\n").unwrap();
        std::fs::write(dir.path().join("b.LP"), "0\n").unwrap();
        let e = find_lp(dir.path()).unwrap_err().to_string();
        assert!(e.contains("a.lp") && e.contains("b.LP"), "{e}");
    }
}

#[cfg(test)]
/// The staged images' fixture, which compress's tests share (the staging's
/// own tests are in `staging`).
pub(crate) mod staged_tests {
    use super::*;
    use crate::input::imageio::{WriteOptions, write_rgb};

    /// A dataset of `n` patterned `w × h` images (`img{i}.{ext}`, values
    /// that change along rows and between rows) and its `.lp`.
    pub(crate) fn write_patterned_set(
        dir: &Path,
        n: usize,
        w: usize,
        h: usize,
        ext: &str,
    ) -> Dataset {
        let mut lp = format!("{n}\n");
        for i in 0..n {
            let mut img = RgbImage::new(w, h);
            for (k, v) in img.pixels.iter_mut().enumerate() {
                *v = ((i * 37 + k * 11 + k / (3 * w)) % 256) as f32 / 255.0;
            }
            // "png16": a 16-bit PNG.
            let name = format!("img{i}.{}", ext.trim_end_matches("16"));
            if ext == "png16" {
                imageio::write_png16(&dir.join(&name), &img, &WriteOptions::default()).unwrap();
            } else {
                write_rgb(&dir.join(&name), &img, &WriteOptions::default()).unwrap();
            }
            let a = i as f64;
            lp.push_str(&format!("{name} {} {} 1\n", a.cos() * 0.3, a.sin() * 0.3));
        }
        std::fs::write(dir.join("set.lp"), lp).unwrap();
        Dataset::open(dir, OpenOptions::default()).unwrap()
    }
}
