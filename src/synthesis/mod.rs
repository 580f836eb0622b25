//! The paper's synthesis phase: a model is relit under light.
//!
//! ```text
//! light (probe, sky, distant lights → a light map on the grid's cells)
//!   → rotated (the slot table: components rotated per (cluster, angle bin))
//!   → relight (eigen-numbers χ per slot)
//!   → kernel (per-pixel sum of P coefficients × χ, scalar and SIMD)
//! ```

pub mod kernel;
pub mod light;
pub mod relight;
pub mod rotated;
