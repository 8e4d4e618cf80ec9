use std::path::{Path, PathBuf};

use cleartrace_record::{read_episode, validate_file};
use cleartrace_replay::engine::{run_episode, EngineConfig};
use cleartrace_replay::heuristic::Heuristic;
use cleartrace_replay::source::{FaultInjection, Scripted};
use cleartrace_schemas::{ErrorCode, Method, Termination};
use cleartrace_sim::bench::read_scene;

fn scene(name: &str) -> cleartrace_schemas::SceneConfig {
    read_scene(
        &Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../fixtures/clutter-bench")
            .join(name),
    )
    .unwrap()
}

fn out(dir: &tempfile::TempDir, name: &str) -> PathBuf {
    dir.path().join(name)
}

#[test]
fn a_heuristic_level3_episode_records_end_to_end_and_validates() {
    let dir = tempfile::tempdir().unwrap();
    let path = out(&dir, "full.mcap");
    let s = scene("mug-l3-00.json");
    let report = run_episode(
        &s,
        &mut Heuristic::new(),
        &EngineConfig::new(Method::Full, "test/mug-l3-00-full"),
        &path,
    )
    .unwrap();
    let v = validate_file(&path);
    assert!(v.is_valid(), "{:?}", v.problems);
    assert!(report.outcome.steps >= 1);
    let ep = read_episode(&path).unwrap();
    // The reasoning names the clutter around the target.
    assert!(
        ep.steps[0].action.reason.contains("mm from the mug"),
        "{}",
        ep.steps[0].action.reason
    );
}

#[test]
fn the_heuristic_clears_before_it_grasps_when_there_is_room() {
    let dir = tempfile::tempdir().unwrap();
    let path = out(&dir, "clear.mcap");
    let s = scene("rubiks_cube-l2-01.json");
    let report = run_episode(
        &s,
        &mut Heuristic::new(),
        &EngineConfig::new(Method::Full, "test/rubiks_cube-l2-01-full"),
        &path,
    )
    .unwrap();
    let v = validate_file(&path);
    assert!(v.is_valid(), "{:?}", v.problems);
    let ep = read_episode(&path).unwrap();
    assert_eq!(ep.steps.len() as u32, report.outcome.steps);
    assert!(report.outcome.steps >= 1);
    // Every step carries the real prompt, the heuristic's JSON reply and a reason.
    for st in &ep.steps {
        assert_eq!(
            st.prompt.template_version,
            cleartrace_replay::prompt::PromptTemplate::builtin().version()
        );
        assert!(st
            .vlm
            .raw_reply
            .as_deref()
            .is_some_and(|r| r.contains("\"reason\"")));
        assert!(st.action.action.is_some(), "{:?}", st.action.error);
        assert!(!st.action.reason.is_empty());
        assert!(st.image.data.starts_with(b"\x89PNG"));
    }
    // A level-3 scene is cluttered: the planner clears before it grasps.
    let first = ep.steps[0].action.action.as_ref().unwrap().kind();
    assert_ne!(
        first,
        cleartrace_schemas::ActionKind::Grasp,
        "{}",
        ep.steps[0].action.reason
    );
}

#[test]
fn the_same_scene_and_replies_give_identical_digests() {
    let dir = tempfile::tempdir().unwrap();
    let s = scene("apple-l2-03.json");
    let digests = |name: &str| {
        let p = out(&dir, name);
        run_episode(
            &s,
            &mut Heuristic::new(),
            &EngineConfig::new(Method::Full, "d"),
            &p,
        )
        .unwrap();
        read_episode(&p)
            .unwrap()
            .steps
            .iter()
            .flat_map(|s| s.trajectory.samples.iter().map(|x| x.digest))
            .collect::<Vec<_>>()
    };
    let a = digests("a.mcap");
    assert!(!a.is_empty());
    assert_eq!(a, digests("b.mcap"));
}

