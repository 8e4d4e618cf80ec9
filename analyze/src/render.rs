//! Renders a [`Report`]: `report.md`, a self-contained `report.html` with
//! inline SVG charts, one CSV per table, and `report.json`.

use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};

use crate::error::{AnalyzeError, Result};
use crate::report::Report;
use crate::stats::{Rate, TestKind};
use crate::svg;

/// A table as shown: a title, a note, a header and rows of text.
#[derive(Debug, Clone)]
pub struct Table {
    pub name: &'static str,
    pub title: String,
    pub note: String,
    pub header: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

fn level_name(l: Option<i32>) -> String {
    l.map_or("all".to_string(), level_label)
}

/// `L2`; a recording that does not say its level (null in the dataset,
/// read as 0) is `level unknown`, never `L0`.
pub(crate) fn level_label(l: i32) -> String {
    if l > 0 {
        format!("L{l}")
    } else {
        "level unknown".to_string()
    }
}

/// A level in CSV: empty (unknown) for the 0 a null `level` is read as.
fn csv_level(l: i32) -> String {
    if l > 0 {
        l.to_string()
    } else {
        String::new()
    }
}

/// A target name; a recording that does not name it is `target unknown`.
pub(crate) fn target_label(t: &str) -> String {
    if t.is_empty() {
        "target unknown".to_string()
    } else {
        t.to_string()
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".to_string(), |v| {
        no_negative_zero(format!("{v:.digits$}"))
    })
}

/// A value that rounds to zero is written without a sign ("-0.00" is 0).
pub(crate) fn no_negative_zero(s: String) -> String {
    match s.strip_prefix('-') {
        Some(rest) if rest.chars().all(|c| c == '0' || c == '.') => rest.to_string(),
        _ => s,
    }
}

/// A comparison's row in plain words: whether the test can tell the methods
/// apart at all, and what it found.
fn comparison_reading(baseline: &str, candidate: &str, x: &crate::stats::Comparison) -> String {
    if let (TestKind::McNemar, Some(b), Some(c)) = (x.test, x.baseline_only, x.candidate_only) {
        if b + c < MCNEMAR_MIN_DISCORDANT {
            return format!(
                "cannot be told apart: {} discordant pair(s), fewer than the {MCNEMAR_MIN_DISCORDANT} an exact McNemar test needs to reach p < 0.05",
                b + c
            );
        }
    }
    if x.p_adjusted < 0.05 {
        let (better, worse) = match x.delta() {
            Some(d) if d < 0.0 => (baseline, candidate),
            _ => (candidate, baseline),
        };
        format!(
            "{better} succeeds more often than {worse} (p Holm {})",
            p_value(x.p_adjusted)
        )
    } else {
        format!(
            "no difference shown on these episodes (p Holm {})",
            p_value(x.p_adjusted)
        )
    }
}

/// Fewest discordant pairs with which an exact two-sided McNemar test can
/// reach p < 0.05 (5 all one way give p = 0.0625).
pub(crate) const MCNEMAR_MIN_DISCORDANT: u64 = 6;

pub(crate) fn p_value(p: f64) -> String {
    if p < 0.001 {
        "<0.001".to_string()
    } else {
        format!("{p:.3}")
    }
}

impl Report {
    /// Table I of the paper: one row per target, one column per (level, method).
    pub fn table1_view(&self) -> Table {
        let mut header = vec!["target".to_string()];
        for l in &self.levels {
            for m in &self.methods {
                header.push(format!("{} {m}", level_label(*l)));
            }
        }
        let mut rows = Vec::new();
        for t in &self.targets {
            let mut row = vec![target_label(t)];
            for &l in &self.levels {
                for m in &self.methods {
                    row.push(self.cell(t, l, m).map_or("-".to_string(), Rate::cell));
                }
            }
            rows.push(row);
        }
        let mut all = vec!["all".to_string()];
        for &l in &self.levels {
            for m in &self.methods {
                all.push(
                    self.level_rate(Some(l), m)
                        .map_or("-".to_string(), Rate::cell),
                );
            }
        }
        rows.push(all);
        Table {
            name: "table1",
            title: "Success by target, clutter level and method (Table I)".into(),
            note: "Each cell: successes/episodes, rate, [Wilson 95% interval].".into(),
            header,
            rows,
        }
    }

    /// One row per method, one column per level and `all`.
    fn by_level(
        &self,
        name: &'static str,
        title: &str,
        note: &str,
        rate: impl Fn(Option<i32>, &str) -> Option<Rate>,
    ) -> Table {
        let mut header = vec!["method".to_string()];
        header.extend(self.levels.iter().map(|l| level_label(*l)));
        header.push("all".into());
        let rows = self
            .methods
            .iter()
            .map(|m| {
                let mut row = vec![m.clone()];
                for l in self.levels.iter().copied().map(Some).chain([None]) {
                    row.push(rate(l, m).as_ref().map_or("-".to_string(), Rate::cell));
                }
                row
            })
            .collect();
        Table {
            name,
            title: title.into(),
            note: note.into(),
            header,
            rows,
        }
    }

    pub fn ablation_view(&self) -> Table {
        self.by_level(
            "ablation",
            "Success by clutter level (the ablation)",
            "Successes/episodes, rate, [Wilson 95% interval].",
            |l, m| self.level_rate(l, m).copied(),
        )
    }

