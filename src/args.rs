//! The flags several subcommands share, and what they stand for in the
//! libraries: methods, planners, durability, the knock-out bound, the
//! prompt template. Subcommands take these from here, never from each other.

use anyhow::Result;
use clap::ValueEnum;
use cleartrace_record::durable::Durability;
use cleartrace_replay::planners::PlannerChoice;
use cleartrace_replay::source::MissPolicy;
use cleartrace_schemas::Method;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MethodArg {
    /// Closed loop with feedback, up to 5 replans.
    Full,
    /// One plan up front, no feedback.
    NoReplan,
    /// Grasp directly, no clearing.
    NoVlm,
}

impl From<MethodArg> for Method {
    fn from(m: MethodArg) -> Method {
        match m {
            MethodArg::Full => Method::Full,
            MethodArg::NoReplan => Method::NoReplan,
            MethodArg::NoVlm => Method::NoVlm,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PlannerArg {
    /// The offline geometric planner (no network).
    Heuristic,
    /// Simulates every candidate action in a model of the observed scene and
    /// takes the best (no network; slow by design, docs/VALIDATION.md).
    Lookahead,
    /// An OpenAI-compatible endpoint (`--vlm-url`, `--model`).
    Vlm,
    /// A fixed list of replies (`--script`).
    Scripted,
}

/// `--durability`: when recordings are synced to the disk (docs/FORMAT.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DurabilityArg {
    /// fsync each step's chunk: a power loss loses at most the step in progress.
    Step,
    /// fsync each episode file once, when it is finished.
    Episode,
    /// Never fsync (a killed process still loses nothing; a power loss may).
    None,
}

impl From<DurabilityArg> for Durability {
    fn from(d: DurabilityArg) -> Durability {
        match d {
            DurabilityArg::Step => Durability::Step,
            DurabilityArg::Episode => Durability::Episode,
            DurabilityArg::None => Durability::None,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MissArg {
    Fail,
    Live,
    Sequential,
}

impl From<PlannerArg> for PlannerChoice {
    fn from(p: PlannerArg) -> PlannerChoice {
        match p {
            PlannerArg::Heuristic => PlannerChoice::Heuristic,
            PlannerArg::Lookahead => PlannerChoice::Lookahead,
            PlannerArg::Vlm => PlannerChoice::Vlm,
            PlannerArg::Scripted => PlannerChoice::Scripted,
        }
    }
}

impl From<MissArg> for MissPolicy {
    fn from(m: MissArg) -> MissPolicy {
        match m {
            MissArg::Fail => MissPolicy::Fail,
            MissArg::Live => MissPolicy::Live,
            MissArg::Sequential => MissPolicy::Sequential,
        }
    }
}

impl From<WhatIfPlanner> for PlannerChoice {
    fn from(p: WhatIfPlanner) -> PlannerChoice {
        match p {
            WhatIfPlanner::Heuristic => PlannerChoice::Heuristic,
            WhatIfPlanner::Lookahead => PlannerChoice::Lookahead,
            WhatIfPlanner::Vlm => PlannerChoice::Vlm,
        }
    }
}

/// The template of `--prompt`, or the built-in one.
pub fn prompt_template(
    path: Option<&std::path::Path>,
) -> Result<std::sync::Arc<cleartrace_replay::prompt::PromptTemplate>> {
    Ok(match path {
        Some(p) => std::sync::Arc::new(cleartrace_replay::prompt::PromptTemplate::from_file(p)?),
        None => cleartrace_replay::prompt::PromptTemplate::builtin(),
    })
}

/// `--knockout-bound`: metres, or `table` for the table's edge.
pub fn parse_knockout_bound(s: &str) -> std::result::Result<f32, String> {
    if s == "table" {
        return Ok(cleartrace_sim::TABLE_HALF_M[0]);
    }
    match s.parse::<f32>() {
        Ok(v) if (0.05..=2.0).contains(&v) => Ok(v),
        _ => Err(format!(
            "{s:?}: expected metres between 0.05 and 2, or `table`"
        )),
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum WhatIfPlanner {
    /// The offline geometric planner.
    Heuristic,
    /// The planner that simulates every candidate in a model of the observed scene.
    Lookahead,
    /// An OpenAI-compatible endpoint (`--vlm-url`, `--model`), with `--replan`.
    Vlm,
}

impl WhatIfPlanner {
    pub fn name(self) -> &'static str {
        match self {
            WhatIfPlanner::Vlm => "vlm",
            p => cleartrace_replay::branch::Continuation::from(p).as_str(),
        }
    }

    pub fn make(self) -> fn() -> Box<dyn cleartrace_replay::source::Planner> {
        match self {
            WhatIfPlanner::Heuristic | WhatIfPlanner::Vlm => {
                || Box::new(cleartrace_replay::heuristic::Heuristic::new())
            }
            WhatIfPlanner::Lookahead => || Box::new(cleartrace_replay::lookahead::Lookahead::new()),
        }
    }
}

impl From<WhatIfPlanner> for cleartrace_replay::branch::Continuation {
    fn from(p: WhatIfPlanner) -> Self {
        match p {
            WhatIfPlanner::Heuristic | WhatIfPlanner::Vlm => {
                cleartrace_replay::branch::Continuation::Heuristic
            }
            WhatIfPlanner::Lookahead => cleartrace_replay::branch::Continuation::Lookahead,
        }
    }
}
