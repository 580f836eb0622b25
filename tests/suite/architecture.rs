//! The layout's rules (docs/design.md, "Layout of the code"), checked on the
//! source: the top modules of the library import each other only down the
//! layers of [`LAYERS`] and never in a circle, the synthesis half does not
//! read input, the library names parameters and leaves command-line flags to
//! the CLI, the crate map names every module, and the CLI's commands do not
//! import each other.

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

/// The library's top modules (a file or a folder under `src/`) by layer:
/// each imports only modules of lower layers, except the shared basics of
/// layer 0, which may use each other (without a circle). Modules of one
/// layer above 0 are independent of each other: input and synthesis share
/// only the model; precompute and scene share only input and the model.
const LAYERS: &[(&str, usize)] = &[
    // Shared basics.
    ("error", 0),
    ("files", 0),
    ("atomic", 0),
    ("progress", 0),
    ("image", 0),
    ("color", 0),
    ("metrics", 0),
    ("vec3", 0),
    ("named", 0),
    // The unit tests' helpers (compiled only for them).
    ("testing", 0),
    // The shared vocabulary: grid, rotation, the model and its files.
    ("model", 1),
    // The two halves' edges.
    ("input", 2),
    ("synthesis", 2),
    // The pipeline, and the built-in ray tracer.
    ("precompute", 3),
    ("scene", 3),
    // What measures and shows the results.
    ("eval", 4),
    ("web", 4),
];

fn layer(module: &str) -> Option<usize> {
    LAYERS.iter().find(|(m, _)| *m == module).map(|&(_, l)| l)
}

/// The top module a library file belongs to: the first part of its path
/// under `src/` (`model/grid.rs` → `model`, `vec3.rs` → `vec3`).
fn top_module(path: &Path) -> String {
    let rel = path.strip_prefix(src()).unwrap();
    let first = rel
        .components()
        .next()
        .unwrap()
        .as_os_str()
        .to_string_lossy();
    first.strip_suffix(".rs").unwrap_or(&first).to_string()
}

/// `lib.rs`, which declares the top modules and belongs to none.
fn is_crate_root(path: &Path) -> bool {
    path == src().join("lib.rs")
}

/// One line of code without its comment and string literals (a `//`
/// inside a string is no comment; a `crate::` inside one no import).
fn code_of(line: &str) -> String {
    let mut out = String::new();
    let mut in_string = false;
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match (in_string, c) {
            (false, '/') if chars.peek() == Some(&'/') => break,
            (false, '"') => in_string = true,
            (false, c) => out.push(c),
            (true, '\\') => {
                chars.next();
            }
            (true, '"') => in_string = false,
            (true, _) => {}
        }
    }
    out
}

fn ident(text: &str) -> &str {
    let end = text
        .find(|c: char| !(c.is_alphanumeric() || c == '_'))
        .unwrap_or(text.len());
    &text[..end]
}

/// The top modules that `text` (a file's source) names through `crate::`
/// paths, with the 1-based line of each: `crate::model::Model`,
/// `use crate::{input::lp, model}` (a group, over several lines too).
/// Comments and strings are left out; `Error` and `Result` (lib.rs's own
/// items) are not modules.
fn crate_imports(text: &str) -> Vec<(usize, String)> {
    let lines: Vec<String> = text.lines().map(code_of).collect();
    let code = lines.join("\n");
    let line_of = |at: usize| code[..at].matches('\n').count() + 1;
    let mut out = Vec::new();
    for (at, _) in code.match_indices("crate::") {
        let before = code[..at].chars().next_back();
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == '$') {
            continue;
        }
        let rest = &code[at + "crate::".len()..];
        if let Some(group) = rest.strip_prefix('{') {
            // The group's items at depth 0: the first name of each.
            let (mut depth, mut start) = (0usize, true);
            for (i, c) in group.char_indices() {
                match c {
                    '{' => depth += 1,
                    '}' if depth == 0 => break,
                    '}' => depth -= 1,
                    ',' if depth == 0 => start = true,
                    c if start && (c.is_alphanumeric() || c == '_') => {
                        start = false;
                        out.push((line_of(at), ident(&group[i..]).to_string()));
                    }
                    _ => {}
                }
            }
        } else {
            out.push((line_of(at), ident(rest).to_string()));
        }
    }
    out.retain(|(_, m)| !m.is_empty() && m.chars().next().unwrap().is_lowercase());
    out
}

/// Imports that do not go down the layers, as `file:line: from → to`;
/// `sources` are (file, text) pairs of the library. A module missing from
/// [`LAYERS`] is an offence too (every module gets a place).
fn layer_offences(sources: &[(PathBuf, String)]) -> Vec<String> {
    let mut out = Vec::new();
    for (path, text) in sources.iter().filter(|(p, _)| !is_crate_root(p)) {
        let from = top_module(path);
        let Some(lf) = layer(&from) else {
            out.push(format!(
                "{}: module {from} has no layer in LAYERS",
                path.display()
            ));
            continue;
        };
        for (line, to) in crate_imports(text) {
            if to == from {
                continue;
            }
            let ok = match layer(&to) {
                Some(lt) => lt < lf || (lt == 0 && lf == 0),
                None => false,
            };
            if !ok {
                out.push(format!("{}:{line}: {from} → {to}", path.display()));
            }
        }
    }
    out
}

