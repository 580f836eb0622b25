//! The end-to-end tests, in one test binary: the command line, the pipeline
//! through the library, the web viewer and OpenLIME in a browser, the README's
//! walk-throughs. One binary links the library once and runs every test on
//! every core, where a binary a file linked it ten times and ran the files one
//! after another (CI time). `cargo test --test suite cli::` runs one module.
//!
//! The corpus tests (`tests/corpus_*.rs`) stay binaries of their own: they
//! bound their children's peak memory, which on Linux counts the test
//! process's own at the spawn, so no other test's data may share it.

#[path = "../common/mod.rs"]
mod common;

mod architecture;
mod cli;
mod compress;
mod eval;
mod export_relight;
mod legacy;
mod openlime;
mod readme;
mod relight;
mod web;
