//! The decisive mistakes of a run's failures: for each failed episode, the
//! earliest step at which another action saves it, every saving
//! alternative, and how fragile the failure is under pose noise.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use cleartrace_analyze::render::markdown_table;
use cleartrace_analyze::taxonomy::TaxonomyConfig;
use cleartrace_replay::branch::Continuation;
use cleartrace_replay::heuristic::Heuristic;
use cleartrace_replay::lookahead::Lookahead;

use crate::Progress;

/// Standard deviation of the pose noise of the fragility trials (m): the
/// pose estimator's jitter, far below any clearing stroke.
pub const FRAGILITY_SIGMA_M: f64 = 0.002;

/// How the decisive steps are searched.
#[derive(Debug, Clone, Copy)]
pub struct Search {
    /// The planner that carries each branch to its end.
    pub continuation: Continuation,
    /// At most this many alternatives per step (all when `None`).
    pub candidates: Option<usize>,
    /// Only the failures of this method.
    pub method: Option<cleartrace_schemas::Method>,
    /// Failed episodes branched at once.
    pub jobs: usize,
    /// Fragility trials per failure under pose noise (0: off).
    pub fragility_trials: u32,
}

/// Searches the decisive step of every failed episode of `paths` and writes
/// OUT/counterfactual.{json,csv,md} and the successful branches.
pub fn run_counterfactual(
    paths: &[PathBuf],
    out: &Path,
    search: &Search,
    progress: &dyn Progress,
) -> Result<cleartrace_analyze::counterfactual::Counterfactual> {
    let Search {
        continuation,
        candidates,
        method,
        jobs,
        fragility_trials,
    } = *search;
    use cleartrace_analyze::counterfactual::{Counterfactual, CounterfactualRow};
    use cleartrace_replay::branch::{alternatives, decisive_step};
    let t = Instant::now();
    let files = crate::files::expand_mcap_paths(paths)?;
    let root = match paths {
        [p] if p.is_dir() => p.clone(),
        _ => PathBuf::new(),
    };
    let branches = out.join("branches");
    std::fs::create_dir_all(&branches)
        .with_context(|| format!("{}: cannot create", branches.display()))?;
    // The failures: complete, simulated, failed episodes (of one method if asked).
    progress.start("reading", files.len() as u64);
    let failures: Vec<PathBuf> = cleartrace_record::parallel::map(&files, jobs, |f| {
        let r = cleartrace_record::read_index(f).ok().filter(|i| {
            let h = &i.index.header;
            i.index.outcome.as_ref().is_some_and(|o| o.failed())
                && cleartrace_replay::replay::not_simulable(h).is_none()
                && method.is_none_or(|m| h.method == m)
        });
        progress.inc();
        r.map(|_| f.clone())
    })
    .into_iter()
    .flatten()
    .collect();
    progress.finish();
    progress.start("branching failures", failures.len() as u64);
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
                (ep.header.planner.kind, continuation),
                (
                    cleartrace_schemas::PlannerKind::Heuristic,
                    Continuation::Heuristic
                ) | (
                    cleartrace_schemas::PlannerKind::Lookahead,
                    Continuation::Lookahead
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
                    planner: Some(planner_of(continuation)),
                    recorded_actions: false,
                    planner_name: continuation.as_str().into(),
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

/// The planner a continuation names, as a what-if makes it for each trial.
fn planner_of(c: Continuation) -> fn() -> Box<dyn cleartrace_replay::source::Planner> {
    match c {
        Continuation::Heuristic => || Box::new(Heuristic::new()),
        Continuation::Lookahead => || Box::new(Lookahead::new()),
    }
}
