//! A regression suite is only as strong as what it compares: a single field
//! changed anywhere in a golden episode must be reported by replay at its
//! step, in its message, at its field path.
//!
//! `CLEARTRACE_MUTATIONS=500 cargo test --release -p cleartrace-replay --test mutations`
//! runs 500 random mutations (default: one per golden episode);
//! `CLEARTRACE_MUTATION_SEED` picks another sequence.

mod common;

use std::collections::BTreeSet;
use std::path::Path;

use cleartrace_record::{read_episode, validate_file, Episode};
use cleartrace_replay::compare::{
    field_rule, got_no_reply, CompareOptions, NOT_COMPARED, SERVED_FROM_THE_RECORDING,
};
use cleartrace_replay::replay::{replay_file, Divergence, ReplayOptions, Stream, Verdict};
use cleartrace_schemas::fields::{leaf_paths, Rule, Tree};
use cleartrace_schemas::{
    topics, EpisodeHeader, EpisodeOutcome, Observation, Prompt, SceneConfig, StepAction,
    StepOutcome, Trajectory, VlmExchange,
};
use cleartrace_sim::SplitMix64;
use common::{add, at, edit_file, field_of, fixture, golden, scratch, Target};

fn diverged(path: &Path) -> Divergence {
    let r = replay_file(path, &ReplayOptions::default());
    match r.verdict {
        Verdict::Diverged(d) => d,
        other => panic!("{}: the change was not seen: {other:?}", path.display()),
    }
}

fn samples_tick(ep: &Episode, step: usize) -> usize {
    let n = ep.steps[step].trajectory.samples.len();
    assert!(n > 2, "step {step} has {n} samples");
    250.min(n / 2)
}

#[test]
fn a_target_pose_moved_one_centimetre_is_named_at_its_sample() {
    let src = fixture("02-rubiks_cube-l2-01");
    let k = samples_tick(&read_episode(&src).unwrap(), 0);
    let dir = scratch();
    let dst = dir.path().join("moved.mcap");
    let field = format!("trajectory.samples[{k}].world_from_target.translation_m");
    edit_file(
        &src,
        &dst,
        Target::message(topics::TRAJECTORY, 0),
        &mut |t| add(at(t, &format!("{field}[0]")), 0.01),
    );
    let d = diverged(&dst);
    assert_eq!(
        (d.step, d.tick, d.stream, d.topic.as_str(), d.path.as_str()),
        (
            0,
            Some(k),
            Stream::State,
            topics::TRAJECTORY,
            field.as_str()
        ),
        "{d:?}"
    );
    assert_eq!((d.unit, d.tolerance), (Some("mm"), Some(1e-3)));
    assert!((d.difference.unwrap() - 10.0).abs() < 1e-6, "{d:?}");
    assert!(
        d.what.contains(&field) && d.what.contains("difference 10 mm"),
        "{}",
        d.what
    );
}

#[test]
fn a_joint_angle_changed_by_fifty_milliradians_is_named_at_its_sample() {
    let src = fixture("02-rubiks_cube-l2-01");
    let k = samples_tick(&read_episode(&src).unwrap(), 1);
    let dir = scratch();
    let dst = dir.path().join("joint.mcap");
    let field = format!("trajectory.samples[{k}].q_rad[0]");
    edit_file(
        &src,
        &dst,
        Target::message(topics::TRAJECTORY, 1),
        &mut |t| add(at(t, &field), 0.05),
    );
    let d = diverged(&dst);
    assert_eq!(
        (d.step, d.tick, d.topic.as_str(), d.path.as_str()),
        (1, Some(k), topics::TRAJECTORY, field.as_str()),
        "{d:?}"
    );
    assert_eq!((d.unit, d.tolerance), (Some("mrad"), Some(1e-3)));
    assert!((d.difference.unwrap() - 50.0).abs() < 1e-6, "{d:?}");
    assert!(d.what.contains("replayed"), "{}", d.what);
}

/// `q` turned by `yaw` about the world's +z.
fn yawed(q: [f64; 4], yaw: f64) -> [f64; 4] {
    let (s, c) = ((yaw / 2.0).sin(), (yaw / 2.0).cos());
    let [x, y, z, w] = q;
    // (0, 0, s, c) * (x, y, z, w)
    [c * x - s * y, c * y + s * x, c * z + s * w, c * w - s * z]
}

