//! Reliability corpus, files (issue 32): inputs that are not regular files
//! (classes 1), outputs over inputs (2), writes through links (3), folder
//! outputs all or nothing (4), models told by content (9). Each bad case
//! goes through the one helper, [`Case`]: exit 1–99, the culprit named,
//! nothing written, no input changed, memory bounded, no hang.
//!
//! The full-disk cases run here with `RLIMIT_FSIZE` (a write past the limit
//! fails with `EFBIG`, as on a full disk); `tests/tmpfs.sh` runs the
//! `#[ignore]`d ones on a real full tmpfs (it needs root to mount).

mod common;

use common::corpus::{Case, Launch, png_dome, run, small_model, snapshot, temporaries};
use std::path::Path;

/// Makes a FIFO (named pipe) at `path`.
fn mkfifo(path: &Path) {
    let c = std::ffi::CString::new(path.as_os_str().as_encoded_bytes()).unwrap();
    // SAFETY: a NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0, "mkfifo");
}

fn symlink(target: &str, link: &Path) {
    std::os::unix::fs::symlink(target, link).unwrap();
}

/// A small linear HDR probe `p.hdr` (written by the binary's own `sky`).
fn probe(dir: &Path) {
    let r = run(
        dir,
        &["sky", "--sky", "--size", "32x16", "-o", "p.hdr", "-q"],
    );
    assert!(r.success(), "{}", r.dump());
}

// ---------------------------------------------------------------------------
// 1. Inputs that are not regular files: refused at once, by name.

#[test]
fn fifos_given_as_inputs_are_refused_without_blocking() {
    let light = ["--light", "0,0,1"];
    let cases: Vec<(&str, Vec<&str>, &str)> = vec![
        (
            "fifo model",
            [
                &["relight", "fifo.safetensors"][..],
                &light,
                &["-o", "x.png"],
            ]
            .concat(),
            "fifo.safetensors",
        ),
        (
            "fifo probe",
            vec![
                "relight",
                "m.safetensors",
                "--env",
                "fifo.hdr",
                "-o",
                "x.png",
            ],
            "fifo.hdr",
        ),
        (
            "fifo light map",
            vec![
                "render-olat",
                "--light-map",
                "fifo.txt",
                "-o",
                "x.png",
                "--size",
                "8x6",
            ],
            "fifo.txt",
        ),
        (
            "fifo .lp",
            vec!["compress", "fifo.lp", "-o", "x.safetensors"],
            "fifo.lp",
        ),
        ("fifo .lp to info", vec!["info", "fifo.lp"], "fifo.lp"),
        (
            "fifo model to info",
            vec!["info", "fifo.safetensors"],
            "fifo.safetensors",
        ),
        (
            "fifo hold-out list",
            vec![
                "eval",
                "D",
                "--holdout",
                "fifo.lp",
                "-o",
                "x",
                "--variants",
                "pca",
            ],
            "fifo.lp",
        ),
        (
            "fifo truth",
            vec!["normals", "D", "-o", "x.png", "--truth", "fifo.png"],
            "fifo.png",
        ),
        (
            "fifo model to export-web",
            vec!["export-web", "fifo.safetensors", "-o", "x"],
            "fifo.safetensors",
        ),
        (
            "fifo PTM",
            [&["relight", "fifo.ptm"][..], &light, &["-o", "x.png"]].concat(),
            "fifo.ptm",
        ),
    ];
    let t = tempfile::tempdir().unwrap();
    small_model(t.path());
    for name in [
        "fifo.safetensors",
        "fifo.hdr",
        "fifo.txt",
        "fifo.lp",
        "fifo.png",
        "fifo.ptm",
    ] {
        mkfifo(&t.path().join(name));
    }
    for (case, args, culprit) in cases {
        Case::new(case, &args, &[culprit, "FIFO"])
            .timeout_s(20)
            .absent(&["x.png", "x.safetensors", "x"])
            .check_in(t.path());
    }
}

