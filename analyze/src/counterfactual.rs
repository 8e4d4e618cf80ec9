//! The result of `cleartrace analyze counterfactual`: for every failed
//! episode, the latest step from which some alternative action still
//! succeeds (the decisive step), and the report's tables of it.
//!
//! The branches themselves are run by `cleartrace_replay::branch`; this
//! module holds what they found (`counterfactual.json`) and how the report
//! shows it.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::render::Table;

/// One failed episode and what its branches found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CounterfactualRow {
    /// The recording, relative to the run directory.
    pub file: String,
    pub episode_id: String,
    pub method: String,
    pub level: i32,
    pub target: String,
    /// The taxonomy's root cause of the original failure.
    pub root_cause: Option<String>,
    /// Planning steps of the original.
    pub steps: u32,
    /// The latest step from which some branch succeeds (`None`: none did).
    pub decisive_step: Option<u32>,
    /// The recorded action at the decisive step (`None`: a rejected reply).
    pub recorded_action: Option<String>,
    /// The best alternative from there: the one that succeeded in the
    /// fewest steps (the first in candidate order on a tie).
    pub alternative: Option<String>,
    /// Its skill: `grasp`, `push`, `pull`.
    pub alternative_kind: Option<String>,
    /// Every alternative that succeeded from the decisive step.
    #[serde(default)]
    pub saving: Vec<SavingAlternative>,
    /// Alternatives tried at the decisive step (the share that save it is
    /// `saving` over this).
    #[serde(default)]
    pub tried_at_step: u32,
    /// Fragility: successes of the same scene run again from scratch under
    /// pose noise (`noise_sigma_m`), of `noisy_trials`; null when not run.
    #[serde(default)]
    pub noisy_successes: Option<u32>,
    #[serde(default)]
    pub noisy_trials: u32,
    /// Branches run for this episode.
    pub branches: u32,
    /// The successful branch's recording, relative to the output directory.
    pub branch_file: Option<String>,
}

/// One alternative that saved a failure from its decisive step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SavingAlternative {
    pub action: String,
    /// `grasp`, `push`, `pull`.
    pub kind: String,
    /// Planning steps of the successful branch.
    pub steps: u32,
    /// Its recording, relative to the output directory.
    pub branch_file: Option<String>,
}

/// Everything `analyze counterfactual` wrote.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Counterfactual {
    /// The run the failures came from.
    pub run: String,
    /// The planner that carried the branches on after the replaced step.
    pub continuation: String,
    /// Alternatives tried per step.
    pub alternatives_per_step: usize,
    /// Standard deviation of the fragility trials' pose noise (m).
    #[serde(default)]
    pub noise_sigma_m: f64,
    pub rows: Vec<CounterfactualRow>,
    pub wall_time_s: f64,
}

/// Largest `counterfactual.json` read, in bytes.
pub const MAX_BYTES: u64 = 64 << 20;

impl Counterfactual {
    pub fn read(path: &Path) -> Result<Counterfactual> {
        crate::error::read_json(path, MAX_BYTES, "counterfactual.json")
    }

    pub fn recoverable(&self) -> usize {
        self.rows
            .iter()
            .filter(|r| r.decisive_step.is_some())
            .count()
    }

    fn share(k: usize, n: usize) -> String {
        let (lo, hi) = cleartrace_schemas::wilson(k as u32, n as u32);
        if n == 0 {
            return "-".into();
        }
        format!(
            "{k}/{n} = {:.2} [{:.2}, {:.2}]",
            k as f64 / n as f64,
            lo,
            hi
        )
    }

