//! Bands of rows: the memory budget, the bands planned within it
//! ([`Dataset::band_plan`]), reading a band of every image
//! ([`Dataset::read_band`]) and the [`Band`] itself (its pixels picked or
//! gathered).

use super::*;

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

impl Dataset {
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::dataset::tests::write_set;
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
}
