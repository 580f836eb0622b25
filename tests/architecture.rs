//! The layout's rules (docs/design.md, "Code layout"), checked on the source:
//! the synthesis half does not read input, the library names parameters and
//! leaves command-line flags to the CLI, the crate map names every module,
//! and the CLI's commands do not import each other.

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

/// The CLI's shared modules (src/cli/NAME.rs), which every command may
/// import; every other module of src/cli/ (a file, with the folder of its
/// parts) is one command's, and imports no other command's.
const CLI_SHARED: [&str; 4] = ["mod", "args", "common", "progress"];

/// The modules of src/cli/ by name, the shared ones left out.
fn cli_commands() -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(src().join("cli"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter_map(|p| {
            let name = p.file_stem()?.to_str()?.to_string();
            (p.is_dir() || p.extension().is_some_and(|e| e == "rs")).then_some(name)
        })
        .filter(|n| !CLI_SHARED.contains(&n.as_str()))
        .collect();
    names.sort();
    names.dedup();
    names
}

/// The modules of src/cli/ that the code `text` (comments left out) of a
/// file `depth` folders below src/cli/ names: `crate::cli::NAME`, and
/// `super::NAME` from src/cli/ itself or `super::super::NAME` from a
/// command's folder, with `{a, b}` groups opened.
fn cli_modules_named(text: &str, depth: usize) -> Vec<String> {
    let up = "super::".repeat(depth + 1);
    let mut out = Vec::new();
    for line in text.lines() {
        let code = line.split("//").next().unwrap_or_default();
        for prefix in ["crate::cli::", up.as_str()] {
            for (i, _) in code.match_indices(prefix) {
                // `super::super::x` from src/cli/ is no `super::` name.
                let before = &code[..i];
                if prefix.starts_with("super") && before.ends_with("super::") {
                    continue;
                }
                let rest = &code[i + prefix.len()..];
                let names = match rest.strip_prefix('{') {
                    Some(group) => group.split('}').next().unwrap_or_default().to_string(),
                    None => rest.to_string(),
                };
                for name in names.split(',') {
                    let name: String = name
                        .trim()
                        .chars()
                        .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                        .collect();
                    if !name.is_empty() && name != "super" {
                        out.push(name);
                    }
                }
            }
        }
    }
    out
}

/// Each import of another command's module by the CLI file `file`
/// (relative to src/cli/) with code `text`, as `file: name`. A command's
/// own parts (its folder) may import it; the shared modules import no
/// command, except mod.rs, which declares and dispatches them.
fn cross_command_imports(file: &Path, text: &str, commands: &[String]) -> Vec<String> {
    let parts: Vec<String> = file
        .iter()
        .map(|c| c.to_string_lossy().trim_end_matches(".rs").to_string())
        .collect();
    let own = parts[0].as_str();
    if own == "mod" {
        return Vec::new();
    }
    cli_modules_named(text, parts.len() - 1)
        .into_iter()
        .filter(|name| name != own && commands.contains(name))
        .map(|name| format!("{}: {name}", file.display()))
        .collect()
}

#[test]
fn the_command_import_scanner_finds_planted_imports() {
    let commands: Vec<String> = ["compress", "demo", "relight", "render_olat", "sky"]
        .map(String::from)
        .to_vec();
    let planted = "use super::relight::LightArgs;\n\
                   use super::args::count;\n\
                   let run = crate::cli::demo::run; // super::compress in a comment\n\
                   use super::{common, render_olat::render};\n\
                   use super::sky::SkyArgs;";
    assert_eq!(
        cross_command_imports(Path::new("sky.rs"), planted, &commands),
        ["sky.rs: relight", "sky.rs: demo", "sky.rs: render_olat"]
    );
    // A command's part imports its command, not another one.
    let part =
        "use super::Args;\nuse super::super::compress::X;\nuse super::super::progress::Bars;";
    assert_eq!(
        cross_command_imports(Path::new("relight/bench.rs"), part, &commands),
        ["relight/bench.rs: compress"]
    );
    assert!(cross_command_imports(Path::new("mod.rs"), planted, &commands).is_empty());
    assert_eq!(
        cross_command_imports(Path::new("args.rs"), planted, &commands),
        [
            "args.rs: relight",
            "args.rs: demo",
            "args.rs: render_olat",
            "args.rs: sky"
        ]
    );
}

#[test]
fn cli_commands_do_not_import_each_other() {
    let commands = cli_commands();
    assert!(commands.contains(&"relight".to_string()), "{commands:?}");
    let mut files = Vec::new();
    rust_files(&src().join("cli"), &mut files);
    let offenders: Vec<String> = files
        .iter()
        .flat_map(|p| {
            let text = std::fs::read_to_string(p).unwrap();
            let file = p.strip_prefix(src().join("cli")).unwrap();
            cross_command_imports(file, &text, &commands)
        })
        .collect();
    assert!(
        offenders.is_empty(),
        "commands import each other (move what they share to {CLI_SHARED:?}): {offenders:#?}"
    );
}
