//! `validate` checks what it can without physics, field by field: the index
//! against the messages, the episode outcome against the steps, the scene
//! attachment against the header. Files the recorder would refuse to write
//! are made with `rewrite`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use cleartrace_record::rewrite::{rewrite, Editor};
use cleartrace_record::synth::{self, SynthSpec};
use cleartrace_record::{validate_file, RecordOptions};
use cleartrace_schemas::{topics, EpisodeIndex};

fn good_file(dir: &Path) -> PathBuf {
    let (header, steps, outcome) = synth::episode(&SynthSpec {
        steps: 4,
        ..Default::default()
    });
    let path = dir.join("good.mcap");
    let mut rec = RecordOptions::default().create(&path, &header).unwrap();
    for s in &steps {
        rec.write_step(s).unwrap();
    }
    rec.finish(&outcome).unwrap();
    path
}

/// A change to a JSON value.
type JsonEdit = fn(&mut serde_json::Value);

/// Edits JSON of one topic (every message on it), the scene attachment or the index.
#[derive(Default)]
struct Edit {
    topic: Option<(&'static str, JsonEdit)>,
    scene: Option<fn(&mut serde_json::Value)>,
    index: Option<fn(&mut EpisodeIndex)>,
}

impl Editor for Edit {
    fn message(&mut self, topic: &str, _seq: u32, data: Vec<u8>) -> Option<Vec<u8>> {
        match self.topic {
            Some((t, f)) if t == topic => {
                let mut v: serde_json::Value = serde_json::from_slice(&data).unwrap();
                f(&mut v);
                Some(serde_json::to_vec(&v).unwrap())
            }
            _ => Some(data),
        }
    }
    fn attachment(&mut self, name: &str, data: Vec<u8>) -> Option<Vec<u8>> {
        match self.scene {
            Some(f) if name == topics::SCENE_ATTACHMENT => {
                let mut v: serde_json::Value = serde_json::from_slice(&data).unwrap();
                f(&mut v);
                Some(serde_json::to_vec_pretty(&v).unwrap())
            }
            _ => Some(data),
        }
    }
    fn metadata(
        &mut self,
        name: &str,
        mut entries: BTreeMap<String, String>,
    ) -> Option<BTreeMap<String, String>> {
        if let (Some(f), true) = (self.index, name == topics::INDEX_METADATA) {
            let mut index: EpisodeIndex = serde_json::from_str(&entries["index"]).unwrap();
            f(&mut index);
            entries.insert("index".into(), serde_json::to_string(&index).unwrap());
        }
        Some(entries)
    }
}

fn problems(edit: Edit) -> Vec<String> {
    let dir = tempfile::tempdir().unwrap();
    let src = good_file(dir.path());
    let dst = dir.path().join("edited.mcap");
    let mut edit = edit;
    rewrite(&src, &dst, &mut edit).unwrap();
    validate_file(&dst).problems
}

fn has(problems: &[String], text: &str) -> bool {
    problems.iter().any(|p| p.contains(text))
}

#[test]
fn a_rewritten_file_without_edits_is_valid() {
    assert_eq!(problems(Edit::default()), Vec::<String>::new());
}

#[test]
fn the_index_is_checked_field_by_field_and_names_the_step() {
    let p = problems(Edit {
        index: Some(|i| {
            i.steps[2].success = !i.steps[2].success;
            i.steps[3].t_end_ns += 1;
            i.header.seed += 1;
        }),
        ..Edit::default()
    });
    assert!(
        has(&p, "step 2: cleartrace.index has steps[2].success = "),
        "{p:?}"
    );
    assert!(
        has(&p, "step 3: cleartrace.index has steps[3].t_end_ns = "),
        "{p:?}"
    );
    assert!(
        has(&p, "cleartrace.index has header.seed = ") && has(&p, "the episode header says"),
        "{p:?}"
    );
    let p = problems(Edit {
        index: Some(|i| {
            i.steps.pop();
        }),
        ..Edit::default()
    });
    assert!(
        has(&p, "cleartrace.index lists 3 steps, the file holds 4"),
        "{p:?}"
    );
}

#[test]
fn the_episode_outcome_is_checked_against_the_last_step() {
    let p = problems(Edit {
        topic: Some((topics::EPISODE_OUTCOME, |v| {
            v["final_target_lift_m"] = (v["final_target_lift_m"].as_f64().unwrap() + 0.05).into();
            v["episode_time_s"] = (v["episode_time_s"].as_f64().unwrap() + 1.0).into();
            v["max_target_lift_m"] = (-1.0).into();
        })),
        index: Some(|i| {
            let o = i.outcome.as_mut().unwrap();
            o.final_target_lift_m += 0.05;
            o.episode_time_s += 1.0;
            o.max_target_lift_m = -1.0;
        }),
        ..Edit::default()
    });
    assert!(has(&p, "episode outcome: final_target_lift_m is"), "{p:?}");
    assert!(
        has(&p, "the last step (step 3) has outcome.target_lift_m"),
        "{p:?}"
    );
    assert!(has(&p, "episode outcome: episode_time_s is"), "{p:?}");
    assert!(has(&p, "episode outcome: max_target_lift_m is -1"), "{p:?}");
    assert!(!has(&p, "cleartrace.index"), "the index matches: {p:?}");

    let p = problems(Edit {
        topic: Some((topics::EPISODE_OUTCOME, |v| {
            let s = v["success"].as_bool().unwrap();
            v["success"] = (!s).into();
        })),
        index: Some(|i| {
            let o = i.outcome.as_mut().unwrap();
            o.success = o.success.map(|s| !s);
        }),
        ..Edit::default()
    });
    assert!(has(&p, "episode outcome: success is"), "{p:?}");
}

/// `success: null` means unknown, and only a header that says nobody
/// could tell (`episode_success` absent) may carry it.
#[test]
fn an_unknown_success_needs_the_header_to_say_so() {
    let p = problems(Edit {
        topic: Some((topics::EPISODE_OUTCOME, |v| {
            v["success"] = serde_json::Value::Null;
            v["termination"] = "ended".into();
        })),
        index: Some(|i| {
            let o = i.outcome.as_mut().unwrap();
            o.success = None;
            o.termination = cleartrace_schemas::Termination::Ended;
        }),
        ..Edit::default()
    });
    assert!(
        has(
            &p,
            "success is null (unknown) but the header does not mark episode_success absent"
        ),
        "{p:?}"
    );
}

#[test]
fn the_scene_attachment_is_checked_field_by_field() {
    let p = problems(Edit {
        scene: Some(|v| {
            let y = v["target"]["pose"]["yaw_rad"].as_f64().unwrap();
            v["target"]["pose"]["yaw_rad"] = (y + 0.5).into();
        }),
        ..Edit::default()
    });
    assert!(
        has(
            &p,
            "scene.json differs from the header's scene at scene.target.pose.yaw_rad: attachment"
        ),
        "{p:?}"
    );
}

#[test]
fn every_problem_names_its_rule() {
    let p = problems(Edit {
        index: Some(|i| i.steps[1].action = "push(left, 0.051)".into()),
        topic: Some((topics::EPISODE_OUTCOME, |v| {
            v["replans"] = 99.into();
        })),
        scene: Some(|v| v["level"] = 3.into()),
    });
    assert!(
        has(
            &p,
            "[index] step 1: cleartrace.index has steps[1].action = "
        ),
        "{p:?}"
    );
    assert!(has(&p, "[outcome] episode outcome: replans is 99"), "{p:?}");
    assert!(has(&p, "[scene] scene.json differs"), "{p:?}");
    let known = [
        "[mcap]",
        "[schema]",
        "[header]",
        "[steps]",
        "[step]",
        "[action]",
        "[absent]",
        "[times]",
        "[outcome]",
        "[index]",
        "[scene]",
    ];
    for problem in &p {
        assert!(
            known.iter().any(|k| problem.starts_with(k)),
            "no rule named: {problem}"
        );
    }
}

#[test]
fn unknown_fields_are_warnings_that_name_the_topic_and_path() {
    let dir = tempfile::tempdir().unwrap();
    let src = good_file(dir.path());
    let r = validate_file(&src);
    assert!(r.warnings.is_empty(), "{:?}", r.warnings);
    let dst = dir.path().join("extra.mcap");
    let mut edit = Edit {
        topic: Some((topics::ACTION, |v| {
            v["confidence"] = 0.9.into();
        })),
        ..Edit::default()
    };
    rewrite(&src, &dst, &mut edit).unwrap();
    let r = validate_file(&dst);
    assert!(r.is_valid(), "{:?}", r.problems);
    let w = r.warnings.join("\n");
    assert!(
        w.contains("[fields] /cleartrace/step/action: confidence is not a field"),
        "{w}"
    );
    assert!(
        w.contains(&format!(
            "is not a field of format {};",
            cleartrace_schemas::FORMAT_VERSION
        )),
        "{w}"
    );

    // A file of an older version is told about its own version.
    let old = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../fixtures/compat-1.0/success.mcap");
    let dst = dir.path().join("extra-1.0.mcap");
    rewrite(&old, &dst, &mut edit).unwrap();
    let w = validate_file(&dst).warnings.join("\n");
    assert!(
        w.contains("confidence is not a field of format 1.0, which the file declares"),
        "{w}"
    );
}

#[test]
fn an_incomplete_step_is_reported_once() {
    struct DropTrajectory;
    impl Editor for DropTrajectory {
        fn message(&mut self, topic: &str, seq: u32, data: Vec<u8>) -> Option<Vec<u8>> {
            (topic != topics::TRAJECTORY || seq != 1).then_some(data)
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let src = good_file(dir.path());
    let dst = dir.path().join("incomplete.mcap");
    rewrite(&src, &dst, &mut DropTrajectory).unwrap();
    let p = validate_file(&dst).problems;
    assert!(
        has(
            &p,
            "[steps] step 1 is incomplete: no /cleartrace/step/trajectory"
        ),
        "{p:?}"
    );
    assert!(!has(&p, "missing"), "{p:?}");
}
