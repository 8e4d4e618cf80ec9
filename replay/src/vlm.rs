//! An OpenAI-compatible chat-completions client (vLLM, SGLang, Ollama,
//! llama.cpp server, any proxy that speaks the protocol), over plain
//! HTTP/1.1. Images go as base64 PNG data URLs. The API key is read from an
//! environment variable and never leaves this module: it is not part of the
//! recorded request, the cache key or any error message.
//!
//! HTTPS endpoints are not spoken directly; run the model server on the
//! machine or the cluster network, or put a local forwarding proxy in front.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

use base64::Engine as _;
use cleartrace_schemas::{
    ChatMessage, ChatRole, ContentPart, PlannerKind, ResponseSource, TokenUsage, VlmRequest,
};
use serde_json::{json, Value};

use crate::source::{PlanRequest, Planner, Reply};

/// Client configuration.
#[derive(Debug, Clone)]
pub struct VlmConfig {
    /// `http://host:port` or `http://host:port/v1`.
    pub base_url: String,
    pub model: String,
    /// Name of the environment variable holding the API key (may be unset).
    pub api_key_env: String,
    pub timeout: Duration,
    /// Retries after a 429, a 5xx or a transport error.
    pub retries: u32,
    pub backoff: Duration,
    pub temperature: f64,
    pub seed: Option<u64>,
    pub max_tokens: u32,
    /// Ask for `response_format: {"type": "json_object"}`.
    pub json_mode: bool,
}

impl VlmConfig {
    pub fn new(base_url: &str, model: &str) -> VlmConfig {
        VlmConfig {
            base_url: base_url.trim_end_matches('/').to_string(),
            model: model.to_string(),
            api_key_env: "OPENAI_API_KEY".into(),
            timeout: Duration::from_secs(120),
            retries: 3,
            backoff: Duration::from_millis(500),
            temperature: 0.0,
            seed: Some(0),
            max_tokens: 512,
            json_mode: false,
        }
    }
}

pub struct VlmClient {
    pub config: VlmConfig,
}

struct Target {
    host: String,
    port: u16,
    path: String,
}

fn parse_url(base: &str) -> Result<Target, String> {
    let rest = base.strip_prefix("http://").ok_or_else(|| {
        if base.starts_with("https://") {
            format!("{base}: https is not supported; use an http endpoint (a local server or forwarding proxy)")
        } else {
            format!("{base}: not an http:// URL")
        }
    })?;
    let (authority, path) = match rest.find('/') {
        Some(i) => (&rest[..i], rest[i..].trim_end_matches('/')),
        None => (rest, ""),
    };
    let (host, port) = match authority.rsplit_once(':') {
        Some((h, p)) => (
            h.to_string(),
            p.parse::<u16>()
                .map_err(|_| format!("{base}: bad port {p:?}"))?,
        ),
        None => (authority.to_string(), 80),
    };
    if host.is_empty() {
        return Err(format!("{base}: no host"));
    }
    let path = if path.ends_with("/v1") {
        format!("{path}/chat/completions")
    } else {
        format!("{path}/v1/chat/completions")
    };
    Ok(Target { host, port, path })
}

/// The OpenAI `messages` array: images become data URLs of the step's PNG.
pub fn openai_messages(messages: &[ChatMessage], image_png: &[u8]) -> Value {
    let data_url = format!(
        "data:image/png;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(image_png)
    );
    Value::Array(
        messages
            .iter()
            .map(|m| {
                let role = match m.role {
                    ChatRole::System => "system",
                    ChatRole::User => "user",
                    ChatRole::Assistant => "assistant",
                };
                let content: Vec<Value> = m
                    .content
                    .iter()
                    .map(|p| match p {
                        ContentPart::Text { text } => json!({"type": "text", "text": text}),
                        ContentPart::ImageUrl { .. } => {
                            json!({"type": "image_url", "image_url": {"url": data_url}})
                        }
                    })
                    .collect();
                json!({"role": role, "content": content})
            })
            .collect(),
    )
}

struct HttpResponse {
    status: u16,
    retry_after: Option<f64>,
    body: Vec<u8>,
}

