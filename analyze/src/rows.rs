//! One recorded episode becomes one `episodes` row and one `steps` row per
//! planning step. Everything here is derived from logged fields; the column
//! meanings are documented in `docs/DATASET.md`.

use cleartrace_record::Episode;
use cleartrace_schemas::{
    AbsentPart, Action, CacheStatus, DetectedObject, FormatVersion, ObjectRole, ResponseSource,
    StepRecord,
};
use serde::Serialize;

use crate::causal::{knockout_cause, lift_kind};
use crate::taxonomy::{planner_finding, root_cause, step_labels, TaxonomyConfig};

/// One row of the `episodes` table. The `run` column is the hive partition.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeRow {
    pub episode_id: String,
    /// File name relative to the run directory.
    pub file: String,
    pub method: String,
    pub planner: String,
    pub model: Option<String>,
    /// Null when the recording does not name its target (an MCP-boundary
    /// recording without `--scene`).
    pub target: Option<String>,
    /// Clutter-Bench level 1-3; null when the recording does not say.
    pub level: Option<i32>,
    pub scene: String,
    pub source: String,
    /// `mode:source_episode_id` and the changes, for replays and what-ifs.
    pub lineage: Option<String>,
    /// The file holds an outcome and no damage.
    pub complete: bool,
    /// Null when no rule told whether the episode succeeded (the header's
    /// `absent` has `episode_success`); such episodes are left out of
    /// success rates.
    pub success: Option<bool>,
    pub termination: Option<String>,
    pub root_cause: Option<String>,
    pub root_cause_detail: Option<String>,
    /// `clearing_refused` or `repeated_failure` (docs/TAXONOMY.md); null otherwise.
    pub planner_finding: Option<String>,
    pub steps: i32,
    pub replans: i32,
    pub clearing_actions: i32,
    pub grasp_attempts: i32,
    pub invalid_replies: i32,
    /// First step whose feedback reported a failure.
    pub first_failure_step: Option<i32>,
    /// Null when the recording could not measure the lift (absent `target_lift`).
    pub max_lift_m: Option<f64>,
    pub hold_time_s: Option<f64>,
    pub episode_time_s: f64,
    pub vlm_calls: i32,
    pub vlm_latency_total_s: f64,
    pub vlm_latency_median_s: Option<f64>,
    pub vlm_latency_max_s: Option<f64>,
    pub prompt_tokens: i64,
    pub completion_tokens: i64,
    pub total_tokens: i64,
    pub cache_hits: i32,
    pub wall_time_s: f64,
}

