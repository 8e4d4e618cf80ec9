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

/// What a reader that lists the directory sees (as pyarrow, DuckDB and
/// Polars do, reading every partition on disk): the `run=` partitions of
/// each table, and whether they are exactly the runs `dataset.json` lists.
fn partitions_on_disk(ds: &Path) -> (Vec<String>, Vec<String>) {
    let list = |table: &str| {
        let mut v: Vec<String> = std::fs::read_dir(ds.join(table))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| !n.starts_with('.'))
            .collect();
        v.sort();
        v
    };
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ds.join("dataset.json")).unwrap()).unwrap();
    let mut listed: Vec<String> = m["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| format!("run={}", r["name"].as_str().unwrap()))
        .collect();
    listed.sort();
    assert_eq!(list("episodes"), listed, "episodes partitions on disk");
    assert_eq!(list("steps"), listed, "steps partitions on disk");
    (list("episodes"), listed)
}

/// Episode and step counts as pyarrow reads the directory, with no help
/// from `dataset.json`.
fn pyarrow_counts(ds: &Path) -> Option<(u64, u64)> {
    if std::env::var_os("CLEARTRACE_SKIP_INTEROP").is_some() {
        return None;
    }
    let script = r#"
import sys, pyarrow.dataset as ds
n = [ds.dataset(sys.argv[1] + "/" + t, format="parquet", partitioning="hive").count_rows() for t in ("episodes", "steps")]
print(n[0], n[1])
"#;
    let o = Command::new(python())
        .args(["-c", script, p(ds)])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let t = String::from_utf8(o.stdout).unwrap();
    let mut it = t.split_whitespace().map(|x| x.parse::<u64>().unwrap());
    Some((it.next().unwrap(), it.next().unwrap()))
}

