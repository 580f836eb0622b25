//! Integration tests of the `eigenlight` binary: bad input must give a
//! non-zero exit status, an error naming the culprit (file, line or value),
//! no panic, and no output file or folder; good input must succeed.
//!
//! Every test works in its own temporary folder, which is the command's
//! working directory, so paths in messages are short relative ones.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus};

/// What one run of the binary gave back.
#[derive(Debug)]
struct Run {
    status: ExitStatus,
    stdout: String,
    stderr: String,
}

/// Runs `eigenlight ARGS` with `dir` as the working directory.
fn run(dir: &Path, args: &[&str]) -> Run {
    let out = Command::new(env!("CARGO_BIN_EXE_eigenlight"))
        .args(args)
        .current_dir(dir)
        .env("NO_COLOR", "1")
        .env_remove("RUST_BACKTRACE")
        .output()
        .expect("cannot start the eigenlight binary");
    Run {
        status: out.status,
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

impl Run {
    fn dump(&self) -> String {
        format!(
            "status: {:?}\n--- stdout ---\n{}\n--- stderr ---\n{}",
            self.status, self.stdout, self.stderr
        )
    }

    /// Asserts a clean failure: non-zero exit (not a signal), no panic, an
    /// error message holding every one of `needles`.
    fn fails_with(&self, needles: &[&str]) -> &Self {
        assert!(!self.status.success(), "expected failure\n{}", self.dump());
        assert!(
            self.status.code().is_some(),
            "killed by a signal\n{}",
            self.dump()
        );
        assert!(!self.stderr.contains("panicked"), "panic\n{}", self.dump());
        assert!(
            self.stderr.contains("error"),
            "no error message\n{}",
            self.dump()
        );
        for n in needles {
            assert!(
                self.stderr.contains(n),
                "stderr lacks {n:?}\n{}",
                self.dump()
            );
        }
        self
    }

    /// Asserts success without a panic.
    fn succeeds(&self) -> &Self {
        assert!(self.status.success(), "expected success\n{}", self.dump());
        assert!(!self.stderr.contains("panicked"), "panic\n{}", self.dump());
        self
    }

    /// stdout parsed as JSON.
    fn json(&self) -> serde_json::Value {
        serde_json::from_str(&self.stdout)
            .unwrap_or_else(|e| panic!("stdout is not JSON ({e})\n{}", self.dump()))
    }
}

/// The names in folder `dir`.
fn names(dir: &Path) -> BTreeSet<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect()
}

/// Asserts that `dir` holds no temporary file left by an atomic write.
fn no_temp_files(dir: &Path) {
    let stray: Vec<_> = names(dir)
        .into_iter()
        .filter(|n| n.starts_with(".eigenlight-") || n.ends_with(".tmp"))
        .collect();
    assert!(
        stray.is_empty(),
        "stray temporary files in {}: {stray:?}",
        dir.display()
    );
}

const W: usize = 8;
const H: usize = 6;

/// Five directions on the upper hemisphere (not on any grid's cell centres).
const LIGHTS: [[f64; 3]; 5] = [
    [0.0, 0.0, 1.0],
    [0.5, 0.0, 0.866],
    [0.0, 0.5, 0.866],
    [-0.5, 0.0, 0.866],
    [0.0, -0.5, 0.866],
];

/// Writes a little-endian colour PFM (bottom row first), pixel (x, y) with y
/// = 0 at the top, channel c given by `f`.
fn write_pfm(path: &Path, w: usize, h: usize, f: impl Fn(usize, usize, usize) -> f32) {
    let mut bytes = format!("PF\n{w} {h}\n-1.0\n").into_bytes();
    for y in (0..h).rev() {
        for x in 0..w {
            for c in 0..3 {
                bytes.extend(f(x, y, c).to_le_bytes());
            }
        }
    }
    std::fs::write(path, bytes).unwrap();
}

/// A Lambert-like OLAT image of size `w`×`h` for light `l`: every pixel has
/// its own normal, every channel its own albedo.
fn write_olat(path: &Path, w: usize, h: usize, l: [f64; 3]) {
    write_pfm(path, w, h, |x, y, c| {
        let nx = (x as f64 + 0.5) / w as f64 - 0.5;
        let ny = 0.5 - (y as f64 + 0.5) / h as f64;
        let nz = (1.0 - nx * nx - ny * ny).sqrt();
        let d = (nx * l[0] + ny * l[1] + nz * l[2]).max(0.0);
        ((0.3 + 0.2 * c as f64) * d + 0.01) as f32
    });
}

/// Writes `D/lights.lp` with `text` under `dir` (creating `D`) and returns `D`.
fn write_lp(dir: &Path, text: &str) -> PathBuf {
    let d = dir.join("D");
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(d.join("lights.lp"), text).unwrap();
    d
}

/// A valid dataset in `dir/D`: images a.pfm … e.pfm (8×6) on lines 2–6 of
/// lights.lp, one per direction of [`LIGHTS`].
fn good_dataset(dir: &Path) -> PathBuf {
    let mut text = format!("{}\n", LIGHTS.len());
    let d = write_lp(dir, "");
    for (i, l) in LIGHTS.iter().enumerate() {
        let name = format!("{}.pfm", (b'a' + i as u8) as char);
        write_olat(&d.join(&name), W, H, *l);
        text.push_str(&format!("{name} {} {} {}\n", l[0], l[1], l[2]));
    }
    std::fs::write(d.join("lights.lp"), text).unwrap();
    d
}

/// `compress D -o m.safetensors` with options that suit [`good_dataset`].
const COMPRESS: [&str; 8] = [
    "compress",
    "D",
    "-o",
    "m.safetensors",
    "--grid",
    "5",
    "--components",
    "3",
];

/// Runs [`COMPRESS`] plus `extra`, in `dir`.
fn compress(dir: &Path, extra: &[&str]) -> Run {
    let mut args = COMPRESS.to_vec();
    args.extend_from_slice(extra);
    run(dir, &args)
}

/// Asserts that `compress` failed with `needles` and wrote no model.
fn compress_fails(dir: &Path, extra: &[&str], needles: &[&str]) -> Run {
    let r = compress(dir, extra);
    r.fails_with(needles);
    assert!(
        !dir.join("m.safetensors").exists(),
        "a model was written\n{}",
        r.dump()
    );
    no_temp_files(dir);
    r
}

/// Renders a dataset with the built-in renderer into `dir/name`.
fn render(dir: &Path, name: &str, size: &str, lights: &str, format: &str) {
    run(
        dir,
        &[
            "render-olat",
            "-o",
            name,
            "--size",
            size,
            "--lights",
            lights,
            "--format",
            format,
            "--quiet",
        ],
    )
    .succeeds();
}

// ---------------------------------------------------------------------------
// The baseline: the datasets the error tests break are themselves good.

#[test]
fn good_dataset_opens_and_compresses() {
    let t = tempfile::tempdir().unwrap();
    good_dataset(t.path());
    let r = run(t.path(), &["info", "D", "--json"]);
    let v = r.succeeds().json();
    assert_eq!(v["kind"], "dataset");
    assert_eq!(v["images"], 5);
    assert_eq!(
        (v["width"].as_u64(), v["height"].as_u64()),
        (Some(8), Some(6))
    );
    assert!(v["grid"].is_null(), "irregular lights: {v}");
    compress(t.path(), &[]).succeeds();
    assert!(t.path().join("m.safetensors").is_file());
    no_temp_files(t.path());
}

// ---------------------------------------------------------------------------
// 1. The count on the first line disagrees with the light lines.

#[test]
fn lp_count_larger_than_the_lines() {
    let t = tempfile::tempdir().unwrap();
    let d = good_dataset(t.path());
    let text = std::fs::read_to_string(d.join("lights.lp")).unwrap();
    std::fs::write(d.join("lights.lp"), text.replacen('5', "7", 1)).unwrap();
    let needles = ["lights.lp", "7 lights", "only 5"];
    run(t.path(), &["info", "D"]).fails_with(&needles);
    compress_fails(t.path(), &[], &needles);
}

#[test]
fn lp_count_smaller_than_the_lines() {
    let t = tempfile::tempdir().unwrap();
    let d = good_dataset(t.path());
    let text = std::fs::read_to_string(d.join("lights.lp")).unwrap();
    std::fs::write(d.join("lights.lp"), text.replacen('5', "3", 1)).unwrap();
    // Lines 2–4 are the three lights announced; line 5 is one too many.
    let needles = ["lights.lp:5", "3 lights", "more lines"];
    run(t.path(), &["info", "D"]).fails_with(&needles);
    compress_fails(t.path(), &[], &needles);
}

#[test]
fn lp_count_that_is_not_a_number() {
    let t = tempfile::tempdir().unwrap();
    let d = good_dataset(t.path());
    let text = std::fs::read_to_string(d.join("lights.lp")).unwrap();
    std::fs::write(d.join("lights.lp"), text.replacen('5', "five", 1)).unwrap();
    run(t.path(), &["info", "D"]).fails_with(&["lights.lp:1", "five"]);
    compress_fails(t.path(), &[], &["lights.lp:1", "five"]);
}

#[test]
fn lp_line_with_a_bad_number() {
    let t = tempfile::tempdir().unwrap();
    write_lp(t.path(), "2\na.pfm 0 0 1\nb.pfm 0 zero 1\n");
    run(t.path(), &["info", "D"]).fails_with(&["lights.lp:3", "\"zero\""]);
    write_lp(t.path(), "2\na.pfm 0 0 1\n0 0 1\n");
    run(t.path(), &["info", "D"]).fails_with(&["lights.lp:3"]);
    write_lp(t.path(), "1\na.pfm 0 inf 1\n");
    run(t.path(), &["info", "D"]).fails_with(&["lights.lp:2", "inf"]);
}

#[test]
fn empty_lp_file() {
    let t = tempfile::tempdir().unwrap();
    write_lp(t.path(), "");
    run(t.path(), &["info", "D"]).fails_with(&["lights.lp", "empty"]);
    write_lp(t.path(), "0\n");
    run(t.path(), &["info", "D"]).fails_with(&["lights.lp", "no usable lights"]);
}

// ---------------------------------------------------------------------------
// 2. An image named in the .lp does not exist.

#[test]
fn missing_image_names_the_image_and_the_line() {
    let t = tempfile::tempdir().unwrap();
    let d = good_dataset(t.path());
    std::fs::remove_file(d.join("b.pfm")).unwrap();
    let needles = ["lights.lp:3", "b.pfm", "does not exist"];
    run(t.path(), &["info", "D"]).fails_with(&needles);
    compress_fails(t.path(), &[], &needles);
}

#[test]
fn image_with_an_unknown_extension_names_the_line() {
    let t = tempfile::tempdir().unwrap();
    let d = good_dataset(t.path());
    let text = std::fs::read_to_string(d.join("lights.lp")).unwrap();
    std::fs::write(d.join("lights.lp"), text.replace("c.pfm", "c.bmp")).unwrap();
    run(t.path(), &["info", "D"]).fails_with(&["lights.lp:4", "c.bmp"]);
}

// ---------------------------------------------------------------------------
// 3. Unreadable images.

#[test]
fn garbage_png_names_the_image() {
    let t = tempfile::tempdir().unwrap();
    let d = good_dataset(t.path());
    std::fs::write(d.join("x.png"), b"this is not a PNG file at all, just text").unwrap();
    let text = std::fs::read_to_string(d.join("lights.lp")).unwrap();
    std::fs::write(d.join("lights.lp"), text.replace("d.pfm", "x.png")).unwrap();
    run(t.path(), &["info", "D"]).fails_with(&["x.png"]);
    compress_fails(t.path(), &[], &["x.png"]);
}

#[test]
fn garbage_pfm_and_exr_name_the_image() {
    let t = tempfile::tempdir().unwrap();
    for name in ["x.pfm", "x.exr", "x.hdr", "x.jpg", "x.tif"] {
        let d = good_dataset(t.path());
        std::fs::write(d.join(name), [0x5au8; 200]).unwrap();
        let text = std::fs::read_to_string(d.join("lights.lp")).unwrap();
        std::fs::write(d.join("lights.lp"), text.replace("d.pfm", name)).unwrap();
        run(t.path(), &["info", "D"]).fails_with(&[name]);
        compress_fails(t.path(), &[], &[name]);
        std::fs::remove_dir_all(&d).unwrap();
    }
}

#[test]
fn empty_image_file_names_the_image() {
    let t = tempfile::tempdir().unwrap();
    let d = good_dataset(t.path());
    std::fs::write(d.join("c.pfm"), b"").unwrap();
    run(t.path(), &["info", "D"]).fails_with(&["c.pfm"]);
    compress_fails(t.path(), &[], &["c.pfm"]);
}

/// Renders a 16×12 dome:8 dataset in `format`, cuts image 3 to half its
/// bytes and expects compress to name it.
fn truncated_image(format: &str) {
    let t = tempfile::tempdir().unwrap();
    render(t.path(), "D", "16x12", "dome:8", format);
    let img = t.path().join(format!("D/olat_003.{format}"));
    let bytes = std::fs::read(&img).unwrap();
    std::fs::write(&img, &bytes[..bytes.len() / 2]).unwrap();
    let name = format!("olat_003.{format}");
    // info reads only the headers (it may or may not notice), but it must
    // never panic; compress reads the pixels and must name the image.
    let r = run(t.path(), &["info", "D"]);
    assert!(!r.stderr.contains("panicked"), "{}", r.dump());
    if !r.status.success() {
        r.fails_with(&[&name]);
    }
    let r = run(
        t.path(),
        &[
            "compress",
            "D",
            "-o",
            "m.safetensors",
            "--grid",
            "5",
            "-p",
            "3",
        ],
    );
    r.fails_with(&[&name]);
    assert!(!t.path().join("m.safetensors").exists(), "{}", r.dump());
    no_temp_files(t.path());
}

#[test]
fn truncated_pfm_names_the_image() {
    truncated_image("pfm");
}

#[test]
fn truncated_exr_names_the_image() {
    truncated_image("exr");
}

#[test]
fn truncated_hdr_names_the_image() {
    truncated_image("hdr");
}

// ---------------------------------------------------------------------------
// 4. Images of different sizes.

#[test]
fn mixed_sizes_name_the_image_and_both_sizes() {
    let t = tempfile::tempdir().unwrap();
    let d = good_dataset(t.path());
    write_olat(&d.join("c.pfm"), 7, 6, LIGHTS[2]);
    let needles = ["c.pfm", "7×6", "8×6", "a.pfm"];
    run(t.path(), &["info", "D"]).fails_with(&needles);
    compress_fails(t.path(), &[], &needles);
}

// ---------------------------------------------------------------------------
// 5. A zero light vector.

#[test]
fn zero_light_vector_names_the_line() {
    let t = tempfile::tempdir().unwrap();
    let d = good_dataset(t.path());
    let text = std::fs::read_to_string(d.join("lights.lp")).unwrap();
    let text = text.replace("c.pfm 0 0.5 0.866", "c.pfm 0 0 0");
    std::fs::write(d.join("lights.lp"), text).unwrap();
    let needles = ["lights.lp:4", "zero vector"];
    run(t.path(), &["info", "D"]).fails_with(&needles);
    compress_fails(t.path(), &[], &needles);
    // A vector shorter than the tolerance counts as zero too.
    let text = std::fs::read_to_string(d.join("lights.lp")).unwrap();
    std::fs::write(
        d.join("lights.lp"),
        text.replace("c.pfm 0 0 0", "c.pfm 0 0 1e-9"),
    )
    .unwrap();
    run(t.path(), &["info", "D"]).fails_with(&needles);
}

// ---------------------------------------------------------------------------
// 6. A light below the horizon.

#[test]
fn below_horizon_light_is_an_error_unless_dropped() {
    let t = tempfile::tempdir().unwrap();
    let d = good_dataset(t.path());
    let text = std::fs::read_to_string(d.join("lights.lp")).unwrap();
    let text = text.replace("d.pfm -0.5 0 0.866", "d.pfm -0.5 0 -0.866");
    std::fs::write(d.join("lights.lp"), text).unwrap();
    let needles = ["lights.lp:5", "below the horizon", "--drop-below-horizon"];
    run(t.path(), &["info", "D"]).fails_with(&needles);
    compress_fails(t.path(), &[], &needles);

    // Dropped: info says so, and counts four images.
    let r = run(t.path(), &["info", "D", "--drop-below-horizon"]);
    r.succeeds();
    assert!(
        r.stderr.contains("left out 1 light") && r.stderr.contains('5'),
        "{}",
        r.dump()
    );
    assert!(r.stdout.contains("images       4"), "{}", r.dump());
    let v = run(t.path(), &["info", "D", "--drop-below-horizon", "--json"])
        .succeeds()
        .json();
    assert_eq!(v["images"], 4, "{v}");
    assert_eq!(v["dropped_below_horizon"], serde_json::json!([5]), "{v}");

    // compress too.
    let r = compress(t.path(), &["--drop-below-horizon"]);
    r.succeeds();
    assert!(r.stderr.contains("left out 1 light"), "{}", r.dump());
    assert!(t.path().join("m.safetensors").is_file());
    let v = run(t.path(), &["info", "m.safetensors", "--json"])
        .succeeds()
        .json();
    assert_eq!(v["lights"], 4, "{v}");
}

#[test]
fn all_lights_below_the_horizon_dropped_is_an_error() {
    let t = tempfile::tempdir().unwrap();
    let d = write_lp(t.path(), "2\na.pfm 0 0 -1\nb.pfm 0 1 -1\n");
    write_olat(&d.join("a.pfm"), W, H, [0.0, 0.0, 1.0]);
    write_olat(&d.join("b.pfm"), W, H, [0.0, 0.0, 1.0]);
    run(t.path(), &["info", "D", "--drop-below-horizon"]).fails_with(&["lights.lp", "no usable"]);
    compress_fails(t.path(), &["--drop-below-horizon"], &["lights.lp"]);
}

// ---------------------------------------------------------------------------
// 7. Non-finite pixels.

#[test]
fn nan_pixel_names_the_image() {
    let t = tempfile::tempdir().unwrap();
    let d = good_dataset(t.path());
    write_pfm(&d.join("e.pfm"), W, H, |x, y, c| {
        if (x, y, c) == (3, 2, 1) {
            f32::NAN
        } else {
            0.5
        }
    });
    compress_fails(t.path(), &[], &["e.pfm", "NaN", "(3, 2)"]);
}

#[test]
fn infinite_pixel_names_the_image() {
    let t = tempfile::tempdir().unwrap();
    let d = good_dataset(t.path());
    write_pfm(&d.join("b.pfm"), W, H, |x, y, _| {
        if (x, y) == (0, 5) { f32::INFINITY } else { 0.5 }
    });
    compress_fails(t.path(), &[], &["b.pfm", "inf", "(0, 5)"]);
}

// ---------------------------------------------------------------------------
// 8. Duplicate directions: a warning, not an error.

#[test]
fn duplicate_directions_warn_naming_the_lines() {
    let t = tempfile::tempdir().unwrap();
    let d = good_dataset(t.path());
    let text = std::fs::read_to_string(d.join("lights.lp")).unwrap();
    // Line 6 (e.pfm) gets line 3's (b.pfm) direction.
    let text = text.replace("e.pfm 0 -0.5 0.866", "e.pfm 0.5 0 0.866");
    std::fs::write(d.join("lights.lp"), text).unwrap();
    let r = run(t.path(), &["info", "D"]);
    r.succeeds();
    assert!(
        r.stderr.contains("warning") && r.stderr.contains("lines 3 and 6"),
        "{}",
        r.dump()
    );
    let v = run(t.path(), &["info", "D", "--json"]).succeeds().json();
    assert_eq!(v["duplicate_directions"], 1, "{v}");
    let r = compress(t.path(), &[]);
    r.succeeds();
    assert!(
        r.stderr.contains("warning") && r.stderr.contains("lines 3 and 6"),
        "{}",
        r.dump()
    );
    assert!(t.path().join("m.safetensors").is_file());
}

// ---------------------------------------------------------------------------
// .lp parsing edge cases that must succeed.

/// Writes images for `names` (8×6) in `dir/D` and the .lp `text`, then checks
/// `info --json` reports `names.len()` images of 8×6.
fn lp_variant_reads(text: &str, names: &[&str]) {
    let t = tempfile::tempdir().unwrap();
    let d = write_lp(t.path(), text);
    for (i, n) in names.iter().enumerate() {
        write_olat(&d.join(n), W, H, LIGHTS[i % LIGHTS.len()]);
    }
    let r = run(t.path(), &["info", "D", "--json"]);
    let v = r.succeeds().json();
    assert_eq!(v["kind"], "dataset", "{v}");
    assert_eq!(v["images"], names.len(), "{text:?}: {v}");
    assert_eq!(v["width"], W, "{v}");
    assert_eq!(v["height"], H, "{v}");
    // The text form works too, and so does naming the .lp itself.
    let r = run(t.path(), &["info", "D/lights.lp"]);
    r.succeeds();
    assert!(
        r.stdout.contains(&format!("images       {}", names.len())),
        "{}",
        r.dump()
    );
}

#[test]
fn lp_with_crlf_line_endings() {
    lp_variant_reads(
        "3\r\na.pfm 0 0 1\r\nb.pfm 0.5 0 0.866\r\nc.pfm 0 0.5 0.866\r\n",
        &["a.pfm", "b.pfm", "c.pfm"],
    );
}

#[test]
fn lp_with_tabs_between_fields() {
    lp_variant_reads(
        "3\na.pfm\t0\t0\t1\nb.pfm\t\t0.5 \t0\t0.866\t\nc.pfm 0 0.5\t0.866\n",
        &["a.pfm", "b.pfm", "c.pfm"],
    );
}

#[test]
fn lp_with_spaces_in_image_names() {
    lp_variant_reads(
        "3\nmy image 1.pfm 0 0 1\nmy  image 2.pfm 0.5 0 0.866\nthird one.pfm 0 0.5 0.866\n",
        &["my image 1.pfm", "my  image 2.pfm", "third one.pfm"],
    );
}

#[test]
fn lp_without_a_final_newline() {
    lp_variant_reads(
        "3\na.pfm 0 0 1\nb.pfm 0.5 0 0.866\nc.pfm 0 0.5 0.866",
        &["a.pfm", "b.pfm", "c.pfm"],
    );
}

#[test]
fn lp_with_everything_at_once() {
    lp_variant_reads(
        "\u{feff}4  \r\n\r\nimg one.pfm\t0\t0\t1 \r\nimg\ttwo.pfm 0.5\t0 0.866  \r\n\
         \r\nthree.pfm   0 0.5 0.866\t\r\nfour 4.pfm -0.5 0 0.866",
        &["img one.pfm", "img\ttwo.pfm", "three.pfm", "four 4.pfm"],
    );
}

#[test]
fn lp_with_unnormalised_vectors() {
    lp_variant_reads("2\na.pfm 0 0 5\nb.pfm 3 0 4\n", &["a.pfm", "b.pfm"]);
}

// ---------------------------------------------------------------------------
// 9. Missing dataset folder; folder without a .lp; two .lp files.

#[test]
fn info_on_a_missing_folder() {
    let t = tempfile::tempdir().unwrap();
    run(t.path(), &["info", "missing_folder"]).fails_with(&["missing_folder"]);
    run(t.path(), &["info", "missing.lp"]).fails_with(&["missing.lp"]);
    compress_fails(t.path(), &[], &["D"]);
}

#[test]
fn info_on_a_folder_without_a_light_file() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path().join("D");
    std::fs::create_dir(&d).unwrap();
    write_olat(&d.join("a.pfm"), W, H, LIGHTS[0]);
    run(t.path(), &["info", "D"]).fails_with(&["D", "no .lp"]);
    compress_fails(t.path(), &[], &["D", "no .lp"]);
}

