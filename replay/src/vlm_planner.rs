//! The VLM planner: the engine's prompts sent to an OpenAI-compatible
//! chat-completions endpoint (vLLM, SGLang, Ollama, llama.cpp server, a
//! hosted API over HTTPS, `cleartrace proxy vlm`) through the client of
//! `cleartrace-vlm`. Images go as base64 PNG data URLs. The API key is read
//! from an environment variable and never leaves the client: it is not part
//! of the recorded request, the cache key or any error text.

use std::path::PathBuf;
use std::time::Duration;

use cleartrace_schemas::{ChatMessage, PlannerKind, ResponseSource, VlmRequest};
use cleartrace_vlm::{openai_body, ChatClient, ClientConfig};

use crate::source::{PlanRequest, Planner, Reply};

pub use cleartrace_vlm::openai_messages;

/// Client configuration.
#[derive(Debug, Clone)]
pub struct VlmConfig {
    /// `http(s)://host[:port]`, `.../v1`, or the full `.../chat/completions` URL.
    pub base_url: String,
    pub model: String,
    /// Name of the environment variable holding the API key (may be unset).
    pub api_key_env: String,
    /// Per request, body included.
    pub timeout: Duration,
    /// Retries after a 429, a 5xx or a transport error.
    pub retries: u32,
    pub backoff: Duration,
    pub temperature: f64,
    pub seed: Option<u64>,
    pub max_tokens: u32,
    /// Ask for `response_format: {"type": "json_object"}`.
    pub json_mode: bool,
    /// Ask for `stream: true` and put the server-sent deltas back together.
    pub stream: bool,
    /// A PEM file of extra trusted certificates.
    pub ca_cert: Option<PathBuf>,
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
            stream: false,
            ca_cert: None,
        }
    }
}

/// A VLM planner on one endpoint, with one pooled connection for the run.
pub struct VlmClient {
    pub config: VlmConfig,
    client: ChatClient,
}

impl VlmClient {
    /// Checks the URL and reads the CA file; fails with a message that names them.
    pub fn new(config: VlmConfig) -> Result<VlmClient, cleartrace_vlm::VlmError> {
        let client = ChatClient::new(ClientConfig {
            api_key_env: config.api_key_env.clone(),
            timeout: config.timeout,
            connect_timeout: config.timeout.min(Duration::from_secs(10)),
            retries: config.retries,
            backoff: config.backoff,
            ca_cert: config.ca_cert.clone(),
            ..ClientConfig::new(&config.base_url)
        })?;
        Ok(VlmClient { config, client })
    }

    /// The request as recorded: model and decoding parameters, no secrets.
    fn vlm_request(&self) -> VlmRequest {
        let c = &self.config;
        VlmRequest {
            endpoint: Some(c.base_url.clone()),
            model: Some(c.model.clone()),
            temperature: Some(c.temperature),
            seed: c.seed,
            max_tokens: Some(c.max_tokens),
            response_format: c.json_mode.then(|| "json_object".to_string()),
            extra: Default::default(),
        }
    }

    /// One chat completion with retries; never panics, every failure is in the reply.
    pub fn complete(&self, messages: &[ChatMessage], image_png: &[u8]) -> Reply {
        let body = openai_body(&self.vlm_request(), messages, &[], image_png);
        let c = self.client.complete(&body, self.config.stream);
        Reply {
            raw: c.content,
            reasoning: c.reasoning,
            tool_calls: c.tool_calls,
            latency_s: c.latency_s,
            usage: c.usage,
            http_status: c.http_status,
            transport_error: c.transport_error,
            attempts: c.attempts,
            finish_reason: c.finish_reason,
            ..Reply::text(ResponseSource::Live, String::new())
        }
    }
}

impl Planner for VlmClient {
    fn kind(&self) -> PlannerKind {
        PlannerKind::Vlm
    }
    fn request(&self) -> VlmRequest {
        self.vlm_request()
    }
    fn respond(&mut self, req: &PlanRequest<'_>) -> Reply {
        self.complete(req.messages, req.image_png)
    }
}
