//! `eigenlight export-relight`: the relight / OpenLIME folder read back by
//! the format's own rule (octahedral bilinear mix of the basis, coefficients
//! from the JPEG planes) matches `eigenlight relight --light` (8-bit PNG).
//!
//! The thresholds are what the format can carry. An RTI-like model (the
//! `relief` coin under a 49-light JPEG dome, 64×48) takes 12 planes by
//! default and relights at 41.5–44.5 dB at the six lights (grid 25). The
//! specular spheres model (the default 64×48 scene) takes the most planes
//! chosen by default, 48: 37.5–39.5 dB, `--planes 81` 39.0–40.9 dB
//! (measured 2026-12-23; with the compress defaults of before, 32.3–36.1
//! and 36.5–38.8 dB at grid 24). A wrong light mapping or plane order
//! gives well under 20 dB.

use crate::common;

use common::{Made, eigenlight, made, ok};
use eigenlight::image::Encoding;
use eigenlight::input::imageio::read_rgb;
use eigenlight::web::relight_format::{RelightInfo, octa_weights, read_relight};
use std::path::Path;
use std::sync::OnceLock;

/// A 64×48 default model (render-olat defaults: spheres, the Q = 21 grid's
/// lights; compress defaults), made once.
fn fixture() -> &'static Made {
    static F: OnceLock<Made> = OnceLock::new();
    F.get_or_init(|| {
        made(&[
            &["render-olat", "--size", "64x48", "-o", "data"],
            &["compress", "data", "-o", "m.safetensors"],
        ])
    })
}

/// An RTI-like model, `dome.safetensors`: the `relief` coin under a
/// 49-light JPEG dome, 64×48, compress defaults; made once.
fn relief_fixture() -> &'static Made {
    static F: OnceLock<Made> = OnceLock::new();
    F.get_or_init(|| {
        made(&[
            &[
                "render-olat",
                "--scene",
                "relief",
                "--lights",
                "dome:49",
                "--format",
                "jpg",
                "--size",
                "64x48",
                "-o",
                "dome",
            ],
            &["compress", "dome", "-o", "dome.safetensors"],
        ])
    })
}

fn unit(d: [f64; 3]) -> [f64; 3] {
    let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    [d[0] / n, d[1] / n, d[2] / n]
}

/// PSNR of two 8-bit pictures given as values on 0–1.
fn psnr8(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as f64;
    let mse = a
        .iter()
        .zip(b)
        .map(|(x, y)| (q(*x) - q(*y)).powi(2))
        .sum::<f64>()
        / a.len() as f64;
    if mse == 0.0 {
        return f64::INFINITY;
    }
    20.0 * 255f64.log10() - 10.0 * mse.log10()
}

const LIGHTS: [[f64; 3]; 6] = [
    [0.0, 0.0, 1.0],
    [0.5, 0.3, 0.8],
    [-0.6, 0.2, 0.7],
    [0.3, -0.7, 0.6],
    [-0.4, -0.4, 0.8],
    [0.8, 0.1, 0.45],
];

/// Exports with `extra` options and compares the folder's relight with
/// `eigenlight relight` at every light of [`LIGHTS`]; returns the PSNRs.
fn round_trip(out: &str, extra: &[&str]) -> Vec<f64> {
    round_trip_in(&fixture().root, "m.safetensors", out, extra).0
}

/// [`round_trip`] of `model` in folder `root`; also what the export printed.
fn round_trip_in(root: &Path, model: &str, out: &str, extra: &[&str]) -> (Vec<f64>, String) {
    let mut args = vec!["export-relight", model, "-o", out];
    args.extend_from_slice(extra);
    let printed = ok(root, &args);
    let folder = read_relight(&root.join(out)).unwrap();
    let psnrs = LIGHTS
        .iter()
        .enumerate()
        .map(|(i, &l)| {
            let l = unit(l);
            let png = format!("{out}-{i}.png");
            let light = format!("{},{},{}", l[0], l[1], l[2]);
            ok(root, &["relight", model, "--light", &light, "-o", &png]);
            // Read the PNG's codes as they are (linear: no decoding).
            let reference = read_rgb(&root.join(&png), Encoding::Linear).unwrap();
            let ours = folder.render(l);
            assert_eq!(
                (ours.width, ours.height),
                (reference.width, reference.height)
            );
            psnr8(&reference.pixels, &ours.pixels)
        })
        .collect();
    (psnrs, printed)
}

