//! The model file: one self-describing safetensors file, readable from Python
//! with `safetensors.numpy.load_file`.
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

use crate::image::Encoding;
use crate::precompute::align::AngleBins;
use crate::precompute::grid::{HemisphereGrid, Projection};
use crate::precompute::interpolate::{Interpolation, InterpolationSpace};
use crate::{Error, Result};
use half::f16;
use safetensors::tensor::{Dtype, Metadata, SafeTensors};
use std::borrow::Cow;
use std::collections::HashMap;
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

/// How coefficients are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Quantization {
    /// 32-bit floats.
    F32,
    /// 16-bit floats.
    #[default]
    F16,
    /// 8 bits per coefficient with a per-component scale and offset.
    U8,
    /// A coded model: 8-bit codes of one quantiser step for every
    /// component ([`uniform_parameters`]), each plane a lossy WebP image
    /// ([`crate::precompute::plane_coding`]); bases and means in f16,
    /// cluster and angle maps as PNG.
    Webp,
}

impl Quantization {
    /// Name as used on the command line and in model files.
    pub fn name(self) -> &'static str {
        match self {
            Quantization::F32 => "f32",
            Quantization::F16 => "f16",
            Quantization::U8 => "u8",
            Quantization::Webp => "webp",
        }
    }
    /// Parses [`Quantization::name`] (also `8bit`).
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "f32" => Some(Quantization::F32),
            "f16" => Some(Quantization::F16),
            "u8" | "8bit" | "8-bit" => Some(Quantization::U8),
            "webp" => Some(Quantization::Webp),
            _ => None,
        }
    }
    /// Bytes per coefficient held in memory (a coded plane's file bytes
    /// depend on the picture: see [`Model::file_bytes`]).
    pub fn bytes(self) -> usize {
        match self {
            Quantization::F32 => 4,
            Quantization::F16 => 2,
            Quantization::U8 | Quantization::Webp => 1,
        }
    }

    /// Whether coefficients are held as 8-bit codes.
    pub fn is_8bit(self) -> bool {
        matches!(self, Quantization::U8 | Quantization::Webp)
    }
}

/// How the eigencomponents treat colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ColorBasis {
    /// One basis of grey maps shared by the three colour planes, P
    /// coefficients per plane (3P a pixel), as in the paper.
    #[default]
    PerChannel,
    /// Each eigencomponent a coloured map (R, G, B planes), P coefficients
    /// a pixel; χ(k, c) per channel, still P multiply-adds per output
    /// channel. Colour correlations are shared, so fewer numbers carry the
    /// same quality (relight's PCA bases work this way).
    Joint,
}

impl ColorBasis {
    /// Name as used on the command line and in model files.
    pub fn name(self) -> &'static str {
        match self {
            ColorBasis::PerChannel => "per-channel",
            ColorBasis::Joint => "joint",
        }
    }
    /// Parses [`ColorBasis::name`].
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "per-channel" => Some(ColorBasis::PerChannel),
            "joint" => Some(ColorBasis::Joint),
            _ => None,
        }
    }
    /// Colour planes of one eigencomponent: 1 (grey, per-channel) or 3.
    pub fn planes(self) -> usize {
        match self {
            ColorBasis::PerChannel => 1,
            ColorBasis::Joint => 3,
        }
    }
    /// Coefficient sets of one pixel: 3 (one per plane) or 1.
    pub fn sets(self) -> usize {
        3 / self.planes()
    }
}

/// Whether maps were rotated to their major axis before PCA.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Alignment {
    /// Plain PCA.
    None,
    /// The paper's major-axis alignment.
    MajorAxis,
    /// Let `compress` choose (never stored in a model): major-axis when the
    /// lights sit on the cell centres, or when P ≤ 10; none for interpolated
    /// lights with P > 10. Measured (docs/results.md): alignment gains at
    /// every P on grid-lit data, and on interpolated dome data up to P = 10
    /// and on held-out lights, but loses 3–7 dB under skies at P = 25 there:
    /// interpolated maps lie in the span of the few input lights, a subspace
    /// plain PCA finds and rotation breaks.
    #[default]
    Auto,
}

impl Alignment {
    /// Name as used on the command line and in model files.
    pub fn name(self) -> &'static str {
        match self {
            Alignment::None => "none",
            Alignment::MajorAxis => "major-axis",
            Alignment::Auto => "auto",
        }
    }
    /// Parses [`Alignment::name`].
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "none" => Some(Alignment::None),
            "major-axis" => Some(Alignment::MajorAxis),
            "auto" => Some(Alignment::Auto),
            _ => None,
        }
    }
}

/// What the basis functions are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BasisKind {
    /// Eigencomponents of the reflection maps (the paper's method).
    #[default]
    Pca,
    /// Polynomial texture map (Malzbender et al. 2001): 6 biquadratic terms.
    Ptm,
    /// Hemispherical harmonics (Gautron et al. 2004) of this order, (order+1)² terms.
    Hsh(u8),
    /// Real spherical harmonics of this order, (order+1)² terms.
    Sh(u8),
}

