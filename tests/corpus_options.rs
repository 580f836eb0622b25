//! Reliability corpus, options and light files (issue 32, classes 7 and 8):
//! every count option of every command is bounded and refused out of its
//! range naming the option, the value and the range; a `.lp` of 10⁶ lines is
//! checked in linear time; and nothing is accepted in silence: one image on
//! two lines with two directions, lights in one plane for photometric
//! stereo, a PCA sample of a handful of pixels, a file name that is not
//! UTF-8 (found as the bytes it is, printed escaped).

mod common;

use common::corpus::{Case, png_dome, run, small_model};
use std::path::Path;

/// Every option case of a command: `base` plus each case's arguments,
/// refused with its needles, `absent` not written, in a folder `setup` fills.
fn refused(
    command: &str,
    base: &[&str],
    cases: &[(&[&str], &[&str])],
    absent: &[&str],
    setup: impl Fn(&Path),
) {
    for (extra, needles) in cases {
        let args: Vec<&str> = base.iter().chain(extra.iter()).copied().collect();
        let name = format!("{command} {}", extra.join(" "));
        Case::new(&name, &args, needles)
            .absent(absent)
            .check(|d| setup(d));
    }
}

/// The small PNG dome `D` (12 lights, 16×12).
fn dome(dir: &Path) {
    png_dome(dir, "dome:12", "16x12");
}

/// The dome `D` with its light file's text replaced by `edit(text)`.
fn dome_with_lp(dir: &Path, edit: impl Fn(&str) -> Vec<u8>) {
    dome(dir);
    let lp = dir.join("D/lights.lp");
    let text = std::fs::read_to_string(&lp).unwrap();
    std::fs::write(&lp, edit(&text)).unwrap();
}

/// The dome's light file with every light's direction from `direction(i)`.
fn directions(text: &str, direction: impl Fn(usize) -> [f64; 3]) -> Vec<u8> {
    let mut lines = text.lines();
    let mut out = format!("{}\n", lines.next().unwrap());
    for (i, line) in lines.enumerate() {
        let name = line.split_whitespace().next().unwrap();
        let d = direction(i);
        out.push_str(&format!("{name} {} {} {}\n", d[0], d[1], d[2]));
    }
    out.into_bytes()
}

// ---------------------------------------------------------------------------
// Class 7: every count option has a range, refused naming option, value, range.

#[test]
fn compress_count_options_are_bounded() {
    let base = ["compress", "D", "-o", "m.safetensors"];
    let cases: &[(&[&str], &[&str])] = &[
        (&["--grid", "256"], &["--grid", "256", "3..=255"]),
        (&["--grid", "2"], &["--grid", "2 is not in 3..=255"]),
        // Class 8 (c): was stored as 65535 without a word.
        (
            &["--angle-bins", "100000"],
            &["--angle-bins", "100000", "1..=65535"],
        ),
        (&["--angle-bins", "0"], &["--angle-bins", "0", "1..=65535"]),
        (&["--clusters", "257"], &["--clusters", "257", "1..=256"]),
        (&["--clusters", "0"], &["--clusters", "0", "1..=256"]),
        (
            &["--statistics-pixels", "2"],
            &["--statistics-pixels 2", "0 (every pixel) or 256"],
        ),
        (
            &["--statistics-pixels", "268435457"],
            &["--statistics-pixels", "268435457", "0..=268435456"],
        ),
        (&["--budget", "0"], &["--budget", "0", "above 0"]),
        (
            &["--budget", "1048577"],
            &["--budget", "1048577", "at most 1048576"],
        ),
        // Class 8 (b): 0 was taken as 1 MiB.
        (&["--memory", "0"], &["--memory", "0", "16..=16777216"]),
        (&["--memory", "15"], &["--memory", "15", "16..=16777216"]),
        (
            &["--memory", "16777217"],
            &["--memory", "16777217", "16..=16777216"],
        ),
        // Bounded by the data: the grid's cells.
        (&["--components", "0"], &["--components 0", "use 1 to"]),
        (
            &["--components", "100000", "--choose", "off"],
            &["--components 100000", "use 1 to"],
        ),
    ];
    refused("compress", &base, cases, &["m.safetensors"], dome);
}

