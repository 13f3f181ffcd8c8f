//! The structure guard: no non-test source file over [`MAX_FILE_LINES`] lines and no function
//! or method over [`MAX_FN_LINES`] lines, in every crate of the workspace.
//!
//! It reads the sources the compiler reads: from each member's crate roots (`src/lib.rs`,
//! `src/main.rs`, `src/bin/*`, `build.rs`) it follows the `mod name;` declarations, and leaves
//! out what only tests compile: modules and items under `#[cfg(test)]` (inline or in their own
//! file), the `tests/`, `benches/` and `examples/` targets, and the system-test crate
//! (`tests/`). A file counts its lines minus those of its `#[cfg(test)]` items; a function
//! counts from its `fn` keyword to its closing brace (doc comments and attributes not
//! included, nested closures and functions included).
//!
//! Run with `cargo test -p ratebench-system-tests --test structure -- --nocapture` to see the
//! figures (the largest files and the longest functions): it is the measuring tool for a
//! split's before and after.

use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use syn::spanned::Spanned;
use syn::visit::Visit;

/// The most lines a file's non-test part may have.
const MAX_FILE_LINES: usize = 900;
/// The most lines a function or method may have.
const MAX_FN_LINES: usize = 120;

/// The offenders known when the guard was added (measured by this test on the commit that added
/// it), which the work of issue 10, running in parallel, is splitting: (file relative to the
/// workspace root, `None` for the file's length or `Some(function)` for one function, named
/// `Type::method` or `function`). An entry that no longer offends is printed as stale: remove
/// it then. Nothing may be added here: a new offender is split before it is merged.
const KNOWN_OFFENDERS: &[(&str, Option<&str>)] = &[];

/// One source file's figures.
#[derive(Debug)]
struct FileFigures {
    /// Relative to the workspace root.
    path: String,
    /// Lines, without those of `#[cfg(test)]` items.
    lines: usize,
    /// (name, lines) of every function and method outside `#[cfg(test)]`.
    functions: Vec<(String, usize)>,
    /// `mod name;` declarations outside `#[cfg(test)]`: (name, `#[path]` if any).
    modules: Vec<(String, Option<String>)>,
}

/// Whether an attribute list holds a `#[cfg(...)]` that needs `test` (`cfg(test)`,
/// `cfg(all(test, ...))`); `cfg(not(test))` and `cfg(any(test, ...))` do not.
fn is_test_only(attrs: &[syn::Attribute]) -> bool {
    attrs.iter().any(|a| {
        if !a.path().is_ident("cfg") {
            return false;
        }
        let Ok(meta) = a.parse_args::<syn::Meta>() else {
            return false;
        };
        needs_test(&meta)
    })
}

fn needs_test(meta: &syn::Meta) -> bool {
    match meta {
        syn::Meta::Path(p) => p.is_ident("test"),
        syn::Meta::List(l) if l.path.is_ident("all") => l
            .parse_args_with(
                syn::punctuated::Punctuated::<syn::Meta, syn::Token![,]>::parse_terminated,
            )
            .is_ok_and(|args| args.iter().any(needs_test)),
        _ => false,
    }
}

/// The lines an item spans, its attributes and doc comments included.
fn span_lines(s: &impl Spanned) -> usize {
    let span = s.span();
    span.end().line + 1 - span.start().line
}

/// The name of an impl block's type: `Foo` for `impl Foo`, `impl<T> Trait for Foo<T>`.
fn self_type_name(ty: &syn::Type) -> String {
    match ty {
        syn::Type::Path(p) => p
            .path
            .segments
            .last()
            .map_or_else(|| "?".to_string(), |s| s.ident.to_string()),
        other => format!("<type at line {}>", other.span().start().line),
    }
}

/// Walks one file's syntax tree, skipping `#[cfg(test)]` items.
#[derive(Default)]
struct Walker {
    /// Lines of `#[cfg(test)]` items at any depth (not nested in one another).
    test_lines: usize,
    functions: Vec<(String, usize)>,
    modules: Vec<(String, Option<String>)>,
    /// The impl or trait being walked, for `Type::method`.
    owner: Option<String>,
    /// The inline modules being walked, for the path of a `mod name;` in one.
    inline_mods: Vec<String>,
}

