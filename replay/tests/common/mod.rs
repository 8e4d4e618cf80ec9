//! Golden episodes, and single-field edits of them written through
//! `cleartrace_record::rewrite` (the recorder itself refuses inconsistent files).

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use cleartrace_record::rewrite::{rewrite, Editor};
use cleartrace_schemas::fields::Tree;
use cleartrace_schemas::{topics, EpisodeIndex};

pub fn golden() -> Vec<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/episodes");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    v.sort();
    v
}

pub fn fixture(prefix: &str) -> PathBuf {
    golden()
        .into_iter()
        .find(|p| p.file_name().unwrap().to_string_lossy().starts_with(prefix))
        .unwrap()
}

/// Where an edit applies: a message (topic and step) or the scene attachment.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Target {
    Message { topic: String, seq: u32 },
    Attachment(String),
}

impl Target {
    pub fn message(topic: &str, seq: u32) -> Target {
        Target::Message {
            topic: topic.into(),
            seq,
        }
    }
}

/// An editor that changes one message's (or attachment's) JSON, and
/// optionally rewrites the index to match an edited episode outcome.
pub struct OneField<'a> {
    pub target: Target,
    pub edit: &'a mut dyn FnMut(&mut Tree),
    pub index: Option<&'a mut dyn FnMut(&mut EpisodeIndex)>,
    pub hits: usize,
}

impl Editor for OneField<'_> {
    fn message(&mut self, topic: &str, sequence: u32, data: Vec<u8>) -> Option<Vec<u8>> {
        let hit = matches!(&self.target, Target::Message { topic: t, seq } if t == topic && *seq == sequence);
        if !hit {
            return Some(data);
        }
        self.hits += 1;
        let mut tree = Tree::parse(&data).unwrap();
        (self.edit)(&mut tree);
        Some(serde_json::to_vec(&tree).unwrap())
    }

    fn attachment(&mut self, name: &str, data: Vec<u8>) -> Option<Vec<u8>> {
        if self.target != Target::Attachment(name.to_string()) {
            return Some(data);
        }
        self.hits += 1;
        let mut tree = Tree::parse(&data).unwrap();
        (self.edit)(&mut tree);
        Some(serde_json::to_vec_pretty(&tree).unwrap())
    }

    fn metadata(
        &mut self,
        name: &str,
        mut entries: BTreeMap<String, String>,
    ) -> Option<BTreeMap<String, String>> {
        if let (Some(f), true) = (self.index.as_mut(), name == topics::INDEX_METADATA) {
            let mut index: EpisodeIndex = serde_json::from_str(&entries["index"]).unwrap();
            (*f)(&mut index);
            entries.insert("index".into(), serde_json::to_string(&index).unwrap());
        }
        Some(entries)
    }
}

/// Writes `src` to `dst` with one message or attachment changed by `edit`.
pub fn edit_file(src: &Path, dst: &Path, target: Target, edit: &mut dyn FnMut(&mut Tree)) {
    let mut e = OneField {
        target,
        edit,
        index: None,
        hits: 0,
    };
    rewrite(src, dst, &mut e).unwrap();
    assert_eq!(e.hits, 1, "the edit found its message once");
}

/// One step of a field path: a member or an element.
enum Seg {
    Key(String),
    Index(usize),
}

fn segments(path: &str) -> Vec<Seg> {
    let mut out = Vec::new();
    let mut rest = path;
    // The root (message name) is not part of the JSON.
    let end = rest.find(['.', '[']).unwrap_or(rest.len());
    rest = &rest[end..];
    while !rest.is_empty() {
        if let Some(r) = rest.strip_prefix('.') {
            let end = r.find(['.', '[']).unwrap_or(r.len());
            out.push(Seg::Key(r[..end].to_string()));
            rest = &r[end..];
        } else if let Some(r) = rest.strip_prefix("[\"") {
            let end = r.find("\"]").unwrap();
            out.push(Seg::Key(r[..end].to_string()));
            rest = &r[end + 2..];
        } else if let Some(r) = rest.strip_prefix('[') {
            let end = r.find(']').unwrap();
            out.push(Seg::Index(r[..end].parse().unwrap()));
            rest = &r[end + 1..];
        } else {
            panic!("bad path {path}");
        }
    }
    out
}

/// The value at a field path (`trajectory.samples[3].q_rad[0]`; the root name is skipped).
pub fn at<'t>(tree: &'t mut Tree, path: &str) -> &'t mut Tree {
    let mut t = tree;
    for s in segments(path) {
        t = match (s, t) {
            (Seg::Key(k), t) => t
                .get_mut(&k)
                .unwrap_or_else(|| panic!("no member {k} in {path}")),
            (Seg::Index(i), Tree::Array(items)) => &mut items[i],
            _ => panic!("bad path {path}"),
        };
    }
    t
}

pub fn add(t: &mut Tree, delta: f64) {
    let x = t.as_f64().unwrap();
    *t = Tree::Number(serde_json::Number::from_f64(x + delta).unwrap());
}

/// A field path with every index written `[]`.
pub fn field_of(path: &str) -> String {
    let mut out = String::new();
    let mut rest = path;
    while let Some(i) = rest.find('[') {
        out.push_str(&rest[..i]);
        let r = &rest[i + 1..];
        let end = r.find(']').unwrap();
        if r[..end].bytes().all(|b| b.is_ascii_digit()) {
            out.push_str("[]");
        } else {
            out.push('[');
            out.push_str(&r[..end]);
            out.push(']');
        }
        rest = &r[end + 1..];
    }
    out.push_str(rest);
    out
}

pub fn scratch() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}
