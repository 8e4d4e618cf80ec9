//! The lookahead planner and counterfactual branches.

use std::path::{Path, PathBuf};

use cleartrace_record::read_episode;
use cleartrace_replay::branch::{decisive_step, run_branch, Continuation};
use cleartrace_replay::compare::{compare, CompareOptions};
use cleartrace_replay::engine::{run_episode, EngineConfig};
use cleartrace_replay::heuristic::Heuristic;
use cleartrace_replay::lookahead::{candidates, observed_scene, Lookahead, LookaheadParams};
use cleartrace_replay::replay::{replay_file, ReplayOptions, Verdict};
use cleartrace_replay::source::Scripted;
use cleartrace_schemas::{Action, Method, PlannerKind, Termination};
use cleartrace_sim::bench::read_scene;

fn repo(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(rel)
}

fn scene(name: &str) -> cleartrace_schemas::SceneConfig {
    read_scene(&repo("fixtures/clutter-bench").join(name)).unwrap()
}

fn digests(path: &Path) -> Vec<(Option<Action>, u64)> {
    read_episode(path)
        .unwrap()
        .steps
        .iter()
        .map(|s| (s.action.action.clone(), s.trajectory.final_digest.0))
        .collect()
}

#[test]
fn the_lookahead_planner_is_deterministic_and_its_episodes_replay_identically() {
    let dir = tempfile::tempdir().unwrap();
    let s = scene("mug-l3-00.json");
    let cfg = EngineConfig::new(Method::Full, "test/mug-l3-00-lookahead");
    let (a, b) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
    // One thread and two: the choice must not depend on the thread count.
    let one = LookaheadParams {
        jobs: 1,
        ..LookaheadParams::default()
    };
    let two = LookaheadParams {
        jobs: 2,
        ..LookaheadParams::default()
    };
    run_episode(&s, &mut Lookahead::with_params(one), &cfg, &a).unwrap();
    run_episode(&s, &mut Lookahead::with_params(two), &cfg, &b).unwrap();
    assert_eq!(digests(&a), digests(&b));
    let ep = read_episode(&a).unwrap();
    assert_eq!(ep.header.planner.kind, PlannerKind::Lookahead);
    let reason = &ep.steps[0].action.reason;
    assert!(reason.starts_with("lookahead"), "{reason}");
    let r = replay_file(&a, &ReplayOptions::default());
    assert!(
        matches!(r.verdict, Verdict::Identical { .. }),
        "{:?}",
        r.verdict
    );
}

#[test]
fn the_lookahead_reason_names_the_candidates_it_compared() {
    // A scene where the direct grasp does not hold in the model: every
    // candidate is simulated and the best four are named with their scores.
    let s = scene("mug-l3-00.json");
    let la = Lookahead::new();
    let ep_objects: Vec<cleartrace_schemas::DetectedObject> = {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("e.mcap");
        run_episode(
            &s,
            &mut Scripted::new(vec!["{\"action\":\"grasp\"}".into()]),
            &EngineConfig {
                max_steps: 1,
                ..EngineConfig::new(Method::Full, "t")
            },
            &p,
        )
        .unwrap();
        read_episode(&p).unwrap().steps[0]
            .observation
            .objects
            .clone()
    };
    assert!(observed_scene("mug", &ep_objects).is_some());
    let (action, evals, why) = la.decide("mug", &ep_objects, &[]);
    assert!(!evals.is_empty());
    // The best-scored candidate is the choice, unless none holds the target
    // in the model and the heuristic chooses.
    if !why.contains("deferring to the heuristic") {
        assert_eq!(evals[0].action, action, "{why}");
    }
    if evals.len() > 1 {
        assert_eq!(evals.len(), candidates(&la.params.distances_m).len());
        assert!(
            why.contains("compared 19 candidates") || why.contains("none of 19 candidates"),
            "{why}"
        );
        assert!(evals.windows(2).all(|w| w[0].score >= w[1].score));
    } else {
        assert!(why.contains("a grasp now holds"), "{why}");
    }
}

