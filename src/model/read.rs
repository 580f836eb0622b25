//! Reading a model file: parsing and validating every tensor and metadata
//! value of the layout in the [module docs](crate::model), from bytes or
//! straight from the file, format versions 1 to 3.

use crate::image::Encoding;
use crate::model::grid::{HemisphereGrid, Projection};
use crate::model::{
    Alignment, BasisKind, CodedPlanes, Coefficients, ColorBasis, FORMAT_NAME, FORMAT_VERSION,
    Interpolation, InterpolationSpace, Model, ModelInfo, OLDEST_FORMAT_VERSION, Quantization,
    basis_value,
};
use crate::{Error, Result};
use half::f16;
use safetensors::tensor::{Dtype, Metadata, SafeTensors};
use std::borrow::Cow;
use std::path::Path;

impl Model {
    /// Reads and validates a model file, each tensor straight from the file.
    pub fn load(path: &Path) -> Result<Model> {
        // Any size: tensors are read by their offsets, within the file.
        let file = crate::files::open_input(path, u64::MAX)?;
        Model::parse(&FileTensors::new(&file, path)?, path, true)
    }

    /// Parses and validates model bytes; `path` names the file in errors.
    /// Any truncated or edited file gives an error, never a panic.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Model> {
        let (n, header) = SafeTensors::read_metadata(bytes).map_err(|e| {
            Error::format(
                path,
                format!(
                    "not a readable safetensors model ({e}); the file may be truncated: \
                     compress again"
                ),
            )
        })?;
        let source = SliceTensors {
            header,
            data: &bytes[8 + n..],
        };
        Model::parse(&source, path, true)
    }

    /// Parses and validates a model from its tensors; without `values` the
    /// 8-bit codes are checked for their shape only and left out (the
    /// model is then only good for the check).
    pub(super) fn parse(source: &dyn TensorSource, path: &Path, values: bool) -> Result<Model> {
        let bad = |d: String| Error::format(path, d);
        let header = source.header();
        let meta = header
            .metadata()
            .clone()
            .ok_or_else(|| bad("no metadata: not an eigenlight model".into()))?;
        let get = |k: &str| {
            meta.get(k).map(String::as_str).ok_or_else(|| {
                bad(format!(
                    "metadata lacks `{k}`: not an eigenlight model, or edited"
                ))
            })
        };
        let num = |k: &str| -> Result<usize> {
            get(k)?
                .parse::<usize>()
                .map_err(|_| bad(format!("metadata `{k}` is not a whole number")))
        };
        if get("format")? != FORMAT_NAME {
            return Err(bad(format!(
                "format is {:?}, not {FORMAT_NAME}",
                get("format")?
            )));
        }
        let version = num("format_version")?;
        if !(OLDEST_FORMAT_VERSION as usize..=FORMAT_VERSION as usize).contains(&version) {
            return Err(bad(format!(
                "model format version {version}; this eigenlight reads versions \
                 {OLDEST_FORMAT_VERSION} to {FORMAT_VERSION}: compress again or use a matching \
                 eigenlight"
            )));
        }
        let (width, height) = (num("width")?, num("height")?);
        let (q, p) = (num("q")?, num("components")?);
        if width == 0 || height == 0 || width.saturating_mul(height) > crate::image::MAX_PIXELS {
            return Err(bad(format!("image size {width}×{height} is not valid")));
        }
        let projection = named(
            get("projection")?,
            "projection",
            Projection::from_name,
            path,
        )?;
        let grid = HemisphereGrid::new(q, projection).map_err(|e| bad(e.to_string()))?;
        let n = grid.len();
        // Optional: models written before joint colour were per-channel.
        let color = match meta.get("color_basis") {
            None => ColorBasis::PerChannel,
            Some(v) => named(v, "color_basis", ColorBasis::from_name, path)?,
        };
        let joint = color == ColorBasis::Joint;
        if p == 0 || p > n * color.planes() {
            return Err(bad(format!("{p} components for {n} cells")));
        }
        let alignment = named(get("alignment")?, "alignment", Alignment::from_name, path)?;
        let angle_bins = num("angle_bins")?;
        if angle_bins == 0 || angle_bins > 65_535 {
            return Err(bad(format!("angle_bins {angle_bins} out of range")));
        }
        let threshold: f32 = get("threshold")?
            .parse()
            .map_err(|_| bad("metadata `threshold` is not a number".into()))?;
        let centred = match get("centred")? {
            "true" => true,
            "false" => false,
            v => return Err(bad(format!("metadata `centred` is {v:?}"))),
        };
        let interpolation = named(
            get("interpolation")?,
            "interpolation",
            Interpolation::from_name,
            path,
        )?;
        // Optional: models written before it interpolated linear values.
        let interpolation_space = match meta.get("interpolation_space") {
            None => InterpolationSpace::Linear,
            Some(v) => named(
                v,
                "interpolation_space",
                InterpolationSpace::from_name,
                path,
            )?,
        };
        let v = get("input_encoding")?;
        let input_encoding =
            Encoding::from_name(v).ok_or_else(|| bad(format!("unknown input_encoding {v:?}")))?;
        let lights = num("lights")?;
        let basis_kind = named(get("basis")?, "basis", BasisKind::from_name, path)?;
        let energy: Vec<f64> = serde_json::from_str(get("energy")?)
            .map_err(|_| bad("metadata `energy` is not a list of numbers".into()))?;
        if energy.len() != p {
            return Err(bad(format!("{} energies for {p} components", energy.len())));
        }

        let info = |name: &str, dtype: Dtype, shape: &[usize]| {
            let t = header
                .info(name)
                .ok_or_else(|| bad(format!("tensor `{name}` is missing")))?;
            if t.dtype != dtype || t.shape != shape {
                return Err(bad(format!(
                    "tensor `{name}` is {:?} {:?}, expected {dtype:?} {shape:?}",
                    t.dtype, t.shape
                )));
            }
            Ok(t.data_offsets)
        };
        let tensor = |name: &str, dtype: Dtype, shape: &[usize]| -> Result<Cow<'_, [u8]>> {
            let (start, end) = info(name, dtype, shape)?;
            source.read(start, end - start)
        };
        let floats = |name: &str, shape: &[usize]| -> Result<Vec<f32>> {
            // Coded models store their side information in f16.
            let half = header.info(name).is_some_and(|t| t.dtype == Dtype::F16);
            let v = if half {
                tensor(name, Dtype::F16, shape)?
                    .chunks_exact(2)
                    .map(|b| f16::from_le_bytes([b[0], b[1]]).to_f32())
                    .collect()
            } else {
                read_f32(&tensor(name, Dtype::F32, shape)?)
            };
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(bad(format!(
                    "tensor `{name}` holds a non-finite value at {i}"
                )));
            }
            Ok(v)
        };
        // Optional: absent means one cluster.
        let clusters = match meta.get("clusters") {
            None => 1,
            Some(v) => v
                .parse::<usize>()
                .ok()
                .filter(|k| (1..=u16::MAX as usize).contains(k))
                .ok_or_else(|| {
                    bad(format!(
                        "metadata `clusters` is {v:?}, not a number from 1 to {}",
                        u16::MAX
                    ))
                })?,
        };
        let lead: &[usize] = if clusters > 1 { &[clusters] } else { &[] };
        let map_shape: &[usize] = if joint { &[3, n] } else { &[n] };
        let basis_shape = [lead, &[p], map_shape].concat();
        // 8-bit bases (version 3, coded models): codes and each row's
        // offset and scale.
        let mut basis_8bit = None;
        let basis = if header.info("basis").is_some_and(|t| t.dtype == Dtype::U8) {
            let offsets = floats("basis_offset", &[lead, &[p]].concat())?;
            let scales = floats("basis_scale", &[lead, &[p]].concat())?;
            if let Some(i) = scales.iter().position(|&s| s < 0.0) {
                return Err(bad(format!("tensor `basis_scale` is negative at {i}")));
            }
            let params: Vec<[f32; 2]> = offsets
                .into_iter()
                .zip(scales)
                .map(|(o, s)| [o, s])
                .collect();
            let codes = tensor("basis", Dtype::U8, &basis_shape)?;
            let row = (codes.len() / params.len().max(1)).max(1);
            let v = codes
                .chunks(row)
                .zip(&params)
                .flat_map(|(r, &param)| r.iter().map(move |&c| basis_value(c, param)))
                .collect();
            basis_8bit = Some(params);
            v
        } else {
            floats("basis", &basis_shape)?
        };
        let dirs = floats("cell_directions", &[n, 3])?;
        let expect = grid.directions_f32();
        if dirs.iter().zip(&expect).any(|(a, b)| (a - b).abs() > 1e-4) {
            return Err(bad(
                "cell_directions do not match the grid named in the metadata".into(),
            ));
        }
        floats("cell_solid_angles", &[n])?;
        let covered = tensor("cell_covered", Dtype::U8, &[n])?
            .iter()
            .map(|&c| c != 0)
            .collect();
        let mean = if centred {
            Some(floats("mean", &[lead, map_shape].concat())?)
        } else {
            None
        };
        // A per-pixel map: raw u16 [H, W], or a coded model's PNG (`name_map`).
        let pixel_map = |name: &str| -> Result<Vec<u16>> {
            let coded = format!("{name}_map");
            if let Some(t) = header.info(&coded) {
                let len = t.shape.iter().product::<usize>();
                let data = tensor(&coded, Dtype::U8, &[len])?;
                return crate::model::plane_coding::decode_map(&data, width, height, &coded)
                    .map_err(|e| bad(e.to_string()));
            }
            Ok(tensor(name, Dtype::U16, &[height, width])?
                .chunks_exact(2)
                .map(|b| u16::from_le_bytes([b[0], b[1]]))
                .collect())
        };
        let angle_bins_px = match alignment {
            Alignment::MajorAxis => {
                let a = pixel_map("angle_bin")?;
                if let Some(i) = a.iter().position(|&x| x as usize >= angle_bins) {
                    return Err(bad(format!(
                        "angle bin {} at pixel {i} is not below angle_bins = {angle_bins}",
                        a[i]
                    )));
                }
                a
            }
            Alignment::None => Vec::new(),
            Alignment::Auto => {
                return Err(bad("alignment `auto` is not a stored alignment".into()));
            }
        };
        let cluster = if clusters > 1 {
            let c = pixel_map("cluster")?;
            if let Some(i) = c.iter().position(|&x| x as usize >= clusters) {
                return Err(bad(format!(
                    "cluster {} at pixel {i} is not below clusters = {clusters}",
                    c[i]
                )));
            }
            c
        } else {
            Vec::new()
        };
        let shape: &[usize] = if joint {
            &[height, width, p]
        } else {
            &[height, width, 3, p]
        };
        let quant = named(
            get("quantization")?,
            "quantization",
            Quantization::from_name,
            path,
        )?;
        let mut coded = None;
        let coefficients = match quant {
            Quantization::Webp => {
                let starts_info = header
                    .info("coefficient_image_offsets")
                    .ok_or_else(|| bad("tensor `coefficient_image_offsets` is missing".into()))?;
                let count = starts_info.shape.iter().product::<usize>();
                let starts: Vec<u64> = tensor("coefficient_image_offsets", Dtype::U64, &[count])?
                    .chunks_exact(8)
                    .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
                    .collect();
                let len = header
                    .info("coefficient_images")
                    .map(|t| t.shape.iter().product::<usize>())
                    .ok_or_else(|| bad("tensor `coefficient_images` is missing".into()))?;
                let all = tensor("coefficient_images", Dtype::U8, &[len])?;
                if starts.first() != Some(&0)
                    || starts.last() != Some(&(len as u64))
                    || starts.windows(2).any(|w| w[0] > w[1])
                {
                    return Err(bad(
                        "`coefficient_image_offsets` do not divide `coefficient_images`".into(),
                    ));
                }
                let images: Vec<Vec<u8>> = starts
                    .windows(2)
                    .map(|w| all[w[0] as usize..w[1] as usize].to_vec())
                    .collect();
                drop(all);
                let quality = meta
                    .get("plane_quality")
                    .and_then(|v| v.parse::<u8>().ok())
                    .filter(|&q| q <= 100)
                    .ok_or_else(|| bad("metadata `plane_quality` is not from 0 to 100".into()))?;
                let tile = meta
                    .get("plane_tile")
                    .and_then(|v| v.parse::<usize>().ok())
                    .filter(|&t| (1..=crate::model::plane_coding::MAX_TILE).contains(&t))
                    .ok_or_else(|| bad("metadata `plane_tile` is not a valid tile side".into()))?;
                let planes = color.sets() * p;
                let mut codes = Vec::new();
                if values {
                    codes = vec![0u8; width * height * planes];
                    decode_planes(
                        &images,
                        width,
                        height,
                        planes,
                        tile,
                        &mut codes,
                        "coded planes",
                    )
                    .map_err(|e| bad(e.to_string()))?;
                } else {
                    check_images(&images, width, height, planes, tile)
                        .map_err(|e| bad(e.to_string()))?;
                }
                coded = Some(CodedPlanes {
                    quality,
                    tile,
                    images,
                    basis_8bit: basis_8bit.take(),
                });
                Coefficients::U8 {
                    codes,
                    scale: floats("coefficient_scale", &[lead, &[p]].concat())?,
                    offset: floats("coefficient_offset", &[lead, &[p]].concat())?,
                }
            }
            Quantization::F32 => Coefficients::F32(floats("coefficients", shape)?),
            Quantization::F16 => {
                let raw = tensor("coefficients", Dtype::F16, shape)?;
                let v: Vec<f16> = raw
                    .chunks_exact(2)
                    .map(|b| f16::from_le_bytes([b[0], b[1]]))
                    .collect();
                if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                    return Err(bad(format!(
                        "tensor `coefficients` holds a non-finite value at {i}"
                    )));
                }
                Coefficients::F16(v)
            }
            Quantization::U8 => Coefficients::U8 {
                codes: if values {
                    tensor("coefficients", Dtype::U8, shape)?.into_owned()
                } else {
                    info("coefficients", Dtype::U8, shape)?;
                    Vec::new()
                },
                scale: floats("coefficient_scale", &[lead, &[p]].concat())?,
                offset: floats("coefficient_offset", &[lead, &[p]].concat())?,
            },
        };
        if basis_8bit.is_some() {
            return Err(bad(
                "tensor `basis` is 8-bit in a model that is not coded (`quantization` webp)".into(),
            ));
        }
        let model = Model {
            info: ModelInfo {
                width,
                height,
                q,
                projection,
                components: p,
                color,
                alignment,
                angle_bins,
                threshold,
                centred,
                interpolation,
                interpolation_space,
                input_encoding,
                lights,
                energy,
                basis_kind,
                selection: meta.get("selection").cloned(),
                clusters,
            },
            basis,
            mean,
            coefficients,
            angle_bins: angle_bins_px,
            cluster,
            covered,
            coded,
        };
        // Every value is finite by now, but finite numbers can still be
        // too large to relight: refused here, naming the file, rather than
        // relit to ±∞ (written as a black picture or an error later).
        model.check_response().map_err(|d| {
            bad(format!(
                "{d}: the file is damaged or was edited; compress the photographs again"
            ))
        })?;
        Ok(model)
    }
}

