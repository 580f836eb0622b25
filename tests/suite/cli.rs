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
    // Clap refuses a name not in the library's list, naming the option,
    // the value and every name (one list: `eigenlight::named`).
    for (opt, names) in [
        ("--align", "none, major-axis, auto"),
        ("--quantize", "f32, f16, u8, webp"),
        ("--projection", "equidistant, equal-area"),
        (
            "--interpolation",
            "auto, direct, nearest, rbf, smooth-rbf, hsh2",
        ),
        ("--color", "per-channel, joint"),
        ("--interpolate-in", "linear, encoded"),
        ("--choose", "auto, off"),
    ] {
        compress_fails(
            t.path(),
            &[opt, "bogus"],
            &[&format!("invalid value 'bogus' for '{opt}"), names],
        );
    }
    // Older spellings are still accepted (`8bit` for u8, `lambert` for
    // equal-area), though not listed.
    for (opt, alias) in [("--quantize", "8bit"), ("--projection", "lambert")] {
        let r = compress(t.path(), &[opt, alias, "--budget", "0"]);
        r.fails_with(&["--budget"]);
        assert!(!r.stderr.contains(&format!("'{alias}'")), "{}", r.dump());
    }
    compress_fails(t.path(), &["--input-color", "bogus"], &["bogus"]);
    compress_fails(t.path(), &["--angle-bins", "0"], &["--angle-bins"]);
    compress_fails(t.path(), &["--threshold", "1.5"], &["--threshold 1.5"]);
    // Options that COMPRESS already sets: replace its values.
    for (i, value, needle) in [
        (5, "2", "2 is not in 3..=255"),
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
    r.fails_with(&["m.safetensors", "is a folder"]);
    assert!(count(&r.stderr, "os error") <= 1, "{}", r.dump());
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

// ---------------------------------------------------------------------------
// Issue 11: a corpus of bad inputs. Every case makes its input, runs one
// command, and asserts a clean refusal: exit status 1–99 (no abort, no
// panic, no signal), a message naming the culprit, no output written and
// no temporary file left.

/// A PNG of only a header (IHDR, an empty IDAT, IEND) claiming `w`×`h`.
fn png_header_only(path: &Path, w: u32, h: u32) {
    fn chunk(out: &mut Vec<u8>, kind: &[u8], data: &[u8]) {
        out.extend((data.len() as u32).to_be_bytes());
        let start = out.len();
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        out.extend(crc32(&out[start..]).to_be_bytes());
    }
    fn crc32(bytes: &[u8]) -> u32 {
        let mut crc = !0u32;
        for &b in bytes {
            crc ^= b as u32;
            for _ in 0..8 {
                crc = if crc & 1 != 0 {
                    (crc >> 1) ^ 0xEDB8_8320
                } else {
                    crc >> 1
                };
            }
        }
        !crc
    }
    let mut ihdr = Vec::new();
    ihdr.extend(w.to_be_bytes());
    ihdr.extend(h.to_be_bytes());
    ihdr.extend([8, 2, 0, 0, 0]);
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    chunk(&mut out, b"IHDR", &ihdr);
    chunk(
        &mut out,
        b"IDAT",
        &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01],
    );
    chunk(&mut out, b"IEND", &[]);
    std::fs::write(path, out).unwrap();
}

/// A photograph-like 8-bit image (noise and gradients, so JPEG keeps many bytes).
fn write_photo(path: &Path, w: u32, h: u32) {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        let n = (x.wrapping_mul(73_856_093) ^ y.wrapping_mul(19_349_663)) % 97;
        image::Rgb([(x % 256) as u8, (y % 256) as u8, (n * 2) as u8])
    });
    img.save(path).unwrap();
}

/// A dataset `D` of one light whose image `name` is written by `make`.
fn one_image_dataset(dir: &Path, name: &str, make: impl FnOnce(&Path)) {
    let d = write_lp(dir, &format!("1\n{name} 0 0 1\n"));
    make(&d.join(name));
}

/// The dataset of [`good_dataset`] with image `c.pfm` replaced by `make`.
fn dataset_with_bad_image(dir: &Path, make: impl FnOnce(&Path)) {
    let d = good_dataset(dir);
    std::fs::remove_file(d.join("c.pfm")).unwrap();
    make(&d.join("c.pfm"));
}

/// A model `m.safetensors` of [`good_dataset`] in `dir`.
fn with_model(dir: &Path) {
    good_dataset(dir);
    compress(dir, &[]).succeeds();
}

/// Runs one bad-input case (see the section's comment). `outputs` are paths
/// (relative to the case's folder) that must not exist afterwards.
fn bad_input(
    case: &str,
    setup: impl FnOnce(&Path),
    args: &[&str],
    needles: &[&str],
    outputs: &[&str],
) {
    let t = tempfile::tempdir().unwrap();
    setup(t.path());
    let r = run(t.path(), args);
    let code = r.status.code();
    assert!(
        matches!(code, Some(1..=99)),
        "{case}: expected an exit status from 1 to 99\n{}",
        r.dump()
    );
    assert!(
        !r.stderr.contains("panicked"),
        "{case}: panic\n{}",
        r.dump()
    );
    assert!(r.stderr.contains("error"), "{case}: no error\n{}", r.dump());
    for n in needles {
        assert!(
            r.stderr.contains(n),
            "{case}: stderr lacks {n:?}\n{}",
            r.dump()
        );
    }
    for o in outputs {
        assert!(
            !t.path().join(o).exists(),
            "{case}: {o} was written\n{}",
            r.dump()
        );
    }
    no_temp_files(t.path());
    if t.path().join("D").is_dir() {
        no_temp_files(&t.path().join("D"));
    }
}

const MODEL_OUT: &[&str] = &["m.safetensors"];

#[test]
fn corpus_of_bad_light_files() {
    let compress_args = &COMPRESS[..];
    let lp_cases: [(&str, &str, &[&str]); 9] = [
        (
            "count not a number",
            "many\na.pfm 0 0 1\n",
            &["lights.lp:1", "\"many\""],
        ),
        (
            "nan component",
            "1\na.pfm 0 nan 1\n",
            &["lights.lp:2", "not finite"],
        ),
        (
            "inf component",
            "1\na.pfm inf 0 1\n",
            &["lights.lp:2", "not finite"],
        ),
        (
            "overflowing number",
            "1\na.pfm 1e999 0 1\n",
            &["lights.lp:2", "not finite"],
        ),
        (
            "zero vector",
            "1\na.pfm 0 0 0\n",
            &["lights.lp:2", "zero vector"],
        ),
        (
            "tiny vector",
            "1\na.pfm 1e-300 0 1e-300\n",
            &["lights.lp:2", "zero vector"],
        ),
        (
            "far below the horizon",
            "1\na.pfm 1 0 -0.2\n",
            &["lights.lp:2", "below the horizon"],
        ),
        ("no file name", "1\n0 0 1\n", &["lights.lp:2"]),
        (
            "count too large",
            "3\na.pfm 0 0 1\n",
            &["lights.lp", "3 lights"],
        ),
    ];
    for (case, text, needles) in lp_cases {
        bad_input(
            case,
            |dir| {
                let d = write_lp(dir, text);
                write_olat(&d.join("a.pfm"), W, H, [0.0, 0.0, 1.0]);
            },
            compress_args,
            needles,
            MODEL_OUT,
        );
    }
    // A 10 MB garbage line is quoted in part, not echoed whole.
    let t = tempfile::tempdir().unwrap();
    let d = write_lp(t.path(), "");
    let garbage = "x".repeat(10 << 20);
    std::fs::write(d.join("lights.lp"), format!("1\n{garbage}\n")).unwrap();
    let r = compress(t.path(), &[]);
    r.fails_with(&["lights.lp:2", "more characters"]);
    assert!(r.stderr.len() < 2000, "message of {} bytes", r.stderr.len());
    assert!(!t.path().join("m.safetensors").exists());
}

