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
//! the model's plane quality.
//!
//! Files: `tiles/L/C_R_S.webp`, plane S (s·P + k) of the tile in column C,
//! row R of level L; `tiles/L/C_R.png`, its per-pixel slots (as `bins.png`
//! of a whole-image export). `model.json` gives the patterns and each
//! level's size.
//!
//! [`TILED_SIDE`]: crate::model::plane_coding::TILED_SIDE
//! [`PYRAMID_TILE`]: crate::model::plane_coding::PYRAMID_TILE

use crate::model::CodedPlanes;
use crate::model::plane_coding::{encode_tile, tiles};
use crate::web::export::WebFile;
use crate::{Error, Result};
use rayon::prelude::*;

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
}

/// The pyramid of a coded model of `w` × `h` pixels: `codes` its decoded
/// codes (`[pixel][plane]`, `planes` a pixel), `pixel_slot` each pixel's
/// slot, `coded` its plane images (level 0), and `slot_png` the coder of a
/// tile's slot map (the same kind for every tile).
pub(crate) fn pyramid(
    (w, h): (usize, usize),
    planes: usize,
    codes: &[u8],
    pixel_slot: &[u16],
    coded: &CodedPlanes,
    slot_png: &SlotCoder,
) -> Result<Pyramid> {
    let tile = coded.tile;
    let parts = tiles(w, h, tile);
    if coded.images.len() != planes * parts.len() || codes.len() != w * h * planes {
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
    files.extend(slot_maps(0, (w, h), tile, pixel_slot, slot_png)?);
    let mut below: Option<Level> = None;
    for level in 1..sizes.len() {
        let next = match &below {
            None => halve(codes, pixel_slot, (w, h), planes),
            Some(b) => halve(&b.codes, &b.slots, (b.width, b.height), planes),
        };
        files.extend(level_images(level, &next, planes, tile, coded.quality)?);
        files.extend(slot_maps(
            level,
            (next.width, next.height),
            tile,
            &next.slots,
            slot_png,
        )?);
        below = Some(next);
    }
    Ok(Pyramid {
        files,
        levels: sizes,
        tile,
    })
}

/// The plane images of every tile of a coarse level, coded at `quality`.
fn level_images(
    level: usize,
    l: &Level,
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
                name: image_name(level, x0 / tile, y0 / tile, plane),
                bytes: encode_tile(&buf, tw, th, quality)?,
            })
        })
        .collect()
}

/// The slot maps of every tile of a level.
fn slot_maps(
    level: usize,
    (w, h): (usize, usize),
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
                name: slots_name(level, x0 / tile, y0 / tile),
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
}
