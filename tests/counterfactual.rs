//! Counterfactual branching from the command line: `replay --branch`,
//! `analyze counterfactual` and its tables in the report.

mod common;
use common::{cleartrace, p, text};

fn ok(args: &[&str]) -> String {
    let o = cleartrace(args);
    assert_eq!(o.status.code(), Some(0), "{args:?}: {}", text(&o));
    text(&o)
}

#[test]
fn the_decisive_step_of_a_recoverable_failure_is_found_and_reported() {
    let dir = tempfile::tempdir().unwrap();
    // A planner that answers in prose: five rejected replies end the episode
    // as a planner failure, in a scene where the direct grasp holds the mug.
    let script = dir.path().join("prose.txt");
    std::fs::write(&script, "I would grasp the mug.\n".repeat(5)).unwrap();
    let run = dir.path().join("run");
    ok(&[
        "record",
        "--scenes",
        "fixtures/clutter-bench/mug-l1-01.json",
        "--planner",
        "scripted",
        "--script",
        p(&script),
        "--out",
        p(&run),
    ]);
    let episode = run.join("mug-l1-01-full.mcap");

    // Branches at the last step, a rejected reply: a grasp instead.
    let branches = dir.path().join("branches");
    let s = ok(&[
        "replay",
        p(&episode),
        "--branch",
        "4",
        "--candidates",
        "1",
        "--out",
        p(&branches),
    ]);
    assert!(s.contains("recorded failure in 5 steps"), "{s}");
    assert!(s.contains("(rejected)"), "{s}");
    assert!(
        s.lines()
            .any(|l| l.contains("grasp()") && l.contains("success")),
        "{s}"
    );
    // A step the episode does not have is refused, naming the file.
    let o = cleartrace(&["replay", p(&episode), "--branch", "9"]);
    assert_ne!(o.status.code(), Some(0));
    assert!(text(&o).contains("the episode has 5 steps"), "{}", text(&o));

    let cf = dir.path().join("cf");
    let s = ok(&["analyze", "counterfactual", p(&run), "-o", p(&cf)]);
    assert!(s.contains("1 of 1 failures recoverable"), "{s}");
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(cf.join("counterfactual.json")).unwrap()).unwrap();
    let row = &v["rows"][0];
    assert_eq!(row["decisive_step"], 4);
    assert_eq!(row["alternative"], "grasp()");
    // A scripted planner cannot be run again: no fragility.
    assert!(row["noisy_successes"].is_null(), "{row}");
    assert_eq!(row["root_cause"], "planner_format_failure");
    // Every alternative was tried at the decisive step; the one named is
    // the saving alternative that took the fewest steps, and each saving
    // branch is kept and valid.
    let saving = row["saving"].as_array().unwrap();
    assert!(
        !saving.is_empty() && saving.len() as u64 <= row["tried_at_step"].as_u64().unwrap(),
        "{row}"
    );
    let fewest = saving
        .iter()
        .map(|a| a["steps"].as_u64().unwrap())
        .min()
        .unwrap();
    let named = saving
        .iter()
        .find(|a| a["action"] == row["alternative"])
        .unwrap();
    assert_eq!(named["steps"].as_u64().unwrap(), fewest, "{row}");
    for a in saving {
        ok(&["validate", p(&cf.join(a["branch_file"].as_str().unwrap()))]);
    }
    let branch = cf.join(row["branch_file"].as_str().unwrap());
    ok(&["validate", p(&branch)]);
    let s = ok(&["inspect", p(&branch)]);
    assert!(s.contains("SUCCESS"), "{s}");
    // One numbering: `replay --branch` wrote the same alternative under the
    // same name.
    let name = std::path::Path::new(row["branch_file"].as_str().unwrap())
        .file_name()
        .unwrap()
        .to_owned();
    assert!(
        branches.join(&name).is_file(),
        "{name:?} not in replay --branch's output"
    );
    // The branch's replies are keyed apart from the parent's, and the
    // branch replays identically against its own.
    let parent = cleartrace_record::read_episode(&episode).unwrap();
    let b = cleartrace_record::read_episode(&branch).unwrap();
    for (x, y) in b.steps.iter().zip(&parent.steps) {
        assert_ne!(x.vlm.cache_key, y.vlm.cache_key, "step {}", x.step());
    }
    let s = ok(&["replay", p(&branch)]);
    assert!(s.contains("identical"), "{s}");

    let report = dir.path().join("report");
    ok(&[
        "analyze",
        "report",
        p(&run),
        "--counterfactual",
        p(&cf.join("counterfactual.json")),
        "-o",
        p(&report),
    ]);
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    assert!(md.contains("## Decisive mistakes"), "{md}");
    assert!(md.contains("| full | L1 | 1 | - | 1/1 = 1.00"), "{md}");
    assert!(md.contains("## Recoverable failures by root cause"), "{md}");
}

