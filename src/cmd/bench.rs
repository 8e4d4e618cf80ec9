use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use cleartrace_sim::bench::{self, Manifest, ManifestEntry, Protocol};
use cleartrace_sim::SimParams;

use cleartrace_api::batch::RecordRun;
use cleartrace_replay::planners::{PlannerChoice, PlannerSpec};

use crate::exit;
use crate::progress::Progress;
use cleartrace_record::parallel::map_all_cores as parallel_map;

#[derive(Debug, clap::Args)]
pub struct GenerateArgs {
    /// Output directory (one JSON file per scene and manifest.json).
    #[arg(long, default_value = "fixtures/clutter-bench")]
    pub out: PathBuf,
    /// Benchmark seed; every scene's seed is derived from it and the scene's cell.
    #[arg(long, default_value_t = 2026)]
    pub seed: u64,
    /// Scenes per (target, level) cell.
    #[arg(long, default_value_t = 10)]
    pub scenes_per_cell: u32,
}

pub fn generate(args: GenerateArgs) -> Result<u8> {
    let protocol = Protocol {
        scenes_per_cell: args.scenes_per_cell,
        ..Protocol::default()
    };
    let params = SimParams::default();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("{}: cannot create", args.out.display()))?;
    let cells = bench::cells(&protocol);
    let progress = Progress::new("generating scenes", cells.len() as u64);
    let results = parallel_map(&cells, |(target, level, index)| {
        let r = bench::generate_scene(target, *level, *index, args.seed, &protocol, &params);
        progress.inc();
        r
    });
    progress.finish();
    let mut entries = Vec::new();
    for ((target, level, index), r) in cells.iter().zip(results) {
        let (scene, attempts) = r?;
        let file = format!("{}.json", scene.scene_id);
        let text = serde_json::to_string_pretty(&scene)? + "\n";
        std::fs::write(args.out.join(&file), text)
            .with_context(|| format!("{}: cannot write", args.out.join(&file).display()))?;
        entries.push(ManifestEntry {
            file,
            scene_id: scene.scene_id.clone(),
            target: target.to_string(),
            level: *level,
            obstacles: scene.obstacles.len(),
            scene_index: *index,
            seed: scene.seed.unwrap_or_default(),
            attempts,
        });
    }
    let manifest = Manifest {
        benchmark: "clutter-bench".into(),
        seed: args.seed,
        protocol,
        physics: params.settings(),
        scenes: entries,
    };
    std::fs::write(
        args.out.join("manifest.json"),
        serde_json::to_string_pretty(&manifest)? + "\n",
    )?;
    let attempts: u32 = manifest.scenes.iter().map(|e| e.attempts).sum();
    println!(
        "wrote {} scenes and manifest.json to {} ({} samples drawn, {:.1} per accepted scene)",
        manifest.scenes.len(),
        args.out.display(),
        attempts,
        f64::from(attempts) / manifest.scenes.len().max(1) as f64
    );
    Ok(exit::OK)
}

#[derive(Debug, clap::Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub command: Option<BenchCommand>,
    /// Scene files or a directory of them.
    #[arg(long, default_value = "fixtures/clutter-bench")]
    pub scenes: PathBuf,
    /// Run at most this many scenes per method (in file order).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Methods to run, comma-separated (`--methods full,no-replan`) or the
    /// option repeated (default: all three).
    #[arg(long, value_enum, value_delimiter = ',', hide_default_value = true, default_values_t = [
        crate::args::MethodArg::Full,
        crate::args::MethodArg::NoReplan,
        crate::args::MethodArg::NoVlm,
    ])]
    pub methods: Vec<crate::args::MethodArg>,
    /// The planner of `full` and `no-replan` (`no-vlm` consults none):
    /// `heuristic` (fast) or `lookahead` (simulates its candidates; about
    /// ten times slower, docs/VALIDATION.md).
    #[arg(long, value_enum, default_value_t = BenchPlanner::Heuristic)]
    pub planner: BenchPlanner,
    /// An object counts as knocked out when its centre leaves |x|, |y| <=
    /// this (metres), or `table` for the table's edge (docs/VALIDATION.md).
    #[arg(long, value_name = "METRES|table", default_value = "0.25", value_parser = crate::args::parse_knockout_bound)]
    pub knockout_bound: f32,
    /// Episodes run in parallel (default: all cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Run directory (default: runs/<UTC timestamp>). The dataset and the
    /// report are written inside it.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Taxonomy thresholds for the export (JSON, see docs/TAXONOMY.md).
    #[arg(long)]
    pub taxonomy_config: Option<PathBuf>,
    /// Render the prompts from this template instead of the paper's
    /// (docs/PROMPTS.md); with the built-in planners the prompts are
    /// recorded but do not change their decisions.
    #[arg(long, value_name = "FILE")]
    pub prompt: Option<PathBuf>,
    /// Also search the decisive step of every failure of `full` (analyze
    /// counterfactual, with the heuristic carrying the branches on) and put
    /// the decisive-mistake tables in the report. Slow: tens of branches per
    /// failure.
    #[arg(long)]
    pub counterfactual: bool,
    /// Run only shard I of N (0-based) of the scenes, by scene id, every
    /// method on the same scenes; each shard's run directory holds a
    /// complete dataset and report of its own (docs/SCALE.md).
    #[arg(long, value_name = "I/N")]
    pub shard: Option<cleartrace_schemas::Shard>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchPlanner {
    /// The offline geometric planner.
    Heuristic,
    /// The planner that simulates every candidate in a model of the observed scene.
    Lookahead,
}

