//! No two files of a crate import each other, directly or around a loop:
//! reads every `crate::` path in each crate's sources, maps it to the file
//! (module) it names, and fails on a cycle in that graph, naming it.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Module path (`oc::train`) of a source file under `src`.
fn module_of(src: &Path, file: &Path) -> String {
    let rel = file.strip_prefix(src).expect("under src");
    let mut parts: Vec<String> = rel
        .iter()
        .map(|p| p.to_string_lossy().trim_end_matches(".rs").to_string())
        .collect();
    if matches!(
        parts.last().map(String::as_str),
        Some("mod" | "lib" | "main")
    ) {
        parts.pop();
    }
    parts.join("::")
}

fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            sources(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The `crate::` paths in `text`, braces expanded (`crate::a::{b, c::d}`
/// gives `a::b` and `a::c::d`); comments are skipped.
fn crate_paths(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    for line in text.lines() {
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(i) = rest.find("crate::") {
            rest = &rest[i + "crate::".len()..];
            let end = path_end(rest);
            expand("", &rest[..end], &mut out);
            rest = &rest[end..];
        }
    }
    out
}

/// Length of the path at the start of `s` (identifiers, `::` and one
/// balanced brace group).
fn path_end(s: &str) -> usize {
    let mut depth = 0usize;
    for (i, c) in s.char_indices() {
        match c {
            '{' => depth += 1,
            '}' if depth > 0 => {
                depth -= 1;
                if depth == 0 {
                    return i + 1;
                }
            }
            c if depth > 0 || c.is_alphanumeric() || c == '_' || c == ':' => {}
            _ => return i,
        }
    }
    s.len()
}

fn expand(prefix: &str, path: &str, out: &mut Vec<String>) {
    match path.find('{') {
        None => out.push(format!("{prefix}{}", path.trim().trim_end_matches("::"))),
        Some(i) => {
            let head = format!("{prefix}{}", &path[..i]);
            let inner = &path[i + 1..path.rfind('}').unwrap_or(path.len())];
            let mut depth = 0;
            let mut start = 0;
            for (j, c) in inner.char_indices() {
                match c {
                    '{' => depth += 1,
                    '}' => depth -= 1,
                    ',' if depth == 0 => {
                        expand(&head, inner[start..j].trim(), out);
                        start = j + 1;
                    }
                    _ => {}
                }
            }
            if !inner[start..].trim().is_empty() {
                expand(&head, inner[start..].trim(), out);
            }
        }
    }
}

/// The longest module of `modules` that `path` starts with.
fn target<'a>(path: &str, modules: &'a BTreeSet<String>) -> Option<&'a String> {
    let segs: Vec<&str> = path.split("::").filter(|s| !s.is_empty()).collect();
    (1..=segs.len())
        .rev()
        .map(|n| segs[..n].join("::"))
        .find_map(|m| modules.get(&m))
}

/// A cycle in `graph`, if there is one.
fn cycle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        n: &String,
        g: &BTreeMap<String, BTreeSet<String>>,
        state: &mut BTreeMap<String, u8>,
        stack: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        state.insert(n.clone(), 1);
        stack.push(n.clone());
        for m in g.get(n).into_iter().flatten() {
            match state.get(m).copied().unwrap_or(0) {
                1 => {
                    let at = stack.iter().position(|s| s == m).unwrap_or(0);
                    let mut c = stack[at..].to_vec();
                    c.push(m.clone());
                    return Some(c);
                }
                0 => {
                    if let Some(c) = visit(m, g, state, stack) {
                        return Some(c);
                    }
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(n.clone(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for n in graph.keys() {
        if state.get(n).copied().unwrap_or(0) == 0 {
            if let Some(c) = visit(n, graph, &mut state, &mut Vec::new()) {
                return Some(c);
            }
        }
    }
    None
}

fn crate_graph(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let mut files = Vec::new();
    sources(src, &mut files);
    let modules: BTreeSet<String> = files.iter().map(|f| module_of(src, f)).collect();
    let mut graph = BTreeMap::new();
    for f in &files {
        let from = module_of(src, f);
        let text = std::fs::read_to_string(f).expect("source");
        let to: BTreeSet<String> = crate_paths(&text)
            .iter()
            .filter_map(|p| target(p, &modules))
            // The crate root only gathers re-exports; items defined in it
            // are leaves.
            .filter(|m| !m.is_empty() && **m != from)
            .cloned()
            .collect();
        graph.insert(from, to);
    }
    graph
}

#[test]
fn the_parser_reads_nested_uses() {
    let p = crate_paths(
        "use crate::oc::{act::{self, LOOK}, net::Net}; // crate::x\nlet a = crate::fmm::solve(x);",
    );
    assert_eq!(
        p,
        vec![
            "oc::act::self",
            "oc::act::LOOK",
            "oc::net::Net",
            "fmm::solve"
        ]
    );
    let mods: BTreeSet<String> = ["oc", "oc::act", "fmm"].map(String::from).into();
    assert_eq!(
        target("oc::act::self", &mods).map(String::as_str),
        Some("oc::act")
    );
    let g: BTreeMap<String, BTreeSet<String>> = [
        ("a".to_string(), ["b".to_string()].into()),
        ("b".to_string(), ["a".to_string()].into()),
    ]
    .into();
    assert_eq!(cycle(&g), Some(vec!["a".into(), "b".into(), "a".into()]));
}

#[test]
fn no_crate_has_an_import_cycle_between_its_files() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut srcs: Vec<PathBuf> = std::fs::read_dir(root.join("crates"))
        .expect("crates/")
        .flatten()
        .map(|e| e.path().join("src"))
        .collect();
    srcs.push(root.join("xtask/src"));
    srcs.sort();
    let mut bad = Vec::new();
    for src in &srcs {
        let g = crate_graph(src);
        assert!(!g.is_empty(), "{}: no sources found", src.display());
        if let Some(c) = cycle(&g) {
            bad.push(format!("{}: {}", src.display(), c.join(" -> ")));
        }
    }
    assert!(bad.is_empty(), "import cycles:\n{}", bad.join("\n"));
}
