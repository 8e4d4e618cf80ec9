//! An OpenAI-compatible chat-completions client over HTTP or HTTPS (reqwest
//! with rustls): the platform's and the webpki roots plus an optional CA
//! file, `HTTPS_PROXY` / `NO_PROXY`, gzip, chunked bodies, one pooled
//! connection per host across the steps of a run, retries that honour
//! `Retry-After`, and `stream: true` with the server-sent deltas put back
//! together into one reply.
//!
//! The API key is read from an environment variable and used only in the
//! `Authorization` header: every error text is passed through
//! [`redact`](crate::redact) before it leaves this module.

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use cleartrace_schemas::{TokenUsage, ToolCall};
use serde_json::Value;

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::CertificateDer;

use crate::redact::redact;
use crate::VlmError;

/// The largest response body read, in bytes.
pub const MAX_BODY_BYTES: u64 = 8 << 20;
/// The largest `--ca-cert` file read, in bytes.
pub const MAX_CA_BYTES: u64 = 1 << 20;

/// How to reach the server.
#[derive(Debug, Clone)]
pub struct ClientConfig {
    /// `http(s)://host[:port]`, `.../v1`, or the full `.../chat/completions` URL.
    pub base_url: String,
    /// Name of the environment variable holding the API key (may be unset).
    pub api_key_env: String,
    /// Whole request, body included.
    pub timeout: Duration,
    pub connect_timeout: Duration,
    /// Retries after a 429, a 5xx or a transport error.
    pub retries: u32,
    /// First wait between retries (doubled each time, at most 8 s) when the
    /// server gives no `Retry-After`.
    pub backoff: Duration,
    /// Longest `Retry-After` honoured.
    pub max_retry_after: Duration,
    /// A PEM file of extra trusted certificates (a private CA, a self-signed server).
    pub ca_cert: Option<PathBuf>,
}

impl ClientConfig {
    pub fn new(base_url: &str) -> ClientConfig {
        ClientConfig {
            base_url: base_url.trim_end_matches('/').to_string(),
            api_key_env: "OPENAI_API_KEY".into(),
            timeout: Duration::from_secs(120),
            connect_timeout: Duration::from_secs(10),
            retries: 3,
            backoff: Duration::from_millis(500),
            max_retry_after: Duration::from_secs(30),
            ca_cert: None,
        }
    }
}

/// The URL of the chat-completions endpoint of a base URL.
pub fn completions_url(base: &str) -> String {
    let base = base.trim_end_matches('/');
    if base.ends_with("/chat/completions") {
        return base.to_string();
    }
    let last = base.rsplit('/').next().unwrap_or("");
    let versioned = last.len() >= 2
        && last.starts_with('v')
        && last[1..].bytes().all(|b| b.is_ascii_digit())
        && base.matches('/').count() > 2;
    if versioned {
        format!("{base}/chat/completions")
    } else {
        format!("{base}/v1/chat/completions")
    }
}

/// What one chat completion gave, whether or not it succeeded.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Completion {
    /// The answer text (parts joined); `Some("")` when the message had no
    /// text (only reasoning or tool calls); `None` when no reply arrived.
    pub content: Option<String>,
    pub reasoning: Option<String>,
    pub tool_calls: Vec<ToolCall>,
    pub finish_reason: Option<String>,
    pub usage: Option<TokenUsage>,
    /// The status of the last response.
    pub http_status: Option<u16>,
    /// Why no reply arrived (redacted).
    pub transport_error: Option<String>,
    pub attempts: u32,
    /// Request sent to reply complete, retries included.
    pub latency_s: f64,
    /// For a streamed reply: request sent to the first content, reasoning
    /// or tool-call delta.
    pub time_to_first_token_s: Option<f64>,
}

/// A pooled client for one endpoint.
pub struct ChatClient {
    config: ClientConfig,
    url: String,
    http: reqwest::blocking::Client,
}

impl std::fmt::Debug for ChatClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ChatClient")
            .field("url", &self.url)
            .finish()
    }
}