#[test]
fn info_on_a_folder_with_two_light_files() {
    let t = tempfile::tempdir().unwrap();
    let d = good_dataset(t.path());
    std::fs::copy(d.join("lights.lp"), d.join("other.lp")).unwrap();
    run(t.path(), &["info", "D"]).fails_with(&["lights.lp", "other.lp"]);
    // Naming one of them works.
    run(t.path(), &["info", "D/other.lp"]).succeeds();
}

// ---------------------------------------------------------------------------
// 10. Broken model files.

/// A real model (8×6, Q = 5, P = 4) rendered and compressed in `dir`.
fn real_model(dir: &Path) -> Vec<u8> {
    render(dir, "D", "8x6", "grid:5", "exr");
    run(
        dir,
        &[
            "compress",
            "D",
            "-o",
            "m.safetensors",
            "--grid",
            "5",
            "--components",
            "4",
            "--quiet",
        ],
    )
    .succeeds();
    std::fs::read(dir.join("m.safetensors")).unwrap()
}

#[test]
fn info_on_a_garbage_model() {
    let t = tempfile::tempdir().unwrap();
    std::fs::write(
        t.path().join("bad.safetensors"),
        b"\x07garbage bytes, not a model",
    )
    .unwrap();
    run(t.path(), &["info", "bad.safetensors"]).fails_with(&["bad.safetensors"]);
    run(t.path(), &["info", "bad.safetensors", "--json"]).fails_with(&["bad.safetensors"]);
    std::fs::write(t.path().join("empty.safetensors"), b"").unwrap();
    run(t.path(), &["info", "empty.safetensors"]).fails_with(&["empty.safetensors"]);
    // A huge header length must not make it allocate or panic.
    let mut huge = u64::MAX.to_le_bytes().to_vec();
    huge.extend(b"{}");
    std::fs::write(t.path().join("huge.safetensors"), huge).unwrap();
    run(t.path(), &["info", "huge.safetensors"]).fails_with(&["huge.safetensors"]);
    // A valid safetensors file that is not an eigenlight model.
    let header =
        br#"{"__metadata__":{"format":"pt"},"x":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#;
    let mut st = (header.len() as u64).to_le_bytes().to_vec();
    st.extend(header);
    st.extend(1.0f32.to_le_bytes());
    std::fs::write(t.path().join("other.safetensors"), st).unwrap();
    run(t.path(), &["info", "other.safetensors"]).fails_with(&["other.safetensors"]);
}

