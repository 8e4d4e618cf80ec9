//! Interop with the official MCAP libraries, both directions, and Foxglove
//! schema conformance. Needs `pip install -r interop/requirements.txt` and
//! `npm ci --prefix interop` (`.ci/run` does both); set
//! CLEARTRACE_SKIP_INTEROP=1 to skip on a machine without them.

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn skip() -> bool {
    std::env::var_os("CLEARTRACE_SKIP_INTEROP").is_some()
}

fn python() -> String {
    std::env::var("CLEARTRACE_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn require_python() -> bool {
    if skip() {
        eprintln!("CLEARTRACE_SKIP_INTEROP is set: skipping");
        return false;
    }
    let ok = Command::new(python())
        .args(["-c", "import mcap, jsonschema, zstandard"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(ok, "the Python interop packages are missing: pip install -r interop/requirements.txt (or set CLEARTRACE_SKIP_INTEROP=1)");
    true
}

fn require_node() -> bool {
    if skip() {
        eprintln!("CLEARTRACE_SKIP_INTEROP is set: skipping");
        return false;
    }
    assert!(
        root().join("interop/node_modules/@mcap/core").is_dir(),
        "the Node interop packages are missing: npm ci --prefix interop (or set CLEARTRACE_SKIP_INTEROP=1)"
    );
    true
}

fn run(cmd: &mut Command) -> String {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// The format fixtures (format 1.2, protobuf trajectories) and a golden
/// episode of format 1.1 (JSON trajectories).
fn fixture_files() -> Vec<PathBuf> {
    ["success", "failure", "parse-error"]
        .iter()
        .map(|n| root().join(format!("fixtures/format/{n}.mcap")))
        .chain([root().join("fixtures/episodes/00-pear-l3-00-full.mcap")])
        .collect()
}

/// A freshly ingested episode too, so that the check covers today's writer.
fn ingested(dir: &Path) -> PathBuf {
    let out = dir.join("ingested.mcap");
    let opts = cleartrace_record::IngestOptions {
        images_dir: Some(root().join("fixtures/format/ingest/images")),
        max_line_bytes: None,
    };
    cleartrace_record::ingest_jsonl(
        root().join("fixtures/format/ingest/episode.jsonl"),
        &out,
        &opts,
    )
    .unwrap();
    out
}

#[test]
fn python_mcap_reads_our_episodes() {
    if !require_python() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut files = fixture_files();
    files.push(ingested(dir.path()));
    let out = run(Command::new(python())
        .arg(root().join("interop/read_episode.py"))
        .arg(root().join("schemas/json"))
        .args(&files));
    let lines: Vec<serde_json::Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), files.len());
    for (l, f) in lines.iter().zip(&files) {
        let ep = cleartrace_record::read_episode(f).unwrap();
        assert_eq!(l["steps"], ep.steps.len());
        assert_eq!(l["messages"], ep.report.messages);
        assert_eq!(l["topics"]["/cleartrace/step/trajectory"], ep.steps.len());
        // The trajectories Python decodes (protobuf in format 1.2, with the
        // descriptor set in the file) are the ones Rust reads.
        let digests: Vec<Vec<String>> = ep
            .steps
            .iter()
            .map(|s| {
                let t = &s.trajectory;
                t.samples
                    .iter()
                    .map(|x| x.digest.to_string())
                    .chain([t.final_digest.to_string()])
                    .collect()
            })
            .collect();
        assert_eq!(l["digests"], serde_json::json!(digests), "{}", f.display());
    }
}

#[test]
fn an_episode_written_by_python_from_the_docs_is_accepted() {
    if !require_python() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("python.mcap");
    run(Command::new(python())
        .arg(root().join("interop/write_episode.py"))
        .arg(root().join("schemas/json"))
        .arg(&file)
        .arg("4"));
    let out = run(Command::new(env!("CARGO_BIN_EXE_cleartrace"))
        .arg("validate")
        .arg(&file));
    assert!(out.contains("1 valid, 0 with problems"), "{out}");
    let ep = cleartrace_record::read_episode(&file).unwrap();
    assert_eq!(ep.steps.len(), 4);
    assert_eq!(ep.header.source, cleartrace_schemas::Source::External);
    assert_eq!(ep.outcome.unwrap().success, Some(true));
    let idx = cleartrace_record::read_index(&file).unwrap();
    assert!(idx.from_summary);
    // The cache key, computed in Python from the rule in docs/FORMAT.md,
    // is the key cleartrace's cache would look the request up by.
    for st in &ep.steps {
        assert_eq!(
            st.vlm.cache_key,
            cleartrace_vlm::cache_key(&st.vlm.request, &st.prompt.messages),
            "step {}",
            st.step()
        );
    }
    assert!(!out.contains("warning"), "{out}");

    // The same episode with protobuf trajectories (format 1.2), built in
    // Python from the committed .proto compiled by protoc: valid, and the
    // same trajectories as the JSON ones.
    let binary = dir.path().join("protobuf.mcap");
    run(Command::new(python())
        .arg(root().join("interop/write_episode.py"))
        .arg(root().join("schemas/json"))
        .arg(&binary)
        .arg("4")
        .arg("--protobuf-trajectory"));
    let out = run(Command::new(env!("CARGO_BIN_EXE_cleartrace"))
        .arg("validate")
        .arg(&binary));
    assert!(out.contains("1 valid, 0 with problems"), "{out}");
    let pb = cleartrace_record::read_episode(&binary).unwrap();
    assert_eq!(
        pb.report.channels[cleartrace_schemas::topics::TRAJECTORY],
        (
            "cleartrace.Trajectory".into(),
            "protobuf".into(),
            "protobuf".into()
        )
    );
    assert_eq!(pb.steps.len(), 4);
    for (a, b) in pb.steps.iter().zip(&ep.steps) {
        assert_eq!(a.trajectory, b.trajectory, "step {}", a.step());
    }

    // An object outside the simulation catalog: valid, with a warning that names it.
    let foreign = dir.path().join("foreign.mcap");
    run(Command::new(python())
        .arg(root().join("interop/write_episode.py"))
        .arg(root().join("schemas/json"))
        .arg(&foreign)
        .arg("2")
        .arg("--foreign-object"));
    let out = run(Command::new(env!("CARGO_BIN_EXE_cleartrace"))
        .arg("validate")
        .arg(&foreign));
    assert!(out.contains("1 valid, 0 with problems"), "{out}");
    assert!(
        out.contains("warning: [objects]") && out.contains("011_banana"),
        "{out}"
    );
}

#[test]
fn node_mcap_reads_our_episodes_and_foxglove_messages_match_the_official_schemas() {
    if !require_node() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut files = fixture_files();
    files.push(ingested(dir.path()));
    let out = run(Command::new("node")
        .arg(root().join("interop/check_episode.mjs"))
        .args(&files));
    let lines: Vec<serde_json::Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), files.len());
    for (l, f) in lines.iter().zip(&files) {
        assert!(l["foxgloveMessages"].as_u64().unwrap() > 10, "{l}");
        // Decoded from protobuf with the file's descriptor set (format 1.2).
        let ep = cleartrace_record::read_episode(f).unwrap();
        let samples: Vec<usize> = ep
            .steps
            .iter()
            .map(|s| s.trajectory.samples.len())
            .collect();
        assert_eq!(l["trajectorySamples"], serde_json::json!(samples), "{l}");
        for topic in ["/camera/rgb", "/tf", "/scene", "/log"] {
            assert!(
                l["topics"][topic].as_u64().unwrap_or(0) > 0,
                "{topic} missing: {l}"
            );
        }
    }
}

#[test]
fn the_node_check_rejects_a_foxglove_message_that_breaks_its_schema() {
    if !require_node() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("badlog.mcap");
    let mut w = mcap::WriteOptions::new()
        .create(std::io::BufWriter::new(
            std::fs::File::create(&file).unwrap(),
        ))
        .unwrap();
    let sid = w.add_schema("foxglove.Log", "jsonschema", b"{}").unwrap();
    let cid = w
        .add_channel(sid, "/log", "json", &Default::default())
        .unwrap();
    let msg = br#"{"timestamp": {"sec": 1, "nsec": 0}, "level": "loud", "message": "x", "name": "n", "file": "", "line": 0}"#;
    w.write_to_known_channel(
        &mcap::records::MessageHeader {
            channel_id: cid,
            sequence: 0,
            log_time: 1,
            publish_time: 1,
        },
        msg,
    )
    .unwrap();
    w.finish().unwrap();
    drop(w);
    let out = Command::new("node")
        .arg(root().join("interop/check_episode.mjs"))
        .arg(&file)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("does not match foxglove.Log"));
}
