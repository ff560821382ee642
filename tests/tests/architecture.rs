//! docs/ARCHITECTURE.md walks the tree: every source file of every crate
//! is named in its crate's section (by its path under `src/`, or by the
//! folder it sits in, as in `tasks/`), so that a new file cannot land
//! without its line there; and every identifier it names in backticks
//! (`ArchiveWriter`, `validate()`, `sampler::SamplerConfig`) is a word of
//! the workspace's Rust sources, so that a rename cannot leave it stale.

use std::path::{Path, PathBuf};

const CRATES: &[&str] = &[
    "core", "client", "policy", "tb", "server", "study", "bench", "cli", "actors", "learner",
    "python", "tests", "fuzz",
];

fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            sources(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The crate's section: from its `## \`crate/\`` heading to the next `## `.
fn section<'a>(doc: &'a str, krate: &str) -> &'a str {
    let head = format!("\n## `{krate}/`");
    let start = doc
        .find(&head)
        .unwrap_or_else(|| panic!("docs/ARCHITECTURE.md has no section `## `{krate}/``"));
    let rest = &doc[start + head.len()..];
    &rest[..rest.find("\n## ").unwrap_or(rest.len())]
}

/// Every `code span` of a text.
fn spans(text: &str) -> Vec<&str> {
    text.split('`').skip(1).step_by(2).collect()
}

#[test]
fn every_source_file_is_in_the_architecture_walk() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let doc = std::fs::read_to_string(root.join("docs/ARCHITECTURE.md")).unwrap();
    let mut missing = Vec::new();
    for krate in CRATES {
        let named = spans(section(&doc, krate));
        let src = root.join(krate).join("src");
        let mut files = Vec::new();
        sources(&src, &mut files);
        assert!(!files.is_empty(), "{} has no sources", src.display());
        for f in files {
            let rel = f.strip_prefix(&src).unwrap().to_string_lossy().into_owned();
            let folder = rel.rsplit_once('/').map(|(d, _)| format!("{d}/"));
            let listed = named.iter().any(|s| {
                // A row may name several files: `sac.rs`, `d4pg.rs`, ...
                *s == rel || *s == format!("src/{rel}") || folder.as_deref() == Some(*s)
            });
            if !listed {
                missing.push(format!("{krate}/src/{rel}"));
            }
        }
    }
    assert!(
        missing.is_empty(),
        "docs/ARCHITECTURE.md does not name these files in their crate's section: {missing:?}"
    );
}

#[test]
fn the_walk_finds_a_missing_file() {
    // The check itself: a section without a file's name fails it.
    let doc = "intro\n## `a/` (crate)\n| `x.rs` | x |\n| `tasks/` | all |\n## `b/`\n| `y.rs` |";
    let a = spans(section(doc, "a"));
    assert!(a.contains(&"x.rs") && a.contains(&"tasks/") && !a.contains(&"y.rs"));
}

/// Whether a code span reads as a Rust identifier or path (`Name`,
/// `a::b::C`, `name()`): the spans the identifier check holds to the code.
fn identifier_path(span: &str) -> Option<Vec<&str>> {
    let path = span.strip_suffix("()").unwrap_or(span);
    let segments: Vec<&str> = path.split("::").collect();
    let word = |w: &str| {
        w.chars().next().is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
            && w.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
    };
    segments.iter().all(|s| word(s)).then_some(segments)
}

/// Every word (run of identifier characters) of the workspace's sources.
fn source_words(root: &Path) -> std::collections::HashSet<String> {
    let mut files = Vec::new();
    for krate in CRATES {
        sources(&root.join(krate).join("src"), &mut files);
        for extra in ["tests", "examples", "benches"] {
            let d = root.join(krate).join(extra);
            if d.is_dir() {
                sources(&d, &mut files);
            }
        }
        let build = root.join(krate).join("build.rs");
        if build.is_file() {
            files.push(build);
        }
    }
    let mut words = std::collections::HashSet::new();
    for f in files {
        let text = std::fs::read_to_string(&f).unwrap();
        for w in text.split(|c: char| !(c.is_ascii_alphanumeric() || c == '_')) {
            if !w.is_empty() {
                words.insert(w.to_string());
            }
        }
    }
    words
}

/// The spans of `doc` that read as identifiers but name no word of the code.
fn unknown_identifiers<'a>(
    doc: &'a str,
    words: &std::collections::HashSet<String>,
) -> Vec<&'a str> {
    spans(doc)
        .into_iter()
        .filter(|s| identifier_path(s).is_some_and(|p| p.iter().any(|w| !words.contains(*w))))
        .collect()
}

#[test]
fn every_identifier_the_walk_names_exists() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let doc = std::fs::read_to_string(root.join("docs/ARCHITECTURE.md")).unwrap();
    let missing = unknown_identifiers(&doc, &source_words(root));
    assert!(
        missing.is_empty(),
        "docs/ARCHITECTURE.md names identifiers no source file has: {missing:?}"
    );
}

#[test]
fn the_identifier_check_finds_a_stale_name() {
    let words: std::collections::HashSet<String> =
        ["ArchiveWriter", "sampler", "SamplerConfig", "validate"].map(String::from).into();
    let doc = "`ArchiveWriter`, `sampler::SamplerConfig`, `validate()`, `raed start`, \
               `meta.json`, `archive/writer.rs`, `NoSuchThing`, `sampler::Gone`";
    assert_eq!(unknown_identifiers(doc, &words), vec!["NoSuchThing", "sampler::Gone"]);
}
