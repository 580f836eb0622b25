//! End-to-end tests of relighting through the CLI on small rendered data.

use crate::common;

use eigenlight::image::{Encoding, RgbImage};
use eigenlight::input::imageio::{WriteOptions, display_value, read_rgb, write_rgb};
use eigenlight::metrics::psnr_paper;
use eigenlight::model::grid::{HemisphereGrid, Projection};
use eigenlight::scene::{Renderer, SceneKind};
use eigenlight::synthesis::light::{EnvFormat, latlong_of};
use std::path::Path;
use std::process::Command;

const Q: usize = 7;
const W: usize = 24;
const H: usize = 18;

fn run(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_eigenlight"))
        .args(args)
        .output()
        .expect("runs");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        out.status.success(),
        "eigenlight {args:?} failed:\n{stderr}"
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn grid() -> HemisphereGrid {
    HemisphereGrid::new(Q, Projection::Equidistant).unwrap()
}

/// Renders the spheres scene on the Q grid's cell centres and compresses it
/// losslessly (P = all cells, f32, unaligned).
fn setup(dir: &Path) -> (String, String) {
    let data = dir.join("data");
    std::fs::create_dir(&data).unwrap();
    let lights: Vec<_> = grid().cells().iter().map(|c| c.direction).collect();
    common::render_dataset(&data, SceneKind::Spheres, W, H, &lights);
    let model = dir.join("m.safetensors");
    let p = grid().len().to_string();
    run(&[
        "compress",
        data.to_str().unwrap(),
        "-o",
        model.to_str().unwrap(),
        "--grid",
        &Q.to_string(),
        "-p",
        &p,
        "--quantize",
        "f32",
        "--align",
        "none",
        "--quiet",
    ]);
    (
        data.to_str().unwrap().to_string(),
        model.to_str().unwrap().to_string(),
    )
}

fn read(p: &Path) -> RgbImage {
    read_rgb(p, Encoding::Srgb).unwrap()
}

#[test]
fn constant_probe_gives_the_solid_angle_weighted_sum() {
    let dir = tempfile::tempdir().unwrap();
    let (data, model) = setup(dir.path());
    let probe = dir.path().join("white.pfm");
    write_rgb(
        &probe,
        &latlong_of(512, 256, |_| [1.0; 3]),
        &WriteOptions::default(),
    )
    .unwrap();
    let out = dir.path().join("out.pfm");
    run(&[
        "relight",
        &model,
        "--env",
        probe.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "-q",
    ]);
    // Σ_cells R(cell)·ΔΩ(cell) straight from the images.
    let g = grid();
    let mut want = RgbImage::new(W, H);
    for (i, cell) in g.cells().iter().enumerate() {
        let img = read(&Path::new(&data).join(format!("l{i:03}.pfm")));
        for (w, v) in want.pixels.iter_mut().zip(&img.pixels) {
            *w += v * cell.solid_angle as f32;
        }
    }
    let got = read(&out);
    let psnr = psnr_paper(&want.pixels, &got.pixels);
    assert!(psnr > 40.0, "PSNR {psnr:.1} dB");
}

#[test]
fn one_bright_texel_gives_the_olat_image_of_its_direction() {
    let dir = tempfile::tempdir().unwrap();
    let (_, model) = setup(dir.path());
    let g = grid();
    let cell = &g.cells()[g.len() / 3];
    let (w, h) = (2048, 1024);
    let (s, t) = EnvFormat::LatLong.image_point(cell.direction).unwrap();
    let (col, row) = ((s * w as f64) as usize, (t * h as f64) as usize);
    let texel_dir = EnvFormat::LatLong
        .direction((col as f64 + 0.5) / w as f64, (row as f64 + 0.5) / h as f64)
        .unwrap();
    let theta0 = std::f64::consts::PI * row as f64 / h as f64;
    let theta1 = std::f64::consts::PI * (row + 1) as f64 / h as f64;
    let omega = std::f64::consts::TAU / w as f64 * (theta0.cos() - theta1.cos());
    let mut probe = RgbImage::new(w, h);
    let i = (row * w + col) * 3;
    probe.pixels[i..i + 3].copy_from_slice(&[(1.0 / omega) as f32; 3]);
    let probe_path = dir.path().join("texel.exr");
    write_rgb(&probe_path, &probe, &WriteOptions::default()).unwrap();
    let out = dir.path().join("out.exr");
    run(&[
        "relight",
        &model,
        "--env",
        probe_path.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "-q",
    ]);
    let olat = Renderer::new(SceneKind::Spheres, W, H)
        .unwrap()
        .render(texel_dir);
    let psnr = psnr_paper(&olat.pixels, &read(&out).pixels);
    assert!(psnr > 30.0, "PSNR {psnr:.1} dB");
}

#[test]
fn env_rotate_equals_shifting_the_probe_columns() {
    let dir = tempfile::tempdir().unwrap();
    let (_, model) = setup(dir.path());
    let sky = |d: [f64; 3]| [(1.0 + 3.0 * d[0].max(0.0)) as f32, (1.0 + d[1]) as f32, 1.0];
    let img = latlong_of(360, 180, sky);
    let mut shifted = RgbImage::new(360, 180);
    for row in 0..180 {
        for col in 0..360 {
            let (a, b) = ((row * 360 + col) * 3, (row * 360 + (col + 90) % 360) * 3);
            shifted.pixels[b..b + 3].copy_from_slice(&img.pixels[a..a + 3]);
        }
    }
    let (p1, p2) = (dir.path().join("a.pfm"), dir.path().join("b.pfm"));
    write_rgb(&p1, &img, &WriteOptions::default()).unwrap();
    write_rgb(&p2, &shifted, &WriteOptions::default()).unwrap();
    let (o1, o2) = (dir.path().join("o1.pfm"), dir.path().join("o2.pfm"));
    run(&[
        "relight",
        &model,
        "--env",
        p1.to_str().unwrap(),
        "--env-rotate",
        "90",
        "-o",
        o1.to_str().unwrap(),
        "-q",
    ]);
    run(&[
        "relight",
        &model,
        "--env",
        p2.to_str().unwrap(),
        "-o",
        o2.to_str().unwrap(),
        "-q",
    ]);
    let psnr = psnr_paper(&read(&o1).pixels, &read(&o2).pixels);
    assert!(psnr > 80.0, "PSNR {psnr:.1} dB");
}

#[test]
fn uncompressed_relight_matches_the_renderer_under_the_same_lights() {
    let dir = tempfile::tempdir().unwrap();
    let (data, model) = setup(dir.path());
    let (out, reference, lmap, direct) = (
        dir.path().join("relit.exr"),
        dir.path().join("reference.exr"),
        dir.path().join("lights.txt"),
        dir.path().join("direct.exr"),
    );
    let json = run(&[
        "relight",
        &model,
        "--sky",
        "--sun-elevation",
        "35",
        "--sun-azimuth",
        "120",
        "-o",
        out.to_str().unwrap(),
        "--reference",
        &data,
        "--reference-output",
        reference.to_str().unwrap(),
        "--write-light-map",
        lmap.to_str().unwrap(),
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    let psnr_model = v["frames"][0]["psnr_eq17_db"].as_f64().unwrap();
    assert!(
        psnr_model > 60.0,
        "lossless model vs reference: {psnr_model:.1} dB"
    );
    run(&[
        "render-olat",
        "--size",
        &format!("{W}x{H}"),
        "--light-map",
        lmap.to_str().unwrap(),
        "-o",
        direct.to_str().unwrap(),
        "-q",
    ]);
    let psnr = psnr_paper(&read(&direct).pixels, &read(&reference).pixels);
    assert!(psnr >= 60.0, "reference vs renderer: {psnr:.1} dB");
}

#[test]
fn relit_png_is_exposure_and_srgb_of_the_linear_result() {
    let dir = tempfile::tempdir().unwrap();
    let (_, model) = setup(dir.path());
    let (exr, png) = (dir.path().join("a.exr"), dir.path().join("a.png"));
    for out in [&exr, &png] {
        run(&[
            "relight",
            &model,
            "--light",
            "0.3,-0.4,0.8",
            "--exposure",
            "1.5",
            "-o",
            out.to_str().unwrap(),
            "-q",
        ]);
    }
    let linear = read(&exr);
    let encoded = read_rgb(&png, Encoding::Linear).unwrap();
    let opts = WriteOptions {
        exposure_ev: 1.5,
        ..Default::default()
    };
    for (l, e) in linear.pixels.iter().zip(&encoded.pixels) {
        assert!(
            (display_value(*l, &opts) - e).abs() <= 0.5 / 255.0 + 1e-6,
            "{l} → {e}"
        );
    }
}

#[test]
fn light_at_an_input_direction_gives_back_the_input_photograph() {
    // An 8-bit sRGB "photograph" dataset: the relit PNG compares directly.
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("photos");
    std::fs::create_dir(&data).unwrap();
    let g = grid();
    let r = Renderer::new(SceneKind::Relief, W, H).unwrap();
    let mut names = Vec::new();
    for (i, c) in g.cells().iter().enumerate() {
        let name = format!("p{i:02}.png");
        let mut img = r.render(c.direction);
        img.pixels.iter_mut().for_each(|v| *v *= 3.0);
        write_rgb(&data.join(&name), &img, &WriteOptions::default()).unwrap();
        names.push(name);
    }
    let lp = eigenlight::input::lp::format_lp(
        names
            .iter()
            .map(String::as_str)
            .zip(g.cells().iter().map(|c| c.direction)),
    );
    std::fs::write(data.join("photos.lp"), lp).unwrap();
    let model = dir.path().join("m.safetensors");
    let p = g.len().to_string();
    run(&[
        "compress",
        data.to_str().unwrap(),
        "-o",
        model.to_str().unwrap(),
        "--grid",
        "7",
        "-p",
        &p,
        "--quantize",
        "f32",
        "--align",
        "none",
        "-q",
    ]);
    let k = 5;
    let d = g.cells()[k].direction;
    let out = dir.path().join("relit.png");
    let light = format!("{},{},{}", d[0], d[1], d[2]);
    run(&[
        "relight",
        model.to_str().unwrap(),
        "--light",
        &light,
        "-o",
        out.to_str().unwrap(),
        "-q",
    ]);
    let want = read_rgb(&data.join(&names[k]), Encoding::Linear).unwrap();
    let got = read_rgb(&out, Encoding::Linear).unwrap();
    let worst = want
        .pixels
        .iter()
        .zip(&got.pixels)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst <= 1.0 / 255.0 + 1e-6,
        "largest difference {} codes",
        worst * 255.0
    );
}

#[test]
fn sequences_and_sky_maps() {
    let dir = tempfile::tempdir().unwrap();
    let (_, model) = setup(dir.path());
    let pattern = dir.path().join("spin_##.png");
    run(&[
        "relight",
        &model,
        "--light",
        "0.5,0,0.8",
        "--frames",
        "4",
        "-o",
        pattern.to_str().unwrap(),
        "-q",
    ]);
    for i in 0..4 {
        assert!(dir.path().join(format!("spin_{i:02}.png")).is_file());
    }
    let sky = dir.path().join("sky.exr");
    run(&[
        "sky",
        "-o",
        sky.to_str().unwrap(),
        "--size",
        "128x64",
        "--date",
        "2026-06-21",
        "--time",
        "09:00",
        "--latitude",
        "48",
        "-q",
    ]);
    let img = read(&sky);
    assert_eq!((img.width, img.height), (128, 64));
    let lapse = dir.path().join("day.exr");
    run(&[
        "relight",
        &model,
        "--sky",
        "--date",
        "2026-06-21",
        "--time",
        "06:00",
        "--time-end",
        "18:00",
        "--latitude",
        "48",
        "--frames",
        "3",
        "-o",
        lapse.to_str().unwrap(),
        "-q",
    ]);
    let noon = read(&dir.path().join("day_0001.exr"));
    let morning = read(&dir.path().join("day_0000.exr"));
    let sum = |i: &RgbImage| i.pixels.iter().map(|&v| v as f64).sum::<f64>();
    assert!(sum(&noon) > sum(&morning));
}

/// A sequence is relit as one (eigen-numbers as one matrix product), 240
/// frames at a time: each frame must equal the same turn relit on its own.
#[test]
fn sequence_frames_equal_single_frames() {
    let dir = tempfile::tempdir().unwrap();
    let (_, model) = setup(dir.path());
    for (frames, check) in [
        (4usize, vec![0usize, 1, 2, 3]),
        (245, vec![0, 239, 240, 244]),
    ] {
        let pattern = dir.path().join(format!("seq{frames}_###.exr"));
        run(&[
            "relight",
            &model,
            "--sky",
            "--light",
            "0.5,0,0.8",
            "--frames",
            &frames.to_string(),
            "-o",
            pattern.to_str().unwrap(),
            "-q",
        ]);
        let written = std::fs::read_dir(dir.path())
            .unwrap()
            .filter(|e| {
                let name = e.as_ref().unwrap().file_name();
                name.to_string_lossy().starts_with(&format!("seq{frames}_"))
            })
            .count();
        assert_eq!(written, frames);
        for i in check {
            let one = dir.path().join(format!("one_{frames}_{i}.exr"));
            let turn = (360.0 * i as f64 / frames as f64).to_string();
            run(&[
                "relight",
                &model,
                "--sky",
                "--light",
                "0.5,0,0.8",
                "--env-rotate",
                &turn,
                "-o",
                one.to_str().unwrap(),
                "-q",
            ]);
            let seq = read(&dir.path().join(format!("seq{frames}_{i:03}.exr")));
            let b = read(&one);
            let scale = b.pixels.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
            for (x, y) in seq.pixels.iter().zip(&b.pixels) {
                assert!(
                    (x - y).abs() <= 1e-4 * scale,
                    "frame {i} of {frames}: {x} vs {y}"
                );
            }
        }
    }
}

#[test]
fn bench_reports_frames_per_second_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (_, model) = setup(dir.path());
    let before: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    let out = run(&[
        "relight",
        &model,
        "--light",
        "0.5,0,0.8",
        "--frames",
        "3",
        "--bench",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["frames"], 3);
    assert!(v["frame_by_frame_fps"].as_f64().unwrap() > 0.0);
    assert!(v["sequence_fps"].as_f64().unwrap() > 0.0);
    // The frame's two halves, timed apart.
    assert!(v["eigen_numbers_ms"].as_f64().unwrap() > 0.0);
    assert!(v["sum_ms"].as_f64().unwrap() > 0.0);
    // Beside them, what reading the sum's bytes and writing the image cost.
    assert!(v["memory_floor_ms"].as_f64().unwrap() > 0.0);
    assert!(v["kernel_bytes"].as_u64().unwrap() > 0);
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), before.len());
    // Without --bench an output is needed; --bench refuses what it would not
    // use, and more frames than it holds.
    let fails = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_eigenlight"))
            .args(args)
            .current_dir(dir.path())
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?} should fail");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let light = ["relight", model.as_str(), "--light", "0.5,0,0.8"];
    assert!(fails(&light).contains("--output"));
    assert!(
        fails(&[&light[..], &["--bench", "--reference", "x"]].concat()).contains("--reference")
    );
    assert!(fails(&[&light[..], &["--bench", "-o", "x.png"]].concat()).contains("--output"));
    assert!(!dir.path().join("x.png").exists());
    let e = fails(&[&light[..], &["--bench", "--frames", "4000"]].concat());
    assert!(
        e.contains("--frames 4000") && e.contains("at most 3600"),
        "{e}"
    );
}
