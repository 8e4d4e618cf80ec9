//! `cleartrace proxy mcp`: flags to a `cleartrace_proxy::mcp` run.

use std::ffi::OsString;
use std::path::PathBuf;

use anyhow::Result;
use cleartrace_proxy::mcp::{EndReason, McpProxyOptions};

use crate::cli::exit;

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
