//! Pass 2's coefficients of an 8-bit model read in bands, spilled to a
//! temporary file until the whole image's ranges are known.

use super::*;

/// Pass 2's f32 coefficients of an 8-bit model read in bands: held in a
/// temporary file (in `TMPDIR`, removed when dropped) with the range of
/// every cluster's components, until the whole image's ranges give the
/// codes' scales. Memory: two bands' values (one being written while the
/// next is made), then the codes.
///
/// A band's values are scanned and written by a thread of their own while
/// pass 2 projects the next band: the write is the kernel's work of giving
/// the file fresh pages (3.8 s of a 12 Mpx dome's 11.9 s projection when
/// it was done in line, both cores waiting on one).
pub(super) struct CoefficientSpill {
    file: SpillStorage,
    /// Values a pixel (sets × P).
    per_pixel: usize,
    p: usize,
    /// Per cluster and component, the least and greatest value so far.
    lo: Vec<f32>,
    hi: Vec<f32>,
    /// The first value that was not finite.
    not_finite: Option<usize>,
    /// The writing thread, while bands are put.
    writer: Option<SpillWriter>,
}

/// Where a spill's values lie: its own temporary file, or the row tiles'
/// files that made them ([`CoefficientSpill::over_tiles`]).
enum SpillStorage {
    Own(std::fs::File),
    Tiles(Vec<SpillSegment>),
}

/// A row tile's values as part of a spill: values `first ..
/// first + len` (of all the image's) at byte `offset` of `file`.
pub(super) struct SpillSegment {
    pub file: std::fs::File,
    pub first: usize,
    pub len: usize,
    pub offset: u64,
}

/// The thread that scans and writes the bands [`CoefficientSpill::put`]
/// hands it, and the buffers it hands back.
struct SpillWriter {
    bands: std::sync::mpsc::SyncSender<SpillBand>,
    spare: std::sync::mpsc::Receiver<Vec<f32>>,
    thread: std::thread::JoinHandle<std::io::Result<SpillScan>>,
}

/// One band's values for the writer: its first pixel and its clusters.
struct SpillBand {
    first_pixel: usize,
    values: Vec<f32>,
    clusters: Vec<u16>,
}

/// What the writer found in the values: their ranges and the first that
/// was not finite.
#[derive(Debug, Default, Clone, PartialEq)]
pub(super) struct SpillScan {
    pub lo: Vec<f32>,
    pub hi: Vec<f32>,
    pub not_finite: Option<usize>,
}

