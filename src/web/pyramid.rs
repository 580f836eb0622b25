//! The web viewer's tile pyramid of a big coded model: the page fetches and
//! relights only the tiles in view, at the level the zoom needs, so a
//! capture of tens of megapixels opens as fast as a small one.
//!
//! A coded model whose planes the file holds in tiles (an image wider or
//! taller than [`TILED_SIDE`], cut into [`PYRAMID_TILE`] tiles) is exported
//! as levels: level 0 is the full image, each next one half as wide and
//! high (rounded up), up to the first that fits one tile. Level 0's images
//! are the model's own, byte for byte, so the page holds the CLI's codes
//! there and relights exactly as `eigenlight relight` does. A coarser
//! level's pixel stands for up to 2 × 2 of the level below: it takes the
//! slot (cluster and angle bin) most of them have (ties: the first in
//! raster order) and the mean code of those in that slot. The relit value
//! is linear in the codes within a slot, so a coarse pixel is the mean of
//! its children's relit values where they share a slot, and one child's
//! kind of surface where they do not (the mean of different slots' codes
//! would be no pixel's reflection). Coarse levels' planes are coded anew at
//! the model's plane quality (at libwebp's effort [`COARSE_METHOD`]).
//!
//! The pyramid is made a row of level 0's tiles at a time, from the model's
//! codes or straight from its plane images (a model read with its planes
//! left coded), each level's rows passed down as they are made: what is
//! held is a band of tiles a level, whatever the image's size.
//!
//! Files: `tiles/L/C_R_S.webp`, plane S (s·P + k) of the tile in column C,
//! row R of level L; `tiles/L/C_R.png`, its per-pixel slots (as `bins.png`
//! of a whole-image export). `model.json` gives the patterns and each
//! level's size.
//!
//! [`TILED_SIDE`]: crate::model::plane_coding::TILED_SIDE
//! [`PYRAMID_TILE`]: crate::model::plane_coding::PYRAMID_TILE

use crate::model::CodedPlanes;
use crate::model::plane_coding::{encode_tile_at, tiles};
use crate::progress::Progress;
use crate::web::export::WebFile;
use crate::{Error, Result};
use rayon::prelude::*;

/// libwebp's effort for the coarse levels' planes (level 0 is the model's
/// own, at [`TILED_METHOD`](crate::model::plane_coding::TILED_METHOD), also 2). Their coding was most of an export's time: on a 4000×3000,
/// P = 39 model, 2 codes them 3.3 times as fast as 6 (2.7 against 8.9 s
/// on 2 cores) for 7 % more bytes of coarse levels (2 % of the folder)
/// and a squared error from the halved codes of 0.32 against 0.28 codes²
/// (both about 51 dB); 4 saved 1.7 times for 6 % more bytes.
pub const COARSE_METHOD: u8 = 2;

/// Folder of the pyramid's tiles in the export.
pub const TILES_FOLDER: &str = "tiles";
/// Pattern of a plane image's name (`{level}`, `{col}`, `{row}`, `{plane}`
/// replaced), as `model.json` gives it.
pub const IMAGE_PATTERN: &str = "tiles/{level}/{col}_{row}_{plane}.webp";
/// Pattern of a tile's slot map's name.
pub const SLOTS_PATTERN: &str = "tiles/{level}/{col}_{row}.png";

/// Name of plane `plane` of tile (`col`, `row`) of `level`.
pub fn image_name(level: usize, col: usize, row: usize, plane: usize) -> String {
    format!("{TILES_FOLDER}/{level}/{col}_{row}_{plane}.webp")
}

/// Name of the slot map of tile (`col`, `row`) of `level`.
pub fn slots_name(level: usize, col: usize, row: usize) -> String {
    format!("{TILES_FOLDER}/{level}/{col}_{row}.png")
}

/// The levels' sizes: the image's, then halved (rounded up) until both
/// sides fit `tile`.
pub fn levels(width: usize, height: usize, tile: usize) -> Vec<(usize, usize)> {
    let tile = tile.max(1);
    let mut out = vec![(width.max(1), height.max(1))];
    while let Some(&(w, h)) = out.last() {
        if w <= tile && h <= tile {
            break;
        }
        out.push((w.div_ceil(2), h.div_ceil(2)));
    }
    out
}

