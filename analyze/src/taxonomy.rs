//! The failure taxonomy: one root cause per failed episode from ordered rules
//! (first match wins), and multi-label step errors. Every rule reads fields of
//! the exported rows only, so the same definitions hold for simulated, real
//! and ingested episodes. `docs/TAXONOMY.md` states each rule in words; the
//! thresholds are in [`TaxonomyConfig`].

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{AnalyzeError, Result};
use crate::rows::{EpisodeRow, StepRow};

/// Thresholds of the taxonomy. Every field has a documented default; a
/// config file (`--taxonomy-config FILE.json`) may set any subset of them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TaxonomyConfig {
    /// Lift height of a successful grasp (the paper: 15 cm).
    pub success_height_m: f64,
    /// Hold time of a successful grasp (the paper: 2 s).
    pub hold_s: f64,
    /// Consecutive rejected replies that make a planner format failure.
    pub format_failure_run: u32,
    /// Identical consecutive actions that make an oscillation.
    pub oscillation_repeats: u32,
    /// Clearing actions that moved nothing, within one episode, that make an oscillation.
    pub oscillation_ineffective_clearing: u32,
    /// A clearing action is ineffective when the obstacle it moved most moved less than this.
    pub clearing_min_move_m: f64,
    /// A non-grasp action that moves the target more than this is a collateral disturbance.
    pub collateral_target_move_m: f64,
    /// The target counts as lifted above this height.
    pub lift_min_m: f64,
    /// During a grasp, an obstacle displaced more than this was touched by the hand.
    pub obstacle_touch_move_m: f64,
    /// An obstacle raised more than this during a grasp was lifted instead of the target.
    pub wrong_object_lift_m: f64,
    /// A hold counts as complete when it is at most this much shorter than `hold_s`.
    pub hold_tolerance_s: f64,
    /// A target in the fingers above `lift_min_m` for less than this was never gripped.
    pub grip_min_s: f64,
    /// A target in the hand that sank more than this below its peak slipped.
    pub slip_min_m: f64,
    /// A grasp with an obstacle closer than this to the target, in an episode
    /// without a push or pull, is a planner that did not clear.
    pub crowded_clearance_m: f64,
}

impl Default for TaxonomyConfig {
    fn default() -> Self {
        TaxonomyConfig {
            success_height_m: 0.15,
            hold_s: 2.0,
            format_failure_run: 3,
            oscillation_repeats: 3,
            oscillation_ineffective_clearing: 3,
            clearing_min_move_m: 0.02,
            collateral_target_move_m: 0.03,
            lift_min_m: 0.02,
            obstacle_touch_move_m: 0.01,
            wrong_object_lift_m: 0.05,
            hold_tolerance_s: 0.005,
            grip_min_s: 0.5,
            slip_min_m: 0.02,
            crowded_clearance_m: 0.05,
        }
    }
}

impl TaxonomyConfig {
    /// Reads a JSON config; unknown keys are refused so a typo cannot
    /// silently fall back to a default.
    pub fn load(path: &Path) -> Result<TaxonomyConfig> {
        let text = cleartrace_record::durable::read_bounded_text(
            path,
            TAXONOMY_CONFIG_MAX_BYTES,
            "taxonomy config",
        )
        .map_err(|e| AnalyzeError::Input {
            path: path.to_path_buf(),
            message: crate::error::without_path(&e.to_string(), path),
        })?;
        let input = |message: String| AnalyzeError::Input {
            path: path.to_path_buf(),
            message,
        };
        let value: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| input(format!("taxonomy config: {e}")))?;
        // serde would read `[1, 2]` as the first two fields, in order.
        if !value.is_object() {
            return Err(input(format!(
                "taxonomy config must be a JSON object of thresholds (docs/TAXONOMY.md), not {}",
                json_kind(&value)
            )));
        }
        let cfg: TaxonomyConfig =
            serde_json::from_value(value).map_err(|e| input(format!("taxonomy config: {e}")))?;
        cfg.check().map_err(|message| AnalyzeError::Input {
            path: path.to_path_buf(),
            message,
        })?;
        Ok(cfg)
    }

    fn check(&self) -> std::result::Result<(), String> {
        let metres = [
            ("success_height_m", self.success_height_m),
            ("hold_s", self.hold_s),
            ("clearing_min_move_m", self.clearing_min_move_m),
            ("collateral_target_move_m", self.collateral_target_move_m),
            ("lift_min_m", self.lift_min_m),
            ("obstacle_touch_move_m", self.obstacle_touch_move_m),
            ("wrong_object_lift_m", self.wrong_object_lift_m),
            ("hold_tolerance_s", self.hold_tolerance_s),
            ("grip_min_s", self.grip_min_s),
            ("slip_min_m", self.slip_min_m),
            ("crowded_clearance_m", self.crowded_clearance_m),
        ];
        for (name, v) in metres {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!(
                    "taxonomy config: {name} must be a finite number >= 0, got {v}"
                ));
            }
        }
        for (name, v, min) in [
            ("format_failure_run", self.format_failure_run, 1),
            ("oscillation_repeats", self.oscillation_repeats, 2),
            (
                "oscillation_ineffective_clearing",
                self.oscillation_ineffective_clearing,
                1,
            ),
        ] {
            if v < min {
                return Err(format!("taxonomy config: {name} must be at least {min}"));
            }
        }
        Ok(())
    }
}