/// The POV-Ray dome of the project's shared data (480×320, 37 lights; a
/// renderer other than ours), when present beside the repository:
/// `cargo test --release --test suite export_relight:: -- --ignored --nocapture`.
#[test]
#[ignore = "needs ../shared/data/povray-dome"]
fn shared_dome_export_relights_like_relight() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/povray-dome/fit");
    assert!(data.is_dir(), "{} is missing", data.display());
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    ok(
        root,
        &["compress", data.to_str().unwrap(), "-o", "dome.safetensors"],
    );
    let (psnrs, s) = round_trip_in(root, "dome.safetensors", "rl", &["--json"]);
    let v: serde_json::Value = serde_json::from_str(&s).unwrap();
    eprintln!(
        "shared dome: {} planes ({:.1} dB at the nodes), node stride {}, PSNR (8-bit): {psnrs:.2?}",
        v["planes"],
        v["node_psnr_db"].as_f64().unwrap(),
        v["node_stride"]
    );
    for p in &psnrs {
        assert!(*p >= 35.0, "PSNR {p:.2} dB < 35");
    }
    // The chosen stride against every node, on pixels the fit of the
    // stride never saw (16,384 of 153,600 sampled).
    let mean = |p: &[f64]| p.iter().sum::<f64>() / p.len() as f64;
    let (every, _) = round_trip_in(root, "dome.safetensors", "rl1", &["--node-stride", "1"]);
    eprintln!("shared dome, every node: {every:.2?}");
    assert!(
        mean(&psnrs) >= mean(&every) - 0.1,
        "{:.2} against {:.2} dB",
        mean(&psnrs),
        mean(&every)
    );
}

#[test]
fn an_rti_dome_model_exports_at_35_db_with_few_planes() {
    let root = relief_fixture().root.as_path();
    let (psnrs, _) = round_trip_in(root, "dome.safetensors", "rl", &[]);
    eprintln!("export-relight of a relief dome model PSNR (8-bit): {psnrs:.2?}");
    for (l, p) in LIGHTS.iter().zip(&psnrs) {
        assert!(*p >= 35.0, "light {l:?}: PSNR {p:.2} dB < 35");
    }
    // The data chose the planes: far fewer than the specular spheres need.
    let info = read_relight(&root.join("rl")).unwrap().info;
    assert!(info.nplanes < 40, "{} planes", info.nplanes);
}

