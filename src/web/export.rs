//! Export of a model as the web viewer's static folder.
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
//! ## A coded model ([`Quantization::Webp`](crate::model::Quantization::Webp))
//!
//! Its planes go as the model file holds them, so the download stays near
//! the file's size; there is no `coefficients.bin` and no `bins.bin`:
//!
//! - `planes/S_T.webp`: the model's own lossy WebP images
//!   ([`CodedPlanes::images`](crate::model::CodedPlanes), byte
//!   for byte, not re-encoded), S the plane (s·P + k: coefficient set s,
//!   component k) and T its tile in raster order. `files.coefficients`
//!   says `dtype` `webp` and lists them (`images`, in that order), with
//!   `planes`, the tiles of a plane (`tiles`: x, y, w, h), `code_levels`
//!   and `luma_offset` (16): code c is stored as luma 16 + c. The page
//!   decodes each with colour management off, turns red into codes by the
//!   inverse of libwebp's luma-to-red table
//!   ([`luma_to_rgb`](crate::model::plane_coding::luma_to_rgb), which
//!   the page computes with the same integer formula), lays them out as an
//!   8-bit `coefficients.bin` would be and relights as for one:
//!   value = `offset[g] + scale[g]·code`, g = cluster·P + k, `scale` and
//!   `offset` `[K][P]`.
//! - `bins.png`: the per-pixel slots as a lossless PNG (`dtype`
//!   `png-grey8`, value = R, while at most 256 slots are in use, else
//!   `png-rgb16`, value = 256·R + G). As for a clustered model the values
//!   are slots (`bins_used` is 0, 1, 2, …); `slot_cluster` gives each
//!   slot's cluster, whose scale and offset it folds into χ.
//! - `model.json` leaves out the grid's `map`, `directions` and
//!   `solid_angles` (they follow from `q` and the projection; the page
//!   does not read them).
//!
//! ## A big coded model: a tile pyramid
//!
//! A coded model whose planes are tiled (an image past
//! [`TILED_SIDE`](crate::model::plane_coding::TILED_SIDE) pixels a side)
//! goes as a [`pyramid`](crate::web::pyramid) of tiles instead of `planes/`
//! and `bins.png`: `files.coefficients` says `dtype` `webp-pyramid` and
//! gives `tile`, `levels` (each level's width and height, level 0 the
//! image), `planes`, `code_levels`, `luma_offset`, `scale`, `offset` and
//! `pattern`, the name of a tile's plane image
//! (`tiles/{level}/{col}_{row}_{plane}.webp`); `files.bins` gives the
//! slot maps' `dtype` and `pattern` (`tiles/{level}/{col}_{row}.png`). The
//! page fetches only the tiles in view, at the level its zoom needs.
//! [`export_file`] reads such a model with its planes left coded, so the
//! export holds its per-pixel maps and a band of tiles a level, not every
//! pixel's codes.
//!
//! What a browser downloads, counted as every file but the page's three
//! and model.json's sky light maps (`skies`, the same for every model), is
//! then at most 1.1× the model file for an unaligned model (`tests/suite/web.rs`,
//! `coded_export_downloads_about_the_model_file`; the model file holds the
//! same images, its f16 bases and means, PNG maps and a header). An aligned
//! model's `rotated.bin` holds a rotated set of components per slot in use
//! (the file holds one per cluster), so its export is larger by about
//! (slots − K)·(P + 1)·planes·N·2 bytes.
//!
//! All binary files are little-endian. Light maps of the bundled skies are
//! stored in the JSON as the sky without its sun (per cell RGB, integrated
//! over the cell as [`LightMap`] holds it) plus the sun's direction and
//! irradiance, so the page adds the sun exactly as
//! [`LightMap::add_directional`] does, also when it turns the environment.