/// Version of the rules. It changes whenever a rule does, so that an
/// agreement rate is quoted only for the rules it was measured on.
pub const TAXONOMY_VERSION: u32 = 4;

/// How often the taxonomy agrees with the hand-labelled episodes of
/// `fixtures/taxonomy/` (measured by the `taxonomy_labels` test, which
/// fails when this file is stale).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Agreement {
    pub taxonomy_version: u32,
    /// Labelled episodes (successes among them: their label is no root cause).
    pub episodes: u32,
    /// Episodes whose root cause (or absence of one) matched the label.
    pub root_cause_agreed: u32,
    /// Episodes whose root cause and detail both matched.
    pub detail_agreed: u32,
}

/// The agreement measured for [`TAXONOMY_VERSION`] with the default thresholds.
pub fn labelled_agreement() -> Option<Agreement> {
    let a: Agreement =
        serde_json::from_str(include_str!("../../fixtures/taxonomy/agreement.json")).ok()?;
    (a.taxonomy_version == TAXONOMY_VERSION).then_some(a)
}

/// Largest taxonomy config file read, in bytes.
pub const TAXONOMY_CONFIG_MAX_BYTES: u64 = 1 << 20;

fn json_kind(v: &serde_json::Value) -> &'static str {
    match v {
        serde_json::Value::Null => "null",
        serde_json::Value::Bool(_) => "a boolean",
        serde_json::Value::Number(_) => "a number",
        serde_json::Value::String(_) => "a string",
        serde_json::Value::Array(_) => "an array",
        serde_json::Value::Object(_) => "an object",
    }
}

pub use crate::causal::{KNOCKOUT_PHASES, LIFT_KINDS, TARGET_STATES};

/// Findings about the planner, beside the root cause (`planner_finding`).
pub const PLANNER_FINDINGS: [&str; 2] = ["clearing_refused", "repeated_failure"];

/// Root causes in rule order.
pub const ROOT_CAUSES: [&str; 10] = [
    "infrastructure_error",
    "target_knocked_out",
    "obstacle_knocked_out",
    "planner_format_failure",
    "no_grasp_attempt",
    "grasp_miss",
    "lift_failure",
    "hold_failure",
    "wrong_object",
    "budget_exhausted",
];

/// Step-error labels that are categories (the feedback codes are labels too).
pub const STEP_LABELS: [&str; 9] = [
    "invalid_json",
    "invalid_schema",
    "unknown_object",
    "precondition_violation",
    "transport_error",
    "ineffective_clearing",
    "collateral_disturbance",
    "repeat_after_failure",
    "hand_obstacle_contact",
];

const JSON_CODES: [&str; 5] = [
    "empty_reply",
    "invalid_json",
    "not_an_object",
    "multiple_objects",
    "too_large",
];
const SCHEMA_CODES: [&str; 5] = [
    "unknown_action",
    "missing_argument",
    "wrong_type",
    "out_of_range",
    "unexpected_argument",
];

/// The labels of one step. `prev` is the step before it in the same episode.
pub fn step_labels(step: &StepRow, prev: Option<&StepRow>, cfg: &TaxonomyConfig) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    let mut add = |s: &str| {
        if !out.iter().any(|l| l == s) {
            out.push(s.to_string());
        }
    };
    if let Some(code) = step.error_code.as_deref() {
        if JSON_CODES.contains(&code) {
            add("invalid_json");
        } else if SCHEMA_CODES.contains(&code) {
            add("invalid_schema");
        } else if code == "unknown_object" {
            add("unknown_object");
        } else if code == "transport_error" {
            add("transport_error");
        }
    }
    if let Some(code) = step.feedback_code.as_deref() {
        // A code the taxonomy names is labelled once, by that name; every
        // other feedback error code is a label of its own.
        match code {
            "no_such_object" => add("unknown_object"),
            "precondition_failed" | "invalid_args" => add("precondition_violation"),
            _ => add(code),
        }
    }
    // An object left the workspace in this step, whatever the skill reported.
    if !step.knocked_out.is_empty() {
        add("knocked_out");
    }
    if step.is_clearing() && step.valid {
        let moved_little = step
            .obstacle_displacement_m
            .is_some_and(|d| d < cfg.clearing_min_move_m);
        let no_room = match (step.clearance_before_m, step.clearance_after_m) {
            (Some(b), Some(a)) => a <= b,
            _ => false,
        };
        if moved_little || no_room {
            add("ineffective_clearing");
        }
    }
    // A target the hand holds moves with the arm: that is no disturbance.
    let collateral = step
        .target_displacement_m
        .is_some_and(|d| d > cfg.collateral_target_move_m);
    if step.valid
        && !step.moves_target_by_design()
        && step.finger_contacts_max.unwrap_or(0) == 0
        && collateral
    {
        add("collateral_disturbance");
    }
    // A robot link touched an obstacle in a step not meant to move one
    // (from the recorded contacts, format 1.1).
    if step.valid && !step.is_clearing() && step.obstacle_contact_ticks.is_some_and(|n| n > 0) {
        add("hand_obstacle_contact");
    }
    if let Some(p) = prev {
        if !p.success && step.valid && p.valid && p.action == step.action && p.args == step.args {
            add("repeat_after_failure");
        }
    }
    out
}