impl BasisKind {
    /// Name as used on the command line and in model files: pca, ptm, hsh2, sh4, ….
    pub fn name(self) -> String {
        match self {
            BasisKind::Pca => "pca".into(),
            BasisKind::Ptm => "ptm".into(),
            BasisKind::Hsh(o) => format!("hsh{o}"),
            BasisKind::Sh(o) => format!("sh{o}"),
        }
    }

    /// Parses [`BasisKind::name`].
    pub fn from_name(s: &str) -> Option<Self> {
        let order = |rest: &str| rest.parse::<u8>().ok().filter(|o| (1..=8).contains(o));
        match s {
            "pca" => Some(BasisKind::Pca),
            "ptm" => Some(BasisKind::Ptm),
            _ if s.starts_with("hsh") => order(&s[3..]).map(BasisKind::Hsh),
            _ if s.starts_with("sh") => order(&s[2..]).map(BasisKind::Sh),
            _ => None,
        }
    }
}

/// Stored coefficients, `[H, W, 3, P]` (joint colour: [H, W, P]) in
/// row-major order.
#[derive(Debug, Clone, PartialEq)]
pub enum Coefficients {
    /// 32-bit floats.
    F32(Vec<f32>),
    /// 16-bit floats.
    F16(Vec<f16>),
    /// 8-bit codes: value = `offset[k]` + `scale[k]`·code.
    U8 {
        /// Codes.
        codes: Vec<u8>,
        /// Per-component scale.
        scale: Vec<f32>,
        /// Per-component offset.
        offset: Vec<f32>,
    },
}

impl Coefficients {
    /// Quantises f32 coefficients ([.., P] with P innermost).
    pub fn quantize(values: Vec<f32>, p: usize, q: Quantization) -> Coefficients {
        Coefficients::quantize_clustered(values, p, 1, &[], 1, q)
    }

    /// Quantises the f32 coefficients of a clustered model as
    /// [`Coefficients::quantize_clustered`] does, with `fineness` the
    /// fineness of a coded model's quantiser step ([`uniform_parameters`];
    /// used only when `q` is [`Quantization::Webp`]).
    pub fn quantize_coded(
        values: Vec<f32>,
        (p, sets): (usize, usize),
        clusters: &[u16],
        k: usize,
        q: Quantization,
        fineness: f64,
    ) -> Coefficients {
        let (scale, offset) = match q {
            Quantization::F32 => return Coefficients::F32(values),
            Quantization::F16 => {
                return Coefficients::F16(values.iter().map(|&v| f16::from_f32(v)).collect());
            }
            Quantization::Webp => {
                let (lo, hi) = group_ranges(&values, p, sets, clusters, k);
                uniform_parameters(
                    &lo,
                    &hi,
                    crate::precompute::plane_coding::CODE_LEVELS,
                    fineness,
                )
            }
            Quantization::U8 => {
                let (lo, hi) = group_ranges(&values, p, sets, clusters, k);
                u8_parameters(&lo, &hi)
            }
        };
        let mut codes = vec![0u8; values.len()];
        encode_u8(&values, p, sets, clusters, &scale, &offset, &mut codes);
        Coefficients::U8 {
            codes,
            scale,
            offset,
        }
    }

    /// Quantises the f32 coefficients of a clustered model: `values`
    /// `[pixel][sets][P]`, `clusters` each pixel's cluster (empty: all 0) of
    /// `k`; 8-bit codes get a scale and offset per cluster and component
    /// ([K, P]); a coded model's step is of fineness 1.
    pub fn quantize_clustered(
        values: Vec<f32>,
        p: usize,
        sets: usize,
        clusters: &[u16],
        k: usize,
        q: Quantization,
    ) -> Coefficients {
        Coefficients::quantize_coded(values, (p, sets), clusters, k, q, 1.0)
    }

    /// The quantisation.
    pub fn quantization(&self) -> Quantization {
        match self {
            Coefficients::F32(_) => Quantization::F32,
            Coefficients::F16(_) => Quantization::F16,
            Coefficients::U8 { .. } => Quantization::U8,
        }
    }