fn read_ca(path: &Path) -> Result<Vec<CertificateDer<'static>>, VlmError> {
    let len = std::fs::metadata(path)
        .map_err(|e| VlmError::io(path, e))?
        .len();
    if len > MAX_CA_BYTES {
        return Err(VlmError::Config(format!(
            "{}: {len} bytes, over the limit of {MAX_CA_BYTES} for a CA file",
            path.display()
        )));
    }
    let pem = std::fs::read(path).map_err(|e| VlmError::io(path, e))?;
    let certs = CertificateDer::pem_slice_iter(&pem)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| {
            VlmError::Config(format!(
                "{}: not a PEM certificate file: {e}",
                path.display()
            ))
        })?;
    if certs.is_empty() {
        return Err(VlmError::Config(format!(
            "{}: no PEM certificate in the file",
            path.display()
        )));
    }
    Ok(certs)
}

impl ChatClient {
    /// Builds the client: checks the URL and reads the CA file.
    pub fn new(config: ClientConfig) -> Result<ChatClient, VlmError> {
        let url = completions_url(&config.base_url);
        let parsed = reqwest::Url::parse(&url)
            .map_err(|e| VlmError::Config(format!("{}: not a URL: {e}", config.base_url)))?;
        if !matches!(parsed.scheme(), "http" | "https") || parsed.host_str().is_none() {
            return Err(VlmError::Config(format!(
                "{}: not an http:// or https:// URL",
                config.base_url
            )));
        }
        let mut b = reqwest::blocking::Client::builder()
            .connect_timeout(config.connect_timeout)
            .timeout(config.timeout)
            .user_agent(concat!("cleartrace/", env!("CARGO_PKG_VERSION")))
            .pool_idle_timeout(Duration::from_secs(90));
        if let Some(p) = &config.ca_cert {
            let certs = read_ca(p)?;
            let tls = crate::tls::client_config(certs)
                .map_err(|e| VlmError::Config(format!("{}: {e}", p.display())))?;
            b = b.use_preconfigured_tls(tls);
        }
        let http = b.build().map_err(|e| {
            VlmError::Config(format!("cannot set up the HTTP client: {}", chain(&e)))
        })?;
        Ok(ChatClient { config, url, http })
    }

    pub fn url(&self) -> &str {
        &self.url
    }

    pub fn config(&self) -> &ClientConfig {
        &self.config
    }

    /// `GET .../models`: the server's model list as JSON, or why not.
    pub fn models(&self, fallback_key: Option<&str>) -> Result<Value, VlmError> {
        let url = format!("{}/models", self.url.trim_end_matches("/chat/completions"));
        let key = self.key().or_else(|| fallback_key.map(str::to_string));
        let mut req = self.http.get(&url);
        if let Some(k) = &key {
            req = req.bearer_auth(k);
        }
        let result = (|| {
            let resp = req.send().map_err(|e| {
                describe(e, &url, self.config.timeout, self.config.ca_cert.as_deref())
            })?;
            let status = resp.status().as_u16();
            let body = read_body(resp).map_err(|e| match e {
                BodyError::TooLarge => {
                    format!("{url}: the response is larger than the {MAX_BODY_BYTES} byte limit")
                }
                BodyError::Io(e) => format!("reading the response of {url}: {e}"),
            })?;
            if status != 200 {
                return Err(format!("HTTP {status}: {}", snippet(&body)));
            }
            serde_json::from_slice(&body).map_err(|e| format!("{url}: not JSON: {e}"))
        })();
        result.map_err(|e| VlmError::Unavailable(redact(&e, key.as_deref())))
    }

    fn key(&self) -> Option<String> {
        std::env::var(&self.config.api_key_env)
            .ok()
            .filter(|k| !k.is_empty())
    }

    /// One chat completion of `body` (an OpenAI request body; `stream` is
    /// set from `stream`), with retries. Never panics: every failure is in
    /// the completion.
    pub fn complete(&self, body: &Value, stream: bool) -> Completion {
        self.complete_with_key(body, stream, None)
    }

