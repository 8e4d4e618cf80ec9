use std::path::PathBuf;

use anyhow::Result;
use cleartrace_record::validate_file;
use serde_json::json;

use crate::cli::exit;
use crate::files::expand_mcap_paths;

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
    let reports = parallel_map(&files, |f| validate_file(f));
    let bad = reports.iter().filter(|r| !r.is_valid()).count();
    if args.json {
        let v: Vec<_> = reports
            .iter()
            .map(|r| json!({"path": r.path, "valid": r.is_valid(), "steps": r.steps, "problems": r.problems}))
            .collect();
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        for r in &reports {
            if r.is_valid() {
                if !args.quiet {
                    println!("ok    {} ({} steps)", r.path.display(), r.steps);
                }
            } else {
                println!("FAIL  {}", r.path.display());
                for p in &r.problems {
                    println!("        - {p}");
                }
            }
        }
        println!("{} files checked: {} valid, {} with problems", reports.len(), reports.len() - bad, bad);
    }
    Ok(if bad > 0 { exit::FAILURE } else { exit::OK })
}

/// Maps `f` over `items` on all cores, keeping the input order.
pub fn parallel_map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    parallel_map_jobs(items, std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1), f)
}

/// [`parallel_map`] on `jobs` threads.
pub fn parallel_map_jobs<T: Sync, R: Send>(items: &[T], jobs: usize, f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let jobs = jobs.max(1).min(items.len().max(1));
    let next = std::sync::atomic::AtomicUsize::new(0);
    let mut slots: Vec<Option<R>> = (0..items.len()).map(|_| None).collect();
    let results = std::sync::Mutex::new(&mut slots);
    std::thread::scope(|s| {
        for _ in 0..jobs {
            s.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if i >= items.len() {
                    break;
                }
                let r = f(&items[i]);
                if let Ok(mut g) = results.lock() {
                    g[i] = Some(r);
                }
            });
        }
    });
    slots.into_iter().flatten().collect()
}