#[test]
fn a_statistics_sample_must_serve_every_cluster() {
    // 16 clusters of 25 joint components learn from 16 × 26 = 416 maps at
    // least; 256 of the image's 768 pixels would leave each a handful.
    Case::new(
        "compress --statistics-pixels 256 --clusters 16",
        &[
            "compress",
            "D",
            "-o",
            "m.safetensors",
            "--choose",
            "off",
            "--clusters",
            "16",
            "-p",
            "25",
            "--statistics-pixels",
            "256",
        ],
        &[
            "--statistics-pixels 256",
            "at least 416",
            "0 for every pixel",
        ],
    )
    .absent(&["m.safetensors"])
    .check(|d| {
        png_dome(d, "dome:12", "32x24");
    });
}

#[test]
fn normals_count_options_are_bounded() {
    let base = ["normals", "D", "-o", "n.png"];
    let cases: &[(&[&str], &[&str])] = &[
        // 4294967295 passes ran for hours.
        (
            &["--iterations", "4294967295"],
            &["--iterations", "4294967295", "0..=100"],
        ),
        (
            &["--iterations", "101"],
            &["--iterations", "101", "0..=100"],
        ),
        (&["--memory", "0"], &["--memory", "0", "16..=16777216"]),
    ];
    refused("normals", &base, cases, &["n.png"], dome);
}

#[test]
fn relight_count_options_are_bounded() {
    let base = [
        "relight",
        "m.safetensors",
        "--light",
        "0,0,1",
        "-o",
        "out.png",
    ];
    let cases: &[(&[&str], &[&str])] = &[
        (&["--frames", "0"], &["--frames", "0", "1..=100000"]),
        (
            &["--frames", "100001"],
            &["--frames", "100001", "1..=100000"],
        ),
        // Bounded by the model's P.
        (&["-k", "0"], &["--components 0", "use 1 to"]),
        (&["-k", "1000"], &["--components 1000", "use 1 to"]),
    ];
    refused("relight", &base, cases, &["out.png"], |d| {
        small_model(d);
    });
}

#[test]
fn export_relight_count_options_are_bounded() {
    let base = ["export-relight", "m.safetensors", "-o", "x"];
    let cases: &[(&[&str], &[&str])] = &[
        // Class 8 (e): 2 pixels wrote a folder of energy 0.
        (
            &["--sample-pixels", "2"],
            &["--sample-pixels 2", "0 (every pixel) or 256"],
        ),
        (&["--sample-pixels", "255"], &["--sample-pixels 255"]),
        (
            &["--sample-pixels", "268435457"],
            &["--sample-pixels", "0..=268435456"],
        ),
        (&["--resolution", "34"], &["--resolution", "34", "2..=33"]),
        (&["--resolution", "1"], &["--resolution", "1", "2..=33"]),
        (&["--planes", "84"], &["--planes 84", "multiple of 3"]),
        (&["--quality", "0"], &["--quality 0", "1 to 100"]),
    ];
    refused("export-relight", &base, cases, &["x"], |d| {
        small_model(d);
    });
}

#[test]
fn eval_count_options_are_bounded() {
    let base = ["eval", "D", "-o", "r", "--variants", "pca"];
    let cases: &[(&[&str], &[&str])] = &[
        (&["--grid", "256"], &["--grid", "256", "3..=255"]),
        (&["--memory", "0"], &["--memory", "0", "16..=16777216"]),
        (&["--budget", "0"], &["--budget", "0", "above 0"]),
        (&["--clusters", "0"], &["--clusters", "0", "1..=256"]),
        // Bounded by the lights: every 11th of 12 already holds out one.
        (
            &["--holdout-every", "12"],
            &["--holdout-every 12", "use 2 to 11"],
        ),
        (&["--components", "0"], &["--components 0"]),
        // A repeated number only repeats work: the list is at most the cells.
        (
            &["--components", "2,3,2"],
            &["--components 2,3,2", "2 is given twice"],
        ),
    ];
    refused("eval", &base, cases, &["r"], dome);
}