/// The root cause of an episode and an optional subtype or tag.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Diagnosis {
    pub root_cause: &'static str,
    /// `oscillation` for `no_grasp_attempt`, `hand_touched_obstacle` for
    /// `grasp_miss`, `target_secured` or a knock-out phase
    /// (`descent_and_closing`, ...) for `obstacle_knocked_out`, `after_drop`
    /// for `target_knocked_out`, a lift kind (`never_gripped`, ...) for
    /// `lift_failure` and `hold_failure`.
    pub detail: Option<&'static str>,
}

/// Classifies a failed episode: the first rule that matches wins. Successful
/// episodes, and those of unknown success, have no root cause. `steps` must
/// be the episode's steps in order with their labels filled in.
pub fn root_cause(ep: &EpisodeRow, steps: &[StepRow], cfg: &TaxonomyConfig) -> Option<Diagnosis> {
    if ep.success != Some(false) {
        return None;
    }
    let d = |root_cause, detail| Some(Diagnosis { root_cause, detail });
    let termination = ep.termination.as_deref();
    // 1. Infrastructure: the episode did not run to a verdict.
    if !ep.complete || matches!(termination, Some("infrastructure_error" | "interrupted")) {
        return d("infrastructure_error", None);
    }
    // 2-3. Knock-outs, the target first.
    // Which object is the target: unknown for a recording that does not
    // name it, and then a knock-out cannot be blamed on either rule.
    let target_name = ep
        .target
        .as_deref()
        .or_else(|| steps.iter().all(|s| s.knocked_out.is_empty()).then_some(""))?;
    let knocked = |target: bool| {
        steps
            .iter()
            .any(|s| s.knocked_out.iter().any(|n| (n == target_name) == target))
    };
    let max_lift_m = ep.max_lift_m.unwrap_or(0.0);
    if knocked(true) || termination == Some("target_knocked_out") {
        // Lifted, dropped and rolled out: the target rose in the step that
        // lost it (a target pushed out by a later failed grasp was not
        // dropped). Without the step's peak, the episode's.
        let lost_in = steps
            .iter()
            .find(|s| s.knocked_out.iter().any(|n| n == target_name));
        let peak = lost_in
            .and_then(|s| s.max_target_lift_m)
            .unwrap_or(max_lift_m);
        return d(
            "target_knocked_out",
            (peak >= cfg.lift_min_m).then_some("after_drop"),
        );
    }
    if knocked(false) || termination == Some("obstacle_knocked_out") {
        // The first knock-out of an obstacle, by when it started moving
        // (format 1.1): what the grasp had achieved at that moment decides
        // `target_secured`; otherwise the part of the skill that was running.
        // Without the poses to time it (format 1.0) nothing is made up.
        let ko = steps
            .iter()
            .find(|s| s.knocked_out.iter().any(|n| n != target_name));
        let detail = ko.and_then(|s| {
            if s.knockout_target_state.as_deref() == Some("held") {
                return Some("target_secured");
            }
            let p = s.knockout_phase.as_deref()?;
            KNOCKOUT_PHASES.iter().find(|k| **k == p).copied()
        });
        return d("obstacle_knocked_out", detail);
    }
    // 4. Planner format failure.
    let mut run = 0u32;
    let mut longest = 0u32;
    let mut prev_step = None;
    for s in steps {
        let adjacent = prev_step.is_some_and(|p: i32| p + 1 == s.step);
        run = if s.is_rejected_reply() {
            if adjacent {
                run + 1
            } else {
                1
            }
        } else {
            0
        };
        longest = longest.max(run);
        prev_step = Some(s.step);
    }
    if termination == Some("planner_failure") || longest >= cfg.format_failure_run {
        return d("planner_format_failure", None);
    }
    // 5. No grasp attempted.
    let grasps: Vec<&StepRow> = steps.iter().filter(|s| s.valid && s.is_grasp()).collect();
    if grasps.is_empty() {
        return d(
            "no_grasp_attempt",
            oscillating(steps, cfg).then_some("oscillation"),
        );
    }
    // 6. Grasp miss: no grasp touched the target and nothing else was lifted.
    // Without a trajectory (a skill server's feedback only), a grasp that
    // lifted the target by `lift_min_m` touched it.
    let contact = grasps.iter().any(|s| match s.finger_contacts_max {
        Some(n) => n > 0,
        None => s.max_target_lift_m.is_some_and(|l| l >= cfg.lift_min_m),
    });
    let lifted_other = grasps.iter().any(|s| {
        s.obstacle_rise_m
            .is_some_and(|r| r > cfg.wrong_object_lift_m)
    });
    if !contact && !lifted_other {
        let touched = grasps.iter().any(|s| {
            s.feedback_code.as_deref() == Some("collision_detected")
                || s.obstacle_contact_ticks.is_some_and(|n| n > 0)
                || s.obstacle_displacement_m
                    .is_some_and(|m| m > cfg.obstacle_touch_move_m)
        });
        return d("grasp_miss", touched.then_some("hand_touched_obstacle"));
    }
    // 7-9. The target was touched: how far did it get?
    if contact {
        // The peak of the grasps only: a later `lift` or `initarm` that
        // drags the target up is no grasp result.
        let grasp_peak = grasps
            .iter()
            .filter_map(|s| s.max_target_lift_m)
            .reduce(f64::max);
        let (max_lift_m, hold_time_s) = (
            grasp_peak.or(ep.max_lift_m).unwrap_or(0.0),
            ep.hold_time_s.unwrap_or(0.0),
        );
        // The kind, from the grasp that got the target highest.
        let kind = grasps
            .iter()
            .filter(|s| s.lift_kind.is_some())
            .max_by(|a, b| {
                let peak = |s: &StepRow| s.max_target_lift_m.unwrap_or(0.0);
                peak(a).total_cmp(&peak(b)).then(b.step.cmp(&a.step))
            })
            .and_then(|s| s.lift_kind.as_deref())
            .and_then(|k| LIFT_KINDS.iter().find(|l| **l == k).copied());
        if max_lift_m < cfg.success_height_m {
            // Below `lift_min_m` without samples to say more: never gripped.
            let kind = kind.or((max_lift_m < cfg.lift_min_m).then_some("never_gripped"));
            // A hand that lifted an obstacle while the target only got a
            // touch lifted the wrong object.
            if kind == Some("never_gripped") && lifted_other {
                return d("wrong_object", None);
            }
            return d("lift_failure", kind);
        }
        if !crate::causal::hold_complete(hold_time_s, cfg) {
            return d("hold_failure", kind);
        }
    }
    // 9. Something other than the target went up.
    if lifted_other {
        return d("wrong_object", None);
    }
    // 10. Everything else: the budget ran out.
    d("budget_exhausted", None)
}