/// A level of the pyramid: `planes` codes a pixel (`[pixel][plane]`) and
/// each pixel's slot.
#[derive(Debug, Clone, PartialEq)]
pub struct Level {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Codes `[pixel][plane]`.
    pub codes: Vec<u8>,
    /// Each pixel's slot.
    pub slots: Vec<u16>,
}

/// The next coarser level of `codes` (`planes` a pixel) and `slots` of a
/// `w` × `h` level (see the module docs).
pub fn halve(codes: &[u8], slots: &[u16], (w, h): (usize, usize), planes: usize) -> Level {
    let (cw, ch) = (w.div_ceil(2), h.div_ceil(2));
    let mut out_codes = vec![0u8; cw * ch * planes];
    let mut out_slots = vec![0u16; cw * ch];
    out_codes
        .par_chunks_mut(cw * planes)
        .zip(out_slots.par_chunks_mut(cw))
        .enumerate()
        .for_each(|(cy, (row_codes, row_slots))| {
            let mut sums = vec![0u32; planes];
            for cx in 0..cw {
                let mut children = [0usize; 4];
                let mut n = 0;
                for dy in 0..2 {
                    for dx in 0..2 {
                        let (x, y) = (2 * cx + dx, 2 * cy + dy);
                        if x < w && y < h {
                            children[n] = y * w + x;
                            n += 1;
                        }
                    }
                }
                let children = &children[..n];
                let count = |s: u16| children.iter().filter(|&&c| slots[c] == s).count();
                // The most common slot; the first child's among equals.
                let slot = children
                    .iter()
                    .map(|&c| slots[c])
                    .fold((0u16, 0usize), |best, s| {
                        let k = count(s);
                        if k > best.1 { (s, k) } else { best }
                    })
                    .0;
                sums.fill(0);
                let mut m = 0u32;
                for &c in children.iter().filter(|&&c| slots[c] == slot) {
                    m += 1;
                    for (s, &v) in sums.iter_mut().zip(&codes[c * planes..(c + 1) * planes]) {
                        *s += v as u32;
                    }
                }
                for (o, &s) in row_codes[cx * planes..(cx + 1) * planes]
                    .iter_mut()
                    .zip(&sums)
                {
                    *o = ((s + m / 2) / m) as u8;
                }
                row_slots[cx] = slot;
            }
        });
    Level {
        width: cw,
        height: ch,
        codes: out_codes,
        slots: out_slots,
    }
}

/// The coder of a tile's slot map (`values`, width, height) as a PNG.
pub(crate) type SlotCoder = dyn Fn(&[u16], usize, usize) -> Result<Vec<u8>> + Sync;

/// The pyramid of a coded model, as files.
pub(crate) struct Pyramid {
    /// Every tile's plane images and slot maps.
    pub files: Vec<WebFile>,
    /// Each level's size.
    pub levels: Vec<(usize, usize)>,
    /// Tile side.
    pub tile: usize,
    /// The codes (`[pixel][plane]`) of every `sample_step`-th pixel of
    /// every `sample_step`-th row of level 0, from the top left.
    pub sample: Vec<u8>,
}

/// Level 0 of a pyramid: a coded model's size, its coefficients a pixel
/// (`planes`), each pixel's slot, its plane images, and its decoded codes
/// (`[pixel][plane]`) where they are held.
pub(crate) struct LevelZero<'a> {
    pub size: (usize, usize),
    pub planes: usize,
    pub codes: Option<&'a [u8]>,
    pub pixel_slot: &'a [u16],
    pub coded: &'a CodedPlanes,
}