impl Walker {
    /// Counts and skips a test-only item; returns whether it was one.
    fn skip_test(&mut self, attrs: &[syn::Attribute], item: &impl Spanned) -> bool {
        if is_test_only(attrs) {
            self.test_lines += span_lines(item);
            true
        } else {
            false
        }
    }

    fn function(&mut self, name: &syn::Ident, sig: &syn::Signature, block: &syn::Block) {
        let lines = block.brace_token.span.close().end().line + 1 - sig.fn_token.span.start().line;
        let name = match &self.owner {
            Some(owner) => format!("{owner}::{name}"),
            None => name.to_string(),
        };
        self.functions.push((name, lines));
    }
}

impl<'ast> Visit<'ast> for Walker {
    fn visit_item(&mut self, item: &'ast syn::Item) {
        let attrs: &[syn::Attribute] = match item {
            syn::Item::Const(i) => &i.attrs,
            syn::Item::Enum(i) => &i.attrs,
            syn::Item::ExternCrate(i) => &i.attrs,
            syn::Item::Fn(i) => &i.attrs,
            syn::Item::ForeignMod(i) => &i.attrs,
            syn::Item::Impl(i) => &i.attrs,
            syn::Item::Macro(i) => &i.attrs,
            syn::Item::Mod(i) => &i.attrs,
            syn::Item::Static(i) => &i.attrs,
            syn::Item::Struct(i) => &i.attrs,
            syn::Item::Trait(i) => &i.attrs,
            syn::Item::TraitAlias(i) => &i.attrs,
            syn::Item::Type(i) => &i.attrs,
            syn::Item::Union(i) => &i.attrs,
            syn::Item::Use(i) => &i.attrs,
            _ => &[],
        };
        if !self.skip_test(attrs, item) {
            syn::visit::visit_item(self, item);
        }
    }

    fn visit_item_mod(&mut self, m: &'ast syn::ItemMod) {
        match &m.content {
            None => {
                let path = m.attrs.iter().find_map(|a| {
                    let syn::Meta::NameValue(nv) = &a.meta else {
                        return None;
                    };
                    if !nv.path.is_ident("path") {
                        return None;
                    }
                    match &nv.value {
                        syn::Expr::Lit(syn::ExprLit {
                            lit: syn::Lit::Str(s),
                            ..
                        }) => Some(s.value()),
                        _ => None,
                    }
                });
                let mut name = self.inline_mods.join("/");
                if !name.is_empty() {
                    name.push('/');
                }
                name.push_str(&m.ident.to_string());
                self.modules.push((name, path));
            }
            Some(_) => {
                self.inline_mods.push(m.ident.to_string());
                syn::visit::visit_item_mod(self, m);
                self.inline_mods.pop();
            }
        }
    }

    fn visit_item_fn(&mut self, f: &'ast syn::ItemFn) {
        self.function(&f.sig.ident, &f.sig, &f.block);
        // A function nested in another is counted on its own too, without an owner.
        let owner = self.owner.take();
        syn::visit::visit_item_fn(self, f);
        self.owner = owner;
    }

    fn visit_item_impl(&mut self, i: &'ast syn::ItemImpl) {
        let owner = self.owner.replace(self_type_name(&i.self_ty));
        syn::visit::visit_item_impl(self, i);
        self.owner = owner;
    }

    fn visit_item_trait(&mut self, t: &'ast syn::ItemTrait) {
        let owner = self.owner.replace(t.ident.to_string());
        syn::visit::visit_item_trait(self, t);
        self.owner = owner;
    }

    fn visit_impl_item(&mut self, item: &'ast syn::ImplItem) {
        let attrs: &[syn::Attribute] = match item {
            syn::ImplItem::Const(i) => &i.attrs,
            syn::ImplItem::Fn(i) => &i.attrs,
            syn::ImplItem::Type(i) => &i.attrs,
            syn::ImplItem::Macro(i) => &i.attrs,
            _ => &[],
        };
        if !self.skip_test(attrs, item) {
            syn::visit::visit_impl_item(self, item);
        }
    }

