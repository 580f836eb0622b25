//! Export of a model in the relight / OpenLIME web format, the folder that
//! CNR-ISTI's relight tools (`relight-cli`, RelightLab) and the OpenLIME
//! viewer (`LayerRTI`, `ShaderRTI`) open; and a reader of it
//! ([`read_relight`]) that relights the folder by the format's own rule.
//!
//! # What is written
//!
//! Type `bilinear`, colour space `mrgb`: one PCA basis shared by every
//! pixel, whose vectors hold, for each of R² light directions on an
//! octahedral grid, an R, G, B triple; a pixel's colour under a light is
//! the basis mixed bilinearly between the four grid nodes around the light,
//! dotted with the pixel's coefficients.
//!
//! - `info.json`: `width`, `height`, `format` (`"jpg"`), `type`
//!   (`"bilinear"`), `resolution` (R), `colorspace` (`"mrgb"`), `lights`
//!   (the R² node directions, flat x, y, z), `nplanes` (a multiple of 3),
//!   `quality` (of the JPEGs), `basis` ((nplanes + 1)·R²·3 bytes) and
//!   `materials: [{range[], scale[], bias[]}]` (nplanes values each).
//! - `plane_j.jpg`, j < nplanes/3: coefficient planes 3j, 3j + 1, 3j + 2 in
//!   R, G, B, row 0 the top of the image.
//! - `materials.bin`: the same basis bytes, as older relight versions read
//!   them.
//! - `normals.jpg`: surface normals (n + 1)/2 per channel (x red, image
//!   right; y green, image up; z blue, towards the camera), what an
//!   OpenLIME layer created with `normals: true` loads beside the planes
//!   (without it, that layer's request gets a 404 and the layer no
//!   picture). They come from the model by photometric stereo
//!   ([`crate::precompute::normals::estimate`]): the model relit under the
//!   [`NORMAL_LIGHTS`] dome.
//!
//! # Memory
//!
//! The export holds the model and, within
//! [`RelightOptions::memory_budget`], one *band* of rows relit by a
//! relighter of its own (the kernel's layout of the band's codes: a model
//! read with its planes left coded has them decoded a row of plane tiles at
//! a time, so its codes are never held whole) and one *span* of the band's
//! pixels (consecutive in raster order): the span's relit images under a
//! batch of the grid's nodes, its coefficient sums and its pictures' bytes.
//! A first pass over the spans finds each plane's range (every byte of the
//! planes depends on it), a second writes the pictures as they come (a JPEG's encoder pulls
//! its rows from a thread; a Deep Zoom level's tiles are written as soon as
//! their rows are in, the coarser levels made from pairs of the finer
//! one's rows), so the folder's bytes are those of an export of the whole
//! image at once. Between the two, every pixel's coefficient sums are kept
//! in memory where they take at most half the budget, else written to a
//! temporary file (in `TMPDIR`: 4 bytes a plane and pixel, 7.7 GB for 80
//! Mpx at 24 planes) and read back, so every pixel is relit once; where
//! that file cannot be made or written (a full disk), the spans not in it
//! are relit again (the same bytes, twice the time). The sampled pixels
//! of the PCA are relit alone (a model of them only).
//!
//! # Fewer nodes a pixel
//!
//! Relighting every pixel under the R² nodes and projecting its 3·R²
//! display values is most of an export's time, so a pixel is relit under
//! the nodes of a coarser grid inside the grid ([`projection_nodes`]: every
//! 2nd, 3rd or 4th a side, the edges kept) and its coefficients predicted
//! from those values by a linear map (with an offset) fitted, by least
//! squares, to the sampled pixels' coefficients at every node. The
//! coefficients' rule is linear but the display encoding between relit
//! and stored values is not, so the map is fitted rather than folded;
//! [`RelightOptions::node_stride`] takes the largest stride whose error on
//! the odd sampled pixels, the map fitted on the even ones, stays within
//! [`NODE_STRIDE_LOSS`] of the basis' own (or every node).
//!
//! With [`RelightLayout::DeepZoom`] each of these pictures is a Deep Zoom
//! pyramid instead (`plane_j.dzi`, `plane_j_files/…`; `normals.dzi`,
//! `normals_files/…`), what OpenLIME's `deepzoom` layout fetches;
//! [`read_relight`] reads the single-image layout only.
//!
//! `lights` holds the grid's nodes, not the capture's lights as relight's
//! own bilinear folders do: a model keeps how many lights it was fitted
//! on, not their directions, and neither reader uses the field for this
//! type (OpenLIME's `ShaderRTI` reads `lights` only for type `rbf`, whose
//! weights are functions of the lights; a `bilinear` folder is relit from
//! `resolution` and the basis alone).
//!
//! # OpenLIME's limits, per mode
//!
//! OpenLIME's `ShaderRTI` samples the plane JPEGs (one texture unit each;
//! WebGL 2 guarantees 16 to a fragment shader) and declares five uniform
//! arrays of nplanes + 1 vectors (`bias`, `scale`, `base`, `base1`,
//! `base2`; WebGL 2 guarantees 224 fragment uniform vectors,
//! `MAX_FRAGMENT_UNIFORM_VECTORS`). Measured in Chromium (the active
//! uniforms of OpenLIME 1.2.6's program, `tests/suite/openlime.rs`):
//!
//! - mode `light` (the relighting) uses `bias`, `scale` and `base`:
//!   3·(nplanes + 1) vectors (147 at 48 planes) and every plane's
//!   texture, so the 16 textures bind first: [`AUTO_MAX_PLANES`] (48);
//! - modes `normals`, `diffuse`, `gray_diffuse` and `specular` of a layer
//!   without `normals: true` compute the normal from three relit bases:
//!   5·(nplanes + 1) vectors, 2 more for `specular` (245 and 247 at 48
//!   planes), so at most [`OPENLIME_ALL_MODES_MAX_PLANES`] (42) planes;
//! - with `normals: true` those modes read `normals.jpg` instead (one
//!   texture, one or two vectors), and mode `light` leaves it unsampled:
//!   48 planes in every mode.
//!
//! SwiftShader and desktop GPUs give more (4096 vectors, 32 textures), so
//! a folder over these limits works there and fails on a small GPU.

