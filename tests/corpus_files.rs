//! Reliability corpus, files (issue 32): inputs that are not regular files,
//! outputs over inputs, writes through links, folder outputs all or nothing.

mod common;

use common::corpus::{Case, run, small_model};

#[test]
fn helper_sanity() {
    let t = tempfile::tempdir().unwrap();
    small_model(t.path());
    let r = run(t.path(), &["info", "m.safetensors"]);
    assert!(r.success(), "{}", r.dump());
    Case::new(
        "missing model",
        &[
            "relight",
            "nope.safetensors",
            "--light",
            "0,0,1",
            "-o",
            "x.png",
        ],
        &["nope.safetensors"],
    )
    .absent(&["x.png"])
    .check(|d| {
        small_model(d);
    });
}
