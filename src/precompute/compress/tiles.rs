//! Row tiles: pass 2 of one capture split between processes. A tile's
//! file holds pass 2's output for its rows: a header, the f32 coefficients
//! (written band by band as pass 2 makes them), each pixel's chosen slot,
//! then a trailer: the values' ranges by cluster and component, the first
//! value not finite, the negative samples clamped. The assembling process
//! reads the tiles in order in place of projecting ([`super::Pass2Rows`]);
//! an 8-bit model read in bands takes its ranges from the trailers and its
//! values from the tiles in place (no copy into a spill of its own).

use super::*;
use std::io::{Read, Seek, SeekFrom};

/// The first bytes of a tile file (the format's version in the last two).
const MAGIC: &[u8; 8] = b"ELTILE02";

/// Bytes of a tile file's header: the magic, then eight u64 (little-endian).
const HEADER_BYTES: usize = 8 + 8 * 8;

/// What a tile file's header says of it: its rows, the image's width,
/// values a pixel and the fit it was projected with ([`fit_fingerprint`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct TileHeader {
    pub first_row: usize,
    pub rows: usize,
    pub width: usize,
    pub per_pixel: usize,
    pub fingerprint: u64,
}

impl TileHeader {
    fn bytes(&self) -> [u8; HEADER_BYTES] {
        let mut b = [0u8; HEADER_BYTES];
        b[..8].copy_from_slice(MAGIC);
        let fields = [
            self.first_row as u64,
            self.rows as u64,
            self.width as u64,
            self.per_pixel as u64,
            self.fingerprint,
            0,
            0,
            0,
        ];
        for (i, v) in fields.iter().enumerate() {
            b[8 + 8 * i..16 + 8 * i].copy_from_slice(&v.to_le_bytes());
        }
        b
    }

    /// The header of the tile file open as `f` (`path` for messages).
    pub(super) fn read(f: &mut impl Read, path: &Path) -> Result<TileHeader> {
        let mut b = [0u8; HEADER_BYTES];
        f.read_exact(&mut b).map_err(|e| tile_err(path, e))?;
        if &b[..8] != MAGIC {
            return Err(Error::Invalid(format!(
                "{} is not a row tile of eigenlight's compress (it begins {:?}): give the \
                 files that compress_tile wrote",
                crate::error::escaped(path),
                String::from_utf8_lossy(&b[..8])
            )));
        }
        let field = |i: usize| {
            let mut v = [0u8; 8];
            v.copy_from_slice(&b[8 + 8 * i..16 + 8 * i]);
            u64::from_le_bytes(v)
        };
        let size = |i: usize| usize::try_from(field(i)).unwrap_or(usize::MAX);
        Ok(TileHeader {
            first_row: size(0),
            rows: size(1),
            width: size(2),
            per_pixel: size(3),
            fingerprint: field(4),
        })
    }

    /// Bytes of the values (f32).
    fn value_bytes(&self) -> Option<u64> {
        (self.rows as u64)
            .checked_mul(self.width as u64)?
            .checked_mul(self.per_pixel as u64)?
            .checked_mul(4)
    }

    /// Bytes of the file before the trailer's ranges: the header, the f32
    /// values, a u32 slot a pixel.
    fn body_bytes(&self) -> Option<u64> {
        let px = (self.rows as u64).checked_mul(self.width as u64)?;
        (HEADER_BYTES as u64)
            .checked_add(self.value_bytes()?)?
            .checked_add(px.checked_mul(4)?)
    }

    /// Bytes of the whole file with `groups` ranges in its trailer.
    fn file_bytes(&self, groups: usize) -> Option<u64> {
        self.body_bytes()?
            .checked_add(8 * groups as u64)?
            .checked_add(TAIL_BYTES)
    }
}

/// Bytes of the trailer's end: the negative samples clamped, the first
/// value not finite (`u64::MAX`: none) and the ranges' count (u64 each).
const TAIL_BYTES: u64 = 24;

