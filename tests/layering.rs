//! The layering of DEVELOPERS.md, enforced: every `crate::` path in `src/**/*.rs` (library code,
//! not `#[cfg(test)]` code) names a module of a lower layer than the file's own top-level
//! module, and no two files of one module import each other in a cycle.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The layers, bottom up (DEVELOPERS.md, "Layers"). A module may import its own module and
/// modules of lower layers only: nothing of its own layer (sideways) or above (upward).
const LAYERS: &[&[&str]] = &[
    &["error"],
    &["linalg", "arkit", "files"],
    &["rig", "optim"],
    &["io", "expressions"],
    &["tracker", "synth", "metrics", "retarget", "fit"],
    &["implicit", "calibrate"],
    &["finetune", "track", "paper"],
    &["experiment"],
    &["demo", "report"],
    &["cli"],
];

/// Items of the crate root (`lib.rs`) that are re-exports of a layer's items.
const ROOT_ALIASES: &[(&str, &str)] = &[("Error", "error"), ("Result", "error")];

fn layer_of(module: &str) -> Option<usize> {
    let module = ROOT_ALIASES
        .iter()
        .find(|(a, _)| *a == module)
        .map_or(module, |(_, m)| m);
    LAYERS.iter().position(|l| l.contains(&module))
}

/// The source with comments, string and character literals blanked (newlines kept, so line
/// numbers stay), and `#[cfg(test)]` items blanked too.
fn code_only(src: &str) -> String {
    let c: Vec<char> = src.chars().collect();
    let mut out: Vec<char> = Vec::with_capacity(c.len());
    let blank = |ch: char| if ch == '\n' { '\n' } else { ' ' };
    let mut i = 0;
    while i < c.len() {
        let next = c.get(i + 1).copied();
        if c[i] == '/' && next == Some('/') {
            while i < c.len() && c[i] != '\n' {
                out.push(' ');
                i += 1;
            }
        } else if c[i] == '/' && next == Some('*') {
            let mut depth = 0;
            while i < c.len() {
                if c[i] == '/' && c.get(i + 1) == Some(&'*') {
                    depth += 1;
                    out.extend([' ', ' ']);
                    i += 2;
                } else if c[i] == '*' && c.get(i + 1) == Some(&'/') {
                    depth -= 1;
                    out.extend([' ', ' ']);
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    out.push(blank(c[i]));
                    i += 1;
                }
            }
        } else if c[i] == 'r'
            && (next == Some('"') || next == Some('#'))
            && !(i > 0 && (c[i - 1].is_alphanumeric() || c[i - 1] == '_'))
        {
            // raw string r"…" / r#"…"#
            let mut j = i + 1;
            let mut hashes = 0;
            while c.get(j) == Some(&'#') {
                hashes += 1;
                j += 1;
            }
            if c.get(j) != Some(&'"') {
                out.push(c[i]);
                i += 1;
                continue;
            }
            j += 1;
            while j < c.len() {
                if c[j] == '"' && (0..hashes).all(|h| c.get(j + 1 + h) == Some(&'#')) {
                    j += 1 + hashes;
                    break;
                }
                j += 1;
            }
            out.extend(c[i..j.min(c.len())].iter().map(|&ch| blank(ch)));
            i = j;
        } else if c[i] == '"' {
            out.push(' ');
            i += 1;
            while i < c.len() && c[i] != '"' {
                if c[i] == '\\' {
                    out.push(' ');
                    i += 1;
                }
                if i < c.len() {
                    out.push(blank(c[i]));
                    i += 1;
                }
            }
            out.push(' ');
            i += 1;
        } else if c[i] == '\'' {
            // a char literal ('x', '\n', '\u{..}') or a lifetime ('a)
            let end = if next == Some('\\') {
                (i + 2..c.len()).find(|&j| c[j] == '\'')
            } else if c.get(i + 2) == Some(&'\'') {
                Some(i + 2)
            } else {
                None
            };
            match end {
                Some(e) => {
                    out.extend(std::iter::repeat_n(' ', e + 1 - i));
                    i = e + 1;
                }
                None => {
                    out.push('\'');
                    i += 1;
                }
            }
        } else {
            out.push(c[i]);
            i += 1;
        }
    }
    // #[cfg(test)] items: up to the end of their first `{…}` block or their `;`
    let mut s: Vec<char> = out;
    let pat: Vec<char> = "#[cfg(test)]".chars().collect();
    let mut k = 0;
    while k + pat.len() <= s.len() {
        if s[k..k + pat.len()] != pat[..] {
            k += 1;
            continue;
        }
        let mut j = k;
        let mut depth = 0usize;
        while j < s.len() {
            match s[j] {
                '{' => depth += 1,
                '}' => {
                    depth = depth.saturating_sub(1);
                    if depth == 0 {
                        break;
                    }
                }
                ';' if depth == 0 => break,
                _ => {}
            }
            j += 1;
        }
        let stop = (j + 1).min(s.len());
        for ch in &mut s[k..stop] {
            if *ch != '\n' {
                *ch = ' ';
            }
        }
        k = stop;
    }
    s.into_iter().collect()
}

