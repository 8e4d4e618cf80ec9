//! Work split across machines: `--shard I/N` on bench, replay and export,
//! and datasets grown run by run with `analyze export --append`.

use std::path::Path;
use std::process::Command;

mod common;
use common::{cleartrace, p, python, root, text};

fn ok(args: &[&str]) -> String {
    let o = cleartrace(args);
    assert_eq!(o.status.code(), Some(0), "{args:?}: {}", text(&o));
    text(&o)
}

/// The rows of a dataset's two tables as pyarrow reads them, sorted, without
/// the columns that differ between runs of the same work (the run name and
/// wall-clock times).
fn rows(dataset: &Path) -> String {
    let script = r#"
import json, sys
import pyarrow.dataset as ds
out = {}
for table, drop in [("episodes", ["run", "wall_time_s", "vlm_latency_total_s", "vlm_latency_median_s", "vlm_latency_max_s"]),
                    ("steps", ["run", "latency_s"])]:
    t = ds.dataset(sys.argv[1] + "/" + table, format="parquet", partitioning="hive").to_table()
    t = t.drop_columns([c for c in drop if c in t.column_names])
    out[table] = sorted(json.dumps(r, sort_keys=True) for r in t.to_pylist())
print(json.dumps(out))
"#;
    let o = Command::new(python())
        .args(["-c", script, p(dataset)])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    String::from_utf8(o.stdout).unwrap()
}

#[test]
fn a_bench_run_as_three_shards_and_appended_equals_one_run() {
    if std::env::var_os("CLEARTRACE_SKIP_INTEROP").is_some() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let whole = dir.path().join("whole");
    ok(&["bench", "--limit", "10", "--jobs", "2", "--out", p(&whole)]);
    let merged = dir.path().join("merged");
    let mut scenes = 0;
    for i in 0..3 {
        let out = dir.path().join(format!("shard-{i}"));
        let s = ok(&[
            "bench",
            "--limit",
            "10",
            "--jobs",
            "2",
            "--shard",
            &format!("{i}/3"),
            "--out",
            p(&out),
        ]);
        // Each shard is a complete run of its own: dataset and report.
        assert!(out.join("report/report.html").is_file(), "{s}");
        let n: usize = s
            .lines()
            .find_map(|l| l.strip_prefix(&format!("shard {i}/3: ")))
            .and_then(|l| l.split_whitespace().next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("no shard line in {s}"));
        scenes += n;
        let episodes = out.join("episodes");
        let name = format!("shard-{i}");
        let mut args = vec![
            "analyze",
            "export",
            p(&episodes),
            "--run-name",
            &name,
            "-o",
            p(&merged),
        ];
        if i > 0 {
            args.push("--append");
        }
        ok(&args);
    }
    assert_eq!(scenes, 10, "every scene in exactly one shard");
    assert_eq!(rows(&merged), rows(&whole.join("dataset")));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(merged.join("dataset.json")).unwrap())
            .unwrap();
    assert_eq!(m["runs"].as_array().unwrap().len(), 3);
    // A report reads the appended dataset like one written at once.
    ok(&[
        "analyze",
        "report",
        p(&merged),
        "-o",
        p(&dir.path().join("report")),
    ]);
    // The same run name twice is refused, and the dataset is unchanged.
    let before = std::fs::read(merged.join("dataset.json")).unwrap();
    let o = cleartrace(&[
        "analyze",
        "export",
        p(&dir.path().join("shard-0/episodes")),
        "--run-name",
        "shard-0",
        "--append",
        "-o",
        p(&merged),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("already holds a run named `shard-0`"),
        "{}",
        text(&o)
    );
    assert_eq!(std::fs::read(merged.join("dataset.json")).unwrap(), before);
}

