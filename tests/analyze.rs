//! The analysis as a user runs it: export the golden episodes, open the
//! dataset with pyarrow, DuckDB and Polars, the report against its snapshot,
//! diffs with a known regression, bad input, and `bench` end to end.

use std::path::{Path, PathBuf};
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

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn python() -> String {
    std::env::var("CLEARTRACE_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// The golden episodes as a dataset.
fn golden_dataset(dir: &Path) -> PathBuf {
    let ds = dir.join("dataset");
    let o = cleartrace(&[
        "analyze",
        "export",
        "fixtures/episodes",
        "-o",
        p(&ds),
        "--jobs",
        "2",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    ds
}

#[test]
fn export_then_pyarrow_duckdb_and_polars_read_the_same_rows() {
    let dir = tempfile::tempdir().unwrap();
    let ds = golden_dataset(dir.path());
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ds.join("dataset.json")).unwrap()).unwrap();
    assert_eq!(m["runs"][0]["name"], "episodes");
    assert_eq!(m["runs"][0]["episodes"], 34);
    assert!(ds.join("episodes/run=episodes/part-0.parquet").is_file());
    assert!(ds.join("steps/run=episodes/part-0.parquet").is_file());

    if std::env::var_os("CLEARTRACE_SKIP_INTEROP").is_some() {
        return;
    }
    let out = Command::new(python())
        .arg(root().join("interop/read_dataset.py"))
        .arg(&ds)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["pyarrow_episodes"], 34);
    assert_eq!(v["pyarrow_runs"], serde_json::json!(["episodes"]));
    assert_eq!(v["duckdb_runs"], serde_json::json!(["episodes"]));
    assert!(v["pyarrow_episodes_columns"]
        .as_array()
        .unwrap()
        .iter()
        .any(|c| c == "root_cause"));
    assert!(v["pyarrow_steps_columns"]
        .as_array()
        .unwrap()
        .iter()
        .any(|c| c == "labels"));

    // Our own report must agree with the three readers.
    let report = dir.path().join("report");
    let o = cleartrace(&[
        "analyze",
        "report",
        p(&ds),
        "-o",
        p(&report),
        "--format",
        "json",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report.join("report.json")).unwrap())
            .unwrap();
    for (method, kn) in v["duckdb_counted_success_by_method"].as_object().unwrap() {
        let row = r["ablation"]
            .as_array()
            .unwrap()
            .iter()
            .find(|a| a["level"].is_null() && a["method"] == *method)
            .unwrap();
        assert_eq!([&row["k"], &row["n"]], [&kn[0], &kn[1]], "{method}");
    }
    // Labels counted by DuckDB's unnest equal ours.
    let ours: u64 = r["step_errors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["per_step"]["k"].as_u64().unwrap())
        .sum();
    let theirs: u64 = v["duckdb_labels"]
        .as_object()
        .unwrap()
        .values()
        .map(|c| c.as_u64().unwrap())
        .sum();
    assert_eq!(ours, theirs);
}

/// The report tables of the golden episodes, against the committed snapshot
/// (`tests/snapshots/golden-report.snap`; `cargo insta review` accepts a change).
#[test]
fn report_tables_match_the_snapshot() {
    let dir = tempfile::tempdir().unwrap();
    let ds = golden_dataset(dir.path());
    let report = dir.path().join("report");
    let o = cleartrace(&[
        "analyze",
        "report",
        p(&ds),
        "-o",
        p(&report),
        "--format",
        "csv,json",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    // The provenance names the temporary paths, the date and the build.
    insta::with_settings!({
        filters => vec![(r"(?m)^\| (command line|date|revision) \|.*$", "| $1 | [redacted] |")],
        prepend_module_to_snapshot => false,
        omit_expression => true,
    }, {
        insta::assert_snapshot!("golden-report", md);
    });

    // Uncertainty is visible: every rate cell has an interval.
    assert!(md.contains("## Success by target, clutter level and method (Table I)"));
    let html = std::fs::read_to_string(report.join("report.html")).unwrap();
    assert!(
        html.contains("<svg") && html.matches("<svg").count() >= 5,
        "charts missing"
    );
    assert!(
        !html.contains("http://")
            || html.matches("http://").count()
                == html.matches("xmlns=\"http://www.w3.org/2000/svg\"").count(),
        "external resources in report.html"
    );
    // Every chart is well-formed SVG (checked with Python's XML parser).
    if std::env::var_os("CLEARTRACE_SKIP_INTEROP").is_none() {
        let check = "import re, sys, xml.etree.ElementTree as ET\n\
                     svgs = re.findall(r'<svg.*?</svg>', open(sys.argv[1]).read(), re.S)\n\
                     [ET.fromstring(s) for s in svgs]\n\
                     print(len(svgs))";
        let out = Command::new(python())
            .args(["-c", check])
            .arg(report.join("report.html"))
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", text(&out));
        assert!(
            String::from_utf8_lossy(&out.stdout)
                .trim()
                .parse::<u32>()
                .unwrap()
                >= 5
        );
    }
    for t in [
        "table1",
        "ablation",
        "comparisons",
        "objects",
        "root_causes",
        "root_cause_details",
        "step_errors",
        "cumulative",
        "recovery",
        "costs",
    ] {
        let csv = std::fs::read_to_string(report.join(format!("csv/{t}.csv"))).unwrap();
        assert!(csv.lines().count() >= 2, "{t}.csv is empty");
    }
}

#[test]
fn diff_finds_a_known_regression_and_not_one_in_a_copy() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    for (path, scale) in [(&a, "1.0"), (&b, "0.6")] {
        let o = cleartrace(&[
            "fixtures",
            "synth-dataset",
            "--out",
            p(path),
            "--episodes",
            "3000",
            "--success-scale",
            scale,
        ]);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    }
    let o = cleartrace(&["analyze", "diff", p(&a), p(&a), "--fail-on-regression"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert!(
        text(&o).contains("0 significant regression(s)"),
        "{}",
        text(&o)
    );

    let o = cleartrace(&["analyze", "diff", p(&a), p(&b), "--fail-on-regression"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let s = text(&o);
    assert!(s.contains("REGRESSION") && s.contains("mcnemar"), "{s}");
    let o = cleartrace(&["analyze", "diff", p(&a), p(&b), "--json"]);
    assert_eq!(o.status.code(), Some(0));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let overall = v["rows"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["method"] == "full" && r["level"].is_null() && r["target"].is_null())
        .unwrap();
    assert_eq!(overall["verdict"], "regression");
    assert_eq!(overall["test"], "mcnemar");
    assert!(
        overall["baseline_only"].as_u64().unwrap() > overall["candidate_only"].as_u64().unwrap()
    );
}

#[test]
fn bad_input_gets_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    // Not a dataset.
    let o = cleartrace(&["analyze", "report", p(dir.path())]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o).contains("not a cleartrace dataset"),
        "{}",
        text(&o)
    );
    // A run with one good and one garbage file: the good one is exported,
    // the bad one is named.
    let run = dir.path().join("run");
    std::fs::create_dir_all(&run).unwrap();
    std::fs::copy(
        root().join("fixtures/format/success.mcap"),
        run.join("good.mcap"),
    )
    .unwrap();
    std::fs::copy(
        root().join("fixtures/format/truncated.mcap"),
        run.join("cut.mcap"),
    )
    .unwrap();
    std::fs::write(run.join("garbage.mcap"), b"definitely not an mcap file").unwrap();
    let ds = dir.path().join("ds");
    let o = cleartrace(&["analyze", "export", p(&run), "-o", p(&ds)]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let s = text(&o);
    assert!(s.contains("skipped") && s.contains("garbage.mcap"), "{s}");
    assert!(s.contains("incomplete"), "{s}");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ds.join("dataset.json")).unwrap()).unwrap();
    assert_eq!(m["runs"][0]["episodes"], 2);
    assert_eq!(m["runs"][0]["incomplete"], 1);
    assert_eq!(m["runs"][0]["skipped"].as_array().unwrap().len(), 1);
    // Replaces a dataset, and leaves nothing of the old one or of the staging
    // behind, nor what a killed export left (the lock file, empty but for a
    // pid, stays: docs/FORMAT.md, "One writer per directory").
    std::fs::create_dir_all(dir.path().join(".ds.partial-999999/episodes")).unwrap();
    let o = cleartrace(&["analyze", "export", p(&run), "-o", p(&ds)]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with('.'))
        .filter(|e| e.file_name() != ".ds.lock")
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    // Nothing readable: an error, and the dataset already there is kept.
    let junk = dir.path().join("junk");
    std::fs::create_dir_all(&junk).unwrap();
    std::fs::write(junk.join("x.mcap"), b"junk").unwrap();
    let o = cleartrace(&["analyze", "export", p(&junk), "-o", p(&ds)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("no readable episodes"), "{}", text(&o));
    let kept: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ds.join("dataset.json")).unwrap()).unwrap();
    assert_eq!(kept["runs"][0]["episodes"], 2);
    // Refuses to replace a directory that is not a dataset.
    let o = cleartrace(&["analyze", "export", p(&run), "-o", p(&run)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o).contains("not a cleartrace dataset; refusing"),
        "{}",
        text(&o)
    );
    assert!(run.join("good.mcap").is_file());
    // A bad taxonomy config names the file and the key.
    let cfg = dir.path().join("taxonomy.json");
    std::fs::write(&cfg, r#"{"hold_seconds": 2}"#).unwrap();
    let o = cleartrace(&[
        "analyze",
        "export",
        p(&run),
        "-o",
        p(&ds),
        "--taxonomy-config",
        p(&cfg),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o).contains("taxonomy.json") && text(&o).contains("hold_seconds"),
        "{}",
        text(&o)
    );
    // Diff against a non-dataset.
    let o = cleartrace(&["analyze", "diff", p(&ds), p(&run)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("not a cleartrace dataset"));
}

#[test]
fn bench_runs_end_to_end_on_a_subset() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("20261213T000000Z");
    let o = cleartrace(&["bench", "--limit", "2", "--jobs", "2", "--out", p(&out)]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let s = text(&o);
    assert!(s.contains("Table I"), "{s}");
    assert!(s.contains("report:") && s.contains("report.html"), "{s}");
    for m in ["full", "no-replan", "no-vlm"] {
        let files: Vec<_> = std::fs::read_dir(out.join("episodes").join(m))
            .unwrap()
            .flatten()
            .filter(|e| e.path().extension().is_some_and(|x| x == "mcap"))
            .collect();
        assert_eq!(files.len(), 2, "{m}");
    }
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("dataset/dataset.json")).unwrap())
            .unwrap();
    assert_eq!(m["runs"][0]["name"], "20261213T000000Z");
    assert_eq!(m["runs"][0]["episodes"], 6);
    assert!(
        out.join("report/report.html").is_file() && out.join("report/csv/table1.csv").is_file()
    );
    // A second bench into the same directory is refused, not merged.
    let o = cleartrace(&["bench", "--limit", "1", "--out", p(&out)]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn export_is_byte_identical_across_runs_and_job_counts() {
    let dir = tempfile::tempdir().unwrap();
    let mut digests = Vec::new();
    for (i, jobs) in ["1", "2", "2"].iter().enumerate() {
        let ds = dir.path().join(format!("ds{i}"));
        let o = cleartrace(&[
            "analyze",
            "export",
            "fixtures/episodes",
            "-o",
            p(&ds),
            "--jobs",
            jobs,
        ]);
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
        let mut bytes = Vec::new();
        for t in ["episodes", "steps"] {
            bytes.extend(std::fs::read(ds.join(t).join("run=episodes/part-0.parquet")).unwrap());
        }
        bytes.extend(std::fs::read(ds.join("dataset.json")).unwrap());
        digests.push(cleartrace_schemas::sha256_hex(&bytes));
    }
    assert!(digests.windows(2).all(|w| w[0] == w[1]), "{digests:?}");
}

/// `analyze agreement`: labels written from digests are compared per half;
/// a recording that is not the one judged is refused; `--out` writes the
/// figure reports quote, with both commits.
#[test]
fn agreement_compares_halves_and_refuses_other_recordings() {
    let dir = tempfile::tempdir().unwrap();
    let ds = golden_dataset(dir.path());
    let episodes = root().join("fixtures/episodes");
    let picks = [
        (
            "00-apple-l1-00-no-replan.mcap",
            "no-replan",
            "apple-l1-00",
            1,
            "dev",
        ),
        ("00-mug-l2-00-full.mcap", "full", "mug-l2-00", 2, "dev"),
        (
            "00-pear-l3-00-full.mcap",
            "full",
            "pear-l3-00",
            3,
            "held_out",
        ),
        (
            "00-mug-l1-00-no-vlm.mcap",
            "no-vlm",
            "mug-l1-00",
            1,
            "held_out",
        ),
    ];
    let mut lines = Vec::new();
    for (file, method, scene, level, half) in picks {
        let o = Command::new(env!("CARGO_BIN_EXE_cleartrace"))
            .args(["inspect", "--digest", file])
            .current_dir(&episodes)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(0), "{}", text(&o));
        let sha = cleartrace_schemas::sha256_hex(&o.stdout);
        lines.push(serde_json::json!({
            "episode": file, "method": method, "scene": scene, "level": level,
            "half": half, "digest_sha256": sha, "root_cause": null, "detail": null,
            "judgement": "read from the digest",
        }));
    }
    let labels = dir.path().join("labels.jsonl");
    let write = |v: &[serde_json::Value]| {
        let t: Vec<String> = v.iter().map(|l| l.to_string()).collect();
        std::fs::write(&labels, t.join("\n") + "\n").unwrap();
    };
    write(&lines);
    let out = dir.path().join("agreement.json");
    let o = cleartrace(&[
        "analyze",
        "agreement",
        p(&ds),
        "--labels",
        p(&labels),
        "--episodes",
        p(&episodes),
        "--out",
        p(&out),
        "--labels-commit",
        "aaaa",
        "--rules-commit",
        "bbbb",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let t = text(&o);
    assert!(
        t.contains("dev: 2 episodes") && t.contains("held_out: 2 episodes"),
        "{t}"
    );
    let a: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(
        (a["labels_commit"].as_str(), a["rules_commit"].as_str()),
        (Some("aaaa"), Some("bbbb"))
    );
    assert_eq!(a["held_out"]["episodes"], 2);
    // Each label says null: the episodes the rules call failures disagree,
    // the dev ones are listed and the held-out ones are not.
    let failed_dev = a["dev"]["failures"].as_u64().unwrap();
    assert_eq!(a["dev"]["failures_root_cause_agreed"], 0);
    assert_eq!(t.matches("[dev]").count() as u64, failed_dev, "{t}");
    assert!(!t.contains("[held_out]"), "{t}");
    // Another recording under a judged name.
    lines[1]["digest_sha256"] = "0".repeat(64).into();
    write(&lines);
    let o = cleartrace(&[
        "analyze",
        "agreement",
        p(&ds),
        "--labels",
        p(&labels),
        "--episodes",
        p(&episodes),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        text(&o).contains("00-mug-l2-00-full.mcap: differs from the recording judged"),
        "{}",
        text(&o)
    );
    assert!(
        text(&o).contains("1 of 4 labelled recordings are not the ones judged"),
        "{}",
        text(&o)
    );
}