#[test]
fn an_obstacle_turned_by_half_a_radian_is_named_in_the_observation() {
    let src = fixture("07-lego_duplo-l2-06");
    let ep = read_episode(&src).unwrap();
    let objects = &ep.steps[1].observation.objects;
    let i = objects
        .iter()
        .position(|o| o.role == cleartrace_schemas::ObjectRole::Obstacle)
        .unwrap();
    let q = yawed(objects[i].world_from_object.rotation_xyzw, 0.5);
    let dir = scratch();
    let dst = dir.path().join("yaw.mcap");
    let field = format!("observation.objects[{i}].world_from_object.rotation_xyzw");
    edit_file(
        &src,
        &dst,
        Target::message(topics::OBSERVATION, 1),
        &mut |t| *at(t, &field) = Tree::of(&q).unwrap(),
    );
    let d = diverged(&dst);
    assert_eq!(
        (d.step, d.tick, d.stream, d.topic.as_str(), d.path.as_str()),
        (1, None, Stream::State, topics::OBSERVATION, field.as_str()),
        "{d:?}"
    );
    assert_eq!(d.unit, Some("mrad"));
    assert!((d.difference.unwrap() - 500.0).abs() < 1e-3, "{d:?}");
}

#[test]
fn an_obstacle_yaw_changed_in_the_header_scene_is_named_against_the_attachment() {
    let src = fixture("07-lego_duplo-l2-06");
    let dir = scratch();
    let dst = dir.path().join("scene-yaw.mcap");
    edit_file(&src, &dst, Target::message(topics::EPISODE, 0), &mut |t| {
        add(at(t, "header.scene.obstacles[0].pose.yaw_rad"), 0.5)
    });
    let d = diverged(&dst);
    assert_eq!(
        (d.step, d.stream, d.topic.as_str(), d.path.as_str()),
        (
            0,
            Stream::Setup,
            topics::SCENE_ATTACHMENT,
            "scene.obstacles[0].pose.yaw_rad"
        ),
        "{d:?}"
    );
    assert!((d.difference.unwrap() - 500.0).abs() < 1e-6, "{d:?}");
}

#[test]
fn a_changed_scene_attachment_alone_is_named() {
    let src = fixture("07-lego_duplo-l2-06");
    let dir = scratch();
    let dst = dir.path().join("attachment.mcap");
    edit_file(
        &src,
        &dst,
        Target::Attachment(topics::SCENE_ATTACHMENT.into()),
        &mut |t| add(at(t, "scene.obstacles[1].pose.yaw_rad"), 0.5),
    );
    let d = diverged(&dst);
    assert_eq!(
        (d.step, d.stream, d.topic.as_str(), d.path.as_str()),
        (
            0,
            Stream::Setup,
            topics::SCENE_ATTACHMENT,
            "scene.obstacles[1].pose.yaw_rad"
        ),
        "{d:?}"
    );
    let v = validate_file(&dst);
    assert!(
        v.problems.iter().any(|p| p.contains(
            "scene.json differs from the header's scene at scene.obstacles[1].pose.yaw_rad"
        )),
        "{:?}",
        v.problems
    );
}

#[test]
fn a_step_outcome_lift_changed_by_five_centimetres_is_named() {
    let src = fixture("07-lego_duplo-l2-06");
    let dir = scratch();
    let dst = dir.path().join("lift.mcap");
    edit_file(&src, &dst, Target::message(topics::OUTCOME, 3), &mut |t| {
        add(at(t, "outcome.target_lift_m"), 0.05)
    });
    let d = diverged(&dst);
    assert_eq!(
        (d.step, d.tick, d.topic.as_str(), d.path.as_str()),
        (3, None, topics::OUTCOME, "outcome.target_lift_m"),
        "{d:?}"
    );
    assert!((d.difference.unwrap() - 50.0).abs() < 1e-6, "{d:?}");
}

fn flip_success(t: &mut Tree) {
    let s = at(t, "episode_outcome.success");
    *s = Tree::Bool(*s != Tree::Bool(true));
}