#[test]
fn info_on_a_truncated_model() {
    let t = tempfile::tempdir().unwrap();
    let bytes = real_model(t.path());
    let v = run(t.path(), &["info", "m.safetensors", "--json"])
        .succeeds()
        .json();
    assert_eq!(v["components"], 4, "{v}");
    let n = bytes.len();
    for cut in [n / 2, 1, 7, 8, 9, 100, n - 1] {
        std::fs::write(t.path().join("cut.safetensors"), &bytes[..cut]).unwrap();
        run(t.path(), &["info", "cut.safetensors"]).fails_with(&["cut.safetensors"]);
    }
}

#[test]
fn info_on_a_model_with_flipped_bytes() {
    // Corrupt the data part (past the header): values change, but info must
    // either succeed or fail cleanly, never panic.
    let t = tempfile::tempdir().unwrap();
    let bytes = real_model(t.path());
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let data = 8 + header_len;
    for at in [data, data + 1, (data + bytes.len()) / 2, bytes.len() - 1] {
        let mut b = bytes.clone();
        b[at] ^= 0xff;
        std::fs::write(t.path().join("x.safetensors"), &b).unwrap();
        let r = run(t.path(), &["info", "x.safetensors"]);
        assert!(!r.stderr.contains("panicked"), "{}", r.dump());
        if !r.status.success() {
            r.fails_with(&["x.safetensors"]);
        }
    }
}

