//! Times each query of the report on a dataset, best of three, for
//! finding the slow one (`cleartrace perf analyze --dir D` leaves a
//! 100k-episode dataset in `D/dataset`).
//!
//! ```sh
//! cargo build --release --workspace --examples
//! target/release/examples/query_times D/dataset
//! ```

use std::time::Instant;

use cleartrace_analyze::query::Dataset;

/// `VmRSS` or `VmHWM` of this process, in MB (Linux; 0 elsewhere).
fn status_mb(key: &str) -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix(key))
                .and_then(|v| v.split_whitespace().next()?.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// Best time of three, and the memory one run took above what the
/// process held before it (the high-water mark reset through
/// `/proc/self/clear_refs`).
fn best<T>(f: impl Fn() -> T) -> (f64, f64) {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
    let before = status_mb("VmRSS:");
    let t = Instant::now();
    std::hint::black_box(f());
    let mut secs = t.elapsed().as_secs_f64();
    let peak = status_mb("VmHWM:") - before;
    for _ in 0..2 {
        let t = Instant::now();
        std::hint::black_box(f());
        secs = secs.min(t.elapsed().as_secs_f64());
    }
    (secs, peak)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = std::env::args()
        .nth(1)
        .ok_or("usage: query_times DATASET")?;
    let ds = Dataset::open(std::path::Path::new(&path))?;
    // The labels of 40 episodes, as for a report's example pages.
    let refs = ds.episode_refs()?;
    let some: Vec<(&str, &str)> = refs
        .iter()
        .step_by((refs.len() / 40).max(1))
        .map(|r| (r.run.as_str(), r.episode_id.as_str()))
        .collect();
    type Query<'a> = Box<dyn Fn() -> Result<usize, cleartrace_analyze::AnalyzeError> + 'a>;
    let queries: Vec<(&str, Query)> = vec![
        (
            "success_cells",
            Box::new(|| ds.success_cells().map(|v| v.len())),
        ),
        ("outcomes", Box::new(|| ds.outcomes().map(|v| v.len()))),
        (
            "infrastructure_errors",
            Box::new(|| ds.infrastructure_errors().map(|n| n as usize)),
        ),
        (
            "unknown_success",
            Box::new(|| ds.unknown_success().map(|n| n as usize)),
        ),
        ("diagnosis", Box::new(|| ds.diagnosis().map(|v| v.0.len()))),
        (
            "root_causes",
            Box::new(|| ds.root_causes().map(|v| v.len())),
        ),
        (
            "root_cause_details",
            Box::new(|| ds.root_cause_details().map(|v| v.len())),
        ),
        (
            "step_labels",
            Box::new(|| ds.step_labels().map(|v| v.len())),
        ),
        (
            "episode_refs",
            Box::new(|| ds.episode_refs().map(|v| v.len())),
        ),
        (
            "label_first_steps",
            Box::new(|| ds.label_first_steps(|_, _| Some(0)).map(|v| v.len())),
        ),
        (
            "labelled_steps_of_40",
            Box::new(|| ds.labelled_steps(Some(&some)).map(|v| v.len())),
        ),
        (
            "planner_costs",
            Box::new(|| ds.planner_costs().map(|v| v.len())),
        ),
        (
            "steps_to_success",
            Box::new(|| ds.steps_to_success().map(|v| v.1.len())),
        ),
        ("recovery", Box::new(|| ds.recovery().map(|v| v.len()))),
        ("grasps", Box::new(|| ds.grasps().map(|v| v.len()))),
    ];
    // `query_times DATASET NAME` runs one query alone, for its memory
    // without what the others left to the allocator.
    let only = std::env::args().nth(2);
    let rows: Vec<(&str, (f64, f64))> = queries
        .iter()
        .filter(|q| only.as_deref().is_none_or(|o| o == q.0))
        .map(|(name, q)| (*name, best(q)))
        .collect();
    let total: f64 = rows.iter().map(|r| r.1 .0).sum();
    println!(
        "{:<24} {:>8} {:>6}  {:>10}",
        "query", "ms", "share", "MB above"
    );
    for (name, (s, mb)) in &rows {
        println!(
            "{name:<24} {:>8.1} {:>5.1}%  {mb:>10.0}",
            s * 1e3,
            s / total * 1e2
        );
    }
    println!("{:<24} {:>8.1}", "sum", total * 1e3);
    println!("peak of the process: {:.0} MB", status_mb("VmHWM:"));
    Ok(())
}
