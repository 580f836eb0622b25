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

use crate::error::escaped;
use crate::input::imageio::{self, Encoding, Format, RgbImage};
use crate::input::lp::{self, BelowHorizon, LightEntry};
use crate::model::grid::{self, HemisphereGrid, Projection};
use crate::progress::Progress;
use crate::{Error, Result};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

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

/// A dataset's images decoded once into an unnamed temporary file, so
/// that reading the images band by band, pass after pass, costs a read of
/// the band's rows instead of decoding every image again: a 4000×3000 ×
/// 49-light JPEG dome within a 1 GiB budget is 7 bands, and compress makes
/// up to 4 passes. 8-bit pictures keep their codes (1 byte a value, read
/// through the readers' own table, so bands are those of decoding again),
/// 16-bit ones f16 (which holds their decoded values to better than a code
/// step), float ones f32.
#[derive(Debug)]
pub struct StagedImages {
    file: std::sync::Mutex<std::fs::File>,
    width: usize,
    height: usize,
    values: Stored,
}

/// How [`StagedImages`] stores a value.
#[derive(Debug)]
enum Stored {
    /// An 8-bit code: its linear value (as the image readers decode it) and
    /// that value's encoding for interpolation in encoded values
    /// ([`crate::color::encode_extended_in_place`]), by code.
    Code {
        linear: Box<[f32; 256]>,
        encoded: Box<[f32; 256]>,
    },
    /// f16 of the linear value.
    Half,
    /// f32 of the linear value.
    Float,
}

impl Stored {
    fn bytes(&self) -> usize {
        match self {
            Stored::Code { .. } => 1,
            Stored::Half => 2,
            Stored::Float => 4,
        }
    }

    /// The codes' tables for images decoded with `encoding`.
    fn code(encoding: Encoding) -> Stored {
        let mut linear = Box::new([0.0f32; 256]);
        linear.copy_from_slice(&imageio::code_values(encoding));
        let mut encoded = linear.clone();
        crate::color::encode_extended_in_place(encoded.as_mut_slice());
        Stored::Code { linear, encoded }
    }

    /// Stored bytes as linear values, or for codes with `encoded` their
    /// values' encoding for interpolation (other storages ignore it: their
    /// negative samples are clamped and counted before encoding).
    fn values(&self, bytes: &[u8], encoded: bool) -> Vec<f32> {
        match self {
            Stored::Code { linear, encoded: e } => {
                let table = if encoded { e } else { linear };
                let mut out = vec![0.0f32; bytes.len()];
                out.par_chunks_mut(1 << 16)
                    .zip(bytes.par_chunks(1 << 16))
                    .for_each(|(o, b)| {
                        o.iter_mut()
                            .zip(b)
                            .for_each(|(o, &b)| *o = table[b as usize])
                    });
                out
            }
            Stored::Half => bytes
                .par_chunks_exact(2)
                .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            Stored::Float => bytes
                .par_chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
        }
    }
}

impl StagedImages {
    /// Whether 8-bit codes are stored (bands read encoded straight from
    /// them).
    fn holds_codes(&self) -> bool {
        matches!(self.values, Stored::Code { .. })
    }

    fn image_bytes(&self) -> usize {
        self.width * self.height * 3 * self.values.bytes()
    }

    /// Pixels `pixels` (row-major indices) of stored image `slot`, RGB, as f32.
    fn read_pixels(&self, slot: usize, pixels: &[usize]) -> Result<Vec<f32>> {
        use std::io::{Read, Seek, SeekFrom};
        let vb = self.values.bytes();
        let mut out = Vec::with_capacity(pixels.len() * 3);
        let mut f = self
            .file
            .lock()
            .map_err(|_| Error::Invalid("the staged images' file lock was poisoned".into()))?;
        let mut b = [0u8; 12];
        for &px in pixels {
            f.seek(SeekFrom::Start(
                (slot * self.image_bytes() + px * 3 * vb) as u64,
            ))
            .and_then(|_| f.read_exact(&mut b[..3 * vb]))
            .map_err(|e| {
                Error::Invalid(format!(
                    "cannot read the decoded images' temporary file: {e}"
                ))
            })?;
            for c in 0..3 {
                let v = match &self.values {
                    Stored::Code { linear, .. } => linear[b[c] as usize],
                    Stored::Half => half::f16::from_le_bytes([b[2 * c], b[2 * c + 1]]).to_f32(),
                    Stored::Float => {
                        f32::from_le_bytes([b[4 * c], b[4 * c + 1], b[4 * c + 2], b[4 * c + 3]])
                    }
                };
                // As a band would hold it: negative float samples read as 0.
                out.push(v.max(0.0));
            }
        }
        Ok(out)
    }

    /// The values as stored (negative float samples too) of many pixels
    /// (rising) of stored image `slot`: the image's rows read a block of
    /// 256 KB at a time (the lock held for one read) and the pixels placed
    /// as their rows pass, not a seek a pixel as in
    /// [`StagedImages::read_pixels`].
    fn gather_pixels(&self, slot: usize, pixels: &[usize]) -> Result<Vec<f32>> {
        let row = self.width * 3 * self.values.bytes();
        let block_rows = ((256usize << 10) / row).clamp(1, self.height);
        let first_of_row = |y: usize| pixels.partition_point(|&p| p < y * self.width);
        let mut out = vec![0.0f32; 3 * pixels.len()];
        for y0 in (0..self.height).step_by(block_rows) {
            let rows = block_rows.min(self.height - y0);
            let (lo, hi) = (first_of_row(y0), first_of_row(y0 + rows));
            if lo == hi {
                continue;
            }
            let values = self.read_rows(slot, y0, rows, false)?;
            for i in lo..hi {
                let at = 3 * (pixels[i] - y0 * self.width);
                out[3 * i..3 * i + 3].copy_from_slice(&values[at..at + 3]);
            }
        }
        Ok(out)
    }

    /// Rows `y0..y0+rows` of stored image `slot`, as f32: linear values, or
    /// with `encoded` and codes stored their encoding for interpolation
    /// ([`StagedImages::holds_codes`]).
    fn read_rows(&self, slot: usize, y0: usize, rows: usize, encoded: bool) -> Result<Vec<f32>> {
        use std::io::{Read, Seek, SeekFrom};
        let row = self.width * 3 * self.values.bytes();
        let mut bytes = vec![0u8; rows * row];
        {
            let mut f = self
                .file
                .lock()
                .map_err(|_| Error::Invalid("the staged images' file lock was poisoned".into()))?;
            f.seek(SeekFrom::Start(
                (slot * self.image_bytes() + y0 * row) as u64,
            ))
            .and_then(|_| f.read_exact(&mut bytes))
            .map_err(|e| {
                Error::Invalid(format!(
                    "cannot read the decoded images' temporary file: {e}"
                ))
            })?;
        }
        Ok(self.values.values(&bytes, encoded))
    }
}