// ---------------------------------------------------------------------------
// 11. Bad compress options.

#[test]
fn compress_with_zero_or_too_many_components() {
    let t = tempfile::tempdir().unwrap();
    good_dataset(t.path());
    for p in ["0", "99999"] {
        let mut args = COMPRESS.to_vec();
        args[7] = p;
        let r = run(t.path(), &args);
        r.fails_with(&[&format!("--components {p}")]);
        assert!(!t.path().join("m.safetensors").exists(), "{}", r.dump());
        no_temp_files(t.path());
    }
}

#[test]
fn compress_with_unknown_option_values() {
    let t = tempfile::tempdir().unwrap();
    good_dataset(t.path());
    for (opt, needle) in [
        ("--align", "--align \"bogus\""),
        ("--quantize", "--quantize \"bogus\""),
        ("--projection", "--projection \"bogus\""),
        ("--interpolation", "--interpolation \"bogus\""),
    ] {
        compress_fails(t.path(), &[opt, "bogus"], &[needle]);
    }
    compress_fails(t.path(), &["--input-color", "bogus"], &["bogus"]);
    compress_fails(t.path(), &["--angle-bins", "0"], &["--angle-bins"]);
    compress_fails(t.path(), &["--threshold", "1.5"], &["--threshold 1.5"]);
    // Options that COMPRESS already sets: replace its values.
    for (i, value, needle) in [
        (5, "2", "grid size 2"),
        (5, "many", "many"),
        (7, "-3", "-3"),
        (7, "three", "three"),
    ] {
        let mut args = COMPRESS.to_vec();
        args[i] = value;
        let r = run(t.path(), &args);
        r.fails_with(&[needle]);
        assert!(!t.path().join("m.safetensors").exists(), "{}", r.dump());
        no_temp_files(t.path());
    }
}

