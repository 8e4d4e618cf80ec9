//! `cleartrace proxy mcp` between the official Python MCP SDK client and a
//! Python MCP skill server (`interop/skill_client.py`, `interop/skill_server.py`):
//! the recording validates, inspects, exports with nulls for what the
//! boundary cannot see, and replay says it cannot be simulated; the VLM
//! cache join, the episode boundary and a SIGKILL of the proxy. Needs the
//! interop packages (`pip install -r interop/requirements.txt`); set
//! CLEARTRACE_SKIP_INTEROP=1 to skip.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use cleartrace_schemas::{AbsentPart, Action, ErrorCode, ResponseSource, Side, Termination};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn python() -> String {
    std::env::var("CLEARTRACE_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn skip() -> bool {
    std::env::var_os("CLEARTRACE_SKIP_INTEROP").is_some()
}

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_cleartrace")
}

/// `cleartrace proxy mcp EXTRA... --record OUT -- python skill_server.py`, as argv.
fn proxy_argv(out: &Path, extra: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = vec![bin().into(), "proxy".into(), "mcp".into()];
    v.extend(extra.iter().map(|s| s.to_string()));
    v.extend([
        "--record".into(),
        out.display().to_string(),
        "--".into(),
        python(),
        root().join("interop/skill_server.py").display().to_string(),
    ]);
    v
}

/// Runs the Python MCP client with the proxy as its server command.
fn drive(script: &str, out: &Path, extra: &[&str]) -> (serde_json::Value, String) {
    let o = Command::new(python())
        .arg(root().join("interop/skill_client.py"))
        .arg(script)
        .args(proxy_argv(out, extra))
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", python()));
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(
        o.status.success(),
        "client failed:\n{}\n{stderr}",
        String::from_utf8_lossy(&o.stdout)
    );
    let v = serde_json::from_slice(&o.stdout).unwrap_or_else(|e| {
        panic!(
            "client output is not JSON ({e}):\n{}",
            String::from_utf8_lossy(&o.stdout)
        )
    });
    (v, stderr)
}

