use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::ValueEnum;
use cleartrace_replay::replay::{replay_file, ReplayMode, ReplayOptions, Verdict};

use crate::args::WhatIfPlanner;
use crate::progress::Progress;
use cleartrace_api::files::expand_mcap_paths;
use cleartrace_record::parallel::map as parallel_map_jobs;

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
    /// What-if: replay the scene under this method (with the heuristic planner).
    #[arg(long, value_enum)]
    pub method: Option<crate::args::MethodArg>,
    /// What-if: replay the scene with this planner instead of the recorded
    /// replies. With --branch: the planner that carries each branch to its
    /// end (default: heuristic).
    #[arg(long, value_enum)]
    pub planner: Option<crate::args::WhatIfPlanner>,
    /// Counterfactual branches (docs/COUNTERFACTUAL.md): replay up to step
    /// STEP exactly, replace its action by each alternative of the bounded
    /// action space, and carry every branch to its end with --planner; `all`
    /// branches at every step. Each branch is recorded in --out with lineage.
    #[arg(long, value_name = "STEP|all")]
    pub branch: Option<String>,
    /// With --branch: at most this many alternatives per step (in the
    /// lookahead planner's candidate order: grasp, pushes, pulls).
    #[arg(long, value_name = "N")]
    pub candidates: Option<usize>,
    /// What-if: Gaussian noise on the initial object poses, `poses:sigma=0.005` (metres).
    #[arg(long)]
    pub perturb: Option<String>,
    /// What-if trials per episode.
    #[arg(long, default_value_t = 1)]
    pub trials: u32,
    /// Seed of the what-if noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Lengths (positions, lifts) closer than this count as equal (metres).
    #[arg(long, default_value_t = 1e-6)]
    pub tolerance_m: f64,
    /// Angles (rotations, joint angles) closer than this count as equal (radians).
    #[arg(long, default_value_t = 1e-6)]
    pub tolerance_rad: f64,
    /// Replay only shard I of N (0-based) of the files, chosen by file name:
    /// the shards of a suite together replay every file once (docs/SCALE.md).
    #[arg(long, value_name = "I/N")]
    pub shard: Option<cleartrace_schemas::Shard>,
    /// Re-plan (docs/REPLAN.md): ask --planner at each recorded step with
    /// that step's recorded observation; while it chooses the recorded
    /// action nothing is simulated; at the first step it differs, replay
    /// up to it and let it carry the episode on (written to --out, with
    /// lineage). Prints kept, changed, fixed and broken per level with
    /// exact McNemar tests, and the cost against a full new run.
    #[arg(long)]
    pub replan: bool,
    /// With --replan: exit 1 when any recorded success is broken.
    #[arg(long, requires = "replan")]
    pub fail_on_regression: bool,
    /// Base URL of an OpenAI-compatible server, for `--planner vlm`.
    #[arg(long)]
    pub vlm_url: Option<String>,
    /// Model name, for `--planner vlm`.
    #[arg(long)]
    pub model: Option<String>,
    /// Environment variable holding the API key (never recorded).
    #[arg(long, default_value = "OPENAI_API_KEY")]
    pub api_key_env: String,
    /// Reply cache directory, for `--planner vlm`: a second run against it
    /// needs no server.
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// With --replan: render the prompts from this template (docs/PROMPTS.md).
    #[arg(long, value_name = "FILE", requires = "replan")]
    pub prompt: Option<PathBuf>,
}

fn parse_perturb(spec: &str) -> Result<f64> {
    let sigma = spec
        .strip_prefix("poses:sigma=")
        .and_then(|v| v.parse::<f64>().ok())
        .filter(|v| v.is_finite() && *v >= 0.0 && *v <= 0.1)
        .ok_or_else(|| {
            anyhow::anyhow!(
                "--perturb {spec:?}: expected poses:sigma=METRES with 0 <= METRES <= 0.1"
            )
        })?;
    Ok(sigma)
}