    /// As [`complete`](Self::complete), with a key to use when the
    /// configured variable is unset (the proxy forwards its client's).
    pub fn complete_with_key(
        &self,
        body: &Value,
        stream: bool,
        fallback_key: Option<&str>,
    ) -> Completion {
        let start = Instant::now();
        let key = self.key().or_else(|| fallback_key.map(str::to_string));
        let mut body = body.clone();
        if let Some(o) = body.as_object_mut() {
            if stream {
                o.insert("stream".into(), true.into());
                o.insert(
                    "stream_options".into(),
                    serde_json::json!({"include_usage": true}),
                );
            } else {
                o.remove("stream");
                o.remove("stream_options");
            }
        }
        let bytes = serde_json::to_vec(&body).unwrap_or_default();
        let mut out = Completion::default();
        let mut delay = self.config.backoff;
        for attempt in 1..=self.config.retries + 1 {
            out.attempts = attempt;
            let retry_after = match self.attempt(&bytes, key.as_deref(), stream, start, &mut out) {
                Attempt::Done => break,
                Attempt::Retry(after) => after,
            };
            if attempt <= self.config.retries {
                let wait = retry_after
                    .map(|d| d.min(self.config.max_retry_after))
                    .unwrap_or(delay);
                std::thread::sleep(wait);
                delay = (delay * 2).min(Duration::from_secs(8));
            }
        }
        if let Some(e) = out.transport_error.take() {
            out.transport_error = Some(redact(&e, key.as_deref()));
        }
        out.latency_s = start.elapsed().as_secs_f64();
        out
    }

    fn attempt(
        &self,
        body: &[u8],
        key: Option<&str>,
        stream: bool,
        start: Instant,
        out: &mut Completion,
    ) -> Attempt {
        let mut req = self
            .http
            .post(&self.url)
            .header(reqwest::header::CONTENT_TYPE, "application/json")
            .header(
                reqwest::header::ACCEPT,
                if stream {
                    "text/event-stream"
                } else {
                    "application/json"
                },
            )
            .body(body.to_vec());
        if let Some(k) = key {
            req = req.bearer_auth(k);
        }
        let resp = match req.send() {
            Ok(r) => r,
            Err(e) => {
                out.http_status = None;
                out.content = None;
                // A certificate the client does not trust will not be
                // trusted a second later: no retry.
                let certificate = crate::tls::certificate_error(&e).is_some();
                out.transport_error = Some(describe(
                    e,
                    &self.url,
                    self.config.timeout,
                    self.config.ca_cert.as_deref(),
                ));
                return if certificate {
                    Attempt::Done
                } else {
                    Attempt::Retry(None)
                };
            }
        };
        let status = resp.status().as_u16();
        out.http_status = Some(status);
        let retry_after = retry_after(resp.headers());
        let is_sse = resp
            .headers()
            .get(reqwest::header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.starts_with("text/event-stream"));
        if status == 200 && is_sse {
            return match read_sse(resp, start, out) {
                Ok(()) => Attempt::Done,
                Err(BodyError::TooLarge) => {
                    out.content = None;
                    out.transport_error = Some(format!(
                        "the event stream of {} is larger than the {MAX_BODY_BYTES} byte limit; not retried",
                        self.url
                    ));
                    Attempt::Done
                }
                Err(BodyError::Io(e)) => {
                    out.content = None;
                    out.transport_error = Some(e);
                    Attempt::Retry(None)
                }
            };
        }
        let body = match read_body(resp) {
            Ok(b) => b,
            Err(BodyError::TooLarge) => {
                // The same request gets the same reply: asking again only
                // costs the same download again.
                out.content = None;
                out.transport_error = Some(format!(
                    "the response of {} (HTTP {status}) is larger than the {MAX_BODY_BYTES} byte limit; not retried",
                    self.url
                ));
                return Attempt::Done;
            }
            Err(BodyError::Io(e)) => {
                out.content = None;
                out.transport_error = Some(format!("reading the response of {}: {e}", self.url));
                return Attempt::Retry(None);
            }
        };
        let parsed: Result<Value, _> = serde_json::from_slice(&body);
        if status == 200 {
            let v = match parsed {
                Ok(v) => v,
                Err(e) => {
                    out.content = None;
                    out.transport_error = Some(format!(
                        "HTTP 200 with a body that is not valid JSON ({e}): {}",
                        snippet(&body)
                    ));
                    return Attempt::Done;
                }
            };
            match v.get("choices").and_then(|c| c.get(0)) {
                Some(choice) => {
                    read_choice(choice, out);
                    out.usage = usage(&v["usage"]);
                    out.transport_error = None;
                }
                None => {
                    out.content = None;
                    out.transport_error = Some(format!(
                        "HTTP 200 with a JSON body that has no choices[0]: {}",
                        snippet(&body)
                    ));
                }
            }
            return Attempt::Done;
        }
        let v = parsed.ok();
        out.content = None;
        let message = v
            .as_ref()
            .and_then(|v| v["error"]["message"].as_str().map(str::to_string))
            .unwrap_or_else(|| snippet(&body));
        out.transport_error = Some(format!("HTTP {status}: {message}"));
        if status == 429 || status == 408 || status >= 500 {
            Attempt::Retry(retry_after)
        } else {
            Attempt::Done
        }
    }
}

