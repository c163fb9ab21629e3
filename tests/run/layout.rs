//! The shape of the source tree (docs/testing.md, "layout"): no import cycle between the
//! modules of either crate, no file over 800 lines, no function over 120 lines outside the
//! per-ISA microkernels. Read from the source text, so a change that breaks one fails here.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const MAX_FILE_LINES: usize = 800;
const MAX_FN_LINES: usize = 120;
/// The per-ISA microkernels: long straight-line intrinsics by design.
const MICROKERNELS: [&str; 4] = ["avx2.rs", "avx512.rs", "neon.rs", "portable.rs"];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The module a file defines, as path segments from the crate root (`lib.rs`/`main.rs`: none).
fn module_of(src: &Path, file: &Path) -> Vec<String> {
    let rel = file.strip_prefix(src).unwrap().with_extension("");
    let mut parts: Vec<String> = rel
        .iter()
        .map(|s| s.to_string_lossy().into_owned())
        .collect();
    if parts.last().is_some_and(|l| l == "mod") {
        parts.pop();
    }
    if parts == ["lib"] || parts == ["main"] {
        parts.clear();
    }
    parts
}

/// The text without `//` comments and string literals, which name paths without using them.
fn code_of(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for line in text.lines() {
        let mut in_str = false;
        let mut prev = ' ';
        let mut chars = line.chars().peekable();
        while let Some(c) = chars.next() {
            if in_str {
                if c == '"' && prev != '\\' {
                    in_str = false;
                }
                prev = if prev == '\\' && c == '\\' { ' ' } else { c };
                continue;
            }
            if c == '/' && chars.peek() == Some(&'/') {
                break;
            }
            if c == '"' {
                in_str = true;
                prev = ' ';
                out.push_str("\"\"");
                continue;
            }
            out.push(c);
        }
        out.push('\n');
    }
    // Brace characters in char literals are not blocks.
    out.replace("'{'", "' '").replace("'}'", "' '")
}

/// Byte ranges of inline `mod name { … }` blocks (a `super::` inside one first leaves it).
fn inline_mods(code: &str) -> Vec<(usize, usize)> {
    let b = code.as_bytes();
    let mut spans = Vec::new();
    let mut i = 0;
    while let Some(k) = code[i..].find("mod ") {
        let start = i + k;
        i = start + 4;
        if start > 0 && (b[start - 1].is_ascii_alphanumeric() || b[start - 1] == b'_') {
            continue;
        }
        let rest = &code[i..];
        let name_len = rest
            .find(|c: char| !(c.is_alphanumeric() || c == '_'))
            .unwrap_or(0);
        let after = rest[name_len..].trim_start();
        if name_len == 0 || !after.starts_with('{') {
            continue;
        }
        let open = i + name_len + (rest[name_len..].len() - after.len());
        let mut depth = 0;
        let mut end = open;
        for (j, &c) in b.iter().enumerate().skip(open) {
            match c {
                b'{' => depth += 1,
                b'}' => {
                    depth -= 1;
                    if depth == 0 {
                        end = j;
                        break;
                    }
                }
                _ => {}
            }
        }
        spans.push((start, end));
    }
    spans
}

