//! `cleartrace analyze export | report | diff`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use cleartrace_analyze::dataset::{self, DatasetManifest, ExportOptions, RunInput};
use cleartrace_analyze::diff::Diff;
use cleartrace_analyze::query::Dataset;
use cleartrace_analyze::render::{self, markdown_table, Format};
use cleartrace_analyze::report::Report;
use cleartrace_analyze::taxonomy::TaxonomyConfig;

use crate::cli::exit;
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
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum FormatArg {
    /// One CSV per table in REPORT/csv/.
    Csv,
    /// Every table as data in REPORT/report.json.
    Json,
}

#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// A dataset written by `analyze export`.
    pub dataset: PathBuf,
    /// Report directory (default: `report` beside the dataset).
    #[arg(short, long)]
    pub out: Option<PathBuf>,
    /// Also write the tables in these formats (report.md and report.html are always written).
    #[arg(long, value_enum, value_delimiter = ',')]
    pub format: Vec<FormatArg>,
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

/// Groups path arguments into runs: a directory is a run; files go to the
/// run of their parent directory.
pub fn runs_of(paths: &[PathBuf]) -> Result<Vec<RunInput>> {
    let mut runs: Vec<RunInput> = Vec::new();
    for p in paths {
        let meta = std::fs::metadata(p).with_context(|| format!("{}: cannot read", p.display()))?;
        let (root, files) = if meta.is_dir() {
            (
                p.clone(),
                crate::files::expand_mcap_paths(std::slice::from_ref(p))?,
            )
        } else {
            (
                p.parent().map(Path::to_path_buf).unwrap_or_default(),
                vec![p.clone()],
            )
        };
        // `./runs/x` and `runs/x/a.mcap` are the same run.
        let root = std::fs::canonicalize(&root).unwrap_or(root);
        let files: Vec<PathBuf> = files
            .into_iter()
            .map(|f| std::fs::canonicalize(&f).unwrap_or(f))
            .collect();
        let name = root
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "run".into());
        if let Some(r) = runs.iter_mut().find(|r| r.root == root) {
            r.files.extend(files);
        } else {
            runs.push(RunInput { name, root, files });
        }
    }
    for r in &mut runs {
        r.files.sort();
        r.files.dedup();
    }
    Ok(runs)
}

/// Exports runs into a dataset with a progress bar; prints one line.
pub fn export_runs(
    runs: &[RunInput],
    out: &Path,
    jobs: usize,
    taxonomy: TaxonomyConfig,
) -> Result<DatasetManifest> {
    let total: usize = runs.iter().map(|r| r.files.len()).sum();
    let progress = Progress::new("exporting", total as u64);
    let on_file = || progress.inc();
    let start = Instant::now();
    let manifest = dataset::export(
        runs,
        out,
        &ExportOptions {
            jobs,
            taxonomy,
            on_file: Some(&on_file),
        },
    )?;
    progress.finish();
    let secs = start.elapsed().as_secs_f64();
    let skipped: Vec<_> = manifest
        .runs
        .iter()
        .flat_map(|r| r.skipped.iter())
        .collect();
    println!(
        "{}: {} episodes, {} steps from {} run(s) in {:.1} s ({:.0} step rows/s)",
        out.display(),
        manifest.episodes(),
        manifest.steps(),
        manifest.runs.len(),
        secs,
        manifest.steps() as f64 / secs.max(1e-9)
    );
    let incomplete: u64 = manifest.runs.iter().map(|r| r.incomplete).sum();
    if incomplete > 0 {
        eprintln!("warning: {incomplete} episode(s) are incomplete (no outcome or a damaged file); their complete steps are included");
    }
    for s in &skipped {
        eprintln!("warning: skipped {}: {}", s.file.display(), s.reason);
    }
    Ok(manifest)
}

pub fn export(args: ExportArgs) -> Result<u8> {
    let taxonomy = match &args.taxonomy_config {
        Some(p) => TaxonomyConfig::load(p)?,
        None => TaxonomyConfig::default(),
    };
    let runs = runs_of(&args.runs)?;
    export_runs(
        &runs,
        &args.out,
        cleartrace_record::parallel::jobs_or_all_cores(args.jobs),
        taxonomy,
    )?;
    Ok(exit::OK)
}

/// Builds and writes a report; returns it with the path of report.html.
pub fn write_report(dataset: &Path, out: &Path, formats: &[Format]) -> Result<(Report, PathBuf)> {
    let ds = Dataset::open(dataset)?;
    let report = Report::build(&ds)?;
    let written = render::write_report(&report, out, formats)?;
    let html = written
        .iter()
        .find(|p| p.extension().is_some_and(|e| e == "html"))
        .cloned()
        .unwrap_or_else(|| out.join("report.html"));
    Ok((report, html))
}

pub fn report(args: ReportArgs) -> Result<u8> {
    let out = args.out.clone().unwrap_or_else(|| {
        args.dataset
            .parent()
            .unwrap_or(Path::new("."))
            .join("report")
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
    let (report, html) = write_report(&args.dataset, &out, &formats)?;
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
