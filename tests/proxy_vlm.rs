//! `cleartrace proxy vlm` with the official OpenAI Python SDK as its client
//! and `interop/fake_vlm.py` as the upstream; `cleartrace record` against an
//! HTTPS upstream with a private CA; caches written by the proxy and by the
//! engine used by the other; the API key in no recorded byte; an agent loop
//! (OpenAI SDK and MCP SDK) recorded through both proxies. Loopback only.
//! Needs the interop packages (`scripts/test` installs them).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use serde_json::Value;

mod common;
use common::{proxy_vlm, python, root, Running};

/// The fake upstream; returns it and its base URL.
fn upstream(tls_dir: Option<&Path>) -> (Running, String) {
    let mut cmd = Command::new(python());
    cmd.arg(root().join("interop/fake_vlm.py"))
        .args(["--lifetime", "300"])
        .stdout(Stdio::piped());
    if let Some(d) = tls_dir {
        cmd.arg("--tls").arg(d);
    }
    let mut child = cmd
        .spawn()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", python()));
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let port = line.trim().trim_start_matches("listening on ").to_string();
    let scheme = if tls_dir.is_some() { "https" } else { "http" };
    (Running(child), format!("{scheme}://127.0.0.1:{port}"))
}

fn skip() -> bool {
    std::env::var_os("CLEARTRACE_SKIP_INTEROP").is_some()
}

fn agent(base_url: &str, extra: &[&str]) -> Value {
    let o = Command::new(python())
        .arg(root().join("interop/openai_agent.py"))
        .arg(base_url)
        .args(extra)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "agent failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

fn cleartrace(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cleartrace"))
        .args(args)
        .current_dir(root())
        .output()
        .unwrap()
}

/// `cleartrace record --planner vlm` of one scene against `url`, one job.
fn record_vlm(scene: &str, url: &str, model: &str, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "record",
        "--scenes",
        scene,
        "--planner",
        "vlm",
        "--vlm-url",
        url,
        "--model",
        model,
        "--jobs",
        "1",
        "--out",
        s(out),
    ];
    args.extend_from_slice(extra);
    cleartrace(&args)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

const GRASP: &str = r#"{"action": "grasp", "args": {}, "reason": "the target is clear"}"#;

#[test]
fn the_openai_sdk_is_recorded_live_and_replayed_offline_byte_for_byte() {
    if skip() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let (up, up_url) = upstream(None);
    let (live, url) = proxy_vlm(&["--upstream", &up_url, "--cache", s(&cache)]);
    let first = agent(&url, &["--concurrent", "4"]);
    drop(live);
    drop(up);

    let replies = first["replies"].as_array().unwrap();
    assert_eq!(replies.len(), 18);
    for r in replies {
        let (model, reply) = (r["model"].as_str().unwrap(), &r["reply"]);
        match model {
            "tool" => {
                let calls = if r["stream"] == true {
                    reply["tool_calls"]["0"].clone()
                } else {
                    reply["tool_calls"][0].clone()
                };
                assert_eq!(calls["name"], "grasp", "{r}");
                assert_eq!(calls["arguments"], "{}", "{r}");
                assert_eq!(reply["finish_reason"], "tool_calls");
            }
            _ => assert_eq!(reply["content"], GRASP, "{r}"),
        }
        if model == "reasoning" {
            assert_eq!(
                reply["reasoning"],
                "The target is free on all sides, so grasp."
            );
        }
        if r["stream"] == true {
            assert_eq!(reply["usage"]["total_tokens"], 843, "{r}");
        }
    }
    // Nine distinct requests (3 steps x 3 models): streaming is not keyed.
    let entries = std::fs::read_dir(&cache)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .path()
                .extension()
                .is_some_and(|x| x == "json")
        })
        .count();
    assert_eq!(entries, 9);
    assert!(
        cache.join("images").read_dir().unwrap().count() == 1,
        "the one image is stored once"
    );
    let text: String = std::fs::read_dir(&cache)
        .unwrap()
        .map(|e| std::fs::read_to_string(e.unwrap().path()).unwrap_or_default())
        .collect();
    assert!(!text.contains("sk-agent-side-key"), "no key in the cache");

    // Offline: the upstream is gone, and every reply comes back identical.
    let (_offline, url) = proxy_vlm(&["--cache", s(&cache), "--miss", "fail"]);
    let second = agent(&url, &["--unseen"]);
    assert_eq!(first["replies"], second["replies"]);
    assert_eq!(
        second["models"],
        serde_json::json!(["plain", "reasoning", "tool"])
    );
    let unseen = &second["unseen"];
    assert_eq!(unseen["status"], 404, "{unseen}");
    assert!(
        unseen["message"]
            .as_str()
            .unwrap()
            .contains("cache miss for key"),
        "{unseen}"
    );
}