#[test]
fn corpus_of_bad_image_files() {
    type Make = Box<dyn Fn(&Path)>;
    let cases: Vec<(&str, Make, &[&str])> = vec![
        (
            "pfm of width 2^63-1",
            Box::new(|p: &Path| {
                std::fs::write(p, b"PF\n9223372036854775807 1\n-1.0\n\0\0\0\0").unwrap()
            }),
            &["c.pfm", "over the limit"],
        ),
        (
            "pfm of 1048576x1048576",
            Box::new(|p: &Path| std::fs::write(p, b"PF\n1048576 1048576\n-1.0\n\0\0\0\0").unwrap()),
            &["c.pfm", "over the limit"],
        ),
        (
            "pfm of width 2^64",
            Box::new(|p: &Path| {
                std::fs::write(p, b"PF\n18446744073709551616 1\n-1.0\n\0\0\0\0").unwrap()
            }),
            &["c.pfm", "width and height"],
        ),
        (
            "pfm with a word for the width",
            Box::new(|p: &Path| std::fs::write(p, b"PF\nwide 6\n-1.0\n").unwrap()),
            &["c.pfm", "width and height"],
        ),
        (
            "pfm with scale 0",
            Box::new(|p: &Path| std::fs::write(p, b"PF\n8 6\n0\n").unwrap()),
            &["c.pfm", "scale"],
        ),
        (
            "image is a folder",
            Box::new(|p: &Path| std::fs::create_dir(p).unwrap()),
            &["c.pfm", "is a folder"],
        ),
        (
            "image is a loop of links",
            Box::new(|p: &Path| {
                let other = p.with_file_name("loop.pfm");
                std::os::unix::fs::symlink(&other, p).unwrap();
                std::os::unix::fs::symlink(p, &other).unwrap();
            }),
            &["c.pfm", "loop of symbolic links"],
        ),
        (
            "image is a dangling link",
            Box::new(|p: &Path| {
                std::os::unix::fs::symlink(p.with_file_name("gone.pfm"), p).unwrap()
            }),
            &["c.pfm", "dangling"],
        ),
        (
            "image is a FIFO",
            Box::new(|p: &Path| {
                let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
                // SAFETY: a valid NUL-terminated path.
                assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
            }),
            &["c.pfm", "not a regular file"],
        ),
        (
            "image of another size",
            Box::new(|p: &Path| write_olat(p, W + 1, H, [0.0, 0.0, 1.0])),
            &["c.pfm", "9×6"],
        ),
        (
            "image with a NaN pixel",
            Box::new(|p: &Path| write_pfm(p, W, H, |x, _, _| if x == 3 { f32::NAN } else { 0.5 })),
            &["c.pfm", "not finite"],
        ),
        (
            "image with an infinite pixel",
            Box::new(|p: &Path| {
                write_pfm(p, W, H, |x, _, _| if x == 2 { f32::INFINITY } else { 0.5 })
            }),
            &["c.pfm", "not finite"],
        ),
        (
            "empty image file",
            Box::new(|p: &Path| std::fs::write(p, b"").unwrap()),
            &["c.pfm"],
        ),
    ];
    bad_input(
        "png claiming 1048576x1048576",
        |dir| one_image_dataset(dir, "c.png", |p| png_header_only(p, 1 << 20, 1 << 20)),
        &COMPRESS,
        &["c.png", "over the limit"],
        MODEL_OUT,
    );
    for (case, make, needles) in cases {
        bad_input(
            case,
            |dir| dataset_with_bad_image(dir, make),
            &COMPRESS,
            needles,
            MODEL_OUT,
        );
    }
}

#[test]
fn corpus_of_damaged_8_bit_images() {
    // Truncated or corrupt JPEG, PNG and TIFF files: the README promises an
    // error naming the file. A truncated JPEG decodes with grey filling in
    // most decoders; it must be refused here.
    let cut = |name: &'static str, keep: f64| {
        move |dir: &Path| {
            one_image_dataset(dir, name, |p| {
                write_photo(p, 320, 240);
                let b = std::fs::read(p).unwrap();
                std::fs::write(p, &b[..(b.len() as f64 * keep) as usize]).unwrap();
            })
        }
    };
    for (case, name, keep) in [
        ("jpeg cut in half", "a.jpg", 0.5),
        ("jpeg missing its last bytes", "a.jpg", 0.98),
        ("png cut in half", "a.png", 0.5),
        ("tiff cut in half", "a.tif", 0.5),
    ] {
        bad_input(case, cut(name, keep), &COMPRESS, &[name], MODEL_OUT);
    }
    // A JPEG whose scan data has a marker byte pattern broken.
    bad_input(
        "jpeg with a bad segment length",
        |dir| {
            one_image_dataset(dir, "a.jpg", |p| {
                write_photo(p, 64, 48);
                let mut b = std::fs::read(p).unwrap();
                // The first segment after SOI: make its length run off the end.
                b[4] = 0xFF;
                b[5] = 0xFF;
                std::fs::write(p, b).unwrap();
            })
        },
        &COMPRESS,
        &["a.jpg"],
        MODEL_OUT,
    );
    // A whole JPEG compresses.
    let t = tempfile::tempdir().unwrap();
    one_image_dataset(t.path(), "a.jpg", |p| write_photo(p, 32, 24));
    run(
        t.path(),
        &[
            "compress",
            "D",
            "-o",
            "m.safetensors",
            "--grid",
            "5",
            "-p",
            "1",
        ],
    )
    .succeeds();
}

