//! `cleartrace proxy vlm`: an OpenAI-compatible record/replay server.
//!
//! Each `POST /v1/chat/completions` is keyed exactly as the engine keys its
//! cache (model, decoding parameters, messages with image bytes hashed). A
//! hit is answered from the cache; a miss is forwarded upstream when the
//! policy is `live` (and the reply stored), answered with the reply of the
//! same request number under `sequential`, and refused with an OpenAI-style
//! error naming the key under `fail`. Every answer is built from the cache
//! entry, streamed or not as the client asked, so a first (live) run and a
//! later offline run give the client the same bytes.

use std::collections::{BTreeMap, HashMap};
use std::io::Write as _;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use cleartrace_vlm::{
    from_openai, redact, CacheDir, CachedReply, ChatClient, ClientConfig, KeyedRequest, ServedLog,
    ServedRequest,
};
use serde_json::{json, Value};

/// The largest request body accepted (images are inline), in bytes.
pub const MAX_REQUEST_BYTES: usize = 64 << 20;

/// The request header that names the agent's session, kept with the
/// exchange so that `proxy mcp --session ID` can join by it.
pub const SESSION_HEADER: &str = "x-cleartrace-session";
/// The longest session id kept, in bytes.
const MAX_SESSION_BYTES: usize = 256;

/// What to do when the cache has no reply for a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Miss {
    /// Forward to the upstream and store the reply.
    Live,
    /// Refuse with an error that names the key (offline CI).
    Fail,
    /// Answer the n-th request with the n-th stored reply, whatever it asks.
    Sequential,
}

impl Miss {
    pub fn as_str(self) -> &'static str {
        match self {
            Miss::Live => "live",
            Miss::Fail => "fail",
            Miss::Sequential => "sequential",
        }
    }
}

/// Proxy settings.
#[derive(Debug, Clone)]
pub struct ProxyConfig {
    pub listen: SocketAddr,
    /// The real endpoint (`https://...`); needed for `Miss::Live`.
    pub upstream: Option<String>,
    pub cache: PathBuf,
    pub miss: Miss,
    /// Environment variable of the upstream's API key; when unset the
    /// client's own `Authorization` is forwarded. Never stored.
    pub api_key_env: String,
    pub ca_cert: Option<PathBuf>,
    pub timeout: Duration,
    pub retries: u32,
    /// A JSON Lines log of every request (time, key, hit or miss, status, latency).
    pub record_dir: Option<PathBuf>,
}

