//! The interactive web viewer: a model exported as a static folder that any
//! plain static web server can serve (a WebGL2 page, its script and style,
//! a JSON description and a few binary arrays), and the small static file
//! server behind `eigenlight view`.
//!
//! # The exported folder
//!
//! - `index.html`, `viewer.js`, `style.css`: the page (embedded in the
//!   binary; no CDN, no build step).
//! - `model.json`: size, P, N, Q, projection, the colour basis
//!   (`color_basis`: `per-channel` or `joint`), the grid's cells (raster row
//!   and column, map point, direction, solid angle), the angle bins in use,
//!   the quantisation, the input encoding, the bundled skies and the names,
//!   types and shapes of the binary files below.
//! - `rotated.bin` (f16 or f32): for each used angle bin (in the order of
//!   `bins_used`) the P rotated eigencomponents and then the rotated mean,
//!   `[slots][P + 1][N]` (the mean row is zero for an uncentred model). A
//!   joint colour model's components and mean are coloured maps, each plane
//!   rotated alike: `[slots][P + 1][3][N]`, planes R, G, B. The page
//!   computes the eigen-numbers from these, so it never rotates.
//! - `coefficients.bin` (f16, or u8 codes for 8-bit models): the
//!   coefficients as RGBA texture layers, G = ⌈P/4⌉ per coefficient set,
//!   row 0 the top of the image, components past P zero. Per-channel
//!   models have a set per channel, `3·G` layers: layer `c·G + j` holds, at
//!   texel (x, y), κ(c, 4j … 4j + 3) of pixel (x, y), `[3G][H][W][4]`. Joint
//!   colour models have one set serving all three channels, `G` layers:
//!   layer `j` holds κ(4j … 4j + 3), `[G][H][W][4]`.
//! - `bins.bin` (u16): every pixel's angle bin, `[H][W]` (all 0 for an
//!   unaligned model).
//!
//! All binary files are little-endian. Light maps of the bundled skies are
//! stored in the JSON as the sky without its sun (per cell RGB, integrated
//! over the cell as [`LightMap`] holds it) plus the sun's direction and
//! irradiance, so the page adds the sun exactly as
//! [`LightMap::add_directional`] does, also when it turns the environment.

use crate::input::imageio::color::auto_exposure_ev;
use crate::precompute::align::{AngleBins, RotationTable};
use crate::precompute::grid::HemisphereGrid;
use crate::precompute::model::{Coefficients, ColorBasis, Model};
use crate::synthesis::light::LightMap;
use crate::synthesis::light::sky::{Sky, SkyParams};
use crate::synthesis::relight::Relighter;
use crate::{Error, Result};
use half::f16;
use rayon::prelude::*;
use serde_json::json;
use std::cmp::Reverse;
use std::collections::{BTreeMap, HashMap};
use std::io::{Read, Write};
use std::net::{IpAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// The page.
pub const INDEX_HTML: &str = include_str!("../../web/index.html");
/// The page's script (WebGL2 renderer, light maps, eigen-numbers, controls).
pub const VIEWER_JS: &str = include_str!("../../web/viewer.js");
/// The page's style sheet.
pub const STYLE_CSS: &str = include_str!("../../web/style.css");

/// The `format` value of `model.json`.
pub const WEB_FORMAT_NAME: &str = "eigenlight-web";
/// The `format_version` of `model.json` this library writes.
pub const WEB_FORMAT_VERSION: u32 = 1;

/// Storage of the rotated components in `rotated.bin`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// 16-bit floats (half the download; about 3 significant digits).
    #[default]
    F16,
    /// 32-bit floats.
    F32,
}

impl Precision {
    /// Name as used on the command line and in `model.json`.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F16 => "f16",
            Precision::F32 => "f32",
        }
    }
}

/// A procedural sky bundled with the page.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedSky {
    /// Short name shown in the page and used in its URL (`?sky=noon`).
    pub name: String,
    /// The sky.
    pub params: SkyParams,
}

/// The skies bundled by default: those of `eigenlight demo` (turbidity 3):
/// morning (sun 12° high, azimuth 100°), noon (62°, 180°), sunset (3°, 265°).
pub fn default_skies() -> Vec<NamedSky> {
    [
        ("morning", 12.0, 100.0),
        ("noon", 62.0, 180.0),
        ("sunset", 3.0, 265.0),
    ]
    .into_iter()
    .map(|(name, elevation, azimuth)| NamedSky {
        name: name.into(),
        params: SkyParams {
            sun_elevation_deg: elevation,
            sun_azimuth_deg: azimuth,
            turbidity: 3.0,
        },
    })
    .collect()
}

/// What to export.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportOptions {
    /// Storage of the rotated components.
    pub rotated: Precision,
    /// Skies the page offers.
    pub skies: Vec<NamedSky>,
    /// The model's name as the page shows it (and uses in the command line
    /// it offers), e.g. its file name.
    pub model_name: Option<String>,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            rotated: Precision::F16,
            skies: default_skies(),
            model_name: None,
        }
    }
}

/// The eigencomponents and mean rotated to every angle bin a model's pixels
/// use, computed as [`Relighter::new`] does.
#[derive(Debug, Clone, PartialEq)]
pub struct RotatedComponents {
    /// Cells N.
    pub cells: usize,
    /// Components P.
    pub components: usize,
    /// Colour planes of a component: 1 (per-channel), or 3 (joint colour).
    pub planes: usize,
    /// The bins in use, ascending; a bin's index here is its *slot*. For a
    /// clustered model a slot is a (cluster, bin) pair in use, ascending by
    /// cluster then bin, and this holds each slot's bin.
    pub bins_used: Vec<u16>,
    /// Per slot, its cluster (all 0 for unclustered models).
    pub slot_cluster: Vec<u16>,
    /// Per pixel, its slot.
    pub pixel_slot: Vec<u16>,
    /// `[slot][P + 1][planes · N]`: the P rotated components, then the
    /// rotated mean (zero for an uncentred model); each plane a row of N.
    pub data: Vec<f32>,
}

impl RotatedComponents {
    /// Rotates `model`'s components and mean, plane by plane, to each angle
    /// bin its pixels use.
    pub fn new(model: &Model) -> Result<Self> {
        let grid = model.grid()?;
        let n = grid.len();
        let p = model.info.components;
        let planes = model.info.color.planes();
        let d = planes * n;
        let k_clusters = model.clusters();
        if model.basis.len() != k_clusters * p * d
            || model
                .mean
                .as_ref()
                .is_some_and(|m| m.len() != k_clusters * d)
        {
            return Err(Error::Invalid(format!(
                "the model's basis holds {} values, not K·P·{planes}·N = {}",
                model.basis.len(),
                k_clusters * p * d
            )));
        }
        let bins = model.pixel_bins();
        let clusters = model.pixel_clusters();
        let nbins = model.info.angle_bins.max(1);
        // Slots: the (cluster, bin) pairs in use, as keys cluster·bins + bin.
        let mut in_use = std::collections::BTreeSet::new();
        for (&b, &c) in bins.iter().zip(&clusters) {
            if b as usize >= nbins || c as usize >= k_clusters {
                return Err(Error::Invalid(format!(
                    "a pixel has angle bin {b} and cluster {c}, the model only {nbins} bins \
                     and {k_clusters} clusters"
                )));
            }
            in_use.insert(c as usize * nbins + b as usize);
        }
        let keys: Vec<usize> = in_use.into_iter().collect();
        if keys.len() > u16::MAX as usize {
            return Err(Error::Invalid(format!(
                "{} (cluster, angle bin) pairs in use, more than the viewer's {}",
                keys.len(),
                u16::MAX
            )));
        }
        let slot_of: HashMap<usize, u16> = keys
            .iter()
            .enumerate()
            .map(|(s, &k)| (k, s as u16))
            .collect();
        let bins_used: Vec<u16> = keys.iter().map(|&k| (k % nbins) as u16).collect();
        let slot_cluster: Vec<u16> = keys.iter().map(|&k| (k / nbins) as u16).collect();
        let aligned = !model.angle_bins.is_empty();
        let rotations = RotationTable::new(&grid, AngleBins(nbins));
        let mean = model
            .mean
            .clone()
            .unwrap_or_else(|| vec![0.0; k_clusters * d]);
        let per_bin: Vec<Vec<f32>> = keys
            .par_iter()
            .map(|&key| {
                let (c, b) = (key / nbins, key % nbins);
                let mut out = vec![0.0f32; (p + 1) * d];
                // Every plane of a component (and of the mean) is a row of N.
                let basis = &model.basis[c * p * d..(c + 1) * p * d];
                let src_rows = basis
                    .chunks_exact(n)
                    .chain(mean[c * d..(c + 1) * d].chunks_exact(n));
                for (src, dst) in src_rows.zip(out.chunks_exact_mut(n)) {
                    if aligned {
                        rotations.forward(b).apply(src, dst);
                    } else {
                        dst.copy_from_slice(src);
                    }
                }
                out
            })
            .collect();
        Ok(RotatedComponents {
            cells: n,
            components: p,
            planes,
            pixel_slot: bins
                .iter()
                .zip(&clusters)
                .map(|(&b, &c)| slot_of[&(c as usize * nbins + b as usize)])
                .collect(),
            bins_used,
            slot_cluster,
            data: per_bin.concat(),
        })
    }