fn what_if(args: &Args, files: &[PathBuf]) -> Result<u8> {
    use cleartrace_replay::replay::{what_if, WhatIf};
    let sigma = args
        .perturb
        .as_deref()
        .map(parse_perturb)
        .transpose()?
        .unwrap_or(0.0);
    let out_dir = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs/what-if"));
    // `--mode actions` without a planner: the recorded actions, open loop
    // (the robustness of a recorded fix under --perturb).
    let recorded_actions = args.mode == ModeArg::Actions && args.planner.is_none();
    let w = WhatIf {
        method: args.method.map(Into::into),
        planner: args.planner.map(WhatIfPlanner::make),
        recorded_actions,
        planner_name: if recorded_actions {
            "recorded-actions".into()
        } else {
            args.planner
                .unwrap_or(WhatIfPlanner::Heuristic)
                .name()
                .into()
        },
        pose_sigma_m: sigma,
        trials: args.trials.max(1),
        seed: args.seed,
        out_dir: out_dir.clone(),
    };
    let mut reports = Vec::new();
    for f in files {
        let r = what_if(f, &w).map_err(|e| anyhow::anyhow!("{}: {e}", f.display()))?;
        if !args.json {
            let n = r.trials.len() as u32;
            println!(
                "{}: recorded {}; what-if {}/{n} = {:.2} [{:.2}, {:.2}] succeeded ({} trials in {})",
                f.display(),
                match r.recorded_success {
                    Some(true) => "success",
                    Some(false) => "failure",
                    None => "no outcome",
                },
                r.successes,
                f64::from(r.successes) / f64::from(n.max(1)),
                r.interval.0,
                r.interval.1,
                n,
                out_dir.display()
            );
        }
        reports.push(r);
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&reports)?);
    }
    Ok(0)
}

/// `replay EPISODE --branch STEP|all`.
fn branch(args: &Args, spec: &str, files: &[PathBuf]) -> Result<u8> {
    use cleartrace_replay::branch::{alternatives, branch_path, run_branch};
    if args.method.is_some() || args.perturb.is_some() || args.trials > 1 {
        anyhow::bail!("--branch does not combine with --method, --perturb or --trials");
    }
    let at: Option<u32> = match spec {
        "all" => None,
        s => Some(s.parse().map_err(|_| {
            anyhow::anyhow!("--branch {s:?}: expected a step number (from 0) or `all`")
        })?),
    };
    let continuation: cleartrace_replay::branch::Continuation =
        args.planner.unwrap_or(WhatIfPlanner::Heuristic).into();
    let out_dir = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs/branches"));
    std::fs::create_dir_all(&out_dir)?;
    let mut all = Vec::new();
    for f in files {
        let ep = cleartrace_record::read_episode(f)?;
        if let Some(m) = cleartrace_replay::replay::not_simulable(&ep.header) {
            anyhow::bail!("{}: {m}", f.display());
        }
        let n = ep.steps.len() as u32;
        let steps: Vec<u32> = match at {
            Some(k) if k >= n => anyhow::bail!(
                "{}: --branch {k}: the episode has {n} steps (0 to {})",
                f.display(),
                n.saturating_sub(1)
            ),
            Some(k) => vec![k],
            None => (0..n).collect(),
        };
        let work: Vec<(u32, Option<usize>, cleartrace_schemas::Action)> = steps
            .iter()
            .flat_map(|&k| {
                let recorded = ep.steps[k as usize].action.action.clone();
                // The recorded action itself comes first: the branch that must
                // reproduce the recording. The alternatives keep their numbers
                // in the candidate list, as `analyze counterfactual` numbers them.
                let alts = alternatives(recorded.as_ref(), args.candidates);
                recorded.map(|r| (k, None, r)).into_iter().chain(
                    alts.into_iter()
                        .enumerate()
                        .map(move |(i, a)| (k, Some(i), a)),
                )
            })
            .collect();
        let progress = Progress::new("branching", work.len() as u64);
        let jobs = cleartrace_record::parallel::jobs_or_all_cores(args.jobs);
        let results = parallel_map_jobs(&work, jobs, |(k, i, a)| {
            let r = run_branch(&ep, *k, a, continuation, &branch_path(&out_dir, f, *k, *i));
            progress.inc();
            r
        });
        progress.finish();
        let recorded_success = ep.outcome.as_ref().and_then(|o| o.success);
        if !args.json {
            println!(
                "{}: recorded {} in {n} steps; {} branch{} carried on by the {} planner, in {}",
                f.display(),
                match recorded_success {
                    Some(true) => "success",
                    Some(false) => "failure",
                    None => "no outcome",
                },
                work.len(),
                if work.len() == 1 { "" } else { "es" },
                continuation.as_str(),
                out_dir.display()
            );
            println!(
                "  step  replaced              by                    result                 steps"
            );
        }
        for r in results {
            let b = r.map_err(|e| anyhow::anyhow!("{}: {e}", f.display()))?;
            if !args.json {
                println!(
                    "  {:>4}  {:<20}  {:<20}  {:<21}  {:>5}",
                    b.step,
                    b.replaced
                        .as_ref()
                        .map(|a| a.display())
                        .unwrap_or_else(|| "(rejected)".into()),
                    if b.replaced.as_ref() == Some(&b.action) {
                        "(as recorded)".to_string()
                    } else {
                        b.action.display()
                    },
                    if b.success {
                        "success".to_string()
                    } else {
                        cleartrace_analyze::rows::serde_name(&b.termination)
                    },
                    b.steps
                );
            }
            all.push(b);
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&all)?);
    }
    Ok(0)
}