/// One row of the `steps` table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepRow {
    pub episode_id: String,
    pub method: String,
    pub target: Option<String>,
    pub level: Option<i32>,
    pub scene: String,
    pub step: i32,
    /// Action name, absent when the reply was rejected.
    pub action: Option<String>,
    /// The action's arguments as compact JSON.
    pub args: Option<String>,
    pub valid: bool,
    /// Why the reply was rejected (a parse or transport code).
    pub error_code: Option<String>,
    /// The skill's error code in the feedback (cleartrace's canonical name).
    pub feedback_code: Option<String>,
    /// The error code as the skill server gave it, verbatim (MCP-boundary
    /// recordings; `collision_with_obstacle`, a code of the server's own).
    pub server_code: Option<String>,
    pub success: bool,
    /// Step-error labels (taxonomy).
    pub labels: Vec<String>,
    /// Distance the target moved during the step.
    pub target_displacement_m: Option<f64>,
    /// Largest displacement of any obstacle during the step.
    pub obstacle_displacement_m: Option<f64>,
    /// Largest rise of any obstacle during the step.
    pub obstacle_rise_m: Option<f64>,
    /// Smallest planar gap between the target and an obstacle, before and after.
    pub clearance_before_m: Option<f64>,
    pub clearance_after_m: Option<f64>,
    /// Null when the lift was not measured (absent `target_lift`).
    pub target_lift_m: Option<f64>,
    /// Most hand links (palm, knuckles, phalanges) in contact with the target at any tick; null without a trajectory.
    pub finger_contacts_max: Option<i32>,
    pub knocked_out: Vec<String>,
    /// Highest lift of the target at any sample of the step (the end of the
    /// step when it has no samples); null when the lift was not measured.
    pub max_target_lift_m: Option<f64>,
    /// Samples at which a robot link touched an obstacle (format 1.1);
    /// null for 1.0 files and steps without a trajectory.
    pub obstacle_contact_ticks: Option<i32>,
    /// The obstacles a robot link touched, sorted (format 1.1).
    pub contacted_obstacles: Vec<String>,
    /// The knocked-out object of this step first seen outside the workspace; null
    /// without a knock-out or without the poses to time it (1.0 files), as
    /// are the other `knockout_` columns.
    pub knockout_object: Option<String>,
    /// Episode time (s) of the last pose at which it was still where the step found it.
    pub knockout_onset_s: Option<f64>,
    /// The part of the skill running then: `descent_and_closing`, `lift`,
    /// `carry_and_hold` (a grasp), `clearing_stroke` (a push or pull),
    /// `between_skills` (already moving when the step began), `other_skill`.
    pub knockout_phase: Option<String>,
    /// What moved it: `hand`, `object` or `unknown`.
    pub knockout_mover: Option<String>,
    /// The hand link or the other object that moved it.
    pub knockout_mover_name: Option<String>,
    /// The largest force of that hand link on it just before it moved (N).
    pub knockout_force_n: Option<f64>,
    /// The target then: `untouched`, `touched`, `lifted`, `at_height`, `held`.
    pub knockout_target_state: Option<String>,
    /// A grasp that touched the target: `never_gripped`, `carried_too_low`,
    /// `slipped_in_hand` or `dropped` (null for other steps, steps without
    /// samples, and grasps that held; see docs/TAXONOMY.md).
    pub lift_kind: Option<String>,
    pub vlm_called: bool,
    /// Null when no VLM exchange is recorded with the step.
    pub latency_s: Option<f64>,
    pub prompt_tokens: Option<i64>,
    pub completion_tokens: Option<i64>,
    pub total_tokens: Option<i64>,
    pub cache: String,
    pub response_source: String,
    pub duration_s: f64,
}

impl StepRow {
    pub fn is_clearing(&self) -> bool {
        matches!(self.action.as_deref(), Some("push" | "pull"))
    }
    /// A reply arrived and was rejected (a transport error is no reply).
    pub fn is_rejected_reply(&self) -> bool {
        self.error_code
            .as_deref()
            .is_some_and(|c| c != "transport_error")
    }
    /// A call of a tool outside the skills that succeeded (an agent's
    /// `observe` at the MCP boundary): no action of the robot.
    pub fn is_observation_only(&self) -> bool {
        self.valid
            && self.success
            && self
                .action
                .as_deref()
                .is_some_and(|a| cleartrace_schemas::ActionKind::from_name(a).is_none())
    }
    pub fn is_grasp(&self) -> bool {
        self.action.as_deref() == Some("grasp")
    }
    /// Actions meant to move the target: the grasp, and raising, lowering or
    /// homing the arm (which carries a held target).
    pub fn moves_target_by_design(&self) -> bool {
        matches!(
            self.action.as_deref(),
            Some("grasp" | "lift" | "lower" | "initarm" | "inithand")
        )
    }
}

/// Serialises a unit-like enum to its serde name (`step_budget`, `no-vlm`).
pub fn serde_name<T: Serialize>(v: &T) -> String {
    match serde_json::to_value(v) {
        Ok(serde_json::Value::String(s)) => s,
        Ok(other) => other.to_string(),
        Err(_) => String::new(),
    }
}

fn args_json(a: &Action) -> Option<String> {
    let v = serde_json::to_value(a).ok()?;
    let args = v
        .get("args")
        .cloned()
        .unwrap_or(serde_json::Value::Object(Default::default()));
    Some(args.to_string())
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Footprint radius: half the larger horizontal extent, 0 when unknown.
fn radius(o: &DetectedObject) -> f64 {
    o.size_m.map_or(0.0, |s| s[0].max(s[1]) / 2.0)
}

/// Smallest planar gap between the target and any obstacle (negative when
/// footprints overlap). `None` without a target or obstacles.
fn clearance(objects: &[DetectedObject]) -> Option<f64> {
    let t = objects.iter().find(|o| o.role == ObjectRole::Target)?;
    let tp = t.world_from_object.translation_m;
    objects
        .iter()
        .filter(|o| o.role == ObjectRole::Obstacle)
        .map(|o| {
            let p = o.world_from_object.translation_m;
            ((p[0] - tp[0]).powi(2) + (p[1] - tp[1]).powi(2)).sqrt() - radius(t) - radius(o)
        })
        .reduce(f64::min)
}

fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    Some(if v.len() % 2 == 1 {
        v[m]
    } else {
        (v[m - 1] + v[m]) / 2.0
    })
}