/// A tile file's read error.
fn tile_err(path: &Path, e: std::io::Error) -> Error {
    let e = if e.kind() == std::io::ErrorKind::UnexpectedEof {
        std::io::Error::new(
            e.kind(),
            "the row tile ends early (truncated): make the tile again",
        )
    } else {
        e
    };
    Error::io(path, e)
}

/// A tile's file being written: the header, then the values band by band
/// as pass 2 makes them ([`TileWriter::append`], which widens their
/// ranges), then the slots and the trailer ([`TileWriter::finish`]); put in
/// place whole, so a tile file there is whole.
pub(super) struct TileWriter {
    file: crate::atomic::AtomicFile,
    header: TileHeader,
    written: u64,
    scan: SpillScan,
}

impl TileWriter {
    pub(super) fn create(path: &Path, header: TileHeader) -> Result<TileWriter> {
        let mut file = crate::atomic::AtomicFile::create(path)?;
        file.write(&header.bytes())?;
        Ok(TileWriter {
            file,
            header,
            written: 0,
            scan: SpillScan::default(),
        })
    }

    /// Appends the values of the next pixels, from `first_pixel` (in the
    /// image), whose clusters are `clusters` (empty: all 0).
    pub(super) fn append(
        &mut self,
        first_pixel: usize,
        values: &[f32],
        clusters: &[u16],
        p: usize,
    ) -> Result<()> {
        let per_pixel = self.header.per_pixel;
        self.scan.take(first_pixel, values, clusters, per_pixel, p);
        self.written += 4 * values.len() as u64;
        self.file.write(bytemuck::cast_slice(values))
    }

    /// The slots of the tile's pixels, the trailer (with `negatives`, the
    /// samples clamped) written, and the file put in place; its bytes.
    pub(super) fn finish(mut self, slots: &[u32], negatives: usize) -> Result<u64> {
        let groups = self.scan.lo.len();
        let bytes = self.header.file_bytes(groups).unwrap_or(0);
        if Some(self.written) != self.header.value_bytes()
            || slots.len() != self.header.rows * self.header.width
        {
            return Err(Error::Invalid(format!(
                "a row tile of rows {}..{} was made with {} bytes of values and {} slots: its \
                 pixels were not all projected",
                self.header.first_row,
                self.header.first_row + self.header.rows,
                self.written,
                slots.len()
            )));
        }
        self.file.write(bytemuck::cast_slice(slots))?;
        self.file.write(bytemuck::cast_slice(&self.scan.lo))?;
        self.file.write(bytemuck::cast_slice(&self.scan.hi))?;
        let not_finite = self.scan.not_finite.map_or(u64::MAX, |i| i as u64);
        for v in [negatives as u64, not_finite, groups as u64] {
            self.file.write(&v.to_le_bytes())?;
        }
        self.file.commit()?;
        Ok(bytes)
    }
}

/// A tile file open for reading, its header and trailer read and its
/// length checked.
pub(super) struct TileReader {
    reader: std::io::BufReader<std::fs::File>,
    pub header: TileHeader,
    /// The negative samples its bands clamped (where pass 2 counts them).
    pub negatives: usize,
    /// Its values' ranges and first value not finite.
    pub scan: SpillScan,
}