/// Decodes a coded model's images (`planes` planes of `w` × `h` in tiles of
/// side `tile`) into the codes `[pixel][plane]`; a few planes at a time in
/// parallel, so at most that many decoded planes are held besides the
/// codes. `what` names them in errors.
pub(super) fn decode_planes(
    images: &[Vec<u8>],
    w: usize,
    h: usize,
    planes: usize,
    tile: usize,
    codes: &mut [u8],
    what: &str,
) -> Result<()> {
    use crate::model::plane_coding::{decode_tile, tiles};
    use rayon::prelude::*;
    let parts = tiles(w, h, tile);
    if images.len() != planes * parts.len() || codes.len() != w * h * planes {
        return Err(Error::Invalid(format!(
            "{what}: {} images for {planes} planes of {} tiles",
            images.len(),
            parts.len()
        )));
    }
    let group = rayon::current_num_threads().max(1) * 2;
    for first in (0..planes).step_by(group) {
        let last = (first + group).min(planes);
        let decoded = (first..last)
            .into_par_iter()
            .map(|plane| -> Result<Vec<u8>> {
                let mut out = vec![0u8; w * h];
                let mut buf = Vec::new();
                for (t, &(x0, y0, tw, th)) in parts.iter().enumerate() {
                    buf.resize(tw * th, 0);
                    decode_tile(
                        &images[plane * parts.len() + t],
                        tw,
                        th,
                        &mut buf,
                        &format!("{what}: plane {plane}, tile {t}"),
                    )?;
                    for (r, row) in buf.chunks_exact(tw).enumerate() {
                        let at = (y0 + r) * w + x0;
                        out[at..at + tw].copy_from_slice(row);
                    }
                }
                Ok(out)
            })
            .collect::<Result<Vec<_>>>()?;
        codes
            .par_chunks_mut(planes)
            .enumerate()
            .for_each(|(px, c)| {
                for (i, plane) in decoded.iter().enumerate() {
                    c[first + i] = plane[px];
                }
            });
    }
    Ok(())
}