#[test]
fn compress_rbf_versus_direct_interpolation_on_irregular_lights() {
    // `direct` needs lights on the cell centres: an irregular set is refused.
    let t = tempfile::tempdir().unwrap();
    good_dataset(t.path());
    compress_fails(t.path(), &["--interpolation", "direct"], &[]);
    compress(t.path(), &["--interpolation", "nearest"]).succeeds();
}

// ---------------------------------------------------------------------------
// 12. Bad render-olat options.

#[test]
fn render_olat_with_bad_values() {
    let t = tempfile::tempdir().unwrap();
    let cases: [(&[&str], &[&str]); 10] = [
        (&["--size", "0x5"], &["0x5"]),
        (&["--size", "abc"], &["abc"]),
        (&["--size", "8xq"], &["\"q\""]),
        (&["--size", "99999x5"], &["99999x5"]),
        (&["--scene", "nope"], &["nope"]),
        (&["--lights", "dome:0"], &["dome:0"]),
        (&["--lights", "grid:1"], &["grid size 1"]),
        (&["--lights", "grid:x"], &["grid:x"]),
        (&["--lights", "sphere:3"], &["sphere:3"]),
        (&["--format", "bmp"], &["bmp"]),
    ];
    for (extra, needles) in cases {
        let mut args = vec!["render-olat", "-o", "X"];
        for default in [["--size", "8x6"], ["--lights", "dome:4"]] {
            if extra[0] != default[0] {
                args.extend(default);
            }
        }
        args.extend_from_slice(extra);
        let r = run(t.path(), &args);
        r.fails_with(needles);
        assert!(
            !t.path().join("X").exists(),
            "{extra:?} created the output folder\n{}",
            r.dump()
        );
    }
    // A .lp for --lights that does not exist, or holds a below-horizon light.
    let r = run(
        t.path(),
        &[
            "render-olat",
            "-o",
            "X",
            "--size",
            "8x6",
            "--lights",
            "none.lp",
        ],
    );
    r.fails_with(&["none.lp"]);
    assert!(!t.path().join("X").exists(), "{}", r.dump());
    std::fs::write(t.path().join("below.lp"), "2\na.exr 0 0 1\nb.exr 0 1 -1\n").unwrap();
    let r = run(
        t.path(),
        &[
            "render-olat",
            "-o",
            "X",
            "--size",
            "8x6",
            "--lights",
            "below.lp",
        ],
    );
    r.fails_with(&["below.lp:3"]);
    assert!(!t.path().join("X").exists(), "{}", r.dump());
}

