//! The model, the vocabulary the whole library shares, and its file: one
//! self-describing safetensors file, readable from Python with
//! `safetensors.numpy.load_file`.
//!
//! Tensors (little-endian):
//! - `basis` f32 [P, N]: eigencomponents over the N cells (aligned frame),
//!   shared by the three colour planes; for a *joint colour* model
//!   (`color_basis` = `joint`) [P, 3, N]: each eigencomponent a coloured
//!   map (R, G, B planes).
//! - `mean` f32 `[N]` (joint: [3, N]): the mean map, when the PCA was centred.
//! - `coefficients` `[H, W, 3, P]` (joint: [H, W, P]): f32, f16, or u8 with
//!   `coefficient_scale` / `coefficient_offset` f32 `[P]`: value = offset + scale·q.
//! - `angle_bin` u16 [H, W]: per-pixel alignment angle (aligned models) as a
//!   bin: angle = 2π·bin/`angle_bins` radians; the pixel's map ≈
//!   Rot(angle)(mean + Σ κ φ).
//! - `cell_directions` f32 [N, 3], `cell_solid_angles` f32 `[N]`.
//! - `cell_covered` u8 `[N]`: 1 where the input lights covered the cell.
//! - Clustered models (`clusters` = K > 1 in the metadata; absent means 1,
//!   and such files are unchanged): `basis` [K, P, (3,) N], `mean`
//!   [K, (3,) N], `cluster` u16 [H, W] (each pixel's cluster), 8-bit
//!   `coefficient_scale` / `coefficient_offset` [K, P]: one basis, mean and
//!   8-bit range per cluster (Sloan et al. 2003's clustered PCA).
//!
//! - Coded models (`quantization` = `webp`, format version 2): the planes
//!   as WebP images (`coefficient_images`, `coefficient_image_offsets`),
//!   bases and means in f16, the per-pixel maps as PNG (`cluster_map`,
//!   `angle_bin_map`); version 3 adds 8-bit bases: `basis` u8 with
//!   `basis_offset` / `basis_scale` f32 `[(K,) P]`: value = offset +
//!   scale·code, one range a cluster's component.
//!
//! Metadata (strings) names the format and version, Q, projection, P,
//! alignment, colour space, image size and how the maps were made.
//!
//! This folder is the bottom layer of the library, the vocabulary every
//! other part shares; it imports only the shared basics (`image`, `error`,
//! `files`, `atomic`). Its parts:
//! - [`grid`]: the Q×Q hemisphere disc the maps live on;
//! - [`rotation`]: the angle bins an aligned model stores and the
//!   band-limited rotation of maps (one table for compress and relight);
//! - the model type here ([`Model`], [`ModelInfo`], [`synthetic`]), its
//!   settings (`settings.rs`: [`Quantization`], [`ColorBasis`],
//!   [`Alignment`], [`BasisKind`], [`Interpolation`],
//!   [`InterpolationSpace`]), its stored coefficients and their quantisers
//!   (`coefficients.rs`: [`Coefficients`], [`u8_parameters`],
//!   [`uniform_parameters`], …), reading (`read.rs`: [`Model::load`],
//!   [`Model::from_bytes`], [`format_version`]) and writing (`write.rs`:
//!   [`Model::save`], [`Model::to_bytes`]); these files are private, their
//!   items are named from here only;
//! - [`plane_coding`]: a coded model's WebP planes and PNG maps;
//! - [`rti`]: the fixed RTI bases (PTM, HSH, SH), their least-squares
//!   solver, and the builder of a model from a fixed basis;
//! - [`legacy`]: legacy RTI files (`.ptm`, HSH `.rti`) read as models and
//!   written;
//! - [`load_model`] (`load.rs`): reads any model file, choosing the reader
//!   by the file's content ([`ModelFormat`]).

pub mod grid;
pub mod legacy;
pub mod plane_coding;
pub mod rotation;
pub mod rti;

mod coefficients;
mod load;
mod read;
mod settings;
mod write;
pub(crate) use write::MapImages;

pub use coefficients::{
    Coefficients, basis_8bit_parameters, basis_code, basis_value, coded_step_fineness, encode_u8,
    group_ranges, round_basis_8bit, u8_parameters, uniform_parameters, widen_ranges,
};
pub(crate) use load::load_model_planes_coded;
pub use load::{ModelFormat, load_model};
pub(crate) use read::decode_band;
pub use read::format_version;
pub use settings::{
    Alignment, BasisKind, ColorBasis, Interpolation, InterpolationSpace, Quantization,
};

use crate::image::Encoding;
use crate::model::grid::{HemisphereGrid, Projection};
use crate::model::read::decode_planes;
use crate::model::rotation::AngleBins;
use crate::{Error, Result};
use half::f16;
use std::path::Path;

/// The `format` metadata value.
pub const FORMAT_NAME: &str = "eigenlight-model";
/// The newest `format_version` this library writes (it reads 1 to 3).
/// Version 2 added coded models (`quantization` = `webp`); its other
/// models are laid out as version 1's. Version 3 added a coded model's
/// bases in 8 bits (`basis` u8 with `basis_offset` and `basis_scale`); a
/// model without them is written as version 2, which older readers read.
pub const FORMAT_VERSION: u32 = 3;
/// The `format_version` of a model whose file needs nothing of version 3.
const FORMAT_VERSION_WITHOUT_8BIT_BASES: u32 = 2;
/// The oldest `format_version` this library reads.
pub const OLDEST_FORMAT_VERSION: u32 = 1;

/// What a model is: its metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInfo {
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Grid size Q.
    pub q: usize,
    /// Grid projection.
    pub projection: Projection,
    /// Number of eigencomponents P.
    pub components: usize,
    /// Grey eigencomponents shared by the planes, or coloured ones.
    pub color: ColorBasis,
    /// Alignment.
    pub alignment: Alignment,
    /// Angle bins (1 for unaligned models).
    pub angle_bins: usize,
    /// Alignment threshold (fraction of the map's maximum intensity).
    pub threshold: f32,
    /// Whether the PCA was centred (a `mean` tensor exists).
    pub centred: bool,
    /// How light samples were laid onto the cells.
    pub interpolation: Interpolation,
    /// What was interpolated between lights (linear or encoded values).
    pub interpolation_space: InterpolationSpace,
    /// Transfer function the 8/16-bit input images had (outputs may match it).
    pub input_encoding: Encoding,
    /// Number of input lights.
    pub lights: usize,
    /// Fraction of variance captured by each component.
    pub energy: Vec<f64>,
    /// What the basis functions are (PCA, or a classical RTI basis fitted
    /// per pixel and evaluated at the cells).
    pub basis_kind: BasisKind,
    /// How the settings were chosen (cross-validation scores, JSON text),
    /// when they were; stored as the `selection` metadata.
    pub selection: Option<String>,
    /// Clusters K of clustered PCA, each with its own basis and mean (1:
    /// one basis for all pixels).
    pub clusters: usize,
}

/// A compressed relightable image.
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    /// Metadata.
    pub info: ModelInfo,
    /// Eigencomponents, [P, N] (joint colour: [P, 3, N]); clustered:
    /// [K, P, ..].
    pub basis: Vec<f32>,
    /// Mean map `[N]` (joint colour: [3, N]) when centred; clustered: [K, ..].
    pub mean: Option<Vec<f32>>,
    /// Coefficients `[H, W, 3, P]` (joint colour: [H, W, P]).
    pub coefficients: Coefficients,
    /// Per-pixel alignment angle bins [H, W] (empty when unaligned).
    pub angle_bins: Vec<u16>,
    /// Per-pixel cluster [H, W] (empty when the model has one cluster).
    pub cluster: Vec<u16>,
    /// Cells the input lights covered, `[N]`.
    pub covered: Vec<bool>,
    /// A coded model's stored planes (its codes, decoded, are in
    /// `coefficients`), `None` for every other storage.
    pub coded: Option<CodedPlanes>,
}

