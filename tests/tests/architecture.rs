//! docs/ARCHITECTURE.md walks the tree: every source file of every crate
//! is named in its crate's section (by its path under `src/`, or by the
//! folder it sits in, as in `tasks/`), so that a new file cannot land
//! without its line there.

use std::path::{Path, PathBuf};

const CRATES: &[&str] = &["client", "daemon", "actors", "learner", "python", "tests", "fuzz"];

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
