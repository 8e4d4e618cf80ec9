//! `cleartrace record`: a batch of episodes into a run directory
//! ([`cleartrace_api::batch::record_run`] with a progress bar, Ctrl-C and
//! a summary), and `record ingest`.

pub mod ingest;

use std::path::PathBuf;

use anyhow::Result;
use clap::Subcommand;
use cleartrace_api::batch::RecordRun;
use cleartrace_replay::planners::PlannerSpec;

use crate::args::{DurabilityArg, MethodArg, MissArg, PlannerArg};

#[derive(Debug, Subcommand)]
pub enum RecordCommand {
    /// Convert a JSON Lines episode log (real robot, other simulators) into a recording.
    Ingest(ingest::Args),
}

#[derive(Debug, clap::Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct Args {
    #[command(subcommand)]
    pub command: Option<RecordCommand>,
    /// A scene file or a directory of them (Clutter-Bench JSON).
    #[arg(long, default_value = "fixtures/clutter-bench")]
    pub scenes: PathBuf,
    #[arg(long, value_enum, default_value_t = MethodArg::Full)]
    pub method: MethodArg,
    #[arg(long, value_enum, default_value_t = PlannerArg::Heuristic)]
    pub planner: PlannerArg,
    /// Base URL of an OpenAI-compatible server, for `--planner vlm`.
    #[arg(long)]
    pub vlm_url: Option<String>,
    /// Model name, for `--planner vlm`.
    #[arg(long)]
    pub model: Option<String>,
    /// Environment variable holding the API key (never recorded).
    #[arg(long, default_value = "OPENAI_API_KEY")]
    pub api_key_env: String,
    /// Ask the VLM for `response_format: json_object`.
    #[arg(long)]
    pub json_mode: bool,
    /// Ask the VLM for a streamed reply (`stream: true`, server-sent events);
    /// the deltas are put back together into the same recorded reply.
    #[arg(long)]
    pub stream: bool,
    /// Extra trusted certificates (PEM) for an `https://` VLM endpoint with
    /// a private CA or a self-signed certificate. The platform's roots and
    /// the Mozilla roots are always trusted; `HTTPS_PROXY` / `NO_PROXY` are honoured.
    #[arg(long, value_name = "FILE")]
    pub ca_cert: Option<PathBuf>,
    /// Seconds allowed for one VLM request, body included.
    #[arg(long, default_value_t = 120.0, value_name = "SECONDS")]
    pub vlm_timeout: f64,
    /// An object counts as knocked out of the workspace when its centre
    /// leaves |x|, |y| <= this (metres), or `table` for the table's edge
    /// (0.6 m: only objects that leave the table count). Recorded in the
    /// header with every simulation parameter; replays use it.
    #[arg(long, value_name = "METRES|table", default_value = "0.25", value_parser = crate::args::parse_knockout_bound)]
    pub knockout_bound: f32,
    /// For `--planner lookahead`: 1 scores the scene after each candidate,
    /// 2 follows each clearing move with a grasp and scores the result.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u8).range(1..=2))]
    pub lookahead_depth: u8,
    /// Replies for `--planner scripted`, one per line.
    #[arg(long)]
    pub script: Option<PathBuf>,
    /// Reply cache directory (content-addressed JSON files).
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// What to do on a cache miss.
    #[arg(long, value_enum, default_value_t = MissArg::Live)]
    pub miss_policy: MissArg,
    /// Corrupt this fraction of replies (malformed JSON, wrong side, unknown object).
    #[arg(long, default_value_t = 0.0)]
    pub fault_rate: f64,
    #[arg(long, default_value_t = 1)]
    pub fault_seed: u64,
    /// Episodes recorded in parallel (default: all cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Record at most this many scenes (in file order).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Run directory (default: runs/<timestamp>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Skip episodes already recorded and valid.
    #[arg(long)]
    pub resume: bool,
    /// When recordings are synced to the disk.
    #[arg(long, value_enum, default_value_t = DurabilityArg::Episode)]
    pub durability: DurabilityArg,
    /// Record only shard I of N (0-based) of the scenes, chosen by scene id
    /// (after --limit): `--shard 0/4` ... `--shard 3/4` together record every
    /// scene once (docs/SCALE.md).
    #[arg(long, value_name = "I/N")]
    pub shard: Option<cleartrace_schemas::Shard>,
    /// Render the prompts from this template (minijinja; docs/PROMPTS.md)
    /// instead of the paper's (`adaclear-v1`). Its name and SHA-256 go into
    /// every recorded step, and its text into the header, so that replays
    /// render the same prompts.
    #[arg(long, value_name = "FILE")]
    pub prompt: Option<PathBuf>,
}

impl Args {
    /// The planner these flags stand for.
    pub fn planner_spec(&self) -> PlannerSpec {
        PlannerSpec {
            choice: self.planner.into(),
            vlm_url: self.vlm_url.clone(),
            model: self.model.clone(),
            api_key_env: self.api_key_env.clone(),
            json_mode: self.json_mode,
            stream: self.stream,
            ca_cert: self.ca_cert.clone(),
            vlm_timeout_s: self.vlm_timeout,
            knockout_bound_m: self.knockout_bound,
            lookahead_depth: self.lookahead_depth,
            script: self.script.clone(),
            cache: self.cache.clone(),
            miss_policy: self.miss_policy.into(),
            fault_rate: self.fault_rate,
            fault_seed: self.fault_seed,
        }
    }
}

pub fn run(args: Args) -> Result<u8> {
    if let Some(RecordCommand::Ingest(a)) = args.command {
        return ingest::run(a);
    }
    let planner = args.planner_spec();
    planner.build()?; // check the configuration before reading the scenes
    let prompt = crate::args::prompt_template(args.prompt.as_deref())?;
    let scenes = cleartrace_api::batch::read_scenes(&args.scenes)?;
    let out = args.out.clone().unwrap_or_else(|| {
        PathBuf::from("runs").join(cleartrace_api::date::unix_now_s().to_string())
    });
    crate::show::record_with_progress(&RecordRun {
        scenes,
        scenes_source: args.scenes.display().to_string(),
        method: args.method.into(),
        planner,
        prompt,
        out,
        jobs: cleartrace_record::parallel::jobs_or_all_cores(args.jobs),
        resume: args.resume,
        durability: args.durability.into(),
        knockout_bound_m: args.knockout_bound,
        limit: args.limit,
        shard: args.shard,
    })
}