/// Bytes of f32 values read back at a time when encoding, by all threads.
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
        let mut written = file.try_clone().map_err(Self::io)?;
        // A rendezvous channel: a band is handed over when the previous one
        // is written, so two bands' values exist at most.
        let (bands, received) = std::sync::mpsc::sync_channel::<SpillBand>(0);
        let (give_back, spare) = std::sync::mpsc::channel();
        let thread = std::thread::Builder::new()
            .name("coefficient spill".into())
            .spawn(move || {
                use std::io::{Seek, SeekFrom, Write};
                let mut scan = SpillScan::default();
                for band in received {
                    scan.take(band.first_pixel, &band.values, &band.clusters, per_pixel, p);
                    written.seek(SeekFrom::Start((band.first_pixel * per_pixel * 4) as u64))?;
                    written.write_all(bytemuck::cast_slice(&band.values))?;
                    // The caller may have stopped (an error): no one to take it.
                    let _ = give_back.send(band.values);
                }
                Ok(scan)
            })
            .map_err(Self::io)?;
        Ok(CoefficientSpill {
            file: SpillStorage::Own(file),
            per_pixel,
            p,
            lo: Vec::new(),
            hi: Vec::new(),
            not_finite: None,
            writer: Some(SpillWriter {
                bands,
                spare,
                thread,
            }),
        })
    }

    /// The values the row tiles `segments` hold (covering every value in
    /// order), with their ranges and first value not finite merged from
    /// the tiles' `scans`: read in place, not copied.
    pub(super) fn over_tiles(
        per_pixel: usize,
        p: usize,
        segments: Vec<SpillSegment>,
        scans: &[SpillScan],
    ) -> Self {
        let groups = scans.iter().map(|s| s.lo.len()).max().unwrap_or(0);
        let mut lo = vec![f32::INFINITY; groups];
        let mut hi = vec![f32::NEG_INFINITY; groups];
        for s in scans {
            lo.iter_mut().zip(&s.lo).for_each(|(a, &b)| *a = a.min(b));
            hi.iter_mut().zip(&s.hi).for_each(|(a, &b)| *a = a.max(b));
        }
        CoefficientSpill {
            file: SpillStorage::Tiles(segments),
            per_pixel,
            p,
            lo,
            hi,
            not_finite: scans.iter().filter_map(|s| s.not_finite).min(),
            writer: None,
        }
    }

    pub(super) fn io(e: std::io::Error) -> Error {
        Error::Invalid(format!(
            "the coefficients' temporary file in {}: {e} (set TMPDIR to a folder with room)",
            std::env::temp_dir().display()
        ))
    }

    /// Hands the values of the pixels from `first_pixel` on, whose clusters
    /// are `clusters` (empty: all 0), to the writer; `values` is left with
    /// a buffer to fill next (a written band's, or empty).
    pub(super) fn put(
        &mut self,
        first_pixel: usize,
        values: &mut Vec<f32>,
        clusters: Vec<u16>,
    ) -> Result<()> {
        let Some(writer) = &self.writer else {
            return Err(Error::Invalid(
                "the coefficients' temporary file is closed".into(),
            ));
        };
        let band = SpillBand {
            first_pixel,
            values: std::mem::take(values),
            clusters,
        };
        if writer.bands.send(band).is_err() {
            // The writer stopped on an error: that error.
            self.finish()?;
            return Err(Error::Invalid("the coefficients' writer stopped".into()));
        }
        if let Ok(spare) = writer.spare.try_recv() {
            *values = spare;
        }
        Ok(())
    }

    /// Waits for the writer to write every band put, taking its ranges.
    fn finish(&mut self) -> Result<()> {
        let Some(writer) = self.writer.take() else {
            return Ok(());
        };
        drop(writer.bands);
        let scan = writer
            .thread
            .join()
            .map_err(|_| Error::Invalid("the coefficients' writer failed".into()))?
            .map_err(Self::io)?;
        self.lo = scan.lo;
        self.hi = scan.hi;
        self.not_finite = scan.not_finite;
        Ok(())
    }

    /// Every band written, the first value that was not finite (its index
    /// among all the values).
    pub(super) fn first_not_finite(&mut self) -> Result<Option<usize>> {
        self.finish()?;
        Ok(self.not_finite)
    }

    /// The ranges of `k` clusters, every band written first.
    pub(super) fn ranges(&mut self, k: usize) -> Result<(Vec<f32>, Vec<f32>)> {
        self.finish()?;
        let mut lo = self.lo.clone();
        let mut hi = self.hi.clone();
        lo.resize(k * self.p, f32::INFINITY);
        hi.resize(k * self.p, f32::NEG_INFINITY);
        Ok((lo, hi))
    }

    /// Values a thread reads back at a time: whole pixels, about
    /// [`SPILL_READ_BYTES`] over the threads (so that the pieces read at
    /// once hold that much, whatever the core count).
    fn piece_values(&self) -> usize {
        let bytes = SPILL_READ_BYTES / rayon::current_num_threads().max(1);
        (bytes / 4 / self.per_pixel).max(1) * self.per_pixel
    }

    /// Reads the values from value `first` on into `out` (once
    /// [`finish`](Self::finish) has had every band written). Pieces are read
    /// by several threads at once, each at its own offset (read in line, one
    /// piece after another, the file's 1.4 GB of a 12 Mpx dome kept a core
    /// waiting).
    fn read_at(file: &SpillStorage, first: usize, out: &mut [f32]) -> Result<()> {
        let segments = match file {
            SpillStorage::Own(f) => {
                return crate::files::read_at(f, (first * 4) as u64, bytemuck::cast_slice_mut(out))
                    .map_err(Self::io);
            }
            SpillStorage::Tiles(segments) => segments,
        };
        // The tiles' pieces of first .. first + out.len(), in order.
        let mut at = first;
        let mut rest = out;
        let start = segments.partition_point(|s| s.first + s.len <= first);
        for s in &segments[start..] {
            if rest.is_empty() {
                break;
            }
            let n = (s.first + s.len - at).min(rest.len());
            let (piece, tail) = rest.split_at_mut(n);
            let offset = s.offset + ((at - s.first) * 4) as u64;
            crate::files::read_at(&s.file, offset, bytemuck::cast_slice_mut(piece))
                .map_err(|e| Error::Invalid(format!("cannot read a row tile back: {e}")))?;
            (at, rest) = (at + n, tail);
        }
        if !rest.is_empty() {
            return Err(Error::Invalid(format!(
                "the row tiles end at value {at}, before the {} asked for",
                at + rest.len()
            )));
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
        self.finish()?;
        let mut codes: Vec<u8> = zeroed(len, "the coefficients")?;
        let (p, per_pixel) = (self.p, self.per_pixel);
        let (step, file) = (self.piece_values(), &self.file);
        codes.par_chunks_mut(step).enumerate().try_for_each_init(
            Vec::new,
            |values, (i, out)| -> Result<()> {
                values.resize(out.len(), 0.0f32);
                Self::read_at(file, i * step, values)?;
                let px = i * step / per_pixel;
                let own = if clusters.is_empty() {
                    &[][..]
                } else {
                    &clusters[px..px + out.len() / per_pixel]
                };
                crate::model::encode_u8(values, p, per_pixel / p, own, &scale, &offset, out);
                Ok(())
            },
        )?;
        Ok(Coefficients::U8 {
            codes,
            scale,
            offset,
        })
    }

    /// All `len` values (for a range too wide for 8-bit codes).
    pub(super) fn into_f32(mut self, len: usize) -> Result<Vec<f32>> {
        self.finish()?;
        let mut all: Vec<f32> = zeroed(len, "the coefficients")?;
        let (step, file) = (self.piece_values(), &self.file);
        all.par_chunks_mut(step)
            .enumerate()
            .try_for_each(|(i, out)| Self::read_at(file, i * step, out))?;
        Ok(all)
    }
}

impl SpillScan {
    /// Widens the ranges by the values of pixels from `first_pixel` on
    /// (their `clusters`: empty, all 0) and notes the first value that is
    /// not finite.
    pub(super) fn take(
        &mut self,
        first_pixel: usize,
        values: &[f32],
        clusters: &[u16],
        per_pixel: usize,
        p: usize,
    ) {
        if self.not_finite.is_none()
            && let Some(i) = values.iter().position(|v| !v.is_finite())
        {
            self.not_finite = Some(first_pixel * per_pixel + i);
        }
        let groups = clusters.iter().map(|&c| c as usize + 1).max().unwrap_or(1) * p;
        if self.lo.len() < groups {
            self.lo.resize(groups, f32::INFINITY);
            self.hi.resize(groups, f32::NEG_INFINITY);
        }
        crate::model::widen_ranges(
            values,
            p,
            per_pixel / p,
            clusters,
            &mut self.lo,
            &mut self.hi,
        );
    }
}