/// Rows `y0..y0+rows` of every image of a dataset.
#[derive(Debug, Clone)]
pub struct Band {
    /// First row.
    pub y0: usize,
    /// Number of rows.
    pub rows: usize,
    /// Image width.
    pub width: usize,
    /// Per light, `rows × width × 3` linear values.
    pub images: Vec<Vec<f32>>,
    /// Negative values (float images) clamped to 0 while reading.
    pub negative_clamped: usize,
}

impl Band {
    /// A band of one row holding only the pixels `pixels` (band-local
    /// indices, in that order) of every image.
    pub fn pick_pixels(&self, pixels: impl Iterator<Item = usize> + Clone) -> Band {
        let images: Vec<Vec<f32>> = self
            .images
            .iter()
            .map(|img| {
                let mut dst = Vec::new();
                push_pixels(img, pixels.clone(), &mut dst);
                dst
            })
            .collect();
        let width = images.first().map_or(0, |i| i.len() / 3);
        Band {
            y0: 0,
            rows: 1,
            width,
            images,
            negative_clamped: 0,
        }
    }
}

impl Band {
    /// An empty band of one row for `lights` images, to gather pixels into
    /// with [`Band::append_pixels`].
    pub fn gathering(lights: usize) -> Band {
        Band {
            y0: 0,
            rows: 1,
            width: 0,
            images: vec![Vec::new(); lights],
            negative_clamped: 0,
        }
    }

    /// Appends the pixels `pixels` (band-local indices, in that order) of
    /// every image of `band` to this one-row band.
    pub fn append_pixels(&mut self, band: &Band, pixels: &[usize]) {
        assert_eq!(self.rows, 1, "pixels gather into a band of one row");
        assert_eq!(self.images.len(), band.images.len(), "images of both bands");
        self.images
            .par_iter_mut()
            .zip(&band.images)
            .for_each(|(dst, img)| push_pixels(img, pixels.iter().copied(), dst));
        self.width += pixels.len();
    }
}

/// Appends to `dst` the RGB values of the pixels `pixels` of the interleaved
/// image `img`. (A `flat_map` of each pixel's slice collected value by value
/// was a sixteenth of pass 1 at 1024×1024 × 349.)
fn push_pixels(img: &[f32], pixels: impl Iterator<Item = usize>, dst: &mut Vec<f32>) {
    dst.reserve(3 * pixels.size_hint().0);
    for px in pixels {
        let rgb: &[f32; 3] = img[px * 3..px * 3 + 3].try_into().expect("three values");
        dst.extend_from_slice(rgb);
    }
}

/// How [`Dataset::read_band`] is called within a memory budget: see
/// [`Dataset::band_plan`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BandPlan {
    /// Rows per band.
    pub rows: usize,
    /// Images decoded at once.
    pub decoders: usize,
}

/// Bytes a pixel that decoding one image may hold at once: the decoder's own
/// buffer (up to 12 bytes for float RGB) and the linear f32 RGB copy.
pub const DECODE_BYTES_PER_PIXEL: usize = 24;

/// Bytes a pixel that staging one 8/16-bit image may hold at once
/// ([`Dataset::staged`]): the decoder's buffer, up to 8 bytes for 16-bit
/// RGBA, converted a piece of rows at a time.
pub const STAGING_BYTES_PER_PIXEL: usize = 8;

impl Band {
    /// Number of pixels in the band.
    pub fn pixels(&self) -> usize {
        self.rows * self.width
    }

    /// Replaces every value `v` by `f(v)` (e.g. encoding for interpolation).
    pub fn map_in_place(&mut self, f: impl Fn(f32) -> f32 + Sync) {
        self.images
            .par_iter_mut()
            .for_each(|img| img.iter_mut().for_each(|v| *v = f(*v)));
    }
}

/// Where the lights sit relative to a hemisphere grid's cell centres.
#[derive(Debug, Clone, PartialEq)]
pub struct GridMatch {
    /// Grid size.
    pub q: usize,
    /// Projection.
    pub projection: Projection,
    /// Cells of the grid that hold a light.
    pub cells_covered: usize,
    /// Cells of the grid.
    pub cells: usize,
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

/// Lights within this angle of a cell centre count as on it.
pub const ON_CENTRE_TOLERANCE_RAD: f64 = 1e-3;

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

    /// About `max_pixels` pixels of the dataset ([`lattice_sample`]; every
    /// pixel when it has no more), held in memory as a dataset one row high
    /// (for scoring choices by cross-validation: every stage works per
    /// pixel). PFM images give only the sample's rows (a sixteenth of a
    /// 1024×1024 image for 4,096 pixels); others are read once, in bands
    /// within `budget_bytes`.
    pub fn pixel_sample(
        &self,
        max_pixels: usize,
        budget_bytes: usize,
        progress: &dyn Progress,
    ) -> Result<Dataset> {
        let total = self.width * self.height;
        let picked = lattice_sample(self.width, self.height, max_pixels);
        let sampled = |images: Vec<Vec<f32>>| Dataset {
            width: picked.len(),
            height: 1,
            in_memory: Some(images.into_iter().map(std::sync::Arc::new).collect()),
            staged: None,
            ..self.clone()
        };
        if let Some((store, slot)) = &self.staged {
            // Staged images: each picked pixel read from the file, not
            // every band decoded.
            progress.begin("sampling pixels", self.len() as u64);
            let mut images = vec![Vec::new(); self.len()];
            for (img, &s) in images.iter_mut().zip(slot) {
                progress.checkpoint()?;
                *img = store.read_pixels(s, &picked)?;
                progress.advance(1);
            }
            progress.end();
            return Ok(sampled(images));
        }
        let pfm = self.formats.iter().all(|&f| f == Format::Pfm);
        if self.in_memory.is_none() && pfm && picked.len() < total {
            // The sample's rows of each image straight from its file.
            let mut rows: Vec<usize> = picked.iter().map(|&p| p / self.width).collect();
            rows.dedup();
            let images = (0..self.len())
                .into_par_iter()
                .map(|i| {
                    let img = self.sample_rows(i, &rows, &picked)?;
                    progress.advance(1);
                    Ok(img)
                })
                .collect::<Result<Vec<_>>>()?;
            return Ok(sampled(images));
        }
        let mut images = vec![Vec::with_capacity(picked.len() * 3); self.len()];
        let plan = self.band_plan(budget_bytes)?;
        for (y0, rows) in self.bands(&plan) {
            let band = self.read_band(y0, rows, plan.decoders, progress)?;
            let (lo, hi) = (y0 * self.width, (y0 + rows) * self.width);
            for &px in picked.iter().filter(|&&p| p >= lo && p < hi) {
                for (img, src) in images.iter_mut().zip(&band.images) {
                    img.extend_from_slice(&src[(px - lo) * 3..(px - lo) * 3 + 3]);
                }
            }
        }
        Ok(sampled(images))
    }