impl From<BenchPlanner> for PlannerChoice {
    fn from(p: BenchPlanner) -> Self {
        match p {
            BenchPlanner::Heuristic => PlannerChoice::Heuristic,
            BenchPlanner::Lookahead => PlannerChoice::Lookahead,
        }
    }
}

/// `cleartrace bench`: every method on the bundled scenes, then the
/// dataset and the report.
pub fn run(args: BenchArgs) -> Result<u8> {
    if let Some(BenchCommand::Generate(g)) = args.command {
        return generate(g);
    }
    if args.methods.is_empty() {
        bail!("--methods is empty");
    }
    let taxonomy = match &args.taxonomy_config {
        Some(p) => cleartrace_analyze::taxonomy::TaxonomyConfig::load(p)?,
        None => cleartrace_analyze::taxonomy::TaxonomyConfig::default(),
    };
    let out = args.out.clone().unwrap_or_else(|| {
        PathBuf::from("runs").join(cleartrace_api::date::utc_stamp(
            cleartrace_api::date::unix_now_s(),
        ))
    });
    if out.join("episodes").exists() || out.join("dataset").exists() {
        bail!(
            "{}: already holds a benchmark run; choose another --out",
            out.display()
        );
    }
    let start = std::time::Instant::now();
    // A built-in planner, no faults, no cache, each method on the same scenes.
    let mut planner = PlannerSpec::new(args.planner.into());
    planner.knockout_bound_m = args.knockout_bound;
    let prompt = crate::args::prompt_template(args.prompt.as_deref())?;
    let scenes = cleartrace_api::batch::read_scenes(&args.scenes)?;
    for &method in &args.methods {
        let m: cleartrace_schemas::Method = method.into();
        eprintln!("recording {} on {}", m.as_str(), args.scenes.display());
        let code = crate::show::record_with_progress(&RecordRun {
            scenes: scenes.clone(),
            scenes_source: args.scenes.display().to_string(),
            method: m,
            planner: planner.clone(),
            prompt: prompt.clone(),
            out: out.join("episodes").join(m.as_str()),
            jobs: cleartrace_record::parallel::jobs_or_all_cores(args.jobs),
            resume: false,
            durability: cleartrace_record::durable::Durability::Episode,
            knockout_bound_m: args.knockout_bound,
            limit: args.limit,
            shard: args.shard,
        })?;
        if code != exit::OK {
            eprintln!(
                "stopped: the episodes recorded so far are in {}",
                out.display()
            );
            return Ok(code);
        }
    }
    let run_name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "bench".into());
    // A shard with no scenes recorded nothing: its dataset and report are empty.
    let files = cleartrace_api::files::expand_mcap_paths_or_none(&[out.join("episodes")])?;
    let runs = vec![cleartrace_analyze::dataset::RunInput {
        name: run_name,
        root: out.join("episodes"),
        files,
    }];
    let jobs = cleartrace_record::parallel::jobs_or_all_cores(args.jobs);
    let dataset = out.join("dataset");
    crate::show::export_runs(&runs, &dataset, jobs, taxonomy)?;
    let full = out.join("episodes").join("full");
    let counterfactual = if args.counterfactual && full.is_dir() {
        eprintln!("searching the decisive steps of the failures of full");
        Some(crate::show::counterfactual(
            &[full],
            &out.join("counterfactual"),
            cleartrace_replay::branch::Continuation::Heuristic,
            None,
            None,
            args.jobs,
            10,
        )?)
    } else {
        None
    };
    let (report, html) = crate::show::write_report(
        &dataset,
        &out.join("report"),
        &[cleartrace_analyze::render::Format::Csv],
        None,
        cleartrace_analyze::pages::PagesOptions::default(),
        cleartrace_api::report::Additions {
            counterfactual,
            ..Default::default()
        },
    )?;
    print_table1(&report);
    crate::show::print_summary(&report);
    println!("episodes: {}", out.join("episodes").display());
    println!("dataset:  {}", dataset.display());
    println!("report:   {}", html.display());
    println!("total {:.0} s", start.elapsed().as_secs_f64());
    Ok(exit::OK)
}

/// Table I, compact: successes/episodes per (target, level, method).
fn print_table1(r: &cleartrace_analyze::report::Report) {
    let mut header = format!("{:<18}", "target");
    for l in &r.levels {
        for m in &r.methods {
            header.push_str(&format!(" {:>10}", format!("L{l} {}", short(m))));
        }
    }
    println!("\nTable I: successes/episodes (intervals in the report)\n{header}");
    for t in r.targets.iter().map(String::as_str).chain(["all"]) {
        let mut line = format!("{t:<18}");
        for &l in &r.levels {
            for m in &r.methods {
                let rate = if t == "all" {
                    r.level_rate(Some(l), m)
                } else {
                    r.cell(t, l, m)
                };
                line.push_str(&format!(
                    " {:>10}",
                    rate.map_or("-".to_string(), |x| format!("{}/{}", x.k, x.n))
                ));
            }
        }
        println!("{line}");
    }
}

fn short(method: &str) -> &str {
    match method {
        "no-replan" => "norepl",
        "no-vlm" => "novlm",
        m => m,
    }
}

#[derive(Debug, clap::Subcommand)]
pub enum BenchCommand {
    /// Generate the 210 Clutter-Bench scenes (7 targets x 3 levels x 10) by
    /// the paper's protocol, as JSON files and a manifest. The same seed gives
    /// byte-identical files.
    Generate(GenerateArgs),
}