#[test]
fn no_vlm_grasps_once_and_no_replan_follows_its_plan() {
    let dir = tempfile::tempdir().unwrap();
    let s = scene("pear-l3-01.json");
    let p = out(&dir, "novlm.mcap");
    let r = run_episode(
        &s,
        &mut Heuristic::new(),
        &EngineConfig::new(Method::NoVlm, "n"),
        &p,
    )
    .unwrap();
    assert_eq!(r.outcome.steps, 1);
    let ep = read_episode(&p).unwrap();
    assert_eq!(
        ep.header.planner.kind,
        cleartrace_schemas::PlannerKind::None
    );
    assert!(validate_file(&p).is_valid());

    let p = out(&dir, "noreplan.mcap");
    let r = run_episode(
        &s,
        &mut Heuristic::new(),
        &EngineConfig::new(Method::NoReplan, "r"),
        &p,
    )
    .unwrap();
    let ep = read_episode(&p).unwrap();
    assert!(validate_file(&p).is_valid());
    // One request: the plan; later steps replay its items without prompting.
    assert!(ep.steps[0]
        .vlm
        .raw_reply
        .as_deref()
        .unwrap()
        .starts_with('['));
    for st in &ep.steps[1..] {
        assert!(st.prompt.messages.is_empty());
    }
    assert!(matches!(
        r.outcome.termination,
        Termination::Success
            | Termination::PlanExhausted
            | Termination::ObstacleKnockedOut
            | Termination::TargetKnockedOut
    ));
}

#[test]
fn rejected_replies_become_feedback_and_end_the_episode_as_a_planner_failure() {
    let dir = tempfile::tempdir().unwrap();
    let s = scene("rubiks_cube-l1-00.json");
    let replies = vec![
        "not json".to_string(),
        r#"{"action": "teleport", "args": {}}"#.into(),
        r#"{"action": "push", "args": {"side": "left", "dist_m": 3.0}}"#.into(),
        "```\n{\"action\": \"move_to\", \"args\": {\"name\": \"banana\"}}\n```".into(),
        "".into(),
    ];
    let p = out(&dir, "bad.mcap");
    let r = run_episode(
        &s,
        &mut Scripted::new(replies),
        &EngineConfig::new(Method::Full, "bad"),
        &p,
    )
    .unwrap();
    assert_eq!(r.outcome.termination, Termination::PlannerFailure);
    let ep = read_episode(&p).unwrap();
    let codes: Vec<_> = ep
        .steps
        .iter()
        .map(|s| s.action.error.as_ref().unwrap().code)
        .collect();
    assert_eq!(
        codes,
        vec![
            ErrorCode::InvalidJson,
            ErrorCode::UnknownAction,
            ErrorCode::OutOfRange,
            ErrorCode::UnknownObject,
            ErrorCode::EmptyReply
        ]
    );
    // The next prompt carries the previous rejection as feedback.
    let text = serde_json::to_string(&ep.steps[3].prompt.messages).unwrap();
    assert!(
        text.contains("invalid args: dist_m 3 outside (0, 0.2]"),
        "{text}"
    );
    // Nothing moved: rejected replies do not step the world.
    assert!(ep.steps.iter().all(|s| s.trajectory.samples.is_empty()));
    assert!(validate_file(&p).is_valid());
}

#[test]
fn fault_injection_is_recorded_and_recovered_from() {
    let dir = tempfile::tempdir().unwrap();
    let s = scene("apple-l3-02.json");
    let p = out(&dir, "fault.mcap");
    let mut planner = FaultInjection::new(Box::new(Heuristic::new()), 0.5, 3);
    run_episode(&s, &mut planner, &EngineConfig::new(Method::Full, "f"), &p).unwrap();
    let ep = read_episode(&p).unwrap();
    assert_eq!(
        ep.header.planner.kind,
        cleartrace_schemas::PlannerKind::FaultInjected
    );
    assert_eq!(
        ep.header
            .planner
            .settings
            .get("fault.rate")
            .map(String::as_str),
        Some("0.5")
    );
    assert!(validate_file(&p).is_valid());
}