    /// Per method and level: how many failures were recoverable, at which
    /// step, by which kind of alternative.
    pub fn decisive_view(&self) -> Table {
        let mut groups: BTreeMap<(usize, String, i32), Vec<&CounterfactualRow>> = BTreeMap::new();
        let order = |m: &str| {
            ["full", "no-replan", "no-vlm"]
                .iter()
                .position(|k| *k == m)
                .unwrap_or(3)
        };
        for r in &self.rows {
            groups
                .entry((order(&r.method), r.method.clone(), r.level))
                .or_default()
                .push(r);
        }
        let rows = groups
            .into_iter()
            .map(|((_, method, level), rs)| {
                let rec: Vec<&&CounterfactualRow> =
                    rs.iter().filter(|r| r.decisive_step.is_some()).collect();
                let last = rec
                    .iter()
                    .filter(|r| r.decisive_step == Some(r.steps.saturating_sub(1)))
                    .count();
                let first = rec.iter().filter(|r| r.decisive_step == Some(0)).count();
                // Skills over every saving alternative (a row of 1.0 files
                // without the list counts its one alternative).
                let kind = |k: &str| {
                    rec.iter()
                        .map(|r| {
                            if r.saving.is_empty() {
                                usize::from(r.alternative_kind.as_deref() == Some(k))
                            } else {
                                r.saving.iter().filter(|a| a.kind == k).count()
                            }
                        })
                        .sum::<usize>()
                        .to_string()
                };
                let saving: usize = rec.iter().map(|r| r.saving.len().max(1)).sum();
                // Failures that succeed in at least half of the noisy trials.
                let measured: Vec<&&CounterfactualRow> =
                    rs.iter().filter(|r| r.noisy_successes.is_some()).collect();
                let knife = measured
                    .iter()
                    .filter(|r| 2 * r.noisy_successes.unwrap_or(0) >= r.noisy_trials.max(1))
                    .count();
                let tried: usize = rec.iter().map(|r| r.tried_at_step as usize).sum();
                vec![
                    method,
                    format!("L{level}"),
                    rs.len().to_string(),
                    if measured.is_empty() {
                        "-".into()
                    } else {
                        Self::share(knife, measured.len())
                    },
                    Self::share(rec.len(), rs.len()),
                    last.to_string(),
                    first.to_string(),
                    if tried > 0 {
                        Self::share(saving, tried)
                    } else {
                        "-".into()
                    },
                    kind("grasp"),
                    kind("push"),
                    kind("pull"),
                ]
            })
            .collect();
        Table {
            name: "decisive_mistakes",
            title: "Decisive mistakes (counterfactual branches)".into(),
            note: format!(
                "For every failed episode of run {}, the recording was replayed exactly up to a step, that step's action replaced by each of the {} actions of the bounded action space other than the recorded one (grasp; push and pull from three sides at three stroke lengths), and the {} planner carried each branch to its end; steps were searched from the last back to the first. A failure is recoverable when some branch succeeds; its decisive step is the latest such step, where every alternative is run. \"At the last step\": the failing action itself was the mistake; \"from step 0\": only a different first action saves it. \"Alternatives that save\": of the alternatives tried at the decisive steps, the share that succeed (a knife edge when few do); the skills are counted over every saving alternative, not only the best one. A failure that no branch saves was lost from the start for these alternatives, or needed two changes. \"Knife edges\": failures that succeed in at least half of their trials when the same scene is run again from scratch by the recording's own planner with Gaussian noise of {} mm on the initial poses (measured for the built-in planners only): not a mistake of the planner so much as a scene on the edge. {} of {} failures were recoverable ({:.0} s of simulation).",
                self.run,
                self.alternatives_per_step,
                self.continuation,
                self.noise_sigma_m * 1000.0,
                self.recoverable(),
                self.rows.len(),
                self.wall_time_s
            ),
            header: [
                "method",
                "level",
                "failures",
                "knife edges",
                "recoverable (Wilson 95%)",
                "at the last step",
                "from step 0",
                "alternatives that save",
                "saving grasps",
                "saving pushes",
                "saving pulls",
            ]
            .map(String::from)
            .to_vec(),
            rows,
        }
    }

    /// Per failure category: the share that was recoverable.
    pub fn by_cause_view(&self) -> Table {
        let mut groups: BTreeMap<String, (usize, usize)> = BTreeMap::new();
        for r in &self.rows {
            let e = groups
                .entry(r.root_cause.clone().unwrap_or_else(|| "-".into()))
                .or_default();
            e.1 += 1;
            if r.decisive_step.is_some() {
                e.0 += 1;
            }
        }
        let mut rows: Vec<(String, (usize, usize))> = groups.into_iter().collect();
        rows.sort_by(|a, b| b.1 .1.cmp(&a.1 .1).then_with(|| a.0.cmp(&b.0)));
        Table {
            name: "recoverable_by_cause",
            title: "Recoverable failures by root cause".into(),
            note: "The share of each root cause's failures that some single changed action would have turned into a success.".into(),
            header: ["root cause", "failures", "recoverable (Wilson 95%)"]
                .map(String::from)
                .to_vec(),
            rows: rows
                .into_iter()
                .map(|(c, (k, n))| vec![c, n.to_string(), Self::share(k, n)])
                .collect(),
        }
    }