/// Builds the rows of one episode, labels and root cause included.
pub fn episode_rows(ep: &Episode, file: &str, cfg: &TaxonomyConfig) -> (EpisodeRow, Vec<StepRow>) {
    let h = &ep.header;
    let method = h.method.as_str().to_string();
    // What the recording does not say is unknown, not `L0` and blank.
    let target = Some(h.scene.target.name.clone()).filter(|t| !t.is_empty());
    let level = Some(i32::from(h.scene.level)).filter(|l| *l > 0);
    let scene = h.scene.scene_id.clone();

    let target_z0 = ep.steps.first().and_then(|s| {
        s.observation
            .objects
            .iter()
            .find(|o| o.role == ObjectRole::Target)
            .map(|o| o.world_from_object.translation_m[2])
    });
    let cx = StepContext {
        id: &h.episode_id,
        method: &method,
        target: target.as_deref(),
        level,
        scene: &scene,
        target_z0,
        // The simulation records contacts from 1.1 on; another source only
        // says it measured them by recording some.
        has_contacts: h.format_version >= FormatVersion { major: 1, minor: 1 }
            && (h.source == cleartrace_schemas::Source::Sim
                || ep.steps.iter().any(|s| {
                    s.trajectory
                        .samples
                        .iter()
                        .any(|t| !t.obstacle_contacts.is_empty())
                })),
        cfg,
    };
    let mut steps: Vec<StepRow> = Vec::with_capacity(ep.steps.len());
    for (i, s) in ep.steps.iter().enumerate() {
        // A damaged file can have a hole in its steps: neighbours across it
        // are not "before" and "after".
        let next = ep.steps.get(i + 1).filter(|n| n.step() == s.step() + 1);
        let mut row = step_row(s, next, &cx);
        // The action before this one: at the MCP boundary an agent's
        // `observe` calls sit between its actions and are looked through.
        let mut expect = row.step - 1;
        let mut prev = None;
        for p in steps.iter().rev() {
            if p.step != expect {
                break;
            }
            if !p.is_observation_only() {
                prev = Some(p);
                break;
            }
            expect -= 1;
        }
        row.labels = step_labels(&row, prev, cfg);
        steps.push(row);
    }

    let outcome = ep.outcome.as_ref();
    let vlm: Vec<&StepRow> = steps.iter().filter(|s| s.vlm_called).collect();
    let mut latencies: Vec<f64> = vlm.iter().filter_map(|s| s.latency_s).collect();
    let sum_tokens = |f: fn(&StepRow) -> Option<i64>| steps.iter().filter_map(f).sum::<i64>();
    let lineage = h.lineage.as_ref().map(|l| {
        let mut s = format!("{}:{}", l.mode, l.source_episode_id);
        if !l.changes.is_empty() {
            s.push_str(&format!(" [{}]", l.changes.join(", ")));
        }
        s
    });
    let max_lift_traj = steps
        .iter()
        .filter_map(|s| s.target_lift_m)
        .fold(0.0f64, f64::max);
    // Measured when the header does not say otherwise and, for a recording
    // that marks it step by step (at the MCP boundary), some step measured it.
    let lift_measured = !h.absent.contains(&AbsentPart::TargetLift)
        && (ep.steps.is_empty()
            || ep
                .steps
                .iter()
                .any(|s| !s.observation.is_absent(AbsentPart::TargetLift)));
    let mut row = EpisodeRow {
        episode_id: h.episode_id.clone(),
        file: file.to_string(),
        method,
        planner: serde_name(&h.planner.kind),
        // A recording at a boundary may learn the model only from its
        // requests, after the header was written.
        model: h
            .planner
            .request
            .model
            .clone()
            .or_else(|| ep.steps.iter().find_map(|s| s.vlm.request.model.clone())),
        target,
        level,
        scene,
        source: serde_name(&h.source),
        lineage,
        complete: outcome.is_some() && !ep.is_damaged(),
        // An episode without an outcome did not succeed, unless nobody
        // could have told whether it did.
        success: if h.absent.contains(&AbsentPart::EpisodeSuccess) {
            None
        } else {
            Some(outcome.is_some_and(|o| o.succeeded()))
        },
        termination: outcome.map(|o| serde_name(&o.termination)),
        root_cause: None,
        root_cause_detail: None,
        planner_finding: None,
        steps: steps.len() as i32,
        replans: outcome.map_or(0, |o| o.replans as i32),
        clearing_actions: steps.iter().filter(|s| s.valid && s.is_clearing()).count() as i32,
        grasp_attempts: steps.iter().filter(|s| s.valid && s.is_grasp()).count() as i32,
        invalid_replies: steps.iter().filter(|s| s.is_rejected_reply()).count() as i32,
        first_failure_step: steps.iter().find(|s| !s.success).map(|s| s.step),
        max_lift_m: lift_measured.then(|| outcome.map_or(max_lift_traj, |o| o.max_target_lift_m)),
        // By its definition, from the trajectory: the longest time at or
        // above the success height (1.0 recorders counted only the hold phase).
        // A recording without samples keeps its recorder's figure.
        // A recording at the MCP boundary has no samples and its recorder
        // measures no hold: null, not its 0.
        hold_time_s: (lift_measured
            && !(h.source == cleartrace_schemas::Source::External
                && h.absent.contains(&AbsentPart::Trajectory)))
        .then(|| {
            if ep.steps.iter().all(|s| s.trajectory.samples.is_empty()) {
                outcome.map_or(0.0, |o| o.hold_time_s)
            } else {
                ep.steps
                    .iter()
                    .map(|s| hold_of(s, target_z0, cfg.success_height_m))
                    .fold(0.0, f64::max)
            }
        }),
        episode_time_s: outcome.map_or(0.0, |o| o.episode_time_s),
        vlm_calls: vlm.len() as i32,
        vlm_latency_total_s: latencies.iter().sum(),
        vlm_latency_median_s: median(&mut latencies),
        vlm_latency_max_s: latencies.iter().copied().reduce(f64::max),
        prompt_tokens: sum_tokens(|s| s.prompt_tokens),
        completion_tokens: sum_tokens(|s| s.completion_tokens),
        total_tokens: sum_tokens(|s| s.total_tokens),
        cache_hits: steps.iter().filter(|s| s.cache == "hit").count() as i32,
        wall_time_s: outcome.map_or(0.0, |o| o.wall_time_s),
    };
    if let Some(d) = root_cause(&row, &steps, cfg) {
        row.root_cause = Some(d.root_cause.to_string());
        row.root_cause_detail = d.detail.map(str::to_string);
    }
    row.planner_finding = planner_finding(&row, &steps, cfg).map(str::to_string);
    (row, steps)
}