/// The pyramid of `level0`, from its codes or, without them, its plane
/// images decoded a row of tiles at a time; `slot_png` codes a tile's slot
/// map (the same kind for every tile). Made a row of level 0's tiles at a
/// time, each coarser level's rows passed down as they are made, so what
/// is held is a band of tiles a level, whatever the image's size; a row of
/// tiles is a step of `progress`.
pub(crate) fn pyramid(
    level0: &LevelZero,
    slot_png: &SlotCoder,
    sample_step: usize,
    progress: &dyn Progress,
) -> Result<Pyramid> {
    let LevelZero {
        size: (w, h),
        planes,
        codes,
        pixel_slot,
        coded,
    } = *level0;
    let tile = coded.tile;
    let parts = tiles(w, h, tile);
    if coded.images.len() != planes * parts.len()
        || codes.is_some_and(|c| c.len() != w * h * planes)
        || pixel_slot.len() != w * h
    {
        return Err(Error::Invalid(format!(
            "a coded model with {} images for {planes} planes of {} tiles",
            coded.images.len(),
            parts.len()
        )));
    }
    let sizes = levels(w, h, tile);
    let mut files = Vec::new();
    // Level 0: the model's own images.
    for (j, img) in coded.images.iter().enumerate() {
        let (x, y, _, _) = parts[j % parts.len()];
        files.push(WebFile {
            name: image_name(0, x / tile, y / tile, j / parts.len()),
            bytes: img.clone(),
        });
    }
    let step = sample_step.max(1);
    let mut sample = Vec::new();
    let mut coarse = Coarse {
        sizes: &sizes,
        bands: sizes.iter().map(|&(lw, _)| Band::new(lw)).collect(),
        planes,
        tile,
        quality: coded.quality,
        slot_png,
        files: &mut files,
    };
    let mut decoded = Vec::new();
    progress.begin("tile pyramid", h.div_ceil(tile) as u64);
    for (band, y0) in (0..h).step_by(tile).enumerate() {
        progress.checkpoint()?;
        let rows = tile.min(h - y0);
        let band_codes = match codes {
            Some(c) => &c[y0 * w * planes..(y0 + rows) * w * planes],
            None => {
                decoded.resize(rows * w * planes, 0);
                crate::model::decode_band(
                    &coded.images,
                    (w, h),
                    planes,
                    tile,
                    band,
                    &mut decoded,
                    "coded planes",
                )?;
                &decoded[..]
            }
        };
        let band_slots = &pixel_slot[y0 * w..(y0 + rows) * w];
        for y in (y0..y0 + rows).filter(|y| y % step == 0) {
            let row = &band_codes[(y - y0) * w * planes..(y - y0 + 1) * w * planes];
            for x in (0..w).step_by(step) {
                sample.extend_from_slice(&row[x * planes..(x + 1) * planes]);
            }
        }
        coarse
            .files
            .extend(slot_maps(0, (w, rows), band, tile, band_slots, slot_png)?);
        if sizes.len() > 1 {
            let next = halve(band_codes, band_slots, (w, rows), planes);
            coarse.pass_down(1, next)?;
        }
        progress.advance(1);
    }
    progress.end();
    Ok(Pyramid {
        files,
        levels: sizes,
        tile,
        sample,
    })
}

/// The rows of a level made but not yet cut into tiles (fewer than a tile).
struct Band {
    /// The level's width, and rows before these (a whole number of tiles).
    width: usize,
    start: usize,
    codes: Vec<u8>,
    slots: Vec<u16>,
}

impl Band {
    fn new(width: usize) -> Band {
        Band {
            width,
            start: 0,
            codes: Vec::new(),
            slots: Vec::new(),
        }
    }

    fn rows(&self) -> usize {
        self.slots.len() / self.width.max(1)
    }
}

/// The coarse levels as they are made from the rows passed down to them.
struct Coarse<'a> {
    sizes: &'a [(usize, usize)],
    bands: Vec<Band>,
    planes: usize,
    tile: usize,
    quality: u8,
    slot_png: &'a SlotCoder,
    files: &'a mut Vec<WebFile>,
}

