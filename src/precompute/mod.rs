//! The paper's precomputing phase: an OLAT dataset becomes a model.
//!
//! ```text
//! grid (Q×Q hemisphere disc, cells) → interpolate (lights → cells: reflection maps)
//!   → align (major-axis angle per pixel) → basis (Gram matrix → PCA)
//!   → cluster (k-means, a basis per cluster) → compress (coefficients,
//!     nonnegative refit) → model (the file; plane_coding: WebP planes, PNG maps)
//! choose: cross-validation over the lights picks the settings within a byte budget
//! normals: photometric stereo on the same samples (normal and albedo maps)
//! ```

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