use crate::atomic::FolderKind;
use crate::color::auto_exposure_ev;
use crate::model::grid::HemisphereGrid;
use crate::model::{Coefficients, ColorBasis, Model};
use crate::progress::Progress;
use crate::synthesis::light::LightMap;
use crate::synthesis::light::sky::{Sky, SkyParams};
use crate::synthesis::relight::Relighter;
use crate::synthesis::rotated::RotatedComponents;
use crate::{Error, Result};
use half::f16;
use rayon::prelude::*;
use serde_json::json;
use std::path::{Path, PathBuf};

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
    crate::synthesis::light::sky::built_in_skies()
        .map(|(name, params)| NamedSky {
            name: name.into(),
            params,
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

/// The coefficients as the page's texture layers (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub enum CoefficientPlanes<T = f16> {
    /// f16 values (from f32 and f16 models, and clustered 8-bit ones), or
    /// their little-endian bytes (`T = [u8; 2]`).
    F16(Vec<T>),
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

/// Values `get(i)` of coefficients `[px][sets][P]` (i their index there) as
/// `sets·G` layers `[sets·G][px][4]`: layer `c·G + j` holds
/// κ(c, 4j … 4j + 3), components past P `zero`. Made straight from the
/// model's storage: a 12 Mpx model's f32 values would be 1.2 GB more.
fn lay_layers<T: Copy + Send + Sync>(
    px: usize,
    p: usize,
    g: usize,
    sets: usize,
    zero: T,
    get: impl Fn(usize) -> T + Sync,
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
                        *v = get((i * sets + c) * p + k);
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
    planes_as(model, f16::ZERO, |h| h)
}

/// [`coefficient_planes`] with each f16 value as `half` makes it (the value
/// or its bytes).
fn planes_as<T: Copy + Send + Sync>(
    model: &Model,
    zero: T,
    half: impl Fn(f16) -> T + Sync,
) -> CoefficientPlanes<T> {
    let p = model.info.components;
    let px = model.info.width * model.info.height;
    let g = groups(p);
    let sets = model.info.color.sets();
    let lay = |get: &(dyn Fn(usize) -> f16 + Sync)| {
        CoefficientPlanes::F16(lay_layers(px, p, g, sets, zero, |i| half(get(i))))
    };
    match &model.coefficients {
        // A clustered model's 8-bit codes have a scale and offset per
        // cluster; the page folds one per component into χ, so they go as
        // f16 values.
        Coefficients::U8 {
            codes,
            scale,
            offset,
        } if model.clusters() > 1 => {
            let cluster = &model.cluster;
            lay(&|i| {
                let at = cluster[i / (sets * p)] as usize * p + i % p;
                f16::from_f32(offset[at] + scale[at] * codes[i] as f32)
            })
        }
        Coefficients::F32(v) => lay(&|i| f16::from_f32(v[i])),
        Coefficients::F16(v) => lay(&|i| v[i]),
        Coefficients::U8 {
            codes,
            scale,
            offset,
        } => CoefficientPlanes::U8 {
            codes: lay_layers(px, p, g, sets, 0u8, |i| codes[i]),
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
    export_files_reporting(model, opts, &crate::progress::Silent)
}

/// [`export_files`], reporting the tile pyramid's progress, a row of tiles
/// a step, to `progress` (which may also stop it).
fn export_files_reporting(
    model: &Model,
    opts: &ExportOptions,
    progress: &dyn Progress,
) -> Result<Vec<WebFile>> {
    let i = &model.info;
    let grid = model.grid()?;
    let n = grid.len();
    let p = i.components;
    let g = groups(p);
    let rotated = RotatedComponents::new(model)?;

    // A coded model whose planes are tiled goes as a tile pyramid.
    let tiled = model
        .coded
        .as_ref()
        .filter(|c| c.tile < i.width.max(i.height));
    // Only such a model may come with its codes left in the planes
    // (`Model::load_planes_coded`): the pyramid decodes them a band at a time.
    let codes_held = match &model.coefficients {
        Coefficients::U8 { codes, .. } => !codes.is_empty(),
        _ => true,
    };
    if !codes_held && tiled.is_none() {
        return Err(Error::Invalid(
            "a model without its coefficients cannot be exported".into(),
        ));
    }
    // A big image's exposure is that of a pixel sample of about
    // EXPOSURE_PIXELS (a strided model: at 80 Mpx the 99th percentile of
    // luminance moved by at most 0.013 EV), not of a relighter holding a
    // second copy of every coefficient (3 GB at 80 Mpx). A pyramid's
    // sample is gathered as it is made, so its skies come after it.
    let step = ((i.width * i.height) as f64 / EXPOSURE_PIXELS as f64)
        .sqrt()
        .ceil()
        .max(1.0) as usize;
    let mut skies = Vec::new();
    if tiled.is_none() {
        let sample = (step > 1).then(|| model.strided(step));
        skies = skies_json(sample.as_ref().unwrap_or(model), &grid, opts)?;
    } else {
        check_sky_names(opts)?;
    }
    let coded = match tiled {
        Some(_) => None,
        None => coded_planes(model)?,
    };
    let (coeff_dtype, coeff_bytes, scale, offset) = match (&coded, &model.coefficients) {
        // A coded model's images go as they are; no layers are made.
        (Some(c), _) => (
            "webp",
            Vec::new(),
            Some(c.scale.clone()),
            Some(c.offset.clone()),
        ),
        (None, Coefficients::U8 { scale, offset, .. }) if tiled.is_some() => (
            "webp-pyramid",
            Vec::new(),
            Some(scale.clone()),
            Some(offset.clone()),
        ),
        (None, _) => match planes_as(model, [0u8; 2], f16::to_le_bytes) {
            CoefficientPlanes::F16(v) => ("f16", v.into_flattened(), None, None),
            CoefficientPlanes::U8 {
                codes,
                scale,
                offset,
            } => ("u8", codes, Some(scale), Some(offset)),
        },
    };
    let (rotated_bytes, mut rotated_entry) = rotated_file(model, &rotated, opts);
    // A clustered model's pixels name their slot directly (the page maps
    // a pixel's "bin" to its slot through `bins_used`: here 0, 1, 2, …).
    // So does a coded model's (its slot map is then a small PNG: 8-bit
    // while at most 256 slots are in use).
    let clustered = model.clusters() > 1 || model.coded.is_some();
    let pixel_bins: std::borrow::Cow<[u16]> = if clustered {
        (&rotated.pixel_slot[..]).into()
    } else {
        model.pixel_bins().into()
    };
    // Slot maps of a slot past 255 take two bytes a pixel (one kind for
    // all of a pyramid's tiles).
    let wide = pixel_bins.iter().any(|&v| v >= 256);
    let pyramid = match (tiled, &model.coefficients) {
        (Some(c), Coefficients::U8 { codes, .. }) => {
            let level0 = crate::web::pyramid::LevelZero {
                size: (i.width, i.height),
                planes: model.coefficients_per_pixel(),
                codes: codes_held.then_some(&codes[..]),
                pixel_slot: &pixel_bins,
                coded: c,
            };
            let p = crate::web::pyramid::pyramid(
                &level0,
                &move |v, w, h| slot_png(v, w, h, wide),
                step,
                progress,
            )?;
            let sample = model.strided_with_codes(step, p.sample)?;
            skies = skies_json(&sample, &grid, opts)?;
            Some((p.files, p.levels, p.tile))
        }
        (Some(_), _) => {
            return Err(Error::Invalid("a coded model without 8-bit codes".into()));
        }
        (None, _) => None,
    };
    let (bins_name, bins_dtype, bins_bytes) = if pyramid.is_some() {
        // Each tile's own (named by the pattern below).
        ("", slot_map_dtype(wide), Vec::new())
    } else if coded.is_some() {
        let (dtype, png) = slot_map_png(&pixel_bins, i.width, i.height)?;
        (SLOT_MAP_NAME, dtype, png)
    } else {
        let raw = pixel_bins.iter().flat_map(|b| b.to_le_bytes()).collect();
        ("bins.bin", "u16", raw)
    };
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
    rotated_entry["shape"] = rotated_shape.into();
    let grid_json = grid_json(model, &grid, coded.is_none() && pyramid.is_none());
    let mut coefficients = coefficients_entry(
        coded.as_ref(),
        coeff_dtype,
        g,
        [coefficient_layers(model), i.height, i.width, 4],
        scale,
        offset,
    );
    let mut bins = json!({
        "name": bins_name,
        "dtype": bins_dtype,
        "shape": [i.height, i.width],
    });
    if let Some((_, levels, tile)) = &pyramid {
        use crate::model::plane_coding::{CODE_LEVELS, LUMA_OFFSET};
        use crate::web::pyramid::{IMAGE_PATTERN, SLOTS_PATTERN};
        coefficients["planes"] = model.coefficients_per_pixel().into();
        coefficients["code_levels"] = CODE_LEVELS.into();
        coefficients["luma_offset"] = LUMA_OFFSET.into();
        coefficients["tile"] = (*tile).into();
        coefficients["levels"] = levels
            .iter()
            .map(|&(w, h)| [w, h])
            .collect::<Vec<_>>()
            .into();
        coefficients["pattern"] = IMAGE_PATTERN.into();
        bins["name"] = serde_json::Value::Null;
        bins["pattern"] = SLOTS_PATTERN.into();
    }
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
        "quantization": model.quantization().name(),
        "input_encoding": i.input_encoding.name(),
        "grid": grid_json,
        "files": {
            "rotated": rotated_entry,
            "coefficients": coefficients,
            "bins": bins,
        },
        "slot_cluster": rotated.slot_cluster,
        "skies": skies,
        "default_light": [0.5, -0.45, 0.74],
    });
    let json_bytes =
        serde_json::to_vec(&description).map_err(|e| Error::Invalid(format!("model.json: {e}")))?;
    let mut files = vec![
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
    ];
    if let Some((tiles, _, _)) = pyramid {
        files.extend(tiles);
        return Ok(files);
    }
    files.push(WebFile {
        name: bins_name.into(),
        bytes: bins_bytes,
    });
    match coded {
        Some(c) => files.extend(c.files),
        None => files.push(WebFile {
            name: "coefficients.bin".into(),
            bytes: coeff_bytes,
        }),
    }
    Ok(files)
}

/// Pixels past which a sky's exposure is measured on a strided sample of
/// the image (4 Mpx: the largest image coded whole).
pub const EXPOSURE_PIXELS: usize =
    crate::model::plane_coding::TILED_SIDE * crate::model::plane_coding::TILED_SIDE;

/// Refuses a sky name that is not unique letters, digits, `-` and `_`.
fn check_sky_names(opts: &ExportOptions) -> Result<()> {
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
    Ok(())
}

/// The built-in skies of `opts` as `model.json` gives them (each with
/// its light maps and an exposure for the page to start at, measured on
/// `sample`: the model, or a sample of a big one's pixels); an error for a
/// name that is not unique letters, digits, `-` and `_`.
fn skies_json(
    sample: &Model,
    grid: &HemisphereGrid,
    opts: &ExportOptions,
) -> Result<Vec<serde_json::Value>> {
    let p = sample.info.components;
    check_sky_names(opts)?;
    let relighter = if opts.skies.is_empty() {
        None
    } else {
        Some(Relighter::new(sample)?)
    };
    let skies = opts
        .skies
        .iter()
        .map(|s| -> Result<serde_json::Value> {
            let maps = sky_maps(grid, s.params);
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
    // The relighter's copy of the coefficients goes before the page's
    // layers are made (at 80 Mpx each is some 2–5 GB).
    drop(relighter);
    Ok(skies)
}

/// `rotated.bin` and its entry in `model.json`: the components rotated to
/// every slot in use, in f16 or f32, or a coded model's own 8-bit rows.
fn rotated_file(
    model: &Model,
    rotated: &RotatedComponents,
    opts: &ExportOptions,
) -> (Vec<u8>, serde_json::Value) {
    // A coded model with 8-bit bases, unaligned (each slot's components are
    // its cluster's basis rows): the model's own codes go, and each row's
    // offset and scale, with the mean rows in f16, so the page relights
    // from the values the CLI does and the download stays near the file.
    let eight_bit_rows = match model.coded.as_ref().and_then(|c| c.basis_8bit.as_ref()) {
        Some(params) if opts.rotated == Precision::F16 => eight_bit_rotated(model, rotated, params),
        _ => None,
    };
    let rotated_bytes: Vec<u8> = match (&eight_bit_rows, opts.rotated) {
        (Some((bytes, _)), _) => bytes.clone(),
        (None, Precision::F16) => rotated
            .data
            .iter()
            .flat_map(|&x| f16::from_f32(x).to_le_bytes())
            .collect(),
        (None, Precision::F32) => rotated.data.iter().flat_map(|x| x.to_le_bytes()).collect(),
    };
    let mut rotated_entry = json!({
        "name": "rotated.bin",
        "dtype": opts.rotated.name(),
    });
    if let Some((_, params)) = &eight_bit_rows {
        rotated_entry["dtype"] = "u8-rows".into();
        rotated_entry["row_offset"] = params.iter().map(|p| p[0]).collect::<Vec<f32>>().into();
        rotated_entry["row_scale"] = params.iter().map(|p| p[1]).collect::<Vec<f32>>().into();
    }
    (rotated_bytes, rotated_entry)
}

/// `model.json`'s grid: its size, projection and cells (with the cells'
/// map points, directions and solid angles unless `full` is false).
fn grid_json(model: &Model, grid: &HemisphereGrid, full: bool) -> serde_json::Value {
    let i = &model.info;
    let cells = grid.cells();
    let mut grid_json = json!({
        "q": i.q,
        "projection": i.projection.name(),
        "rows": cells.iter().map(|c| c.row).collect::<Vec<_>>(),
        "cols": cells.iter().map(|c| c.col).collect::<Vec<_>>(),
        "covered": model.covered.iter().map(|&c| c as u8).collect::<Vec<_>>(),
    });
    // The cells' map points, directions and solid angles follow from q and
    // the projection and the page does not read them: a coded export, whose
    // download is meant to stay near its model file's, leaves them out.
    if full {
        grid_json["map"] = f32s(cells.iter().flat_map(|c| c.map)).into();
        grid_json["directions"] = f32s(cells.iter().flat_map(|c| c.direction)).into();
        grid_json["solid_angles"] = f32s(cells.iter().map(|c| c.solid_angle)).into();
    }
    grid_json
}

/// `rotated.bin` of dtype `u8-rows` for a model with 8-bit bases
/// (`params`, per cluster and component): per slot its P component rows
/// as the model's 8-bit codes (`[P][planes · N]`), then its mean row in
/// f16 (`[planes · N]`, 2 bytes a value), with each slot's row offsets
/// and scales (`[slots][P]`). `None` where a slot's rows are not its
/// cluster's basis rows (an aligned model's rotated components).
fn eight_bit_rotated(
    model: &Model,
    rotated: &RotatedComponents,
    params: &[[f32; 2]],
) -> Option<(Vec<u8>, Vec<[f32; 2]>)> {
    use crate::model::{basis_code, basis_value};
    let p = rotated.components;
    let row = rotated.planes * rotated.cells;
    if row == 0 || model.basis_row() != row {
        return None;
    }
    let mut bytes = Vec::with_capacity(rotated.slot_cluster.len() * (p + 2) * row);
    let mut slot_params = Vec::with_capacity(rotated.slot_cluster.len() * p);
    for (s, &c) in rotated.slot_cluster.iter().enumerate() {
        let at = s * (p + 1) * row;
        for k in 0..p {
            let param = *params.get(c as usize * p + k)?;
            let values = &rotated.data[at + k * row..at + (k + 1) * row];
            let basis = model.basis.get((c as usize * p + k) * row..)?.get(..row)?;
            if values != basis {
                return None;
            }
            bytes.extend(values.iter().map(|&v| basis_code(v, param)));
            debug_assert!(
                values
                    .iter()
                    .all(|&v| basis_value(basis_code(v, param), param) == v)
            );
            slot_params.push(param);
        }
        let mean = &rotated.data[at + p * row..at + (p + 1) * row];
        bytes.extend(mean.iter().flat_map(|&x| f16::from_f32(x).to_le_bytes()));
    }
    Some((bytes, slot_params))
}

/// Folder of a coded model's plane images in the export.
pub const PLANES_FOLDER: &str = "planes";
/// Name of a coded model's per-pixel slot map in the export.
pub const SLOT_MAP_NAME: &str = "bins.png";

/// Name of the image of plane `plane`, tile `tile` in the export.
pub fn plane_image_name(plane: usize, tile: usize) -> String {
    format!("{PLANES_FOLDER}/{plane}_{tile}.webp")
}

/// A coded model's planes as the page downloads them.
struct CodedExport {
    /// The images, one file each, named by [`plane_image_name`].
    files: Vec<WebFile>,
    /// The tiles of a plane: (x, y, w, h) in raster order.
    tiles: Vec<(usize, usize, usize, usize)>,
    /// Scale and offset `[K][P]`.
    scale: Vec<f32>,
    offset: Vec<f32>,
    planes: usize,
}

fn coded_planes(model: &Model) -> Result<Option<CodedExport>> {
    use crate::model::plane_coding::tiles;
    let Some(coded) = &model.coded else {
        return Ok(None);
    };
    let Coefficients::U8 { scale, offset, .. } = &model.coefficients else {
        return Err(Error::Invalid("a coded model without 8-bit codes".into()));
    };
    let planes = model.info.color.sets() * model.info.components;
    let parts = tiles(model.info.width, model.info.height, coded.tile);
    if coded.images.len() != planes * parts.len() {
        return Err(Error::Invalid(format!(
            "a coded model with {} images for {planes} planes of {} tiles",
            coded.images.len(),
            parts.len()
        )));
    }
    let files = coded
        .images
        .iter()
        .enumerate()
        .map(|(j, img)| WebFile {
            name: plane_image_name(j / parts.len(), j % parts.len()),
            bytes: img.clone(),
        })
        .collect();
    Ok(Some(CodedExport {
        files,
        tiles: parts,
        scale: scale.clone(),
        offset: offset.clone(),
        planes,
    }))
}

/// `model.json`'s `files.coefficients`: the texture layers' shape (which
/// the page fills from the plane images of a coded model) and, for a coded
/// model, the images and how their red channel gives the codes.
fn coefficients_entry(
    coded: Option<&CodedExport>,
    dtype: &str,
    groups: usize,
    shape: [usize; 4],
    scale: Option<Vec<f32>>,
    offset: Option<Vec<f32>>,
) -> serde_json::Value {
    use crate::model::plane_coding::{CODE_LEVELS, LUMA_OFFSET};
    let mut e = json!({
        "name": if coded.is_some() { serde_json::Value::Null } else { "coefficients.bin".into() },
        "dtype": dtype,
        "groups": groups,
        "shape": shape,
        "scale": scale,
        "offset": offset,
    });
    if let Some(c) = coded {
        e["planes"] = c.planes.into();
        e["tiles"] = c
            .tiles
            .iter()
            .map(|t| [t.0, t.1, t.2, t.3])
            .collect::<Vec<_>>()
            .into();
        e["images"] = c
            .files
            .iter()
            .map(|f| f.name.clone())
            .collect::<Vec<_>>()
            .into();
        e["code_levels"] = CODE_LEVELS.into();
        e["luma_offset"] = LUMA_OFFSET.into();
    }
    e
}

/// A coded model's per-pixel slots (the `bins` the page maps through
/// `bins_used`) as a lossless PNG the browser decodes: 8-bit grey
/// (`png-grey8`: value = R) when every value is below 256, else 8-bit RGB
/// (`png-rgb16`: value = 256·R + G, B = 0).
fn slot_map_png(values: &[u16], w: usize, h: usize) -> Result<(&'static str, Vec<u8>)> {
    let wide = values.iter().any(|&v| v >= 256);
    Ok((slot_map_dtype(wide), slot_png(values, w, h, wide)?))
}

/// The `dtype` of slot maps of values to 65535 (`wide`) or below 256.
fn slot_map_dtype(wide: bool) -> &'static str {
    if wide { "png-rgb16" } else { "png-grey8" }
}

/// A slot map as [`slot_map_png`] codes it, the kind (`wide`) given.
fn slot_png(values: &[u16], w: usize, h: usize, wide: bool) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    if !wide {
        return crate::model::plane_coding::encode_map(values, w, h);
    }
    let fail = |e: image::ImageError| Error::Invalid(format!("PNG coding of a {w}×{h} map: {e}"));
    let mut out = Vec::new();
    let rgb: Vec<u8> = values
        .iter()
        .flat_map(|&v| [(v >> 8) as u8, v as u8, 0])
        .collect();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Best,
        image::codecs::png::FilterType::Adaptive,
    )
    .write_image(&rgb, w as u32, h as u32, image::ExtendedColorType::Rgb8)
    .map_err(fail)?;
    Ok(out)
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
    export_reporting(model, dir, opts, &crate::progress::Silent)
}

/// [`export`], reporting progress to `progress`.
fn export_reporting(
    model: &Model,
    dir: &Path,
    opts: &ExportOptions,
    progress: &dyn Progress,
) -> Result<ExportSummary> {
    // Refused before the work, not after.
    crate::atomic::check_folder_output(dir, &WEB_FOLDER)?;
    let files = export_files_reporting(model, opts, progress)?;
    let bins_used = bins_in_use(model);
    write_files(dir, &WEB_FOLDER, &files)?;
    Ok(ExportSummary {
        files: files
            .iter()
            .map(|f| (dir.join(&f.name), f.bytes.len() as u64))
            .collect(),
        bins_used,
    })
}

/// [`export`] of the model file at `path` (any file
/// [`crate::model::load_model`] reads). A coded model whose planes are
/// tiled is read with its planes left coded and decoded a row of tiles at
/// a time as its pyramid is made: what the export holds is then the
/// per-pixel maps and a band of tiles a level, not every pixel's codes (3
/// GB at 80 Mpx). The folder is the same as [`export`] of the loaded model.
/// The pyramid's progress goes to `progress`, a row of tiles a step.
pub fn export_file(
    path: &Path,
    dir: &Path,
    opts: &ExportOptions,
    progress: &dyn Progress,
) -> Result<ExportSummary> {
    crate::atomic::check_folder_output(dir, &WEB_FOLDER)?;
    let model = crate::model::load_model_planes_coded(path)?;
    export_reporting(&model, dir, opts, progress)
}

/// How many angle bins the pixels use (without rotating anything).
fn bins_in_use(model: &Model) -> usize {
    // The map read in place (an unaligned model's pixels are all bin 0).
    if model.angle_bins.is_empty() {
        return usize::from(model.info.width * model.info.height > 0);
    }
    let mut seen = vec![false; model.info.angle_bins.max(1)];
    for &b in &model.angle_bins {
        if let Some(s) = seen.get_mut(b as usize) {
            *s = true;
        }
    }
    seen.iter().filter(|&&s| s).count()
}

/// The web viewer's folder, as [`export`] writes it (and may replace).
pub const WEB_FOLDER: FolderKind = FolderKind {
    what: "web viewer folder (export-web)",
    owns: |name| {
        matches!(
            name,
            "index.html"
                | "viewer.js"
                | "style.css"
                | "model.json"
                | PLANES_FOLDER
                | SLOT_MAP_NAME
                | crate::web::pyramid::TILES_FOLDER
        ) || name.ends_with(".bin")
    },
};

/// Writes `files` as folder `dir`, whole ([`crate::atomic::write_folder`]):
/// a new folder, or one of `kind` that it replaces; on any error `dir` is
/// as it was.
pub fn write_files(dir: &Path, kind: &FolderKind, files: &[WebFile]) -> Result<()> {
    crate::atomic::write_folder(dir, kind, |tmp| {
        let folders: std::collections::BTreeSet<&str> = files
            .iter()
            .filter_map(|f| f.name.rsplit_once('/').map(|(folder, _)| folder))
            .collect();
        for folder in folders {
            let folder = tmp.join(folder);
            std::fs::create_dir_all(&folder).map_err(|e| Error::io(&folder, e))?;
        }
        // New files get the usual mode (0666 less the umask), so a web
        // server running as another user can read them.
        let paths: Vec<(std::path::PathBuf, &[u8])> = files
            .iter()
            .map(|f| (tmp.join(&f.name), &f.bytes[..]))
            .collect();
        crate::atomic::write_many_in_new_folder(&paths)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::tests::tiny_model;
    use crate::model::{Alignment, Quantization};
    use crate::web::serve::Site;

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
                let clustered = |m: Model, k| crate::model::tests::clustered(&m, k);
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

    /// `m` with its coefficients re-quantised for plane coding (one step per
    /// cluster and component) and coded as WebP planes.
    fn coded(mut m: Model) -> Model {
        let values = m.coefficients_f32();
        m.coefficients = Coefficients::quantize_clustered(
            values,
            m.info.components,
            m.info.color.sets(),
            &m.cluster,
            m.clusters(),
            Quantization::Webp,
        );
        m.code_planes(80).unwrap();
        m
    }

    /// A coded model's export holds the model's own WebP images, byte for
    /// byte (named `planes/S_T.webp`, listed in model.json), its scale and
    /// offset per cluster, the slots as a PNG and each slot's cluster; no
    /// coefficients.bin and no bins.bin.
    #[test]
    fn coded_export_ships_the_models_own_images() {
        use crate::model::plane_coding::{decode_map, tiles};
        use crate::model::tests::clustered;
        let opts = ExportOptions {
            skies: Vec::new(),
            ..ExportOptions::default()
        };
        for model in [
            coded(tiny_model(Quantization::F32, Alignment::MajorAxis)),
            coded(clustered(
                &tiny_joint_model(Quantization::F32, Alignment::None),
                2,
            )),
            coded(clustered(
                &tiny_model(Quantization::F32, Alignment::MajorAxis),
                3,
            )),
        ] {
            let files = export_files(&model, &opts).unwrap();
            let file = |name: &str| files.iter().find(|f| f.name == name).map(|f| &f.bytes);
            assert!(file("coefficients.bin").is_none());
            assert!(file("bins.bin").is_none());
            let j: serde_json::Value = serde_json::from_slice(file("model.json").unwrap()).unwrap();
            assert_eq!(j["quantization"], "webp");
            let c = &j["files"]["coefficients"];
            assert_eq!(c["dtype"], "webp");
            let coded = model.coded.as_ref().unwrap();
            let names = c["images"].as_array().unwrap();
            assert_eq!(names.len(), coded.images.len());
            let planes = model.info.color.sets() * model.info.components;
            assert_eq!(c["planes"], planes);
            let parts = tiles(model.info.width, model.info.height, coded.tile);
            assert_eq!(c["tiles"].as_array().unwrap().len(), parts.len());
            for (at, (name, image)) in names.iter().zip(&coded.images).enumerate() {
                let name = name.as_str().unwrap();
                assert_eq!(name, plane_image_name(at / parts.len(), at % parts.len()));
                assert_eq!(
                    file(name).unwrap(),
                    image,
                    "{name} is not the model's image"
                );
            }
            // Every file of the folder is named in model.json or is the page.
            assert_eq!(files.len(), 4 + 2 + coded.images.len());
            let Coefficients::U8 { scale, offset, .. } = &model.coefficients else {
                panic!("coded models hold 8-bit codes");
            };
            let back = |v: &serde_json::Value| -> Vec<f32> {
                v.as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap() as f32)
                    .collect()
            };
            assert_eq!(&back(&c["scale"]), scale);
            assert_eq!(&back(&c["offset"]), offset);
            assert_eq!(scale.len(), model.clusters() * model.info.components);
            let rot = RotatedComponents::new(&model).unwrap();
            assert_eq!(j["files"]["bins"]["name"], SLOT_MAP_NAME);
            assert_eq!(j["files"]["bins"]["dtype"], "png-grey8");
            let (w, h) = (model.info.width, model.info.height);
            let slots = decode_map(file(SLOT_MAP_NAME).unwrap(), w, h, "slots").unwrap();
            assert_eq!(slots, rot.pixel_slot);
            let used: Vec<u16> = (0..rot.slots() as u16).collect();
            assert_eq!(j["bins_used"], json!(used));
            assert_eq!(j["slot_cluster"], json!(rot.slot_cluster));
        }
    }

    /// A clustered coded model whose planes are coded in tiles of 2
    /// (several per plane) from its codes at quality 100 (so its coarse
    /// levels are coded at 100 too).
    fn tiled_coded_model() -> Model {
        use crate::model::tests::clustered;
        let mut model = coded(clustered(
            &tiny_model(Quantization::F32, Alignment::MajorAxis),
            3,
        ));
        // Tiles of 2 (coarse levels are coded at the model's quality).
        crate::model::tests::retile(&mut model, 2, 100);
        model
    }

    #[test]
    fn a_tiled_model_file_exports_as_the_loaded_model_does() {
        // Read with its planes left coded, a band of tiles decoded at a
        // time: the same folder, the skies' exposures included.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tiled.safetensors");
        tiled_coded_model().save(&path).unwrap();
        let opts = ExportOptions::default();
        assert!(!opts.skies.is_empty());
        let planes_left = Model::load_planes_coded(&path).unwrap();
        let Coefficients::U8 { codes, .. } = &planes_left.coefficients else {
            panic!("coded models hold 8-bit codes");
        };
        assert!(codes.is_empty());
        let whole = Model::load(&path).unwrap();
        let a = export_files(&planes_left, &opts).unwrap();
        let b = export_files(&whole, &opts).unwrap();
        let names = |f: &[WebFile]| f.iter().map(|f| f.name.clone()).collect::<Vec<_>>();
        assert_eq!(names(&a), names(&b));
        for (x, y) in a.iter().zip(&b) {
            assert!(x.bytes == y.bytes, "{} differs", x.name);
        }
        export_file(
            &path,
            &dir.path().join("web"),
            &opts,
            &crate::progress::Silent,
        )
        .unwrap();
        let json = std::fs::read(dir.path().join("web/model.json")).unwrap();
        assert!(json == b.iter().find(|f| f.name == "model.json").unwrap().bytes);
        // A tile that does not decode to its size is named when the
        // pyramid decodes it.
        let mut damaged = planes_left.clone();
        let images = &mut damaged.coded.as_mut().unwrap().images;
        images[0] = crate::model::plane_coding::encode_tile(&[0; 25], 5, 5, 90).unwrap();
        let e = export_files(&damaged, &opts).unwrap_err().to_string();
        assert!(e.contains("plane 0, tile 0"), "{e}");
        // A model without its codes that is not tiled is refused, not
        // exported empty.
        let mut m = whole.without_values();
        m.coded = whole.coded.clone();
        m.coded.as_mut().unwrap().tile = crate::model::plane_coding::MAX_TILE;
        let e = export_files(&m, &opts).unwrap_err().to_string();
        assert!(e.contains("without its coefficients"), "{e}");
    }

    #[test]
    fn a_tiled_model_file_exports_for_relight_as_the_loaded_model_does() {
        // The relighter lays the codes out from the planes: the same
        // folder as from the decoded codes, single image and Deep Zoom.
        use crate::web::relight_format::tests::folder;
        use crate::web::relight_format::{
            RelightLayout, RelightOptions, export_relight, export_relight_file,
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tiled.safetensors");
        tiled_coded_model().save(&path).unwrap();
        for layout in [RelightLayout::Image, RelightLayout::DeepZoom] {
            let opts = RelightOptions {
                resolution: 5,
                layout,
                ..RelightOptions::default()
            };
            let (a, b) = (dir.path().join("a"), dir.path().join("b"));
            let silent = &crate::progress::Silent;
            export_relight_file(&path, &a, &opts, silent).unwrap();
            export_relight(Model::load(&path).unwrap(), &b, &opts, silent).unwrap();
            let (fa, fb) = (folder(&a), folder(&b));
            assert!(fa.len() > 3);
            assert!(fa == fb, "{layout:?}");
            std::fs::remove_dir_all(&a).unwrap();
            std::fs::remove_dir_all(&b).unwrap();
        }
    }

    /// A coded model whose planes are tiled goes as a pyramid: level 0 the
    /// model's images, level 1 its halved codes coded anew, each tile's
    /// slots a PNG, and model.json naming them by pattern.
    #[test]
    fn tiled_coded_model_exports_a_pyramid() {
        use crate::model::plane_coding::{decode_map, decode_tile, tiles};
        use crate::web::pyramid::{halve, image_name, slots_name};
        let opts = ExportOptions {
            skies: Vec::new(),
            ..ExportOptions::default()
        };
        let model = tiled_coded_model();
        let (w, h) = (model.info.width, model.info.height);
        let planes = model.coefficients_per_pixel();
        let Coefficients::U8 { codes, .. } = &model.coefficients else {
            panic!("coded models hold 8-bit codes");
        };
        let parts = tiles(w, h, 2);
        let images = model.coded.as_ref().unwrap().images.clone();
        let files = export_files(&model, &opts).unwrap();
        let file = |name: &str| files.iter().find(|f| f.name == name).map(|f| &f.bytes);
        for gone in ["coefficients.bin", "bins.bin", SLOT_MAP_NAME] {
            assert!(file(gone).is_none(), "{gone}");
        }
        let j: serde_json::Value = serde_json::from_slice(file("model.json").unwrap()).unwrap();
        let c = &j["files"]["coefficients"];
        assert_eq!(c["dtype"], "webp-pyramid");
        assert_eq!(c["tile"], 2);
        assert_eq!(c["planes"], planes);
        let levels = crate::web::pyramid::levels(w, h, 2);
        assert_eq!(levels.len(), 2, "{levels:?}");
        assert_eq!(
            c["levels"],
            json!(levels.iter().map(|&(a, b)| [a, b]).collect::<Vec<_>>())
        );
        assert_eq!(c["pattern"], crate::web::pyramid::IMAGE_PATTERN);
        assert_eq!(
            j["files"]["bins"]["pattern"],
            crate::web::pyramid::SLOTS_PATTERN
        );
        assert_eq!(j["files"]["bins"]["dtype"], "png-grey8");
        for (at, image) in images.iter().enumerate() {
            let (x0, y0, _, _) = parts[at % parts.len()];
            let name = image_name(0, x0 / 2, y0 / 2, at / parts.len());
            assert_eq!(file(&name), Some(image), "{name} is not the model's image");
        }
        let rot = RotatedComponents::new(&model).unwrap();
        for &(x0, y0, tw, th) in &parts {
            let got =
                decode_map(file(&slots_name(0, x0 / 2, y0 / 2)).unwrap(), tw, th, "s").unwrap();
            let want: Vec<u16> = (y0..y0 + th)
                .flat_map(|y| (x0..x0 + tw).map(move |x| (y, x)))
                .map(|(y, x)| rot.pixel_slot[y * w + x])
                .collect();
            assert_eq!(got, want);
        }
        // Level 1, one tile: the halved codes within the coding's error.
        let half = halve(codes, &rot.pixel_slot, (w, h), planes);
        let (lw, lh) = levels[1];
        let slots = decode_map(file(&slots_name(1, 0, 0)).unwrap(), lw, lh, "s").unwrap();
        assert_eq!(slots, half.slots);
        for plane in 0..planes {
            let mut back = vec![0u8; lw * lh];
            decode_tile(
                file(&image_name(1, 0, 0, plane)).unwrap(),
                lw,
                lh,
                &mut back,
                "t",
            )
            .unwrap();
            for (i, &b) in back.iter().enumerate() {
                let want = half.codes[i * planes + plane] as i32;
                assert!(
                    (b as i32 - want).abs() <= 3,
                    "plane {plane}: {b} for {want}"
                );
            }
        }
        // The page's three, model.json, rotated.bin; level 0 and 1 tiles.
        assert_eq!(
            files.len(),
            5 + images.len() + parts.len() + planes + 1,
            "{:?}",
            files.iter().map(|f| &f.name).collect::<Vec<_>>()
        );
    }

    /// Past 256 slots the slot map is RGB: value = 256·R + G.
    #[test]
    fn wide_slot_maps_are_rgb() {
        let values: Vec<u16> = (0..12).map(|i| i * 97).collect();
        let (dtype, png) = slot_map_png(&values, 4, 3).unwrap();
        assert_eq!(dtype, "png-rgb16");
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        let back: Vec<u16> = img
            .pixels()
            .map(|p| 256 * p[0] as u16 + p[1] as u16)
            .collect();
        assert_eq!(back, values);
    }

    #[test]
    fn sky_split_adds_up() {
        let grid = HemisphereGrid::new(9, crate::model::grid::Projection::Equidistant).unwrap();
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
