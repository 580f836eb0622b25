//! # eigenlight
//!
//! PCA-compressed relightable images from one-light-at-a-time (OLAT) image
//! stacks, after Olsson, Hast and Ynnerman, "A Novel Approach to Compress
//! Reflection Functions Based on PCA" (SIGRAD 2005).
//!
//! The crate in one picture: the two halves of the paper, the input they
//! read, and what measures and shows their results.
//!
//! ```text
//!  input/                precompute/                          synthesis/
//!  lp ─┐                 grid ─ interpolate ─ align ─ basis    light/ (probe, sky, sun, recipe)
//!  dome┼─ dataset ──────▶ cluster ─ compress ─ nonnegative ─▶ model ─▶ rotated ─ relight ─ kernel ─▶ image
//!  imageio ┘ (exr, pfm,  choose (cross-validation, budget) ┘
//!           hdr, display,
//!           float_tiff)
//!  legacy (.ptm, .rti: RTI fits as models) ─────────────────────▶ model
//!  scene/ (built-in ray tracer: datasets with known truth)
//!  eval/  reference (uncompressed relight) ─ experiment ─ report, plot; metrics; rti (PTM/HSH/SH)
//!  web/   export (viewer folder) ─ relight_format, pictures (OpenLIME folder) ─ serve (static server)
//! ```
//!
//! - [`input`] reads what users have: [`input::lp`] (light files),
//!   [`input::dome`] (RTI dome geometry), [`input::dataset`] (an OLAT stack,
//!   read band by band, and writing one), [`input::imageio`] (picture files;
//!   [`input::imageio::color`] exposure and colour helpers), [`input::legacy`]
//!   (legacy RTI files, `.ptm` and HSH `.rti`, as models).
//! - [`precompute`] is the paper's first half: [`precompute::grid`] (the
//!   Q×Q hemisphere disc), [`precompute::interpolate`] (samples → reflection
//!   maps), [`precompute::align`] (major-axis rotation), [`precompute::basis`]
//!   (PCA), [`precompute::cluster`] (clustered PCA), [`precompute::choose`]
//!   (cross-validated choice under a byte budget), [`precompute::compress`]
//!   (the pipeline), [`precompute::project_rows`] (the clustered pixels'
//!   projection kernel), [`precompute::fixed_cells`] (dense interpolation
//!   weights in 16-bit fixed point), [`precompute::fold`] (the projection
//!   folded into the interpolation: coefficients from the light samples),
//!   [`precompute::nonnegative`] (the non-negative refit),
//!   [`precompute::model`] (the model and its file),
//!   [`precompute::plane_coding`] (a coded model's WebP planes and PNG
//!   maps), [`precompute::normals`]
//!   (photometric stereo: normal and albedo maps).
//! - [`synthesis`] is the second half: [`synthesis::light`] (light maps from
//!   probes, [`synthesis::light::sky`], [`synthesis::light::sun`] and
//!   [`synthesis::light::recipe`], the lighting a command asks for),
//!   [`synthesis::rotated`] (the components rotated to each angle bin),
//!   [`synthesis::relight`] (eigen-numbers and frames), [`synthesis::kernel`]
//!   (the per-pixel sum, scalar and AVX2).
//! - [`eval`] measures: [`eval::reference`], [`eval::experiment`],
//!   [`eval::report`], [`eval::plot`], [`eval::metrics`] (PSNR, SSIM, ꟻLIP),
//!   [`eval::rti`] (PTM/HSH/SH baselines).
//! - [`web`] shows: [`web::export`](mod@web::export) (the WebGL viewer's folder),
//!   [`web::relight_format`] (the relight / OpenLIME folder, and its reader),
//!   `web::pictures` (crate-private: JPEGs and Deep Zoom pyramids written
//!   band by band of rows, for the exports of big images) and
//!   [`web::serve`](mod@web::serve) (the server behind `eigenlight view`).
//! - [`scene`]: the built-in ray tracer, and [`scene::noise`] (a camera's
//!   shot and read noise on its images).
//! - Shared types and infrastructure: [`image`] (the RGB picture both halves
//!   use), [`files`] (the rules for every file read or written: regular
//!   files within a bound, outputs never over inputs, writes through
//!   links), [`atomic`] (file and folder writes, all or nothing),
//!   [`error`], [`progress`], [`vec3`].
//!
//! Numeric kernels take and return plain typed data; file formats live at the
//! edges ([`input::imageio`], [`input::lp`], [`input::legacy`],
//! [`precompute::model`]). Conventions (frames, grid, colour, the model file)
//! are in `docs/design.md`.

// Numeric kernels index several arrays in step; ranges read better there.
#![allow(clippy::needless_range_loop)]

pub mod atomic;
pub mod error;
pub mod eval;
pub mod files;
pub mod image;
pub mod input;
pub mod precompute;
pub mod progress;
pub mod scene;
pub mod synthesis;
pub mod vec3;
pub mod web;

pub use error::{Error, Result};