#[test]
fn eight_bit_coefficients_read_in_bands_wait_in_tmpdir() {
    // An 8-bit model of a dataset read in bands keeps its f32 coefficients
    // in a temporary file until their ranges are known: with no TMPDIR to
    // write to, a clear error and no model; with one, the model.
    let t = tempfile::tempdir().unwrap();
    run(
        t.path(),
        &[
            "render-olat",
            "-q",
            "--scene",
            "relief",
            "--size",
            "384x288",
            "--lights",
            "dome:24",
            "--format",
            "pfm",
            "-o",
            "D",
        ],
    )
    .succeeds();
    let args = [
        "compress",
        "-q",
        "D",
        "-o",
        "m.safetensors",
        "--memory",
        "16",
        "--choose",
        "off",
        "-p",
        "3",
        "--clusters",
        "1",
        "--quantize",
        "u8",
        "--grid",
        "5",
    ];
    let out = Command::new(env!("CARGO_BIN_EXE_eigenlight"))
        .args(args)
        .current_dir(t.path())
        .env("TMPDIR", t.path().join("missing"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("TMPDIR") && stderr.contains("missing"),
        "{stderr}"
    );
    assert!(!t.path().join("m.safetensors").exists());
    run(t.path(), &args).succeeds();
    let info = run(t.path(), &["info", "m.safetensors", "--json"])
        .succeeds()
        .stdout
        .clone();
    assert!(info.contains("\"u8\""), "{info}");
}

#[test]
fn corpus_of_images_over_the_memory_budget() {
    // Within the pixel limit (2^28), but one image alone takes more than
    // --memory to decode (8 bytes a pixel when staged, 24 when decoded
    // whole, against half the budget): refused before decoding, naming
    // the budget.
    bad_input(
        "16384x16384 png under --memory 1024",
        |dir| one_image_dataset(dir, "bomb.png", |p| png_header_only(p, 16384, 16384)),
        &[
            "compress",
            "D",
            "-o",
            "m.safetensors",
            "--grid",
            "5",
            "-p",
            "1",
            "--memory",
            "1024",
        ],
        &["16384×16384", "--memory", "1024 MiB"],
        MODEL_OUT,
    );
    bad_input(
        "eval of the same",
        |dir| one_image_dataset(dir, "bomb.png", |p| png_header_only(p, 16384, 16384)),
        &["eval", "D", "-o", "report", "--memory", "1024"],
        &["16384×16384", "--memory"],
        &["report"],
    );
}

#[test]
fn corpus_of_bad_relight_options() {
    let out: &[&str] = &["out.png"];
    let base = ["relight", "m.safetensors", "-o", "out.png"];
    let cases: [(&[&str], &[&str]); 24] = [
        (&["--sky", "--env-rotate", "NaN"], &["--env-rotate", "NaN"]),
        (&["--sky", "--env-rotate", "inf"], &["--env-rotate", "inf"]),
        (&["--sky", "--env-scale", "NaN"], &["--env-scale"]),
        (&["--sky", "--env-scale", "inf"], &["--env-scale"]),
        (&["--sky", "--env-scale", "-1"], &["--env-scale", "-1"]),
        (
            &["--light", "0,0,1", "--light-color", "1e308"],
            &["--light-color", "1e308"],
        ),
        (
            &["--light", "0,0,1", "--light-color", "-1"],
            &["--light-color"],
        ),
        (
            &["--light", "0,0,1", "--light-color", "1,2"],
            &["--light-color"],
        ),
        (&["--light", "1,1,nan"], &["--light", "finite"]),
        (&["--light", "0,0,0"], &["--light", "zero vector"]),
        (&["--light", "1e-300,0,1e-300"], &["--light", "zero vector"]),
        (&["--light", "0,0,-1"], &["--light", "below the horizon"]),
        (&["--light", "0,0"], &["--light", "three numbers"]),
        (
            &["--light", "0,0,1", "--light-radius", "100"],
            &["--light-radius", "100"],
        ),
        (
            &["--light", "0,0,1", "--light-radius", "nan"],
            &["--light-radius"],
        ),
        (&["--sky", "--exposure", "nan"], &["--exposure"]),
        (&["--sky", "--exposure", "1e9"], &["--exposure"]),
        (&["--sky", "--sun-elevation", "inf"], &["--sun-elevation"]),
        (&["--sky", "--sun-azimuth", "nan"], &["--sun-azimuth"]),
        (&["--sky", "--turbidity", "nan"], &["--turbidity"]),
        (
            &[
                "--sky",
                "--date",
                "2026-06-21",
                "--time",
                "12:00",
                "--latitude",
                "91",
            ],
            &["--latitude", "91"],
        ),
        (
            &[
                "--sky",
                "--date",
                "2026-06-21",
                "--time",
                "12:00",
                "--latitude",
                "45",
                "--utc-offset",
                "99",
            ],
            &["--utc-offset", "99"],
        ),
        (&["--sky", "--frames", "0"], &["--frames"]),
        (&["--sky", "--tonemap", "bogus"], &["--tonemap", "bogus"]),
    ];
    for (extra, needles) in cases {
        let mut args = base.to_vec();
        args.extend_from_slice(extra);
        bad_input(
            &format!("relight {extra:?}"),
            with_model,
            &args,
            needles,
            out,
        );
    }
    // Into a missing folder: refused before any work.
    bad_input(
        "relight into a missing folder",
        with_model,
        &["relight", "m.safetensors", "--sky", "-o", "nowhere/out.png"],
        &["nowhere/out.png", "does not exist"],
        &["nowhere"],
    );
    // A model that is a folder, a probe with a NaN texel.
    bad_input(
        "model is a folder",
        |dir| std::fs::create_dir(dir.join("m.safetensors")).unwrap(),
        &["relight", "m.safetensors", "--sky", "-o", "out.png"],
        &["m.safetensors"],
        out,
    );
    bad_input(
        "probe with a NaN texel",
        |dir| {
            with_model(dir);
            write_pfm(&dir.join("env.pfm"), 16, 8, |x, y, _| {
                if (x, y) == (5, 2) { f32::NAN } else { 1.0 }
            });
        },
        &[
            "relight",
            "m.safetensors",
            "--env",
            "env.pfm",
            "-o",
            "out.png",
        ],
        &["env.pfm", "not finite"],
        out,
    );
}

#[test]
fn corpus_of_options_a_command_does_not_use() {
    // `sky` writes the sky alone: light options are refused, not ignored.
    for (extra, needle) in [
        (&["--env", "probe.hdr"][..], "--env"),
        (&["--light", "0,0,1"][..], "--light"),
        (&["--light-color", "2"][..], "--light-color"),
        (&["--env-scale", "2"][..], "--env-scale"),
        (&["--light-radius", "5"][..], "--light-radius"),
    ] {
        let mut args = vec!["sky", "-o", "sky.exr", "--size", "16x8"];
        args.extend_from_slice(extra);
        bad_input(
            &format!("sky {extra:?}"),
            |_| {},
            &args,
            &[needle, "does not use"],
            &["sky.exr"],
        );
    }
    // Weighted light sets with values out of range.
    for (case, text, needle) in [
        ("weight beyond f32", "0 0 1 1e39\n", "out of range"),
        ("nan weight", "0 0 1 nan\n", "not a finite number"),
        ("zero direction", "0 0 0 1\n", "zero vector"),
        ("seven numbers", "0 0 1 1 1 1 1\n", "7 numbers"),
    ] {
        bad_input(
            case,
            |dir| std::fs::write(dir.join("lm.txt"), text).unwrap(),
            &[
                "render-olat",
                "--light-map",
                "lm.txt",
                "--size",
                "8x6",
                "-o",
                "one.exr",
            ],
            &["lm.txt:1", needle],
            &["one.exr"],
        );
    }
}

// ---------------------------------------------------------------------------
// Issue 11: what was accepted silently or wrongly, now right.

/// A dataset `D` of four copies of one image rendered under a light of
/// weight `weight` (bright HDR data).
fn bright_dataset(dir: &Path, weight: f64) {
    std::fs::write(dir.join("lm.txt"), format!("0 0 1 {weight}\n")).unwrap();
    run(
        dir,
        &[
            "render-olat",
            "--light-map",
            "lm.txt",
            "--size",
            "16x12",
            "-o",
            "b.exr",
            "-q",
        ],
    )
    .succeeds();
    let d = write_lp(
        dir,
        "4\ni0.exr 0 0 1\ni1.exr 0.5 0 0.8\ni2.exr 0 0.5 0.8\ni3.exr -0.5 0 0.8\n",
    );
    for i in 0..4 {
        std::fs::copy(dir.join("b.exr"), d.join(format!("i{i}.exr"))).unwrap();
    }
}

#[test]
fn bright_hdr_data_gives_a_model_that_loads() {
    let t = tempfile::tempdir().unwrap();
    bright_dataset(t.path(), 1e5);
    for q in ["f16", "u8", "f32"] {
        let r = run(
            t.path(),
            &[
                "compress",
                "D",
                "-o",
                "m.safetensors",
                "--grid",
                "9",
                "-p",
                "3",
                "--quantize",
                q,
            ],
        );
        r.succeeds();
        if q == "f16" {
            assert!(
                r.stderr.contains("f16 range") && r.stderr.contains("f32"),
                "{}",
                r.dump()
            );
        }
        let v = run(t.path(), &["info", "m.safetensors", "--json"])
            .succeeds()
            .json();
        assert_eq!(v["components"], 3, "{v}");
        run(
            t.path(),
            &[
                "relight",
                "m.safetensors",
                "--light",
                "0,0,1",
                "-o",
                "o.exr",
            ],
        )
        .succeeds();
    }
}

#[test]
fn model_bytes_do_not_depend_on_the_thread_count() {
    let t = tempfile::tempdir().unwrap();
    // 19,200 pixels: several partial Gram sums, merged in groups that
    // depend on the thread count. The chooser's cross-validation (one and
    // three threads: groups of one and of an odd count) once; plain PCA's
    // path without it (a chooser run is 5x the time of a fixed one).
    render(t.path(), "S", "160x120", "dome:30", "exr");
    let mut models = Vec::new();
    for (threads, align, choose) in [
        ("1", "major-axis", "auto"),
        ("3", "major-axis", "auto"),
        ("1", "none", "off"),
        ("2", "none", "off"),
    ] {
        let out = format!("m{threads}{align}.safetensors");
        let r = Command::new(env!("CARGO_BIN_EXE_eigenlight"))
            .args([
                "compress", "S", "-o", &out, "-p", "4", "--align", align, "--choose", choose, "-q",
            ])
            .current_dir(t.path())
            .env("RAYON_NUM_THREADS", threads)
            .output()
            .unwrap();
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        models.push((align, std::fs::read(t.path().join(&out)).unwrap()));
    }
    for w in models.windows(2) {
        if w[0].0 == w[1].0 {
            assert!(
                w[0].1 == w[1].1,
                "{} models differ between thread counts",
                w[0].0
            );
        }
    }
}

#[cfg(unix)]
#[test]
fn outputs_get_the_usual_file_mode() {
    use std::os::unix::fs::PermissionsExt;
    let t = tempfile::tempdir().unwrap();
    with_model(t.path());
    run(
        t.path(),
        &["relight", "m.safetensors", "--sky", "-o", "o.png"],
    )
    .succeeds();
    render(t.path(), "S", "8x6", "dome:5", "pfm");
    std::fs::File::create(t.path().join("plain")).unwrap();
    let mode = |p: &str| {
        std::fs::metadata(t.path().join(p))
            .unwrap()
            .permissions()
            .mode()
            & 0o777
    };
    let usual = mode("plain");
    for p in ["m.safetensors", "o.png", "S/lights.lp", "S/olat_000.pfm"] {
        assert_eq!(mode(p), usual, "{p}: {:o} instead of {usual:o}", mode(p));
    }
    // Replacing a file keeps its mode.
    std::fs::set_permissions(
        t.path().join("o.png"),
        std::fs::Permissions::from_mode(0o640),
    )
    .unwrap();
    run(
        t.path(),
        &["relight", "m.safetensors", "--sky", "-o", "o.png"],
    )
    .succeeds();
    assert_eq!(mode("o.png"), 0o640);
}

#[test]
fn interrupting_a_write_leaves_no_temporary_file() {
    // Large EXR frames take a while to write: interrupt one while its
    // temporary file exists, then look for leftovers.
    let t = tempfile::tempdir().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_eigenlight"))
        .args([
            "render-olat",
            "-o",
            "S",
            "--size",
            "2048x1536",
            "--lights",
            "dome:40",
            "-q",
        ])
        .current_dir(t.path())
        .spawn()
        .unwrap();
    // The folder is written whole into a temporary sibling: look for it
    // and the temporary files in it.
    let start = std::time::Instant::now();
    let mut seen_tmp = false;
    while start.elapsed().as_secs() < 60 {
        let inner = names(t.path())
            .into_iter()
            .filter(|n| n.starts_with(".eigenlight-S-"))
            .any(|n| {
                names(&t.path().join(n))
                    .iter()
                    .any(|m| m.starts_with(".eigenlight-"))
            });
        if inner {
            seen_tmp = true;
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    // SAFETY: signalling our own child process.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGINT);
    }
    let status = child.wait().unwrap();
    assert!(seen_tmp, "no temporary file was seen within 60 s");
    assert!(!status.success());
    no_temp_files(t.path());
    assert!(!t.path().join("S").exists(), "a half-rendered folder");
}

#[test]
fn a_closed_stderr_pipe_ends_quietly() {
    use std::process::Stdio;
    let t = tempfile::tempdir().unwrap();
    good_dataset(t.path());
    let mut child = Command::new(env!("CARGO_BIN_EXE_eigenlight"))
        .args(["info", "NOPE"])
        .current_dir(t.path())
        .stderr(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stderr.take()); // the reader goes away before the error is written
    let out = child.wait_with_output().unwrap();
    // Ended by SIGPIPE or an error status, never a panic (101).
    assert_ne!(out.status.code(), Some(101), "{:?}", out.status);
    assert!(!String::from_utf8_lossy(&out.stdout).contains("panicked"));
}

#[test]
fn huge_light_vectors_normalise_and_near_horizon_lights_move_onto_it() {
    let t = tempfile::tempdir().unwrap();
    let d = good_dataset(t.path());
    let text = std::fs::read_to_string(d.join("lights.lp")).unwrap();
    let text = text
        .replace("b.pfm 0.5 0 0.866", "b.pfm 5e199 0 8.66e199")
        .replace("d.pfm -0.5 0 0.866", "d.pfm -0.5 0 -0.001");
    std::fs::write(d.join("lights.lp"), text).unwrap();
    let r = run(t.path(), &["info", "D", "--json"]);
    r.succeeds();
    let v = r.json();
    assert_eq!(v["moved_to_horizon"], serde_json::json!([5]), "{v}");
    let r = compress(t.path(), &[]);
    r.succeeds();
    assert!(
        r.stderr.contains("onto it") && r.stderr.contains("[5]"),
        "{}",
        r.dump()
    );
    // The same for --light: a huge vector is a direction, not "0,0,0".
    for (light, out) in [("1e200,1e200,1e200", "h.exr"), ("1,1,1", "u.exr")] {
        run(
            t.path(),
            &["relight", "m.safetensors", "--light", light, "-o", out],
        )
        .succeeds();
    }
    assert_eq!(
        std::fs::read(t.path().join("h.exr")).unwrap(),
        std::fs::read(t.path().join("u.exr")).unwrap()
    );
}

#[test]
fn negative_float_samples_are_clamped_and_counted() {
    let t = tempfile::tempdir().unwrap();
    dataset_with_bad_image(t.path(), |p| {
        write_pfm(p, W, H, |x, _, _| if x < 2 { -0.5 } else { 0.5 })
    });
    let r = compress(t.path(), &[]);
    r.succeeds();
    assert!(
        r.stderr
            .contains(&format!("{} negative sample values", 2 * H * 3)),
        "{}",
        r.dump()
    );
}

#[test]
fn a_sequence_with_an_unwritable_frame_is_refused_before_any_frame() {
    let t = tempfile::tempdir().unwrap();
    with_model(t.path());
    // Frame 3's name is taken by a folder: refused before any frame.
    std::fs::create_dir(t.path().join("f_0003.exr")).unwrap();
    let r = run(
        t.path(),
        &[
            "relight",
            "m.safetensors",
            "--sky",
            "--frames",
            "6",
            "-o",
            "f.exr",
        ],
    );
    r.fails_with(&["f_0003.exr", "is a folder"]);
    assert!(!t.path().join("f_0000.exr").exists(), "{}", r.dump());
    no_temp_files(t.path());
}

/// A 48×36 × 9-light grid set compressed to `m.safetensors` (P = 8) in `dir`.
fn small_grid_model(dir: &std::path::Path) {
    render(dir, "S", "48x36", "grid:9", "exr");
    run(
        dir,
        &["compress", "S", "-o", "m.safetensors", "-p", "8", "-q"],
    )
    .succeeds();
}

#[test]
fn auto_exposure_over_a_time_lapse_keeps_noon_in_range() {
    // The README's day time-lapse starts before sunrise: an exposure taken
    // from that first frame blows every later frame out to white.
    let t = tempfile::tempdir().unwrap();
    small_grid_model(t.path());
    let mean = |p: &str| {
        let img = image::open(t.path().join(p)).unwrap().to_rgb8();
        img.pixels()
            .map(|px| px.0.iter().map(|&v| v as f64).sum::<f64>() / 3.0)
            .sum::<f64>()
            / (img.width() * img.height()) as f64
    };
    for mode in ["auto", "auto-frame"] {
        run(
            t.path(),
            &[
                "relight",
                "m.safetensors",
                "--sky",
                "--date",
                "2026-06-21",
                "--time",
                "05:00",
                "--time-end",
                "21:00",
                "--latitude",
                "48.1",
                "--longitude",
                "11.6",
                "--utc-offset",
                "2",
                "--frames",
                "17",
                "--exposure",
                mode,
                "-o",
                "day_##.png",
                "-q",
            ],
        )
        .succeeds();
        let noon = mean("day_08.png");
        assert!(
            (20.0..200.0).contains(&noon),
            "{mode}: noon frame mean {noon}"
        );
        if mode == "auto" {
            // One exposure: the dawn frame is darker than noon.
            assert!(mean("day_00.png") < noon, "{mode}");
        }
    }
}

#[test]
fn exposure_defaults_to_auto_under_a_sky_or_environment_and_to_0_under_lights() {
    // A clear sky's radiance is some 30x the dataset's scale: at 0 stops the
    // picture is white, so a sky or probe picks its exposure unless told.
    let t = tempfile::tempdir().unwrap();
    small_grid_model(t.path());
    let relit = |extra: &[&str], out: &str| {
        let mut args = vec!["relight", "m.safetensors", "-o", out, "-q"];
        args.extend_from_slice(extra);
        run(t.path(), &args).succeeds();
        std::fs::read(t.path().join(out)).unwrap()
    };
    let probe = t.path().join("probe.pfm");
    let sky = relit(&["--sky"], "sky.png");
    assert_eq!(sky, relit(&["--sky", "--exposure", "auto"], "sky-auto.png"));
    assert_ne!(sky, relit(&["--sky", "--exposure", "0"], "sky-0.png"));
    let img = image::load_from_memory(&sky).unwrap().to_rgb8();
    let white = img
        .pixels()
        .filter(|p| p.0.iter().all(|&v| v == 255))
        .count();
    assert!(
        white * 10 < (img.width() * img.height()) as usize,
        "{white} white pixels of the default sky picture"
    );
    run(
        t.path(),
        &[
            "sky",
            "-o",
            probe.to_str().unwrap(),
            "--size",
            "64x32",
            "-q",
        ],
    )
    .succeeds();
    let env = ["--env", probe.to_str().unwrap()];
    assert_eq!(
        relit(&env, "env.png"),
        relit(&[env[0], env[1], "--exposure", "auto"], "env-auto.png")
    );
    let light = ["--light", "0.3,0.2,0.9"];
    assert_eq!(
        relit(&light, "light.png"),
        relit(&[light[0], light[1], "--exposure", "0"], "light-0.png")
    );
}

#[test]
fn eval_reports_the_8_bit_held_out_psnr_of_8_bit_data() {
    let t = tempfile::tempdir().unwrap();
    let d = write_lp(t.path(), "");
    let mut text = format!("{}\n", LIGHTS.len() + 1);
    for (i, l) in LIGHTS.iter().chain(&[[0.3, 0.3, 0.9]]).enumerate() {
        let name = format!("{i}.png");
        let img = image::RgbImage::from_fn(W as u32, H as u32, |x, y| {
            let v = (40.0 + 150.0 * l[2] + 10.0 * (x as f64 * l[0] + y as f64 * l[1])) as u8;
            image::Rgb([v, v / 2, v / 3])
        });
        img.save(d.join(&name)).unwrap();
        text.push_str(&format!("{name} {} {} {}\n", l[0], l[1], l[2]));
    }
    std::fs::write(d.join("lights.lp"), text).unwrap();
    let args = [
        "eval",
        "D",
        "--holdout-every",
        "3",
        "--variants",
        "pca",
        "--components",
        "2",
        "--grid",
        "5",
        "-o",
        "r",
        "--json",
    ];
    let v = run(t.path(), &args).succeeds().json();
    let h = &v["rows"][0]["holdout"];
    let p8 = h["psnr_8bit_db"].as_f64().unwrap_or_else(|| panic!("{v}"));
    assert!(p8 > 10.0 && p8 < 99.0, "{h}");
    // Float data have no 8-bit figure.
    let t = tempfile::tempdir().unwrap();
    good_dataset(t.path());
    let v = run(t.path(), &args).succeeds().json();
    assert!(v["rows"][0]["holdout"]["psnr_8bit_db"].is_null(), "{v}");
}

#[test]
fn encoded_interpolation_is_recorded_and_matches_its_reference() {
    let t = tempfile::tempdir().unwrap();
    good_dataset(t.path());
    let mut psnrs = Vec::new();
    for space in ["linear", "encoded"] {
        let out = format!("{space}.safetensors");
        let r = run(
            t.path(),
            &[
                "compress",
                "D",
                "-o",
                &out,
                "--grid",
                "5",
                "-p",
                "21",
                "--align",
                "none",
                "--quantize",
                "f32",
                "--interpolate-in",
                space,
            ],
        );
        r.succeeds();
        let v = run(t.path(), &["info", &out, "--json"]).succeeds().json();
        assert_eq!(v["interpolation_space"], space, "{v}");
        // All components: the model gives back its own uncompressed relight.
        let v = run(
            t.path(),
            &[
                "relight",
                &out,
                "--sky",
                "--reference",
                "D",
                "-o",
                &format!("{space}.exr"),
                "--reference-output",
                &format!("{space}_ref.exr"),
                "--json",
            ],
        )
        .succeeds()
        .json();
        let p = v["frames"][0]["psnr_eq17_db"].as_f64().unwrap();
        assert!(p > 60.0, "{space}: {p} dB against its own reference");
        // ꟻLIP of the displayed pictures: near nothing to see.
        let flip = v["frames"][0]["flip"].as_f64().unwrap();
        assert!((0.0..0.02).contains(&flip), "{space}: ꟻLIP {flip}");
        psnrs.push(std::fs::read(t.path().join(format!("{space}_ref.exr"))).unwrap());
    }
    assert!(
        psnrs[0] != psnrs[1],
        "encoded and linear interpolation gave the same reference"
    );
    compress_fails(
        t.path(),
        &["--interpolate-in", "gamma"],
        &["--interpolate-in", "gamma"],
    );
}

// ---------------------------------------------------------------------------
// Issue 12: the dome protocol — `rings:` light layouts, 8-bit datasets and
// the tabletop scene.

/// The 49-light dome of a public synthetic RTI benchmark.
const BENCHMARK_RINGS: &str = "rings:10x18,30x12,50x10,70x8,90x1";

/// The directions of `rings` (elevation in degrees, count) as the CLI's
/// `--lights rings:` documents them, with `shift` extra steps (½ for `@half`).
fn ring_layout(rings: &[(f64, usize)], shift: f64) -> Vec<[f64; 3]> {
    let mut out = Vec::new();
    for (k, &(e, n)) in rings.iter().enumerate() {
        for j in 0..n {
            let a = (360.0 * (j as f64 + 0.5 * (k % 2) as f64 + shift) / n as f64).to_radians();
            let e = e.to_radians();
            out.push([e.cos() * a.cos(), e.cos() * a.sin(), e.sin()]);
        }
    }
    out
}

/// The lines of `D/lights.lp` after the count: (name, direction).
fn lp_lights(path: &Path) -> Vec<(String, [f64; 3])> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let n: usize = lines.next().unwrap().trim().parse().unwrap();
    let lights: Vec<(String, [f64; 3])> = lines
        .map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            let v = |i: usize| f[i].parse::<f64>().unwrap();
            (f[0].to_string(), [v(1), v(2), v(3)])
        })
        .collect();
    assert_eq!(lights.len(), n, "{text}");
    lights
}