    pub fn comparisons_view(&self) -> Table {
        let header = [
            "level",
            "baseline",
            "candidate",
            "test",
            "baseline rate",
            "candidate rate",
            "change",
            "only baseline",
            "only candidate",
            "p",
            "p (Holm)",
            "reading",
        ]
        .map(String::from)
        .to_vec();
        let rows = self
            .comparisons
            .iter()
            .map(|c| {
                let x = &c.comparison;
                vec![
                    level_name(c.level),
                    c.baseline.clone(),
                    c.candidate.clone(),
                    match (x.test, x.unpaired) {
                        (TestKind::McNemar, 0) => "McNemar (exact, paired)".into(),
                        (TestKind::McNemar, u) => {
                            format!("McNemar (exact, paired; {u} unpaired left out)")
                        }
                        (TestKind::Fisher, _) => "Fisher (exact)".into(),
                    },
                    x.baseline.cell(),
                    x.candidate.cell(),
                    opt(x.delta(), 2),
                    x.baseline_only.map_or("-".into(), |v| v.to_string()),
                    x.candidate_only.map_or("-".into(), |v| v.to_string()),
                    p_value(x.p_value),
                    p_value(x.p_adjusted),
                    comparison_reading(&c.baseline, &c.candidate, x),
                ]
            })
            .collect();
        Table {
            name: "comparisons",
            title: "Methods compared with the baseline".into(),
            note: "Exact McNemar test on the discordant pairs when both methods ran the same scenes (episodes paired on \
                   target, level and scene; when at least half of the smaller side pairs up, the rates shown are those of \
                   the pairs and the rest is counted as left out), Fisher's exact test on all episodes otherwise. \
                   p-values Holm-corrected in two families: the rows of all levels together, and the per-level rows. \
                   An exact McNemar test cannot reach p < 0.05 with fewer than 6 discordant pairs (5 all one way give p = 0.0625): \
                   where only baseline plus only candidate is below 6, the methods cannot be told apart on these scenes, whatever the rates say."
                .into(),
            header,
            rows,
        }
    }

    pub fn objects_view(&self) -> Table {
        let header = [
            "target",
            "method",
            "grasp success (per attempt)",
            "episode success",
        ]
        .map(String::from)
        .to_vec();
        let rows = self
            .objects
            .iter()
            .map(|o| {
                vec![
                    o.target.clone(),
                    o.method.clone(),
                    o.grasps.cell(),
                    o.episodes.cell(),
                ]
            })
            .collect();
        Table {
            name: "objects",
            title: "Per-object grasp rates".into(),
            note: "Grasp success: grasp steps whose feedback reported success, over grasp steps executed.".into(),
            header,
            rows,
        }
    }

    pub fn root_causes_view(&self) -> Table {
        let header = [
            "method",
            "level",
            "root cause",
            "episodes",
            "share of failures",
            "share of episodes",
        ]
        .map(String::from)
        .to_vec();
        let rows = self
            .root_causes
            .iter()
            .map(|r| {
                vec![
                    r.method.clone(),
                    level_label(r.level),
                    r.root_cause.clone(),
                    r.count.to_string(),
                    Rate::new(r.count, r.failures).cell(),
                    Rate::new(r.count, r.episodes).cell(),
                ]
            })
            .collect();
        Table {
            name: "root_causes",
            title: "Root causes of failed episodes".into(),
            note: format!(
                "One root cause per failed episode, first matching rule of docs/TAXONOMY.md. {}",
                self.agreement_sentence()
            ),
            header,
            rows,
        }
    }

    /// What is known of how far the root causes can be trusted.
    pub fn agreement_sentence(&self) -> String {
        match &self.taxonomy_agreement {
            Some(a) => {
                let h = &a.held_out;
                format!(
                    "On the held-out half of the blind judgements (fixtures/taxonomy/blind/: written from raw-data digests of format {} recordings without the rules' output, committed in {}; rules of {}), taxonomy version {} agrees with the judged root cause on {} of the failures, and with root cause and detail on {}; the development half, which rules may have been fitted to, is not quoted.",
                    a.recordings_format,
                    short(&a.labels_commit),
                    short(&a.rules_commit),
                    a.taxonomy_version,
                    Rate::new(u64::from(h.failures_root_cause_agreed), u64::from(h.failures)).cell(),
                    Rate::new(u64::from(h.failures_detail_agreed), u64::from(h.failures)).cell(),
                )
            }
            None => format!(
                "The agreement of these rules (taxonomy version {}{}) with blind judgements has not been measured{}.",
                self.taxonomy_version,
                if self.taxonomy == crate::taxonomy::TaxonomyConfig::default() {
                    ""
                } else {
                    ", with thresholds of its own"
                },
                match crate::agreement::committed_any() {
                    Some(a) if a.taxonomy_version != self.taxonomy_version => format!(
                        ": the committed figure is for version {}, and is not quoted",
                        a.taxonomy_version
                    ),
                    Some(a) if !a.of_this_simulation() => format!(
                        " on this simulation: the committed figure was measured on recordings of format {}, made by an earlier simulation than this build's (format {}), and is not quoted",
                        a.recordings_format,
                        cleartrace_schemas::SIMULATION_CHANGED
                    ),
                    _ => String::new(),
                }
            ),
        }
    }

