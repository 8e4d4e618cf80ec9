//! `cleartrace analyze export | report | diff`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use cleartrace_analyze::dataset::{DatasetManifest, RunInput};
use cleartrace_analyze::diff::Diff;
use cleartrace_analyze::pages::{write_pages, PagesOptions, Selection};
use cleartrace_analyze::query::Dataset;
use cleartrace_analyze::render::{self, markdown_table, Format};
use cleartrace_analyze::report::Report;
use cleartrace_analyze::taxonomy::TaxonomyConfig;

use crate::exit;
use crate::progress::Progress;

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
    #[arg(long, value_enum, default_value_t = crate::cmd::replay::WhatIfPlanner::Heuristic)]
    pub planner: crate::cmd::replay::WhatIfPlanner,
    /// At most this many alternatives per step (default: all 18).
    #[arg(long, value_name = "N")]
    pub candidates: Option<usize>,
    /// Only the failures of this method.
    #[arg(long, value_enum)]
    pub method: Option<crate::cmd::record::MethodArg>,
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

/// Standard deviation of the pose noise of the fragility trials (m): the
/// pose estimator's jitter, far below any clearing stroke.
pub const FRAGILITY_SIGMA_M: f64 = 0.002;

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

/// Exports runs into a dataset with a progress bar; prints one line.
pub fn export_runs(
    runs: &[RunInput],
    out: &Path,
    jobs: usize,
    taxonomy: TaxonomyConfig,
) -> Result<DatasetManifest> {
    export_runs_with(runs, out, jobs, taxonomy, false)
}

/// [`export_runs`], or with `append` adding the runs to the dataset at `out`.
pub fn export_runs_with(
    runs: &[RunInput],
    out: &Path,
    jobs: usize,
    taxonomy: TaxonomyConfig,
    append: bool,
) -> Result<DatasetManifest> {
    let total: usize = runs.iter().map(|r| r.files.len()).sum();
    let progress = Progress::new("exporting", total as u64);
    let on_file = || progress.inc();
    let start = Instant::now();
    let manifest = cleartrace_api::export_runs(runs, out, jobs, taxonomy, append, Some(&on_file))?;
    progress.finish();
    print_export(&manifest, out, start.elapsed().as_secs_f64());
    Ok(manifest)
}

/// The line and the warnings an export prints.
fn print_export(manifest: &DatasetManifest, out: &Path, secs: f64) {
    println!(
        "{}: {} episodes, {} steps from {} run(s) in {:.1} s ({:.0} step rows/s)",
        out.display(),
        manifest.episodes(),
        manifest.steps(),
        manifest.runs.len(),
        secs,
        manifest.steps() as f64 / secs.max(1e-9)
    );
    for r in manifest.runs.iter().filter(|r| r.episodes == 0) {
        eprintln!(
            "warning: run {} holds no episode files; it is exported as an empty run",
            r.name
        );
    }
    let incomplete: u64 = manifest.runs.iter().map(|r| r.incomplete).sum();
    if incomplete > 0 {
        eprintln!("warning: {incomplete} episode(s) are incomplete (no outcome or a damaged file); their complete steps are included");
    }
    for s in manifest.runs.iter().flat_map(|r| r.skipped.iter()) {
        eprintln!("warning: skipped {}: {}", s.file.display(), s.reason);
    }
}