/// The target's lift above `target_z0` at every sample of the step.
fn lift_of(s: &StepRecord, target_z0: Option<f64>) -> Vec<f64> {
    let Some(z0) = target_z0 else {
        return Vec::new();
    };
    s.trajectory
        .samples
        .iter()
        .map(|t| t.world_from_target.translation_m[2] - z0)
        .collect()
}

/// The longest hold of one step: consecutive samples with the target at
/// least `height_m` above `target_z0`, in seconds.
fn hold_of(s: &StepRecord, target_z0: Option<f64>, height_m: f64) -> f64 {
    let rate = s.trajectory.control_rate_hz;
    match target_z0 {
        Some(z0) if rate.is_finite() && rate > 0.0 => {
            cleartrace_schemas::longest_hold_s(&s.trajectory.samples, z0, height_m, rate)
        }
        _ => 0.0,
    }
}

/// Fields of a step row that need the episode, not only the step.
struct StepContext<'a> {
    id: &'a str,
    method: &'a str,
    target: Option<&'a str>,
    level: Option<i32>,
    scene: &'a str,
    /// The target's height at the start of the episode.
    target_z0: Option<f64>,
    /// The file is format 1.1 or later: samples carry obstacle contacts.
    has_contacts: bool,
    cfg: &'a TaxonomyConfig,
}

