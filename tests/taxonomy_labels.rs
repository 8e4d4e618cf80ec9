//! The taxonomy against people: `fixtures/taxonomy/labels.jsonl` holds a
//! judgement written by hand from each episode's recorded data (what the
//! hand did, what moved, what fell), with the root cause (and detail) that
//! judgement amounts to. This test runs the taxonomy on the same episodes,
//! prints every disagreement and checks the agreement figures that reports
//! quote (`fixtures/taxonomy/agreement.json`, embedded in the build).
//!
//! These judgements were written alongside taxonomy version 2, in its words
//! and with its thresholds: they are no blind test of the rules, and from
//! version 3 on the report does not quote an agreement with them
//! (`agreement.json` keeps the version-2 figure). The test still runs the
//! current rules on them, root cause only (version 2's `slip_or_drop` is
//! read as `lift_failure`, which version 3 splits into kinds), prints every
//! disagreement, and fails when the rules drift far from them.

use std::collections::BTreeSet;
use std::path::PathBuf;

use cleartrace_analyze::rows::episode_rows;
use cleartrace_analyze::taxonomy::{Agreement, TaxonomyConfig, ROOT_CAUSES, TAXONOMY_VERSION};
use serde::Deserialize;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Label {
    /// The episode file, relative to `fixtures/`.
    episode: String,
    /// The root cause the judgement amounts to; null for a success.
    root_cause: Option<String>,
    detail: Option<String>,
    /// What happened, in words, from the data.
    judgement: String,
}

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}