#[test]
fn a_recording_is_a_cache_that_reproduces_the_episode() {
    use cleartrace_replay::source::{Cache, MissPolicy, Planner};
    let dir = tempfile::tempdir().unwrap();
    let s = scene("rubiks_cube-l2-01.json");
    let first = out(&dir, "first.mcap");
    let mut h = Heuristic::new();
    let request = h.request();
    run_episode(&s, &mut h, &EngineConfig::new(Method::Full, "c"), &first).unwrap();
    let ep = read_episode(&first).unwrap();
    let mut cache = Cache::new(MissPolicy::Fail, None, request);
    cache.add_episode(&ep.steps);
    assert_eq!(cache.len(), ep.steps.len());
    let second = out(&dir, "second.mcap");
    run_episode(
        &s,
        &mut cache,
        &EngineConfig::new(Method::Full, "c"),
        &second,
    )
    .unwrap();
    let again = read_episode(&second).unwrap();
    assert_eq!(again.steps.len(), ep.steps.len());
    for (a, b) in ep.steps.iter().zip(&again.steps) {
        assert_eq!(b.vlm.cache, cleartrace_schemas::CacheStatus::Hit);
        assert_eq!(a.vlm.raw_reply, b.vlm.raw_reply);
        assert_eq!(a.prompt.sha256, b.prompt.sha256);
        assert_eq!(a.trajectory.final_digest, b.trajectory.final_digest);
    }
}

/// The built-in prompt is named by its SHA-256 like a file, and its text
/// travels in the header; a recording of an earlier build, which named it
/// a bare `adaclear-v1` and did not carry it, still replays identically.
#[test]
fn the_built_in_prompt_is_recorded_with_its_hash_and_older_recordings_still_replay() {
    use cleartrace_replay::prompt::{PromptTemplate, BUILTIN_TEMPLATE};
    use cleartrace_replay::replay::{replay_file, ReplayOptions, Verdict};
    let dir = tempfile::tempdir().unwrap();
    let s = scene("mug-l2-00.json");
    let sha = cleartrace_schemas::sha256_hex(BUILTIN_TEMPLATE.as_bytes());
    let version = format!("adaclear-v1 sha256:{sha}");
    assert_eq!(PromptTemplate::builtin().version(), version);

    let now = out(&dir, "now.mcap");
    run_episode(
        &s,
        &mut Heuristic::new(),
        &EngineConfig::new(Method::Full, "now"),
        &now,
    )
    .unwrap();
    let ep = read_episode(&now).unwrap();
    assert_eq!(
        ep.header.planner.prompt_template_version.as_deref(),
        Some(version.as_str())
    );
    assert_eq!(
        ep.header
            .settings
            .get("prompt.template")
            .map(String::as_str),
        Some(BUILTIN_TEMPLATE)
    );
    assert!(ep
        .steps
        .iter()
        .all(|st| st.prompt.template_version == version));

    let mut old_config = EngineConfig::new(Method::Full, "before");
    old_config.prompt = PromptTemplate::builtin_unhashed();
    let before = out(&dir, "before.mcap");
    run_episode(&s, &mut Heuristic::new(), &old_config, &before).unwrap();
    let old = read_episode(&before).unwrap();
    assert_eq!(
        old.header.planner.prompt_template_version.as_deref(),
        Some("adaclear-v1")
    );
    assert!(!old.header.settings.contains_key("prompt.template"));
    // The same messages either way: the name is not part of the request.
    for (a, b) in ep.steps.iter().zip(&old.steps) {
        assert_eq!(a.prompt.sha256, b.prompt.sha256);
        assert_eq!(a.vlm.cache_key, b.vlm.cache_key);
    }
    for path in [&now, &before] {
        let r = replay_file(path, &ReplayOptions::default());
        assert!(
            matches!(r.verdict, Verdict::Identical { .. }),
            "{}: {:?}",
            path.display(),
            r.verdict
        );
    }
}

