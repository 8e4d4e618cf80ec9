//! How often the taxonomy's root causes agree with judgements written blind:
//! by people who read an episode's digest ([`crate::digest`]), never the
//! rules' output, and wrote what happened in plain words and which root
//! cause it was. The labelled episodes are split into a development half
//! (which rule changes may be fitted to) and a held-out half (which only
//! measures); reports quote the held-out figure (`docs/TAXONOMY.md`,
//! "How far to trust it").

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use cleartrace_schemas::{FormatVersion, SIMULATION_CHANGED};

use crate::query::EpisodeRef;
use crate::{AnalyzeError, Result};

/// Largest label file read (bytes): a few thousand judgements.
pub const LABELS_MAX_BYTES: u64 = 16 << 20;

/// The halves of a blind label set.
pub const HALVES: [&str; 2] = ["dev", "held_out"];

/// One blind judgement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BlindLabel {
    /// The recording, relative to the run's episode directory
    /// (`full/apple-l1-06.mcap`).
    pub episode: String,
    pub method: String,
    pub scene: String,
    pub level: i32,
    /// `dev` or `held_out`.
    pub half: String,
    /// SHA-256 of the digest the judgement was written from: a recording
    /// that digests differently is another recording.
    pub digest_sha256: String,
    /// The root cause the judge gave; null for an episode that succeeded.
    pub root_cause: Option<String>,
    pub detail: Option<String>,
    /// What happened, in plain words.
    pub judgement: String,
}

/// Reads a label file (JSON Lines), naming the line of any problem.
pub fn read_labels(path: &Path) -> Result<Vec<BlindLabel>> {
    let meta = std::fs::metadata(path).map_err(|e| AnalyzeError::io(path, e))?;
    if meta.len() > LABELS_MAX_BYTES {
        return Err(AnalyzeError::Input {
            path: path.into(),
            message: format!(
                "{} bytes, more than the {LABELS_MAX_BYTES} a label file may have",
                meta.len()
            ),
        });
    }
    let text = std::fs::read_to_string(path).map_err(|e| AnalyzeError::io(path, e))?;
    let mut out = Vec::new();
    let mut seen = BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let bad = |message: String| AnalyzeError::Input {
            path: path.into(),
            message: format!("line {}: {message}", i + 1),
        };
        let l: BlindLabel = serde_json::from_str(line).map_err(|e| bad(e.to_string()))?;
        if !HALVES.contains(&l.half.as_str()) {
            return Err(bad(format!(
                "half {:?} is neither \"dev\" nor \"held_out\"",
                l.half
            )));
        }
        if let Some(prev) = seen.insert(l.episode.clone(), i + 1) {
            return Err(bad(format!(
                "{} was already labelled on line {prev}",
                l.episode
            )));
        }
        out.push(l);
    }
    Ok(out)
}

/// One labelled episode beside what the rules said of it.
#[derive(Debug, Clone, PartialEq)]
pub struct Compared {
    pub label: BlindLabel,
    /// Whether the recording says the episode succeeded.
    pub recorded_success: Option<bool>,
    pub rules_cause: Option<String>,
    pub rules_detail: Option<String>,
}

impl Compared {
    pub fn cause_agrees(&self) -> bool {
        self.label.root_cause == self.rules_cause
    }
    pub fn detail_agrees(&self) -> bool {
        self.cause_agrees() && self.label.detail == self.rules_detail
    }
    pub fn failed(&self) -> bool {
        self.recorded_success == Some(false)
    }
}

/// Pairs every label with its episode of the dataset, by method and scene.
pub fn compare(
    labels: &[BlindLabel],
    refs: &[EpisodeRef],
    dataset: &Path,
) -> Result<Vec<Compared>> {
    let mut by_key: BTreeMap<(&str, &str), Vec<&EpisodeRef>> = BTreeMap::new();
    for r in refs {
        by_key
            .entry((r.method.as_str(), r.scene.as_str()))
            .or_default()
            .push(r);
    }
    labels
        .iter()
        .map(|l| {
            let found = by_key
                .get(&(l.method.as_str(), l.scene.as_str()))
                .map_or(&[][..], |v| &v[..]);
            match found {
                [r] => Ok(Compared {
                    label: l.clone(),
                    recorded_success: r.success,
                    rules_cause: r.root_cause.clone(),
                    // `hand_touched_obstacle` is a tag of a grasp miss, not a
                    // detail (docs/TAXONOMY.md); the judges' guide offers none.
                    rules_detail: r
                        .root_cause_detail
                        .clone()
                        .filter(|d| d != "hand_touched_obstacle"),
                }),
                [] => Err(AnalyzeError::Input {
                    path: dataset.into(),
                    message: format!(
                        "no episode of method {} on scene {} (labelled {})",
                        l.method, l.scene, l.episode
                    ),
                }),
                more => Err(AnalyzeError::Input {
                    path: dataset.into(),
                    message: format!(
                        "{} episodes of method {} on scene {}: export one run to compare with labels",
                        more.len(),
                        l.method,
                        l.scene
                    ),
                }),
            }
        })
        .collect()
}

/// Agreement over one half, or one cell of it.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Tally {
    pub episodes: u32,
    pub root_cause_agreed: u32,
    pub detail_agreed: u32,
    /// Failed episodes (by the recording), and the agreement over them
    /// alone: a success has no root cause on either side.
    pub failures: u32,
    pub failures_root_cause_agreed: u32,
    pub failures_detail_agreed: u32,
}