    /// The rotated component `k` (k = P: the mean) of slot `slot`, all its
    /// planes (`planes · N` values).
    pub fn component(&self, slot: usize, k: usize) -> &[f32] {
        let (d, p) = (self.planes * self.cells, self.components);
        let at = (slot * (p + 1) + k) * d;
        &self.data[at..at + d]
    }

    /// The plane that colour channel `c` (0, 1, 2) of component `k` (k = P:
    /// the mean) meets the light with: plane `c`, or the one grey plane of a
    /// per-channel model.
    pub fn plane(&self, slot: usize, k: usize, c: usize) -> &[f32] {
        let n = self.cells;
        let at = if self.planes == 1 { 0 } else { c * n };
        &self.component(slot, k)[at..at + n]
    }
}

/// The coefficients as the page's texture layers (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub enum CoefficientPlanes {
    /// f16 values (from f32 and f16 models).
    F16(Vec<f16>),
    /// 8-bit codes with per-component scale and offset (value = offset + scale·code).
    U8 {
        /// Codes.
        codes: Vec<u8>,
        /// Per-component scale.
        scale: Vec<f32>,
        /// Per-component offset.
        offset: Vec<f32>,
    },
}

/// Groups of four components: G = ⌈P/4⌉.
pub fn groups(p: usize) -> usize {
    p.div_ceil(4)
}

/// `src` (`[px][sets][P]`) as `sets·G` layers `[sets·G][px][4]`: layer
/// `c·G + j` holds κ(c, 4j … 4j + 3), components past P zero.
fn lay_layers<T: Copy + Send + Sync>(
    src: &[T],
    zero: T,
    px: usize,
    p: usize,
    g: usize,
    sets: usize,
) -> Vec<T> {
    let mut out = vec![zero; sets * g * px * 4];
    out.par_chunks_mut(px * 4)
        .enumerate()
        .for_each(|(layer, plane)| {
            let (c, j) = (layer / g, layer % g);
            for (i, texel) in plane.chunks_exact_mut(4).enumerate() {
                for (t, v) in texel.iter_mut().enumerate() {
                    let k = 4 * j + t;
                    if k < p {
                        *v = src[(i * sets + c) * p + k];
                    }
                }
            }
        });
    out
}

/// Texture layers of a model's coefficients: G per coefficient set, so 3G
/// (per-channel) or G (joint colour).
pub fn coefficient_layers(model: &Model) -> usize {
    model.info.color.sets() * groups(model.info.components)
}

/// Lays a model's coefficients `[H, W, 3, P]` out as `[3G][H][W][4]`, or a
/// joint colour model's `[H, W, P]` as `[G][H][W][4]`.
pub fn coefficient_planes(model: &Model) -> CoefficientPlanes {
    let p = model.info.components;
    let px = model.info.width * model.info.height;
    let g = groups(p);
    let sets = model.info.color.sets();
    // A clustered model's 8-bit codes have a scale and offset per cluster;
    // the page folds one per component into χ, so they go as f16 values.
    if model.clusters() > 1 && matches!(model.coefficients, Coefficients::U8 { .. }) {
        let h: Vec<f16> = model
            .coefficients_f32()
            .par_iter()
            .map(|&x| f16::from_f32(x))
            .collect();
        return CoefficientPlanes::F16(lay_layers(&h, f16::ZERO, px, p, g, sets));
    }
    match &model.coefficients {
        Coefficients::F32(v) => {
            let h: Vec<f16> = v.par_iter().map(|&x| f16::from_f32(x)).collect();
            CoefficientPlanes::F16(lay_layers(&h, f16::ZERO, px, p, g, sets))
        }
        Coefficients::F16(v) => CoefficientPlanes::F16(lay_layers(v, f16::ZERO, px, p, g, sets)),
        Coefficients::U8 {
            codes,
            scale,
            offset,
        } => CoefficientPlanes::U8 {
            codes: lay_layers(codes, 0u8, px, p, g, sets),
            scale: scale.clone(),
            offset: offset.clone(),
        },
    }
}

/// One file of the exported folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WebFile {
    /// Name inside the folder.
    pub name: String,
    /// Contents.
    pub bytes: Vec<u8>,
}

/// A sky's light map split as the page uses it.
struct SkyMaps {
    /// Sky without the sun, per cell RGB.
    sky: Vec<[f64; 3]>,
    /// Sky and sun, as [`LightMap::from_sky`] gives it.
    full: LightMap,
    sun_direction: [f64; 3],
    sun_rgb: [f32; 3],
}

fn sky_maps(grid: &HemisphereGrid, params: SkyParams) -> SkyMaps {
    let sky = Sky::new(params);
    let full = LightMap::from_sky(grid, &sky, 0.0);
    let (sun_direction, sun_rgb) = sky.sun();
    let mut sun = LightMap::zero(grid.len());
    if sun_rgb != [0.0; 3] {
        sun.add_directional(grid, sun_direction, sun_rgb.map(|v| v as f64), 0.0);
    }
    let sky_only = full
        .cells
        .iter()
        .zip(&sun.cells)
        .map(|(a, b)| [0, 1, 2].map(|ch| (a[ch] - b[ch]).max(0.0)))
        .collect();
    SkyMaps {
        sky: sky_only,
        full,
        sun_direction,
        sun_rgb,
    }
}

fn f32s(v: impl IntoIterator<Item = f64>) -> Vec<f32> {
    v.into_iter().map(|x| x as f32).collect()
}

/// The exported folder's files, in memory: the page, `model.json` and the
/// binary arrays (see the module docs).
pub fn export_files(model: &Model, opts: &ExportOptions) -> Result<Vec<WebFile>> {
    let i = &model.info;
    let grid = model.grid()?;
    let n = grid.len();
    let p = i.components;
    let g = groups(p);
    let rotated = RotatedComponents::new(model)?;
    let planes = coefficient_planes(model);

    let mut names = std::collections::BTreeSet::new();
    for s in &opts.skies {
        let ok = !s.name.is_empty()
            && s.name.len() <= 32
            && s.name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if !ok || !names.insert(s.name.as_str()) {
            return Err(Error::Invalid(format!(
                "sky name {:?}: use a unique name of letters, digits, - and _",
                s.name
            )));
        }
    }
    let needs_relighter = !opts.skies.is_empty();
    let relighter = if needs_relighter {
        Some(Relighter::new(model)?)
    } else {
        None
    };
    let skies: Vec<serde_json::Value> = opts
        .skies
        .iter()
        .map(|s| -> Result<serde_json::Value> {
            let maps = sky_maps(&grid, s.params);
            let exposure = match &relighter {
                Some(r) => auto_exposure_ev(&r.render(&maps.full, p)?.pixels),
                None => 0.0,
            };
            Ok(json!({
                "name": s.name,
                "sun_elevation_deg": s.params.sun_elevation_deg,
                "sun_azimuth_deg": s.params.sun_azimuth_deg,
                "turbidity": s.params.turbidity,
                "sky": f32s(maps.sky.iter().flatten().copied()),
                "sun_direction": f32s(maps.sun_direction),
                "sun_rgb": maps.sun_rgb,
                "exposure_ev": exposure,
            }))
        })
        .collect::<Result<_>>()?;

    let cells = grid.cells();
    let (coeff_dtype, coeff_bytes, scale, offset) = match &planes {
        CoefficientPlanes::F16(v) => (
            "f16",
            v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>(),
            None,
            None,
        ),
        CoefficientPlanes::U8 {
            codes,
            scale,
            offset,
        } => (
            "u8",
            codes.clone(),
            Some(scale.clone()),
            Some(offset.clone()),
        ),
    };
    let rotated_bytes: Vec<u8> = match opts.rotated {
        Precision::F16 => rotated
            .data
            .iter()
            .flat_map(|&x| f16::from_f32(x).to_le_bytes())
            .collect(),
        Precision::F32 => rotated.data.iter().flat_map(|x| x.to_le_bytes()).collect(),
    };
    // A clustered model's pixels name their slot directly (the page maps
    // a pixel's "bin" to its slot through `bins_used`: here 0, 1, 2, …).
    let clustered = model.clusters() > 1;
    let pixel_bins = if clustered {
        rotated.pixel_slot.clone()
    } else {
        model.pixel_bins()
    };
    let bins_bytes: Vec<u8> = pixel_bins.iter().flat_map(|b| b.to_le_bytes()).collect();
    let slots = rotated.bins_used.len();
    let (bins_used, angle_bins) = if clustered {
        ((0..slots as u16).collect::<Vec<u16>>(), slots.max(1))
    } else {
        (rotated.bins_used.clone(), i.angle_bins.max(1))
    };
    let rotated_shape = match i.color {
        ColorBasis::PerChannel => vec![slots, p + 1, n],
        ColorBasis::Joint => vec![slots, p + 1, rotated.planes, n],
    };
    let description = json!({
        "format": WEB_FORMAT_NAME,
        "format_version": WEB_FORMAT_VERSION,
        "created_by": format!("eigenlight {}", env!("CARGO_PKG_VERSION")),
        "model_name": opts.model_name,
        "width": i.width,
        "height": i.height,
        "components": p,
        "color_basis": i.color.name(),
        "cells": n,
        "q": i.q,
        "projection": i.projection.name(),
        "alignment": i.alignment.name(),
        "angle_bins": angle_bins,
        "bins_used": bins_used,
        "clusters": model.clusters(),
        "centred": i.centred,
        "basis": i.basis_kind.name(),
        "interpolation": i.interpolation.name(),
        "lights": i.lights,
        "energy": i.energy,
        "quantization": model.coefficients.quantization().name(),
        "input_encoding": match i.input_encoding {
            crate::input::imageio::Encoding::Srgb => "srgb",
            crate::input::imageio::Encoding::Linear => "linear",
        },
        "grid": {
            "q": i.q,
            "projection": i.projection.name(),
            "rows": cells.iter().map(|c| c.row).collect::<Vec<_>>(),
            "cols": cells.iter().map(|c| c.col).collect::<Vec<_>>(),
            "map": f32s(cells.iter().flat_map(|c| c.map)),
            "directions": f32s(cells.iter().flat_map(|c| c.direction)),
            "solid_angles": f32s(cells.iter().map(|c| c.solid_angle)),
            "covered": model.covered.iter().map(|&c| c as u8).collect::<Vec<_>>(),
        },
        "files": {
            "rotated": {
                "name": "rotated.bin",
                "dtype": opts.rotated.name(),
                "shape": rotated_shape,
            },
            "coefficients": {
                "name": "coefficients.bin",
                "dtype": coeff_dtype,
                "groups": g,
                "shape": [coefficient_layers(model), i.height, i.width, 4],
                "scale": scale,
                "offset": offset,
            },
            "bins": {
                "name": "bins.bin",
                "dtype": "u16",
                "shape": [i.height, i.width],
            },
        },
        "skies": skies,
        "default_light": [0.5, -0.45, 0.74],
    });
    let json_bytes =
        serde_json::to_vec(&description).map_err(|e| Error::Invalid(format!("model.json: {e}")))?;
    Ok(vec![
        WebFile {
            name: "index.html".into(),
            bytes: INDEX_HTML.as_bytes().to_vec(),
        },
        WebFile {
            name: "viewer.js".into(),
            bytes: VIEWER_JS.as_bytes().to_vec(),
        },
        WebFile {
            name: "style.css".into(),
            bytes: STYLE_CSS.as_bytes().to_vec(),
        },
        WebFile {
            name: "model.json".into(),
            bytes: json_bytes,
        },
        WebFile {
            name: "rotated.bin".into(),
            bytes: rotated_bytes,
        },
        WebFile {
            name: "coefficients.bin".into(),
            bytes: coeff_bytes,
        },
        WebFile {
            name: "bins.bin".into(),
            bytes: bins_bytes,
        },
    ])
}