use crate::atomic::FolderKind;
use crate::image::RgbImage;
use crate::input::imageio::{ToneMap, WriteOptions, display_value};
use crate::model::Model;
use crate::precompute::basis::{GramAccumulator, pca};
use crate::progress::Progress;
use crate::synthesis::light::LightMap;
use crate::synthesis::relight::{EigenNumbers, Relighter};
use crate::web::pictures::PictureWriter;
use crate::{Error, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Without `planes`, the fewest planes (a multiple of 3, up to
/// [`AUTO_MAX_PLANES`]) whose shared basis reproduces the sampled pixels' node
/// values at this PSNR (display values, before bytes and JPEG): the planes
/// a model needs follow its data. The shared basis is the format's largest
/// loss: on the default 64×48 spheres model (specular, 78 joint-colour
/// components) 27 planes give 31.8 dB at the nodes and 29.5–33 dB relit,
/// 48 planes 35.1 dB and 32.3–36.1 dB relit, 81 planes 39.8 dB and
/// 36.5–38.8 dB relit; a diffuse model needs far fewer.
pub const AUTO_PLANES_NODE_PSNR_DB: f64 = 40.0;
/// The most planes chosen without `planes`: 16 JPEGs. OpenLIME's shader
/// samples every plane JPEG at once, and WebGL 2 promises 16 texture units
/// (what most browsers give); its uniforms (5·(planes + 1) vectors) stay
/// within the 256 of small GPUs. More planes (to [`MAX_PLANES`]) suit
/// relight's desktop tools and GPUs with more units.
pub const AUTO_MAX_PLANES: usize = 48;
/// Default octahedral grid resolution R. relight's own default is 8, but
/// at 8 the bilinear mix between nodes (some 25° apart) alone limits a
/// specular model to about 29 dB; measured on the spheres model, exact
/// node values mixed bilinearly give 34.7–42.8 dB at 16 and 41.9–46.5 dB
/// at 24 (8-bit PSNR against `relight --light`, six lights).
///
/// Odd, so that a node lies on the zenith (at an even R the light (0, 0, 1)
/// falls between four nodes and comes out dark). Measured in OpenLIME 1.2.6
/// (SwiftShader) against `relight --light` on the 320×240 relief coin
/// under a 49-light JPEG dome (21 planes; `tests/suite/openlime.rs`,
/// `resolution_sweep`), zenith / grazing light (0.85, 0, 0.53) and the
/// folder's bytes: 24: 37.96 / 38.12 dB, 726,722 B; 25: 38.94 / 38.22 dB,
/// 741,748 B; 31: 38.98 / 39.59 dB, 851,679 B; 32: 38.42 / 40.11 dB,
/// 872,496 B; 33: 38.99 / 39.92 dB, 893,649 B. The export took 3.6, 5.5,
/// 10.6 and 14.5 s at 24, 25, 31 and 33 (its work grows as R², the PCA of
/// the 3·R² node values as R⁶). 25 takes the zenith's gain for 2 % more
/// bytes; 31 or 33 raise grazing lights by 1.4–1.7 dB more for twice the
/// time.
pub const DEFAULT_RESOLUTION: usize = 25;
/// Default JPEG quality of the planes. Measured on the spheres model with
/// 81 planes: quality 95 costs 2.8 dB against floats, 98 1.1 dB, 100 0.6 dB
/// (the folder grows 3 % from 95 to 98).
pub const DEFAULT_QUALITY: u8 = 98;
/// WebGL 2's guaranteed fragment uniform vectors
/// (`MAX_FRAGMENT_UNIFORM_VECTORS`), what OpenLIME's shader must fit in on
/// every GPU.
pub const WEBGL2_UNIFORM_VECTORS: usize = 224;
/// The most planes every OpenLIME mode shows on every WebGL 2 GPU: the
/// modes other than `light` of a layer without `normals: true` take up to
/// 5·(nplanes + 1) + 2 uniform vectors (module docs).
pub const OPENLIME_ALL_MODES_MAX_PLANES: usize = 42;
const _: () = assert!(5 * (OPENLIME_ALL_MODES_MAX_PLANES + 1) + 2 <= WEBGL2_UNIFORM_VECTORS);
const _: () = assert!(5 * (OPENLIME_ALL_MODES_MAX_PLANES + 4) + 2 > WEBGL2_UNIFORM_VECTORS);
const _: () = assert!(3 * (AUTO_MAX_PLANES + 1) <= WEBGL2_UNIFORM_VECTORS);
/// The light dome under which the model is relit for `normals.jpg`
/// (a `rings:` spec of [`crate::input::dome::ring_directions`]): 36
/// lights from 15° to the zenith, like an RTI dome's.
pub const NORMAL_LIGHTS: &str = "rings:15x12,35x10,55x8,75x5,90x1";
/// Most coefficient planes accepted (27 JPEGs; beyond
/// [`AUTO_MAX_PLANES`] OpenLIME needs a GPU with 27 texture units).
pub const MAX_PLANES: usize = 81;
// A sample of the fewest pixels allowed still spans the most planes.
const _: () = assert!(crate::precompute::basis::MIN_SAMPLE_PIXELS > MAX_PLANES);
/// Largest grid resolution accepted: 33, the odd resolution past relight's
/// 32 (3,267 node values a sampled pixel; the PCA's cost grows as R⁶, see
/// [`DEFAULT_RESOLUTION`]).
pub const MAX_RESOLUTION: usize = 33;
/// Pixels whose sampled functions go into the PCA by default (a
/// deterministic, evenly spread sample; all pixels of smaller images).
/// The Gram matrix of the sample (R²·3 values a pixel) was half of an
/// export's time at 65,536; measured at 16,384 against 65,536 (six lights,
/// 8-bit PSNR): the shared POV-Ray dome 39.96 dB mean either way, the
/// 320×240 spheres model 32.29 against 32.24 dB.
pub const DEFAULT_SAMPLE_PIXELS: usize = 1 << 14;

/// Options of [`export_relight`].
#[derive(Debug, Clone, PartialEq)]
pub struct RelightOptions {
    /// Coefficient planes: a multiple of 3, 3 to [`MAX_PLANES`] and at most
    /// 3·R²; `None`: the fewest that reach [`AUTO_PLANES_NODE_PSNR_DB`].
    pub planes: Option<usize>,
    /// Octahedral grid resolution R, 2 to [`MAX_RESOLUTION`].
    pub resolution: usize,
    /// JPEG quality of the planes, 1–100.
    pub quality: u8,
    /// Pixels sampled for the PCA: 0 (all), or
    /// [`crate::precompute::basis::MIN_SAMPLE_PIXELS`] or more.
    pub sample_pixels: usize,
    /// How each picture (plane, normals) is stored.
    pub layout: RelightLayout,
    /// Bytes the export may hold besides the model (a band's relighter and
    /// a span of its pixels, relit and encoded at a time, within it): at least
    /// [`crate::input::dataset::MIN_MEMORY_MIB`] MiB.
    pub memory_budget: usize,
    /// Every pixel's coefficients are projected from the grid's nodes taken
    /// every `node_stride`-th a side (and the last, [`projection_nodes`]),
    /// 1 to [`MAX_NODE_STRIDE`]: 1 is the least-squares fit to all R²
    /// nodes; above 1 a linear map fitted on the sampled pixels predicts
    /// those coefficients from fewer nodes, and each pixel is relit under
    /// those alone (the relighting and projection of every pixel, most of
    /// an export's time, fall with the nodes). `None`: chosen by the data
    /// ([`NODE_STRIDE_LOSS`]).
    pub node_stride: Option<usize>,
}

/// Default [`RelightOptions::memory_budget`]: 1 GiB.
pub const DEFAULT_MEMORY_BUDGET: usize = 1 << 30;

/// Without [`RelightOptions::node_stride`], the largest stride is taken
/// whose prediction, fitted on the even sampled pixels, adds at most this
/// share to the basis' own mean squared error at the nodes on the odd ones
/// (0.6 dB of the nodes' PSNR at most; the relit pictures, which also
/// lose the bilinear mix and the JPEGs, lose less). Measured on the 64×48
/// specular spheres model (48 planes; `tests/suite/export_relight.rs`,
/// 8-bit PSNR against `relight --light` at six lights, mean): stride 2
/// adds 0.094 and relights at 38.42 against 38.39 dB at every node, 3 adds
/// 0.305 and loses 0.18 dB, 4 adds 0.664 and loses 1.37 dB; on the relief
/// coin under a 49-light JPEG dome stride 4 adds 0.036 and relights at
/// 40.77 against 40.71 dB.
pub const NODE_STRIDE_LOSS: f64 = 0.15;
/// The largest [`RelightOptions::node_stride`]: at 4 the default grid's
/// 625 nodes come down to 49.
pub const MAX_NODE_STRIDE: usize = 4;

/// The grid nodes (index x + y·R) every pixel is projected from at
/// `stride`: columns and rows 0, stride, 2·stride, … and R − 1 (the grid's
/// edge is the horizon, which nothing else predicts), in raster order; at
/// stride 1 every node.
pub fn projection_nodes(resolution: usize, stride: usize) -> Vec<usize> {
    let stride = stride.max(1);
    let mut axis: Vec<usize> = (0..resolution).step_by(stride).collect();
    if axis.last() != Some(&(resolution.saturating_sub(1))) && resolution > 0 {
        axis.push(resolution - 1);
    }
    axis.iter()
        .flat_map(|&y| axis.iter().map(move |&x| x + y * resolution))
        .collect()
}

/// How [`export_relight`] stores each picture of the folder (the plane
/// JPEGs and `normals.jpg`); `info.json` is the same in both.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum RelightLayout {
    /// One JPEG a picture, `plane_j.jpg` (OpenLIME's layout `image`).
    #[default]
    Image,
    /// A Deep Zoom pyramid a picture, for big images (OpenLIME's layout
    /// `deepzoom`): `plane_j.dzi` and `plane_j_files/L/C_R.jpg`, tiles of
    /// [`DEEPZOOM_TILE`] pixels with [`DEEPZOOM_OVERLAP`] pixel of overlap;
    /// level L = 0 is the largest that fits one tile (OpenLIME's numbering:
    /// the last level is the image itself), each level half the next
    /// (rounded up, 2×2 means), tile C, R column C and row R.
    DeepZoom,
}

/// Tile side of [`RelightLayout::DeepZoom`] (what relight's
/// `relight-deepzoom` and OpenLIME use).
pub const DEEPZOOM_TILE: usize = 256;
/// Pixels each Deep Zoom tile repeats of its neighbours on each side.
pub const DEEPZOOM_OVERLAP: usize = 1;

impl Default for RelightOptions {
    fn default() -> Self {
        RelightOptions {
            planes: None,
            resolution: DEFAULT_RESOLUTION,
            quality: DEFAULT_QUALITY,
            sample_pixels: DEFAULT_SAMPLE_PIXELS,
            layout: RelightLayout::Image,
            memory_budget: DEFAULT_MEMORY_BUDGET,
            node_stride: None,
        }
    }
}

impl RelightOptions {
    /// Checks the options; errors name the parameter.
    pub fn check(&self) -> Result<()> {
        let r = self.resolution;
        if !(2..=MAX_RESOLUTION).contains(&r) {
            return Err(Error::parameter(
                "resolution",
                r,
                format!("the octahedral light grid needs 2 to {MAX_RESOLUTION} nodes a side"),
            ));
        }
        let max = max_planes(r);
        if let Some(planes) = self.planes
            && (planes == 0 || planes % 3 != 0 || planes > max)
        {
            return Err(Error::parameter(
                "planes",
                planes,
                format!(
                    "give a multiple of 3 from 3 to {max} (three planes a JPEG; at most \
                     {MAX_PLANES} and at most 3·resolution² = {})",
                    3 * r * r
                ),
            ));
        }
        if !(1..=100).contains(&self.quality) {
            return Err(Error::parameter(
                "quality",
                self.quality,
                "JPEG quality is 1 to 100",
            ));
        }
        // A sample of a few pixels gives a basis of their functions alone
        // (2 pixels: a folder of energy 0): at least 256, which also
        // exceeds the most planes (a centred PCA of n pixels has n − 1).
        crate::precompute::basis::check_sample_pixels("sample_pixels", self.sample_pixels)?;
        if let Some(stride) = self.node_stride
            && !(1..=MAX_NODE_STRIDE).contains(&stride)
        {
            return Err(Error::parameter(
                "node_stride",
                stride,
                format!(
                    "give 1 (every node of the grid) to {MAX_NODE_STRIDE} (every \
                     {MAX_NODE_STRIDE}th a side)"
                ),
            ));
        }
        let least = crate::input::dataset::MIN_MEMORY_MIB << 20;
        if self.memory_budget < least {
            return Err(Error::parameter(
                "memory",
                self.memory_budget,
                format!("give a budget of at least {least} bytes"),
            ));
        }
        Ok(())
    }
}

/// The most planes a grid of `resolution` nodes a side carries.
fn max_planes(resolution: usize) -> usize {
    MAX_PLANES.min(3 * resolution * resolution) / 3 * 3
}

/// The fewest planes (a multiple of 3, at most `max`) whose PCA leaves a
/// mean squared error per value of at most that of `target_db` on 0–255,
/// from the eigenvalues (falling; their `total`) of vectors of `dim`
/// values; `max` if none does. With it, the PSNR that many planes reach.
fn planes_for_psnr(
    eigenvalues: &[f64],
    total: f64,
    dim: usize,
    max: usize,
    target_db: f64,
) -> (usize, f64) {
    let psnr = |kept: usize| {
        let rest = (total - eigenvalues[..kept].iter().map(|v| v.max(0.0)).sum::<f64>()).max(0.0);
        let mse = rest / dim as f64;
        if mse > 0.0 {
            10.0 * (255.0f64 * 255.0 / mse).log10()
        } else {
            f64::INFINITY
        }
    };
    let mut planes = 3;
    while planes < max && psnr(planes.min(eigenvalues.len())) < target_db {
        planes += 3;
    }
    (planes, psnr(planes.min(eigenvalues.len())))
}

/// The direction of octahedral node (x, y) of a grid of `resolution` a side
/// (relight's `fromOcta`), a unit vector with z ≥ 0.
pub fn octa_direction(x: usize, y: usize, resolution: usize) -> [f64; 3] {
    let r1 = (resolution - 1) as f64;
    let ox = 2.0 * x as f64 / r1 - 1.0;
    let oy = 2.0 * y as f64 / r1 - 1.0;
    let a = (ox - oy) / 2.0;
    let b = (ox + oy) / 2.0;
    let z = (1.0 - a.abs() - b.abs()).max(0.0);
    let n = (a * a + b * b + z * z).sqrt();
    [a / n, b / n, z / n]
}

/// The four nodes (index x + y·R) and bilinear weights that mix the basis
/// for light direction `l` (relight's `lightWeightsBilinear`, OpenLIME's
/// `BLN.lightWeights`). `l` need not be normalised; z < 0 is read as
/// its mirror above the horizon, as the formula does (|lz|).
pub fn octa_weights(l: [f64; 3], resolution: usize) -> [(usize, f64); 4] {
    let r1 = resolution as f64 - 1.0;
    let s = l[0].abs() + l[1].abs() + l[2].abs();
    let (u, v) = if s > 0.0 {
        ((l[0] + l[1]) / s, (l[1] - l[0]) / s)
    } else {
        (0.0, 0.0)
    };
    let x = (u + 1.0) / 2.0 * r1;
    let y = (v + 1.0) / 2.0 * r1;
    let top = resolution as i64 - 2;
    let sx = (x.floor() as i64).clamp(0, top) as usize;
    let sy = (y.floor() as i64).clamp(0, top) as usize;
    let dx = x - sx as f64;
    let dy = y - sy as f64;
    let at = |x: usize, y: usize| x + y * resolution;
    [
        (at(sx, sy), (1.0 - dx) * (1.0 - dy)),
        (at(sx + 1, sy), dx * (1.0 - dy)),
        (at(sx, sy + 1), (1.0 - dx) * dy),
        (at(sx + 1, sy + 1), dx * dy),
    ]
}

/// Per-plane dequantisation of `info.json`'s material.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RelightMaterial {
    /// Per plane: the eigenvector entries e were stored as 127 + range·e.
    #[serde(default)]
    pub range: Vec<f64>,
    /// Per plane: coefficient = 255·(byte/255 − bias)·scale.
    pub scale: Vec<f64>,
    /// Per plane, see `scale`.
    pub bias: Vec<f64>,
}

/// `info.json` of a relight folder (the fields this crate writes and reads).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RelightInfo {
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Plane image format (`jpg`).
    pub format: String,
    /// Basis type: `bilinear` here (relight also knows ptm, hsh, sh, rbf).
    #[serde(rename = "type")]
    pub kind: String,
    /// Octahedral grid resolution R (bilinear).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resolution: Option<usize>,
    /// Colour space: `mrgb` here.
    pub colorspace: String,
    /// Light directions, flat x, y, z (here the grid's node directions).
    #[serde(default)]
    pub lights: Vec<f64>,
    /// Coefficient planes.
    pub nplanes: usize,
    /// JPEG quality of the planes.
    #[serde(default)]
    pub quality: u32,
    /// The basis bytes, (nplanes + 1)·R²·3.
    #[serde(default)]
    pub basis: Vec<u8>,
    /// One material (relight's segmented multi-material files are not written).
    pub materials: Vec<RelightMaterial>,
}

/// What [`export_relight`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct RelightSummary {
    /// Files written, with their sizes in bytes.
    pub files: Vec<(PathBuf, u64)>,
    /// Coefficient planes.
    pub planes: usize,
    /// Grid resolution.
    pub resolution: usize,
    /// Fraction of the sampled functions' variance the planes keep.
    pub energy: f64,
    /// PSNR (dB, display values 0–255) at which the planes reproduce the
    /// sampled pixels' node values, before bytes and JPEG: an estimate of
    /// what the format keeps (relit values lose the bilinear mix besides).
    pub node_psnr_db: f64,
    /// Pixels that went into the PCA.
    pub sampled_pixels: usize,
    /// Grid nodes every pixel was relit under and projected from
    /// ([`RelightOptions::node_stride`]).
    pub projection_nodes: usize,
    /// Their stride ([`projection_nodes`]).
    pub node_stride: usize,
    /// Each stride above 1 tried, largest first, with what its prediction
    /// adds, on the sampled pixels held out from its fit, to the basis' own
    /// mean squared error at the nodes (as a share of it;
    /// [`NODE_STRIDE_LOSS`] the most `auto` takes).
    pub node_stride_errors: Vec<(usize, f64)>,
}