    /// Knock-outs that came with a secured target, and the other details.
    pub fn root_cause_details_view(&self) -> Table {
        let header = [
            "method",
            "level",
            "root cause",
            "detail",
            "episodes",
            "share of failures",
            "share of episodes",
        ]
        .map(String::from)
        .to_vec();
        let rows = self
            .root_cause_details
            .iter()
            .map(|r| {
                vec![
                    r.method.clone(),
                    level_label(r.level),
                    r.root_cause.clone(),
                    r.detail.clone(),
                    r.count.to_string(),
                    Rate::new(r.count, r.failures).cell(),
                    Rate::new(r.count, r.episodes).cell(),
                ]
            })
            .collect();
        Table {
            name: "root_cause_details",
            title: "What the failed episodes achieved: root causes in detail".into(),
            note: "obstacle_knocked_out / target_secured: would have succeeded but for a knock-out (the target reached the success height and was held for the hold time, and an obstacle left the workspace; the paper's rule fails the trial). target_knocked_out / after_drop: the target rose in the step that lost it: lifted, dropped, rolled out of the workspace. (no detail): the rule has no finer split for the episode, listed so that each root cause's rows add up to its count. Other details as in docs/TAXONOMY.md.".into(),
            header,
            rows,
        }
    }

    pub fn step_errors_view(&self) -> Table {
        let header = [
            "method",
            "label",
            "per 100 planner calls",
            "per planner call",
            "per planning step",
        ]
        .map(String::from)
        .to_vec();
        let rows = self
            .step_errors
            .iter()
            .map(|s| {
                vec![
                    s.method.clone(),
                    s.label.clone(),
                    opt(s.per_100_calls, 1),
                    s.per_call.cell(),
                    s.per_step.cell(),
                ]
            })
            .collect();
        Table {
            name: "step_errors",
            title: "Step errors".into(),
            note: "Multi-label: a step can carry several labels. Per planner call counts labelled steps that called the planner (a VLM, or a heuristic that is no model).".into(),
            header,
            rows,
        }
    }

    pub fn cumulative_view(&self) -> Table {
        let mut header = vec!["method".to_string()];
        header.extend(
            crate::report::CUMULATIVE_STEPS
                .iter()
                .map(|s| format!("<= {s} steps")),
        );
        let rows = self
            .methods
            .iter()
            .map(|m| {
                let mut row = vec![m.clone()];
                row.extend(
                    self.cumulative
                        .iter()
                        .filter(|c| &c.method == m)
                        .map(|c| c.rate.cell()),
                );
                row
            })
            .collect();
        Table {
            name: "cumulative",
            title: "Cumulative success by planning step".into(),
            note: "Episodes that succeeded within the given number of planning steps, over all episodes of the method.".into(),
            header,
            rows,
        }
    }

    pub fn recovery_view(&self) -> Table {
        self.by_level(
            "recovery",
            "Recovery after the first failure feedback",
            "Episodes that still succeeded, among episodes with at least one failed step.",
            |l, m| {
                self.recovery
                    .iter()
                    .find(|r| r.method == m && r.level == l)
                    .map(|r| r.rate)
            },
        )
    }

    pub fn costs_view(&self) -> Table {
        // One unit for the whole table, the one the latency chart uses.
        let (unit, scale) = svg::latency_unit(&self.costs);
        let header = [
            "method".to_string(),
            "planning steps".into(),
            "planner calls".into(),
            format!("latency median ({unit})"),
            format!("latency p95 ({unit})"),
            format!("latency max ({unit})"),
            "latency total (s)".into(),
            "tokens".into(),
            "tokens per call".into(),
            "cache hits".into(),
        ]
        .to_vec();
        let rows = self
            .costs
            .iter()
            .map(|c| {
                vec![
                    c.method.clone(),
                    c.steps.to_string(),
                    c.vlm_calls.to_string(),
                    opt(c.latency_median_s.map(|v| v * scale), 3),
                    opt(c.latency_p95_s.map(|v| v * scale), 3),
                    opt(c.latency_max_s.map(|v| v * scale), 3),
                    format!("{:.2}", c.latency_total_s),
                    c.tokens.to_string(),
                    opt(c.tokens_per_call, 1),
                    c.cache_hits.to_string(),
                ]
            })
            .collect();
        Table {
            name: "costs",
            title: "Planner latency and tokens".into(),
            note: format!(
                "Over the steps that called the planner ({}). Tokens come from the usage the endpoint reported (none for a planner that is no model).",
                self.planner_sentence()
            ),
            header,
            rows,
        }
    }