fn step_row(s: &StepRecord, next: Option<&StepRecord>, cx: &StepContext) -> StepRow {
    let StepContext {
        id,
        method,
        target,
        level,
        scene,
        target_z0,
        has_contacts,
        cfg,
    } = *cx;
    let ko = knockout_cause(s, target_z0, cfg);
    let before = &s.observation.objects;
    // The poses after the step: recorded with its outcome (format 1.1),
    // else the next step's observation (the last step of a 1.0 file has none).
    let recorded_after: Option<Vec<DetectedObject>> =
        (!s.outcome.objects_after.is_empty()).then(|| {
            before
                .iter()
                .filter_map(|o| {
                    s.outcome
                        .objects_after
                        .iter()
                        .find(|a| a.name == o.name)
                        .map(|a| DetectedObject {
                            world_from_object: a.world_from_object,
                            ..o.clone()
                        })
                })
                .collect()
        });
    let after = recorded_after
        .as_ref()
        .or_else(|| next.map(|n| &n.observation.objects));
    let target_before = before
        .iter()
        .find(|o| o.role == ObjectRole::Target)
        .map(|o| o.world_from_object.translation_m);
    // The target's pose after the step: the poses after it (recorded, or
    // the next observation), else the last trajectory sample, else
    // (nothing ran) where it was.
    let target_after = after
        .and_then(|objs| {
            objs.iter()
                .find(|o| o.role == ObjectRole::Target)
                .map(|o| o.world_from_object.translation_m)
        })
        .or_else(|| {
            s.trajectory
                .samples
                .last()
                .map(|t| t.world_from_target.translation_m)
        })
        .or(target_before);
    let target_displacement_m = match (target_before, target_after) {
        (Some(b), Some(a)) => Some(dist(a, b)),
        _ => None,
    };
    let (mut obstacle_displacement_m, mut obstacle_rise_m) = (None, None);
    if let Some(after) = after {
        for o in before.iter().filter(|o| o.role == ObjectRole::Obstacle) {
            if let Some(a) = after.iter().find(|a| a.name == o.name) {
                let (p, q) = (
                    o.world_from_object.translation_m,
                    a.world_from_object.translation_m,
                );
                let d = dist(p, q);
                obstacle_displacement_m =
                    Some(obstacle_displacement_m.map_or(d, |m: f64| m.max(d)));
                let r = q[2] - p[2];
                obstacle_rise_m = Some(obstacle_rise_m.map_or(r, |m: f64| m.max(r)));
            }
        }
    }
    let fb = &s.outcome.feedback;
    let usage = s.vlm.usage;
    let absent = |p: AbsentPart| s.observation.is_absent(p);
    let t0 = s.observation.t_ns;
    StepRow {
        episode_id: id.to_string(),
        method: method.to_string(),
        target: target.map(str::to_string),
        level,
        scene: scene.to_string(),
        step: s.step() as i32,
        action: s
            .action
            .kind()
            .map(|k| k.as_str().to_string())
            .or_else(|| s.action.external_call().map(|c| c.name.clone())),
        args: match (&s.action.action, s.action.external_call()) {
            (Some(a), _) => args_json(a),
            (None, Some(c)) => Some(c.arguments.to_string()),
            (None, None) => None,
        },
        // A call of a tool outside the skills is not a rejected reply.
        valid: s.action.action.is_some() || s.action.external_call().is_some(),
        error_code: s.action.error.as_ref().map(|e| e.code.as_str().to_string()),
        feedback_code: if s.action.action.is_some() || s.action.external_call().is_some() {
            fb.error.map(|c| c.as_str().to_string())
        } else {
            None
        },
        server_code: fb.code.clone(),
        success: fb.success,
        labels: Vec::new(),
        target_displacement_m,
        obstacle_displacement_m,
        obstacle_rise_m,
        clearance_before_m: clearance(before),
        clearance_after_m: after.and_then(|a| clearance(a)),
        target_lift_m: (!absent(AbsentPart::TargetLift)).then_some(s.outcome.target_lift_m),
        finger_contacts_max: (!absent(AbsentPart::Trajectory)).then(|| {
            s.trajectory
                .samples
                .iter()
                .map(|t| t.finger_contacts)
                .max()
                .unwrap_or(0) as i32
        }),
        knocked_out: s.outcome.knocked_out.clone(),
        max_target_lift_m: (!absent(AbsentPart::TargetLift)).then(|| {
            lift_of(s, target_z0)
                .into_iter()
                .fold(s.outcome.target_lift_m, f64::max)
        }),
        obstacle_contact_ticks: (has_contacts && !absent(AbsentPart::Trajectory)).then(|| {
            s.trajectory
                .samples
                .iter()
                .filter(|t| !t.obstacle_contacts.is_empty())
                .count() as i32
        }),
        contacted_obstacles: {
            let mut names: Vec<String> = s
                .trajectory
                .samples
                .iter()
                .flat_map(|t| t.obstacle_contacts.iter().map(|c| c.object.clone()))
                .collect();
            names.sort();
            names.dedup();
            names
        },
        knockout_object: ko.as_ref().map(|k| k.object.clone()),
        knockout_onset_s: ko.as_ref().map(|k| k.onset_s),
        knockout_phase: ko.as_ref().map(|k| k.phase.to_string()),
        knockout_mover: ko.as_ref().map(|k| k.mover.to_string()),
        knockout_mover_name: ko.as_ref().and_then(|k| k.mover_name.clone()),
        knockout_force_n: ko.as_ref().and_then(|k| k.force_n),
        knockout_target_state: ko.as_ref().map(|k| k.target_state.to_string()),
        lift_kind: (s.action.kind().map(|k| k.as_str()) == Some("grasp")
            && !s.outcome.feedback.success)
            .then(|| lift_kind(s, target_z0, cfg))
            .flatten()
            .map(str::to_string),
        vlm_called: s.vlm.source != ResponseSource::None && !absent(AbsentPart::Vlm),
        latency_s: (!absent(AbsentPart::Vlm)).then_some(s.vlm.latency_s),
        prompt_tokens: usage.map(|u| i64::from(u.prompt_tokens)),
        completion_tokens: usage.map(|u| i64::from(u.completion_tokens)),
        total_tokens: usage.map(|u| i64::from(u.total_tokens)),
        cache: match s.vlm.cache {
            CacheStatus::Hit => "hit",
            CacheStatus::Miss => "miss",
            CacheStatus::Bypass => "bypass",
        }
        .to_string(),
        response_source: serde_name(&s.vlm.source),
        duration_s: s.outcome.t_end_ns.saturating_sub(t0) as f64 * 1e-9,
    }
}