/// What [`export`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportSummary {
    /// Files written, with their sizes in bytes.
    pub files: Vec<(PathBuf, u64)>,
    /// Angle bins in use (rotated component sets exported).
    pub bins_used: usize,
}

impl ExportSummary {
    /// Bytes written in all.
    pub fn bytes(&self) -> u64 {
        self.files.iter().map(|f| f.1).sum()
    }
}

/// Exports `model` into folder `dir` (created if missing), each file written
/// atomically. Errors name the file or folder.
pub fn export(model: &Model, dir: &Path, opts: &ExportOptions) -> Result<ExportSummary> {
    let files = export_files(model, opts)?;
    let bins_used = bins_in_use(model);
    write_files(dir, &files)?;
    Ok(ExportSummary {
        files: files
            .iter()
            .map(|f| (dir.join(&f.name), f.bytes.len() as u64))
            .collect(),
        bins_used,
    })
}

/// How many angle bins the pixels use (without rotating anything).
fn bins_in_use(model: &Model) -> usize {
    let mut seen = vec![false; model.info.angle_bins.max(1)];
    for b in model.pixel_bins() {
        if let Some(s) = seen.get_mut(b as usize) {
            *s = true;
        }
    }
    seen.iter().filter(|&&s| s).count()
}

/// Writes `files` into `dir` (created if missing), each atomically.
pub fn write_files(dir: &Path, files: &[WebFile]) -> Result<()> {
    if dir.exists() && !dir.is_dir() {
        return Err(Error::io(
            dir,
            std::io::Error::new(
                std::io::ErrorKind::AlreadyExists,
                "exists and is not a folder; choose another output folder",
            ),
        ));
    }
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    for f in files {
        let path = dir.join(&f.name);
        // New files get the usual mode (0666 less the umask), so a web
        // server running as another user can read them.
        crate::atomic::write_bytes_atomic(&path, &f.bytes)?;
    }
    Ok(())
}

// ---------------------------------------------------------------------------
// The static file server.
//
// How it keeps slow clients from locking others out is told at [`serve`].

/// The most bytes of a request head (request line and headers) accepted.
pub const MAX_REQUEST_HEAD: usize = 32 * 1024;
/// Requests answered at once, all clients together; more wait for a slot
/// (see [`SLOT_WAIT`]).
pub const MAX_CONNECTIONS: usize = 64;
/// Requests answered at once for one client address; more wait for a slot
/// (see [`SLOT_WAIT`]).
pub const MAX_CONNECTIONS_PER_CLIENT: usize = 8;
/// The longest a request whose head is read waits for an answering slot;
/// then it is refused with 503. At most [`MAX_PENDING_HEADS`] wait so, and
/// [`MAX_PENDING_HEADS_PER_CLIENT`] of one address; more are refused with
/// 503 at once.
pub const SLOT_WAIT: Duration = Duration::from_secs(10);
/// Connections still sending their request head, all clients together; a
/// new one beyond this drops the oldest of the address holding the most.
pub const MAX_PENDING_HEADS: usize = 256;
/// Connections from one client address still sending their request head; a
/// new one beyond this drops that address's oldest.
pub const MAX_PENDING_HEADS_PER_CLIENT: usize = 32;
/// The time a connection has, from being accepted, to send its whole request
/// head (a total, however the bytes trickle in); then it is answered 408.
pub const HEAD_DEADLINE: Duration = Duration::from_secs(10);
/// The time an answer may take to write, plus a second for every
/// [`RESPONSE_MIN_RATE`] bytes of it; a client reading slower is cut off.
pub const RESPONSE_DEADLINE: Duration = Duration::from_secs(30);
/// See [`RESPONSE_DEADLINE`]: bytes per second.
pub const RESPONSE_MIN_RATE: usize = 256 * 1024;
/// Connections accepted between two reads of the waiting heads: fewer than
/// [`MAX_PENDING_HEADS_PER_CLIENT`], so that every connection is read at
/// least once before newer ones from its address can push it out.
const ACCEPT_BATCH: usize = 16;
/// The pause between reads of the waiting heads when nothing happened.
const POLL_INTERVAL: Duration = Duration::from_millis(5);
/// How long, in all, a closed answer waits for the client's leftover bytes.
const LINGER: Duration = Duration::from_millis(500);

/// A folder's files held in memory, as the server answers them: only these
/// exact names are ever served.
#[derive(Debug, Clone, Default)]
pub struct Site {
    files: BTreeMap<String, Vec<u8>>,
    /// Port of a loopback bind: requests must then name a loopback `Host`
    /// (guards against DNS rebinding).
    loopback_port: Option<u16>,
}

impl Site {
    /// A site of in-memory files.
    pub fn from_files(files: Vec<WebFile>) -> Site {
        Site {
            files: files.into_iter().map(|f| (f.name, f.bytes)).collect(),
            loopback_port: None,
        }
    }

    /// Reads every regular file under `dir` (sub-folders too; links and
    /// names that are not plain UTF-8 are left out).
    pub fn from_dir(dir: &Path) -> Result<Site> {
        fn walk(dir: &Path, prefix: &str, out: &mut BTreeMap<String, Vec<u8>>) -> Result<()> {
            let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
            for entry in entries {
                let entry = entry.map_err(|e| Error::io(dir, e))?;
                let path = entry.path();
                let kind = entry.file_type().map_err(|e| Error::io(&path, e))?;
                let Some(name) = entry.file_name().to_str().map(str::to_string) else {
                    continue;
                };
                if name.starts_with('.') || !safe_segment(&name) {
                    continue;
                }
                let rel = format!("{prefix}{name}");
                if kind.is_dir() {
                    walk(&path, &format!("{rel}/"), out)?;
                } else if kind.is_file() {
                    let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
                    out.insert(rel, bytes);
                }
            }
            Ok(())
        }
        let mut files = BTreeMap::new();
        walk(dir, "", &mut files)?;
        Ok(Site {
            files,
            loopback_port: None,
        })
    }

    /// Requires a loopback `Host` header (`127.0.0.1`, `localhost`, `[::1]`,
    /// with this port) on requests that carry one.
    pub fn require_loopback_host(&mut self, port: u16) {
        self.loopback_port = Some(port);
    }

