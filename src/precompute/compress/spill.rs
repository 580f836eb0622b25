//! Pass 2's coefficients of an 8-bit model read in bands, spilled to a
//! temporary file until the whole image's ranges are known.

use super::*;

/// Pass 2's f32 coefficients of an 8-bit model read in bands: held in a
/// temporary file (in `TMPDIR`, removed when dropped) with the range of
/// every cluster's components, until the whole image's ranges give the
/// codes' scales. Memory: one band's values, then the codes.
pub(super) struct CoefficientSpill {
    pub(super) file: std::fs::File,
    /// Values a pixel (sets × P).
    pub(super) per_pixel: usize,
    pub(super) p: usize,
    /// Per cluster and component, the least and greatest value so far.
    pub(super) lo: Vec<f32>,
    pub(super) hi: Vec<f32>,
    /// The first value that was not finite.
    pub(super) not_finite: Option<usize>,
}

/// Bytes of f32 values read back at a time when encoding.
pub(super) const SPILL_READ_BYTES: usize = 32 << 20;

impl CoefficientSpill {
    pub(super) fn new(per_pixel: usize, p: usize) -> Result<Self> {
        let file = tempfile::tempfile().map_err(|e| {
            Error::Invalid(format!(
                "cannot make a temporary file for the coefficients in {} ({e}): \
                 set TMPDIR to a folder with room for 4 bytes × {per_pixel} a pixel",
                std::env::temp_dir().display()
            ))
        })?;
        Ok(CoefficientSpill {
            file,
            per_pixel,
            p,
            lo: Vec::new(),
            hi: Vec::new(),
            not_finite: None,
        })
    }

    pub(super) fn io(e: std::io::Error) -> Error {
        Error::Invalid(format!(
            "the coefficients' temporary file in {}: {e} (set TMPDIR to a folder with room)",
            std::env::temp_dir().display()
        ))
    }

    /// Stores the values of the pixels from `first_pixel` on, whose
    /// clusters are `clusters` (empty: all 0).
    pub(super) fn put(
        &mut self,
        first_pixel: usize,
        values: &[f32],
        clusters: &[u16],
    ) -> Result<()> {
        use std::io::{Seek, SeekFrom, Write};
        if self.not_finite.is_none()
            && let Some(i) = values.iter().position(|v| !v.is_finite())
        {
            self.not_finite = Some(first_pixel * self.per_pixel + i);
        }
        let groups = clusters.iter().map(|&c| c as usize + 1).max().unwrap_or(1) * self.p;
        if self.lo.len() < groups {
            self.lo.resize(groups, f32::INFINITY);
            self.hi.resize(groups, f32::NEG_INFINITY);
        }
        let sets = self.per_pixel / self.p;
        crate::model::widen_ranges(values, self.p, sets, clusters, &mut self.lo, &mut self.hi);
        self.file
            .seek(SeekFrom::Start((first_pixel * self.per_pixel * 4) as u64))
            .map_err(Self::io)?;
        self.file
            .write_all(bytemuck::cast_slice(values))
            .map_err(Self::io)
    }

    /// The ranges of `k` clusters.
    pub(super) fn ranges(&self, k: usize) -> (Vec<f32>, Vec<f32>) {
        let mut lo = self.lo.clone();
        let mut hi = self.hi.clone();
        lo.resize(k * self.p, f32::INFINITY);
        hi.resize(k * self.p, f32::NEG_INFINITY);
        (lo, hi)
    }

    /// Reads the `len` values back in pieces of whole pixels, handing each
    /// piece and its first pixel to `f`.
    pub(super) fn read_back(&mut self, len: usize, mut f: impl FnMut(usize, &[f32])) -> Result<()> {
        use std::io::{Read, Seek, SeekFrom};
        self.file.seek(SeekFrom::Start(0)).map_err(Self::io)?;
        let step = (SPILL_READ_BYTES / 4 / self.per_pixel).max(1) * self.per_pixel;
        let mut piece = vec![0.0f32; step.min(len)];
        let mut done = 0;
        while done < len {
            let n = step.min(len - done);
            self.file
                .read_exact(bytemuck::cast_slice_mut(&mut piece[..n]))
                .map_err(Self::io)?;
            f(done / self.per_pixel, &piece[..n]);
            done += n;
        }
        Ok(())
    }

    /// The 8-bit codes of all `len` values, with the scales of `lo`..`hi`.
    pub(super) fn encode(
        mut self,
        len: usize,
        clusters: &[u16],
        lo: &[f32],
        hi: &[f32],
        uniform: Option<f64>,
    ) -> Result<Coefficients> {
        let (scale, offset) = if let Some(fineness) = uniform {
            crate::model::uniform_parameters(
                lo,
                hi,
                crate::model::plane_coding::CODE_LEVELS,
                fineness,
            )
        } else {
            crate::model::u8_parameters(lo, hi)
        };
        let mut codes: Vec<u8> = zeroed(len, "the coefficients")?;
        let (p, per_pixel) = (self.p, self.per_pixel);
        self.read_back(len, |px, values| {
            let out = &mut codes[px * per_pixel..px * per_pixel + values.len()];
            out.par_chunks_mut(CHUNK * per_pixel)
                .zip(values.par_chunks(CHUNK * per_pixel))
                .enumerate()
                .for_each(|(ci, (out, values))| {
                    let first = px + ci * CHUNK;
                    let own = if clusters.is_empty() {
                        &[][..]
                    } else {
                        &clusters[first..first + values.len() / per_pixel]
                    };
                    crate::model::encode_u8(values, p, per_pixel / p, own, &scale, &offset, out);
                });
        })?;
        Ok(Coefficients::U8 {
            codes,
            scale,
            offset,
        })
    }

    /// All `len` values (for a range too wide for 8-bit codes).
    pub(super) fn into_f32(mut self, len: usize) -> Result<Vec<f32>> {
        let mut all: Vec<f32> = zeroed(len, "the coefficients")?;
        let per_pixel = self.per_pixel;
        self.read_back(len, |px, values| {
            all[px * per_pixel..px * per_pixel + values.len()].copy_from_slice(values)
        })?;
        Ok(all)
    }
}