#[test]
fn demo_sky_and_render_count_options_are_bounded() {
    // Refused before the minute of rendering.
    let cases: &[(&[&str], &[&str])] = &[
        (
            &["--components", "350"],
            &["--components", "350", "1..=349"],
        ),
        (&["--components", "0"], &["--components", "0", "1..=349"]),
        (&["--budget", "0"], &["--budget", "0", "above 0"]),
        (&["--budget", "x"], &["--budget", "x", "not a budget"]),
        (&["--size", "16385x10"], &["--size", "1 to 16384"]),
    ];
    refused("demo", &["demo", "-o", "dm"], cases, &["dm"], |_| {});
    let cases: &[(&[&str], &[&str])] = &[
        (&["--size", "20000x10000"], &["--size", "1 to 16384"]),
        (&["--size", "0x10"], &["--size", "1 to 16384"]),
    ];
    refused("sky", &["sky", "-o", "s.hdr"], cases, &["s.hdr"], |_| {});
    let joined = ["dome:10000"; 7].join("+");
    let cases: &[(&[&str], &[&str])] = &[
        (&["--lights", &joined], &["--lights", "70000", "1 to 65536"]),
        (
            &["--lights", "grid:300"],
            &["--lights grid:300", "3 to 255"],
        ),
        (&["--lights", "dome:0"], &["--lights dome:0", "1 to 10000"]),
        (
            &["--lights", "rings:30x20000"],
            &["rings:30x20000", "more than 10000"],
        ),
        (&["--size", "8x99999"], &["--size", "1 to 16384"]),
        (&["--noise", "0"], &["--noise", "noise", "at least 1"]),
        (&["--noise", "nan"], &["--noise", "at least 1"]),
    ];
    refused(
        "render-olat",
        &["render-olat", "-o", "R"],
        cases,
        &["R"],
        |_| {},
    );
}

// ---------------------------------------------------------------------------
// Class 7: a light file of 10⁶ lines is checked in linear time.

/// A light file `big/lights.lp` of `n` lines naming distinct images that do
/// not exist, with directions `direction(i)`, and `extra` lines after them.
fn big_lp(dir: &Path, n: usize, direction: impl Fn(usize) -> [f64; 3], extra: &str) {
    let extra_lines = extra.lines().count();
    let mut text = String::with_capacity(n * 40);
    text.push_str(&format!("{}\n", n + extra_lines));
    for i in 0..n {
        let d = direction(i);
        text.push_str(&format!(
            "i{i:07}.png {:.6} {:.6} {:.6}\n",
            d[0], d[1], d[2]
        ));
    }
    text.push_str(extra);
    std::fs::create_dir(dir.join("big")).unwrap();
    std::fs::write(dir.join("big/lights.lp"), text).unwrap();
}

/// Scattered directions on the upper hemisphere (a fixed hash, no state).
fn scattered(i: usize) -> [f64; 3] {
    let h = |k: u64| {
        let mut z = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ k;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    };
    let (z, phi) = (0.05 + 0.95 * h(1), std::f64::consts::TAU * h(2));
    let r = (1.0 - z * z).sqrt();
    [r * phi.cos(), r * phi.sin(), z]
}

#[test]
fn a_light_file_of_a_million_lines_is_checked_in_seconds() {
    // Quadratic checks took 0.34 s at 2·10⁴ lines, 5.5 s at 10⁵ and
    // minutes at 10⁶. Here the light file's checks (duplicate directions
    // by a spatial hash, duplicate names by a hash) run on all 10⁶ lines
    // before the first image is looked at, then the missing image is named.
    for (name, direction) in [
        ("scattered", scattered as Directions),
        ("all one direction", |_| [0.6, 0.0, 0.8]),
    ] {
        Case::new(
            &format!("info of 10⁶ lines, {name}"),
            &["info", "big"],
            &["lights.lp:2", "i0000000.png", "does not exist"],
        )
        .timeout_s(20)
        .check(|d| big_lp(d, 1_000_000, direction, ""));
    }
    // The last line names the first line's image with another direction.
    Case::new(
        "info of 10⁶ lines, the first image named again on the last",
        &["info", "big"],
        &[
            "lights.lp:1000002",
            "i0000000.png",
            "lines 2 and 1000002",
            "different light directions",
        ],
    )
    .timeout_s(20)
    .check(|d| big_lp(d, 1_000_000, scattered, "i0000000.png 0 0 1\n"));
}

// ---------------------------------------------------------------------------
// Class 8: nothing accepted in silence.

#[test]
fn one_image_on_two_lines_with_two_directions_is_refused() {
    // Line 14 names line 2's image (olat_000.png) with another direction.
    let setup = |d: &Path| {
        dome_with_lp(d, |text| {
            let first: Vec<&str> = text.lines().nth(1).unwrap().split_whitespace().collect();
            let z: f64 = first[3].parse().unwrap();
            let other = if z > 0.9 { "1 0 1" } else { "0 0 1" };
            let (count, rest) = text.split_once('\n').unwrap();
            assert_eq!(count, "12");
            format!("13\n{rest}{} {other}\n", first[0]).into_bytes()
        })
    };
    for command in [
        &["info", "D"][..],
        &["compress", "D", "-o", "m.safetensors"][..],
    ] {
        Case::new(
            "one image, two directions",
            command,
            &[
                "lights.lp:14",
                "olat_000.png",
                "lines 2 and 14",
                "different light directions",
            ],
        )
        .absent(&["m.safetensors"])
        .check(setup);
    }
}

