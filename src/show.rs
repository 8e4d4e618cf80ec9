//! How the command line shows library work: progress bars while it runs,
//! the lines it prints when it is done. Several subcommands show the same
//! work (`record` and `bench` record runs; `analyze` and `bench` export and
//! report), so it is here rather than in any one of them.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::Result;
use cleartrace_analyze::dataset::{DatasetManifest, RunInput};
use cleartrace_analyze::render::markdown_table;
use cleartrace_analyze::report::Report;
use cleartrace_analyze::taxonomy::TaxonomyConfig;
use cleartrace_api::batch::{record_run, RecordRun, RunSummary};

use crate::exit;
use crate::progress::Progress;

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// Ctrl-C once: the episodes in flight finish and the run stops; twice:
/// stop at once.
pub fn stop_on_ctrl_c() -> &'static AtomicBool {
    let _ = ctrlc::set_handler(|| {
        if INTERRUPTED.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!("\ninterrupted: finishing the episodes in flight (Ctrl-C again to stop at once)");
    });
    &INTERRUPTED
}

/// Records `run` with a progress bar and Ctrl-C, then prints its summary;
/// exit 1 when it was interrupted.
pub fn record_with_progress(run: &RecordRun) -> Result<u8> {
    let selected = cleartrace_api::batch::select_scenes(run).len() as u64;
    let all = run.scenes.len().min(run.limit.unwrap_or(usize::MAX));
    if let (Some(shard), true) = (run.shard, all > 0) {
        // One of many shards of an array job may get nothing: that is not
        // a failure of the job, and the run it leaves is empty but valid.
        if selected == 0 {
            eprintln!("shard {shard}: 0 of {all} scenes; nothing to record, the run will be empty");
        } else {
            eprintln!("shard {shard}: {selected} of {all} scenes");
        }
    }
    let interrupt = stop_on_ctrl_c();
    let progress = Progress::new("recording", selected);
    let summary = record_run(run, interrupt, &|_| progress.inc())?;
    progress.finish();
    print_run(&summary);
    if summary.interrupted {
        eprintln!(
            "interrupted: {} of {} scenes recorded; rerun with --resume to finish",
            summary.episodes.len(),
            summary.scenes
        );
        return Ok(exit::FAILURE);
    }
    Ok(exit::OK)
}

/// The lines `record` prints after a run: its count and rate, each
/// level's rate with a Wilson interval, and the engine's overhead.
pub fn print_run(s: &RunSummary) {
    let eps = &s.episodes;
    let ok = eps.iter().filter(|e| e.success).count();
    let rate = match eps.len() {
        0 => "no rate".to_string(),
        n => format!("{:.2}", ok as f64 / n as f64),
    };
    println!(
        "{}: {} episodes ({} recorded, {} already there), {} succeeded ({rate}); manifest {}",
        s.out.display(),
        eps.len(),
        s.recorded,
        s.kept,
        ok,
        s.manifest().display()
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
    let median = |f: fn(&cleartrace_api::batch::ManifestEpisode) -> Option<f64>| {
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
pub fn print_export(manifest: &DatasetManifest, out: &Path, secs: f64) {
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

/// [`cleartrace_api::report::write_report`], its provenance quoting this
/// process's command line.
pub fn write_report(
    dataset: &Path,
    out: &Path,
    formats: &[cleartrace_analyze::render::Format],
    selection: Option<cleartrace_analyze::pages::Selection>,
    pages: cleartrace_analyze::pages::PagesOptions,
    additions: cleartrace_api::report::Additions,
) -> Result<(Report, std::path::PathBuf)> {
    let command = cleartrace_api::report::quoted_command_line(std::env::args());
    cleartrace_api::report::write_report(
        dataset, out, formats, selection, pages, additions, &command,
    )
}

/// [`cleartrace_api::counterfactual::run_counterfactual`] with progress bars.
pub fn counterfactual(
    paths: &[std::path::PathBuf],
    out: &Path,
    continuation: cleartrace_replay::branch::Continuation,
    candidates: Option<usize>,
    method: Option<cleartrace_schemas::Method>,
    jobs: Option<usize>,
    fragility_trials: u32,
) -> Result<cleartrace_analyze::counterfactual::Counterfactual> {
    let bars = crate::progress::Bars::default();
    let search = cleartrace_api::counterfactual::Search {
        continuation,
        candidates,
        method,
        jobs: cleartrace_record::parallel::jobs_or_all_cores(jobs),
        fragility_trials,
    };
    let c = cleartrace_api::counterfactual::run_counterfactual(paths, out, &search, &bars)?;
    if c.rows.is_empty() {
        eprintln!("no failed simulated episodes in {}", paths[0].display());
    }
    Ok(c)
}