    /// Planner behaviour by method and level: what the planner did first,
    /// whether it cleared, and the planner findings of the failures.
    pub fn planner_view(&self) -> Table {
        let header = [
            "method",
            "level",
            "episodes",
            "first action",
            "cleared (pushed or pulled)",
            "clearing refused (failed)",
            "repeated a failed action (failed)",
            "steps used, median",
            "succeeded",
        ]
        .map(String::from)
        .to_vec();
        let mut groups: std::collections::BTreeMap<(usize, i32), Vec<&crate::query::DiagEpisode>> =
            Default::default();
        for e in &self.diag_episodes {
            let m = method_rank(&self.methods, &e.method);
            groups.entry((m, e.level)).or_default().push(e);
        }
        let rows = groups
            .into_iter()
            .map(|((_, level), eps)| {
                let n = eps.len();
                let mut first: std::collections::BTreeMap<String, usize> = Default::default();
                for e in &eps {
                    *first
                        .entry(e.first_action.clone().unwrap_or_else(|| "rejected".into()))
                        .or_default() += 1;
                }
                let mut first: Vec<(String, usize)> = first.into_iter().collect();
                first.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
                let count = |f: &dyn Fn(&crate::query::DiagEpisode) -> bool| {
                    eps.iter().filter(|e| f(e)).count()
                };
                let mut steps: Vec<i32> = eps.iter().map(|e| e.steps).collect();
                steps.sort();
                let frac = |k: usize| format!("{k}/{n}");
                vec![
                    eps[0].method.clone(),
                    level.to_string(),
                    n.to_string(),
                    first
                        .iter()
                        .map(|(a, k)| format!("{a} {k}"))
                        .collect::<Vec<_>>()
                        .join(", "),
                    frac(count(&|e| e.clearing_actions > 0)),
                    frac(count(&|e| {
                        e.planner_finding.as_deref() == Some("clearing_refused")
                    })),
                    frac(count(&|e| {
                        e.planner_finding.as_deref() == Some("repeated_failure")
                    })),
                    steps
                        .get(steps.len() / 2)
                        .map_or("-".into(), |s| s.to_string()),
                    frac(count(&|e| e.success)),
                ]
            })
            .collect();
        Table {
            name: "planner",
            title: "What the planner did, by level".into(),
            note: format!(
                "The first action of every counted episode; episodes in which the planner pushed or pulled at least once; failed episodes in which it grasped with an obstacle within {:.0} mm of the target and never pushed or pulled (clearing refused: a planner finding, not a skill failure), or repeated a failed action with the same arguments. {}.",
                self.taxonomy.crowded_clearance_m * 1e3,
                self.planner_sentence()
            ),
            header,
            rows,
        }
    }

    /// Knock-outs by object, with the part of the skill running when the
    /// object started to move, what moved it and the target's state then.
    pub fn knockouts_view(&self) -> Table {
        let mut header = vec![
            "object".to_string(),
            "phase".into(),
            "moved by".into(),
            "target then".into(),
        ];
        header.extend(self.methods.iter().cloned());
        header.push("all".into());
        let mut counts: std::collections::BTreeMap<(String, String, String, String), Vec<u64>> =
            Default::default();
        for k in &self.diag_knockouts {
            let m = self.methods.iter().position(|m| *m == k.method);
            let row = counts
                .entry((
                    k.object.clone(),
                    k.phase.clone(),
                    k.mover.clone(),
                    k.target_state.clone(),
                ))
                .or_insert_with(|| vec![0; self.methods.len() + 1]);
            if let Some(m) = m {
                row[m] += 1;
            }
            row[self.methods.len()] += 1;
        }
        // (object, phase, mover, target state) and the count per method, then all.
        type Row = ((String, String, String, String), Vec<u64>);
        let mut rows: Vec<Row> = counts.into_iter().collect();
        rows.sort_by(|a, b| b.1.last().cmp(&a.1.last()).then(a.0.cmp(&b.0)));
        let rows = rows
            .into_iter()
            .map(|((o, p, mv, t), c)| {
                let mut r = vec![o, p, mv, t];
                r.extend(c.iter().map(|v| v.to_string()));
                r
            })
            .collect();
        Table {
            name: "knockouts",
            title: "Knock-outs: which object, when it started to move, what moved it".into(),
            note: "Every step in which an object left the workspace (the first object out), counted per method. \
                   Phase: the part of the skill running when it started to move, between the last recorded pose at which it was still where the step found it and the next \
                   (descent_and_closing, lift, carry_and_hold of a grasp; clearing_stroke; between_skills: already moving when the step began). \
                   Moved by: a hand link in contact with it just before (hand), a moving neighbour beside it (object), or neither recorded (unknown). \
                   Target then: untouched, touched, lifted (above lift_min_m), at_height (success height), held (the 2 s hold complete). docs/TAXONOMY.md."
                .into(),
            header,
            rows,
        }
    }