#[test]
fn a_level_3_episode_is_recorded_over_https_with_a_private_ca() {
    if skip() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (_up, url) = upstream(Some(dir.path()));
    let out = dir.path().join("run");
    let scene = "fixtures/clutter-bench/mug-l3-00.json";
    let ca = dir.path().join("ca.pem");
    let o = record_vlm(
        scene,
        &url,
        "reasoning",
        &out,
        &["--ca-cert", s(&ca), "--stream"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v = cleartrace(&["validate", s(&out)]);
    assert!(v.status.success(), "{}", String::from_utf8_lossy(&v.stdout));
    let i = cleartrace(&["inspect", "--json", s(&out)]);
    let text = String::from_utf8_lossy(&i.stdout);
    assert!(text.contains("grasp"), "{text}");
    assert!(!text.contains("transport_error"), "{text}");

    // Without the CA the steps say why no reply came.
    let out2 = dir.path().join("run2");
    let o = record_vlm(scene, &url, "plain", &out2, &[]);
    let all = format!(
        "{}{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
        episode_bytes(&out2)
    );
    assert!(all.contains("--ca-cert"), "{all}");
}

/// Every byte under `dir` as text, with each MCAP file's chunks
/// decompressed: message data, metadata and attachments.
fn episode_bytes(dir: &Path) -> String {
    let mut out = String::new();
    for p in walk(dir) {
        let bytes = std::fs::read(&p).unwrap();
        out.push_str(&String::from_utf8_lossy(&bytes));
        if p.extension().is_some_and(|x| x == "mcap") {
            for r in mcap::read::ChunkFlattener::new(&bytes).unwrap() {
                match r {
                    Ok(mcap::records::Record::Message { data, .. }) => {
                        out.push_str(&String::from_utf8_lossy(&data))
                    }
                    Ok(mcap::records::Record::Metadata(m)) => out.push_str(&format!("{m:?}")),
                    Ok(mcap::records::Record::Attachment { data, .. }) => {
                        out.push_str(&String::from_utf8_lossy(&data))
                    }
                    Ok(_) => {}
                    Err(e) => panic!("{}: {e}", p.display()),
                }
            }
        }
    }
    out
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(rd) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in rd {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[test]
fn caches_of_the_engine_and_of_the_proxy_serve_each_other() {
    if skip() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (up, up_url) = upstream(None);
    let scene = "fixtures/clutter-bench/apple-l1-00.json";
    let record = |url: &str, out: &Path, extra: &[&str]| {
        let o = record_vlm(scene, url, "plain", out, extra);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        std::fs::read_to_string(out.join("manifest.json")).unwrap()
    };
    // The engine writes a cache; the proxy serves it offline to the engine.
    let engine_cache = dir.path().join("engine-cache");
    record(
        &up_url,
        &dir.path().join("a"),
        &["--cache", s(&engine_cache)],
    );
    {
        let (_p, url) = proxy_vlm(&["--cache", s(&engine_cache), "--miss", "fail"]);
        record(&url, &dir.path().join("b"), &[]);
    }
    // The proxy writes a cache; the engine reads it with no server at all.
    let proxy_cache = dir.path().join("proxy-cache");
    {
        let (_p, url) = proxy_vlm(&["--upstream", &up_url, "--cache", s(&proxy_cache)]);
        record(&url, &dir.path().join("c"), &[]);
    }
    drop(up);
    record(
        "http://127.0.0.1:9",
        &dir.path().join("d"),
        &["--cache", s(&proxy_cache), "--miss-policy", "fail"],
    );
    for run in ["b", "d"] {
        let i = cleartrace(&["inspect", "--json", s(&dir.path().join(run))]);
        let text = String::from_utf8_lossy(&i.stdout);
        assert!(
            !text.contains("infrastructure") && !text.contains("cache miss"),
            "{run}: {text}"
        );
        assert!(text.contains("grasp"), "{run}: {text}");
    }
}

#[test]
fn an_error_that_echoes_the_key_leaves_it_in_no_recorded_byte() {
    if skip() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (_up, url) = upstream(None);
    let key = "sk-live-0123456789abcdefSECRET";
    let out = dir.path().join("run");
    let o = Command::new(env!("CARGO_BIN_EXE_cleartrace"))
        .args([
            "record",
            "--scenes",
            "fixtures/clutter-bench/apple-l1-00.json",
            "--planner",
            "vlm",
            "--vlm-url",
            &url,
            "--model",
            "echo-auth",
            "--api-key-env",
            "CLEARTRACE_ECHO_TEST_KEY",
            "--jobs",
            "1",
            "--out",
            s(&out),
        ])
        .env("CLEARTRACE_ECHO_TEST_KEY", key)
        .current_dir(root())
        .output()
        .unwrap();
    let printed = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!walk(&out).is_empty());
    let all = episode_bytes(&out);
    assert!(
        !all.contains("0123456789abcdef") && !all.contains("SECRET"),
        "the key is in a recorded byte"
    );
    assert!(!printed.contains("SECRET"), "{printed}");
    assert!(all.contains("[REDACTED]"), "the error is kept, redacted");
}

/// `interop/grasp_agent.py` with its VLM at `base_url` and its MCP skill
/// server behind `cleartrace proxy mcp --record out --vlm-cache cache`.
fn grasp_agent(base_url: &str, out: &Path, cache: &Path) -> Value {
    let o = Command::new(python())
        .arg(root().join("interop/grasp_agent.py"))
        .arg(base_url)
        .arg(env!("CARGO_BIN_EXE_cleartrace"))
        .args(["proxy", "mcp", "--record", s(out), "--vlm-cache", s(cache)])
        .args(["--episode-boundary", "reset", "--", &python()])
        .arg(root().join("interop/skill_server.py"))
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "the agent failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn an_agent_loop_is_recorded_through_both_proxies_and_reruns_offline_with_the_same_calls() {
    if skip() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("vlm-cache");
    let live_out = dir.path().join("live/episode.mcap");
    std::fs::create_dir_all(live_out.parent().unwrap()).unwrap();
    let live = {
        let (_up, up_url) = upstream(None);
        let (_vlm, url) = proxy_vlm(&["--upstream", &up_url, "--cache", s(&cache)]);
        grasp_agent(&url, &live_out, &cache)
    };
    let tools: Vec<&str> = live["calls"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["tool"].as_str().unwrap())
        .collect();
    assert_eq!(tools, ["push", "grasp", "grasp", "reset"], "{live}");
    assert_eq!(live["calls"][1]["isError"], true, "the first grasp slips");

    // The recording: every tools/call a step, the skill steps joined with
    // the exchange that asked for them.
    let o = cleartrace(&["validate", s(&live_out)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
    let ep = cleartrace_record::read_episode(&live_out).unwrap();
    let names: Vec<String> = ep
        .steps
        .iter()
        .map(|st| st.action.tool_call.as_ref().unwrap().name.clone())
        .collect();
    assert_eq!(
        names,
        ["observe", "push", "observe", "grasp", "observe", "grasp", "reset"]
    );
    let push = &ep.steps[1];
    assert_eq!(
        push.vlm.source,
        cleartrace_schemas::ResponseSource::External
    );
    assert_eq!(
        push.action.action,
        Some(cleartrace_schemas::Action::Push {
            side: cleartrace_schemas::Side::Left,
            dist_m: 0.05
        })
    );
    assert_eq!(push.action.reason, "clear the left side");
    assert!(push.vlm.raw_reply.as_deref().unwrap().contains("push"));
    assert_eq!((push.image.width, push.image.height), (8, 8));
    assert!(!push.prompt.messages.is_empty());
    assert_eq!(
        ep.steps[3].outcome.feedback.error,
        Some(cleartrace_schemas::ErrorCode::GripperSlip)
    );
    assert!(ep.steps[5].outcome.feedback.success);
    // Steps the VLM did not ask for carry no exchange.
    assert_eq!(
        ep.steps[0].vlm.source,
        cleartrace_schemas::ResponseSource::Mcp
    );

    let o = cleartrace(&["inspect", "--json", s(&live_out)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let dataset = dir.path().join("dataset");
    let o = cleartrace(&[
        "analyze",
        "export",
        s(live_out.parent().unwrap()),
        "-o",
        s(&dataset),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows = Command::new(python())
        .args([
            "-c",
            "import sys, pyarrow.dataset as ds; \
             print(ds.dataset(sys.argv[1] + '/steps', format='parquet', partitioning='hive').count_rows())",
            s(&dataset),
        ])
        .output()
        .unwrap();
    assert_eq!(String::from_utf8_lossy(&rows.stdout).trim(), "7");

    // Offline: the upstream gone, every request answered from the cache.
    let offline_out = dir.path().join("offline/episode.mcap");
    std::fs::create_dir_all(offline_out.parent().unwrap()).unwrap();
    let (_vlm, url) = proxy_vlm(&["--cache", s(&cache), "--miss", "fail"]);
    let offline = grasp_agent(&url, &offline_out, &cache);
    assert_eq!(offline["replies"], live["replies"]);
    assert_eq!(offline["calls"], live["calls"]);
    let again = cleartrace_record::read_episode(&offline_out).unwrap();
    let calls = |e: &cleartrace_record::Episode| -> Vec<_> {
        e.steps
            .iter()
            .map(|st| st.action.tool_call.clone())
            .collect()
    };
    assert_eq!(calls(&again), calls(&ep));
}

/// A cache with bad entries beside a good one: the proxy starts, counts
/// the good one, names every bad one with its reason, and never blocks on
/// a FIFO.
#[cfg(unix)]
#[test]
fn bad_cache_entries_are_skipped_by_name_and_the_proxy_starts_with_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    std::fs::create_dir(&cache).unwrap();
    let key = "ab".repeat(32);
    std::fs::write(
        cache.join(format!("{key}.json")),
        format!(r#"{{"key": "{key}", "step": 0, "raw_reply": "{{}}"}}"#),
    )
    .unwrap();
    std::fs::write(cache.join("truncated.json"), r#"{"key": "#).unwrap();
    std::fs::create_dir(cache.join("dir.json")).unwrap();
    std::os::unix::fs::symlink(cache.join("loop.json"), cache.join("loop.json")).unwrap();
    assert!(Command::new("mkfifo")
        .arg(cache.join("fifo.json"))
        .status()
        .unwrap()
        .success());
    let mut child = Command::new(env!("CARGO_BIN_EXE_cleartrace"))
        .args(["proxy", "vlm", "--listen", "127.0.0.1:0", "--miss", "fail"])
        .arg("--cache")
        .arg(&cache)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut r = BufReader::new(child.stderr.take().unwrap());
    let mut lines = Vec::new();
    for _ in 0..5 {
        let mut line = String::new();
        r.read_line(&mut line).unwrap();
        lines.push(line);
    }
    let _ = child.kill();
    let _ = child.wait();
    let all = lines.concat();
    assert!(
        lines[0].contains("1 cached replies, 4 unreadable files skipped"),
        "{all}"
    );
    for (name, why) in [
        ("truncated.json", "not a cached reply"),
        ("dir.json", "a directory"),
        ("loop.json", "link"),
        ("fifo.json", "not a regular file"),
    ] {
        assert!(
            lines
                .iter()
                .any(|l| l.contains("warning: skipped") && l.contains(name) && l.contains(why)),
            "{name}: {all}"
        );
    }
}

/// `replay --replan --planner vlm` against the loopback stand-in: a model
/// that answers as the recording did keeps every episode; one that pushes
/// at step 0 where the recording grasped branches at exactly step 0 of each
/// episode, with the outcomes of a full new run of that model; and the
/// comparison runs again from the cache alone, with no server.
#[test]
fn replanning_under_a_new_model_branches_where_it_answers_differently() {
    if skip() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (up, url) = upstream(None);
    let scenes = dir.path().join("scenes");
    std::fs::create_dir_all(&scenes).unwrap();
    for sc in ["mug-l2-04", "pear-l3-08"] {
        std::fs::copy(
            root().join(format!("fixtures/clutter-bench/{sc}.json")),
            scenes.join(format!("{sc}.json")),
        )
        .unwrap();
    }
    let recorded = dir.path().join("plain");
    let o = record_vlm(s(&scenes), &url, "plain", &recorded, &[]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let full = dir.path().join("agent-full");
    let o = record_vlm(s(&scenes), &url, "agent", &full, &[]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let replan = |model: &str, vlm: &str, cache: &Path, out: &Path| -> Value {
        let o = cleartrace(&[
            "replay",
            s(&recorded),
            "--replan",
            "--planner",
            "vlm",
            "--vlm-url",
            vlm,
            "--model",
            model,
            "--cache",
            s(cache),
            "--out",
            s(out),
            "--json",
        ]);
        let t = String::from_utf8_lossy(&o.stdout).to_string();
        assert_eq!(
            o.status.code(),
            Some(0),
            "{t}{}",
            String::from_utf8_lossy(&o.stderr)
        );
        serde_json::from_str(&t[t.find('{').unwrap()..]).unwrap()
    };
    let kept = replan(
        "plain",
        &url,
        &dir.path().join("cache-plain"),
        &dir.path().join("same"),
    );
    for e in kept["episodes"].as_array().unwrap() {
        assert_eq!(e["verdict"], "kept", "{e}");
    }
    let cache = dir.path().join("cache-agent");
    let changed = replan("agent", &url, &cache, &dir.path().join("agent"));
    let eps = changed["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), 2);
    for e in eps {
        assert_eq!(e["changed_step"], 0, "{e}");
        assert_eq!(e["recorded_action"], "grasp()", "{e}");
        assert_eq!(e["new_action"], "push(left, 0.050)", "{e}");
        let name = Path::new(e["source"].as_str().unwrap())
            .file_name()
            .unwrap()
            .to_owned();
        let f = cleartrace_record::read_episode(full.join(&name)).unwrap();
        assert_eq!(e["success"], f.outcome.as_ref().unwrap().succeeded(), "{e}");
        let b = cleartrace_record::read_episode(e["path"].as_str().unwrap()).unwrap();
        assert_eq!(b.steps.len(), f.steps.len(), "{e}");
        for (x, y) in b.steps.iter().zip(&f.steps) {
            assert_eq!(x.trajectory.final_digest, y.trajectory.final_digest, "{e}");
        }
    }
    // No server: the cache answers the same requests.
    drop(up);
    let again = replan(
        "agent",
        "http://127.0.0.1:9",
        &cache,
        &dir.path().join("agent-offline"),
    );
    let verdicts = |v: &Value| -> Vec<String> {
        v["episodes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["verdict"].to_string())
            .collect()
    };
    assert_eq!(verdicts(&again), verdicts(&changed));
}