/// Why the proxy could not start.
#[derive(Debug, thiserror::Error)]
pub enum ProxyError {
    #[error("{0}")]
    Config(String),
    #[error(transparent)]
    Vlm(#[from] cleartrace_vlm::VlmError),
    #[error("cannot listen on {addr}: {source}")]
    Listen {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}

struct Entries {
    by_key: BTreeMap<String, CachedReply>,
    /// Keys in request order (the `step` of each entry), for `sequential`.
    by_step: BTreeMap<u32, String>,
    /// Requests served so far (the next request's number).
    served: u32,
    next_step: u32,
}

struct Shared {
    config: ProxyConfig,
    dir: CacheDir,
    entries: Mutex<Entries>,
    upstream: Option<Arc<ChatClient>>,
    log: Option<Mutex<std::fs::File>>,
    /// Every request served, in the cache directory (`served/`), for the joins of `proxy mcp`.
    served: Option<ServedLog>,
    /// One upstream request at a time per key: a request that misses while
    /// another with the same key is upstream waits for its reply, so that
    /// every client is answered from the one stored entry.
    flights: Mutex<HashMap<String, Arc<tokio::sync::Mutex<()>>>>,
}

/// A started proxy.
pub struct Proxy {
    shared: Arc<Shared>,
    listener: tokio::net::TcpListener,
    runtime: tokio::runtime::Runtime,
    skipped: Vec<cleartrace_vlm::SkippedEntry>,
}

impl Proxy {
    /// Opens the cache, checks the upstream settings and binds the address.
    pub fn bind(config: ProxyConfig) -> Result<Proxy, ProxyError> {
        let dir = CacheDir::open(&config.cache)?;
        let mut by_key = BTreeMap::new();
        let mut by_step = BTreeMap::new();
        let mut next_step = 0;
        // One bad file (truncated, oversized, a FIFO or a link loop) is
        // left out by name; the proxy starts with the rest.
        let (mut loaded, skipped) = dir.load_skipping()?;
        loaded.sort_by_key(|e| (e.recorded_unix_ns.unwrap_or(0), e.step));
        for e in loaded {
            by_step.entry(e.step).or_insert_with(|| e.key.clone());
            next_step = next_step.max(e.step.saturating_add(1));
            by_key.insert(e.key.clone(), e);
        }
        let upstream = match &config.upstream {
            Some(u) => Some(Arc::new(ChatClient::new(ClientConfig {
                api_key_env: config.api_key_env.clone(),
                timeout: config.timeout,
                retries: config.retries,
                ca_cert: config.ca_cert.clone(),
                ..ClientConfig::new(u)
            })?)),
            None if config.miss == Miss::Live => {
                return Err(ProxyError::Config(
                    "--miss live needs --upstream URL (or use --miss fail to serve only from the cache)"
                        .into(),
                ))
            }
            None => None,
        };
        let log = match &config.record_dir {
            Some(d) => {
                std::fs::create_dir_all(d).map_err(|e| ProxyError::Io {
                    path: d.display().to_string(),
                    source: e,
                })?;
                let p = d.join(format!(
                    "proxy-vlm-{}-{}.jsonl",
                    unix_ns() / 1_000_000_000,
                    std::process::id()
                ));
                let f = std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(&p)
                    .map_err(|e| ProxyError::Io {
                        path: p.display().to_string(),
                        source: e,
                    })?;
                Some(Mutex::new(f))
            }
            None => None,
        };
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .build()
            .map_err(|e| ProxyError::Config(format!("cannot start the server runtime: {e}")))?;
        let listener = runtime
            .block_on(tokio::net::TcpListener::bind(config.listen))
            .map_err(|e| ProxyError::Listen {
                addr: config.listen,
                source: e,
            })?;
        let served = match ServedLog::create(&dir) {
            Ok(l) => Some(l),
            Err(e) => {
                eprintln!("warning: requests will not be logged for joins: {e}");
                None
            }
        };
        let shared = Arc::new(Shared {
            served,
            dir,
            entries: Mutex::new(Entries {
                by_key,
                by_step,
                served: 0,
                next_step,
            }),
            upstream,
            log,
            flights: Mutex::new(HashMap::new()),
            config,
        });
        Ok(Proxy {
            shared,
            listener,
            runtime,
            skipped,
        })
    }

    /// The bound address (the port chosen for `:0`).
    pub fn local_addr(&self) -> SocketAddr {
        self.listener
            .local_addr()
            .unwrap_or(self.shared.config.listen)
    }

    /// The cache's `*.json` files that were not read, with the reason.
    pub fn skipped(&self) -> &[cleartrace_vlm::SkippedEntry] {
        &self.skipped
    }

    /// Replies in the cache.
    pub fn cached(&self) -> usize {
        self.shared
            .entries
            .lock()
            .map(|e| e.by_key.len())
            .unwrap_or(0)
    }

    /// Serves until Ctrl-C or SIGTERM; requests in flight are finished.
    pub fn serve(self) -> Result<(), ProxyError> {
        let app = Router::new()
            .route("/v1/chat/completions", post(completions))
            .route("/chat/completions", post(completions))
            .route("/v1/models", get(models))
            .route("/models", get(models))
            .fallback(not_found)
            .layer(DefaultBodyLimit::max(MAX_REQUEST_BYTES))
            .with_state(self.shared.clone());
        let listener = self.listener;
        self.runtime.block_on(async move {
            axum::serve(listener, app)
                .with_graceful_shutdown(shutdown())
                .await
                .map_err(|e| ProxyError::Config(format!("server error: {e}")))
        })
    }
}

async fn shutdown() {
    #[cfg(unix)]
    {
        let mut term =
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(s) => s,
                Err(_) => {
                    let _ = tokio::signal::ctrl_c().await;
                    return;
                }
            };
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos().min(u128::from(u64::MAX)) as u64)
        .unwrap_or(0)
}

/// An OpenAI-style error response.
fn error(status: StatusCode, kind: &str, message: impl Into<String>) -> Response {
    let body =
        json!({"error": {"message": message.into(), "type": kind, "param": null, "code": kind}});
    (status, axum::Json(body)).into_response()
}

async fn not_found() -> Response {
    error(
        StatusCode::NOT_FOUND,
        "not_found",
        "this proxy serves POST /v1/chat/completions and GET /v1/models",
    )
}

fn bearer(headers: &HeaderMap) -> Option<String> {
    let v = headers.get(header::AUTHORIZATION)?.to_str().ok()?;
    let k = v
        .strip_prefix("Bearer ")
        .or_else(|| v.strip_prefix("bearer "))?;
    (!k.trim().is_empty()).then(|| k.trim().to_string())
}

async fn models(State(s): State<Arc<Shared>>, headers: HeaderMap) -> Response {
    if let (Some(up), Miss::Live) = (s.upstream.clone(), s.config.miss) {
        let key = bearer(&headers);
        let got = tokio::task::spawn_blocking(move || up.models(key.as_deref())).await;
        if let Ok(Ok(v)) = got {
            return axum::Json(v).into_response();
        }
    }
    let names: std::collections::BTreeSet<String> = s
        .entries
        .lock()
        .map(|e| {
            e.by_key
                .values()
                .filter_map(|c| c.request.as_ref()?.model.clone())
                .collect()
        })
        .unwrap_or_default();
    let data: Vec<Value> = names
        .into_iter()
        .map(
            |id| json!({"id": id, "object": "model", "created": 0, "owned_by": "cleartrace-cache"}),
        )
        .collect();
    axum::Json(json!({"object": "list", "data": data})).into_response()
}

struct LogLine<'a> {
    key: &'a str,
    model: Option<&'a str>,
    cache: &'a str,
    status: u16,
    stream: bool,
    started: Instant,
    error: Option<&'a str>,
}