enum Attempt {
    Done,
    Retry(Option<Duration>),
}

/// `Retry-After` in seconds (the HTTP-date form is not honoured: the
/// backoff is used instead).
fn retry_after(h: &reqwest::header::HeaderMap) -> Option<Duration> {
    let v = h.get(reqwest::header::RETRY_AFTER)?.to_str().ok()?;
    let s: f64 = v.trim().parse().ok()?;
    (s.is_finite() && s >= 0.0).then(|| Duration::from_secs_f64(s))
}

enum BodyError {
    /// Over [`MAX_BODY_BYTES`]: a property of the reply, not of the network.
    TooLarge,
    Io(String),
}

fn read_body(resp: reqwest::blocking::Response) -> Result<Vec<u8>, BodyError> {
    let mut body = Vec::new();
    resp.take(MAX_BODY_BYTES + 1)
        .read_to_end(&mut body)
        .map_err(|e| BodyError::Io(io_chain(&e)))?;
    if body.len() as u64 > MAX_BODY_BYTES {
        return Err(BodyError::TooLarge);
    }
    Ok(body)
}

fn snippet(body: &[u8]) -> String {
    let t = String::from_utf8_lossy(body);
    let t = t.trim();
    if t.is_empty() {
        "(empty body)".into()
    } else {
        t.chars().take(300).collect()
    }
}

fn usage(u: &Value) -> Option<TokenUsage> {
    if !u.is_object() {
        return None;
    }
    let n = |k: &str| u[k].as_u64().unwrap_or(0).min(u64::from(u32::MAX)) as u32;
    Some(TokenUsage {
        prompt_tokens: n("prompt_tokens"),
        completion_tokens: n("completion_tokens"),
        total_tokens: n("total_tokens"),
    })
}

/// Text of a `content` value: a string, or the text parts of a list joined.
fn content_text(c: &Value) -> Option<String> {
    match c {
        Value::String(s) => Some(s.clone()),
        Value::Array(parts) => Some(
            parts
                .iter()
                .filter_map(|p| match p {
                    Value::String(s) => Some(s.as_str()),
                    _ => p.get("text").and_then(Value::as_str),
                })
                .collect(),
        ),
        _ => None,
    }
}

fn reasoning_of(m: &Value) -> Option<String> {
    ["reasoning_content", "reasoning"]
        .iter()
        .find_map(|k| content_text(&m[*k]))
        .filter(|s| !s.is_empty())
}

fn arguments_text(a: &Value) -> String {
    match a {
        Value::String(s) => s.clone(),
        Value::Null => String::new(),
        other => other.to_string(),
    }
}

fn read_choice(choice: &Value, out: &mut Completion) {
    let m = &choice["message"];
    out.content = Some(content_text(&m["content"]).unwrap_or_default());
    out.reasoning = reasoning_of(m);
    out.tool_calls = m["tool_calls"]
        .as_array()
        .map(|calls| {
            calls
                .iter()
                .map(|c| ToolCall {
                    name: c["function"]["name"].as_str().unwrap_or("").to_string(),
                    arguments: arguments_text(&c["function"]["arguments"]),
                })
                .collect()
        })
        .unwrap_or_default();
    if out.tool_calls.is_empty() && m["function_call"].is_object() {
        out.tool_calls.push(ToolCall {
            name: m["function_call"]["name"]
                .as_str()
                .unwrap_or("")
                .to_string(),
            arguments: arguments_text(&m["function_call"]["arguments"]),
        });
    }
    out.finish_reason = choice["finish_reason"].as_str().map(str::to_string);
}