impl TileReader {
    pub(super) fn open(path: &Path) -> Result<TileReader> {
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
        let mut reader = std::io::BufReader::with_capacity(1 << 20, file);
        let header = TileHeader::read(&mut reader, path)?;
        let body = header.body_bytes().unwrap_or(u64::MAX);
        let short = |what: String| {
            Error::Invalid(format!(
                "row tile {} holds {len} bytes, {what} ({} rows of {} pixels, {} values a pixel): \
                 make the tile again",
                crate::error::escaped(path),
                header.rows,
                header.width,
                header.per_pixel
            ))
        };
        if len < body.saturating_add(TAIL_BYTES) {
            return Err(short(format!(
                "fewer than the {body} of its header and values"
            )));
        }
        let mut tail = [0u8; TAIL_BYTES as usize];
        reader
            .seek(SeekFrom::End(-(TAIL_BYTES as i64)))
            .and_then(|_| reader.read_exact(&mut tail))
            .map_err(|e| tile_err(path, e))?;
        let field = |i: usize| {
            let mut v = [0u8; 8];
            v.copy_from_slice(&tail[8 * i..8 * i + 8]);
            u64::from_le_bytes(v)
        };
        let groups = usize::try_from(field(2)).unwrap_or(usize::MAX);
        if header.file_bytes(groups) != Some(len) {
            return Err(short(format!(
                "not the {} its header and trailer give",
                header
                    .file_bytes(groups)
                    .map_or_else(|| "(too many)".to_string(), |b| b.to_string())
            )));
        }
        let mut scan = SpillScan {
            lo: vec![0.0; groups],
            hi: vec![0.0; groups],
            not_finite: (field(1) != u64::MAX).then(|| field(1) as usize),
        };
        reader
            .seek(SeekFrom::Start(body))
            .map_err(|e| tile_err(path, e))?;
        read_values(&mut reader, path, &mut scan.lo)?;
        read_values(&mut reader, path, &mut scan.hi)?;
        reader
            .seek(SeekFrom::Start(HEADER_BYTES as u64))
            .map_err(|e| tile_err(path, e))?;
        Ok(TileReader {
            reader,
            header,
            negatives: usize::try_from(field(0)).unwrap_or(usize::MAX),
            scan,
        })
    }

    /// The slots of the tile's pixels into `out` (rows × width); the reader
    /// is left at the first value.
    pub(super) fn slots(&mut self, path: &Path, out: &mut [u32]) -> Result<()> {
        let values = self.header.value_bytes().unwrap_or(0);
        self.reader
            .seek(SeekFrom::Start(HEADER_BYTES as u64 + values))
            .map_err(|e| tile_err(path, e))?;
        read_values(&mut self.reader, path, out)?;
        self.reader
            .seek(SeekFrom::Start(HEADER_BYTES as u64))
            .map_err(|e| tile_err(path, e))?;
        Ok(())
    }

    /// The next `out.len()` values.
    pub(super) fn values(&mut self, path: &Path, out: &mut [f32]) -> Result<()> {
        read_values(&mut self.reader, path, out)
    }

    /// The tile's values as a piece of a spill read in place (the image's
    /// values from `first` on).
    pub(super) fn into_segment(self, first: usize) -> SpillSegment {
        let len = self.header.rows * self.header.width * self.header.per_pixel;
        SpillSegment {
            file: self.reader.into_inner(),
            first,
            len,
            offset: HEADER_BYTES as u64,
        }
    }
}

/// Reads `out.len()` u32 or f32 values (little-endian) from a tile.
fn read_values<T: bytemuck::Pod>(r: &mut impl Read, path: &Path, out: &mut [T]) -> Result<()> {
    r.read_exact(bytemuck::cast_slice_mut(out))
        .map_err(|e| tile_err(path, e))
}

/// A fingerprint of the fit pass 2 projects with: the sizes, the bases and
/// the projectors in use. Tiles made by another fit (other options, other
/// images, another build's arithmetic) are refused, not assembled.
pub(super) fn fit_fingerprint(
    ds: &Dataset,
    opts: &CompressOptions,
    plan_sizes: [usize; 4],
    pcas: &[Pca],
    pairs: &[(u16, u16)],
    folded: bool,
) -> u64 {
    let mut h = 0x656c_7469_6c65_7331u64;
    let mut mix = |v: u64| h = crate::input::dataset::splitmix64(h ^ v);
    for v in [ds.width, ds.height, ds.len()]
        .into_iter()
        .chain(plan_sizes)
    {
        mix(v as u64);
    }
    mix(opts.settings.quantization as u64);
    mix(u64::from(opts.nonnegative) | u64::from(folded) << 1);
    for q in pcas {
        for v in q.components.iter().flatten().chain(q.mean.iter().flatten()) {
            mix(v.to_bits());
        }
    }
    for &(c, b) in pairs {
        mix(u64::from(c) << 16 | u64::from(b));
    }
    h
}