/// What the planner did, beside the skills' results: `clearing_refused`
/// when it grasped with an obstacle closer than `crowded_clearance_m` to the
/// target and never pushed or pulled; `repeated_failure` when it repeated a
/// failed action with the same arguments. Only for failed episodes.
pub fn planner_finding(
    ep: &EpisodeRow,
    steps: &[StepRow],
    cfg: &TaxonomyConfig,
) -> Option<&'static str> {
    if ep.success != Some(false) || ep.root_cause.as_deref() == Some("infrastructure_error") {
        return None;
    }
    let cleared = steps.iter().any(|s| s.valid && s.is_clearing());
    let crowded_grasp = steps.iter().any(|s| {
        s.valid
            && s.is_grasp()
            && s.clearance_before_m
                .is_some_and(|c| c < cfg.crowded_clearance_m)
    });
    if !cleared && crowded_grasp {
        return Some("clearing_refused");
    }
    steps
        .iter()
        .any(|s| s.labels.iter().any(|l| l == "repeat_after_failure"))
        .then_some("repeated_failure")
}

/// Repeated identical actions, or clearing that keeps moving nothing.
fn oscillating(steps: &[StepRow], cfg: &TaxonomyConfig) -> bool {
    let mut run = 1u32;
    for w in steps.windows(2) {
        let same = w[0].valid
            && w[1].valid
            && w[0].step + 1 == w[1].step
            && w[0].action == w[1].action
            && w[0].args == w[1].args;
        run = if same { run + 1 } else { 1 };
        if run >= cfg.oscillation_repeats {
            return true;
        }
    }
    let ineffective = steps
        .iter()
        .filter(|s| s.labels.iter().any(|l| l == "ineffective_clearing"))
        .count() as u32;
    ineffective >= cfg.oscillation_ineffective_clearing
}

#[cfg(test)]
mod tests {
    //! One test per rule and per label, on hand-built episodes.
    use super::*;