#[test]
fn devices_linked_as_inputs_are_refused_within_memory() {
    let t = tempfile::tempdir().unwrap();
    small_model(t.path());
    symlink("/dev/zero", &t.path().join("zero.ptm"));
    symlink("/dev/zero", &t.path().join("zero.lp"));
    symlink("/dev/zero", &t.path().join("zero.hdr"));
    symlink("/dev/urandom", &t.path().join("random.safetensors"));
    let cases: Vec<(&str, Vec<&str>, &str)> = vec![
        (
            "/dev/zero as a PTM",
            vec!["relight", "zero.ptm", "--light", "0,0,1", "-o", "x.png"],
            "zero.ptm",
        ),
        ("/dev/zero as a .lp", vec!["info", "zero.lp"], "zero.lp"),
        (
            "/dev/zero as a .lp to compress",
            vec!["compress", "zero.lp", "-o", "x.safetensors"],
            "zero.lp",
        ),
        (
            "/dev/zero as a probe",
            vec![
                "relight",
                "m.safetensors",
                "--env",
                "zero.hdr",
                "-o",
                "x.png",
            ],
            "zero.hdr",
        ),
        (
            "/dev/urandom as a model",
            vec!["info", "random.safetensors"],
            "random.safetensors",
        ),
    ];
    for (case, args, culprit) in cases {
        Case::new(case, &args, &[culprit, "character device"])
            .timeout_s(20)
            .max_rss_mb(200)
            .absent(&["x.png", "x.safetensors"])
            .check_in(t.path());
    }
}

#[test]
fn a_huge_light_file_is_refused_by_its_size() {
    Case::new(
        "a 1 TB sparse .lp",
        &["info", "big.lp"],
        &["big.lp", "bytes", "at most"],
    )
    .timeout_s(20)
    .max_rss_mb(200)
    .check(|d| {
        let f = std::fs::File::create(d.join("big.lp")).unwrap();
        f.set_len(1 << 40).unwrap();
    });
}

// ---------------------------------------------------------------------------
// 2. Outputs that are an input, or another output: refused by identity.

#[test]
fn outputs_over_inputs_are_refused_by_identity() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path();
    small_model(d);
    probe(d);
    std::fs::write(d.join("L.txt"), "0 0 1 1\n").unwrap();
    // Other names of inputs: a symbolic link, a hard link, `..`.
    symlink("D/olat_000.png", &d.join("photo.safetensors"));
    std::fs::hard_link(d.join("D/lights.lp"), d.join("lp.safetensors")).unwrap();
    symlink("m.safetensors", &d.join("m.png"));
    symlink("L.txt", &d.join("L.png"));
    std::fs::create_dir(d.join("sub")).unwrap();
    let cases: Vec<(&str, Vec<&str>, Vec<&str>)> = vec![
        (
            "compress onto a photograph through a link",
            vec!["compress", "D", "-o", "photo.safetensors"],
            vec!["photo.safetensors", "is the input", "olat_000.png"],
        ),
        (
            "compress onto the .lp through a hard link",
            vec!["compress", "D", "-o", "lp.safetensors"],
            vec!["lp.safetensors", "is the input", "lights.lp"],
        ),
        (
            "compress named as a photograph",
            vec!["compress", "D", "-o", "D/olat_000.png"],
            vec!["D/olat_000.png", ".safetensors"],
        ),
        (
            "compress named as the .lp",
            vec!["compress", "D", "-o", "D/lights.lp"],
            vec!["D/lights.lp", ".safetensors"],
        ),
        (
            "relight onto its probe",
            vec!["relight", "m.safetensors", "--env", "p.hdr", "-o", "p.hdr"],
            vec!["p.hdr", "is the input"],
        ),
        (
            "relight onto its probe by another spelling",
            vec![
                "relight",
                "m.safetensors",
                "--env",
                "p.hdr",
                "-o",
                "sub/../p.hdr",
            ],
            vec!["p.hdr", "is the input"],
        ),
        (
            "relight onto its model through a link",
            vec![
                "relight",
                "m.safetensors",
                "--light",
                "0,0,1",
                "-o",
                "m.png",
            ],
            vec!["m.png", "is the input", "m.safetensors"],
        ),
        (
            "relight's reference image onto a photograph",
            vec![
                "relight",
                "m.safetensors",
                "--light",
                "0,0,1",
                "-o",
                "x.png",
                "--reference",
                "D",
                "--reference-output",
                "D/olat_003.png",
            ],
            vec!["olat_003.png", "is the input"],
        ),
        (
            "relight's picture and light map one file",
            vec![
                "relight",
                "m.safetensors",
                "--light",
                "0,0,1",
                "-o",
                "x.png",
                "--write-light-map",
                "sub/../x.png",
            ],
            vec!["x.png", "same file"],
        ),
        (
            "normals and albedo one file",
            vec!["normals", "D", "-o", "n.png", "--albedo", "n.png"],
            vec!["n.png", "same file"],
        ),
        (
            "normals onto a photograph",
            vec!["normals", "D", "-o", "D/olat_001.png"],
            vec!["olat_001.png", "is the input"],
        ),
        (
            "render-olat onto its light map",
            vec![
                "render-olat",
                "--light-map",
                "L.txt",
                "-o",
                "L.png",
                "--size",
                "8x6",
            ],
            vec!["L.png", "is the input", "L.txt"],
        ),
        (
            "export-web into the model's folder",
            vec!["export-web", "m.safetensors", "-o", "."],
            vec!["holds the input", "m.safetensors"],
        ),
        (
            "export-relight into the model's folder",
            vec!["export-relight", "sub/../m.safetensors", "-o", "."],
            vec!["holds the input"],
        ),
        (
            "eval into the dataset's folder",
            vec![
                "eval",
                "D",
                "-o",
                "D",
                "--variants",
                "pca",
                "--components",
                "2",
            ],
            vec!["holds the input"],
        ),
    ];
    for (case, args, needles) in cases {
        Case::new(case, &args, &needles)
            .absent(&["x.png", "n.png"])
            .check_in(d);
    }
}

