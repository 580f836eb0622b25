//! The paper's synthesis phase: a model is relit under light.
//!
//! ```text
//! light (probe, sky, distant lights → a light map on the grid's cells)
//!   → relight (eigen-numbers χ per slot: (cluster, angle bin))
//!   → kernel (per-pixel sum of P coefficients × χ, scalar and SIMD)
//! ```

pub mod kernel;
pub mod light;
pub mod relight;