/// A safetensors file's `__metadata__` entry `key`.
fn model_metadata(path: &Path, key: &str) -> String {
    let b = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&b[8..8 + n]).unwrap();
    header["__metadata__"][key]
        .as_str()
        .unwrap_or_else(|| panic!("no {key} in {header}"))
        .to_string()
}

/// `render-olat --scene tabletop` of `lights` at 64×48 as JPEG into `dir/name`.
fn render_tabletop_jpeg(dir: &Path, name: &str, lights: &str) {
    run(
        dir,
        &[
            "render-olat",
            "--scene",
            "tabletop",
            "--size",
            "64x48",
            "--lights",
            lights,
            "--format",
            "jpg",
            "-o",
            name,
            "--quiet",
        ],
    )
    .succeeds();
}

/// Mean absolute difference of two 8-bit pictures of the same size, in codes.
fn mean_abs_8bit(a: &Path, b: &Path) -> f64 {
    let (a, b) = (
        image::open(a).unwrap().to_rgb8(),
        image::open(b).unwrap().to_rgb8(),
    );
    assert_eq!(a.dimensions(), b.dimensions());
    let sum: f64 = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(&x, &y)| (x as f64 - y as f64).abs())
        .sum();
    sum / a.as_raw().len() as f64
}

#[test]
fn dome_protocol_renders_jpeg_rings_that_compress_and_relight() {
    let t = tempfile::tempdir().unwrap();
    render_tabletop_jpeg(t.path(), "D", BENCHMARK_RINGS);
    let d = t.path().join("D");
    let mut want: BTreeSet<String> = (0..49).map(|i| format!("olat_{i:03}.jpg")).collect();
    want.insert("lights.lp".into());
    assert_eq!(names(&d), want);
    // The light file holds the ring layout, ring by ring.
    let lights = lp_lights(&d.join("lights.lp"));
    let layout = ring_layout(
        &[(10.0, 18), (30.0, 12), (50.0, 10), (70.0, 8), (90.0, 1)],
        0.0,
    );
    assert_eq!(lights.len(), 49);
    for (i, ((name, got), want)) in lights.iter().zip(&layout).enumerate() {
        assert_eq!(name, &format!("olat_{i:03}.jpg"));
        for k in 0..3 {
            assert!(
                (got[k] - want[k]).abs() < 1e-8,
                "light {i}: {got:?} vs {want:?}"
            );
        }
        let bytes = std::fs::read(d.join(name)).unwrap();
        assert_eq!(&bytes[..3], &[0xFF, 0xD8, 0xFF], "{name} is not a JPEG");
    }
    let v = run(t.path(), &["info", "D", "--json"]).succeeds().json();
    assert_eq!(v["images"], 49, "{v}");
    assert_eq!(v["formats"], serde_json::json!(["JPEG"]), "{v}");
    assert_eq!(
        (v["width"].as_u64(), v["height"].as_u64()),
        (Some(64), Some(48))
    );

    // The held-out set: 20 lights between the rings.
    render_tabletop_jpeg(t.path(), "H", "rings:20x8,40x4,60x4,80x4@half");
    let held = lp_lights(&t.path().join("H/lights.lp"));
    let layout = ring_layout(&[(20.0, 8), (40.0, 4), (60.0, 4), (80.0, 4)], 0.5);
    assert_eq!(held.len(), 20);
    for ((_, got), want) in held.iter().zip(&layout) {
        assert!(
            (0..3).all(|k| (got[k] - want[k]).abs() < 1e-8),
            "{got:?} vs {want:?}"
        );
    }

    // Compress: the images are read back as sRGB, and the model says so.
    // 49 per-channel components span the maps the exact spline makes of 49
    // lights: the model loses nothing the interpolation kept (P = 25 costs
    // this scene's hard shadows about 6 codes of mean error at an input
    // light). Stored as f16: the loss measured is the model's, not a
    // coding's (coded at quality 90 it was 4.3 codes).
    let c = run(
        t.path(),
        &[
            "compress",
            "D",
            "-o",
            "m.safetensors",
            "--quantize",
            "f16",
            "-p",
            "49",
            "--align",
            "none",
            "--color",
            "per-channel",
            "--interpolation",
            "rbf",
            "--json",
        ],
    )
    .succeeds()
    .json();
    assert_eq!(c["lights"], 49, "{c}");
    assert_eq!(
        model_metadata(&t.path().join("m.safetensors"), "input_encoding"),
        "srgb"
    );
    no_temp_files(t.path());

    // Relit at an input light (50°, on +x) the PNG is close to the JPEG in
    // the same encoding (measured: 1.2 codes of mean error); at a held-out
    // light (40°, on −y) interpolation blends the neighbours' hard shadows
    // (7.0); a different light's image is far off (53).
    let relight = |dir: [f64; 3], out: &str| {
        let l = format!("{},{},{}", dir[0], dir[1], dir[2]);
        run(
            t.path(),
            &["relight", "m.safetensors", "--light", &l, "-o", out, "-q"],
        )
        .succeeds();
        t.path().join(out)
    };
    let fit = relight(lights[30].1, "fit.png");
    let fit_err = mean_abs_8bit(&fit, &d.join("olat_030.jpg"));
    let other_err = mean_abs_8bit(&fit, &d.join("olat_009.jpg"));
    let held_png = relight(held[10].1, "held.png");
    let held_err = mean_abs_8bit(&held_png, &t.path().join("H/olat_010.jpg"));
    assert!(fit_err < 2.5, "fit light: mean error {fit_err} codes");
    assert!(
        held_err < 12.0,
        "held-out light: mean error {held_err} codes"
    );
    assert!(other_err > 4.0 * fit_err, "{other_err} vs {fit_err}");
}

