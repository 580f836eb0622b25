//! Pictures written as their rows are made, so that an export of a big
//! image holds a band of its rows, never the whole picture: one JPEG
//! (image's encoder pulls its 8-row blocks from a thread fed band by band)
//! or a Deep Zoom pyramid (each level's tiles written as soon as the rows
//! they cover have come; each coarser level built from pairs of rows of
//! the finer one). The bytes are those of the picture encoded whole.
//!
//! File formats only: what the pixels are is the caller's.

use crate::web::relight_format::{DEEPZOOM_OVERLAP, DEEPZOOM_TILE, RelightLayout};
use crate::{Error, Result};
use rayon::prelude::*;
use std::cell::RefCell;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::{Scope, ScopedJoinHandle};

/// A picture being written: RGB bytes in raster order go in through
/// [`PictureWriter::push`], in pieces of any length.
pub(crate) struct PictureWriter<'scope> {
    w: usize,
    h: usize,
    /// Pixels pushed so far.
    pushed: usize,
    kind: Kind<'scope>,
}

enum Kind<'scope> {
    /// One JPEG, encoded on its own thread.
    Jpeg {
        file: String,
        tx: Option<SyncSender<Vec<u8>>>,
        thread: Option<ScopedJoinHandle<'scope, Result<u64>>>,
    },
    Zoom(Box<Pyramid>),
}

impl<'scope> PictureWriter<'scope> {
    /// Starts picture `name` (`plane_0`) of `w`×`h` (each at most 65,535,
    /// what a JPEG holds) in folder `dir`, as the files of `layout`
    /// (`name.jpg`, or `name.dzi` and `name_files/`), JPEGs at `quality`.
    /// A JPEG's encoder runs on a thread of `scope`.
    pub(crate) fn new<'env>(
        scope: &'scope Scope<'scope, 'env>,
        dir: &Path,
        name: &str,
        (w, h): (usize, usize),
        quality: u8,
        layout: RelightLayout,
    ) -> Result<PictureWriter<'scope>> {
        if w == 0 || h == 0 || w > u16::MAX as usize || h > u16::MAX as usize {
            return Err(Error::Invalid(format!(
                "{name}: a {w}×{h} picture cannot be a JPEG (1 to 65,535 pixels a side)"
            )));
        }
        let kind = match layout {
            RelightLayout::Image => {
                let file = format!("{name}.jpg");
                let path = dir.join(&file);
                let out = std::fs::File::create(&path).map_err(|e| Error::io(&path, e))?;
                // A band or two ahead of the encoder, no more.
                let (tx, rx) = sync_channel::<Vec<u8>>(1);
                let shown = file.clone();
                let thread =
                    scope.spawn(move || encode_streamed(out, &path, &shown, rx, w, h, quality));
                Kind::Jpeg {
                    file,
                    tx: Some(tx),
                    thread: Some(thread),
                }
            }
            RelightLayout::DeepZoom => {
                Kind::Zoom(Box::new(Pyramid::new(dir, name, w, h, quality)?))
            }
        };
        Ok(PictureWriter {
            w,
            h,
            pushed: 0,
            kind,
        })
    }

    /// The next pixels of the picture (3 bytes each, raster order).
    pub(crate) fn push(&mut self, px: Vec<u8>) -> Result<()> {
        let n = px.len() / 3;
        if !px.len().is_multiple_of(3) || self.pushed + n > self.w * self.h {
            return Err(Error::Invalid(format!(
                "{} bytes pushed after {} of {} pixels",
                px.len(),
                self.pushed,
                self.w * self.h
            )));
        }
        self.pushed += n;
        match &mut self.kind {
            Kind::Jpeg { tx, thread, .. } => {
                let sent = tx.as_ref().is_some_and(|tx| tx.send(px).is_ok());
                if !sent {
                    // The encoder stopped: its error says why.
                    *tx = None;
                    return Err(join(thread.take()).err().unwrap_or_else(|| {
                        Error::Invalid("the JPEG encoder stopped early".into())
                    }));
                }
                Ok(())
            }
            Kind::Zoom(p) => p.push(px),
        }
    }

    /// Ends the picture (every pixel pushed): the files written, each
    /// with its size, names relative to the folder.
    pub(crate) fn finish(mut self) -> Result<Vec<(String, u64)>> {
        if self.pushed != self.w * self.h {
            return Err(Error::Invalid(format!(
                "a picture ended after {} of its {} pixels",
                self.pushed,
                self.w * self.h
            )));
        }
        match &mut self.kind {
            Kind::Jpeg { file, tx, thread } => {
                *tx = None;
                let bytes = join(thread.take())?;
                Ok(vec![(file.clone(), bytes)])
            }
            Kind::Zoom(p) => p.finish(),
        }
    }
}

