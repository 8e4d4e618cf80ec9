//! The report: every table of `report.md` / `report.html` as data, computed
//! from a dataset by the Polars queries in [`crate::query`] and the tests in
//! [`crate::stats`].

use std::collections::{BTreeMap, BTreeSet};

use serde::Serialize;

use crate::error::Result;
use crate::query::{Costs, Dataset, Outcome};
use crate::stats::{adjust_family, Comparison, Rate};
use crate::taxonomy::ROOT_CAUSES;

/// The planning steps at which cumulative success is tabulated.
pub const CUMULATIVE_STEPS: [i32; 8] = [1, 2, 3, 5, 10, 15, 20, 40];

/// A level in `report.json`: null for the 0 a null `level` is read as.
fn known_level<S: serde::Serializer>(l: &i32, s: S) -> std::result::Result<S::Ok, S::Error> {
    if *l > 0 {
        s.serialize_i32(*l)
    } else {
        s.serialize_none()
    }
}

/// A target in `report.json`: null for the empty name a null `target` is read as.
fn known_target<S: serde::Serializer>(t: &str, s: S) -> std::result::Result<S::Ok, S::Error> {
    if t.is_empty() {
        s.serialize_none()
    } else {
        s.serialize_str(t)
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub runs: Vec<String>,
    pub episodes: u64,
    /// Episodes whose root cause is `infrastructure_error`: left out of
    /// every success rate and test.
    pub excluded: u64,
    /// Episodes whose success nobody could tell (`success` null: recorded
    /// at the MCP boundary without a success rule): left out of every
    /// success rate and test, and said so.
    pub unknown_success: u64,
    pub steps: u64,
    pub incomplete: u64,
    pub skipped: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct CellRate {
    /// Null when the recordings do not name it (read from a null `target`).
    #[serde(serialize_with = "known_target")]
    pub target: String,
    /// Null when the recordings do not say (read from a null `level`).
    #[serde(serialize_with = "known_level")]
    pub level: i32,
    pub method: String,
    #[serde(flatten)]
    pub rate: Rate,
}

#[derive(Debug, Clone, Serialize)]
pub struct LevelRate {
    /// `None`: all levels.
    pub level: Option<i32>,
    pub method: String,
    #[serde(flatten)]
    pub rate: Rate,
}

#[derive(Debug, Clone, Serialize)]
pub struct MethodComparison {
    /// `None`: all levels.
    pub level: Option<i32>,
    pub baseline: String,
    pub candidate: String,
    #[serde(flatten)]
    pub comparison: Comparison,
}

#[derive(Debug, Clone, Serialize)]
pub struct ObjectRate {
    /// Null when the recordings do not name it (read from a null `target`).
    #[serde(serialize_with = "known_target")]
    pub target: String,
    pub method: String,
    /// Grasp steps whose feedback reported success.
    pub grasps: Rate,
    /// Episodes that succeeded.
    pub episodes: Rate,
}

#[derive(Debug, Clone, Serialize)]
pub struct RootCauseCount {
    pub method: String,
    /// Null when the recordings do not say (read from a null `level`).
    #[serde(serialize_with = "known_level")]
    pub level: i32,
    pub root_cause: String,
    pub count: u64,
    /// Failed episodes of the (method, level) group.
    pub failures: u64,
    /// Episodes of the group, failed or not.
    pub episodes: u64,
}

/// Failed episodes whose root cause has a detail (`target_secured`, ...).
#[derive(Debug, Clone, Serialize)]
pub struct RootCauseDetailCount {
    pub method: String,
    /// Null when the recordings do not say (read from a null `level`).
    #[serde(serialize_with = "known_level")]
    pub level: i32,
    pub root_cause: String,
    pub detail: String,
    pub count: u64,
    /// Failed episodes of the (method, level) group.
    pub failures: u64,
    /// Episodes of the group.
    pub episodes: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct StepErrorRate {
    pub method: String,
    pub label: String,
    /// Steps with the label among steps with a VLM call, over the VLM calls.
    pub per_call: Rate,
    /// `per_call` as a rate per 100 VLM calls (absent without calls).
    pub per_100_calls: Option<f64>,
    /// Steps with the label among all planning steps.
    pub per_step: Rate,
}

#[derive(Debug, Clone, Serialize)]
pub struct CumulativeRate {
    pub method: String,
    /// Success within this many planning steps.
    pub step: i32,
    #[serde(flatten)]
    pub rate: Rate,
}

#[derive(Debug, Clone, Serialize)]
pub struct RecoveryRate {
    /// `None`: all levels.
    pub level: Option<i32>,
    pub method: String,
    /// Episodes that succeeded among those that received a failure feedback.
    #[serde(flatten)]
    pub rate: Rate,
}

#[derive(Debug, Clone, Serialize)]
pub struct CostRow {
    pub method: String,
    pub steps: u64,
    pub vlm_calls: u64,
    pub latency_median_s: Option<f64>,
    pub latency_p95_s: Option<f64>,
    pub latency_max_s: Option<f64>,
    pub latency_total_s: f64,
    pub tokens: u64,
    pub tokens_per_call: Option<f64>,
    pub calls_with_usage: u64,
    pub cache_hits: u64,
}

/// Everything a report shows.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub summary: Summary,
    /// The thresholds the dataset's root causes and labels were derived with.
    pub taxonomy: crate::taxonomy::TaxonomyConfig,
    /// The version of the rules the dataset was exported with.
    pub taxonomy_version: u32,
    /// The rules' agreement with the blind judgements
    /// (`fixtures/taxonomy/blind/`), when the dataset used the version and
    /// the default thresholds it was measured for.
    pub taxonomy_agreement: Option<crate::agreement::BlindAgreement>,
    pub methods: Vec<String>,
    pub levels: Vec<i32>,
    pub targets: Vec<String>,
    /// The method the others are compared with (`full` when present).
    pub baseline: Option<String>,
    pub table1: Vec<CellRate>,
    pub ablation: Vec<LevelRate>,
    pub comparisons: Vec<MethodComparison>,
    pub objects: Vec<ObjectRate>,
    pub root_causes: Vec<RootCauseCount>,
    /// Root causes with their detail: among them the knock-outs of an
    /// episode whose target was lifted and held (`target_secured`).
    pub root_cause_details: Vec<RootCauseDetailCount>,
    pub step_errors: Vec<StepErrorRate>,
    pub cumulative: Vec<CumulativeRate>,
    pub cumulative_curve: Vec<CumulativeRate>,
    pub recovery: Vec<RecoveryRate>,
    pub costs: Vec<CostRow>,
    /// Decisive steps of the failures, when `analyze counterfactual` ran.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub counterfactual: Option<crate::counterfactual::Counterfactual>,
    /// What a new planner changed, when the report is of a `replay
    /// --replan` output (its `replan.json`).
    pub replan: Option<crate::replan::Replanned>,
    /// The planners of the episodes (`heuristic`, `vlm`, ...), sorted.
    pub planners: Vec<String>,
    /// What made the report: version, revision, command line, date (set by
    /// the command line; empty for a report built as a library call).
    pub provenance: Vec<(String, String)>,
    /// The episodes and knock-outs the diagnosis tables are counted from.
    #[serde(skip)]
    pub diag_episodes: Vec<crate::query::DiagEpisode>,
    #[serde(skip)]
    pub diag_knockouts: Vec<crate::query::DiagKnockout>,
}

/// Methods in the paper's order, then any others alphabetically.
pub fn order_methods(set: impl IntoIterator<Item = String>) -> Vec<String> {
    let known = ["full", "no-replan", "no-vlm"];
    let mut v: Vec<String> = set
        .into_iter()
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    v.sort_by_key(|m| {
        (
            known.iter().position(|k| k == m).unwrap_or(known.len()),
            m.clone(),
        )
    });
    v
}

/// Pairs two sides' episodes on (target, level, scene): the k-th episode of
/// a scene on one side with the k-th on the other, in run and episode
/// order. Returns the pairs and the number of episodes left without a partner.
pub fn pair_on_scenes(a: &[&Outcome], b: &[&Outcome]) -> (Vec<(bool, bool)>, u64) {
    type Key<'a> = (&'a str, i32, &'a str);
    fn group<'a>(v: &[&'a Outcome]) -> BTreeMap<Key<'a>, Vec<bool>> {
        let mut m: BTreeMap<Key<'a>, Vec<bool>> = BTreeMap::new();
        for o in v {
            m.entry((o.target.as_str(), o.level, o.scene.as_str()))
                .or_default()
                .push(o.success);
        }
        m
    }
    let (ga, gb) = (group(a), group(b));
    let mut pairs = Vec::new();
    for (key, va) in &ga {
        if let Some(vb) = gb.get(key) {
            pairs.extend(va.iter().copied().zip(vb.iter().copied()));
        }
    }
    let unpaired = (a.len() + b.len() - 2 * pairs.len()) as u64;
    (pairs, unpaired)
}

