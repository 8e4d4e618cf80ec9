//! `cleartrace proxy vlm` and `cleartrace proxy mcp`: flags into the
//! `cleartrace_proxy` servers.

use std::ffi::OsString;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Result;
use cleartrace_proxy::mcp::{EndReason, McpProxyOptions};
use cleartrace_proxy::openai::{Miss, Proxy, ProxyConfig};

use crate::exit;

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum MissArg {
    /// Forward to --upstream and store the reply.
    Live,
    /// Answer HTTP 404 with an OpenAI-style error naming the key (offline CI).
    Fail,
    /// Answer the n-th request with the n-th stored reply, whatever it asks.
    Sequential,
}

#[derive(Debug, clap::Args)]
pub struct VlmArgs {
    /// Address to listen on (`127.0.0.1:0` picks a free port, printed on stderr).
    #[arg(long, default_value = "127.0.0.1:8011")]
    pub listen: SocketAddr,
    /// The real endpoint, `http(s)://host[:port][/v1]`, for misses under `--miss live`.
    #[arg(long)]
    pub upstream: Option<String>,
    /// Reply cache directory (created if missing).
    #[arg(long)]
    pub cache: PathBuf,
    /// What to do when the cache has no reply for a request.
    #[arg(long, value_enum, default_value_t = MissArg::Live)]
    pub miss: MissArg,
    /// Environment variable holding the upstream's API key; when unset, the
    /// client's own `Authorization` header is forwarded. Keys are never stored.
    #[arg(long, default_value = "OPENAI_API_KEY")]
    pub api_key_env: String,
    /// Extra trusted certificates (PEM) for an `https://` upstream.
    #[arg(long, value_name = "FILE")]
    pub ca_cert: Option<PathBuf>,
    /// Seconds allowed for one upstream request.
    #[arg(long, default_value_t = 120.0, value_name = "SECONDS")]
    pub timeout: f64,
    /// Retries of an upstream request after a 429, a 5xx or a transport error.
    #[arg(long, default_value_t = 3)]
    pub retries: u32,
    /// Write a JSON Lines log of every request (time, key, hit or miss,
    /// status, latency) to a new file in this directory.
    #[arg(long)]
    pub record_dir: Option<PathBuf>,
}

pub fn vlm(a: VlmArgs) -> Result<u8> {
    if !(a.timeout.is_finite() && a.timeout > 0.0 && a.timeout <= 86_400.0) {
        anyhow::bail!("--timeout must be between 0 and 86400 seconds");
    }
    let miss = match a.miss {
        MissArg::Live => Miss::Live,
        MissArg::Fail => Miss::Fail,
        MissArg::Sequential => Miss::Sequential,
    };
    let proxy = Proxy::bind(ProxyConfig {
        listen: a.listen,
        upstream: a.upstream.clone(),
        cache: a.cache.clone(),
        miss,
        api_key_env: a.api_key_env,
        ca_cert: a.ca_cert,
        timeout: Duration::from_secs_f64(a.timeout),
        retries: a.retries,
        record_dir: a.record_dir,
    })?;
    let skipped = match proxy.skipped().len() {
        0 => String::new(),
        n => format!(
            ", {n} unreadable file{} skipped",
            if n == 1 { "" } else { "s" }
        ),
    };
    eprintln!(
        "cleartrace proxy vlm: listening on http://{}/v1 ({} cached replies{skipped} in {}, --miss {}{})",
        proxy.local_addr(),
        proxy.cached(),
        a.cache.display(),
        miss.as_str(),
        a.upstream
            .as_deref()
            .map(|u| format!(", upstream {u}"))
            .unwrap_or_default()
    );
    for s in proxy.skipped() {
        eprintln!(
            "cleartrace proxy vlm: warning: skipped {}: {}",
            s.path.display(),
            s.reason
        );
    }
    proxy.serve()?;
    eprintln!("cleartrace proxy vlm: stopped");
    Ok(exit::OK)
}