impl Coarse<'_> {
    /// Adds `rows` (halved from the level below) to `level`; a full row of
    /// tiles, or the level's last rows, is coded and passed down halved.
    /// The level below passes rows in bands of a whole number of tiles (an
    /// even number of rows) but for its last, so halving each band is
    /// halving the level.
    fn pass_down(&mut self, level: usize, rows: Level) -> Result<()> {
        let (planes, tile) = (self.planes, self.tile);
        let height = self.sizes[level].1;
        let band = &mut self.bands[level];
        band.codes.extend_from_slice(&rows.codes);
        band.slots.extend_from_slice(&rows.slots);
        let n = band.rows();
        if n < tile && band.start + n < height {
            return Ok(());
        }
        let l = Level {
            width: band.width,
            height: n,
            codes: std::mem::take(&mut band.codes),
            slots: std::mem::take(&mut band.slots),
        };
        let tile_row = band.start / tile;
        band.start += n;
        self.files.extend(level_images(
            level,
            &l,
            tile_row,
            planes,
            tile,
            self.quality,
        )?);
        self.files.extend(slot_maps(
            level,
            (l.width, n),
            tile_row,
            tile,
            &l.slots,
            self.slot_png,
        )?);
        if level + 1 < self.sizes.len() {
            let next = halve(&l.codes, &l.slots, (l.width, n), planes);
            drop(l);
            self.pass_down(level + 1, next)?;
        }
        Ok(())
    }
}

/// The plane images of every tile of a band of a coarse level (the band's
/// rows `l`, tile row `tile_row` of the level), coded at `quality`.
fn level_images(
    level: usize,
    l: &Level,
    tile_row: usize,
    planes: usize,
    tile: usize,
    quality: u8,
) -> Result<Vec<WebFile>> {
    let parts = tiles(l.width, l.height, tile);
    (0..parts.len() * planes)
        .into_par_iter()
        .map(|j| {
            let ((x0, y0, tw, th), plane) = (parts[j / planes], j % planes);
            let mut buf = Vec::with_capacity(tw * th);
            for y in y0..y0 + th {
                let row = (y * l.width + x0) * planes + plane;
                buf.extend((0..tw).map(|x| l.codes[row + x * planes]));
            }
            Ok(WebFile {
                name: image_name(level, x0 / tile, tile_row + y0 / tile, plane),
                bytes: encode_tile_at(&buf, tw, th, quality, COARSE_METHOD)?,
            })
        })
        .collect()
}

