//! The CLI as a user runs it: output, exit codes, errors.

use std::path::PathBuf;
use std::process::{Command, Output};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn cleartrace(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cleartrace"))
        .args(args)
        .current_dir(root())
        .output()
        .unwrap()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn inspect_prints_the_episode_and_reads_only_the_summary() {
    let o = cleartrace(&["inspect", "fixtures/format/parse-error.mcap"]);
    assert_eq!(o.status.code(), Some(0));
    let s = stdout(&o);
    for want in [
        "episode   format-parse-error",
        "target apple, level 2",
        "SUCCESS, termination success after 4 steps",
        "1  invalid",
        "failed (invalid_json)",
    ] {
        assert!(s.contains(want), "{want:?} not in:\n{s}");
    }
    assert!(!s.contains("read in full"));
    let o = cleartrace(&["inspect", "--json", "fixtures/format"]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let files = v.as_array().unwrap();
    assert_eq!(files.len(), 4);
    let truncated = files
        .iter()
        .find(|f| f["episode_id"] == "format-truncated")
        .unwrap();
    assert_eq!(truncated["from_summary"], false);
    assert!(truncated["damage"].as_str().unwrap().contains("truncated"));
    assert_eq!(truncated["steps"].as_array().unwrap().len(), 3);
}

#[test]
fn validate_exit_code_and_problem_list() {
    let o = cleartrace(&[
        "validate",
        "fixtures/format/success.mcap",
        "fixtures/format/failure.mcap",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stdout(&o));
    let o = cleartrace(&["validate", "fixtures/format"]);
    assert_eq!(o.status.code(), Some(1));
    let s = stdout(&o);
    assert!(s.contains("FAIL  fixtures/format/truncated.mcap"), "{s}");
    assert!(s.contains("no episode outcome"), "{s}");
    let o = cleartrace(&["validate", "no/such/dir"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no/such/dir"));
}

#[test]
fn recover_exit_codes_follow_mcap_recover() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r.mcap");
    let out_s = out.to_str().unwrap();
    let o = cleartrace(&["recover", "fixtures/format/truncated.mcap", "-o", out_s]);
    assert_eq!(o.status.code(), Some(3), "{}", stdout(&o));
    assert!(stdout(&o).contains("3 complete steps recovered"));
    assert_eq!(cleartrace(&["validate", out_s]).status.code(), Some(0));
    let o = cleartrace(&["recover", "fixtures/format/success.mcap", "-o", out_s]);
    assert_eq!(o.status.code(), Some(0));
    assert!(stdout(&o).contains("lossless"));
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"not an mcap file at all").unwrap();
    let o = cleartrace(&["recover", junk.to_str().unwrap(), "-o", out_s]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("nothing recovered"));
}

#[test]
fn ingest_from_the_command_line() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("i.mcap");
    let o = cleartrace(&[
        "record",
        "ingest",
        "fixtures/format/ingest/episode.jsonl",
        "--images",
        "fixtures/format/ingest/images",
        "-o",
        out.to_str().unwrap(),
    ]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout(&o).contains("4 steps"));
    let o = cleartrace(&[
        "record",
        "ingest",
        "fixtures/format/ingest/episode.jsonl",
        "-o",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("episode.jsonl: line 2") && e.contains("no --images directory"),
        "{e}"
    );
}

#[test]
fn usage_errors_exit_2_and_help_explains() {
    let o = cleartrace(&["inspect"]);
    assert_eq!(o.status.code(), Some(2));
    let o = cleartrace(&["--help"]);
    assert_eq!(o.status.code(), Some(0));
    let s = stdout(&o);
    assert!(
        s.contains("Exit codes") && s.contains("validate") && s.contains("recover"),
        "{s}"
    );
}

#[test]
fn the_committed_format_fixtures_regenerate_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let o = cleartrace(&["fixtures", "format", "--out", dir.path().to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0));
    for f in [
        "success.mcap",
        "failure.mcap",
        "parse-error.mcap",
        "truncated.mcap",
        "ingest/episode.jsonl",
        "ingest/images/step-000.png",
    ] {
        let fresh = std::fs::read(dir.path().join(f)).unwrap();
        let committed = std::fs::read(root().join("fixtures/format").join(f)).unwrap();
        assert!(
            fresh == committed,
            "fixtures/format/{f} differs from `cleartrace fixtures format`; regenerate and commit"
        );
    }
}

#[test]
fn bench_generate_is_byte_identical_and_matches_the_committed_scenes() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    for d in [&a, &b] {
        let o = cleartrace(&[
            "bench",
            "generate",
            "--scenes-per-cell",
            "1",
            "--seed",
            "2026",
            "--out",
            d.path().to_str().unwrap(),
        ]);
        assert_eq!(
            o.status.code(),
            Some(0),
            "{}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    let mut n = 0;
    for e in std::fs::read_dir(a.path()).unwrap() {
        let name = e.unwrap().file_name();
        let x = std::fs::read(a.path().join(&name)).unwrap();
        assert_eq!(
            x,
            std::fs::read(b.path().join(&name)).unwrap(),
            "{name:?} differs between two runs"
        );
        if name != "manifest.json" {
            let committed =
                std::fs::read(root().join("fixtures/clutter-bench").join(&name)).unwrap();
            assert!(x == committed, "{name:?} differs from fixtures/clutter-bench: regenerate with `cleartrace bench generate`");
            n += 1;
        }
    }
    assert_eq!(n, 21);
}

#[test]
fn sim_view_renders_a_scene_and_names_a_bad_scene_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("v.png");
    let o = cleartrace(&[
        "sim",
        "view",
        "fixtures/clutter-bench/apple-l2-00.json",
        "-o",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(0));
    assert!(std::fs::read(&out).unwrap().starts_with(b"\x89PNG"));
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, r#"{"benchmark": "x", "scene_id": "x", "target": {"name": "unicorn", "object_id": "999_unicorn", "pose": {"x_m": 0, "y_m": 0, "yaw_rad": 0}}, "obstacles": [], "level": 1, "scene_index": 0}"#).unwrap();
    let o = cleartrace(&[
        "sim",
        "view",
        bad.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("bad.json") && e.contains("unicorn") && e.contains("not in the catalog"),
        "{e}"
    );
}

#[test]
fn record_writes_valid_episodes_a_manifest_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let args = [
        "record",
        "--scenes",
        "fixtures/clutter-bench",
        "--method",
        "no-vlm",
        "--limit",
        "3",
        "--jobs",
        "2",
        "--out",
        run.to_str().unwrap(),
    ];
    let o = cleartrace(&args);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        stdout(&o).contains("3 episodes (3 recorded, 0 already there)"),
        "{}",
        stdout(&o)
    );
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["episodes"].as_array().unwrap().len(), 3);
    assert_eq!(m["interrupted"], false);
    assert_eq!(
        cleartrace(&["validate", run.to_str().unwrap()])
            .status
            .code(),
        Some(0)
    );
    let mut again = args.to_vec();
    again.push("--resume");
    let o = cleartrace(&again);
    assert!(
        stdout(&o).contains("3 episodes (0 recorded, 3 already there)"),
        "{}",
        stdout(&o)
    );
    // Bad configuration is refused before any work.
    let o = cleartrace(&["record", "--planner", "vlm", "--out", run.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--vlm-url"));
}

#[cfg(unix)]
#[test]
fn ctrl_c_finishes_the_episodes_in_flight_and_leaves_valid_files() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let child = Command::new(env!("CARGO_BIN_EXE_cleartrace"))
        .args([
            "record",
            "--method",
            "full",
            "--jobs",
            "1",
            "--out",
            run.to_str().unwrap(),
        ])
        .current_dir(root())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Wait for the first episode to land, then interrupt.
    let t = std::time::Instant::now();
    while !run.join("manifest.json").exists() && t.elapsed().as_secs() < 120 {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let out = child.wait_with_output().unwrap();
    assert_eq!(
        out.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("--resume"));
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["interrupted"], true);
    let n = m["episodes"].as_array().unwrap().len();
    assert!((1..210).contains(&n), "{n}");
    // Every file on disk is a finished, valid episode.
    let o = cleartrace(&["validate", run.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", stdout(&o));
}

#[test]
fn replay_check_passes_on_the_golden_episodes_with_one_or_two_jobs() {
    for jobs in ["1", "2"] {
        let o = cleartrace(&["replay", "--check", "--jobs", jobs, "fixtures/episodes"]);
        assert_eq!(o.status.code(), Some(0), "{}", stdout(&o));
        assert!(
            stdout(&o).contains("34 identical, 0 diverged"),
            "{}",
            stdout(&o)
        );
    }
    let o = cleartrace(&[
        "replay",
        "--json",
        "fixtures/episodes/02-rubiks_cube-l2-01-full.mcap",
    ]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v[0]["verdict"]["verdict"], "identical");
    let o = cleartrace(&["replay", "fixtures/format/truncated.mcap"]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn sim_perf_times_the_physics_of_recorded_episodes() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["02-rubiks_cube-l2-01-full.mcap", "08-pear-l1-00-full.mcap"] {
        std::fs::copy(format!("fixtures/episodes/{name}"), dir.path().join(name)).unwrap();
    }
    let o = cleartrace(&["sim", "perf", "--episodes", dir.path().to_str().unwrap()]);
    let s = stdout(&o);
    assert_eq!(o.status.code(), Some(0), "{s}");
    // The planner-failure episode ran no skill: one episode's skills count.
    assert!(
        s.contains("the recorded actions of 2 episodes (2 skills"),
        "{s}"
    );
    assert!(
        s.contains("steps/s") && s.contains("active contacts per step"),
        "{s}"
    );
    let o = cleartrace(&["sim", "perf", "--episodes", "fixtures/format/ingest"]);
    assert_ne!(o.status.code(), Some(0));
}

/// Every `--help` of the command tree, against the committed snapshot
/// (`tests/snapshots/help.snap`; `cargo insta review` accepts a change):
/// the command line a user sees changes only on purpose.
#[test]
fn the_help_of_every_subcommand_matches_the_snapshot() {
    let mut all = String::new();
    let mut queue: Vec<Vec<String>> = vec![Vec::new()];
    while let Some(path) = queue.pop() {
        let mut args: Vec<&str> = path.iter().map(String::as_str).collect();
        args.push("--help");
        let o = cleartrace(&args);
        assert_eq!(o.status.code(), Some(0), "cleartrace {}", args.join(" "));
        let text = stdout(&o);
        all.push_str(&format!("$ cleartrace {}\n{text}\n", args.join(" ")));
        let mut children = Vec::new();
        if let Some(at) = text.find("\nCommands:\n") {
            for line in text[at + "\nCommands:\n".len()..].lines() {
                if !line.starts_with("  ") {
                    break;
                }
                let name = line.split_whitespace().next().unwrap_or("");
                if !name.is_empty() && name != "help" {
                    children.push(name.to_string());
                }
            }
        }
        // Depth first, in the order --help lists them.
        for c in children.into_iter().rev() {
            let mut p = path.clone();
            p.push(c);
            queue.push(p);
        }
    }
    assert!(all.matches("$ cleartrace").count() > 20, "{all}");
    insta::with_settings!({
        prepend_module_to_snapshot => false,
        omit_expression => true,
    }, {
        insta::assert_snapshot!("help", all);
    });
}
