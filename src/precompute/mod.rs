//! The paper's precomputing phase: an OLAT dataset becomes a model.
//!
//! ```text
//! dataset (input) → interpolate (lights → the grid's cells: reflection maps)
//!   → align (major-axis angle per pixel) → basis (Gram matrix → PCA)
//!   → cluster (k-means, a basis per cluster) → compress (coefficients,
//!     nonnegative refit) → a crate::model::Model (its file is model's)
//! choose: cross-validation over the lights picks the settings within a byte budget
//! normals: photometric stereo on the same samples (normal and albedo maps)
//! tiles: one capture's compression split into row tiles between machines
//! ```
//!
//! The grid, the rotation of maps, the model and its settings are
//! [`crate::model`]'s; this folder uses input (the dataset) and synthesis
//! (the kernel and light maps, to score its choices), and neither uses it.

pub mod align;
pub mod basis;
pub mod choose;
pub mod cluster;
pub mod compress;
pub mod fixed_cells;
pub mod fold;
pub mod interpolate;
pub mod nonnegative;
pub mod normals;
pub mod project_rows;
pub mod tiles;