fn join(thread: Option<ScopedJoinHandle<'_, Result<u64>>>) -> Result<u64> {
    match thread.map(ScopedJoinHandle::join) {
        Some(Ok(r)) => r,
        Some(Err(panic)) => std::panic::resume_unwind(panic),
        None => Err(Error::Invalid("the JPEG encoder stopped early".into())),
    }
}

/// Encodes a `w`×`h` JPEG whose pixels come from `rx` into `out`; its
/// size in bytes. When `rx` closes before the last pixel (the export
/// failed), stops with an error at the next byte.
fn encode_streamed(
    out: std::fs::File,
    path: &Path,
    file: &str,
    rx: Receiver<Vec<u8>>,
    w: usize,
    h: usize,
    quality: u8,
) -> Result<u64> {
    let failed = Arc::new(AtomicBool::new(false));
    let view = Streamed {
        w,
        h,
        window: RefCell::new(Window {
            rx,
            buf: Vec::new(),
            start: 0,
        }),
        failed: failed.clone(),
    };
    let mut sink = Counted {
        out: std::io::BufWriter::with_capacity(1 << 20, out),
        bytes: 0,
        failed: failed.clone(),
    };
    let encoded =
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut sink, quality).encode_image(&view);
    if failed.load(Ordering::Relaxed) {
        return Err(Error::Cancelled);
    }
    encoded.map_err(|e| match e {
        image::ImageError::IoError(e) => Error::io(path, e),
        e => Error::Invalid(format!("cannot encode {file}: {e}")),
    })?;
    sink.out.flush().map_err(|e| Error::io(path, e))?;
    Ok(sink.bytes)
}

/// The JPEG's output: counts its bytes, and fails once the pixels ran out.
struct Counted<W> {
    out: W,
    bytes: u64,
    failed: Arc<AtomicBool>,
}

impl<W: Write> Write for Counted<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.failed.load(Ordering::Relaxed) {
            return Err(std::io::Error::other("the picture's pixels ran out"));
        }
        let n = self.out.write(buf)?;
        self.bytes += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

/// The picture as image's encoder reads it: 8-row blocks top to bottom,
/// each pixel once (its documented order), so only the block row being
/// read and what came after it are kept.
struct Streamed {
    w: usize,
    h: usize,
    window: RefCell<Window>,
    failed: Arc<AtomicBool>,
}

struct Window {
    rx: Receiver<Vec<u8>>,
    /// Pixels from `start` on.
    buf: Vec<u8>,
    start: usize,
}

impl image::GenericImageView for Streamed {
    type Pixel = image::Rgb<u8>;

    fn dimensions(&self) -> (u32, u32) {
        (self.w as u32, self.h as u32)
    }

    fn get_pixel(&self, x: u32, y: u32) -> image::Rgb<u8> {
        let (x, y) = (x as usize, y as usize);
        let i = y * self.w + x;
        let mut win = self.window.borrow_mut();
        if i >= win.start + win.buf.len() / 3 {
            // A new block row: what lies above it is not read again.
            let keep = (y / 8 * 8) * self.w;
            if keep > win.start {
                let gone = ((keep - win.start) * 3).min(win.buf.len());
                win.buf.drain(..gone);
                win.start += gone / 3;
            }
            while i >= win.start + win.buf.len() / 3 {
                match win.rx.recv() {
                    Ok(px) => win.buf.extend_from_slice(&px),
                    Err(_) => {
                        self.failed.store(true, Ordering::Relaxed);
                        return image::Rgb([0, 0, 0]);
                    }
                }
            }
        }
        let o = (i - win.start) * 3;
        image::Rgb([win.buf[o], win.buf[o + 1], win.buf[o + 2]])
    }
}

/// One level of a Deep Zoom pyramid being built.
struct Level {
    w: usize,
    h: usize,
    /// Rows from `y0` on that a tile row still needs.
    rows: Vec<u8>,
    y0: usize,
    /// Rows received.
    got: usize,
    /// The next tile row to write.
    next: usize,
    /// An even row waiting for the odd one it is halved with.
    pair: Option<Vec<u8>>,
}