    fn visit_impl_item_fn(&mut self, f: &'ast syn::ImplItemFn) {
        self.function(&f.sig.ident, &f.sig, &f.block);
        let owner = self.owner.take();
        syn::visit::visit_impl_item_fn(self, f);
        self.owner = owner;
    }

    fn visit_trait_item_fn(&mut self, f: &'ast syn::TraitItemFn) {
        if self.skip_test(&f.attrs, f) {
            return;
        }
        if let Some(block) = &f.default {
            self.function(&f.sig.ident, &f.sig, block);
        }
        let owner = self.owner.take();
        syn::visit::visit_trait_item_fn(self, f);
        self.owner = owner;
    }
}

/// Measures one file's text.
fn measure(path: &str, text: &str) -> Result<FileFigures, String> {
    let file = syn::parse_file(text).map_err(|e| {
        format!(
            "{path}:{}:{}: does not parse: {e}",
            e.span().start().line,
            e.span().start().column
        )
    })?;
    let mut w = Walker::default();
    w.visit_file(&file);
    Ok(FileFigures {
        path: path.to_string(),
        lines: text.lines().count().saturating_sub(w.test_lines),
        functions: w.functions,
        modules: w.modules,
    })
}

/// The file a `mod name;` in `file` names: `#[path]` relative to `file`'s folder, else
/// `name.rs` or `name/mod.rs` in the module's folder: `file`'s folder when `file` is a crate
/// root (`is_root`) or a `mod.rs`, `file`'s folder and stem otherwise. `name` may carry the
/// inline modules it is in (`a/b`).
fn module_file(file: &Path, is_root: bool, name: &str, path_attr: Option<&str>) -> Option<PathBuf> {
    let dir = file.parent()?;
    if let Some(p) = path_attr {
        return Some(dir.join(p));
    }
    let stem = file.file_stem()?.to_str()?;
    let base = if is_root || stem == "mod" {
        dir.to_path_buf()
    } else {
        dir.join(stem)
    };
    let flat = base.join(format!("{name}.rs"));
    if flat.is_file() {
        return Some(flat);
    }
    Some(base.join(name).join("mod.rs"))
}

/// The workspace members, from the root `Cargo.toml`.
fn members(root: &Path) -> Result<Vec<PathBuf>, String> {
    let manifest = root.join("Cargo.toml");
    let text = std::fs::read_to_string(&manifest)
        .map_err(|e| format!("reading {}: {e}", manifest.display()))?;
    let t: toml::Table = text
        .parse()
        .map_err(|e| format!("{}: {e}", manifest.display()))?;
    let list = t
        .get("workspace")
        .and_then(|w| w.get("members"))
        .and_then(|m| m.as_array())
        .ok_or_else(|| format!("{}: no workspace.members", manifest.display()))?;
    list.iter()
        .map(|m| {
            m.as_str()
                .map(|s| root.join(s))
                .ok_or_else(|| format!("{}: a member is not a string: {m}", manifest.display()))
        })
        .collect()
}

/// The crate roots of a member: `src/lib.rs`, `src/main.rs`, `src/bin/*.rs`,
/// `src/bin/*/main.rs`, `build.rs` (those that exist).
fn crate_roots(member: &Path) -> Vec<PathBuf> {
    let mut roots: Vec<PathBuf> = ["src/lib.rs", "src/main.rs", "build.rs"]
        .iter()
        .map(|r| member.join(r))
        .filter(|p| p.is_file())
        .collect();
    if let Ok(dir) = std::fs::read_dir(member.join("src/bin")) {
        let mut bins: Vec<PathBuf> = dir
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter_map(|p| {
                if p.extension().is_some_and(|e| e == "rs") {
                    Some(p)
                } else {
                    Some(p.join("main.rs")).filter(|m| m.is_file())
                }
            })
            .collect();
        bins.sort();
        roots.extend(bins);
    }
    roots
}

