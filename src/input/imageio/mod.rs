//! Reading and writing pictures: Radiance .hdr, OpenEXR, PFM, PNG (8/16-bit),
//! JPEG and TIFF, all as linear RGB f32 in memory.
//!
//! Float formats (.exr, .hdr, .pfm, float TIFF) are linear. 8/16-bit integer
//! formats are sRGB-encoded unless the caller says [`Encoding::Linear`].

pub mod color;

use crate::input::imageio::color::{aces_filmic, linear_to_srgb, srgb_to_linear};
use crate::{Error, Result};
use image::{DynamicImage, ImageDecoder, ImageEncoder, ImageReader};
use rayon::prelude::*;
use std::fs::File;
use std::io::{BufRead, BufReader, Cursor, ErrorKind, Read, Seek, SeekFrom, Write};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

/// A linear RGB picture, row-major, row 0 at the top, pixels interleaved RGB.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `width * height * 3` linear values.
    pub pixels: Vec<f32>,
}

impl RgbImage {
    /// A black picture.
    pub fn new(width: usize, height: usize) -> Self {
        RgbImage {
            width,
            height,
            pixels: vec![0.0; width * height * 3],
        }
    }
}

/// How 8/16-bit integer samples map to linear values (reading), or how
/// display-referred outputs are encoded (writing).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Encoding {
    /// The sRGB transfer function (the default for PNG/JPEG/TIFF).
    #[default]
    Srgb,
    /// Samples are linear already.
    Linear,
}

/// Tone map for display-referred outputs (PNG/JPEG).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ToneMap {
    /// Exposure, then clamp to [0, 1].
    #[default]
    Clamp,
    /// Exposure, then the ACES filmic curve.
    Aces,
}

/// Options for writing pictures. They affect only 8/16-bit outputs; EXR, HDR,
/// PFM and float TIFF are written linear and unchanged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WriteOptions {
    /// Exposure in stops: values are multiplied by 2^exposure before encoding.
    pub exposure_ev: f32,
    /// Tone map applied after exposure.
    pub tonemap: ToneMap,
    /// Transfer function of the encoded integer values.
    pub encoding: Encoding,
}

impl Default for WriteOptions {
    fn default() -> Self {
        WriteOptions {
            exposure_ev: 0.0,
            tonemap: ToneMap::Clamp,
            encoding: Encoding::Srgb,
        }
    }
}

/// Largest picture accepted when reading, in pixels (guards against
/// decompression bombs and absurd headers).
pub const MAX_PIXELS: usize = 1 << 28;

/// The extensions accepted, for error messages.
const SUPPORTED: &str = ".exr, .hdr (.pic, .rgbe), .pfm, .png, .jpg/.jpeg, .tif/.tiff";

/// Picture file formats known by extension (case-insensitive): exr, hdr (also
/// .pic/.rgbe), pfm, png, jpg/jpeg, tif/tiff.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// OpenEXR (`.exr`), linear float.
    Exr,
    /// Radiance RGBE (`.hdr`, `.pic`, `.rgbe`), linear float.
    Hdr,
    /// Portable float map (`.pfm`), linear float.
    Pfm,
    /// PNG (`.png`), 8 or 16-bit integer.
    Png,
    /// JPEG (`.jpg`, `.jpeg`), 8-bit integer.
    Jpeg,
    /// TIFF (`.tif`, `.tiff`), 8/16-bit integer or 32-bit float.
    Tiff,
}

impl Format {
    /// The format named by the extension of `path` (case-insensitive), or
    /// `None` when the extension is missing or unknown.
    pub fn from_path(path: &Path) -> Option<Format> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        Some(match ext.as_str() {
            "exr" => Format::Exr,
            "hdr" | "pic" | "rgbe" => Format::Hdr,
            "pfm" => Format::Pfm,
            "png" => Format::Png,
            "jpg" | "jpeg" => Format::Jpeg,
            "tif" | "tiff" => Format::Tiff,
            _ => return None,
        })
    }

    /// true for the float (linear, scene-referred) formats exr, hdr, pfm.
    pub fn is_float(self) -> bool {
        matches!(self, Format::Exr | Format::Hdr | Format::Pfm)
    }

    /// A short human-readable name ("EXR", "HDR", "PFM", "PNG", "JPEG", "TIFF").
    pub fn name(self) -> &'static str {
        match self {
            Format::Exr => "EXR",
            Format::Hdr => "HDR",
            Format::Pfm => "PFM",
            Format::Png => "PNG",
            Format::Jpeg => "JPEG",
            Format::Tiff => "TIFF",
        }
    }

    /// The `image` crate's format for the formats it decodes for us.
    fn image_format(self) -> image::ImageFormat {
        match self {
            Format::Png => image::ImageFormat::Png,
            Format::Jpeg => image::ImageFormat::Jpeg,
            Format::Tiff => image::ImageFormat::Tiff,
            Format::Hdr => image::ImageFormat::Hdr,
            Format::Exr => image::ImageFormat::OpenExr,
            Format::Pfm => image::ImageFormat::Pnm,
        }
    }
}

/// The format of `path` from its extension, or an error naming the extension
/// and listing the supported ones.
fn format_of(path: &Path) -> Result<Format> {
    Format::from_path(path).ok_or_else(|| {
        let detail = match path.extension() {
            Some(ext) => format!(
                "unknown picture extension \".{}\": supported are {SUPPORTED}",
                ext.to_string_lossy()
            ),
            None => format!("no file extension to tell the picture format: use one of {SUPPORTED}"),
        };
        Error::format(path, detail)
    })
}

fn open(path: &Path) -> Result<File> {
    File::open(path).map_err(|e| Error::io(path, e))
}

/// Runs a decoder, turning a panic inside it into an [`Error::Format`].
fn guarded<T>(path: &Path, format: Format, f: impl FnOnce() -> Result<T>) -> Result<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(result) => result,
        Err(_) => Err(Error::format(
            path,
            format!(
                "the {} decoder failed on corrupt data: re-export the image",
                format.name()
            ),
        )),
    }
}

/// Checks a picture size against [`MAX_PIXELS`] before anything is allocated.
fn check_size(path: &Path, format: Format, width: usize, height: usize) -> Result<()> {
    if width == 0 || height == 0 {
        return Err(Error::format(
            path,
            format!(
                "{} image is empty ({width}x{height} pixels): re-export the image",
                format.name()
            ),
        ));
    }
    if (width as u128) * (height as u128) > MAX_PIXELS as u128 {
        return Err(Error::format(
            path,
            format!(
                "{} image of {width}x{height} pixels is over the limit of {MAX_PIXELS} pixels: \
                 crop or downscale it",
                format.name()
            ),
        ));
    }
    Ok(())
}

/// Decoder limits for the `image` crate: no allocation beyond 16 bytes per
/// pixel of the largest accepted picture.
fn limits() -> image::Limits {
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(MAX_PIXELS as u64 * 16);
    limits
}

/// An `image` crate error as one of ours, naming the file.
fn image_error(path: &Path, format: Format, err: image::ImageError) -> Error {
    use image::ImageError as E;
    let name = format.name();
    match err {
        E::IoError(io) if io.kind() == ErrorKind::UnexpectedEof => Error::format(
            path,
            format!("truncated {name} data (the file ends early): re-export or re-copy the image"),
        ),
        E::IoError(io) => Error::io(path, io),
        E::Limits(e) => Error::format(
            path,
            format!(
                "{name} image too large to read ({e}; the limit is {MAX_PIXELS} pixels): \
                 crop or downscale it"
            ),
        ),
        E::Unsupported(e) => Error::format(
            path,
            format!(
                "unsupported {name} variant ({e}): {}",
                if format == Format::Hdr {
                    "re-save it as RGBE in the standard \"-Y height +X width\" orientation"
                } else {
                    "re-export it as 8/16-bit RGB"
                }
            ),
        ),
        E::Decoding(e) => Error::format(
            path,
            format!("truncated or corrupt {name} data ({e}): re-export the image"),
        ),
        other => Error::format(
            path,
            format!("cannot read {name} data ({other}): re-export the image"),
        ),
    }
}