/// Every `crate::` path of `code` (already [`code_only`]): (line, path segments). A group
/// `crate::{a, b::{c, d}}` gives one path per item.
fn crate_paths(code: &str) -> Vec<(usize, Vec<String>)> {
    let c: Vec<char> = code.chars().collect();
    let mut found = Vec::new();
    let pat: Vec<char> = "crate::".chars().collect();
    let mut i = 0;
    while i + pat.len() <= c.len() {
        let starts = c[i..i + pat.len()] == pat[..]
            && !(i > 0 && (c[i - 1].is_alphanumeric() || c[i - 1] == '_' || c[i - 1] == '$'));
        if !starts {
            i += 1;
            continue;
        }
        let line = 1 + c[..i].iter().filter(|&&ch| ch == '\n').count();
        let (paths, end) = parse_tree(&c, i + pat.len(), vec!["crate".into()]);
        for p in paths {
            found.push((line, p));
        }
        i = end.max(i + pat.len());
    }
    found
}

/// Parses a use tree at `i` under `prefix`: `a::b`, `a::{b, c::d}`, `*`.
fn parse_tree(c: &[char], mut i: usize, prefix: Vec<String>) -> (Vec<Vec<String>>, usize) {
    let skip_ws = |mut i: usize| {
        while i < c.len() && c[i].is_whitespace() {
            i += 1;
        }
        i
    };
    i = skip_ws(i);
    if c.get(i) == Some(&'{') {
        let mut out = Vec::new();
        i += 1;
        loop {
            i = skip_ws(i);
            match c.get(i) {
                None => return (out, i),
                Some('}') => return (out, i + 1),
                Some(',') => i += 1,
                _ => {
                    let (mut p, j) = parse_tree(c, i, prefix.clone());
                    out.append(&mut p);
                    i = if j > i { j } else { i + 1 };
                }
            }
        }
    }
    let start = i;
    while i < c.len() && (c[i].is_alphanumeric() || c[i] == '_' || c[i] == '*') {
        i += 1;
    }
    if i == start {
        return (vec![prefix], i);
    }
    let mut path = prefix;
    path.push(c[start..i].iter().collect());
    let j = skip_ws(i);
    if c.get(j) == Some(&':') && c.get(j + 1) == Some(&':') {
        return parse_tree(c, j + 2, path);
    }
    (vec![path], i)
}

/// The module path of a file under `src/` (`io/obj.rs` → [io, obj], `io/gltf/mod.rs` →
/// [io, gltf]).
fn module_path(rel: &Path) -> Vec<String> {
    let mut parts: Vec<String> = rel
        .iter()
        .map(|p| p.to_string_lossy().into_owned())
        .collect();
    let last = parts.pop().unwrap();
    let stem = last.trim_end_matches(".rs");
    if stem != "mod" && stem != "lib" {
        parts.push(stem.to_string());
    }
    parts
}

/// Upward or sideways imports of one file: "file:line: `a` (layer i) imports `b` (layer j)".
fn violations(rel: &Path, src: &str) -> Vec<String> {
    let me = module_path(rel);
    let Some(top) = me.first() else {
        return Vec::new();
    };
    let Some(mine) = layer_of(top) else {
        return vec![format!(
            "{}: module `{top}` is in no layer of tests/layering.rs (add it there and to \
             DEVELOPERS.md)",
            rel.display()
        )];
    };
    let code = code_only(src);
    // `super::…` paths that climb to the crate root (`super::x` in `src/a.rs` or
    // `src/a/mod.rs`, `super::super::x` in `src/a/b.rs`) name a top-level module too
    let supers = code
        .replace("crate::", "krate::")
        .replace("super::", "crate::");
    let climbed = crate_paths(&supers).into_iter().filter_map(|(line, p)| {
        let k = p.iter().take_while(|s| *s == "crate").count();
        (k >= me.len()).then(|| {
            let mut abs = vec!["crate".to_string()];
            abs.extend(p[k..].iter().cloned());
            (line, abs)
        })
    });
    let mut out = Vec::new();
    for (line, path) in crate_paths(&code).into_iter().chain(climbed) {
        let Some(target) = path.get(1) else { continue };
        if target == top || target == "*" {
            continue;
        }
        match layer_of(target) {
            Some(l) if l < mine => {}
            l => out.push(format!(
                "src/{}:{line}: `{top}` (layer {mine}) imports `crate::{}` ({}): a module may \
                 import only modules of lower layers",
                rel.display(),
                path[1..].join("::"),
                match l {
                    Some(l) if l == mine => format!("layer {l}, the same layer"),
                    Some(l) => format!("layer {l}, above"),
                    None => "in no layer".into(),
                }
            )),
        }
    }
    out
}