#[cfg(test)]
mod tests {
    //! The derived quantities on whole recorded episodes, built by hand from
    //! a synthetic episode.
    use cleartrace_record::synth::{self, SynthSpec};
    use cleartrace_record::{Episode, ReadReport};
    use cleartrace_schemas::{Action, ErrorCode, Side, StepAction};

    use super::*;

    fn episode(steps: u32) -> Episode {
        let spec = SynthSpec {
            episode_id: "hand-built".into(),
            steps,
            objects: 3,
            success: false,
            ..Default::default()
        };
        let (header, mut steps, outcome) = synth::episode(&spec);
        // A still world: every step observes the poses of step 0.
        let first = steps[0].observation.objects.clone();
        for s in &mut steps {
            s.observation.objects = first.clone();
        }
        Episode {
            path: "hand-built.mcap".into(),
            header,
            steps,
            outcome: Some(outcome),
            report: ReadReport::default(),
        }
    }

    fn set_action(ep: &mut Episode, k: usize, a: Action) {
        ep.steps[k].action = StepAction::valid(k as u32, a, "test");
        ep.steps[k].outcome.feedback.success = true;
        ep.steps[k].outcome.feedback.error = None;
    }

    /// Moves an obstacle between the observation of step `k` and the next one.
    fn move_obstacle(ep: &mut Episode, k: usize, name: &str, dx: f64, dz: f64) {
        for later in ep.steps.iter_mut().skip(k + 1) {
            let o = later
                .observation
                .objects
                .iter_mut()
                .find(|o| o.name == name)
                .unwrap();
            o.world_from_object.translation_m[0] += dx;
            o.world_from_object.translation_m[2] += dz;
        }
    }