#[test]
fn default_export_relights_like_relight() {
    let psnrs = round_trip("rl", &[]);
    eprintln!("export-relight default round trip PSNR (8-bit): {psnrs:.2?}");
    for (l, p) in LIGHTS.iter().zip(&psnrs) {
        assert!(*p >= 31.5, "light {l:?}: PSNR {p:.2} dB < 31.5");
    }
    // The folder's description is what OpenLIME and relight expect.
    let f = fixture();
    let text = std::fs::read_to_string(f.root.join("rl/info.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["type"], "bilinear");
    assert_eq!(v["colorspace"], "mrgb");
    assert_eq!(v["format"], "jpg");
    assert_eq!(v["resolution"], 25);
    // The specular model takes many planes (the relief dome's far fewer,
    // see above), three to a JPEG, at most what the choice allows.
    let nplanes = v["nplanes"].as_u64().unwrap() as usize;
    assert!(
        (30..=eigenlight::web::relight_format::AUTO_MAX_PLANES).contains(&nplanes)
            && nplanes.is_multiple_of(3),
        "{nplanes} planes"
    );
    assert_eq!(v["quality"], 98);
    assert_eq!(v["width"], 64);
    assert_eq!(v["height"], 48);
    let info: RelightInfo = serde_json::from_value(v.clone()).unwrap();
    assert_eq!(info.basis.len(), (nplanes + 1) * 625 * 3);
    assert_eq!(info.lights.len(), 625 * 3);
    let m = &v["materials"][0];
    for key in ["scale", "bias", "range"] {
        assert_eq!(m[key].as_array().unwrap().len(), nplanes, "{key}");
    }
    for j in 0..nplanes / 3 {
        assert!(f.root.join(format!("rl/plane_{j}.jpg")).is_file());
    }
    assert!(
        !f.root
            .join(format!("rl/plane_{}.jpg", nplanes / 3))
            .exists()
    );
    // Compact: the basis is not one byte a line.
    assert!(text.len() < 5 * info.basis.len(), "{} bytes", text.len());
    let bin = std::fs::read(f.root.join("rl/materials.bin")).unwrap();
    assert_eq!(bin, info.basis);
}

#[test]
fn options_change_the_folder_and_fewer_planes_leave_no_stale_jpeg() {
    let f = fixture();
    let few = round_trip("rl9", &["--planes", "9", "--resolution", "8"]);
    let many = round_trip("rl27", &["--planes", "81"]);
    eprintln!("--planes 9 --resolution 8 PSNR (8-bit): {few:.2?}");
    eprintln!("--planes 81 PSNR (8-bit): {many:.2?}");
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert!(mean(&many) > mean(&few) + 2.0, "{few:?} vs {many:?}");
    for p in &many {
        assert!(*p >= 35.0, "PSNR {p:.2} dB < 35");
    }
    let info = read_relight(&f.root.join("rl27")).unwrap().info;
    assert_eq!((info.nplanes, info.resolution), (81, Some(25)));
    assert!(f.root.join("rl27/plane_26.jpg").is_file());
    // Again into the same folder with fewer planes: planes 3.. are removed.
    let s = ok(
        &f.root,
        &[
            "export-relight",
            "m.safetensors",
            "-o",
            "rl27",
            "--planes",
            "9",
            "--quality",
            "80",
            "--json",
        ],
    );
    let v: serde_json::Value = serde_json::from_str(&s).unwrap();
    assert_eq!(v["planes"], 9);
    assert!(v["energy"].as_f64().unwrap() > 0.8, "{v}");
    assert!(!f.root.join("rl27/plane_3.jpg").exists());
    let info = read_relight(&f.root.join("rl27")).unwrap().info;
    assert_eq!((info.nplanes, info.quality), (9, 80));
}

#[test]
fn the_octahedral_mix_is_bilinear_between_nodes() {
    // Halfway between two neighbouring nodes on the grid's centre row.
    let w = octa_weights(unit([0.1, 0.0, 0.9]), 8);
    let total: f64 = w.iter().map(|p| p.1).sum();
    assert!((total - 1.0).abs() < 1e-12);
    assert!(w.iter().all(|p| p.1 >= 0.0 && p.0 < 64));
}

#[test]
fn errors_name_the_file_or_the_option() {
    let f = fixture();
    let out = eigenlight(
        &f.root,
        &["export-relight", "missing.safetensors", "-o", "x"],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("missing.safetensors"), "{err}");
    assert!(!f.root.join("x").exists());

    for (opt, val) in [
        ("--planes", "10"),
        ("--planes", "0"),
        ("--planes", "300"),
        ("--planes", "many"),
        ("--resolution", "1"),
        ("--quality", "0"),
        ("--node-stride", "0"),
        ("--node-stride", "5"),
        ("--node-stride", "every"),
    ] {
        let out = eigenlight(
            &f.root,
            &["export-relight", "m.safetensors", "-o", "y", opt, val],
        );
        assert!(!out.status.success(), "{opt} {val} accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(opt), "{opt} {val}: {err}");
        assert!(!f.root.join("y").exists());
    }

    // An output that is a file.
    std::fs::write(f.root.join("afile"), b"x").unwrap();
    let out = eigenlight(&f.root, &["export-relight", "m.safetensors", "-o", "afile"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("afile") && err.contains("not a folder"),
        "{err}"
    );

    // A folder that is not a relight export.
    std::fs::create_dir_all(f.root.join("empty")).unwrap();
    let e = read_relight(&f.root.join("empty")).unwrap_err().to_string();
    assert!(e.contains("info.json"), "{e}");
}

#[test]
fn planes_past_every_openlime_mode_get_a_note() {
    let f = fixture();
    let run = |planes: &str| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_eigenlight"))
            .current_dir(&f.root)
            .args(["export-relight", "m.safetensors", "-o"])
            .arg(format!("note{planes}"))
            .args(["--planes", planes, "--resolution", "8"])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    // 45 planes: 5·46 + 2 = 232 uniform vectors in OpenLIME's other modes.
    let err = run("45");
    assert!(
        err.contains("232 uniform vectors") && err.contains("--planes 42"),
        "{err}"
    );
    assert!(!run("42").contains("uniform vectors"));
}

/// Relit from fewer nodes (`--node-stride`): each pixel's planes predicted
/// from every 2nd, 3rd or 4th node a side relight as the fit to every node
/// does, within the loss printed; `auto` (the default) takes the largest
/// stride whose held-out loss at the nodes is small: on the diffuse relief
/// dome a coarse one, on the specular spheres no coarser than 2, each
/// within 0.1 dB of every node. `-- --nocapture` prints the figures.
#[test]
fn fewer_projection_nodes_relight_as_every_node() {
    let root = relief_fixture().root.as_path();
    let f = fixture();
    for (root, model, least_auto, most_auto) in [
        (root, "dome.safetensors", 3, 4),
        (f.root.as_path(), "m.safetensors", 1, 2),
    ] {
        let mut means = Vec::new();
        for stride in ["1", "2", "3", "4", "auto"] {
            let out = format!("nodes-{stride}");
            let (psnrs, printed) =
                round_trip_in(root, model, &out, &["--node-stride", stride, "--json"]);
            let v: serde_json::Value = serde_json::from_str(&printed).unwrap();
            let nodes = v["projection_nodes"].as_u64().unwrap();
            let chosen = v["node_stride"].as_u64().unwrap() as usize;
            if let Ok(s) = stride.parse::<usize>() {
                assert_eq!(chosen, s);
            }
            let axis = [25, 13, 9, 7][chosen - 1];
            assert_eq!(nodes, axis * axis, "stride {stride}");
            // Each stride tried, largest first, with its held-out error: auto
            // passed over those past the bound and took the first within it.
            let errors: Vec<(usize, f64)> = v["node_stride_errors"]
                .as_array()
                .unwrap()
                .iter()
                .map(|e| {
                    (
                        e["stride"].as_u64().unwrap() as usize,
                        e["error"].as_f64().unwrap(),
                    )
                })
                .collect();
            if stride == "auto" {
                let bound = eigenlight::web::relight_format::NODE_STRIDE_LOSS;
                for &(s, e) in &errors {
                    assert!(s >= chosen, "{errors:?}");
                    assert!((s == chosen) == (e <= bound), "{errors:?}");
                }
                assert!(
                    chosen == 1 || errors.last().unwrap().0 == chosen,
                    "{errors:?}"
                );
            }
            eprintln!("{model} node stride {stride}: held-out errors {errors:.3?}");
            let mean = psnrs.iter().sum::<f64>() / psnrs.len() as f64;
            eprintln!(
                "{model} node stride {stride} ({chosen}, {nodes} nodes): {psnrs:.2?}, mean {mean:.2} dB"
            );
            means.push((chosen, mean, psnrs));
        }
        let (_, every, ref each) = means[0];
        // Strides 2 and auto: as every node (2 lost nothing on either
        // model when measured, 3 and 4 up to 0.2 and 1.4 dB on the spheres).
        for (chosen, mean, psnrs) in [&means[1], &means[4]] {
            assert!(
                *mean >= every - 0.1,
                "{model}, stride {chosen}: {mean:.2} dB against {every:.2} dB at every node"
            );
            for (a, b) in psnrs.iter().zip(each) {
                assert!(
                    *a >= b - 0.3,
                    "{model}, stride {chosen}: {a:.2} against {b:.2} dB"
                );
            }
        }
        let auto = means[4].0;
        assert!(
            (least_auto..=most_auto).contains(&auto),
            "{model}: auto took stride {auto}"
        );
        // The choice and the folder do not depend on the thread count.
        let files = |dir: &Path| {
            let mut names: Vec<_> = std::fs::read_dir(dir)
                .unwrap()
                .map(|e| e.unwrap().path())
                .collect();
            names.sort();
            names
                .iter()
                .map(|p| (p.file_name().unwrap().to_owned(), std::fs::read(p).unwrap()))
                .collect::<Vec<_>>()
        };
        let want = files(&root.join("nodes-auto"));
        for threads in ["1", "3"] {
            let out = format!("nodes-auto-{threads}");
            let r = std::process::Command::new(env!("CARGO_BIN_EXE_eigenlight"))
                .args(["export-relight", model, "-o", &out, "-q"])
                .current_dir(root)
                .env("RAYON_NUM_THREADS", threads)
                .output()
                .unwrap();
            assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
            assert!(
                files(&root.join(&out)) == want,
                "{model}: the folder differs at {threads} threads"
            );
        }
    }
}
