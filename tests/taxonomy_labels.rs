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