    fn step(i: i32, action: Option<&str>) -> StepRow {
        StepRow {
            episode_id: "e".into(),
            method: "full".into(),
            target: Some("mug".into()),
            level: Some(2),
            scene: "mug-l2-00".into(),
            step: i,
            action: action.map(str::to_string),
            args: action.map(|_| "{}".to_string()),
            valid: action.is_some(),
            error_code: if action.is_none() {
                Some("invalid_json".into())
            } else {
                None
            },
            feedback_code: None,
            server_code: None,
            success: action.is_some(),
            labels: Vec::new(),
            target_displacement_m: Some(0.0),
            obstacle_displacement_m: Some(0.05),
            obstacle_rise_m: Some(0.0),
            clearance_before_m: Some(0.01),
            clearance_after_m: Some(0.04),
            target_lift_m: Some(0.0),
            finger_contacts_max: Some(0),
            knocked_out: Vec::new(),
            max_target_lift_m: Some(0.0),
            obstacle_contact_ticks: Some(0),
            contacted_obstacles: Vec::new(),
            knockout_object: None,
            knockout_onset_s: None,
            knockout_phase: None,
            knockout_mover: None,
            knockout_mover_name: None,
            knockout_force_n: None,
            knockout_target_state: None,
            lift_kind: None,
            vlm_called: true,
            latency_s: Some(0.1),
            prompt_tokens: None,
            completion_tokens: None,
            total_tokens: None,
            cache: "bypass".into(),
            response_source: "heuristic".into(),
            duration_s: 1.0,
        }
    }

    fn failed_episode() -> EpisodeRow {
        EpisodeRow {
            episode_id: "e".into(),
            file: "e.mcap".into(),
            method: "full".into(),
            planner: "heuristic".into(),
            model: None,
            target: Some("mug".into()),
            level: Some(2),
            scene: "mug-l2-00".into(),
            source: "sim".into(),
            lineage: None,
            complete: true,
            success: Some(false),
            termination: Some("step_budget".into()),
            root_cause: None,
            root_cause_detail: None,
            planner_finding: None,
            steps: 0,
            replans: 0,
            clearing_actions: 0,
            grasp_attempts: 0,
            invalid_replies: 0,
            first_failure_step: None,
            max_lift_m: Some(0.0),
            hold_time_s: Some(0.0),
            episode_time_s: 10.0,
            vlm_calls: 0,
            vlm_latency_total_s: 0.0,
            vlm_latency_median_s: None,
            vlm_latency_max_s: None,
            prompt_tokens: 0,
            completion_tokens: 0,
            total_tokens: 0,
            cache_hits: 0,
            wall_time_s: 1.0,
        }
    }

    /// A grasp that touched the target.
    fn grasp(i: i32, contacts: i32) -> StepRow {
        let mut s = step(i, Some("grasp"));
        s.finger_contacts_max = Some(contacts);
        s.obstacle_displacement_m = Some(0.0);
        // Unknown: the rules fall back on the episode's peak.
        s.max_target_lift_m = None;
        s
    }

    fn labelled(mut steps: Vec<StepRow>) -> Vec<StepRow> {
        let cfg = TaxonomyConfig::default();
        for i in 0..steps.len() {
            let prev = if i > 0 {
                Some(steps[i - 1].clone())
            } else {
                None
            };
            steps[i].labels = step_labels(&steps[i], prev.as_ref(), &cfg);
        }
        steps
    }

    fn cause(ep: &EpisodeRow, steps: Vec<StepRow>) -> Option<(&'static str, Option<&'static str>)> {
        let steps = labelled(steps);
        root_cause(ep, &steps, &TaxonomyConfig::default()).map(|d| (d.root_cause, d.detail))
    }

    #[test]
    fn success_has_no_root_cause() {
        let mut ep = failed_episode();
        ep.success = Some(true);
        assert_eq!(cause(&ep, vec![grasp(0, 3)]), None);
    }

    #[test]
    fn rule_infrastructure_error() {
        let mut ep = failed_episode();
        ep.termination = Some("infrastructure_error".into());
        assert_eq!(
            cause(&ep, vec![grasp(0, 3)]),
            Some(("infrastructure_error", None))
        );
        let mut cut = failed_episode();
        cut.complete = false;
        cut.termination = None;
        assert_eq!(cause(&cut, vec![]), Some(("infrastructure_error", None)));
    }

    #[test]
    fn rule_target_knocked_out_comes_before_obstacles() {
        let ep = failed_episode();
        let mut s = step(0, Some("push"));
        s.knocked_out = vec!["apple".into(), "mug".into()];
        assert_eq!(cause(&ep, vec![s]), Some(("target_knocked_out", None)));
    }

    #[test]
    fn rule_obstacle_knocked_out() {
        let ep = failed_episode();
        let mut s = step(0, Some("push"));
        s.knocked_out = vec!["apple".into()];
        assert_eq!(
            cause(&ep, vec![s, grasp(1, 3)]),
            Some(("obstacle_knocked_out", None))
        );
    }

