//! The README's "RTI users" walk-through, run as written: every
//! `eigenlight` line of its shell block, in order, in one folder (with an
//! `old.ptm` written first from the PTM description, as a user's file).

use eigenlight::image::Encoding;
use eigenlight::input::imageio::read_rgb;
use eigenlight::model::legacy::{Ptm, write_ptm};
use std::path::Path;
use std::process::Command;

/// The command lines of the first `sh` block after `heading` in the README.
fn readme_commands(heading: &str) -> Vec<String> {
    let readme = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md"))
        .expect("README.md");
    let after = readme
        .split_once(&format!("\n{heading}\n"))
        .unwrap_or_else(|| panic!("README has no {heading:?} section"))
        .1;
    let block = after
        .split_once("```sh\n")
        .and_then(|(_, b)| b.split_once("\n```"))
        .expect("a sh block in the section")
        .0;
    block
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(String::from)
        .collect()
}

/// An LRGB PTM whose light response tilts across the image.
fn old_ptm(w: usize, h: usize) -> Ptm {
    let mut lum = Vec::new();
    let mut rgb = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let tx = 80.0 * (x as f64 / w as f64 - 0.5);
            lum.extend_from_slice(&[-40.0, -40.0, 4.0, tx, 30.0, 170.0]);
            rgb.extend_from_slice(&[(90 + x % 100) as u8, 180, (200 - y % 100) as u8]);
        }
    }
    Ptm::lrgb_from_values(w, h, &lum, &rgb).unwrap()
}

fn image_size(path: &Path) -> (usize, usize) {
    let img =
        read_rgb(path, Encoding::Linear).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(
        img.pixels.iter().any(|&v| v > 0.02),
        "{} is black",
        path.display()
    );
    (img.width, img.height)
}

/// Runs each README line of `commands` in `dir`, which must succeed.
fn run_lines(dir: &Path, commands: &[String]) {
    for line in commands {
        let words: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(
            words[0], "eigenlight",
            "a README line that is not a command: {line}"
        );
        assert!(
            !line.contains(['"', '\'', '\\', '|', '>', '$']),
            "this test splits lines at spaces only: {line}"
        );
        let out = Command::new(env!("CARGO_BIN_EXE_eigenlight"))
            .args(&words[1..])
            .arg("--quiet")
            .current_dir(dir)
            .output()
            .expect("runs");
        assert!(
            out.status.success(),
            "README line failed: {line}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

#[test]
fn the_rti_users_walk_through_runs_as_written() {
    let commands = readme_commands("## RTI users");
    assert!(commands.len() >= 8, "{commands:?}");
    let dir = tempfile::tempdir().unwrap();
    write_ptm(&dir.path().join("old.ptm"), &old_ptm(40, 30)).unwrap();
    run_lines(dir.path(), &commands);
    let d = dir.path();
    // What the walk-through says it makes.
    assert_eq!(image_size(&d.join("normals.png")), (160, 120));
    assert_eq!(image_size(&d.join("albedo.png")), (160, 120));
    assert_eq!(image_size(&d.join("coin-light.png")), (160, 120));
    for f in ["old-light.png", "old-evening.png", "old-sunset.png"] {
        assert_eq!(image_size(&d.join(f)), (40, 30), "{f}");
    }
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("coin-openlime/info.json")).unwrap()).unwrap();
    assert_eq!(info["type"], "bilinear");
    let planes = info["nplanes"].as_u64().unwrap();
    for j in 0..planes.div_ceil(3) {
        assert!(d.join(format!("coin-openlime/plane_{j}.jpg")).is_file());
    }
    assert!(d.join("coin-web/index.html").is_file());
    assert!(d.join("coin.safetensors").is_file());
}

#[test]
fn the_big_capture_walk_through_runs_as_written() {
    let commands = readme_commands("### A big capture, tiled for OpenLIME");
    assert_eq!(commands.len(), 4, "{commands:?}");
    let dir = tempfile::tempdir().unwrap();
    run_lines(dir.path(), &commands);
    let d = dir.path();
    // The tiled folder: the full-size level of a 288×192 image is level 1
    // (two tiles side by side), level 0 one tile.
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("capture-openlime/info.json")).unwrap())
            .unwrap();
    assert_eq!(
        (info["width"].as_u64(), info["height"].as_u64()),
        (Some(288), Some(192))
    );
    let planes = info["nplanes"].as_u64().unwrap();
    for j in 0..planes.div_ceil(3) {
        let p = d.join(format!("capture-openlime/plane_{j}"));
        assert!(p.with_extension("dzi").is_file(), "{}", p.display());
        for tile in ["0/0_0.jpg", "1/0_0.jpg", "1/1_0.jpg"] {
            let t = d.join(format!("capture-openlime/plane_{j}_files/{tile}"));
            assert!(t.is_file(), "{}", t.display());
        }
        assert!(!d.join(format!("capture-openlime/plane_{j}.jpg")).exists());
    }
    assert!(d.join("capture-openlime/normals.dzi").is_file());
    assert!(d.join("capture-web/index.html").is_file());
}
