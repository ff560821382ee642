//! The lineage of a root's data: which experiments replayed which archives,
//! how much of each (the episode selection) and at what weight. Read from
//! the archives' `meta.json` (an experiment's `sources`) and `seal.json`
//! alone, never their columns, so it costs two small reads per archive.
//! Drawn as Graphviz dot and as SVG (`raed archives graph`, the daemon's
//! live page).

use crate::archive::{self, ArchiveMeta, SealInfo};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::Path;

/// One archive of the root, or a source an archive names that the root
/// does not hold (`state` `missing`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Node {
    pub id: String,
    pub name: String,
    pub task: String,
    pub algorithm: String,
    pub tags: Vec<String>,
    /// `open` (an experiment writing it), `sealed`, `recovered` (sealed
    /// by recovery after its writer died) or `missing`.
    pub state: &'static str,
    /// Imported from another format (`d4rl`, `minari`, `rlds`).
    pub imported: Option<String>,
    pub created_unix_ms: u64,
    /// From the seal; absent while the archive is open.
    pub steps: Option<u64>,
    pub episodes: Option<u64>,
    pub return_mean: Option<f64>,
    pub return_min: Option<f64>,
    pub return_max: Option<f64>,
    /// Longest chain of replays behind it (0: it replayed nothing here).
    pub depth: usize,
}

/// `to` replayed `from`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Edge {
    pub from: String,
    pub to: String,
    /// The episode selection, in words (`all`, `last 50%`, ...).
    pub episodes: String,
    /// The share of the offline items this source was given.
    pub weight: f64,
}

/// Every archive of a root and the replays between them.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Lineage {
    /// By creation time, then id.
    pub nodes: Vec<Node>,
    pub edges: Vec<Edge>,
    /// Archive directories whose metadata could not be read, with why.
    pub unreadable: Vec<String>,
}

fn node(meta: &ArchiveMeta, seal: Option<&SealInfo>) -> Node {
    let e = &meta.experiment;
    Node {
        id: meta.id.clone(),
        name: e.name.clone(),
        task: e.task.clone(),
        algorithm: e.algorithm.clone(),
        tags: e.tags.clone(),
        state: match seal {
            Some(s) if s.recovered => "recovered",
            Some(_) => "sealed",
            None => "open",
        },
        imported: meta.source.as_ref().map(|s| s.format.clone()),
        created_unix_ms: meta.created_unix_ms,
        steps: seal.map(|s| s.steps),
        episodes: seal.map(|s| s.episodes),
        return_mean: seal.filter(|s| s.returns.episodes > 0).map(|s| s.returns.mean),
        return_min: seal.filter(|s| s.returns.episodes > 0).map(|s| s.returns.min),
        return_max: seal.filter(|s| s.returns.episodes > 0).map(|s| s.returns.max),
        depth: 0,
    }
}

impl Lineage {
    /// The lineage of the archives under `root`. An archive whose metadata
    /// is damaged is named in `unreadable`, never fatal.
    pub fn read(root: &Path) -> Result<Lineage, archive::ArchiveError> {
        let mut l = Lineage::default();
        for dir in archive::list_archive_dirs(root)? {
            let read = archive::read_meta(&dir).and_then(|m| Ok((m, archive::read_seal(&dir)?)));
            match read {
                Ok((meta, seal)) => {
                    for s in &meta.experiment.sources {
                        l.edges.push(Edge {
                            from: s.archive_id.clone(),
                            to: meta.id.clone(),
                            episodes: s.episodes.clone(),
                            weight: s.weight,
                        });
                    }
                    l.nodes.push(node(&meta, seal.as_ref()));
                }
                Err(e) => l.unreadable.push(format!("{}: {e}", dir.display())),
            }
        }
        // Sources the root does not hold, by the name the edge gives.
        let known: std::collections::BTreeSet<String> =
            l.nodes.iter().map(|n| n.id.clone()).collect();
        let mut missing: BTreeMap<String, Node> = BTreeMap::new();
        for dir in archive::list_archive_dirs(root)? {
            let Ok(meta) = archive::read_meta(&dir) else { continue };
            for s in meta.experiment.sources.iter().filter(|s| !known.contains(&s.archive_id)) {
                missing.entry(s.archive_id.clone()).or_insert_with(|| Node {
                    id: s.archive_id.clone(),
                    name: s.name.clone(),
                    task: String::new(),
                    algorithm: String::new(),
                    tags: Vec::new(),
                    state: "missing",
                    imported: None,
                    created_unix_ms: 0,
                    steps: None,
                    episodes: None,
                    return_mean: None,
                    return_min: None,
                    return_max: None,
                    depth: 0,
                });
            }
        }
        l.nodes.extend(missing.into_values());
        l.nodes.sort_by(|a, b| (a.created_unix_ms, &a.id).cmp(&(b.created_unix_ms, &b.id)));
        l.depths();
        Ok(l)
    }

