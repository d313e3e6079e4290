//! The contract the code cites is in the repository: every "SPEC §N" or
//! "SPEC §N.M" in the code, tests, tools and docs names a section heading of
//! `docs/SPEC.md` (`## N.` or `### N.M `).

use std::fs;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The section numbers `docs/SPEC.md` has headings for.
fn spec_sections() -> Vec<String> {
    let spec = fs::read_to_string(root().join("docs/SPEC.md")).expect("docs/SPEC.md exists");
    spec.lines()
        .filter_map(|l| {
            let rest = l.strip_prefix("### ").or_else(|| l.strip_prefix("## "))?;
            let num: String = rest
                .chars()
                .take_while(|c| c.is_ascii_digit() || *c == '.')
                .collect();
            let num = num.trim_end_matches('.');
            (!num.is_empty()).then(|| num.to_string())
        })
        .collect()
}

/// Every file under `dir` whose name ends in one of `exts`.
fn files(dir: &Path, exts: &[&str], out: &mut Vec<PathBuf>) {
    let Ok(entries) = fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            files(&p, exts, out);
        } else if exts.iter().any(|x| p.to_string_lossy().ends_with(x)) {
            out.push(p);
        }
    }
}

/// `(file:line, section)` for each "SPEC §…" citation in `text`.
fn citations(name: &str, text: &str) -> Vec<(String, String)> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        for (at, _) in line.match_indices("SPEC §") {
            let num: String = line[at + "SPEC §".len()..]
                .chars()
                .take_while(|c| c.is_ascii_digit() || *c == '.')
                .collect();
            let num = num.trim_end_matches('.');
            if !num.is_empty() {
                out.push((format!("{name}:{}", i + 1), num.to_string()));
            }
        }
    }
    out
}

#[test]
fn every_spec_citation_names_a_section_of_docs_spec() {
    let sections = spec_sections();
    assert!(
        ["1", "1.5", "1.8", "2", "3", "4"]
            .iter()
            .all(|s| sections.iter().any(|h| h == s)),
        "docs/SPEC.md headings: {sections:?}"
    );
    let mut paths = vec![root().join("README.md")];
    for dir in ["src", "tests", "benches", "examples", "tools", "docs"] {
        files(&root().join(dir), &[".rs", ".md", ".py", ".sh"], &mut paths);
    }
    let mut cited = 0;
    let mut missing = Vec::new();
    for p in &paths {
        let text = fs::read_to_string(p).unwrap_or_default();
        let name = p.strip_prefix(root()).unwrap_or(p).display().to_string();
        for (at, num) in citations(&name, &text) {
            cited += 1;
            if !sections.contains(&num) {
                missing.push(format!("{at}: SPEC §{num}"));
            }
        }
    }
    assert!(cited > 20, "only {cited} citations found");
    assert!(
        missing.is_empty(),
        "cited but not in docs/SPEC.md: {missing:?}"
    );
}

#[test]
fn a_citation_of_a_missing_section_is_found() {
    // Written with an escape so that this file does not cite §9.4 itself.
    let c = citations("x.rs", "// as SPEC \u{a7}9.4 says, and SPEC \u{a7}2.");
    assert_eq!(
        c,
        vec![
            ("x.rs:1".to_string(), "9.4".to_string()),
            ("x.rs:1".to_string(), "2".to_string())
        ]
    );
    assert!(!spec_sections().contains(&"9.4".to_string()));
}