#[test]
fn a_flipped_episode_success_is_named_with_or_without_a_matching_index() {
    let src = fixture("07-lego_duplo-l2-06");
    let steps = read_episode(&src).unwrap().steps.len() as u32;
    let dir = scratch();
    for rewrite_index in [false, true] {
        let dst = dir.path().join(format!("success-{rewrite_index}.mcap"));
        let mut index_edit = |i: &mut cleartrace_schemas::EpisodeIndex| {
            if let Some(o) = i.outcome.as_mut() {
                o.success = o.success.map(|s| !s);
            }
        };
        let mut edit = flip_success;
        let mut e = common::OneField {
            target: Target::message(topics::EPISODE_OUTCOME, steps),
            edit: &mut edit,
            index: rewrite_index.then_some(
                &mut index_edit as &mut dyn FnMut(&mut cleartrace_schemas::EpisodeIndex),
            ),
            hits: 0,
        };
        cleartrace_record::rewrite::rewrite(&src, &dst, &mut e).unwrap();
        assert_eq!(e.hits, 1);
        let d = diverged(&dst);
        assert_eq!(
            (d.step, d.topic.as_str(), d.path.as_str()),
            (steps, topics::EPISODE_OUTCOME, "episode_outcome.success"),
            "{d:?}"
        );
        assert_eq!(
            (&d.recorded, &d.replayed),
            (&Tree::Bool(false), &Tree::Bool(true))
        );
        let v = validate_file(&dst);
        assert!(
            v.problems
                .iter()
                .any(|p| p.contains("success is false but termination is \"success\"")),
            "{:?}",
            v.problems
        );
        let index_flagged = v
            .problems
            .iter()
            .any(|p| p.contains("cleartrace.index has outcome.success = true"));
        assert_eq!(index_flagged, !rewrite_index, "{:?}", v.problems);
    }
}

#[test]
fn a_changed_feedback_text_names_the_field_and_both_texts() {
    let src = fixture("07-lego_duplo-l2-06");
    let dir = scratch();
    let dst = dir.path().join("feedback.mcap");
    edit_file(&src, &dst, Target::message(topics::OUTCOME, 0), &mut |t| {
        let m = at(t, "outcome.feedback.message");
        if let Tree::String(s) = m {
            s.push_str(" (edited)");
        }
    });
    let d = diverged(&dst);
    assert_eq!(d.path, "outcome.feedback.message", "{d:?}");
    assert!(
        d.what.contains("outcome.feedback.message") && d.what.contains("(edited)"),
        "{}",
        d.what
    );
}

#[test]
fn changed_image_bytes_and_a_changed_digest_are_named() {
    let src = fixture("02-rubiks_cube-l2-01");
    let dir = scratch();
    let dst = dir.path().join("image.mcap");
    edit_file(
        &src,
        &dst,
        Target::message(topics::CAMERA_RGB, 1),
        &mut |t| {
            let Tree::String(b64) = at(t, "image.data") else {
                panic!()
            };
            let mid = b64.len() / 2;
            let c = if &b64[mid..mid + 1] == "A" { "B" } else { "A" };
            b64.replace_range(mid..mid + 1, c);
        },
    );
    let d = diverged(&dst);
    assert_eq!(
        (d.step, d.topic.as_str(), d.path.as_str()),
        (1, topics::CAMERA_RGB, "image.data"),
        "{d:?}"
    );

    let dst = dir.path().join("digest.mcap");
    edit_file(
        &src,
        &dst,
        Target::message(topics::TRAJECTORY, 0),
        &mut |t| {
            let Tree::String(h) = at(t, "trajectory.samples[3].digest") else {
                panic!()
            };
            let last = if h.ends_with('0') { "1" } else { "0" };
            h.replace_range(15..16, last);
        },
    );
    let d = diverged(&dst);
    assert_eq!(
        (d.step, d.tick, d.path.as_str()),
        (0, Some(3), "trajectory.samples[3].digest"),
        "{d:?}"
    );
}

// ---- The property: a random single-field mutation of any compared field.

/// One message of a golden episode that a mutation may change.
struct Message {
    target: Target,
    root: &'static str,
    /// The step the divergence must be reported at.
    step: u32,
    topic: &'static str,
    json: Tree,
    no_reply: bool,
}