/// An `image` crate error while writing.
fn image_write_error(path: &Path, format: Format, err: image::ImageError) -> Error {
    match err {
        image::ImageError::IoError(io) => Error::io(path, io),
        other => Error::format(path, format!("cannot encode {}: {other}", format.name())),
    }
}

/// An `exr` crate error as one of ours, naming the file.
fn exr_error(path: &Path, err: exr::error::Error) -> Error {
    use exr::error::Error as E;
    match err {
        E::Io(io) if io.kind() == ErrorKind::UnexpectedEof => Error::format(
            path,
            "truncated EXR data (the file ends early): re-export or re-copy the image",
        ),
        E::Io(io) => Error::io(path, io),
        E::NotSupported(m) => Error::format(
            path,
            format!("unsupported EXR feature ({m}): re-export it as a flat (non-deep) RGB EXR"),
        ),
        E::Invalid(m) => Error::format(
            path,
            format!("truncated or corrupt EXR data ({m}): re-export the image"),
        ),
        E::Aborted => Error::format(path, "reading the EXR was aborted"),
    }
}

/// An `image` crate reader for PNG/JPEG/TIFF. The extension picks the format,
/// but the file's magic bytes win (a PNG named `.jpg` still reads).
fn image_reader<R: BufRead + Seek>(
    path: &Path,
    format: Format,
    source: R,
) -> Result<ImageReader<R>> {
    let reader = ImageReader::with_format(source, format.image_format());
    let mut reader = reader
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?;
    reader.limits(limits());
    Ok(reader)
}

/// Reads width and height from the header only, without decoding pixels
/// (cheap), and checks them against [`MAX_PIXELS`] (checked arithmetic), so
/// an absurd header is refused before anything is allocated.
///
/// Errors as [`read_rgb`].
pub fn read_dimensions(path: &Path) -> Result<(usize, usize)> {
    let format = format_of(path)?;
    let file = open(path)?;
    let (width, height) = header_dimensions(path, format, file)?;
    check_size(path, format, width, height)?;
    Ok((width, height))
}

fn header_dimensions(path: &Path, format: Format, file: File) -> Result<(usize, usize)> {
    guarded(path, format, || match format {
        Format::Exr => {
            let meta = exr::meta::MetaData::read_from_buffered(BufReader::new(file), false)
                .map_err(|e| exr_error(path, e))?;
            let header = meta
                .headers
                .first()
                .ok_or_else(|| Error::format(path, "EXR file has no image parts: re-export it"))?;
            Ok((header.layer_size.x(), header.layer_size.y()))
        }
        Format::Pfm => {
            let header = pfm_header(path, &mut BufReader::new(file))?;
            Ok((header.width, header.height))
        }
        Format::Hdr => {
            let decoder = image::codecs::hdr::HdrDecoder::new_nonstrict(BufReader::new(file))
                .map_err(|e| image_error(path, format, e))?;
            let (w, h) = decoder.dimensions();
            Ok((w as usize, h as usize))
        }
        Format::Png | Format::Jpeg | Format::Tiff => {
            let (w, h) = image_reader(path, format, BufReader::new(file))?
                .into_dimensions()
                .map_err(|e| image_error(path, format, e))?;
            Ok((w as usize, h as usize))
        }
    })
}

/// Reads a picture as linear RGB f32. Integer samples (8/16-bit PNG/JPEG/TIFF)
/// are decoded with `integer_encoding` (sRGB by default in callers). Grey
/// images are expanded to RGB, alpha is dropped, float TIFF is linear. Errors
/// name the file: unreadable/missing file (Error::Io), unknown extension,
/// truncated or corrupt data, images over MAX_PIXELS (Error::Format, saying
/// what to do). Values are returned as they are (NaN/Inf included: the caller
/// decides); do not panic on any input.
///
/// EXR: the first layer's data window, channels `R`, `G`, `B` (or a lone `Y`,
/// as grey), any compression the `exr` crate decodes (DWAA/DWAB included).
/// HDR: `-Y H +X W` orientation only; the `EXPOSURE` header is ignored. PFM:
/// either endianness; the magnitude of the scale is ignored. JPEG EXIF
/// orientation is not applied.
pub fn read_rgb(path: &Path, integer_encoding: Encoding) -> Result<RgbImage> {
    let format = format_of(path)?;
    let file = open(path)?;
    guarded(path, format, || match format {
        Format::Exr => read_exr(path, file),
        Format::Pfm => read_pfm(path, file),
        Format::Hdr => {
            let mut decoder = image::codecs::hdr::HdrDecoder::new_nonstrict(BufReader::new(file))
                .map_err(|e| image_error(path, format, e))?;
            let (w, h) = decoder.dimensions();
            check_size(path, format, w as usize, h as usize)?;
            decoder
                .set_limits(limits())
                .map_err(|e| image_error(path, format, e))?;
            let image =
                DynamicImage::from_decoder(decoder).map_err(|e| image_error(path, format, e))?;
            Ok(dynamic_to_rgb(image, integer_encoding))
        }
        Format::Png | Format::Jpeg | Format::Tiff => {
            let mut source = BufReader::new(file);
            let magic = source.fill_buf().map_err(|e| Error::io(path, e))?;
            let image = if magic.starts_with(&[0xFF, 0xD8]) {
                // JPEG data (whatever the name): decoders fill a cut-off
                // scan with grey and report no error, so the file is read
                // once, its segments walked, then decoded from memory.
                let mut bytes = Vec::new();
                source
                    .read_to_end(&mut bytes)
                    .map_err(|e| Error::io(path, e))?;
                jpeg_structure(&bytes).map_err(|what| {
                    Error::format(
                        path,
                        format!("JPEG file is damaged: {what}; re-copy or re-export the image"),
                    )
                })?;
                decode_image(path, format, Cursor::new(bytes))?
            } else {
                decode_image(path, format, source)?
            };
            Ok(dynamic_to_rgb(image, integer_encoding))
        }
    })
}

/// Decodes a PNG/JPEG/TIFF from `source`, its size checked against
/// [`MAX_PIXELS`] before the pixels are decoded.
fn decode_image<R: BufRead + Seek>(path: &Path, format: Format, source: R) -> Result<DynamicImage> {
    let decoder = image_reader(path, format, source)?
        .into_decoder()
        .map_err(|e| image_error(path, format, e))?;
    let (w, h) = decoder.dimensions();
    check_size(path, format, w as usize, h as usize)?;
    DynamicImage::from_decoder(decoder).map_err(|e| image_error(path, format, e))
}

/// Walks a JPEG's marker segments (and the entropy-coded data after each
/// start-of-scan) up to the end-of-image marker; `Err` says what is wrong.
/// Bytes after the end-of-image marker (camera trailers) are ignored.
pub fn jpeg_structure(b: &[u8]) -> std::result::Result<(), &'static str> {
    const CUT: &str = "the data end before the end-of-image marker (the file is truncated)";
    if b.len() < 2 || b[0] != 0xFF || b[1] != 0xD8 {
        return Err("no start-of-image marker");
    }
    let mut i = 2;
    loop {
        if i >= b.len() {
            return Err(CUT);
        }
        if b[i] != 0xFF {
            return Err("a segment marker is missing (corrupt data)");
        }
        while i < b.len() && b[i] == 0xFF {
            i += 1; // fill bytes
        }
        let Some(&marker) = b.get(i) else {
            return Err(CUT);
        };
        i += 1;
        match marker {
            0xD9 => return Ok(()),
            0x01 | 0xD0..=0xD7 => continue, // no length
            0xD8 => return Err("a second start-of-image marker (corrupt data)"),
            _ => {
                let (Some(&hi), Some(&lo)) = (b.get(i), b.get(i + 1)) else {
                    return Err(CUT);
                };
                let len = u16::from_be_bytes([hi, lo]) as usize;
                if len < 2 {
                    return Err("a segment length is below 2 (corrupt data)");
                }
                if i + len > b.len() {
                    return Err(CUT);
                }
                i += len;
                if marker == 0xDA {
                    // Entropy-coded data run to the next marker: 0xFF then
                    // a byte that is not a stuffed 0x00, a restart or fill.
                    loop {
                        if i + 1 >= b.len() {
                            return Err(CUT);
                        }
                        if b[i] == 0xFF && !matches!(b[i + 1], 0x00 | 0xD0..=0xD7 | 0xFF) {
                            break;
                        }
                        i += 1;
                    }
                }
            }
        }
    }
}