#[test]
fn a_branch_at_step_0_with_the_recorded_action_reproduces_the_recording() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src.mcap");
    let s = scene("rubiks_cube-l2-01.json");
    run_episode(
        &s,
        &mut Heuristic::new(),
        &EngineConfig::new(Method::Full, "test/rubiks_cube-l2-01-full"),
        &src,
    )
    .unwrap();
    let ep = read_episode(&src).unwrap();
    let recorded = ep.steps[0].action.action.clone().unwrap();
    let out = dir.path().join("branch.mcap");
    let b = run_branch(&ep, 0, &recorded, Continuation::Heuristic, &out).unwrap();
    let branch = read_episode(&out).unwrap();
    let d = compare(&ep, &branch, CompareOptions::default());
    assert!(d.is_none(), "the branch diverged: {d:?}");
    assert_eq!(b.steps as usize, ep.steps.len());
    let lineage = branch.header.lineage.unwrap();
    assert_eq!(lineage.source_episode_id, ep.header.episode_id);
    assert_eq!(lineage.mode, "branch");
    assert!(lineage.changes.contains(&"branch_step=0".to_string()));
    assert!(lineage
        .changes
        .contains(&format!("replaced={}", recorded.display())));
}

#[test]
fn a_branch_replaces_the_action_and_keeps_the_prefix() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src.mcap");
    // Two invalid replies, then a grasp.
    run_episode(
        &scene("mug-l1-00.json"),
        &mut Scripted::new(vec![
            "not json".into(),
            "{\"action\":\"push\",\"side\":\"up\",\"dist_m\":0.1}".into(),
            "{\"action\":\"grasp\"}".into(),
        ]),
        &EngineConfig::new(Method::Full, "test/mug-l1-00-scripted"),
        &src,
    )
    .unwrap();
    let ep = read_episode(&src).unwrap();
    let out = dir.path().join("b.mcap");
    let b = run_branch(&ep, 1, &Action::Grasp {}, Continuation::Heuristic, &out).unwrap();
    let branch = read_episode(&out).unwrap();
    assert_eq!(b.replaced, None, "step 1 was a rejected reply");
    assert_eq!(branch.steps[0].vlm.raw_reply.as_deref(), Some("not json"));
    assert_eq!(branch.steps[1].action.action, Some(Action::Grasp {}));
    assert!(branch.steps[1]
        .action
        .reason
        .contains("counterfactual branch at step 1"));
}

#[test]
fn the_decisive_step_of_a_constructed_recoverable_failure_is_found() {
    // The direct grasp holds the mug in this scene; a planner that answers
    // in prose five times fails the episode. Replacing the last reply by a
    // grasp saves it: step 4 is decisive, and a grasp is the alternative.
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("prose.mcap");
    let s = scene("mug-l1-01.json");
    let r = run_episode(
        &s,
        &mut Scripted::new(vec!["I would grasp the mug.".into(); 5]),
        &EngineConfig::new(Method::Full, "test/mug-l1-01-prose"),
        &src,
    )
    .unwrap();
    assert_eq!(r.outcome.termination, Termination::PlannerFailure);
    let ep = read_episode(&src).unwrap();
    let d = decisive_step(&ep, Continuation::Heuristic, None, dir.path()).unwrap();
    assert_eq!(d.step, Some(4));
    // Every alternative is run at the decisive step; the best saving one
    // is named, every saving one is kept, the failed ones are not.
    assert_eq!(d.branches, d.tried_at_step, "one step searched");
    assert!(!d.saving.is_empty() && d.saving.iter().all(|b| b.success && b.path.exists()));
    let b = d.branch.unwrap();
    assert!(b.success);
    assert_eq!(b.steps, d.saving.iter().map(|b| b.steps).min().unwrap());
    assert!(
        d.saving.iter().any(|s| s.action == Action::Grasp {}),
        "the grasp saves it"
    );
    assert!(b.path.exists(), "the successful branch is kept");
    let kept = std::fs::read_dir(dir.path())
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .path()
                .to_string_lossy()
                .contains("-branch-")
        })
        .count();
    assert_eq!(kept, d.saving.len(), "failed branches are deleted");
}