// ---------------------------------------------------------------------------
// 3. Writes through links replace the link's target.

fn is_link(p: &Path) -> bool {
    std::fs::symlink_metadata(p)
        .map(|m| m.file_type().is_symlink())
        .unwrap_or(false)
}

#[test]
fn writes_through_links_replace_their_targets() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path();
    small_model(d);
    std::fs::create_dir(d.join("real")).unwrap();
    std::fs::write(d.join("real/pic.png"), b"old").unwrap();
    symlink("real/pic.png", &d.join("link.png"));
    let r = run(
        d,
        &[
            "relight",
            "m.safetensors",
            "--light",
            "0,0,1",
            "-o",
            "link.png",
        ],
    );
    assert!(r.success(), "{}", r.dump());
    assert!(is_link(&d.join("link.png")), "the link was replaced");
    let bytes = std::fs::read(d.join("real/pic.png")).unwrap();
    assert!(bytes.starts_with(b"\x89PNG"), "the target was not written");
    // A model through a link into another folder; a dangling link gets
    // its target made.
    symlink("real/model.safetensors", &d.join("mlink.safetensors"));
    let r = run(
        d,
        &[
            "compress",
            "D",
            "-o",
            "mlink.safetensors",
            "--grid",
            "7",
            "-q",
        ],
    );
    assert!(r.success(), "{}", r.dump());
    assert!(is_link(&d.join("mlink.safetensors")));
    let r = run(d, &["info", "real/model.safetensors"]);
    assert!(r.success(), "{}", r.dump());
    // A folder output through a link to a folder.
    std::fs::create_dir(d.join("real/web")).unwrap();
    symlink("real/web", &d.join("weblink"));
    let r = run(d, &["export-web", "m.safetensors", "-o", "weblink", "-q"]);
    assert!(r.success(), "{}", r.dump());
    assert!(is_link(&d.join("weblink")));
    assert!(d.join("real/web/index.html").is_file());
    assert!(temporaries(d).is_empty(), "{:?}", temporaries(d));
}

// ---------------------------------------------------------------------------
// 4. Folder outputs: all or nothing, no stale files, one writer at a time.

/// `RLIMIT_FSIZE` for the full-disk cases: the small files of a folder
/// fit, its big ones do not.
const FULL: u64 = 1024;

#[test]
fn folder_outputs_on_a_full_disk_leave_nothing() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path();
    small_model(d);
    let cases: Vec<(&str, Vec<&str>, &str)> = vec![
        (
            "export-web",
            vec!["export-web", "m.safetensors", "-o", "web"],
            "web/",
        ),
        (
            "export-relight",
            vec!["export-relight", "m.safetensors", "-o", "rel"],
            "rel/",
        ),
        (
            "render-olat",
            vec![
                "render-olat",
                "-o",
                "dome",
                "--lights",
                "dome:20",
                "--size",
                "128x96",
                "--format",
                "png",
            ],
            "dome/",
        ),
        (
            "eval",
            vec![
                "eval",
                "D",
                "-o",
                "rep",
                "--variants",
                "pca,ptm",
                "--components",
                "2,4",
            ],
            "error",
        ),
    ];
    for (case, args, needle) in cases {
        let out = args[args.iter().position(|a| *a == "-o").unwrap() + 1];
        Case::new(case, &args, &[needle])
            .file_size_limit(FULL)
            .absent(&[out])
            .check_in(d);
    }
}