    /// Root causes (with details) by method, level and target.
    pub fn causes_by_target_view(&self) -> Table {
        let mut causes: Vec<String> = Vec::new();
        for e in self.diag_episodes.iter().filter(|e| !e.success) {
            let c = match (&e.root_cause, &e.root_cause_detail) {
                (Some(c), Some(d)) => format!("{c}/{d}"),
                (Some(c), None) => c.clone(),
                _ => "unclassified".into(),
            };
            if !causes.contains(&c) {
                causes.push(c);
            }
        }
        causes.sort_by_key(|c| {
            let root = c.split('/').next().unwrap_or("");
            (
                crate::taxonomy::ROOT_CAUSES
                    .iter()
                    .position(|k| *k == root)
                    .unwrap_or(usize::MAX),
                c.clone(),
            )
        });
        let mut header = vec![
            "method".to_string(),
            "level".into(),
            "target".into(),
            "failed/episodes".into(),
        ];
        header.extend(causes.iter().cloned());
        // (method, level, target) to (failed, episodes, failures per cause).
        type Cells = std::collections::BTreeMap<(usize, i32, String), (u64, u64, Vec<u64>)>;
        let mut cells: Cells = Default::default();
        for e in &self.diag_episodes {
            let m = method_rank(&self.methods, &e.method);
            let cell = cells
                .entry((m, e.level, e.target.clone()))
                .or_insert_with(|| (0, 0, vec![0; causes.len()]));
            cell.1 += 1;
            if e.success {
                continue;
            }
            cell.0 += 1;
            let c = match (&e.root_cause, &e.root_cause_detail) {
                (Some(c), Some(d)) => format!("{c}/{d}"),
                (Some(c), None) => c.clone(),
                _ => "unclassified".into(),
            };
            if let Some(i) = causes.iter().position(|x| *x == c) {
                cell.2[i] += 1;
            }
        }
        let rows = cells
            .into_iter()
            .map(|((m, level, target), (failed, n, c))| {
                let mut r = vec![
                    self.methods.get(m).cloned().unwrap_or_default(),
                    level.to_string(),
                    target,
                    format!("{failed}/{n}"),
                ];
                r.extend(c.iter().map(|v| {
                    if *v == 0 {
                        String::new()
                    } else {
                        v.to_string()
                    }
                }));
                r
            })
            .collect();
        Table {
            name: "causes_by_target",
            title: "Root causes by target and level".into(),
            note: "Failed episodes of each method, level and target by root cause and detail (docs/TAXONOMY.md); blank: none.".into(),
            header,
            rows,
        }
    }

    /// The report's provenance as a table (empty when nothing was recorded).
    pub fn provenance_view(&self) -> Table {
        Table {
            name: "provenance",
            title: "Provenance".into(),
            note: "What made this report: enough to make it again.".into(),
            header: vec!["item".into(), "value".into()],
            rows: self
                .provenance
                .iter()
                .map(|(k, v)| vec![k.clone(), v.clone()])
                .collect(),
        }
    }

    /// What the planner of the dataset is, in words.
    pub fn planner_sentence(&self) -> String {
        let names: Vec<String> = self
            .planners
            .iter()
            .map(|p| match p.as_str() {
                "heuristic" => "heuristic: a rule-based planner, no VLM".to_string(),
                "lookahead" => {
                    "lookahead: a planner that simulates its candidates, no VLM".to_string()
                }
                other => other.to_string(),
            })
            .collect();
        if names.is_empty() {
            "planner not recorded".into()
        } else {
            format!("planner: {}", names.join("; "))
        }
    }

    pub fn taxonomy_view(&self) -> Table {
        let rows = match serde_json::to_value(&self.taxonomy) {
            Ok(serde_json::Value::Object(m)) => {
                m.into_iter().map(|(k, v)| vec![k, v.to_string()]).collect()
            }
            _ => Vec::new(),
        };
        Table {
            name: "taxonomy",
            title: "Taxonomy thresholds".into(),
            note: format!(
                "The thresholds the root causes and step labels of this dataset were derived with (docs/TAXONOMY.md), taxonomy version {}. {}",
                self.taxonomy_version,
                self.agreement_sentence()
            ),
            header: vec!["threshold".into(), "value".into()],
            rows,
        }
    }

    /// Every table, in report order.
    pub fn tables(&self) -> Vec<Table> {
        let mut v = vec![
            self.table1_view(),
            self.ablation_view(),
            self.comparisons_view(),
            self.objects_view(),
            self.root_causes_view(),
            self.root_cause_details_view(),
            self.causes_by_target_view(),
            self.knockouts_view(),
            self.planner_view(),
            self.step_errors_view(),
            self.cumulative_view(),
            self.recovery_view(),
            self.costs_view(),
            self.taxonomy_view(),
        ];
        if let Some(c) = &self.counterfactual {
            v.push(c.decisive_view());
            v.push(c.by_cause_view());
        }
        if let Some(r) = &self.replan {
            v.push(r.levels_view());
            v.push(r.changed_view());
        }
        // Tables with nothing to show are left out (a dataset of an older
        // taxonomy has no diagnosis; a library call records no provenance).
        v.retain(|t| {
            !t.rows.is_empty() || !matches!(t.name, "causes_by_target" | "knockouts" | "planner")
        });
        if !self.provenance.is_empty() {
            v.insert(0, self.provenance_view());
        }
        v
    }

    fn summary_line(&self) -> String {
        let s = &self.summary;
        let mut line = format!(
            "{} episodes, {} planning steps, {} run(s): {}.",
            s.episodes,
            s.steps,
            s.runs.len(),
            s.runs.join(", ")
        );
        if s.excluded > 0 {
            let _ = write!(
                line,
                " {} episode(s) ended in an infrastructure error (an incomplete file, an unreachable VLM, an interruption): \
                 they say nothing about the method and are left out of every success rate and test; they are counted under root causes.",
                s.excluded
            );
        }
        if s.unknown_success > 0 {
            let _ = write!(
                line,
                " {} episode(s) are of unknown success (recorded at the MCP boundary without a success rule: \
                 `proxy mcp --success-tool TOOL` or `--success-pointer`): they are left out of every success rate, test and root cause.",
                s.unknown_success
            );
        }
        if s.incomplete > 0 {
            let _ = write!(
                line,
                " {} of them are incomplete files (no outcome or damaged).",
                s.incomplete
            );
        }
        if s.skipped > 0 {
            let _ = write!(
                line,
                " {} file(s) could not be read and are not included (see dataset.json).",
                s.skipped
            );
        }
        line
    }