/// A Deep Zoom pyramid written band by band (what
/// [`RelightLayout::DeepZoom`] describes).
struct Pyramid {
    dir: PathBuf,
    name: String,
    quality: u8,
    /// Level l at index l (the last is the picture itself).
    levels: Vec<Level>,
    /// Pixels of an unfinished row of the picture.
    partial: Vec<u8>,
    /// (level, row, column, bytes) of each tile written.
    tiles: Vec<(usize, usize, usize, u64)>,
    dzi: (String, u64),
}

impl Pyramid {
    fn new(dir: &Path, name: &str, w: usize, h: usize, quality: u8) -> Result<Pyramid> {
        let (t, ov) = (DEEPZOOM_TILE, DEEPZOOM_OVERLAP);
        let dzi = format!(
            "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<Image \
             xmlns=\"http://schemas.microsoft.com/deepzoom/2008\" Format=\"jpg\" \
             Overlap=\"{ov}\" TileSize=\"{t}\"><Size Width=\"{w}\" Height=\"{h}\"/></Image>\n"
        );
        let dzi_name = format!("{name}.dzi");
        crate::atomic::write_bytes_atomic(&dir.join(&dzi_name), dzi.as_bytes())?;
        let count = deepzoom_levels(w, h);
        let mut dims = vec![(w, h)];
        for _ in 1..count {
            let (lw, lh) = dims[dims.len() - 1];
            dims.push((lw.div_ceil(2), lh.div_ceil(2)));
        }
        dims.reverse();
        let mut levels = Vec::with_capacity(count);
        for (l, &(lw, lh)) in dims.iter().enumerate() {
            let folder = dir.join(format!("{name}_files/{l}"));
            std::fs::create_dir_all(&folder).map_err(|e| Error::io(&folder, e))?;
            levels.push(Level {
                w: lw,
                h: lh,
                rows: Vec::new(),
                y0: 0,
                got: 0,
                next: 0,
                pair: None,
            });
        }
        Ok(Pyramid {
            dir: dir.to_path_buf(),
            name: name.to_string(),
            quality,
            levels,
            partial: Vec::new(),
            tiles: Vec::new(),
            dzi: (dzi_name, dzi.len() as u64),
        })
    }

    fn push(&mut self, px: Vec<u8>) -> Result<()> {
        let top = self.levels.len() - 1;
        let row = self.levels[top].w * 3;
        if self.partial.is_empty() && px.len().is_multiple_of(row) {
            return self.rows(top, &px);
        }
        self.partial.extend_from_slice(&px);
        let whole = self.partial.len() / row * row;
        if whole > 0 {
            let rows: Vec<u8> = self.partial.drain(..whole).collect();
            self.rows(top, &rows)?;
        }
        Ok(())
    }

    /// Whole rows `data` of level `l`, the next it receives.
    fn rows(&mut self, l: usize, data: &[u8]) -> Result<()> {
        let (t, ov) = (DEEPZOOM_TILE, DEEPZOOM_OVERLAP);
        let lv = &mut self.levels[l];
        let (w, h) = (lv.w, lv.h);
        let n = data.len() / (w * 3);
        // The coarser level's rows: 2×2 means, rounded up (an odd last row
        // is its own pair).
        let mut halves = Vec::new();
        if l > 0 {
            for (i, r) in data.chunks_exact(w * 3).enumerate() {
                let y = lv.got + i;
                if y.is_multiple_of(2) && y + 1 < h {
                    lv.pair = Some(r.to_vec());
                } else {
                    let a = lv.pair.take().unwrap_or_else(|| r.to_vec());
                    halves.extend(half_rows(&a, r, w));
                }
            }
        }
        lv.rows.extend_from_slice(data);
        lv.got += n;
        let tile_rows = h.div_ceil(t);
        while lv.next < tile_rows {
            let r = lv.next;
            let ty0 = (r * t).saturating_sub(if r > 0 { ov } else { 0 });
            let ty1 = ((r + 1) * t + ov).min(h);
            if lv.got < ty1 {
                break;
            }
            let band = &lv.rows[(ty0 - lv.y0) * w * 3..(ty1 - lv.y0) * w * 3];
            let written: Vec<Result<(usize, u64)>> = (0..w.div_ceil(t))
                .into_par_iter()
                .map(|col| {
                    let x0 = (col * t).saturating_sub(if col > 0 { ov } else { 0 });
                    let x1 = ((col + 1) * t + ov).min(w);
                    let mut tile = Vec::with_capacity((x1 - x0) * (ty1 - ty0) * 3);
                    for y in 0..ty1 - ty0 {
                        tile.extend_from_slice(&band[(y * w + x0) * 3..(y * w + x1) * 3]);
                    }
                    let file = format!("{}_files/{l}/{col}_{r}.jpg", self.name);
                    let bytes = jpeg(&tile, x1 - x0, ty1 - ty0, self.quality, &file)?;
                    crate::atomic::write_bytes_atomic(&self.dir.join(&file), &bytes)?;
                    Ok((col, bytes.len() as u64))
                })
                .collect();
            for c in written {
                let (col, bytes) = c?;
                self.tiles.push((l, r, col, bytes));
            }
            lv.next += 1;
            // Rows above the next tile row's first are not needed again.
            let keep = (((r + 1) * t).saturating_sub(ov)).min(lv.got);
            if keep > lv.y0 {
                lv.rows.drain(..(keep - lv.y0) * w * 3);
                lv.y0 = keep;
            }
        }
        if !halves.is_empty() {
            self.rows(l - 1, &halves)?;
        }
        Ok(())
    }