#[test]
fn the_knockout_bound_is_recorded_and_replays_use_it() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    ok(&[
        "record",
        "--scenes",
        "fixtures/clutter-bench/apple-l3-00.json",
        "--method",
        "no-vlm",
        "--knockout-bound",
        "table",
        "--out",
        p(&run),
    ]);
    let episode = run.join("apple-l3-00-no-vlm.mcap");
    let ep = cleartrace_record::read_episode(&episode).unwrap();
    assert_eq!(
        ep.header
            .settings
            .get("sim.table_region_half_m")
            .map(String::as_str),
        Some("0.6")
    );
    // The replay simulates with the recorded bound: identical, not diverged.
    let s = ok(&["replay", p(&episode)]);
    assert!(s.contains("identical"), "{s}");
    let o = cleartrace(&["record", "--knockout-bound", "0.01", "--out", p(&run)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o).contains("expected metres between 0.05 and 2, or `table`"),
        "{}",
        text(&o)
    );
}

/// `replay --replan`: a planner that agrees with the recording keeps every
/// episode and simulates nothing; one that differs branches at the first
/// step it differs, and its outcomes, step digests included, are those of a
/// full new run with that planner on the same scenes.
#[test]
fn replanning_keeps_what_agrees_and_branches_where_it_differs() {
    let dir = tempfile::tempdir().unwrap();
    let scenes = dir.path().join("scenes");
    std::fs::create_dir_all(&scenes).unwrap();
    for s in [
        "apple-l1-00",
        "mug-l2-04",
        "mini_soccer_ball-l2-03",
        "pear-l3-08",
    ] {
        std::fs::copy(
            common::root().join(format!("fixtures/clutter-bench/{s}.json")),
            scenes.join(format!("{s}.json")),
        )
        .unwrap();
    }
    // A scripted planner that pushes at every step, and the heuristic.
    let script = dir.path().join("push.txt");
    std::fs::write(
        &script,
        "{\"action\": \"push\", \"args\": {\"side\": \"left\", \"dist_m\": 0.05}, \"reason\": \"scripted\"}\n"
            .repeat(40),
    )
    .unwrap();
    let scripted = dir.path().join("scripted");
    ok(&[
        "record",
        "--scenes",
        p(&scenes),
        "--planner",
        "scripted",
        "--script",
        p(&script),
        "--out",
        p(&scripted),
    ]);
    let heuristic = dir.path().join("heuristic");
    ok(&[
        "record",
        "--scenes",
        p(&scenes),
        "--planner",
        "heuristic",
        "--out",
        p(&heuristic),
    ]);
    let episodes = |d: &std::path::Path| {
        let mut v: Vec<_> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
            .collect();
        v.sort();
        v
    };

    // The heuristic on its own recordings: every episode kept.
    let same = dir.path().join("same");
    let s = ok(&[
        "replay",
        p(&heuristic),
        "--replan",
        "--planner",
        "heuristic",
        "--out",
        p(&same),
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&s[s.find('{').unwrap()..]).unwrap();
    let eps = v["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), 4);
    for e in eps {
        assert_eq!(e["verdict"], "kept", "{e}");
        assert_eq!(e["steps_simulated"], 0, "{e}");
        assert!(e["path"].is_null(), "{e}");
    }
    // `no-replan` asks once for a whole plan: the same plan keeps it, for
    // one planner call an episode.
    let plans = dir.path().join("no-replan");
    ok(&[
        "record",
        "--scenes",
        p(&scenes),
        "--method",
        "no-replan",
        "--out",
        p(&plans),
    ]);
    let s = ok(&[
        "replay",
        p(&plans),
        "--replan",
        "--planner",
        "heuristic",
        "--out",
        p(&dir.path().join("same-plans")),
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&s[s.find('{').unwrap()..]).unwrap();
    for e in v["episodes"].as_array().unwrap() {
        assert_eq!(
            (e["verdict"].as_str(), e["planner_calls"].as_u64()),
            (Some("kept"), Some(1)),
            "{e}"
        );
    }
    let calls: u64 = eps
        .iter()
        .map(|e| e["planner_calls"].as_u64().unwrap())
        .sum();
    let steps: usize = episodes(&heuristic)
        .iter()
        .map(|f| cleartrace_record::read_episode(f).unwrap().steps.len())
        .sum();
    assert_eq!(calls as usize, steps, "one planner call per recorded step");

    // The heuristic on the pushing planner's recordings: a branch at the
    // first step the heuristic does not push, equal to the full heuristic run.
    let out = dir.path().join("replanned");
    let o = cleartrace(&[
        "replay",
        p(&scripted),
        "--replan",
        "--planner",
        "heuristic",
        "--out",
        p(&out),
        "--json",
        "--fail-on-regression",
    ]);
    let s = text(&o);
    let v: serde_json::Value = serde_json::from_str(&s[s.find('{').unwrap()..]).unwrap();
    let eps = v["episodes"].as_array().unwrap();
    let mut branched = 0;
    for (e, full) in eps.iter().zip(episodes(&heuristic)) {
        let full = cleartrace_record::read_episode(&full).unwrap();
        let full_success = full.outcome.as_ref().unwrap().succeeded();
        assert_eq!(e["success"], full_success, "{e}");
        if e["verdict"] == "kept" {
            continue;
        }
        branched += 1;
        let at = e["changed_step"].as_u64().unwrap() as usize;
        assert!(
            e["new_action"].as_str().unwrap() != "push(left, 0.050)",
            "{e}"
        );
        let b = cleartrace_record::read_episode(e["path"].as_str().unwrap()).unwrap();
        assert_eq!(b.steps.len(), full.steps.len(), "{e}");
        for (x, y) in b.steps.iter().zip(&full.steps) {
            assert_eq!(x.trajectory.final_digest, y.trajectory.final_digest, "{e}");
        }
        let lineage = b.header.lineage.as_ref().unwrap();
        assert_eq!(lineage.mode, "replan");
        assert!(
            lineage
                .changes
                .contains(&format!("replanned_from_step={at}")),
            "{lineage:?}"
        );
        assert_eq!(
            e["steps_simulated"].as_u64().unwrap() as usize,
            b.steps.len()
        );
    }
    assert!(branched >= 1, "{s}");
    let broken = eps.iter().any(|e| e["verdict"] == "broken");
    assert_eq!(o.status.code(), Some(if broken { 1 } else { 0 }), "{s}");
    // The table and the summary file.
    let s = ok(&[
        "replay",
        p(&scripted),
        "--replan",
        "--planner",
        "heuristic",
        "--out",
        p(&out),
    ]);
    assert!(
        s.contains("| level | episodes | kept |") && s.contains("cost:"),
        "{s}"
    );
    assert!(out.join("replan.json").is_file());
    // The report of the re-planned run shows what changed, with the counts
    // of replan.json.
    let report = dir.path().join("report");
    ok(&["analyze", "report", p(&out), "-o", p(&report)]);
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    let section = md
        .split("## Re-planning: what the new planner changes")
        .nth(1)
        .unwrap_or_else(|| panic!("no re-planning section:\n{md}"));
    let all = section
        .lines()
        .find(|l| l.starts_with("| all |"))
        .unwrap_or_else(|| panic!("{section}"));
    let cells: Vec<&str> = all.split('|').map(str::trim).collect();
    let count = |v: &str| eps.iter().filter(|e| e["verdict"] == v).count().to_string();
    assert_eq!(cells[2], eps.len().to_string(), "{all}");
    assert_eq!(cells[3], count("kept"), "{all}");
    assert_eq!(cells[4], count("changed_same_outcome"), "{all}");
    assert_eq!(cells[5], count("fixed"), "{all}");
    assert_eq!(cells[6], count("broken"), "{all}");
    assert!(
        md.contains("## Re-planning: the episodes that changed"),
        "{md}"
    );
    // A replan.json that is not one is named.
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, "{\"planner\": 3}").unwrap();
    let o = cleartrace(&[
        "analyze",
        "report",
        p(&out),
        "-o",
        p(&report),
        "--replan",
        p(&bad),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o).contains("bad.json") && text(&o).contains("not a replan.json"),
        "{}",
        text(&o)
    );
}

/// `--prompt FILE`: every step names the template and its SHA-256, the
/// messages are rendered from it, the header carries its text so that a
/// strict replay finds the same prompts; a broken template stops `record`
/// before any episode, naming the file and the line.
#[test]
fn a_prompt_file_is_recorded_by_name_and_hash_and_replays_identically() {
    let dir = tempfile::tempdir().unwrap();
    let builtin =
        std::fs::read_to_string(common::root().join("replay/prompts/adaclear-v1.j2")).unwrap();
    let mine = builtin.replace(
        "Your goal is to clear obstacles and grasp the target object.",
        "Your goal is to clear obstacles and grasp the target object. Prefer pulling toward the robot.",
    );
    assert_ne!(mine, builtin);
    let prompt = dir.path().join("pull-first.j2");
    std::fs::write(&prompt, &mine).unwrap();
    let run = dir.path().join("run");
    ok(&[
        "record",
        "--scenes",
        "fixtures/clutter-bench/mug-l2-04.json",
        "--prompt",
        p(&prompt),
        "--out",
        p(&run),
    ]);
    let file = run.join("mug-l2-04-full.mcap");
    let ep = cleartrace_record::read_episode(&file).unwrap();
    let version = format!(
        "pull-first sha256:{}",
        cleartrace_schemas::sha256_hex(mine.as_bytes())
    );
    assert_eq!(
        ep.header.planner.prompt_template_version.as_deref(),
        Some(version.as_str())
    );
    for s in &ep.steps {
        assert_eq!(s.prompt.template_version, version);
        let system = serde_json::to_string(&s.prompt.messages[0]).unwrap();
        assert!(
            system.contains("Prefer pulling toward the robot."),
            "{system}"
        );
    }
    let s = ok(&["replay", p(&file)]);
    assert!(s.contains("identical") || s.contains("IDENTICAL"), "{s}");

    let broken = dir.path().join("broken.j2");
    std::fs::write(&broken, "{% block system %}{{ target }{% endblock %}").unwrap();
    let out = dir.path().join("never");
    let o = cleartrace(&[
        "record",
        "--scenes",
        "fixtures/clutter-bench/mug-l2-04.json",
        "--prompt",
        p(&broken),
        "--out",
        p(&out),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("broken.j2") && text(&o).contains("line 1"),
        "{}",
        text(&o)
    );
    assert!(!out.join("mug-l2-04-full.mcap").exists());
}

/// Fragility: a heuristic failure is run again from scratch under 2 mm of
/// pose noise, the successes counted and the trial files gone.
#[test]
fn a_failure_of_a_built_in_planner_gets_its_fragility_under_pose_noise() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    ok(&[
        "record",
        "--scenes",
        "fixtures/clutter-bench/pear-l1-08.json",
        "--out",
        p(&run),
    ]);
    let cf = dir.path().join("cf");
    let s = ok(&[
        "analyze",
        "counterfactual",
        p(&run),
        "-o",
        p(&cf),
        "--fragility",
        "4",
        "--candidates",
        "2",
    ]);
    assert!(s.contains("knife edges"), "{s}");
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(cf.join("counterfactual.json")).unwrap()).unwrap();
    assert_eq!(v["noise_sigma_m"], 0.002);
    let row = &v["rows"][0];
    assert_eq!(row["noisy_trials"], 4, "{row}");
    assert!(row["noisy_successes"].as_u64().unwrap() <= 4, "{row}");
    assert!(!cf.join("fragility").exists());
}

/// Robustness of a fix: `--mode actions --perturb` replays the recorded
/// actions (a branch's, its replaced action included) open loop under pose
/// noise, instead of planning from scratch.
#[test]
fn recorded_actions_are_replayed_under_pose_noise_with_mode_actions() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    ok(&[
        "record",
        "--scenes",
        "fixtures/clutter-bench/mug-l2-04.json",
        "--out",
        p(&run),
    ]);
    let file = run.join("mug-l2-04-full.mcap");
    let rec = cleartrace_record::read_episode(&file).unwrap();
    let out = dir.path().join("noisy");
    let s = ok(&[
        "replay",
        p(&file),
        "--mode",
        "actions",
        "--perturb",
        "poses:sigma=0.002",
        "--trials",
        "3",
        "--out",
        p(&out),
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&s[s.find('[').unwrap()..]).unwrap();
    let trials = v[0]["trials"].as_array().unwrap();
    assert_eq!(trials.len(), 3);
    for t in trials {
        let ep = cleartrace_record::read_episode(t["path"].as_str().unwrap()).unwrap();
        let lineage = ep.header.lineage.as_ref().unwrap();
        assert!(
            lineage
                .changes
                .contains(&"planner=recorded-actions".to_string()),
            "{lineage:?}"
        );
        // The recorded actions, in order, as far as the noisy episode went.
        for (a, b) in ep.steps.iter().zip(&rec.steps) {
            assert_eq!(a.action.action, b.action.action);
        }
    }
}
