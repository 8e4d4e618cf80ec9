//! Proxies that record the user's own system where it already talks.
//!
//! - [`openai`]: `cleartrace proxy vlm`, an OpenAI-compatible chat-completions
//!   server that answers from the reply cache and forwards misses to the real
//!   endpoint.
//! - [`mcp`]: `cleartrace proxy mcp`, a stdio proxy in front of any MCP skill
//!   server that passes the protocol through unchanged and records every
//!   `tools/call` as a planning step.
//!
//! ```no_run
//! use cleartrace_proxy::mcp::McpProxyOptions;
//!
//! let proxy = McpProxyOptions::new("runs/robot.mcap")
//!     .episode_boundary("reset")
//!     .spawn("python3", &["server.py".into()])?;
//! let summary = proxy.run(std::io::stdin(), std::io::stdout())?;
//! println!("{} episodes", summary.episodes.len());
//! # Ok::<(), cleartrace_proxy::mcp::McpError>(())
//! ```

pub mod mcp;
pub mod openai;