/// Compares `candidate` with `baseline`: the exact McNemar test on the
/// episodes paired on scenes when at least half of the smaller side is
/// paired (the unpaired ones are left out and counted), else Fisher's exact
/// test on all episodes.
pub fn compare(baseline: &[&Outcome], candidate: &[&Outcome]) -> Comparison {
    let (pairs, unpaired) = pair_on_scenes(baseline, candidate);
    if !pairs.is_empty() && 2 * pairs.len() >= baseline.len().min(candidate.len()) {
        let mut c = Comparison::paired(&pairs);
        c.unpaired = unpaired;
        return c;
    }
    let rate = |v: &[&Outcome]| {
        Rate::new(
            v.iter().filter(|o| o.success).count() as u64,
            v.len() as u64,
        )
    };
    Comparison::unpaired(rate(baseline), rate(candidate))
}

impl Report {
    /// Runs every query and test over the dataset.
    pub fn build(ds: &Dataset) -> Result<Report> {
        let m = &ds.manifest;
        let summary = Summary {
            runs: m.runs.iter().map(|r| r.name.clone()).collect(),
            episodes: m.episodes(),
            excluded: ds.infrastructure_errors()?,
            unknown_success: ds.unknown_success()?,
            steps: m.steps(),
            incomplete: m.runs.iter().map(|r| r.incomplete).sum(),
            skipped: m.runs.iter().map(|r| r.skipped.len() as u64).sum(),
        };
        let cells = ds.success_cells()?;
        let outcomes = ds.outcomes()?;
        let methods = order_methods(cells.iter().map(|c| c.method.clone()));
        let levels: Vec<i32> = cells
            .iter()
            .map(|c| c.level)
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect();
        let targets: Vec<String> = cells
            .iter()
            .map(|c| c.target.clone())
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect();
        let baseline = methods.first().cloned();

        let table1 = cells
            .iter()
            .map(|c| CellRate {
                target: c.target.clone(),
                level: c.level,
                method: c.method.clone(),
                rate: Rate::new(c.k, c.n),
            })
            .collect();

        let (ablation, comparisons) =
            ablation_and_comparisons(&outcomes, &methods, &levels, baseline.as_deref());
        let objects = object_rates(&ds.grasps()?, &outcomes, &targets, &methods);
        let root_causes = root_cause_counts(&ds.root_causes()?, &outcomes, &methods, &levels);
        let root_cause_details = root_cause_detail_counts(ds.root_cause_details()?, &root_causes);
        let costs_raw: Vec<Costs> = ds.planner_costs()?;
        let step_errors = step_error_rates(ds.step_labels()?, &costs_raw, &methods);
        let (by_step, totals) = ds.steps_to_success()?;
        let (cumulative, cumulative_curve) = cumulative_rates(&by_step, &totals, &methods);
        let recovery = recovery_rates(&ds.recovery()?, &methods, &levels);
        let costs = cost_rows(&costs_raw, &methods);

        let (diag_episodes, diag_knockouts) = ds.diagnosis()?;
        let planners: Vec<String> = diag_episodes
            .iter()
            .map(|e| e.planner.clone())
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect();
        Ok(Report {
            summary,
            taxonomy: m.taxonomy.clone(),
            taxonomy_version: m.taxonomy_version,
            taxonomy_agreement: crate::agreement::committed(m.taxonomy_version)
                .filter(|_| m.taxonomy == crate::taxonomy::TaxonomyConfig::default()),
            methods,
            levels,
            targets,
            baseline,
            table1,
            ablation,
            comparisons,
            objects,
            root_causes,
            root_cause_details,
            step_errors,
            cumulative,
            cumulative_curve,
            recovery,
            costs,
            counterfactual: None,
            replan: None,
            planners,
            provenance: Vec::new(),
            diag_episodes,
            diag_knockouts,
        })
    }