/// Integer code → linear value for 8-bit samples.
fn lut8(encoding: Encoding) -> [f32; 256] {
    let mut lut = [0.0; 256];
    for (i, v) in lut.iter_mut().enumerate() {
        *v = decode_integer(i as f32 / 255.0, encoding);
    }
    lut
}

/// Integer code → linear value for 16-bit samples.
fn lut16(encoding: Encoding) -> Vec<f32> {
    (0..=u16::MAX)
        .map(|i| decode_integer(i as f32 / 65535.0, encoding))
        .collect()
}

fn decode_integer(v: f32, encoding: Encoding) -> f32 {
    match encoding {
        Encoding::Srgb => srgb_to_linear(v),
        Encoding::Linear => v,
    }
}

/// Appends `raw` (interleaved, `channels` per pixel) as RGB to `out`: one or
/// two channels are grey (+alpha), three or more are RGB (+alpha).
fn expand<T: Copy>(raw: &[T], channels: usize, f: impl Fn(T) -> f32, out: &mut Vec<f32>) {
    for px in raw.chunks_exact(channels) {
        if channels < 3 {
            let g = f(px[0]);
            out.extend_from_slice(&[g, g, g]);
        } else {
            out.extend_from_slice(&[f(px[0]), f(px[1]), f(px[2])]);
        }
    }
}

/// A decoded `image` crate picture as linear RGB.
fn dynamic_to_rgb(image: DynamicImage, encoding: Encoding) -> RgbImage {
    let (width, height) = (image.width() as usize, image.height() as usize);
    let mut out = Vec::with_capacity(width * height * 3);
    match image {
        DynamicImage::ImageLuma8(b) => {
            let lut = lut8(encoding);
            expand(b.as_raw(), 1, |v| lut[v as usize], &mut out);
        }
        DynamicImage::ImageLumaA8(b) => {
            let lut = lut8(encoding);
            expand(b.as_raw(), 2, |v| lut[v as usize], &mut out);
        }
        DynamicImage::ImageRgb8(b) => {
            let lut = lut8(encoding);
            expand(b.as_raw(), 3, |v| lut[v as usize], &mut out);
        }
        DynamicImage::ImageRgba8(b) => {
            let lut = lut8(encoding);
            expand(b.as_raw(), 4, |v| lut[v as usize], &mut out);
        }
        DynamicImage::ImageLuma16(b) => {
            let lut = lut16(encoding);
            expand(b.as_raw(), 1, |v| lut[v as usize], &mut out);
        }
        DynamicImage::ImageLumaA16(b) => {
            let lut = lut16(encoding);
            expand(b.as_raw(), 2, |v| lut[v as usize], &mut out);
        }
        DynamicImage::ImageRgb16(b) => {
            let lut = lut16(encoding);
            expand(b.as_raw(), 3, |v| lut[v as usize], &mut out);
        }
        DynamicImage::ImageRgba16(b) => {
            let lut = lut16(encoding);
            expand(b.as_raw(), 4, |v| lut[v as usize], &mut out);
        }
        DynamicImage::ImageRgb32F(b) => expand(b.as_raw(), 3, |v| v, &mut out),
        DynamicImage::ImageRgba32F(b) => expand(b.as_raw(), 4, |v| v, &mut out),
        other => {
            let lut = lut16(encoding);
            expand(other.to_rgb16().as_raw(), 3, |v| lut[v as usize], &mut out);
        }
    }
    RgbImage {
        width,
        height,
        pixels: out,
    }
}

/// Reads the first layer of an EXR file (its data window).
fn read_exr(path: &Path, file: File) -> Result<RgbImage> {
    use exr::prelude::{ReadChannels, ReadLayers};
    let mut reader = BufReader::new(file);
    let meta = exr::meta::MetaData::read_from_buffered(&mut reader, false)
        .map_err(|e| exr_error(path, e))?;
    if meta.headers.is_empty() {
        return Err(Error::format(
            path,
            "EXR file has no image parts: re-export it",
        ));
    }
    // Check every part before the decoder allocates anything for it.
    for header in &meta.headers {
        check_size(
            path,
            Format::Exr,
            header.layer_size.x(),
            header.layer_size.y(),
        )?;
    }
    reader
        .seek(SeekFrom::Start(0))
        .map_err(|e| Error::io(path, e))?;
    let read = exr::prelude::read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes();
    // Inside a rayon pool the caller parallelises over files already; a
    // sequential decode also keeps any decoder panic catchable.
    let read = if rayon::current_thread_index().is_some() {
        read.non_parallel()
    } else {
        read
    };
    let image = read.from_buffered(reader).map_err(|e| exr_error(path, e))?;
    let layer = image.layer_data;
    let (width, height) = (layer.size.x(), layer.size.y());
    check_size(path, Format::Exr, width, height)?;
    let channels = &layer.channel_data.list;
    let find = |name: &str| {
        channels
            .iter()
            .find(|c| c.name.to_string().eq_ignore_ascii_case(name))
    };
    let names = || {
        channels
            .iter()
            .map(|c| c.name.to_string())
            .collect::<Vec<_>>()
            .join(", ")
    };
    let planes = match (find("R"), find("G"), find("B"), find("Y")) {
        (Some(r), Some(g), Some(b), _) => [r, g, b],
        (None, None, None, Some(y)) => [y, y, y],
        (r, g, b, _) if r.is_some() || g.is_some() || b.is_some() => {
            let missing: Vec<&str> = [("R", r), ("G", g), ("B", b)]
                .iter()
                .filter(|(_, c)| c.is_none())
                .map(|(n, _)| *n)
                .collect();
            return Err(Error::format(
                path,
                format!(
                    "EXR lacks channel(s) {} (it has {}): re-export it with R, G and B",
                    missing.join(", "),
                    names()
                ),
            ));
        }
        _ => {
            return Err(Error::format(
                path,
                format!(
                    "EXR has no R, G, B or Y channels (it has {}): re-export it as RGB",
                    names()
                ),
            ));
        }
    };
    let n = width * height;
    let mut pixels = vec![0.0f32; n * 3];
    for (offset, channel) in planes.iter().enumerate() {
        let samples = &channel.sample_data;
        if samples.len() != n {
            return Err(Error::format(
                path,
                format!(
                    "EXR channel {} is subsampled ({} samples for {width}x{height} pixels), \
                     which is not supported: re-export it without subsampling",
                    channel.name,
                    samples.len()
                ),
            ));
        }
        let dst = pixels.iter_mut().skip(offset).step_by(3);
        match samples {
            exr::image::FlatSamples::F16(v) => {
                dst.zip(v).for_each(|(d, s)| *d = s.to_f32());
            }
            exr::image::FlatSamples::F32(v) => dst.zip(v).for_each(|(d, s)| *d = *s),
            exr::image::FlatSamples::U32(v) => dst.zip(v).for_each(|(d, s)| *d = *s as f32),
        }
    }
    Ok(RgbImage {
        width,
        height,
        pixels,
    })
}

/// The parsed header of a PFM file.
#[derive(Debug)]
struct PfmHeader {
    width: usize,
    height: usize,
    /// 3 for "PF", 1 for "Pf".
    channels: usize,
    little_endian: bool,
    /// Bytes before the first sample.
    header_len: usize,
}

