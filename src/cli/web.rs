//! `eigenlight export-web` (a static web viewer folder) and `eigenlight view`
//! (the same, served on 127.0.0.1).

use super::progress::Bars;
use anyhow::{Context, Result, bail};
use clap::ValueEnum;
use eigenlight::error::escaped;
use eigenlight::web::{self, ExportOptions, Precision, Site};
use serde_json::json;
use std::net::{IpAddr, SocketAddr, TcpListener};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Storage of the rotated components.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Default)]
pub enum RotatedPrecision {
    /// 16-bit floats (half the download).
    #[default]
    F16,
    /// 32-bit floats.
    F32,
}

impl From<RotatedPrecision> for Precision {
    fn from(p: RotatedPrecision) -> Precision {
        match p {
            RotatedPrecision::F16 => Precision::F16,
            RotatedPrecision::F32 => Precision::F32,
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// The model (.safetensors), or a legacy RTI file (.ptm, HSH .rti).
    pub model: PathBuf,
    /// Output folder (created if missing; the viewer's files in it are
    /// replaced). Serve it with any static web server.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Storage of the rotated eigencomponents the page downloads.
    #[arg(long, value_enum, default_value_t = RotatedPrecision::F16)]
    pub rotated: RotatedPrecision,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, clap::Args)]
pub struct ViewArgs {
    /// The model (.safetensors), or a legacy RTI file (.ptm, HSH .rti).
    pub model: PathBuf,
    /// Port to listen on (0: any free port).
    #[arg(long, default_value_t = 0)]
    pub port: u16,
    /// Address to listen on. The default serves only this machine; any
    /// other address lets others on the network see the model.
    #[arg(long, default_value = "127.0.0.1")]
    pub host: IpAddr,
    /// Open the page in a browser (xdg-open).
    #[arg(long)]
    pub open: bool,
    /// Storage of the rotated eigencomponents the page downloads.
    #[arg(long, value_enum, default_value_t = RotatedPrecision::F16)]
    pub rotated: RotatedPrecision,
}

fn options(model: &Path, rotated: RotatedPrecision) -> ExportOptions {
    ExportOptions {
        rotated: rotated.into(),
        model_name: model.file_name().map(|n| n.to_string_lossy().into_owned()),
        ..ExportOptions::default()
    }
}

pub fn run_export(a: ExportArgs, quiet: bool) -> Result<()> {
    super::check_io(
        std::slice::from_ref(&a.model),
        &[],
        Some((&a.output, &web::export::WEB_FOLDER)),
    )?;
    // Read by the export: a big coded model's planes are decoded a band at
    // a time there, not held whole.
    let bars = Bars::new(quiet);
    let opts = options(&a.model, a.rotated);
    let summary =
        web::export::export_file(&a.model, &a.output, &opts, &bars).with_context(|| {
            format!(
                "cannot export model {} as the web viewer {}",
                escaped(&a.model),
                escaped(&a.output)
            )
        })?;
    if a.json {
        return super::print_json(&json!({
            "output": a.output,
            "bytes": summary.bytes(),
            "bins_used": summary.bins_used,
            "files": summary.files.iter().map(|(p, n)| json!({"path": p, "bytes": n})).collect::<Vec<_>>(),
        }));
    }
    if !quiet {
        eprintln!(
            "wrote {} ({} files, {:.1} MB, {} angle bins in use); serve it with any static \
             web server, e.g. `python3 -m http.server -d {}`, or use `eigenlight view`",
            escaped(&a.output),
            summary.files.len(),
            summary.bytes() as f64 / 1e6,
            summary.bins_used,
            escaped(&a.output)
        );
    }
    Ok(())
}

pub fn run_view(a: ViewArgs, quiet: bool) -> Result<()> {
    // Export to a temporary folder and hold its files in memory: only those
    // exact names are served, and nothing is left behind on Ctrl-C.
    let dir = tempfile::Builder::new()
        .prefix("eigenlight-view-")
        .tempdir()
        .context("cannot make a temporary folder for the viewer")?;
    let bars = Bars::new(quiet);
    let opts = options(&a.model, a.rotated);
    web::export::export_file(&a.model, dir.path(), &opts, &bars).with_context(|| {
        format!(
            "cannot export model {} as the web viewer {}",
            escaped(&a.model),
            escaped(dir.path())
        )
    })?;
    let mut site = Site::from_dir(dir.path())
        .with_context(|| format!("cannot read back {}", escaped(dir.path())))?;
    drop(dir);
    if site.names().next().is_none() {
        bail!("the export is empty");
    }
    let addr = SocketAddr::new(a.host, a.port);
    let listener = TcpListener::bind(addr).with_context(|| {
        if a.port != 0 {
            format!("cannot listen on {addr}: is the port in use? Try another --port, or 0 for any free one")
        } else {
            format!("cannot listen on {addr}")
        }
    })?;
    let local = listener
        .local_addr()
        .context("cannot read the listening address")?;
    if a.host.is_loopback() {
        site.require_loopback_host(local.port());
    } else if !quiet {
        eprintln!(
            "warning: listening on {local}: anyone who can reach this address can see the model"
        );
    }
    let shown = if a.host.is_unspecified() {
        SocketAddr::new(IpAddr::from([127, 0, 0, 1]), local.port())
    } else {
        local
    };
    let url = format!("http://{shown}/");
    println!("{url}");
    if !quiet {
        eprintln!(
            "serving the viewer of {} at {url} (Ctrl-C stops)",
            escaped(&a.model)
        );
    }
    if a.open {
        match std::process::Command::new("xdg-open")
            .arg(&url)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
        {
            Ok(mut child) => {
                std::thread::spawn(move || child.wait());
            }
            Err(e) => eprintln!("warning: cannot run xdg-open ({e}); open {url} yourself"),
        }
    }
    web::serve(listener, Arc::new(site))
}