    /// The rate of one Table I cell.
    pub fn cell(&self, target: &str, level: i32, method: &str) -> Option<&Rate> {
        self.table1
            .iter()
            .find(|c| c.target == target && c.level == level && c.method == method)
            .map(|c| &c.rate)
    }

    /// The success rate of a method at a level (`None`: all levels).
    pub fn level_rate(&self, level: Option<i32>, method: &str) -> Option<&Rate> {
        self.ablation
            .iter()
            .find(|r| r.level == level && r.method == method)
            .map(|r| &r.rate)
    }
}

/// The episodes of one method (and level, or all levels).
fn select<'a>(outcomes: &'a [Outcome], method: &str, level: Option<i32>) -> Vec<&'a Outcome> {
    outcomes
        .iter()
        .filter(|o| o.method == method && level.is_none_or(|l| o.level == l))
        .collect()
}

/// Success per method and level (the ablation), and every method against
/// the baseline per level and pooled, Holm-corrected within each family.
fn ablation_and_comparisons(
    outcomes: &[Outcome],
    methods: &[String],
    levels: &[i32],
    baseline: Option<&str>,
) -> (Vec<LevelRate>, Vec<MethodComparison>) {
    let mut ablation = Vec::new();
    let mut comparisons = Vec::new();
    for level in levels.iter().copied().map(Some).chain([None]) {
        for method in methods {
            let v = select(outcomes, method, level);
            let k = v.iter().filter(|o| o.success).count() as u64;
            ablation.push(LevelRate {
                level,
                method: method.clone(),
                rate: Rate::new(k, v.len() as u64),
            });
        }
        if let Some(base) = baseline {
            let b = select(outcomes, base, level);
            for method in methods.iter().skip(1) {
                let c = select(outcomes, method, level);
                if b.is_empty() || c.is_empty() {
                    continue;
                }
                comparisons.push(MethodComparison {
                    level,
                    baseline: base.to_string(),
                    candidate: method.clone(),
                    comparison: compare(&b, &c),
                });
            }
        }
    }
    // Two families: the pooled comparisons, and the per-level ones (a
    // pooled row restates its levels, so one family would count the
    // same evidence twice).
    for pooled in [true, false] {
        adjust_family(
            &mut comparisons
                .iter_mut()
                .filter(|c| c.level.is_none() == pooled)
                .map(|c| &mut c.comparison)
                .collect::<Vec<_>>(),
        );
    }
    (ablation, comparisons)
}