    /// Names of the files served.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.files.keys().map(String::as_str)
    }

    /// The answer to one request head (request line and headers, without
    /// the body). Never panics, whatever the bytes.
    pub fn respond(&self, head: &[u8]) -> Response<'_> {
        let Ok(text) = std::str::from_utf8(head) else {
            return Response::error(400, "the request is not text");
        };
        let mut lines = text.split('\n').map(|l| l.strip_suffix('\r').unwrap_or(l));
        let request_line = lines.next().unwrap_or("");
        let mut parts = request_line.split(' ');
        let (Some(method), Some(target), Some(version), None) =
            (parts.next(), parts.next(), parts.next(), parts.next())
        else {
            return Response::error(400, "malformed request line");
        };
        if !version.starts_with("HTTP/1.") {
            return Response::error(505, "only HTTP/1.x is served");
        }
        let token = |s: &str| {
            !s.is_empty()
                && s.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b"!#$%&'*+-.^_`|~".contains(&b))
        };
        if !token(method) {
            return Response::error(400, "malformed method");
        }
        let head_only = match method {
            "GET" => false,
            "HEAD" => true,
            _ => {
                let mut r = Response::error(405, "only GET and HEAD are allowed");
                r.allow = true;
                return r;
            }
        };
        if let Some(port) = self.loopback_port {
            for line in lines {
                if let Some((name, value)) = line.split_once(':')
                    && name.trim().eq_ignore_ascii_case("host")
                    && !loopback_host(value.trim(), port)
                {
                    return Response::error(403, "unexpected Host header");
                }
            }
        }
        let name = match resolve_path(target) {
            Ok(name) => name,
            Err(status) => return Response::error(status, "that path is not served"),
        };
        match self.files.get_key_value(&name) {
            Some((name, body)) => Response {
                status: 200,
                content_type: content_type(name),
                body,
                head_only,
                allow: false,
            },
            None => {
                let mut r = Response::error(404, "no such file");
                r.head_only = head_only;
                r
            }
        }
    }
}

fn loopback_host(value: &str, port: u16) -> bool {
    let with_port = |h: &str| value == h || value == format!("{h}:{port}");
    with_port("127.0.0.1") || with_port("localhost") || with_port("[::1]")
}

/// Whether one path segment may name a served file.
fn safe_segment(s: &str) -> bool {
    !s.is_empty()
        && s != "."
        && s != ".."
        && !s
            .chars()
            .any(|c| c.is_control() || matches!(c, '\\' | ':' | '/'))
}

/// The file name a request target asks for (`/` is `index.html`; query and
/// fragment are ignored), or the status to refuse it with: 400 for a
/// malformed target, 403 for anything that could leave the folder (`..` or
/// `.` segments, also percent-encoded, backslashes, absolute or empty
/// segments, drive letters, control characters).
pub fn resolve_path(target: &str) -> std::result::Result<String, u16> {
    let path = target.split(['?', '#']).next().unwrap_or("");
    let Some(rest) = path.strip_prefix('/') else {
        return Err(400); // absolute-form or garbage
    };
    let mut bytes = Vec::with_capacity(rest.len());
    let raw = rest.as_bytes();
    let mut i = 0;
    while i < raw.len() {
        if raw[i] == b'%' {
            let hex = |b: u8| (b as char).to_digit(16);
            match (
                raw.get(i + 1).and_then(|&b| hex(b)),
                raw.get(i + 2).and_then(|&b| hex(b)),
            ) {
                (Some(a), Some(b)) => bytes.push((a * 16 + b) as u8),
                _ => return Err(400),
            }
            i += 3;
        } else {
            bytes.push(raw[i]);
            i += 1;
        }
    }
    let decoded = String::from_utf8(bytes).map_err(|_| 400u16)?;
    if decoded.is_empty() {
        return Ok("index.html".into());
    }
    let (dir, file) = match decoded.strip_suffix('/') {
        Some(d) => (d, "index.html"),
        None => ("", decoded.as_str()),
    };
    let segments: Vec<&str> = if dir.is_empty() {
        file.split('/').collect()
    } else {
        dir.split('/').chain([file]).collect()
    };
    if segments.iter().all(|s| safe_segment(s)) {
        Ok(segments.join("/"))
    } else {
        Err(403)
    }
}

/// Content type by file name.
pub fn content_type(name: &str) -> &'static str {
    let ext = name.rsplit_once('.').map(|(_, e)| e).unwrap_or("");
    match ext.to_ascii_lowercase().as_str() {
        "html" | "htm" => "text/html; charset=utf-8",
        "js" | "mjs" => "text/javascript; charset=utf-8",
        "css" => "text/css; charset=utf-8",
        "json" => "application/json",
        "png" => "image/png",
        "jpg" | "jpeg" => "image/jpeg",
        "svg" => "image/svg+xml",
        "txt" => "text/plain; charset=utf-8",
        _ => "application/octet-stream",
    }
}

/// An HTTP response of the static server.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Response<'a> {
    /// Status code.
    pub status: u16,
    /// `Content-Type`.
    pub content_type: &'static str,
    /// The body (sent for GET, left out for HEAD).
    pub body: &'a [u8],
    /// Whether the request was HEAD.
    pub head_only: bool,
    /// Whether to send `Allow: GET, HEAD` (with 405).
    pub allow: bool,
}

impl Response<'_> {
    fn error(status: u16, message: &'static str) -> Response<'static> {
        Response {
            status,
            content_type: "text/plain; charset=utf-8",
            body: message.as_bytes(),
            head_only: false,
            allow: false,
        }
    }

    /// The status line's reason phrase.
    pub fn reason(&self) -> &'static str {
        match self.status {
            200 => "OK",
            400 => "Bad Request",
            403 => "Forbidden",
            404 => "Not Found",
            405 => "Method Not Allowed",
            408 => "Request Timeout",
            431 => "Request Header Fields Too Large",
            503 => "Service Unavailable",
            505 => "HTTP Version Not Supported",
            _ => "Error",
        }
    }

    /// Status line and headers.
    pub fn head(&self) -> String {
        let mut h = format!(
            "HTTP/1.1 {} {}\r\nContent-Type: {}\r\nContent-Length: {}\r\n\
             Cache-Control: no-cache\r\nX-Content-Type-Options: nosniff\r\n\
             Referrer-Policy: no-referrer\r\nConnection: close\r\n",
            self.status,
            self.reason(),
            self.content_type,
            self.body.len()
        );
        if self.allow {
            h.push_str("Allow: GET, HEAD\r\n");
        }
        h.push_str("\r\n");
        h
    }

    /// Writes the response.
    pub fn write_to(&self, w: &mut dyn Write) -> std::io::Result<()> {
        w.write_all(self.head().as_bytes())?;
        if !self.head_only {
            w.write_all(self.body)?;
        }
        w.flush()
    }
}

/// The time from `now` to `deadline`, `None` once it has come.
fn time_left(deadline: Instant, now: Instant) -> Option<Duration> {
    deadline
        .checked_duration_since(now)
        .filter(|d| !d.is_zero())
}

/// How reading a request head ended.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Outcome {
    /// The head, up to and with its blank line.
    Head(Vec<u8>),
    /// To be answered with this status: 400 (closed mid-head), 408 (too
    /// slow), 431 (too long).
    Failed(u16),
    /// The peer closed (or the connection broke) before sending anything.
    Closed,
}

/// A request head as it arrives.
#[derive(Debug, Default)]
struct HeadBuf {
    buf: Vec<u8>,
}

impl HeadBuf {
    /// Adds bytes: the head once its blank line is in, 431 once it is too
    /// long, else `None` (more to come).
    fn push(&mut self, bytes: &[u8]) -> Option<Outcome> {
        let from = self.buf.len().saturating_sub(3);
        self.buf.extend_from_slice(bytes);
        if let Some(end) = find_end(&self.buf[from..]) {
            let mut head = std::mem::take(&mut self.buf);
            head.truncate(from + end);
            return Some(Outcome::Head(head));
        }
        (self.buf.len() > MAX_REQUEST_HEAD).then_some(Outcome::Failed(431))
    }
}

/// The end of the head: the index after `\r\n\r\n` or `\n\n`.
fn find_end(b: &[u8]) -> Option<usize> {
    (0..b.len()).find_map(|i| {
        if b[i..].starts_with(b"\r\n\r\n") {
            Some(i + 4)
        } else if b[i..].starts_with(b"\n\n") {
            Some(i + 2)
        } else {
            None
        }
    })
}

/// One read towards a head.
enum Step {
    /// Bytes came, not yet the whole head.
    More,
    /// Nothing to read now (would block, timed out, interrupted).
    Stalled,
    Done(Outcome),
}

fn step(r: &mut impl Read, head: &mut HeadBuf) -> Step {
    let mut chunk = [0u8; 4096];
    match r.read(&mut chunk) {
        Ok(0) if head.buf.is_empty() => Step::Done(Outcome::Closed),
        Ok(0) => Step::Done(Outcome::Failed(400)),
        Ok(n) => head.push(&chunk[..n]).map_or(Step::More, Step::Done),
        Err(e)
            if matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock
                    | std::io::ErrorKind::TimedOut
                    | std::io::ErrorKind::Interrupted
            ) =>
        {
            Step::Stalled
        }
        Err(_) => Step::Done(Outcome::Closed),
    }
}

