//! Coded storage of a model's per-pixel planes: the 8-bit coefficient
//! planes as lossy WebP images, the cluster and angle-bin maps as PNG.
//!
//! Why WebP (libwebp, through `libwebp-sys`): a coefficient plane is an
//! image with the scene's spatial structure, so an image coder removes what
//! an 8-bit array stores raw; WebP's lossy mode (VP8) is decoded natively by
//! every browser the viewer targets and its decoder is *normative*: an
//! integer inverse transform, so the CLI (libwebp) and a browser recover the
//! same luma codes bit for bit, which a JPEG's IDCT does not promise (the
//! viewer's pixels equal the CLI's). Measured on the shared POV-Ray dome
//! (docs/results.md, `bench/coded-planes.sh`): at equal held-out PSNR the
//! WebP planes took fewer bytes than baseline JPEG planes of the same codes.
//! Against AVIF, JPEG XL and JPEG 2000 on the same 8-bit codes
//! (`bench/codec-study.sh`; bench/README.md, "Codecs for coefficient
//! planes"): AVIF (4:0:0, libaom) is the best, 10–50 % fewer bytes at
//! WebP's held-out PSNR, but within the byte targets that is 0.01–0.05 dB
//! and meets neither (on the relief even the codes stored raw fall short);
//! JPEG XL is ahead on the dome, behind on the relief; JPEG 2000 behind.
//! So WebP stays: a small C library already linked, decoded exactly by
//! every browser into the canvas's 8 bits. (10-bit AVIF planes meet the
//! dome's target: a change of format.)
//!
//! A plane is coded as the luma of a 4:2:0 picture with neutral chroma
//! (128): a browser turns it into RGB with libwebp's BT.601 limited-range
//! conversion, which maps luma 16..=235 one to one onto 0..=255 (R = B,
//! see [`luma_to_rgb`]), so codes are kept to [`CODE_LEVELS`] levels and
//! stored as luma `16 + code`; decoded luma is clamped to that range here
//! as the browser's conversion clamps it.

use crate::{Error, Result};
use libwebp_sys as webp;

/// Levels a coded plane's codes take (0..=219, stored as luma 16..=235).
pub const CODE_LEVELS: usize = 220;
/// Luma of code 0.
pub const LUMA_OFFSET: u8 = 16;
/// The largest side of one WebP image (the format's limit is 16383).
pub const MAX_TILE: usize = 16383;

/// Tile side of the coded planes of an image wider or taller than
/// [`TILED_SIDE`]: the web viewer's pyramid is cut in tiles of this side,
/// so its full-resolution level is the model's own images. Tiles cost
/// little: a 2400×1800 relief dome's default file (P = 30, 16 clusters,
/// q95) is 1.6 % larger in 512-px tiles than coded whole (0.976 against
/// 0.960 B/px, the same choice of P and quality), and its compress took
/// 27.9 against 26.9 s.
pub const PYRAMID_TILE: usize = 512;
/// The largest side of an image whose planes are coded whole (up to
/// [`MAX_TILE`]); past it they are cut into [`PYRAMID_TILE`] tiles. 2048:
/// an image the viewer holds on the GPU whole (its planes' texture layers
/// of 4 Mpx); a bigger one it shows as a tile pyramid, fetching and
/// relighting only what is in view.
pub const TILED_SIDE: usize = 2048;

/// Tile side of a `width` × `height` image's coded planes.
pub fn plane_tile(width: usize, height: usize) -> usize {
    if width.max(height) > TILED_SIDE {
        PYRAMID_TILE
    } else {
        MAX_TILE
    }
}

/// The tiles of a `width` × `height` plane of tile side `tile`: (x, y, w, h)
/// in raster order.
pub fn tiles(width: usize, height: usize, tile: usize) -> Vec<(usize, usize, usize, usize)> {
    let tile = tile.max(1);
    let mut out = Vec::new();
    for y in (0..height).step_by(tile) {
        for x in (0..width).step_by(tile) {
            out.push((x, y, tile.min(width - x), tile.min(height - y)));
        }
    }
    out
}