/// Grasp and episode success per target and method.
fn object_rates(
    grasps: &[crate::query::GraspCount],
    outcomes: &[Outcome],
    targets: &[String],
    methods: &[String],
) -> Vec<ObjectRate> {
    let mut objects = Vec::new();
    for target in targets {
        for method in methods {
            let eps: Vec<&Outcome> = outcomes
                .iter()
                .filter(|o| &o.target == target && &o.method == method)
                .collect();
            if eps.is_empty() {
                continue;
            }
            let (n, k) = grasps
                .iter()
                .find(|g| &g.target == target && &g.method == method)
                .map_or((0, 0), |g| (g.n, g.k));
            let ek = eps.iter().filter(|o| o.success).count() as u64;
            objects.push(ObjectRate {
                target: target.clone(),
                method: method.clone(),
                grasps: Rate::new(k, n),
                episodes: Rate::new(ek, eps.len() as u64),
            });
        }
    }
    objects
}

/// Root causes per method and level, in the taxonomy's order, with the
/// group's failures and episodes (infrastructure errors included).
fn root_cause_counts(
    rc: &[crate::query::RootCauseGroup],
    outcomes: &[Outcome],
    methods: &[String],
    levels: &[i32],
) -> Vec<RootCauseCount> {
    let mut root_causes = Vec::new();
    for method in methods {
        for &level in levels {
            let group: Vec<&crate::query::RootCauseGroup> = rc
                .iter()
                .filter(|r| &r.method == method && r.level == level)
                .collect();
            let failures: u64 = group.iter().map(|r| r.n).sum();
            // Every episode of the group, infrastructure errors included.
            let episodes = failures
                + select(outcomes, method, Some(level))
                    .iter()
                    .filter(|o| o.success)
                    .count() as u64;
            let mut causes: Vec<&str> = ROOT_CAUSES.to_vec();
            for r in &group {
                if !causes.contains(&r.root_cause.as_str()) {
                    causes.push(r.root_cause.as_str());
                }
            }
            for cause in causes {
                let count = group
                    .iter()
                    .find(|r| r.root_cause == cause)
                    .map_or(0, |r| r.n);
                if count > 0 {
                    root_causes.push(RootCauseCount {
                        method: method.clone(),
                        level,
                        root_cause: cause.to_string(),
                        count,
                        failures,
                        episodes,
                    });
                }
            }
        }
    }
    root_causes
}

