//! Legacy RTI files through the command line: `relight`, `info` and
//! `export-web` read a `.ptm` or HSH `.rti` as a model (files made with the
//! library's writers from known coefficients).

// Pixels and channels are indexed in step across several arrays.
#![allow(clippy::needless_range_loop)]

use eigenlight::image::{Encoding, RgbImage};
use eigenlight::input::imageio::{WriteOptions, read_rgb, write_rgb};
use eigenlight::model::grid::{HemisphereGrid, Projection};
use eigenlight::model::legacy::{HshRti, LEGACY_Q, Ptm, write_hsh_rti, write_ptm};
use eigenlight::synthesis::light::latlong_of;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const W: usize = 12;
const H: usize = 8;

fn eigenlight(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_eigenlight"))
        .args(args)
        .output()
        .expect("runs")
}

fn run(args: &[&str]) -> String {
    let out = eigenlight(args);
    assert!(
        out.status.success(),
        "eigenlight {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// What a legacy file shows at a pixel (RTIViewer's value, 0 to 1).
type Truth<'a> = &'a dyn Fn(usize) -> [f64; 3];

/// An LRGB PTM whose luminance tilts towards +x on the left half and +y on
/// the right, over a colour ramp.
fn lrgb_ptm() -> Ptm {
    let mut lum = Vec::new();
    let mut rgb = Vec::new();
    for y in 0..H {
        for x in 0..W {
            let (tx, ty) = if x < W / 2 { (70.0, 0.0) } else { (0.0, 70.0) };
            lum.extend_from_slice(&[-40.0, -40.0, 5.0 * y as f64, tx, ty, 170.0]);
            rgb.extend_from_slice(&[(60 + 15 * x) as u8, 200, (240 - 20 * y) as u8]);
        }
    }
    Ptm::lrgb_from_values(W, H, &lum, &rgb).unwrap()
}

/// An RGB PTM with a different polynomial per channel and pixel.
fn rgb_ptm() -> Ptm {
    let values: Vec<f64> = (0..W * H * 18)
        .map(|i| {
            let t = i as f64;
            [
                -50.0,
                -45.0,
                20.0 * (t * 0.3).sin(),
                60.0 * (t * 0.11).cos(),
                40.0,
                150.0,
            ][i % 6]
        })
        .collect();
    Ptm::rgb_from_values(W, H, &values).unwrap()
}

/// A second-order HSH RTI (9 terms, RTIViewer's order).
fn hsh_rti() -> HshRti {
    let values: Vec<f64> = (0..W * H * 27)
        .map(|i| match i % 9 {
            0 => 1.3,
            k => 0.2 * ((i / 27) as f64 * 0.4 + k as f64).sin() / k as f64,
        })
        .collect();
    HshRti::from_values(W, H, 9, &values).unwrap()
}

fn write_files(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let (lrgb, rgb, hsh) = (
        dir.join("coin.ptm"),
        dir.join("tablet.ptm"),
        dir.join("seal.rti"),
    );
    write_ptm(&lrgb, &lrgb_ptm()).unwrap();
    write_ptm(&rgb, &rgb_ptm()).unwrap();
    write_hsh_rti(&hsh, &hsh_rti()).unwrap();
    (lrgb, rgb, hsh)
}

/// Largest difference, in 1/255 steps, between an 8-bit picture read as
/// plain values and `truth` (clamped to 0..1 as a picture is).
fn worst_levels(img: &RgbImage, truth: impl Fn(usize) -> [f64; 3]) -> f64 {
    let mut worst: f64 = 0.0;
    for px in 0..W * H {
        let t = truth(px);
        for c in 0..3 {
            let d = img.pixels[px * 3 + c] as f64 - t[c].clamp(0.0, 1.0);
            worst = worst.max(d.abs() * 255.0);
        }
    }
    worst
}

#[test]
fn relight_with_a_light_shows_what_rtiviewer_shows() {
    let dir = tempfile::tempdir().unwrap();
    let (lrgb, rgb, hsh) = write_files(dir.path());
    let l: [f64; 3] = [0.3, 0.2, 0.9];
    let n = (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt();
    let lu = [l[0] / n, l[1] / n, l[2] / n];
    let (a, b, c) = (lrgb_ptm(), rgb_ptm(), hsh_rti());
    let cases: [(&Path, Truth); 3] = [
        (&lrgb, &|px| a.value(px, lu)),
        (&rgb, &|px| b.value(px, lu)),
        (&hsh, &|px| c.value(px, lu)),
    ];
    for (file, truth) in cases {
        let out = dir.path().join("out.png");
        run(&[
            "relight",
            s(file),
            "--light",
            "0.3,0.2,0.9",
            "-o",
            s(&out),
            "-q",
        ]);
        // Written unencoded: the PNG's bytes are the model's values.
        let img = read_rgb(&out, Encoding::Linear).unwrap();
        assert_eq!((img.width, img.height), (W, H));
        let worst = worst_levels(&img, truth);
        // The light spread over the cells (≤ 0.25 of a step on these
        // files) plus the PNG's rounding (half a step).
        eprintln!("{}: {worst:.3} steps from RTIViewer", file.display());
        assert!(
            worst <= 0.75,
            "{}: {worst:.2} steps from RTIViewer",
            file.display()
        );
    }
}

#[test]
fn relight_under_a_probe_and_a_sky() {
    let dir = tempfile::tempdir().unwrap();
    let (lrgb, _, hsh) = write_files(dir.path());
    // A constant probe of radiance 1: each cell's light is its solid angle.
    let probe = dir.path().join("white.pfm");
    write_rgb(
        &probe,
        &latlong_of(512, 256, |_| [1.0; 3]),
        &WriteOptions::default(),
    )
    .unwrap();
    let grid = HemisphereGrid::new(LEGACY_Q, Projection::Equidistant).unwrap();
    let ptm = lrgb_ptm();
    let out = dir.path().join("white.pfm.out.pfm");
    run(&["relight", s(&lrgb), "--env", s(&probe), "-o", s(&out), "-q"]);
    let got = read_rgb(&out, Encoding::Linear).unwrap();
    for px in 0..W * H {
        let mut want = [0.0; 3];
        for cell in grid.cells() {
            let v = ptm.value(px, cell.direction);
            for c in 0..3 {
                want[c] += v[c] * cell.solid_angle;
            }
        }
        for c in 0..3 {
            let g = got.pixels[px * 3 + c] as f64;
            assert!(
                (g - want[c]).abs() <= 1e-3 * want[c].abs(),
                "pixel {px}: {g} vs Σ f·ΔΩ = {}",
                want[c]
            );
        }
    }
    // A sky, and a time-lapse of it, make pictures.
    for file in [&lrgb, &hsh] {
        let out = dir.path().join("sky.png");
        run(&[
            "relight",
            s(file),
            "--sky",
            "-o",
            s(&out),
            "--exposure",
            "auto",
            "-q",
        ]);
        let img = read_rgb(&out, Encoding::Srgb).unwrap();
        assert!(img.pixels.iter().any(|&v| v > 0.05), "{}", file.display());
    }
    let frames = dir.path().join("f_##.png");
    let json = run(&[
        "relight",
        s(&hsh),
        "--sky",
        "--frames",
        "3",
        "-o",
        s(&frames),
        "--json",
        "-q",
    ]);
    assert!(json.contains("\"components\": 9"), "{json}");
    for i in 0..3 {
        assert!(dir.path().join(format!("f_{i:02}.png")).is_file());
    }
}

#[test]
fn info_describes_legacy_files() {
    let dir = tempfile::tempdir().unwrap();
    let (lrgb, rgb, hsh) = write_files(dir.path());
    let text = run(&["info", s(&hsh)]);
    assert!(text.contains("P = 9 hsh2"), "{text}");
    assert!(text.contains("records no lights"), "{text}");
    assert!(text.contains(&format!("size         {W}×{H}")), "{text}");
    let json: serde_json::Value =
        serde_json::from_str(&run(&["info", s(&lrgb), "--json"])).unwrap();
    assert_eq!(json["kind"], "model");
    assert_eq!(json["basis"], "ptm");
    assert_eq!(json["components"], 6);
    assert_eq!(json["quantization"], "f32");
    assert_eq!(json["q"], LEGACY_Q);
    let json: serde_json::Value = serde_json::from_str(&run(&["info", s(&rgb), "--json"])).unwrap();
    // RGB PTMs keep the file's 8-bit codes: 18 bytes a pixel, as in the
    // file; the file's own bytes (its header too) over the pixels.
    assert_eq!(json["quantization"], "u8");
    assert_eq!(json["coefficient_bytes_per_pixel"], 18.0);
    let px = json["width"].as_f64().unwrap() * json["height"].as_f64().unwrap();
    assert_eq!(
        json["bytes_per_pixel"].as_f64().unwrap(),
        std::fs::metadata(&rgb).unwrap().len() as f64 / px
    );
}

#[test]
fn export_web_takes_a_legacy_file() {
    let dir = tempfile::tempdir().unwrap();
    let (_, _, hsh) = write_files(dir.path());
    let site = dir.path().join("site");
    run(&["export-web", s(&hsh), "-o", s(&site), "-q"]);
    assert!(site.join("index.html").is_file());
    let meta = std::fs::read_dir(&site)
        .unwrap()
        .filter_map(|e| e.ok())
        .any(|e| e.path().extension().is_some_and(|x| x == "json"));
    assert!(meta, "no JSON description in {}", site.display());
}

#[test]
fn broken_legacy_files_are_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let (lrgb, _, hsh) = write_files(dir.path());
    let cut = dir.path().join("cut.ptm");
    let bytes = std::fs::read(&lrgb).unwrap();
    std::fs::write(&cut, &bytes[..bytes.len() - 10]).unwrap();
    let jpeg = dir.path().join("jpeg.ptm");
    std::fs::write(
        &jpeg,
        String::from_utf8_lossy(&bytes[..40]).replace("PTM_FORMAT_LRGB", "PTM_FORMAT_JPEG_LRGB"),
    )
    .unwrap();
    let sh = dir.path().join("sh.rti");
    let bytes = std::fs::read(&hsh).unwrap();
    let mut edited = b"#HSH1.2\n2\n".to_vec();
    edited.extend_from_slice(&bytes[10..]);
    std::fs::write(&sh, edited).unwrap();
    for (file, words) in [
        (&cut, &["cut.ptm", "truncated"][..]),
        (&jpeg, &["jpeg.ptm", "JPEG", "uncompressed"][..]),
        (&sh, &["sh.rti", "RTI type 2"][..]),
    ] {
        let out = eigenlight(&[
            "relight",
            s(file),
            "--light",
            "0,0,1",
            "-o",
            s(&dir.path().join("x.png")),
        ]);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        for w in words {
            assert!(err.contains(w), "{err:?} lacks {w:?}");
        }
        let info = eigenlight(&["info", s(file)]);
        assert!(!info.status.success());
        assert!(String::from_utf8_lossy(&info.stderr).contains(words[0]));
    }
    assert!(!dir.path().join("x.png").exists());
}
