//! The input half's edge: what users bring, read (and written) as it is.
//!
//! - [`lp`]: RTI light-position files (`.lp`), and writing them;
//! - [`dome`]: light layouts of RTI domes given as rings (`rings:` specs);
//! - [`dataset`]: an OLAT stack (images + light directions) opened, checked
//!   and read in bands of rows within a memory budget;
//! - [`imageio`]: image files (EXR, PFM, Radiance HDR, PNG/JPEG/TIFF) in and
//!   out, colour encodings and display tone mapping;
//!
//! Model files, legacy RTI files among them, are [`crate::model`]'s.

pub mod dataset;
pub mod dome;
pub mod imageio;
pub mod lp;