impl RelightSummary {
    /// Bytes written in all.
    pub fn bytes(&self) -> u64 {
        self.files.iter().map(|f| f.1).sum()
    }
}

/// Node images relit at once (one pass over the model's coefficients), and
/// the depth of the projection's matrix products (3 values a node): on a
/// 3 Mpx model the ranges pass took 11.8 s at 8 and 10.4 s at 32 (64: the
/// same as 32, for twice the images held).
const NODE_BATCH: usize = 32;

/// Pixels a parallel task of an export's per-pixel loops takes.
const PIXELS_A_TASK: usize = 1024;

/// Steps of [`Display`]'s table over 0–1.
const DISPLAY_STEPS: usize = 4096;

/// The display value (0–255, unrounded) of a linear relit value, as the PNG
/// of a relight with exposure 0 and clamp holds it, for `model`: the
/// encoding tabulated at 4,097 points and interpolated linearly (within
/// 0.006 of a code step of the exact sRGB curve), because an export encodes
/// every pixel under every node (R² = 576 times) and `powf` was a tenth of
/// its time.
struct Display {
    table: Vec<f32>,
}

impl Display {
    fn new(model: &Model) -> Display {
        let opts = WriteOptions {
            exposure_ev: 0.0,
            tonemap: ToneMap::Clamp,
            encoding: model.info.input_encoding,
        };
        Display {
            table: (0..=DISPLAY_STEPS)
                .map(|i| display_value(i as f32 / DISPLAY_STEPS as f32, &opts) * 255.0)
                .collect(),
        }
    }

    /// Display value 0–255 of linear `v` (NaN as 0, clamped to 0–1 first).
    #[inline]
    fn of(&self, v: f32) -> f32 {
        let x = if v > 0.0 { v.min(1.0) } else { 0.0 } * DISPLAY_STEPS as f32;
        let i = (x as usize).min(DISPLAY_STEPS - 1);
        let f = x - i as f32;
        self.table[i] * (1.0 - f) + self.table[i + 1] * f
    }

    /// [`Display::of`] of each of `src` into `dst` (as long), minus
    /// `minus[j % 3]`: eight at a time by AVX2 gathers where the CPU has
    /// them (the table look-ups were most of an export's projection),
    /// the same operations in the same order, so the same values.
    fn of_slice(&self, src: &[f32], minus: [f32; 3], dst: &mut [f32]) {
        assert_eq!(src.len(), dst.len());
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2.
            unsafe { self.of_slice_avx2(src, minus, dst) };
            return;
        }
        for (j, (d, &v)) in dst.iter_mut().zip(src).enumerate() {
            *d = self.of(v) - minus[j % 3];
        }
    }

    /// [`Display::of_slice`] on AVX2.
    ///
    /// # Safety
    /// The CPU has AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn of_slice_avx2(&self, src: &[f32], minus: [f32; 3], dst: &mut [f32]) {
        use std::arch::x86_64::*;
        // Eight values of 24 (three groups) start with the same channel:
        // the mean's pattern a group repeats every three groups.
        let pattern: [[f32; 8]; 3] =
            std::array::from_fn(|g| std::array::from_fn(|l| minus[(g * 8 + l) % 3]));
        let table = self.table.as_ptr();
        let (zero, one) = (_mm256_setzero_ps(), _mm256_set1_ps(1.0));
        let steps = _mm256_set1_ps(DISPLAY_STEPS as f32);
        let top = _mm256_set1_epi32(DISPLAY_STEPS as i32 - 1);
        let n8 = src.len() / 8 * 8;
        for (g, at) in (0..n8).step_by(8).enumerate() {
            // SAFETY: at + 8 ≤ len; the indices are 0..=DISPLAY_STEPS - 1
            // (and + 1), within the table of DISPLAY_STEPS + 1 entries.
            unsafe {
                let v = _mm256_loadu_ps(src.as_ptr().add(at));
                // max(v, 0) is 0 for NaN (the second operand), as `of`.
                let x = _mm256_mul_ps(_mm256_min_ps(_mm256_max_ps(v, zero), one), steps);
                let i = _mm256_min_epi32(_mm256_cvttps_epi32(x), top);
                let f = _mm256_sub_ps(x, _mm256_cvtepi32_ps(i));
                let t0 = _mm256_i32gather_ps::<4>(table, i);
                let t1 = _mm256_i32gather_ps::<4>(table.add(1), i);
                let y = _mm256_add_ps(
                    _mm256_mul_ps(t0, _mm256_sub_ps(one, f)),
                    _mm256_mul_ps(t1, f),
                );
                let m = _mm256_loadu_ps(pattern[g % 3].as_ptr());
                _mm256_storeu_ps(dst.as_mut_ptr().add(at), _mm256_sub_ps(y, m));
            }
        }
        for j in n8..src.len() {
            dst[j] = self.of(src[j]) - minus[j % 3];
        }
    }
}

/// The eigen-numbers of a unit distant light from each of `dirs`: held
/// when all of them take at most `cap` bytes, else made again at each use
/// (an aligned model's numbers grow with its slots).
struct LightNumbers<'a> {
    relighter: &'a Relighter,
    grid: &'a crate::model::grid::HemisphereGrid,
    dirs: Vec<[f64; 3]>,
    held: Vec<EigenNumbers>,
}

impl<'a> LightNumbers<'a> {
    fn new(
        relighter: &'a Relighter,
        grid: &'a crate::model::grid::HemisphereGrid,
        dirs: Vec<[f64; 3]>,
        cap: usize,
    ) -> Result<LightNumbers<'a>> {
        let mut n = LightNumbers {
            relighter,
            grid,
            dirs,
            held: Vec::new(),
        };
        if let Some(&d) = n.dirs.first() {
            let one = n.make(d)?;
            if one.bytes().saturating_mul(n.dirs.len()) <= cap {
                n.held.push(one);
                for j in 1..n.dirs.len() {
                    let e = n.make(n.dirs[j])?;
                    n.held.push(e);
                }
            }
        }
        Ok(n)
    }

    fn make(&self, d: [f64; 3]) -> Result<EigenNumbers> {
        let mut light = LightMap::zero(self.grid.len());
        light.add_directional(self.grid, d, [1.0; 3], 0.0);
        self.relighter
            .eigen_numbers(&light, self.relighter.components())
    }

    /// The numbers of directions `js`.
    fn get(&self, js: std::ops::Range<usize>) -> Result<std::borrow::Cow<'_, [EigenNumbers]>> {
        if self.held.is_empty() {
            let made: Result<Vec<EigenNumbers>> = js.map(|j| self.make(self.dirs[j])).collect();
            Ok(std::borrow::Cow::Owned(made?))
        } else {
            Ok(std::borrow::Cow::Borrowed(&self.held[js]))
        }
    }

    /// Relights the pixels `span` under directions `js` into `bufs` (one
    /// each, at least `span.len()` × 3 values).
    fn render(
        &self,
        js: std::ops::Range<usize>,
        span: std::ops::Range<usize>,
        bufs: &mut [Vec<f32>],
    ) -> Result<()> {
        let es = self.get(js)?;
        let n = span.len() * 3;
        let mut outs: Vec<&mut [f32]> = bufs[..es.len()].iter_mut().map(|b| &mut b[..n]).collect();
        self.relighter.render_span_into(&es, span, &mut outs)?;
        Ok(())
    }
}

/// `normals.jpg`'s bytes for the pixels `span`: photometric stereo
/// ([`crate::precompute::normals::estimate`]'s fit, its default options,
/// which fit each pixel alone) on the model relit under the [`NORMAL_LIGHTS`]
/// dome (`lights`), as RGB bytes of (n + 1)/2 per channel.
fn normals_span(
    lights: &LightNumbers<'_>,
    span: std::ops::Range<usize>,
    bufs: &mut [Vec<f32>],
) -> Result<Vec<u8>> {
    use crate::precompute::normals::{NormalOptions, estimate_pixels, normal_picture};
    let m = lights.dirs.len();
    lights.render(0..m, span.clone(), bufs)?;
    let n = span.len();
    // Negative relit values clamped to 0, as a dataset's bands are.
    for b in &mut bufs[..m] {
        b[..n * 3].iter_mut().for_each(|v| *v = v.max(0.0));
    }
    let images: Vec<&[f32]> = bufs[..m].iter().map(|b| &b[..n * 3]).collect();
    // The dome is NORMAL_LIGHTS', spread over the sky.
    let map = estimate_pixels(&lights.dirs, &images, &NormalOptions::default())?;
    let picture = normal_picture(n, 1, &map.normals, false);
    // Rounded (the cast saturates: below 0 is 0, NaN 0).
    Ok(picture
        .pixels
        .iter()
        .map(|v| (v * 255.0 + 0.5) as u8)
        .collect())
}

/// A quantised shared basis.
struct Basis {
    /// (nplanes + 1)·ndim·3 bytes.
    bytes: Vec<u8>,
    /// Per plane 127/max|e|.
    range: Vec<f64>,
    /// The decoded mean, ndim·3.
    mean: Vec<f64>,
    /// The decoded eigenvectors, nplanes × ndim·3.
    vectors: Vec<Vec<f64>>,
}

fn quantise_basis(mean: &[f64], components: &[Vec<f64>]) -> Basis {
    let mut bytes: Vec<u8> = mean
        .iter()
        .map(|&m| m.round().clamp(0.0, 255.0) as u8)
        .collect();
    let dmean = bytes.iter().map(|&b| b as f64).collect();
    let mut range = Vec::with_capacity(components.len());
    let mut vectors = Vec::with_capacity(components.len());
    for e in components {
        let big = e.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        let r = if big > 0.0 { 127.0 / big } else { 1.0 };
        let q: Vec<u8> = e
            .iter()
            .map(|&v| (127.0 + r * v).round().clamp(0.0, 255.0) as u8)
            .collect();
        vectors.push(q.iter().map(|&b| (b as f64 - 127.0) / r).collect());
        bytes.extend_from_slice(&q);
        range.push(r);
    }
    Basis {
        bytes,
        range,
        mean: dmean,
        vectors,
    }
}

/// Evenly spread pixel indices, `count` of `n` (all when count is 0 or ≥ n).
fn sample_indices(n: usize, count: usize) -> Vec<usize> {
    if count == 0 || count >= n {
        return (0..n).collect();
    }
    (0..count).map(|i| i * n / count).collect()
}

/// Bytes an export holds a pixel of a span, at most `planes` planes: the
/// node images of a batch (f32 RGB), the coefficient sums, each picture's
/// bytes (queued twice for its writer) and the normals' relit images and
/// fit.
fn span_bytes_a_pixel(planes: usize, normal_lights: usize) -> usize {
    NODE_BATCH * 12 + planes * 4 + (planes + 3) * 3 + normal_lights * 24 + 64
}

/// Pixels of each span of an image of `npx` pixels relit at once within
/// `budget` bytes: whole kernel tiles of `unit` pixels, at least one.
fn span_pixels(npx: usize, unit: usize, budget: usize, per_pixel: usize) -> usize {
    let fit = budget / per_pixel.max(1) / unit.max(1) * unit.max(1);
    fit.max(unit.max(1)).min(npx.next_multiple_of(unit.max(1)))
}