/// The details of every root cause, each with its group's totals.
fn root_cause_detail_counts(
    details: Vec<crate::query::RootCauseDetailGroup>,
    root_causes: &[RootCauseCount],
) -> Vec<RootCauseDetailCount> {
    details
        .into_iter()
        .map(|d| {
            let group = root_causes
                .iter()
                .find(|r| r.method == d.method && r.level == d.level);
            RootCauseDetailCount {
                failures: group.map_or(0, |g| g.failures),
                episodes: group.map_or(0, |g| g.episodes),
                method: d.method,
                level: d.level,
                root_cause: d.root_cause,
                detail: d.detail,
                count: d.n,
            }
        })
        .collect()
}

/// Step-error labels per planner call and per step, in method order.
fn step_error_rates(
    labels: Vec<crate::query::LabelCount>,
    costs: &[Costs],
    methods: &[String],
) -> Vec<StepErrorRate> {
    let mut step_errors: Vec<StepErrorRate> = labels
        .into_iter()
        .map(|l| {
            let c = costs.iter().find(|c| c.method == l.method);
            let (calls, steps) = c.map_or((0, 0), |c| (c.calls, c.steps));
            StepErrorRate {
                per_call: Rate::new(l.with_call.min(calls), calls),
                per_100_calls: (calls > 0).then(|| 100.0 * l.with_call as f64 / calls as f64),
                per_step: Rate::new(l.all.min(steps), steps),
                method: l.method,
                label: l.label,
            }
        })
        .collect();
    step_errors.sort_by(|a, b| {
        let pos = |m: &str| methods.iter().position(|x| x == m);
        (pos(&a.method), &a.label).cmp(&(pos(&b.method), &b.label))
    });
    step_errors
}

/// Success within a number of planning steps: at the report's fixed steps,
/// and at every step up to the longest success (the curve).
fn cumulative_rates(
    by_step: &BTreeMap<String, BTreeMap<i32, u64>>,
    totals: &BTreeMap<String, u64>,
    methods: &[String],
) -> (Vec<CumulativeRate>, Vec<CumulativeRate>) {
    let mut cumulative = Vec::new();
    let mut cumulative_curve = Vec::new();
    for method in methods {
        let n = totals.get(method).copied().unwrap_or(0);
        let hist = by_step.get(method).cloned().unwrap_or_default();
        let max_step = hist.keys().copied().max().unwrap_or(1).max(1);
        let within = |s: i32| hist.range(..=s).map(|(_, v)| *v).sum::<u64>();
        for s in CUMULATIVE_STEPS {
            cumulative.push(CumulativeRate {
                method: method.clone(),
                step: s,
                rate: Rate::new(within(s), n),
            });
        }
        for s in 1..=max_step {
            cumulative_curve.push(CumulativeRate {
                method: method.clone(),
                step: s,
                rate: Rate::new(within(s), n),
            });
        }
    }
    (cumulative, cumulative_curve)
}

