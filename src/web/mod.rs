//! The interactive web viewer: a model exported as a static folder that any
//! plain static web server can serve (a WebGL2 page, its script and style,
//! a JSON description and a few binary arrays), and the small static file
//! server behind `eigenlight view`.
//!
//! [`export`](mod@export) writes the folder (its format is documented there;
//! a big coded model's planes go as a [`pyramid`] of tiles);
//! [`serve`](mod@serve) is the server. [`relight_format`] writes (and reads)
//! the relight / OpenLIME web format instead, for CNR-ISTI's viewers.

pub mod export;
pub(crate) mod pictures;
pub mod pyramid;
pub mod relight_format;
pub mod serve;

// The entry points of `eigenlight export-web` and `eigenlight view`; the
// rest is reached through its module.
pub use export::{ExportOptions, Precision, export};
pub use serve::{Site, serve};