/// Checks a coded model's images by their headers (size of each tile)
/// without decoding them: the save check of [`Model::save`].
fn check_images(images: &[Vec<u8>], w: usize, h: usize, planes: usize, tile: usize) -> Result<()> {
    let parts = crate::model::plane_coding::tiles(w, h, tile);
    if images.len() != planes * parts.len() {
        return Err(Error::Invalid(format!(
            "{} images for {planes} planes of {} tiles",
            images.len(),
            parts.len()
        )));
    }
    for (i, img) in images.iter().enumerate() {
        let (_, _, tw, th) = parts[i % parts.len()];
        let (mut iw, mut ih) = (0i32, 0i32);
        // SAFETY: libwebp reads the header within the slice's length.
        let ok = unsafe { libwebp_sys::WebPGetInfo(img.as_ptr(), img.len(), &mut iw, &mut ih) };
        if ok == 0 || (iw as usize, ih as usize) != (tw, th) {
            return Err(Error::Invalid(format!(
                "coded plane {}, tile {}: not a {tw}×{th} WebP image",
                i / parts.len(),
                i % parts.len()
            )));
        }
    }
    Ok(())
}

/// The `format_version` of the model file at `path` (its header only).
pub fn format_version(path: &Path) -> Result<u32> {
    let file = crate::files::open_input(path, u64::MAX)?;
    let t = FileTensors::new(&file, path)?;
    t.header
        .metadata()
        .as_ref()
        .and_then(|m| m.get("format_version"))
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| Error::format(path, "no format_version: not an eigenlight model"))
}