#[test]
fn a_failed_re_export_leaves_the_old_folder_whole() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path();
    small_model(d);
    for (cmd, out) in [("export-web", "web"), ("export-relight", "rel")] {
        let r = run(d, &[cmd, "m.safetensors", "-o", out, "-q"]);
        assert!(r.success(), "{}", r.dump());
        let before = snapshot(&d.join(out));
        Case::new(cmd, &[cmd, "m.safetensors", "-o", out], &[out])
            .file_size_limit(FULL)
            .check_in(d);
        assert_eq!(
            snapshot(&d.join(out)),
            before,
            "{cmd}: the old folder changed"
        );
    }
}

#[test]
fn a_re_export_leaves_no_stale_file() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path();
    small_model(d);
    // An earlier export with more planes, and a stale coefficient file.
    let r = run(
        d,
        &[
            "export-relight",
            "m.safetensors",
            "-o",
            "rel",
            "--planes",
            "9",
            "-q",
        ],
    );
    assert!(r.success(), "{}", r.dump());
    assert!(d.join("rel/plane_2.jpg").is_file());
    let r = run(
        d,
        &[
            "export-relight",
            "m.safetensors",
            "-o",
            "rel",
            "--planes",
            "3",
            "-q",
        ],
    );
    assert!(r.success(), "{}", r.dump());
    assert!(
        !d.join("rel/plane_1.jpg").exists(),
        "a plane of the old export stayed"
    );
    let r = run(d, &["export-web", "m.safetensors", "-o", "web", "-q"]);
    assert!(r.success(), "{}", r.dump());
    std::fs::write(d.join("web/old.bin"), b"stale").unwrap();
    let r = run(d, &["export-web", "m.safetensors", "-o", "web", "-q"]);
    assert!(r.success(), "{}", r.dump());
    assert!(
        !d.join("web/old.bin").exists(),
        "a stale .bin stayed beside model.json"
    );
    assert!(temporaries(d).is_empty(), "{:?}", temporaries(d));
}

#[test]
fn folders_holding_other_files_are_not_replaced() {
    let setup = |d: &Path| {
        small_model(d);
        std::fs::create_dir(d.join("docs")).unwrap();
        std::fs::write(d.join("docs/thesis.tex"), b"mine").unwrap();
    };
    for (case, args) in [
        (
            "export-web",
            vec!["export-web", "m.safetensors", "-o", "docs"],
        ),
        (
            "export-relight",
            vec!["export-relight", "m.safetensors", "-o", "docs"],
        ),
        (
            "render-olat",
            vec![
                "render-olat",
                "-o",
                "docs",
                "--lights",
                "dome:4",
                "--size",
                "8x6",
            ],
        ),
        (
            "eval",
            vec![
                "eval",
                "D",
                "-o",
                "docs",
                "--variants",
                "pca",
                "--components",
                "2",
            ],
        ),
        ("demo", vec!["demo", "-o", "docs", "--size", "8x6"]),
    ] {
        Case::new(case, &args, &["docs", "thesis.tex"]).check(setup);
    }
}

#[test]
fn a_second_writer_of_a_folder_is_refused() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path();
    small_model(d);
    // Another writer holds the folder's lock.
    let lock = std::fs::File::create(d.join(".eigenlight-web.lock")).unwrap();
    use std::os::fd::AsRawFd;
    // SAFETY: flock on a descriptor we own.
    assert_eq!(unsafe { libc::flock(lock.as_raw_fd(), libc::LOCK_EX) }, 0);
    // The lock file is the other writer's (the corpus helper would count
    // it as a temporary left behind), so this case is checked by hand.
    let out = run(d, &["export-web", "m.safetensors", "-o", "web"]);
    assert_eq!(out.code, Some(1), "{}", out.dump());
    assert!(
        out.stderr.contains("web") && out.stderr.contains("another eigenlight command is writing"),
        "{}",
        out.dump()
    );
    assert!(!d.join("web").exists());
    drop(lock);
}

