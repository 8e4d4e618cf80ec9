use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};
use clap::{Subcommand, ValueEnum};
use cleartrace_record::durable::{self, DirLock, Durability};
use cleartrace_replay::engine::{run_episode, EngineConfig};
use cleartrace_replay::heuristic::Heuristic;
use cleartrace_replay::lookahead::{Lookahead, LookaheadParams};
use cleartrace_replay::source::{Cache, FaultInjection, MissPolicy, Planner, Scripted};
use cleartrace_replay::vlm::{VlmClient, VlmConfig};
use cleartrace_schemas::{Method, SceneConfig};
use cleartrace_sim::bench::read_scene;
use serde::Serialize;

use crate::exit;
use crate::progress::Progress;
use cleartrace_record::parallel::map_all_cores as parallel_map;

#[derive(Debug, Subcommand)]
pub enum RecordCommand {
    /// Convert a JSON Lines episode log (real robot, other simulators) into a recording.
    Ingest(crate::cmd::ingest::Args),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MethodArg {
    /// Closed loop with feedback, up to 5 replans.
    Full,
    /// One plan up front, no feedback.
    NoReplan,
    /// Grasp directly, no clearing.
    NoVlm,
}

impl From<MethodArg> for Method {
    fn from(m: MethodArg) -> Method {
        match m {
            MethodArg::Full => Method::Full,
            MethodArg::NoReplan => Method::NoReplan,
            MethodArg::NoVlm => Method::NoVlm,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PlannerArg {
    /// The offline geometric planner (no network).
    Heuristic,
    /// Simulates every candidate action in a model of the observed scene and
    /// takes the best (no network; slow by design, docs/VALIDATION.md).
    Lookahead,
    /// An OpenAI-compatible endpoint (`--vlm-url`, `--model`).
    Vlm,
    /// A fixed list of replies (`--script`).
    Scripted,
}

/// `--durability`: when recordings are synced to the disk (docs/FORMAT.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DurabilityArg {
    /// fsync each step's chunk: a power loss loses at most the step in progress.
    Step,
    /// fsync each episode file once, when it is finished.
    Episode,
    /// Never fsync (a killed process still loses nothing; a power loss may).
    None,
}

impl From<DurabilityArg> for Durability {
    fn from(d: DurabilityArg) -> Durability {
        match d {
            DurabilityArg::Step => Durability::Step,
            DurabilityArg::Episode => Durability::Episode,
            DurabilityArg::None => Durability::None,
        }
    }
}

/// Largest `--script` file read, in bytes.
pub const SCRIPT_MAX_BYTES: u64 = 16 << 20;
/// Largest reply-cache entry read, in bytes.
pub const CACHE_ENTRY_MAX_BYTES: u64 = 16 << 20;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MissArg {
    Fail,
    Live,
    Sequential,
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
    #[arg(long, value_name = "METRES|table", default_value = "0.25", value_parser = parse_knockout_bound)]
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

/// The template of `--prompt`, or the built-in one.
pub fn prompt_template(
    path: Option<&std::path::Path>,
) -> Result<std::sync::Arc<cleartrace_replay::prompt::PromptTemplate>> {
    Ok(match path {
        Some(p) => std::sync::Arc::new(cleartrace_replay::prompt::PromptTemplate::from_file(p)?),
        None => cleartrace_replay::prompt::PromptTemplate::builtin(),
    })
}

impl Args {
    /// Every option at its default, with `planner`: the start of a planner
    /// configuration built outside `record` (`replay --replan`).
    pub fn builtin(planner: PlannerArg) -> Args {
        Args {
            command: None,
            scenes: "fixtures/clutter-bench".into(),
            method: MethodArg::Full,
            planner,
            knockout_bound: 0.25,
            lookahead_depth: 2,
            vlm_url: None,
            model: None,
            api_key_env: "OPENAI_API_KEY".into(),
            json_mode: false,
            stream: false,
            ca_cert: None,
            vlm_timeout: 120.0,
            script: None,
            cache: None,
            miss_policy: MissArg::Live,
            fault_rate: 0.0,
            fault_seed: 1,
            jobs: None,
            limit: None,
            out: None,
            resume: false,
            durability: DurabilityArg::Episode,
            shard: None,
            prompt: None,
        }
    }

    /// A built-in planner, no faults, no cache: what `cleartrace bench`
    /// runs for one method of `bench`, into `out`.
    pub fn for_bench(
        bench: &crate::cmd::bench::BenchArgs,
        method: MethodArg,
        out: PathBuf,
    ) -> Args {
        let crate::cmd::bench::BenchArgs {
            scenes,
            limit,
            jobs,
            shard,
            knockout_bound,
            prompt,
            ..
        } = bench;
        let (planner, knockout_bound) = (bench.planner.into(), *knockout_bound);
        let (jobs, limit, shard) = (*jobs, *limit, *shard);
        Args {
            command: None,
            scenes: scenes.clone(),
            method,
            planner,
            knockout_bound,
            lookahead_depth: 2,
            vlm_url: None,
            model: None,
            api_key_env: "OPENAI_API_KEY".into(),
            json_mode: false,
            stream: false,
            ca_cert: None,
            vlm_timeout: 120.0,
            script: None,
            cache: None,
            miss_policy: MissArg::Live,
            fault_rate: 0.0,
            fault_seed: 1,
            jobs,
            limit,
            out: Some(out),
            resume: false,
            durability: DurabilityArg::Episode,
            shard,
            prompt: prompt.clone(),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
struct ManifestEpisode {
    file: String,
    episode_id: String,
    scene_id: String,
    target: String,
    level: u8,
    success: bool,
    termination: cleartrace_schemas::Termination,
    steps: u32,
    replans: u32,
    wall_time_s: f64,
    /// Engine overhead per step (camera, PNG, prompt, parsing, recording), without physics and planner.
    #[serde(skip_serializing_if = "Option::is_none")]
    overhead_per_step_s: Option<f64>,
    /// Of it, the observation (camera, PNG encoding) per step.
    #[serde(skip_serializing_if = "Option::is_none")]
    observe_per_step_s: Option<f64>,
    /// Of it, the recorder on the loop's thread (file creation, checking and
    /// queueing steps; the encoding runs on the writer thread) per step.
    #[serde(skip_serializing_if = "Option::is_none")]
    record_per_step_s: Option<f64>,
}

#[derive(Debug, Serialize)]
struct Manifest<'a> {
    run: String,
    software: cleartrace_schemas::SoftwareInfo,
    method: Method,
    planner: String,
    model: Option<&'a str>,
    scenes: String,
    fault_rate: f64,
    episodes: &'a [ManifestEpisode],
    interrupted: bool,
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

pub fn make_planner(a: &Args) -> Result<Box<dyn Planner>> {
    let base: Box<dyn Planner> = match a.planner {
        PlannerArg::Heuristic => Box::new(Heuristic::new()),
        PlannerArg::Lookahead => {
            let mut l = Lookahead::with_params(LookaheadParams {
                depth: a.lookahead_depth,
                ..LookaheadParams::default()
            });
            // The model judges knock-outs as the episode does.
            l.sim.table_region_half_m = a.knockout_bound;
            Box::new(l)
        }
        PlannerArg::Scripted => {
            let path = a
                .script
                .as_ref()
                .context("--planner scripted needs --script FILE")?;
            Box::new(read_script(path)?)
        }
        PlannerArg::Vlm => {
            let url = a
                .vlm_url
                .as_deref()
                .context("--planner vlm needs --vlm-url URL")?;
            let model = a
                .model
                .as_deref()
                .context("--planner vlm needs --model NAME")?;
            let mut c = VlmConfig::new(url, model);
            c.api_key_env = a.api_key_env.clone();
            c.json_mode = a.json_mode;
            c.stream = a.stream;
            c.ca_cert = a.ca_cert.clone();
            if !(a.vlm_timeout.is_finite() && a.vlm_timeout > 0.0 && a.vlm_timeout <= 86_400.0) {
                anyhow::bail!("--vlm-timeout must be between 0 and 86400 seconds");
            }
            c.timeout = std::time::Duration::from_secs_f64(a.vlm_timeout);
            Box::new(VlmClient::new(c)?)
        }
    };
    let base: Box<dyn Planner> = match &a.cache {
        Some(dir) => {
            check_cache_dir(dir)?;
            let policy = match a.miss_policy {
                MissArg::Fail => MissPolicy::Fail,
                MissArg::Live => MissPolicy::Live,
                MissArg::Sequential => MissPolicy::Sequential,
            };
            let request = base.request();
            Box::new(
                Cache::new(policy, Some(base), request)
                    .with_dir(dir)
                    .map_err(anyhow::Error::msg)?,
            )
        }
        None => base,
    };
    Ok(if a.fault_rate > 0.0 {
        Box::new(FaultInjection::new(base, a.fault_rate, a.fault_seed))
    } else {
        base
    })
}

/// `--knockout-bound`: metres, or `table` for the table's edge.
pub fn parse_knockout_bound(s: &str) -> std::result::Result<f32, String> {
    if s == "table" {
        return Ok(cleartrace_sim::TABLE_HALF_M[0]);
    }
    match s.parse::<f32>() {
        Ok(v) if (0.05..=2.0).contains(&v) => Ok(v),
        _ => Err(format!(
            "{s:?}: expected metres between 0.05 and 2, or `table`"
        )),
    }
}

/// One reply per non-blank line (a JSON string, or the raw line); at least one.
fn read_script(path: &Path) -> Result<Scripted> {
    let text = durable::read_bounded_text(path, SCRIPT_MAX_BYTES, "script")?;
    let replies: Vec<String> = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str::<String>(l).unwrap_or_else(|_| l.to_string()))
        .collect();
    if replies.is_empty() {
        bail!(
            "{}: the script is empty; give one reply per line",
            path.display()
        );
    }
    Ok(Scripted::new(replies))
}

/// A cache is a directory of small JSON files; say so before the cache reads it.
fn check_cache_dir(dir: &Path) -> Result<()> {
    match std::fs::metadata(dir) {
        Ok(m) if !m.is_dir() => bail!(
            "{}: --cache is a file; it must be a directory of cached replies (or not exist yet)",
            dir.display()
        ),
        Ok(_) => {
            for e in std::fs::read_dir(dir)
                .with_context(|| format!("{}: cannot list the cache", dir.display()))?
                .flatten()
            {
                let p = e.path();
                let len = e.metadata().map(|m| m.len()).unwrap_or(0);
                if p.extension().is_some_and(|x| x == "json") && len > CACHE_ENTRY_MAX_BYTES {
                    bail!(
                        "{}: cache entry is {len} bytes, over the {CACHE_ENTRY_MAX_BYTES} byte limit",
                        p.display()
                    );
                }
            }
            Ok(())
        }
        Err(_) => Ok(()),
    }
}

/// Scene ids name the episode files: each must be a plain file name, and
/// unique in the run.
fn check_scene_ids(files: &[PathBuf], scenes: &[SceneConfig]) -> Result<()> {
    let mut seen: std::collections::BTreeMap<&str, &Path> = Default::default();
    for (f, s) in files.iter().zip(scenes) {
        if let Err(why) = cleartrace_schemas::check_file_name(&s.scene_id) {
            bail!("{}: scene_id {why}", f.display());
        }
        if let Some(first) = seen.insert(&s.scene_id, f.as_path()) {
            bail!(
                "{}: scene_id {:?} is also the id of {}; scene ids must be unique in a run",
                f.display(),
                s.scene_id,
                first.display()
            );
        }
    }
    Ok(())
}

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

fn write_manifest(dir: &Path, m: &Manifest<'_>, durability: Durability) -> Result<()> {
    let text = serde_json::to_string_pretty(m)? + "\n";
    durable::write_atomic(&dir.join("manifest.json"), text.as_bytes(), durability)?;
    Ok(())
}

pub fn run(args: Args) -> Result<u8> {
    if let Some(RecordCommand::Ingest(a)) = args.command {
        return crate::cmd::ingest::run(a);
    }
    if !(0.0..=1.0).contains(&args.fault_rate) {
        bail!("--fault-rate {} is not in [0, 1]", args.fault_rate);
    }
    make_planner(&args)?; // check the configuration before any work
    let template = prompt_template(args.prompt.as_deref())?;
    let files = cleartrace_api::files::expand_json_paths(&args.scenes)?;
    let mut scenes: Vec<SceneConfig> = files
        .iter()
        .map(|f| read_scene(f))
        .collect::<std::result::Result<_, _>>()?;
    check_scene_ids(&files, &scenes)?;
    if let Some(n) = args.limit {
        scenes.truncate(n);
    }
    if scenes.is_empty() {
        bail!("{}: no scenes", args.scenes.display());
    }
    if let Some(shard) = args.shard {
        let all = scenes.len();
        scenes.retain(|s| shard.contains(&s.scene_id));
        // One of many shards of an array job may get nothing: that is not
        // a failure of the job, and the run it leaves is empty but valid.
        if scenes.is_empty() {
            eprintln!("shard {shard}: 0 of {all} scenes; nothing to record, the run will be empty");
        } else {
            eprintln!("shard {shard}: {} of {all} scenes", scenes.len());
        }
    }
    let durability: Durability = args.durability.into();
    let method: Method = args.method.into();
    let run_dir = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/{}", now_ns() / 1_000_000_000)));
    std::fs::create_dir_all(&run_dir)
        .with_context(|| format!("{}: cannot create", run_dir.display()))?;
    // One process per run directory: two would interleave their writes.
    let _lock = DirLock::acquire(&run_dir)?;
    durable::remove_partials(&run_dir)?;
    let run_name = run_dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
    let _ = ctrlc::set_handler(|| {
        if INTERRUPTED.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!("\ninterrupted: finishing the episodes in flight (Ctrl-C again to stop at once)");
    });

    let jobs = cleartrace_record::parallel::jobs_or_all_cores(args.jobs);
    let done: Mutex<Vec<ManifestEpisode>> = Mutex::new(Vec::new());
    let planner_name = format!("{:?}", args.planner).to_lowercase();
    let manifest_of = |eps: &[ManifestEpisode], interrupted: bool| -> Result<()> {
        let mut sorted = eps.to_vec();
        sorted.sort_by(|a, b| a.file.cmp(&b.file));
        write_manifest(
            &run_dir,
            &Manifest {
                run: run_name.clone(),
                software: cleartrace_schemas::SoftwareInfo::default(),
                method,
                planner: planner_name.clone(),
                model: args.model.as_deref(),
                scenes: args.scenes.display().to_string(),
                fault_rate: args.fault_rate,
                episodes: &sorted,
                interrupted,
            },
            durability,
        )
    };
    let progress = Progress::new("recording", scenes.len() as u64);
    let chunks: Vec<Vec<&SceneConfig>> = {
        let mut c: Vec<Vec<&SceneConfig>> = (0..jobs).map(|_| Vec::new()).collect();
        for (i, s) in scenes.iter().enumerate() {
            c[i % jobs].push(s);
        }
        c
    };
    let results: Vec<Result<(u32, u32)>> = parallel_map(&chunks, |chunk| -> Result<(u32, u32)> {
        let mut planner = make_planner(&args)?;
        let (mut recorded, mut skipped) = (0, 0);
        for scene in chunk {
            if INTERRUPTED.load(Ordering::SeqCst) {
                break;
            }
            let file = format!("{}-{}.mcap", scene.scene_id, method.as_str());
            let path = run_dir.join(&file);
            let entry = if args.resume
                && path.exists()
                && cleartrace_record::validate_file(&path).is_valid()
            {
                skipped += 1;
                let idx = cleartrace_record::read_index(&path)?;
                let o = idx.index.outcome.context("valid file without outcome")?;
                ManifestEpisode {
                    file,
                    episode_id: idx.index.header.episode_id,
                    scene_id: scene.scene_id.clone(),
                    target: scene.target.name.clone(),
                    level: scene.level,
                    success: o.succeeded(),
                    termination: o.termination,
                    steps: o.steps,
                    replans: o.replans,
                    wall_time_s: o.wall_time_s,
                    overhead_per_step_s: None,
                    observe_per_step_s: None,
                    record_per_step_s: None,
                }
            } else {
                let mut cfg = EngineConfig::new(
                    method,
                    format!("{run_name}/{}-{}", scene.scene_id, method.as_str()),
                );
                cfg.created_unix_ns = now_ns();
                cfg.seed = scene.seed.unwrap_or(0);
                cfg.durability = durability;
                cfg.sim.table_region_half_m = args.knockout_bound;
                cfg.prompt = template.clone();
                let r = run_episode(scene, planner.as_mut(), &cfg, &path)
                    .with_context(|| format!("episode {}", scene.scene_id))?;
                recorded += 1;
                ManifestEpisode {
                    file,
                    episode_id: cfg.episode_id,
                    scene_id: scene.scene_id.clone(),
                    target: scene.target.name.clone(),
                    level: scene.level,
                    success: r.outcome.succeeded(),
                    termination: r.outcome.termination,
                    steps: r.outcome.steps,
                    replans: r.outcome.replans,
                    wall_time_s: r.outcome.wall_time_s,
                    overhead_per_step_s: Some(r.overhead_per_step_s()),
                    observe_per_step_s: Some(r.observe_per_step_s()),
                    record_per_step_s: Some(r.record_per_step_s()),
                }
            };
            if let Ok(mut d) = done.lock() {
                d.push(entry);
                manifest_of(&d, false)?;
            }
            progress.inc();
        }
        Ok((recorded, skipped))
    });
    progress.finish();
    let (mut recorded, mut skipped) = (0, 0);
    for r in results {
        let (a, b) = r?;
        recorded += a;
        skipped += b;
    }
    let eps = done.into_inner().unwrap_or_default();
    let interrupted = INTERRUPTED.load(Ordering::SeqCst);
    manifest_of(&eps, interrupted)?;
    let ok = eps.iter().filter(|e| e.success).count();
    let rate = match eps.len() {
        0 => "no rate".to_string(),
        n => format!("{:.2}", ok as f64 / n as f64),
    };
    println!(
        "{}: {} episodes ({} recorded, {} already there), {} succeeded ({rate}); manifest {}",
        run_dir.display(),
        eps.len(),
        recorded,
        skipped,
        ok,
        run_dir.join("manifest.json").display()
    );
    for level in 1..=3u8 {
        let cell: Vec<_> = eps.iter().filter(|e| e.level == level).collect();
        if !cell.is_empty() {
            let k = cell.iter().filter(|e| e.success).count() as u32;
            let (lo, hi) = cleartrace_replay::replay::wilson(k, cell.len() as u32);
            println!(
                "  level {level}: {k}/{} = {:.2} [{lo:.2}, {hi:.2}]",
                cell.len(),
                f64::from(k) / cell.len() as f64
            );
        }
    }
    let median = |f: fn(&ManifestEpisode) -> Option<f64>| {
        let mut v: Vec<f64> = eps.iter().filter_map(f).collect();
        v.sort_by(f64::total_cmp);
        (!v.is_empty()).then(|| (v[v.len() / 2] * 1e3, v[v.len() - 1] * 1e3))
    };
    if let Some((med, max)) = median(|e| e.overhead_per_step_s) {
        let (obs, _) = median(|e| e.observe_per_step_s).unwrap_or_default();
        let (rec, _) = median(|e| e.record_per_step_s).unwrap_or_default();
        println!(
            "  engine overhead per step (no physics, no planner): median {med:.2} ms, max {max:.2} ms; \
             of it, medians: camera and PNG {obs:.2} ms, recording on the loop {rec:.3} ms"
        );
    }
    if interrupted {
        eprintln!(
            "interrupted: {} of {} scenes recorded; rerun with --resume to finish",
            eps.len(),
            scenes.len()
        );
        return Ok(exit::FAILURE);
    }
    Ok(exit::OK)
}
