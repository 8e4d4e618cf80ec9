//! Times each query of the report on a dataset, best of three, for
//! finding the slow one (`cleartrace perf analyze --dir D` leaves a
//! 100k-episode dataset in `D/dataset`).
//!
//! ```sh
//! cargo run --release -p cleartrace-analyze --example query_times -- D/dataset
//! ```

use std::time::Instant;

use cleartrace_analyze::query::Dataset;

fn best<T>(f: impl Fn() -> T) -> f64 {
    (0..3)
        .map(|_| {
            let t = Instant::now();
            std::hint::black_box(f());
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = std::env::args()
        .nth(1)
        .ok_or("usage: query_times DATASET")?;
    let ds = Dataset::open(std::path::Path::new(&path))?;
    let rows: Vec<(&str, f64)> = vec![
        (
            "success_cells",
            best(|| ds.success_cells().map(|v| v.len())),
        ),
        ("outcomes", best(|| ds.outcomes().map(|v| v.len()))),
        ("infrastructure_errors", best(|| ds.infrastructure_errors())),
        ("unknown_success", best(|| ds.unknown_success())),
        ("diagnosis", best(|| ds.diagnosis().map(|v| v.0.len()))),
        ("root_causes", best(|| ds.root_causes().map(|v| v.len()))),
        (
            "root_cause_details",
            best(|| ds.root_cause_details().map(|v| v.len())),
        ),
        ("step_labels", best(|| ds.step_labels().map(|v| v.len()))),
        ("episode_refs", best(|| ds.episode_refs().map(|v| v.len()))),
        (
            "labelled_steps",
            best(|| ds.labelled_steps().map(|v| v.len())),
        ),
        (
            "planner_costs",
            best(|| ds.planner_costs().map(|v| v.len())),
        ),
        (
            "steps_to_success",
            best(|| ds.steps_to_success().map(|v| v.1.len())),
        ),
        ("recovery", best(|| ds.recovery().map(|v| v.len()))),
        ("grasps", best(|| ds.grasps().map(|v| v.len()))),
    ];
    let total: f64 = rows.iter().map(|r| r.1).sum();
    for (name, s) in &rows {
        println!("{name:<24} {:>8.1} ms  {:>5.1}%", s * 1e3, s / total * 1e2);
    }
    println!("{:<24} {:>8.1} ms", "sum", total * 1e3);
    Ok(())
}