    /// Each node's depth: 1 + the deepest of its sources. Sources are made
    /// before what replays them, so nodes in creation order see their
    /// sources' depths final; a cycle (hand-edited metadata) is cut by the
    /// bound on passes.
    fn depths(&mut self) {
        let index: BTreeMap<String, usize> =
            self.nodes.iter().enumerate().map(|(i, n)| (n.id.clone(), i)).collect();
        for _ in 0..self.nodes.len().min(64) {
            let mut changed = false;
            for e in &self.edges {
                let (Some(&f), Some(&t)) = (index.get(&e.from), index.get(&e.to)) else { continue };
                let d = self.nodes[f].depth + 1;
                if d > self.nodes[t].depth && d <= self.nodes.len() {
                    self.nodes[t].depth = d;
                    changed = true;
                }
            }
            if !changed {
                break;
            }
        }
    }

    /// Graphviz dot: a node per archive (its name, short id, steps), an
    /// edge per replay labelled with its selection and weight.
    pub fn dot(&self) -> String {
        let mut s = String::from("digraph lineage \
            {\n  rankdir=LR;\n  node [shape=box, style=rounded, fontname=\"sans-serif\"];\n  edge [fontname=\"sans-serif\", fontsize=10];\n");
        for n in &self.nodes {
            let _ = writeln!(
                s,
                "  \"{}\" [label=\"{}\\n{}\\n{}\"{}];",
                dot_escape(&n.id),
                dot_escape(&n.name),
                dot_escape(&short(&n.id)),
                dot_escape(&counts(n)),
                if n.state == "missing" { ", style=dashed" } else { "" }
            );
        }
        for e in &self.edges {
            let _ = writeln!(
                s,
                "  \"{}\" -> \"{}\" [label=\"{}\"];",
                dot_escape(&e.from),
                dot_escape(&e.to),
                dot_escape(&edge_label(e))
            );
        }
        s.push_str("}\n");
        s
    }