    #[test]
    fn displacements_clearances_and_labels_come_from_the_observations() {
        let mut ep = episode(3);
        let obstacle = ep.steps[0].observation.objects[1].name.clone();
        // Step 0 pushes the obstacle 5 cm along x; step 1 pushes and moves nothing.
        set_action(
            &mut ep,
            0,
            Action::Push {
                side: Side::Left,
                dist_m: 0.05,
            },
        );
        set_action(
            &mut ep,
            1,
            Action::Push {
                side: Side::Left,
                dist_m: 0.05,
            },
        );
        move_obstacle(&mut ep, 0, &obstacle, 0.05, 0.0);
        let (row, steps) = episode_rows(&ep, "e.mcap", &TaxonomyConfig::default());
        assert_eq!(row.clearing_actions, 2);
        let d0 = steps[0].obstacle_displacement_m.unwrap();
        assert!((d0 - 0.05).abs() < 1e-9, "{d0}");
        assert_eq!(steps[1].obstacle_displacement_m, Some(0.0));
        assert!(
            steps[1]
                .labels
                .contains(&"ineffective_clearing".to_string()),
            "{:?}",
            steps[1].labels
        );
        // The same push after a success is no repeat after failure.
        assert!(!steps[1]
            .labels
            .contains(&"repeat_after_failure".to_string()));
        assert!(steps[0].clearance_before_m.is_some() && steps[0].clearance_after_m.is_some());
        // The last step has no next observation.
        assert_eq!(steps[2].obstacle_displacement_m, None);
        assert_eq!(steps[2].clearance_after_m, None);
        let args: serde_json::Value =
            serde_json::from_str(steps[1].args.as_deref().unwrap()).unwrap();
        assert_eq!(args, serde_json::json!({"side": "left", "dist_m": 0.05}));
    }

    #[test]
    fn a_knocked_out_obstacle_is_the_root_cause() {
        let mut ep = episode(3);
        let obstacle = ep.steps[0].observation.objects[2].name.clone();
        ep.steps[1].outcome.knocked_out = vec![obstacle];
        let (row, _) = episode_rows(&ep, "e.mcap", &TaxonomyConfig::default());
        assert_eq!(row.success, Some(false));
        assert_eq!(row.root_cause.as_deref(), Some("obstacle_knocked_out"));
    }

    #[test]
    fn rejected_replies_count_and_name_their_code() {
        let mut ep = episode(4);
        for k in 0..3 {
            ep.steps[k].action = StepAction::invalid(k as u32, ErrorCode::InvalidJson, "not JSON");
            ep.steps[k].outcome.feedback.success = false;
        }
        let (row, steps) = episode_rows(&ep, "e.mcap", &TaxonomyConfig::default());
        assert_eq!(row.invalid_replies, 3);
        assert_eq!(steps[0].error_code.as_deref(), Some("invalid_json"));
        assert_eq!(steps[0].labels, ["invalid_json"]);
        assert_eq!(row.first_failure_step, Some(0));
        assert_eq!(row.root_cause.as_deref(), Some("planner_format_failure"));
    }

    #[test]
    fn a_wrong_object_lifted_during_a_grasp() {
        let mut ep = episode(3);
        let obstacle = ep.steps[0].observation.objects[1].name.clone();
        for k in 0..2 {
            set_action(&mut ep, k, Action::Grasp {});
            for s in &mut ep.steps[k].trajectory.samples {
                s.finger_contacts = 0;
            }
        }
        ep.steps[2].action = StepAction::invalid(2, ErrorCode::InvalidJson, "x");
        move_obstacle(&mut ep, 0, &obstacle, 0.0, 0.12);
        let (row, steps) = episode_rows(&ep, "e.mcap", &TaxonomyConfig::default());
        assert!((steps[0].obstacle_rise_m.unwrap() - 0.12).abs() < 1e-9);
        assert_eq!(row.grasp_attempts, 2);
        assert_eq!(row.root_cause.as_deref(), Some("wrong_object"));
    }

    #[test]
    fn a_file_without_outcome_is_incomplete() {
        let mut ep = episode(2);
        ep.outcome = None;
        let (row, _) = episode_rows(&ep, "e.mcap", &TaxonomyConfig::default());
        assert!(!row.complete && row.success == Some(false));
        assert_eq!(row.termination, None);
        assert_eq!(row.root_cause.as_deref(), Some("infrastructure_error"));
    }