fn log(s: &Shared, l: LogLine<'_>) {
    let Some(f) = &s.log else { return };
    let line = json!({
        "t_unix_ns": unix_ns(),
        "key": l.key,
        "model": l.model,
        "cache": l.cache,
        "status": l.status,
        "stream": l.stream,
        "latency_s": l.started.elapsed().as_secs_f64(),
        "error": l.error,
    });
    if let Ok(mut f) = f.lock() {
        let _ = writeln!(f, "{line}");
    }
}

/// The session id a request names, if any.
fn session_of(headers: &HeaderMap) -> Option<String> {
    let v = headers.get(SESSION_HEADER)?.to_str().ok()?.trim();
    (!v.is_empty() && v.len() <= MAX_SESSION_BYTES).then(|| v.to_string())
}

/// Notes a request answered with 200 in `served/`.
fn served(s: &Shared, key: &str, cache: &str, session: Option<&str>, started: Instant) {
    let Some(log) = &s.served else { return };
    let line = ServedRequest {
        t_unix_ns: unix_ns(),
        key: key.to_string(),
        cache: cache.to_string(),
        session: session.map(str::to_string),
        latency_s: started.elapsed().as_secs_f64(),
    };
    if let Err(e) = log.append(&line) {
        eprintln!("warning: a served request was not logged: {e}");
    }
}