/// A coded model's coefficient planes as its file stores them.
#[derive(Debug, Clone, PartialEq)]
pub struct CodedPlanes {
    /// WebP quality (0–100) they were coded at.
    pub quality: u8,
    /// Tile side: a plane wider or taller is cut into tiles.
    pub tile: usize,
    /// One WebP image per plane and tile: plane s·P + k holds colour set s,
    /// component k; each plane's tiles in raster order
    /// ([`crate::model::plane_coding::tiles`]).
    pub images: Vec<Vec<u8>>,
    /// The bases in 8 bits: each basis row's (offset, scale), rows in the
    /// basis's order (cluster, then component; a row is one component's
    /// map, all its colour planes), the values in memory being
    /// `offset + code · scale` ([`basis_8bit_parameters`]). `None`: the
    /// bases in f16.
    pub basis_8bit: Option<Vec<[f32; 2]>>,
}

impl CodedPlanes {
    /// Bytes of all images.
    pub fn bytes(&self) -> usize {
        self.images.iter().map(Vec::len).sum()
    }
}

/// What [`Model::response_bound`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResponseBound {
    /// The bound on |relit value| under light of total intensity 1 (f64:
    /// it may pass the f32 range, and is +∞ for non-finite numbers).
    pub value: f64,
    /// The largest term of the cluster that gives the bound (`None` for a
    /// model without components).
    pub term: Option<BoundTerm>,
}

/// One component's share of a [`ResponseBound`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoundTerm {
    /// The cluster (0 for unclustered models).
    pub cluster: usize,
    /// The component k.
    pub component: usize,
    /// The largest |coefficient| of the component.
    pub coefficient: f64,
    /// The Euclidean norm of the component's cells.
    pub basis_norm: f64,
    /// 8-bit models: the component's scale and offset.
    pub scale_offset: Option<(f32, f32)>,
}

/// A synthetic model, the one fixture of the unit tests, the integration
/// tests and the benchmarks: `width × height` pixels, P = `components`
/// per-channel coefficients on the Q = `q` grid, centred, stored as
/// `quantization`, with a deterministic pattern of basis values and
/// coefficients (no data behind it) and, unless `alignment` is
/// [`Alignment::None`], 360 angle bins with pixel (x, y) in bin `bin(x, y)`.
#[doc(hidden)]
pub fn synthetic(
    (width, height): (usize, usize),
    q: usize,
    components: usize,
    quantization: Quantization,
    alignment: Alignment,
    bin: impl Fn(usize, usize) -> u16,
) -> Model {
    let n = HemisphereGrid::new(q, Projection::Equidistant)
        .expect("the fixture's grid is valid")
        .len();
    let p = components;
    let aligned = alignment != Alignment::None;
    let basis: Vec<f32> = (0..p * n)
        .map(|i| ((i * 37 % 17) as f32 - 8.0) * 0.01)
        .collect();
    let values: Vec<f32> = (0..height * width * 3 * p)
        .map(|i| (i as f32 * 0.37).sin())
        .collect();
    Model {
        info: ModelInfo {
            width,
            height,
            q,
            projection: Projection::Equidistant,
            components: p,
            color: ColorBasis::PerChannel,
            alignment,
            angle_bins: if aligned { 360 } else { 1 },
            threshold: 0.5,
            centred: true,
            interpolation: Interpolation::Direct,
            interpolation_space: InterpolationSpace::Linear,
            input_encoding: Encoding::Srgb,
            lights: n,
            energy: (0..p).map(|k| 0.5 * 0.6f64.powi(k as i32)).collect(),
            basis_kind: BasisKind::Pca,
            selection: None,
            clusters: 1,
        },
        basis,
        mean: Some(vec![0.25; n]),
        coefficients: Coefficients::quantize(values, p, quantization),
        angle_bins: if aligned {
            (0..width * height)
                .map(|i| bin(i % width, i / width))
                .collect()
        } else {
            Vec::new()
        },
        cluster: Vec::new(),
        covered: vec![true; n],
        coded: None,
    }
}

impl Model {
    /// How the coefficients are stored ([`Quantization::Webp`] for a coded
    /// model).
    pub fn quantization(&self) -> Quantization {
        if self.coded.is_some() {
            Quantization::Webp
        } else {
            self.coefficients.quantization()
        }
    }

    /// Codes the coefficient planes as WebP images of `quality` (0–100):
    /// the 8-bit codes must be those of [`Quantization::Webp`] (each below
    /// [`CODE_LEVELS`]). The codes are replaced by the decoded ones and the
    /// bases and means rounded to f16, so the model in memory is the one
    /// its file holds. Planes are coded in parallel.
    ///
    /// [`CODE_LEVELS`]: crate::model::plane_coding::CODE_LEVELS
    pub fn code_planes(&mut self, quality: u8) -> Result<()> {
        let images = self.encode_planes(quality)?;
        self.set_coded_planes(quality, images)
    }

    /// The WebP images of the coefficient planes at `quality`, as
    /// [`Model::code_planes`] makes them, the model unchanged (a coded
    /// file's bytes can be counted with them in [`Model::coded`] before the
    /// codes are replaced).
    pub fn encode_planes(&self, quality: u8) -> Result<Vec<Vec<u8>>> {
        let (w, h) = (self.info.width, self.info.height);
        self.encode_planes_at(quality, crate::model::plane_coding::plane_method(w, h))
    }

    /// [`Model::encode_planes`] at libwebp's effort `method` (0 fastest – 6
    /// smallest; [`plane_method`](crate::model::plane_coding::plane_method)
    /// gives a model's own).
    pub fn encode_planes_at(&self, quality: u8, method: u8) -> Result<Vec<Vec<u8>>> {
        use crate::model::plane_coding::{CODE_LEVELS, encode_tile_at, plane_tile, tiles};
        use rayon::prelude::*;
        let (w, h) = (self.info.width, self.info.height);
        let planes = self.coefficients_per_pixel();
        let Coefficients::U8 { codes, .. } = &self.coefficients else {
            return Err(Error::Invalid(
                "only 8-bit codes can be coded as planes".into(),
            ));
        };
        if let Some(i) = codes.iter().position(|&c| c as usize >= CODE_LEVELS) {
            return Err(Error::Invalid(format!(
                "code {} at {i} is past the {CODE_LEVELS} levels of a coded plane",
                codes[i]
            )));
        }
        let parts = tiles(w, h, plane_tile(w, h));
        (0..planes * parts.len())
            .into_par_iter()
            .map(|j| {
                let (plane, (x0, y0, tw, th)) = (j / parts.len(), parts[j % parts.len()]);
                let mut buf = Vec::with_capacity(tw * th);
                for y in y0..y0 + th {
                    let row = (y * w + x0) * planes + plane;
                    buf.extend((0..tw).map(|x| codes[row + x * planes]));
                }
                encode_tile_at(&buf, tw, th, quality, method)
            })
            .collect()
    }

