use std::collections::BTreeMap;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::robot::RobotDescription;
use crate::scene::SceneConfig;
use crate::step::{AbsentPart, VlmRequest};
use crate::version::FormatVersion;

/// Where an episode was recorded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Source {
    /// cleartrace's own simulation.
    Sim,
    /// A real robot.
    Real,
    /// Another tool or simulator, through `record ingest`.
    External,
}

/// The method being evaluated, as in the paper's ablations.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Closed loop with feedback and up to `max_replans` replans.
    Full,
    /// One plan up front, run without feedback.
    NoReplan,
    /// Grasp directly, no clearing (GeoGrasp without VLM).
    NoVlm,
}

impl Method {
    pub const ALL: [Method; 3] = [Method::Full, Method::NoReplan, Method::NoVlm];
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Full => "full",
            Method::NoReplan => "no-replan",
            Method::NoVlm => "no-vlm",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum PlannerKind {
    Vlm,
    Heuristic,
    /// The built-in planner that simulates its candidates (`--planner lookahead`).
    Lookahead,
    Scripted,
    FaultInjected,
    /// A planner outside cleartrace (a real-robot stack, an MCP client).
    External,
    /// No planner (`no-vlm`).
    None,
}

/// The planner and its configuration. Secrets are never stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PlannerConfig {
    pub kind: PlannerKind,
    /// Model name and decoding parameters, for VLM planners.
    #[serde(default)]
    pub request: VlmRequest,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prompt_template_version: Option<String>,
    /// Planning-step budget (the paper uses 40).
    pub max_steps: u32,
    /// Replans allowed after failures (the paper uses 5).
    pub max_replans: u32,
    /// Free-form settings (fault-injection rate, script name, ...), sorted by key.
    #[serde(default)]
    pub settings: BTreeMap<String, String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SoftwareInfo {
    pub name: String,
    pub version: String,
}

impl Default for SoftwareInfo {
    fn default() -> Self {
        SoftwareInfo {
            name: "cleartrace".into(),
            version: env!("CARGO_PKG_VERSION").into(),
        }
    }
}

/// Where a replayed or derived episode came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Lineage {
    pub source_episode_id: String,
    /// Replay mode: `strict`, `sequential`, `actions`, `perturb`, `recovered`, ...
    pub mode: String,
    /// What differs from the source (`method=no-vlm`, `poses:sigma=0.005 trial=3`).
    #[serde(default)]
    pub changes: Vec<String>,
}

/// The first message of every episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct EpisodeHeader {
    pub format_version: FormatVersion,
    pub episode_id: String,
    /// Wall-clock creation time, nanoseconds since the Unix epoch; also the
    /// MCAP log time of episode time 0.
    pub created_unix_ns: u64,
    pub source: Source,
    pub robot: RobotDescription,
    pub method: Method,
    pub planner: PlannerConfig,
    pub scene: SceneConfig,
    pub software: SoftwareInfo,
    pub seed: u64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lineage: Option<Lineage>,
    /// Physics and controller parameters, sorted by key.
    #[serde(default)]
    pub settings: BTreeMap<String, String>,
    /// Parts that no step of this episode has (sorted), for recordings made
    /// at a boundary such as MCP. `scene` here means the header's scene is a
    /// placeholder and the episode cannot be simulated.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub absent: Vec<AbsentPart>,
}

impl EpisodeHeader {
    /// Whether the episode can be re-run in the simulation: its scene is known.
    pub fn is_simulable(&self) -> bool {
        !self.absent.contains(&AbsentPart::Scene)
    }
}

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// Target lifted 15 cm and held 2 s.
    Success,
    /// The planning-step budget ran out.
    StepBudget,
    /// The replan budget ran out.
    ReplanBudget,
    /// A no-replan plan ran to its end without success.
    PlanExhausted,
    TargetKnockedOut,
    ObstacleKnockedOut,
    /// The planner could not produce usable replies.
    PlannerFailure,
    /// An error outside the episode (VLM unreachable, simulator error).
    InfrastructureError,
    /// Stopped by the user, or the recording was cut off and recovered.
    Interrupted,
    /// An episode recorded outside cleartrace ended (the client or server
    /// disconnected, or a boundary tool was called) with no success verdict
    /// that cleartrace could observe.
    Ended,
}

/// The root cause of a failed episode (see docs/TAXONOMY.md).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum RootCause {
    InfrastructureError,
    TargetKnockedOut,
    ObstacleKnockedOut,
    PlannerFormatFailure,
    NoGraspAttempt,
    GraspMiss,
    LiftFailure,
    SlipOrDrop,
    HoldFailure,
    WrongObject,
    BudgetExhausted,
}

/// The last message of every finished episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct EpisodeOutcome {
    /// Whether the episode succeeded; `null` (format 1.3) when no rule
    /// tells, as for an episode recorded at the MCP boundary without
    /// `--success-tool` or `--success-pointer`. Read it as unknown, never
    /// as a failure. Required: a file that leaves it out is refused, not
    /// read as unknown.
    #[serde(deserialize_with = "present_option")]
    #[schemars(with = "Option<bool>", required)]
    pub success: Option<bool>,
    pub termination: Termination,
    /// A root cause written by format 1.0 recorders; 1.1 recorders leave it
    /// out: the root cause is the analysis taxonomy's (docs/TAXONOMY.md),
    /// and `termination` says why the recorder stopped.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub root_cause: Option<RootCause>,
    /// Planning steps recorded.
    pub steps: u32,
    pub replans: u32,
    /// Target height above its initial height at the end.
    pub final_target_lift_m: f64,
    pub max_target_lift_m: f64,
    /// Longest time the target was held at or above the success height.
    pub hold_time_s: f64,
    /// Episode (simulated or robot) time.
    pub episode_time_s: f64,
    /// Wall-clock time spent recording, including the planner.
    pub wall_time_s: f64,
    pub message: String,
}

/// An `Option` that must be present (`null` is `None`); serde reads a
/// missing `Option` field as `None` otherwise.
fn present_option<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<bool>, D::Error> {
    Option::<bool>::deserialize(d)
}

impl EpisodeOutcome {
    /// Whether the episode is known to have succeeded.
    pub fn succeeded(&self) -> bool {
        self.success == Some(true)
    }

    /// Whether the episode is known to have failed.
    pub fn failed(&self) -> bool {
        self.success == Some(false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `success` may be null (unknown) but not missing: a missing field is
    /// a damaged outcome, not an unknown verdict.
    #[test]
    fn an_outcome_without_success_is_refused_and_null_is_unknown() {
        let mut v = serde_json::json!({
            "success": null, "termination": "ended", "steps": 0, "replans": 0,
            "final_target_lift_m": 0.0, "max_target_lift_m": 0.0, "hold_time_s": 0.0,
            "episode_time_s": 0.0, "wall_time_s": 0.0, "message": ""
        });
        let o: EpisodeOutcome = serde_json::from_value(v.clone()).unwrap();
        assert_eq!(o.success, None);
        assert!(!o.succeeded() && !o.failed());
        v["success"] = true.into();
        let o: EpisodeOutcome = serde_json::from_value(v.clone()).unwrap();
        assert!(o.succeeded());
        v.as_object_mut().unwrap().remove("success");
        let e = serde_json::from_value::<EpisodeOutcome>(v).unwrap_err();
        assert!(e.to_string().contains("missing field `success`"), "{e}");
    }
}
