//! bench/README.md and RESULTS.md explain figures by the names the code gives them: every
//! snake_case name or `a::b` path quoted in backticks there must exist, as a whole word, in the
//! repository's code, scripts or config (or name one of its files), so that a renamed or removed
//! figure cannot linger in the docs.

use std::path::{Path, PathBuf};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// Source text of the repository (code, scripts, config), and every file stem.
fn corpus() -> (String, Vec<String>) {
    let mut text = String::new();
    let mut stems = Vec::new();
    let mut dirs = vec![repo()];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).unwrap().flatten() {
            let path = entry.path();
            let name = entry.file_name().to_string_lossy().into_owned();
            if path.is_dir() {
                if !matches!(name.as_str(), "target" | ".git" | "work" | "out" | "node_modules") {
                    dirs.push(path);
                }
                continue;
            }
            if let Some(stem) = path.file_stem() {
                stems.push(stem.to_string_lossy().into_owned());
            }
            if matches!(path.extension().and_then(|e| e.to_str()), Some("rs" | "sh" | "toml" | "py" | "bash")) {
                text.push_str(&std::fs::read_to_string(&path).unwrap_or_default());
                text.push('\n');
            }
        }
    }
    (text, stems)
}

fn is_word_char(c: char) -> bool {
    c.is_ascii_alphanumeric() || c == '_'
}

/// `word` occurs in `text` not as part of a longer identifier.
fn has_word(text: &str, word: &str) -> bool {
    text.match_indices(word).any(|(i, _)| {
        let before = text[..i].chars().next_back().is_none_or(|c| !is_word_char(c));
        let after = text[i + word.len()..].chars().next().is_none_or(|c| !is_word_char(c));
        before && after
    })
}

/// The names quoted in backticks: snake_case identifiers with at least one underscore, and the
/// last segment of `a::b::c` paths.
fn quoted_names(doc: &str) -> Vec<String> {
    let mut names = Vec::new();
    for (i, quoted) in doc.split('`').enumerate() {
        if i % 2 == 0 || quoted.contains('\n') {
            continue;
        }
        for token in quoted.split(|c: char| !(is_word_char(c) || c == ':')) {
            let last = token.rsplit("::").next().unwrap_or("");
            let snake = last.contains('_')
                && last.starts_with(|c: char| c.is_ascii_lowercase())
                && last.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
                && !last.ends_with('_');
            if (snake || token.contains("::")) && !last.is_empty() {
                names.push(last.to_owned());
            }
        }
    }
    names.sort();
    names.dedup();
    names
}

#[test]
fn every_name_the_bench_docs_quote_exists() {
    let (text, stems) = corpus();
    for doc in ["bench/README.md", "bench/RESULTS.md"] {
        let body = std::fs::read_to_string(repo().join(doc)).unwrap();
        let names = quoted_names(&body);
        assert!(names.len() > 20, "{doc}: only {} names found: the scan is broken", names.len());
        let missing: Vec<_> = names.iter().filter(|n| !has_word(&text, n) && !stems.iter().any(|s| s == *n)).collect();
        assert!(missing.is_empty(), "{doc} quotes names the code does not have: {missing:?}");
    }
}
