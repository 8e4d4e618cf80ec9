//! The client against a loopback server with the quirks of real ones
//! (`interop/fake_vlm.py`): chunked and gzip bodies, `Retry-After`, a 503
//! then success, reasoning blocks and fields, content as parts, tool calls,
//! server-sent events, a slow body, an error that echoes the key, HTTPS with
//! a private CA. Needs the interop packages (`scripts/test` installs them).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use cleartrace_vlm::{ChatClient, ClientConfig, Completion};
use serde_json::{json, Value};

struct Fake {
    child: Child,
    url: String,
    log: PathBuf,
    _dir: tempfile::TempDir,
}

impl Drop for Fake {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn python() -> String {
    std::env::var("CLEARTRACE_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn fake(tls: bool) -> Fake {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("requests.jsonl");
    let mut cmd = Command::new(python());
    cmd.arg(root.join("interop/fake_vlm.py"))
        .arg("--log")
        .arg(&log)
        .arg("--lifetime")
        .arg("120")
        .stdout(Stdio::piped());
    if tls {
        cmd.arg("--tls").arg(dir.path());
    }
    let mut child = cmd
        .spawn()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", python()));
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let port = line
        .trim()
        .strip_prefix("listening on ")
        .unwrap_or_else(|| panic!("fake server said {line:?}"))
        .to_string();
    let scheme = if tls { "https" } else { "http" };
    Fake {
        child,
        url: format!("{scheme}://127.0.0.1:{port}"),
        log,
        _dir: dir,
    }
}

impl Fake {
    fn ca(&self) -> PathBuf {
        self._dir.path().join("ca.pem")
    }
    fn requests(&self) -> Vec<Value> {
        std::fs::read_to_string(&self.log)
            .unwrap_or_default()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    }
}

fn config(url: &str) -> ClientConfig {
    ClientConfig {
        api_key_env: "CLEARTRACE_TEST_KEY_UNSET".into(),
        backoff: Duration::from_millis(20),
        timeout: Duration::from_secs(10),
        ..ClientConfig::new(url)
    }
}

fn body(model: &str) -> Value {
    json!({
        "model": model,
        "messages": [{"role": "user", "content": [
            {"type": "image_url", "image_url": {"url": "data:image/png;base64,iVBORw0KGgo="}},
            {"type": "text", "text": "Step 0: what next?"}
        ]}],
        "temperature": 0.0,
        "max_tokens": 64
    })
}

fn ask(f: &Fake, model: &str, stream: bool) -> Completion {
    ChatClient::new(config(&f.url))
        .unwrap()
        .complete(&body(model), stream)
}

const GRASP: &str = r#"{"action": "grasp", "args": {}, "reason": "the target is clear"}"#;

fn skip() -> bool {
    std::env::var_os("CLEARTRACE_SKIP_INTEROP").is_some()
}

#[test]
fn plain_chunked_and_gzip_bodies_read_the_same() {
    if skip() {
        return;
    }
    let f = fake(false);
    for quirk in ["plain", "chunked", "gzip"] {
        let c = ask(&f, quirk, false);
        assert_eq!(c.content.as_deref(), Some(GRASP), "{quirk}: {c:?}");
        assert_eq!(c.http_status, Some(200));
        assert_eq!(c.attempts, 1);
        assert_eq!(c.usage.unwrap().total_tokens, 843);
        assert_eq!(c.finish_reason.as_deref(), Some("stop"));
    }
    let reqs = f.requests();
    assert!(
        reqs[2]["accept_encoding"]
            .as_str()
            .unwrap_or("")
            .contains("gzip"),
        "{reqs:?}"
    );
    assert_eq!(reqs[0]["body"]["model"], "plain");
    assert!(reqs[0]["body"].get("stream").is_none());
}

#[test]
fn one_connection_serves_the_requests_of_a_run() {
    if skip() {
        return;
    }
    let f = fake(false);
    let client = ChatClient::new(config(&f.url)).unwrap();
    for _ in 0..3 {
        assert_eq!(
            client.complete(&body("plain"), false).content.as_deref(),
            Some(GRASP)
        );
    }
    let ports: Vec<u64> = f
        .requests()
        .iter()
        .map(|r| r["client_port"].as_u64().unwrap())
        .collect();
    assert_eq!(ports.len(), 3);
    assert!(
        ports.iter().all(|p| *p == ports[0]),
        "the connection is reused: {ports:?}"
    );
}

#[test]
fn retry_after_and_a_503_are_waited_out() {
    if skip() {
        return;
    }
    let f = fake(false);
    let c = ask(&f, "retry-after", false);
    assert_eq!(c.content.as_deref(), Some(GRASP), "{c:?}");
    assert_eq!(c.attempts, 2);
    assert!(
        c.latency_s >= 0.9,
        "Retry-After: 1 was honoured: {}",
        c.latency_s
    );
    let c = ask(&f, "503-then-ok", false);
    assert_eq!(c.content.as_deref(), Some(GRASP), "{c:?}");
    assert_eq!(c.attempts, 2);
}

#[test]
fn reasoning_parts_and_tool_calls_are_answers() {
    if skip() {
        return;
    }
    let f = fake(false);
    let c = ask(&f, "think", false);
    assert!(
        c.content.as_deref().unwrap().starts_with("<think>"),
        "kept as sent: {c:?}"
    );
    let c = ask(&f, "reasoning", false);
    assert_eq!(c.content.as_deref(), Some(GRASP));
    assert_eq!(
        c.reasoning.as_deref(),
        Some("The target is free on all sides, so grasp.")
    );
    let c = ask(&f, "parts", false);
    assert_eq!(c.content.as_deref(), Some(GRASP));
    let c = ask(&f, "tool", false);
    assert_eq!(c.content.as_deref(), Some(""));
    assert!(c.transport_error.is_none());
    assert_eq!(c.tool_calls.len(), 1);
    assert_eq!(c.tool_calls[0].name, "grasp");
    assert_eq!(c.tool_calls[0].arguments, "{}");
    assert_eq!(c.finish_reason.as_deref(), Some("tool_calls"));
}

#[test]
fn a_server_sent_event_stream_is_put_back_together() {
    if skip() {
        return;
    }
    let f = fake(false);
    let c = ask(&f, "plain", true);
    assert_eq!(c.content.as_deref(), Some(GRASP), "{c:?}");
    assert_eq!(c.usage.unwrap().total_tokens, 843);
    assert_eq!(c.finish_reason.as_deref(), Some("stop"));
    let c = ask(&f, "reasoning", true);
    assert_eq!(
        c.reasoning.as_deref(),
        Some("The target is free on all sides, so grasp.")
    );
    let c = ask(&f, "tool", true);
    assert_eq!(c.tool_calls.len(), 1, "{c:?}");
    assert_eq!(c.tool_calls[0].name, "grasp");
    assert_eq!(c.tool_calls[0].arguments, "{}");
    let r = &f.requests()[0]["body"];
    assert_eq!(r["stream"], true);
    assert_eq!(r["stream_options"]["include_usage"], true);
}

#[test]
fn a_slow_body_times_out_with_a_clear_message() {
    if skip() {
        return;
    }
    let f = fake(false);
    let mut cfg = config(&f.url);
    cfg.timeout = Duration::from_millis(1200);
    cfg.retries = 0;
    let c = ChatClient::new(cfg).unwrap().complete(&body("slow"), false);
    assert!(c.content.is_none());
    let e = c.transport_error.unwrap();
    assert!(e.contains("1.2 s") || e.contains("timed out"), "{e}");
    assert!(c.latency_s < 2.9, "{}", c.latency_s);
}

#[test]
fn an_error_that_echoes_the_key_is_redacted() {
    if skip() {
        return;
    }
    let f = fake(false);
    let key = "sk-cleartrace-test-0123456789abcdef";
    std::env::set_var("CLEARTRACE_QUIRKS_TEST_KEY", key);
    let mut cfg = config(&f.url);
    cfg.api_key_env = "CLEARTRACE_QUIRKS_TEST_KEY".into();
    let c = ChatClient::new(cfg)
        .unwrap()
        .complete(&body("echo-auth"), false);
    let e = c.transport_error.unwrap();
    assert_eq!(c.http_status, Some(401));
    assert_eq!(c.attempts, 1, "a 401 is not retried");
    assert!(e.contains("[REDACTED]"), "{e}");
    assert!(!e.contains("0123456789abcdef"), "{e}");
    assert_eq!(f.requests()[0]["auth"], format!("Bearer {key}"));
}

#[test]
fn a_body_that_is_not_an_answer_is_a_transport_error_that_says_why() {
    if skip() {
        return;
    }
    let f = fake(false);
    for (quirk, want) in [
        ("garbage", "HTTP 200 with a body that is not valid JSON"),
        ("surrogate", "HTTP 200 with a body that is not valid JSON"),
        (
            "no-choices",
            "HTTP 200 with a JSON body that has no choices[0]",
        ),
        ("no-choices", "upstream model unloaded"),
    ] {
        let c = ask(&f, quirk, false);
        assert!(c.content.is_none(), "{quirk}");
        let e = c.transport_error.unwrap();
        assert!(e.contains(want), "{quirk}: {e}");
        assert_eq!(
            c.attempts, 1,
            "{quirk}: the same request gets the same reply"
        );
    }
    let c = ask(&f, "garbage", false);
    assert!(c.transport_error.unwrap().contains("<html>"));
}

#[test]
fn a_reply_over_the_size_limit_is_not_asked_again() {
    if skip() {
        return;
    }
    let f = fake(false);
    let c = ask(&f, "huge", false);
    let e = c.transport_error.unwrap();
    assert!(e.contains("larger than the 8388608 byte limit"), "{e}");
    assert!(e.contains("not retried"), "{e}");
    assert_eq!(c.attempts, 1);
    assert_eq!(f.requests().len(), 1, "one request reached the server");
}

#[test]
fn https_with_a_private_ca_needs_the_ca_file() {
    if skip() {
        return;
    }
    let f = fake(true);
    let mut cfg = config(&f.url);
    cfg.retries = 0;
    let c = ChatClient::new(cfg.clone())
        .unwrap()
        .complete(&body("plain"), false);
    assert!(c.content.is_none());
    let e = c.transport_error.unwrap();
    assert!(e.contains("--ca-cert"), "the refusal says what to do: {e}");
    cfg.ca_cert = Some(f.ca());
    let c = ChatClient::new(cfg)
        .unwrap()
        .complete(&body("plain"), false);
    assert_eq!(c.content.as_deref(), Some(GRASP), "{c:?}");
}