/// The coefficients of the pixels `span`, `span.len()`·planes values into
/// `proj`: c = (ÊᵀÊ)⁻¹ Êᵀ (f − m̂), f each node's display values, as
/// (f − m̂)ᵀ·W with W = Ê (ÊᵀÊ)⁻¹ ([`PlaneFit::weights`]): a batch of nodes
/// at a time, each task's pixels' residuals a matrix multiplied by the
/// batch's rows of W (a matrix product, not a loop over planes: a fourth
/// of the time of the loop it replaced, which was the export's largest).
/// A pixel's sums do not depend on the span it is in.
fn project_span(
    nodes: &LightNumbers<'_>,
    span: std::ops::Range<usize>,
    fit: &PlaneFit,
    display: &Display,
    imgs: &mut [Vec<f32>],
    proj: &mut [f32],
    progress: &dyn Progress,
) -> Result<()> {
    let np = fit.planes;
    let n = span.len();
    let proj = &mut proj[..n * np];
    for c in proj.chunks_exact_mut(np) {
        c.copy_from_slice(&fit.offset);
    }
    let ndim = nodes.dirs.len();
    for j0 in (0..ndim).step_by(imgs.len()) {
        progress.checkpoint()?;
        let js = j0..(j0 + imgs.len()).min(ndim);
        nodes.render(js.clone(), span.clone(), imgs)?;
        let w = &fit.weights[j0 * 3 * np..js.end * 3 * np];
        let m = &fit.mean[j0 * 3..js.end * 3];
        let imgs = &imgs[..js.len()];
        let nb = js.len();
        proj.par_chunks_mut(np * PIXELS_A_TASK)
            .enumerate()
            .for_each_init(Vec::new, |d: &mut Vec<f32>, (t, cs)| {
                let px0 = t * PIXELS_A_TASK;
                let rows = cs.len() / np;
                // The residuals, [node][pixel·3 + k] of the batch.
                d.resize(nb * rows * 3, 0.0);
                for (b, (img, r)) in imgs.iter().zip(d.chunks_exact_mut(rows * 3)).enumerate() {
                    let mb = [0, 1, 2].map(|k| m[b * 3 + k]);
                    display.of_slice(&img[px0 * 3..(px0 + rows) * 3], mb, r);
                }
                // A channel at a time, so that the residuals are a matrix
                // as they lie (no copy): A_k (rows × nb) at d[b·rows·3 +
                // i·3 + k], B_k (nb × np) the batch's rows of W for
                // channel k, C = cs (rows × np, row-major).
                for k in 0..3 {
                    // SAFETY: the strides stay within d (nb·rows·3 values),
                    // w (nb·3·np) and cs (rows·np); C aliases neither.
                    unsafe {
                        matrixmultiply::sgemm(
                            rows,
                            nb,
                            np,
                            1.0,
                            d.as_ptr().add(k),
                            3,
                            (rows * 3) as isize,
                            w.as_ptr().add(k * np),
                            (3 * np) as isize,
                            1,
                            1.0,
                            cs.as_mut_ptr(),
                            np as isize,
                            1,
                        );
                    }
                }
            });
        progress.advance((js.len() * n) as u64);
    }
    Ok(())
}

/// Writes the relight folder of `model` into the (new, empty) folder
/// `dir`, a band of rows and a span of pixels at a time (memory within
/// `opts.memory_budget` besides the model; spans of at most `most_span`
/// pixels, rounded up to whole kernel tiles, in bands of at most
/// `most_rows` rows; the coefficient sums between the passes where `store`
/// allows); what it holds. Three passes: the
/// sampled pixels' node values (for the shared basis), every plane's
/// range, then the pictures.
fn write_relight(
    model: Model,
    dir: &Path,
    opts: &RelightOptions,
    progress: &dyn Progress,
    (most_span, most_rows): (usize, usize),
    store: SumsStore,
) -> Result<RelightSummary> {
    opts.check()?;
    let (w, h) = (model.info.width, model.info.height);
    let sample = sample_indices(w * h, opts.sample_pixels);
    if sample.is_empty() {
        return Err(Error::Invalid("the model has no pixels to export".into()));
    }
    let grid = model.grid()?;
    let export = Export::new(&model, &grid, opts, (most_span, most_rows))?;
    // The sampled pixels are relit alone, as a model of them only.
    let rows = {
        let sampled = crate::synthesis::relight::picked_model(&model, &sample)?;
        let relighter = Relighter::new(&sampled)?;
        drop(sampled);
        export.sample_node_values(&relighter, progress)?
    };
    let fit = fit_planes(rows, export.node_dirs.len(), opts)?;
    let mut sums = export.coefficient_sums(fit.planes, store);
    let (scale, bias) = export.plane_ranges(&fit, &mut sums, progress)?;
    let (plane_files, normal_files) =
        export.write_pictures(dir, opts, &fit, &mut sums, (&scale, &bias), progress)?;

    let info = RelightInfo {
        width: w,
        height: h,
        format: "jpg".into(),
        kind: "bilinear".into(),
        resolution: Some(opts.resolution),
        colorspace: "mrgb".into(),
        lights: export
            .node_dirs
            .iter()
            .flat_map(|d| d.iter().map(|v| (v * 1000.0).round() / 1000.0))
            .collect(),
        nplanes: fit.planes,
        quality: opts.quality as u32,
        basis: fit.basis.bytes.clone(),
        materials: vec![RelightMaterial {
            range: fit.basis.range.clone(),
            scale,
            bias,
        }],
    };
    // Compact: pretty-printing puts each of the basis' bytes on a line of
    // its own (4× the size of the file for a browser to fetch).
    let json = serde_json::to_vec(&info)
        .map_err(|e| Error::Invalid(format!("cannot write info.json: {e}")))?;
    crate::atomic::write_bytes_atomic(&dir.join("info.json"), &json)?;
    crate::atomic::write_bytes_atomic(&dir.join("materials.bin"), &fit.basis.bytes)?;
    let mut files = vec![(PathBuf::from("info.json"), json.len() as u64)];
    for (name, bytes) in plane_files.into_iter().flatten() {
        files.push((PathBuf::from(name), bytes));
    }
    files.push((PathBuf::from("materials.bin"), fit.basis.bytes.len() as u64));
    for (name, bytes) in normal_files {
        files.push((PathBuf::from(name), bytes));
    }
    Ok(RelightSummary {
        files,
        planes: fit.planes,
        resolution: opts.resolution,
        energy: fit.energy,
        node_psnr_db: fit.node_psnr_db,
        sampled_pixels: sample.len(),
        projection_nodes: fit.nodes.len(),
        node_stride: fit.node_stride,
        node_stride_errors: fit.node_stride_errors.clone(),
    })
}

/// What an export relights with: the model, cut into bands of rows each
/// relit by a relighter of its own (so the kernel's layout of the codes
/// is a band's, not the image's), the grid's nodes and the normals' dome,
/// the display encoding, and the budget the spans are cut within.
struct Export<'a> {
    model: &'a Model,
    grid: &'a crate::model::grid::HemisphereGrid,
    npx: usize,
    display: Display,
    /// The octahedral grid's R² node directions.
    node_dirs: Vec<[f64; 3]>,
    /// The [`NORMAL_LIGHTS`] directions `normals.jpg` is estimated under.
    normal_dirs: Vec<[f64; 3]>,
    budget: usize,
    most_span: usize,
    /// Rows of each band.
    band_rows: usize,
}

/// One band of rows of the image and its relighter's numbers.
struct Band<'a> {
    /// The band's first pixel in the image.
    first: usize,
    npx: usize,
    /// Pixels of one kernel tile of its relighter (spans are whole tiles).
    unit: usize,
    nodes: LightNumbers<'a>,
    /// The normals' dome (no directions in pass 2, which needs none).
    normal_lights: LightNumbers<'a>,
    /// Bytes of the relighter's codes and the numbers held.
    held_bytes: usize,
}

/// A shared basis fitted to the sampled pixels' node values, quantised as
/// the format stores it.
struct PlaneFit {
    basis: Basis,
    /// The grid nodes each pixel is relit under and projected from
    /// ([`projection_nodes`]; every node at stride 1).
    nodes: Vec<usize>,
    /// The projection, [i·3 + k][plane] for the i-th of `nodes`: a pixel's
    /// coefficients are (f − m)ᵀ·W + `offset`, f its display values at
    /// `nodes`. At every node W = Ê (ÊᵀÊ)⁻¹ of the decoded basis Ê (fitted
    /// against what a viewer decodes) and the offset 0; at fewer nodes the
    /// least-squares prediction of those coefficients from the sampled
    /// pixels' values at `nodes` ([`fewer_nodes_projection`]).
    weights: Vec<f32>,
    /// m: the decoded mean m̂ at `nodes`, i·3 + k.
    mean: Vec<f32>,
    /// Added to each pixel's coefficients, a value a plane.
    offset: Vec<f32>,
    /// The stride of `nodes` ([`RelightOptions::node_stride`]).
    node_stride: usize,
    /// [`RelightSummary::node_stride_errors`].
    node_stride_errors: Vec<(usize, f64)>,
    planes: usize,
    node_psnr_db: f64,
    energy: f64,
}

/// Where the coefficient sums of pass 2 wait for pass 3.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SumsStore {
    /// In memory where every pixel's take at most half the budget, else in
    /// a temporary file (the default).
    Kept,
    /// In a temporary file (for the tests).
    #[cfg_attr(not(test), allow(dead_code))]
    Spilled,
    /// Nowhere: made again (for the tests).
    #[cfg_attr(not(test), allow(dead_code))]
    MadeAgain,
}

/// The buffers of passes 2 and 3: node images, and the coefficient sums of
/// one span, or of every pixel when `keep` (then pass 3 does not make them
/// again). Sums that are not kept are written to `spill` as pass 2 makes
/// them and read back by pass 3: relighting and projecting every pixel
/// again cost as much as pass 2 (an 80 Mpx image's sums are 7.7 GB at 24
/// planes). Pixels not in the file (none made, or a write failed: a full
/// disk) are made again.
struct CoefficientSums {
    keep: bool,
    planes: usize,
    imgs: Vec<Vec<f32>>,
    proj: Vec<f32>,
    spill: Option<std::fs::File>,
    /// Pixels whose sums are in `spill`, the first ones.
    spilled: usize,
    /// A write to `spill` failed: nothing more is written to it.
    spill_full: bool,
}

impl CoefficientSums {
    /// Where the sums of the image's pixels `span` are in `proj`, grown to
    /// hold them.
    fn at(&mut self, span: &std::ops::Range<usize>) -> std::ops::Range<usize> {
        let at = if self.keep {
            span.start * self.planes..span.end * self.planes
        } else {
            0..span.len() * self.planes
        };
        if self.proj.len() < at.end {
            self.proj.resize(at.end, 0.0);
        }
        at
    }

    /// The node images, `count` of at least `n` pixels.
    fn images(&mut self, count: usize, n: usize) -> &mut [Vec<f32>] {
        if self.imgs.len() < count {
            self.imgs.resize(count, Vec::new());
        }
        for img in &mut self.imgs[..count] {
            if img.len() < n * 3 {
                img.resize(n * 3, 0.0);
            }
        }
        &mut self.imgs[..count]
    }
}

/// The fewest rows of a band of a model whose codes are in memory (its
/// bands take a quarter of the budget in codes).
const MIN_BAND_ROWS: usize = 64;

