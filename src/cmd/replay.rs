use std::path::PathBuf;

use anyhow::Result;
use clap::ValueEnum;
use cleartrace_replay::replay::{replay_file, ReplayMode, ReplayOptions, Verdict};

use crate::cmd::validate::parallel_map_jobs;
use crate::files::expand_mcap_paths;
use crate::progress::Progress;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ModeArg {
    /// Replies looked up by content key; a changed prompt is a miss.
    Strict,
    /// Replies by step index, whatever the prompt.
    Sequential,
    /// The recorded parsed actions, open loop.
    Actions,
}

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Episode files or directories.
    #[arg(required = true)]
    pub paths: Vec<PathBuf>,
    #[arg(long, value_enum, default_value_t = ModeArg::Strict)]
    pub mode: ModeArg,
    /// Regression suite: print a table and exit 1 on any divergence.
    #[arg(long)]
    pub check: bool,
    /// Print the reports as JSON.
    #[arg(long)]
    pub json: bool,
    /// Write each replayed episode here (its header carries the lineage).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Episodes replayed in parallel (default: all cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Object poses closer than this count as equal (metres).
    #[arg(long, default_value_t = 1e-6)]
    pub tolerance_m: f64,
}

pub fn run(args: Args) -> Result<u8> {
    let files = expand_mcap_paths(&args.paths)?;
    let mode = match args.mode {
        ModeArg::Strict => ReplayMode::Strict,
        ModeArg::Sequential => ReplayMode::Sequential,
        ModeArg::Actions => ReplayMode::Actions,
    };
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir)?;
    }
    let progress = Progress::new("replaying", files.len() as u64);
    let t = std::time::Instant::now();
    let jobs = args.jobs.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    let reports = parallel_map_jobs(&files, jobs, |f| {
        let out = args.out.as_ref().map(|d| d.join(f.file_name().unwrap_or_default()));
        let opts = ReplayOptions { mode, pose_tolerance_m: args.tolerance_m, out, ..ReplayOptions::default() };
        let r = replay_file(f, &opts);
        progress.inc();
        r
    });
    progress.finish();
    let worst = reports.iter().map(|r| r.verdict.exit_code()).max().unwrap_or(0);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&reports)?);
        return Ok(worst);
    }
    for r in &reports {
        let line = match &r.verdict {
            Verdict::Identical { steps } => format!("identical  {} ({steps} steps, {:.0}x real time)", r.source.display(), r.real_time_factor),
            Verdict::Diverged(d) => {
                let tick = d.tick.map(|t| format!(", tick {t}")).unwrap_or_default();
                let bodies: Vec<String> = d.bodies.iter().map(|(n, mm)| format!("{n} {mm:.3} mm")).collect();
                format!(
                    "DIVERGED   {} at step {}{tick} ({:?} stream): {}{}",
                    r.source.display(),
                    d.step,
                    d.stream,
                    d.what,
                    if bodies.is_empty() { String::new() } else { format!(" [{}]", bodies.join(", ")) }
                )
            }
            Verdict::Error { message } => format!("ERROR      {}: {message}", r.source.display()),
        };
        println!("{line}");
    }
    let same = reports.iter().filter(|r| matches!(r.verdict, Verdict::Identical { .. })).count();
    if args.check || reports.len() > 1 {
        println!("{} episodes replayed in {:.1} s ({} mode): {} identical, {} diverged or failed", reports.len(), t.elapsed().as_secs_f64(), mode.as_str(), same, reports.len() - same);
    }
    Ok(worst)
}