#[test]
fn render_olat_into_a_file_or_a_folder_with_another_light_file() {
    let t = tempfile::tempdir().unwrap();
    std::fs::write(t.path().join("X"), b"a file").unwrap();
    run(
        t.path(),
        &[
            "render-olat",
            "-o",
            "X",
            "--size",
            "8x6",
            "--lights",
            "dome:4",
        ],
    )
    .fails_with(&["X", "is a file"]);
    assert_eq!(std::fs::read(t.path().join("X")).unwrap(), b"a file");
    let y = t.path().join("Y");
    std::fs::create_dir(&y).unwrap();
    std::fs::write(y.join("old.lp"), "0\n").unwrap();
    run(
        t.path(),
        &[
            "render-olat",
            "-o",
            "Y",
            "--size",
            "8x6",
            "--lights",
            "dome:4",
        ],
    )
    .fails_with(&["old.lp"]);
    assert_eq!(names(&y), BTreeSet::from(["old.lp".to_string()]));
}

// ---------------------------------------------------------------------------
// 13. Atomic model writes.

#[test]
fn compress_into_a_missing_folder_leaves_nothing() {
    let t = tempfile::tempdir().unwrap();
    good_dataset(t.path());
    let before = names(t.path());
    let r = run(
        t.path(),
        &[
            "compress",
            "D",
            "-o",
            "nowhere/m.safetensors",
            "--grid",
            "5",
            "-p",
            "3",
        ],
    );
    r.fails_with(&["nowhere/m.safetensors"]);
    assert_eq!(names(t.path()), before, "{}", r.dump());
    no_temp_files(t.path());
    no_temp_files(&t.path().join("D"));
}