const MAX_BODY: usize = 8 << 20;

fn http_post(
    t: &Target,
    body: &[u8],
    key: Option<&str>,
    timeout: Duration,
) -> Result<HttpResponse, String> {
    let addr = (t.host.as_str(), t.port)
        .to_socket_addrs()
        .map_err(|e| format!("cannot resolve {}: {e}", t.host))?
        .next()
        .ok_or_else(|| format!("cannot resolve {}", t.host))?;
    let mut s = TcpStream::connect_timeout(&addr, timeout.min(Duration::from_secs(10)))
        .map_err(|e| format!("connect to {addr}: {e}"))?;
    s.set_read_timeout(Some(timeout))
        .map_err(|e| e.to_string())?;
    s.set_write_timeout(Some(timeout))
        .map_err(|e| e.to_string())?;
    let mut head = format!(
        "POST {} HTTP/1.1\r\nHost: {}:{}\r\nContent-Type: application/json\r\nAccept: application/json\r\nContent-Length: {}\r\nConnection: close\r\n",
        t.path,
        t.host,
        t.port,
        body.len()
    );
    if let Some(k) = key {
        head.push_str(&format!("Authorization: Bearer {k}\r\n"));
    }
    head.push_str("\r\n");
    s.write_all(head.as_bytes())
        .and_then(|_| s.write_all(body))
        .map_err(|e| format!("send: {e}"))?;
    let mut r = BufReader::new(s);
    let mut line = String::new();
    r.read_line(&mut line).map_err(|e| format!("read: {e}"))?;
    let status: u16 = line
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .ok_or_else(|| {
            format!(
                "malformed HTTP status line {:?}",
                line.trim_end().chars().take(80).collect::<String>()
            )
        })?;
    let (mut length, mut chunked, mut retry_after) = (None, false, None);
    loop {
        line.clear();
        if r.read_line(&mut line).map_err(|e| format!("read: {e}"))? == 0 {
            break;
        }
        let l = line.trim_end();
        if l.is_empty() {
            break;
        }
        if let Some((k, v)) = l.split_once(':') {
            let (k, v) = (k.trim().to_ascii_lowercase(), v.trim());
            match k.as_str() {
                "content-length" => length = v.parse::<usize>().ok(),
                "transfer-encoding" => chunked = v.to_ascii_lowercase().contains("chunked"),
                "retry-after" => retry_after = v.parse::<f64>().ok(),
                _ => {}
            }
        }
    }
    let mut body = Vec::new();
    if chunked {
        loop {
            line.clear();
            r.read_line(&mut line).map_err(|e| format!("read: {e}"))?;
            let n = usize::from_str_radix(line.trim().split(';').next().unwrap_or("0"), 16)
                .map_err(|_| "malformed chunk size".to_string())?;
            if n == 0 {
                break;
            }
            if body.len() + n > MAX_BODY {
                return Err(format!("response larger than {MAX_BODY} bytes"));
            }
            let start = body.len();
            body.resize(start + n, 0);
            r.read_exact(&mut body[start..])
                .map_err(|e| format!("read: {e}"))?;
            line.clear();
            r.read_line(&mut line).map_err(|e| format!("read: {e}"))?;
        }
    } else if let Some(n) = length {
        if n > MAX_BODY {
            return Err(format!("response of {n} bytes, over {MAX_BODY}"));
        }
        body.resize(n, 0);
        r.read_exact(&mut body).map_err(|e| format!("read: {e}"))?;
    } else {
        r.take(MAX_BODY as u64 + 1)
            .read_to_end(&mut body)
            .map_err(|e| format!("read: {e}"))?;
        if body.len() > MAX_BODY {
            return Err(format!("response larger than {MAX_BODY} bytes"));
        }
    }
    Ok(HttpResponse {
        status,
        retry_after,
        body,
    })
}

impl VlmClient {
    pub fn new(config: VlmConfig) -> VlmClient {
        VlmClient { config }
    }