    /// Number of stored values.
    pub fn len(&self) -> usize {
        match self {
            Coefficients::F32(v) => v.len(),
            Coefficients::F16(v) => v.len(),
            Coefficients::U8 { codes, .. } => codes.len(),
        }
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// All values as f32 (P innermost) of an unclustered model.
    pub fn to_f32(&self, p: usize) -> Vec<f32> {
        self.to_f32_clustered(p, 1, &[])
    }

    /// All values as f32 (P innermost), 8-bit codes with the scale and
    /// offset of each pixel's cluster (`clusters`, empty: all 0; `sets`
    /// coefficient sets a pixel).
    pub fn to_f32_clustered(&self, p: usize, sets: usize, clusters: &[u16]) -> Vec<f32> {
        match self {
            Coefficients::F32(v) => v.clone(),
            Coefficients::F16(v) => v.iter().map(|x| x.to_f32()).collect(),
            Coefficients::U8 {
                codes,
                scale,
                offset,
            } => codes
                .iter()
                .enumerate()
                .map(|(i, &c)| {
                    let g = cluster_of(clusters, i / (p * sets.max(1))) * p + i % p;
                    offset[g] + scale[g] * c as f32
                })
                .collect(),
        }
    }
}

/// Pixel `px`'s cluster (0 when `clusters` is empty).
#[inline]
fn cluster_of(clusters: &[u16], px: usize) -> usize {
    clusters.get(px).map_or(0, |&c| c as usize)
}

/// The 8-bit codes' scale and offset of each group (cluster and component)
/// from its range of values `lo`..`hi` (±∞ when empty: scale 1, offset 0).
pub fn u8_parameters(lo: &[f32], hi: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let scale = lo
        .iter()
        .zip(hi)
        .map(|(&l, &h)| {
            if h > l {
                ((h as f64 - l as f64) / 255.0) as f32
            } else {
                1.0
            }
        })
        .collect();
    let offset = lo
        .iter()
        .map(|&l| if l.is_finite() { l } else { 0.0 })
        .collect();
    (scale, offset)
}

/// The codes' scale and offset of each group (cluster and component) for a
/// coded model: one quantiser step for all, the widest group's range over
/// `levels − 1` codes divided by `fineness`, so that every component is
/// quantised with the same error in reconstruction units (the components
/// are orthonormal), as a transform coder does, where [`u8_parameters`]
/// stretches each group over all 256 codes (a fine step for components
/// that carry little). A group wider than the step's `levels` codes gets
/// the step that spans it (at `fineness` 1 none is). Each group's range is
/// centred in the codes; empty groups get offset 0. See
/// [`coded_step_fineness`] for the fineness measured.
pub fn uniform_parameters(
    lo: &[f32],
    hi: &[f32],
    levels: usize,
    fineness: f64,
) -> (Vec<f32>, Vec<f32>) {
    let range = |l: f32, h: f32| {
        if h >= l { h as f64 - l as f64 } else { 0.0 }
    };
    let widest = lo
        .iter()
        .zip(hi)
        .map(|(&l, &h)| range(l, h))
        .fold(0.0f64, f64::max);
    let span = levels.saturating_sub(1).max(1) as f64;
    let step = if widest > 0.0 {
        widest / span / fineness.max(1.0)
    } else {
        1.0
    };
    let steps: Vec<f64> = lo
        .iter()
        .zip(hi)
        .map(|(&l, &h)| step.max(range(l, h) / span))
        .collect();
    let scale = steps.iter().map(|&s| s as f32).collect();
    let offset = lo
        .iter()
        .zip(hi)
        .zip(&steps)
        .map(|((&l, &h), &s)| {
            if h >= l && l.is_finite() {
                ((l as f64 + h as f64) / 2.0 - s * span / 2.0) as f32
            } else {
                0.0
            }
        })
        .collect();
    (scale, offset)
}

/// The 8-bit (offset, scale) of each row of `row` values of `basis`: the
/// row's minimum and its range over 255 codes (scale 0 for a constant
/// row). A basis row is a unit vector whose entries spread over the row's
/// range, so one step a row serves every entry alike.
pub fn basis_8bit_parameters(basis: &[f32], row: usize) -> Vec<[f32; 2]> {
    basis
        .chunks(row.max(1))
        .map(|r| {
            let lo = r.iter().copied().fold(f32::INFINITY, f32::min);
            let hi = r.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            if lo.is_finite() && hi > lo {
                [lo, (hi - lo) / 255.0]
            } else {
                [if lo.is_finite() { lo } else { 0.0 }, 0.0]
            }
        })
        .collect()
}

/// The 8-bit code of basis value `v` of a row with `param` (offset, scale).
pub fn basis_code(v: f32, [offset, scale]: [f32; 2]) -> u8 {
    if scale > 0.0 {
        ((v - offset) / scale).round().clamp(0.0, 255.0) as u8
    } else {
        0
    }
}

/// The value of 8-bit basis code `c` of a row with `param` (offset,
/// scale): what a file's reader computes, so the model in memory is the
/// one its file holds.
pub fn basis_value(c: u8, [offset, scale]: [f32; 2]) -> f32 {
    offset + c as f32 * scale
}

/// Rounds `basis` (rows of `row` values) to 8 bits a value with the
/// parameters of [`basis_8bit_parameters`], which it returns.
pub fn round_basis_8bit(basis: &mut [f32], row: usize) -> Vec<[f32; 2]> {
    let params = basis_8bit_parameters(basis, row);
    for (r, &param) in basis.chunks_mut(row.max(1)).zip(&params) {
        for v in r {
            *v = basis_value(basis_code(*v, param), param);
        }
    }
    params
}

/// The fineness of a coded model's quantiser step ([`uniform_parameters`])
/// for 8-bit images (`integer`) or float images. 8-bit: 1, the widest
/// component over the 220 codes (on the shared POV-Ray dome, joint, P =
/// 60, WebP q90, a step half as fine for the narrow components gained
/// 0.06 dB held out for 44 % more bytes, stretching every component 0.09
/// dB for 3.6× the bytes: the photographs' own 8 bits bound what a finer
/// step gives). Float: 8, the wide components (high dynamic range: a
/// highlight sets the widest range) stretched over the codes; on the HDR
/// spheres, P = 200 at q100, eq. 17 under the three skies rose from 49.5
/// dB (13.8 B/px) at 1 to 51.9 (18.9) at 2, 52.4 (24.8) at 4, 52.6 (29.7)
/// at 8 and 52.6 (30.9) with every component stretched; at the same bytes
/// P = 300 at fineness 1 gave 49.5 dB against 51.9.
pub fn coded_step_fineness(integer: bool) -> f64 {
    if integer { 1.0 } else { 8.0 }
}

/// Encodes coefficients `values` laid out `[pixel][sets][P]` as 8-bit codes
/// into `out` (as long), with each pixel's cluster from `clusters` (as many
/// as the pixels of `values`; empty: all 0) and the `[K, P]` scale and
/// offset of [`u8_parameters`]. A band of pixels can be encoded at a time.
pub fn encode_u8(
    values: &[f32],
    p: usize,
    sets: usize,
    clusters: &[u16],
    scale: &[f32],
    offset: &[f32],
    out: &mut [u8],
) {
    for (set, (chunk, codes)) in values
        .chunks_exact(p)
        .zip(out.chunks_exact_mut(p))
        .enumerate()
    {
        let g = cluster_of(clusters, set / sets.max(1)) * p;
        let (offset, scale) = (&offset[g..g + p], &scale[g..g + p]);
        for k in 0..p {
            codes[k] = code_u8((chunk[k] - offset[k]) / scale[k]);
        }
    }
}

/// The 8-bit code of `r` (in code units): `r.round().clamp(0, 255)`, the
/// same for every `f32`, as `trunc(r + pred(½))`: `f32::round` is a libm
/// call on x86-64 without SSE4.1 (40 % of the end of a 1024×1024 compress),
/// this vectorises. Adding the float below ½ instead of ½ keeps values just
/// under k + ½ from rounding up in the sum.
#[inline]
fn code_u8(r: f32) -> u8 {
    (r + 0.499_999_97).clamp(0.0, 255.0) as u8
}

/// Per cluster and component ([K, P]) of coefficients laid out
/// `[pixel][sets][P]`, the least and greatest value (±∞ when there are
/// none); `clusters` gives each pixel's cluster (empty: all 0).
pub fn group_ranges(
    values: &[f32],
    p: usize,
    sets: usize,
    clusters: &[u16],
    k: usize,
) -> (Vec<f32>, Vec<f32>) {
    let mut lo = vec![f32::INFINITY; k * p];
    let mut hi = vec![f32::NEG_INFINITY; k * p];
    widen_ranges(values, p, sets, clusters, &mut lo, &mut hi);
    (lo, hi)
}

/// Widens the ranges `lo`, `hi` of [`group_ranges`] by more coefficients:
/// the ranges of a whole image, band by band.
pub fn widen_ranges(
    values: &[f32],
    p: usize,
    sets: usize,
    clusters: &[u16],
    lo: &mut [f32],
    hi: &mut [f32],
) {
    for (set, chunk) in values.chunks_exact(p).enumerate() {
        let g = cluster_of(clusters, set / sets.max(1)) * p;
        for kk in 0..p {
            lo[g + kk] = lo[g + kk].min(chunk[kk]);
            hi[g + kk] = hi[g + kk].max(chunk[kk]);
        }
    }
}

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
    /// ([`crate::precompute::plane_coding::tiles`]).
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
    /// [`CODE_LEVELS`]: crate::precompute::plane_coding::CODE_LEVELS
    pub fn code_planes(&mut self, quality: u8) -> Result<()> {
        let images = self.encode_planes(quality)?;
        self.set_coded_planes(quality, images)
    }