#[test]
fn an_append_killed_or_failed_anywhere_is_all_or_nothing_for_every_reader() {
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
    let before_counts = pyarrow_counts(&ds);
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
        // The provenance block names the output and the time: not the data.
        let md = std::fs::read_to_string(out.join("report.md")).unwrap();
        md.lines()
            .filter(|l| !l.starts_with("| command line |") && !l.starts_with("| date |"))
            .collect::<Vec<_>>()
            .join("\n")
    };
    let clean = report("r0");
    let append = |envs: &[(&str, &str)]| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_cleartrace"));
        c.args(["analyze", "export", "fixtures/episodes", "--shard", "1/2"])
            .args(["--run-name", "second", "--append", "-o", p(&ds)])
            .current_dir(root());
        for (k, v) in envs {
            c.env(k, v);
        }
        c.output().unwrap()
    };
    // A failure at the last moment (a full disk, say): exit 2, the error
    // named, and nothing of the append anywhere, beside the dataset or in it.
    let o = append(&[("CLEARTRACE_TEST_FAIL_AT", "append-before-swap")]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("injected failure"), "{}", text(&o));
    assert_eq!(std::fs::read(ds.join("dataset.json")).unwrap(), before);
    assert_eq!(partitions_on_disk(&ds).0, ["run=episodes"]);
    assert_eq!(pyarrow_counts(&ds), before_counts);
    let leftovers: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("partial"))
        .collect();
    assert!(leftovers.is_empty(), "left behind: {leftovers:?}");
    // Killed before the exchange: every reader sees the old dataset.
    let o = append(&[("CLEARTRACE_TEST_KILL_AT", "append-before-swap")]);
    assert_eq!(o.status.code(), Some(137), "{}", text(&o));
    assert_eq!(std::fs::read(ds.join("dataset.json")).unwrap(), before);
    assert_eq!(partitions_on_disk(&ds).0, ["run=episodes"]);
    assert_eq!(pyarrow_counts(&ds), before_counts);
    assert_eq!(report("r1"), clean);
    // Killed right after it: every reader sees the whole append.
    let o = append(&[("CLEARTRACE_TEST_KILL_AT", "append-after-swap")]);
    assert_eq!(o.status.code(), Some(137), "{}", text(&o));
    assert_eq!(
        partitions_on_disk(&ds).0,
        ["run=episodes", "run=second"],
        "the append landed whole"
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ds.join("dataset.json")).unwrap()).unwrap();
    let total: u64 = m["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["episodes"].as_u64().unwrap())
        .sum();
    assert_eq!(total, 34, "the two halves hold every golden episode once");
    if let (Some((e0, s0)), Some((e1, s1))) = (before_counts, pyarrow_counts(&ds)) {
        assert_eq!(e1, 34);
        let steps: u64 = m["runs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["steps"].as_u64().unwrap())
            .sum();
        assert_eq!(s1, steps);
        assert!(e0 < e1 && s0 < s1);
    }
    // The previous dataset the kill left beside it goes with the next
    // command on the dataset, and the runs already there are untouched.
    ok(&["analyze", "report", p(&ds), "-o", p(&dir.path().join("r2"))]);
    let o = cleartrace(&[
        "analyze",
        "export",
        "fixtures/episodes",
        "--shard",
        "1/2",
        "--run-name",
        "third",
        "--append",
        "-o",
        p(&ds),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert_eq!(
        partitions_on_disk(&ds).0,
        ["run=episodes", "run=second", "run=third"]
    );
    let leftovers: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("partial"))
        .collect();
    assert!(leftovers.is_empty(), "left behind: {leftovers:?}");
}

/// One scene over four shards: three get nothing. Each shard still
/// succeeds (as one task of an array job must), and the gathering step
/// takes the empty ones in stride.
#[test]
fn empty_shards_succeed_and_are_gathered_in_stride() {
    let dir = tempfile::tempdir().unwrap();
    let merged = dir.path().join("merged");
    let mut empty = 0;
    for i in 0..4 {
        let out = dir.path().join(format!("shard-{i}"));
        let o = cleartrace(&[
            "bench",
            "--limit",
            "1",
            "--methods",
            "no-vlm",
            "--jobs",
            "1",
            "--shard",
            &format!("{i}/4"),
            "--out",
            p(&out),
        ]);
        assert_eq!(o.status.code(), Some(0), "shard {i}: {}", text(&o));
        if text(&o).contains("0 of 1 scenes; nothing to record") {
            empty += 1;
            assert!(out.join("report/report.html").is_file());
        }
        let mut args = vec![
            "analyze".to_string(),
            "export".into(),
            p(&out.join("episodes")).into(),
            "--run-name".into(),
            format!("shard-{i}"),
            "-o".into(),
            p(&merged).into(),
        ];
        if i > 0 {
            args.push("--append".into());
        }
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = cleartrace(&args);
        assert_eq!(o.status.code(), Some(0), "append {i}: {}", text(&o));
        // A replay suite's empty shard replays nothing, and passes.
        let o = cleartrace(&[
            "replay",
            p(&out.join("episodes")),
            "--check",
            "--shard",
            &format!("{i}/4"),
        ]);
        assert_eq!(o.status.code(), Some(0), "replay shard {i}: {}", text(&o));
    }
    assert_eq!(empty, 3, "one scene, four shards");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(merged.join("dataset.json")).unwrap())
            .unwrap();
    assert_eq!(m["runs"].as_array().unwrap().len(), 4);
    let total: u64 = m["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["episodes"].as_u64().unwrap())
        .sum();
    assert_eq!(total, 1);
    ok(&[
        "analyze",
        "report",
        p(&merged),
        "-o",
        p(&dir.path().join("r")),
    ]);
    if std::env::var_os("CLEARTRACE_SKIP_INTEROP").is_none() {
        let v: serde_json::Value = serde_json::from_str(&rows(&merged)).unwrap();
        assert_eq!(v["episodes"].as_array().unwrap().len(), 1);
    }
    // Without --shard, no scene at all is still an error.
    let none = dir.path().join("no-scenes");
    std::fs::create_dir(&none).unwrap();
    let o = cleartrace(&["record", "--scenes", p(&none)]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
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
    assert_eq!(replayed, 34);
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
