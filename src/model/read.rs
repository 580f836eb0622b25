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

    /// [`Model::load`] of a coded model with its planes left coded: the
    /// codes are empty and its images only checked by their headers, so
    /// the model holds a few bytes a pixel. It is good only for what reads
    /// the codes from its planes a row of tiles at a time (the web
    /// export's tile pyramid), so only a model whose planes are tiled is
    /// read so; any other it gives as [`Model::load`].
    pub(crate) fn load_planes_coded(path: &Path) -> Result<Model> {
        let file = crate::files::open_input(path, u64::MAX)?;
        let source = FileTensors::new(&file, path)?;
        // Told by the metadata, so the file is parsed once either way (a
        // header that does not say so is parsed whole, and its errors are
        // the load's).
        let meta = source.header().metadata().as_ref();
        let num = |k: &str| {
            meta.and_then(|m| m.get(k))
                .and_then(|v| v.parse::<usize>().ok())
        };
        let coded = meta
            .and_then(|m| m.get("quantization"))
            .and_then(|v| Quantization::from_name(v))
            == Some(Quantization::Webp);
        let tiled = match (num("plane_tile"), num("width"), num("height")) {
            (Some(t), Some(w), Some(h)) => coded && t < w.max(h),
            _ => false,
        };
        Model::parse(&source, path, !tiled)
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
    /// model is then only good for the check). Read in the order the parts
    /// depend on each other: the metadata (settings and grid), the basis
    /// and the cells, the per-pixel maps, then the coefficients.
    pub(super) fn parse(source: &dyn TensorSource, path: &Path, values: bool) -> Result<Model> {
        let r = Reader::new(source, path)?;
        let (info, grid) = r.model_info()?;
        let n = grid.len();
        let (basis, basis_8bit) = r.basis(&info, n)?;
        let covered = r.cells(&grid)?;
        let mean = if info.centred {
            Some(r.floats("mean", &[lead(&info), map_shape(&info, n)].concat())?)
        } else {
            None
        };
        let (angle_bins, cluster) = r.pixel_maps(&info)?;
        let (coefficients, coded) = r.coefficients(&info, basis_8bit, values)?;
        let model = Model {
            info,
            basis,
            mean,
            coefficients,
            angle_bins,
            cluster,
            covered,
            coded,
        };
        // Every value is finite by now, but finite numbers can still be
        // too large to relight: refused here, naming the file, rather than
        // relit to ±∞ (written as a black picture or an error later).
        model.check_response().map_err(|d| {
            r.bad(format!(
                "{d}: the file is damaged or was edited; compress the photographs again"
            ))
        })?;
        Ok(model)
    }
}

/// An 8-bit basis' (offset, scale) per row.
type BasisCodes = Vec<[f32; 2]>;

/// The leading shape of per-cluster tensors: `[K]` when clustered.
fn lead(info: &ModelInfo) -> Vec<usize> {
    if info.clusters > 1 {
        vec![info.clusters]
    } else {
        Vec::new()
    }
}

/// A map's shape over `n` cells: `[3, n]` for joint colour, else `[n]`.
fn map_shape(info: &ModelInfo, n: usize) -> Vec<usize> {
    if info.color == ColorBasis::Joint {
        vec![3, n]
    } else {
        vec![n]
    }
}

/// A model file being read: its tensors and metadata, each looked up with
/// its dtype, shape and values checked, every error naming the file.
struct Reader<'a> {
    source: &'a dyn TensorSource,
    meta: std::collections::HashMap<String, String>,
    path: &'a Path,
}