fn messages(ep: &Episode) -> Vec<Message> {
    let mut out = Vec::new();
    for (k, s) in ep.steps.iter().enumerate() {
        let k = k as u32;
        let no_reply = got_no_reply(s);
        let parts = [
            (topics::OBSERVATION, "observation", Tree::of(&s.observation)),
            (topics::PROMPT, "prompt", Tree::of(&s.prompt)),
            (topics::VLM, "vlm", Tree::of(&s.vlm)),
            (topics::ACTION, "action", Tree::of(&s.action)),
            (topics::TRAJECTORY, "trajectory", Tree::of(&s.trajectory)),
            (topics::OUTCOME, "outcome", Tree::of(&s.outcome)),
        ];
        for (topic, root, json) in parts {
            out.push(Message {
                target: Target::message(topic, k),
                root,
                step: k,
                topic,
                json: json.unwrap(),
                no_reply,
            });
        }
    }
    let n = ep.steps.len() as u32;
    out.push(Message {
        target: Target::message(topics::EPISODE_OUTCOME, n),
        root: "episode_outcome",
        step: n,
        topic: topics::EPISODE_OUTCOME,
        json: Tree::of(&ep.outcome).unwrap(),
        no_reply: ep.steps.last().is_some_and(got_no_reply),
    });
    out.push(Message {
        target: Target::message(topics::EPISODE, 0),
        root: "header",
        step: 0,
        topic: topics::EPISODE,
        json: Tree::of(&ep.header).unwrap(),
        no_reply: false,
    });
    let scene = ep
        .report
        .attachments
        .iter()
        .find(|(n, _)| n == topics::SCENE_ATTACHMENT)
        .map(|(_, b)| Tree::parse(b).unwrap())
        .unwrap();
    out.push(Message {
        target: Target::Attachment(topics::SCENE_ATTACHMENT.into()),
        root: "scene",
        step: 0,
        topic: topics::SCENE_ATTACHMENT,
        json: scene,
        no_reply: false,
    });
    out
}

fn under(field: &str, marked: &str) -> bool {
    field == marked
        || field
            .strip_prefix(marked)
            .is_some_and(|r| r.starts_with('.') || r.starts_with('['))
}

/// Whether a mutation of `field` must be reported at `field` itself.
fn reportable(field: &str, no_reply: bool) -> bool {
    let opts = CompareOptions::default();
    // Every member on the way must be compared, and the field itself exactly or within a tolerance.
    let mut prefix = String::new();
    for (i, ch) in field.char_indices() {
        if (ch == '.' || ch == '[') && i > 0 {
            prefix.clear();
            prefix.push_str(&field[..i]);
            if matches!(
                field_rule(&prefix, opts, no_reply),
                Rule::Skip | Rule::Presence
            ) {
                return false;
            }
        }
    }
    !matches!(
        field_rule(field, opts, no_reply),
        Rule::Skip | Rule::Presence
    ) && !NOT_COMPARED.iter().any(|(m, _)| under(field, m))
        && !SERVED_FROM_THE_RECORDING.iter().any(|m| under(field, m))
}

/// Whether the mutated JSON still decodes as its message type.
fn decodes(root: &str, t: &Tree) -> bool {
    let bytes = serde_json::to_vec(t).unwrap();
    fn ok<T: serde::de::DeserializeOwned>(b: &[u8]) -> bool {
        serde_json::from_slice::<T>(b).is_ok()
    }
    match root {
        "observation" => ok::<Observation>(&bytes),
        "prompt" => ok::<Prompt>(&bytes),
        "vlm" => ok::<VlmExchange>(&bytes),
        "action" => ok::<StepAction>(&bytes),
        "trajectory" => ok::<Trajectory>(&bytes),
        "outcome" => ok::<StepOutcome>(&bytes),
        "episode_outcome" => ok::<EpisodeOutcome>(&bytes),
        "header" => ok::<EpisodeHeader>(&bytes),
        "scene" => ok::<SceneConfig>(&bytes),
        _ => false,
    }
}

/// Every string an enum of the schemas may hold.
fn enum_words() -> Vec<String> {
    fn go(v: &serde_json::Value, out: &mut BTreeSet<String>) {
        match v {
            serde_json::Value::Object(m) => {
                if let Some(serde_json::Value::String(s)) = m.get("const") {
                    out.insert(s.clone());
                }
                if let Some(serde_json::Value::Array(xs)) = m.get("enum") {
                    out.extend(xs.iter().filter_map(|x| x.as_str().map(String::from)));
                }
                m.values().for_each(|x| go(x, out));
            }
            serde_json::Value::Array(xs) => xs.iter().for_each(|x| go(x, out)),
            _ => {}
        }
    }
    let mut out = BTreeSet::new();
    for (_, s) in cleartrace_schemas::schema::all() {
        go(&serde_json::to_value(&s).unwrap(), &mut out);
    }
    out.into_iter().collect()
}