    /// Every row, for `counterfactual.csv`.
    pub fn csv(&self) -> String {
        let mut t = crate::render::CsvTable::new([
            "file",
            "episode_id",
            "method",
            "level",
            "target",
            "root_cause",
            "steps",
            "decisive_step",
            "recorded_action",
            "alternative",
            "alternative_kind",
            "saving",
            "tried_at_step",
            "noisy_successes",
            "noisy_trials",
            "branches",
            "branch_file",
        ]);
        let o = |s: &Option<String>| s.clone().unwrap_or_default();
        for r in &self.rows {
            t.row([
                r.file.clone(),
                r.episode_id.clone(),
                r.method.clone(),
                r.level.to_string(),
                r.target.clone(),
                o(&r.root_cause),
                r.steps.to_string(),
                r.decisive_step.map(|s| s.to_string()).unwrap_or_default(),
                o(&r.recorded_action),
                o(&r.alternative),
                o(&r.alternative_kind),
                r.saving
                    .iter()
                    .map(|a| format!("{} in {} steps", a.action, a.steps))
                    .collect::<Vec<_>>()
                    .join("; "),
                r.tried_at_step.to_string(),
                r.noisy_successes.map(|k| k.to_string()).unwrap_or_default(),
                r.noisy_trials.to_string(),
                r.branches.to_string(),
                o(&r.branch_file),
            ]);
        }
        t.finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(method: &str, cause: &str, decisive: Option<u32>, kind: &str) -> CounterfactualRow {
        CounterfactualRow {
            file: "f.mcap".into(),
            episode_id: "e".into(),
            method: method.into(),
            level: 3,
            target: "mug".into(),
            root_cause: Some(cause.into()),
            steps: 2,
            decisive_step: decisive,
            recorded_action: Some("grasp()".into()),
            alternative: decisive.map(|_| "push(left, 0.100)".into()),
            alternative_kind: decisive.map(|_| kind.into()),
            saving: decisive
                .map(|_| {
                    vec![
                        SavingAlternative {
                            action: "push(left, 0.100)".into(),
                            kind: kind.into(),
                            steps: 3,
                            branch_file: None,
                        },
                        SavingAlternative {
                            action: "pull(left, 0.100)".into(),
                            kind: "pull".into(),
                            steps: 4,
                            branch_file: None,
                        },
                    ]
                })
                .unwrap_or_default(),
            tried_at_step: decisive.map_or(0, |_| 18),
            noisy_successes: Some(if decisive == Some(1) { 8 } else { 1 }),
            noisy_trials: 10,
            branches: 5,
            branch_file: None,
        }
    }

    #[test]
    fn tables_count_recoverable_failures_by_step_kind_and_cause() {
        let c = Counterfactual {
            run: "r".into(),
            continuation: "heuristic".into(),
            alternatives_per_step: 18,
            noise_sigma_m: 0.002,
            rows: vec![
                row("full", "obstacle_knocked_out", Some(1), "push"),
                row("full", "obstacle_knocked_out", None, ""),
                row("full", "grasp_miss", Some(0), "grasp"),
            ],
            wall_time_s: 1.0,
        };
        let t = c.decisive_view();
        assert_eq!(t.rows.len(), 1);
        assert_eq!(t.rows[0][2], "3");
        // One of the three succeeds 8 times in 10 under noise.
        assert!(t.rows[0][3].starts_with("1/3"), "{:?}", t.rows[0]);
        assert!(t.rows[0][4].starts_with("2/3 = 0.67"), "{:?}", t.rows[0]);
        assert_eq!(&t.rows[0][5..7], ["1", "1"]);
        assert!(t.rows[0][7].starts_with("4/36"), "{:?}", t.rows[0]);
        // Skills over every saving alternative: a grasp, a push, two pulls.
        assert_eq!(&t.rows[0][8..], ["1", "1", "2"]);
        let b = c.by_cause_view();
        assert_eq!(b.rows[0][0], "obstacle_knocked_out");
        assert!(b.rows[0][2].starts_with("1/2"));
        assert_eq!(c.csv().lines().count(), 4);
    }
}