    /// The pixels `pixels` (raster indices, rising) of every image, as a
    /// band of one row in that order (as [`Band::append_pixels`] would
    /// gather them from every band: negative values clamped to 0 and
    /// counted), read straight from the files, each streamed once through a
    /// small buffer, when the images are staged or every image is a colour
    /// PFM of the dataset's size (`None` otherwise, or for images in memory:
    /// read bands then). Only the gathered values of PFM files are checked
    /// for values that are not finite (staged ones were when staged); the
    /// bands of a later pass check the rest.
    pub fn gather_pixels(&self, pixels: &[usize], progress: &dyn Progress) -> Result<Option<Band>> {
        let pfm = self.formats.iter().all(|&f| f == Format::Pfm);
        if self.in_memory.is_some() || (!pfm && self.staged.is_none()) {
            return Ok(None);
        }
        let images = (0..self.len())
            .into_par_iter()
            .map(|i| -> Result<Option<(Vec<f32>, usize)>> {
                let path = &self.lights[i].image;
                let read = match &self.staged {
                    Some((store, slot)) => Some(store.gather_pixels(slot[i], pixels)?),
                    None => imageio::read_pfm_pixels(path, self.width, self.height, pixels)?,
                };
                let Some(mut values) = read else {
                    return Ok(None);
                };
                if let Some(k) = values.iter().position(|v| !v.is_finite()) {
                    let p = pixels[k / 3];
                    let (x, y) = (p % self.width, p / self.width);
                    return Err(not_finite(path, x, y, k % 3, values[k]));
                }
                let mut negative = 0;
                for v in values.iter_mut().filter(|v| **v < 0.0) {
                    *v = 0.0;
                    negative += 1;
                }
                progress.advance(1);
                Ok(Some((values, negative)))
            })
            .collect::<Result<Option<Vec<_>>>>()?;
        Ok(images.map(|images| {
            let negative_clamped = images.iter().map(|(_, n)| n).sum();
            Band {
                y0: 0,
                rows: 1,
                width: pixels.len(),
                images: images.into_iter().map(|(v, _)| v).collect(),
                negative_clamped,
            }
        }))
    }

    /// The pixels `picked` (rising) of image `i`, read as the rows `rows`
    /// (the picked pixels' rows, rising) of its PFM file, checked and
    /// clamped as [`Dataset::read_band`] does; an image that is not a
    /// colour PFM of the dataset's size is decoded whole.
    fn sample_rows(&self, i: usize, rows: &[usize], picked: &[usize]) -> Result<Vec<f32>> {
        let path = &self.lights[i].image;
        let w3 = self.width * 3;
        let values = match imageio::read_pfm_row_list(path, self.width, self.height, rows)? {
            Some(v) => v,
            None => {
                let img = self.read_image(i)?;
                rows.iter()
                    .flat_map(|&y| img.pixels[y * w3..(y + 1) * w3].iter().copied())
                    .collect()
            }
        };
        for (k, &y) in rows.iter().enumerate() {
            check_finite_rows(path, self.width, y, &values[k * w3..(k + 1) * w3])?;
        }
        let mut out = Vec::with_capacity(picked.len() * 3);
        let mut k = 0;
        for &px in picked {
            let (y, x) = (px / self.width, px % self.width);
            while rows[k] != y {
                k += 1;
            }
            out.extend(
                values[k * w3 + 3 * x..k * w3 + 3 * x + 3]
                    .iter()
                    .map(|v| v.max(0.0)),
            );
        }
        Ok(out)
    }

    /// The dataset with its images decoded once into a temporary file, when
    /// reading it within `budget_bytes` takes more than one band and its
    /// images must be decoded whole for every band (all formats but PFM,
    /// whose rows are read as they are); else the dataset as it is. The file
    /// (deleted when the last copy of the dataset goes) takes 3 bytes a
    /// pixel and light for 8-bit images, 6 for 16-bit, 12 for float ones, on
    /// the disk of the temporary directory (`TMPDIR`). Staging holds at most
    /// [`STAGING_BYTES_PER_PIXEL`] a pixel of each 8/16-bit image being
    /// decoded ([`DECODE_BYTES_PER_PIXEL`] of a float one), as many images
    /// at once as `budget_bytes` allows; an image that needs more is an
    /// error saying what budget would do.
    pub fn staged(&self, budget_bytes: usize, progress: &dyn Progress) -> Result<Dataset> {
        let pfm = self.formats.iter().all(|&f| f == Format::Pfm);
        let integer = self.integer_images();
        let px = self.width.saturating_mul(self.height);
        let one_band = self
            .len()
            .saturating_mul(px)
            .saturating_mul(3 * std::mem::size_of::<f32>())
            <= budget_bytes;
        if self.in_memory.is_some() || self.staged.is_some() || pfm || one_band {
            return Ok(self.clone());
        }
        // 8/16-bit images are staged from the decoder's buffer a piece of
        // rows at a time; float ones are decoded whole. Nothing else is held
        // yet: the decoders get the whole budget.
        let decode = px
            .saturating_mul(if integer {
                STAGING_BYTES_PER_PIXEL
            } else {
                DECODE_BYTES_PER_PIXEL
            })
            .max(1);
        if decode > budget_bytes {
            return Err(self.too_big_to_decode(decode, budget_bytes, 1));
        }
        let decoders = (budget_bytes / decode).clamp(1, rayon::current_num_threads().max(1));
        // 8-bit pictures keep their codes; a picture that is not 8-bit
        // (a 16-bit PNG or TIFF) sends the whole staging to f16.
        let mut values = if integer {
            Stored::code(self.integer_encoding)
        } else {
            Stored::Float
        };
        let store = loop {
            let codes = matches!(values, Stored::Code { .. });
            let store = StagedImages {
                file: std::sync::Mutex::new(tempfile::tempfile().map_err(|e| {
                    Error::Invalid(format!(
                        "cannot create a temporary file for the decoded images in {}: {e}; \
                         set TMPDIR to a folder on a disk with room",
                        escaped(&std::env::temp_dir())
                    ))
                })?),
                width: self.width,
                height: self.height,
                values,
            };
            progress.begin("decoding images once", self.len() as u64);
            let whole = self.stage_into(&store, decoders, progress)?;
            progress.end();
            if whole || !codes {
                break store;
            }
            values = Stored::Half;
        };
        let all: Vec<usize> = (0..self.len()).collect();
        Ok(Dataset {
            staged: Some((std::sync::Arc::new(store), all)),
            ..self.clone()
        })
    }

