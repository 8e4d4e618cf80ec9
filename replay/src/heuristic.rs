//! The offline default planner: deterministic geometric reasoning over the
//! detected objects, answering in exactly the VLM's JSON format, with a
//! reason, and changing strategy on failure feedback.
//!
//! Rules, in order:
//! 1. No obstacle within `clear_radius_m` of the target: `grasp`.
//! 2. Otherwise clear the obstacle nearest the target (the one the skills
//!    act on): `push` it straight away from the target far enough to leave
//!    the clear radius, if its destination is inside the workspace and free;
//!    else `pull` it toward the robot base if that path is free; else push
//!    anyway with the longest stroke.
//! 3. Feedback: after `stuck_detected` or `collision_detected`, the same
//!    obstacle is tried with the other skill, then from the next side; after
//!    a failed grasp with clutter still near, clear more; after two failed
//!    grasps in a row, reset the arm and hand once.

use cleartrace_schemas::{Action, ActionKind, DetectedObject, ErrorCode, Feedback, ObjectRole, PlannerKind, ResponseSource, Side, VlmRequest, DIST_M_MAX};

use crate::source::{PlanRequest, Planner, Reply};

/// Tunables of the heuristic planner.
#[derive(Debug, Clone, PartialEq)]
pub struct HeuristicParams {
    /// Centre distance from the target within which an obstacle is in the way of the hand.
    pub clear_radius_m: f64,
    /// Extra distance pushed beyond the clear radius.
    pub margin_m: f64,
    /// Shortest push or pull worth doing.
    pub min_dist_m: f64,
    /// Destinations must stay within this half-width of the workspace centre.
    pub workspace_half_m: f64,
}

impl Default for HeuristicParams {
    fn default() -> Self {
        HeuristicParams { clear_radius_m: 0.11, margin_m: 0.03, min_dist_m: 0.04, workspace_half_m: 0.18 }
    }
}

pub struct Heuristic {
    pub params: HeuristicParams,
}

impl Heuristic {
    pub fn new() -> Heuristic {
        Heuristic { params: HeuristicParams::default() }
    }
}

impl Default for Heuristic {
    fn default() -> Self {
        Heuristic::new()
    }
}

fn xy(o: &DetectedObject) -> [f64; 2] {
    [o.world_from_object.translation_m[0], o.world_from_object.translation_m[1]]
}

