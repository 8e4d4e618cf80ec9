//! The result of `cleartrace replay --replan` (`replan.json` in its output
//! directory), and the report's tables of it: what a new planner or prompt
//! would have kept, fixed and broken, per level, with exact McNemar tests on
//! the fixed and broken episodes.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{AnalyzeError, Result};
use crate::render::{p_value, Table, MCNEMAR_MIN_DISCORDANT};
use crate::stats::{holm, mcnemar_exact};

/// Largest `replan.json` read (bytes).
pub const MAX_BYTES: u64 = 64 << 20;

/// A re-planned run: the new planner, its prompt, and every episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Replanned {
    pub planner: String,
    pub prompt: String,
    pub episodes: Vec<ReplannedEpisode>,
}

/// One re-planned episode, as `replay --replan` wrote it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplannedEpisode {
    pub source: String,
    pub episode_id: String,
    pub method: String,
    pub scene: String,
    pub level: u8,
    /// `kept`, `changed_same_outcome`, `fixed` or `broken`.
    pub verdict: String,
    pub recorded_success: bool,
    pub success: bool,
    pub termination: String,
    pub changed_step: Option<u32>,
    pub recorded_action: Option<String>,
    pub new_action: Option<String>,
    pub path: Option<String>,
    pub planner_calls: u32,
    pub steps_simulated: u32,
    pub steps_full_run: u32,
    /// A recording made outside the simulation: the step from whose
    /// observation the simulation carried it on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub simulated_from_step: Option<u32>,
}

const VERDICTS: [(&str, &str); 4] = [
    ("kept", "kept"),
    ("changed_same_outcome", "changed, same outcome"),
    ("fixed", "fixed"),
    ("broken", "broken"),
];

impl Replanned {
    /// Reads a `replan.json`, refusing one larger than [`MAX_BYTES`].
    pub fn read(path: &Path) -> Result<Replanned> {
        let r: Replanned = crate::error::read_json(path, MAX_BYTES, "replan.json")?;
        if let Some(e) = r
            .episodes
            .iter()
            .find(|e| !VERDICTS.iter().any(|(k, _)| *k == e.verdict))
        {
            return Err(AnalyzeError::Input {
                path: path.to_path_buf(),
                message: format!("{}: unknown verdict {:?}", e.episode_id, e.verdict),
            });
        }
        Ok(r)
    }

    fn count(rs: &[&ReplannedEpisode], verdict: &str) -> u64 {
        rs.iter().filter(|r| r.verdict == verdict).count() as u64
    }

    /// Per level and over all: the verdicts, the exact McNemar test on the
    /// fixed and broken episodes (Holm-corrected across levels), and the
    /// cost against a full new run.
    pub fn levels_view(&self) -> Table {
        let mut levels: Vec<u8> = self.episodes.iter().map(|e| e.level).collect();
        levels.sort_unstable();
        levels.dedup();
        let groups: Vec<(String, Vec<&ReplannedEpisode>)> = levels
            .iter()
            .map(|l| {
                (
                    format!("L{l}"),
                    self.episodes.iter().filter(|e| e.level == *l).collect(),
                )
            })
            .collect();
        let p: Vec<f64> = groups
            .iter()
            .map(|(_, rs)| mcnemar_exact(Self::count(rs, "fixed"), Self::count(rs, "broken")))
            .collect();
        let holm = holm(&p);
        let row = |name: &str, rs: &[&ReplannedEpisode], p: f64, holm: Option<f64>| {
            let mut row = vec![name.to_string(), rs.len().to_string()];
            row.extend(VERDICTS.iter().map(|(k, _)| Self::count(rs, k).to_string()));
            row.push(p_value(p));
            row.push(holm.map_or("-".into(), p_value));
            let simulated: u64 = rs.iter().map(|r| u64::from(r.steps_simulated)).sum();
            let full: u64 = rs.iter().map(|r| u64::from(r.steps_full_run)).sum();
            row.push(
                rs.iter()
                    .map(|r| u64::from(r.planner_calls))
                    .sum::<u64>()
                    .to_string(),
            );
            row.push(format!("{simulated} of {full}"));
            row
        };
        let mut rows: Vec<Vec<String>> = groups
            .iter()
            .enumerate()
            .map(|(i, (name, rs))| row(name, rs, p[i], Some(holm[i])))
            .collect();
        let all: Vec<&ReplannedEpisode> = self.episodes.iter().collect();
        let (fixed, broken) = (Self::count(&all, "fixed"), Self::count(&all, "broken"));
        rows.push(row("all", &all, mcnemar_exact(fixed, broken), None));
        let mut note = format!(
            "`replay --replan` with {}, prompt {}: each recorded episode asked again at every step; the recorded step stands while the new planner chooses the same action, and the episode is simulated from the first step that differs. Kept: every action the same; fixed: a failure became a success; broken: a success became a failure. The exact McNemar test is on the fixed and broken episodes (the discordant pairs), Holm-corrected across levels. Steps simulated are against those a full new run would simulate.",
            self.planner, self.prompt
        );
        let simulated = self
            .episodes
            .iter()
            .filter(|e| e.simulated_from_step.is_some())
            .count();
        if simulated > 0 {
            note.push_str(&format!(
                " {simulated} of the episodes were recorded outside the simulation: each was carried on in the simulation from its first changed step (the objects where that step observed them, the robot at home), so its fixed or broken compares a real outcome with a simulated one."
            ));
        }
        if let Some(few) = self.too_few_discordant() {
            note.push(' ');
            note.push_str(&few);
        }
        let mut header = vec!["level".to_string(), "episodes".to_string()];
        header.extend(VERDICTS.iter().map(|(_, h)| h.to_string()));
        header.extend(
            ["McNemar p", "p (Holm)", "planner calls", "steps simulated"]
                .iter()
                .map(|s| s.to_string()),
        );
        Table {
            name: "replan",
            title: "Re-planning: what the new planner changes".into(),
            note,
            header,
            rows,
        }
    }