    #[test]
    fn a_knock_out_says_what_the_grasp_had_achieved_when_the_obstacle_began_to_move() {
        let mut ep = failed_episode();
        ep.max_lift_m = Some(0.17);
        ep.hold_time_s = Some(2.0);
        let mut s = grasp(0, 4);
        s.knocked_out = vec!["apple".into()];
        // Held 2 s over the whole episode, but the apple started rolling
        // during the descent: the descent is the fault, not the knock-out.
        s.knockout_phase = Some("descent_and_closing".into());
        s.knockout_target_state = Some("untouched".into());
        assert_eq!(
            cause(&ep, vec![s.clone()]),
            Some(("obstacle_knocked_out", Some("descent_and_closing")))
        );
        // The hold was complete before the apple began to move.
        s.knockout_phase = Some("carry_and_hold".into());
        s.knockout_target_state = Some("held".into());
        assert_eq!(
            cause(&ep, vec![s.clone()]),
            Some(("obstacle_knocked_out", Some("target_secured")))
        );
        // Without the poses to time it (format 1.0), no detail is made up.
        s.knockout_phase = None;
        s.knockout_target_state = None;
        assert_eq!(
            cause(&ep, vec![s.clone()]),
            Some(("obstacle_knocked_out", None))
        );
        // The target itself lifted and then lost.
        s.knocked_out = vec!["mug".into()];
        assert_eq!(
            cause(&ep, vec![s]),
            Some(("target_knocked_out", Some("after_drop")))
        );
    }

    #[test]
    fn every_step_where_an_object_left_is_labelled_knocked_out() {
        let mut s = grasp(0, 3);
        s.knocked_out = vec!["apple".into()];
        // The skill reported something else (or success).
        s.feedback_code = Some("hold_failed".into());
        assert!(labels_of(s, None).contains(&"knocked_out".to_string()));
    }

    #[test]
    fn a_hold_on_the_threshold_does_not_flip_on_rounding() {
        let cfg = TaxonomyConfig::default();
        // 120 samples at a recorded 59.99999687 Hz, and at exactly 60 Hz.
        assert!(crate::causal::hold_complete(120.0 / 59.99999687, &cfg));
        assert!(crate::causal::hold_complete(120.0 / 60.000001, &cfg));
        // One 60 Hz tick short is short.
        assert!(!crate::causal::hold_complete(119.0 / 60.0, &cfg));
        let mut ep = failed_episode();
        ep.max_lift_m = Some(0.17);
        ep.hold_time_s = Some(120.0 / 60.000001);
        assert_eq!(
            cause(&ep, vec![grasp(0, 4)]),
            Some(("budget_exhausted", None))
        );
        ep.hold_time_s = Some(119.0 / 60.0);
        assert_eq!(
            cause(&ep, vec![grasp(0, 4)]).map(|c| c.0),
            Some("hold_failure")
        );
    }

    #[test]
    fn the_planner_that_did_not_clear_is_a_planner_finding() {
        let ep = failed_episode();
        let mut g = grasp(0, 0);
        g.clearance_before_m = Some(0.01);
        let steps = labelled(vec![g.clone()]);
        let cfg = TaxonomyConfig::default();
        assert_eq!(planner_finding(&ep, &steps, &cfg), Some("clearing_refused"));
        // It pushed first: no refusal.
        let steps = labelled(vec![step(0, Some("push")), {
            let mut g = g.clone();
            g.step = 1;
            g
        }]);
        assert_eq!(planner_finding(&ep, &steps, &cfg), None);
        // Room enough: no refusal either.
        g.clearance_before_m = Some(0.2);
        assert_eq!(planner_finding(&ep, &labelled(vec![g]), &cfg), None);
        // Repeating a failed push.
        let mut p = step(0, Some("push"));
        p.success = false;
        let steps = labelled(vec![p.clone(), step(1, Some("push"))]);
        assert_eq!(planner_finding(&ep, &steps, &cfg), Some("repeated_failure"));
    }

    #[test]
    fn rule_planner_format_failure_needs_a_run_of_rejections() {
        let ep = failed_episode();
        let three = vec![step(0, None), step(1, None), step(2, None), grasp(3, 0)];
        assert_eq!(cause(&ep, three), Some(("planner_format_failure", None)));
        // Two rejections, then a grasp miss: not a format failure.
        let two = vec![step(0, None), step(1, None), grasp(2, 0)];
        assert_eq!(cause(&ep, two).map(|c| c.0), Some("grasp_miss"));
        let mut term = failed_episode();
        term.termination = Some("planner_failure".into());
        assert_eq!(
            cause(&term, vec![step(0, None)]),
            Some(("planner_format_failure", None))
        );
    }