    /// `report.md`.
    pub fn markdown(&self) -> String {
        let mut out = String::from("# cleartrace report\n\n");
        let _ = writeln!(out, "{}\n", self.summary_line());
        for t in self.tables() {
            let _ = writeln!(out, "## {}\n\n{}\n", t.title, t.note);
            out.push_str(&markdown_table(&t));
            out.push('\n');
        }
        out
    }

    /// `report.html`: the same tables and the charts, with no external resources.
    pub fn html(&self) -> String {
        self.html_with(&crate::pages::HtmlExtras::default())
    }

    /// `report.html` with links from Table I to the episodes and the
    /// failure examples of [`crate::pages::write_pages`].
    pub fn html_with(&self, extras: &crate::pages::HtmlExtras) -> String {
        let mut out = String::new();
        out.push_str("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>cleartrace report</title>\n<style>\n");
        out.push_str(CSS);
        out.push_str("</style>\n</head>\n<body>\n<h1>cleartrace report</h1>\n");
        let _ = writeln!(out, "<p>{}</p>", escape(&self.summary_line()));
        let charts = svg::charts(self);
        out.push_str("<nav><ul>\n");
        for t in self.tables() {
            let _ = writeln!(
                out,
                "<li><a href=\"#{}\">{}</a></li>",
                t.name,
                escape(&t.title)
            );
        }
        if !extras.examples_html.is_empty() {
            out.push_str("<li><a href=\"#examples\">Failure examples</a></li>\n");
        }
        out.push_str("</ul></nav>\n");
        for t in self.tables() {
            let _ = writeln!(
                out,
                "<section id=\"{}\">\n<h2>{}</h2>\n<p class=\"note\">{}</p>",
                t.name,
                escape(&t.title),
                escape(&t.note)
            );
            for (name, chart) in &charts {
                if *name == t.name {
                    out.push_str(chart);
                    out.push('\n');
                }
            }
            if t.name == "table1" {
                out.push_str(&html_table_linked(&t, &|row, col| {
                    let target = self.targets.get(row)?;
                    let per_level = self.methods.len().max(1);
                    let level = *self.levels.get(col.checked_sub(1)? / per_level)?;
                    let method = self.methods.get((col - 1) % per_level)?;
                    extras
                        .table1_links
                        .get(&(target.clone(), level, method.clone()))
                        .cloned()
                }));
            } else {
                out.push_str(&html_table(&t));
            }
            out.push_str("</section>\n");
        }
        out.push_str(&extras.examples_html);
        out.push_str("</body>\n</html>\n");
        out
    }

    /// One CSV per table, in tidy form (one observation per row).
    pub fn csv_tables(&self) -> Vec<(&'static str, String)> {
        let mut out = Vec::new();
        let rate_cols = ["k", "n", "rate", "lo", "hi"];
        let rate = |r: &Rate| {
            [
                r.k.to_string(),
                r.n.to_string(),
                r.rate.map_or(String::new(), |v| format!("{v:.6}")),
                format!("{:.6}", r.lo),
                format!("{:.6}", r.hi),
            ]
        };
        let lvl = |l: Option<i32>| l.map_or("all".to_string(), |l| l.to_string());
        let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.6}"));

        let mut t = CsvTable::new(["target", "level", "method"].into_iter().chain(rate_cols));
        for c in &self.table1 {
            t.row(
                [c.target.clone(), csv_level(c.level), c.method.clone()]
                    .into_iter()
                    .chain(rate(&c.rate)),
            );
        }
        out.push(("table1", t.finish()));

        let mut t = CsvTable::new(["level", "method"].into_iter().chain(rate_cols));
        for r in &self.ablation {
            t.row(
                [lvl(r.level), r.method.clone()]
                    .into_iter()
                    .chain(rate(&r.rate)),
            );
        }
        out.push(("ablation", t.finish()));

        let mut t = CsvTable::new([
            "level",
            "baseline",
            "candidate",
            "test",
            "baseline_k",
            "baseline_n",
            "candidate_k",
            "candidate_n",
            "delta",
            "only_baseline",
            "only_candidate",
            "unpaired",
            "p",
            "p_holm",
        ]);
        for c in &self.comparisons {
            let x = &c.comparison;
            t.row([
                lvl(c.level),
                c.baseline.clone(),
                c.candidate.clone(),
                match x.test {
                    TestKind::McNemar => "mcnemar",
                    TestKind::Fisher => "fisher",
                }
                .to_string(),
                x.baseline.k.to_string(),
                x.baseline.n.to_string(),
                x.candidate.k.to_string(),
                x.candidate.n.to_string(),
                x.delta().map_or(String::new(), |d| format!("{d:.6}")),
                x.baseline_only.map_or(String::new(), |v| v.to_string()),
                x.candidate_only.map_or(String::new(), |v| v.to_string()),
                x.unpaired.to_string(),
                format!("{:.6e}", x.p_value),
                format!("{:.6e}", x.p_adjusted),
            ]);
        }
        out.push(("comparisons", t.finish()));

