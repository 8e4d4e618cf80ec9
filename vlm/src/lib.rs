//! The OpenAI-compatible chat-completions protocol, as cleartrace speaks it
//! on both sides: the HTTP(S) client the engine plans with and the proxy
//! forwards through, the content key of a request (the same for the engine
//! and for any client of the proxy), and the reply cache directory both
//! read and write.
//!
//! ```no_run
//! use cleartrace_vlm::{ChatClient, ClientConfig};
//!
//! let client = ChatClient::new(ClientConfig::new("https://example.org/v1"))?;
//! let body = serde_json::json!({"model": "m", "messages": [{"role": "user", "content": "hi"}]});
//! let reply = client.complete(&body, false);
//! println!("{:?} {:?}", reply.content, reply.transport_error);
//! # Ok::<(), cleartrace_vlm::VlmError>(())
//! ```

mod cache;
mod client;
mod error;
mod key;
mod redact;
mod tls;

pub use cache::{
    by_key, read_entry, read_served, CacheDir, CachedReply, ServedLog, ServedRequest, SkippedEntry,
    MAX_ENTRY_BYTES, MAX_IMAGE_BYTES, SERVED_DIR,
};
pub use client::{
    completions_url, ChatClient, ClientConfig, Completion, MAX_BODY_BYTES, MAX_CA_BYTES,
};
pub use error::VlmError;
pub use key::{cache_key, from_openai, openai_body, openai_messages, KeyedRequest, SentImage};
pub use redact::{redact, REDACTED};