/// Parses a PFM header ("PF"/"Pf", width, height, scale, one whitespace byte).
fn pfm_header(path: &Path, reader: &mut impl Read) -> Result<PfmHeader> {
    let mut buf = Vec::with_capacity(256);
    reader
        .take(256)
        .read_to_end(&mut buf)
        .map_err(|e| Error::io(path, e))?;
    let bad = |what: &str| {
        Error::format(
            path,
            format!("bad PFM header ({what}): it must be \"PF\" or \"Pf\", width, height, scale"),
        )
    };
    let mut pos = 0;
    let mut token = || -> Option<&[u8]> {
        while pos < buf.len() && buf[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < buf.len() && !buf[pos].is_ascii_whitespace() {
            pos += 1;
        }
        (pos > start).then(|| &buf[start..pos])
    };
    let channels = match token() {
        Some(b"PF") => 3,
        Some(b"Pf") => 1,
        _ => return Err(bad("not a PFM file: no \"PF\" or \"Pf\" at the start")),
    };
    let number = |t: Option<&[u8]>| -> Option<String> {
        t.and_then(|t| std::str::from_utf8(t).ok())
            .map(str::to_owned)
    };
    let width = number(token()).and_then(|s| s.parse::<usize>().ok());
    let height = number(token()).and_then(|s| s.parse::<usize>().ok());
    let scale = number(token()).and_then(|s| s.parse::<f32>().ok());
    let (Some(width), Some(height)) = (width, height) else {
        return Err(bad("width and height must be positive integers"));
    };
    let Some(scale) = scale.filter(|s| s.is_finite() && *s != 0.0) else {
        return Err(bad("the scale must be a non-zero number"));
    };
    // Exactly one whitespace byte ends the header.
    if pos >= buf.len() {
        return Err(bad("truncated header"));
    }
    if width == 0 || height == 0 {
        return Err(bad("width and height must be positive integers"));
    }
    Ok(PfmHeader {
        width,
        height,
        channels,
        little_endian: scale < 0.0,
        header_len: pos + 1,
    })
}

/// Reads a PFM file (bottom row first in the file).
fn read_pfm(path: &Path, file: File) -> Result<RgbImage> {
    let file_len = file.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut reader = BufReader::new(file);
    let header = pfm_header(path, &mut reader)?;
    let (width, height, channels) = (header.width, header.height, header.channels);
    check_size(path, Format::Pfm, width, height)?;
    let row_bytes = width * channels * 4;
    let expected = row_bytes as u64 * height as u64;
    let have = file_len.saturating_sub(header.header_len as u64);
    if have < expected {
        return Err(Error::format(
            path,
            format!(
                "truncated PFM data: {width}x{height} pixels need {expected} bytes after the \
                 header, the file has {have}: re-export or re-copy the image"
            ),
        ));
    }
    reader
        .seek(SeekFrom::Start(header.header_len as u64))
        .map_err(|e| Error::io(path, e))?;
    let mut pixels = vec![0.0f32; width * height * 3];
    let mut row = vec![0u8; row_bytes];
    for file_row in 0..height {
        reader.read_exact(&mut row).map_err(|e| {
            if e.kind() == ErrorKind::UnexpectedEof {
                Error::format(path, "truncated PFM data: re-export or re-copy the image")
            } else {
                Error::io(path, e)
            }
        })?;
        let y = height - 1 - file_row;
        let dst = &mut pixels[y * width * 3..(y + 1) * width * 3];
        let values = row.chunks_exact(4).map(|b| {
            let b = [b[0], b[1], b[2], b[3]];
            if header.little_endian {
                f32::from_le_bytes(b)
            } else {
                f32::from_be_bytes(b)
            }
        });
        if channels == 3 {
            dst.iter_mut().zip(values).for_each(|(d, v)| *d = v);
        } else {
            dst.chunks_exact_mut(3)
                .zip(values)
                .for_each(|(d, v)| d.fill(v));
        }
    }
    Ok(RgbImage {
        width,
        height,
        pixels,
    })
}

/// Checks that an image is non-empty and its buffer matches its size.
fn check_image(path: &Path, image: &RgbImage) -> Result<()> {
    let expected = image
        .width
        .checked_mul(image.height)
        .and_then(|n| n.checked_mul(3));
    if image.width == 0 || image.height == 0 || expected != Some(image.pixels.len()) {
        return Err(Error::Invalid(format!(
            "cannot write {}: the image is {}x{} pixels but holds {} values",
            path.display(),
            image.width,
            image.height,
            image.pixels.len()
        )));
    }
    Ok(())
}

/// Writes a picture, format from the extension; atomic
/// (crate::atomic::write_atomic). EXR: f32 RGB, ZIP compression (or
/// `write_exr_with` below). HDR: Radiance RGBE. PFM: little-endian 'PF'
/// colour, rows bottom-to-top as the format requires. PNG: 8-bit RGB. JPEG:
/// quality 95. TIFF: 16-bit RGB. For PNG/JPEG/TIFF apply opts: multiply by
/// 2^exposure_ev, tone map (Clamp or Aces), encode with opts.encoding (Srgb:
/// color::linear_to_srgb; Linear: clamp), round to nearest. Negative/NaN
/// values become 0 in integer outputs. Errors: unknown extension (names it,
/// lists the supported ones), I/O.
pub fn write_rgb(path: &Path, image: &RgbImage, opts: &WriteOptions) -> Result<()> {
    write_rgb_with_quality(path, image, opts, JPEG_QUALITY)
}

/// The JPEG quality of [`write_rgb`].
pub const JPEG_QUALITY: u8 = 95;

/// [`write_rgb`] with JPEG quality `jpeg_quality` (1–100; the other formats
/// ignore it). Errors: as [`write_rgb`], and [`Error::Invalid`] for a quality
/// outside 1–100.
pub fn write_rgb_with_quality(
    path: &Path,
    image: &RgbImage,
    opts: &WriteOptions,
    jpeg_quality: u8,
) -> Result<()> {
    let format = format_of(path)?;
    if !(1..=100).contains(&jpeg_quality) {
        return Err(Error::Invalid(format!(
            "cannot write {}: JPEG quality {jpeg_quality} is out of range (1 to 100)",
            path.display()
        )));
    }
    check_image(path, image)?;
    match format {
        Format::Exr => write_exr_with(path, image, exr::compression::Compression::ZIP16, false),
        Format::Hdr => crate::atomic::write_atomic(path, |w| write_hdr(path, image, w)),
        Format::Pfm => crate::atomic::write_atomic(path, |w| write_pfm(path, image, w)),
        Format::Png => {
            let data = quantize8(image, opts);
            crate::atomic::write_atomic(path, |w| {
                image::codecs::png::PngEncoder::new(w)
                    .write_image(
                        &data,
                        dim32(path, image.width)?,
                        dim32(path, image.height)?,
                        image::ExtendedColorType::Rgb8,
                    )
                    .map_err(|e| image_write_error(path, format, e))
            })
        }
        Format::Jpeg => {
            let data = quantize8(image, opts);
            crate::atomic::write_atomic(path, |w| {
                image::codecs::jpeg::JpegEncoder::new_with_quality(w, jpeg_quality)
                    .write_image(
                        &data,
                        dim32(path, image.width)?,
                        dim32(path, image.height)?,
                        image::ExtendedColorType::Rgb8,
                    )
                    .map_err(|e| image_write_error(path, format, e))
            })
        }
        Format::Tiff => {
            let buffer = rgb16_buffer(path, image, opts)?;
            let mut bytes = Cursor::new(Vec::new());
            buffer
                .write_with_encoder(image::codecs::tiff::TiffEncoder::new(&mut bytes))
                .map_err(|e| image_write_error(path, format, e))?;
            crate::atomic::write_bytes_atomic(path, bytes.get_ref())
        }
    }
}

/// 16-bit PNG output (for tests and users who want more depth). The PNG
/// format is used whatever the extension; `opts` apply as in [`write_rgb`].
pub fn write_png16(path: &Path, image: &RgbImage, opts: &WriteOptions) -> Result<()> {
    check_image(path, image)?;
    let buffer = rgb16_buffer(path, image, opts)?;
    crate::atomic::write_atomic(path, |w| {
        buffer
            .write_with_encoder(image::codecs::png::PngEncoder::new(w))
            .map_err(|e| image_write_error(path, Format::Png, e))
    })
}

/// EXR with a chosen compression (for tests of every compression the reader
/// supports: none, rle, zip1, zip16, piz, pxr24, b44, b44a, dwaa, dwab) and
/// f16 or f32 samples. Channels R, G, B in scan lines, written atomically.
pub fn write_exr_with(
    path: &Path,
    image: &RgbImage,
    compression: exr::compression::Compression,
    f16_samples: bool,
) -> Result<()> {
    use exr::prelude::WritableImage;
    check_image(path, image)?;
    let (w, h) = (image.width, image.height);
    let px = &image.pixels;
    let encoding = exr::image::Encoding {
        compression,
        blocks: exr::image::Blocks::ScanLines,
        line_order: exr::meta::attribute::LineOrder::Increasing,
    };
    let mut bytes = Cursor::new(Vec::new());
    let written = if f16_samples {
        let channels = exr::image::SpecificChannels::rgb(|p: exr::math::Vec2<usize>| {
            let i = (p.y() * w + p.x()) * 3;
            (
                half::f16::from_f32(px[i]),
                half::f16::from_f32(px[i + 1]),
                half::f16::from_f32(px[i + 2]),
            )
        });
        let layer = exr::image::Layer::new(
            (w, h),
            exr::meta::header::LayerAttributes::default(),
            encoding,
            channels,
        );
        exr::image::Image::from_layer(layer)
            .write()
            .to_buffered(&mut bytes)
    } else {
        let channels = exr::image::SpecificChannels::rgb(|p: exr::math::Vec2<usize>| {
            let i = (p.y() * w + p.x()) * 3;
            (px[i], px[i + 1], px[i + 2])
        });
        let layer = exr::image::Layer::new(
            (w, h),
            exr::meta::header::LayerAttributes::default(),
            encoding,
            channels,
        );
        exr::image::Image::from_layer(layer)
            .write()
            .to_buffered(&mut bytes)
    };
    written.map_err(|e| match e {
        exr::error::Error::Io(io) => Error::io(path, io),
        other => Error::format(path, format!("cannot encode EXR ({compression}): {other}")),
    })?;
    crate::atomic::write_bytes_atomic(path, bytes.get_ref())
}

/// The encoded display value of one linear value under `opts` (exposure, tone
/// map, transfer), in [0,1]; used by writers and by tests elsewhere that check
/// a PNG against the linear result. NaN and negative values give 0.
pub fn display_value(linear: f32, opts: &WriteOptions) -> f32 {
    display_scaled(linear * opts.exposure_ev.exp2(), opts)
}

/// [`display_value`] after exposure has been applied.
#[inline]
fn display_scaled(v: f32, opts: &WriteOptions) -> f32 {
    // NaN → 0; the cap keeps the ACES curve finite for +Inf.
    let v = if v.is_nan() { 0.0 } else { v.clamp(0.0, 1.0e6) };
    let v = match opts.tonemap {
        ToneMap::Clamp => v.min(1.0),
        ToneMap::Aces => aces_filmic(v),
    };
    match opts.encoding {
        Encoding::Srgb => linear_to_srgb(v),
        Encoding::Linear => v.clamp(0.0, 1.0),
    }
}

/// The image as display-encoded 8-bit samples.
fn quantize8(image: &RgbImage, opts: &WriteOptions) -> Vec<u8> {
    let scale = opts.exposure_ev.exp2();
    image
        .pixels
        .par_iter()
        .map(|&v| (display_scaled(v * scale, opts) * 255.0).round() as u8)
        .collect()
}

/// The image as a display-encoded 16-bit buffer.
fn rgb16_buffer(
    path: &Path,
    image: &RgbImage,
    opts: &WriteOptions,
) -> Result<image::ImageBuffer<image::Rgb<u16>, Vec<u16>>> {
    let scale = opts.exposure_ev.exp2();
    let data: Vec<u16> = image
        .pixels
        .par_iter()
        .map(|&v| (display_scaled(v * scale, opts) * 65535.0).round() as u16)
        .collect();
    image::ImageBuffer::from_raw(dim32(path, image.width)?, dim32(path, image.height)?, data)
        .ok_or_else(|| Error::Invalid(format!("cannot write {}: bad image buffer", path.display())))
}

/// A dimension as the `u32` the `image` crate wants.
fn dim32(path: &Path, n: usize) -> Result<u32> {
    u32::try_from(n).map_err(|_| {
        Error::Invalid(format!(
            "cannot write {}: {n} pixels is too wide or tall for this format",
            path.display()
        ))
    })
}

/// One linear RGB pixel as Radiance RGBE, mantissas rounded to nearest.
/// Negative and NaN values become 0; huge values and +Inf are capped.
fn to_rgbe(rgb: [f32; 3]) -> [u8; 4] {
    let c = rgb.map(|v| {
        if v.is_nan() || v <= 0.0 {
            0.0
        } else {
            v.min(1.0e38)
        }
    });
    let m = c[0].max(c[1]).max(c[2]);
    if m < 1.0e-32 {
        return [0; 4];
    }
    // m / 2^e in [0.5, 1), so the largest mantissa is in [128, 256).
    let mut e = m.log2().floor() as i32 + 1;
    let mut scale = 256.0 / 2f32.powi(e);
    if m * scale < 128.0 {
        e -= 1;
        scale *= 2.0;
    }
    if (m * scale).round() >= 256.0 {
        e += 1;
        scale *= 0.5;
    }
    let q = |v: f32| (v * scale).round().min(255.0) as u8;
    [q(c[0]), q(c[1]), q(c[2]), (e + 128) as u8]
}

/// Writes Radiance RGBE, flat (uncompressed) scan lines, top row first.
fn write_hdr(path: &Path, image: &RgbImage, w: &mut dyn Write) -> Result<()> {
    let io = |e| Error::io(path, e);
    write!(
        w,
        "#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y {} +X {}\n",
        image.height, image.width
    )
    .map_err(io)?;
    let mut row = Vec::with_capacity(image.width * 4);
    for line in image.pixels.chunks_exact(image.width * 3) {
        row.clear();
        for p in line.chunks_exact(3) {
            row.extend_from_slice(&to_rgbe([p[0], p[1], p[2]]));
        }
        w.write_all(&row).map_err(io)?;
    }
    Ok(())
}

/// Writes little-endian colour PFM, bottom row first.
fn write_pfm(path: &Path, image: &RgbImage, w: &mut dyn Write) -> Result<()> {
    let io = |e| Error::io(path, e);
    write!(w, "PF\n{} {}\n-1.0\n", image.width, image.height).map_err(io)?;
    let mut row = Vec::with_capacity(image.width * 12);
    for line in image.pixels.chunks_exact(image.width * 3).rev() {
        row.clear();
        for v in line {
            row.extend_from_slice(&v.to_le_bytes());
        }
        w.write_all(&row).map_err(io)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use exr::compression::Compression;
    use std::path::PathBuf;

    /// A 7×5 gradient with values above 1 and of similar magnitude per pixel.
    fn gradient(width: usize, height: usize, peak: f32) -> RgbImage {
        let mut image = RgbImage::new(width, height);
        for y in 0..height {
            for x in 0..width {
                let u = x as f32 / (width - 1) as f32;
                let v = y as f32 / (height - 1) as f32;
                let i = (y * width + x) * 3;
                image.pixels[i] = peak * (0.05 + 0.95 * u);
                image.pixels[i + 1] = peak * (0.1 + 0.6 * v);
                image.pixels[i + 2] = peak * (0.2 + 0.3 * u * v);
            }
        }
        image
    }

    fn small() -> RgbImage {
        gradient(7, 5, 3.0)
    }

    fn file(dir: &tempfile::TempDir, name: &str) -> PathBuf {
        dir.path().join(name)
    }

    fn max_rel_err(a: &RgbImage, b: &RgbImage) -> f32 {
        assert_eq!((a.width, a.height), (b.width, b.height));
        a.pixels
            .iter()
            .zip(&b.pixels)
            .map(|(x, y)| (x - y).abs() / x.abs().max(1e-6))
            .fold(0.0, f32::max)
    }

    fn mean_abs_err(a: &RgbImage, b: &RgbImage) -> f32 {
        assert_eq!((a.width, a.height), (b.width, b.height));
        let sum: f32 = a
            .pixels
            .iter()
            .zip(&b.pixels)
            .map(|(x, y)| (x - y).abs())
            .sum();
        sum / a.pixels.len() as f32
    }

    /// Cuts a file to half its length.
    fn truncate_half(path: &Path) {
        let bytes = std::fs::read(path).unwrap();
        std::fs::write(path, &bytes[..bytes.len() / 2]).unwrap();
    }

    /// Test-only: writes an EXR with the given named f32 channels.
    fn write_exr_channels(path: &Path, width: usize, height: usize, names: &[&str]) {
        use exr::prelude::*;
        let channels: SmallVec<[AnyChannel<FlatSamples>; 4]> = names
            .iter()
            .enumerate()
            .map(|(k, name)| {
                let samples = (0..width * height)
                    .map(|i| i as f32 * 0.25 + k as f32)
                    .collect();
                AnyChannel::new(*name, FlatSamples::F32(samples))
            })
            .collect();
        let layer = Layer::new(
            (width, height),
            LayerAttributes::default(),
            exr::image::Encoding::FAST_LOSSLESS,
            AnyChannels::sort(channels),
        );
        Image::from_layer(layer).write().to_file(path).unwrap();
    }

    #[test]
    fn format_from_extension() {
        let f = |s: &str| Format::from_path(Path::new(s));
        assert_eq!(f("a.exr"), Some(Format::Exr));
        assert_eq!(f("a.EXR"), Some(Format::Exr));
        assert_eq!(f("a.hdr"), Some(Format::Hdr));
        assert_eq!(f("a.pic"), Some(Format::Hdr));
        assert_eq!(f("a.rgbe"), Some(Format::Hdr));
        assert_eq!(f("a.pfm"), Some(Format::Pfm));
        assert_eq!(f("a.Png"), Some(Format::Png));
        assert_eq!(f("a.jpg"), Some(Format::Jpeg));
        assert_eq!(f("a.JPEG"), Some(Format::Jpeg));
        assert_eq!(f("a.tif"), Some(Format::Tiff));
        assert_eq!(f("a.tiff"), Some(Format::Tiff));
        assert_eq!(f("a.bmp"), None);
        assert_eq!(f("noext"), None);
        assert!(Format::Exr.is_float() && Format::Hdr.is_float() && Format::Pfm.is_float());
        assert!(!Format::Png.is_float() && !Format::Jpeg.is_float() && !Format::Tiff.is_float());
        assert_eq!(Format::Jpeg.name(), "JPEG");
    }

    #[test]
    fn exr_round_trip_is_exact() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(&dir, "a.exr");
        let mut image = small();
        image.pixels[0] = f32::NAN;
        image.pixels[1] = f32::INFINITY;
        image.pixels[2] = -0.5;
        write_rgb(&path, &image, &WriteOptions::default()).unwrap();
        let back = read_rgb(&path, Encoding::Srgb).unwrap();
        assert_eq!((back.width, back.height), (7, 5));
        assert!(back.pixels[0].is_nan());
        assert_eq!(back.pixels[1], f32::INFINITY);
        assert_eq!(back.pixels[2..], image.pixels[2..]);
    }

    #[test]
    fn exr_every_compression_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let compressions = [
            Compression::Uncompressed,
            Compression::RLE,
            Compression::ZIP1,
            Compression::ZIP16,
            Compression::PIZ,
            Compression::PXR24,
            Compression::B44,
            Compression::B44A,
            Compression::DWAA(None),
            Compression::DWAB(None),
        ];
        for image in [small(), gradient(40, 37, 2.0)] {
            for compression in compressions {
                for f16 in [false, true] {
                    let path = file(&dir, "c.exr");
                    write_exr_with(&path, &image, compression, f16).unwrap();
                    assert_eq!(read_dimensions(&path).unwrap(), (image.width, image.height));
                    let back = read_rgb(&path, Encoding::Srgb).unwrap();
                    let rel = max_rel_err(&image, &back);
                    let mean = mean_abs_err(&image, &back);
                    let what = format!("{compression} f16={f16}: max rel {rel}, mean {mean}");
                    let lossy_f16 = matches!(
                        compression,
                        Compression::B44
                            | Compression::B44A
                            | Compression::DWAA(_)
                            | Compression::DWAB(_)
                    );
                    match (compression, f16) {
                        (Compression::PXR24, false) => assert!(rel < 1e-4, "{what}"),
                        (Compression::DWAA(_) | Compression::DWAB(_), false) => {
                            assert!(mean < 1e-2, "{what}")
                        }
                        (_, false) => assert_eq!(rel, 0.0, "{what}"),
                        (_, true) if lossy_f16 => assert!(mean < 2e-2, "{what}"),
                        (_, true) => assert!(rel < 1e-3, "{what}"),
                    }
                }
            }
        }
    }

    #[test]
    fn exr_luminance_only_is_grey_and_missing_channels_fail() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(&dir, "y.exr");
        write_exr_channels(&path, 4, 3, &["Y"]);
        let image = read_rgb(&path, Encoding::Srgb).unwrap();
        assert_eq!((image.width, image.height), (4, 3));
        for (i, px) in image.pixels.chunks_exact(3).enumerate() {
            assert_eq!(px, [i as f32 * 0.25; 3]);
        }

        let path = file(&dir, "rg.exr");
        write_exr_channels(&path, 4, 3, &["R", "G"]);
        let err = read_rgb(&path, Encoding::Srgb).unwrap_err().to_string();
        assert!(err.contains("rg.exr") && err.contains("B"), "{err}");

        let path = file(&dir, "z.exr");
        write_exr_channels(&path, 4, 3, &["Z"]);
        let err = read_rgb(&path, Encoding::Srgb).unwrap_err().to_string();
        assert!(err.contains("z.exr") && err.contains("Z"), "{err}");
    }

    #[test]
    fn hdr_round_trip_within_rgbe_precision() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(&dir, "a.hdr");
        let mut image = small();
        image.pixels[3] = 1.0e-40; // below RGBE range → 0
        image.pixels[4] = f32::NAN; // → 0
        image.pixels[5] = -1.0; // → 0
        write_rgb(&path, &image, &WriteOptions::default()).unwrap();
        let back = read_rgb(&path, Encoding::Srgb).unwrap();
        assert_eq!((back.width, back.height), (7, 5));
        assert_eq!(back.pixels[3..6], [0.0; 3]);
        for (a, b) in image
            .pixels
            .chunks_exact(3)
            .zip(back.pixels.chunks_exact(3))
            .skip(2)
        {
            let max = a[0].max(a[1]).max(a[2]);
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() <= 0.01 * max, "{a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn rgbe_encoding_is_normalised() {
        for v in [
            1.0f32,
            0.5,
            0.999_999,
            2.0,
            255.9 / 256.0,
            1.0e-30,
            1.0e30,
            f32::INFINITY,
        ] {
            let [r, g, b, e] = to_rgbe([v, v * 0.5, 0.0]);
            assert!(r >= 128, "{v}: {r}");
            assert_eq!(b, 0);
            let scale = 2f32.powi(e as i32 - 136);
            if v.is_finite() {
                assert!((r as f32 * scale - v).abs() <= v / 256.0, "{v}");
                assert!((g as f32 * scale - v * 0.5).abs() <= v / 256.0, "{v}");
            }
        }
        assert_eq!(to_rgbe([0.0, -1.0, f32::NAN]), [0; 4]);
    }

    #[test]
    fn hdr_rgbe_signature_accepted_other_orientations_rejected() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(&dir, "s.hdr");
        let mut bytes = b"#?RGBE\nFORMAT=32-bit_rle_rgbe\n\n-Y 1 +X 2\n".to_vec();
        bytes.extend_from_slice(&[128, 128, 128, 129, 128, 0, 0, 130]);
        std::fs::write(&path, &bytes).unwrap();
        let image = read_rgb(&path, Encoding::Srgb).unwrap();
        assert_eq!(image.pixels, [1.0, 1.0, 1.0, 2.0, 0.0, 0.0]);
        assert_eq!(read_dimensions(&path).unwrap(), (2, 1));

        let mut bytes = b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n+X 2 -Y 1\n".to_vec();
        bytes.extend_from_slice(&[128, 128, 128, 129, 128, 0, 0, 130]);
        std::fs::write(&path, &bytes).unwrap();
        let err = read_rgb(&path, Encoding::Srgb).unwrap_err().to_string();
        assert!(err.contains("s.hdr") && err.contains("rientation"), "{err}");
    }

    #[test]
    fn pfm_round_trip_is_exact() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(&dir, "a.pfm");
        let mut image = small();
        image.pixels[7] = f32::NEG_INFINITY;
        write_rgb(&path, &image, &WriteOptions::default()).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert!(bytes.starts_with(b"PF\n7 5\n-1.0\n"));
        // Bottom row first: the first sample is the bottom-left red.
        let first = f32::from_le_bytes(bytes[12..16].try_into().unwrap());
        assert_eq!(first, image.pixels[4 * 7 * 3]);
        assert_eq!(read_rgb(&path, Encoding::Srgb).unwrap(), image);
    }

    #[test]
    fn pfm_big_endian_and_grey() {
        let dir = tempfile::tempdir().unwrap();
        // Grey, big endian, 2×2, rows bottom-up: bottom row 1 2, top row 3 4.
        let path = file(&dir, "g.pfm");
        let mut bytes = b"Pf\n2 2\n1.0\n".to_vec();
        for v in [1.0f32, 2.0, 3.0, 4.0] {
            bytes.extend_from_slice(&v.to_be_bytes());
        }
        std::fs::write(&path, &bytes).unwrap();
        let image = read_rgb(&path, Encoding::Srgb).unwrap();
        assert_eq!(
            image.pixels,
            [3.0, 3.0, 3.0, 4.0, 4.0, 4.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0]
        );
        assert_eq!(read_dimensions(&path).unwrap(), (2, 2));
    }

    #[test]
    fn png8_round_trip_srgb() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(&dir, "a.png");
        let image = gradient(7, 5, 1.3);
        let opts = WriteOptions::default();
        write_rgb(&path, &image, &opts).unwrap();
        let back = read_rgb(&path, Encoding::Srgb).unwrap();
        assert_eq!((back.width, back.height), (7, 5));
        for (a, b) in image.pixels.iter().zip(&back.pixels) {
            let want = (display_value(*a, &opts) * 255.0).round() / 255.0;
            let got = linear_to_srgb(*b);
            assert!((want - got).abs() < 0.5 / 255.0, "{a}: {want} vs {got}");
        }
    }

    #[test]
    fn png8_linear_encoding_is_value_over_255() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(&dir, "lin.png");
        let image = gradient(7, 5, 0.9);
        let opts = WriteOptions {
            encoding: Encoding::Linear,
            ..WriteOptions::default()
        };
        write_rgb(&path, &image, &opts).unwrap();
        let back = read_rgb(&path, Encoding::Linear).unwrap();
        for (a, b) in image.pixels.iter().zip(&back.pixels) {
            let code = (a * 255.0).round();
            assert_eq!(*b, code / 255.0);
        }
    }

    #[test]
    fn png16_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(&dir, "a16.png");
        let image = gradient(7, 5, 0.95);
        let opts = WriteOptions::default();
        write_png16(&path, &image, &opts).unwrap();
        assert_eq!(read_dimensions(&path).unwrap(), (7, 5));
        let back = read_rgb(&path, Encoding::Srgb).unwrap();
        for (a, b) in image.pixels.iter().zip(&back.pixels) {
            let want = display_value(*a, &opts);
            assert!((want - linear_to_srgb(*b)).abs() < 1.0 / 65535.0, "{a} {b}");
        }
        // Linear: the values come back within half a 16-bit step.
        let opts = WriteOptions {
            encoding: Encoding::Linear,
            ..opts
        };
        write_png16(&path, &image, &opts).unwrap();
        let back = read_rgb(&path, Encoding::Linear).unwrap();
        for (a, b) in image.pixels.iter().zip(&back.pixels) {
            assert!((a - b).abs() <= 0.5 / 65535.0 + 1e-7, "{a} {b}");
        }
    }

    #[test]
    fn jpeg_round_trip_is_close() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(&dir, "a.jpg");
        let image = gradient(32, 24, 0.8);
        let opts = WriteOptions::default();
        write_rgb(&path, &image, &opts).unwrap();
        let back = read_rgb(&path, Encoding::Srgb).unwrap();
        assert_eq!((back.width, back.height), (32, 24));
        let err: f32 = image
            .pixels
            .iter()
            .zip(&back.pixels)
            .map(|(a, b)| (display_value(*a, &opts) - linear_to_srgb(*b)).abs())
            .sum::<f32>()
            / image.pixels.len() as f32;
        assert!(err < 0.01, "mean encoded error {err}");
    }

    #[test]
    fn tiff16_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(&dir, "a.tif");
        let image = gradient(7, 5, 0.95);
        let opts = WriteOptions::default();
        write_rgb(&path, &image, &opts).unwrap();
        let back = read_rgb(&path, Encoding::Srgb).unwrap();
        for (a, b) in image.pixels.iter().zip(&back.pixels) {
            let want = display_value(*a, &opts);
            assert!((want - linear_to_srgb(*b)).abs() < 1.0 / 65535.0, "{a} {b}");
        }
    }

    #[test]
    fn float_tiff_is_linear() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(&dir, "f.tiff");
        let image = small();
        let buffer: image::ImageBuffer<image::Rgb<f32>, Vec<f32>> =
            image::ImageBuffer::from_raw(7, 5, image.pixels.clone()).unwrap();
        buffer
            .save_with_format(&path, image::ImageFormat::Tiff)
            .unwrap();
        assert_eq!(read_rgb(&path, Encoding::Srgb).unwrap(), image);
    }

    #[test]
    fn grey_and_alpha_pngs_expand_to_rgb() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(&dir, "grey.png");
        let grey = image::GrayImage::from_raw(3, 1, vec![0, 128, 255]).unwrap();
        grey.save(&path).unwrap();
        let image = read_rgb(&path, Encoding::Linear).unwrap();
        assert_eq!((image.width, image.height), (3, 1));
        let g = 128.0 / 255.0;
        assert_eq!(image.pixels, [0.0, 0.0, 0.0, g, g, g, 1.0, 1.0, 1.0]);

        let path = file(&dir, "rgba.png");
        let rgba = image::RgbaImage::from_raw(1, 1, vec![255, 0, 51, 7]).unwrap();
        rgba.save(&path).unwrap();
        let image = read_rgb(&path, Encoding::Srgb).unwrap();
        assert_eq!(image.pixels, [1.0, 0.0, srgb_to_linear(0.2)]);
    }

    #[test]
    fn integer_outputs_map_negative_and_nan_to_zero() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(&dir, "n.png");
        let image = RgbImage {
            width: 2,
            height: 1,
            pixels: vec![-1.0, f32::NAN, f32::NEG_INFINITY, f32::INFINITY, 2.0, 1.0],
        };
        write_rgb(&path, &image, &WriteOptions::default()).unwrap();
        let back = read_rgb(&path, Encoding::Srgb).unwrap();
        assert_eq!(back.pixels, [0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
    }

    #[test]
    fn read_dimensions_agrees_with_read_rgb() {
        let dir = tempfile::tempdir().unwrap();
        let image = small();
        let opts = WriteOptions::default();
        for name in ["d.exr", "d.hdr", "d.pfm", "d.png", "d.jpg", "d.tiff"] {
            let path = file(&dir, name);
            write_rgb(&path, &image, &opts).unwrap();
            let full = read_rgb(&path, Encoding::Srgb).unwrap();
            assert_eq!(
                read_dimensions(&path).unwrap(),
                (full.width, full.height),
                "{name}"
            );
            assert_eq!((full.width, full.height), (7, 5), "{name}");
        }
    }

    #[test]
    fn missing_file_names_the_path() {
        let dir = tempfile::tempdir().unwrap();
        for name in ["missing.exr", "missing.png", "missing.pfm", "missing.hdr"] {
            let path = file(&dir, name);
            let err = read_rgb(&path, Encoding::Srgb).unwrap_err();
            assert!(matches!(err, Error::Io { .. }), "{err}");
            assert!(err.to_string().contains(name), "{err}");
            let err = read_dimensions(&path).unwrap_err();
            assert!(err.to_string().contains(name), "{err}");
        }
    }

    #[test]
    fn jpeg_cut_anywhere_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(&dir, "big.jpg");
        write_rgb(&path, &gradient(320, 240, 1.0), &WriteOptions::default()).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(jpeg_structure(&bytes), Ok(()));
        // A trailer after the end-of-image marker is fine.
        let mut trailer = bytes.clone();
        trailer.extend_from_slice(b"camera trailer \xff\x00");
        assert_eq!(jpeg_structure(&trailer), Ok(()));
        for cut in [
            bytes.len() / 10,
            bytes.len() / 2,
            bytes.len() * 9 / 10,
            bytes.len() - 2,
        ] {
            assert!(jpeg_structure(&bytes[..cut]).is_err(), "cut at {cut}");
            let cut_path = file(&dir, "cut.jpg");
            std::fs::write(&cut_path, &bytes[..cut]).unwrap();
            let err = read_rgb(&cut_path, Encoding::Srgb).unwrap_err();
            assert!(err.to_string().contains("cut.jpg"), "{err}");
        }
    }

    #[test]
    fn absurd_header_sizes_are_refused_before_allocation() {
        let dir = tempfile::tempdir().unwrap();
        for (name, header) in [
            ("wide.pfm", "PF\n9223372036854775807 1\n-1.0\n"),
            ("huge.pfm", "PF\n1048576 1048576\n-1.0\n"),
            (
                "over.pfm",
                "PF\n18446744073709551615 18446744073709551615\n-1.0\n",
            ),
        ] {
            let path = file(&dir, name);
            let mut bytes = header.as_bytes().to_vec();
            bytes.extend_from_slice(&[0u8; 64]);
            std::fs::write(&path, bytes).unwrap();
            for err in [
                read_dimensions(&path).unwrap_err(),
                read_rgb(&path, Encoding::Srgb).unwrap_err(),
            ] {
                assert!(err.to_string().contains(name), "{err}");
            }
        }
    }

    #[test]
    fn header_parsers_never_panic_on_damaged_files() {
        // A fuzz-style property test like the model loader's: random byte
        // edits and cuts of valid files of every format give an image or
        // an error naming the file, never a panic or an abort.
        let dir = tempfile::tempdir().unwrap();
        let image = gradient(24, 16, 2.0);
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for name in ["f.png", "f.exr", "f.pfm", "f.jpg", "f.hdr", "f.tif"] {
            let path = file(&dir, name);
            write_rgb(&path, &image, &WriteOptions::default()).unwrap();
            let good = std::fs::read(&path).unwrap();
            for _ in 0..150 {
                let mut b = good.clone();
                // Edits fall mostly in the header, where sizes live.
                for _ in 0..(1 + next() % 4) {
                    let span = if next() % 4 == 0 {
                        b.len()
                    } else {
                        b.len().min(64)
                    };
                    let i = (next() as usize) % span;
                    b[i] = next() as u8;
                }
                if next() % 3 == 0 {
                    b.truncate((next() as usize) % b.len());
                }
                std::fs::write(&path, &b).unwrap();
                if let Err(e) = read_dimensions(&path) {
                    assert!(e.to_string().contains(name), "{e}");
                }
                if let Err(e) = read_rgb(&path, Encoding::Srgb) {
                    assert!(e.to_string().contains(name), "{e}");
                }
            }
        }
    }

    #[test]
    fn truncated_files_are_errors_naming_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let image = gradient(40, 30, 1.5);
        let opts = WriteOptions::default();
        for name in ["t.png", "t.exr", "t.pfm", "t.jpg", "t.hdr", "t.tif"] {
            let path = file(&dir, name);
            write_rgb(&path, &image, &opts).unwrap();
            truncate_half(&path);
            let err = read_rgb(&path, Encoding::Srgb).unwrap_err();
            assert!(matches!(err, Error::Format { .. }), "{name}: {err}");
            assert!(err.to_string().contains(name), "{err}");
        }
        // Files cut inside the header, or empty.
        for name in ["h.png", "h.exr", "h.pfm", "h.jpg", "h.hdr", "h.tif"] {
            let path = file(&dir, name);
            write_rgb(&path, &image, &opts).unwrap();
            let bytes = std::fs::read(&path).unwrap();
            for cut in [0, 5, 11] {
                std::fs::write(&path, &bytes[..cut]).unwrap();
                let err = read_rgb(&path, Encoding::Srgb).unwrap_err();
                assert!(err.to_string().contains(name), "{err}");
                let err = read_dimensions(&path).unwrap_err();
                assert!(err.to_string().contains(name), "{err}");
            }
        }
    }

    #[test]
    fn garbage_files_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let junk: Vec<u8> = (0..4000u32)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
            .collect();
        for name in ["g.png", "g.exr", "g.pfm", "g.jpg", "g.hdr", "g.tif"] {
            let path = file(&dir, name);
            std::fs::write(&path, &junk).unwrap();
            let err = read_rgb(&path, Encoding::Srgb).unwrap_err();
            assert!(err.to_string().contains(name), "{err}");
        }
    }

    #[test]
    fn unknown_extension_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(&dir, "a.bmp");
        let err = write_rgb(&path, &small(), &WriteOptions::default()).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains(".bmp") && msg.contains(".exr") && msg.contains(".png"),
            "{msg}"
        );
        assert!(!path.exists());
        std::fs::write(&path, b"BM").unwrap();
        let msg = read_rgb(&path, Encoding::Srgb).unwrap_err().to_string();
        assert!(msg.contains("a.bmp") && msg.contains(".bmp"), "{msg}");
        let msg = read_dimensions(&file(&dir, "noext"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("extension"), "{msg}");
    }

    #[test]
    fn absurd_pfm_header_is_rejected_before_allocating() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(&dir, "huge.pfm");
        std::fs::write(&path, b"PF\n100000 100000\n-1.0\n\0\0\0\0").unwrap();
        let err = read_rgb(&path, Encoding::Srgb).unwrap_err().to_string();
        assert!(err.contains("huge.pfm") && err.contains("limit"), "{err}");
        let err = read_dimensions(&path).unwrap_err().to_string();
        assert!(err.contains("huge.pfm") && err.contains("limit"), "{err}");
        // Within the limit but with too few bytes: truncated, not allocated.
        std::fs::write(&path, b"PF\n10000 10000\n-1.0\n\0\0\0\0").unwrap();
        let err = read_rgb(&path, Encoding::Srgb).unwrap_err().to_string();
        assert!(err.contains("truncated"), "{err}");
        // Bad headers.
        for header in [
            &b"P6\n1 1\n255\n"[..],
            b"PF\n-1 1\n-1.0\n",
            b"PF\n1 1\n0\n",
            b"PF\n1 1\n-1.0",
        ] {
            std::fs::write(&path, header).unwrap();
            let err = read_rgb(&path, Encoding::Srgb).unwrap_err().to_string();
            assert!(err.contains("huge.pfm") && err.contains("PFM"), "{err}");
        }
    }

    #[test]
    fn bad_image_buffers_are_rejected_on_write() {
        let dir = tempfile::tempdir().unwrap();
        let path = file(&dir, "bad.exr");
        let bad = RgbImage {
            width: 3,
            height: 2,
            pixels: vec![0.0; 5],
        };
        assert!(matches!(
            write_rgb(&path, &bad, &WriteOptions::default()),
            Err(Error::Invalid(_))
        ));
        assert!(write_rgb(&path, &RgbImage::new(0, 0), &WriteOptions::default()).is_err());
        assert!(!path.exists());
    }

    #[test]
    fn display_value_applies_exposure_tonemap_and_transfer() {
        let base = WriteOptions::default();
        let plus1 = WriteOptions {
            exposure_ev: 1.0,
            ..base
        };
        for v in [0.0f32, 0.001, 0.1, 0.3, 0.45] {
            assert!((display_value(v, &plus1) - linear_to_srgb(2.0 * v)).abs() < 1e-6);
            assert!((display_value(2.0 * v, &base) - display_value(v, &plus1)).abs() < 1e-6);
        }
        assert!((display_value(5.0, &base) - 1.0).abs() < 1e-6);
        assert_eq!(display_value(-1.0, &base), 0.0);
        assert_eq!(display_value(f32::NAN, &base), 0.0);
        let linear = WriteOptions {
            encoding: Encoding::Linear,
            ..base
        };
        assert_eq!(display_value(0.25, &linear), 0.25);
        let aces = WriteOptions {
            tonemap: ToneMap::Aces,
            ..base
        };
        let mut last = 0.0;
        for i in 0..200 {
            let y = display_value(i as f32 * 0.5, &aces);
            assert!((0.0..=1.0).contains(&y) && y >= last, "{i}: {y}");
            last = y;
        }
        for v in [f32::INFINITY, f32::MAX, f32::NAN, -3.0] {
            let y = display_value(v, &aces);
            assert!((0.0..=1.0).contains(&y), "{v}: {y}");
        }
        assert!((display_value(0.5, &aces) - linear_to_srgb(aces_filmic(0.5))).abs() < 1e-6);
    }
}