#[test]
fn compress_onto_a_folder_leaves_no_temp_file() {
    let t = tempfile::tempdir().unwrap();
    good_dataset(t.path());
    std::fs::create_dir(t.path().join("m.safetensors")).unwrap();
    let r = compress(t.path(), &[]);
    r.fails_with(&["m.safetensors"]);
    assert!(t.path().join("m.safetensors").is_dir());
    no_temp_files(t.path());
}

#[test]
fn failed_compress_leaves_an_existing_model_unchanged() {
    let t = tempfile::tempdir().unwrap();
    let d = good_dataset(t.path());
    compress(t.path(), &["--quiet"]).succeeds();
    let model = std::fs::read(t.path().join("m.safetensors")).unwrap();
    let check = |r: Run| {
        r.fails_with(&[]);
        assert_eq!(
            std::fs::read(t.path().join("m.safetensors")).unwrap(),
            model,
            "the model changed\n{}",
            r.dump()
        );
        no_temp_files(t.path());
    };
    // A bad option.
    check(compress(t.path(), &["--components", "0"]));
    check(compress(t.path(), &["--align", "bogus"]));
    // A dataset broken in its pixels (found only while compressing) …
    let e = std::fs::read(d.join("e.pfm")).unwrap();
    write_pfm(&d.join("e.pfm"), W, H, |_, _, _| f32::NAN);
    check(compress(t.path(), &[]));
    std::fs::write(d.join("e.pfm"), e).unwrap();
    // … or in its light file.
    std::fs::write(d.join("lights.lp"), "2\na.pfm 0 0 1\n").unwrap();
    check(compress(t.path(), &[]));
}

// ---------------------------------------------------------------------------
// 14. The happy path.

#[test]
fn render_info_compress_info() {
    let t = tempfile::tempdir().unwrap();
    let r = run(
        t.path(),
        &[
            "render-olat",
            "--size",
            "16x12",
            "--lights",
            "grid:5",
            "-o",
            "D",
        ],
    );
    r.succeeds();
    assert!(r.stderr.contains("wrote 21 lights"), "{}", r.dump());

    let v = run(t.path(), &["info", "D", "--json"]).succeeds().json();
    assert_eq!(v["kind"], "dataset");
    let cells = v["grid"]["cells"].as_u64().expect("grid.cells");
    assert_eq!(v["images"].as_u64(), Some(cells), "{v}");
    assert_eq!(v["grid"]["q"], 5, "{v}");
    assert_eq!(v["grid"]["cells_covered"].as_u64(), Some(cells), "{v}");
    assert_eq!(
        (v["width"].as_u64(), v["height"].as_u64()),
        (Some(16), Some(12))
    );
    assert_eq!(v["formats"], serde_json::json!(["EXR"]), "{v}");

    let r = run(t.path(), &["info", "D"]);
    r.succeeds();
    assert!(r.stdout.contains("Q = 5"), "{}", r.dump());

    let r = run(
        t.path(),
        &[
            "compress",
            "D",
            "--grid",
            "5",
            "-p",
            "6",
            "-o",
            "m.safetensors",
            "--json",
        ],
    );
    let c = r.succeeds().json();
    assert_eq!(c["components"], 6, "{c}");
    assert_eq!(c["lights"].as_u64(), Some(cells), "{c}");
    assert_eq!(c["q"], 5, "{c}");
    let bpp = c["bytes_per_pixel"].as_f64().expect("bytes_per_pixel");
    assert!(bpp > 0.0, "{c}");
    no_temp_files(t.path());

    let m = run(t.path(), &["info", "m.safetensors", "--json"])
        .succeeds()
        .json();
    assert_eq!(m["kind"], "model");
    assert_eq!(m["components"], 6, "{m}");
    assert_eq!(
        (m["width"].as_u64(), m["height"].as_u64()),
        (Some(16), Some(12))
    );
    assert_eq!(m["q"], 5, "{m}");
    assert_eq!(m["bytes_per_pixel"].as_f64(), Some(bpp), "{m}");
    assert_eq!(
        m["file_bytes"].as_u64(),
        Some(
            std::fs::metadata(t.path().join("m.safetensors"))
                .unwrap()
                .len()
        ),
        "{m}"
    );
    let r = run(t.path(), &["info", "m.safetensors"]);
    r.succeeds();
    assert!(r.stdout.contains("P = 6"), "{}", r.dump());

    // --quiet: nothing on stderr (and nothing on stdout without --json).
    let r = run(
        t.path(),
        &[
            "compress",
            "D",
            "--grid",
            "5",
            "-p",
            "6",
            "-o",
            "q.safetensors",
            "--quiet",
        ],
    );
    r.succeeds();
    assert_eq!(r.stderr, "", "{}", r.dump());
    assert_eq!(r.stdout, "", "{}", r.dump());
    assert!(t.path().join("q.safetensors").is_file());
    // Without it, a summary line on stderr.
    let r = run(
        t.path(),
        &[
            "compress",
            "D",
            "--grid",
            "5",
            "-p",
            "6",
            "-o",
            "q.safetensors",
        ],
    );
    r.succeeds();
    assert!(r.stderr.contains("wrote q.safetensors"), "{}", r.dump());
}

