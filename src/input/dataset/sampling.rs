//! Pixel samples: a lattice of pixels spread over the image
//! ([`lattice_sample`], drawn by [`splitmix64`], which compress's own
//! fixed draws use too), a sample held as a dataset
//! ([`Dataset::pixel_sample`]) and pixels gathered straight from the files
//! ([`Dataset::gather_pixels`]).

use super::*;

impl Dataset {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::imageio::{WriteOptions, write_rgb};
    use crate::progress::Silent;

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
}