/// Every `crate::a::b`, `super::a`, `self::a` path in the code (grouped `{x, y}` expanded one
/// level), resolved against the file's module, with where it starts.
fn paths_in(code: &str, module: &[String]) -> Vec<Vec<String>> {
    let spans = inline_mods(code);
    let ident = |c: char| c.is_alphanumeric() || c == '_';
    let mut out = Vec::new();
    for head in ["crate", "super", "self"] {
        let mut from = 0;
        while let Some(k) = code[from..].find(head) {
            let at = from + k;
            from = at + head.len();
            let before = code[..at].chars().next_back();
            if before.is_some_and(|c| ident(c) || c == ':' || c == '$')
                || !code[from..].starts_with("::")
            {
                continue;
            }
            // The path's segments, then an optional `{…}` group.
            let mut segs: Vec<String> = Vec::new();
            let mut rest = &code[from..];
            while let Some(r) = rest.strip_prefix("::") {
                let n = r.find(|c: char| !ident(c)).unwrap_or(r.len());
                if n == 0 {
                    break;
                }
                segs.push(r[..n].to_string());
                rest = &r[n..];
            }
            let mut group: Vec<Vec<String>> = vec![vec![]];
            if let Some(g) = rest.strip_prefix("::{") {
                let inner = &g[..g.find('}').unwrap_or(0)];
                group = inner
                    .split(',')
                    .map(|item| {
                        let item = item.split(" as ").next().unwrap().trim();
                        item.split("::")
                            .map(str::trim)
                            .filter(|s| {
                                !s.is_empty() && *s != "self" && *s != "*" && !s.starts_with('{')
                            })
                            .map(str::to_string)
                            .collect()
                    })
                    .collect();
            }
            let inline = spans.iter().filter(|(a, b)| *a < at && at < *b).count();
            let mut base: Vec<String> = match head {
                "crate" => vec![],
                _ => module.to_vec(),
            };
            if head == "super" {
                // `super` in an inline module first leaves it; in the file itself it is the parent.
                if inline == 0 {
                    base.pop();
                }
                let mut levels = inline.saturating_sub(1);
                while segs.first().is_some_and(|s| s == "super") {
                    segs.remove(0);
                    if levels > 0 {
                        levels -= 1;
                    } else {
                        base.pop();
                    }
                }
            }
            for g in group {
                let mut p = base.clone();
                p.extend(segs.iter().cloned());
                p.extend(g);
                out.push(p);
            }
        }
    }
    out
}

/// The module graph of one crate's source folder: module → the modules it names.
fn graph(src: &Path) -> BTreeMap<Vec<String>, BTreeSet<Vec<String>>> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let modules: BTreeMap<Vec<String>, PathBuf> = files
        .iter()
        .filter(|f| !f.strip_prefix(src).unwrap().starts_with("bin"))
        .map(|f| (module_of(src, f), f.clone()))
        .collect();
    let resolve = |p: &[String]| -> Option<Vec<String>> {
        (0..=p.len())
            .rev()
            .map(|n| p[..n].to_vec())
            .find(|m| modules.contains_key(m))
    };
    let mut edges = BTreeMap::new();
    for (m, f) in &modules {
        let code = code_of(&std::fs::read_to_string(f).unwrap());
        let mut to: BTreeSet<Vec<String>> = paths_in(&code, m)
            .iter()
            .filter_map(|p| resolve(p))
            .filter(|t| t != m)
            .collect();
        // A parent naming its child (`pub use child::X`, `child::f()`), not declaring it.
        for child in modules
            .keys()
            .filter(|k| k.len() == m.len() + 1 && k.starts_with(m))
        {
            let name = child.last().unwrap();
            let uses = code.match_indices(&format!("{name}::")).any(|(i, _)| {
                let before = code[..i].chars().next_back();
                !before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':')
            });
            if uses {
                to.insert(child.clone());
            }
        }
        edges.insert(m.clone(), to);
    }
    edges
}