/// Every non-test source file of the workspace at `root`, measured.
fn measure_workspace(root: &Path) -> Result<Vec<FileFigures>, String> {
    let mut out = Vec::new();
    let mut seen = BTreeSet::new();
    for member in members(root)? {
        // The system-test crate is all tests.
        if member == root.join("tests") {
            continue;
        }
        let mut todo: Vec<(PathBuf, bool)> = crate_roots(&member)
            .into_iter()
            .map(|r| (r, true))
            .collect();
        if todo.is_empty() {
            return Err(format!("{}: no crate root found", member.display()));
        }
        while let Some((file, is_root)) = todo.pop() {
            if !seen.insert(file.clone()) {
                continue;
            }
            let text = std::fs::read_to_string(&file)
                .map_err(|e| format!("reading {}: {e}", file.display()))?;
            let rel = file
                .strip_prefix(root)
                .unwrap_or(&file)
                .display()
                .to_string();
            let figures = measure(&rel, &text)?;
            for (name, path_attr) in &figures.modules {
                let m = module_file(&file, is_root, name, path_attr.as_deref())
                    .ok_or_else(|| format!("{rel}: cannot place `mod {name};`"))?;
                if !m.is_file() {
                    return Err(format!(
                        "{rel}: `mod {name};` names {}, absent",
                        m.display()
                    ));
                }
                todo.push((m, false));
            }
            out.push(figures);
        }
    }
    out.sort_by(|a, b| a.path.cmp(&b.path));
    Ok(out)
}

/// The offenders among `files`: (file, `None` or `Some(function)`, lines, limit).
fn offenders(files: &[FileFigures]) -> Vec<(String, Option<String>, usize, usize)> {
    let mut out = Vec::new();
    for f in files {
        if f.lines > MAX_FILE_LINES {
            out.push((f.path.clone(), None, f.lines, MAX_FILE_LINES));
        }
        for (name, lines) in &f.functions {
            if *lines > MAX_FN_LINES {
                out.push((f.path.clone(), Some(name.clone()), *lines, MAX_FN_LINES));
            }
        }
    }
    out
}

#[test]
fn no_file_or_function_is_too_long() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the tests crate is in the workspace root");
    let files = measure_workspace(root).unwrap_or_else(|e| panic!("{e}"));
    assert!(
        files.len() > 50,
        "only {} source files found: the walk is broken",
        files.len()
    );

    let mut report = String::new();
    let total: usize = files.iter().map(|f| f.lines).sum();
    let n_fns: usize = files.iter().map(|f| f.functions.len()).sum();
    let _ = writeln!(
        report,
        "structure: {} non-test files, {total} lines, {n_fns} functions (limits: file {MAX_FILE_LINES}, function {MAX_FN_LINES} lines)",
        files.len()
    );
    let mut by_size: Vec<&FileFigures> = files.iter().collect();
    by_size.sort_by(|a, b| b.lines.cmp(&a.lines).then(a.path.cmp(&b.path)));
    let _ = writeln!(report, "largest files (non-test lines):");
    for f in by_size.iter().take(10) {
        let _ = writeln!(report, "  {:>5}  {}", f.lines, f.path);
    }
    let mut fns: Vec<(&str, &str, usize)> = files
        .iter()
        .flat_map(|f| {
            f.functions
                .iter()
                .map(|(n, l)| (f.path.as_str(), n.as_str(), *l))
        })
        .collect();
    fns.sort_by(|a, b| b.2.cmp(&a.2).then(a.0.cmp(b.0)).then(a.1.cmp(b.1)));
    let _ = writeln!(report, "longest functions (lines):");
    for (path, name, lines) in fns.iter().take(15) {
        let _ = writeln!(report, "  {lines:>5}  {path}: {name}");
    }

    let found = offenders(&files);
    let known = |path: &str, name: Option<&str>| KNOWN_OFFENDERS.contains(&(path, name));
    let mut new = Vec::new();
    let _ = writeln!(report, "offenders:");
    for (path, name, lines, limit) in &found {
        let what = name
            .as_deref()
            .map_or("the file".to_string(), |n| n.to_string());
        let tag = if known(path, name.as_deref()) {
            "known"
        } else {
            new.push(format!("{path}: {what}: {lines} lines (limit {limit})"));
            "NEW"
        };
        let _ = writeln!(
            report,
            "  {tag:>5}  {path}: {what}: {lines} lines (limit {limit})"
        );
    }
    for (path, name) in KNOWN_OFFENDERS {
        let still = found
            .iter()
            .any(|(p, n, _, _)| p == path && n.as_deref() == *name);
        if !still {
            let _ = writeln!(
                report,
                "  stale  {path}: {}: no longer over its limit, remove it from KNOWN_OFFENDERS",
                name.unwrap_or("the file")
            );
        }
    }
    println!("{report}");
    assert!(
        new.is_empty(),
        "over the limits (split them, do not add them to KNOWN_OFFENDERS):\n  {}",
        new.join("\n  ")
    );
}