    fn finish(&mut self) -> Result<Vec<(String, u64)>> {
        if let Some(l) = self.levels.iter().position(|lv| lv.got != lv.h) {
            return Err(Error::Invalid(format!(
                "level {l} of {} got {} of its {} rows",
                self.name, self.levels[l].got, self.levels[l].h
            )));
        }
        // From the picture itself (the last level) down to level 0, each
        // level's tiles row by row.
        self.tiles
            .sort_by_key(|&(l, r, c, _)| (std::cmp::Reverse(l), r, c));
        let mut files = vec![self.dzi.clone()];
        files.extend(
            self.tiles
                .iter()
                .map(|&(l, r, c, b)| (format!("{}_files/{l}/{c}_{r}.jpg", self.name), b)),
        );
        Ok(files)
    }
}

/// One JPEG of RGB bytes `px`, `w`×`h`, at `quality`; `file` names it in
/// errors.
pub(crate) fn jpeg(px: &[u8], w: usize, h: usize, quality: u8, file: &str) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    let enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, quality);
    image::ImageEncoder::write_image(enc, px, w as u32, h as u32, image::ExtendedColorType::Rgb8)
        .map_err(|e| Error::Invalid(format!("cannot encode {file}: {e}")))?;
    Ok(bytes)
}

/// Levels of a Deep Zoom pyramid of `w`×`h` as OpenLIME counts them
/// (`Layout.initDeepzoom`): ⌈log2(max(w, h)/tile)⌉ + 1, at least 1.
pub(crate) fn deepzoom_levels(w: usize, h: usize) -> usize {
    let mut levels = 1;
    while DEEPZOOM_TILE << (levels - 1) < w.max(h) {
        levels += 1;
    }
    levels
}