#[test]
fn a_killed_append_leaves_the_dataset_as_it_was() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    ok(&[
        "analyze",
        "export",
        "fixtures/episodes",
        "--shard",
        "0/2",
        "-o",
        p(&ds),
    ]);
    let before = std::fs::read(ds.join("dataset.json")).unwrap();
    let report = |name: &str| {
        let out = dir.path().join(name);
        ok(&[
            "analyze",
            "report",
            p(&ds),
            "-o",
            p(&out),
            "--episodes",
            "examples",
        ]);
        std::fs::read_to_string(out.join("report.md")).unwrap()
    };
    let clean = report("r0");
    for point in ["append-after-partitions", "append-after-manifest"] {
        let o = Command::new(env!("CARGO_BIN_EXE_cleartrace"))
            .args(["analyze", "export", "fixtures/episodes", "--shard", "1/2"])
            .args(["--run-name", "second", "--append", "-o", p(&ds)])
            .env("CLEARTRACE_TEST_KILL_AT", point)
            .current_dir(root())
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(137), "{}", text(&o));
        if point == "append-after-partitions" {
            // The new partition is on disk, but not listed: not read.
            assert_eq!(std::fs::read(ds.join("dataset.json")).unwrap(), before);
            assert_eq!(report("r1"), clean);
        }
    }
    // Killed after the manifest: the append has landed whole.
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ds.join("dataset.json")).unwrap()).unwrap();
    let runs: Vec<&str> = m["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["name"].as_str().unwrap())
        .collect();
    assert_eq!(runs, ["episodes", "second"]);
    let total: u64 = m["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["episodes"].as_u64().unwrap())
        .sum();
    assert_eq!(total, 33, "the two halves hold every golden episode once");
    // What a kill leaves beside the tables is never read, and goes with the
    // next append.
    ok(&["analyze", "report", p(&ds), "-o", p(&dir.path().join("r2"))]);
}

#[test]
fn the_shards_of_a_replay_suite_replay_every_file_once() {
    let mut replayed = 0;
    for i in 0..3 {
        let o = cleartrace(&[
            "replay",
            "fixtures/episodes",
            "--check",
            "--jobs",
            "2",
            "--shard",
            &format!("{i}/3"),
        ]);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
        let t = text(&o);
        let n: usize = t
            .lines()
            .find_map(|l| l.strip_prefix(&format!("shard {i}/3: ")))
            .and_then(|l| l.split_whitespace().next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("no shard line in {t}"));
        replayed += n;
    }
    assert_eq!(replayed, 33);
}

/// The verdicts of a replay report list, by file name.
fn verdicts(json: &str) -> Vec<(String, serde_json::Value)> {
    let v: Vec<serde_json::Value> = serde_json::from_str(json).unwrap();
    let mut out: Vec<(String, serde_json::Value)> = v
        .iter()
        .map(|r| {
            let name = Path::new(r["source"].as_str().unwrap())
                .file_name()
                .unwrap()
                .to_string_lossy()
                .into_owned();
            (name, r["verdict"].clone())
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

#[test]
fn the_replay_suite_on_a_local_ray_cluster_matches_replay_check() {
    if std::env::var_os("CLEARTRACE_SKIP_INTEROP").is_some() {
        return;
    }
    let whole = cleartrace(&[
        "replay",
        "fixtures/episodes",
        "--check",
        "--json",
        "--jobs",
        "2",
    ]);
    assert_eq!(whole.status.code(), Some(0), "{}", text(&whole));
    // A local Ray cluster, started and stopped by the script, 4 tasks.
    let mut child = Command::new(python())
        .arg(root().join("scale/cleartrace_ray.py"))
        .args(["--cleartrace", env!("CARGO_BIN_EXE_cleartrace")])
        .args(["replay", "fixtures/episodes", "--shards", "4", "--json"])
        .current_dir(root())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let start = std::time::Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed().as_secs() > 900 {
            let _ = child.kill();
            panic!("the Ray replay did not finish in 15 minutes");
        }
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    let last = stdout.lines().last().unwrap_or_default();
    assert_eq!(
        verdicts(last),
        verdicts(&String::from_utf8_lossy(&whole.stdout))
    );
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("replay: 4/4 shards done"),
        "{}",
        text(&o)
    );
}