/// libwebp's effort (0 fastest – 6 smallest) for the planes of a `width` ×
/// `height` image: 6 for an image of less than [`LARGE_PIXELS`],
/// [`LARGE_METHOD`] for a larger one coded whole, [`TILED_METHOD`] where
/// the planes are cut into tiles (a big image, whose coding time counts).
pub fn plane_method(width: usize, height: usize) -> u8 {
    if plane_tile(width, height) < MAX_TILE {
        TILED_METHOD
    } else if width * height >= LARGE_PIXELS {
        LARGE_METHOD
    } else {
        6
    }
}

/// Pixels from which an image's planes, coded whole, are coded at
/// [`LARGE_METHOD`]: below it the coding is a few seconds of a compress
/// (the shared 480×320 dome: 1.2 s of 20 s), so the bytes come first.
pub const LARGE_PIXELS: usize = 1_000_000;

/// libwebp's effort for the planes of an image of [`LARGE_PIXELS`] or more
/// coded whole ([`plane_method`]). Method 6 runs the trellis quantiser in
/// every intra mode's rate–distortion search, 5 only on the mode chosen.
/// Measured (bench/README.md, issue 37, "WebP method 5"): on the
/// 1024×1024 × 349 PFM set (P = 172, 14 clusters, q95) the chooser's crop
/// codings took 23.2 s at 5 against 42.8 s at 6 and the planes 16.5
/// against 32.0 s, for a file 1.5 % larger; on the small scenes at 5 the
/// files were 1.2–2.8 % larger and held-out PSNR 0.00–0.03 dB lower (eq. 17
/// under skies 0.01–0.09 dB), where the coding is a few seconds either way.
pub const LARGE_METHOD: u8 = 5;

/// libwebp's effort for a tiled image's planes ([`plane_method`]). Coding
/// the planes was as long as the projection on an 80 Mpx dome (~170 of
/// 382 s). Measured on a 2400×1800 relief dome (49 JPEG lights in rings,
/// 20 held out between them; the default compress, P = 30, 16 clusters,
/// q95; bench/README.md, issue 37): method 6 coded the 30 planes in
/// 11.2 s, 1.005 B/px of file, 32.082 dB held out; 5 in 9.9 s, 1.028,
/// 32.074; 4 in 11.4 s, 1.082, 32.073; 2 in 4.6 s, 1.102, 32.045; 1 in
/// 4.0 s, 1.131, 32.044; 0 in 3.3 s, 1.197, 32.044. Methods 3–6 search
/// intra modes by rate and distortion at about the same cost here; 2 is
/// the fastest before the bytes grow faster than the time falls.
pub const TILED_METHOD: u8 = 2;

/// Codes one tile of codes (each `< CODE_LEVELS`, row-major, `w` × `h`) as a
/// lossy WebP image of quality `quality` (0–100), at libwebp's slowest,
/// smallest setting (that of a small image's planes, [`plane_method`]).
pub fn encode_tile(codes: &[u8], w: usize, h: usize, quality: u8) -> Result<Vec<u8>> {
    // Method 6 (trellis quantisation in the RD search): against method 4,
    // 5–8 % fewer bytes at equal or better PSNR (shared POV-Ray dome P = 60
    // q95: 3.33 against 3.52 B/px, 22.27 against 22.26 dB held out; relief
    // coin 4.82 against 5.25, 32.59 against 32.53), for ~15 % more encoding
    // time on the 4000×3000 dome's 30 planes (11.8 against 10.2 s on 2
    // cores).
    encode_tile_at(codes, w, h, quality, 6)
}