impl<'a> Export<'a> {
    fn new(
        model: &'a Model,
        grid: &'a crate::model::grid::HemisphereGrid,
        opts: &RelightOptions,
        (most_span, most_rows): (usize, usize),
    ) -> Result<Export<'a>> {
        let res = opts.resolution;
        let node_dirs: Vec<[f64; 3]> = (0..res * res)
            .map(|i| octa_direction(i % res, i / res, res))
            .collect();
        let normal_dirs = crate::input::dome::ring_directions(NORMAL_LIGHTS)?;
        let (w, h) = (model.info.width, model.info.height);
        let budget = opts.memory_budget;
        // A model read with its planes left coded is cut where its rows of
        // plane tiles end (each decoded once a pass); else into bands
        // whose codes take a quarter of the budget.
        let band_rows = match model.planes_left_coded() {
            Some(coded) => coded.tile.max(1),
            None => (budget / 4 / (w * model.coefficients_per_pixel()).max(1)).max(MIN_BAND_ROWS),
        }
        .min(most_rows)
        .clamp(1, h.max(1));
        Ok(Export {
            model,
            grid,
            npx: w * h,
            display: Display::new(model),
            node_dirs,
            normal_dirs,
            budget,
            most_span,
            band_rows,
        })
    }

    /// Calls `each` with every band of rows in turn, its relighter made
    /// and dropped around the call (the relighter of the whole image is
    /// never made: its codes alone are 3.1 GB at 80 Mpx); the numbers of
    /// the normals' dome made only with `normals` (pass 3).
    fn for_each_band(
        &self,
        nodes: &[[f64; 3]],
        normals: bool,
        mut each: impl FnMut(&Band<'_>) -> Result<()>,
    ) -> Result<()> {
        let w = self.model.info.width;
        let h = self.model.info.height;
        let mut rows = crate::synthesis::relight::ModelRows::new(self.model);
        for y0 in (0..h).step_by(self.band_rows) {
            let band_model = rows.rows(y0..(y0 + self.band_rows).min(h))?;
            let relighter = Relighter::new(&band_model)?;
            drop(band_model);
            let nodes = LightNumbers::new(&relighter, self.grid, nodes.to_vec(), self.budget / 4)?;
            let normal_dirs = if normals {
                self.normal_dirs.clone()
            } else {
                Vec::new()
            };
            let normal_lights =
                LightNumbers::new(&relighter, self.grid, normal_dirs, self.budget / 16)?;
            let held: usize = nodes
                .held
                .iter()
                .chain(&normal_lights.held)
                .map(EigenNumbers::bytes)
                .sum();
            let band = Band {
                first: y0 * w,
                npx: relighter.width() * relighter.height(),
                unit: relighter.span_unit(),
                held_bytes: held + relighter.kernel_bytes(),
                nodes,
                normal_lights,
            };
            each(&band)?;
        }
        Ok(())
    }

    /// The directions of the nodes `fit` projects every pixel from.
    fn projection_dirs(&self, fit: &PlaneFit) -> Vec<[f64; 3]> {
        fit.nodes.iter().map(|&i| self.node_dirs[i]).collect()
    }

    /// `npx` pixels cut into spans of whole kernel tiles of `unit` that
    /// take at most `work` bytes at `per_pixel` bytes a pixel.
    fn spans_of(
        &self,
        npx: usize,
        unit: usize,
        work: usize,
        per_pixel: usize,
    ) -> Vec<std::ops::Range<usize>> {
        let span_px = span_pixels(
            npx,
            unit,
            work.min(self.most_span.saturating_mul(per_pixel)),
            per_pixel,
        );
        (0..npx)
            .step_by(span_px)
            .map(|s| s..(s + span_px).min(npx))
            .collect()
    }

    /// The spans of `band` (its own pixel indices) within the budget of
    /// passes 2 and 3.
    fn band_spans(&self, band: &Band<'_>, sums: &CoefficientSums) -> Vec<std::ops::Range<usize>> {
        let work = if sums.keep {
            self.budget / 2
        } else {
            self.budget
        };
        self.spans_of(
            band.npx,
            band.unit,
            work.saturating_sub(band.held_bytes),
            span_bytes_a_pixel(sums.planes, self.normal_dirs.len()),
        )
    }

    /// Pass 1: the sampled pixels' display values under every node,
    /// [sample][node·3 + k], span by span of `relighter`, the sampled
    /// pixels' own.
    fn sample_node_values(
        &self,
        relighter: &Relighter,
        progress: &dyn Progress,
    ) -> Result<Vec<f32>> {
        let ndim = self.node_dirs.len();
        let dim = 3 * ndim;
        let sampled = relighter.width() * relighter.height();
        let nodes = LightNumbers::new(
            relighter,
            self.grid,
            self.node_dirs.clone(),
            self.budget / 16,
        )?;
        let held: usize = nodes.held.iter().map(EigenNumbers::bytes).sum();
        // Sampling holds a batch of node images a pixel, besides the sampled
        // pixels' functions (4·3·R² bytes each).
        let sample_bytes = sampled * dim * std::mem::size_of::<f32>();
        let spans = self.spans_of(
            sampled,
            relighter.span_unit(),
            self.budget.saturating_sub(sample_bytes + held),
            NODE_BATCH * 12 + 16,
        );
        let mut imgs = vec![vec![0.0f32; spans[0].len() * 3]; NODE_BATCH];
        let mut rows = vec![0.0f32; sampled * dim];
        progress.begin("sampling light directions", (spans.len() * ndim) as u64);
        for span in &spans {
            for j0 in (0..ndim).step_by(NODE_BATCH) {
                progress.checkpoint()?;
                let js = j0..(j0 + NODE_BATCH).min(ndim);
                nodes.render(js.clone(), span.clone(), &mut imgs)?;
                let imgs = &imgs[..js.len()];
                rows[span.start * dim..span.end * dim]
                    .par_chunks_mut(dim)
                    .enumerate()
                    .for_each(|(i, row)| {
                        let at = i * 3;
                        for (j, img) in js.clone().zip(imgs) {
                            for k in 0..3 {
                                row[j * 3 + k] = self.display.of(img[at + k]);
                            }
                        }
                    });
                progress.advance(js.len() as u64);
            }
        }
        progress.end();
        Ok(rows)
    }

    /// The buffers of passes 2 and 3 at `planes` planes: the coefficient
    /// sums of every pixel kept from pass 2 to pass 3 when `store` allows
    /// and they take at most half the budget (the spans then the other
    /// half), else in a temporary file (in `TMPDIR`) unless `store` says
    /// they are made again.
    fn coefficient_sums(&self, planes: usize, store: SumsStore) -> CoefficientSums {
        let keep =
            store == SumsStore::Kept && self.npx.saturating_mul(planes * 4) <= self.budget / 2;
        // Without a file (no room in TMPDIR), every pixel is made again.
        let spill = if !keep && store != SumsStore::MadeAgain {
            tempfile::tempfile().ok()
        } else {
            None
        };
        CoefficientSums {
            imgs: Vec::new(),
            proj: Vec::new(),
            keep,
            planes,
            spill,
            spilled: 0,
            spill_full: false,
        }
    }

    /// The coefficient sums of `band`'s pixels `span` into `sums`
    /// ([`project_span`]), where the image's pixels `at` go.
    fn project(
        &self,
        fit: &PlaneFit,
        band: &Band<'_>,
        sums: &mut CoefficientSums,
        span: &std::ops::Range<usize>,
        progress: &dyn Progress,
    ) -> Result<std::ops::Range<usize>> {
        let at = sums.at(&(band.first + span.start..band.first + span.end));
        sums.images(NODE_BATCH, span.len());
        let (imgs, proj) = (&mut sums.imgs[..NODE_BATCH], &mut sums.proj[at.clone()]);
        project_span(
            &band.nodes,
            span.clone(),
            fit,
            &self.display,
            imgs,
            proj,
            progress,
        )?;
        Ok(at)
    }

    /// Pass 2: each plane's range over every pixel (relight's
    /// finalizeMaterial), which every byte of the planes depends on, as
    /// the format's scale and bias.
    fn plane_ranges(
        &self,
        fit: &PlaneFit,
        sums: &mut CoefficientSums,
        progress: &dyn Progress,
    ) -> Result<(Vec<f64>, Vec<f64>)> {
        let np = fit.planes;
        let (mut lo, mut hi) = (vec![f32::INFINITY; np], vec![f32::NEG_INFINITY; np]);
        let dirs = self.projection_dirs(fit);
        progress.begin("coefficient ranges", (self.npx * dirs.len()) as u64);
        self.for_each_band(&dirs, false, |band| {
            for span in self.band_spans(band, sums) {
                let at = self.project(fit, band, sums, &span, progress)?;
                for c in sums.proj[at.clone()].chunks(np) {
                    for p in 0..np {
                        lo[p] = lo[p].min(c[p]);
                        hi[p] = hi[p].max(c[p]);
                    }
                }
                if let Some(file) = &mut sums.spill
                    && !sums.spill_full
                {
                    use std::io::Write;
                    // The spans are written in order, each whole, until a
                    // write fails (the rest made again; what is written is
                    // read back).
                    if file.write_all(bytemuck::cast_slice(&sums.proj[at])).is_ok() {
                        sums.spilled += span.len();
                    } else {
                        sums.spill_full = true;
                    }
                }
            }
            Ok(())
        })?;
        progress.end();
        let mut scale = Vec::with_capacity(np);
        let mut bias = Vec::with_capacity(np);
        for p in 0..np {
            let min = lo[p] as f64;
            let mut max = hi[p] as f64;
            if max - min < 1e-3 {
                max = min + 1e-3;
            }
            scale.push((max - min) / 255.0);
            bias.push(-min / (max - min));
        }
        Ok((scale, bias))
    }

    /// Pass 3: the plane pictures and `normals.jpg`, span by span (the
    /// sums made again unless kept or in the file), each written as it is
    /// made; the files of each plane picture and of the normals.
    fn write_pictures(
        &self,
        dir: &Path,
        opts: &RelightOptions,
        fit: &PlaneFit,
        sums: &mut CoefficientSums,
        (scale, bias): (&[f64], &[f64]),
        progress: &dyn Progress,
    ) -> Result<PictureFiles> {
        let np = fit.planes;
        let njpegs = np / 3;
        let size = (self.model.info.width, self.model.info.height);
        // byte = c·mul + add, rounded: 255·(c/255/scale + bias).
        let byte_mul: Vec<f32> = scale.iter().map(|s| (1.0 / s) as f32).collect();
        let byte_add: Vec<f32> = bias.iter().map(|b| (255.0 * b) as f32).collect();
        let remade = if sums.keep {
            0
        } else {
            self.npx - sums.spilled
        };
        let dirs = self.projection_dirs(fit);
        progress.begin("writing planes", (self.npx + remade * dirs.len()) as u64);
        if let Some(file) = &mut sums.spill {
            use std::io::Seek;
            file.rewind()
                .map_err(|e| Error::Invalid(format!("cannot read back a temporary file: {e}")))?;
        }
        let files = std::thread::scope(|scope| -> Result<_> {
            let names = (0..njpegs).map(|jp| format!("plane_{jp}"));
            let mut writers = names
                .chain(["normals".to_string()])
                .map(|name| PictureWriter::new(scope, dir, &name, size, opts.quality, opts.layout))
                .collect::<Result<Vec<_>>>()?;
            self.for_each_band(&dirs, true, |band| {
                for span in self.band_spans(band, sums) {
                    progress.checkpoint()?;
                    let first = band.first + span.start;
                    let in_file = first + span.len() <= sums.spilled;
                    let at = if sums.keep {
                        sums.at(&(first..band.first + span.end))
                    } else if in_file && let Some(file) = sums.spill.as_mut() {
                        use std::io::Read;
                        // Not kept: the span's sums at the start of `proj`.
                        let at = 0..span.len() * np;
                        if sums.proj.len() < at.end {
                            sums.proj.resize(at.end, 0.0);
                        }
                        file.read_exact(bytemuck::cast_slice_mut(&mut sums.proj[at.clone()]))
                            .map_err(|e| {
                                Error::Invalid(format!("cannot read back a temporary file: {e}"))
                            })?;
                        at
                    } else {
                        self.project(fit, band, sums, &span, progress)?
                    };
                    let n = span.len();
                    let proj = &sums.proj[at];
                    let mut pictures: Vec<Vec<u8>> = (0..njpegs)
                        .into_par_iter()
                        .map(|jp| {
                            let mut px = vec![0u8; n * 3];
                            let (mul, add) =
                                (&byte_mul[jp * 3..jp * 3 + 3], &byte_add[jp * 3..jp * 3 + 3]);
                            for (out, c) in px.chunks_exact_mut(3).zip(proj.chunks_exact(np)) {
                                for k in 0..3 {
                                    // byte = 255·(c/255/scale + bias), rounded
                                    // (the cast saturates: below 0 is 0, NaN 0).
                                    out[k] = (c[jp * 3 + k] * mul[k] + add[k] + 0.5) as u8;
                                }
                            }
                            px
                        })
                        .collect();
                    let imgs = sums.images(self.normal_dirs.len(), n);
                    pictures.push(normals_span(&band.normal_lights, span.clone(), imgs)?);
                    writers
                        .par_iter_mut()
                        .zip(pictures)
                        .try_for_each(|(wr, px)| wr.push(px))?;
                    progress.advance(n as u64);
                }
                Ok(())
            })?;
            let mut files: Vec<Vec<(String, u64)>> = Vec::with_capacity(writers.len());
            for wr in writers {
                files.push(wr.finish()?);
            }
            let normals = files.pop().unwrap_or_default();
            Ok((files, normals))
        })?;
        progress.end();
        Ok(files)
    }
}