fn is_hex(s: &str) -> bool {
    !s.is_empty() && s.bytes().all(|b| b.is_ascii_hexdigit())
}

/// Candidate new values for a leaf, in the order to try them.
fn mutations(v: &Tree, words: &[String], rng: &mut SplitMix64) -> Vec<Tree> {
    match v {
        Tree::Bool(b) => vec![Tree::Bool(!b)],
        Tree::Number(n) => {
            if let Some(u) = n.as_u64() {
                vec![Tree::Number((u + 1).into())]
            } else {
                let x = n.as_f64().unwrap();
                vec![Tree::Number(
                    serde_json::Number::from_f64(x + 0.01).unwrap(),
                )]
            }
        }
        Tree::String(s) if is_hex(s) && (s.len() == 16 || s.len() == 64) => {
            let mut t = s.clone();
            let last = if t.ends_with('0') { "1" } else { "0" };
            t.replace_range(t.len() - 1.., last);
            vec![Tree::String(t)]
        }
        Tree::String(s) => {
            let mut out = vec![Tree::String(format!("{s}~"))];
            if words.contains(s) {
                let mut w: Vec<&String> = words.iter().filter(|w| *w != s).collect();
                // Shuffle, so that every enum value is tried in turn over many cases.
                for i in (1..w.len()).rev() {
                    w.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
                }
                out.splice(0..0, w.into_iter().map(|x| Tree::String(x.clone())));
            }
            out
        }
        _ => Vec::new(),
    }
}

/// Where a mutation of `path` must be reported: poses are compared whole.
fn expected_path(path: &str) -> String {
    for whole in [".translation_m[", ".rotation_xyzw["] {
        if let Some(i) = path.rfind(whole) {
            if path[i..].matches('[').count() == 1 {
                return path[..i + whole.len() - 1].to_string();
            }
        }
    }
    path.to_string()
}

#[test]
fn a_random_single_field_mutation_is_reported_at_its_step_and_field() {
    let files = golden();
    let cases: usize = std::env::var("CLEARTRACE_MUTATIONS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(files.len());
    let seed: u64 = std::env::var("CLEARTRACE_MUTATION_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(12);
    let mut rng = SplitMix64::new(seed);
    let words = enum_words();
    let dir = scratch();
    let mut fields_seen = BTreeSet::new();
    let mut failures = Vec::new();
    for case in 0..cases {
        let src = &files[case % files.len()];
        let ep = read_episode(src).unwrap();
        let msgs = messages(&ep);
        // Draw a message, then a field of it, until a mutation of a compared field decodes.
        let mut drawn = None;
        for _ in 0..200 {
            let m = &msgs[(rng.next_u64() % msgs.len() as u64) as usize];
            let leaves: Vec<String> = leaf_paths(m.root, &m.json)
                .into_iter()
                .filter(|p| reportable(&field_of(p), m.no_reply))
                .collect();
            if leaves.is_empty() {
                continue;
            }
            let path = &leaves[(rng.next_u64() % leaves.len() as u64) as usize];
            let mut json = m.json.clone();
            let old = at(&mut json, path).clone();
            let new = mutations(&old, &words, &mut rng).into_iter().find(|v| {
                *at(&mut json, path) = v.clone();
                decodes(m.root, &json)
            });
            if let Some(new) = new {
                drawn = Some((m, path.clone(), new));
                break;
            }
        }
        let (m, path, new) = drawn.expect("a mutable field");
        let dst = dir.path().join(format!("case-{case}.mcap"));
        edit_file(src, &dst, m.target.clone(), &mut |t| {
            *at(t, &path) = new.clone()
        });
        let name = src.file_name().unwrap().to_string_lossy().into_owned();
        let label = format!(
            "case {case} (seed {seed}): {name} {} {path} := {}",
            m.topic,
            new.show(60)
        );
        fields_seen.insert(field_of(&path));
        let r = replay_file(&dst, &ReplayOptions::default());
        let want = expected_path(&path);
        match r.verdict {
            Verdict::Diverged(d) if d.step == m.step && d.topic == m.topic && d.path == want => {}
            other => failures.push(format!("{label}: got {other:?}")),
        }
        let _ = std::fs::remove_file(&dst);
    }
    eprintln!(
        "{cases} mutations over {} fields, {} missed",
        fields_seen.len(),
        failures.len()
    );
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