/// [`encode_tile`] at libwebp's effort `method` (0 fastest – 6 smallest).
pub fn encode_tile_at(
    codes: &[u8],
    w: usize,
    h: usize,
    quality: u8,
    method: u8,
) -> Result<Vec<u8>> {
    let fail = |what: &str| Error::Invalid(format!("WebP coding of a {w}×{h} plane: {what}"));
    if w == 0 || h == 0 || w > MAX_TILE || h > MAX_TILE || codes.len() != w * h {
        return Err(fail("size out of range"));
    }
    let mut config = webp::WebPConfig::new().map_err(|_| fail("libwebp version mismatch"))?;
    config.quality = quality.min(100) as f32;
    // Spatial noise shaping moves bits by a perceptual measure of a photo;
    // a coefficient plane is scored by squared error, so it is off.
    config.sns_strength = 0;
    config.method = method.min(6) as i32;
    let mut pic = webp::WebPPicture::new().map_err(|_| fail("libwebp version mismatch"))?;
    pic.use_argb = 0;
    pic.colorspace = webp::WebPEncCSP::WEBP_YUV420;
    pic.width = w as i32;
    pic.height = h as i32;
    // SAFETY: the picture was initialised by WebPPictureInit; WebPPictureAlloc
    // gives planes of the stated size and strides, written within them below;
    // the writer's memory outlives WebPEncode and both are freed once.
    unsafe {
        if webp::WebPPictureAlloc(&mut pic) == 0 {
            return Err(fail("out of memory"));
        }
        let ys = pic.y_stride as usize;
        for (r, row) in codes.chunks_exact(w).enumerate() {
            let dst = std::slice::from_raw_parts_mut(pic.y.add(r * ys), w);
            for (d, &c) in dst.iter_mut().zip(row) {
                *d = c.min((CODE_LEVELS - 1) as u8) + LUMA_OFFSET;
            }
        }
        let uvs = pic.uv_stride as usize;
        let (uw, uh) = (w.div_ceil(2), h.div_ceil(2));
        for r in 0..uh {
            std::slice::from_raw_parts_mut(pic.u.add(r * uvs), uw).fill(128);
            std::slice::from_raw_parts_mut(pic.v.add(r * uvs), uw).fill(128);
        }
        let mut writer = std::mem::MaybeUninit::<webp::WebPMemoryWriter>::uninit();
        webp::WebPMemoryWriterInit(writer.as_mut_ptr());
        let mut writer = writer.assume_init();
        pic.writer = Some(webp::WebPMemoryWrite);
        pic.custom_ptr = &mut writer as *mut webp::WebPMemoryWriter as *mut std::ffi::c_void;
        let ok = webp::WebPEncode(&config, &mut pic);
        let code = pic.error_code;
        webp::WebPPictureFree(&mut pic);
        let out = if ok != 0 && !writer.mem.is_null() {
            Ok(std::slice::from_raw_parts(writer.mem, writer.size).to_vec())
        } else {
            Err(fail(&format!("libwebp failed ({code:?})")))
        };
        webp::WebPMemoryWriterClear(&mut writer);
        out
    }
}

/// Decodes one tile coded by [`encode_tile`] (any lossy WebP of that size)
/// into codes `out` (`w` × `h`): luma clamped to 16..=235, minus 16, as a
/// browser's RGB conversion clamps it. `what` names the tile in errors.
pub fn decode_tile(data: &[u8], w: usize, h: usize, out: &mut [u8], what: &str) -> Result<()> {
    let bad = |d: String| Error::Invalid(format!("{what}: {d}"));
    if out.len() != w * h {
        return Err(bad("wrong output size".into()));
    }
    let (mut dw, mut dh, mut stride, mut uv_stride) = (0i32, 0i32, 0i32, 0i32);
    let (mut u, mut v) = (std::ptr::null_mut(), std::ptr::null_mut());
    // SAFETY: libwebp reads `data` within its length and returns planes of
    // the reported size and strides (or null), freed once with WebPFree.
    unsafe {
        let y = webp::WebPDecodeYUV(
            data.as_ptr(),
            data.len(),
            &mut dw,
            &mut dh,
            &mut u,
            &mut v,
            &mut stride,
            &mut uv_stride,
        );
        if y.is_null() {
            return Err(bad("not a readable WebP image".into()));
        }
        let result = if dw as usize != w || dh as usize != h {
            Err(bad(format!("a {dw}×{dh} image where {w}×{h} is expected")))
        } else {
            for r in 0..h {
                let src = std::slice::from_raw_parts(y.add(r * stride as usize), w);
                for (d, &l) in out[r * w..(r + 1) * w].iter_mut().zip(src) {
                    *d = l.clamp(LUMA_OFFSET, LUMA_OFFSET + (CODE_LEVELS - 1) as u8) - LUMA_OFFSET;
                }
            }
            Ok(())
        };
        webp::WebPFree(y as *mut std::ffi::c_void);
        result
    }
}