/// Where a model's tensors are read from: its parsed header and the bytes
/// of its data section.
pub(super) trait TensorSource {
    fn header(&self) -> &Metadata;
    /// `len` bytes from `start` of the data section.
    fn read(&self, start: usize, len: usize) -> Result<Cow<'_, [u8]>>;
}

/// The tensors of a model's bytes in memory.
struct SliceTensors<'a> {
    header: Metadata,
    data: &'a [u8],
}

impl TensorSource for SliceTensors<'_> {
    fn header(&self) -> &Metadata {
        &self.header
    }
    fn read(&self, start: usize, len: usize) -> Result<Cow<'_, [u8]>> {
        // The header was validated against the buffer's length.
        Ok(Cow::Borrowed(&self.data[start..start + len]))
    }
}

/// The tensors of a model file, each read when asked for.
pub(super) struct FileTensors<'a> {
    header: Metadata,
    file: &'a std::fs::File,
    /// Where the data section starts.
    data_start: u64,
    path: &'a Path,
}

/// The longest header read (the crate's own limit).
const MAX_HEADER_BYTES: usize = 100_000_000;

impl<'a> FileTensors<'a> {
    /// Reads and validates the header of `file` (named `path` in errors):
    /// offsets contiguous from 0 and ending where the file ends.
    pub(super) fn new(file: &'a std::fs::File, path: &'a Path) -> Result<Self> {
        let bad = |d: String| {
            Error::format(
                path,
                format!(
                    "not a readable safetensors model ({d}); the file may be truncated: \
                     compress again"
                ),
            )
        };
        let file_len = file.metadata().map_err(|e| Error::io(path, e))?.len();
        let mut len = [0u8; 8];
        read_at(file, 0, &mut len).map_err(|_| bad("no header".into()))?;
        let n = u64::from_le_bytes(len);
        if n as usize > MAX_HEADER_BYTES || n + 8 > file_len {
            return Err(bad(format!(
                "a header of {n} bytes in a file of {file_len}"
            )));
        }
        let mut text = vec![0u8; n as usize];
        read_at(file, 8, &mut text).map_err(|e| bad(e.to_string()))?;
        let header: Metadata = serde_json::from_slice(&text).map_err(|e| bad(e.to_string()))?;
        // Metadata's own validation made the offsets contiguous from 0.
        let end = header
            .tensors()
            .values()
            .map(|t| t.data_offsets.1)
            .max()
            .unwrap_or(0) as u64;
        if 8 + n + end != file_len {
            return Err(bad(format!(
                "the header describes {} bytes, the file holds {file_len}",
                8 + n + end
            )));
        }
        Ok(FileTensors {
            header,
            file,
            data_start: 8 + n,
            path,
        })
    }
}