    /// A standalone SVG: columns by depth (what replayed nothing on the
    /// left), each archive a box, each replay a curve labelled with its
    /// selection and weight. `link` gives each node's `href` (none: no
    /// links); every node has the id `archive-<id>` and a tooltip.
    pub fn svg(&self, link: Option<&dyn Fn(&Node) -> String>) -> String {
        const W: f64 = 210.0;
        const H: f64 = 58.0;
        const DX: f64 = 290.0;
        const DY: f64 = 80.0;
        const PAD: f64 = 20.0;
        let mut rows: BTreeMap<usize, usize> = BTreeMap::new();
        let mut at: BTreeMap<&str, (f64, f64)> = BTreeMap::new();
        for n in &self.nodes {
            let r = rows.entry(n.depth).or_default();
            at.insert(&n.id, (PAD + n.depth as f64 * DX, PAD + *r as f64 * DY));
            *r += 1;
        }
        let cols = rows.keys().max().map_or(0, |d| d + 1);
        let most = rows.values().max().copied().unwrap_or(0);
        let width = (2.0 * PAD + cols.saturating_sub(1) as f64 * DX + W).max(240.0);
        let height = (2.0 * PAD + most.saturating_sub(1) as f64 * DY + H).max(100.0);
        let mut s = String::new();
        let _ = writeln!(
            s,
            "<svg xmlns=\"http://www.w3.org/2000/svg\" class=\"lineage\" width=\"{width:.0}\" \
                height=\"{height:.0}\" viewBox=\"0 0 {width:.0} {height:.0}\" \
                font-family=\"sans-serif\" font-size=\"12\">"
        );
        s.push_str(
            "<defs><marker id=\"arrow\" viewBox=\"0 0 10 10\" refX=\"10\" refY=\"5\" \
            markerWidth=\"7\" markerHeight=\"7\" orient=\"auto-start-reverse\"><path d=\"M 0 0 L \
            10 5 L 0 10 z\" fill=\"#555\"/></marker></defs>\n",
        );
        if self.nodes.is_empty() {
            s.push_str("<text x=\"20\" y=\"50\">no archives</text>\n");
        }
        for e in &self.edges {
            let (Some(&(fx, fy)), Some(&(tx, ty))) =
                (at.get(e.from.as_str()), at.get(e.to.as_str()))
            else {
                continue;
            };
            let (x1, y1, x2, y2) = (fx + W, fy + H / 2.0, tx, ty + H / 2.0);
            let mx = (x1 + x2) / 2.0;
            let _ = writeln!(
                s,
                "<g class=\"edge\" data-from=\"{}\" data-to=\"{}\"><path d=\"M {x1:.1} {y1:.1} C \
                    {mx:.1} {y1:.1}, {mx:.1} {y2:.1}, {x2:.1} {y2:.1}\" fill=\"none\" \
                    stroke=\"#555\" stroke-width=\"1.5\" marker-end=\"url(#arrow)\"/><text \
                    x=\"{mx:.1}\" y=\"{:.1}\" text-anchor=\"middle\" font-size=\"10\" \
                    fill=\"#333\">{}</text></g>",
                xml_escape(&e.from),
                xml_escape(&e.to),
                (y1 + y2) / 2.0 - 4.0,
                xml_escape(&edge_label(e))
            );
        }
        for n in &self.nodes {
            let (x, y) = at[n.id.as_str()];
            let (fill, dash) = match n.state {
                "open" => ("#e8f4ea", ""),
                "missing" => ("#f4f4f4", " stroke-dasharray=\"4 3\""),
                "recovered" => ("#fdf3e1", ""),
                _ => ("#eaf0fa", ""),
            };
            let body = format!(
                "<g class=\"node\" id=\"archive-{id}\" data-id=\"{id}\" \
                    data-state=\"{state}\"><title>{title}</title><rect x=\"{x:.1}\" y=\"{y:.1}\" \
                    width=\"{W}\" height=\"{H}\" rx=\"6\" fill=\"{fill}\" \
                    stroke=\"#445\"{dash}/><text x=\"{tx:.1}\" y=\"{t1:.1}\" \
                    font-weight=\"bold\">{name}</text><text x=\"{tx:.1}\" y=\"{t2:.1}\" \
                    fill=\"#444\">{short} · {state}</text><text x=\"{tx:.1}\" y=\"{t3:.1}\" \
                    fill=\"#444\">{counts}</text></g>",
                id = xml_escape(&n.id),
                state = n.state,
                title = xml_escape(&format!("{} ({}), {} {}", n.name, n.id, n.task, n.algorithm)),
                tx = x + 8.0,
                t1 = y + 17.0,
                t2 = y + 33.0,
                t3 = y + 49.0,
                name = xml_escape(&clip(&n.name, 28)),
                short = xml_escape(&short(&n.id)),
                counts = xml_escape(&counts(n)),
            );
            match link {
                Some(f) => {
                    let _ = writeln!(s, "<a href=\"{}\">{body}</a>", xml_escape(&f(n)));
                }
                None => {
                    let _ = writeln!(s, "{body}");
                }
            }
        }
        s.push_str("</svg>\n");
        s
    }
}

/// An archive id's distinctive part: ids are `DATE-TIME-NAME-TAG`, and the
/// name is drawn beside it, so the time and the tag (`170247-5efd`).
fn short(id: &str) -> String {
    let parts: Vec<&str> = id.split('-').collect();
    match parts.as_slice() {
        [_, time, .., tag] if parts.len() >= 4 => format!("{time}-{tag}"),
        _ => id.to_string(),
    }
}

fn clip(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        s.chars().take(n - 1).chain(std::iter::once('…')).collect()
    }
}

fn counts(n: &Node) -> String {
    match (n.steps, n.episodes) {
        (Some(s), Some(e)) => format!("{s} steps, {e} episodes"),
        _ if n.state == "missing" => "not on this root".into(),
        _ => "open".into(),
    }
}

fn edge_label(e: &Edge) -> String {
    format!("{}, weight {}", e.episodes, (e.weight * 1000.0).round() / 1000.0)
}

fn dot_escape(s: &str) -> String {
    s.replace('\\', "\\\\").replace('"', "\\\"").replace('\n', "\\n")
}

/// Text escaped for XML content and attribute values.
pub(crate) fn xml_escape(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c if (c as u32) < 0x20 && c != '\n' && c != '\t' => o.push(' '),
            c => o.push(c),
        }
    }
    o
}