/// The files (name, bytes) of each plane picture, and of `normals.jpg`.
type PictureFiles = (Vec<Vec<(String, u64)>>, Vec<(String, u64)>);

/// The shared basis of the sampled pixels' node values `rows` (`ndim`
/// nodes): the PCA, its planes (given, or the fewest that reach
/// [`AUTO_PLANES_NODE_PSNR_DB`]), quantised, and the least-squares
/// inverse against the decoded basis.
fn fit_planes(rows: Vec<f32>, ndim: usize, opts: &RelightOptions) -> Result<PlaneFit> {
    let dim = 3 * ndim;
    let mut acc = GramAccumulator::new(dim);
    // As columns (dim × count): the accumulator then multiplies only the
    // upper block triangle of the symmetric Gram matrix.
    let mut cols = Vec::new();
    for chunk in rows.chunks(4096 * dim) {
        let count = chunk.len() / dim;
        cols.clear();
        cols.resize(dim * count, 0.0f64);
        for (j, row) in chunk.chunks_exact(dim).enumerate() {
            for (i, &v) in row.iter().enumerate() {
                cols[i * count + j] = v as f64;
            }
        }
        acc.add_columns(&cols, count);
    }
    let most = opts
        .planes
        .unwrap_or_else(|| AUTO_MAX_PLANES.min(max_planes(opts.resolution)));
    let mut fit = pca(&acc, most, true)?;
    let (np, node_psnr_db) = planes_for_psnr(
        &fit.eigenvalues,
        fit.total,
        dim,
        fit.components.len(),
        opts.planes
            .map_or(AUTO_PLANES_NODE_PSNR_DB, |_| f64::INFINITY),
    );
    fit.components.truncate(np);
    let energy: f64 = fit.energy().iter().sum();
    let mean = fit.mean.clone().unwrap_or_else(|| acc.mean());
    let basis = quantise_basis(&mean, &fit.components);
    let basis_mse = 255.0f64.powi(2) * 10f64.powf(-node_psnr_db / 10.0);
    let (projection, node_stride_errors) = choose_projection(&rows, &basis, np, opts, basis_mse)?;
    drop(rows);
    Ok(PlaneFit {
        basis,
        nodes: projection.nodes,
        weights: projection.weights,
        mean: projection.mean,
        offset: projection.offset,
        node_stride: projection.stride,
        node_stride_errors,
        planes: np,
        node_psnr_db,
        energy,
    })
}

/// A pixel's projection from a set of grid nodes: its coefficients are
/// (f − m)ᵀ·W + offset, f its display values at the nodes.
struct NodeProjection {
    /// [`projection_nodes`] at `stride`.
    nodes: Vec<usize>,
    stride: usize,
    /// [i·3 + k][plane].
    weights: Vec<f32>,
    /// m, i·3 + k.
    mean: Vec<f32>,
    offset: Vec<f32>,
}

/// The sampled pixels' coefficients at every node, c = (f − m̂)ᵀ·W
/// (`rows`: their display values, [sample][node·3 + k]; `weights` and
/// `mean`: W and m̂), [sample][plane].
fn every_node_coefficients(rows: &[f32], weights: &[f32], mean: &[f32], np: usize) -> Vec<f64> {
    let dim = mean.len();
    rows.par_chunks_exact(dim)
        .flat_map_iter(|row| {
            let mut c = vec![0.0f64; np];
            for (i, (&f, &m)) in row.iter().zip(mean).enumerate() {
                let r = (f - m) as f64;
                if r != 0.0 {
                    for (o, &w) in c.iter_mut().zip(&weights[i * np..(i + 1) * np]) {
                        *o += r * w as f64;
                    }
                }
            }
            c
        })
        .collect()
}

/// The projection from the nodes `nodes` alone: the least-squares linear
/// prediction (with an offset) of the sampled pixels' coefficients at every
/// node (`coefs`, [every_node_coefficients]) from their values at `nodes`
/// (`rows`, `mean`: m̂ at every node), fitted on the even samples and on
/// all of them. The sampled pixels are the basis' own, spread over the
/// image: what fits them is what the basis was made for. Returns the fit
/// to all and the odd samples' mean squared error per node value of the
/// fit to the even ones (in the decoded basis' metric `gram` = ÊᵀÊ,
/// np × np: what the prediction adds to the basis' own loss at the nodes).
fn fewer_nodes_projection(
    rows: &[f32],
    coefs: &[f64],
    mean: &[f32],
    gram: &nalgebra::DMatrix<f64>,
    (stride, nodes): (usize, Vec<usize>),
) -> Result<(NodeProjection, f64)> {
    let dim = mean.len();
    let np = gram.nrows();
    let d = nodes.len() * 3;
    let keep: Vec<usize> = nodes
        .iter()
        .flat_map(|&n| [n * 3, n * 3 + 1, n * 3 + 2])
        .collect();
    let sub_mean: Vec<f32> = keep.iter().map(|&i| mean[i]).collect();
    // z = [f(nodes) − m̂(nodes), c] a sampled pixel, the even samples first:
    // one Gram matrix holds XᵀX, XᵀC and the sums.
    let z_dim = d + np;
    let count = rows.len() / dim;
    let order: Vec<usize> = (0..count).step_by(2).chain((1..count).step_by(2)).collect();
    let z: Vec<f64> = order
        .par_iter()
        .flat_map_iter(|&s| {
            let row = &rows[s * dim..(s + 1) * dim];
            keep.iter()
                .zip(&sub_mean)
                .map(move |(&i, &m)| (row[i] - m) as f64)
                .chain(coefs[s * np..(s + 1) * np].iter().copied())
        })
        .collect();
    let evens = count.div_ceil(2);
    let (z_even, z_odd) = z.split_at(evens * z_dim);
    let mut even = GramAccumulator::new(z_dim);
    even.add_rows(z_even);
    let mut all = GramAccumulator::new(z_dim);
    all.add_rows(z_odd);
    all.merge(&even);
    let solve = |acc: &GramAccumulator| -> Result<(nalgebra::DMatrix<f64>, Vec<f64>)> {
        let n = acc.count().max(1) as f64;
        let (g, mu) = (acc.gram(), acc.mean());
        // Centred: cov = Σ z zᵀ / n − μ μᵀ.
        let cov = |a: usize, b: usize| g[a * z_dim + b] / n - mu[a] * mu[b];
        let mut xx = nalgebra::DMatrix::<f64>::from_fn(d, d, &cov);
        let xc = nalgebra::DMatrix::<f64>::from_fn(d, np, |a, q| cov(a, d + q));
        // A light ridge: nodes that no sampled pixel tells apart (a dark,
        // constant corner) get small weights instead of a singular system.
        let ridge = 1e-6 * (0..d).map(|a| xx[(a, a)]).sum::<f64>() / d as f64 + 1e-9;
        for a in 0..d {
            xx[(a, a)] += ridge;
        }
        let w = xx.cholesky().map(|c| c.solve(&xc)).ok_or_else(|| {
            Error::parameter(
                "node_stride",
                stride,
                "the sampled pixels' values at the projection's nodes are degenerate (not \
                 finite); use node stride 1 (every node)",
            )
        })?;
        // c = (f − m)ᵀ W + b with b = μ_c − μ_xᵀ W.
        let offset = (0..np)
            .map(|q| mu[d + q] - (0..d).map(|a| mu[a] * w[(a, q)]).sum::<f64>())
            .collect();
        Ok((w, offset))
    };
    // Held out: the odd samples under the even ones' fit.
    let held_out = if z_odd.is_empty() {
        0.0
    } else {
        let (w, offset) = solve(&even)?;
        // Summed in order: the same choice for any thread count.
        let errs: Vec<f64> = z_odd
            .par_chunks_exact(z_dim)
            .map(|zi| {
                let (x, c) = zi.split_at(d);
                let dc: Vec<f64> = (0..np)
                    .map(|q| offset[q] + (0..d).map(|a| x[a] * w[(a, q)]).sum::<f64>() - c[q])
                    .collect();
                (0..np)
                    .map(|q| dc[q] * (0..np).map(|r| gram[(q, r)] * dc[r]).sum::<f64>())
                    .sum::<f64>()
            })
            .collect();
        errs.iter().sum::<f64>() / errs.len() as f64 / dim as f64
    };
    let (w, offset) = solve(&all)?;
    let mut weights = vec![0.0f32; d * np];
    for (a, row) in weights.chunks_exact_mut(np).enumerate() {
        for (q, v) in row.iter_mut().enumerate() {
            *v = w[(a, q)] as f32;
        }
    }
    let projection = NodeProjection {
        nodes,
        stride,
        weights,
        mean: sub_mean,
        offset: offset.iter().map(|&v| v as f32).collect(),
    };
    Ok((projection, held_out))
}

/// The projection of every pixel: at `stride` 1 (or a grid too small for
/// fewer nodes) the least-squares fit to every node; at a given stride
/// above 1 the prediction from those nodes ([`fewer_nodes_projection`]);
/// without one, the largest stride whose held-out error adds at most
/// [`NODE_STRIDE_LOSS`] of the basis' own loss at the nodes (`basis_mse`,
/// per value), or every node. Also each stride tried with its held-out
/// error as a share of the basis' own.
fn choose_projection(
    rows: &[f32],
    basis: &Basis,
    np: usize,
    opts: &RelightOptions,
    basis_mse: f64,
) -> Result<(NodeProjection, Vec<(usize, f64)>)> {
    let gram = basis_gram(basis, np);
    let weights = least_squares_weights(basis, &gram)?;
    let mean: Vec<f32> = basis.mean.iter().map(|&v| v as f32).collect();
    let ndim = mean.len() / 3;
    let strides: Vec<usize> = match opts.node_stride {
        Some(s) => vec![s],
        None => (2..=MAX_NODE_STRIDE).rev().collect(),
    };
    let mut tried = Vec::new();
    let mut coefs = None;
    for stride in strides {
        let nodes = projection_nodes(opts.resolution, stride);
        if stride == 1 || nodes.len() >= ndim {
            break;
        }
        let coefs = coefs.get_or_insert_with(|| every_node_coefficients(rows, &weights, &mean, np));
        let (projection, held_out) =
            fewer_nodes_projection(rows, coefs, &mean, &gram, (stride, nodes))?;
        tried.push((stride, held_out / basis_mse.max(f64::MIN_POSITIVE)));
        if opts.node_stride.is_some() || held_out <= NODE_STRIDE_LOSS * basis_mse {
            return Ok((projection, tried));
        }
    }
    let projection = NodeProjection {
        nodes: (0..ndim).collect(),
        weights,
        mean,
        offset: vec![0.0; np],
        stride: 1,
    };
    Ok((projection, tried))
}

/// ÊᵀÊ of the decoded basis Ê (its first `np` vectors), np × np.
fn basis_gram(basis: &Basis, np: usize) -> nalgebra::DMatrix<f64> {
    nalgebra::DMatrix::<f64>::from_fn(np, np, |a, b| {
        basis.vectors[a]
            .iter()
            .zip(&basis.vectors[b])
            .map(|(x, y)| x * y)
            .sum()
    })
}

/// W = Ê (ÊᵀÊ)⁻¹ of the decoded basis Ê (its first np vectors, `gram` =
/// ÊᵀÊ: [`basis_gram`]), [value][plane]: coefficients fitted against what
/// a viewer decodes, c = (ÊᵀÊ)⁻¹ Êᵀ (f − m̂) = Wᵀ (f − m̂).
fn least_squares_weights(basis: &Basis, gram: &nalgebra::DMatrix<f64>) -> Result<Vec<f32>> {
    let np = gram.nrows();
    let ginv = gram.clone().try_inverse().ok_or_else(|| {
        Error::parameter(
            "planes",
            np,
            "the quantised basis is degenerate (the model varies too little with the light); \
             use fewer planes",
        )
    })?;
    let dim = basis.mean.len();
    let mut w = vec![0.0f32; dim * np];
    for (i, row) in w.chunks_exact_mut(np).enumerate() {
        for (q, v) in row.iter_mut().enumerate() {
            *v = (0..np)
                .map(|p| basis.vectors[p][i] * ginv[(q, p)])
                .sum::<f64>() as f32;
        }
    }
    Ok(w)
}