    /// Makes the model the coded one of `images` ([`Model::encode_planes`]
    /// at `quality`): its codes replaced by the decoded ones, its bases and
    /// means rounded to f16.
    pub fn set_coded_planes(&mut self, quality: u8, images: Vec<Vec<u8>>) -> Result<()> {
        let (w, h) = (self.info.width, self.info.height);
        let tile = crate::model::plane_coding::plane_tile(w, h);
        let planes = self.coefficients_per_pixel();
        let Coefficients::U8 { codes, .. } = &mut self.coefficients else {
            return Err(Error::Invalid(
                "only 8-bit codes can be coded as planes".into(),
            ));
        };
        decode_planes(&images, w, h, planes, tile, codes, "the coded planes")?;
        let round = |v: &mut Vec<f32>| {
            for x in v.iter_mut() {
                *x = f16::from_f32(*x).to_f32();
            }
        };
        round(&mut self.basis);
        if let Some(m) = self.mean.as_mut() {
            round(m);
        }
        self.coded = Some(CodedPlanes {
            quality,
            tile,
            images,
            basis_8bit: None,
        });
        Ok(())
    }

    /// Values in one row of the basis: one component's map, every colour
    /// plane of it.
    pub fn basis_row(&self) -> usize {
        self.basis.len() / (self.clusters() * self.info.components).max(1)
    }

    /// Stores a coded model's bases in 8 bits a value
    /// ([`round_basis_8bit`], one offset and scale per cluster and
    /// component): the basis in memory is rounded so, its means stay f16.
    /// A model that is not coded is refused.
    pub fn set_basis_8bit(&mut self) -> Result<()> {
        let row = self.basis_row();
        let Some(coded) = self.coded.as_mut() else {
            return Err(Error::Invalid(
                "only a coded model stores its bases in 8 bits".into(),
            ));
        };
        if coded.basis_8bit.is_none() {
            coded.basis_8bit = Some(round_basis_8bit(&mut self.basis, row));
        }
        Ok(())
    }

    /// A copy of the model without its coefficient values (empty; their
    /// scales and offsets kept) and without coded planes: what a model
    /// made from this one starts from, without copying every pixel's values.
    pub fn without_values(&self) -> Model {
        Model {
            angle_bins: self.angle_bins.clone(),
            cluster: self.cluster.clone(),
            ..self.header_only()
        }
    }

    /// [`Model::without_values`] without the per-pixel maps either (empty).
    fn header_only(&self) -> Model {
        let coefficients = match &self.coefficients {
            Coefficients::F32(_) => Coefficients::F32(Vec::new()),
            Coefficients::F16(_) => Coefficients::F16(Vec::new()),
            Coefficients::U8 { scale, offset, .. } => Coefficients::U8 {
                codes: Vec::new(),
                scale: scale.clone(),
                offset: offset.clone(),
            },
        };
        Model {
            info: self.info.clone(),
            basis: self.basis.clone(),
            mean: self.mean.clone(),
            coefficients,
            angle_bins: Vec::new(),
            cluster: Vec::new(),
            covered: self.covered.clone(),
            coded: None,
        }
    }

    /// The model with its first `components` components only (the PCA's
    /// components are nested: the first P′ of a fit are the fit with P′),
    /// for a model that is not coded.
    pub fn truncated(&self, components: usize) -> Result<Model> {
        // (No copy of the coefficients but the kept ones: on a 12 Mpx dome
        // at P = 30 they are 360 MB.)
        let p = self.info.components;
        if self.coded.is_some() || components == 0 || components > p {
            return Err(Error::Invalid(format!(
                "cannot keep {components} of {p} components of this model"
            )));
        }
        let d = self.component_len();
        let keep = |v: &[f32], inner: usize| -> Vec<f32> {
            v.chunks_exact(p * inner)
                .flat_map(|g| g[..components * inner].iter().copied())
                .collect()
        };
        let mut out = self.without_values();
        out.info.components = components;
        out.info.energy.truncate(components);
        out.basis = keep(&self.basis, d);
        let per = |c: &[u8]| -> Vec<u8> {
            c.chunks_exact(p)
                .flat_map(|g| g[..components].iter().copied())
                .collect()
        };
        out.coefficients = match &self.coefficients {
            Coefficients::F32(v) => Coefficients::F32(keep(v, 1)),
            Coefficients::F16(v) => Coefficients::F16(
                v.chunks_exact(p)
                    .flat_map(|g| g[..components].iter().copied())
                    .collect(),
            ),
            Coefficients::U8 {
                codes,
                scale,
                offset,
            } => Coefficients::U8 {
                codes: per(codes),
                scale: keep(scale, 1),
                offset: keep(offset, 1),
            },
        };
        Ok(out)
    }

    /// The model of the pixels in the rectangle at (`x0`, `y0`) of `w` × `h`
    /// (within the image), for a model that is not coded: what the
    /// rate–distortion chooser codes and relights to measure a coding.
    pub fn crop(&self, x0: usize, y0: usize, w: usize, h: usize) -> Result<Model> {
        let (width, height) = (self.info.width, self.info.height);
        if self.coded.is_some() || w == 0 || h == 0 || x0 + w > width || y0 + h > height {
            return Err(Error::Invalid(format!(
                "cannot crop {w}×{h} at ({x0}, {y0}) of this {width}×{height} model"
            )));
        }
        Ok(self.resampled((w, h), |x, y| (y0 + y) * width + x0 + x))
    }

    /// The model of every `step`-th pixel of every `step`-th row (from the
    /// top left), its coded planes, if any, left out (the codes kept as
    /// 8-bit values): a small stand-in for the whole image where only its
    /// statistics matter, such as a big model's exposure under a sky.
    pub fn strided(&self, step: usize) -> Model {
        let step = step.max(1);
        let (width, height) = (self.info.width, self.info.height);
        let (w, h) = (width.div_ceil(step), height.div_ceil(step));
        self.resampled((w, h), |x, y| y * step * width + x * step)
    }

    /// The model of the pixels `picks` (indices into its pixels) alone, in
    /// one row in that order, its coded planes, if any, left out (the
    /// codes kept as 8-bit values).
    pub fn picked(&self, picks: &[usize]) -> Model {
        self.resampled((picks.len(), 1), |x, _| picks[x])
    }

    /// The planes of a model read with its planes left coded
    /// ([`Model::load_planes_coded`]: 8-bit codes not held, its coded
    /// planes holding them), else `None`.
    pub(crate) fn planes_left_coded(&self) -> Option<&CodedPlanes> {
        let expected = self.info.width * self.info.height * self.coefficients_per_pixel();
        match (&self.coefficients, &self.coded) {
            (Coefficients::U8 { codes, .. }, Some(c)) if codes.is_empty() && expected > 0 => {
                Some(c)
            }
            _ => None,
        }
    }

    /// The model of the rows `rows` alone, its coded planes, if any, left
    /// out; `codes`: those rows' 8-bit codes (`[pixel][plane]`) for a model
    /// whose planes are left coded, else `None` (taken from its own).
    pub(crate) fn rows(
        &self,
        rows: std::ops::Range<usize>,
        codes: Option<Vec<u8>>,
    ) -> Result<Model> {
        let (w, h) = (self.info.width, self.info.height);
        if rows.start >= rows.end || rows.end > h {
            return Err(Error::Invalid(format!("rows {rows:?} of a model of {h}")));
        }
        let at = |x: usize, y: usize| (rows.start + y) * w + x;
        let size = (w, rows.len());
        match codes {
            Some(codes) => self.resampled_maps(size, at).with_codes(codes),
            None => Ok(self.resampled(size, at)),
        }
    }

    /// [`Model::picked`] of a model whose 8-bit codes are given (`codes`,
    /// `[pixel][plane]` of the picked pixels in order), as
    /// [`Model::strided_with_codes`] for a model read with its planes left
    /// coded.
    pub(crate) fn picked_with_codes(&self, picks: &[usize], codes: Vec<u8>) -> Result<Model> {
        let out = self.resampled_maps((picks.len(), 1), |x, _| picks[x]);
        out.with_codes(codes)
    }