#[test]
fn dome_protocol_png_tif_and_jpeg_quality() {
    let t = tempfile::tempdir().unwrap();
    for (format, ext, name) in [
        ("png", "png", "PNG"),
        ("tif", "tif", "TIFF"),
        ("jpeg", "jpg", "JPEG"),
    ] {
        render(t.path(), format, "16x12", "rings:45x3,90x1", format);
        let d = t.path().join(format);
        assert!(
            d.join(format!("olat_003.{ext}")).is_file(),
            "{:?}",
            names(&d)
        );
        let v = run(t.path(), &["info", format, "--json"]).succeeds().json();
        assert_eq!(v["formats"], serde_json::json!([name]), "{v}");
        assert_eq!(v["images"], 4, "{v}");
    }
    // 8-bit values are the sRGB encoding of the linear render, clipped: the
    // PNG decodes to the EXR within half a code.
    render(t.path(), "exr", "16x12", "rings:45x3,90x1", "exr");
    let png = image::open(t.path().join("png/olat_001.png"))
        .unwrap()
        .to_rgb8();
    let linear = eigenlight::input::imageio::read_rgb(
        &t.path().join("exr/olat_001.exr"),
        eigenlight::image::Encoding::Linear,
    )
    .unwrap();
    for (&code, &v) in png.as_raw().iter().zip(&linear.pixels) {
        let want = eigenlight::input::imageio::display_value(v, &Default::default()) * 255.0;
        assert!(
            (code as f32 - want).abs() <= 0.5 + 1e-3,
            "{code} vs {want} ({v})"
        );
    }
    // --quality: lower gives smaller files; the default is 92.
    let size = |q: Option<&str>, out: &str| {
        let mut args = vec![
            "render-olat",
            "--size",
            "64x48",
            "--lights",
            "rings:90x1",
            "--format",
            "jpg",
            "-o",
            out,
            "-q",
        ];
        if let Some(q) = q {
            args.extend(["--quality", q]);
        }
        run(t.path(), &args).succeeds();
        std::fs::metadata(t.path().join(out).join("olat_000.jpg"))
            .unwrap()
            .len()
    };
    let (q30, q92, default, q100) = (
        size(Some("30"), "q30"),
        size(Some("92"), "q92"),
        size(None, "qd"),
        size(Some("100"), "q100"),
    );
    assert!(q30 < q92 && q92 < q100, "{q30} {q92} {q100}");
    assert_eq!(default, q92);
    no_temp_files(t.path());
}