/// The heuristic, saying that it reads the image: the engine then renders
/// and encodes each frame before asking, as for a VLM.
struct LooksAtTheImage(Heuristic);

impl cleartrace_replay::source::Planner for LooksAtTheImage {
    fn kind(&self) -> cleartrace_schemas::PlannerKind {
        cleartrace_replay::source::Planner::kind(&self.0)
    }
    fn request(&self) -> cleartrace_schemas::VlmRequest {
        cleartrace_replay::source::Planner::request(&self.0)
    }
    fn respond(
        &mut self,
        req: &cleartrace_replay::source::PlanRequest<'_>,
    ) -> cleartrace_replay::source::Reply {
        assert!(
            req.image_png.starts_with(b"\x89PNG"),
            "asked without the image"
        );
        self.0.respond(req)
    }
}

/// The heuristic as it is (it does not read the image), checking that it is
/// asked before the frame exists.
struct AskedBeforeTheFrame(Heuristic, u32);

impl cleartrace_replay::source::Planner for AskedBeforeTheFrame {
    fn kind(&self) -> cleartrace_schemas::PlannerKind {
        cleartrace_replay::source::Planner::kind(&self.0)
    }
    fn request(&self) -> cleartrace_schemas::VlmRequest {
        cleartrace_replay::source::Planner::request(&self.0)
    }
    fn reads_image(&self) -> bool {
        cleartrace_replay::source::Planner::reads_image(&self.0)
    }
    fn respond(
        &mut self,
        req: &cleartrace_replay::source::PlanRequest<'_>,
    ) -> cleartrace_replay::source::Reply {
        assert!(req.image_png.is_empty(), "the frame was rendered first");
        self.1 += 1;
        self.0.respond(req)
    }
}

#[test]
fn a_frame_rendered_beside_the_physics_records_the_same_steps_as_one_rendered_first() {
    use cleartrace_replay::source::Planner;
    assert!(!Heuristic::new().reads_image());
    let dir = tempfile::tempdir().unwrap();
    // Two steps in `full` (a refused stroke, then a grasp: the second frame
    // is collected right after a skill that moved nothing).
    let s = scene("potted_meat_can-l3-02.json");
    for method in [Method::Full, Method::NoReplan, Method::NoVlm] {
        let config = EngineConfig::new(method, "test/beside");
        let (first, beside) = (out(&dir, "first.mcap"), out(&dir, "beside.mcap"));
        run_episode(&s, &mut LooksAtTheImage(Heuristic::new()), &config, &first).unwrap();
        let mut asked = AskedBeforeTheFrame(Heuristic::new(), 0);
        run_episode(&s, &mut asked, &config, &beside).unwrap();
        let (a, b) = (
            read_episode(&first).unwrap(),
            read_episode(&beside).unwrap(),
        );
        assert!(validate_file(&beside).is_valid());
        if method != Method::NoVlm {
            assert!(asked.1 >= 1, "{method:?}: the planner was never asked");
        }
        assert!(!a.steps.is_empty());
        assert_eq!(a.steps.len(), b.steps.len(), "{method:?}");
        for (x, y) in a.steps.iter().zip(&b.steps) {
            let (mut x, mut y) = (x.clone(), y.clone());
            // The wait for the planner is wall-clock time.
            (x.vlm.latency_s, y.vlm.latency_s) = (0.0, 0.0);
            assert!(y.image.data.starts_with(b"\x89PNG"));
            assert_eq!(
                y.observation.image,
                y.image.reference(&y.observation.image.topic)
            );
            assert!(!serde_json::to_string(&y.prompt.messages)
                .unwrap()
                .contains("pending"));
            assert_eq!(x, y, "{method:?}, step {}", x.step());
        }
        let (mut x, mut y) = (a.outcome.unwrap(), b.outcome.unwrap());
        (x.wall_time_s, y.wall_time_s) = (0.0, 0.0);
        assert_eq!(x, y, "{method:?}");
    }
}