    /// This model (of maps only) with the 8-bit codes `codes` of each of
    /// its pixels.
    fn with_codes(mut self, codes: Vec<u8>) -> Result<Model> {
        let (w, h) = (self.info.width, self.info.height);
        let per = self.coefficients_per_pixel();
        match &mut self.coefficients {
            Coefficients::U8 { codes: c, .. } if codes.len() == w * h * per => {
                *c = codes;
                Ok(self)
            }
            _ => Err(Error::Invalid(format!(
                "{} codes for {w}×{h} pixels of 8-bit codes",
                codes.len()
            ))),
        }
    }

    /// The model of `w` × `h` pixels, pixel (x, y) being this one's pixel
    /// `at(x, y)` (an index into its pixels), without coded planes.
    fn resampled(
        &self,
        (w, h): (usize, usize),
        at: impl Fn(usize, usize) -> usize + Copy,
    ) -> Model {
        fn pick<T: Copy>(
            v: &[T],
            per: usize,
            (w, h): (usize, usize),
            at: impl Fn(usize, usize) -> usize + Copy,
        ) -> Vec<T> {
            if v.is_empty() {
                return Vec::new();
            }
            (0..h)
                .flat_map(|y| (0..w).map(move |x| at(x, y) * per))
                .flat_map(|i| v[i..i + per].iter().copied())
                .collect()
        }
        let per = self.coefficients_per_pixel();
        let mut out = self.resampled_maps((w, h), at);
        out.coefficients = match &self.coefficients {
            Coefficients::F32(v) => Coefficients::F32(pick(v, per, (w, h), at)),
            Coefficients::F16(v) => Coefficients::F16(pick(v, per, (w, h), at)),
            Coefficients::U8 {
                codes,
                scale,
                offset,
            } => Coefficients::U8 {
                codes: pick(codes, per, (w, h), at),
                scale: scale.clone(),
                offset: offset.clone(),
            },
        };
        out
    }

    /// [`Model::resampled`]'s model without coefficient values (empty, their
    /// scales and offsets kept): the sizes and per-pixel maps only.
    fn resampled_maps(
        &self,
        (w, h): (usize, usize),
        at: impl Fn(usize, usize) -> usize + Copy,
    ) -> Model {
        let pick = |v: &[u16]| -> Vec<u16> {
            if v.is_empty() {
                return Vec::new();
            }
            (0..h)
                .flat_map(|y| (0..w).map(move |x| v[at(x, y)]))
                .collect()
        };
        // Built field by field: the maps are not copied whole first.
        let empty = Model {
            angle_bins: Vec::new(),
            cluster: Vec::new(),
            ..self.header_only()
        };
        Model {
            info: ModelInfo {
                width: w,
                height: h,
                ..empty.info
            },
            angle_bins: pick(&self.angle_bins),
            cluster: pick(&self.cluster),
            ..empty
        }
    }

    /// [`Model::strided`] of a model whose 8-bit codes are given
    /// (`codes`, `[pixel][plane]` of the strided pixels in raster order)
    /// rather than taken from its own: for a model read with its planes
    /// left coded, whose codes are decoded a band at a time.
    pub(crate) fn strided_with_codes(&self, step: usize, codes: Vec<u8>) -> Result<Model> {
        let step = step.max(1);
        let (width, height) = (self.info.width, self.info.height);
        let (w, h) = (width.div_ceil(step), height.div_ceil(step));
        let out = self.resampled_maps((w, h), |x, y| y * step * width + x * step);
        out.with_codes(codes)
    }

    /// The bytes of the model's file (header and every tensor), counted
    /// without writing it.
    pub fn file_bytes(&self) -> Result<u64> {
        let mut c = write::ByteCount(0);
        self.write_to(&mut c, Path::new("the model"))?;
        Ok(c.0)
    }

    /// The file's bytes per pixel ([`Model::file_bytes`] over the pixels).
    pub fn file_bytes_per_pixel(&self) -> Result<f64> {
        Ok(self.file_bytes()? as f64 / (self.info.width * self.info.height).max(1) as f64)
    }

    /// The model's hemisphere grid.
    pub fn grid(&self) -> Result<HemisphereGrid> {
        HemisphereGrid::new(self.info.q, self.info.projection)
    }

    /// Angle bins.
    pub fn bins(&self) -> AngleBins {
        AngleBins(self.info.angle_bins)
    }

    /// Per-pixel angle bin (all 0 for unaligned models).
    pub fn pixel_bins(&self) -> Vec<u16> {
        let n = self.info.width * self.info.height;
        if self.angle_bins.is_empty() {
            return vec![0; n];
        }
        self.angle_bins.clone()
    }

    /// Per-pixel cluster (all 0 for unclustered models).
    pub fn pixel_clusters(&self) -> Vec<u16> {
        if self.cluster.is_empty() {
            return vec![0; self.info.width * self.info.height];
        }
        self.cluster.clone()
    }

    /// Clusters K (1: unclustered).
    pub fn clusters(&self) -> usize {
        self.info.clusters.max(1)
    }

    /// All coefficients as f32, `[pixel][sets][P]`, 8-bit codes dequantised
    /// with their cluster's scale and offset.
    pub fn coefficients_f32(&self) -> Vec<f32> {
        self.coefficients.to_f32_clustered(
            self.info.components,
            self.info.color.sets(),
            &self.cluster,
        )
    }

    /// Bytes stored per pixel: coefficients plus angle and cluster id.
    pub fn bytes_per_pixel(&self) -> f64 {
        let q = self.coefficients.quantization().bytes();
        let angle = if self.angle_bins.is_empty() { 0 } else { 2 };
        let cluster = if self.cluster.is_empty() { 0 } else { 2 };
        (self.coefficients_per_pixel() * q + angle + cluster) as f64
    }

    /// Values of one eigencomponent (and of the mean): N, or 3N for joint
    /// colour (R, G, B planes one after another).
    pub fn component_len(&self) -> usize {
        self.covered.len() * self.info.color.planes()
    }

    /// Coefficients of one pixel: 3P, or P for joint colour.
    pub fn coefficients_per_pixel(&self) -> usize {
        self.info.color.sets() * self.info.components
    }