/// The relight web folder, as [`export_relight`] writes it (and may
/// replace).
pub const RELIGHT_FOLDER: FolderKind = FolderKind {
    what: "relight folder (export-relight)",
    owns: |name| {
        matches!(
            name,
            "info.json" | "materials.bin" | "normals.jpg" | "normals.dzi" | "normals_files"
        ) || (name.starts_with("plane_")
            && [".jpg", ".dzi", "_files"].iter().any(|e| name.ends_with(e)))
    },
};

/// Exports `model` as folder `dir` in the relight web format, written
/// whole ([`crate::atomic::write_folder`]: a new folder, or an earlier
/// relight folder that it replaces, so no plane of an earlier export stays
/// beside the new `info.json`). The pictures are made a span of pixels at
/// a time and written as they are made, so that memory stays within
/// [`RelightOptions::memory_budget`] besides the model (each band of rows
/// relit by a relighter of its own: [`export_relight_file`] of a big coded
/// model holds its planes coded and a band's codes decoded) whatever the
/// image's size. Errors name the file or folder.
pub fn export_relight(
    model: Model,
    dir: &Path,
    opts: &RelightOptions,
    progress: &dyn Progress,
) -> Result<RelightSummary> {
    // Refused before the work, not after (the folder by `write_folder`,
    // before it starts the work).
    opts.check()?;
    write_relight_folder(model, dir, opts, progress)
}

/// [`export_relight`] once the options are checked.
fn write_relight_folder(
    model: Model,
    dir: &Path,
    opts: &RelightOptions,
    progress: &dyn Progress,
) -> Result<RelightSummary> {
    let mut summary = crate::atomic::write_folder(dir, &RELIGHT_FOLDER, |tmp| {
        write_relight(
            model,
            tmp,
            opts,
            progress,
            (usize::MAX, usize::MAX),
            SumsStore::Kept,
        )
    })?;
    for f in &mut summary.files {
        f.0 = dir.join(&f.0);
    }
    Ok(summary)
}

/// [`export_relight`] of the model file at `path` (any file
/// [`crate::model::load_model`] reads). A coded model whose planes are
/// tiled is read with its planes left coded and relit a row of tiles at a
/// time, each band's relighter laying out that row's codes only (the
/// layout of every pixel's codes was 3.1 GB at 80 Mpx). The folder is the
/// same as [`export_relight`] of the loaded model.
pub fn export_relight_file(
    path: &Path,
    dir: &Path,
    opts: &RelightOptions,
    progress: &dyn Progress,
) -> Result<RelightSummary> {
    // Refused before the model is read, not after.
    opts.check()?;
    crate::atomic::check_folder_output(dir, &RELIGHT_FOLDER)?;
    let model = crate::model::load_model_planes_coded(path)?;
    write_relight_folder(model, dir, opts, progress)
}

/// A relight folder read back: its `info.json` and the decoded basis and
/// coefficient planes.
#[derive(Debug, Clone)]
pub struct RelightImage {
    /// The description.
    pub info: RelightInfo,
    /// The decoded basis: (nplanes + 1)·R²·3 values (p = 0 the mean, 0–255).
    pub basis: Vec<f64>,
    /// Plane bytes, `[pixel][nplanes]`, pixel = x + y·width, row 0 the top.
    pub planes: Vec<u8>,
}

/// Reads a relight folder of type `bilinear` and colour space `mrgb` (what
/// [`export_relight`] writes). Errors name the file and what is wrong.
pub fn read_relight(dir: &Path) -> Result<RelightImage> {
    let info_path = dir.join("info.json");
    let text = crate::files::read_input(&info_path, crate::files::TEXT_MAX_BYTES)?;
    let info: RelightInfo = serde_json::from_slice(&text)
        .map_err(|e| Error::format(&info_path, format!("not a relight info.json: {e}")))?;
    let bad = |d: String| Error::format(&info_path, d);
    if info.kind != "bilinear" || info.colorspace != "mrgb" {
        return Err(bad(format!(
            "type {:?} colorspace {:?}: only bilinear mrgb is read",
            info.kind, info.colorspace
        )));
    }
    let res = info
        .resolution
        .filter(|r| (2..=MAX_RESOLUTION * 8).contains(r))
        .ok_or_else(|| bad("bilinear needs a resolution of at least 2".into()))?;
    let np = info.nplanes;
    let ndim = res * res;
    if np == 0 || info.basis.len() != (np + 1) * ndim * 3 {
        return Err(bad(format!(
            "basis holds {} bytes; nplanes {np} and resolution {res} need {}",
            info.basis.len(),
            (np + 1) * ndim * 3
        )));
    }
    let mat = info
        .materials
        .first()
        .ok_or_else(|| bad("no material".into()))?;
    if mat.range.len() < np || mat.scale.len() < np || mat.bias.len() < np {
        return Err(bad(format!(
            "the material needs {np} range, scale and bias values"
        )));
    }
    let basis: Vec<f64> = info
        .basis
        .iter()
        .enumerate()
        .map(|(o, &b)| {
            let p = o / (ndim * 3);
            if p == 0 {
                b as f64
            } else {
                (b as f64 - 127.0) / mat.range[p - 1]
            }
        })
        .collect();
    let (w, h) = (info.width, info.height);
    let mut planes = vec![0u8; w * h * np];
    for jp in 0..np.div_ceil(3) {
        let path = dir.join(format!("plane_{jp}.jpg"));
        let file = std::io::BufReader::new(crate::files::open_input(&path, u64::MAX)?);
        let img = image::ImageReader::new(file)
            .with_guessed_format()
            .map_err(|e| Error::io(&path, e))?
            .decode()
            .map_err(|e| Error::format(&path, format!("cannot decode: {e}")))?
            .to_rgb8();
        if img.width() as usize != w || img.height() as usize != h {
            return Err(Error::format(
                &path,
                format!(
                    "is {}×{}, info.json says {w}×{h}",
                    img.width(),
                    img.height()
                ),
            ));
        }
        for (i, px) in img.pixels().enumerate() {
            for k in 0..3 {
                let p = jp * 3 + k;
                if p < np {
                    planes[i * np + p] = px.0[k];
                }
            }
        }
    }
    Ok(RelightImage {
        info,
        basis,
        planes,
    })
}

impl RelightImage {
    /// The basis mixed for light `l` (relight's `lightWeightsBilinear`):
    /// (nplanes + 1)·3 values.
    pub fn light_weights(&self, l: [f64; 3]) -> Vec<f64> {
        let res = self.info.resolution.unwrap_or(DEFAULT_RESOLUTION);
        let ndim = res * res;
        let np = self.info.nplanes;
        let mut w = vec![0.0; (np + 1) * 3];
        for (node, s) in octa_weights(l, res) {
            for p in 0..=np {
                for k in 0..3 {
                    w[3 * p + k] += s * self.basis[(p * ndim + node) * 3 + k];
                }
            }
        }
        w
    }

