//! `eigenlight eval` end to end on a tiny rendered dataset.

use crate::common;

use eigenlight::scene::SceneKind;
use std::process::Command;

fn eigenlight(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_eigenlight"))
        .args(args)
        .output()
        .expect("runs")
}

#[test]
fn eval_writes_table_report_plots_and_holdout_scores() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("coin");
    std::fs::create_dir(&data).unwrap();
    common::render_dataset(
        &data,
        SceneKind::Relief,
        20,
        16,
        &eigenlight::input::dome::dome_directions(45),
    );
    let report = dir.path().join("report");
    let out = eigenlight(&[
        "eval",
        data.to_str().unwrap(),
        "--grid",
        "9",
        "--components",
        "1,4",
        "--variants",
        "paper,pca,ptm,hsh2",
        "--holdout-every",
        "5",
        "--env",
        "sky:noon",
        "--env",
        "sky:20,45",
        "-o",
        report.to_str().unwrap(),
        "--json",
        "-q",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2 + 2 + 1 + 1);
    assert_eq!(v["lights_held_out"], 9);
    for r in rows {
        let psnr = r["envs"][1]["psnr_eq17_db"].as_f64().unwrap();
        assert!(psnr.is_finite() && psnr > 10.0, "{r}");
        let h = r["holdout"]["psnr_eq17_db"].as_f64().unwrap();
        assert!(h.is_finite() && h > 5.0, "{r}");
        assert!(r["envs"][0]["ssim"].as_f64().unwrap() <= 1.0);
    }
    // More components fit better.
    let pca: Vec<f64> = rows
        .iter()
        .filter(|r| r["variant"] == "pca")
        .map(|r| r["envs"][0]["psnr_eq17_db"].as_f64().unwrap())
        .collect();
    assert!(pca[1] > pca[0], "{pca:?}");
    for f in [
        "report.md",
        "results.json",
        "psnr_vs_components.svg",
        "psnr_vs_bytes.svg",
        "holdout_psnr.svg",
    ] {
        assert!(report.join(f).is_file(), "{f}");
    }
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    assert!(
        md.contains("| paper | 4 |") && md.contains("held-out PSNR"),
        "{md}"
    );
    assert!(report.join("pictures/noon_reference.png").is_file());
    assert!(report.join("pictures/noon_hsh2_error.png").is_file());
}

#[test]
fn eval_refuses_bad_arguments() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    std::fs::create_dir(&data).unwrap();
    common::render_dataset(
        &data,
        SceneKind::Relief,
        8,
        6,
        &eigenlight::input::dome::dome_directions(12),
    );
    let d = data.to_str().unwrap();
    for (args, needle) in [
        (vec!["--variants", "jpeg"], "jpeg"),
        (vec!["--components", "0"], "--components 0"),
        (vec!["--holdout-every", "1"], "--holdout-every 1"),
        (vec!["--env", "sky:up"], "sky:up"),
        (vec!["--env", "missing.hdr"], "missing.hdr"),
    ] {
        let report = dir.path().join("r");
        let mut all = vec!["eval", d, "--grid", "7", "-o", report.to_str().unwrap()];
        all.extend(args.iter().copied());
        let out = eigenlight(&all);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} should fail");
        assert!(
            err.contains(needle) && !err.contains("panicked"),
            "{args:?}: {err}"
        );
        assert!(!report.join("report.md").exists());
    }
}
