//! A user's own system, recorded at its boundaries: six agents written with
//! the official `openai` and `mcp` SDKs (`interop/mujoco_agent.py`), three
//! at a time, each on an MCP skill server of its own backed by MuJoCo
//! (`interop/mujoco_skill_server.py`: skills with signatures of its own,
//! `observe` returning image content and poses), all through one `proxy vlm`
//! cache in front of an HTTPS thinking-model stand-in
//! (`interop/thinking_vlm.py`, a self-signed certificate made with
//! `openssl req -x509`, streamed and not). Live, then offline with
//! `--miss fail`: every joined step carries its own agent's last
//! observation; success, latency and model are what was measured; the
//! server's feedback codes are kept. Needs the interop packages and
//! `openssl`; CLEARTRACE_SKIP_INTEROP=1 skips.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use cleartrace_record::{read_episode, Episode};
use cleartrace_schemas::{AbsentPart, CacheStatus, ContentPart, ErrorCode, ResponseSource};
use serde_json::Value;

mod common;
use common::{proxy_vlm, python, root, Running};

const MODEL: &str = "qwen3-vl-thinking-stand-in";

/// Scene, streamed, whether the agent sends a session header.
const AGENTS: [(&str, bool, bool); 6] = [
    ("clear", false, true),
    ("blocked", true, true),
    ("knockout", false, true),
    ("unknown_tool", true, false),
    ("bad_args", false, false),
    ("far", true, false),
];

/// The level each scene is stated to be (`proxy mcp --scene`).
fn level_of(scene: &str) -> u8 {
    match scene {
        "clear" | "unknown_tool" => 1,
        "blocked" | "bad_args" => 2,
        _ => 3,
    }
}