#[test]
fn one_image_on_two_lines_with_one_direction_is_a_warning() {
    // A copied line: harmless (the image counts twice) but suspicious.
    let t = tempfile::tempdir().unwrap();
    dome_with_lp(t.path(), |text| {
        let first = text.lines().nth(1).unwrap();
        let (count, rest) = text.split_once('\n').unwrap();
        assert_eq!(count, "12");
        format!("13\n{rest}{first}\n").into_bytes()
    });
    let r = run(t.path(), &["info", "D"]);
    assert!(r.success(), "{}", r.dump());
    assert!(
        r.stderr.contains("warning")
            && r.stderr
                .contains("lines 2 and 14 both name image D/olat_000.png")
            && !r.stderr.contains("have the same light direction"),
        "{}",
        r.dump()
    );
    let r = run(t.path(), &["info", "D", "--json"]);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["duplicate_images"], 1, "{v}");
}

/// A light's direction by its index.
type Directions = fn(usize) -> [f64; 3];

#[test]
fn normals_refuse_lights_in_one_plane() {
    // Every light at one direction, then every light on one great circle
    // through the pole: both wrote a constant map with exit status 0.
    let cases: [(&str, Directions, &[&str]); 2] = [
        (
            "one direction",
            |_| [0.3, 0.0, 0.9],
            &[
                "lights.lp",
                "all 12 lights",
                "share one direction",
                "add lights off that plane",
            ],
        ),
        (
            "one great circle",
            |i| {
                let a = 0.15 + 0.24 * i as f64;
                [a.cos(), 0.0, a.sin()]
            },
            &["lights.lp", "lie in one plane", "(0.000, 1.000, 0.000)"],
        ),
    ];
    for (name, direction, needles) in cases {
        Case::new(
            &format!("normals, lights of {name}"),
            &["normals", "D", "-o", "n.png", "--albedo", "a.png"],
            needles,
        )
        .absent(&["n.png", "a.png"])
        .check(|d| dome_with_lp(d, |text| directions(text, direction)));
    }
}

/// The dome with its first image's name in Latin-1 (`café.png`, é the byte
/// 0xE9, not UTF-8) in the light file; the image itself renamed so with
/// `rename`, else left as it was (the named file is missing).
#[cfg(unix)]
fn latin1_dome(dir: &Path, rename: bool) {
    use std::os::unix::ffi::OsStrExt;
    dome(dir);
    let lp = dir.join("D/lights.lp");
    let text = std::fs::read(&lp).unwrap();
    let at = text.windows(12).position(|w| w == b"olat_000.png").unwrap();
    let mut edited = text[..at].to_vec();
    edited.extend_from_slice(b"caf\xe9.png");
    edited.extend_from_slice(&text[at + 12..]);
    std::fs::write(&lp, edited).unwrap();
    if rename {
        let latin1 = std::ffi::OsStr::from_bytes(b"D/caf\xe9.png");
        std::fs::rename(dir.join("D/olat_000.png"), dir.join(latin1)).unwrap();
    }
}

#[cfg(unix)]
#[test]
fn an_image_name_that_is_not_utf8_is_found_and_compressed() {
    let t = tempfile::tempdir().unwrap();
    latin1_dome(t.path(), true);
    let r = run(t.path(), &["info", "D", "--json"]);
    assert!(r.success(), "{}", r.dump());
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["images"], 12, "{v}");
    let r = run(
        t.path(),
        &[
            "compress",
            "D",
            "-o",
            "m.safetensors",
            "--grid",
            "7",
            "--quiet",
        ],
    );
    assert!(r.success(), "{}", r.dump());
    assert!(t.path().join("m.safetensors").is_file());
}

#[cfg(unix)]
#[test]
fn a_missing_image_whose_name_is_not_utf8_is_named_escaped() {
    for command in [
        &["info", "D"][..],
        &["compress", "D", "-o", "m.safetensors"][..],
    ] {
        let r = Case::new(
            "missing Latin-1 image",
            command,
            &["lights.lp:2", "D/caf\\xe9.png", "does not exist"],
        )
        .absent(&["m.safetensors"])
        .check(|d| latin1_dome(d, false));
        assert!(!r.stderr.contains('\u{fffd}'), "{}", r.dump());
    }
}