/// Reads a server-sent event stream of `chat.completion.chunk`s into one reply.
fn read_sse(
    resp: reqwest::blocking::Response,
    start: Instant,
    out: &mut Completion,
) -> Result<(), BodyError> {
    read_sse_inner(resp, start, out).map_err(|e| match e {
        None => BodyError::TooLarge,
        Some(e) => BodyError::Io(e),
    })
}

/// [`read_sse`], with `None` for a stream over the size limit.
fn read_sse_inner(
    resp: reqwest::blocking::Response,
    start: Instant,
    out: &mut Completion,
) -> Result<(), Option<String>> {
    out.time_to_first_token_s = None;
    let mut r = BufReader::new(resp.take(MAX_BODY_BYTES + 1));
    let mut content = String::new();
    let mut reasoning = String::new();
    let mut calls: Vec<(String, String)> = Vec::new();
    let mut seen_choice = false;
    let mut done = false;
    let mut line = String::new();
    let mut total = 0u64;
    loop {
        line.clear();
        let n = r
            .read_line(&mut line)
            .map_err(|e| Some(format!("reading the event stream: {}", io_chain(&e))))?;
        if n == 0 {
            break;
        }
        total += n as u64;
        if total > MAX_BODY_BYTES {
            return Err(None);
        }
        let Some(data) = line.trim_end().strip_prefix("data:") else {
            continue;
        };
        let data = data.trim_start();
        if data == "[DONE]" {
            done = true;
            break;
        }
        let Ok(chunk) = serde_json::from_str::<Value>(data) else {
            return Err(Some(format!(
                "an event that is not JSON: {}",
                snippet(data.as_bytes())
            )));
        };
        if let Some(msg) = chunk["error"]["message"].as_str() {
            return Err(Some(format!("error in the event stream: {msg}")));
        }
        if let Some(u) = usage(&chunk["usage"]) {
            out.usage = Some(u);
        }
        let Some(choice) = chunk["choices"].get(0) else {
            continue;
        };
        seen_choice = true;
        let d = &choice["delta"];
        let has_token = content_text(&d["content"]).is_some_and(|t| !t.is_empty())
            || reasoning_of(d).is_some_and(|t| !t.is_empty())
            || d["tool_calls"].as_array().is_some_and(|a| !a.is_empty());
        if has_token && out.time_to_first_token_s.is_none() {
            out.time_to_first_token_s = Some(start.elapsed().as_secs_f64());
        }
        if let Some(t) = content_text(&d["content"]) {
            content.push_str(&t);
        }
        if let Some(t) = reasoning_of(d) {
            reasoning.push_str(&t);
        }
        if let Some(tc) = d["tool_calls"].as_array() {
            for c in tc {
                let i = c["index"].as_u64().unwrap_or(0).min(63) as usize;
                if calls.len() <= i {
                    calls.resize(i + 1, (String::new(), String::new()));
                }
                if let Some(n) = c["function"]["name"].as_str() {
                    calls[i].0.push_str(n);
                }
                calls[i]
                    .1
                    .push_str(&arguments_text(&c["function"]["arguments"]));
            }
        }
        if let Some(f) = choice["finish_reason"].as_str() {
            out.finish_reason = Some(f.to_string());
        }
    }
    if !seen_choice {
        return Err(Some("the event stream ended without a choice".into()));
    }
    if !done && out.finish_reason.is_none() {
        return Err(Some("the event stream ended before its last event".into()));
    }
    out.content = Some(content);
    out.reasoning = (!reasoning.is_empty()).then_some(reasoning);
    out.tool_calls = calls
        .into_iter()
        .map(|(name, arguments)| ToolCall { name, arguments })
        .collect();
    out.transport_error = None;
    Ok(())
}