/// The Clutter-Bench scene file a user writes for one of the MuJoCo scenes
/// (`interop/mujoco_skill_server.py`): the target and level are what the
/// analysis needs from it.
fn scene_file(dir: &Path, scene: &str) -> PathBuf {
    type Xy = (f64, f64);
    let (target, obstacle, xy): (Xy, (&str, &str), Xy) = match scene {
        "clear" => ((0.0, 0.0), ("can", "002_master_chef_can"), (0.15, 0.10)),
        "blocked" => ((0.0, 0.0), ("box", "003_cracker_box"), (0.0, 0.05)),
        "knockout" => ((0.05, 0.0), ("can", "002_master_chef_can"), (0.0, 0.2)),
        "unknown_tool" => ((0.0, -0.05), ("can", "002_master_chef_can"), (0.12, -0.12)),
        "bad_args" => ((-0.05, 0.0), ("box", "003_cracker_box"), (0.1, 0.1)),
        _ => ((0.08, 0.08), ("can", "002_master_chef_can"), (-0.12, 0.0)),
    };
    let v = serde_json::json!({
        "benchmark": "mujoco-lab",
        "scene_id": format!("mujoco-{scene}"),
        "target": {"name": "mug", "object_id": "025_mug",
                   "pose": {"x_m": target.0, "y_m": target.1, "yaw_rad": 0.0}},
        "obstacles": [{"name": obstacle.0, "object_id": obstacle.1,
                       "pose": {"x_m": xy.0, "y_m": xy.1, "yaw_rad": 0.0}}],
        "level": level_of(scene),
        "scene_index": 0,
    });
    let p = dir.join(format!("{scene}.scene.json"));
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    p
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A self-signed certificate made the common way (`CA:TRUE`).
fn certificate(dir: &Path) -> (PathBuf, PathBuf) {
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    let o = Command::new("openssl")
        .args([
            "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2",
        ])
        .args([
            "-subj",
            "/CN=127.0.0.1",
            "-addext",
            "subjectAltName=IP:127.0.0.1",
        ])
        .arg("-keyout")
        .arg(&key)
        .arg("-out")
        .arg(&cert)
        .output()
        .expect("openssl");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    (cert, key)
}

fn upstream(cert: &Path, key: &Path) -> (Running, String) {
    let mut child = Command::new(python())
        .arg(root().join("interop/thinking_vlm.py"))
        .args([cert, key])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let port = line.trim().trim_start_matches("listening on ").to_string();
    (Running(child), format!("https://127.0.0.1:{port}/v1"))
}

/// The six agents, three at a time; their outputs in `AGENTS` order.
fn run_agents(vlm_url: &str, cache: &Path, out: &Path) -> Vec<Value> {
    std::fs::create_dir_all(out).unwrap();
    let scenes = out.with_extension("scenes");
    std::fs::create_dir_all(&scenes).unwrap();
    let mut results = Vec::new();
    for wave in AGENTS.chunks(3) {
        let children: Vec<Child> = wave
            .iter()
            .map(|(scene, stream, header)| {
                let session = format!("agent-{scene}");
                let mut proxy: Vec<String> = vec![
                    env!("CARGO_BIN_EXE_cleartrace").into(),
                    "proxy".into(),
                    "mcp".into(),
                    "--record".into(),
                    s(&out.join(format!("{scene}.mcap"))).into(),
                    "--vlm-cache".into(),
                    s(cache).into(),
                    "--success-tool".into(),
                    "grasp".into(),
                    "--episode-boundary".into(),
                    "reset".into(),
                    "--scene".into(),
                    s(&scene_file(&scenes, scene)).into(),
                ];
                if *header {
                    proxy.extend(["--session".into(), session.clone()]);
                }
                proxy.extend([
                    "--".into(),
                    python(),
                    s(&root().join("interop/mujoco_skill_server.py")).into(),
                    scene.to_string(),
                ]);
                Command::new(python())
                    .arg(root().join("interop/mujoco_agent.py"))
                    .args([
                        vlm_url,
                        *scene,
                        if *stream { "1" } else { "0" },
                        if *header { session.as_str() } else { "-" },
                        "--",
                    ])
                    .args(&proxy)
                    .stdout(Stdio::piped())
                    .stderr(Stdio::piped())
                    .spawn()
                    .unwrap()
            })
            .collect();
        for c in children {
            let o = c.wait_with_output().unwrap();
            assert!(
                o.status.success(),
                "agent failed:\n{}",
                String::from_utf8_lossy(&o.stderr)
            );
            results.push(serde_json::from_slice(&o.stdout).unwrap());
        }
    }
    results
}

fn prompt_images(st: &cleartrace_schemas::StepRecord) -> Vec<String> {
    st.prompt
        .messages
        .iter()
        .flat_map(|m| &m.content)
        .filter_map(|p| match p {
            ContentPart::ImageUrl { image_sha256, .. } => Some(image_sha256.clone()),
            ContentPart::Text { .. } => None,
        })
        .collect()
}

fn prompt_text(st: &cleartrace_schemas::StepRecord) -> String {
    st.prompt
        .messages
        .iter()
        .flat_map(|m| &m.content)
        .filter_map(|p| match p {
            ContentPart::Text { text } => Some(text.clone()),
            ContentPart::ImageUrl { .. } => None,
        })
        .collect()
}

/// Everything one agent's episode must say, checked against what its
/// agent saw; returns (success, the failed steps' codes).
fn check(ep: &Episode, agent: &Value, cache: CacheStatus) -> (bool, Vec<String>) {
    let scene = agent["scene"].as_str().unwrap();
    let calls = agent["calls"].as_array().unwrap();
    let asked = agent["asked"].as_array().unwrap();
    assert_eq!(ep.steps.len(), calls.len(), "{scene}: one step per call");
    // The model comes from the requests: the header has it when a request
    // was joined before the file was opened, the joined steps always.
    let model = ep.header.planner.request.model.as_deref();
    assert!(
        model.is_none() || model == Some(MODEL),
        "{scene}: {model:?}"
    );
    let tools = &ep.header.settings["mcp_tools"];
    assert!(
        tools.contains("\"object\"") && tools.contains("\"dist_m\"") && tools.contains("observe"),
        "{scene}: the server's tools with their schemas: {tools}"
    );
    assert!(!ep.header.absent.contains(&AbsentPart::EpisodeSuccess));
    // Target and level as the user stated them (--scene).
    assert_eq!(ep.header.scene.target.name, "mug");
    assert_eq!(ep.header.scene.level, level_of(scene));
    let mut k = 0;
    let mut codes = Vec::new();
    let mut last_grasp_ok = false;
    for (st, call) in ep.steps.iter().zip(calls) {
        let tool = call["tool"].as_str().unwrap();
        assert_eq!(st.action.tool_call.as_ref().unwrap().name, tool);
        assert_eq!(st.outcome.feedback.action, tool);
        // The server's own verdict: its feedback JSON when it has one,
        // otherwise the MCP result's isError (observe, an unknown tool).
        let text = call["text"].as_str().unwrap();
        let said_ok = if text.contains("\"success\"") {
            text.contains("\"success\": true")
        } else {
            !call["isError"].as_bool().unwrap()
        };
        assert_eq!(
            st.outcome.feedback.success, said_ok,
            "{scene} {tool}: {call}"
        );
        if !said_ok {
            codes.push(st.outcome.feedback.code.clone().unwrap_or_default());
        }
        match tool {
            "observe" => {
                assert!(
                    !st.observation.absent.contains(&AbsentPart::Image),
                    "{scene}: observe returned an image"
                );
                assert_eq!(
                    cleartrace_schemas::sha256_hex(&st.image.data),
                    call["image_sha256"].as_str().unwrap()
                );
                // The observation of an `observe` step is what it returned,
                // not the poses of the call before: the step before it is
                // followed by the world as it was after that step.
                let said: Value = serde_json::from_str(text).unwrap();
                let said: Vec<(String, Vec<f64>)> = said["objects"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|o| {
                        let t = o["world_from_object"]["translation_m"].as_array().unwrap();
                        let t = t.iter().map(|v| v.as_f64().unwrap()).collect();
                        (o["name"].as_str().unwrap().to_string(), t)
                    })
                    .collect();
                let ours: Vec<(String, Vec<f64>)> = st
                    .observation
                    .objects
                    .iter()
                    .map(|o| (o.name.clone(), o.world_from_object.translation_m.to_vec()))
                    .collect();
                assert_eq!(ours, said, "{scene}: observe's own poses");
                assert!(st.observation.objects.iter().any(|o| o.name == "mug"));
                assert_eq!(st.vlm.source, ResponseSource::Mcp);
            }
            "reset" => assert_eq!(st.vlm.source, ResponseSource::Mcp),
            _ => {
                // A planning step: joined with this agent's own exchange.
                let a = &asked[k];
                k += 1;
                assert!(
                    st.action
                        .warnings
                        .iter()
                        .all(|w| w.code != "ambiguous_vlm_join"),
                    "{scene} {tool}: {:?}",
                    st.action.warnings
                );
                assert_eq!(st.vlm.source, ResponseSource::External, "{scene} {tool}");
                assert_eq!(
                    prompt_images(st).last().map(String::as_str),
                    a["image_sha256"].as_str(),
                    "{scene} {tool}: the prompt's image is this agent's last frame"
                );
                assert!(
                    prompt_text(st).contains(a["poses"].as_str().unwrap()),
                    "{scene} {tool}: the prompt carries this agent's last poses"
                );
                assert_eq!(
                    cleartrace_schemas::sha256_hex(&st.image.data),
                    a["image_sha256"].as_str().unwrap()
                );
                assert_eq!(st.vlm.raw_reply.as_deref(), a["reply"].as_str());
                assert_eq!(st.vlm.request.model.as_deref(), Some(MODEL));
                assert!(
                    st.vlm
                        .reasoning
                        .as_deref()
                        .unwrap()
                        .starts_with("I see 3 objects")
                        || st
                            .vlm
                            .reasoning
                            .as_deref()
                            .unwrap()
                            .starts_with("I see 2 objects")
                );
                assert!(st.vlm.latency_s > 0.0, "{scene}: a measured latency");
                assert_eq!(st.vlm.cache, cache, "{scene} {tool}");
                assert!(
                    !st.observation.objects.is_empty(),
                    "{scene}: poses seen before"
                );
                if tool == "grasp" {
                    last_grasp_ok = said_ok;
                    if said_ok {
                        assert!(st.outcome.target_lift_m > 0.15);
                        assert!(!st.observation.absent.contains(&AbsentPart::TargetLift));
                    }
                }
            }
        }
    }
    assert_eq!(k, asked.len());
    let o = ep.outcome.as_ref().unwrap();
    assert_eq!(o.success, Some(last_grasp_ok), "{scene}: {}", o.message);
    // The server's feedback, as it said it.
    let expect: &[(&str, &str, Option<ErrorCode>)] = match scene {
        "blocked" => &[(
            "grasp",
            "collision_with_obstacle",
            Some(ErrorCode::CollisionDetected),
        )],
        "knockout" => &[("push", "knocked_out", Some(ErrorCode::KnockedOut))],
        "unknown_tool" => &[("teleport", "", Some(ErrorCode::UnknownAction))],
        "bad_args" => &[("push", "invalid_action", Some(ErrorCode::UnknownAction))],
        _ => &[],
    };
    for (tool, code, error) in expect {
        let st = ep
            .steps
            .iter()
            .find(|s| s.outcome.feedback.action == *tool && !s.outcome.feedback.success)
            .unwrap_or_else(|| panic!("{scene}: a failed {tool}"));
        if !code.is_empty() {
            assert_eq!(st.outcome.feedback.code.as_deref(), Some(*code), "{scene}");
        }
        assert_eq!(st.outcome.feedback.error, *error, "{scene}");
    }
    if scene == "knockout" {
        assert!(ep.steps.iter().any(|s| s.outcome.knocked_out == ["can"]));
    }
    (o.success.unwrap(), codes)
}

fn check_all(out: &Path, agents: &[Value], cache: CacheStatus) -> Vec<bool> {
    let v = Command::new(env!("CARGO_BIN_EXE_cleartrace"))
        .args(["validate", s(out)])
        .output()
        .unwrap();
    assert!(v.status.success(), "{}", String::from_utf8_lossy(&v.stdout));
    AGENTS
        .iter()
        .zip(agents)
        .map(|((scene, _, _), agent)| {
            let ep = read_episode(out.join(format!("{scene}.mcap"))).unwrap();
            check(&ep, agent, cache).0
        })
        .collect()
}

/// `analyze export` and `analyze report --format json` of a directory.
fn report_of(episodes: &Path, dataset: &Path) -> Value {
    let bin = env!("CARGO_BIN_EXE_cleartrace");
    let o = Command::new(bin)
        .args(["analyze", "export", s(episodes), "-o", s(dataset)])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = dataset.with_extension("report");
    let o = Command::new(bin)
        .args(["analyze", "report", s(dataset), "-o", s(&report)])
        .args(["--format", "json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_str(&std::fs::read_to_string(report.join("report.json")).unwrap()).unwrap()
}

/// The report says what the servers said: the success rate per stated
/// level, the one failure's root cause from the server's feedback code,
/// the model and measured latency of the requests, nothing unknown.
fn check_report(episodes: &Path, dataset: &Path) {
    let r = report_of(episodes, dataset);
    assert_eq!(r["summary"]["unknown_success"], 0);
    let cell = |level: u64| {
        let c = r["table1"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["level"] == level)
            .unwrap_or_else(|| panic!("a Table I cell at L{level}: {}", r["table1"]));
        assert_eq!(c["target"], "mug");
        (c["k"].as_u64().unwrap(), c["n"].as_u64().unwrap())
    };
    // L1: clear, unknown_tool; L2: blocked (fails), bad_args; L3: knockout, far.
    assert_eq!([cell(1), cell(2), cell(3)], [(2, 2), (1, 2), (2, 2)]);
    let causes: Vec<(u64, String, u64)> = r["root_causes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            (
                c["level"].as_u64().unwrap(),
                c["root_cause"].as_str().unwrap().to_string(),
                c["count"].as_u64().unwrap(),
            )
        })
        .collect();
    // The blocked grasp: the server said collision_with_obstacle.
    assert_eq!(
        causes,
        [(2, "grasp_miss".to_string(), 1)],
        "{}",
        r["root_causes"]
    );
    let details = r["root_cause_details"].to_string();
    assert!(details.contains("hand_touched_obstacle"), "{details}");
    // Latency as measured by `proxy vlm`, not 0.
    let cost = &r["costs"][0];
    assert!(cost["vlm_calls"].as_u64().unwrap() > 0, "{cost}");
    assert!(cost["latency_median_s"].as_f64().unwrap() > 0.0, "{cost}");
}

#[test]
fn six_agents_on_one_cache_are_recorded_truthfully_live_and_offline() {
    if std::env::var_os("CLEARTRACE_SKIP_INTEROP").is_some() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (cert, key) = certificate(dir.path());
    let cache = dir.path().join("cache");
    let (up, up_url) = upstream(&cert, &key);
    let (live, url) = proxy_vlm(&[
        "--upstream",
        &up_url,
        "--ca-cert",
        s(&cert),
        "--cache",
        s(&cache),
    ]);
    let first = run_agents(&url, &cache, &dir.path().join("live"));
    drop(live);
    drop(up);
    let live_success = check_all(&dir.path().join("live"), &first, CacheStatus::Miss);
    // Only the blocked scene fails: in the others the failed step (a
    // knock-out, an unknown tool, bad arguments) is followed by a grasp
    // that lifts the target.
    assert_eq!(live_success, [true, false, true, true, true, true]);
    check_report(&dir.path().join("live"), &dir.path().join("live-dataset"));

    let (_offline, url) = proxy_vlm(&["--cache", s(&cache), "--miss", "fail"]);
    let second = run_agents(&url, &cache, &dir.path().join("offline"));
    for (a, b) in first.iter().zip(&second) {
        assert_eq!(a["calls"], b["calls"], "the same calls offline");
    }
    let offline_success = check_all(&dir.path().join("offline"), &second, CacheStatus::Hit);
    assert_eq!(offline_success, live_success);
}

/// Without a success rule the episode's success is unknown, never `false`
/// by default.
#[test]
fn without_a_rule_success_is_unknown() {
    if std::env::var_os("CLEARTRACE_SKIP_INTEROP").is_some() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ep.mcap");
    let o = Command::new(python())
        .arg(root().join("interop/skill_client.py"))
        .arg("plain")
        .args([
            env!("CARGO_BIN_EXE_cleartrace"),
            "proxy",
            "mcp",
            "--record",
            s(&out),
            "--",
        ])
        .arg(python())
        .arg(root().join("interop/skill_server.py"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ep = read_episode(&out).unwrap();
    assert!(ep.header.absent.contains(&AbsentPart::EpisodeSuccess));
    let o = ep.outcome.unwrap();
    assert_eq!(o.success, None, "unknown, not false");
    assert!(o.message.contains("success unknown"));
    // The report leaves it out of every rate and says so.
    let analysis = tempfile::tempdir().unwrap();
    let r = report_of(dir.path(), &analysis.path().join("dataset"));
    assert_eq!(r["summary"]["unknown_success"], 1, "{}", r["summary"]);
    assert_eq!(r["table1"], serde_json::json!([]), "{}", r["table1"]);
}

/// A certificate the client does not trust fails at once, not after the
/// retries, with the reason and what was trusted, not a hint to pass the
/// flag already passed.
#[test]
fn an_untrusted_certificate_fails_at_once_and_says_why() {
    if std::env::var_os("CLEARTRACE_SKIP_INTEROP").is_some() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (cert, key) = certificate(dir.path());
    let other = dir.path().join("other");
    std::fs::create_dir_all(&other).unwrap();
    let (other_cert, _) = certificate(&other);
    let (_up, up_url) = upstream(&cert, &key);
    let cache = dir.path().join("cache");
    let (_proxy, url) = proxy_vlm(&[
        "--upstream",
        &up_url,
        "--ca-cert",
        s(&other_cert),
        "--cache",
        s(&cache),
    ]);
    let started = std::time::Instant::now();
    let o = Command::new(python())
        .args([
            "-c",
            "import sys, json, urllib.request, urllib.error\n\
             body = json.dumps({'model': 'm', 'messages': [{'role': 'user', 'content': 'Scene clear. Step 0.'}]}).encode()\n\
             req = urllib.request.Request(sys.argv[1] + '/chat/completions', body, {'Content-Type': 'application/json'})\n\
             try:\n    urllib.request.urlopen(req)\nexcept urllib.error.HTTPError as e:\n    print(e.code, e.read().decode())",
            &url,
        ])
        .output()
        .unwrap();
    let elapsed = started.elapsed();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.starts_with("502"), "{text}");
    assert!(text.contains("not trusted"), "{text}");
    assert!(
        text.contains(s(&other_cert)),
        "names what was trusted: {text}"
    );
    assert!(!text.contains("pass --ca-cert"), "{text}");
    assert!(elapsed.as_secs_f64() < 3.0, "no retries: {elapsed:?}");
}