#[derive(Debug, clap::Args)]
pub struct McpArgs {
    /// Record the first episode here; later ones (after --episode-boundary)
    /// go beside it as STEM-0001.mcap, STEM-0002.mcap, ...
    #[arg(long, value_name = "OUT.mcap")]
    pub record: PathBuf,
    /// Join each step with the VLM exchange that produced the call, from
    /// this `proxy vlm` cache directory.
    #[arg(long, value_name = "DIR")]
    pub vlm_cache: Option<PathBuf>,
    /// A call of this tool (for example `reset`) is the last step of its
    /// episode; the next call starts a new file.
    #[arg(long, value_name = "TOOL")]
    pub episode_boundary: Option<String>,
    /// This agent's session id, as its VLM requests send it in the
    /// `X-Cleartrace-Session` header: joins then take only that session's
    /// exchanges. Without it an id is made up and printed (stderr).
    #[arg(long, value_name = "ID")]
    pub session: Option<String>,
    /// The episode succeeded when its last call of this tool succeeded.
    /// Without a rule the episode's success is recorded as unknown.
    #[arg(long, value_name = "TOOL", conflicts_with = "success_pointer")]
    pub success_tool: Option<String>,
    /// The episode succeeded when this JSON pointer into the boundary
    /// tool's result (structured content, or JSON text) is `true`.
    #[arg(long, value_name = "POINTER", requires = "episode_boundary")]
    pub success_pointer: Option<String>,
    /// Where object poses are in tool results that do not use the
    /// FORMAT.md object shape: a JSON file of JSON pointers (docs/PROXY.md).
    #[arg(long, value_name = "FILE")]
    pub observe_map: Option<PathBuf>,
    /// The scene the episodes start from, as a Clutter-Bench scene file
    /// (`sim scenes` writes them): its target and level go into the header,
    /// so that reports name them. Without it both are unknown.
    #[arg(long, value_name = "FILE")]
    pub scene: Option<PathBuf>,
    /// The MCP server to start, with its arguments (after `--`).
    #[arg(required = true, last = true, value_name = "COMMAND")]
    pub command: Vec<OsString>,
}

pub fn mcp(args: McpArgs) -> Result<u8> {
    let Some((program, rest)) = args.command.split_first() else {
        anyhow::bail!("give the MCP server's command after `--`");
    };
    let mut opts = McpProxyOptions::new(&args.record);
    if let Some(dir) = &args.vlm_cache {
        opts = opts.vlm_cache(dir);
    }
    if let Some(tool) = &args.episode_boundary {
        opts = opts.episode_boundary(tool);
    }
    if let Some(id) = &args.session {
        opts = opts.session(id);
    }
    if let Some(tool) = &args.success_tool {
        opts = opts.success_tool(tool);
    }
    if let Some(p) = &args.success_pointer {
        opts = opts.success_pointer(p)?;
    }
    if let Some(f) = &args.observe_map {
        opts = opts.observe_map(f)?;
    }
    if let Some(f) = &args.scene {
        opts = opts.scene(cleartrace_sim::bench::read_scene(f)?);
    }
    let proxy = opts.spawn(program, rest)?;
    let stopper = proxy.stopper();
    let stopping = std::sync::atomic::AtomicBool::new(false);
    let _ = ctrlc::set_handler(move || {
        if stopping.swap(true, std::sync::atomic::Ordering::SeqCst) {
            std::process::exit(130);
        }
        stopper.stop();
    });
    let summary = proxy.run(std::io::stdin(), std::io::stdout())?;
    let code = summary.server_status.and_then(|s| s.code());
    let code = code.map(|c| u8::try_from(c).unwrap_or(exit::FAILURE));
    Ok(match summary.ended_by {
        EndReason::Stopped => exit::OK,
        // The server was shut down after the client left: a normal end.
        EndReason::ClientDisconnected => code.unwrap_or(exit::OK),
        // Killed by a signal of its own.
        EndReason::ServerExited => code.unwrap_or(exit::FAILURE),
    })
}
