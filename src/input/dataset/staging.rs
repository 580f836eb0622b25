//! Staging: a dataset's images decoded once into an unnamed temporary file
//! ([`StagedImages`], made by [`Dataset::staged`]): 8-bit codes, f16 or f32
//! a value, read back by rows (the bands) or by pixels (the samples).

use super::*;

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

/// How a stage file holds a value ([`Dataset::stage_values`]): the public
/// name of [`StagedImages`]' storage, for stages that several processes
/// fill ([`Dataset::stage_images_into`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StageValues {
    /// 8-bit codes, 1 byte a value.
    Codes,
    /// f16 of the linear value (16-bit pictures).
    Half,
    /// f32 of the linear value (float pictures).
    Float,
}

impl StageValues {
    /// Bytes a value.
    pub fn bytes(self) -> usize {
        match self {
            StageValues::Codes => 1,
            StageValues::Half => 2,
            StageValues::Float => 4,
        }
    }

    /// The name (`codes`, `f16`, `f32`).
    pub fn name(self) -> &'static str {
        match self {
            StageValues::Codes => "codes",
            StageValues::Half => "f16",
            StageValues::Float => "f32",
        }
    }

    /// The storage a name gives ([`StageValues::name`]).
    pub fn from_name(name: &str) -> Option<StageValues> {
        [StageValues::Codes, StageValues::Half, StageValues::Float]
            .into_iter()
            .find(|v| v.name() == name)
    }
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
    /// The stage of `ds`'s images in `file`, as `values`.
    fn over(file: std::fs::File, ds: &Dataset, values: StageValues) -> StagedImages {
        StagedImages {
            file: std::sync::Mutex::new(file),
            width: ds.width,
            height: ds.height,
            values: match values {
                StageValues::Codes => Stored::code(ds.integer_encoding),
                StageValues::Half => Stored::Half,
                StageValues::Float => Stored::Float,
            },
        }
    }

    /// Writes `bytes` at byte `offset` of the file: the write's own
    /// result, within an error only where the file's lock was poisoned.
    fn write_at(&self, offset: u64, bytes: &[u8]) -> Result<std::io::Result<()>> {
        use std::io::{Seek, SeekFrom, Write};
        let mut f = self
            .file
            .lock()
            .map_err(|_| Error::Invalid("the staged images' file lock was poisoned".into()))?;
        Ok(f.seek(SeekFrom::Start(offset))
            .and_then(|_| f.write_all(bytes)))
    }

    /// The file's writes flushed to its disk (a stage other processes read).
    fn sync(&self) -> std::io::Result<()> {
        match self.file.lock() {
            Ok(f) => f.sync_data(),
            Err(_) => Err(std::io::Error::other(
                "the staged images' file lock was poisoned",
            )),
        }
    }

    /// Whether 8-bit codes are stored (bands read encoded straight from
    /// them).
    pub(super) fn holds_codes(&self) -> bool {
        matches!(self.values, Stored::Code { .. })
    }

    fn image_bytes(&self) -> usize {
        self.width * self.height * 3 * self.values.bytes()
    }

    /// Pixels `pixels` (row-major indices) of stored image `slot`, RGB, as f32.
    pub(super) fn read_pixels(&self, slot: usize, pixels: &[usize]) -> Result<Vec<f32>> {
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
    pub(super) fn gather_pixels(&self, slot: usize, pixels: &[usize]) -> Result<Vec<f32>> {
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
    pub(super) fn read_rows(
        &self,
        slot: usize,
        y0: usize,
        rows: usize,
        encoded: bool,
    ) -> Result<Vec<f32>> {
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

/// Bytes a pixel that staging one 8/16-bit image may hold at once
/// ([`Dataset::staged`]): the decoder's buffer, up to 8 bytes for 16-bit
/// RGBA, converted a piece of rows at a time.
pub const STAGING_BYTES_PER_PIXEL: usize = 8;

impl Dataset {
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
        let Some(first) = self.stage_values(budget_bytes) else {
            return Ok(self.clone());
        };
        let decoders = self.stage_decoders(budget_bytes)?;
        let all: Vec<usize> = (0..self.len()).collect();
        let mut values = first;
        let store = loop {
            let store = StagedImages::over(
                tempfile::tempfile().map_err(|e| {
                    Error::Invalid(format!(
                        "cannot create a temporary file for the decoded images in {}: {e}; \
                         set TMPDIR to a folder on a disk with room",
                        escaped(&std::env::temp_dir())
                    ))
                })?,
                self,
                values,
            );
            progress.begin("decoding images once", self.len() as u64);
            let whole = self.stage_into(&store, &all, decoders, progress)?;
            progress.end();
            if whole || values != StageValues::Codes {
                break store;
            }
            // A picture that is not 8-bit (a 16-bit PNG or TIFF) sends the
            // whole staging to f16.
            values = StageValues::Half;
        };
        Ok(Dataset {
            staged: Some((std::sync::Arc::new(store), all)),
            ..self.clone()
        })
    }

    /// What [`Dataset::staged`] would first stage the images as within
    /// `budget_bytes`: 8-bit codes (then f16 if an image is not 8-bit) or
    /// f32; `None` when it reads them as they are (in memory or staged
    /// already, all PFM, or one band).
    pub fn stage_values(&self, budget_bytes: usize) -> Option<StageValues> {
        let pfm = self.formats.iter().all(|&f| f == Format::Pfm);
        let px = self.width.saturating_mul(self.height);
        let one_band = self
            .len()
            .saturating_mul(px)
            .saturating_mul(3 * std::mem::size_of::<f32>())
            <= budget_bytes;
        if self.in_memory.is_some() || self.staged.is_some() || pfm || one_band {
            return None;
        }
        Some(if self.integer_images() {
            StageValues::Codes
        } else {
            StageValues::Float
        })
    }

    /// The images decoded at once within `budget_bytes` when staging: each
    /// 8/16-bit image holds [`STAGING_BYTES_PER_PIXEL`] a pixel (staged a
    /// piece of rows at a time), a float one is decoded whole; an image that
    /// needs more than the budget is an error saying what budget would do.
    fn stage_decoders(&self, budget_bytes: usize) -> Result<usize> {
        let px = self.width.saturating_mul(self.height);
        let decode = px
            .saturating_mul(if self.integer_images() {
                STAGING_BYTES_PER_PIXEL
            } else {
                DECODE_BYTES_PER_PIXEL
            })
            .max(1);
        if decode > budget_bytes {
            return Err(self.too_big_to_decode(decode, budget_bytes, 1));
        }
        Ok((budget_bytes / decode).clamp(1, rayon::current_num_threads().max(1)))
    }

    /// Bytes of a stage file of every image as `values`: the images, then
    /// a byte an image, 1 once that image is in the file
    /// ([`Dataset::stage_images_into`] sets it, [`Dataset::with_stage`]
    /// checks it).
    pub fn stage_file_bytes(&self, values: StageValues) -> u64 {
        self.stage_images_bytes(values) + self.len() as u64
    }

    /// Bytes of the images in a stage file (where the marks begin).
    fn stage_images_bytes(&self, values: StageValues) -> u64 {
        (self.width as u64) * (self.height as u64) * 3 * values.bytes() as u64 * self.len() as u64
    }

    /// Decodes images `indices` (of this dataset's lights) into the stage
    /// file `path`, each at its own place, so that several processes (the
    /// machines of a cluster, on a shared file system) can stage one
    /// dataset's images between them: the file is made at its whole length
    /// ([`Dataset::stage_file_bytes`]) when missing or short, and never
    /// truncated. `Ok(false)` when `values` is [`StageValues::Codes`] and an
    /// image is not 8-bit: stage every image again as [`StageValues::Half`],
    /// into a new file. [`Dataset::with_stage`] reads the file once every
    /// image is in it.
    pub fn stage_images_into(
        &self,
        path: &Path,
        values: StageValues,
        indices: &[usize],
        budget_bytes: usize,
        progress: &dyn Progress,
    ) -> Result<bool> {
        if let Some(&bad) = indices.iter().find(|&&i| i >= self.len()) {
            return Err(Error::Invalid(format!(
                "image {bad} of a dataset of {} lights: give indices 0 to {}",
                self.len(),
                self.len().saturating_sub(1)
            )));
        }
        self.check_stage_values(values)?;
        let decoders = self.stage_decoders(budget_bytes)?;
        // A stage is written in place (its parts side by side, no temporary
        // file), so only a new file or one this stage already sized is
        // taken: never another file's bytes, nor a device or a pipe.
        if let Ok(meta) = std::fs::metadata(path)
            && !meta.is_file()
        {
            return Err(Error::Invalid(format!(
                "stage {} is not a plain file: give a new file's name",
                escaped(path)
            )));
        }
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .map_err(|e| Error::io(path, e))?;
        let len = self.stage_file_bytes(values);
        let had = file.metadata().map_err(|e| Error::io(path, e))?.len();
        if had != 0 && had != len {
            return Err(Error::Invalid(format!(
                "{} holds {had} bytes, not a stage of these {} {}×{} images as {} ({len} bytes): \
                 it is left as it is; give a new file's name for the stage",
                escaped(path),
                self.len(),
                self.width,
                self.height,
                values.name()
            )));
        }
        if had < len {
            file.set_len(len).map_err(|e| Error::io(path, e))?;
        }
        let store = StagedImages::over(file, self, values);
        progress.begin("decoding images once", indices.len() as u64);
        let whole = self.stage_into(&store, indices, decoders, progress)?;
        progress.end();
        store.sync().map_err(|e| Error::io(path, e))?;
        if whole {
            // The images' marks only once their bytes are on the disk: a
            // stage read before every part has ended is refused, not read
            // as zeros.
            let marks = self.stage_images_bytes(values);
            for &i in indices {
                store
                    .write_at(marks + i as u64, &[1])?
                    .map_err(|e| Error::io(path, e))?;
            }
            store.sync().map_err(|e| Error::io(path, e))?;
        }
        Ok(whole)
    }

    /// Refuses 8-bit codes for float images (what a stage of them cannot
    /// hold).
    fn check_stage_values(&self, values: StageValues) -> Result<()> {
        if values == StageValues::Codes && !self.integer_images() {
            return Err(Error::Invalid(
                "float images cannot be staged as 8-bit codes: stage them as f32".into(),
            ));
        }
        Ok(())
    }

    /// The dataset reading its images from the stage file `path` that
    /// [`Dataset::stage_images_into`] filled with every image as `values`
    /// (instead of decoding them): the file's length and every image's mark
    /// are checked, not the images' values.
    pub fn with_stage(&self, path: &Path, values: StageValues) -> Result<Dataset> {
        self.check_stage_values(values)?;
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
        let want = self.stage_file_bytes(values);
        if len != want {
            return Err(Error::Invalid(format!(
                "stage file {} holds {len} bytes, not the {want} of {} {}×{} images as {}: \
                 stage the dataset again",
                escaped(path),
                self.len(),
                self.width,
                self.height,
                values.name()
            )));
        }
        let mut marks = vec![0u8; self.len()];
        crate::files::read_at(&file, self.stage_images_bytes(values), &mut marks)
            .map_err(|e| Error::io(path, e))?;
        let missing: Vec<usize> = (0..self.len()).filter(|&i| marks[i] != 1).collect();
        if let Some(first) = missing.first() {
            return Err(Error::Invalid(format!(
                "stage file {} does not hold every image yet: {} of {} missing (the first: \
                 image {first}, from 0): let every stage part end first, or stage them again",
                escaped(path),
                missing.len(),
                self.len()
            )));
        }
        let all: Vec<usize> = (0..self.len()).collect();
        Ok(Dataset {
            staged: Some((
                std::sync::Arc::new(StagedImages::over(file, self, values)),
                all,
            )),
            ..self.clone()
        })
    }

    /// Decodes images `indices` into `store` (each at its own place),
    /// `decoders` at a time; `Ok(false)` when `store` keeps 8-bit codes and
    /// an image is not 8-bit (the store is then incomplete).
    fn stage_into(
        &self,
        store: &StagedImages,
        indices: &[usize],
        decoders: usize,
        progress: &dyn Progress,
    ) -> Result<bool> {
        let total = store.image_bytes() as f64 * indices.len() as f64;
        let value_bytes = store.values.bytes();
        let write = |i: usize, y0: usize, bytes: &[u8]| -> Result<()> {
            let at = i * store.image_bytes() + y0 * self.width * 3 * value_bytes;
            store.write_at(at as u64, bytes)?.map_err(|e| {
                Error::Invalid(format!(
                    "cannot write the decoded images ({:.1} GB) to a temporary file \
                     in {}: {e}; set TMPDIR to a folder on a disk with room, or \
                     raise --memory so that the images fit in memory",
                    total / 1e9,
                    escaped(&std::env::temp_dir())
                ))
            })
        };
        // `decoders` workers take the images in order, each the next one
        // when it is done with its own (in groups of `decoders` with a wait
        // after each, a worker idled until the slower image of its group was
        // done: on a 4000×3000 × 49 JPEG dome the stage took 2.24 s against
        // 1.80, means of eight turns). The error returned is the first image's
        // in order that failed: every image before it was taken, and each
        // taken is finished.
        let next = std::sync::atomic::AtomicUsize::new(0);
        let stop = std::sync::atomic::AtomicBool::new(false);
        // (image, its outcome) of the images that failed or were not whole.
        let ended: std::sync::Mutex<Vec<(usize, Result<bool>)>> = Default::default();
        let decode = |i: usize| -> Result<bool> {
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
        };
        use std::sync::atomic::Ordering::{Relaxed, SeqCst};
        rayon::scope(|scope| {
            for _ in 0..decoders.clamp(1, indices.len().max(1)) {
                scope.spawn(|_| {
                    while !stop.load(SeqCst) {
                        let outcome = match progress.checkpoint() {
                            Err(e) => (usize::MAX, Err(e)),
                            Ok(()) => {
                                let Some(&i) = indices.get(next.fetch_add(1, Relaxed)) else {
                                    break;
                                };
                                match decode(i) {
                                    Ok(true) => continue,
                                    other => (i, other),
                                }
                            }
                        };
                        stop.store(true, SeqCst);
                        if let Ok(mut ended) = ended.lock() {
                            ended.push(outcome);
                        }
                    }
                });
            }
        });
        let ended = ended
            .into_inner()
            .map_err(|_| Error::Invalid("an image decoder failed".into()))?;
        if let Some((_, first)) = ended.into_iter().min_by_key(|(i, _)| *i) {
            return first;
        }
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::dataset::staged_tests::write_patterned_set;
    use crate::input::imageio::WriteOptions;
    use crate::progress::Silent;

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