/// Rows `a` and `b` (RGB, `w` pixels) halved to one row of ⌈w/2⌉ pixels
/// by 2×2 means rounded up (an odd last column is its own pair).
fn half_rows(a: &[u8], b: &[u8], w: usize) -> Vec<u8> {
    let hw = w.div_ceil(2);
    let mut out = vec![0u8; hw * 3];
    for x in 0..hw {
        let (xa, xb) = (2 * x, (2 * x + 1).min(w - 1));
        for k in 0..3 {
            let sum = a[xa * 3 + k] as u32
                + a[xb * 3 + k] as u32
                + b[xa * 3 + k] as u32
                + b[xb * 3 + k] as u32;
            out[x * 3 + k] = sum.div_ceil(4).min(255) as u8;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A picture whose bytes vary in x, y and channel.
    fn picture(w: usize, h: usize) -> Vec<u8> {
        (0..w * h * 3)
            .map(|i| ((i / 3 % w) * 7 + (i / 3 / w) * 13 + (i % 3) * 50) as u8)
            .collect()
    }

    /// Writes `px` pushed in pieces of `piece` pixels.
    fn write(
        dir: &Path,
        px: &[u8],
        w: usize,
        h: usize,
        piece: usize,
        layout: RelightLayout,
    ) -> Vec<(String, u64)> {
        std::thread::scope(|s| {
            let mut p = PictureWriter::new(s, dir, "pic", (w, h), 90, layout).unwrap();
            for c in px.chunks(piece * 3) {
                p.push(c.to_vec()).unwrap();
            }
            p.finish().unwrap()
        })
    }

    #[test]
    fn a_streamed_jpeg_is_the_whole_picture_encoded() {
        let (w, h) = (77, 45);
        let px = picture(w, h);
        let dir = tempfile::tempdir().unwrap();
        for piece in [1, 77 * 3 + 5, w * h] {
            let listed = write(dir.path(), &px, w, h, piece, RelightLayout::Image);
            let whole = jpeg(&px, w, h, 90, "pic.jpg").unwrap();
            let got = std::fs::read(dir.path().join("pic.jpg")).unwrap();
            assert_eq!(got, whole, "pieces of {piece}");
            assert_eq!(listed, vec![("pic.jpg".to_string(), whole.len() as u64)]);
        }
    }

    /// The pyramid of the whole picture, as the single-pass export cut it:
    /// each level whole, tiles cut from it, then halved.
    fn whole_pyramid(px: &[u8], w: usize, h: usize) -> std::collections::BTreeMap<String, Vec<u8>> {
        let (t, ov) = (DEEPZOOM_TILE, DEEPZOOM_OVERLAP);
        let mut out = std::collections::BTreeMap::new();
        let (mut level, mut lw, mut lh) = (px.to_vec(), w, h);
        for l in (0..deepzoom_levels(w, h)).rev() {
            for row in 0..lh.div_ceil(t) {
                let y0 = (row * t).saturating_sub(if row > 0 { ov } else { 0 });
                let y1 = ((row + 1) * t + ov).min(lh);
                for col in 0..lw.div_ceil(t) {
                    let x0 = (col * t).saturating_sub(if col > 0 { ov } else { 0 });
                    let x1 = ((col + 1) * t + ov).min(lw);
                    let mut tile = Vec::new();
                    for y in y0..y1 {
                        tile.extend_from_slice(&level[(y * lw + x0) * 3..(y * lw + x1) * 3]);
                    }
                    let name = format!("pic_files/{l}/{col}_{row}.jpg");
                    out.insert(
                        name.clone(),
                        jpeg(&tile, x1 - x0, y1 - y0, 90, &name).unwrap(),
                    );
                }
            }
            let (hw, hh) = (lw.div_ceil(2), lh.div_ceil(2));
            let mut next = Vec::with_capacity(hw * hh * 3);
            for y in 0..hh {
                let (a, b) = (2 * y, (2 * y + 1).min(lh - 1));
                next.extend(half_rows(
                    &level[a * lw * 3..(a + 1) * lw * 3],
                    &level[b * lw * 3..(b + 1) * lw * 3],
                    lw,
                ));
            }
            (level, lw, lh) = (next, hw, hh);
        }
        out
    }

    #[test]
    fn a_pyramid_written_band_by_band_is_the_whole_pyramid() {
        // Odd sizes over two tiles: overlap, odd halving, three levels.
        let (w, h) = (601, 517);
        let px = picture(w, h);
        let expected = whole_pyramid(&px, w, h);
        for piece in [w * 3 + 7, 200 * w, w * h] {
            let dir = tempfile::tempdir().unwrap();
            let listed = write(dir.path(), &px, w, h, piece, RelightLayout::DeepZoom);
            let mut got = crate::web::relight_format::tests::folder(dir.path());
            let dzi = got.remove("pic.dzi").unwrap();
            assert!(
                String::from_utf8(dzi)
                    .unwrap()
                    .contains("Width=\"601\" Height=\"517\"")
            );
            assert_eq!(got.len(), expected.len(), "pieces of {piece}");
            for (name, bytes) in &expected {
                assert!(got.get(name) == Some(bytes), "{name}, pieces of {piece}");
            }
            assert_eq!(listed.len(), expected.len() + 1);
            assert_eq!(listed[0].0, "pic.dzi");
            assert_eq!(listed[1].0, "pic_files/2/0_0.jpg");
            assert_eq!(listed.last().unwrap().0, "pic_files/0/0_0.jpg");
        }
    }

    #[test]
    fn a_picture_ended_early_or_overfilled_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        for layout in [RelightLayout::Image, RelightLayout::DeepZoom] {
            std::thread::scope(|s| {
                let mut p = PictureWriter::new(s, dir.path(), "a", (4, 4), 90, layout).unwrap();
                p.push(vec![0; 3 * 5]).unwrap();
                assert!(p.finish().is_err());
                let mut p = PictureWriter::new(s, dir.path(), "b", (4, 4), 90, layout).unwrap();
                assert!(p.push(vec![0; 3 * 17]).is_err());
                assert!(PictureWriter::new(s, dir.path(), "c", (0, 4), 90, layout).is_err());
            });
        }
    }
}