    fn body(&self, messages: &[ChatMessage], image_png: &[u8]) -> Vec<u8> {
        let c = &self.config;
        let mut b = json!({
            "model": c.model,
            "messages": openai_messages(messages, image_png),
            "temperature": c.temperature,
            "max_tokens": c.max_tokens,
        });
        if let Some(seed) = c.seed {
            b["seed"] = seed.into();
        }
        if c.json_mode {
            b["response_format"] = json!({"type": "json_object"});
        }
        serde_json::to_vec(&b).unwrap_or_default()
    }

    /// One chat completion with retries; never panics, every failure is in the reply.
    pub fn complete(&self, messages: &[ChatMessage], image_png: &[u8]) -> Reply {
        let start = Instant::now();
        let mut reply = Reply::failed(ResponseSource::Live, String::new());
        let target = match parse_url(&self.config.base_url) {
            Ok(t) => t,
            Err(e) => {
                reply.transport_error = Some(e);
                return reply;
            }
        };
        let key = std::env::var(&self.config.api_key_env)
            .ok()
            .filter(|k| !k.is_empty());
        let body = self.body(messages, image_png);
        let mut delay = self.config.backoff;
        for attempt in 1..=self.config.retries + 1 {
            reply.attempts = attempt;
            let retry_after = match http_post(&target, &body, key.as_deref(), self.config.timeout) {
                Err(e) => {
                    reply.http_status = None;
                    reply.transport_error = Some(e);
                    None
                }
                Ok(r) => {
                    reply.http_status = Some(r.status);
                    let v: Option<Value> = serde_json::from_slice(&r.body).ok();
                    if r.status == 200 {
                        match v
                            .as_ref()
                            .and_then(|v| v["choices"][0]["message"]["content"].as_str())
                        {
                            Some(content) => {
                                reply.raw = Some(content.to_string());
                                reply.transport_error = None;
                                let v = v.unwrap_or_default();
                                reply.finish_reason = v["choices"][0]["finish_reason"]
                                    .as_str()
                                    .map(str::to_string);
                                let u = &v["usage"];
                                if u.is_object() {
                                    let n = |k: &str| {
                                        u[k].as_u64().unwrap_or(0).min(u64::from(u32::MAX)) as u32
                                    };
                                    reply.usage = Some(TokenUsage {
                                        prompt_tokens: n("prompt_tokens"),
                                        completion_tokens: n("completion_tokens"),
                                        total_tokens: n("total_tokens"),
                                    });
                                }
                                reply.latency_s = start.elapsed().as_secs_f64();
                                return reply;
                            }
                            None => {
                                reply.transport_error =
                                    Some("HTTP 200 without choices[0].message.content".into());
                                reply.latency_s = start.elapsed().as_secs_f64();
                                return reply;
                            }
                        }
                    }
                    let message = v
                        .as_ref()
                        .and_then(|v| v["error"]["message"].as_str().map(str::to_string))
                        .unwrap_or_else(|| {
                            String::from_utf8_lossy(&r.body).chars().take(200).collect()
                        });
                    reply.transport_error = Some(format!("HTTP {}: {message}", r.status));
                    if r.status != 429 && r.status < 500 {
                        reply.latency_s = start.elapsed().as_secs_f64();
                        return reply;
                    }
                    r.retry_after
                }
            };
            if attempt <= self.config.retries {
                let wait = retry_after
                    .map(|s| Duration::from_secs_f64(s.clamp(0.0, 30.0)))
                    .unwrap_or(delay);
                std::thread::sleep(wait);
                delay = (delay * 2).min(Duration::from_secs(8));
            }
        }
        reply.latency_s = start.elapsed().as_secs_f64();
        reply
    }
}

impl Planner for VlmClient {
    fn kind(&self) -> PlannerKind {
        PlannerKind::Vlm
    }
    fn request(&self) -> VlmRequest {
        let c = &self.config;
        VlmRequest {
            endpoint: Some(c.base_url.clone()),
            model: Some(c.model.clone()),
            temperature: Some(c.temperature),
            seed: c.seed,
            max_tokens: Some(c.max_tokens),
            response_format: c.json_mode.then(|| "json_object".to_string()),
        }
    }
    fn respond(&mut self, req: &PlanRequest<'_>) -> Reply {
        self.complete(req.messages, req.image_png)
    }
}