/// The error and its causes, each once (reqwest and hyper repeat the OS text).
fn chain(e: &dyn std::error::Error) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut cur: Option<&dyn std::error::Error> = Some(e);
    while let Some(c) = cur {
        let t = c.to_string();
        if !parts.iter().any(|p| p.contains(&t)) {
            parts.retain(|p| !t.contains(p.as_str()));
            parts.push(t);
        }
        cur = c.source();
    }
    parts.join(": ")
}

fn io_chain(e: &std::io::Error) -> String {
    chain(e)
}

/// A transport error without the URL text reqwest puts in it (a query
/// string may carry a key); the configured URL is named instead.
fn describe(e: reqwest::Error, url: &str, timeout: Duration, ca_cert: Option<&Path>) -> String {
    let e = e.without_url();
    if let Some(reason) = crate::tls::certificate_error(&e) {
        let trusted = match ca_cert {
            Some(p) => format!(
                "trusted: the platform's roots, the Mozilla roots and {}",
                p.display()
            ),
            None => "trusted: the platform's roots and the Mozilla roots; \
                     --ca-cert FILE adds a private CA or a self-signed certificate"
                .into(),
        };
        return format!("cannot connect to {url}: {reason} ({trusted})");
    }
    let causes = chain(&e);
    if e.is_timeout() {
        return format!(
            "{url}: no complete response within {:.1} s ({causes})",
            timeout.as_secs_f64()
        );
    }
    if e.is_connect() {
        format!("cannot connect to {url}: {causes}")
    } else {
        format!("{url}: {causes}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoint_urls() {
        for (base, url) in [
            (
                "http://localhost:8000",
                "http://localhost:8000/v1/chat/completions",
            ),
            (
                "http://localhost:8000/v1/",
                "http://localhost:8000/v1/chat/completions",
            ),
            (
                "https://dashscope.example/compatible-mode/v1",
                "https://dashscope.example/compatible-mode/v1/chat/completions",
            ),
            (
                "https://h/api/paas/v4",
                "https://h/api/paas/v4/chat/completions",
            ),
            (
                "https://h/x/chat/completions",
                "https://h/x/chat/completions",
            ),
            ("http://v1", "http://v1/v1/chat/completions"),
        ] {
            assert_eq!(completions_url(base), url, "{base}");
        }
    }

    #[test]
    fn bad_urls_and_ca_files_are_refused_with_the_reason() {
        let e = ChatClient::new(ClientConfig::new("ftp://x")).unwrap_err();
        assert!(
            e.to_string().contains("not an http:// or https:// URL"),
            "{e}"
        );
        let e = ChatClient::new(ClientConfig::new("localhost:8000")).unwrap_err();
        assert!(e.to_string().contains("localhost:8000"), "{e}");
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("ca.pem");
        std::fs::write(&p, "not a certificate").unwrap();
        let mut c = ClientConfig::new("https://localhost");
        c.ca_cert = Some(p);
        let e = ChatClient::new(c).unwrap_err();
        assert!(e.to_string().contains("ca.pem"), "{e}");
    }

    #[test]
    fn content_parts_reasoning_and_tool_calls_are_read() {
        let mut out = Completion::default();
        read_choice(
            &serde_json::json!({
                "message": {"content": [{"type": "text", "text": "{\"action\":"}, {"type": "text", "text": "\"grasp\"}"}],
                            "reasoning_content": "think first"},
                "finish_reason": "stop"
            }),
            &mut out,
        );
        assert_eq!(out.content.as_deref(), Some("{\"action\":\"grasp\"}"));
        assert_eq!(out.reasoning.as_deref(), Some("think first"));
        let mut out = Completion::default();
        read_choice(
            &serde_json::json!({
                "message": {"content": null, "tool_calls": [{"id": "1", "type": "function",
                    "function": {"name": "push", "arguments": {"side": "left", "dist_m": 0.05}}}]}
            }),
            &mut out,
        );
        assert_eq!(out.content.as_deref(), Some(""));
        assert_eq!(out.tool_calls[0].name, "push");
        assert_eq!(
            out.tool_calls[0].arguments,
            r#"{"dist_m":0.05,"side":"left"}"#
        );
    }
}