    /// A synthetic episode as `proxy mcp` records one: external, no
    /// trajectories, no lift measured, `observe` calls between the actions
    /// (steps 0 and 2), and two grasps the server refused with its own code.
    fn boundary(rule: bool, scene: bool) -> Episode {
        use cleartrace_schemas::{McpCall, Source, Termination};
        let mut ep = episode(4);
        ep.header.source = Source::External;
        ep.header.absent = vec![AbsentPart::Camera, AbsentPart::Trajectory];
        if !rule {
            ep.header.absent.push(AbsentPart::EpisodeSuccess);
        }
        if !scene {
            ep.header.absent.push(AbsentPart::Scene);
            ep.header.scene.target.name.clear();
            ep.header.scene.level = 0;
        }
        for (k, s) in ep.steps.iter_mut().enumerate() {
            s.trajectory.samples.clear();
            s.observation.absent = vec![AbsentPart::Trajectory, AbsentPart::TargetLift];
            let tool = if k % 2 == 0 { "observe" } else { "grasp" };
            s.action = StepAction {
                step: k as u32,
                action: (tool == "grasp").then_some(Action::Grasp {}),
                reason: String::new(),
                error: None,
                warnings: Vec::new(),
                tool_call: Some(McpCall {
                    name: tool.into(),
                    arguments: serde_json::json!({}),
                }),
            };
            let fb = &mut s.outcome.feedback;
            fb.action = tool.into();
            fb.success = tool == "observe";
            fb.error = (tool == "grasp").then_some(ErrorCode::CollisionDetected);
            fb.code = (tool == "grasp").then(|| "collision_with_obstacle".to_string());
            s.outcome.knocked_out.clear();
        }
        let o = ep.outcome.as_mut().unwrap();
        o.success = rule.then_some(false);
        o.termination = Termination::Ended;
        o.hold_time_s = 0.0;
        ep
    }

    #[test]
    fn a_boundary_recording_leaves_unknown_what_nobody_told_it() {
        let ep = boundary(false, false);
        let (row, steps) = episode_rows(&ep, "e.mcap", &TaxonomyConfig::default());
        assert_eq!(row.success, None, "no rule: unknown, not false");
        assert_eq!((row.target.as_deref(), row.level), (None, None));
        assert_eq!(row.root_cause, None, "no failure to explain");
        assert_eq!(row.planner_finding, None);
        assert_eq!((row.max_lift_m, row.hold_time_s), (None, None));
        assert!(steps
            .iter()
            .all(|s| s.target.is_none() && s.level.is_none()));
    }

    #[test]
    fn a_boundary_failure_is_explained_by_what_the_server_said() {
        let ep = boundary(true, true);
        let (row, steps) = episode_rows(&ep, "e.mcap", &TaxonomyConfig::default());
        assert_eq!(row.success, Some(false));
        assert!(row.target.is_some() && row.level.is_some());
        // Both grasps were refused with the server's collision code: the
        // hand never got to the target, it touched an obstacle.
        assert_eq!(row.root_cause.as_deref(), Some("grasp_miss"));
        assert_eq!(
            row.root_cause_detail.as_deref(),
            Some("hand_touched_obstacle")
        );
        assert_eq!(
            steps[1].server_code.as_deref(),
            Some("collision_with_obstacle")
        );
        assert_eq!(
            steps[1].feedback_code.as_deref(),
            Some("collision_detected")
        );
        // The second grasp repeats the failed first one; the observe between
        // them is no action of the robot.
        assert!(steps[2].is_observation_only());
        assert!(steps[3].labels.iter().any(|l| l == "repeat_after_failure"));
        // The planner finding: it grasped in clutter without clearing, which
        // the rules name before the repeat.
        assert_eq!(row.planner_finding.as_deref(), Some("clearing_refused"));
        assert_eq!(row.hold_time_s, None, "the proxy measures no hold");
    }

    #[test]
    fn a_boundary_grasp_that_lifted_the_target_touched_it() {
        let mut ep = boundary(true, true);
        // The server reported a lift of 8 cm for the second grasp.
        let s = &mut ep.steps[3];
        s.observation.absent = vec![AbsentPart::Trajectory];
        s.outcome.target_lift_m = 0.08;
        s.outcome.feedback.error = Some(ErrorCode::GraspFailed);
        s.outcome.feedback.code = Some("lift_too_low".into());
        let (row, _) = episode_rows(&ep, "e.mcap", &TaxonomyConfig::default());
        assert_eq!(row.root_cause.as_deref(), Some("lift_failure"), "{row:?}");
    }
}