#[test]
fn the_taxonomy_agrees_with_the_labelled_episodes() {
    let text = std::fs::read_to_string(fixtures().join("taxonomy/labels.jsonl")).unwrap();
    let labels: Vec<Label> = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l).unwrap_or_else(|e| panic!("labels.jsonl line {}: {e}", i + 1))
        })
        .collect();
    assert!(labels.len() >= 40, "{} labelled episodes", labels.len());
    let cfg = TaxonomyConfig::default();
    let (mut cause_ok, mut detail_ok) = (0u32, 0u32);
    let mut disagreements = Vec::new();
    let mut causes_labelled = BTreeSet::new();
    for l in &labels {
        assert!(
            l.judgement.len() >= 20,
            "{}: the judgement says too little",
            l.episode
        );
        let labelled = l.root_cause.as_deref().map(|c| {
            if c == "slip_or_drop" {
                "lift_failure"
            } else {
                c
            }
            .to_string()
        });
        if let Some(c) = &labelled {
            assert!(ROOT_CAUSES.contains(&c.as_str()), "{}: {c}", l.episode);
            causes_labelled.insert(c.clone());
        }
        let ep = cleartrace_record::read_episode(fixtures().join(&l.episode))
            .unwrap_or_else(|e| panic!("{}: {e}", l.episode));
        let (row, _) = episode_rows(&ep, &l.episode, &cfg);
        let cause = row.root_cause == labelled;
        let detail = cause && row.root_cause_detail == l.detail;
        cause_ok += u32::from(cause);
        detail_ok += u32::from(detail);
        if !detail {
            disagreements.push(format!(
                "{}: labelled {:?}/{:?}, taxonomy {:?}/{:?}\n    judgement: {}",
                l.episode,
                l.root_cause,
                l.detail,
                row.root_cause,
                row.root_cause_detail,
                l.judgement
            ));
        }
    }
    println!(
        "taxonomy version {TAXONOMY_VERSION} on version-2 judgements: root cause {cause_ok}/{n}, with detail {detail_ok}/{n}",
        n = labels.len()
    );
    for d in &disagreements {
        println!("  {d}");
    }
    const NOT_PRODUCED: [&str; 2] = ["wrong_object", "budget_exhausted"];
    let unlabelled: Vec<&str> = ROOT_CAUSES
        .iter()
        .copied()
        .filter(|c| !causes_labelled.contains(*c))
        .collect();
    assert!(
        unlabelled.iter().all(|c| NOT_PRODUCED.contains(c)),
        "root causes without a labelled episode: {unlabelled:?}"
    );
    // The in-sample figure of version 2 is not quoted for another version.
    let committed: Agreement = serde_json::from_str(
        &std::fs::read_to_string(fixtures().join("taxonomy/agreement.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(committed.taxonomy_version, 2);
    assert_eq!(cleartrace_analyze::taxonomy::labelled_agreement(), None);
    assert!(
        f64::from(cause_ok) >= 0.8 * labels.len() as f64,
        "the taxonomy agrees on only {cause_ok} of {} root causes",
        labels.len()
    );
}

/// The digests judges read hold measurements, never the taxonomy's
/// conclusions: no root cause (except as the recorder's termination), no
/// detail, phase, lift kind, planner finding or step-error category; they
/// are the same bits each time; every recorded knock-out is in them with
/// its time, and an object that fell off the table is said to have.
#[test]
fn digests_hold_measurements_and_no_conclusion() {
    let dir = fixtures().join("taxonomy/episodes");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    assert!(files.len() >= 40);
    let conclusions: Vec<&str> = cleartrace_analyze::taxonomy::PLANNER_FINDINGS
        .iter()
        .chain(&cleartrace_analyze::taxonomy::STEP_LABELS)
        .copied()
        .chain([
            "target_secured",
            "after_drop",
            "oscillation",
            "hand_touched_obstacle",
            "descent_and_closing",
            "carry_and_hold",
            "clearing_stroke",
            "between_skills",
            "other_skill",
            "never_gripped",
            "carried_too_low",
            "slipped_in_hand",
            "root cause",
            "root_cause",
        ])
        .collect();
    let mut fell = 0;
    for f in &files {
        let ep = cleartrace_record::read_episode(f).unwrap();
        // The fixtures' file names say what they show; the digest names the
        // file as given, so a neutral name is given.
        let name = f.file_name().unwrap().to_string_lossy().to_string();
        let d = cleartrace_analyze::digest::digest(&ep, "episode.mcap");
        assert_eq!(d, cleartrace_analyze::digest::digest(&ep, "episode.mcap"));
        for line in d.lines() {
            for c in &conclusions {
                assert!(!line.contains(c), "{name}: the digest says {c:?}: {line}");
            }
            if !line.starts_with("recorded result:") {
                for c in ROOT_CAUSES {
                    assert!(!line.contains(c), "{name}: the digest says {c:?}: {line}");
                }
            }
        }
        for s in &ep.steps {
            for (i, o) in s.outcome.knocked_out.iter().enumerate() {
                let t = s.outcome.knocked_out_t_ns[i] as f64 * 1e-9;
                let said = format!("{o} (first seen outside at {t:.2} s)");
                assert!(d.contains(&said), "{name}: no {said:?}");
            }
            for a in &s.outcome.objects_after {
                if a.world_from_object.translation_m[2] < -0.05 {
                    fell += 1;
                    assert!(
                        d.contains(&format!("{} (fallen off the table)", a.name)),
                        "{name}: {} fell and the digest does not say so",
                        a.name
                    );
                }
            }
        }
    }
    assert!(fell > 0, "no labelled episode has an object off the table");
}

/// The blind set as committed: every line reads, each method and level
/// cell holds at least 60 drawn episodes split into two halves, and the
/// figure reports quote counts the held-out half of this very file.
#[test]
fn the_blind_set_is_well_formed_and_the_quoted_figure_counts_it() {
    use cleartrace_analyze::agreement::{read_labels, BlindAgreement};
    let labels = read_labels(&fixtures().join("taxonomy/blind/labels.jsonl")).unwrap();
    let mut cells: std::collections::BTreeMap<(String, i32), (u32, u32)> = Default::default();
    for l in &labels {
        let c = cells.entry((l.method.clone(), l.level)).or_default();
        if l.half == "dev" {
            c.0 += 1;
        } else {
            c.1 += 1;
        }
        assert!(
            l.judgement.len() >= 40,
            "{}: the judgement says too little",
            l.episode
        );
        assert_eq!(l.digest_sha256.len(), 64, "{}", l.episode);
    }
    assert_eq!(cells.len(), 9, "{cells:?}");
    for (cell, (dev, held)) in &cells {
        assert!(dev + held >= 60, "{cell:?}: {dev} + {held}");
        assert!(dev.abs_diff(*held) <= 1, "{cell:?}: {dev} against {held}");
    }
    let text = std::fs::read_to_string(fixtures().join("taxonomy/blind/agreement.json")).unwrap();
    let a: Option<BlindAgreement> = serde_json::from_str(&text).unwrap();
    if let Some(a) = a {
        let held: Vec<_> = labels.iter().filter(|l| l.half == "held_out").collect();
        assert_eq!(a.held_out.episodes as usize, held.len());
        assert_eq!(
            a.held_out.failures as usize,
            held.iter().filter(|l| l.root_cause.is_some()).count()
        );
        assert!(a.labels_commit.len() == 40 && a.rules_commit.len() == 40);
    }
}