    /// A bound on what the model can relight a pixel to under light of
    /// total intensity 1 (a light map whose cells' absolute values sum to
    /// at most 1 in each channel, as a distant light of intensity 1):
    /// |C| ≤ max_cell |μ + Σ_k κ_k φ_k| ≤ ‖μ‖ + Σ_k max|κ_k|·‖φ_k‖ per
    /// cluster, the largest over clusters. ‖·‖ is the Euclidean norm of a
    /// component's cells (all planes): it bounds every cell of the
    /// component rotated to any angle bin too, as the rotation preserves
    /// it, and is 1 for the orthonormal components of a PCA; so the bound
    /// is within a factor of about P of the worst light. max|κ_k| is the
    /// largest stored coefficient of component k, for 8-bit codes
    /// |offset| + 255·|scale| (what the relighter's two partial sums can
    /// reach). Computed in f64, so it is finite for any finite model and
    /// tells how far past the f32 range relit values can go. Reads every
    /// float coefficient once (in parallel).
    pub fn response_bound(&self) -> ResponseBound {
        use rayon::prelude::*;
        let (p, d, kc) = (self.info.components, self.component_len(), self.clusters());
        let norm = |v: &[f32]| v.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt();
        // Per (cluster, component): the largest |coefficient|, with the
        // 8-bit scale and offset behind it.
        let mut reach = vec![(0.0f64, None::<(f32, f32)>); kc * p];
        let fold_max = |chunk: &[f32]| -> Vec<f64> {
            let mut m = vec![0.0f64; p];
            for set in chunk.chunks_exact(p) {
                for (mk, &v) in m.iter_mut().zip(set) {
                    // NaN counts as infinitely large (f64::max would skip it).
                    let a = if v.is_nan() {
                        f64::INFINITY
                    } else {
                        v.abs() as f64
                    };
                    *mk = mk.max(a);
                }
            }
            m
        };
        let merge = |a: Vec<f64>, b: Vec<f64>| a.iter().zip(&b).map(|(x, y)| x.max(*y)).collect();
        let global: Option<Vec<f64>> = match &self.coefficients {
            Coefficients::F32(v) if p > 0 => Some(
                v.par_chunks(p * 4096)
                    .map(fold_max)
                    .reduce(|| vec![0.0; p], merge),
            ),
            Coefficients::F16(v) if p > 0 => Some(
                v.par_chunks(p * 4096)
                    .map(|c| fold_max(&c.iter().map(|x| x.to_f32()).collect::<Vec<_>>()))
                    .reduce(|| vec![0.0; p], merge),
            ),
            Coefficients::U8 { scale, offset, .. } => {
                for (g, r) in reach.iter_mut().enumerate() {
                    let (s, o) = (
                        scale.get(g).copied().unwrap_or(0.0),
                        offset.get(g).copied().unwrap_or(0.0),
                    );
                    let a = (o as f64).abs() + 255.0 * (s as f64).abs();
                    *r = (if a.is_nan() { f64::INFINITY } else { a }, Some((s, o)));
                }
                None
            }
            _ => None,
        };
        if let Some(g) = global {
            for (i, r) in reach.iter_mut().enumerate() {
                r.0 = g[i % p];
            }
        }
        let mut best = ResponseBound {
            value: 0.0,
            term: None,
        };
        for c in 0..kc {
            let mean = self
                .mean
                .as_ref()
                .and_then(|m| m.get(c * d..(c + 1) * d))
                .map_or(0.0, norm);
            let mut total = mean;
            let mut largest: Option<BoundTerm> = None;
            for k in 0..p {
                let phi = self
                    .basis
                    .get((c * p + k) * d..(c * p + k + 1) * d)
                    .map_or(0.0, norm);
                let (coefficient, scale_offset) = reach[c * p + k];
                // 0·∞ (an unused component of an empty range) adds nothing.
                let term = if phi == 0.0 { 0.0 } else { coefficient * phi };
                total += term;
                if largest.is_none_or(|l| term > l.coefficient * l.basis_norm) {
                    largest = Some(BoundTerm {
                        cluster: c,
                        component: k,
                        coefficient,
                        basis_norm: phi,
                        scale_offset,
                    });
                }
            }
            if total.is_nan() || total > best.value || c == 0 {
                best = ResponseBound {
                    value: if total.is_nan() { f64::INFINITY } else { total },
                    term: largest,
                };
            }
        }
        best
    }

    /// [`Model::response_bound`], or what is wrong when relit values could
    /// pass the f32 range (±3.4·10³⁸) under light of intensity 1: then the
    /// model's coefficients, scales or basis are broken (a damaged or
    /// edited file, or a fit of broken data), and relighting it would give
    /// ±∞. The text names the component; callers add the file and what to
    /// do.
    pub fn check_response(&self) -> std::result::Result<ResponseBound, String> {
        let b = self.response_bound();
        if b.value <= f32::MAX as f64 {
            return Ok(b);
        }
        let what = match b.term {
            Some(t) => {
                let cluster = if self.clusters() > 1 {
                    format!(" of cluster {}", t.cluster)
                } else {
                    String::new()
                };
                let reach = match t.scale_offset {
                    Some((s, o)) => format!(
                        "8-bit codes with scale {s:e} and offset {o:e} reach {:.3e}",
                        t.coefficient
                    ),
                    None => format!("coefficients reach {:.3e}", t.coefficient),
                };
                format!(
                    "component {}{cluster}'s {reach} over a basis of norm {:.3e}, so ",
                    t.component, t.basis_norm
                )
            }
            None => String::new(),
        };
        Err(format!(
            "the model's numbers overflow 32-bit floats: {what}a light of intensity 1 could \
             relight a pixel to {:.3e}, past the largest 32-bit float ({:.2e})",
            b.value,
            f32::MAX
        ))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::model::coefficients::code_u8;
    use crate::model::write::{Tensor, TensorData, write_tensors};
    use safetensors::tensor::SafeTensors;

    #[test]
    fn codes_round_half_away_from_zero_as_f32_round_does() {
        let check = |r: f32| {
            let reference = r.round().clamp(0.0, 255.0) as u8;
            assert_eq!(code_u8(r), reference, "r = {r:e}");
        };
        // Every value within 8 ulps of each k and k + ½ (the boundaries),
        // the specials, and a sweep of the bit patterns up to ±300.
        for k in -3..=260 {
            for base in [k as f32, k as f32 + 0.5] {
                let (mut up, mut down) = (base, base);
                for _ in 0..8 {
                    check(up);
                    check(down);
                    up = up.next_up();
                    down = down.next_down();
                }
            }
        }
        for r in [
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            f32::MIN,
            -0.0,
        ] {
            check(r);
        }
        for bits in (0..300.0f32.to_bits()).step_by(4099) {
            check(f32::from_bits(bits));
            check(-f32::from_bits(bits));
        }
    }

    /// A small valid model for tests: 3 × 2 pixels, P = 4, Q = 5.
    pub(crate) fn tiny_model(quant: Quantization, alignment: Alignment) -> Model {
        synthetic((3, 2), 5, 4, quant, alignment, |x, y| {
            ((y * 3 + x) * 50 % 360) as u16
        })
    }

    /// `m` made into a model of `k` clusters: cluster c's basis and mean
    /// are m's, scaled and shifted by c; pixels take clusters in a pattern
    /// that mixes runs and scatter; the coefficients are re-stored with
    /// per-cluster 8-bit ranges.
    pub(crate) fn clustered(m: &Model, k: usize) -> Model {
        let mut out = m.clone();
        let px = m.info.width * m.info.height;
        out.info.clusters = k;
        out.cluster = (0..px)
            .map(|i| {
                if i % 7 < 3 {
                    (i / 7 % k) as u16
                } else {
                    (i * 31 / 5 % k) as u16
                }
            })
            .collect();
        out.basis = (0..k)
            .flat_map(|c| {
                m.basis
                    .iter()
                    .enumerate()
                    .map(move |(i, &v)| v * (1.0 + 0.3 * c as f32) + 0.01 * ((i + c) % 5) as f32)
            })
            .collect();
        out.mean = m.mean.as_ref().map(|mu| {
            (0..k)
                .flat_map(|c| mu.iter().map(move |&v| v + 0.05 * c as f32))
                .collect()
        });
        let sets = m.info.color.sets();
        let values: Vec<f32> = m
            .coefficients_f32()
            .iter()
            .enumerate()
            .map(|(i, &v)| v * (1.0 + out.cluster[i / (sets * m.info.components)] as f32))
            .collect();
        out.coefficients = Coefficients::quantize_clustered(
            values,
            m.info.components,
            sets,
            &out.cluster,
            k,
            m.coefficients.quantization(),
        );
        out
    }

    #[test]
    fn clustered_models_round_trip_and_are_validated() {
        for q in [Quantization::F32, Quantization::F16, Quantization::U8] {
            for a in [Alignment::None, Alignment::MajorAxis] {
                let m = clustered(&tiny_model(q, a), 3);
                let bytes = m.to_bytes().unwrap();
                let back = Model::from_bytes(&bytes, Path::new("m.safetensors")).unwrap();
                assert_eq!(back, m);
                assert_eq!(back.clusters(), 3);
                assert_eq!(
                    m.bytes_per_pixel(),
                    tiny_model(q, a).bytes_per_pixel() + 2.0
                );
                let st = SafeTensors::deserialize(&bytes).unwrap();
                assert_eq!(
                    st.tensor("basis").unwrap().shape(),
                    &[3, 4, m.covered.len()]
                );
                assert_eq!(st.tensor("mean").unwrap().shape(), &[3, m.covered.len()]);
                assert_eq!(st.tensor("cluster").unwrap().shape(), &[2, 3]);
                if q == Quantization::U8 {
                    assert_eq!(st.tensor("coefficient_scale").unwrap().shape(), &[3, 4]);
                    // 8-bit codes dequantise with their own cluster's range.
                    let want = tiny_model(Quantization::F32, a).coefficients_f32();
                    let got = back.coefficients_f32();
                    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                        let w = w * (1.0 + m.cluster[i / 12] as f32);
                        assert!((g - w).abs() < 0.02, "{i}: {g} vs {w}");
                    }
                }
                // A cluster id past K is refused.
                let mut bad = m.clone();
                bad.cluster[4] = 3;
                let e = Model::from_bytes(&bad.to_bytes().unwrap(), Path::new("b"))
                    .unwrap_err()
                    .to_string();
                assert!(e.contains("cluster 3 at pixel 4"), "{e}");
                let dir = tempfile::tempdir().unwrap();
                let path = dir.path().join("bad.safetensors");
                let e = bad.save(&path).unwrap_err().to_string();
                assert!(e.contains("would not load back"), "{e}");
                assert!(!path.exists());
                // Metadata that disagrees with the tensors is refused.
                let text = String::from_utf8_lossy(&bytes)
                    .replace("\"clusters\":\"3\"", "\"clusters\":\"2\"");
                assert!(Model::from_bytes(text.as_bytes(), Path::new("e")).is_err());
                let text = String::from_utf8_lossy(&bytes)
                    .replace("\"clusters\":\"3\"", "\"clusters\":\"x\"");
                assert!(Model::from_bytes(text.as_bytes(), Path::new("e")).is_err());
            }
        }
        // One cluster writes no `clusters` metadata and no `cluster` tensor.
        let bytes = tiny_model(Quantization::U8, Alignment::None)
            .to_bytes()
            .unwrap();
        let text = String::from_utf8_lossy(&bytes);
        assert!(!text.contains("\"cluster"), "{text}");
    }

