//! Replay: the golden episodes replay identically, and a change to physics,
//! skills, prompt or parser shows up as a divergence at the right step and
//! in the right stream.

use std::path::PathBuf;

use cleartrace_replay::replay::{replay_file, ReplayMode, ReplayOptions, Stream, Verdict};

fn golden() -> Vec<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/episodes");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    v.sort();
    v
}

fn fixture(prefix: &str) -> PathBuf {
    golden()
        .into_iter()
        .find(|p| p.file_name().unwrap().to_string_lossy().starts_with(prefix))
        .unwrap()
}

fn check_all(repetitions: usize) {
    let files = golden();
    assert!(files.len() >= 30, "{} golden episodes", files.len());
    for rep in 0..repetitions {
        for f in &files {
            for mode in [
                ReplayMode::Strict,
                ReplayMode::Sequential,
                ReplayMode::Actions,
            ] {
                if rep > 0 && mode != ReplayMode::Strict {
                    continue;
                }
                let r = replay_file(
                    f,
                    &ReplayOptions {
                        mode,
                        ..ReplayOptions::default()
                    },
                );
                assert!(
                    matches!(r.verdict, Verdict::Identical { .. }),
                    "{} ({mode:?}, repetition {rep}): {:?}",
                    f.display(),
                    r.verdict
                );
            }
        }
    }
}

#[test]
fn every_golden_episode_replays_identically_three_times() {
    check_all(3);
}

#[test]
#[ignore = "stress: 100 repetitions, run with --ignored"]
fn every_golden_episode_replays_identically_a_hundred_times() {
    check_all(100);
}

fn diverged(
    prefix: &str,
    configure: fn(&mut cleartrace_replay::engine::EngineConfig),
) -> cleartrace_replay::replay::Divergence {
    let r = replay_file(
        &fixture(prefix),
        &ReplayOptions {
            configure: Some(configure),
            ..ReplayOptions::default()
        },
    );
    match r.verdict {
        Verdict::Diverged(d) => d,
        other => panic!("{prefix}: the change was not seen: {other:?}"),
    }
}

#[test]
fn a_changed_physics_parameter_diverges_in_the_state_stream() {
    let d = diverged("02-rubiks_cube-l2-01", |c| c.sim.clutter_friction = 0.8);
    assert_eq!(d.stream, Stream::State);
    assert_eq!(d.step, 0);
    assert!(d.tick.is_some(), "{d:?}");
}

#[test]
fn a_changed_skill_threshold_diverges_in_the_state_stream() {
    let d = diverged("02-rubiks_cube-l2-01", |c| {
        c.skills.contact_speed_m_s = 0.08
    });
    assert_eq!((d.stream, d.step), (Stream::State, 0), "{d:?}");
}

#[test]
fn a_changed_prompt_diverges_in_the_decision_stream_at_the_first_prompt() {
    let d = diverged("02-rubiks_cube-l2-01", |c| {
        c.prompt_note = Some("Prefer pulling.".into())
    });
    assert_eq!((d.stream, d.step), (Stream::Decision, 0), "{d:?}");
    assert!(d.what.contains("prompt differs"), "{}", d.what);
}

#[test]
fn a_changed_parser_diverges_in_the_decision_stream_at_the_step_it_parses_differently() {
    // Step 2 of this episode answered `pick`, which the recorded parser accepted as `grasp`.
    let d = diverged("12-rubiks_cube-l1-00", |c| c.parser.accept_aliases = false);
    assert_eq!((d.stream, d.step), (Stream::Decision, 2), "{d:?}");
    assert!(d.what.contains("action differs"), "{}", d.what);
}

#[test]
fn a_replay_written_out_carries_its_lineage() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("replayed.mcap");
    let src = fixture("07-lego_duplo");
    let r = replay_file(
        &src,
        &ReplayOptions {
            mode: ReplayMode::Sequential,
            out: Some(out.clone()),
            changes: vec!["none".into()],
            ..ReplayOptions::default()
        },
    );
    assert!(
        matches!(r.verdict, Verdict::Identical { steps: 5 }),
        "{:?}",
        r.verdict
    );
    assert!(r.real_time_factor > 1.0);
    let ep = cleartrace_record::read_episode(&out).unwrap();
    let l = ep.header.lineage.unwrap();
    assert_eq!(l.mode, "sequential");
    assert_eq!(
        l.source_episode_id,
        cleartrace_record::read_episode(&src)
            .unwrap()
            .header
            .episode_id
    );
    assert!(cleartrace_record::validate_file(&out).is_valid());
}