#[test]
fn concurrent_exports_into_one_folder_give_one_whole_folder() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path();
    small_model(d);
    // Two different models: a mixed folder would show.
    std::fs::rename(d.join("m.safetensors"), d.join("a.safetensors")).unwrap();
    let r = run(
        d,
        &["compress", "D", "-o", "b.safetensors", "--grid", "9", "-q"],
    );
    assert!(r.success(), "{}", r.dump());
    let mut wholes = Vec::new();
    for m in ["a", "b"] {
        let out = format!("{m}-web");
        let r = run(
            d,
            &["export-web", &format!("{m}.safetensors"), "-o", &out, "-q"],
        );
        assert!(r.success(), "{}", r.dump());
        wholes.push(snapshot(&d.join(out)));
    }
    let children: Vec<_> = (0..6)
        .map(|i| {
            let m = if i % 2 == 0 { "a" } else { "b" };
            std::process::Command::new(env!("CARGO_BIN_EXE_eigenlight"))
                .args(["export-web", &format!("{m}.safetensors"), "-o", "web", "-q"])
                .current_dir(d)
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let mut ok = 0;
    for c in children {
        let out = c.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        if out.status.success() {
            ok += 1;
        } else {
            assert!(
                err.contains("another eigenlight command is writing"),
                "{err}"
            );
        }
    }
    assert!(ok >= 1);
    let got = snapshot(&d.join("web"));
    assert!(wholes.contains(&got), "a mixed folder: {got:?}");
    assert!(temporaries(d).is_empty(), "{:?}", temporaries(d));
}

#[test]
fn eval_checks_every_variant_before_work() {
    Case::new(
        "a variant needing more lights than the fit has",
        &[
            "eval",
            "D",
            "-o",
            "rep",
            "--variants",
            "pca,ptm,sh4",
            "--components",
            "2",
            "--holdout-every",
            "3",
        ],
        &["sh4", "25 lights", "pca,ptm"],
    )
    .absent(&["rep"])
    .check(|d| {
        png_dome(d, "dome:12", "16x12");
    });
}

// ---------------------------------------------------------------------------
// 9. A model is told by its content.

#[test]
fn a_model_under_another_name_is_read_as_a_model() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path();
    png_dome(d, "dome:12", "16x12");
    let r = run(
        d,
        &["compress", "D", "-o", "model.bin", "--grid", "7", "-q"],
    );
    assert!(r.success(), "{}", r.dump());
    let r = run(d, &["info", "model.bin", "--json"]);
    assert!(r.success(), "{}", r.dump());
    assert!(r.stdout.contains("\"components\""), "{}", r.dump());
    let r = run(
        d,
        &["relight", "model.bin", "--light", "0,0,1", "-o", "x.png"],
    );
    assert!(r.success(), "{}", r.dump());
    // A model misnamed .rti still reads as what it is.
    std::fs::copy(d.join("model.bin"), d.join("old.rti")).unwrap();
    let r = run(d, &["info", "old.rti"]);
    assert!(r.success(), "{}", r.dump());
    for ext in ["png", "lp", "ptm", "json"] {
        Case::new(
            "compress to a picture's name",
            &["compress", "D", "-o", &format!("m.{ext}")],
            &[&format!("m.{ext}"), ".safetensors"],
        )
        .check_in(d);
    }
}

// ---------------------------------------------------------------------------
// On a real full tmpfs (root only): `bash tests/tmpfs.sh`.

/// The tmpfs `tests/tmpfs.sh` mounted (small, nearly full).
fn tmpfs() -> std::path::PathBuf {
    std::path::PathBuf::from(
        std::env::var("EIGENLIGHT_TMPFS").expect("run through tests/tmpfs.sh (EIGENLIGHT_TMPFS)"),
    )
}

#[test]
#[ignore = "needs a small tmpfs: bash tests/tmpfs.sh"]
fn outputs_on_a_full_tmpfs_leave_nothing() {
    let full = tmpfs();
    let t = tempfile::tempdir().unwrap();
    let d = t.path();
    small_model(d);
    let m = d.join("m.safetensors");
    let m = m.to_str().unwrap();
    let dd = d.join("D");
    let dd = dd.to_str().unwrap();
    let before = snapshot(&full);
    let cases: Vec<(&str, Vec<String>)> = vec![
        (
            "export-web",
            vec!["export-web".into(), m.into(), "-o".into(), "web".into()],
        ),
        (
            "export-relight",
            vec!["export-relight".into(), m.into(), "-o".into(), "rel".into()],
        ),
        (
            "render-olat",
            [
                "render-olat",
                "-o",
                "dome",
                "--lights",
                "dome:40",
                "--size",
                "256x192",
            ]
            .map(String::from)
            .to_vec(),
        ),
        (
            "compress",
            vec![
                "compress".into(),
                dd.into(),
                "-o".into(),
                "x.safetensors".into(),
            ],
        ),
    ];
    for (case, args) in cases {
        let r = Launch::new(&full, &args).run();
        assert!(matches!(r.code, Some(1..=99)), "{case}: {}", r.dump());
        assert!(!r.stderr.contains("panicked"), "{case}: {}", r.dump());
        assert_eq!(
            snapshot(&full),
            before,
            "{case}: something was left\n{}",
            r.dump()
        );
    }
}
