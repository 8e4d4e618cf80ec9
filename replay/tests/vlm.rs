//! The OpenAI-compatible client against a server on loopback that speaks
//! the protocol, started by each test.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use cleartrace_replay::engine::{run_episode, EngineConfig};
use cleartrace_replay::vlm_planner::{VlmClient, VlmConfig};
use cleartrace_schemas::{ChatMessage, ChatRole, ContentPart, Method};

/// What the fake server answers to the n-th request.
#[derive(Clone)]
enum Answer {
    Ok(&'static str),
    Status(u16, &'static str),
    Hang,
}

/// Serves `answers` in order (the last one repeats); records each request.
fn server(answers: Vec<Answer>) -> (String, Arc<Mutex<Vec<String>>>) {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}", l.local_addr().unwrap());
    let seen = Arc::new(Mutex::new(Vec::new()));
    let log = seen.clone();
    std::thread::spawn(move || {
        for (i, conn) in l.incoming().enumerate().take(64) {
            let Ok(mut s) = conn else { continue };
            let mut r = BufReader::new(s.try_clone().unwrap());
            let mut head = String::new();
            let mut len = 0;
            loop {
                let mut line = String::new();
                if r.read_line(&mut line).unwrap_or(0) == 0 || line == "\r\n" {
                    break;
                }
                if let Some(v) = line.to_ascii_lowercase().strip_prefix("content-length:") {
                    len = v.trim().parse().unwrap_or(0);
                }
                head.push_str(&line);
            }
            let mut body = vec![0; len];
            let _ = r.read_exact(&mut body);
            log.lock()
                .unwrap()
                .push(head + &String::from_utf8_lossy(&body));
            let a = answers.get(i).or(answers.last()).cloned().unwrap();
            let (status, text) = match a {
                Answer::Ok(content) => (200, serde_json::json!({
                    "choices": [{"message": {"role": "assistant", "content": content}, "finish_reason": "stop"}],
                    "usage": {"prompt_tokens": 812, "completion_tokens": 31, "total_tokens": 843}
                }).to_string()),
                Answer::Status(code, msg) => (code, serde_json::json!({"error": {"message": msg, "type": "x", "code": code}}).to_string()),
                Answer::Hang => {
                    std::thread::sleep(Duration::from_secs(3));
                    continue;
                }
            };
            let _ = write!(s, "HTTP/1.1 {status} X\r\nContent-Type: application/json\r\nContent-Length: {}\r\nRetry-After: 0\r\nConnection: close\r\n\r\n{text}", text.len());
        }
    });
    (url, seen)
}

fn messages() -> Vec<ChatMessage> {
    vec![ChatMessage {
        role: ChatRole::User,
        extra: Default::default(),
        content: vec![
            ContentPart::ImageUrl {
                image_sha256: "x".into(),
                media_type: "image/png".into(),
            },
            ContentPart::Text {
                text: "next?".into(),
            },
        ],
    }]
}

fn config(url: &str) -> VlmConfig {
    let mut c = VlmConfig::new(url, "qwen3-vl");
    c.backoff = Duration::from_millis(10);
    c.timeout = Duration::from_millis(800);
    c.api_key_env = "CLEARTRACE_TEST_KEY_UNSET".into();
    c
}

fn client(url: &str) -> VlmClient {
    VlmClient::new(config(url)).unwrap()
}

const GOOD: &str = r#"{"action": "grasp", "args": {}, "reason": "clear"}"#;

#[test]
fn a_good_reply() {
    let (url, seen) = server(vec![Answer::Ok(GOOD)]);
    let r = client(&url).complete(&messages(), b"\x89PNGfake");
    assert_eq!(r.raw.as_deref(), Some(GOOD));
    assert_eq!(r.http_status, Some(200));
    assert_eq!(r.attempts, 1);
    assert_eq!(r.usage.unwrap().total_tokens, 843);
    assert_eq!(r.finish_reason.as_deref(), Some("stop"));
    let req = seen.lock().unwrap()[0].clone();
    assert!(
        req.starts_with("POST /v1/chat/completions HTTP/1.1"),
        "{req}"
    );
    assert!(
        req.contains("data:image/png;base64,iVBOR"),
        "the image goes as a data URL"
    );
    assert!(req.contains("\"model\":\"qwen3-vl\""));
}

#[test]
fn content_that_is_not_json_is_returned_for_the_parser() {
    let (url, _) = server(vec![Answer::Ok("I think I would grasp it.")]);
    let r = client(&url).complete(&messages(), b"png");
    assert_eq!(r.raw.as_deref(), Some("I think I would grasp it."));
    assert!(r.transport_error.is_none());
}

#[test]
fn a_429_is_retried_and_then_succeeds() {
    let (url, seen) = server(vec![
        Answer::Status(429, "slow down"),
        Answer::Status(429, "slow down"),
        Answer::Ok(GOOD),
    ]);
    let r = client(&url).complete(&messages(), b"png");
    assert_eq!(r.raw.as_deref(), Some(GOOD));
    assert_eq!(r.attempts, 3);
    assert_eq!(seen.lock().unwrap().len(), 3);
}

#[test]
fn a_500_is_retried_then_reported() {
    let (url, _) = server(vec![Answer::Status(500, "boom")]);
    let r = client(&url).complete(&messages(), b"png");
    assert!(r.raw.is_none());
    assert_eq!(r.http_status, Some(500));
    assert_eq!(r.attempts, 4);
    assert!(r
        .transport_error
        .as_deref()
        .unwrap()
        .contains("HTTP 500: boom"));
}

#[test]
fn a_400_is_not_retried() {
    let (url, _) = server(vec![Answer::Status(400, "bad model")]);
    let r = client(&url).complete(&messages(), b"png");
    assert_eq!(r.attempts, 1);
    assert!(r.transport_error.as_deref().unwrap().contains("bad model"));
}

#[test]
fn a_timeout_is_reported_with_its_latency() {
    let (url, _) = server(vec![Answer::Hang]);
    let mut c = config(&url);
    c.retries = 1;
    let r = VlmClient::new(c).unwrap().complete(&messages(), b"png");
    assert!(r.raw.is_none());
    assert!(r.http_status.is_none());
    assert!(r.transport_error.is_some());
    assert!(r.latency_s >= 1.5, "{}", r.latency_s);
}

#[test]
fn connection_refused_is_a_transport_error() {
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut c = config(&format!("http://127.0.0.1:{port}"));
    c.retries = 1;
    let r = VlmClient::new(c).unwrap().complete(&messages(), b"png");
    assert!(r.raw.is_none());
    assert!(
        r.transport_error.as_deref().unwrap().contains("connect"),
        "{:?}",
        r.transport_error
    );
    assert_eq!(r.attempts, 2);
}

#[test]
fn a_url_that_is_not_http_is_refused_with_its_name() {
    let e = VlmClient::new(config("ftp://api.example.com"))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("ftp://api.example.com"), "{e}");
}