    /// Codes coded model `m`'s planes again, from its codes, in tiles of
    /// side `tile` at `quality` (as `compress` codes an image past
    /// `TILED_SIDE`); its codes are left as they were.
    pub(crate) fn retile(m: &mut Model, tile: usize, quality: u8) {
        use crate::model::plane_coding::{TILED_METHOD, encode_tile_at, tiles};
        let (w, h) = (m.info.width, m.info.height);
        let planes = m.coefficients_per_pixel();
        let Coefficients::U8 { codes, .. } = &m.coefficients else {
            panic!("coded models hold 8-bit codes");
        };
        let parts = tiles(w, h, tile);
        let images: Vec<Vec<u8>> = (0..planes * parts.len())
            .map(|j| {
                let (plane, (x0, y0, tw, th)) = (j / parts.len(), parts[j % parts.len()]);
                let mut buf = Vec::new();
                for y in y0..y0 + th {
                    buf.extend((x0..x0 + tw).map(|x| codes[(y * w + x) * planes + plane]));
                }
                encode_tile_at(&buf, tw, th, quality, TILED_METHOD).unwrap()
            })
            .collect();
        let c = m.coded.as_mut().expect("a coded model");
        c.tile = tile;
        c.images = images;
        c.quality = quality;
    }

    /// A model of `w` × `h` pixels with 8-bit codes of one quantiser step
    /// (what a coded model is made from), per-channel or joint, clustered
    /// when `k` > 1.
    pub(crate) fn uniform_model(w: usize, h: usize, joint: bool, k: usize) -> Model {
        let mut m = synthetic((w, h), 5, 4, Quantization::F32, Alignment::None, |_, _| 0);
        if joint {
            let n = m.covered.len();
            m.info.color = ColorBasis::Joint;
            m.basis = (0..4 * 3 * n)
                .map(|i| ((i * 37 % 17) as f32 - 8.0) * 0.01)
                .collect();
            m.mean = Some(vec![0.25; 3 * n]);
        }
        let sets = m.info.color.sets();
        let values: Vec<f32> = (0..w * h * sets * 4)
            .map(|i| {
                let px = i / (sets * 4);
                let (x, y) = (px % w, px / w);
                ((x as f32 * 0.3).sin() + (y as f32 * 0.2).cos()) * (1.0 + (i % 4) as f32)
            })
            .collect();
        if k > 1 {
            m.info.clusters = k;
            m.cluster = (0..w * h).map(|i| ((i / 7) % k) as u16).collect();
            m.basis = m.basis.repeat(k);
            m.mean = m.mean.map(|v| v.repeat(k));
        }
        m.coefficients =
            Coefficients::quantize_clustered(values, 4, sets, &m.cluster, k, Quantization::Webp);
        m
    }

    #[test]
    fn file_bytes_with_made_maps_are_the_files() {
        // Clustered, and with angle bins as well: the maps' PNG images made
        // once count the same bytes as the file written, for the model and
        // for a truncated one with the same maps.
        for bins in [false, true] {
            let mut m = uniform_model(23, 17, true, 3);
            if bins {
                m.info.angle_bins = 4;
                m.angle_bins = (0..23 * 17).map(|i| (i % 4) as u16).collect();
            }
            m.code_planes(90).unwrap();
            let maps = m.map_images().unwrap();
            assert!(maps.cluster.is_some() && maps.angle_bins.is_some() == bins);
            assert_eq!(
                m.file_bytes_with(&maps).unwrap(),
                m.to_bytes().unwrap().len() as u64
            );
            let mut shell = m.without_values();
            shell.coded = None;
            let t = shell.truncated(2).unwrap();
            let mut t = Model {
                coded: m.coded.clone(),
                ..t
            };
            // Joint colour, one tile: a plane a component.
            t.coded.as_mut().unwrap().images.truncate(2);
            assert_eq!(t.file_bytes_with(&maps).unwrap(), t.file_bytes().unwrap());
        }
    }

    #[test]
    fn a_finer_step_stretches_only_the_wide_components() {
        // Ranges 219, 100, 10 and an empty group, over the 220 codes.
        let (lo, hi) = ([0.0f32, -50.0, 5.0, 1.0], [219.0f32, 50.0, 15.0, 0.0]);
        let (scale, offset) = uniform_parameters(&lo, &hi, 220, 1.0);
        assert_eq!(scale, vec![1.0; 4]);
        let (scale, offset8) = uniform_parameters(&lo, &hi, 220, 8.0);
        // A step of 1/8 where it spans the range; the widest stretched.
        assert!((scale[0] - 1.0).abs() < 1e-6 && (scale[1] - 100.0 / 219.0).abs() < 1e-6);
        assert!((scale[2] - 0.125).abs() < 1e-6 && (scale[3] - 0.125).abs() < 1e-6);
        // Every group's range inside the codes 0..=219, centred.
        for g in 0..3 {
            let (a, b) = (
                (lo[g] - offset8[g]) / scale[g],
                (hi[g] - offset8[g]) / scale[g],
            );
            assert!(a >= -1e-3 && b <= 219.0 + 1e-3, "group {g}: {a}..{b}");
            assert!((a + b - 219.0).abs() < 1e-3, "group {g} not centred");
        }
        assert_eq!(offset[3], 0.0);
        // Fineness below 1 is 1.
        assert_eq!(uniform_parameters(&lo, &hi, 220, 0.5).0, vec![1.0; 4]);
        assert_eq!(coded_step_fineness(true), 1.0);
        assert!(coded_step_fineness(false) > 1.0);
    }