        let mut t = CsvTable::new([
            "target",
            "method",
            "grasp_k",
            "grasp_n",
            "grasp_rate",
            "grasp_lo",
            "grasp_hi",
            "episode_k",
            "episode_n",
            "episode_rate",
            "episode_lo",
            "episode_hi",
        ]);
        for o in &self.objects {
            t.row(
                [o.target.clone(), o.method.clone()]
                    .into_iter()
                    .chain(rate(&o.grasps))
                    .chain(rate(&o.episodes)),
            );
        }
        out.push(("objects", t.finish()));

        let mut t = CsvTable::new([
            "method",
            "level",
            "root_cause",
            "count",
            "failures",
            "episodes",
        ]);
        for r in &self.root_causes {
            t.row([
                r.method.clone(),
                csv_level(r.level),
                r.root_cause.clone(),
                r.count.to_string(),
                r.failures.to_string(),
                r.episodes.to_string(),
            ]);
        }
        out.push(("root_causes", t.finish()));

        let mut t = CsvTable::new([
            "method",
            "level",
            "root_cause",
            "detail",
            "count",
            "failures",
            "episodes",
        ]);
        for r in &self.root_cause_details {
            t.row([
                r.method.clone(),
                csv_level(r.level),
                r.root_cause.clone(),
                r.detail.clone(),
                r.count.to_string(),
                r.failures.to_string(),
                r.episodes.to_string(),
            ]);
        }
        out.push(("root_cause_details", t.finish()));

        let mut t = CsvTable::new([
            "method",
            "label",
            "per_100_calls",
            "call_k",
            "call_n",
            "call_rate",
            "call_lo",
            "call_hi",
            "step_k",
            "step_n",
            "step_rate",
            "step_lo",
            "step_hi",
        ]);
        for e in &self.step_errors {
            t.row(
                [e.method.clone(), e.label.clone(), opt(e.per_100_calls)]
                    .into_iter()
                    .chain(rate(&e.per_call))
                    .chain(rate(&e.per_step)),
            );
        }
        out.push(("step_errors", t.finish()));

        let mut t = CsvTable::new(["method", "step"].into_iter().chain(rate_cols));
        for c in &self.cumulative_curve {
            t.row(
                [c.method.clone(), c.step.to_string()]
                    .into_iter()
                    .chain(rate(&c.rate)),
            );
        }
        out.push(("cumulative", t.finish()));

        let mut t = CsvTable::new(["level", "method"].into_iter().chain(rate_cols));
        for r in &self.recovery {
            t.row(
                [lvl(r.level), r.method.clone()]
                    .into_iter()
                    .chain(rate(&r.rate)),
            );
        }
        out.push(("recovery", t.finish()));

        let mut t = CsvTable::new([
            "method",
            "steps",
            "vlm_calls",
            "latency_median_s",
            "latency_p95_s",
            "latency_max_s",
            "latency_total_s",
            "tokens",
            "tokens_per_call",
            "cache_hits",
        ]);
        for c in &self.costs {
            t.row([
                c.method.clone(),
                c.steps.to_string(),
                c.vlm_calls.to_string(),
                opt(c.latency_median_s),
                opt(c.latency_p95_s),
                opt(c.latency_max_s),
                format!("{:.6}", c.latency_total_s),
                c.tokens.to_string(),
                opt(c.tokens_per_call),
                c.cache_hits.to_string(),
            ]);
        }
        out.push(("costs", t.finish()));
        if let Some(c) = &self.counterfactual {
            out.push(("counterfactual", c.csv()));
        }
        out
    }

    /// `report.json`: every table as data.
    pub fn json(&self) -> String {
        serde_json::to_string_pretty(self).expect("report serialises") + "\n"
    }
}

/// Output formats besides the always-written `report.md` and `report.html`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Csv,
    Json,
}

/// Writes the report into `dir`; returns the files written.
pub fn write_report(report: &Report, dir: &Path, formats: &[Format]) -> Result<Vec<PathBuf>> {
    write_report_with(report, dir, formats, &crate::pages::HtmlExtras::default())
}

/// [`write_report`], with the episode links and examples in `report.html`.
pub fn write_report_with(
    report: &Report,
    dir: &Path,
    formats: &[Format],
    extras: &crate::pages::HtmlExtras,
) -> Result<Vec<PathBuf>> {
    fs::create_dir_all(dir).map_err(|e| AnalyzeError::io(dir, e))?;
    let mut written = Vec::new();
    let mut put = |path: PathBuf, text: &str| -> Result<()> {
        fs::write(&path, text).map_err(|e| AnalyzeError::io(&path, e))?;
        written.push(path);
        Ok(())
    };
    put(dir.join("report.md"), &report.markdown())?;
    put(dir.join("report.html"), &report.html_with(extras))?;
    if formats.contains(&Format::Csv) {
        let csv_dir = dir.join("csv");
        fs::create_dir_all(&csv_dir).map_err(|e| AnalyzeError::io(&csv_dir, e))?;
        for (name, text) in report.csv_tables() {
            put(csv_dir.join(format!("{name}.csv")), &text)?;
        }
    }
    if formats.contains(&Format::Json) {
        put(dir.join("report.json"), &report.json())?;
    }
    Ok(written)
}