#[test]
fn a_damaged_or_missing_recording_is_an_error_verdict() {
    let r = replay_file(
        &PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/format/truncated.mcap"),
        &ReplayOptions::default(),
    );
    assert_eq!(r.verdict.exit_code(), 2);
    let r = replay_file(&PathBuf::from("no/such.mcap"), &ReplayOptions::default());
    assert!(matches!(r.verdict, Verdict::Error { .. }));
}

/// A step message that does not decode is named, as `validate` names it,
/// not reported as a step count that differs.
#[test]
fn a_message_that_does_not_decode_is_named_not_counted() {
    struct BreakTrajectory;
    impl cleartrace_record::rewrite::Editor for BreakTrajectory {
        fn message(&mut self, topic: &str, seq: u32, data: Vec<u8>) -> Option<Vec<u8>> {
            Some(
                if topic == cleartrace_schemas::topics::TRAJECTORY && seq == 0 {
                    br#"{"samples": "not a list"}"#.to_vec()
                } else {
                    data
                },
            )
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let broken = dir.path().join("broken.mcap");
    cleartrace_record::rewrite::rewrite(&fixture("00-"), &broken, &mut BreakTrajectory).unwrap();
    let problems = cleartrace_record::validate_file(&broken).problems;
    assert!(!problems.is_empty());
    let r = replay_file(&broken, &ReplayOptions::default());
    assert_eq!(r.verdict.exit_code(), 2, "{:?}", r.verdict);
    let Verdict::Error { message } = &r.verdict else {
        panic!("{:?}", r.verdict)
    };
    let decode = problems
        .iter()
        .find(|p| p.contains(cleartrace_schemas::topics::TRAJECTORY))
        .unwrap_or_else(|| panic!("{problems:?}"));
    assert!(
        message.contains(decode.as_str()),
        "{message} / {problems:?}"
    );
    assert!(message.contains("broken.mcap"), "{message}");
    assert!(!message.contains("steps, recorded"), "{message}");
}

#[test]
fn what_if_trials_are_recorded_with_lineage_and_repeat_for_a_seed() {
    use cleartrace_replay::replay::{what_if, WhatIf};
    let dir = tempfile::tempdir().unwrap();
    let run = |sub: &str| {
        let w = WhatIf {
            recorded_actions: false,
            method: None,
            planner: None,
            planner_name: "heuristic".into(),
            pose_sigma_m: 0.005,
            trials: 3,
            seed: 9,
            out_dir: dir.path().join(sub),
        };
        what_if(&fixture("02-rubiks_cube-l2-01"), &w).unwrap()
    };
    let a = run("a");
    let b = run("b");
    assert_eq!(a.trials.len(), 3);
    assert_eq!(
        a.trials
            .iter()
            .map(|t| (t.success, t.steps))
            .collect::<Vec<_>>(),
        b.trials
            .iter()
            .map(|t| (t.success, t.steps))
            .collect::<Vec<_>>()
    );
    assert!(a.interval.0 <= a.interval.1);
    for t in &a.trials {
        let ep = cleartrace_record::read_episode(&t.path).unwrap();
        let l = ep.header.lineage.unwrap();
        assert_eq!(l.mode, "what-if");
        assert!(
            l.changes.iter().any(|c| c.starts_with("poses:sigma=0.005")),
            "{:?}",
            l.changes
        );
        // The noise moved the scene.
        assert_ne!(
            ep.header.scene,
            cleartrace_record::read_episode(fixture("02-rubiks_cube-l2-01"))
                .unwrap()
                .header
                .scene
        );
    }
    let w = WhatIf {
        recorded_actions: false,
        method: Some(cleartrace_schemas::Method::NoVlm),
        planner: None,
        planner_name: "heuristic".into(),
        pose_sigma_m: 0.0,
        trials: 1,
        seed: 0,
        out_dir: dir.path().join("m"),
    };
    let r = what_if(&fixture("05-potted_meat_can"), &w).unwrap();
    assert_eq!(r.trials[0].steps, 1);
}

#[test]
fn an_external_episode_is_compared_with_the_simulation_step_by_step() {
    let dir = tempfile::tempdir().unwrap();
    let real = ingested(dir.path());
    let gap = cleartrace_replay::replay::sim_to_real(&real, &dir.path().join("sim.mcap")).unwrap();
    assert_eq!(gap.len(), 4);
    assert!(gap.iter().all(|g| g.real_success));
    assert_eq!(gap[3].action, "grasp()");
    let sim = cleartrace_record::read_episode(dir.path().join("sim.mcap")).unwrap();
    assert_eq!(sim.header.lineage.unwrap().mode, "sim-to-real");
    assert_eq!(sim.header.source, cleartrace_schemas::Source::Sim);
}

/// Re-planning a real episode: while the new planner chooses the recorded
/// actions nothing is simulated; from the first one it changes, the
/// simulation carries the episode on from what that step observed, with the
/// recorded steps before it as the prompt's history, labelled as such.
#[test]
fn a_real_episode_is_re_planned_as_a_simulated_continuation_from_its_first_changed_step() {
    use cleartrace_replay::planners::{PlannerChoice, PlannerSpec};
    use cleartrace_replay::replan::{replan, Replan, Verdict};
    let dir = tempfile::tempdir().unwrap();
    let real = ingested(dir.path());
    let recorded = cleartrace_record::read_episode(&real).unwrap();
    let script = |name: &str, lines: &[&str]| {
        let p = dir.path().join(name);
        std::fs::write(&p, lines.join("\n")).unwrap();
        let mut spec = PlannerSpec::new(PlannerChoice::Scripted);
        spec.script = Some(p);
        Replan {
            planner: spec,
            planner_name: "scripted".into(),
            prompt: cleartrace_replay::prompt::PromptTemplate::builtin(),
            out_dir: dir.path().join(name).with_extension("out"),
        }
    };
    let push = |side: &str| {
        format!(r#"{{"action":"push","args":{{"side":"{side}","dist_m":0.05}},"reason":"r"}}"#)
    };
    let grasp = r#"{"action":"grasp","args":{},"reason":"r"}"#;

    // The same choices: kept, nothing simulated.
    let same = script(
        "same",
        &[&push("left"), &push("center"), &push("right"), grasp],
    );
    let kept = replan(&real, &same).unwrap();
    assert_eq!(kept.verdict, Verdict::Kept);
    assert_eq!((kept.steps_simulated, kept.planner_calls), (0, 4));
    assert!(kept.simulated_from_step.is_none() && kept.path.is_none());

    // A grasp where the recording pushed right, at step 2.
    let early = script(
        "early",
        &[&push("left"), &push("center"), grasp, grasp, grasp],
    );
    let r = replan(&real, &early).unwrap();
    assert_ne!(r.verdict, Verdict::Kept);
    assert_eq!(r.changed_step, Some(2));
    assert_eq!(r.simulated_from_step, Some(2));
    assert_eq!(r.recorded_action.as_deref(), Some("push(right, 0.050)"));
    assert_eq!(r.new_action.as_deref(), Some("grasp()"));
    assert_eq!(r.steps_full_run, 2 + r.steps_simulated);
    let branch = cleartrace_record::read_episode(r.path.as_ref().unwrap()).unwrap();
    assert_eq!(branch.header.source, cleartrace_schemas::Source::Sim);
    let lineage = branch.header.lineage.as_ref().unwrap();
    assert_eq!(lineage.source_episode_id, recorded.header.episode_id);
    assert!(
        lineage
            .changes
            .iter()
            .any(|c| c.starts_with("simulated_continuation_from_step=2")),
        "{:?}",
        lineage.changes
    );
    // Its first step is the changed one, asked with the recorded history.
    let first = &branch.steps[0];
    assert_eq!(
        first.action.action,
        Some(cleartrace_schemas::Action::Grasp {})
    );
    let text: String = first
        .prompt
        .messages
        .iter()
        .flat_map(|m| &m.content)
        .filter_map(|c| match c {
            cleartrace_schemas::ContentPart::Text { text } => Some(text.as_str()),
            _ => None,
        })
        .collect();
    assert!(text.contains("Step 2."), "{text}");
    assert!(
        text.contains("push(left") && text.contains("push(center"),
        "{text}"
    );
    // The objects start where step 2 observed them.
    let seen = &recorded.steps[2].observation.objects;
    for o in &branch.steps[0].observation.objects {
        let d = seen.iter().find(|d| d.name == o.name).unwrap();
        let (a, b) = (
            o.world_from_object.translation_m,
            d.world_from_object.translation_m,
        );
        assert!(
            (a[0] - b[0]).abs() < 0.01 && (a[1] - b[1]).abs() < 0.01,
            "{}: {a:?} against {b:?}",
            o.name
        );
    }
}

/// The real episode of the format fixtures, ingested into `dir`.
fn ingested(dir: &std::path::Path) -> PathBuf {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/format/ingest");
    let real = dir.join("real.mcap");
    let opts = cleartrace_record::IngestOptions {
        images_dir: Some(root.join("images")),
        max_line_bytes: None,
    };
    cleartrace_record::ingest_jsonl(root.join("episode.jsonl"), &real, &opts).unwrap();
    real
}