fn cli(args: &[&str]) -> Output {
    Command::new(bin()).args(args).output().unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn assert_valid(f: &Path) {
    let r = cleartrace_record::validate_file(f);
    assert!(r.is_valid(), "{}: {:?}", f.display(), r.problems);
    let o = cli(&["validate", &f.display().to_string()]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
}

fn actions(ep: &cleartrace_record::Episode) -> Vec<String> {
    ep.steps.iter().map(|s| s.action.display()).collect()
}

#[test]
fn every_tool_call_through_the_proxy_is_a_step_and_absent_parts_are_marked() {
    if skip() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run/robot.mcap");
    std::fs::create_dir_all(out.parent().unwrap()).unwrap();
    let (seen, stderr) = drive("plain", &out, &[]);

    // The client saw the server itself: its name, its tools, its results.
    assert_eq!(seen["server"], "skill-server");
    assert_eq!(
        seen["tools"],
        serde_json::json!(["grasp", "move_to", "observe", "pull", "push", "reset"])
    );
    let calls = seen["calls"].as_array().unwrap();
    assert_eq!(calls[4]["isError"], true, "{}", calls[4]);
    assert_eq!(calls[5]["isError"], false);
    // The server's stderr passed through.
    assert!(
        stderr.contains("skill-server: push -> pushed from the left"),
        "{stderr}"
    );

    assert_valid(&out);
    let ep = cleartrace_record::read_episode(&out).unwrap();
    assert_eq!(
        actions(&ep),
        [
            "observe()",
            "push(left, 0.050)",
            "pull(right, 0.040)",
            "move_to(mug)",
            "grasp()",
            "grasp()",
            r#"teleport({"to":"mars"})"#
        ]
    );
    let s = &ep.steps;
    assert_eq!(s[0].action.external_call().unwrap().name, "observe");
    assert_eq!(
        s[1].action.action,
        Some(Action::Push {
            side: Side::Left,
            dist_m: 0.05
        })
    );
    assert_eq!(s[1].action.reason, "clear the left side");
    assert_eq!(
        s[1].action.tool_call.as_ref().unwrap().arguments["dist_m"],
        0.05
    );
    assert_eq!(
        s[3].action.action,
        Some(Action::MoveTo { name: "mug".into() })
    );
    // Feedback: isError and the content text, with the paper's error code when the text holds one.
    assert!(s[1].outcome.feedback.success);
    assert!(s[1]
        .outcome
        .feedback
        .message
        .contains("pushed from the left by 0.05 m"));
    assert!(!s[4].outcome.feedback.success);
    assert_eq!(s[4].outcome.feedback.error, Some(ErrorCode::GripperSlip));
    assert!(s[5].outcome.feedback.success);
    assert!(!s[6].outcome.feedback.success);
    assert!(
        s[6].outcome.feedback.message.contains("teleport"),
        "{}",
        s[6].outcome.feedback.message
    );
    // Timing: each step spans its call, in order.
    for w in s.windows(2) {
        assert!(w[0].outcome.t_end_ns <= w[1].observation.t_ns);
    }
    assert!(s.iter().all(|x| x.outcome.t_end_ns >= x.observation.t_ns));
    // Absent parts are listed, in the header for the episode and in every
    // step; without a success rule the episode's success is unknown.
    use AbsentPart::*;
    assert_eq!(
        ep.header.absent,
        [Scene, Camera, Prompt, Vlm, Trajectory, EpisodeSuccess]
    );
    assert!(!ep.header.is_simulable());
    for x in s {
        assert_eq!(
            x.observation.absent,
            [
                ObjectPoses,
                Camera,
                Image,
                Prompt,
                Vlm,
                Trajectory,
                TargetLift
            ]
        );
        assert!(x.image.data.is_empty() && x.trajectory.samples.is_empty());
        assert_eq!(x.vlm.source, ResponseSource::Mcp);
        assert_eq!(x.vlm.raw_reply, None);
    }
    let outcome = ep.outcome.as_ref().unwrap();
    assert_eq!(outcome.termination, Termination::Ended);
    assert_eq!(outcome.steps, 7);
    assert_eq!(ep.report.topic_counts.get("/camera/rgb"), None);

    // inspect reads it; replay says it cannot be simulated (exit 2).
    let o = cli(&["inspect", &out.display().to_string()]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert!(text(&o).contains("push(left, 0.050)"), "{}", text(&o));
    let o = cli(&["replay", &out.display().to_string()]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("cannot be simulated"), "{}", text(&o));
    let o = cli(&[
        "replay",
        "--check",
        &out.parent().unwrap().display().to_string(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("EXTERNAL"), "{}", text(&o));

    // analyze export: one row per call, nulls where nothing was measured.
    let dataset = dir.path().join("dataset");
    let o = cli(&[
        "analyze",
        "export",
        &out.parent().unwrap().display().to_string(),
        "--out",
        &dataset.display().to_string(),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let check = r#"
import json, sys, pyarrow.parquet as pq
d = sys.argv[1]
steps = pq.read_table(d + "/steps").to_pylist()
eps = pq.read_table(d + "/episodes").to_pylist()
print(json.dumps({"steps": steps, "episodes": eps}, default=str))
"#;
    let o = Command::new(python())
        .args(["-c", check])
        .arg(&dataset)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let rows = v["steps"].as_array().unwrap();
    assert_eq!(rows.len(), 7);
    let by_step = |k: i64| rows.iter().find(|r| r["step"] == k).unwrap();
    assert_eq!(by_step(0)["action"], "observe");
    assert_eq!(by_step(0)["valid"], true);
    assert_eq!(by_step(1)["action"], "push");
    assert_eq!(by_step(1)["args"], r#"{"dist_m":0.05,"side":"left"}"#);
    assert_eq!(by_step(4)["feedback_code"], "gripper_slip");
    for r in rows {
        for col in [
            "target_lift_m",
            "finger_contacts_max",
            "latency_s",
            "target_displacement_m",
            "clearance_before_m",
            "prompt_tokens",
        ] {
            assert!(r[col].is_null(), "{col} should be null: {r}");
        }
        assert_eq!(r["vlm_called"], false);
        assert_eq!(r["response_source"], "mcp");
    }
    let e = &v["episodes"][0];
    assert_eq!(e["source"], "external");
    assert_eq!(e["termination"], "ended");
    assert!(
        e["max_lift_m"].is_null() && e["hold_time_s"].is_null(),
        "{e}"
    );
    assert!(e["root_cause"].is_null(), "{e}");
}

fn write_exchange(
    dir: &Path,
    key: &str,
    reply: &str,
    t_unix_ns: u64,
    image: Option<&[u8]>,
    text: &str,
) {
    let mut content = vec![serde_json::json!({"type": "text", "text": text})];
    if let Some(bytes) = image {
        let sha = cleartrace_schemas::sha256_hex(bytes);
        std::fs::create_dir_all(dir.join("images")).unwrap();
        std::fs::write(dir.join("images").join(&sha), bytes).unwrap();
        content.push(serde_json::json!({"type": "image_url", "image_sha256": sha, "media_type": "image/png"}));
    }
    let x = serde_json::json!({
        "key": key,
        "step": 0,
        "raw_reply": reply,
        "usage": {"prompt_tokens": 900, "completion_tokens": 40, "total_tokens": 940},
        "finish_reason": "stop",
        "request": {"model": "Qwen/Qwen3-VL-32B-Instruct", "temperature": 0.0, "seed": 7, "max_tokens": 256},
        "messages": [
            {"role": "system", "content": [{"type": "text", "text": "You clear clutter."}]},
            {"role": "user", "content": content}
        ],
        "reasoning": "the left side is free",
        "recorded_unix_ns": t_unix_ns,
    });
    std::fs::write(
        dir.join(format!("{key}.json")),
        serde_json::to_vec_pretty(&x).unwrap(),
    )
    .unwrap();
}

#[test]
fn the_vlm_cache_joins_a_call_only_when_one_exchange_fits() {
    if skip() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    std::fs::create_dir_all(&cache).unwrap();
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    let png = |shade: u8| cleartrace_record::encode_png_rgb(&[shade; 4 * 3 * 3], 4, 3);
    let (old_png, new_png) = (png(10), png(200));
    let push = r#"{"action": "push", "args": {"side": "left", "dist_m": 0.05}, "reason": "clear the left"}"#;
    let k = |c: char| c.to_string().repeat(64);
    // Two exchanges hold the push, and nothing tells which one asked for it.
    write_exchange(
        &cache,
        &k('a'),
        push,
        now - 20_000_000_000,
        Some(old_png.as_slice()),
        "older",
    );
    write_exchange(
        &cache,
        &k('b'),
        &format!("```json\n{push}\n```"),
        now - 10_000_000_000,
        Some(new_png.as_slice()),
        "newer",
    );
    // A pull reply recorded after the call cannot have produced it.
    write_exchange(
        &cache,
        &k('c'),
        r#"{"action": "pull", "args": {"side": "right", "dist_m": 0.04}}"#,
        now + 3_600_000_000_000,
        None,
        "future",
    );
    // move_to joins, but its image bytes are missing: the image stays absent.
    write_exchange(
        &cache,
        &k('d'),
        r#"{"action": "move_to", "args": {"name": "mug"}}"#,
        now - 5_000_000_000,
        None,
        "mug",
    );
    std::fs::write(cache.join("broken.json"), b"{ not json").unwrap();

    let out = dir.path().join("joined.mcap");
    let (_, stderr) = drive(
        "plain",
        &out,
        &["--vlm-cache", &cache.display().to_string()],
    );
    assert!(stderr.contains("broken.json: skipped"), "{stderr}");
    assert_valid(&out);
    let ep = cleartrace_record::read_episode(&out).unwrap();
    let s = &ep.steps;
    use AbsentPart::*;
    assert_eq!(
        ep.header.absent,
        [Scene, Camera, Trajectory, EpisodeSuccess]
    );

    // push: two exchanges hold it and nothing ties either to this session
    // (no header, no tool result of it in the requests): ambiguous, none
    // is taken, and both are named.
    let p = &s[1];
    assert_eq!(p.vlm.source, ResponseSource::Mcp);
    assert!(p.observation.is_absent(Image) && p.observation.is_absent(Prompt));
    let w = p
        .action
        .warnings
        .iter()
        .find(|w| w.code == "ambiguous_vlm_join")
        .expect("an ambiguous join");
    assert!(
        w.message.contains(&k('a')) && w.message.contains(&k('b')),
        "{}",
        w.message
    );
    assert_eq!(ep.report.topic_counts.get("/camera/rgb"), None);
    // The header is written before the first join, so it does not name a
    // model it has not seen yet; the joined step names its request's.
    assert_eq!(ep.header.planner.request.model, None);
    assert_eq!(
        s[3].vlm.request.model.as_deref(),
        Some("Qwen/Qwen3-VL-32B-Instruct")
    );

    // pull: no exchange before the call holds it.
    assert_eq!(s[2].vlm.source, ResponseSource::Mcp);
    assert!(s[2].observation.is_absent(Vlm) && s[2].observation.is_absent(Prompt));
    // move_to: joined (the one exchange that holds it), image absent.
    assert_eq!(s[3].vlm.cache_key, k('d'));
    assert_eq!(s[3].vlm.usage.unwrap().total_tokens, 940);
    assert!(s[3].observation.is_absent(Image) && !s[3].observation.is_absent(Prompt));
    assert!(format!("{:?}", s[3].prompt.messages[1]).contains("mug"));
    // observe and the grasps: nothing in the cache asked for them.
    for i in [0, 4, 5, 6] {
        assert!(s[i].observation.is_absent(Vlm), "step {i}");
    }
}

#[test]
fn the_boundary_tool_ends_an_episode_and_the_next_call_starts_a_file() {
    if skip() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ep.mcap");
    drive("boundary", &out, &["--episode-boundary", "reset"]);
    let files = [
        out.clone(),
        dir.path().join("ep-0001.mcap"),
        dir.path().join("ep-0002.mcap"),
    ];
    let expected: [&[&str]; 3] = [
        &["push(left, 0.050)", r#"reset({"scene":"b"})"#],
        &["pull(center, 0.100)", "grasp()", r#"reset({"scene":"c"})"#],
        &["move_to(apple)"],
    ];
    for (f, want) in files.iter().zip(expected) {
        assert_valid(f);
        let ep = cleartrace_record::read_episode(f).unwrap();
        assert_eq!(actions(&ep), want, "{}", f.display());
        assert_eq!(ep.outcome.unwrap().termination, Termination::Ended);
    }
    assert!(!dir.path().join("ep-0003.mcap").exists());
}

/// The test is the client: raw JSON-RPC lines, so that it can kill the
/// proxy with SIGKILL right after a result arrived.
#[test]
fn a_killed_proxy_leaves_every_step_whose_result_the_client_saw() {
    if skip() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("killed.mcap");
    let argv = proxy_argv(&out, &[]);
    let mut proxy = Command::new(&argv[0])
        .args(&argv[1..])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut to = proxy.stdin.take().unwrap();
    let mut from = BufReader::new(proxy.stdout.take().unwrap());
    let mut ask = |line: serde_json::Value, answer: bool| -> Option<serde_json::Value> {
        writeln!(to, "{line}").unwrap();
        to.flush().unwrap();
        answer.then(|| {
            let mut l = String::new();
            from.read_line(&mut l).unwrap();
            serde_json::from_str(&l).unwrap()
        })
    };
    use serde_json::json;
    ask(
        json!({"jsonrpc": "2.0", "id": 0, "method": "initialize", "params": {"protocolVersion": "2025-06-18", "capabilities": {}, "clientInfo": {"name": "test", "version": "1"}}}),
        true,
    );
    ask(
        json!({"jsonrpc": "2.0", "method": "notifications/initialized"}),
        false,
    );
    for (id, tool, side) in [(1, "push", "left"), (2, "pull", "right")] {
        let r = ask(
            json!({"jsonrpc": "2.0", "id": id, "method": "tools/call", "params": {"name": tool, "arguments": {"side": side, "dist_m": 0.05}}}),
            true,
        )
        .unwrap();
        assert_eq!(r["id"], id, "{r}");
    }
    // The result of step 1 has reached the client: kill at once.
    proxy.kill().unwrap();
    proxy.wait().unwrap();

    let ep = cleartrace_record::read_episode(&out).unwrap();
    assert!(ep.is_damaged() && ep.outcome.is_none());
    assert_eq!(actions(&ep), ["push(left, 0.050)", "pull(right, 0.050)"]);
    let recovered = dir.path().join("recovered.mcap");
    let o = cli(&[
        "recover",
        &out.display().to_string(),
        "-o",
        &recovered.display().to_string(),
    ]);
    assert!(matches!(o.status.code(), Some(0 | 3)), "{}", text(&o));
    assert_valid(&recovered);
    let ep = cleartrace_record::read_episode(&recovered).unwrap();
    assert_eq!(ep.steps.len(), 2);
    assert!(!ep.header.is_simulable());
}
