//! Replay: the golden episodes replay identically, and a change to physics,
//! skills, prompt or parser shows up as a divergence at the right step and
//! in the right stream.

use std::path::PathBuf;

use cleartrace_replay::replay::{replay_file, ReplayMode, ReplayOptions, Stream, Verdict};

fn golden() -> Vec<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/episodes");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|x| x == "mcap")).collect();
    v.sort();
    v
}

fn fixture(prefix: &str) -> PathBuf {
    golden().into_iter().find(|p| p.file_name().unwrap().to_string_lossy().starts_with(prefix)).unwrap()
}

fn check_all(repetitions: usize) {
    let files = golden();
    assert!(files.len() >= 30, "{} golden episodes", files.len());
    for rep in 0..repetitions {
        for f in &files {
            for mode in [ReplayMode::Strict, ReplayMode::Sequential, ReplayMode::Actions] {
                if rep > 0 && mode != ReplayMode::Strict {
                    continue;
                }
                let r = replay_file(f, &ReplayOptions { mode, ..ReplayOptions::default() });
                assert!(matches!(r.verdict, Verdict::Identical { .. }), "{} ({mode:?}, repetition {rep}): {:?}", f.display(), r.verdict);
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

fn diverged(prefix: &str, configure: fn(&mut cleartrace_replay::engine::EngineConfig)) -> cleartrace_replay::replay::Divergence {
    let r = replay_file(&fixture(prefix), &ReplayOptions { configure: Some(configure), ..ReplayOptions::default() });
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
    let d = diverged("02-rubiks_cube-l2-01", |c| c.skills.contact_speed_m_s = 0.08);
    assert_eq!((d.stream, d.step), (Stream::State, 0), "{d:?}");
}

#[test]
fn a_changed_prompt_diverges_in_the_decision_stream_at_the_first_prompt() {
    let d = diverged("02-rubiks_cube-l2-01", |c| c.prompt_note = Some("Prefer pulling.".into()));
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
    let src = fixture("05-potted_meat_can");
    let r = replay_file(&src, &ReplayOptions { mode: ReplayMode::Sequential, out: Some(out.clone()), changes: vec!["none".into()], ..ReplayOptions::default() });
    assert!(matches!(r.verdict, Verdict::Identical { steps: 5 }), "{:?}", r.verdict);
    assert!(r.real_time_factor > 1.0);
    let ep = cleartrace_record::read_episode(&out).unwrap();
    let l = ep.header.lineage.unwrap();
    assert_eq!(l.mode, "sequential");
    assert_eq!(l.source_episode_id, cleartrace_record::read_episode(&src).unwrap().header.episode_id);
    assert!(cleartrace_record::validate_file(&out).is_valid());
}

#[test]
fn a_damaged_or_missing_recording_is_an_error_verdict() {
    let r = replay_file(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/format/truncated.mcap"), &ReplayOptions::default());
    assert_eq!(r.verdict.exit_code(), 2);
    let r = replay_file(&PathBuf::from("no/such.mcap"), &ReplayOptions::default());
    assert!(matches!(r.verdict, Verdict::Error { .. }));
}
