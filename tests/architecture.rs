//! The layout's rules (docs/design.md, "Code layout"), checked on the source:
//! the synthesis half does not read input, the library names parameters and
//! leaves command-line flags to the CLI, and the crate map names every module.

use std::path::{Path, PathBuf};

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

fn src() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

/// The library's files (not the CLI's) with their text.
fn library_sources() -> Vec<(PathBuf, String)> {
    let mut files = Vec::new();
    rust_files(&src(), &mut files);
    files
        .into_iter()
        .filter(|p| !p.starts_with(src().join("cli")) && !p.ends_with("main.rs"))
        .map(|p| {
            let text = std::fs::read_to_string(&p).unwrap();
            (p, text)
        })
        .collect()
}

/// The string literals of one line of code (comments left out), roughly: the
/// text between pairs of unescaped double quotes before any `//`.
fn string_literals(line: &str) -> Vec<String> {
    let code = line.trim_start();
    if code.starts_with("//") {
        return Vec::new();
    }
    let mut out = Vec::new();
    let mut current: Option<String> = None;
    let mut chars = code.chars().peekable();
    while let Some(c) = chars.next() {
        match (&mut current, c) {
            (None, '/') if chars.peek() == Some(&'/') => break,
            (None, '"') => current = Some(String::new()),
            (None, _) => {}
            (Some(s), '\\') => {
                s.push('\\');
                if let Some(n) = chars.next() {
                    s.push(n);
                }
            }
            (Some(_), '"') => out.push(current.take().unwrap()),
            (Some(s), c) => s.push(c),
        }
    }
    out
}

#[test]
fn the_string_scanner_finds_literals_and_skips_comments() {
    assert_eq!(
        string_literals(r#"let a = format!("--x {b}", "y\"z"); // "--c""#),
        vec!["--x {b}".to_string(), r#"y\"z"#.to_string()]
    );
    assert!(string_literals(r#"// "--flag""#).is_empty());
}

#[test]
fn nothing_under_synthesis_reads_input() {
    let offenders: Vec<String> = library_sources()
        .into_iter()
        .filter(|(p, _)| p.starts_with(src().join("synthesis")))
        .flat_map(|(p, text)| {
            text.lines()
                .enumerate()
                .filter(|(_, l)| l.contains("crate::input"))
                .map(|(i, l)| format!("{}:{}: {}", p.display(), i + 1, l.trim()))
                .collect::<Vec<_>>()
        })
        .collect();
    assert!(offenders.is_empty(), "{offenders:#?}");
}

#[test]
fn library_strings_name_no_command_line_flag() {
    let flag = |s: &str| {
        s.match_indices("--").any(|(i, _)| {
            let before = s[..i].chars().next_back();
            let after = s[i + 2..].chars().next();
            before.is_none_or(|c| c == ' ' || c == '(' || c == '`')
                && after.is_some_and(|c| c.is_ascii_lowercase())
        })
    };
    let offenders: Vec<String> = library_sources()
        .into_iter()
        .flat_map(|(p, text)| {
            text.lines()
                .enumerate()
                .filter(|(_, l)| string_literals(l).iter().any(|s| flag(s)))
                .map(|(i, l)| format!("{}:{}: {}", p.display(), i + 1, l.trim()))
                .collect::<Vec<_>>()
        })
        .collect();
    assert!(offenders.is_empty(), "{offenders:#?}");
}

#[test]
fn the_crate_map_names_every_module() {
    let lib = std::fs::read_to_string(src().join("lib.rs")).unwrap();
    let docs: String = lib
        .lines()
        .filter(|l| l.starts_with("//!"))
        .collect::<Vec<_>>()
        .join("\n");
    let mut missing = Vec::new();
    let mut check = |path: &str| {
        if !docs.contains(&format!("[`{path}`]")) {
            missing.push(path.to_string());
        }
    };
    for line in lib.lines() {
        let Some(name) = line
            .strip_prefix("pub mod ")
            .and_then(|r| r.strip_suffix(';'))
        else {
            continue;
        };
        check(name);
        // Its public submodules, one level down.
        let dir = src().join(name).join("mod.rs");
        let Ok(text) = std::fs::read_to_string(dir) else {
            continue;
        };
        for sub in text
            .lines()
            .filter_map(|l| l.strip_prefix("pub mod ").and_then(|r| r.strip_suffix(';')))
        {
            check(&format!("{name}::{sub}"));
        }
    }
    assert!(missing.is_empty(), "not in lib.rs's crate map: {missing:?}");
}
