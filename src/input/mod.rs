//! The input half's edge: what users bring, read (and written) as it is.
//!
//! - [`lp`]: RTI light-position files (`.lp`), and writing them;
//! - [`dome`]: light layouts of RTI domes given as rings (`rings:` specs);
//! - [`dataset`]: an OLAT stack (images + light directions) opened, checked
//!   and read in bands of rows within a memory budget;
//! - [`imageio`]: image files (EXR, PFM, Radiance HDR, PNG/JPEG/TIFF) in and
//!   out, colour encodings and display tone mapping;
//! - [`legacy`]: legacy RTI files (HP's `.ptm`, RTIBuilder's HSH `.rti`)
//!   read as relightable models (and written), and [`legacy::load_model`],
//!   which reads any model file by its extension.

pub mod dataset;
pub mod dome;
pub mod imageio;
pub mod legacy;
pub mod lp;

/// A xorshift64 generator from `seed` (non-zero): the random edits of the
/// fuzz-style tests of the file readers.
#[cfg(test)]
pub(crate) fn xorshift(seed: u64) -> impl FnMut() -> u64 {
    let mut state = seed;
    move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    }
}
