//! The MCP server driven by the official Python MCP SDK over stdio; the
//! recording it leaves validates and replays. Needs the interop packages
//! (`pip install -r interop/requirements.txt`).

use std::path::PathBuf;
use std::process::Command;

#[test]
fn an_mcp_client_drives_the_skills_and_every_call_is_recorded() {
    if std::env::var_os("CLEARTRACE_SKIP_INTEROP").is_some() {
        return;
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let python = std::env::var("CLEARTRACE_PYTHON").unwrap_or_else(|_| "python3".into());
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("mcp.mcap");
    let o = Command::new(&python)
        .arg(root.join("interop/mcp_client.py"))
        .arg(env!("CARGO_BIN_EXE_cleartrace"))
        .arg(root.join("fixtures/clutter-bench/mug-l1-00.json"))
        .arg(&out)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {python}: {e}"));
    assert!(
        o.status.success(),
        "client failed:\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let tools: Vec<&str> = v["tools"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_str().unwrap())
        .collect();
    assert_eq!(
        tools,
        [
            "grasp", "initarm", "inithand", "lift", "lower", "move_to", "observe", "pull", "push",
            "reset"
        ]
    );
    assert_eq!(
        v["push_schema_properties"],
        serde_json::json!(["dist_m", "reason", "side"])
    );
    assert_eq!(v["observe_types"], serde_json::json!(["image", "text"]));
    // A failed skill is a tool result with isError; the bounds name the argument.
    assert_eq!(
        v["push"]["isError"],
        serde_json::json!(!v["push"]["feedback"]["success"].as_bool().unwrap())
    );
    assert_eq!(v["bad_range"]["isError"], true);
    assert!(v["bad_range"]["text"]
        .as_str()
        .unwrap()
        .contains("dist_m 3 outside (0, 0.2]"));
    assert!(
        v["bad_type"].to_string().contains("side") || v["bad_type"].to_string().contains("`up`"),
        "{}",
        v["bad_type"]
    );
    assert!(
        v["unknown_tool"].as_str().unwrap().contains("not found"),
        "{}",
        v["unknown_tool"]
    );
    // stdout carried protocol only (the client parsed it); the log went to stderr.
    assert!(String::from_utf8_lossy(&o.stderr).contains("recording mug-l1-00"));

    let mut files: Vec<PathBuf> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    assert!(!files.is_empty());
    let mut calls = 0;
    for f in &files {
        let r = cleartrace_record::validate_file(f);
        assert!(r.is_valid(), "{}: {:?}", f.display(), r.problems);
        let ep = cleartrace_record::read_episode(f).unwrap();
        assert_eq!(
            ep.header.planner.kind,
            cleartrace_schemas::PlannerKind::External
        );
        for s in &ep.steps {
            assert_eq!(s.vlm.source, cleartrace_schemas::ResponseSource::Mcp);
        }
        calls += ep.steps.len();
        let o = Command::new(env!("CARGO_BIN_EXE_cleartrace"))
            .args(["replay", "--mode", "actions"])
            .arg(f)
            .output()
            .unwrap();
        assert_eq!(
            o.status.code(),
            Some(0),
            "{}",
            String::from_utf8_lossy(&o.stdout)
        );
    }
    // push, grasp and the out-of-range push. observe is not an action, and a
    // call whose arguments do not even deserialize never reaches the skills.
    assert_eq!(calls, 3);
}