#[test]
fn a_thinking_models_draft_is_never_executed() {
    let think = "<think>Maybe grasp?\n```json\n{\"action\": \"grasp\", \"args\": {}}\n```\nNo: the mug is blocked.</think>\n{\"action\": \"push\", \"args\": {\"side\": \"left\", \"dist_m\": 0.05}, \"reason\": \"clear the left\"}";
    let (url, _) = server(vec![Answer::Ok(Box::leak(
        think.to_string().into_boxed_str(),
    ))]);
    let mut c = client(&url);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("think.mcap");
    let scene = cleartrace_sim::bench::read_scene(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../fixtures/clutter-bench/mug-l2-00.json"),
    )
    .unwrap();
    let mut cfg = EngineConfig::new(Method::Full, "think");
    cfg.max_steps = 1;
    run_episode(&scene, &mut c, &cfg, &path).unwrap();
    let ep = cleartrace_record::read_episode(&path).unwrap();
    let st = &ep.steps[0];
    assert_eq!(st.vlm.raw_reply.as_deref(), Some(think), "kept as received");
    let action = st
        .action
        .action
        .as_ref()
        .expect("the answer after the block");
    assert_eq!(action.kind().as_str(), "push");
    assert!(st
        .action
        .warnings
        .iter()
        .any(|w| w.code == "reasoning_block"));
}

#[test]
fn an_episode_through_the_vlm_records_every_exchange_and_never_the_api_key() {
    const KEY: &str = "sk-cleartrace-secret-0123456789";
    std::env::set_var("CLEARTRACE_TEST_API_KEY", KEY);
    let (url, seen) = server(vec![Answer::Status(429, "wait"), Answer::Ok(GOOD)]);
    let mut c = config(&url);
    c.api_key_env = "CLEARTRACE_TEST_API_KEY".into();
    let mut c = VlmClient::new(c).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("vlm.mcap");
    let scene = cleartrace_sim::bench::read_scene(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../fixtures/clutter-bench/apple-l1-00.json"),
    )
    .unwrap();
    let mut cfg = EngineConfig::new(Method::Full, "vlm");
    cfg.max_steps = 2;
    run_episode(&scene, &mut c, &cfg, &path).unwrap();
    // The key was sent...
    assert!(seen
        .lock()
        .unwrap()
        .iter()
        .any(|r| r.to_ascii_lowercase().contains(&format!(
            "authorization: bearer {}",
            KEY.to_ascii_lowercase()
        ))));
    // ...and appears nowhere in the recording.
    let bytes = std::fs::read(&path).unwrap();
    assert!(!bytes.windows(KEY.len()).any(|w| w == KEY.as_bytes()));
    assert!(!bytes.windows(12).any(|w| w == b"Bearer sk-cl"));
    let ep = cleartrace_record::read_episode(&path).unwrap();
    let v = &ep.steps[0].vlm;
    assert_eq!(v.attempts, 2);
    assert_eq!(v.http_status, Some(200));
    assert_eq!(v.request.model.as_deref(), Some("qwen3-vl"));
    assert!(v.latency_s > 0.0);
    assert!(cleartrace_record::validate_file(&path).is_valid());
}
