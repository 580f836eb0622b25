//! # eigenlight
//!
//! PCA-compressed relightable images from one-light-at-a-time (OLAT) image
//! stacks, after Olsson, Hast and Ynnerman, "A Novel Approach to Compress
//! Reflection Functions Based on PCA" (SIGRAD 2005).
//!
//! The crate in layers: each module imports only those below it (and the
//! shared basics each other), never in a circle; `tests/suite/architecture.rs`
//! holds the code to it. The picture, top to bottom:
//!
//! ```text
//!  cli (the binary: one file per command)
//!  ─────────────────────────────────────────────────────────────────────────
//!  eval/  reference ─ experiment ─ report, plot; rti (PTM/HSH/SH fits)
//!  web/   export, pyramid (viewer folder) ─ relight_format, pictures (OpenLIME) ─ serve
//!  ─────────────────────────────────────────────────────────────────────────
//!  precompute/  interpolate ─ align ─ basis ─ cluster ─ compress ─ nonnegative
//!               fold, fixed_cells, project_rows; choose (cross-validation,
//!               budget); normals (photometric stereo); tiles (row tiles)
//!  scene/       the built-in ray tracer (datasets with known truth)
//!  ─────────────────────────────────────────────────────────────────────────
//!  input/  lp, dome, dataset,            synthesis/  light/ (probe, sky, sun,
//!          imageio (exr, pfm, hdr,                   recipe), rotated, relight,
//!          display, float_tiff)                      kernel (scalar, AVX2)
//!  ─────────────────────────────────────────────────────────────────────────
//!  model/  grid, rotation, the model (settings, coefficients, read, write),
//!          plane_coding, rti (fixed bases), legacy (.ptm, .rti), load_model
//!  ─────────────────────────────────────────────────────────────────────────
//!  shared basics: image, color, metrics, vec3, error, files, atomic, progress,
//!                 named
//! ```
//!
//! Data flow: input reads a dataset, precompute makes a model of it,
//! synthesis relights a model; the model (and its file) is the vocabulary
//! both halves share, so input and synthesis do not know each other.
//!
//! - [`model`] is the shared vocabulary: [`model::grid`] (the Q×Q
//!   hemisphere disc), [`model::rotation`] (angle bins and the band-limited
//!   rotation of maps), the model type, its settings, stored coefficients
//!   and file ([`model::Model`], [`model::Quantization`], …),
//!   [`model::plane_coding`] (a coded model's WebP planes and PNG maps),
//!   [`model::rti`] (the PTM/HSH/SH bases, their solver, and models of a
//!   fixed basis), [`model::legacy`] (legacy RTI files, `.ptm` and HSH
//!   `.rti`, as models) and [`model::load_model`] (any model file, the
//!   format told by its content).
//! - [`input`] reads what users have: [`input::lp`] (light files),
//!   [`input::dome`] (RTI dome geometry), [`input::dataset`] (an OLAT stack,
//!   read band by band, and writing one: opening it; its staging file, band
//!   planning and reading, pixel sampling, grid matching and writing each
//!   in a file of their own), [`input::imageio`] (picture files).
//! - [`synthesis`] is the paper's second half: [`synthesis::light`] (light
//!   maps from probes, [`synthesis::light::sky`], [`synthesis::light::sun`]
//!   and [`synthesis::light::recipe`], the lighting a command asks for),
//!   [`synthesis::rotated`] (the components rotated to each angle bin),
//!   [`synthesis::relight`] (eigen-numbers and frames), [`synthesis::kernel`]
//!   (the per-pixel sum, scalar and AVX2).
//! - [`precompute`] is the paper's first half: [`precompute::interpolate`]
//!   (samples → reflection maps), [`precompute::align`] (the major axis of
//!   a map), [`precompute::basis`] (PCA), [`precompute::cluster`] (clustered
//!   PCA), [`precompute::choose`] (cross-validated choice under a byte
//!   budget), [`precompute::compress`] (the pipeline in stages: plan,
//!   pass 1, bases, projectors, fold, pass 2, storage; its band source,
//!   projection, clustering, fitted fold, shared bases and spill file each
//!   in a file of their own),
//!   [`precompute::project_rows`] (the clustered pixels' projection kernel),
//!   [`precompute::fixed_cells`] (dense interpolation weights in 16-bit
//!   fixed point), [`precompute::fold`] (the projection folded into the
//!   interpolation: coefficients from the light samples),
//!   [`precompute::nonnegative`] (the non-negative refit),
//!   [`precompute::normals`] (photometric stereo: normal and albedo maps),
//!   [`precompute::tiles`] (one capture's compression split into row tiles
//!   between machines: a shared stage, tiles, the assembly).
//! - [`scene`]: the built-in ray tracer, and [`scene::noise`] (a camera's
//!   shot and read noise on its images).
//! - [`eval`] measures: [`eval::reference`], [`eval::experiment`],
//!   [`eval::report`], [`eval::plot`], [`eval::rti`] (PTM/HSH/SH fits as
//!   baselines).
//! - [`web`] shows: [`web::export`](mod@web::export) (the WebGL viewer's folder;
//!   a big coded model's planes as a [`web::pyramid`] of tiles),
//!   [`web::relight_format`] (the relight / OpenLIME folder, and its reader),
//!   `web::pictures` (crate-private: JPEGs and Deep Zoom pyramids written
//!   band by band of rows, for the exports of big images) and
//!   [`web::serve`](mod@web::serve) (the server behind `eigenlight view`).
//! - Shared basics: [`image`] (the RGB picture both halves use, and the
//!   largest one read), [`color`] (sRGB and display tone maps, exposure),
//!   [`metrics`] (PSNR, SSIM, ꟻLIP: for the choice and the evaluation),
//!   [`files`] (the rules for every file read or written: regular files
//!   within a bound, outputs never over inputs, writes through links),
//!   [`atomic`] (file and folder writes, all or nothing), [`error`] (and how
//!   messages quote paths and text), [`progress`], [`vec3`], [`named`] (the
//!   enums chosen by name: each value's name written once, for the model
//!   file, the command line and the Python package).
//!
//! Numeric kernels take and return plain typed data; file formats live at the
//! edges ([`input::imageio`], [`input::lp`], [`model`], [`model::legacy`]).
//! Conventions (frames, grid, colour, the model file) are in
//! `docs/design.md`.

// Numeric kernels index several arrays in step; ranges read better there.
#![allow(clippy::needless_range_loop)]

pub mod atomic;
pub mod color;
pub mod error;
pub mod eval;
pub mod files;
pub mod image;
pub mod input;
pub mod metrics;
pub mod model;
pub mod named;
pub mod precompute;
pub mod progress;
pub mod scene;
pub mod synthesis;
#[cfg(test)]
mod testing;
pub mod vec3;
pub mod web;

pub use error::{Error, Result};