pub fn markdown_table(t: &Table) -> String {
    let mut out = String::new();
    let cell = |s: &str| s.replace('|', "\\|");
    let _ = writeln!(
        out,
        "| {} |",
        t.header
            .iter()
            .map(|h| cell(h))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    let _ = writeln!(
        out,
        "|{}|",
        t.header
            .iter()
            .enumerate()
            .map(|(i, _)| if i == 0 { "---" } else { "---:" })
            .collect::<Vec<_>>()
            .join("|")
    );
    for r in &t.rows {
        let _ = writeln!(
            out,
            "| {} |",
            r.iter().map(|c| cell(c)).collect::<Vec<_>>().join(" | ")
        );
    }
    out
}

fn html_table(t: &Table) -> String {
    html_table_linked(t, &|_, _| None)
}

/// A table whose cell (row, column) links to `href(row, column)` when given.
fn html_table_linked(t: &Table, href: &dyn Fn(usize, usize) -> Option<String>) -> String {
    // A wide table scrolls in its own box; the page never scrolls sideways.
    let mut out = String::from("<div class=\"scroll\"><table>\n<thead><tr>");
    for h in &t.header {
        let _ = write!(out, "<th>{}</th>", escape(h));
    }
    out.push_str("</tr></thead>\n<tbody>\n");
    for (ri, r) in t.rows.iter().enumerate() {
        out.push_str("<tr>");
        for (i, c) in r.iter().enumerate() {
            if i == 0 {
                let _ = write!(out, "<th scope=\"row\">{}</th>", escape(c));
            } else if let Some(h) = href(ri, i) {
                let _ = write!(out, "<td><a href=\"{}\">{}</a></td>", escape(&h), escape(c));
            } else {
                let _ = write!(out, "<td>{}</td>", escape(c));
            }
        }
        out.push_str("</tr>\n");
    }
    out.push_str("</tbody>\n</table></div>\n");
    out
}

pub fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// One CSV table in memory, written by the csv crate: fields quoted where
/// they need it (a comma, a quote, a line break), lines ended by `\n`.
pub(crate) struct CsvTable(csv::Writer<Vec<u8>>);

impl CsvTable {
    pub(crate) fn new<I, S>(header: I) -> CsvTable
    where
        I: IntoIterator<Item = S>,
        S: AsRef<[u8]>,
    {
        let mut t = CsvTable(
            csv::WriterBuilder::new()
                .terminator(csv::Terminator::Any(b'\n'))
                .from_writer(Vec::new()),
        );
        t.row(header);
        t
    }

    pub(crate) fn row<I, S>(&mut self, fields: I)
    where
        I: IntoIterator<Item = S>,
        S: AsRef<[u8]>,
    {
        // A writer into memory fails only if the memory does.
        self.0
            .write_record(fields)
            .expect("a CSV row written to memory");
    }

    pub(crate) fn finish(self) -> String {
        let bytes = self.0.into_inner().expect("a CSV table flushed to memory");
        String::from_utf8(bytes).expect("CSV of UTF-8 fields is UTF-8")
    }
}

const CSS: &str = "body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:13px}
th,td{border:1px solid #ccc;padding:3px 6px;text-align:right;white-space:nowrap}
thead th{background:#f3f3f3}
tbody th{text-align:left;font-weight:normal}
.note{color:#555;font-size:14px}
section{margin-bottom:2.5em}
.scroll{overflow-x:auto;max-width:100%}
svg{display:block;margin:0.5em 0;max-width:100%;height:auto}
p,li{overflow-wrap:anywhere}
svg text{font-family:system-ui,sans-serif}
.pair{display:flex;gap:8px;align-items:flex-start}
figure{margin:0;width:260px;font-size:12px}
figure img,.noframe{width:256px;height:auto;image-rendering:pixelated;border:1px solid #ccc}
.noframe{height:120px;display:flex;align-items:center;justify-content:center;color:#777;background:#f6f6f6;text-align:center}
.example{margin:0.5em 0 1em}
.fail{color:#b00}
";

/// Where a method stands in the report's method order (unknown ones last).
fn method_rank(methods: &[String], method: &str) -> usize {
    methods
        .iter()
        .position(|m| m == method)
        .unwrap_or(usize::MAX)
}

/// A commit named by its first 12 hex digits.
fn short(commit: &str) -> &str {
    commit.get(..12).unwrap_or(commit)
}

#[cfg(test)]
mod tests {
    use super::CsvTable;

    /// Fields that hold a comma, a quote or a line break are quoted (quotes
    /// doubled); others are written as they are; lines end in `\n`.
    #[test]
    fn csv_fields_are_quoted_where_they_need_it() {
        let mut t = CsvTable::new(["name", "note"]);
        t.row(["plain", ""]);
        t.row(["a,b", "say \"hi\""]);
        t.row(["two\nlines", "cr\rhere"]);
        assert_eq!(
            t.finish(),
            "name,note\nplain,\n\"a,b\",\"say \"\"hi\"\"\"\n\"two\nlines\",\"cr\rhere\"\n"
        );
    }
}