impl TensorSource for FileTensors<'_> {
    fn header(&self) -> &Metadata {
        &self.header
    }
    fn read(&self, start: usize, len: usize) -> Result<Cow<'_, [u8]>> {
        let mut out: Vec<u8> = Vec::new();
        out.try_reserve_exact(len).map_err(|_| {
            Error::Invalid(format!(
                "{}: {len} bytes of a tensor do not fit in memory",
                self.path.display()
            ))
        })?;
        out.resize(len, 0);
        read_at(self.file, self.data_start + start as u64, &mut out)
            .map_err(|e| Error::io(self.path, e))?;
        Ok(Cow::Owned(out))
    }
}

/// Fills `buf` from `file` at `offset`.
fn read_at(file: &std::fs::File, offset: u64, buf: &mut [u8]) -> std::io::Result<()> {
    #[cfg(unix)]
    {
        std::os::unix::fs::FileExt::read_exact_at(file, buf, offset)
    }
    #[cfg(not(unix))]
    {
        use std::io::{Read, Seek, SeekFrom};
        let mut f = file;
        f.seek(SeekFrom::Start(offset))?;
        f.read_exact(buf)
    }
}

fn named<T>(value: &str, key: &str, parse: impl Fn(&str) -> Option<T>, path: &Path) -> Result<T> {
    parse(value)
        .ok_or_else(|| Error::format(path, format!("unknown {key} {value:?} in the metadata")))
}

fn read_f32(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}