    #[test]
    fn rule_no_grasp_attempt() {
        let ep = failed_episode();
        assert_eq!(
            cause(&ep, vec![step(0, Some("push")), step(1, Some("pull"))]),
            Some(("no_grasp_attempt", None))
        );
    }

    #[test]
    fn rule_no_grasp_attempt_oscillation_by_repeats() {
        let ep = failed_episode();
        let steps = (0..3).map(|i| step(i, Some("push"))).collect();
        assert_eq!(
            cause(&ep, steps),
            Some(("no_grasp_attempt", Some("oscillation")))
        );
    }

    #[test]
    fn rule_no_grasp_attempt_oscillation_by_ineffective_clearing() {
        let ep = failed_episode();
        let steps = (0..3)
            .map(|i| {
                let mut s = step(i, Some(if i % 2 == 0 { "push" } else { "pull" }));
                s.obstacle_displacement_m = Some(0.005);
                s
            })
            .collect();
        assert_eq!(
            cause(&ep, steps),
            Some(("no_grasp_attempt", Some("oscillation")))
        );
    }

    #[test]
    fn rule_grasp_miss_and_its_obstacle_tag() {
        let ep = failed_episode();
        assert_eq!(cause(&ep, vec![grasp(0, 0)]), Some(("grasp_miss", None)));
        let mut g = grasp(0, 0);
        g.obstacle_displacement_m = Some(0.03);
        assert_eq!(
            cause(&ep, vec![g]),
            Some(("grasp_miss", Some("hand_touched_obstacle")))
        );
        let mut g = grasp(0, 0);
        g.feedback_code = Some("collision_detected".into());
        assert_eq!(
            cause(&ep, vec![g]),
            Some(("grasp_miss", Some("hand_touched_obstacle")))
        );
        // The recorded contacts (format 1.1), with nothing displaced.
        let mut g = grasp(0, 0);
        g.obstacle_contact_ticks = Some(12);
        assert_eq!(
            cause(&ep, vec![g]),
            Some(("grasp_miss", Some("hand_touched_obstacle")))
        );
    }

    #[test]
    fn the_lift_rules_read_the_peak_of_the_grasps_only() {
        // The grasp reached 8 cm; a later `initarm` dragged the target to
        // 20 cm: that is a slip, not a hold failure.
        let mut ep = failed_episode();
        ep.max_lift_m = Some(0.2);
        ep.hold_time_s = Some(0.3);
        let mut g = grasp(0, 4);
        g.max_target_lift_m = Some(0.08);
        let mut home = step(1, Some("initarm"));
        home.max_target_lift_m = Some(0.2);
        assert_eq!(cause(&ep, vec![g, home]).map(|c| c.0), Some("lift_failure"));
    }

    #[test]
    fn a_hand_touching_an_obstacle_outside_clearing_is_labelled() {
        let mut g = grasp(0, 3);
        g.obstacle_contact_ticks = Some(4);
        assert!(labels_of(g, None).contains(&"hand_obstacle_contact".to_string()));
        // Pushing an obstacle is meant to touch it.
        let mut p = step(0, Some("push"));
        p.obstacle_contact_ticks = Some(40);
        assert!(!labels_of(p, None).contains(&"hand_obstacle_contact".to_string()));
    }

    #[test]
    fn rule_lift_failure_and_its_kinds() {
        let mut ep = failed_episode();
        ep.max_lift_m = Some(0.01);
        // No samples to say more: below `lift_min_m`, never gripped.
        assert_eq!(
            cause(&ep, vec![grasp(0, 4)]),
            Some(("lift_failure", Some("never_gripped")))
        );
        ep.max_lift_m = Some(0.08);
        assert_eq!(cause(&ep, vec![grasp(0, 4)]), Some(("lift_failure", None)));
        // The kind of the grasp that got the target highest.
        let mut low = grasp(0, 4);
        low.max_target_lift_m = Some(0.03);
        low.lift_kind = Some("never_gripped".into());
        let mut late = grasp(1, 4);
        late.max_target_lift_m = Some(0.13);
        late.lift_kind = Some("carried_too_low".into());
        assert_eq!(
            cause(&ep, vec![low, late]),
            Some(("lift_failure", Some("carried_too_low")))
        );
    }

    #[test]
    fn rule_hold_failure() {
        let mut ep = failed_episode();
        ep.max_lift_m = Some(0.16);
        ep.hold_time_s = Some(1.2);
        assert_eq!(cause(&ep, vec![grasp(0, 4)]), Some(("hold_failure", None)));
    }