/// Reads what a non-blocking connection has for its head: the outcome once
/// there is one, `None` while more is to come.
fn pull(r: &mut impl Read, head: &mut HeadBuf) -> Option<Outcome> {
    loop {
        match step(r, head) {
            Step::More => {}
            Step::Stalled => return None,
            Step::Done(outcome) => return Some(outcome),
        }
    }
}

/// A reader whose blocking reads can be given a time limit.
trait TimedRead: Read {
    fn limit_reads(&mut self, limit: Duration) -> std::io::Result<()>;
}

impl TimedRead for TcpStream {
    fn limit_reads(&mut self, limit: Duration) -> std::io::Result<()> {
        self.set_read_timeout(Some(limit))
    }
}

impl TimedRead for &[u8] {
    fn limit_reads(&mut self, _: Duration) -> std::io::Result<()> {
        Ok(())
    }
}

/// Reads a request head (up to the blank line) from a blocking `r`, all of
/// it by `deadline`: before every read the time left is made the read's
/// time limit, so a client trickling bytes is cut off at the deadline all
/// the same (408).
fn read_head(r: &mut impl TimedRead, deadline: Instant) -> Outcome {
    let mut head = HeadBuf::default();
    loop {
        let Some(left) = time_left(deadline, Instant::now()) else {
            return Outcome::Failed(408);
        };
        if r.limit_reads(left).is_err() {
            return Outcome::Closed;
        }
        if let Step::Done(outcome) = step(r, &mut head) {
            return outcome;
        }
    }
}

/// A connection still sending its head.
#[derive(Debug)]
struct Waiting<T> {
    client: IpAddr,
    since: Instant,
    head: HeadBuf,
    conn: T,
}

/// The connections still sending their heads, oldest first, at most `max`
/// of them and `max_per_client` from one address.
#[derive(Debug)]
struct Pending<T> {
    max: usize,
    max_per_client: usize,
    conns: Vec<Waiting<T>>,
}

impl<T: Read> Pending<T> {
    fn new(max: usize, max_per_client: usize) -> Self {
        Pending {
            max,
            max_per_client,
            conns: Vec::new(),
        }
    }

    fn is_empty(&self) -> bool {
        self.conns.is_empty()
    }

    fn waiting_from(&self, client: IpAddr) -> usize {
        self.conns.iter().filter(|w| w.client == client).count()
    }

    /// Adds a connection accepted at `since`; returns the one it pushes out
    /// to stay within the bounds: the oldest of the same address when that
    /// address has its fill, else (all full) the oldest of the address with
    /// the most.
    fn admit(&mut self, client: IpAddr, since: Instant, conn: T) -> Option<T> {
        let out = if self.waiting_from(client) >= self.max_per_client {
            self.conns.iter().position(|w| w.client == client)
        } else if self.conns.len() >= self.max {
            (0..self.conns.len())
                .max_by_key(|&i| (self.waiting_from(self.conns[i].client), Reverse(i)))
        } else {
            None
        };
        let out = out.map(|i| self.conns.remove(i).conn);
        self.conns.push(Waiting {
            client,
            since,
            head: HeadBuf::default(),
            conn,
        });
        out
    }

    /// Reads every connection (without blocking: `T` is non-blocking) and
    /// takes out those done: a head, a failure (408 once `deadline` has
    /// passed since it was accepted), or closed.
    fn sweep(&mut self, now: Instant, deadline: Duration) -> Vec<(T, IpAddr, Outcome)> {
        let mut done = Vec::new();
        let mut kept = Vec::with_capacity(self.conns.len());
        for mut w in self.conns.drain(..) {
            match pull(&mut w.conn, &mut w.head) {
                None if time_left(w.since + deadline, now).is_some() => kept.push(w),
                None => done.push((w.conn, w.client, Outcome::Failed(408))),
                Some(outcome) => done.push((w.conn, w.client, outcome)),
            }
        }
        self.conns = kept;
        done
    }
}

/// The answering slots: at most `max` answers at once, `max_per_client` to
/// one address.
#[derive(Debug)]
struct Slots {
    max: usize,
    max_per_client: usize,
    total: usize,
    per_client: HashMap<IpAddr, usize>,
}

impl Slots {
    fn new(max: usize, max_per_client: usize) -> Self {
        Slots {
            max,
            max_per_client,
            total: 0,
            per_client: HashMap::new(),
        }
    }

    /// Takes a slot for `client`, if one is free.
    fn take(&mut self, client: IpAddr) -> bool {
        let n = self.per_client.get(&client).copied().unwrap_or(0);
        if self.total >= self.max || n >= self.max_per_client {
            return false;
        }
        self.per_client.insert(client, n + 1);
        self.total += 1;
        true
    }

    fn give_back(&mut self, client: IpAddr) {
        if let Some(n) = self.per_client.get_mut(&client)
            && *n > 0
        {
            *n -= 1;
            self.total -= 1;
            if *n == 0 {
                self.per_client.remove(&client);
            }
        }
    }
}

/// Requests read and waiting for an answering slot, oldest first: at most
/// `max` of them, `max_per_client` of one address.
#[derive(Debug)]
struct Queue<T> {
    max: usize,
    max_per_client: usize,
    items: Vec<(IpAddr, Instant, T)>,
}

impl<T> Queue<T> {
    fn new(max: usize, max_per_client: usize) -> Self {
        Queue {
            max,
            max_per_client,
            items: Vec::new(),
        }
    }

    fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// Queues `item` of `client`, or gives it back when the queue is full.
    fn push(&mut self, client: IpAddr, now: Instant, item: T) -> std::result::Result<(), T> {
        let mine = self.items.iter().filter(|i| i.0 == client).count();
        if self.items.len() >= self.max || mine >= self.max_per_client {
            return Err(item);
        }
        self.items.push((client, now, item));
        Ok(())
    }

    /// Takes out, in order, the items `slot` finds a slot for (`true`) and
    /// those that have waited `wait` (`false`).
    fn drain(
        &mut self,
        now: Instant,
        wait: Duration,
        mut slot: impl FnMut(IpAddr) -> bool,
    ) -> Vec<(T, IpAddr, bool)> {
        let mut out = Vec::new();
        let mut kept = Vec::with_capacity(self.items.len());
        for (client, since, item) in self.items.drain(..) {
            if slot(client) {
                out.push((item, client, true));
            } else if time_left(since + wait, now).is_none() {
                out.push((item, client, false));
            } else {
                kept.push((client, since, item));
            }
        }
        self.items = kept;
        out
    }
}

/// A taken slot, given back when dropped (also should the answer panic).
struct SlotGuard {
    slots: Arc<Mutex<Slots>>,
    client: IpAddr,
}

