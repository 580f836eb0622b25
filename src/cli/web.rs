//! `eigenlight export-web` and `eigenlight view` (being written).

use anyhow::{Result, bail};
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// The model.
    pub model: PathBuf,
    /// Output folder.
    #[arg(short, long)]
    pub output: PathBuf,
}

#[derive(Debug, clap::Args)]
pub struct ViewArgs {
    /// The model.
    pub model: PathBuf,
}

pub fn run_export(_a: ExportArgs, _quiet: bool) -> Result<()> {
    bail!("export-web is not built yet")
}

pub fn run_view(_a: ViewArgs, _quiet: bool) -> Result<()> {
    bail!("view is not built yet")
}