    /// The WebP images of the coefficient planes at `quality`, as
    /// [`Model::code_planes`] makes them, the model unchanged (a coded
    /// file's bytes can be counted with them in [`Model::coded`] before the
    /// codes are replaced).
    pub fn encode_planes(&self, quality: u8) -> Result<Vec<Vec<u8>>> {
        use crate::precompute::plane_coding::{CODE_LEVELS, MAX_TILE, encode_tile, tiles};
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
        let parts = tiles(w, h, MAX_TILE);
        (0..planes * parts.len())
            .into_par_iter()
            .map(|j| {
                let (plane, (x0, y0, tw, th)) = (j / parts.len(), parts[j % parts.len()]);
                let mut buf = Vec::with_capacity(tw * th);
                for y in y0..y0 + th {
                    let row = (y * w + x0) * planes + plane;
                    buf.extend((0..tw).map(|x| codes[row + x * planes]));
                }
                encode_tile(&buf, tw, th, quality)
            })
            .collect()
    }

    /// Makes the model the coded one of `images` ([`Model::encode_planes`]
    /// at `quality`): its codes replaced by the decoded ones, its bases and
    /// means rounded to f16.
    pub fn set_coded_planes(&mut self, quality: u8, images: Vec<Vec<u8>>) -> Result<()> {
        let tile = crate::precompute::plane_coding::MAX_TILE;
        let (w, h) = (self.info.width, self.info.height);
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
            angle_bins: self.angle_bins.clone(),
            cluster: self.cluster.clone(),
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
        let per = self.coefficients_per_pixel();
        fn rows<T: Copy>(
            v: &[T],
            per: usize,
            width: usize,
            x0: usize,
            y0: usize,
            w: usize,
            h: usize,
        ) -> Vec<T> {
            if v.is_empty() {
                return Vec::new();
            }
            (y0..y0 + h)
                .flat_map(|y| {
                    v[(y * width + x0) * per..(y * width + x0 + w) * per]
                        .iter()
                        .copied()
                })
                .collect()
        }
        let mut out = self.without_values();
        out.info.width = w;
        out.info.height = h;
        out.coefficients = match &self.coefficients {
            Coefficients::F32(v) => Coefficients::F32(rows(v, per, width, x0, y0, w, h)),
            Coefficients::F16(v) => Coefficients::F16(rows(v, per, width, x0, y0, w, h)),
            Coefficients::U8 {
                codes,
                scale,
                offset,
            } => Coefficients::U8 {
                codes: rows(codes, per, width, x0, y0, w, h),
                scale: scale.clone(),
                offset: offset.clone(),
            },
        };
        out.angle_bins = rows(&self.angle_bins, 1, width, x0, y0, w, h);
        out.cluster = rows(&self.cluster, 1, width, x0, y0, w, h);
        Ok(out)
    }