#[test]
fn quiet_render_olat_prints_nothing() {
    let t = tempfile::tempdir().unwrap();
    let r = run(
        t.path(),
        &[
            "--quiet",
            "render-olat",
            "--size",
            "8x6",
            "--lights",
            "dome:8",
            "-o",
            "D",
        ],
    );
    r.succeeds();
    assert_eq!(r.stderr, "", "{}", r.dump());
    assert_eq!(r.stdout, "", "{}", r.dump());
    let v = run(t.path(), &["info", "D", "--json"]).succeeds().json();
    assert_eq!(v["images"], 8, "{v}");
    assert!(v["grid"].is_null(), "a dome is not on a grid: {v}");
}

#[test]
fn compress_with_every_alignment_and_quantisation() {
    let t = tempfile::tempdir().unwrap();
    render(t.path(), "D", "8x6", "grid:5", "pfm");
    for align in ["none", "major-axis"] {
        for quant in ["f32", "f16", "u8"] {
            let out = format!("{align}-{quant}.safetensors");
            let c = run(
                t.path(),
                &[
                    "compress",
                    "D",
                    "--grid",
                    "5",
                    "-p",
                    "4",
                    "--align",
                    align,
                    "--quantize",
                    quant,
                    "--angle-bins",
                    "36",
                    "-o",
                    &out,
                    "--json",
                ],
            )
            .succeeds()
            .json();
            assert_eq!(c["alignment"], align, "{c}");
            assert_eq!(c["quantization"], quant, "{c}");
            let m = run(t.path(), &["info", &out, "--json"]).succeeds().json();
            assert_eq!(m["alignment"], align, "{m}");
            assert_eq!(m["quantization"], quant, "{m}");
        }
    }
}

// ---------------------------------------------------------------------------
// Degenerate but valid data, and message quality.

#[test]
fn degenerate_datasets_compress_cleanly() {
    // All black, constant, and a single light: no NaN, a loadable model.
    let t = tempfile::tempdir().unwrap();
    let cases: [(&str, &[f32]); 3] = [("zero", &[0.0; 3]), ("const", &[0.5; 3]), ("one", &[0.5])];
    for (name, values) in cases {
        let d = t.path().join(name);
        std::fs::create_dir(&d).unwrap();
        let mut text = format!("{}\n", values.len());
        for (i, &v) in values.iter().enumerate() {
            write_pfm(&d.join(format!("i{i}.pfm")), W, H, |_, _, _| v);
            let l = LIGHTS[i];
            text.push_str(&format!("i{i}.pfm {} {} {}\n", l[0], l[1], l[2]));
        }
        std::fs::write(d.join("l.lp"), text).unwrap();
        for align in ["none", "major-axis"] {
            let out = format!("{name}-{align}.safetensors");
            let c = run(
                t.path(),
                &[
                    "compress",
                    name,
                    "--grid",
                    "5",
                    "-p",
                    "3",
                    "--align",
                    align,
                    "--quantize",
                    "u8",
                    "-o",
                    &out,
                    "--json",
                ],
            )
            .succeeds()
            .json();
            assert!(
                c["energy_total"].as_f64().is_some_and(f64::is_finite),
                "{c}"
            );
            let m = run(t.path(), &["info", &out, "--json"]).succeeds().json();
            assert!(
                m["energy_total"].as_f64().is_some_and(f64::is_finite),
                "{m}"
            );
        }
    }
}

/// How often `needle` occurs in `haystack`.
fn count(haystack: &str, needle: &str) -> usize {
    haystack.matches(needle).count()
}

#[test]
fn io_errors_state_the_os_error_once() {
    let t = tempfile::tempdir().unwrap();
    let r = run(t.path(), &["info", "missing_folder"]);
    r.fails_with(&["missing_folder"]);
    assert_eq!(
        count(&r.stderr, "no such file or folder"),
        1,
        "{}",
        r.dump()
    );

    let r = run(
        t.path(),
        &[
            "render-olat",
            "-o",
            "X",
            "--size",
            "8x6",
            "--lights",
            "none.lp",
        ],
    );
    r.fails_with(&["none.lp"]);
    assert_eq!(count(&r.stderr, "os error"), 1, "{}", r.dump());

    good_dataset(t.path());
    std::fs::create_dir(t.path().join("m.safetensors")).unwrap();
    let r = compress(t.path(), &[]);
    r.fails_with(&["m.safetensors"]);
    assert_eq!(count(&r.stderr, "os error"), 1, "{}", r.dump());
}

#[test]
fn write_errors_do_not_name_temporary_files() {
    let t = tempfile::tempdir().unwrap();
    good_dataset(t.path());
    let r = run(
        t.path(),
        &[
            "compress",
            "D",
            "-o",
            "nowhere/m.safetensors",
            "--grid",
            "5",
            "-p",
            "3",
        ],
    );
    r.fails_with(&["nowhere/m.safetensors"]);
    assert!(!r.stderr.contains(".eigenlight-"), "{}", r.dump());
}
