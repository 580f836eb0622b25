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
//!  input/                 precompute/                              synthesis/
//!  lp, dome ─┐            grid ─ interpolate ─ align ─ basis        light/ (probe, sky)
//!  imageio ──┴─ dataset ─▶  cluster ─ compress (nonnegative) ─▶ model ─▶ relight ─ kernel ─▶ image
//!                         choose (cross-validation, budget) ┘
//!  scene/ (built-in ray tracer: datasets with known truth)
//!  eval/ (metrics, rti baselines: PTM/HSH/SH, experiments)   web/ (viewer export, server)
//! ```
//!
//! - [`input`]: [`input::lp`], [`input::dome`], [`input::dataset`], [`input::imageio`];
//! - [`precompute`]: [`precompute::grid`], [`precompute::interpolate`],
//!   [`precompute::align`], [`precompute::basis`], [`precompute::cluster`],
//!   [`precompute::choose`], [`precompute::compress`], [`precompute::nonnegative`],
//!   [`precompute::model`];
//! - [`synthesis`]: [`synthesis::light`], [`synthesis::relight`], [`synthesis::kernel`];
//! - [`eval`]: experiments, [`eval::metrics`], [`eval::rti`];
//! - [`web`]: the WebGL viewer's export and server;
//! - [`scene`]: the built-in ray tracer;
//! - infrastructure: [`atomic`] (file writes), [`error`], [`progress`], [`vec3`].
//!
//! Numeric kernels take and return plain typed data; file formats live at the
//! edges ([`input::imageio`], [`input::lp`], [`precompute::model`]). Conventions
//! (frames, grid, colour, the model file) are in `docs/design.md`.

// Numeric kernels index several arrays in step; ranges read better there.
#![allow(clippy::needless_range_loop)]

pub mod atomic;
pub mod error;
pub mod eval;
pub mod input;
pub mod precompute;
pub mod progress;
pub mod scene;
pub mod synthesis;
pub mod vec3;
pub mod web;

pub use error::{Error, Result};