#[test]
fn dome_protocol_bad_rings_and_quality_are_refused() {
    let t = tempfile::tempdir().unwrap();
    let specs: [(&str, &str); 9] = [
        ("rings:", "no rings"),
        ("rings:10", "not ExN"),
        ("rings:0x5", "elevation 0"),
        ("rings:95x3", "elevation 95"),
        ("rings:90x2", "zenith"),
        ("rings:10x0", "count \"0\""),
        ("rings:nanx3", "elevation \"nan\""),
        ("rings:10x5000,20x5001", "more than 10000"),
        ("rings:10x3@third", "@third"),
    ];
    for (spec, why) in specs {
        let r = run(
            t.path(),
            &["render-olat", "-o", "X", "--size", "8x6", "--lights", spec],
        );
        r.fails_with(&[&format!("{spec:?}"), why, "--lights", "e.g. rings:10x18"]);
        assert!(
            !t.path().join("X").exists(),
            "{spec} created X\n{}",
            r.dump()
        );
    }
    let cases: [(&[&str], &[&str]); 5] = [
        (
            &["--quality", "0", "--format", "jpg"],
            &["--quality", "\"0\"", "1 to 100"],
        ),
        (
            &["--quality", "101", "--format", "jpg"],
            &["--quality", "\"101\"", "1 to 100"],
        ),
        (
            &["--quality", "high", "--format", "jpg"],
            &["--quality", "\"high\""],
        ),
        (
            &["--quality", "50", "--format", "exr"],
            &["--quality 50", "--format exr"],
        ),
        (&["--quality", "50"], &["--quality 50", "--format exr"]),
    ];
    for (extra, needles) in cases {
        let mut args = vec![
            "render-olat",
            "-o",
            "X",
            "--size",
            "8x6",
            "--lights",
            "rings:30x3",
        ];
        args.extend_from_slice(extra);
        let r = run(t.path(), &args);
        r.fails_with(needles);
        assert!(
            !t.path().join("X").exists(),
            "{extra:?} created X\n{}",
            r.dump()
        );
    }
    // With --light-map, --quality needs a .jpg output.
    std::fs::write(t.path().join("l.txt"), "0 0 1 1\n").unwrap();
    let one = |out: &str| {
        run(
            t.path(),
            &[
                "render-olat",
                "--size",
                "8x6",
                "--light-map",
                "l.txt",
                "--quality",
                "60",
                "-o",
                out,
            ],
        )
    };
    one("one.exr").fails_with(&["--quality 60", "one.exr"]);
    assert!(!t.path().join("one.exr").exists());
    one("one.jpg").succeeds();
    assert!(t.path().join("one.jpg").is_file());
    no_temp_files(t.path());
}

#[test]
fn compress_chooses_within_the_budget_by_cross_validation() {
    let t = tempfile::tempdir().unwrap();
    render(t.path(), "S", "24x18", "dome:12", "png");
    let r = run(
        t.path(),
        &["compress", "S", "-o", "m.safetensors", "--json"],
    );
    r.succeeds();
    let v = r.json();
    let c = &v["choice"];
    // 24×18 pixels: the default budget is raised to what 8 coded
    // components take (their side information is shared by few pixels).
    let budget = c["budget_bytes_per_pixel"].as_f64().unwrap();
    assert!(budget > 4.0, "{v}");
    let list = c["candidates"].as_array().unwrap();
    // Coded: joint colour, unaligned, both spaces, then the pick with the
    // smoothing spline and the HSH interpolant.
    assert_eq!(list.len(), 4, "{c}");
    assert!(
        list.iter()
            .all(|x| x["estimated_bytes_per_pixel"].as_f64().unwrap() <= budget),
        "{c}"
    );
    assert!(
        list.iter()
            .all(|x| x["folds_db"].as_array().unwrap().len() == 5),
        "{c}"
    );
    assert_eq!(c["chosen"], list[0]["settings"], "{c}");
    // The whole file within the budget, coded.
    assert!(v["bytes_per_pixel"].as_f64().unwrap() <= budget, "{v}");
    assert_eq!(v["quantization"], "webp", "{v}");
    let file = std::fs::metadata(t.path().join("m.safetensors"))
        .unwrap()
        .len();
    assert_eq!(v["file_bytes"], file, "{v}");
    let info = run(t.path(), &["info", "m.safetensors", "--json"])
        .succeeds()
        .json();
    assert_eq!(info["selection"]["chosen"], c["chosen"], "{info}");
    assert_eq!(info["color_basis"], v["color_basis"], "{info}");
    assert_eq!(info["bytes_per_pixel"], v["bytes_per_pixel"], "{info}");
    // Given settings are kept; only the rest are chosen.
    let v = run(
        t.path(),
        &[
            "compress",
            "S",
            "-o",
            "n.safetensors",
            "--json",
            "--quantize",
            "f16",
            "--budget",
            "400",
        ],
    )
    .succeeds()
    .json();
    let list = v["choice"]["candidates"].as_array().unwrap();
    // Storage given: the 8 other combinations, smooth-rbf and hsh2.
    assert_eq!(list.len(), 10, "{v}");
    assert!(list.iter().all(|x| x["quantization"] == "f16"), "{v}");
    // The raw file within the budget too (its side information counted).
    assert!(v["bytes_per_pixel"].as_f64().unwrap() <= 400.0, "{v}");
    // Off: fixed defaults (joint colour, coded), P from the budget.
    let v = run(
        t.path(),
        &[
            "compress",
            "S",
            "-o",
            "o.safetensors",
            "--json",
            "--choose",
            "off",
        ],
    )
    .succeeds()
    .json();
    assert!(v["choice"].is_null(), "{v}");
    assert!(v["components"].as_u64().unwrap() >= 1, "{v}");
    assert_eq!(v["color_basis"], "joint", "{v}");
    assert!(
        v["bytes_per_pixel"].as_f64().unwrap() <= v["budget_bytes_per_pixel"].as_f64().unwrap(),
        "{v}"
    );
    compress_fails_in(
        t.path(),
        &["compress", "S", "-o", "m2.safetensors", "--choose", "maybe"],
        "--choose",
    );
    compress_fails_in(
        t.path(),
        &["compress", "S", "-o", "m2.safetensors", "--budget", "0"],
        "--budget",
    );
}

