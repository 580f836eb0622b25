//! # eigenlight
//!
//! PCA-compressed relightable images from one-light-at-a-time (OLAT) image
//! stacks, after Olsson, Hast and Ynnerman, "A Novel Approach to Compress
//! Reflection Functions Based on PCA" (SIGRAD 2005).
//!
//! The pipeline flows one way, one module per stage:
//!
//! ```text
//! dataset (images + lights) → grid (hemisphere cells) → field (reflection maps)
//!   → align → basis (PCA) → model (coefficients, file)
//! choose: cross-validation over lights picks the settings within a byte budget
//! ```
//!
//! Numeric kernels take and return plain typed data; file formats live at the
//! edges ([`imageio`], [`lp`], [`model`]). Conventions (frames, grid, colour)
//! are those of the project's `DESIGN.md`.

// Numeric kernels index several arrays in step; ranges read better there.
#![allow(clippy::needless_range_loop)]

pub mod align;
pub mod atomic;
pub mod basis;
pub mod choose;
pub mod cluster;
pub mod color;
pub mod compress;
pub mod dataset;
pub mod dome;
pub mod error;
pub mod eval;
pub mod field;
pub mod grid;
pub mod imageio;
pub mod kernel;
pub mod light;
pub mod lp;
pub mod metrics;
pub mod model;
pub mod nonnegative;
pub mod progress;
pub mod relight;
pub mod render;
pub mod rti;
pub mod sky;
pub mod vec3;
pub mod web;

pub use error::{Error, Result};