    /// The picture under a distant light from `l`, by the format's rule, as
    /// display values on 0–1 (clamped, as a viewer shows them), in an
    /// [`RgbImage`] (its values are display-encoded, not linear).
    pub fn render(&self, l: [f64; 3]) -> RgbImage {
        let (w, h) = (self.info.width, self.info.height);
        let np = self.info.nplanes;
        let lw = self.light_weights(l);
        let m = &self.info.materials[0];
        let mut img = RgbImage::new(w, h);
        img.pixels
            .par_chunks_mut(3)
            .zip(self.planes.par_chunks(np))
            .for_each(|(out, bytes)| {
                let mut c = [lw[0], lw[1], lw[2]];
                for (p, &b) in bytes.iter().enumerate() {
                    let v = 255.0 * (b as f64 / 255.0 - m.bias[p]) * m.scale[p];
                    for k in 0..3 {
                        c[k] += v * lw[3 * (p + 1) + k];
                    }
                }
                for k in 0..3 {
                    out[k] = (c[k] / 255.0).clamp(0.0, 1.0) as f32;
                }
            });
        img
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The files of folder `dir` (and its subfolders), by relative name.
    pub(crate) fn folder(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
        let mut out = std::collections::BTreeMap::new();
        let mut stack = vec![dir.to_path_buf()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    let name = p.strip_prefix(dir).unwrap().to_string_lossy().into_owned();
                    out.insert(name, std::fs::read(&p).unwrap());
                }
            }
        }
        out
    }

    #[test]
    fn an_export_span_by_span_writes_the_bytes_of_one_span() {
        use crate::model::Quantization;
        use crate::synthesis::relight::tests::synthetic;
        // Six kernel tiles (unaligned), two (aligned: many slots); 9 planes.
        let models = [
            (synthetic(331, 203, 5, Quantization::U8, false), 6),
            (synthetic(331, 203, 5, Quantization::F16, true), 2),
        ];
        for ((model, tiles), layout) in models
            .iter()
            .zip([RelightLayout::Image, RelightLayout::DeepZoom])
            .chain(
                models
                    .iter()
                    .zip([RelightLayout::DeepZoom, RelightLayout::Image]),
            )
        {
            let unit = Relighter::new(model).unwrap().span_unit();
            assert_eq!((331 * 203usize).div_ceil(unit), *tiles);
            let opts = RelightOptions {
                planes: Some(9),
                resolution: 3,
                sample_pixels: 1000,
                layout,
                ..RelightOptions::default()
            };
            let whole = tempfile::tempdir().unwrap();
            let silent = &crate::progress::Silent;
            let a = write_relight(
                model.clone(),
                whole.path(),
                &opts,
                silent,
                (usize::MAX, usize::MAX),
                SumsStore::Kept,
            )
            .unwrap();
            let fa = folder(whole.path());
            assert_eq!(fa.len(), a.files.len(), "{layout:?}");
            for (name, bytes) in &a.files {
                assert_eq!(
                    fa[&name.to_string_lossy().into_owned()].len() as u64,
                    *bytes
                );
            }
            // Spans of one tile, in one band or in bands of 50 rows (each
            // relit by a relighter of its own), their sums kept, in a file
            // or made again.
            for rows in [usize::MAX, 50] {
                for store in [SumsStore::Kept, SumsStore::Spilled, SumsStore::MadeAgain] {
                    let banded = tempfile::tempdir().unwrap();
                    let limits = (1, rows);
                    let b =
                        write_relight(model.clone(), banded.path(), &opts, silent, limits, store)
                            .unwrap();
                    assert_eq!(a, b, "{layout:?}");
                    assert!(
                        fa == folder(banded.path()),
                        "{layout:?} {store:?}, bands of {rows} rows: the folders differ"
                    );
                }
            }
        }
        // The read-back relights the single image as exported.
        let dir = tempfile::tempdir().unwrap();
        let opts = RelightOptions {
            planes: Some(9),
            resolution: 5,
            ..RelightOptions::default()
        };
        let [(model, _), _] = models;
        write_relight(
            model,
            dir.path(),
            &opts,
            &crate::progress::Silent,
            (1, 64),
            SumsStore::MadeAgain,
        )
        .unwrap();
        let back = read_relight(dir.path()).unwrap();
        assert_eq!(
            (back.info.width, back.info.height, back.info.nplanes),
            (331, 203, 9)
        );
    }

    #[test]
    fn a_model_left_in_its_planes_exports_in_bands_as_whole() {
        // 130 × 90 in plane tiles of 16: bands of 16 rows (a row of tiles
        // each, the default) and of 7 (ending mid-tile) give the folder of
        // the decoded model in one band.
        let dir = tempfile::tempdir().unwrap();
        let mut m = crate::model::tests::uniform_model(130, 90, true, 3);
        m.code_planes(90).unwrap();
        crate::model::tests::retile(&mut m, 16, 90);
        let path = dir.path().join("tiled.safetensors");
        m.save(&path).unwrap();
        let whole = Model::load(&path).unwrap();
        let left = Model::load_planes_coded(&path).unwrap();
        assert!(left.planes_left_coded().is_some());
        let opts = RelightOptions {
            planes: Some(6),
            resolution: 5,
            sample_pixels: 500,
            ..RelightOptions::default()
        };
        let silent = &crate::progress::Silent;
        let out = dir.path().join("whole");
        std::fs::create_dir(&out).unwrap();
        let limits = (usize::MAX, usize::MAX);
        let a = write_relight(whole, &out, &opts, silent, limits, SumsStore::Kept).unwrap();
        let fa = folder(&out);
        for rows in [usize::MAX, 7] {
            let out = dir.path().join(format!("bands-{rows}"));
            std::fs::create_dir(&out).unwrap();
            let store = SumsStore::Spilled;
            let b = write_relight(left.clone(), &out, &opts, silent, (1, rows), store).unwrap();
            assert_eq!(a, b);
            assert!(
                fa == folder(&out),
                "bands of {rows} rows: the folders differ"
            );
        }
    }

    #[test]
    fn spans_are_whole_tiles_within_the_budget() {
        assert_eq!(span_pixels(100_000, 4096, 1 << 30, 1000), 102_400);
        assert_eq!(
            span_pixels(100_000, 4096, 10 * 4096 * 1000 + 5, 1000),
            40_960
        );
        // At least one tile, whatever the budget.
        assert_eq!(span_pixels(100_000, 4096, 1, 1000), 4096);
    }

    #[test]
    fn octa_nodes_map_back_to_themselves() {
        for res in [2, 3, 8, 13] {
            for y in 0..res {
                for x in 0..res {
                    let d = octa_direction(x, y, res);
                    assert!(d[2] >= 0.0);
                    assert!(((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() - 1.0).abs() < 1e-12);
                    let w = octa_weights(d, res);
                    let total: f64 = w.iter().map(|p| p.1).sum();
                    assert!((total - 1.0).abs() < 1e-9);
                    let at: f64 = w.iter().filter(|p| p.0 == x + y * res).map(|p| p.1).sum();
                    assert!((at - 1.0).abs() < 1e-9, "node ({x}, {y}) of {res}: {w:?}");
                }
            }
        }
        // The pole is the centre of the square; +x is node (R-1, 0)'s corner side.
        let w = octa_weights([0.0, 0.0, 1.0], 3);
        assert!(w.iter().any(|p| p.0 == 4 && (p.1 - 1.0).abs() < 1e-12));
        let d = octa_direction(2, 0, 3);
        assert!((d[0] - 1.0).abs() < 1e-12 && d[1].abs() < 1e-12);
    }

    #[test]
    fn options_are_checked() {
        let ok = RelightOptions::default();
        assert!(ok.check().is_ok());
        for bad in [
            RelightOptions {
                planes: Some(0),
                ..ok.clone()
            },
            RelightOptions {
                planes: Some(10),
                ..ok.clone()
            },
            RelightOptions {
                planes: Some(84),
                ..ok.clone()
            },
            RelightOptions {
                planes: Some(15),
                resolution: 2,
                ..ok.clone()
            },
            RelightOptions {
                resolution: 1,
                ..ok.clone()
            },
            RelightOptions {
                quality: 0,
                ..ok.clone()
            },
            RelightOptions {
                memory_budget: (16 << 20) - 1,
                ..ok.clone()
            },
            RelightOptions {
                node_stride: Some(0),
                ..ok.clone()
            },
            RelightOptions {
                node_stride: Some(MAX_NODE_STRIDE + 1),
                ..ok.clone()
            },
        ] {
            let e = bad.check().unwrap_err();
            assert!(matches!(e, Error::Parameter { .. }), "{e}");
        }
    }

    #[test]
    fn projection_nodes_keep_the_grid_s_edges() {
        assert_eq!(projection_nodes(5, 1), (0..25).collect::<Vec<_>>());
        assert_eq!(projection_nodes(5, 2), [0, 2, 4, 10, 12, 14, 20, 22, 24]);
        // 0, 3 and the last, 4.
        assert_eq!(projection_nodes(5, 3), [0, 3, 4, 15, 18, 19, 20, 23, 24]);
        assert_eq!(projection_nodes(25, 4).len(), 49);
        assert_eq!(projection_nodes(2, 4), [0, 1, 2, 3]);
    }

    /// Sampled pixels whose node values are smooth functions of the light
    /// (a few cosine lobes, mixed per pixel): the coefficients predicted
    /// from fewer nodes are those of every node, within what the held-out
    /// error says; stride 1 is the least-squares fit itself; `auto` takes a
    /// coarse stride for such data, and every node where the basis' own
    /// loss is far below what any stride adds.
    #[test]
    fn fewer_nodes_predict_every_node_s_coefficients() {
        let res = 9;
        let ndim = res * res;
        let dirs: Vec<[f64; 3]> = (0..ndim)
            .map(|i| octa_direction(i % res, i / res, res))
            .collect();
        let lobes = [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, -0.6, 0.8]];
        let mut next = crate::testing::uniform(11);
        let samples = 2000;
        let mut smooth = Vec::with_capacity(samples * ndim * 3);
        for _ in 0..samples {
            let mix: Vec<[f32; 3]> = lobes.iter().map(|_| [next(), next(), next()]).collect();
            for d in &dirs {
                for k in 0..3 {
                    let v: f32 = lobes
                        .iter()
                        .zip(&mix)
                        .map(|(l, m)| {
                            let c = (l[0] * d[0] + l[1] * d[1] + l[2] * d[2]).max(0.0) as f32;
                            m[k] * 80.0 * c * c
                        })
                        .sum();
                    // Rounded to 1/16 of a level: the prediction's
                    // error is not exactly 0.
                    smooth.push((v * 16.0).round() / 16.0);
                }
            }
        }
        let fit_of = |rows: &[f32], stride: Option<usize>, basis_mse: f64| {
            let mut acc = GramAccumulator::new(ndim * 3);
            let cols: Vec<f64> = (0..ndim * 3)
                .flat_map(|i| (0..samples).map(move |s| rows[s * ndim * 3 + i] as f64))
                .collect();
            acc.add_columns(&cols, samples);
            let fit = pca(&acc, 9, true).unwrap();
            let basis = quantise_basis(&acc.mean(), &fit.components);
            let opts = RelightOptions {
                resolution: res,
                node_stride: stride,
                ..RelightOptions::default()
            };
            let (p, _) = choose_projection(rows, &basis, 9, &opts, basis_mse).unwrap();
            let stride = p.stride;
            (p, stride, basis)
        };
        // Stride 1: the exact weights, every node, no offset.
        let (every, chosen, basis) = fit_of(&smooth, Some(1), 1.0);
        assert_eq!((chosen, every.nodes.len()), (1, ndim));
        assert_eq!(
            every.weights,
            least_squares_weights(&basis, &basis_gram(&basis, 9)).unwrap()
        );
        assert!(every.offset.iter().all(|&v| v == 0.0));
        // Stride 3: the same coefficients from 16 of 81 nodes.
        let (few, chosen, _) = fit_of(&smooth, Some(3), 1.0);
        assert_eq!((chosen, few.nodes.len()), (3, 16));
        let coefficients = |p: &NodeProjection, row: &[f32]| -> Vec<f64> {
            (0..9)
                .map(|q| {
                    let mut c = p.offset[q] as f64;
                    for (i, &n) in p.nodes.iter().enumerate() {
                        for k in 0..3 {
                            let r = (row[n * 3 + k] - p.mean[i * 3 + k]) as f64;
                            c += r * p.weights[(i * 3 + k) * 9 + q] as f64;
                        }
                    }
                    c
                })
                .collect()
        };
        let (mut err, mut norm) = (0.0, 0.0);
        for row in smooth.chunks_exact(ndim * 3).take(200) {
            let (a, b) = (coefficients(&every, row), coefficients(&few, row));
            err += a.iter().zip(&b).map(|(x, y)| (x - y).powi(2)).sum::<f64>();
            norm += a.iter().map(|x| x * x).sum::<f64>();
        }
        assert!(err < 1e-4 * norm, "{err} against {norm}");
        // Auto: a coarse stride for smooth data, every node against a
        // basis that loses nothing.
        assert_eq!(fit_of(&smooth, None, 1.0).1, MAX_NODE_STRIDE);
        assert_eq!(fit_of(&smooth, None, 1e-12).1, 1);
    }

    #[test]
    fn the_display_of_a_slice_is_each_value_s() {
        let model = crate::synthesis::relight::tests::models().remove(0).1;
        let display = Display::new(&model);
        let mut src: Vec<f32> = (0..1003).map(|i| (i as f32 * 0.37).sin() * 1.2).collect();
        src.extend([
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            0.0,
            -0.0,
            1.0,
            1e-9,
        ]);
        src.extend([0.5, 2.0, f32::MIN_POSITIVE, 0.999_999_9]);
        let minus = [1.5, -2.25, 100.0];
        let mut got = vec![0.0f32; src.len()];
        display.of_slice(&src, minus, &mut got);
        for (j, (&v, g)) in src.iter().zip(&got).enumerate() {
            let want = display.of(v) - minus[j % 3];
            assert_eq!(g.to_bits(), want.to_bits(), "value {j}: {v}");
        }
    }

    #[test]
    fn the_display_table_follows_the_encoding() {
        for encoding in [crate::image::Encoding::Srgb, crate::image::Encoding::Linear] {
            let opts = WriteOptions {
                exposure_ev: 0.0,
                tonemap: ToneMap::Clamp,
                encoding,
            };
            let mut model = crate::model::tests::tiny_model(
                crate::model::Quantization::F32,
                crate::model::Alignment::None,
            );
            model.info.input_encoding = encoding;
            let d = Display::new(&model);
            let mut worst = 0.0f32;
            for i in 0..=100_000 {
                let v = i as f32 / 90_000.0 - 0.05;
                let exact = display_value(v, &opts) * 255.0;
                worst = worst.max((d.of(v) - exact).abs());
            }
            assert!(worst < 0.006, "{encoding:?}: {worst}");
            assert_eq!(d.of(f32::NAN), 0.0);
            assert_eq!(d.of(f32::INFINITY), display_value(1.0, &opts) * 255.0);
            assert_eq!(d.of(-3.0), 0.0);
        }
    }

    #[test]
    fn auto_planes_are_the_fewest_that_reach_the_target() {
        // 12 values a vector; eigenvalues 1000, 100, 10, 1, … (total 1111.1…).
        let ev: Vec<f64> = (0..12).map(|i| 1000.0 * 0.1f64.powi(i)).collect();
        let total: f64 = ev.iter().sum();
        let db = |rest: f64| 10.0 * (255.0f64 * 255.0 * 12.0 / rest).log10();
        // 3 planes leave 1.11…, 6 planes 0.00111…
        let (p, psnr) = planes_for_psnr(&ev, total, 12, 12, db(1.2));
        assert_eq!(p, 3);
        assert!((psnr - db(total - 1110.0)).abs() < 1e-6, "{psnr}");
        assert_eq!(planes_for_psnr(&ev, total, 12, 12, db(1.0)).0, 6);
        // Capped at the most planes allowed, which then reach less.
        let (p, psnr) = planes_for_psnr(&ev, total, 12, 6, 200.0);
        assert_eq!(p, 6);
        assert!(psnr < 200.0);
        // Fewer eigenvalues known than planes: the rest counts as lost.
        assert_eq!(planes_for_psnr(&ev[..4], total, 12, 12, db(1.2)).0, 3);
    }

    #[test]
    fn basis_bytes_decode_within_half_a_step() {
        let mean = vec![12.4, 300.0, -3.0];
        let comps = vec![vec![0.5, -0.25, 0.1], vec![0.0, 0.0, 0.0]];
        let b = quantise_basis(&mean, &comps);
        assert_eq!(&b.bytes[..3], &[12, 255, 0]);
        assert_eq!(b.bytes[3], 254);
        assert_eq!(b.bytes.len(), 9);
        for (e, d) in comps[0].iter().zip(&b.vectors[0]) {
            assert!((e - d).abs() <= 0.5 / b.range[0] + 1e-12);
        }
    }
}