impl Tally {
    fn add(&mut self, c: &Compared) {
        self.episodes += 1;
        self.root_cause_agreed += u32::from(c.cause_agrees());
        self.detail_agreed += u32::from(c.detail_agrees());
        if c.failed() {
            self.failures += 1;
            self.failures_root_cause_agreed += u32::from(c.cause_agrees());
            self.failures_detail_agreed += u32::from(c.detail_agrees());
        }
    }
}

/// The agreement of one half: over all its episodes, and per (method, level).
pub type HalfTally = (Tally, BTreeMap<(String, i32), Tally>);

/// Agreement per half, and per method and level within it.
pub fn tally(compared: &[Compared]) -> BTreeMap<String, HalfTally> {
    let mut out: BTreeMap<String, HalfTally> = BTreeMap::new();
    for c in compared {
        let (all, cells) = out.entry(c.label.half.clone()).or_default();
        all.add(c);
        cells
            .entry((c.label.method.clone(), c.label.level))
            .or_default()
            .add(c);
    }
    out
}

/// The figure reports quote: agreement on the held-out half, with the
/// commits of the labels and of the rules it was measured on.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BlindAgreement {
    pub taxonomy_version: u32,
    /// The format version of the recordings judged. The figure stands for
    /// this build's simulation only when they are not older than
    /// [`SIMULATION_CHANGED`]: a bench of another simulation holds other
    /// episodes, which nobody judged.
    pub recordings_format: FormatVersion,
    /// The commit that added the judgements (before any rule was fitted to them).
    pub labels_commit: String,
    /// The commit of the rules measured.
    pub rules_commit: String,
    pub dev: Tally,
    pub held_out: Tally,
}

/// The committed figure (`fixtures/taxonomy/blind/agreement.json`, `null`
/// before anything was measured), when it was measured for `version`
/// and on recordings of this build's simulation.
pub fn committed(version: u32) -> Option<BlindAgreement> {
    committed_any().filter(|a| a.taxonomy_version == version && a.of_this_simulation())
}

/// The committed figure, whatever it was measured on.
pub fn committed_any() -> Option<BlindAgreement> {
    serde_json::from_str(include_str!("../../fixtures/taxonomy/blind/agreement.json")).ok()?
}

impl BlindAgreement {
    /// Whether the recordings judged were made by this build's simulation.
    pub fn of_this_simulation(&self) -> bool {
        self.recordings_format >= SIMULATION_CHANGED
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn label(episode: &str, half: &str, cause: Option<&str>) -> BlindLabel {
        BlindLabel {
            episode: format!("full/{episode}.mcap"),
            method: "full".into(),
            scene: episode.into(),
            level: 2,
            half: half.into(),
            digest_sha256: "0".repeat(64),
            root_cause: cause.map(String::from),
            detail: None,
            judgement: "x".into(),
        }
    }

    #[test]
    fn bad_label_files_name_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("labels.jsonl");
        let good = serde_json::to_string(&label("a-l2-00", "dev", None)).unwrap();
        std::fs::write(&p, format!("{good}\n{good}\n")).unwrap();
        let e = read_labels(&p).unwrap_err().to_string();
        assert!(
            e.contains("line 2") && e.contains("already labelled on line 1"),
            "{e}"
        );
        let other = serde_json::to_string(&label("b-l2-00", "test", None)).unwrap();
        std::fs::write(&p, format!("{good}\n{other}\n")).unwrap();
        let e = read_labels(&p).unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("\"test\""), "{e}");
        std::fs::write(&p, format!("{good}\n{{\"episode\": 1}}\n")).unwrap();
        let e = read_labels(&p).unwrap_err().to_string();
        assert!(e.contains("line 2"), "{e}");
    }

    #[test]
    fn failures_are_tallied_apart_from_successes() {
        let mk = |l: BlindLabel, ok: bool, rules: Option<&str>| Compared {
            label: l,
            recorded_success: Some(ok),
            rules_cause: rules.map(String::from),
            rules_detail: None,
        };
        let c = vec![
            mk(label("a", "held_out", None), true, None),
            mk(
                label("b", "held_out", Some("grasp_miss")),
                false,
                Some("grasp_miss"),
            ),
            mk(
                label("c", "held_out", Some("lift_failure")),
                false,
                Some("grasp_miss"),
            ),
            mk(
                label("d", "dev", Some("lift_failure")),
                false,
                Some("lift_failure"),
            ),
        ];
        let t = tally(&c);
        let h = &t["held_out"].0;
        assert_eq!((h.episodes, h.root_cause_agreed), (3, 2));
        assert_eq!((h.failures, h.failures_root_cause_agreed), (2, 1));
        assert_eq!(t["dev"].0.failures_detail_agreed, 1);
        assert_eq!(t["held_out"].1[&("full".to_string(), 2)].episodes, 3);
    }

    #[test]
    fn the_committed_figure_parses() {
        let text = include_str!("../../fixtures/taxonomy/blind/agreement.json");
        let a: std::result::Result<Option<BlindAgreement>, _> = serde_json::from_str(text);
        assert!(a.is_ok(), "fixtures/taxonomy/blind/agreement.json: {a:?}");
    }
}