/// A circle in the import graph of the top modules, as the modules along
/// it (the first repeated at the end), or `None`.
fn import_circle(sources: &[(PathBuf, String)]) -> Option<Vec<String>> {
    use std::collections::{BTreeMap, BTreeSet};
    let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for (path, text) in sources.iter().filter(|(p, _)| !is_crate_root(p)) {
        let from = top_module(path);
        let targets = graph.entry(from.clone()).or_default();
        for (_, to) in crate_imports(text) {
            if to != from {
                targets.insert(to);
            }
        }
    }
    // Depth-first search; a module met again on the current path closes a
    // circle.
    fn visit(
        m: &str,
        graph: &BTreeMap<String, BTreeSet<String>>,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(i) = path.iter().position(|p| p == m) {
            let mut circle = path[i..].to_vec();
            circle.push(m.to_string());
            return Some(circle);
        }
        if !done.insert(m.to_string()) {
            return None;
        }
        path.push(m.to_string());
        for next in graph.get(m).into_iter().flatten() {
            if let Some(c) = visit(next, graph, path, done) {
                return Some(c);
            }
        }
        path.pop();
        None
    }
    let mut done = BTreeSet::new();
    graph
        .keys()
        .find_map(|m| visit(m, &graph, &mut Vec::new(), &mut done))
}

/// Planted library sources: (file under `src/`, text).
fn planted(files: &[(&str, &str)]) -> Vec<(PathBuf, String)> {
    files
        .iter()
        .map(|(p, t)| (src().join(p), t.to_string()))
        .collect()
}

#[test]
fn the_import_scanner_reads_paths_and_groups_and_skips_comments() {
    let text = "use crate::model::grid::HemisphereGrid;\n\
                // crate::eval is only named here\n\
                /// as here: [`crate::web`]\n\
                let s = \"crate::scene\";\n\
                use crate::{\n    input::lp::{self, LightEntry},\n    Error, progress,\n};\n\
                let v = eigenlight::crate_x + crate::vec3::dot(a, b);";
    let got: Vec<(usize, String)> = crate_imports(text);
    let want = [(1, "model"), (5, "input"), (5, "progress"), (9, "vec3")];
    assert_eq!(
        got,
        want.iter()
            .map(|&(l, m)| (l, m.to_string()))
            .collect::<Vec<_>>()
    );
}

#[test]
fn imports_go_only_down_the_layers() {
    let offences = layer_offences(&library_sources());
    assert!(offences.is_empty(), "{offences:#?}");
}

#[test]
fn an_upward_or_sideways_import_is_an_offence() {
    // The model under synthesis, input beside synthesis, an unknown module,
    // a grouped import; a comment naming eval is no import.
    let sources = planted(&[
        ("model/mod.rs", "use crate::synthesis::relight::Relighter;"),
        (
            "synthesis/rotated.rs",
            "fn f() { crate::input::lp::parse_lp(x) }",
        ),
        (
            "input/lp.rs",
            "use crate::{error::Error, eval::Score};\n// crate::eval",
        ),
        (
            "model/grid.rs",
            "use crate::image::RgbImage; use crate::files::open_input;",
        ),
        ("newthing.rs", "use crate::model::Model;"),
    ]);
    let offences = layer_offences(&sources);
    let named = |what: &str| offences.iter().filter(|o| o.contains(what)).count();
    assert_eq!(named("model → synthesis"), 1, "{offences:#?}");
    assert_eq!(named("synthesis → input"), 1, "{offences:#?}");
    assert_eq!(named("input → eval"), 1, "{offences:#?}");
    assert_eq!(named("no layer"), 1, "{offences:#?}");
    assert_eq!(offences.len(), 4, "{offences:#?}");
}

#[test]
fn no_circle_between_top_modules() {
    assert_eq!(import_circle(&library_sources()), None);
}

#[test]
fn a_planted_circle_is_found() {
    // Two shared basics that use each other: allowed by the layers (both
    // layer 0), caught as a circle.
    let sources = planted(&[
        ("vec3.rs", "use crate::error::quote;"),
        ("error.rs", "fn f() -> crate::vec3::Vec3 { todo!() }"),
        ("model/mod.rs", "use crate::vec3::Vec3;"),
    ]);
    assert!(layer_offences(&sources).is_empty());
    let circle = import_circle(&sources).expect("a circle");
    assert_eq!(circle.first(), circle.last());
    assert_eq!(circle.len(), 3, "{circle:?}");
    // A longer one through three folders.
    let sources = planted(&[
        ("input/a.rs", "use crate::precompute::x;"),
        ("precompute/b.rs", "use crate::eval::y;"),
        ("eval/c.rs", "use crate::input::z;"),
    ]);
    assert_eq!(import_circle(&sources).map(|c| c.len()), Some(4));
    // Without the edge back: none.
    let sources = planted(&[
        ("input/a.rs", "use crate::precompute::x;"),
        ("precompute/b.rs", "use crate::eval::y;"),
    ]);
    assert_eq!(import_circle(&sources), None);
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