    /// The bytes of the model's file (header and every tensor), counted
    /// without writing it.
    pub fn file_bytes(&self) -> Result<u64> {
        struct Count(u64);
        impl std::io::Write for Count {
            fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
                self.0 += b.len() as u64;
                Ok(b.len())
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Ok(())
            }
        }
        let mut c = Count(0);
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

    /// Serialises the model into safetensors bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        self.write_to(&mut out, Path::new("the model"))?;
        Ok(out)
    }

    /// The model's tensors, borrowing the big ones: what [`Model::write_to`]
    /// writes.
    fn tensors(&self) -> Result<Vec<Tensor<'_>>> {
        let i = &self.info;
        let grid = self.grid()?;
        let n = grid.len();
        let (h, w, p) = (i.height, i.width, i.components);
        let joint = i.color == ColorBasis::Joint;
        let k = self.clusters();
        // Clustered models lead every per-cluster tensor with K.
        let lead = if k > 1 { vec![k] } else { Vec::new() };
        let map_shape = if joint { vec![3, n] } else { vec![n] };
        let tensor = |name, shape: Vec<usize>, data| Tensor { name, shape, data };
        // A coded model's side information: f16 bases and means (the values
        // in memory were rounded to f16 when the planes were coded).
        let coded = self.coded.is_some();
        fn floats(v: &[f32], coded: bool) -> TensorData<'_> {
            if coded {
                TensorData::F16(v.iter().map(|&x| f16::from_f32(x)).collect())
            } else {
                TensorData::F32(v.into())
            }
        }
        let basis_shape = [lead.clone(), vec![p], map_shape.clone()].concat();
        let basis_8bit = self.coded.as_ref().and_then(|c| c.basis_8bit.as_ref());
        let mut out = vec![
            match basis_8bit {
                // 8-bit bases: the codes, and each row's offset and scale.
                Some(params) => {
                    let row = self.basis_row();
                    let codes: Vec<u8> = self
                        .basis
                        .chunks(row.max(1))
                        .zip(params)
                        .flat_map(|(r, &param)| r.iter().map(move |&v| basis_code(v, param)))
                        .collect();
                    tensor("basis", basis_shape, TensorData::U8(codes.into()))
                }
                None => tensor("basis", basis_shape, floats(&self.basis, coded)),
            },
            tensor(
                "cell_directions",
                vec![n, 3],
                TensorData::F32(grid.directions_f32().into()),
            ),
            tensor(
                "cell_solid_angles",
                vec![n],
                TensorData::F32(grid.solid_angles_f32().into()),
            ),
            tensor(
                "cell_covered",
                vec![n],
                TensorData::U8(self.covered.iter().map(|&c| c as u8).collect()),
            ),
        ];
        if let Some(params) = basis_8bit {
            let column = |j: usize| -> Vec<f32> { params.iter().map(|p| p[j]).collect() };
            out.push(tensor(
                "basis_offset",
                [lead.clone(), vec![p]].concat(),
                TensorData::F32(column(0).into()),
            ));
            out.push(tensor(
                "basis_scale",
                [lead.clone(), vec![p]].concat(),
                TensorData::F32(column(1).into()),
            ));
        }
        if let Some(mean) = &self.mean {
            out.push(tensor(
                "mean",
                [lead.clone(), map_shape].concat(),
                floats(mean, coded),
            ));
        }
        // A coded model's per-pixel maps as PNG images (bytes [len]).
        let png = |v: &[u16]| -> Result<TensorData<'_>> {
            Ok(TensorData::U8(
                crate::precompute::plane_coding::encode_map(v, w, h)?.into(),
            ))
        };
        if k > 1 {
            out.push(match self.coded {
                Some(_) => {
                    let data = png(&self.cluster)?;
                    tensor("cluster_map", vec![data.len()], data)
                }
                None => tensor("cluster", vec![h, w], TensorData::U16(&self.cluster)),
            });
        }
        if !self.angle_bins.is_empty() {
            out.push(match self.coded {
                Some(_) => {
                    let data = png(&self.angle_bins)?;
                    tensor("angle_bin_map", vec![data.len()], data)
                }
                None => tensor("angle_bin", vec![h, w], TensorData::U16(&self.angle_bins)),
            });
        }
        let shape = if joint {
            vec![h, w, p]
        } else {
            vec![h, w, 3, p]
        };
        match &self.coefficients {
            Coefficients::F32(v) => out.push(tensor(
                "coefficients",
                shape,
                TensorData::F32(v.as_slice().into()),
            )),
            Coefficients::F16(v) => out.push(tensor(
                "coefficients",
                shape,
                TensorData::F16(v.as_slice().into()),
            )),
            Coefficients::U8 {
                codes,
                scale,
                offset,
            } => {
                match &self.coded {
                    // A coded model: the images one after another, with
                    // where each starts (and the end of the last).
                    Some(coded) => {
                        let mut starts = Vec::with_capacity(coded.images.len() + 1);
                        let mut at = 0u64;
                        starts.push(0);
                        for img in &coded.images {
                            at += img.len() as u64;
                            starts.push(at);
                        }
                        let all: Vec<u8> = coded.images.concat();
                        out.push(tensor(
                            "coefficient_images",
                            vec![all.len()],
                            TensorData::U8(all.into()),
                        ));
                        out.push(tensor(
                            "coefficient_image_offsets",
                            vec![starts.len()],
                            TensorData::U64(starts),
                        ));
                    }
                    None => out.push(tensor(
                        "coefficients",
                        shape,
                        TensorData::U8(codes.as_slice().into()),
                    )),
                }
                out.push(tensor(
                    "coefficient_scale",
                    [lead.clone(), vec![p]].concat(),
                    TensorData::F32(scale.as_slice().into()),
                ));
                out.push(tensor(
                    "coefficient_offset",
                    [lead, vec![p]].concat(),
                    TensorData::F32(offset.as_slice().into()),
                ));
            }
        }
        check_shapes(out)
    }

    /// Writes the model as safetensors to `w` (`path` names it in errors),
    /// streaming the tensors without copying them whole: the layout of the
    /// `safetensors` crate (tensors by descending dtype alignment, then
    /// name) with a header whose keys are sorted at every level (the crate
    /// writes metadata from a hash map, in a random order), padded with
    /// spaces to a multiple of 8 bytes: the same model gives the same bytes.
    pub fn write_to(&self, w: &mut dyn std::io::Write, path: &Path) -> Result<()> {
        write_tensors(w, self.tensors()?, &self.metadata(), path)
    }

    fn metadata(&self) -> HashMap<String, String> {
        let i = &self.info;
        let mut m = HashMap::new();
        let mut put = |k: &str, v: String| {
            m.insert(k.to_string(), v);
        };
        put("format", FORMAT_NAME.into());
        let version = match &self.coded {
            Some(CodedPlanes {
                basis_8bit: Some(_),
                ..
            }) => FORMAT_VERSION,
            _ => FORMAT_VERSION_WITHOUT_8BIT_BASES,
        };
        put("format_version", version.to_string());
        put("width", i.width.to_string());
        put("height", i.height.to_string());
        put("q", i.q.to_string());
        put("projection", i.projection.name().into());
        put("components", i.components.to_string());
        put("color_basis", i.color.name().into());
        put("alignment", i.alignment.name().into());
        put("angle_bins", i.angle_bins.to_string());
        put("threshold", i.threshold.to_string());
        put("centred", i.centred.to_string());
        put("interpolation", i.interpolation.name().into());
        put("interpolation_space", i.interpolation_space.name().into());
        put("colour_space", "linear Rec.709/sRGB primaries".into());
        put("input_encoding", i.input_encoding.name().into());
        put("quantization", self.quantization().name().into());
        if let Some(c) = &self.coded {
            put("plane_quality", c.quality.to_string());
            put("plane_tile", c.tile.to_string());
        }
        put("lights", i.lights.to_string());
        put(
            "energy",
            serde_json::to_string(&i.energy).unwrap_or_else(|_| "[]".into()),
        );
        put("basis", i.basis_kind.name());
        if let Some(sel) = &i.selection {
            put("selection", sel.clone());
        }
        // Written only when clustered: unclustered files stay as they were.
        if i.clusters > 1 {
            put("clusters", i.clusters.to_string());
        }
        put(
            "created_by",
            format!("eigenlight {}", env!("CARGO_PKG_VERSION")),
        );
        m
    }

    /// Writes the model atomically, after checking the written file with
    /// this library's own loader: a model that could not be read back is
    /// never written (the error says why). The tensors are streamed to the
    /// file, and the check reads every tensor but the 8-bit codes (any byte
    /// is a code), so saving holds no second copy of the model.
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::atomic::write_atomic_checked(
            path,
            |w| self.write_to(w, path),
            |file| {
                Model::parse(&FileTensors::new(file, path)?, path, false)
                    .map(drop)
                    .map_err(|e| {
                        Error::Invalid(format!(
                            "the model for {} would not load back, so it was not written: {e}",
                            path.display()
                        ))
                    })
            },
        )
    }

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
    fn parse(source: &dyn TensorSource, path: &Path, values: bool) -> Result<Model> {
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
        if width == 0
            || height == 0
            || width.saturating_mul(height) > crate::input::imageio::MAX_PIXELS
        {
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
                return crate::precompute::plane_coding::decode_map(&data, width, height, &coded)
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
                    .filter(|&t| (1..=crate::precompute::plane_coding::MAX_TILE).contains(&t))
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

/// Every tensor's values match its shape (else an error).
fn check_shapes(out: Vec<Tensor<'_>>) -> Result<Vec<Tensor<'_>>> {
    for t in &out {
        let count: usize = t.shape.iter().product();
        if count != t.data.len() {
            return Err(Error::Invalid(format!(
                "serialising the model: tensor {} holds {} values for shape {:?}",
                t.name,
                t.data.len(),
                t.shape
            )));
        }
    }
    Ok(out)
}

/// Decodes a coded model's images (`planes` planes of `w` × `h` in tiles of
/// side `tile`) into the codes `[pixel][plane]`; a few planes at a time in
/// parallel, so at most that many decoded planes are held besides the
/// codes. `what` names them in errors.
fn decode_planes(
    images: &[Vec<u8>],
    w: usize,
    h: usize,
    planes: usize,
    tile: usize,
    codes: &mut [u8],
    what: &str,
) -> Result<()> {
    use crate::precompute::plane_coding::{decode_tile, tiles};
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

/// Checks a coded model's images by their headers (size of each tile)
/// without decoding them: the save check of [`Model::save`].
fn check_images(images: &[Vec<u8>], w: usize, h: usize, planes: usize, tile: usize) -> Result<()> {
    let parts = crate::precompute::plane_coding::tiles(w, h, tile);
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

/// A tensor's values as [`Model::write_to`] writes them (little-endian).
enum TensorData<'a> {
    F32(Cow<'a, [f32]>),
    F16(Cow<'a, [f16]>),
    U16(&'a [u16]),
    U8(Cow<'a, [u8]>),
    U64(Vec<u64>),
}

/// Writes `tensors` with `metadata` as a safetensors file to `w` (`path`
/// names it in errors): tensors ordered by dtype, then name.
fn write_tensors(
    w: &mut dyn std::io::Write,
    mut tensors: Vec<Tensor<'_>>,
    metadata: &HashMap<String, String>,
    path: &Path,
) -> Result<()> {
    tensors.sort_by(|a, b| b.data.dtype().cmp(&a.data.dtype()).then(a.name.cmp(b.name)));
    let mut header = serde_json::Map::new();
    header.insert(
        "__metadata__".into(),
        serde_json::to_value(metadata)
            .map_err(|e| Error::Invalid(format!("serialising the model: {e}")))?,
    );
    let mut offset = 0usize;
    for t in &tensors {
        let end = offset + t.data.len() * t.data.dtype().bitsize() / 8;
        header.insert(
            t.name.into(),
            serde_json::json!({
                "dtype": t.data.dtype(),
                "shape": t.shape,
                "data_offsets": [offset, end],
            }),
        );
        offset = end;
    }
    // serde_json's map is ordered by key (BTreeMap), at every level.
    let mut text = serde_json::to_vec(&serde_json::Value::Object(header))
        .map_err(|e| Error::Invalid(format!("serialising the model: {e}")))?;
    while text.len() % 8 != 0 {
        text.push(b' ');
    }
    let io = |e| Error::io(path, e);
    w.write_all(&(text.len() as u64).to_le_bytes())
        .map_err(io)?;
    w.write_all(&text).map_err(io)?;
    for t in &tensors {
        t.data.write(w).map_err(io)?;
    }
    Ok(())
}

/// A named tensor of a model file.
struct Tensor<'a> {
    name: &'static str,
    shape: Vec<usize>,
    data: TensorData<'a>,
}

impl TensorData<'_> {
    fn dtype(&self) -> Dtype {
        match self {
            TensorData::F32(_) => Dtype::F32,
            TensorData::F16(_) => Dtype::F16,
            TensorData::U16(_) => Dtype::U16,
            TensorData::U8(_) => Dtype::U8,
            TensorData::U64(_) => Dtype::U64,
        }
    }

    fn len(&self) -> usize {
        match self {
            TensorData::F32(v) => v.len(),
            TensorData::F16(v) => v.len(),
            TensorData::U16(v) => v.len(),
            TensorData::U8(v) => v.len(),
            TensorData::U64(v) => v.len(),
        }
    }

    fn write(&self, w: &mut dyn std::io::Write) -> std::io::Result<()> {
        /// Values converted to bytes at a time.
        const STEP: usize = 1 << 14;
        fn each<T: Copy, const N: usize>(
            w: &mut dyn std::io::Write,
            values: &[T],
            bytes: impl Fn(T) -> [u8; N],
        ) -> std::io::Result<()> {
            let mut buf = Vec::with_capacity(STEP * N);
            for part in values.chunks(STEP) {
                buf.clear();
                buf.extend(part.iter().flat_map(|&v| bytes(v)));
                w.write_all(&buf)?;
            }
            Ok(())
        }
        match self {
            TensorData::F32(v) => each(w, v, f32::to_le_bytes),
            TensorData::F16(v) => each(w, v, f16::to_le_bytes),
            TensorData::U16(v) => each(w, v, u16::to_le_bytes),
            TensorData::U8(v) => w.write_all(v),
            TensorData::U64(v) => each(w, v, u64::to_le_bytes),
        }
    }
}

/// Where a model's tensors are read from: its parsed header and the bytes
/// of its data section.
trait TensorSource {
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
struct FileTensors<'a> {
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
    fn new(file: &'a std::fs::File, path: &'a Path) -> Result<Self> {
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

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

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

    /// A model of `w` × `h` pixels with 8-bit codes of one quantiser step
    /// (what a coded model is made from), per-channel or joint, clustered
    /// when `k` > 1.
    fn uniform_model(w: usize, h: usize, joint: bool, k: usize) -> Model {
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
                    .all(|&c| (c as usize) < crate::precompute::plane_coding::CODE_LEVELS)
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

    /// The bound holds every relit value under unit lights (a distant light
    /// on each cell, of either sign), for every quantisation and alignment,
    /// clustered too; and it is within a small factor of the worst of them.
    #[test]
    fn the_response_bound_holds_every_unit_light() {
        use crate::synthesis::light::LightMap;
        use crate::synthesis::relight::Relighter;
        for q in [Quantization::F32, Quantization::F16, Quantization::U8] {
            for a in [Alignment::None, Alignment::MajorAxis] {
                for m in [tiny_model(q, a), clustered(&tiny_model(q, a), 2)] {
                    let b = m.check_response().unwrap();
                    let r = Relighter::new(&m).unwrap();
                    let n = m.covered.len();
                    let mut worst = 0.0f64;
                    for cell in 0..n {
                        for sign in [1.0, -1.0] {
                            let mut l = LightMap::zero(n);
                            l.cells[cell] = [sign; 3];
                            // Unclamped: the kernel's clamp hides negatives.
                            let e = r.eigen_numbers(&l, m.info.components).unwrap();
                            let mut px = vec![0.0f32; m.info.width * m.info.height * 3];
                            r.render_into(&e, &mut px).unwrap();
                            worst = px.iter().fold(worst, |w, &v| w.max(v.abs() as f64));
                        }
                    }
                    let what = format!("{q:?} {a:?} K={}", m.clusters());
                    assert!(
                        worst <= b.value * (1.0 + 1e-3),
                        "{what}: {worst} > {}",
                        b.value
                    );
                    assert!(worst * 40.0 > b.value, "{what}: {worst} ≪ {}", b.value);
                }
            }
        }
    }

    /// Finite scales, offsets, coefficients or bases that relight past the
    /// f32 range are refused when the file is read, naming the component;
    /// just inside the range they are not.
    #[test]
    fn numbers_that_relight_past_f32_are_refused_on_load() {
        let path = Path::new("big.safetensors");
        let refuse = |m: &Model, words: &[&str]| {
            let e = Model::from_bytes(&m.to_bytes().unwrap(), path)
                .unwrap_err()
                .to_string();
            for w in [
                "big.safetensors",
                "overflow",
                "compress the photographs again",
            ]
            .iter()
            .chain(words)
            {
                assert!(e.contains(w), "{e:?} lacks {w:?}");
            }
            assert!(crate::synthesis::relight::Relighter::new(m).is_err());
        };
        // The basis rows' norms are about 0.2: 255·|scale| + |offset| past
        // some 1.6e39 overflows.
        for (scale, offset) in [(-3e38f32, 0.0f32), (3e38, 0.0), (1e37, -3e38), (1e37, 0.0)] {
            let mut m = tiny_model(Quantization::U8, Alignment::MajorAxis);
            if let Coefficients::U8 {
                scale: s,
                offset: o,
                ..
            } = &mut m.coefficients
            {
                s[2] = scale;
                o[2] = offset;
            }
            refuse(&m, &["component 2", &format!("scale {scale:e}")]);
        }
        let mut m = tiny_model(Quantization::U8, Alignment::None);
        if let Coefficients::U8 { scale, .. } = &mut m.coefficients {
            // 255 × 1e35 × the basis norm stays below 3.4e38.
            scale[1] = 1e35;
        }
        let back = Model::from_bytes(&m.to_bytes().unwrap(), path).unwrap();
        assert!(back.check_response().unwrap().value < f32::MAX as f64);
        // f32 coefficients and bases: the largest value of each counts.
        let mut m = tiny_model(Quantization::F32, Alignment::None);
        let n = m.covered.len();
        if let Coefficients::F32(v) = &mut m.coefficients {
            v[7] = -3e38;
        }
        // Alone, 3e38 over a row of norm 0.2 fits; over a row ten times
        // longer it does not.
        assert!(m.check_response().is_ok());
        m.basis[3 * n..4 * n].iter_mut().for_each(|v| *v *= 10.0);
        refuse(&m, &["component 3", "coefficients reach 3.000e38"]);
        let mut m = tiny_model(Quantization::F16, Alignment::MajorAxis);
        m.basis[n + 4] = -3e38;
        m.basis[n + 5] = 3e38;
        refuse(&m, &["component 1"]);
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