pub fn export(args: ExportArgs) -> Result<u8> {
    let progress = std::sync::Mutex::new(None::<Progress>);
    let on_total = |n: u64| {
        if let Ok(mut p) = progress.lock() {
            *p = Some(Progress::new("exporting", n));
        }
    };
    let on_file = || {
        if let Ok(p) = progress.lock() {
            if let Some(p) = p.as_ref() {
                p.inc();
            }
        }
    };
    let start = Instant::now();
    let manifest =
        cleartrace_api::export_dataset(&args.request(), Some(&on_total), Some(&on_file))?;
    if let Ok(mut p) = progress.lock() {
        if let Some(p) = p.take() {
            p.finish();
        }
    }
    print_export(&manifest, &args.out, start.elapsed().as_secs_f64());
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

/// Tables from outside the dataset that a report shows.
#[derive(Debug, Default)]
pub struct Additions {
    /// `analyze counterfactual`'s counterfactual.json.
    pub counterfactual: Option<cleartrace_analyze::counterfactual::Counterfactual>,
    /// `replay --replan`'s replan.json.
    pub replan: Option<cleartrace_analyze::replan::Replanned>,
}

/// Builds and writes a report with its episode pages; returns it with the
/// path of report.html. Without a selection, pages are written for the
/// default of the dataset's size.
pub fn write_report(
    dataset: &Path,
    out: &Path,
    formats: &[Format],
    selection: Option<Selection>,
    pages: PagesOptions,
    additions: Additions,
) -> Result<(Report, PathBuf)> {
    let ds = Dataset::open(dataset)?;
    let mut report = Report::build(&ds)?;
    report.counterfactual = additions.counterfactual;
    report.replan = additions.replan;
    report.provenance = provenance(&ds, &report)?;
    let pages = PagesOptions {
        selection: selection
            .unwrap_or_else(|| Selection::default_for(report.summary.episodes as usize)),
        ..pages
    };
    let extras = write_pages(
        &ds,
        out,
        &pages,
        Some(&cleartrace_replay::replay::frame_after_step),
    )?;
    let written = render::write_report_with(&report, out, formats, &extras)?;
    let html = written
        .iter()
        .find(|p| p.extension().is_some_and(|e| e == "html"))
        .cloned()
        .unwrap_or_else(|| out.join("report.html"));
    Ok((report, html))
}

/// Version, revision, command line, data and date of a report.
fn provenance(ds: &Dataset, report: &Report) -> Result<Vec<(String, String)>> {
    let outcomes = ds.outcomes()?;
    let scenes: std::collections::BTreeSet<&str> =
        outcomes.iter().map(|o| o.scene.as_str()).collect();
    let levels: Vec<String> = report.levels.iter().map(|l| l.to_string()).collect();
    let command: Vec<String> = std::env::args()
        .map(|a| {
            if a.contains(char::is_whitespace) {
                format!("'{a}'")
            } else {
                a
            }
        })
        .collect();
    Ok(vec![
        ("cleartrace version".into(), env!("CARGO_PKG_VERSION").into()),
        (
            "revision".into(),
            option_env!("CLEARTRACE_GIT_REV")
                .unwrap_or("not recorded in this build (set CLEARTRACE_GIT_REV when building)")
                .into(),
        ),
        ("command line".into(), command.join(" ")),
        (
            "runs".into(),
            ds.manifest
                .runs
                .iter()
                .map(|r| r.name.clone())
                .collect::<Vec<_>>()
                .join(", "),
        ),
        (
            "scenes".into(),
            format!(
                "{} scenes, levels {}, targets {}; each scene's seed is in its recordings' header (scene.seed)",
                scenes.len(),
                levels.join(", "),
                report.targets.join(", ")
            ),
        ),
        ("methods".into(), report.methods.join(", ")),
        ("planner".into(), report.planner_sentence()),
        (
            "taxonomy".into(),
            format!("version {} (thresholds in the last table)", report.taxonomy_version),
        ),
        ("date".into(), utc_now()),
    ])
}

/// The current time as `YYYY-MM-DD HH:MM UTC`.
fn utc_now() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs()) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let (y, m, d) = crate::date::civil_from_days(days);
    format!(
        "{y:04}-{m:02}-{d:02} {:02}:{:02} UTC",
        rem / 3600,
        rem % 3600 / 60
    )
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
        export_runs(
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
    let additions = Additions {
        counterfactual,
        replan,
    };
    let (report, html) = write_report(&dataset, &out, &formats, selection, pages, additions)?;
    print_summary(&report);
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

/// The success-by-level table and the comparisons, as printed after a report.
pub fn print_summary(report: &Report) {
    println!("\n{}", report.summary.episodes.to_string() + " episodes");
    print!("{}", markdown_table(&report.ablation_view()));
    if !report.comparisons.is_empty() {
        println!();
        let t = report.comparisons_view();
        // The compact form: level, candidate, change, discordant pairs, Holm p.
        for (row, c) in t.rows.iter().zip(&report.comparisons) {
            let disc = match (c.comparison.baseline_only, c.comparison.candidate_only) {
                (Some(b), Some(k)) => format!("discordant {b}/{k}"),
                _ => "unpaired".into(),
            };
            println!(
                "{:>4} {} vs {}: change {}, {}, p = {} (Holm {})",
                row[0], row[2], row[1], row[6], disc, row[9], row[10]
            );
        }
    }
    println!();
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
    let c = run_counterfactual(
        &args.run,
        &args.out,
        args.planner,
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

/// Searches the decisive step of every failed episode of `paths` and writes
/// OUT/counterfactual.{json,csv,md} and the successful branches.
pub fn run_counterfactual(
    paths: &[PathBuf],
    out: &Path,
    planner: crate::cmd::replay::WhatIfPlanner,
    candidates: Option<usize>,
    method: Option<cleartrace_schemas::Method>,
    jobs: Option<usize>,
    fragility_trials: u32,
) -> Result<cleartrace_analyze::counterfactual::Counterfactual> {
    use cleartrace_analyze::counterfactual::{Counterfactual, CounterfactualRow};
    use cleartrace_replay::branch::{alternatives, decisive_step, Continuation};
    let t = Instant::now();
    let files = cleartrace_api::files::expand_mcap_paths(paths)?;
    let root = match paths {
        [p] if p.is_dir() => p.clone(),
        _ => PathBuf::new(),
    };
    let branches = out.join("branches");
    std::fs::create_dir_all(&branches)
        .with_context(|| format!("{}: cannot create", branches.display()))?;
    let continuation: Continuation = planner.into();
    let jobs = cleartrace_record::parallel::jobs_or_all_cores(jobs);
    // The failures: complete, simulated, failed episodes (of one method if asked).
    let scan = Progress::new("reading", files.len() as u64);
    let failures: Vec<PathBuf> = cleartrace_record::parallel::map(&files, jobs, |f| {
        let r = cleartrace_record::read_index(f).ok().filter(|i| {
            let h = &i.index.header;
            i.index.outcome.as_ref().is_some_and(|o| o.failed())
                && cleartrace_replay::replay::not_simulable(h).is_none()
                && method.is_none_or(|m| h.method == m)
        });
        scan.inc();
        r.map(|_| f.clone())
    })
    .into_iter()
    .flatten()
    .collect();
    scan.finish();
    if failures.is_empty() {
        eprintln!("no failed simulated episodes in {}", paths[0].display());
    }
    let progress = Progress::new("branching failures", failures.len() as u64);
    let rows =
        cleartrace_record::parallel::map(&failures, jobs, |f| -> Result<CounterfactualRow> {
            let ep = cleartrace_record::read_episode(f)?;
            let rel = f
                .strip_prefix(&root)
                .unwrap_or(f)
                .to_string_lossy()
                .into_owned();
            let (row, _) =
                cleartrace_analyze::rows::episode_rows(&ep, &rel, &TaxonomyConfig::default());
            let d = decisive_step(&ep, continuation, candidates, &branches)
                .map_err(|e| anyhow::anyhow!("{}: {e}", f.display()))?;
            // Fragility: the same scene from scratch under pose noise, by
            // the recording's own planner (only a built-in planner can be
            // run again); the trial files go once counted.
            let same_planner = matches!(
                (ep.header.planner.kind, planner),
                (
                    cleartrace_schemas::PlannerKind::Heuristic,
                    crate::cmd::replay::WhatIfPlanner::Heuristic
                ) | (
                    cleartrace_schemas::PlannerKind::Lookahead,
                    crate::cmd::replay::WhatIfPlanner::Lookahead
                )
            );
            let fragility = if fragility_trials > 0 && same_planner {
                let dir = out.join("fragility").join(
                    f.file_stem()
                        .map(|s| s.to_string_lossy().into_owned())
                        .unwrap_or_default(),
                );
                let w = cleartrace_replay::replay::WhatIf {
                    method: None,
                    planner: Some(planner.make()),
                    recorded_actions: false,
                    planner_name: planner.name().into(),
                    pose_sigma_m: FRAGILITY_SIGMA_M,
                    trials: fragility_trials,
                    seed: 0,
                    out_dir: dir.clone(),
                };
                let r = cleartrace_replay::replay::what_if(f, &w)
                    .map_err(|e| anyhow::anyhow!("{}: fragility: {e}", f.display()))?;
                let _ = std::fs::remove_dir_all(&dir);
                Some(r.successes)
            } else {
                None
            };
            progress.inc();
            let b = d.branch.as_ref();
            Ok(CounterfactualRow {
                file: rel,
                episode_id: row.episode_id,
                method: row.method,
                // Simulated episodes: their scene names both.
                level: row.level.unwrap_or_default(),
                target: row.target.unwrap_or_default(),
                root_cause: row.root_cause,
                steps: ep.steps.len() as u32,
                decisive_step: d.step,
                recorded_action: b.and_then(|b| b.replaced.as_ref().map(|a| a.display())),
                alternative: b.map(|b| b.action.display()),
                alternative_kind: b.map(|b| b.action.kind().as_str().to_string()),
                saving: d
                    .saving
                    .iter()
                    .map(|s| cleartrace_analyze::counterfactual::SavingAlternative {
                        action: s.action.display(),
                        kind: s.action.kind().as_str().to_string(),
                        steps: s.steps,
                        branch_file: s
                            .path
                            .strip_prefix(out)
                            .ok()
                            .map(|p| p.to_string_lossy().into_owned()),
                    })
                    .collect(),
                tried_at_step: d.tried_at_step,
                noisy_successes: fragility,
                noisy_trials: fragility_trials,
                branches: d.branches,
                branch_file: b.and_then(|b| {
                    b.path
                        .strip_prefix(out)
                        .ok()
                        .map(|p| p.to_string_lossy().into_owned())
                }),
            })
        });
    progress.finish();
    let mut c = Counterfactual {
        run: root
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "run".into()),
        continuation: continuation.as_str().into(),
        alternatives_per_step: alternatives(None, candidates).len(),
        noise_sigma_m: FRAGILITY_SIGMA_M,
        rows: rows.into_iter().collect::<Result<Vec<_>>>()?,
        wall_time_s: 0.0,
    };
    c.rows.sort_by(|a, b| a.file.cmp(&b.file));
    c.wall_time_s = t.elapsed().as_secs_f64();
    let put = |name: &str, text: String| -> Result<()> {
        let p = out.join(name);
        std::fs::write(&p, text).with_context(|| format!("{}: cannot write", p.display()))
    };
    put(
        "counterfactual.json",
        serde_json::to_string_pretty(&c)? + "\n",
    )?;
    put("counterfactual.csv", c.csv())?;
    let mut md = String::from("# Decisive mistakes\n\n");
    for t in [c.decisive_view(), c.by_cause_view()] {
        md.push_str(&format!("## {}\n\n{}\n\n", t.title, t.note));
        md.push_str(&markdown_table(&t));
        md.push('\n');
    }
    put("counterfactual.md", md)?;
    let _ = std::fs::remove_dir(out.join("fragility"));
    Ok(c)
}