    /// Decodes every image into `store`, `decoders` at a time; `Ok(false)`
    /// when `store` keeps 8-bit codes and an image is not 8-bit (the store
    /// is then incomplete).
    fn stage_into(
        &self,
        store: &StagedImages,
        decoders: usize,
        progress: &dyn Progress,
    ) -> Result<bool> {
        let total = store.image_bytes() as f64 * self.len() as f64;
        let value_bytes = store.values.bytes();
        let write = |i: usize, y0: usize, bytes: &[u8]| -> Result<()> {
            use std::io::{Seek, SeekFrom, Write};
            let at = i * store.image_bytes() + y0 * self.width * 3 * value_bytes;
            let mut f = store
                .file
                .lock()
                .map_err(|_| Error::Invalid("the staged images' file lock was poisoned".into()))?;
            f.seek(SeekFrom::Start(at as u64))
                .and_then(|_| f.write_all(bytes))
                .map_err(|e| {
                    Error::Invalid(format!(
                        "cannot write the decoded images ({:.1} GB) to a temporary file \
                         in {}: {e}; set TMPDIR to a folder on a disk with room, or \
                         raise --memory so that the images fit in memory",
                        total / 1e9,
                        escaped(&std::env::temp_dir())
                    ))
                })
        };
        let all: Vec<usize> = (0..self.len()).collect();
        for group in all.chunks(decoders) {
            progress.checkpoint()?;
            let whole = group
                .par_iter()
                .map(|&i| -> Result<bool> {
                    let path = &self.lights[i].image;
                    let whole = if store.holds_codes() {
                        let mut piece = |w: usize, h: usize, y0: usize, codes: &[u8]| {
                            if (w, h) != (self.width, self.height) {
                                return Err(self.wrong_size(path, w, h));
                            }
                            write(i, y0, codes)
                        };
                        imageio::read_code_pieces(path, &mut piece)?
                    } else {
                        let mut bytes = Vec::new();
                        let mut piece = |w: usize, h: usize, y0: usize, values: &[f32]| {
                            if (w, h) != (self.width, self.height) {
                                return Err(self.wrong_size(path, w, h));
                            }
                            check_finite_rows(path, w, y0, values)?;
                            bytes.clear();
                            if value_bytes == 2 {
                                bytes.extend(
                                    values
                                        .iter()
                                        .flat_map(|&v| half::f16::from_f32(v).to_le_bytes()),
                                );
                            } else {
                                bytes.extend(values.iter().flat_map(|v| v.to_le_bytes()));
                            }
                            write(i, y0, &bytes)
                        };
                        imageio::read_rgb_pieces(path, self.integer_encoding, &mut piece)?;
                        true
                    };
                    progress.advance(1);
                    Ok(whole)
                })
                .try_reduce(|| true, |a, b| Ok(a && b))?;
            if !whole {
                return Ok(false);
            }
        }
        Ok(true)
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

    /// How to read the dataset in bands within `budget_bytes` of memory:
    /// rows per band and how many images to decode at once. The rows depend
    /// on the budget alone (never on the thread count), so results do not
    /// either. When the whole dataset fits, one band holds it; otherwise
    /// half the budget holds the band and half the images being decoded
    /// (each whole, [`DECODE_BYTES_PER_PIXEL`] bytes a pixel), and an image
    /// too large for that half is an error saying what budget would do.
    pub fn band_plan(&self, budget_bytes: usize) -> Result<BandPlan> {
        let px = self.width.saturating_mul(self.height);
        let row_bytes = self
            .len()
            .saturating_mul(self.width)
            .saturating_mul(3 * std::mem::size_of::<f32>())
            .max(1);
        let threads = rayon::current_num_threads().max(1);
        let decode = px.saturating_mul(DECODE_BYTES_PER_PIXEL).max(1);
        if row_bytes.saturating_mul(self.height) <= budget_bytes {
            // One band: each decoded image becomes part of the band.
            let spare = budget_bytes - row_bytes * self.height;
            let transient = px.saturating_mul(DECODE_BYTES_PER_PIXEL / 2).max(1);
            return Ok(BandPlan {
                rows: self.height,
                decoders: (spare / transient).clamp(1, threads),
            });
        }
        let half = budget_bytes / 2;
        // Staged images are read a band at a time from their file: nothing
        // is decoded whole.
        if decode > half && self.staged.is_none() {
            return Err(self.too_big_to_decode(decode, budget_bytes, 2));
        }
        Ok(BandPlan {
            rows: (half / row_bytes).clamp(1, self.height),
            decoders: (half / decode).clamp(1, threads),
        })
    }

    /// The bands `(first row, rows)` that cover the images under `plan`.
    pub fn bands(&self, plan: &BandPlan) -> Vec<(usize, usize)> {
        (0..self.height)
            .step_by(plan.rows.max(1))
            .map(|y0| (y0, plan.rows.min(self.height - y0)))
            .collect()
    }

    /// Reads rows `y0..y0+rows` of every image, `decoders` images at a time
    /// (each decoded whole and then cut to the band, except PFM, whose rows
    /// are read straight from the file). Negative values (float images) are
    /// clamped to 0 and counted in [`Band::negative_clamped`].
    pub fn read_band(
        &self,
        y0: usize,
        rows: usize,
        decoders: usize,
        progress: &dyn Progress,
    ) -> Result<Band> {
        self.read_band_as(y0, rows, decoders, false, progress)
    }

    /// [`Dataset::read_band`], with `encoded` each value then encoded for
    /// interpolation in encoded values
    /// ([`crate::color::encode_extended_in_place`]): staged
    /// 8-bit codes straight through a table of the same values.
    pub fn read_band_as(
        &self,
        y0: usize,
        rows: usize,
        decoders: usize,
        encoded: bool,
        progress: &dyn Progress,
    ) -> Result<Band> {
        // Codes read encoded are never negative: nothing to clamp or encode.
        let direct = encoded && self.staged.as_ref().is_some_and(|(s, _)| s.holds_codes());
        if y0 + rows > self.height || rows == 0 {
            return Err(Error::Invalid(format!(
                "rows {y0}..{} are outside the images' {} rows",
                y0 + rows,
                self.height
            )));
        }
        let w3 = self.width * 3;
        let read_one = |i: usize| -> Result<Vec<f32>> {
            progress.checkpoint()?;
            if let Some(m) = &self.in_memory {
                progress.advance(1);
                return Ok(m[i][y0 * w3..(y0 + rows) * w3].to_vec());
            }
            if let Some((store, slot)) = &self.staged {
                let px = store.read_rows(slot[i], y0, rows, direct)?;
                progress.advance(1);
                return Ok(px);
            }
            let path = &self.lights[i].image;
            // PFM stores raw rows: read just the band's.
            if rows < self.height
                && Format::from_path(path) == Some(Format::Pfm)
                && let Some(px) = imageio::read_pfm_rows(path, self.width, self.height, y0, rows)?
            {
                check_finite_rows(path, self.width, y0, &px)?;
                progress.advance(1);
                return Ok(px);
            }
            let img = self.read_image(i)?;
            progress.advance(1);
            Ok(if rows == self.height {
                img.pixels
            } else {
                img.pixels[y0 * w3..(y0 + rows) * w3].to_vec()
            })
        };
        let mut images = Vec::with_capacity(self.len());
        let all: Vec<usize> = (0..self.len()).collect();
        for group in all.chunks(decoders.max(1)) {
            let got = group
                .par_iter()
                .map(|&i| read_one(i))
                .collect::<Result<Vec<_>>>()?;
            images.extend(got);
        }
        let negative_clamped = if direct {
            0
        } else {
            images
                .par_iter_mut()
                .map(|px| {
                    let mut n = 0usize;
                    for v in px.iter_mut() {
                        if *v < 0.0 {
                            *v = 0.0;
                            n += 1;
                        }
                    }
                    n
                })
                .sum()
        };
        if encoded && !direct {
            images
                .par_iter_mut()
                .for_each(|img| crate::color::encode_extended_in_place(img));
        }
        Ok(Band {
            y0,
            rows,
            width: self.width,
            images,
            negative_clamped,
        })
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

    /// The smallest grid (Q from 3 to 64, either projection) on whose cell
    /// centres every light sits, if any.
    pub fn grid_match(&self) -> Option<GridMatch> {
        grid_match(&self.directions())
    }
}

/// The smallest grid (Q from 3 to 64, either projection) on whose cell
/// centres every direction sits, if any.
pub fn grid_match(directions: &[[f64; 3]]) -> Option<GridMatch> {
    for q in 3..=64 {
        for projection in [Projection::Equidistant, Projection::EqualArea] {
            let mut covered = std::collections::HashSet::new();
            let all = directions.iter().all(|&d| {
                centre_square(q, projection, d)
                    .map(|s| covered.insert(s))
                    .is_some()
            });
            if all {
                let g = HemisphereGrid::new(q, projection).ok()?;
                return Some(GridMatch {
                    q,
                    projection,
                    cells_covered: covered.len(),
                    cells: g.len(),
                });
            }
        }
    }
    None
}

/// The raster square (row, col) whose centre is direction `d` within
/// [`ON_CENTRE_TOLERANCE_RAD`] on a Q grid, if the centre lies in the disc.
fn centre_square(q: usize, projection: Projection, d: [f64; 3]) -> Option<(usize, usize)> {
    if d[2] < 0.0 {
        return None;
    }
    let theta = grid::polar_angle(d);
    let r = projection.radius(theta);
    let rho = d[0].hypot(d[1]);
    let (x, y) = if rho < 1e-15 {
        (0.0, 0.0)
    } else {
        (r * d[0] / rho, r * d[1] / rho)
    };
    let qf = q as f64;
    let (u, v) = ((x + 1.0) * 0.5 * qf - 0.5, (1.0 - y) * 0.5 * qf - 0.5);
    let (cu, cv) = (u.round(), v.round());
    if cu < 0.0 || cv < 0.0 || cu >= qf || cv >= qf {
        return None;
    }
    let (row, col) = (cv as usize, cu as usize);
    let centre = grid::square_centre(q, row, col);
    if centre[0].hypot(centre[1]) > 1.0 + 1e-12 {
        return None;
    }
    let c = grid::map_to_direction(projection, centre);
    let d = crate::vec3::Vec3::from_array(d).normalized().to_array();
    (grid::angle_between(c, d) <= ON_CENTRE_TOLERANCE_RAD).then_some((row, col))
}

/// Why `path` cannot be read as an image file, or `None` when it is a
/// regular file (following links; [`crate::files::classify`]).
pub fn not_a_file(path: &Path) -> Option<String> {
    crate::files::classify(path)
        .err()
        .map(|n| n.describe("an image file"))
}

/// About `max` pixels (raster indices, rising) of a `width × height` image,
/// spread over it: every pixel when it has at most `max`; else a
/// stratified lattice of about `max` cells, each some s × s pixels
/// (s = √(width·height / max)), one pixel a cell. Each lattice row lies on
/// one image row, drawn within its strip, and each pixel's column is drawn
/// within its cell (a fixed hash: the same pixels every run), so the sample
/// neither lines up with image columns nor touches more than about
/// height / s rows. (A fixed stride in raster order put 4,096 pixels of a
/// 1024-wide image on 4 columns, and touched every row.)
pub fn lattice_sample(width: usize, height: usize, max: usize) -> Vec<usize> {
    let total = width * height;
    if max == 0 || total <= max {
        return (0..total).collect();
    }
    let s = (total as f64 / max as f64).sqrt();
    let strips = ((height as f64 / s).round() as usize).clamp(1, height.min(max));
    let cells = (max / strips).clamp(1, width);
    // Uniform draws in [0, 1) from a hash: a strip's row from !strip, a
    // cell's column from (strip, cell); the two kinds of key never meet.
    let draw = |key: u64| (splitmix64(key) >> 11) as f64 / (1u64 << 53) as f64;
    // Strip r is rows r·H/R .. (r+1)·H/R (integer division: at least one
    // row each, as R ≤ H), cell c columns c·W/C .. (c+1)·W/C.
    let within = |lo: usize, hi: usize, u: f64| (lo + (u * (hi - lo) as f64) as usize).min(hi - 1);
    let mut picked = Vec::with_capacity(strips * cells);
    for r in 0..strips {
        let y = within(
            r * height / strips,
            (r + 1) * height / strips,
            draw(!(r as u64)),
        );
        for c in 0..cells {
            let u = draw(((r as u64) << 32) | c as u64);
            picked.push(y * width + within(c * width / cells, (c + 1) * width / cells, u));
        }
    }
    picked
}

/// splitmix64's finaliser: a bijection of u64 whose outputs look uniform
/// (for samples fixed by a hash of the pixel, not by a seeded generator).
pub fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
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

/// The least memory budget a user may give, in MiB. The budget bounds the
/// decoded samples held at once; the process itself takes some 10–20 MB
/// whatever the budget, so a smaller one bounds nothing and only makes the
/// bands thin (0 was once taken as 1 MiB without a word).
pub const MIN_MEMORY_MIB: usize = 16;

/// The largest memory budget a user may give, in MiB (16 TiB: more than a
/// machine holds, and within what the byte count can hold).
pub const MAX_MEMORY_MIB: usize = 1 << 24;

/// A memory budget given in MiB (as the `memory` option takes it) in bytes.
/// Errors: outside [`MIN_MEMORY_MIB`] to [`MAX_MEMORY_MIB`] (an
/// [`Error::Parameter`] naming `memory`).
pub fn memory_budget_bytes(mib: usize) -> Result<usize> {
    if !(MIN_MEMORY_MIB..=MAX_MEMORY_MIB).contains(&mib) {
        return Err(Error::parameter(
            "memory",
            mib,
            format!(
                "give a budget in MiB from {MIN_MEMORY_MIB} to {MAX_MEMORY_MIB} (e.g. 1024 for 1 GiB)"
            ),
        ));
    }
    Ok(mib << 20)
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

/// The light file's name in a dataset [`write_dataset`] writes.
pub const LIGHT_FILE: &str = "lights.lp";

/// How [`write_dataset`] names and encodes a dataset's images.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageFiles<'a> {
    /// The start of each image's name, before its light's number (e.g.
    /// `olat_` for `olat_000.exr`).
    pub prefix: &'a str,
    /// The extension, which picks the format (e.g. `exr`, `png`, `jpg`).
    pub ext: &'a str,
    /// JPEG quality, 1 to 100 (the other formats ignore it).
    pub jpeg_quality: u8,
}

/// Writes an OLAT dataset into the existing folder `dir`: for each light,
/// the image `image_for_light(direction)` as `{prefix}{i}.{ext}` (`i` the
/// light's index, zero-padded to at least three digits), then the light
/// file [`LIGHT_FILE`] naming them, written last so that an interrupted run
/// leaves no dataset that looks whole. Every file is written atomically;
/// 8/16-bit formats are written sRGB-encoded with exposure 0 and clipping
/// (`WriteOptions::default()`). `progress` advances once per image written
/// (the caller begins and ends the stage). Returns the light file's path.
///
/// Errors: as [`imageio::write_rgb_with_quality`] (an unknown extension, a
/// JPEG quality outside 1–100, I/O).
pub fn write_dataset(
    dir: &Path,
    lights: &[[f64; 3]],
    files: &ImageFiles,
    mut image_for_light: impl FnMut([f64; 3]) -> RgbImage,
    progress: &dyn Progress,
) -> Result<PathBuf> {
    let digits = lights.len().to_string().len().max(3);
    let names: Vec<String> = (0..lights.len())
        .map(|i| format!("{}{i:0digits$}.{}", files.prefix, files.ext))
        .collect();
    for (name, &d) in names.iter().zip(lights) {
        imageio::write_rgb_with_quality(
            &dir.join(name),
            &image_for_light(d),
            &imageio::WriteOptions::default(),
            files.jpeg_quality,
        )?;
        progress.advance(1);
    }
    let lp_path = dir.join(LIGHT_FILE);
    let text = lp::format_lp(names.iter().map(String::as_str).zip(lights.iter().copied()));
    crate::atomic::write_bytes_atomic(&lp_path, text.as_bytes())?;
    Ok(lp_path)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::input::imageio::{WriteOptions, write_rgb};
    use crate::progress::Silent;

    #[test]
    fn memory_budgets_in_mib_are_bounded() {
        assert_eq!(memory_budget_bytes(1024).unwrap(), 1 << 30);
        assert_eq!(memory_budget_bytes(MIN_MEMORY_MIB).unwrap(), 16 << 20);
        assert_eq!(memory_budget_bytes(MAX_MEMORY_MIB).unwrap(), 1 << 44);
        for mib in [0, 1, MIN_MEMORY_MIB - 1, MAX_MEMORY_MIB + 1, usize::MAX] {
            let e = memory_budget_bytes(mib).unwrap_err().to_string();
            assert!(
                e.starts_with(&format!("memory {mib}: ")) && e.contains("16 to 16777216"),
                "{e}"
            );
        }
    }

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
    fn open_folder_and_read_bands() {
        let dir = tempfile::tempdir().unwrap();
        write_set(dir.path(), 3, 4, 5);
        let ds = Dataset::open(dir.path(), OpenOptions::default()).unwrap();
        assert_eq!((ds.len(), ds.width, ds.height), (3, 4, 5));
        let full = ds.read_band(0, 5, 1, &Silent).unwrap();
        let part = ds.read_band(2, 2, 1, &Silent).unwrap();
        assert_eq!(part.images[1], full.images[1][2 * 12..4 * 12].to_vec());
        // PFM bands are read from the file's rows; every band matches.
        for (y0, rows) in [(0, 1), (4, 1), (1, 3), (0, 4)] {
            let b = ds.read_band(y0, rows, 1, &Silent).unwrap();
            for i in 0..3 {
                assert_eq!(
                    b.images[i],
                    full.images[i][y0 * 12..(y0 + rows) * 12].to_vec()
                );
            }
        }
        // Decoding two images at once gives the same band.
        assert_eq!(
            ds.read_band(1, 3, 2, &Silent).unwrap().images,
            ds.read_band(1, 3, 1, &Silent).unwrap().images
        );
        // The plan: all in one band when it fits; otherwise half the budget
        // for the band, half for decoding, and an image too large for its
        // half is refused, naming what budget would do.
        let plan = ds.band_plan(1 << 20).unwrap();
        assert_eq!((plan.rows, ds.bands(&plan)), (5, vec![(0, 5)]));
        let e = ds.band_plan(700).unwrap_err().to_string();
        assert!(e.contains("4×5") && e.contains("memory"), "{e}");
        let big = Dataset {
            width: 4000,
            height: 3000,
            lights: ds.lights.iter().cycle().take(10).cloned().collect(),
            ..ds.clone()
        };
        // 10 lights × 4000 × 12 B = 480 kB a row; an image decodes in 288 MB.
        let plan = big.band_plan(1 << 30).unwrap();
        assert_eq!(plan.rows, (1usize << 29) / 480_000);
        // 536 MB for decoding holds one 288 MB image at a time.
        assert_eq!(plan.decoders, 1);
        assert_eq!(
            big.bands(&plan).last().unwrap().0 + big.bands(&plan).last().unwrap().1,
            3000
        );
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
    fn non_finite_pixels_are_an_error() {
        let dir = tempfile::tempdir().unwrap();
        write_set(dir.path(), 2, 4, 5);
        let mut img = RgbImage::new(4, 5);
        img.pixels[3 * (2 * 4 + 1) + 1] = f32::NAN;
        write_rgb(
            &dir.path().join("img 1.pfm"),
            &img,
            &WriteOptions::default(),
        )
        .unwrap();
        let ds = Dataset::open(dir.path(), OpenOptions::default()).unwrap();
        let e = ds.read_band(0, 5, 1, &Silent).unwrap_err().to_string();
        assert!(
            e.contains("img 1.pfm") && e.contains("(1, 2)") && e.contains("NaN"),
            "{e}"
        );
        // A band read from the file's rows names the same pixel.
        let e = ds.read_band(1, 3, 1, &Silent).unwrap_err().to_string();
        assert!(e.contains("img 1.pfm") && e.contains("(1, 2)"), "{e}");
        assert!(ds.read_band(3, 2, 1, &Silent).is_ok());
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

    #[test]
    fn grid_match_finds_the_paper_grid() {
        let g = HemisphereGrid::paper();
        let dirs: Vec<_> = g.cells().iter().map(|c| c.direction).collect();
        let m = grid_match(&dirs).unwrap();
        assert_eq!((m.q, m.cells_covered, m.cells), (21, 349, 349));
        assert!(grid_match(&crate::input::dome::dome_directions(50)).is_none());
    }

    #[test]
    fn written_datasets_open_with_their_lights() {
        let dir = tempfile::tempdir().unwrap();
        let lights = [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, -0.6, 0.8]];
        let files = ImageFiles {
            prefix: "olat_",
            ext: "png",
            jpeg_quality: 90,
        };
        let lp_path = write_dataset(
            dir.path(),
            &lights,
            &files,
            |d| RgbImage {
                width: 2,
                height: 1,
                pixels: vec![d[0] as f32, d[1] as f32, d[2] as f32, 0.0, 0.5, 1.0],
            },
            &Silent,
        )
        .unwrap();
        assert_eq!(lp_path, dir.path().join(LIGHT_FILE));
        assert!(dir.path().join("olat_002.png").is_file());
        let ds = Dataset::open(dir.path(), OpenOptions::default()).unwrap();
        assert_eq!((ds.len(), ds.width, ds.height), (3, 2, 1));
        for (l, d) in ds.lights.iter().zip(&lights) {
            assert!(crate::model::grid::angle_between(l.direction, *d) < 1e-6);
        }
        let bad = ImageFiles {
            ext: "bmp",
            ..files
        };
        let e = write_dataset(dir.path(), &lights, &bad, |_| RgbImage::new(1, 1), &Silent);
        assert!(e.unwrap_err().to_string().contains(".bmp"));
    }
}

#[cfg(test)]
pub(crate) mod staged_tests {
    use super::*;
    use crate::input::imageio::{WriteOptions, write_rgb};
    use crate::progress::Silent;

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

    #[test]
    fn the_lattice_sample_spreads_over_rows_and_columns() {
        // Small images: every pixel, in order.
        assert_eq!(lattice_sample(4, 3, 12), (0..12).collect::<Vec<_>>());
        assert_eq!(lattice_sample(4, 3, 0), (0..12).collect::<Vec<_>>());
        for (w, h, max) in [
            (1024, 1024, 4096),
            (320, 240, 4096),
            (5000, 3, 100),
            (3, 5000, 100),
        ] {
            let px = lattice_sample(w, h, max);
            assert!(
                px.len() <= max && px.len() * 10 >= max * 9,
                "{w}x{h}: {}",
                px.len()
            );
            let bad = px.windows(2).find(|p| p[0] >= p[1]);
            assert!(bad.is_none(), "{w}x{h}: rising, distinct: {bad:?}");
            assert!(*px.last().unwrap() < w * h);
        }
        // 1024×1024: 64 strips of 16 rows, 64 cells of 16 columns each, so
        // every 128×128 block holds 64 pixels; 64 rows read, and the
        // columns all over (a stride of 256 in raster order gave 4).
        let px = lattice_sample(1024, 1024, 4096);
        let mut rows: Vec<usize> = px.iter().map(|p| p / 1024).collect();
        rows.dedup();
        assert_eq!(rows.len(), 64);
        let mut cols: Vec<usize> = px.iter().map(|p| p % 1024).collect();
        cols.sort_unstable();
        cols.dedup();
        assert!(cols.len() > 900, "{} columns", cols.len());
        let mut blocks = [0usize; 64];
        for p in &px {
            blocks[(p / 1024 / 128) * 8 + (p % 1024) / 128] += 1;
        }
        assert!(blocks.iter().all(|&b| b == 64), "{blocks:?}");
    }

    #[test]
    fn a_pfm_sample_read_by_rows_is_the_bands_pixels() {
        // Negative values (clamped to 0 like a band's) and one image read
        // whole as another size would be refused: the same values.
        let dir = tempfile::tempdir().unwrap();
        let (n, w, h) = (5, 90, 70);
        let mut lp = format!("{n}\n");
        for i in 0..n {
            let mut img = RgbImage::new(w, h);
            for (k, v) in img.pixels.iter_mut().enumerate() {
                *v = ((i * 31 + k * 7) % 97) as f32 / 50.0 - 0.3;
            }
            write_rgb(
                &dir.path().join(format!("i{i}.pfm")),
                &img,
                &WriteOptions::default(),
            )
            .unwrap();
            let a = i as f64;
            lp.push_str(&format!("i{i}.pfm {} {} 1\n", a.cos() * 0.3, a.sin() * 0.3));
        }
        std::fs::write(dir.path().join("set.lp"), lp).unwrap();
        let ds = Dataset::open(dir.path(), OpenOptions::default()).unwrap();
        let sample = ds.pixel_sample(500, 1 << 30, &Silent).unwrap();
        let picked = lattice_sample(w, h, 500);
        assert!(picked.len() < w * h);
        assert_eq!(sample.width, picked.len());
        let whole = ds.read_band(0, h, 1, &Silent).unwrap();
        let got = sample.in_memory.unwrap();
        for (img, all) in got.iter().zip(&whole.images) {
            let want: Vec<f32> = picked
                .iter()
                .flat_map(|&p| all[3 * p..3 * p + 3].iter().copied())
                .collect();
            assert_eq!(**img, want);
        }
        assert!(got.iter().flat_map(|i| i.iter()).any(|&v| v == 0.0));
        // The same pixels gathered straight from the files, as from a band,
        // negative values counted.
        let direct = ds.gather_pixels(&picked, &Silent).unwrap().unwrap();
        let mut banded = Band::gathering(n);
        banded.append_pixels(&whole, &picked);
        assert_eq!(direct.images, banded.images);
        assert_eq!(direct.width, picked.len());
        let negatives = (0..n)
            .map(|i| ds.read_image(i).unwrap().pixels)
            .map(|px| {
                picked
                    .iter()
                    .flat_map(|&p| &px[3 * p..3 * p + 3])
                    .filter(|v| **v < 0.0)
                    .count()
            })
            .sum::<usize>();
        assert!(negatives > 0);
        assert_eq!(direct.negative_clamped, negatives);
        // A value that is not finite in a sampled row names its file.
        let mut img = RgbImage::new(w, h);
        img.pixels[3 * picked[7] + 1] = f32::NAN;
        write_rgb(&dir.path().join("i2.pfm"), &img, &WriteOptions::default()).unwrap();
        let err = ds
            .pixel_sample(500, 1 << 30, &Silent)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("i2.pfm") && err.contains("not finite"),
            "{err}"
        );
        let err = ds.gather_pixels(&picked, &Silent).unwrap_err().to_string();
        let (x, y) = (picked[7] % w, picked[7] / w);
        assert!(
            err.contains("i2.pfm") && err.contains(&format!("pixel ({x}, {y}) channel G")),
            "{err}"
        );
    }

    #[test]
    fn images_staged_in_pieces_of_rows_give_the_same_bands() {
        // Images of more rows than one piece of the 8-bit decoder's
        // conversion: each piece lands at its own rows of its own image.
        let dir = tempfile::tempdir().unwrap();
        let ds = write_patterned_set(dir.path(), 6, 1500, 1000, "png");
        // Two bands, and room to decode an image whole for the comparison.
        let budget = 80 << 20;
        let staged = ds.staged(budget, &Silent).unwrap();
        assert!(staged.staged.is_some());
        let plan = ds.band_plan(budget).unwrap();
        assert!(ds.bands(&plan).len() > 1);
        // From codes: exactly the bands of decoding again.
        assert_same_bands(&ds, &staged, &plan, 0.0);
    }

    /// Every band of `staged` within `tol` (relative) of `ds`'s own.
    fn assert_same_bands(ds: &Dataset, staged: &Dataset, plan: &BandPlan, tol: f32) {
        for (y0, rows) in ds.bands(plan) {
            let a = ds.read_band(y0, rows, 1, &Silent).unwrap();
            let b = staged.read_band(y0, rows, 1, &Silent).unwrap();
            for (x, y) in a.images.iter().zip(&b.images) {
                assert!(
                    x.iter()
                        .zip(y)
                        .all(|(p, q)| (p - q).abs() <= tol * p.max(1e-3))
                );
            }
        }
    }

    #[test]
    fn a_16_bit_picture_among_8_bit_ones_stages_them_all_as_f16() {
        let dir = tempfile::tempdir().unwrap();
        let (n, w, h) = (6, 16, 12);
        write_patterned_set(dir.path(), n, w, h, "png");
        // The third picture again, 16-bit (same name, same values).
        let img = imageio::read_rgb(&dir.path().join("img2.png"), Encoding::Srgb).unwrap();
        imageio::write_png16(&dir.path().join("img2.png"), &img, &WriteOptions::default()).unwrap();
        let ds = Dataset::open(dir.path(), OpenOptions::default()).unwrap();
        let budget = 2 * (w * h * DECODE_BYTES_PER_PIXEL) + n * w * 12;
        let staged = ds.staged(budget, &Silent).unwrap();
        let (store, _) = staged.staged.as_ref().expect("staged");
        assert!(!store.holds_codes());
        let plan = ds.band_plan(budget).unwrap();
        assert_same_bands(&ds, &staged, &plan, 1e-3);
    }

    #[test]
    fn staged_images_give_the_same_bands_as_decoding_again() {
        for ext in ["png", "jpg", "png16", "exr", "pfm"] {
            let dir = tempfile::tempdir().unwrap();
            let (n, w, h) = (6, 16, 12);
            let ds = write_patterned_set(dir.path(), n, w, h, ext);
            // A budget of a few rows a band: the images are staged, except
            // PFM (whose rows are read as they are) and when all fits.
            let budget = 2 * (w * h * DECODE_BYTES_PER_PIXEL) + n * w * 12;
            let plan = ds.band_plan(budget).unwrap();
            assert!(plan.rows < h, "{ext}: {plan:?}");
            let staged = ds.staged(budget, &Silent).unwrap();
            assert_eq!(staged.staged.is_some(), ext != "pfm", "{ext}");
            assert!(ds.staged(1 << 30, &Silent).unwrap().staged.is_none());
            // 8-bit pictures keep their codes; a 16-bit one sends the
            // staging to f16.
            let codes = staged.staged.as_ref().is_some_and(|(s, _)| s.holds_codes());
            assert_eq!(codes, ext == "png" || ext == "jpg", "{ext}");
            if let Some((store, _)) = &staged.staged {
                let bytes = if codes {
                    1
                } else if ext == "png16" {
                    2
                } else {
                    4
                };
                assert_eq!(store.image_bytes(), w * h * 3 * bytes, "{ext}");
            }
            // Every band as decoding gives it (exactly from codes; f16 for
            // 16-bit images, far within a code step), read linear or
            // encoded, and a subset keeps each light's image.
            let tol = if ext == "png16" { 1e-3 } else { 0.0 };
            for (y0, rows) in ds.bands(&plan) {
                let a = ds.read_band(y0, rows, 1, &Silent).unwrap();
                let b = staged.read_band(y0, rows, 2, &Silent).unwrap();
                for (x, y) in a.images.iter().zip(&b.images) {
                    assert!(
                        x.iter()
                            .zip(y)
                            .all(|(p, q)| (p - q).abs() <= tol * p.max(1e-3))
                    );
                }
                let mut encoded = b.clone();
                encoded
                    .images
                    .iter_mut()
                    .for_each(|img| crate::color::encode_extended_in_place(img));
                for read in [&ds, &staged] {
                    let got = read.read_band_as(y0, rows, 2, true, &Silent).unwrap();
                    let want = if std::ptr::eq(read, &ds) {
                        let mut a = a.clone();
                        a.images
                            .iter_mut()
                            .for_each(|img| crate::color::encode_extended_in_place(img));
                        a
                    } else {
                        encoded.clone()
                    };
                    assert_eq!(got.images, want.images, "{ext}: encoded band");
                }
            }
            // Pixels gathered straight from the staged file (or the PFM
            // files) are those the staged bands hold.
            let px: Vec<usize> = (0..w * h).filter(|p| p % 5 < 2).collect();
            let mut banded = Band::gathering(n);
            for (y0, rows) in staged.bands(&plan) {
                let band = staged.read_band(y0, rows, 1, &Silent).unwrap();
                let lo = y0 * w;
                let own: Vec<usize> = px
                    .iter()
                    .filter(|&&p| p >= lo && p < lo + rows * w)
                    .map(|&p| p - lo)
                    .collect();
                banded.append_pixels(&band, &own);
            }
            let direct = staged.gather_pixels(&px, &Silent).unwrap().unwrap();
            assert_eq!(direct.images, banded.images, "{ext}");
            if ext != "pfm" {
                assert!(ds.gather_pixels(&px, &Silent).unwrap().is_none());
            }
            // The cross-validation sample reads the same pixels.
            let (a, b) = (
                ds.pixel_sample(50, budget, &Silent).unwrap(),
                staged.pixel_sample(50, budget, &Silent).unwrap(),
            );
            for (x, y) in a.in_memory.unwrap().iter().zip(b.in_memory.unwrap().iter()) {
                assert_eq!(x.len(), y.len());
                assert!(
                    x.iter()
                        .zip(y.iter())
                        .all(|(p, q)| (p - q).abs() <= tol * p.max(1e-3))
                );
            }
            let sub = staged.subset(&[2, 0]).unwrap();
            let a = ds
                .subset(&[2, 0])
                .unwrap()
                .read_band(3, 2, 1, &Silent)
                .unwrap();
            let b = sub.read_band(3, 2, 1, &Silent).unwrap();
            for (x, y) in a.images.iter().zip(&b.images) {
                assert!(
                    x.iter()
                        .zip(y)
                        .all(|(p, q)| (p - q).abs() <= tol * p.max(1e-3))
                );
            }
        }
    }
}
