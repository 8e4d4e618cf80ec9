//! Proxies that record the user's own system where it already talks:
//! `vlm`, an OpenAI-compatible chat-completions server that answers from the
//! reply cache and forwards misses to the real endpoint.

pub mod vlm;
