use std::path::PathBuf;

use anyhow::Result;

use crate::exit;
use cleartrace_api::files::expand_mcap_paths;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Episode files, or directories searched recursively for `*.mcap`.
    #[arg(required = true)]
    pub paths: Vec<PathBuf>,
    /// Print the reports as JSON.
    #[arg(long)]
    pub json: bool,
    /// Print only the files with problems.
    #[arg(long, short)]
    pub quiet: bool,
}

pub fn run(args: Args) -> Result<u8> {
    let files = expand_mcap_paths(&args.paths)?;
    let reports =
        cleartrace_record::parallel::map_all_cores(&files, |f| cleartrace_api::validate_file(f));
    let bad = reports.iter().filter(|r| !r.is_valid()).count();
    if args.json {
        let v: Vec<_> = reports
            .iter()
            .map(cleartrace_api::validation_json)
            .collect();
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        for r in &reports {
            if r.is_valid() {
                if !args.quiet || !r.warnings.is_empty() {
                    println!("ok    {} ({} steps)", r.path.display(), r.steps);
                }
            } else {
                println!("FAIL  {}", r.path.display());
                for p in &r.problems {
                    println!("        - {p}");
                }
            }
            for w in &r.warnings {
                println!("        warning: {w}");
            }
        }
        println!(
            "{} files checked: {} valid, {} with problems",
            reports.len(),
            reports.len() - bad,
            bad
        );
    }
    Ok(if bad > 0 { exit::FAILURE } else { exit::OK })
}