#[test]
fn the_measure_leaves_out_test_code_and_names_methods() {
    let long_body = "    let x = 1;\n".repeat(10);
    let text = format!(
        "//! Doc.\n\
         mod a;\n\
         #[cfg(test)]\n\
         mod a_tests;\n\
         /// Doc.\n\
         fn free() {{\n{long_body}}}\n\
         struct S;\n\
         impl S {{\n    \
             fn method(&self) {{\n{long_body}    }}\n    \
             #[cfg(test)]\n    \
             fn helper() {{}}\n\
         }}\n\
         #[cfg(all(test, unix))]\n\
         mod tests {{\n    \
             fn inner() {{\n{long_body}    }}\n\
         }}\n\
         #[cfg(not(test))]\n\
         fn kept() {{}}\n"
    );
    let f = measure("x.rs", &text).expect("parses");
    // 2 + 2 (the test mod decl) + 1 + 12 (free) + 1 + 1 + 12 (method) + 2 (helper) + 1
    // + 5 + 10 (tests mod) + 2 = 51 lines; the test-only items are 2 + 2 + 15 = 19 of them.
    assert_eq!(text.lines().count(), 51);
    assert_eq!(f.lines, 51 - 19);
    assert_eq!(
        f.functions,
        vec![
            ("free".to_string(), 12),
            ("S::method".to_string(), 12),
            ("kept".to_string(), 1),
        ]
    );
    assert_eq!(f.modules, vec![("a".to_string(), None)]);

    let over = FileFigures {
        path: "y.rs".into(),
        lines: MAX_FILE_LINES + 1,
        functions: vec![("f".into(), MAX_FN_LINES), ("g".into(), MAX_FN_LINES + 1)],
        modules: Vec::new(),
    };
    assert_eq!(
        offenders(&[over]),
        vec![
            ("y.rs".to_string(), None, MAX_FILE_LINES + 1, MAX_FILE_LINES),
            (
                "y.rs".to_string(),
                Some("g".to_string()),
                MAX_FN_LINES + 1,
                MAX_FN_LINES
            ),
        ]
    );
}

#[test]
fn module_files_follow_the_compilers_rules() {
    let dir = tempfile::tempdir().expect("a temporary folder");
    let src = dir.path().join("src");
    std::fs::create_dir_all(src.join("outer/nested")).expect("mkdir");
    std::fs::create_dir_all(src.join("dirmod")).expect("mkdir");
    for f in ["lib.rs", "outer.rs", "outer/inner.rs", "dirmod/mod.rs"] {
        std::fs::write(src.join(f), "").expect("write");
    }
    let lib = src.join("lib.rs");
    assert_eq!(
        module_file(&lib, true, "outer", None),
        Some(src.join("outer.rs"))
    );
    assert_eq!(
        module_file(&lib, true, "dirmod", None),
        Some(src.join("dirmod/mod.rs"))
    );
    assert_eq!(
        module_file(&src.join("outer.rs"), false, "inner", None),
        Some(src.join("outer/inner.rs"))
    );
    assert_eq!(
        module_file(&src.join("outer.rs"), false, "nested/deep", None),
        Some(src.join("outer/nested/deep/mod.rs"))
    );
    assert_eq!(
        module_file(&src.join("outer.rs"), false, "x", Some("other.rs")),
        Some(src.join("other.rs"))
    );
}