fn sim_to_real(args: &Args, f: &std::path::Path) -> Result<u8> {
    let dir = args.out.clone().unwrap_or_else(std::env::temp_dir);
    std::fs::create_dir_all(&dir)?;
    let out = cleartrace_api::sim_to_real_out(f, &dir);
    let gap = cleartrace_replay::replay::sim_to_real(f, &out)
        .map_err(|e| anyhow::anyhow!("{}: {e}", f.display()))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&gap)?);
    } else {
        println!(
            "{}: recorded outside the simulation; its actions re-run from the first observed poses",
            f.display()
        );
        println!(
            "  step  action                      real             sim              target gap"
        );
        for g in &gap {
            let show = |ok: bool, e: Option<cleartrace_schemas::ErrorCode>| {
                if ok {
                    "ok".to_string()
                } else {
                    e.map(|e| e.as_str().to_string())
                        .unwrap_or_else(|| "failed".into())
                }
            };
            println!(
                "  {:>4}  {:<26}  {:<15}  {:<15}  {}{}",
                g.step,
                g.action,
                show(g.real_success, g.real_error),
                show(g.sim_success, g.sim_error),
                g.target_gap_mm
                    .map(|m| format!("{m:.1} mm"))
                    .unwrap_or_else(|| "-".into()),
                if g.agree { "" } else { "  <- differs" }
            );
        }
        let agree = gap.iter().filter(|g| g.agree).count();
        println!("  {agree} of {} steps agree", gap.len());
    }
    Ok(if gap.iter().all(|g| g.agree) { 0 } else { 1 })
}

/// What a file is sharded by: its name, the same wherever the suite lives.
pub fn shard_key(f: &std::path::Path) -> String {
    f.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

pub fn run(args: Args) -> Result<u8> {
    // A shard may get nothing to do (the run of an empty shard holds no
    // file): that is not a failure of the job.
    let mut files = if args.shard.is_some() {
        cleartrace_api::files::expand_mcap_paths_or_none(&args.paths)?
    } else {
        expand_mcap_paths(&args.paths)?
    };
    if let Some(shard) = args.shard {
        let all = files.len();
        files.retain(|f| shard.contains(&shard_key(f)));
        if files.is_empty() {
            eprintln!("shard {shard}: 0 of {all} files; nothing to replay");
            if args.json {
                println!("[]");
            }
            return Ok(crate::exit::OK);
        }
        eprintln!("shard {shard}: {} of {all} files", files.len());
    }
    if args.replan {
        return replan(&args, &files);
    }
    if args.planner == Some(WhatIfPlanner::Vlm) {
        anyhow::bail!("--planner vlm re-plans recorded episodes: add --replan");
    }
    if let Some(spec) = &args.branch {
        return branch(&args, spec, &files);
    }
    if args.candidates.is_some() {
        anyhow::bail!("--candidates is for --branch");
    }
    if args.method.is_some() || args.planner.is_some() || args.perturb.is_some() || args.trials > 1
    {
        return what_if(&args, &files);
    }
    if files.len() == 1 && !args.check && cleartrace_api::is_sim_to_real(&files[0]) {
        return sim_to_real(&args, &files[0]);
    }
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
    let jobs = cleartrace_record::parallel::jobs_or_all_cores(args.jobs);
    let reports = parallel_map_jobs(&files, jobs, |f| {
        let out = args
            .out
            .as_ref()
            .map(|d| d.join(f.file_name().unwrap_or_default()));
        let opts = ReplayOptions {
            mode,
            pose_tolerance_m: args.tolerance_m,
            angle_tolerance_rad: args.tolerance_rad,
            out,
            ..ReplayOptions::default()
        };
        let r = replay_file(f, &opts);
        progress.inc();
        r
    });
    progress.finish();
    let worst = reports
        .iter()
        .map(|r| r.verdict.exit_code())
        .max()
        .unwrap_or(0);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&reports)?);
        return Ok(worst);
    }
    for r in &reports {
        let line = match &r.verdict {
            Verdict::Identical { steps } => format!(
                "identical  {} ({steps} steps, {:.0}x real time)",
                r.source.display(),
                r.real_time_factor
            ),
            Verdict::Diverged(d) => {
                let tick = d.tick.map(|t| format!(", tick {t}")).unwrap_or_default();
                let bodies: Vec<String> = d
                    .bodies
                    .iter()
                    .map(|(n, mm)| format!("{n} {mm:.3} mm"))
                    .collect();
                format!(
                    "DIVERGED   {} at step {}{tick} ({:?} stream, {}): {}{}",
                    r.source.display(),
                    d.step,
                    d.stream,
                    d.topic,
                    d.what,
                    if bodies.is_empty() {
                        String::new()
                    } else {
                        format!(" [{}]", bodies.join(", "))
                    }
                )
            }
            Verdict::Error { message } => format!("ERROR      {}: {message}", r.source.display()),
            Verdict::External { message } => {
                format!("EXTERNAL   {}: {message}", r.source.display())
            }
        };
        println!("{line}");
        if let (Some(note), false) = (&r.note, matches!(r.verdict, Verdict::Identical { .. })) {
            println!("           note: {note}");
        }
    }
    let same = reports
        .iter()
        .filter(|r| matches!(r.verdict, Verdict::Identical { .. }))
        .count();
    if args.check || reports.len() > 1 {
        println!(
            "{} episodes replayed in {:.1} s ({} mode): {} identical, {} diverged or failed",
            reports.len(),
            t.elapsed().as_secs_f64(),
            mode.as_str(),
            same,
            reports.len() - same
        );
    }
    Ok(worst)
}