async fn completions(State(s): State<Arc<Shared>>, headers: HeaderMap, body: Bytes) -> Response {
    let started = Instant::now();
    let session = session_of(&headers);
    let body: Value = match serde_json::from_slice(&body) {
        Ok(v) => v,
        Err(e) => {
            return error(
                StatusCode::BAD_REQUEST,
                "invalid_request_error",
                format!("the request body is not JSON: {e}"),
            )
        }
    };
    let keyed = match from_openai(&body) {
        Ok(k) => k,
        Err(e) => return error(StatusCode::BAD_REQUEST, "invalid_request_error", e.0),
    };
    let model = keyed.request.model.clone();
    let hit = {
        let mut e = match s.entries.lock() {
            Ok(e) => e,
            Err(p) => p.into_inner(),
        };
        let number = e.served;
        e.served += 1;
        let hit = e.by_key.get(&keyed.key).cloned();
        let hit = match (hit, s.config.miss) {
            (Some(h), _) => Some((h, "hit")),
            (None, Miss::Sequential) => e
                .by_step
                .get(&number)
                .and_then(|k| e.by_key.get(k))
                .cloned()
                .map(|h| (h, "sequential")),
            (None, _) => None,
        };
        hit
    };
    let line = |cache: &str, status: u16, error: Option<&str>| {
        log(
            &s,
            LogLine {
                key: &keyed.key,
                model: model.as_deref(),
                cache,
                status,
                stream: keyed.stream,
                started,
                error,
            },
        )
    };
    if let Some((entry, how)) = hit {
        line(how, 200, None);
        served(&s, &entry.key, how, session.as_deref(), started);
        return answer(&entry, &keyed);
    }
    match (s.config.miss, s.upstream.clone()) {
        (Miss::Live, Some(up)) => {
            let flight = {
                let mut f = s.flights.lock().unwrap_or_else(|p| p.into_inner());
                f.entry(keyed.key.clone()).or_default().clone()
            };
            let _turn = flight.lock().await;
            let answered = s
                .entries
                .lock()
                .ok()
                .and_then(|e| e.by_key.get(&keyed.key).cloned());
            if let Some(entry) = answered {
                line("hit", 200, None);
                served(&s, &entry.key, "hit", session.as_deref(), started);
                return answer(&entry, &keyed);
            }
            let client_key = bearer(&headers);
            let stream = keyed.stream;
            let forwarded = body.clone();
            let c = match tokio::task::spawn_blocking(move || {
                up.complete_with_key(&forwarded, stream, client_key.as_deref())
            })
            .await
            {
                Ok(c) => c,
                Err(e) => {
                    return error(
                        StatusCode::INTERNAL_SERVER_ERROR,
                        "proxy_error",
                        format!("the upstream request failed: {e}"),
                    )
                }
            };
            let Some(content) = c.content else {
                let message = c
                    .transport_error
                    .unwrap_or_else(|| "no reply from the upstream".into());
                // A client error of the upstream (bad model, bad key) is the
                // client's to see as it is; anything else is a bad gateway.
                let status = c
                    .http_status
                    .filter(|s| (400..500).contains(s) && *s != 408 && *s != 429)
                    .and_then(|s| StatusCode::from_u16(s).ok())
                    .unwrap_or(StatusCode::BAD_GATEWAY);
                line("miss", status.as_u16(), Some(&message));
                return error(status, "upstream_error", message);
            };
            let step = {
                let mut e = match s.entries.lock() {
                    Ok(e) => e,
                    Err(p) => p.into_inner(),
                };
                let step = e.next_step;
                e.next_step += 1;
                step
            };
            let entry = CachedReply {
                usage: c.usage,
                finish_reason: c.finish_reason,
                reasoning: c.reasoning,
                tool_calls: c.tool_calls,
                request: Some(keyed.request.clone()),
                messages: keyed.messages.clone(),
                recorded_unix_ns: Some(unix_ns()),
                latency_s: Some(c.latency_s),
                time_to_first_token_s: c.time_to_first_token_s,
                session: session.clone(),
                ..CachedReply::new(keyed.key.clone(), step, Some(content))
            };
            let dir = s.dir.clone();
            let (to_store, images) = (entry.clone(), keyed.images.clone());
            let stored = tokio::task::spawn_blocking(move || dir.store(&to_store, &images)).await;
            let store_error = match stored {
                Ok(Ok(())) => None,
                Ok(Err(e)) => Some(e.to_string()),
                Err(e) => Some(e.to_string()),
            };
            if let Some(e) = &store_error {
                eprintln!("warning: reply not stored in the cache: {e}");
            }
            if let Ok(mut e) = s.entries.lock() {
                e.by_step.entry(step).or_insert_with(|| entry.key.clone());
                e.by_key.insert(entry.key.clone(), entry.clone());
            }
            line("miss", 200, store_error.as_deref());
            served(&s, &entry.key, "live", session.as_deref(), started);
            answer(&entry, &keyed)
        }
        (policy, _) => {
            let message = format!(
                "cache miss for key {} (model {}): the proxy runs with --miss {} and has no reply for this request; \
                 record it first with --miss live --upstream URL",
                keyed.key,
                model.as_deref().unwrap_or("unset"),
                policy.as_str()
            );
            line("miss", 404, Some("cache miss"));
            error(StatusCode::NOT_FOUND, "cache_miss", redact(&message, None))
        }
    }
}

