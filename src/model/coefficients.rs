//! How a model stores its coefficients ([`Coefficients`]: f32, f16, 8 bits
//! with a range per component, or the 8-bit codes of a coded model) and
//! the quantisers that make them: 8-bit ranges, one uniform step for a
//! coded model's planes, and 8-bit bases.

use crate::model::Quantization;
use half::f16;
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
                uniform_parameters(&lo, &hi, crate::model::plane_coding::CODE_LEVELS, fineness)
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
pub(super) fn code_u8(r: f32) -> u8 {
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