/// `replay RUN --replan --planner P`.
fn replan(args: &Args, files: &[PathBuf]) -> Result<u8> {
    use cleartrace_replay::replan::{replan, Replan, Verdict};
    if args.method.is_some() || args.perturb.is_some() || args.trials > 1 || args.branch.is_some() {
        anyhow::bail!("--replan does not combine with --method, --perturb, --trials or --branch");
    }
    let which = args
        .planner
        .context("--replan needs --planner heuristic|lookahead|vlm")?;
    let mut spec = cleartrace_replay::planners::PlannerSpec::new(which.into());
    spec.vlm_url = args.vlm_url.clone();
    spec.model = args.model.clone();
    spec.api_key_env = args.api_key_env.clone();
    spec.cache = args.cache.clone();
    // Check the planner and the template before any work.
    spec.build()?;
    let prompt = crate::args::prompt_template(args.prompt.as_deref())?;
    let planner_name = match which {
        WhatIfPlanner::Vlm => format!("vlm model={}", args.model.as_deref().unwrap_or("")),
        p => p.name().to_string(),
    };
    let out_dir = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs/replan"));
    let r = Replan {
        planner: spec,
        planner_name: planner_name.clone(),
        prompt: prompt.clone(),
        out_dir: out_dir.clone(),
    };
    let progress = Progress::new("re-planning", files.len() as u64);
    let jobs = cleartrace_record::parallel::jobs_or_all_cores(args.jobs);
    let results = parallel_map_jobs(files, jobs, |f| {
        let out = replan(f, &r);
        progress.inc();
        out
    });
    progress.finish();
    let mut reports = Vec::new();
    for (f, res) in files.iter().zip(results) {
        reports.push(res.map_err(|e| anyhow::anyhow!("{}: {e}", f.display()))?);
    }
    std::fs::create_dir_all(&out_dir)?;
    let summary = serde_json::json!({
        "planner": planner_name,
        "prompt": prompt.version(),
        "episodes": reports,
    });
    std::fs::write(
        out_dir.join("replan.json"),
        serde_json::to_string_pretty(&summary)? + "\n",
    )?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print!("{}", replan_table(&summary)?);
        println!("episodes and replan.json in {}", out_dir.display());
    }
    let broken = reports.iter().any(|r| r.verdict == Verdict::Broken);
    Ok(if args.fail_on_regression && broken {
        crate::exit::FAILURE
    } else {
        crate::exit::OK
    })
}

/// The re-planning answer, as the report shows it: per episode that
/// changed, then per level; then the cost.
fn replan_table(summary: &serde_json::Value) -> Result<String> {
    use std::fmt::Write as _;
    let r: cleartrace_analyze::replan::Replanned = serde_json::from_value(summary.clone())?;
    let mut o = String::new();
    let _ = writeln!(
        o,
        "re-planned {} episodes with {}, prompt {}",
        r.episodes.len(),
        r.planner,
        r.prompt
    );
    let changed = r.changed_view();
    if !changed.rows.is_empty() {
        o.push('\n');
        o.push_str(&cleartrace_analyze::render::markdown_table(&changed));
    }
    let levels = r.levels_view();
    o.push('\n');
    o.push_str(&cleartrace_analyze::render::markdown_table(&levels));
    if let Some(few) = r.too_few_discordant() {
        let _ = writeln!(o, "{few}");
    }
    let calls: u64 = r.episodes.iter().map(|e| u64::from(e.planner_calls)).sum();
    let simulated: u64 = r
        .episodes
        .iter()
        .map(|e| u64::from(e.steps_simulated))
        .sum();
    let full: u64 = r.episodes.iter().map(|e| u64::from(e.steps_full_run)).sum();
    let _ = writeln!(
        o,
        "\ncost: {calls} planner calls; {simulated} steps simulated, where a full new run simulates {full} ({:.0}% saved)",
        if full > 0 { 100.0 * (1.0 - simulated as f64 / full as f64) } else { 0.0 }
    );
    Ok(o)
}