/// Every library file under `src/` (not the binaries: `main.rs`, `bin/`), relative to `src/`.
fn library_files(src: &Path) -> Vec<PathBuf> {
    fn walk(dir: &Path, base: &Path, out: &mut Vec<PathBuf>) {
        let mut entries: Vec<_> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        entries.sort();
        for p in entries {
            let rel = p.strip_prefix(base).unwrap().to_path_buf();
            if p.is_dir() {
                if rel != Path::new("bin") {
                    walk(&p, base, out);
                }
            } else if p.extension().is_some_and(|e| e == "rs") && rel != Path::new("main.rs") {
                out.push(rel);
            }
        }
    }
    let mut out = Vec::new();
    walk(src, src, &mut out);
    out
}

/// Files that are test modules (`#[cfg(test)] mod x;`), relative to `src/`.
fn test_files(src: &Path, files: &[PathBuf]) -> BTreeSet<PathBuf> {
    let mut out = BTreeSet::new();
    for rel in files {
        let text = std::fs::read_to_string(src.join(rel)).unwrap();
        let dir = match rel.file_name().unwrap().to_str().unwrap() {
            "mod.rs" | "lib.rs" => rel.parent().unwrap().to_path_buf(),
            f => rel.parent().unwrap().join(f.trim_end_matches(".rs")),
        };
        let lines: Vec<&str> = text.lines().map(str::trim).collect();
        for w in lines.windows(2) {
            if w[0] == "#[cfg(test)]" {
                if let Some(name) = w[1].strip_prefix("mod ").and_then(|r| r.strip_suffix(';')) {
                    out.insert(dir.join(format!("{name}.rs")));
                    out.insert(dir.join(name).join("mod.rs"));
                }
            }
        }
    }
    out
}

/// Cycles between the files of one module (leaf files, not `mod.rs`): `a.rs` uses `b.rs` and
/// `b.rs` uses `a.rs`, directly or through other leaf files.
fn file_cycles(files: &[(PathBuf, String)]) -> Vec<String> {
    let paths: Vec<Vec<String>> = files.iter().map(|(r, _)| module_path(r)).collect();
    let leaf: Vec<bool> = files
        .iter()
        .map(|(r, _)| !matches!(r.file_name().unwrap().to_str(), Some("mod.rs" | "lib.rs")))
        .collect();
    let mut edges: BTreeMap<usize, BTreeSet<usize>> = BTreeMap::new();
    for (a, (_, src)) in files.iter().enumerate() {
        if !leaf[a] {
            continue;
        }
        let code = code_only(src);
        let mut used: Vec<Vec<String>> = crate_paths(&code)
            .into_iter()
            .map(|(_, p)| p[1..].to_vec())
            .collect();
        // `super::x` from a leaf file names a sibling (the `crate::` paths masked first)
        let supers = code
            .replace("crate::", "krate::")
            .replace("super::", "crate::");
        for (_, p) in crate_paths(&supers) {
            let mut abs = paths[a][..paths[a].len() - 1].to_vec();
            abs.extend(p[1..].iter().cloned());
            used.push(abs);
        }
        for u in used {
            for (b, pb) in paths.iter().enumerate() {
                if b != a && leaf[b] && u.starts_with(pb) {
                    edges.entry(a).or_default().insert(b);
                }
            }
        }
    }
    let reach = |from: usize| {
        let mut seen = BTreeSet::new();
        let mut stack = vec![from];
        while let Some(x) = stack.pop() {
            for &y in edges.get(&x).into_iter().flatten() {
                if seen.insert(y) {
                    stack.push(y);
                }
            }
        }
        seen
    };
    let mut out = Vec::new();
    for (a, bs) in &edges {
        for &b in bs {
            if a < &b && reach(b).contains(a) {
                out.push(format!(
                    "import cycle: src/{} and src/{} import each other",
                    files[*a].0.display(),
                    files[b].0.display()
                ));
            }
        }
    }
    out
}