/// The slot maps of every tile of a band of a level (its `w` × `h` slots,
/// tile row `tile_row` of the level).
fn slot_maps(
    level: usize,
    (w, h): (usize, usize),
    tile_row: usize,
    tile: usize,
    slots: &[u16],
    slot_png: &SlotCoder,
) -> Result<Vec<WebFile>> {
    tiles(w, h, tile)
        .into_par_iter()
        .map(|(x0, y0, tw, th)| {
            let mut buf = Vec::with_capacity(tw * th);
            for y in y0..y0 + th {
                buf.extend_from_slice(&slots[y * w + x0..y * w + x0 + tw]);
            }
            Ok(WebFile {
                name: slots_name(level, x0 / tile, tile_row + y0 / tile),
                bytes: slot_png(&buf, tw, th)?,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_halve_until_one_tile() {
        assert_eq!(levels(100, 40, 512), vec![(100, 40)]);
        assert_eq!(
            levels(2100, 48, 512),
            vec![(2100, 48), (1050, 24), (525, 12), (263, 6)]
        );
        assert_eq!(levels(1025, 1025, 512).last(), Some(&(257, 257)));
    }

    #[test]
    fn halving_keeps_the_majority_slot_and_its_mean_code() {
        // 3 × 2, two planes; the last column has no right neighbour.
        let slots = [1, 1, 4, 2, 1, 4];
        let codes = [
            10, 0, 20, 1, 50, 7, //
            90, 5, 31, 2, 60, 9,
        ];
        let l = halve(&codes, &slots, (3, 2), 2);
        assert_eq!((l.width, l.height), (2, 1));
        // Left block: slot 1 three times (10, 20, 31 → 20.33), plane 1
        // (0, 1, 2 → 1); right block: slot 4 twice (50, 60; 7, 9).
        assert_eq!(l.slots, vec![1, 4]);
        assert_eq!(l.codes, vec![20, 1, 55, 8]);
        // A tie goes to the first child's slot.
        let l = halve(&[3, 5, 7, 9], &[2, 6, 6, 2], (2, 2), 1);
        assert_eq!((l.slots[0], l.codes[0]), (2, 6));
    }

    #[test]
    fn the_pyramid_made_band_by_band_is_the_pyramid_of_whole_levels() {
        use crate::model::plane_coding::{decode_tile, encode_map, encode_tile};
        use crate::progress::Silent;
        // 13 × 9 in tiles of 2: four levels, odd sizes, short last bands.
        let (w, h, planes, tile) = (13, 9, 3, 2);
        let parts = tiles(w, h, tile);
        let px = |x: usize, y: usize, p: usize| ((x * 37 + y * 11 + p * 53) % 200 + 10) as u8;
        let images: Vec<Vec<u8>> = (0..planes * parts.len())
            .map(|j| {
                let (plane, (x0, y0, tw, th)) = (j / parts.len(), parts[j % parts.len()]);
                let mut buf = Vec::new();
                for y in y0..y0 + th {
                    buf.extend((x0..x0 + tw).map(|x| px(x, y, plane)));
                }
                encode_tile(&buf, tw, th, 90).unwrap()
            })
            .collect();
        // The codes as the images give them (the coding is lossy).
        let mut codes = vec![0u8; w * h * planes];
        for (j, img) in images.iter().enumerate() {
            let (plane, (x0, y0, tw, th)) = (j / parts.len(), parts[j % parts.len()]);
            let mut buf = vec![0u8; tw * th];
            decode_tile(img, tw, th, &mut buf, "t").unwrap();
            for (i, &v) in buf.iter().enumerate() {
                codes[((y0 + i / tw) * w + x0 + i % tw) * planes + plane] = v;
            }
        }
        let slots: Vec<u16> = (0..w * h).map(|i| ((i * 7) % 5 / 2) as u16).collect();
        let coded = CodedPlanes {
            quality: 90,
            tile,
            images,
            basis_8bit: None,
        };
        let png = |v: &[u16], w: usize, h: usize| encode_map(v, w, h);
        let step = 3;
        let level0 = |codes| LevelZero {
            size: (w, h),
            planes,
            codes,
            pixel_slot: &slots,
            coded: &coded,
        };
        let from_codes = pyramid(&level0(Some(&codes)), &png, step, &Silent).unwrap();
        let from_planes = pyramid(&level0(None), &png, step, &Silent).unwrap();
        // The whole levels halved and cut into tiles.
        let sizes = levels(w, h, tile);
        assert_eq!(sizes.len(), 4, "{sizes:?}");
        let mut want = std::collections::BTreeMap::new();
        for f in slot_maps(0, (w, h), 0, tile, &slots, &png).unwrap() {
            want.insert(f.name, f.bytes);
        }
        let mut l = halve(&codes, &slots, (w, h), planes);
        for level in 1..sizes.len() {
            assert_eq!((l.width, l.height), sizes[level]);
            for f in level_images(level, &l, 0, planes, tile, 90).unwrap() {
                want.insert(f.name, f.bytes);
            }
            for f in slot_maps(level, (l.width, l.height), 0, tile, &l.slots, &png).unwrap() {
                want.insert(f.name, f.bytes);
            }
            l = halve(&l.codes, &l.slots, (l.width, l.height), planes);
        }
        for (j, img) in coded.images.iter().enumerate() {
            let (x, y, _, _) = parts[j % parts.len()];
            want.insert(
                image_name(0, x / tile, y / tile, j / parts.len()),
                img.clone(),
            );
        }
        let strided: Vec<u8> = (0..h)
            .step_by(step)
            .flat_map(|y| (0..w).step_by(step).map(move |x| (y, x)))
            .flat_map(|(y, x)| codes[(y * w + x) * planes..(y * w + x + 1) * planes].to_vec())
            .collect();
        for p in [from_codes, from_planes] {
            assert_eq!(p.levels, sizes);
            assert_eq!(p.sample, strided);
            let n = p.files.len();
            let got: std::collections::BTreeMap<_, _> =
                p.files.into_iter().map(|f| (f.name, f.bytes)).collect();
            assert_eq!(got.len(), n, "a file named twice");
            assert!(got == want, "the band-by-band pyramid differs");
        }
    }
}