    #[test]
    fn rule_wrong_object() {
        let ep = failed_episode();
        let mut g = grasp(0, 0);
        g.obstacle_rise_m = Some(0.12);
        assert_eq!(cause(&ep, vec![g]), Some(("wrong_object", None)));
        // An obstacle went up while the target only got a touch: the wrong
        // object, not a lift failure.
        let mut touched = grasp(0, 4);
        touched.obstacle_rise_m = Some(0.12);
        touched.lift_kind = Some("never_gripped".into());
        touched.max_target_lift_m = Some(0.01);
        assert_eq!(
            cause(&ep, vec![touched.clone()]),
            Some(("wrong_object", None))
        );
        // Carried, if too low: the target's lift failure.
        touched.lift_kind = Some("carried_too_low".into());
        touched.max_target_lift_m = Some(0.1);
        assert_eq!(
            cause(&ep, vec![touched]),
            Some(("lift_failure", Some("carried_too_low")))
        );
    }

    #[test]
    fn rule_budget_exhausted() {
        // Lifted and held long enough, yet not a success (for example a
        // budget that ran out during the hold): nothing else explains it.
        let mut ep = failed_episode();
        ep.max_lift_m = Some(0.2);
        ep.hold_time_s = Some(2.5);
        assert_eq!(
            cause(&ep, vec![grasp(0, 4)]),
            Some(("budget_exhausted", None))
        );
    }

    fn labels_of(s: StepRow, prev: Option<StepRow>) -> Vec<String> {
        step_labels(&s, prev.as_ref(), &TaxonomyConfig::default())
    }

    #[test]
    fn label_invalid_json_and_schema_and_unknown_object() {
        let s = step(0, None);
        assert_eq!(labels_of(s, None), ["invalid_json"]);
        let mut s = step(0, None);
        s.error_code = Some("out_of_range".into());
        assert_eq!(labels_of(s, None), ["invalid_schema"]);
        let mut s = step(0, None);
        s.error_code = Some("unknown_object".into());
        assert_eq!(labels_of(s, None), ["unknown_object"]);
        let mut s = step(0, None);
        s.error_code = Some("transport_error".into());
        assert_eq!(labels_of(s, None), ["transport_error"]);
    }

    #[test]
    fn label_precondition_and_feedback_codes() {
        let mut s = step(0, Some("lift"));
        s.success = false;
        s.feedback_code = Some("precondition_failed".into());
        // Once, by the taxonomy's name: not also under the code.
        assert_eq!(labels_of(s, None), ["precondition_violation"]);
        let mut s = step(0, Some("push"));
        s.success = false;
        s.feedback_code = Some("stuck_detected".into());
        assert_eq!(labels_of(s, None), ["stuck_detected"]);
    }

    #[test]
    fn label_ineffective_clearing() {
        let mut s = step(0, Some("push"));
        s.obstacle_displacement_m = Some(0.01);
        assert_eq!(labels_of(s, None), ["ineffective_clearing"]);
        // Moved enough, but the gap to the target did not grow.
        let mut s = step(0, Some("pull"));
        s.clearance_after_m = Some(0.005);
        assert_eq!(labels_of(s, None), ["ineffective_clearing"]);
        // Moved and made room: fine.
        assert!(labels_of(step(0, Some("push")), None).is_empty());
    }

    #[test]
    fn label_collateral_disturbance() {
        let mut s = step(0, Some("push"));
        s.target_displacement_m = Some(0.05);
        assert_eq!(labels_of(s, None), ["collateral_disturbance"]);
        // A grasp is meant to move the target.
        let mut g = grasp(0, 3);
        g.target_displacement_m = Some(0.15);
        assert!(labels_of(g, None).is_empty());
    }

    #[test]
    fn label_repeat_after_failure() {
        let mut prev = step(0, Some("push"));
        prev.success = false;
        prev.feedback_code = Some("stuck_detected".into());
        assert!(labels_of(step(1, Some("push")), Some(prev.clone()))
            .contains(&"repeat_after_failure".to_string()));
        // Repeating a success is not a repeat after failure.
        assert!(
            !labels_of(step(1, Some("push")), Some(step(0, Some("push"))))
                .contains(&"repeat_after_failure".to_string())
        );
        // A different action after the failure is not either.
        assert!(!labels_of(step(1, Some("pull")), Some(prev))
            .contains(&"repeat_after_failure".to_string()));
    }

    #[test]
    fn config_files_are_checked() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.json");
        std::fs::write(&p, r#"{"lift_min_m": 0.03}"#).unwrap();
        let c = TaxonomyConfig::load(&p).unwrap();
        assert_eq!(c.lift_min_m, 0.03);
        assert_eq!(c.hold_s, 2.0);
        std::fs::write(&p, r#"{"lift_mni_m": 0.03}"#).unwrap();
        let e = TaxonomyConfig::load(&p).unwrap_err().to_string();
        assert!(e.contains("t.json") && e.contains("lift_mni_m"), "{e}");
        std::fs::write(&p, r#"{"format_failure_run": 0}"#).unwrap();
        assert!(TaxonomyConfig::load(&p)
            .unwrap_err()
            .to_string()
            .contains("at least 1"));
    }
}