/// A cycle of the graph, if it has one (depth-first search).
fn find_cycle(g: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>) -> Option<Vec<String>> {
    fn visit(
        v: &Vec<String>,
        g: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>,
        state: &mut BTreeMap<Vec<String>, u8>,
        stack: &mut Vec<Vec<String>>,
    ) -> Option<Vec<String>> {
        state.insert(v.clone(), 1);
        stack.push(v.clone());
        for w in &g[v] {
            match state.get(w).copied().unwrap_or(0) {
                0 => {
                    if let Some(c) = visit(w, g, state, stack) {
                        return Some(c);
                    }
                }
                1 => {
                    let i = stack.iter().position(|s| s == w).unwrap();
                    let mut c: Vec<String> = stack[i..].iter().map(|m| name(m)).collect();
                    c.push(name(w));
                    return Some(c);
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(v.clone(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for v in g.keys() {
        if state.get(v).copied().unwrap_or(0) == 0 {
            if let Some(c) = visit(v, g, &mut state, &mut Vec::new()) {
                return Some(c);
            }
        }
    }
    None
}

fn name(m: &[String]) -> String {
    if m.is_empty() {
        "crate".into()
    } else {
        m.join("::")
    }
}

#[test]
fn no_module_imports_one_that_imports_it_back() {
    for src in [root().join("src"), root().join("kernels/src")] {
        let g = graph(&src);
        assert!(
            g.len() > 10,
            "{}: read only {} modules",
            src.display(),
            g.len()
        );
        if let Some(c) = find_cycle(&g) {
            panic!("{}: import cycle {}", src.display(), c.join(" -> "));
        }
    }
}

#[test]
fn the_checker_sees_a_cycle_and_a_parent_naming_its_child() {
    let dir = std::env::temp_dir().join(format!("lieposenet-layout-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("a")).unwrap();
    std::fs::write(dir.join("lib.rs"), "mod a;\nmod b;\n").unwrap();
    std::fs::write(
        dir.join("a/mod.rs"),
        "mod c;\npub use c::C;\npub struct A;\n",
    )
    .unwrap();
    // a::c uses a's own item through its parent: a -> a::c -> a.
    std::fs::write(dir.join("a/c.rs"), "use super::A;\npub struct C(A);\n").unwrap();
    std::fs::write(dir.join("b.rs"), "// crate::a::A in a comment is no use\n").unwrap();
    let c = find_cycle(&graph(&dir)).expect("the cycle a -> a::c -> a");
    assert!(
        c.contains(&"a".to_string()) && c.contains(&"a::c".to_string()),
        "{c:?}"
    );
    std::fs::write(dir.join("a/c.rs"), "pub struct C;\n").unwrap();
    assert_eq!(find_cycle(&graph(&dir)), None);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Lengths of the `fn` bodies of a file: (name, first line, lines).
fn functions(text: &str) -> Vec<(String, usize, usize)> {
    let code = code_of(text);
    let lines: Vec<&str> = code.lines().collect();
    let mut out = Vec::new();
    for (i, l) in lines.iter().enumerate() {
        let t = l.trim_start();
        let Some(at) = t.find("fn ") else { continue };
        let head = &t[..at];
        let is_fn = head.split_whitespace().all(|w| {
            [
                "pub",
                "pub(crate)",
                "pub(super)",
                "const",
                "unsafe",
                "async",
                "extern",
                "\"\"",
            ]
            .contains(&w)
        });
        if !is_fn {
            continue;
        }
        let name: String = t[at + 3..]
            .chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect();
        let (mut depth, mut started) = (0i32, false);
        for (j, l2) in lines.iter().enumerate().skip(i) {
            for c in l2.chars() {
                match c {
                    '{' => {
                        depth += 1;
                        started = true;
                    }
                    '}' => depth -= 1,
                    _ => {}
                }
            }
            if !started && l2.contains(';') {
                break;
            }
            if started && depth == 0 {
                out.push((name.clone(), i + 1, j - i + 1));
                break;
            }
        }
    }
    out
}

#[test]
fn no_file_over_800_lines_and_no_function_over_120() {
    let mut files = Vec::new();
    rust_files(&root().join("src"), &mut files);
    rust_files(&root().join("kernels/src"), &mut files);
    assert!(files.len() > 50, "read only {} files", files.len());
    let mut bad = Vec::new();
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        let n = text.lines().count();
        if n > MAX_FILE_LINES {
            bad.push(format!("{}: {n} lines", f.display()));
        }
        let micro = f.parent().is_some_and(|p| p.ends_with("micro"))
            && MICROKERNELS.iter().any(|m| f.ends_with(m));
        if micro {
            continue;
        }
        for (name, line, len) in functions(&text) {
            if len > MAX_FN_LINES {
                bad.push(format!("{}:{line}: fn {name} has {len} lines", f.display()));
            }
        }
    }
    assert!(bad.is_empty(), "{}", bad.join("\n"));
}

#[test]
fn the_length_check_measures_a_function() {
    let f = functions("fn short() {\n    let x = 1;\n}\n\nfn body_less();\n");
    assert_eq!(f, vec![("short".to_string(), 1, 3)]);
}
