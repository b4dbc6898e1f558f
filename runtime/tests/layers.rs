//! The layering `runtime/src/lib.rs` states, checked: data flows one way, from the file layer up to the
//! policy layer, so no file of runtime/src imports from a layer above its own, and no files import each
//! other in a circle (within a layer too).
//!
//! The graph is built from paths in the source (`use` trees and inline `crate::`/`super::`/`self::`
//! paths, comments and strings stripped), each resolved to the file that defines the name: a path to a
//! re-export (`pub use`) is followed to where the name is defined, so `crate::policy::PolicyKind` counts
//! as an import of the file that declares `PolicyKind`. `mod x;` declarations are not imports.
//! `cargo test -p nina-runtime --test layers -- --nocapture` prints the whole graph.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The layers, lowest first: a file may import only from its own layer or the ones before it. The first
/// segment of a module path names its layer.
const LAYERS: &[(&str, &[&str])] = &[
    (
        "foundations: errors, the config, small linear algebra",
        &["error", "config", "linalg"],
    ),
    (
        "the file layer: names, tensors, safetensors files, the policy kind",
        &["io"],
    ),
    (
        "the model: layers, the walk, the encoder, a NinaModel from a file and back",
        &["model"],
    ),
    ("the burn definitions of the same model", &["flow"]),
    ("executors: CPU, fused WGSL, burn", &["exec"]),
    (
        "the FLOWER and MSE baselines: their models and runners",
        &["baseline"],
    ),
    ("model cards", &["card"]),
    ("the policy layer, the front door", &["policy"]),
    ("the crate root's re-exports", &["crate"]),
];

fn layer_of(module: &str) -> usize {
    let top = module.split("::").nth(1).unwrap_or("crate");
    LAYERS
        .iter()
        .position(|(_, mods)| mods.contains(&top))
        .unwrap_or_else(|| {
            panic!("module `{module}` is in no layer: add `{top}` to LAYERS in runtime/tests/layers.rs")
        })
}

/// Source text with comments, string and char literals blanked (newlines kept, so offsets still count
/// lines).
fn code_only(src: &str) -> String {
    let b: Vec<char> = src.chars().collect();
    let mut out = String::with_capacity(src.len());
    let mut i = 0;
    let blank = |c: char| if c == '\n' { '\n' } else { ' ' };
    while i < b.len() {
        let c = b[i];
        let next = b.get(i + 1).copied();
        if c == '/' && next == Some('/') {
            while i < b.len() && b[i] != '\n' {
                out.push(' ');
                i += 1;
            }
        } else if c == '/' && next == Some('*') {
            let mut depth = 0;
            while i < b.len() {
                if b[i] == '/' && b.get(i + 1) == Some(&'*') {
                    depth += 1;
                    out.push_str("  ");
                    i += 2;
                } else if b[i] == '*' && b.get(i + 1) == Some(&'/') {
                    depth -= 1;
                    out.push_str("  ");
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    out.push(blank(b[i]));
                    i += 1;
                }
            }
        } else if c == 'r'
            && (next == Some('"') || next == Some('#'))
            && !b
                .get(i.wrapping_sub(1))
                .is_some_and(|p| p.is_alphanumeric() || *p == '_')
        {
            // A raw string: r"..." or r#"..."#.
            let mut j = i + 1;
            let mut hashes = 0;
            while b.get(j) == Some(&'#') {
                hashes += 1;
                j += 1;
            }
            if b.get(j) != Some(&'"') {
                out.push(c);
                i += 1;
                continue;
            }
            j += 1;
            loop {
                if j >= b.len() {
                    break;
                }
                if b[j] == '"' && (0..hashes).all(|k| b.get(j + 1 + k) == Some(&'#')) {
                    j += 1 + hashes;
                    break;
                }
                j += 1;
            }
            for &ch in &b[i..j.min(b.len())] {
                out.push(blank(ch));
            }
            i = j;
        } else if c == '"' {
            out.push(' ');
            i += 1;
            while i < b.len() && b[i] != '"' {
                if b[i] == '\\' {
                    out.push(' ');
                    i += 1;
                }
                if i < b.len() {
                    out.push(blank(b[i]));
                    i += 1;
                }
            }
            out.push(' ');
            i += 1;
        } else if c == '\'' && (b.get(i + 2) == Some(&'\'') || next == Some('\\')) {
            // A char literal ('x' or '\n', '\u{..}'); a lifetime ('a) is left as it is.
            out.push(' ');
            i += 1;
            while i < b.len() && b[i] != '\'' {
                if b[i] == '\\' {
                    out.push(' ');
                    i += 1;
                }
                out.push(' ');
                i += 1;
            }
            out.push(' ');
            i += 1;
        } else {
            out.push(c);
            i += 1;
        }
    }
    out
}