    #[test]
    fn coded_models_round_trip_within_the_quantiser_error() {
        for (joint, k) in [(false, 1), (true, 1), (true, 3), (false, 2)] {
            let exact = uniform_model(23, 17, joint, k);
            let Coefficients::U8 {
                codes: before,
                scale,
                ..
            } = exact.coefficients.clone()
            else {
                panic!("8-bit codes")
            };
            assert!(
                before
                    .iter()
                    .all(|&c| (c as usize) < crate::model::plane_coding::CODE_LEVELS)
            );
            // One step for every component and cluster.
            assert!(scale.iter().all(|&s| s == scale[0]));
            let mut m = exact.clone();
            m.code_planes(95).unwrap();
            assert_eq!(m.quantization(), Quantization::Webp);
            let bytes = m.to_bytes().unwrap();
            let back = Model::from_bytes(&bytes, Path::new("coded.safetensors")).unwrap();
            // The file holds the model in memory, exactly.
            assert_eq!(back, m);
            let Coefficients::U8 { codes: after, .. } = &back.coefficients else {
                panic!("8-bit codes")
            };
            // Within a few quantiser steps of the exact codes (quality 95),
            // and most within one.
            let err: Vec<i32> = before
                .iter()
                .zip(after)
                .map(|(&a, &b)| (a as i32 - b as i32).abs())
                .collect();
            let mean = err.iter().sum::<i32>() as f64 / err.len() as f64;
            assert!(
                err.iter().all(|&e| e <= 8) && mean <= 1.0,
                "joint {joint}, K {k}: worst {:?}, mean {mean}",
                err.iter().max()
            );
            // Bases in f16: within f16's rounding of the exact ones.
            for (a, b) in exact.basis.iter().zip(&back.basis) {
                assert!((a - b).abs() <= a.abs() * 1e-3 + 1e-7);
            }
            // Smaller than the raw 8-bit file; `info` reads version 2.
            let raw = exact.to_bytes().unwrap();
            assert!(bytes.len() < raw.len(), "{} ≥ {}", bytes.len(), raw.len());
        }
    }

    #[test]
    fn version_1_files_load() {
        // A raw model's layout is version 1's: its header with version 1
        // (the same length) loads as the same model.
        for m in [
            tiny_model(Quantization::U8, Alignment::MajorAxis),
            tiny_model(Quantization::F32, Alignment::None),
        ] {
            let bytes = m.to_bytes().unwrap();
            let key = b"\"format_version\":\"2\"";
            let at = bytes
                .windows(key.len())
                .position(|w| w == key)
                .expect("version 2 written");
            let mut v1 = bytes.clone();
            v1[at + "\"format_version\":\"".len()] = b'1';
            let back = Model::from_bytes(&v1, Path::new("v1.safetensors")).unwrap();
            assert_eq!(back, m);
            let mut v9 = bytes.clone();
            v9[at + "\"format_version\":\"".len()] = b'9';
            let e = Model::from_bytes(&v9, Path::new("v9.safetensors"))
                .unwrap_err()
                .to_string();
            assert!(e.contains("versions 1 to 3"), "{e}");
        }
    }