impl Drop for SlotGuard {
    fn drop(&mut self) {
        lock(&self.slots).give_back(self.client);
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Writes `bytes`, all of them by `deadline`.
fn write_by(stream: &mut TcpStream, mut bytes: &[u8], deadline: Instant) -> std::io::Result<()> {
    while !bytes.is_empty() {
        let left = time_left(deadline, Instant::now())
            .ok_or_else(|| std::io::Error::from(std::io::ErrorKind::TimedOut))?;
        stream.set_write_timeout(Some(left))?;
        match stream.write(&bytes[..bytes.len().min(1 << 16)]) {
            Ok(0) => return Err(std::io::ErrorKind::WriteZero.into()),
            Ok(n) => bytes = &bytes[n..],
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::Interrupted
                        | std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut
                ) => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

impl Response<'_> {
    /// Writes the response on a blocking `stream` within
    /// [`RESPONSE_DEADLINE`] and a second per [`RESPONSE_MIN_RATE`] bytes.
    fn send(&self, stream: &mut TcpStream) -> std::io::Result<()> {
        let body = if self.head_only { &[][..] } else { self.body };
        let deadline = Instant::now()
            + RESPONSE_DEADLINE
            + Duration::from_secs((body.len() / RESPONSE_MIN_RATE) as u64);
        write_by(stream, self.head().as_bytes(), deadline)?;
        write_by(stream, body, deadline)
    }
}

fn failure(status: u16) -> Response<'static> {
    Response::error(
        status,
        match status {
            408 => "the request head did not come in time",
            431 => "the request head is too long",
            503 => "busy",
            _ => "bad request",
        },
    )
}

/// Answers a read head (or its failure) on a blocking stream, then closes.
fn answer(mut stream: TcpStream, site: &Site, head: Outcome) {
    let _ = stream.set_nodelay(true);
    let response = match &head {
        Outcome::Head(head) => site.respond(head),
        Outcome::Failed(status) => failure(*status),
        Outcome::Closed => return,
    };
    let _ = response.send(&mut stream);
    linger_close(stream);
}

/// Sends a short error on a non-blocking connection, as far as it goes at
/// once, and closes it.
fn turn_away(stream: TcpStream, status: u16) {
    let mut s = &stream;
    let _ = failure(status).write_to(&mut s);
    let _ = stream.shutdown(std::net::Shutdown::Write);
}

/// Serves one connection on the calling thread, blocking: one request (its
/// head within [`HEAD_DEADLINE`]), one response, then close. [`serve`] does
/// not use it: it reads heads without a thread each.
pub fn handle_connection(mut stream: TcpStream, site: &Site) {
    let head = read_head(&mut stream, Instant::now() + HEAD_DEADLINE);
    answer(stream, site, head);
}

/// Half-closes and drains what the client still sends (for [`LINGER`] in
/// all), so unread request bytes do not turn the close into a reset that
/// loses the response.
fn linger_close(mut stream: TcpStream) {
    let _ = stream.shutdown(std::net::Shutdown::Write);
    let deadline = Instant::now() + LINGER;
    let mut sink = [0u8; 4096];
    let mut left = 1 << 20;
    while left > 0 {
        let Some(limit) = time_left(deadline, Instant::now()) else {
            break;
        };
        if stream.set_read_timeout(Some(limit)).is_err() {
            break;
        }
        match stream.read(&mut sink) {
            Ok(0) | Err(_) => break,
            Ok(n) => left -= n.min(left),
        }
    }
}

/// Answers a read head on a thread of its own, in the slot taken for
/// `client` (given back when done).
fn hand_off(
    stream: TcpStream,
    client: IpAddr,
    head: Outcome,
    site: &Arc<Site>,
    slots: &Arc<Mutex<Slots>>,
) {
    let guard = SlotGuard {
        slots: slots.clone(),
        client,
    };
    let site = site.clone();
    // If the thread cannot start, the closure is dropped: the guard gives
    // the slot back and the connection closes.
    let _ = std::thread::Builder::new()
        .name("eigenlight-http".into())
        .spawn(move || {
            let _guard = guard;
            if stream.set_nonblocking(false).is_ok() {
                answer(stream, &site, head);
            }
        });
}

/// Serves `site` on `listener` until the process ends, one request per
/// connection.
///
/// # Slow clients cannot lock others out
///
/// A client that sends its request head slowly ("slow loris": a header
/// line every few seconds, on many connections) must not keep others
/// waiting, also when all of them, good and slow, come from 127.0.0.1 so
/// that bounds per address cannot tell them apart. So:
///
/// 1. **Heads are read without a thread each.** The calling thread accepts
///    connections and reads the heads of all of them with non-blocking
///    reads, sweeping them again every 5 ms (at once while there is work),
///    with at most 16 accepts between two sweeps. A connection still
///    sending its head costs a socket and a buffer, never a thread nor an
///    answering slot.
/// 2. **Each head has a total deadline**, [`HEAD_DEADLINE`] from accept,
///    not a time limit per read: a client trickling a header line every
///    second is answered 408 and closed at the deadline all the same.
/// 3. **Waiting heads are bounded, oldest out.** At most
///    [`MAX_PENDING_HEADS_PER_CLIENT`] per client address and
///    [`MAX_PENDING_HEADS`] in all; a new connection beyond that pushes
///    out (503) the oldest waiting one of its own address, or, when all
///    are full, of the address with the most. Since fewer connections are
///    accepted between two sweeps than an address may have waiting, every
///    connection is read at least once before newer ones can push it out.
/// 4. **Answers are bounded per client.** A complete head is answered on a
///    thread of its own, at most [`MAX_CONNECTIONS`] at once and
///    [`MAX_CONNECTIONS_PER_CLIENT`] to one address; beyond that it waits
///    in order for a slot, without holding up anyone else, and is refused
///    with 503 after [`SLOT_WAIT`] or at once when too many wait already.
///    (Refusing at once would break a page load: a browser fetches six
///    files at a time, and several browsers on one machine share the
///    loopback address.) Writing an answer has a total deadline too
///    ([`RESPONSE_DEADLINE`], longer for large files), and so has the
///    linger after it (half a second).
///
/// Hence a slow-loris connection, however many and from wherever, never
/// takes an answering slot and never delays the reading of another
/// connection by more than a sweep: a client that sends its request as it
/// connects has it read within milliseconds of its arrival and answered at
/// once, unless dozens of new connections from its own address arrive
/// before its bytes do. What is left to a hostile client at one's own
/// address is to take its answering slots by reading answers slowly, each
/// for at most its response deadline.
///
/// # Why not an HTTP server crate
///
/// tiny_http (0.12) starts a thread per connection with no bound, sets no
/// read time limit at all (let alone a total one for the head), has no
/// bound per client, and its accept thread stops for good at the first
/// accept error, such as running out of file descriptors to slow
/// connections. hyper has a header timeout but needs the tokio runtime, a
/// large dependency for a viewer on loopback, and leaves bounds per client
/// to its caller all the same. This server answers GET and HEAD of files
/// held in memory, nothing more; [`Site::respond`] does the parsing.
pub fn serve(listener: TcpListener, site: Arc<Site>) -> ! {
    let slots = Arc::new(Mutex::new(Slots::new(
        MAX_CONNECTIONS,
        MAX_CONNECTIONS_PER_CLIENT,
    )));
    let mut waiting: Pending<TcpStream> =
        Pending::new(MAX_PENDING_HEADS, MAX_PENDING_HEADS_PER_CLIENT);
    let mut queue: Queue<(TcpStream, Outcome)> =
        Queue::new(MAX_PENDING_HEADS, MAX_PENDING_HEADS_PER_CLIENT);
    let mut nonblocking = listener.set_nonblocking(false).is_err();
    loop {
        let mut busy = false;
        for _ in 0..ACCEPT_BATCH {
            // Block in accept only with no head or slot to wait for.
            let want = !waiting.is_empty() || !queue.is_empty();
            if want != nonblocking && listener.set_nonblocking(want).is_ok() {
                nonblocking = want;
            }
            match listener.accept() {
                Ok((stream, peer)) => {
                    busy = true;
                    if stream.set_nonblocking(true).is_ok()
                        && let Some(old) = waiting.admit(peer.ip(), Instant::now(), stream)
                    {
                        turn_away(old, 503);
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                Err(_) => {
                    // E.g. out of file descriptors: wait instead of spinning.
                    std::thread::sleep(Duration::from_millis(50));
                    break;
                }
            }
        }
        let now = Instant::now();
        for (stream, client, outcome) in waiting.sweep(now, HEAD_DEADLINE) {
            busy = true;
            match outcome {
                Outcome::Closed => {}
                Outcome::Failed(408) => turn_away(stream, 408),
                head => {
                    if let Err((stream, _)) = queue.push(client, now, (stream, head)) {
                        turn_away(stream, 503);
                    }
                }
            }
        }
        for ((stream, head), client, slot) in
            queue.drain(now, SLOT_WAIT, |client| lock(&slots).take(client))
        {
            busy = true;
            if slot {
                hand_off(stream, client, head, &site, &slots);
            } else {
                turn_away(stream, 503);
            }
        }
        if !busy {
            std::thread::sleep(POLL_INTERVAL);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::precompute::model::tests::tiny_model;
    use crate::precompute::model::{Alignment, Quantization};

    #[test]
    fn paths_resolve_or_are_refused() {
        assert_eq!(resolve_path("/").unwrap(), "index.html");
        assert_eq!(resolve_path("/index.html?x=1#a").unwrap(), "index.html");
        assert_eq!(resolve_path("/model.json").unwrap(), "model.json");
        assert_eq!(resolve_path("/a%20b.txt").unwrap(), "a b.txt");
        assert_eq!(resolve_path("/sub/").unwrap(), "sub/index.html");
        for bad in [
            "/../Cargo.toml",
            "/%2e%2e/Cargo.toml",
            "/%2E%2E/Cargo.toml",
            "/.%2e/x",
            "/a/../../b",
            "/..%2fCargo.toml",
            "/..%5cCargo.toml",
            "/..\\Cargo.toml",
            "//etc/passwd",
            "/%2fetc/passwd",
            "/C:/x",
            "/./index.html",
            "/a%00b",
        ] {
            assert_eq!(resolve_path(bad), Err(403), "{bad}");
        }
        for bad in ["Cargo.toml", "http://x/y", "*", "/%zz", "/%2", "/%ff"] {
            assert_eq!(resolve_path(bad), Err(400), "{bad}");
        }
    }

    #[test]
    fn responses() {
        let mut site = Site::from_files(vec![WebFile {
            name: "index.html".into(),
            bytes: b"<p>hi".to_vec(),
        }]);
        let r = site.respond(b"GET / HTTP/1.1\r\nHost: x\r\n");
        assert_eq!((r.status, r.body), (200, &b"<p>hi"[..]));
        assert!(r.content_type.starts_with("text/html"));
        let r = site.respond(b"HEAD /index.html HTTP/1.0");
        assert!(r.head_only && r.status == 200);
        assert!(r.head().contains("Content-Length: 5\r\n"));
        assert_eq!(site.respond(b"GET /nope HTTP/1.1").status, 404);
        let r = site.respond(b"POST / HTTP/1.1");
        assert!(r.status == 405 && r.head().contains("Allow: GET, HEAD"));
        assert_eq!(site.respond(b"GET /../x HTTP/1.1").status, 403);
        assert_eq!(site.respond(b"\xff\xfe garbage").status, 400);
        assert_eq!(site.respond(b"GET / HTTP/2").status, 505);
        assert_eq!(site.respond(b"").status, 400);
        assert_eq!(site.respond(b"G(T / HTTP/1.1").status, 400);
        site.require_loopback_host(8080);
        assert_eq!(
            site.respond(b"GET / HTTP/1.1\r\nHost: evil.com\r\n").status,
            403
        );
        let ok = site.respond(b"GET / HTTP/1.1\r\nhost: 127.0.0.1:8080\r\n");
        assert_eq!(ok.status, 200);
        // Random bytes never panic.
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        for _ in 0..2000 {
            let len = (state % 64) as usize;
            let bytes: Vec<u8> = (0..len)
                .map(|_| {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    let alphabet = b"GET /%.2e\\ HTTP/1.\r\n\xff";
                    alphabet[(state % alphabet.len() as u64) as usize]
                })
                .collect();
            let _ = site.respond(&bytes);
        }
    }

    #[test]
    fn head_reading() {
        let far = Instant::now() + Duration::from_secs(60);
        let mut r: &[u8] = b"GET / HTTP/1.1\r\nA: b\r\n\r\nbody";
        assert_eq!(
            read_head(&mut r, far),
            Outcome::Head(b"GET / HTTP/1.1\r\nA: b\r\n\r\n".to_vec())
        );
        let mut r: &[u8] = b"GET / HTTP/1.0\n\n";
        assert_eq!(
            read_head(&mut r, far),
            Outcome::Head(b"GET / HTTP/1.0\n\n".to_vec())
        );
        let mut r: &[u8] = b"";
        assert_eq!(read_head(&mut r, far), Outcome::Closed);
        let long = vec![b'a'; MAX_REQUEST_HEAD + 10];
        assert_eq!(read_head(&mut &long[..], far), Outcome::Failed(431));
        let mut r: &[u8] = b"GET / HTTP/1.1\r\n";
        assert_eq!(read_head(&mut r, far), Outcome::Failed(400));
        // A deadline already passed reads nothing.
        let mut r: &[u8] = b"GET / HTTP/1.1\r\n\r\n";
        assert_eq!(read_head(&mut r, Instant::now()), Outcome::Failed(408));
    }

    #[test]
    fn time_left_runs_out() {
        let t = Instant::now();
        let s = Duration::from_secs(1);
        assert_eq!(time_left(t + s, t), Some(s));
        assert_eq!(time_left(t, t), None);
        assert_eq!(time_left(t, t + s), None);
    }

    /// A client that sends a header line every 100 ms never lets a single
    /// read time out, yet is cut off at the head's total deadline.
    #[test]
    fn head_deadline_is_a_total_not_per_read() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let client = std::thread::spawn(move || {
            let mut s = TcpStream::connect(addr).unwrap();
            let _ = s.write_all(b"GET / HTTP/1.1\r\n");
            for _ in 0..30 {
                std::thread::sleep(Duration::from_millis(100));
                if s.write_all(b"X-a: b\r\n").is_err() {
                    break;
                }
            }
        });
        let (mut conn, _) = listener.accept().unwrap();
        let start = Instant::now();
        let deadline = Duration::from_millis(600);
        assert_eq!(read_head(&mut conn, start + deadline), Outcome::Failed(408));
        let took = start.elapsed();
        assert!(
            took >= deadline && took < Duration::from_millis(1500),
            "{took:?}"
        );
        drop(conn);
        client.join().unwrap();
    }

    /// A non-blocking reader playing a script: `Some(bytes)` is what one
    /// read gives (empty: closed), `None` (or the end) would block.
    struct Script(std::collections::VecDeque<Option<&'static [u8]>>);

    impl Script {
        fn new(steps: &[Option<&'static [u8]>]) -> Script {
            Script(steps.iter().copied().collect())
        }
    }

    impl Read for Script {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            match self.0.pop_front() {
                Some(Some(b)) => {
                    buf[..b.len()].copy_from_slice(b);
                    Ok(b.len())
                }
                _ => Err(std::io::ErrorKind::WouldBlock.into()),
            }
        }
    }

    #[test]
    fn sweeps_read_heads_and_cut_off_slow_ones_at_the_deadline() {
        let t0 = Instant::now();
        let ip = IpAddr::from([127, 0, 0, 1]);
        let line: Option<&'static [u8]> = Some(b"X-a: b\r\n");
        let mut p = Pending::new(10, 10);
        for conn in [
            // A slow loris: a line at every sweep, never the blank one.
            Script::new(&[
                Some(b"GET / HTTP/1.1\r\n"),
                None,
                line,
                None,
                line,
                None,
                line,
            ]),
            // A client whose request arrives at the second sweep.
            Script::new(&[None, Some(b"GET / HTTP/1.1\r\n"), Some(b"Host: x\r\n\r\n")]),
            Script::new(&[]),                          // silent
            Script::new(&[Some(b"")]),                 // closes at once
            Script::new(&[Some(b"GET /"), Some(b"")]), // closes mid-head
        ] {
            assert!(p.admit(ip, t0, conn).is_none());
        }
        let deadline = Duration::from_secs(10);
        let mut sweep = |after_ms: u64| -> Vec<Outcome> {
            let now = t0 + Duration::from_millis(after_ms);
            p.sweep(now, deadline).into_iter().map(|d| d.2).collect()
        };
        assert_eq!(sweep(1), [Outcome::Closed, Outcome::Failed(400)]);
        assert_eq!(
            sweep(2),
            [Outcome::Head(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n".to_vec())]
        );
        assert_eq!(sweep(9_999), []);
        assert_eq!(sweep(10_000), [Outcome::Failed(408), Outcome::Failed(408)]);
        assert!(p.is_empty());
    }

    #[derive(Debug, PartialEq)]
    struct Tag(u32);

    impl Read for Tag {
        fn read(&mut self, _: &mut [u8]) -> std::io::Result<usize> {
            Err(std::io::ErrorKind::WouldBlock.into())
        }
    }

    #[test]
    fn waiting_heads_are_bounded_oldest_out() {
        let t = Instant::now();
        let [a, b, c] = [[127, 0, 0, 1], [127, 0, 0, 2], [10, 0, 0, 1]].map(IpAddr::from);
        let mut p = Pending::new(4, 2);
        assert_eq!(p.admit(a, t, Tag(1)), None);
        assert_eq!(p.admit(a, t, Tag(2)), None);
        // Its address has its fill: its own oldest goes.
        assert_eq!(p.admit(a, t, Tag(3)), Some(Tag(1)));
        assert_eq!(p.admit(b, t, Tag(4)), None);
        assert_eq!(p.admit(c, t, Tag(5)), None);
        // All full: the oldest of the address with the most goes.
        assert_eq!(p.admit(b, t, Tag(6)), Some(Tag(2)));
        assert_eq!(p.admit(c, t, Tag(7)), Some(Tag(4)));
        let left: Vec<u32> = p.conns.iter().map(|w| w.conn.0).collect();
        assert_eq!(left, [3, 5, 6, 7]);
    }

    #[test]
    fn requests_wait_in_order_for_a_slot() {
        let t = Instant::now();
        let [a, b] = [[127, 0, 0, 1], [10, 0, 0, 1]].map(IpAddr::from);
        let mut q = Queue::new(3, 2);
        assert_eq!(q.push(a, t, 1), Ok(()));
        assert_eq!(q.push(a, t, 2), Ok(()));
        assert_eq!(q.push(a, t, 3), Err(3), "per client");
        assert_eq!(q.push(b, t, 4), Ok(()));
        assert_eq!(q.push(b, t, 5), Err(5), "in all");
        let wait = Duration::from_secs(10);
        // One slot for a: the oldest of a gets it, b waits on.
        let mut free_a = 1;
        let mut slot = |c: IpAddr| {
            let ok = c == a && free_a > 0;
            free_a -= ok as i32;
            ok
        };
        assert_eq!(q.drain(t, wait, &mut slot), [(1, a, true)]);
        assert_eq!(q.drain(t + wait / 2, wait, |_| false), []);
        assert_eq!(q.push(a, t + wait / 2, 6), Ok(()));
        // Past the wait: refused, in order; the later one waits on.
        assert_eq!(
            q.drain(t + wait, wait, |_| false),
            [(2, a, false), (4, b, false)]
        );
        assert_eq!(q.drain(t + wait, wait, |_| true), [(6, a, true)]);
        assert!(q.is_empty());
    }

    #[test]
    fn answering_slots_are_bounded_per_client() {
        let [a, b, c] = [[127, 0, 0, 1], [127, 0, 0, 2], [10, 0, 0, 1]].map(IpAddr::from);
        let mut s = Slots::new(3, 2);
        assert!(s.take(a) && s.take(a));
        assert!(!s.take(a), "per client");
        assert!(s.take(b));
        assert!(!s.take(c), "in all");
        s.give_back(a);
        assert!(s.take(c));
        assert!(!s.take(a));
        s.give_back(IpAddr::from([1, 2, 3, 4])); // not holding one: no-op
        s.give_back(b);
        s.give_back(c);
        assert_eq!((s.total, s.per_client.get(&a)), (1, Some(&1)));
        s.give_back(a);
        assert!(s.per_client.is_empty() && s.total == 0);
    }

    /// A small joint colour model: P = 5 (the last group of four half
    /// empty), coloured components and mean whose R, G, B planes differ.
    fn tiny_joint_model(quant: Quantization, alignment: Alignment) -> Model {
        let mut m = tiny_model(quant, alignment);
        let n = m.covered.len();
        let (w, h, p) = (m.info.width, m.info.height, 5);
        m.info.color = ColorBasis::Joint;
        m.info.components = p;
        m.info.energy = vec![0.4, 0.2, 0.1, 0.05, 0.02];
        m.basis = (0..p * 3 * n)
            .map(|i| ((i * 29 % 23) as f32 - 11.0) * 0.01)
            .collect();
        m.mean = Some(
            (0..3 * n)
                .map(|i| 0.1 + 0.2 * (i / n) as f32 + 0.01 * (i % 7) as f32)
                .collect(),
        );
        let values: Vec<f32> = (0..h * w * p).map(|i| (i as f32 * 0.53).cos()).collect();
        m.coefficients = Coefficients::quantize(values, p, quant);
        m
    }

    /// The page's per-pixel sum, done in Rust on the exported arrays, gives
    /// the relit image of [`Relighter`] for every quantisation and alignment,
    /// per-channel and joint colour: channel c of a pixel is the mean term
    /// plus Σ_k κ·χ(k, c), χ from the plane channel c meets the light with,
    /// κ from layer `c·G + j` (per-channel) or `j` (joint).
    #[test]
    fn exported_layout_reproduces_the_relighter() {
        for q in [Quantization::F32, Quantization::F16, Quantization::U8] {
            for a in [Alignment::None, Alignment::MajorAxis] {
                let clustered = |m: Model, k| crate::precompute::model::tests::clustered(&m, k);
                for model in [
                    tiny_model(q, a),
                    tiny_joint_model(q, a),
                    clustered(tiny_model(q, a), 3),
                    clustered(tiny_joint_model(q, a), 2),
                ] {
                    let color = model.info.color;
                    let grid = model.grid().unwrap();
                    let n = grid.len();
                    let p = model.info.components;
                    let g = groups(p);
                    let sets = color.sets();
                    let (w, h) = (model.info.width, model.info.height);
                    let rot = RotatedComponents::new(&model).unwrap();
                    let slots = rot.bins_used.len();
                    assert_eq!(rot.data.len(), slots * (p + 1) * color.planes() * n);
                    let planes = coefficient_planes(&model);
                    let texels = match &planes {
                        CoefficientPlanes::F16(v) => v.len(),
                        CoefficientPlanes::U8 { codes, .. } => codes.len(),
                    };
                    assert_eq!(texels, coefficient_layers(&model) * w * h * 4);
                    assert_eq!(coefficient_layers(&model), sets * g);
                    let mut light = LightMap::zero(n);
                    light.add_directional(&grid, [0.3, -0.4, 0.8], [1.0, 0.5, 0.25], 0.0);
                    light.add_directional(&grid, [-0.6, 0.1, 0.5], [0.2, 0.9, 0.4], 0.0);
                    for k in [1, p] {
                        let want = Relighter::new(&model).unwrap().render(&light, k).unwrap();
                        for y in 0..h {
                            for x in 0..w {
                                let px = y * w + x;
                                let slot = rot.pixel_slot[px] as usize;
                                for c in 0..3 {
                                    let plane: Vec<f64> =
                                        light.cells.iter().map(|l| l[c]).collect();
                                    let dot = |v: &[f32]| -> f64 {
                                        assert_eq!(v.len(), n);
                                        v.iter().zip(&plane).map(|(&a, &b)| a as f64 * b).sum()
                                    };
                                    let set = if sets == 3 { c } else { 0 };
                                    let mut sum = dot(rot.plane(slot, p, c));
                                    for kk in 0..k {
                                        let chi = dot(rot.plane(slot, kk, c));
                                        let at = ((set * g + kk / 4) * w * h + px) * 4 + kk % 4;
                                        let coeff = match &planes {
                                            CoefficientPlanes::F16(v) => v[at].to_f32() as f64,
                                            CoefficientPlanes::U8 {
                                                codes,
                                                scale,
                                                offset,
                                            } => {
                                                offset[kk] as f64
                                                    + scale[kk] as f64 * codes[at] as f64
                                            }
                                        };
                                        sum += coeff * chi;
                                    }
                                    let r = want.pixels[px * 3 + c] as f64;
                                    let tol = 1e-3 * (1.0 + r.abs());
                                    assert!(
                                        (sum - r).abs() < tol,
                                        "{color:?} {q:?} {a:?} k={k} px {px} c {c}: {sum} vs {r}"
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    /// A joint colour export says so in model.json and its files have the
    /// shapes it gives: `[slots][P + 1][3][N]` rotated maps, G layers.
    #[test]
    fn joint_export_describes_its_layout() {
        let model = tiny_joint_model(Quantization::F16, Alignment::MajorAxis);
        let opts = ExportOptions {
            rotated: Precision::F32,
            ..ExportOptions::default()
        };
        let files = export_files(&model, &opts).unwrap();
        let file = |name: &str| &files.iter().find(|f| f.name == name).unwrap().bytes;
        let j: serde_json::Value = serde_json::from_slice(file("model.json")).unwrap();
        let n = model.covered.len();
        let slots = bins_in_use(&model);
        assert_eq!(j["color_basis"], "joint");
        assert_eq!(j["components"], 5);
        assert_eq!(j["files"]["coefficients"]["groups"], 2);
        let shape = |name: &str| -> Vec<usize> {
            j["files"][name]["shape"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap() as usize)
                .collect()
        };
        assert_eq!(shape("rotated"), [slots, 6, 3, n]);
        assert_eq!(shape("coefficients"), [2, 2, 3, 4]);
        assert_eq!(file("rotated.bin").len(), slots * 6 * 3 * n * 4);
        assert_eq!(file("coefficients.bin").len(), 2 * 2 * 3 * 4 * 2);
        // The rotated file is RotatedComponents' table, plane by plane.
        let rot = RotatedComponents::new(&model).unwrap();
        let back: Vec<f32> = file("rotated.bin")
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        assert_eq!(back, rot.data);
        // Per-channel exports keep their shapes.
        let pc = tiny_model(Quantization::F16, Alignment::MajorAxis);
        let files = export_files(&pc, &opts).unwrap();
        let j: serde_json::Value =
            serde_json::from_slice(&files.iter().find(|f| f.name == "model.json").unwrap().bytes)
                .unwrap();
        assert_eq!(j["color_basis"], "per-channel");
        assert_eq!(j["files"]["rotated"]["shape"][2], n);
        assert_eq!(j["files"]["rotated"]["shape"].as_array().unwrap().len(), 3);
        assert_eq!(j["files"]["coefficients"]["shape"][0], 3);
    }

    #[test]
    fn export_writes_every_file_atomically() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("site");
        let model = tiny_model(Quantization::U8, Alignment::MajorAxis);
        let s = export(&model, &out, &ExportOptions::default()).unwrap();
        let names: Vec<String> = s
            .files
            .iter()
            .map(|f| f.0.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        for n in [
            "index.html",
            "viewer.js",
            "style.css",
            "model.json",
            "rotated.bin",
        ] {
            assert!(names.iter().any(|x| x == n), "{n}");
        }
        for (path, size) in &s.files {
            assert_eq!(std::fs::metadata(path).unwrap().len(), *size);
        }
        let leftovers = std::fs::read_dir(&out)
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .file_name()
                    .to_string_lossy()
                    .starts_with('.')
            })
            .count();
        assert_eq!(leftovers, 0);
        let j: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("model.json")).unwrap()).unwrap();
        assert_eq!(j["components"], 4);
        assert_eq!(j["skies"].as_array().unwrap().len(), 3);
        let slots = j["bins_used"].as_array().unwrap().len();
        assert_eq!(slots, s.bins_used);
        assert_eq!(
            std::fs::metadata(out.join("rotated.bin")).unwrap().len() as usize,
            slots * 5 * j["cells"].as_u64().unwrap() as usize * 2
        );
        let site = Site::from_dir(&out).unwrap();
        assert_eq!(site.names().count(), 7);
        // A file in the way of the folder is an error naming it.
        let file = dir.path().join("file");
        std::fs::write(&file, b"x").unwrap();
        let e = export(&model, &file, &ExportOptions::default()).unwrap_err();
        assert!(e.to_string().contains("file"), "{e}");
    }

    #[test]
    fn sky_split_adds_up() {
        let grid =
            HemisphereGrid::new(9, crate::precompute::grid::Projection::Equidistant).unwrap();
        let m = sky_maps(&grid, default_skies()[1].params);
        let mut again = LightMap::zero(grid.len());
        for (a, s) in again.cells.iter_mut().zip(&m.sky) {
            *a = *s;
        }
        again.add_directional(&grid, m.sun_direction, m.sun_rgb.map(|v| v as f64), 0.0);
        for (a, b) in again.cells.iter().zip(&m.full.cells) {
            for c in 0..3 {
                assert!((a[c] - b[c]).abs() <= 1e-9 * (1.0 + b[c].abs()));
            }
        }
    }
}