/// Code without its `#[cfg(test)] mod ... { }` blocks: unit tests may reach anywhere, and their
/// `super::` names the file's module, not its parent.
fn without_tests(code: &str) -> String {
    let mut out = code.to_string();
    while let Some(at) = out.find("#[cfg(test)]") {
        let rest = &out[at..];
        let Some(open) = rest.find('{') else { break };
        if !rest[..open].contains("mod ") {
            out.replace_range(at..at + "#[cfg(test)]".len(), "");
            continue;
        }
        let mut depth = 0;
        let mut end = rest.len();
        for (k, c) in rest[open..].char_indices() {
            match c {
                '{' => depth += 1,
                '}' => {
                    depth -= 1;
                    if depth == 0 {
                        end = open + k + 1;
                        break;
                    }
                }
                _ => {}
            }
        }
        out.replace_range(at..at + end, "");
    }
    out
}

/// A module: its path (`crate::exec::cpu`), file, and whether it is a directory module (mod.rs).
struct Module {
    file: PathBuf,
    code: String,
}

fn modules(src: &Path) -> BTreeMap<String, Module> {
    fn walk(dir: &Path, prefix: &str, out: &mut BTreeMap<String, Module>) {
        let mut entries: Vec<_> = std::fs::read_dir(dir).unwrap().flatten().collect();
        entries.sort_by_key(|e| e.path());
        for e in entries {
            let p = e.path();
            let stem = p.file_stem().unwrap().to_string_lossy().to_string();
            if p.is_dir() {
                walk(&p, &format!("{prefix}::{stem}"), out);
            } else if p.extension().is_some_and(|x| x == "rs") {
                let name = match stem.as_str() {
                    "mod" => prefix.to_string(),
                    "lib" | "main" if prefix == "crate" => "crate".to_string(),
                    _ => format!("{prefix}::{stem}"),
                };
                let code = without_tests(&code_only(&std::fs::read_to_string(&p).unwrap()));
                out.insert(name, Module { file: p, code });
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(src, "crate", &mut out);
    out
}

/// How often `name` stands as a whole word in `code`.
fn words(code: &str, name: &str) -> usize {
    code.match_indices(name)
        .filter(|(at, _)| {
            let before = code[..*at].chars().next_back();
            let after = code[at + name.len()..].chars().next();
            !before.is_some_and(is_ident) && !after.is_some_and(is_ident)
        })
        .count()
}

fn is_ident(c: char) -> bool {
    c.is_alphanumeric() || c == '_'
}

/// The paths of one use tree starting at `s[i..]`, expanded (`a::{b, c::d}` -> `a::b`, `a::c::d`), and
/// where the tree ends.
fn use_tree(s: &[char], mut i: usize, prefix: &str, out: &mut Vec<String>) -> usize {
    let skip_ws = |i: &mut usize| {
        while *i < s.len() && s[*i].is_whitespace() {
            *i += 1;
        }
    };
    let mut path = prefix.to_string();
    loop {
        skip_ws(&mut i);
        if i < s.len() && s[i] == '{' {
            i += 1;
            loop {
                skip_ws(&mut i);
                if i < s.len() && s[i] == '}' {
                    return i + 1;
                }
                i = use_tree(s, i, &path, out);
                skip_ws(&mut i);
                if i < s.len() && s[i] == ',' {
                    i += 1;
                }
                if i >= s.len() {
                    return i;
                }
            }
        }
        if i < s.len() && s[i] == '*' {
            out.push(format!("{path}::*"));
            return i + 1;
        }
        let start = i;
        while i < s.len() && is_ident(s[i]) {
            i += 1;
        }
        if start == i {
            if !path.is_empty() {
                out.push(path);
            }
            return i;
        }
        let seg: String = s[start..i].iter().collect();
        path = if path.is_empty() {
            seg
        } else {
            format!("{path}::{seg}")
        };
        skip_ws(&mut i);
        if s.get(i) == Some(&':') && s.get(i + 1) == Some(&':') {
            i += 2;
            continue;
        }
        // `as alias` ends the path; the alias is not a path.
        out.push(path);
        if s.get(i) == Some(&'a')
            && s.get(i + 1) == Some(&'s')
            && s.get(i + 2).is_some_and(|c| c.is_whitespace())
        {
            i += 2;
            skip_ws(&mut i);
            while i < s.len() && is_ident(s[i]) {
                i += 1;
            }
        }
        return i;
    }
}

/// Every path a module's code names: `use` trees (with the `pub` ones marked, as re-exports) and inline
/// `crate::`, `super::`, `self::` paths.
struct Named {
    uses: Vec<(String, bool)>,
    inline: Vec<String>,
}

/// How many inline `mod x { }` blocks enclose offset `i` of `s` (their `super::` names the file's module
/// before it names the file's parent).
fn inline_depth(s: &[char], i: usize) -> usize {
    let text: String = s[..i].iter().collect();
    let mut stack: Vec<usize> = Vec::new(); // brace depth at which each inline module opened
    let mut depth = 0usize;
    let mut last_mod = usize::MAX; // offset of the last `mod NAME` not yet followed by `;` or `{`
    let chars: Vec<char> = text.chars().collect();
    let mut k = 0;
    while k < chars.len() {
        let c = chars[k];
        if c == 'm'
            && chars.get(k + 1) == Some(&'o')
            && chars.get(k + 2) == Some(&'d')
            && chars.get(k + 3).is_some_and(|c| c.is_whitespace())
            && (k == 0 || !is_ident(chars[k - 1]))
        {
            last_mod = k;
        } else if c == ';' {
            last_mod = usize::MAX;
        } else if c == '{' {
            depth += 1;
            if last_mod != usize::MAX {
                stack.push(depth);
                last_mod = usize::MAX;
            }
        } else if c == '}' {
            if stack.last() == Some(&depth) {
                stack.pop();
            }
            depth = depth.saturating_sub(1);
        }
        k += 1;
    }
    stack.len()
}

fn named(code: &str) -> Named {
    let s: Vec<char> = code.chars().collect();
    let mut uses = Vec::new();
    let mut inline = Vec::new();
    let word_at = |i: usize, w: &str| {
        let wc: Vec<char> = w.chars().collect();
        s.len() >= i + wc.len()
            && s[i..i + wc.len()] == wc[..]
            && (i == 0 || !is_ident(s[i - 1]))
            && !s.get(i + wc.len()).is_some_and(|c| is_ident(*c))
    };
    let mut i = 0;
    while i < s.len() {
        if word_at(i, "use") {
            // Is it `pub use` / `pub(crate) use`? Look back over whitespace and a `pub(...)`.
            let before: String = s[i.saturating_sub(20)..i].iter().collect();
            let public = before.trim_end().ends_with("pub") || before.trim_end().ends_with(')');
            let mut paths = Vec::new();
            let d = inline_depth(&s, i);
            i = use_tree(&s, i + 3, "", &mut paths);
            uses.extend(paths.into_iter().map(|p| (unwind(p, d), public)));
            continue;
        }
        for root in ["crate", "super", "self"] {
            if word_at(i, root) && s.get(i + root.len()) == Some(&':') {
                let mut paths = Vec::new();
                let d = inline_depth(&s, i);
                let end = use_tree(&s, i, "", &mut paths);
                inline.extend(paths.into_iter().map(|p| unwind(p, d)));
                i = end.max(i + 1) - 1;
                break;
            }
        }
        i += 1;
    }
    Named { uses, inline }
}

/// A path written `depth` inline modules deep, as the file's module would write it: its first `depth`
/// `super::`s only leave the inline modules (a path that does not start with `super` names a local
/// or outside name and is left as it is).
fn unwind(path: String, depth: usize) -> String {
    let mut p = path.as_str();
    for _ in 0..depth {
        match p.strip_prefix("super::") {
            Some(rest) => p = rest,
            None => return path,
        }
    }
    if depth > 0 && !p.starts_with("super::") && !p.starts_with("crate::") {
        return format!("self::{p}");
    }
    p.to_string()
}

/// Inline paths that start with the name of one of `module`'s child modules (`trans::TransStep::new`
/// inside exec/cpu/mod.rs), as `self::` paths.
fn child_paths(module: &str, code: &str, mods: &BTreeMap<String, Module>) -> Vec<String> {
    let s: Vec<char> = code.chars().collect();
    let children: Vec<&str> = mods
        .keys()
        .filter_map(|k| k.strip_prefix(module)?.strip_prefix("::"))
        .filter(|rest| !rest.contains("::"))
        .collect();
    let mut out = Vec::new();
    for child in children {
        let c: Vec<char> = format!("{child}::").chars().collect();
        let mut i = 0;
        while i + c.len() <= s.len() {
            let starts =
                s[i..i + c.len()] == c[..] && (i == 0 || !(is_ident(s[i - 1]) || s[i - 1] == ':'));
            // A `use child::...` is read with the use trees (a `pub use` is a facade, not an import).
            let after_use = {
                let before: String = s[i.saturating_sub(8)..i].iter().collect();
                before.trim_end().ends_with("use")
            };
            if starts && !after_use && inline_depth(&s, i) == 0 {
                let mut paths = Vec::new();
                let end = use_tree(&s, i, "", &mut paths);
                out.extend(paths.into_iter().map(|p| format!("self::{p}")));
                i = end.max(i + 1);
            } else {
                i += 1;
            }
        }
    }
    out
}

/// `path` (as written in module `from`) made absolute, or None for an outside crate.
fn absolute(path: &str, from: &str, mods: &BTreeMap<String, Module>) -> Option<String> {
    let mut segs: Vec<&str> = path.split("::").collect();
    let mut base: Vec<&str> = from.split("::").collect();
    match segs[0] {
        "crate" => {
            base = vec!["crate"];
            segs.remove(0);
        }
        "self" => {
            segs.remove(0);
        }
        "super" => {
            while segs.first() == Some(&"super") {
                segs.remove(0);
                base.pop();
            }
        }
        first => {
            // A child module of `from` named without `self::` (2018 uniform paths); anything else is
            // an outside crate or a local name.
            if !mods.contains_key(&format!("{from}::{first}")) {
                return None;
            }
        }
    }
    base.extend(segs);
    Some(base.join("::"))
}

/// The module that defines what an absolute path names, following re-exports.
fn defining(
    path: &str,
    mods: &BTreeMap<String, Module>,
    reexports: &BTreeMap<String, Vec<(String, String)>>,
    depth: usize,
) -> Option<String> {
    let segs: Vec<&str> = path.split("::").collect();
    let mut k = segs.len();
    while k > 0 && !mods.contains_key(&segs[..k].join("::")) {
        k -= 1;
    }
    if k == 0 {
        return None;
    }
    let module = segs[..k].join("::");
    if k < segs.len() && depth < 8 {
        let name = segs[k];
        if let Some(list) = reexports.get(&module) {
            for (alias, target) in list {
                if alias == name {
                    let rest = segs[k + 1..]
                        .iter()
                        .map(|s| format!("::{s}"))
                        .collect::<String>();
                    return defining(&format!("{target}{rest}"), mods, reexports, depth + 1)
                        .or(Some(module));
                }
            }
        }
    }
    Some(module)
}

fn graph() -> (BTreeMap<String, Module>, BTreeMap<String, BTreeSet<String>>) {
    graph_of(&Path::new(env!("CARGO_MANIFEST_DIR")).join("src"))
}

fn graph_of(src: &Path) -> (BTreeMap<String, Module>, BTreeMap<String, BTreeSet<String>>) {
    let mods = modules(src);
    let all: BTreeMap<String, Named> = mods
        .iter()
        .map(|(m, x)| {
            let mut n = named(&x.code);
            n.inline.extend(child_paths(m, &x.code, &mods));
            (m.clone(), n)
        })
        .collect();
    // Re-exports: module -> (name, absolute target).
    let mut reexports: BTreeMap<String, Vec<(String, String)>> = BTreeMap::new();
    for (m, n) in &all {
        for (p, public) in &n.uses {
            if !*public || p.ends_with("::*") {
                continue;
            }
            if let Some(abs) = absolute(p, m, &mods) {
                let name = abs.rsplit("::").next().unwrap().to_string();
                reexports.entry(m.clone()).or_default().push((name, abs));
            }
        }
    }
    // `#[macro_export] macro_rules! name` is named `crate::name`, but defined where it is written.
    for (m, x) in &mods {
        let mut rest = x.code.as_str();
        while let Some(at) = rest.find("#[macro_export]") {
            rest = &rest[at + 15..];
            if let Some(def) = rest.trim_start().strip_prefix("macro_rules!") {
                let name: String = def
                    .trim_start()
                    .chars()
                    .take_while(|c| is_ident(*c))
                    .collect();
                reexports
                    .entry("crate".to_string())
                    .or_default()
                    .push((name.clone(), format!("{m}::{name}")));
            }
        }
    }
    let mut edges: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for (m, n) in &all {
        let set = edges.entry(m.clone()).or_default();
        // A `pub use` is a facade, not a dependency: every path through it is resolved to the file that
        // defines the name (above), so a parent re-exporting its children's names imports nothing;
        // unless the file's own code uses the name too, which makes it an import like any other.
        let code = &mods[m].code;
        let uses_itself = |p: &str| {
            let name = p.rsplit("::").next().unwrap_or("");
            !name.is_empty() && name != "*" && words(code, name) > 1
        };
        let private = n
            .uses
            .iter()
            .filter(|(p, public)| !public || uses_itself(p))
            .map(|(p, _)| p.clone());
        let paths = private.chain(n.inline.iter().cloned());
        for p in paths {
            let p = p.trim_end_matches("::*");
            if let Some(abs) = absolute(p, m, &mods) {
                if let Some(target) = defining(&abs, &mods, &reexports, 0) {
                    // A module naming its own child (or a child's item) through a path is an import;
                    // naming itself is not.
                    if &target != m {
                        set.insert(target);
                    }
                }
            }
        }
    }
    (mods, edges)
}

/// The circles of the graph: its strongly connected components of more than one module (Tarjan).
fn circles(edges: &BTreeMap<String, BTreeSet<String>>) -> Vec<Vec<String>> {
    struct T<'a> {
        edges: &'a BTreeMap<String, BTreeSet<String>>,
        index: BTreeMap<&'a str, usize>,
        low: BTreeMap<&'a str, usize>,
        stack: Vec<&'a str>,
        on: BTreeSet<&'a str>,
        out: Vec<Vec<String>>,
    }
    fn visit<'a>(t: &mut T<'a>, v: &'a str) {
        let i = t.index.len();
        t.index.insert(v, i);
        t.low.insert(v, i);
        t.stack.push(v);
        t.on.insert(v);
        for w in t.edges.get(v).into_iter().flatten() {
            let w = w.as_str();
            if !t.index.contains_key(w) {
                visit(t, w);
                let lw = t.low[w];
                let lv = t.low.get_mut(v).unwrap();
                *lv = (*lv).min(lw);
            } else if t.on.contains(w) {
                let iw = t.index[w];
                let lv = t.low.get_mut(v).unwrap();
                *lv = (*lv).min(iw);
            }
        }
        if t.low[v] == t.index[v] {
            let mut comp = Vec::new();
            loop {
                let w = t.stack.pop().unwrap();
                t.on.remove(w);
                comp.push(w.to_string());
                if w == v {
                    break;
                }
            }
            if comp.len() > 1 {
                comp.sort();
                t.out.push(comp);
            }
        }
    }
    let mut t = T {
        edges,
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: vec![],
        on: BTreeSet::new(),
        out: vec![],
    };
    for v in edges.keys() {
        if !t.index.contains_key(v.as_str()) {
            visit(&mut t, v);
        }
    }
    t.out
}

#[test]
fn runtime_imports_flow_one_way() {
    let (mods, edges) = graph();
    assert!(
        mods.len() > 30,
        "found only {} modules under runtime/src",
        mods.len()
    );
    let mut upward = Vec::new();
    for (from, tos) in &edges {
        println!(
            "{from} -> {}",
            tos.iter().cloned().collect::<Vec<_>>().join(", ")
        );
        for to in tos {
            if to != "crate" && layer_of(to) > layer_of(from) {
                upward.push(format!(
                    "{} imports {to} ({}), a layer above its own ({})",
                    mods[from]
                        .file
                        .strip_prefix(env!("CARGO_MANIFEST_DIR"))
                        .unwrap()
                        .display(),
                    LAYERS[layer_of(to)].0,
                    LAYERS[layer_of(from)].0
                ));
            }
        }
    }
    let found = circles(&edges);
    let n_edges: usize = edges.values().map(|s| s.len()).sum();
    println!(
        "{} modules, {n_edges} imports, {} circles, {} upward imports",
        mods.len(),
        found.len(),
        upward.len()
    );
    let circles_text: Vec<String> = found.iter().map(|c| c.join(" <-> ")).collect();
    assert!(
        upward.is_empty() && found.is_empty(),
        "runtime/src does not flow one way:\n  upward imports:\n    {}\n  circles:\n    {}",
        upward.join("\n    "),
        circles_text.join("\n    ")
    );
}

#[test]
fn no_crate_imports_in_a_circle() {
    // The other crates have no stated layering, but no two of their files import each other either
    // (bench.rs and plot.rs did).
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut found = Vec::new();
    for krate in ["native/src", "web/src", "python/src", "train/src"] {
        let (mods, edges) = graph_of(&root.join(krate));
        assert!(!mods.is_empty(), "no modules under {krate}");
        found.extend(
            circles(&edges)
                .into_iter()
                .map(|c| format!("{krate}: {}", c.join(" <-> "))),
        );
    }
    assert!(
        found.is_empty(),
        "import circles:\n  {}",
        found.join("\n  ")
    );
}

#[test]
fn the_checker_sees_imports_through_re_exports_and_use_trees() {
    // The parts the check rests on, on text whose answer is known: a use tree with groups, an inline path,
    // a re-export, and a path in a string or comment that must not count.
    let n = named(&code_only(
        "use crate::{a::b, c::{d, e as f}};\nfn g() { crate::h::i(); let s = \"crate::j\"; } // crate::k\n\
         pub use self::m::N;\nmod inner { use super::Q; fn f() { super::super::R(); } }",
    ));
    let uses: Vec<&str> = n.uses.iter().map(|(p, _)| p.as_str()).collect();
    assert_eq!(
        uses,
        [
            "crate::a::b",
            "crate::c::d",
            "crate::c::e",
            "self::m::N",
            "self::Q"
        ]
    );
    assert_eq!(
        n.uses.iter().map(|(_, p)| *p).collect::<Vec<_>>(),
        [false, false, false, true, false]
    );
    assert_eq!(n.inline, ["crate::h::i", "super::R"]);
    let mut edges = BTreeMap::new();
    edges.insert("a".to_string(), BTreeSet::from(["b".to_string()]));
    edges.insert("b".to_string(), BTreeSet::from(["c".to_string()]));
    edges.insert(
        "c".to_string(),
        BTreeSet::from(["a".to_string(), "d".to_string()]),
    );
    edges.insert("d".to_string(), BTreeSet::new());
    assert_eq!(
        circles(&edges),
        [vec!["a".to_string(), "b".to_string(), "c".to_string()]]
    );
}