/// Episodes that still succeeded after a failure feedback, per method and
/// level and pooled.
fn recovery_rates(
    rec: &[crate::query::RecoveryGroup],
    methods: &[String],
    levels: &[i32],
) -> Vec<RecoveryRate> {
    let mut recovery = Vec::new();
    for method in methods {
        let mine: Vec<_> = rec.iter().filter(|r| &r.method == method).collect();
        for &level in levels {
            if let Some(r) = mine.iter().find(|r| r.level == level) {
                recovery.push(RecoveryRate {
                    level: Some(level),
                    method: method.clone(),
                    rate: Rate::new(r.k, r.n),
                });
            }
        }
        let (n, k) = mine.iter().fold((0, 0), |(n, k), r| (n + r.n, k + r.k));
        recovery.push(RecoveryRate {
            level: None,
            method: method.clone(),
            rate: Rate::new(k, n),
        });
    }
    recovery
}

/// The planner's calls, latencies and tokens, in method order.
fn cost_rows(costs: &[Costs], methods: &[String]) -> Vec<CostRow> {
    methods
        .iter()
        .filter_map(|m| costs.iter().find(|c| &c.method == m))
        .map(|c| CostRow {
            method: c.method.clone(),
            steps: c.steps,
            vlm_calls: c.calls,
            latency_median_s: c.latency_median_s,
            latency_p95_s: c.latency_p95_s,
            latency_max_s: c.latency_max_s,
            latency_total_s: c.latency_total_s,
            tokens: c.tokens,
            tokens_per_call: (c.calls_with_usage > 0)
                .then(|| c.tokens as f64 / c.calls_with_usage as f64),
            calls_with_usage: c.calls_with_usage,
            cache_hits: c.cache_hits,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stats::TestKind;

    fn o(scene: &str, success: bool) -> Outcome {
        Outcome {
            method: "m".into(),
            level: 1,
            target: "mug".into(),
            scene: scene.into(),
            run: "r".into(),
            episode_id: scene.into(),
            success,
        }
    }

    #[test]
    fn identical_scenes_pair_and_partial_overlap_leaves_the_rest_out() {
        let a = [o("s1", true), o("s2", true), o("s3", false), o("s4", true)];
        let b = [o("s1", false), o("s2", true), o("s3", false), o("s5", true)];
        let (ra, rb): (Vec<&Outcome>, Vec<&Outcome>) = (a.iter().collect(), b.iter().collect());
        let c = compare(&ra, &rb);
        assert_eq!(c.test, TestKind::McNemar);
        assert_eq!(
            (c.baseline_only, c.candidate_only, c.unpaired),
            (Some(1), Some(0), 2)
        );
        assert_eq!((c.baseline.n, c.candidate.n), (3, 3));
    }

    #[test]
    fn different_scenes_fall_back_to_fisher() {
        let a = [o("s1", true), o("s2", true)];
        let b = [o("t1", false), o("t2", false)];
        let (ra, rb): (Vec<&Outcome>, Vec<&Outcome>) = (a.iter().collect(), b.iter().collect());
        let c = compare(&ra, &rb);
        assert_eq!(c.test, TestKind::Fisher);
        assert_eq!(
            (c.baseline.k, c.baseline.n, c.candidate.k, c.candidate.n),
            (2, 2, 0, 2)
        );
    }

    #[test]
    fn the_same_scene_id_under_another_target_is_another_scene() {
        let a = [o("s1", true)];
        let mut other = o("s1", false);
        other.target = "apple".into();
        let b = [other];
        let (pairs, unpaired) =
            pair_on_scenes(&a.iter().collect::<Vec<_>>(), &b.iter().collect::<Vec<_>>());
        assert!(pairs.is_empty());
        assert_eq!(unpaired, 2);
    }

    #[test]
    fn methods_follow_the_paper_order() {
        let m = order_methods(["no-vlm", "custom", "full", "no-replan"].map(String::from));
        assert_eq!(m, ["full", "no-replan", "no-vlm", "custom"]);
    }
}
