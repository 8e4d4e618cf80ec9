//! A report of a dataset, written: its tables and charts, its episode
//! pages, and the provenance that says what it was made from.

use std::path::{Path, PathBuf};

use anyhow::Result;
use cleartrace_analyze::pages::{write_pages, PagesOptions, Selection};
use cleartrace_analyze::query::Dataset;
use cleartrace_analyze::render::{self, Format};
use cleartrace_analyze::report::Report;

/// A command line as a report's provenance quotes it: arguments with
/// whitespace in quotes.
pub fn quoted_command_line(args: impl IntoIterator<Item = String>) -> String {
    args.into_iter()
        .map(|a| {
            if a.contains(char::is_whitespace) {
                format!("'{a}'")
            } else {
                a
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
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
    command_line: &str,
) -> Result<(Report, PathBuf)> {
    let ds = Dataset::open(dataset)?;
    let mut report = Report::build(&ds)?;
    report.counterfactual = additions.counterfactual;
    report.replan = additions.replan;
    report.provenance = provenance(&ds, &report, command_line)?;
    let pages = PagesOptions {
        selection: selection
            .unwrap_or_else(|| Selection::default_for(report.summary.episodes as usize)),
        ..pages
    };
    let extras = write_pages(
        &ds,
        out,
        &pages,
        Some(&|ep, k| {
            cleartrace_replay::replay::frame_after_step(ep, k).map_err(|e| e.to_string())
        }),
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
fn provenance(ds: &Dataset, report: &Report, command_line: &str) -> Result<Vec<(String, String)>> {
    let scenes = ds.counted_scenes()?;
    let levels: Vec<String> = report.levels.iter().map(|l| l.to_string()).collect();
    Ok(vec![
        ("cleartrace version".into(), env!("CARGO_PKG_VERSION").into()),
        (
            "revision".into(),
            option_env!("CLEARTRACE_GIT_REV")
                .unwrap_or("not recorded in this build (set CLEARTRACE_GIT_REV when building)")
                .into(),
        ),
        ("command line".into(), command_line.to_string()),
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
                scenes,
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