fn id_of(key: &str) -> String {
    format!("chatcmpl-{}", &key[..key.len().min(29)])
}

fn tool_calls_json(entry: &CachedReply, streamed: bool) -> Vec<Value> {
    entry
        .tool_calls
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let mut v = json!({
                "id": format!("call_{i}_{}", &entry.key[..entry.key.len().min(12)]),
                "type": "function",
                "function": {"name": c.name, "arguments": c.arguments},
            });
            if streamed {
                v["index"] = i.into();
            }
            v
        })
        .collect()
}

fn usage_json(entry: &CachedReply) -> Value {
    match &entry.usage {
        Some(u) => json!({
            "prompt_tokens": u.prompt_tokens,
            "completion_tokens": u.completion_tokens,
            "total_tokens": u.total_tokens,
        }),
        None => Value::Null,
    }
}

/// The response to a request, built from its cache entry alone.
fn answer(entry: &CachedReply, keyed: &KeyedRequest) -> Response {
    let created = entry.recorded_unix_ns.unwrap_or(0) / 1_000_000_000;
    let model = keyed
        .request
        .model
        .clone()
        .or_else(|| entry.request.as_ref().and_then(|r| r.model.clone()))
        .unwrap_or_default();
    let text = entry.raw_reply.clone().unwrap_or_default();
    let content = if text.is_empty() && !entry.tool_calls.is_empty() {
        Value::Null
    } else {
        Value::String(text)
    };
    let finish = entry.finish_reason.clone().unwrap_or_else(|| {
        if entry.tool_calls.is_empty() {
            "stop"
        } else {
            "tool_calls"
        }
        .into()
    });
    let id = id_of(&entry.key);
    if !keyed.stream {
        let mut message = json!({"role": "assistant", "content": content});
        if let Some(r) = &entry.reasoning {
            message["reasoning_content"] = r.clone().into();
        }
        if !entry.tool_calls.is_empty() {
            message["tool_calls"] = Value::Array(tool_calls_json(entry, false));
        }
        let mut body = json!({
            "id": id,
            "object": "chat.completion",
            "created": created,
            "model": model,
            "choices": [{"index": 0, "message": message, "logprobs": null, "finish_reason": finish}],
        });
        let usage = usage_json(entry);
        if !usage.is_null() {
            body["usage"] = usage;
        }
        return axum::Json(body).into_response();
    }
    let chunk = |delta: Value, finish: Value| {
        json!({
            "id": id,
            "object": "chat.completion.chunk",
            "created": created,
            "model": model,
            "choices": [{"index": 0, "delta": delta, "logprobs": null, "finish_reason": finish}],
        })
    };
    let mut events = vec![chunk(
        json!({"role": "assistant", "content": ""}),
        Value::Null,
    )];
    if let Some(r) = &entry.reasoning {
        events.push(chunk(json!({"reasoning_content": r}), Value::Null));
    }
    if let Value::String(t) = &content {
        if !t.is_empty() {
            events.push(chunk(json!({"content": t}), Value::Null));
        }
    }
    if !entry.tool_calls.is_empty() {
        events.push(chunk(
            json!({"tool_calls": tool_calls_json(entry, true)}),
            Value::Null,
        ));
    }
    events.push(chunk(json!({}), Value::String(finish)));
    let usage = usage_json(entry);
    if keyed.include_usage && !usage.is_null() {
        events.push(json!({
            "id": id, "object": "chat.completion.chunk", "created": created, "model": model,
            "choices": [], "usage": usage,
        }));
    }
    let mut sse = String::new();
    for e in events {
        sse.push_str("data: ");
        sse.push_str(&e.to_string());
        sse.push_str("\n\n");
    }
    sse.push_str("data: [DONE]\n\n");
    (
        [
            (header::CONTENT_TYPE, "text/event-stream"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        sse,
    )
        .into_response()
}