/// libwebp's luma to red (and blue) of a neutral-chroma pixel, as the
/// browsers' decoders (libwebp's `VP8YUVToR` with v = 128) compute it: the
/// viewer inverts this table.
pub fn luma_to_rgb(y: u8) -> u8 {
    let mult_hi = |v: i32, c: i32| (v * c) >> 8;
    let r = mult_hi(y as i32, 19077) + mult_hi(128, 26149) - 14234;
    (r >> 6).clamp(0, 255) as u8
}

/// A map of small integers (cluster ids, angle bins) as a lossless PNG:
/// 8-bit grey when every value is below 256, else 16-bit.
pub fn encode_map(values: &[u16], w: usize, h: usize) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    let fail = |e: image::ImageError| Error::Invalid(format!("PNG coding of a {w}×{h} map: {e}"));
    let mut out = Vec::new();
    let encoder = image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Best,
        image::codecs::png::FilterType::Adaptive,
    );
    if values.iter().all(|&v| v < 256) {
        let bytes: Vec<u8> = values.iter().map(|&v| v as u8).collect();
        encoder
            .write_image(&bytes, w as u32, h as u32, image::ExtendedColorType::L8)
            .map_err(fail)?;
    } else {
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_ne_bytes()).collect();
        encoder
            .write_image(&bytes, w as u32, h as u32, image::ExtendedColorType::L16)
            .map_err(fail)?;
    }
    Ok(out)
}