#[test]
fn no_module_imports_a_higher_layer() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let files = library_files(&src);
    assert!(
        files.len() > 50,
        "too few files under src/: {}",
        files.len()
    );
    let tests = test_files(&src, &files);
    let mut bad = Vec::new();
    let mut lib = Vec::new();
    for rel in &files {
        if tests.contains(rel) {
            continue;
        }
        let text = std::fs::read_to_string(src.join(rel)).unwrap();
        bad.extend(violations(rel, &text));
        lib.push((rel.clone(), text));
    }
    bad.extend(file_cycles(&lib));
    assert!(bad.is_empty(), "layering violations:\n{}", bad.join("\n"));
}

#[test]
fn every_layer_module_exists() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    for m in LAYERS.iter().flat_map(|l| l.iter()) {
        assert!(
            src.join(format!("{m}.rs")).is_file() || src.join(m).join("mod.rs").is_file(),
            "layer module `{m}` has no src/{m}.rs or src/{m}/mod.rs"
        );
    }
}

#[test]
fn the_scanner_finds_what_it_must() {
    let src = r##"
//! docs: crate::cli is only named here
use crate::error::{Error, Result};
use crate::{linalg, io::{npy, obj::Mesh}};
fn f<'a>(x: &'a str) -> char {
    let s = "crate::cli in a string";
    let r = r#"crate::cli in a raw string"#;
    let q = '"';
    /* crate::cli in a /* nested */ block comment */
    crate::tracker::filter(x);
    'x'
}
#[cfg(test)]
mod tests {
    use crate::cli::run;
}
"##;
    let paths: Vec<(usize, String)> = crate_paths(&code_only(src))
        .into_iter()
        .map(|(l, p)| (l, p.join("::")))
        .collect();
    assert_eq!(
        paths,
        [
            (3, "crate::error::Error".to_string()),
            (3, "crate::error::Result".to_string()),
            (4, "crate::linalg".to_string()),
            (4, "crate::io::npy".to_string()),
            (4, "crate::io::obj::Mesh".to_string()),
            (10, "crate::tracker::filter".to_string()),
        ]
    );
    // rig (layer 2) must not import io (layer 3) nor optim (its own layer); linalg is fine
    let bad = violations(Path::new("rig/pca.rs"), src);
    assert_eq!(bad.len(), 3, "{bad:#?}");
    assert!(bad[0].starts_with("src/rig/pca.rs:4: `rig` (layer 2) imports `crate::io::npy`"));
    assert!(bad[2].starts_with("src/rig/pca.rs:10:"), "{}", bad[2]);
    let sideways = violations(
        Path::new("rig/x.rs"),
        "fn g() { crate::optim::minimize(); }",
    );
    assert!(sideways[0].contains("the same layer"), "{sideways:?}");
    // `super::` up to the crate root: from rig/mod.rs, and super::super from rig/x.rs
    let up = violations(
        Path::new("rig/mod.rs"),
        "use super::io::npy;\nuse super::linalg;",
    );
    assert_eq!(up.len(), 1, "{up:?}");
    assert!(up[0].starts_with("src/rig/mod.rs:1: `rig` (layer 2) imports `crate::io::npy`"));
    let up2 = violations(Path::new("rig/x.rs"), "use super::super::tracker::Tracker;");
    assert_eq!(up2.len(), 1, "{up2:?}");
    assert!(violations(Path::new("rig/x.rs"), "use super::Rig;").is_empty());
    assert!(violations(Path::new("cli/rig.rs"), src).is_empty());
    assert!(violations(Path::new("newmod.rs"), "")[0].contains("in no layer"));
    // a cycle between two files of one module, through `crate::` and `super::`
    let cyc = file_cycles(&[
        ("io/obj.rs".into(), "use crate::io::sequence::read;".into()),
        ("io/sequence.rs".into(), "use super::obj::Mesh;".into()),
        ("io/npy.rs".into(), "use super::obj::Mesh;".into()),
    ]);
    assert_eq!(cyc.len(), 1, "{cyc:?}");
    assert!(cyc[0].contains("src/io/obj.rs") && cyc[0].contains("src/io/sequence.rs"));
    // `crate::synth` from cli/rig.rs is the synth module, not the sibling cli/synth.rs
    let none = file_cycles(&[
        ("cli/rig.rs".into(), "use crate::synth::joint::X;".into()),
        ("cli/synth.rs".into(), "use super::rig::Y;".into()),
    ]);
    assert!(none.is_empty(), "{none:?}");
}