fn radius(o: &DetectedObject) -> f64 {
    o.size_m.map(|s| 0.5 * (s[0] * s[0] + s[1] * s[1]).sqrt()).unwrap_or(0.04)
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn reply(action: &Action, reason: String) -> String {
    let mut v = serde_json::to_value(action).unwrap_or_default();
    if let Some(m) = v.as_object_mut() {
        m.insert("reason".into(), reason.into());
    }
    v.to_string()
}

const ROBOT_BASE_XY: [f64; 2] = [-0.45, 0.0];

impl Heuristic {
    /// The action for the current scene and history, with its reason.
    pub fn decide(&self, target: &str, objects: &[DetectedObject], history: &[(Option<Action>, Feedback)]) -> (Action, String) {
        let p = &self.params;
        let Some(t) = objects.iter().find(|o| o.role == ObjectRole::Target || o.name == target) else {
            return (Action::Grasp {}, "the target is not among the detected objects; trying the grasp".into());
        };
        let tp = xy(t);
        let mut obstacles: Vec<(&DetectedObject, f64)> =
            objects.iter().filter(|o| o.name != t.name).map(|o| (o, dist(xy(o), tp))).collect();
        obstacles.sort_by(|a, b| a.1.total_cmp(&b.1).then_with(|| a.0.name.cmp(&b.0.name)));
        let near: Vec<&(&DetectedObject, f64)> = obstacles.iter().filter(|(_, d)| *d < p.clear_radius_m).collect();

        let last = history.last();
        let failed_grasps = history.iter().rev().take_while(|(a, f)| matches!(a, Some(Action::Grasp {})) && !f.success).count();
        let recently_reset = history.iter().rev().take(3).any(|(a, _)| matches!(a, Some(Action::InitArm {})));
        if failed_grasps >= 2 && !recently_reset {
            return (Action::InitArm {}, format!("{failed_grasps} grasps failed in a row; resetting the arm before trying again"));
        }
        if let Some((Some(Action::InitArm {}), _)) = last {
            return (Action::InitHand {}, "arm reset; opening the hand too".into());
        }

        let Some(&&(o, d)) = near.first() else {
            let why = match obstacles.first() {
                Some((o, d)) => format!("the nearest obstacle, {}, is {:.0} mm from the {}: the hand has room; grasping", o.name, d * 1e3, t.name),
                None => format!("nothing around the {}; grasping", t.name),
            };
            return (Action::Grasp {}, why);
        };
        // After a failed grasp with nothing inside the radius we would have
        // grasped; with clutter inside, clear it (below) with a longer stroke.
        let op = xy(o);
        let away = if d > 1e-6 { [(op[0] - tp[0]) / d, (op[1] - tp[1]) / d] } else { [0.0, 1.0] };
        let needed = (p.clear_radius_m + p.margin_m - d).clamp(p.min_dist_m, DIST_M_MAX);
        let grasp_failed = matches!(last, Some((Some(Action::Grasp {}), f)) if !f.success);
        let dist_m = if grasp_failed { (needed + 0.04).min(DIST_M_MAX) } else { needed };
        let free = |dest: [f64; 2]| {
            dest[0].abs() < p.workspace_half_m
                && dest[1].abs() < p.workspace_half_m
                && obstacles.iter().all(|(k, _)| k.name == o.name || dist(xy(k), dest) > radius(k) + radius(o))
                && dist(dest, tp) > radius(t) + radius(o)
        };
        let push_dest = [op[0] + away[0] * dist_m, op[1] + away[1] * dist_m];
        let to_base = {
            let v = [ROBOT_BASE_XY[0] - op[0], ROBOT_BASE_XY[1] - op[1]];
            let n = (v[0] * v[0] + v[1] * v[1]).sqrt().max(1e-9);
            [v[0] / n, v[1] / n]
        };
        let pull_dest = [op[0] + to_base[0] * dist_m, op[1] + to_base[1] * dist_m];
        // Pulling drags toward the base: not through the target.
        let pull_clear = (to_base[0] * -away[0] + to_base[1] * -away[1]) < 0.5 && free(pull_dest);

        // Failures on this obstacle change the strategy.
        let failures: Vec<&(Option<Action>, Feedback)> = history
            .iter()
            .rev()
            .take_while(|(a, f)| !f.success && matches!(a, Some(Action::Push { .. } | Action::Pull { .. })))
            .filter(|(_, f)| matches!(f.error, Some(ErrorCode::StuckDetected | ErrorCode::CollisionDetected | ErrorCode::TargetNotReached | ErrorCode::IkFailed)))
            .collect();
        let mut kind = if free(push_dest) || !pull_clear { ActionKind::Push } else { ActionKind::Pull };
        let mut side = Side::Center;
        let mut note = String::new();
        if let Some((Some(prev), f)) = failures.first() {
            let prev_kind = prev.kind();
            let prev_side = match prev {
                Action::Push { side, .. } | Action::Pull { side, .. } => *side,
                _ => Side::Center,
            };
            let n = failures.len();
            kind = if n % 2 == 1 { if prev_kind == ActionKind::Push { ActionKind::Pull } else { ActionKind::Push } } else { prev_kind };
            side = if n >= 2 {
                match prev_side {
                    Side::Center => Side::Left,
                    Side::Left => Side::Right,
                    Side::Right => Side::Center,
                }
            } else {
                prev_side
            };
            note = format!(" The last {} failed ({}), so switching to {} from the {} side.", prev_kind, f.message, kind, side.as_str());
        }
        let action = if kind == ActionKind::Pull { Action::Pull { side, dist_m } } else { Action::Push { side, dist_m } };
        let why = format!(
            "{} is {:.0} mm from the {}, inside the {:.0} mm the hand needs; {} it {:.0} mm {}.{}",
            o.name,
            d * 1e3,
            t.name,
            p.clear_radius_m * 1e3,
            if kind == ActionKind::Pull { "pulling" } else { "pushing" },
            dist_m * 1e3,
            if kind == ActionKind::Pull { "toward the robot" } else { "away from the target" },
            note
        );
        (action, why)
    }

    /// A whole plan for `no-replan`: clear every obstacle inside the radius
    /// (nearest first, assuming each push succeeds), then grasp.
    pub fn plan(&self, target: &str, objects: &[DetectedObject]) -> Vec<(Action, String)> {
        let mut objs = objects.to_vec();
        let mut out = Vec::new();
        for _ in 0..6 {
            let (a, why) = self.decide(target, &objs, &[]);
            let done = matches!(a, Action::Grasp {});
            // Assume the push moved the nearest obstacle out of the radius.
            if let (Action::Push { dist_m, .. } | Action::Pull { dist_m, .. }, Some(t)) = (&a, objs.iter().find(|o| o.role == ObjectRole::Target).cloned()) {
                let tp = xy(&t);
                if let Some(o) = objs.iter_mut().filter(|o| o.name != t.name).min_by(|a, b| dist(xy(a), tp).total_cmp(&dist(xy(b), tp))) {
                    let op = xy(o);
                    let d = dist(op, tp).max(1e-6);
                    o.world_from_object.translation_m[0] += (op[0] - tp[0]) / d * dist_m;
                    o.world_from_object.translation_m[1] += (op[1] - tp[1]) / d * dist_m;
                }
            }
            out.push((a, why));
            if done {
                return out;
            }
        }
        out.push((Action::Grasp {}, "clearing planned; grasping".into()));
        out
    }
}

impl Planner for Heuristic {
    fn kind(&self) -> PlannerKind {
        PlannerKind::Heuristic
    }
    fn request(&self) -> VlmRequest {
        VlmRequest { model: Some(format!("heuristic-v1 clear_radius_m={}", self.params.clear_radius_m)), ..Default::default() }
    }
    fn respond(&mut self, req: &PlanRequest<'_>) -> Reply {
        let raw = if req.whole_plan {
            let plan: Vec<serde_json::Value> = self
                .plan(req.target, req.objects)
                .into_iter()
                .filter_map(|(a, why)| serde_json::from_str(&reply(&a, why)).ok())
                .collect();
            serde_json::Value::Array(plan).to_string()
        } else {
            let (a, why) = self.decide(req.target, req.objects, req.history);
            reply(&a, why)
        };
        Reply::text(ResponseSource::Heuristic, raw)
    }
}