impl<'a> Reader<'a> {
    fn new(source: &'a dyn TensorSource, path: &'a Path) -> Result<Reader<'a>> {
        let meta = source
            .header()
            .metadata()
            .clone()
            .ok_or_else(|| Error::format(path, "no metadata: not an eigenlight model"))?;
        Ok(Reader { source, meta, path })
    }

    fn bad(&self, d: String) -> Error {
        Error::format(self.path, d)
    }

    /// A metadata value that must be there.
    fn get(&self, k: &str) -> Result<&str> {
        self.meta.get(k).map(String::as_str).ok_or_else(|| {
            self.bad(format!(
                "metadata lacks `{k}`: not an eigenlight model, or edited"
            ))
        })
    }

    fn num(&self, k: &str) -> Result<usize> {
        self.get(k)?
            .parse::<usize>()
            .map_err(|_| self.bad(format!("metadata `{k}` is not a whole number")))
    }

    /// A setting by its name ([`named`]); `absent` for files written
    /// before the setting existed, else it must be there.
    fn setting<T>(
        &self,
        k: &str,
        absent: Option<T>,
        parse: impl Fn(&str) -> Option<T>,
    ) -> Result<T> {
        match (self.meta.get(k), absent) {
            (None, Some(old)) => Ok(old),
            (None, None) => named(self.get(k)?, k, parse, self.path),
            (Some(v), _) => named(v, k, parse, self.path),
        }
    }

    /// Where tensor `name` lies, checked to be of `dtype` and `shape`.
    fn info(&self, name: &str, dtype: Dtype, shape: &[usize]) -> Result<(usize, usize)> {
        let t = self
            .source
            .header()
            .info(name)
            .ok_or_else(|| self.bad(format!("tensor `{name}` is missing")))?;
        if t.dtype != dtype || t.shape != shape {
            return Err(self.bad(format!(
                "tensor `{name}` is {:?} {:?}, expected {dtype:?} {shape:?}",
                t.dtype, t.shape
            )));
        }
        Ok(t.data_offsets)
    }

    /// The bytes of tensor `name`, checked as [`Reader::info`] does.
    fn tensor(&self, name: &str, dtype: Dtype, shape: &[usize]) -> Result<Cow<'a, [u8]>> {
        let (start, end) = self.info(name, dtype, shape)?;
        self.source.read(start, end - start)
    }

    /// The length of a one-dimensional tensor of any length, if it is there.
    fn length(&self, name: &str) -> Option<usize> {
        let t = self.source.header().info(name)?;
        Some(t.shape.iter().product::<usize>())
    }

    /// Tensor `name` as finite f32 values, stored as f32 or (coded models'
    /// side information) f16.
    fn floats(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let header = self.source.header();
        let half = header.info(name).is_some_and(|t| t.dtype == Dtype::F16);
        let v = if half {
            self.tensor(name, Dtype::F16, shape)?
                .chunks_exact(2)
                .map(|b| f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect()
        } else {
            read_f32(&self.tensor(name, Dtype::F32, shape)?)
        };
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(self.bad(format!("tensor `{name}` holds a non-finite value at {i}")));
        }
        Ok(v)
    }

    /// The metadata: format and version, image size, grid and settings.
    fn model_info(&self) -> Result<(ModelInfo, HemisphereGrid)> {
        if self.get("format")? != FORMAT_NAME {
            return Err(self.bad(format!(
                "format is {:?}, not {FORMAT_NAME}",
                self.get("format")?
            )));
        }
        let version = self.num("format_version")?;
        if !(OLDEST_FORMAT_VERSION as usize..=FORMAT_VERSION as usize).contains(&version) {
            return Err(self.bad(format!(
                "model format version {version}; this eigenlight reads versions \
                 {OLDEST_FORMAT_VERSION} to {FORMAT_VERSION}: compress again or use a matching \
                 eigenlight"
            )));
        }
        let (width, height) = (self.num("width")?, self.num("height")?);
        let (q, p) = (self.num("q")?, self.num("components")?);
        if width == 0 || height == 0 || width.saturating_mul(height) > crate::image::MAX_PIXELS {
            return Err(self.bad(format!("image size {width}×{height} is not valid")));
        }
        let projection = self.setting("projection", None, Projection::from_name)?;
        let grid = HemisphereGrid::new(q, projection).map_err(|e| self.bad(e.to_string()))?;
        let n = grid.len();
        // Optional: models written before joint colour were per-channel.
        let color = self.setting(
            "color_basis",
            Some(ColorBasis::PerChannel),
            ColorBasis::from_name,
        )?;
        if p == 0 || p > n * color.planes() {
            return Err(self.bad(format!("{p} components for {n} cells")));
        }
        let alignment = self.setting("alignment", None, Alignment::from_name)?;
        let angle_bins = self.num("angle_bins")?;
        if angle_bins == 0 || angle_bins > 65_535 {
            return Err(self.bad(format!("angle_bins {angle_bins} out of range")));
        }
        let threshold: f32 = self
            .get("threshold")?
            .parse()
            .map_err(|_| self.bad("metadata `threshold` is not a number".into()))?;
        let centred = match self.get("centred")? {
            "true" => true,
            "false" => false,
            v => return Err(self.bad(format!("metadata `centred` is {v:?}"))),
        };
        let interpolation = self.setting("interpolation", None, Interpolation::from_name)?;
        // Optional: models written before it interpolated linear values.
        let interpolation_space = self.setting(
            "interpolation_space",
            Some(InterpolationSpace::Linear),
            InterpolationSpace::from_name,
        )?;
        let v = self.get("input_encoding")?;
        let input_encoding = Encoding::from_name(v)
            .ok_or_else(|| self.bad(format!("unknown input_encoding {v:?}")))?;
        let lights = self.num("lights")?;
        let basis_kind = self.setting("basis", None, BasisKind::from_name)?;
        let energy: Vec<f64> = serde_json::from_str(self.get("energy")?)
            .map_err(|_| self.bad("metadata `energy` is not a list of numbers".into()))?;
        if energy.len() != p {
            return Err(self.bad(format!("{} energies for {p} components", energy.len())));
        }
        // Optional: absent means one cluster.
        let clusters = match self.meta.get("clusters") {
            None => 1,
            Some(v) => v
                .parse::<usize>()
                .ok()
                .filter(|k| (1..=u16::MAX as usize).contains(k))
                .ok_or_else(|| {
                    self.bad(format!(
                        "metadata `clusters` is {v:?}, not a number from 1 to {}",
                        u16::MAX
                    ))
                })?,
        };
        let info = ModelInfo {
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
            selection: self.meta.get("selection").cloned(),
            clusters,
        };
        Ok((info, grid))
    }

    /// The basis over `n` cells, and a coded model's 8-bit basis
    /// parameters (version 3: codes and each row's offset and scale).
    fn basis(&self, info: &ModelInfo, n: usize) -> Result<(Vec<f32>, Option<BasisCodes>)> {
        let p = info.components;
        let lead = lead(info);
        let shape = [lead.clone(), vec![p], map_shape(info, n)].concat();
        let header = self.source.header();
        if header.info("basis").is_none_or(|t| t.dtype != Dtype::U8) {
            return Ok((self.floats("basis", &shape)?, None));
        }
        let rows = [lead, vec![p]].concat();
        let offsets = self.floats("basis_offset", &rows)?;
        let scales = self.floats("basis_scale", &rows)?;
        if let Some(i) = scales.iter().position(|&s| s < 0.0) {
            return Err(self.bad(format!("tensor `basis_scale` is negative at {i}")));
        }
        let params: Vec<[f32; 2]> = offsets
            .into_iter()
            .zip(scales)
            .map(|(o, s)| [o, s])
            .collect();
        let codes = self.tensor("basis", Dtype::U8, &shape)?;
        let row = (codes.len() / params.len().max(1)).max(1);
        let v = codes
            .chunks(row)
            .zip(&params)
            .flat_map(|(r, &param)| r.iter().map(move |&c| basis_value(c, param)))
            .collect();
        Ok((v, Some(params)))
    }

    /// The cells' tables, checked against `grid`; which cells a light
    /// covers.
    fn cells(&self, grid: &HemisphereGrid) -> Result<Vec<bool>> {
        let n = grid.len();
        let dirs = self.floats("cell_directions", &[n, 3])?;
        let expect = grid.directions_f32();
        if dirs.iter().zip(&expect).any(|(a, b)| (a - b).abs() > 1e-4) {
            return Err(
                self.bad("cell_directions do not match the grid named in the metadata".into())
            );
        }
        self.floats("cell_solid_angles", &[n])?;
        Ok(self
            .tensor("cell_covered", Dtype::U8, &[n])?
            .iter()
            .map(|&c| c != 0)
            .collect())
    }

    /// A per-pixel map: raw u16 [H, W], or a coded model's PNG (`name_map`).
    fn pixel_map(&self, name: &str, width: usize, height: usize) -> Result<Vec<u16>> {
        let coded = format!("{name}_map");
        if let Some(len) = self.length(&coded) {
            let data = self.tensor(&coded, Dtype::U8, &[len])?;
            return crate::model::plane_coding::decode_map(&data, width, height, &coded)
                .map_err(|e| self.bad(e.to_string()));
        }
        Ok(self
            .tensor(name, Dtype::U16, &[height, width])?
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
            .collect())
    }

    /// The angle bin of each pixel (aligned models) and its cluster
    /// (clustered ones), each checked to be in range; empty where unused.
    fn pixel_maps(&self, info: &ModelInfo) -> Result<(Vec<u16>, Vec<u16>)> {
        let (width, height) = (info.width, info.height);
        let (angle_bins, clusters) = (info.angle_bins, info.clusters);
        let bins = match info.alignment {
            Alignment::MajorAxis => {
                let a = self.pixel_map("angle_bin", width, height)?;
                if let Some(i) = a.iter().position(|&x| x as usize >= angle_bins) {
                    return Err(self.bad(format!(
                        "angle bin {} at pixel {i} is not below angle_bins = {angle_bins}",
                        a[i]
                    )));
                }
                a
            }
            Alignment::None => Vec::new(),
            Alignment::Auto => {
                return Err(self.bad("alignment `auto` is not a stored alignment".into()));
            }
        };
        let cluster = if clusters > 1 {
            let c = self.pixel_map("cluster", width, height)?;
            if let Some(i) = c.iter().position(|&x| x as usize >= clusters) {
                return Err(self.bad(format!(
                    "cluster {} at pixel {i} is not below clusters = {clusters}",
                    c[i]
                )));
            }
            c
        } else {
            Vec::new()
        };
        Ok((bins, cluster))
    }

    /// The coefficients as stored (`quantization`), and a coded model's
    /// planes (with `basis_8bit`, which only a coded model may have).
    fn coefficients(
        &self,
        info: &ModelInfo,
        basis_8bit: Option<BasisCodes>,
        values: bool,
    ) -> Result<(Coefficients, Option<CodedPlanes>)> {
        let (width, height, p) = (info.width, info.height, info.components);
        let shape: &[usize] = if info.color == ColorBasis::Joint {
            &[height, width, p]
        } else {
            &[height, width, 3, p]
        };
        let quant = self.setting("quantization", None, Quantization::from_name)?;
        if quant != Quantization::Webp && basis_8bit.is_some() {
            return Err(self.bad(
                "tensor `basis` is 8-bit in a model that is not coded (`quantization` webp)".into(),
            ));
        }
        let coefficients = match quant {
            Quantization::Webp => return self.coded_planes(info, basis_8bit, values),
            Quantization::F32 => Coefficients::F32(self.floats("coefficients", shape)?),
            Quantization::F16 => {
                let raw = self.tensor("coefficients", Dtype::F16, shape)?;
                let v: Vec<f16> = raw
                    .chunks_exact(2)
                    .map(|b| f16::from_le_bytes([b[0], b[1]]))
                    .collect();
                if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                    return Err(self.bad(format!(
                        "tensor `coefficients` holds a non-finite value at {i}"
                    )));
                }
                Coefficients::F16(v)
            }
            Quantization::U8 => {
                let codes = if values {
                    self.tensor("coefficients", Dtype::U8, shape)?.into_owned()
                } else {
                    self.info("coefficients", Dtype::U8, shape)?;
                    Vec::new()
                };
                self.codes(info, codes)?
            }
        };
        Ok((coefficients, None))
    }

    /// 8-bit `codes` with their scale and offset per component (and
    /// cluster).
    fn codes(&self, info: &ModelInfo, codes: Vec<u8>) -> Result<Coefficients> {
        let rows = [lead(info), vec![info.components]].concat();
        Ok(Coefficients::U8 {
            codes,
            scale: self.floats("coefficient_scale", &rows)?,
            offset: self.floats("coefficient_offset", &rows)?,
        })
    }

    /// A coded model's planes: its images, decoded into 8-bit codes (or,
    /// without `values`, only checked), with their scales and offsets.
    fn coded_planes(
        &self,
        info: &ModelInfo,
        basis_8bit: Option<BasisCodes>,
        values: bool,
    ) -> Result<(Coefficients, Option<CodedPlanes>)> {
        let (width, height) = (info.width, info.height);
        let count = self
            .length("coefficient_image_offsets")
            .ok_or_else(|| self.bad("tensor `coefficient_image_offsets` is missing".into()))?;
        let starts: Vec<u64> = self
            .tensor("coefficient_image_offsets", Dtype::U64, &[count])?
            .chunks_exact(8)
            .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
            .collect();
        let len = self
            .length("coefficient_images")
            .ok_or_else(|| self.bad("tensor `coefficient_images` is missing".into()))?;
        let all = self.tensor("coefficient_images", Dtype::U8, &[len])?;
        if starts.first() != Some(&0)
            || starts.last() != Some(&(len as u64))
            || starts.windows(2).any(|w| w[0] > w[1])
        {
            return Err(
                self.bad("`coefficient_image_offsets` do not divide `coefficient_images`".into())
            );
        }
        let images: Vec<Vec<u8>> = starts
            .windows(2)
            .map(|w| all[w[0] as usize..w[1] as usize].to_vec())
            .collect();
        drop(all);
        let quality = self
            .meta
            .get("plane_quality")
            .and_then(|v| v.parse::<u8>().ok())
            .filter(|&q| q <= 100)
            .ok_or_else(|| self.bad("metadata `plane_quality` is not from 0 to 100".into()))?;
        let tile = self
            .meta
            .get("plane_tile")
            .and_then(|v| v.parse::<usize>().ok())
            .filter(|&t| (1..=crate::model::plane_coding::MAX_TILE).contains(&t))
            .ok_or_else(|| self.bad("metadata `plane_tile` is not a valid tile side".into()))?;
        let planes = info.color.sets() * info.components;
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
            .map_err(|e| self.bad(e.to_string()))?;
        } else {
            check_images(&images, width, height, planes, tile)
                .map_err(|e| self.bad(e.to_string()))?;
        }
        let coefficients = self.codes(info, codes)?;
        let coded = CodedPlanes {
            quality,
            tile,
            images,
            basis_8bit,
        };
        Ok((coefficients, Some(coded)))
    }
}

