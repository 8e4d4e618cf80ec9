//! Run-to-run diffs: the change in success per (target, level, method) cell,
//! per (level, method) and per method, each with an exact test (paired on
//! scenes where both sides ran the same scenes), Holm-corrected across every
//! row of the diff.

use std::collections::BTreeSet;
use std::fmt::Write as _;

use serde::Serialize;

use crate::error::Result;
use crate::query::{Dataset, Outcome};
use crate::report::{compare, order_methods};
use crate::stats::{adjust_family, Comparison, TestKind};

#[derive(Debug, Clone, Serialize)]
pub struct DiffRow {
    pub method: String,
    /// `None`: every level.
    pub level: Option<i32>,
    /// `None`: every target.
    pub target: Option<String>,
    #[serde(flatten)]
    pub comparison: Comparison,
    pub verdict: Verdict,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    Regression,
    Improvement,
    NoSignificantChange,
}

#[derive(Debug, Clone, Serialize)]
pub struct Diff {
    pub baseline: String,
    pub candidate: String,
    pub alpha: f64,
    pub rows: Vec<DiffRow>,
}

impl Diff {
    pub fn regressions(&self) -> impl Iterator<Item = &DiffRow> {
        self.rows
            .iter()
            .filter(|r| r.verdict == Verdict::Regression)
    }
    pub fn improvements(&self) -> impl Iterator<Item = &DiffRow> {
        self.rows
            .iter()
            .filter(|r| r.verdict == Verdict::Improvement)
    }

    /// Compares every cell present on both sides.
    pub fn build(baseline: &Dataset, candidate: &Dataset, alpha: f64) -> Result<Diff> {
        let (a, b) = (baseline.outcomes()?, candidate.outcomes()?);
        let in_b: BTreeSet<&str> = b.iter().map(|o| o.method.as_str()).collect();
        let methods = order_methods(
            a.iter()
                .map(|o| o.method.clone())
                .filter(|m| in_b.contains(m.as_str())),
        );
        let mut rows = Vec::new();
        for method in &methods {
            let pick =
                |v: &'_ [Outcome], level: Option<i32>, target: Option<&str>| -> Vec<Outcome> {
                    v.iter()
                        .filter(|o| {
                            &o.method == method
                                && level.is_none_or(|l| o.level == l)
                                && target.is_none_or(|t| o.target == t)
                        })
                        .cloned()
                        .collect()
                };
            let levels: BTreeSet<i32> = a
                .iter()
                .filter(|o| &o.method == method)
                .map(|o| o.level)
                .collect();
            let targets: BTreeSet<&str> = a
                .iter()
                .filter(|o| &o.method == method)
                .map(|o| o.target.as_str())
                .collect();
            let mut cells: Vec<(Option<i32>, Option<String>)> = vec![(None, None)];
            cells.extend(levels.iter().map(|&l| (Some(l), None)));
            for &l in &levels {
                cells.extend(targets.iter().map(|t| (Some(l), Some(t.to_string()))));
            }
            for (level, target) in cells {
                let (x, y) = (
                    pick(&a, level, target.as_deref()),
                    pick(&b, level, target.as_deref()),
                );
                if x.is_empty() || y.is_empty() {
                    continue;
                }
                let (xr, yr): (Vec<&Outcome>, Vec<&Outcome>) =
                    (x.iter().collect(), y.iter().collect());
                rows.push(DiffRow {
                    method: method.clone(),
                    level,
                    target,
                    comparison: compare(&xr, &yr),
                    verdict: Verdict::NoSignificantChange,
                });
            }
        }
        adjust_family(
            &mut rows
                .iter_mut()
                .map(|r| &mut r.comparison)
                .collect::<Vec<_>>(),
        );
        for r in &mut rows {
            let d = r.comparison.delta().unwrap_or(0.0);
            if r.comparison.p_adjusted < alpha {
                r.verdict = if d < 0.0 {
                    Verdict::Regression
                } else if d > 0.0 {
                    Verdict::Improvement
                } else {
                    Verdict::NoSignificantChange
                };
            }
        }
        Ok(Diff {
            baseline: baseline.path.display().to_string(),
            candidate: candidate.path.display().to_string(),
            alpha,
            rows,
        })
    }

    /// The text `analyze diff` prints.
    pub fn text(&self, all_cells: bool) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "baseline  {}\ncandidate {}\n",
            self.baseline, self.candidate
        );
        let _ = writeln!(
            out,
            "{:<10} {:<5} {:<18} {:<8} {:>22} {:>22} {:>7} {:>11} {:>8} {:>8}  verdict",
            "method",
            "level",
            "target",
            "test",
            "baseline",
            "candidate",
            "change",
            "discordant",
            "p",
            "p(Holm)"
        );
        for r in &self.rows {
            if !all_cells && r.target.is_some() && r.verdict == Verdict::NoSignificantChange {
                continue;
            }
            let c = &r.comparison;
            let _ = writeln!(
                out,
                "{:<10} {:<5} {:<18} {:<8} {:>22} {:>22} {:>+7.2} {:>11} {:>8.3} {:>8.3}  {}",
                r.method,
                r.level.map_or("all".into(), |l| format!("L{l}")),
                r.target.as_deref().unwrap_or("all"),
                match c.test {
                    TestKind::McNemar => "mcnemar",
                    TestKind::Fisher => "fisher",
                },
                c.baseline.cell(),
                c.candidate.cell(),
                c.delta().unwrap_or(0.0),
                match (c.baseline_only, c.candidate_only) {
                    (Some(b), Some(k)) => format!("-{b} +{k}"),
                    _ => "-".into(),
                },
                c.p_value,
                c.p_adjusted,
                match r.verdict {
                    Verdict::Regression => "REGRESSION",
                    Verdict::Improvement => "improvement",
                    Verdict::NoSignificantChange => "",
                }
            );
        }
        let (reg, imp) = (self.regressions().count(), self.improvements().count());
        let _ = writeln!(
            out,
            "\n{reg} significant regression(s), {imp} significant improvement(s) at alpha = {} after Holm correction over {} comparisons.",
            self.alpha,
            self.rows.len()
        );
        if !all_cells {
            let _ = writeln!(
                out,
                "Per-target cells without a significant change are hidden; --all shows them."
            );
        }
        out
    }
}