fn compress_fails_in(dir: &Path, args: &[&str], needle: &str) {
    let r = run(dir, args);
    r.fails_with(&[needle]);
    assert!(!dir.join("m2.safetensors").exists());
    no_temp_files(dir);
}

// ---------------------------------------------------------------------------
// Clustered PCA.

#[test]
fn clustered_models_compress_relight_and_show_in_info() {
    let t = tempfile::tempdir().unwrap();
    good_dataset(t.path());
    for color in ["joint", "per-channel"] {
        compress(
            t.path(),
            &["--clusters", "4", "--color", color, "--quantize", "u8"],
        )
        .succeeds();
        let v = run(t.path(), &["info", "m.safetensors", "--json"])
            .succeeds()
            .json();
        assert_eq!(v["clusters"], 4, "{v}");
        assert_eq!(v["color_basis"], color, "{v}");
        run(t.path(), &["info", "m.safetensors"])
            .succeeds()
            .stdout
            .contains("clusters     4")
            .then_some(())
            .expect("info shows the clusters");
        run(
            t.path(),
            &["relight", "m.safetensors", "--sky", "-o", "out.png"],
        )
        .succeeds();
        assert!(t.path().join("out.png").is_file());
        // The web viewer takes them: one slot per (cluster, bin) pair.
        run(
            t.path(),
            &["export-web", "m.safetensors", "-o", "site", "-q"],
        )
        .succeeds();
        let site: serde_json::Value =
            serde_json::from_slice(&std::fs::read(t.path().join("site/model.json")).unwrap())
                .unwrap();
        assert_eq!(site["clusters"], 4, "{site}");
        std::fs::remove_dir_all(t.path().join("site")).unwrap();
        std::fs::remove_file(t.path().join("m.safetensors")).unwrap();
    }
    // One cluster: no `clusters` in the file; out of range: refused by clap.
    compress(t.path(), &["--clusters", "1"]).succeeds();
    let v = run(t.path(), &["info", "m.safetensors", "--json"])
        .succeeds()
        .json();
    assert_eq!(v["clusters"], 1, "{v}");
    std::fs::remove_file(t.path().join("m.safetensors")).unwrap();
    compress_fails(t.path(), &["--clusters", "0"], &["--clusters"]);
    compress_fails(t.path(), &["--clusters", "257"], &["--clusters"]);
    compress_fails(
        t.path(),
        &["--clusters", "49"],
        &["--clusters 49", "48 pixels"],
    );
}

/// `demo` (the README's quick start) runs the whole pipeline without input
/// and prints a row per case with bytes per pixel, eq. 17 and ꟻLIP, and
/// writes the pictures and error maps it names.
#[test]
fn demo_runs_the_pipeline_and_reports_flip() {
    let t = tempfile::tempdir().unwrap();
    let r = run(
        t.path(),
        &["demo", "-o", "d", "--size", "32x24", "-p", "5", "--json"],
    );
    r.succeeds();
    let v = r.json();
    assert_eq!(v["scene"], "spheres", "{v}");
    let rows = v["table"].as_array().unwrap();
    // P = 1 and 5 of the paper's method, plain PCA and the default, under
    // 4 lightings.
    assert_eq!(rows.len(), 4 * 4, "{v}");
    assert!(rows.iter().any(|r| r["case"] == "plain"), "{v}");
    for row in rows {
        let flip = row["flip"].as_f64().unwrap();
        assert!((0.0..1.0).contains(&flip), "{row}");
        assert!(row["bytes_per_pixel"].as_f64().unwrap() > 0.0, "{row}");
        assert!(row["psnr_eq17_db"].as_f64().unwrap() > 10.0, "{row}");
    }
    let default = rows.iter().find(|r| r["case"] == "default").unwrap();
    assert!(
        default["bytes_per_pixel"].as_f64().unwrap() <= 78.0,
        "{default}"
    );
    for p in v["pictures"].as_array().unwrap() {
        // Relative to the folder it ran in (`join` keeps an absolute path).
        assert!(t.path().join(p.as_str().unwrap()).is_file(), "{p}");
    }
    assert!(t.path().join("d/light_default_error.png").is_file());
    assert!(t.path().join("d/light_plain_error.png").is_file());
    assert!(t.path().join("d/model.safetensors").is_file());
}

#[test]
fn demo_runs_on_the_second_scene_and_refuses_an_unknown_one() {
    let t = tempfile::tempdir().unwrap();
    let args = [
        "demo", "-o", "d", "--size", "24x18", "-p", "2", "--scene", "tabletop", "--json",
    ];
    let v = run(t.path(), &args).succeeds().json();
    assert_eq!(v["scene"], "tabletop", "{v}");
    // P = 1 and 2 of the paper's method, plain PCA and the default.
    assert_eq!(v["table"].as_array().unwrap().len(), 4 * 4, "{v}");
    run(t.path(), &["demo", "-o", "e", "--scene", "moon"]).fails_with(&["moon", "tabletop"]);
    assert!(
        !t.path().join("e").exists(),
        "a refused demo wrote its folder"
    );
}

#[test]
fn negative_light_is_clamped_and_counted_and_the_nonnegative_fit_avoids_it() {
    let t = tempfile::tempdir().unwrap();
    render(t.path(), "S", "48x36", "grid:21", "exr");
    let relight = |model: &str| -> serde_json::Value {
        let args = [
            "relight",
            model,
            "--light",
            "0.5,-0.45,0.74",
            "-o",
            "o.exr",
            "--json",
        ];
        let v = run(t.path(), &args).succeeds().json();
        let img = eigenlight::input::imageio::read_rgb(
            &t.path().join("o.exr"),
            eigenlight::image::Encoding::Linear,
        )
        .unwrap();
        assert!(
            img.pixels.iter().all(|&x| x >= 0.0),
            "negative light written"
        );
        v
    };
    // A few plain components ring below zero in the shadows.
    let fit = [
        "compress", "S", "-p", "3", "--choose", "off", "--align", "none", "-q",
    ];
    run(t.path(), &[&fit[..], &["-o", "plain.safetensors"]].concat()).succeeds();
    let plain = relight("plain.safetensors");
    let before = plain["negative_pixels_clamped"].as_u64().unwrap();
    assert!(before > 0, "{plain}");
    assert!(plain["negative_min"].as_f64().unwrap() < 0.0, "{plain}");
    // Without --json the count is a note.
    let r = run(
        t.path(),
        &[
            "relight",
            "plain.safetensors",
            "--light",
            "0.5,-0.45,0.74",
            "-o",
            "o.png",
        ],
    );
    r.succeeds();
    assert!(r.stderr.contains("were written as 0"), "{}", r.dump());
    run(
        t.path(),
        &[&fit[..], &["-o", "nn.safetensors", "--nonnegative"]].concat(),
    )
    .succeeds();
    let nn = relight("nn.safetensors");
    let after = nn["negative_pixels_clamped"].as_u64().unwrap();
    assert!(after * 10 <= before, "{before} → {after}");
}