    #[test]
    fn eight_bit_bases_round_trip_within_half_a_step_of_a_row() {
        for (joint, k) in [(false, 1), (true, 1), (true, 3)] {
            let exact = uniform_model(23, 17, joint, k);
            let mut m = exact.clone();
            m.code_planes(95).unwrap();
            let f16_bytes = m.to_bytes().unwrap();
            // Only a coded model stores 8-bit bases.
            assert!(exact.clone().set_basis_8bit().is_err());
            m.set_basis_8bit().unwrap();
            let bytes = m.to_bytes().unwrap();
            let back = Model::from_bytes(&bytes, Path::new("b8.safetensors")).unwrap();
            assert_eq!(back, m, "joint {joint}, K {k}");
            let row = m.basis_row();
            let params = m.coded.as_ref().unwrap().basis_8bit.clone().unwrap();
            assert_eq!(params.len(), k * m.info.components);
            // Each value within half a step of its row (of the exact basis:
            // f16's rounding is far below it).
            for ((a, b), &[_, scale]) in exact
                .basis
                .chunks(row)
                .zip(back.basis.chunks(row))
                .zip(&params)
            {
                let range = a.iter().copied().fold(f32::MIN, f32::max)
                    - a.iter().copied().fold(f32::MAX, f32::min);
                assert!((scale - range / 255.0).abs() <= range * 1e-3 / 255.0 + 1e-9);
                for (x, y) in a.iter().zip(b) {
                    assert!((x - y).abs() <= 0.5 * scale + x.abs() * 1e-3 + 1e-7);
                }
            }
            // One byte a basis value fewer, less the offsets and scales
            // (8 bytes a row) and their two header entries; version 3.
            let saved = f16_bytes.len() as f64 - bytes.len() as f64;
            let expected = m.basis.len() as f64 - 8.0 * params.len() as f64;
            assert!(
                saved >= expected - 256.0 && saved <= expected,
                "{saved} against {expected} ({} values)",
                m.basis.len()
            );
            let key = b"\"format_version\":\"3\"";
            assert!(bytes.windows(key.len()).any(|w| w == key));
            // An 8-bit basis in a model that is not coded is refused.
            let st = safetensors_bytes_with_u8_basis(&exact);
            let e = Model::from_bytes(&st, Path::new("raw8.safetensors"))
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("raw8.safetensors") && e.contains("not coded"),
                "{e}"
            );
        }
    }

    /// `m`'s file with its basis replaced by 8-bit codes (and their offset
    /// and scale tensors), the rest unchanged.
    fn safetensors_bytes_with_u8_basis(m: &Model) -> Vec<u8> {
        let mut tensors = m.tensors().unwrap();
        let b = tensors.iter_mut().find(|t| t.name == "basis").unwrap();
        b.data = TensorData::U8(vec![7u8; m.basis.len()].into());
        let lead = if m.clusters() > 1 {
            vec![m.clusters()]
        } else {
            Vec::new()
        };
        let shape = [lead, vec![m.info.components]].concat();
        let n = m.clusters() * m.info.components;
        for name in ["basis_offset", "basis_scale"] {
            tensors.push(Tensor {
                name,
                shape: shape.clone(),
                data: TensorData::F32(vec![0.01f32; n].into()),
            });
        }
        let mut out = Vec::new();
        write_tensors(&mut out, tensors, &m.metadata(), Path::new("raw8")).unwrap();
        out
    }

    #[test]
    fn coded_files_refuse_damaged_images() {
        let mut m = uniform_model(20, 12, true, 1);
        m.code_planes(80).unwrap();
        let mut bytes = m.to_bytes().unwrap();
        // The last bytes are a WebP image's: damage its header's size.
        let n = bytes.len();
        let images = m.coded.as_ref().unwrap().images.clone();
        let last = images.last().unwrap();
        let start = n - last.len();
        bytes[start + 26..start + 30].copy_from_slice(&[0xff; 4]);
        let e = Model::from_bytes(&bytes, Path::new("bad.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad.safetensors") && e.contains("plane"), "{e}");
    }

    #[test]
    fn truncation_and_crops_keep_the_first_components_and_pixels() {
        let m = uniform_model(9, 7, false, 2);
        let t = m.truncated(2).unwrap();
        assert_eq!(t.info.components, 2);
        let full = m.coefficients_f32();
        let cut = t.coefficients_f32();
        for (px, chunk) in cut.chunks_exact(2).enumerate() {
            assert_eq!(chunk, &full[px * 4..px * 4 + 2]);
        }
        let c = m.crop(2, 3, 4, 2).unwrap();
        assert_eq!((c.info.width, c.info.height), (4, 2));
        let cf = c.coefficients_f32();
        let per = m.coefficients_per_pixel();
        assert_eq!(&cf[..per], &full[(3 * 9 + 2) * per..(3 * 9 + 3) * per]);
        assert_eq!(c.cluster[5], m.cluster[4 * 9 + 3]);
        assert!(m.crop(6, 0, 4, 1).is_err());
        // Every third pixel of every third row: 3 × 3 of the 9 × 7.
        let s = m.strided(3);
        assert_eq!((s.info.width, s.info.height), (3, 3));
        let sf = s.coefficients_f32();
        let at = |x: usize, y: usize| &full[(y * 9 + x) * per..(y * 9 + x + 1) * per];
        assert_eq!(&sf[4 * per..5 * per], at(3, 3));
        assert_eq!(&sf[8 * per..], at(6, 6));
        assert_eq!(s.cluster[7], m.cluster[6 * 9 + 3]);
        assert_eq!(m.strided(1), m);
    }

    #[test]
    fn round_trip_every_quantization() {
        for q in [Quantization::F32, Quantization::F16, Quantization::U8] {
            for a in [Alignment::None, Alignment::MajorAxis] {
                let mut m = tiny_model(q, a);
                // Energies that a fast (not round-trip) float parser reads a
                // bit off, as a model made from data has.
                let seen = [0.028893547998360518, 0.022346334266722702];
                for (k, e) in m.info.energy.iter_mut().enumerate() {
                    *e = seen[k % 2];
                }
                let bytes = m.to_bytes().unwrap();
                let back = Model::from_bytes(&bytes, Path::new("m.safetensors")).unwrap();
                assert_eq!(back, m);
                // Load and save is byte for byte.
                assert!(back.to_bytes().unwrap() == bytes);
            }
        }
    }

    #[test]
    fn quantization_error_is_bounded() {
        let values: Vec<f32> = (0..400)
            .map(|i| (i as f32 * 0.1).sin() * (1 + i % 4) as f32)
            .collect();
        let u8 = Coefficients::quantize(values.clone(), 4, Quantization::U8).to_f32(4);
        let f16 = Coefficients::quantize(values.clone(), 4, Quantization::F16).to_f32(4);
        for (i, v) in values.iter().enumerate() {
            let range = 2.0 * (1 + i % 4) as f32;
            assert!((u8[i] - v).abs() <= range / 255.0 * 0.5 + 1e-6);
            assert!((f16[i] - v).abs() <= v.abs() * 1e-3 + 1e-4);
        }
    }

    /// Rewrites a safetensors file's JSON header with its keys sorted (the
    /// crate writes metadata from a hash map, in a random order), padded with
    /// spaces to a multiple of 8 bytes as the format asks: the same model gives
    /// the same bytes. The tensor data are untouched (offsets are relative to
    /// the end of the header).
    fn canonical_header(bytes: Vec<u8>) -> Result<Vec<u8>> {
        let bad = |what: &str| Error::Invalid(format!("serialising the model: {what}"));
        let len_bytes: [u8; 8] = bytes
            .get(..8)
            .and_then(|b| b.try_into().ok())
            .ok_or_else(|| bad("no header"))?;
        let header_len = u64::from_le_bytes(len_bytes) as usize;
        let header = bytes
            .get(8..8 + header_len)
            .ok_or_else(|| bad("short header"))?;
        // serde_json's map is ordered by key (BTreeMap), at every level.
        let value: serde_json::Value =
            serde_json::from_slice(header).map_err(|e| bad(&e.to_string()))?;
        let mut text = serde_json::to_vec(&value).map_err(|e| bad(&e.to_string()))?;
        while text.len() % 8 != 0 {
            text.push(b' ');
        }
        let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - 8 - header_len);
        out.extend_from_slice(&(text.len() as u64).to_le_bytes());
        out.extend_from_slice(&text);
        out.extend_from_slice(&bytes[8 + header_len..]);
        Ok(out)
    }

    #[test]
    fn written_files_are_the_crates_layout_with_a_sorted_header() {
        // The streaming writer lays the tensors out as `safetensors::serialize`
        // does, with the header's keys sorted: the crate reads the bytes, and
        // serialising what it read (then sorting its header) gives them back.
        for q in [Quantization::F32, Quantization::F16, Quantization::U8] {
            for a in [Alignment::None, Alignment::MajorAxis] {
                for m in [tiny_model(q, a), clustered(&tiny_model(q, a), 3)] {
                    let bytes = m.to_bytes().unwrap();
                    let st = SafeTensors::deserialize(&bytes).unwrap();
                    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
                    let again =
                        safetensors::serialize(st.tensors(), header.metadata().clone()).unwrap();
                    assert!(canonical_header(again).unwrap() == bytes, "{q:?} {a:?}");
                }
            }
        }
    }

    #[test]
    fn save_is_atomic_and_loads() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.safetensors");
        for q in [Quantization::F32, Quantization::F16, Quantization::U8] {
            let m = clustered(&tiny_model(q, Alignment::None), 2);
            m.save(&p).unwrap();
            assert_eq!(Model::load(&p).unwrap(), m);
            assert!(std::fs::read(&p).unwrap() == m.to_bytes().unwrap());
        }
        let m = tiny_model(Quantization::F16, Alignment::MajorAxis);
        m.save(&p).unwrap();
        assert_eq!(Model::load(&p).unwrap(), m);
        let e = Model::load(&dir.path().join("none.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("none.safetensors"));
    }

    #[test]
    fn truncated_and_edited_files_are_errors() {
        let m = tiny_model(Quantization::U8, Alignment::MajorAxis);
        let bytes = m.to_bytes().unwrap();
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("cut.safetensors");
        for cut in [0, 4, 8, 20, bytes.len() / 2, bytes.len() - 1] {
            let e = Model::from_bytes(&bytes[..cut], Path::new("cut.safetensors")).unwrap_err();
            assert!(e.to_string().contains("cut.safetensors"), "{e}");
            // The same from a file, read tensor by tensor.
            std::fs::write(&file, &bytes[..cut]).unwrap();
            let e = Model::load(&file).unwrap_err().to_string();
            assert!(
                e.contains("cut.safetensors") && e.contains("truncated"),
                "{cut}: {e}"
            );
        }
        // Bytes past the last tensor are refused too.
        std::fs::write(&file, [&bytes[..], b"x"].concat()).unwrap();
        assert!(Model::load(&file).is_err());
        // Edit the metadata: a different grid size no longer matches the tensors.
        let text = String::from_utf8_lossy(&bytes).replace("\"q\":\"5\"", "\"q\":\"7\"");
        assert!(Model::from_bytes(text.as_bytes(), Path::new("e")).is_err());
    }

    /// Property test: any single-byte change or truncation of a model file
    /// gives a model or an error, never a panic.
    #[test]
    fn mutated_files_never_panic() {
        let m = tiny_model(Quantization::F16, Alignment::MajorAxis);
        let bytes = m.to_bytes().unwrap();
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("fuzz.safetensors");
        for i in 0..3000 {
            let mut b = bytes.clone();
            for _ in 0..(1 + next() % 3) {
                let i = (next() as usize) % b.len();
                b[i] = next() as u8;
            }
            if next() % 4 == 0 {
                b.truncate((next() as usize) % b.len());
            }
            let _ = Model::from_bytes(&b, Path::new("fuzz"));
            if i % 10 == 0 {
                std::fs::write(&file, &b).unwrap();
                let _ = Model::load(&file);
            }
        }
    }
}