/// Decodes a coded model's images (`planes` planes of `w` × `h` in tiles of
/// side `tile`) into the codes `[pixel][plane]`, a row of tiles at a time
/// ([`decode_band`]). `what` names them in errors.
pub(super) fn decode_planes(
    images: &[Vec<u8>],
    w: usize,
    h: usize,
    planes: usize,
    tile: usize,
    codes: &mut [u8],
    what: &str,
) -> Result<()> {
    if codes.len() != w * h * planes {
        return Err(Error::Invalid(format!(
            "{what}: {} codes for {planes} planes of {w}×{h}",
            codes.len()
        )));
    }
    let tile = tile.max(1);
    for (band, out) in codes.chunks_mut(tile * w * planes).enumerate() {
        decode_band(images, (w, h), planes, tile, band, out, what)?;
    }
    Ok(())
}

/// Decodes row `band` of the tiles (side `tile`) of a coded model's images
/// (`planes` planes of `w` × `h`) into `out`, the codes `[pixel][plane]` of
/// the band's rows: a few planes at a time, each plane's tiles in parallel,
/// so at most that many planes of the band are held besides `out`.
/// `what` names the images in errors.
pub(crate) fn decode_band(
    images: &[Vec<u8>],
    (w, h): (usize, usize),
    planes: usize,
    tile: usize,
    band: usize,
    out: &mut [u8],
    what: &str,
) -> Result<()> {
    use crate::model::plane_coding::{decode_tile, tiles};
    use rayon::prelude::*;
    let parts = tiles(w, h, tile);
    let y0 = band * tile;
    let rows = tile.min(h.saturating_sub(y0));
    let in_band: Vec<usize> = (0..parts.len()).filter(|&t| parts[t].1 == y0).collect();
    if images.len() != planes * parts.len() || rows == 0 || out.len() != rows * w * planes {
        return Err(Error::Invalid(format!(
            "{what}: {} images for {planes} planes of {} tiles (row {band} of tiles)",
            images.len(),
            parts.len()
        )));
    }
    let group = rayon::current_num_threads().max(1) * 2;
    for first in (0..planes).step_by(group) {
        let last = (first + group).min(planes);
        // Each (plane, tile) of the group decoded on its own.
        let decoded = (first..last)
            .flat_map(|plane| in_band.iter().map(move |&t| (plane, t)))
            .collect::<Vec<_>>()
            .into_par_iter()
            .map(|(plane, t)| -> Result<Vec<u8>> {
                let (_, _, tw, th) = parts[t];
                let mut buf = vec![0u8; tw * th];
                decode_tile(
                    &images[plane * parts.len() + t],
                    tw,
                    th,
                    &mut buf,
                    &format!("{what}: plane {plane}, tile {t}"),
                )?;
                Ok(buf)
            })
            .collect::<Result<Vec<_>>>()?;
        out.par_chunks_mut(w * planes)
            .enumerate()
            .for_each(|(r, row)| {
                for (i, plane) in (first..last).enumerate() {
                    for (j, &t) in in_band.iter().enumerate() {
                        let (x0, _, tw, _) = parts[t];
                        let src = &decoded[i * in_band.len() + j][r * tw..(r + 1) * tw];
                        for (x, &v) in src.iter().enumerate() {
                            row[(x0 + x) * planes + plane] = v;
                        }
                    }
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
        crate::files::read_at(file, 0, &mut len).map_err(|_| bad("no header".into()))?;
        let n = u64::from_le_bytes(len);
        if n as usize > MAX_HEADER_BYTES || n + 8 > file_len {
            return Err(bad(format!(
                "a header of {n} bytes in a file of {file_len}"
            )));
        }
        let mut text = vec![0u8; n as usize];
        crate::files::read_at(file, 8, &mut text).map_err(|e| bad(e.to_string()))?;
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
        crate::files::read_at(self.file, self.data_start + start as u64, &mut out)
            .map_err(|e| Error::io(self.path, e))?;
        Ok(Cow::Owned(out))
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
