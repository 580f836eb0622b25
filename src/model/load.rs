//! The one loader of model files: [`load_model`] reads an eigenlight
//! model (safetensors, format versions 1 to 3) or a legacy RTI file (`.ptm`,
//! HSH `.rti`, [`crate::model::legacy`]), chosen by the file's first bytes
//! ([`ModelFormat`]), not by its name.

use crate::model::Model;
use crate::model::legacy::{read_hsh_rti, read_ptm};
use crate::{Error, Result};
use std::path::Path;

/// The model files the readers take, told apart by their first bytes (a
/// model renamed `.bin`, or an `.rti` saved as `.ptm`, still reads).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelFormat {
    /// An eigenlight model (safetensors: an 8-byte header length, then JSON).
    Eigenlight,
    /// A PTM file (`PTM_1.2` / `PTM_1.1` on its first line).
    Ptm,
    /// An RTI file (RTIBuilder's `.rti`: `#` comment lines, the RTI type
    /// alone on a line, then width, height and channels).
    Rti,
}

impl ModelFormat {
    /// How many bytes [`ModelFormat::of_bytes`] needs at most.
    pub const HEAD_BYTES: usize = 4096;

    /// The format of a file that begins with `head`, or `None` when it is
    /// none of them.
    pub fn of_bytes(head: &[u8]) -> Option<ModelFormat> {
        if head.starts_with(b"PTM_") {
            return Some(ModelFormat::Ptm);
        }
        if head.len() > 8 {
            let n = u64::from_le_bytes(head[..8].try_into().unwrap());
            // safetensors caps its header at 100 MB.
            if (2..=100_000_000).contains(&n) && head[8] == b'{' {
                return Some(ModelFormat::Eigenlight);
            }
        }
        let text = String::from_utf8_lossy(head);
        let mut lines = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty() && !l.starts_with('#'));
        let rti_type = lines.next()?.parse::<u32>().ok()?;
        let sizes: Vec<&str> = lines.next()?.split_whitespace().collect();
        ((1..=4).contains(&rti_type)
            && sizes.len() == 3
            && sizes.iter().all(|t| t.parse::<u64>().is_ok()))
        .then_some(ModelFormat::Rti)
    }

    /// The format of the file at `path` (a regular file, see
    /// [`crate::files::open_input`]), from its first bytes.
    pub fn of_file(path: &Path) -> Result<Option<ModelFormat>> {
        use std::io::Read;
        let file = crate::files::open_input(path, u64::MAX)?;
        let mut head = Vec::with_capacity(Self::HEAD_BYTES);
        file.take(Self::HEAD_BYTES as u64)
            .read_to_end(&mut head)
            .map_err(|e| Error::io(path, e))?;
        Ok(ModelFormat::of_bytes(&head))
    }
}

/// Reads a model from `path`, choosing the reader by the file's content
/// ([`ModelFormat`]): [`read_ptm`], [`read_hsh_rti`] or [`Model::load`]
/// (an eigenlight model). A file none of them recognises goes to the
/// reader its extension names (case-insensitive), whose error says what
/// is wrong; any other extension to [`Model::load`].
pub fn load_model(path: &Path) -> Result<Model> {
    let by_extension = || {
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase());
        match ext.as_deref() {
            Some("ptm") => ModelFormat::Ptm,
            Some("rti") => ModelFormat::Rti,
            _ => ModelFormat::Eigenlight,
        }
    };
    match ModelFormat::of_file(path)?.unwrap_or_else(by_extension) {
        ModelFormat::Ptm => read_ptm(path),
        ModelFormat::Rti => read_hsh_rti(path),
        ModelFormat::Eigenlight => Model::load(path),
    }
}

/// [`load_model`], but an eigenlight model whose coded planes are tiled is
/// read with its planes left coded ([`Model::load_planes_coded`]): for
/// what takes its codes from the planes a row of tiles at a time (the web
/// export's pyramid, the relighter's layout), so that they are never held
/// whole besides what is made of them.
pub(crate) fn load_model_planes_coded(path: &Path) -> Result<Model> {
    match ModelFormat::of_file(path)? {
        Some(ModelFormat::Eigenlight) => Model::load_planes_coded(path),
        _ => load_model(path),
    }
}