/// `normals` on a JPEG dome of a scene with cast shadows, a glossy ball and
/// known normals (`render-olat --normals`): the robust fit recovers them and
/// beats plain least squares, whose normals the shadows tilt.
#[test]
fn normals_recover_the_true_normals_and_resist_shadows() {
    let t = tempfile::tempdir().unwrap();
    run(
        t.path(),
        &[
            "render-olat",
            "--scene",
            "tabletop",
            "--size",
            "96x72",
            "--lights",
            "rings:10x18,30x12,50x10,70x8,90x1",
            "--format",
            "jpg",
            "-o",
            "D",
            "--normals",
            "truth.png",
            "-q",
        ],
    )
    .succeeds();
    let error_of = |extra: &[&str], out: &str| -> (f64, f64) {
        let r = run(
            t.path(),
            &[
                &["normals", "D", "-o", out, "--truth", "truth.png", "--json"],
                extra,
            ]
            .concat(),
        );
        r.succeeds();
        let j: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
        assert!(t.path().join(out).is_file());
        (
            j["median_angular_error_deg"].as_f64().unwrap(),
            j["mean_angular_error_deg"].as_f64().unwrap(),
        )
    };
    let robust = error_of(&["--albedo", "albedo.png"], "n.png");
    let plain = error_of(
        &["--dark", "0", "--bright", "0", "--iterations", "0"],
        "plain.exr",
    );
    eprintln!("median/mean angular error: robust {robust:?}, plain {plain:?}");
    assert!(robust.0 < 1.5 && robust.1 < 4.0, "robust {robust:?}");
    assert!(
        robust.1 < 0.6 * plain.1,
        "robust {robust:?} vs plain {plain:?}"
    );
    // The albedo of the white disc and the grey table is written.
    let albedo = image::open(t.path().join("albedo.png")).unwrap().to_rgb8();
    assert_eq!(albedo.dimensions(), (96, 72));
    // The float map holds the components: a flat table points up.
    let raw = eigenlight::input::imageio::read_rgb(
        &t.path().join("plain.exr"),
        eigenlight::image::Encoding::Linear,
    )
    .unwrap();
    let corner = &raw.pixels[..3];
    assert!(corner[2] > 0.9 && corner[0].abs() < 0.3, "{corner:?}");

    // Bad values name the option and write nothing.
    for (extra, needle) in [
        (&["--dark", "1.5"][..], "--dark 1.5"),
        (&["--dark", "0.6", "--bright", "0.39"][..], "--dark 0.6"),
        (&["--truth", "missing.png"][..], "missing.png"),
    ] {
        run(
            t.path(),
            &[&["normals", "D", "-o", "bad.png"], extra].concat(),
        )
        .fails_with(&[needle]);
        assert!(!t.path().join("bad.png").exists());
    }
    run(t.path(), &["normals", "D", "-o", "n.txt"]).fails_with(&["n.txt", ".png"]);
    // Fewer than three lights cannot give a normal.
    let one = tempfile::tempdir().unwrap();
    one_image_dataset(one.path(), "a.pfm", |p| write_pfm(p, 4, 3, |_, _, _| 0.5));
    run(one.path(), &["normals", "D", "-o", "n.png"]).fails_with(&["at least 3 lights"]);
    assert!(!one.path().join("n.png").exists());
    run(
        t.path(),
        &[
            "render-olat",
            "--light-map",
            "x.txt",
            "-o",
            "a.png",
            "--normals",
            "b.png",
        ],
    )
    .fails_with(&["--normals"]);
}

#[test]
fn render_olat_noise_is_a_cameras_and_repeats() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let args = |name: &'static str, extra: &'static [&'static str]| -> Vec<&'static str> {
        let mut a = vec![
            "render-olat",
            "-o",
            name,
            "--scene",
            "relief",
            "--size",
            "48x32",
            "--lights",
            "dome:3",
            "--format",
            "pfm",
            "--quiet",
        ];
        a.extend_from_slice(extra);
        a
    };
    run(d, &args("clean", &[])).succeeds();
    run(d, &args("noisy", &["--noise", "1000"])).succeeds();
    run(d, &args("again", &["--noise", "1000"])).succeeds();
    for i in 0..3 {
        let name = format!("olat_{i:03}.pfm");
        let read = |set: &str| {
            eigenlight::input::imageio::read_rgb(
                &d.join(set).join(&name),
                eigenlight::image::Encoding::Linear,
            )
            .unwrap()
            .pixels
        };
        let (clean, noisy) = (read("clean"), read("noisy"));
        assert_eq!(noisy, read("again"), "{name}: the noise does not repeat");
        // The residual's variance is the shot noise of the clean values at
        // 1000 e⁻ (plus 3 e⁻ of read noise), within a sampling error.
        let n = clean.len() as f64;
        let var = clean
            .iter()
            .zip(&noisy)
            .map(|(&c, &v)| (v as f64 - c as f64).powi(2))
            .sum::<f64>()
            / n;
        let expect = clean
            .iter()
            .map(|&c| c.max(0.0) as f64 / 1000.0)
            .sum::<f64>()
            / n
            + (eigenlight::scene::noise::READ_ELECTRONS / 1000.0).powi(2);
        assert!(
            (var / expect - 1.0).abs() < 0.15,
            "{name}: residual variance {var} against {expect}"
        );
    }
}

#[test]
fn basis_bits_fix_a_coded_models_basis_precision() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    good_dataset(d);
    compress_fails(d, &["--basis-bits", "12"], &["12", "8 or 16"]);
    compress(d, &["--basis-bits", "8", "--budget", "1000"]).succeeds();
    let info = run(d, &["info", "m.safetensors"]);
    info.succeeds();
    assert!(
        info.stdout.contains("8-bit bases") && info.stdout.contains("version 3"),
        "{}",
        info.stdout
    );
    compress(d, &["--basis-bits", "16", "--budget", "1000"]).succeeds();
    let info = run(d, &["info", "m.safetensors"]);
    assert!(
        info.stdout.contains("f16 bases") && info.stdout.contains("version 2"),
        "{}",
        info.stdout
    );
}

// ---------------------------------------------------------------------------
// One capture on many machines: a stage, row tiles, the assembly.

#[test]
fn a_capture_staged_and_compressed_in_row_tiles_is_the_whole_model() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // 400×300 × 12 JPEGs past 16 MiB of samples: staged, read in bands.
    render(d, "dome", "400x300", "dome:12", "jpg");
    let opts = ["--memory", "16", "--choose", "off", "-q"];
    let with = |args: &[&str]| {
        let mut all = vec!["compress", "dome"];
        all.extend_from_slice(args);
        all.extend_from_slice(&opts);
        run(d, &all)
    };
    with(&["-o", "whole.safetensors"]).succeeds();
    // A stage is written in place: another file is never taken for one.
    let model = std::fs::read(d.join("whole.safetensors")).unwrap();
    with(&["--stage", "whole.safetensors", "--stage-part", "0/2"])
        .fails_with(&["whole.safetensors", "left as it is"]);
    assert_eq!(std::fs::read(d.join("whole.safetensors")).unwrap(), model);
    with(&["--stage", "st", "--stage-part", "1/2"]).succeeds();
    // A tile before every part has staged its images: refused, no tile.
    with(&["--stage", "st", "--tile", "0/3", "-o", "early"]).fails_with(&["6 of 12 missing"]);
    assert!(!d.join("early").exists());
    with(&["--stage", "st", "--stage-part", "0/2"]).succeeds();
    let mut tiles = Vec::new();
    for k in 0..3 {
        let name = format!("t{k}");
        let r = with(&[
            "--stage",
            "st",
            "--tile",
            &format!("{k}/3"),
            "-o",
            &name,
            "--json",
        ]);
        r.succeeds();
        let j = r.json();
        assert_eq!(j["first_row"], [0, 100, 200][k], "{j}");
        assert_eq!(j["rows"], 100);
        assert_eq!(std::fs::metadata(d.join(&name)).unwrap().len(), j["bytes"]);
        tiles.push(name);
    }
    let mut assemble = vec!["--stage", "st", "-o", "tiled.safetensors", "--from-tiles"];
    assemble.extend(tiles.iter().map(String::as_str));
    with(&assemble).succeeds();
    assert_eq!(
        std::fs::read(d.join("tiled.safetensors")).unwrap(),
        std::fs::read(d.join("whole.safetensors")).unwrap()
    );
    // Tiles in the wrong order, or one missing, write no model.
    let swapped = ["--from-tiles", "t1", "t0", "t2", "-o", "bad.safetensors"];
    with(&swapped).fails_with(&["t1", "in order"]);
    with(&["--from-tiles", "t0", "t1", "-o", "bad.safetensors"])
        .fails_with(&["cover rows 0..200 of 300"]);
    assert!(!d.join("bad.safetensors").exists());
    // A step's output is never its own input: the stage, a tile.
    with(&["--stage", "st", "--tile", "0/3", "-o", "st"]).fails_with(&["is the input"]);
    let mut onto_tile = vec!["--stage", "st", "-o", "t1", "--from-tiles"];
    onto_tile.extend(tiles.iter().map(String::as_str));
    with(&onto_tile).fails_with(&["is the input"]);
    no_temp_files(d);
    // Parts and tiles are checked; a dataset that needs no stage says so.
    with(&["--stage", "st", "--tile", "3/3", "-o", "x"]).fails_with(&["3/3", "K/N"]);
    with(&["--stage", "st", "--stage-part", "0/13"]).fails_with(&["12 images"]);
    with(&["--tile", "0/2"]).fails_with(&["--output"]);
    with(&["--stage-part", "0/2"]).fails_with(&["--stage"]);
    // A stage part writes no model: an --output would be ignored, so it is refused.
    with(&[
        "--stage",
        "st",
        "--stage-part",
        "0/2",
        "-o",
        "m.safetensors",
    ])
    .fails_with(&["--stage-part", "--output"]);
    with(&[
        "--stage",
        "st",
        "--stage-values",
        "f16",
        "--tile",
        "0/2",
        "-o",
        "x",
    ])
    .fails_with(&["stage the dataset again"]);
    render(d, "small", "40x30", "dome:12", "png");
    run(
        d,
        &[
            "compress", "small", "--stage", "s2", "--tile", "0/2", "-o", "x", "-q",
        ],
    )
    .fails_with(&["needs no stage"]);
    assert!(!d.join("x").exists() && !d.join("s2").exists());
}