/// Decodes a map of [`encode_map`], `w` × `h`; `what` names it in errors.
pub fn decode_map(data: &[u8], w: usize, h: usize, what: &str) -> Result<Vec<u16>> {
    let bad = |d: String| Error::Invalid(format!("{what}: {d}"));
    let mut reader =
        image::ImageReader::with_format(std::io::Cursor::new(data), image::ImageFormat::Png);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(w as u32);
    limits.max_image_height = Some(h as u32);
    limits.max_alloc = Some((w * h * 4 + (1 << 20)) as u64);
    reader.limits(limits);
    let img = reader
        .decode()
        .map_err(|e| bad(format!("not a readable PNG map ({e})")))?;
    if (img.width() as usize, img.height() as usize) != (w, h) {
        return Err(bad(format!(
            "a {}×{} map where {w}×{h} is expected",
            img.width(),
            img.height()
        )));
    }
    Ok(match img {
        image::DynamicImage::ImageLuma8(g) => g.into_raw().into_iter().map(u16::from).collect(),
        image::DynamicImage::ImageLuma16(g) => g.into_raw(),
        other => {
            return Err(bad(format!(
                "a {:?} PNG where grey is expected",
                other.color()
            )));
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(w: usize, h: usize) -> Vec<u8> {
        (0..w * h)
            .map(|i| (((i % w) * 3 + (i / w) * 5) % CODE_LEVELS) as u8)
            .collect()
    }

    #[test]
    fn big_images_are_tiled_for_the_pyramid() {
        assert_eq!(plane_tile(2048, 2048), MAX_TILE);
        assert_eq!(plane_tile(2049, 10), PYRAMID_TILE);
        assert_eq!(plane_tile(10, 10_000), PYRAMID_TILE);
    }

    #[test]
    fn big_images_planes_are_coded_at_faster_efforts() {
        assert_eq!(plane_method(999, 1000), 6);
        assert_eq!(plane_method(1000, 1000), LARGE_METHOD);
        assert_eq!(plane_method(2048, 1536), LARGE_METHOD);
        assert_eq!(plane_method(2049, 100), TILED_METHOD);
        const { assert!(TILED_METHOD < LARGE_METHOD && LARGE_METHOD < 6) };
        // Every effort gives a tile the decoder reads back closely.
        let (w, h) = (64, 48);
        let codes: Vec<u8> = (0..w * h)
            .map(|i| (100.0 + 60.0 * ((i % w) as f64 / 9.0).sin()) as u8)
            .collect();
        for method in [TILED_METHOD, LARGE_METHOD, 6] {
            let data = encode_tile_at(&codes, w, h, 95, method).unwrap();
            let mut back = vec![0u8; w * h];
            decode_tile(&data, w, h, &mut back, "tile").unwrap();
            let worst = codes.iter().zip(&back).map(|(&a, &b)| a.abs_diff(b)).max();
            assert!(worst.unwrap() <= 4, "method {method}: {worst:?}");
        }
    }

    #[test]
    fn tiles_cover_the_plane() {
        let t = tiles(10, 7, 4);
        assert_eq!(t.len(), 6);
        assert_eq!(t[5], (8, 4, 2, 3));
        let area: usize = t.iter().map(|t| t.2 * t.3).sum();
        assert_eq!(area, 70);
    }

    #[test]
    fn webp_round_trip_is_close_and_exact_at_flat_planes() {
        let (w, h) = (37, 23);
        let codes: Vec<u8> = (0..w * h)
            .map(|i| (100.0 + 60.0 * ((i % w) as f64 / 9.0).sin()) as u8)
            .collect();
        let data = encode_tile(&codes, w, h, 95).unwrap();
        let mut back = vec![0u8; w * h];
        decode_tile(&data, w, h, &mut back, "test").unwrap();
        let worst = codes
            .iter()
            .zip(&back)
            .map(|(&a, &b)| (a as i32 - b as i32).abs())
            .max()
            .unwrap();
        assert!(worst <= 4, "worst code error {worst}");
        let flat = vec![57u8; w * h];
        let data = encode_tile(&flat, w, h, 50).unwrap();
        decode_tile(&data, w, h, &mut back, "test").unwrap();
        assert!(back.iter().all(|&c| c == 57));
        // Smaller at lower quality.
        let ramp = ramp(64, 64);
        let hi = encode_tile(&ramp, 64, 64, 95).unwrap().len();
        let lo = encode_tile(&ramp, 64, 64, 30).unwrap().len();
        assert!(lo < hi, "{lo} ≥ {hi}");
    }

    #[test]
    fn decode_refuses_garbage_and_wrong_sizes() {
        let mut out = vec![0u8; 16];
        assert!(decode_tile(b"RIFF....WEBPVP8 ", 4, 4, &mut out, "t").is_err());
        let data = encode_tile(&[5; 16], 4, 4, 80).unwrap();
        let e = decode_tile(&data, 8, 2, &mut [0; 16], "plane 3")
            .unwrap_err()
            .to_string();
        assert!(e.contains("plane 3") && e.contains("4×4"), "{e}");
    }

    #[test]
    fn browser_conversion_is_one_to_one_on_the_code_range() {
        let reds: Vec<u8> = (0..CODE_LEVELS)
            .map(|c| luma_to_rgb(c as u8 + LUMA_OFFSET))
            .collect();
        assert_eq!(reds[0], 0);
        assert_eq!(reds[CODE_LEVELS - 1], 255);
        assert!(reds.windows(2).all(|p| p[0] < p[1]));
    }

    #[test]
    fn maps_round_trip_in_8_and_16_bits() {
        let small: Vec<u16> = (0..60).map(|i| (i % 7) as u16).collect();
        let png = encode_map(&small, 10, 6).unwrap();
        assert_eq!(decode_map(&png, 10, 6, "m").unwrap(), small);
        let big: Vec<u16> = (0..60).map(|i| (i * 1000) as u16).collect();
        let png = encode_map(&big, 10, 6).unwrap();
        assert_eq!(decode_map(&png, 10, 6, "m").unwrap(), big);
        assert!(decode_map(&png, 6, 10, "m").is_err());
        assert!(decode_map(b"nope", 10, 6, "m").is_err());
    }
}
