//! `cleartrace analyze export | report | diff`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use cleartrace_analyze::diff::Diff;
use cleartrace_analyze::pages::{PagesOptions, Selection};
use cleartrace_analyze::query::Dataset;
use cleartrace_analyze::render::{markdown_table, Format};
use cleartrace_analyze::taxonomy::TaxonomyConfig;

use crate::exit;

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// Run directories (searched recursively for .mcap files) or episode
    /// files. Each directory is one run, named after it; files are grouped
    /// into runs by their directory.
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// Dataset directory to write. An existing dataset there is replaced
    /// once the new one is complete; any other non-empty directory is refused.
    #[arg(short, long)]
    pub out: PathBuf,
    /// Files read in parallel (default: all cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Taxonomy thresholds (JSON; any subset of the keys in docs/TAXONOMY.md).
    #[arg(long)]
    pub taxonomy_config: Option<PathBuf>,
    /// Add the runs to the existing dataset at --out as new partitions,
    /// without rewriting the runs already there. Atomic: a killed append
    /// leaves the dataset as it was. A run name already in the dataset is
    /// refused.
    #[arg(long)]
    pub append: bool,
    /// Name of the run (the `run` partition) instead of its directory's
    /// name; only with one run.
    #[arg(long)]
    pub run_name: Option<String>,
    /// Export only shard I of N (0-based) of the files, chosen by their path
    /// in the run: each shard's dataset is complete on its own, and
    /// `--append` gathers them into one (docs/SCALE.md).
    #[arg(long, value_name = "I/N")]
    pub shard: Option<cleartrace_schemas::Shard>,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum FormatArg {
    /// One CSV per table in REPORT/csv/.
    Csv,
    /// Every table as data in REPORT/report.json.
    Json,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum EpisodesArg {
    /// A page for every episode.
    All,
    /// A page for every failed episode (and the examples).
    Failed,
    /// Pages for the report's examples only.
    Examples,
}

#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// A dataset written by `analyze export`, or run directories and episode
    /// files (exported to a temporary dataset first).
    #[arg(required = true)]
    pub dataset: Vec<PathBuf>,
    /// Report directory (default: `report` beside the dataset, or in the
    /// current directory for runs).
    #[arg(short, long)]
    pub out: Option<PathBuf>,
    /// Also write the tables in these formats (report.md and report.html are always written).
    #[arg(long, value_enum, value_delimiter = ',')]
    pub format: Vec<FormatArg>,
    /// Which episodes get a page in REPORT/episodes/ (default: all up to 200
    /// episodes, the examples above).
    #[arg(long, value_enum)]
    pub episodes: Option<EpisodesArg>,
    /// Example episodes shown per root cause and per step-error label.
    #[arg(long, default_value_t = 3)]
    pub examples: usize,
    /// Seed of the choice of examples.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Add the decisive-mistake tables of `analyze counterfactual` (its
    /// counterfactual.json).
    #[arg(long, value_name = "FILE")]
    pub counterfactual: Option<PathBuf>,
    /// Add the re-planning tables of `replay --replan` (its replan.json;
    /// read from the run directory given when it holds one).
    #[arg(long, value_name = "FILE")]
    pub replan: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
pub struct CounterfactualArgs {
    /// A run directory or episode files; its failed episodes are branched.
    #[arg(required = true)]
    pub run: Vec<PathBuf>,
    /// Output directory: counterfactual.json, .csv, .md and branches/.
    #[arg(short, long)]
    pub out: PathBuf,
    /// The planner that carries each branch to its end.
    #[arg(long, value_enum, default_value_t = crate::args::WhatIfPlanner::Heuristic)]
    pub planner: crate::args::WhatIfPlanner,
    /// At most this many alternatives per step (default: all 18).
    #[arg(long, value_name = "N")]
    pub candidates: Option<usize>,
    /// Only the failures of this method.
    #[arg(long, value_enum)]
    pub method: Option<crate::args::MethodArg>,
    /// Failed episodes branched in parallel (default: all cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Fragility: run each failure again this many times from scratch with
    /// its own planner (when it is --planner) under Gaussian noise of 2 mm
    /// on the initial poses; a failure that mostly succeeds under noise is a
    /// knife edge, not a mistake (0: off).
    #[arg(long, default_value_t = 10, value_name = "TRIALS")]
    pub fragility: u32,
}

#[derive(Debug, clap::Args)]
pub struct DiffArgs {
    /// The dataset to compare against.
    pub baseline: PathBuf,
    /// The dataset being evaluated.
    pub candidate: PathBuf,
    /// Significance level, after Holm correction across every comparison.
    #[arg(long, default_value_t = 0.05)]
    pub alpha: f64,
    /// Exit 1 when any comparison is a significant regression (for CI).
    #[arg(long)]
    pub fail_on_regression: bool,
    /// Show per-target cells without a significant change too.
    #[arg(long)]
    pub all: bool,
    /// Print the diff as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, clap::Args)]
pub struct AgreementArgs {
    /// The dataset whose root causes are checked (`bench --out B` writes `B/dataset`).
    pub dataset: PathBuf,
    /// The blind judgements (`fixtures/taxonomy/blind/labels.jsonl`).
    #[arg(long)]
    pub labels: PathBuf,
    /// The directory the labels' `episode` paths are relative to (`B/episodes`).
    #[arg(long)]
    pub episodes: PathBuf,
    /// List the held-out half's disagreements too. Rules fitted after
    /// reading them are no longer measured by that half.
    #[arg(long)]
    pub show_held_out: bool,
    /// Write the figure reports quote to this file, with the two commits.
    #[arg(long, requires_all = ["labels_commit", "rules_commit"])]
    pub out: Option<PathBuf>,
    /// The commit that added the labels.
    #[arg(long)]
    pub labels_commit: Option<String>,
    /// The commit of the rules measured.
    #[arg(long)]
    pub rules_commit: Option<String>,
}

pub fn agreement(args: AgreementArgs) -> Result<u8> {
    use cleartrace_analyze::agreement as ag;
    let labels = ag::read_labels(&args.labels)?;
    if labels.is_empty() {
        bail!("{}: no labels", args.labels.display());
    }
    // The recordings must be the ones judged; the oldest format among them
    // says which simulation the figure stands for.
    let checked = cleartrace_record::parallel::map_all_cores(&labels, |l| {
        let path = args.episodes.join(&l.episode);
        match cleartrace_record::read_episode(&path) {
            Ok(ep) => {
                let d = cleartrace_analyze::digest::digest(&ep, &l.episode);
                if cleartrace_schemas::sha256_hex(d.as_bytes()) == l.digest_sha256 {
                    Ok(ep.header.format_version)
                } else {
                    Err(format!(
                        "{}: differs from the recording judged",
                        path.display()
                    ))
                }
            }
            Err(e) => Err(format!("{}: {e}", path.display())),
        }
    });
    let recordings_format = checked.iter().flatten().min().copied();
    let differ: Vec<String> = checked.into_iter().filter_map(|r| r.err()).collect();
    if !differ.is_empty() {
        for d in differ.iter().take(10) {
            eprintln!("error: {d}");
        }
        eprintln!(
            "error: {} of {} labelled recordings are not the ones judged: the labels are for another simulation or run; draw and judge again (docs/TAXONOMY.md)",
            differ.len(),
            labels.len()
        );
        return Ok(exit::FAILURE);
    }
    let ds = Dataset::open(&args.dataset)?;
    let compared = ag::compare(&labels, &ds.episode_refs()?, &args.dataset)?;
    let tallies = ag::tally(&compared);
    let pct =
        |a: u32, n: u32| cleartrace_analyze::stats::Rate::new(u64::from(a), u64::from(n)).cell();
    for half in ag::HALVES {
        let Some((all, cells)) = tallies.get(half) else {
            continue;
        };
        println!(
            "{half}: {} episodes, {} failed; root cause agreed on failures {}, with detail {}; on all episodes {}",
            all.episodes,
            all.failures,
            pct(all.failures_root_cause_agreed, all.failures),
            pct(all.failures_detail_agreed, all.failures),
            pct(all.root_cause_agreed, all.episodes),
        );
        for ((m, l), t) in cells {
            println!(
                "  {m:<10} level {l}: {:>3} episodes, {:>3} failed, root cause {}, detail {}",
                t.episodes,
                t.failures,
                pct(t.failures_root_cause_agreed, t.failures),
                pct(t.failures_detail_agreed, t.failures)
            );
        }
    }
    for c in &compared {
        if c.detail_agrees() || (c.label.half == "held_out" && !args.show_held_out) {
            continue;
        }
        let show = |c: &Option<String>, d: &Option<String>| match (c, d) {
            (Some(c), Some(d)) => format!("{c}/{d}"),
            (Some(c), None) => c.clone(),
            (None, _) => "none".into(),
        };
        println!(
            "\n{} [{}]: judged {}, rules {}\n  {}",
            c.label.episode,
            c.label.half,
            show(&c.label.root_cause, &c.label.detail),
            show(&c.rules_cause, &c.rules_detail),
            c.label.judgement
        );
    }
    if let Some(out) = &args.out {
        let a = ag::BlindAgreement {
            taxonomy_version: ds.manifest.taxonomy_version,
            recordings_format: recordings_format.unwrap_or(cleartrace_schemas::FORMAT_VERSION),
            labels_commit: args.labels_commit.clone().unwrap_or_default(),
            rules_commit: args.rules_commit.clone().unwrap_or_default(),
            dev: tallies.get("dev").map(|t| t.0.clone()).unwrap_or_default(),
            held_out: tallies
                .get("held_out")
                .map(|t| t.0.clone())
                .unwrap_or_default(),
        };
        cleartrace_record::durable::write_atomic(
            out,
            format!("{}\n", serde_json::to_string_pretty(&a)?).as_bytes(),
            cleartrace_record::durable::Durability::None,
        )?;
        eprintln!("wrote {}", out.display());
    }
    Ok(exit::OK)
}

pub fn export(args: ExportArgs) -> Result<u8> {
    use cleartrace_api::Progress as _;
    let bars = crate::progress::Bars::default();
    let on_total = |n: u64| bars.start("exporting", n);
    let on_file = || bars.inc();
    let start = Instant::now();
    let manifest =
        cleartrace_api::export_dataset(&args.request(), Some(&on_total), Some(&on_file))?;
    bars.finish();
    crate::show::print_export(&manifest, &args.out, start.elapsed().as_secs_f64());
    Ok(exit::OK)
}

impl ExportArgs {
    /// The library call these flags stand for.
    pub fn request(&self) -> cleartrace_api::ExportRequest {
        cleartrace_api::ExportRequest {
            runs: self.runs.clone(),
            out: self.out.clone(),
            jobs: self.jobs,
            taxonomy_config: self.taxonomy_config.clone(),
            append: self.append,
            run_name: self.run_name.clone(),
            shard: self.shard,
        }
    }
}

pub fn report(args: ReportArgs) -> Result<u8> {
    // A dataset, or runs to export into a temporary one first.
    let is_dataset = args.dataset.len() == 1 && args.dataset[0].join("dataset.json").is_file();
    let temporary = if is_dataset {
        None
    } else {
        let not_either = |why: String| {
            anyhow::anyhow!(
                "{}: not a cleartrace dataset (no dataset.json), nor runs with episode files to export ({why})",
                args.dataset[0].display()
            )
        };
        let runs = cleartrace_api::runs_of(&args.dataset).map_err(|e| not_either(e.to_string()))?;
        if runs.iter().all(|r| r.files.is_empty()) {
            return Err(not_either("no .mcap files".into()));
        }
        let tmp = tempfile::tempdir().context("cannot create a temporary directory")?;
        let ds = tmp.path().join("dataset");
        crate::show::export_runs(
            &runs,
            &ds,
            cleartrace_record::parallel::jobs_or_all_cores(None),
            TaxonomyConfig::default(),
        )?;
        Some((tmp, ds))
    };
    let dataset = match &temporary {
        Some((_, ds)) => ds.clone(),
        None => args.dataset[0].clone(),
    };
    let out = args.out.clone().unwrap_or_else(|| {
        if temporary.is_some() {
            PathBuf::from("report")
        } else {
            dataset.parent().unwrap_or(Path::new(".")).join("report")
        }
    });
    let formats: Vec<Format> = args
        .format
        .iter()
        .map(|f| match f {
            FormatArg::Csv => Format::Csv,
            FormatArg::Json => Format::Json,
        })
        .collect();
    let start = Instant::now();
    let selection = args.episodes.map(|e| match e {
        EpisodesArg::All => Selection::All,
        EpisodesArg::Failed => Selection::Failed,
        EpisodesArg::Examples => Selection::Examples,
    });
    let pages = PagesOptions {
        per_group: args.examples,
        seed: args.seed,
        ..PagesOptions::default()
    };
    let counterfactual = args
        .counterfactual
        .as_deref()
        .map(cleartrace_analyze::counterfactual::Counterfactual::read)
        .transpose()?;
    // A `replay --replan` output directory says what the new planner changed.
    let replan = match &args.replan {
        Some(p) => Some(p.clone()),
        None => (args.dataset.len() == 1)
            .then(|| args.dataset[0].join("replan.json"))
            .filter(|p| p.is_file()),
    };
    let replan = replan
        .as_deref()
        .map(cleartrace_analyze::replan::Replanned::read)
        .transpose()?;
    let additions = cleartrace_api::report::Additions {
        counterfactual,
        replan,
    };
    let (report, html) =
        crate::show::write_report(&dataset, &out, &formats, selection, pages, additions)?;
    crate::show::print_summary(&report);
    println!(
        "report: {} and {} ({:.2} s)",
        out.join("report.md").display(),
        html.display(),
        start.elapsed().as_secs_f64()
    );
    if std::env::var_os("CLEARTRACE_PRINT_PEAK_MEMORY").is_some() {
        // For `perf analyze`: the high-water mark of this process alone.
        eprintln!("peak_memory_kb {}", peak_memory_kb().unwrap_or(0));
    }
    Ok(exit::OK)
}

pub fn diff(args: DiffArgs) -> Result<u8> {
    if !(args.alpha > 0.0 && args.alpha < 1.0) {
        bail!("--alpha {} is not in (0, 1)", args.alpha);
    }
    let (a, b) = (
        Dataset::open(&args.baseline)?,
        Dataset::open(&args.candidate)?,
    );
    let d = Diff::build(&a, &b, args.alpha)?;
    if d.rows.is_empty() {
        bail!(
            "{} and {} share no method: nothing to compare",
            args.baseline.display(),
            args.candidate.display()
        );
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&d)?);
    } else {
        print!("{}", d.text(args.all));
    }
    if args.fail_on_regression && d.regressions().next().is_some() {
        return Ok(exit::FAILURE);
    }
    Ok(exit::OK)
}

/// `VmHWM` of this process (Linux), in kB.
pub fn peak_memory_kb() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// `analyze counterfactual RUN -o OUT`.
pub fn counterfactual(args: CounterfactualArgs) -> Result<u8> {
    let c = crate::show::counterfactual(
        &args.run,
        &args.out,
        args.planner.into(),
        args.candidates,
        args.method.map(Into::into),
        args.jobs,
        args.fragility,
    )?;
    println!("{}", markdown_table(&c.decisive_view()));
    println!("{}", markdown_table(&c.by_cause_view()));
    println!(
        "{} of {} failures recoverable, {} branches in {:.0} s; written to {}",
        c.recoverable(),
        c.rows.len(),
        c.rows.iter().map(|r| r.branches).sum::<u32>(),
        c.wall_time_s,
        args.out.display()
    );
    Ok(exit::OK)
}
