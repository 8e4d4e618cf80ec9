//! Offline analysis of cleartrace recordings.
//!
//! A corpus of episode files becomes a Parquet dataset ([`dataset::export`]):
//! an `episodes` table and a `steps` table, partitioned by run. Every failed
//! episode gets one root cause and every step its error labels
//! ([`taxonomy`]). Reports ([`report::Report`]) and run diffs ([`diff::Diff`])
//! are Polars lazy queries over the dataset plus exact tests ([`stats`]).
//!
//! ```no_run
//! use cleartrace_analyze::{dataset, query::Dataset, report::Report, render, taxonomy::TaxonomyConfig};
//! # fn demo() -> Result<(), cleartrace_analyze::AnalyzeError> {
//! let runs = vec![dataset::RunInput { name: "demo".into(), root: "runs/demo".into(), files: vec!["runs/demo/a.mcap".into()] }];
//! let opts = dataset::ExportOptions { jobs: 2, taxonomy: TaxonomyConfig::default(), on_file: None };
//! dataset::export(&runs, "dataset".as_ref(), &opts)?;
//! let report = Report::build(&Dataset::open("dataset".as_ref())?)?;
//! render::write_report(&report, "report".as_ref(), &[])?;
//! # Ok(()) }
//! ```

pub mod agreement;
mod causal;
pub mod counterfactual;
pub mod dataset;
pub mod diff;
pub mod digest;
mod error;
pub mod pages;
pub mod query;
pub mod render;
pub mod replan;
pub mod report;
pub mod rows;
pub mod stats;
mod svg;
pub mod synth;
pub mod taxonomy;

pub use error::{AnalyzeError, Result};