    /// Why no test can tell the planners apart, when fewer episodes were
    /// fixed or broken than an exact McNemar test needs.
    pub fn too_few_discordant(&self) -> Option<String> {
        let all: Vec<&ReplannedEpisode> = self.episodes.iter().collect();
        let n = Self::count(&all, "fixed") + Self::count(&all, "broken");
        (n < MCNEMAR_MIN_DISCORDANT).then(|| format!(
            "{n} discordant episode(s) (fixed plus broken): fewer than the {MCNEMAR_MIN_DISCORDANT} an exact McNemar test needs to reach p < 0.05, so the planners cannot be told apart on these episodes."
        ))
    }

    /// Every episode whose actions changed: its verdict, the first changed
    /// step and both actions.
    pub fn changed_view(&self) -> Table {
        let rows = self
            .episodes
            .iter()
            .filter(|e| e.verdict != "kept")
            .map(|e| {
                vec![
                    e.episode_id.clone(),
                    format!("L{}", e.level),
                    VERDICTS
                        .iter()
                        .find(|(k, _)| *k == e.verdict)
                        .map_or(e.verdict.as_str(), |(_, h)| h)
                        .to_string(),
                    e.changed_step.map_or("-".into(), |s| s.to_string()),
                    e.recorded_action.clone().unwrap_or_else(|| "-".into()),
                    e.new_action.clone().unwrap_or_else(|| "-".into()),
                    match e.simulated_from_step {
                        Some(k) => format!("{} (simulated from step {k})", e.termination),
                        None => e.termination.clone(),
                    },
                ]
            })
            .collect();
        Table {
            name: "replan_changed",
            title: "Re-planning: the episodes that changed".into(),
            note: "The first step whose action differs from the recording's, the recorded and the new action there, and how the re-planned episode ended (in the simulation, from the step named, for an episode recorded outside it).".into(),
            header: [
                "episode",
                "level",
                "verdict",
                "changed at step",
                "recorded action",
                "new action",
                "termination",
            ]
            .iter()
            .map(|s| s.to_string())
            .collect(),
            rows,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(level: u8, verdict: &str) -> ReplannedEpisode {
        ReplannedEpisode {
            source: "a.mcap".into(),
            episode_id: format!("e-{level}-{verdict}"),
            method: "full".into(),
            scene: "s".into(),
            level,
            verdict: verdict.into(),
            recorded_success: verdict == "broken",
            success: verdict == "fixed",
            termination: "success".into(),
            changed_step: (verdict != "kept").then_some(1),
            recorded_action: Some("grasp()".into()),
            new_action: Some("push(left, 0.05)".into()),
            path: None,
            planner_calls: 2,
            steps_simulated: 1,
            steps_full_run: 3,
            simulated_from_step: None,
        }
    }

    #[test]
    fn the_levels_table_counts_verdicts_tests_the_discordant_pairs_and_sums_costs() {
        let mut episodes: Vec<ReplannedEpisode> = (0..7).map(|_| episode(3, "fixed")).collect();
        episodes.push(episode(3, "kept"));
        episodes.push(episode(1, "broken"));
        let r = Replanned {
            planner: "lookahead".into(),
            prompt: "adaclear-v1".into(),
            episodes,
        };
        let t = r.levels_view();
        assert_eq!(t.rows.len(), 3);
        assert_eq!(t.rows[0][..7], ["L1", "1", "0", "0", "0", "1", "1.000"]);
        // 7 fixed, 0 broken: p = 2 / 2^7.
        assert_eq!(t.rows[1][..7], ["L3", "8", "1", "0", "7", "0", "0.016"]);
        assert_eq!(t.rows[2][0], "all");
        assert_eq!(t.rows[2][7], "-");
        assert_eq!(t.rows[2][8], "18");
        assert_eq!(t.rows[2][9], "9 of 27");
        assert!(!t.note.contains("cannot be told apart"));
        assert_eq!(r.changed_view().rows.len(), 8);
    }
}
