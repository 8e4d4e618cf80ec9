//! The offline default planner: deterministic geometric reasoning over the
//! detected objects, answering in exactly the VLM's JSON format, with a
//! reason, and changing strategy on failure feedback.
//!
//! Rules, in order:
//! 1. No obstacle within `clear_radius_m` of the target: `grasp`.
//! 2. Otherwise, unless some closing direction of the hand keeps the
//!    fingers' sweep clear of every obstacle, clear the obstacle nearest the
//!    target (the one the skills act on): of the six pushes and pulls
//!    (`push` away from the target, `pull` toward the robot base, each from
//!    the left, centre or right), the feasible one that leaves it farthest
//!    from the target, moved far enough to leave the clear radius. A stroke
//!    is feasible when the obstacle ends inside the workspace, is not driven
//!    toward the target, and the closed hand has room beside it, or, for an
//!    obstacle that is not round, the skill's one-finger stroke has room
//!    (`cleartrace_sim::stroke`) and neither the finger nor the obstacle it
//!    drives runs into another object on the way. Where the target rolls,
//!    the obstacle must also land clear of the target and of every other
//!    object. No feasible stroke: grasp first, and try the strokes anyway
//!    only after that grasp failed.
//! 3. Feedback: after `stuck_detected` or `collision_detected`, the same
//!    obstacle is tried with the other skill, then from the next side; after
//!    a failed grasp with clutter still near, clear more; after two failed
//!    grasps in a row, reset the arm and hand once. A stroke the skill
//!    refused (`precondition_failed`) is not tried again until some stroke
//!    has moved something.

use cleartrace_schemas::{
    Action, ActionKind, DetectedObject, ErrorCode, Feedback, ObjectRole, PlannerKind,
    ResponseSource, Side, VlmRequest, DIST_M_MAX,
};
use cleartrace_sim::stroke::FINGER_RADIUS_M;
use cleartrace_sim::{clearing_path, plan_finger_stroke, Footprint, SkillParams, HAND_RADIUS_M};

use crate::source::{action_reply, plan_reply, PlanRequest, Planner, Reply};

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
    /// Grasp directly when the fingers' sweep can keep this far from every obstacle.
    pub sweep_clearance_m: f64,
}

impl Default for HeuristicParams {
    fn default() -> Self {
        HeuristicParams {
            clear_radius_m: 0.11,
            margin_m: 0.03,
            min_dist_m: 0.04,
            workspace_half_m: 0.18,
            sweep_clearance_m: 0.01,
        }
    }
}

pub struct Heuristic {
    pub params: HeuristicParams,
}

impl Heuristic {
    pub fn new() -> Heuristic {
        Heuristic {
            params: HeuristicParams::default(),
        }
    }
}

impl Default for Heuristic {
    fn default() -> Self {
        Heuristic::new()
    }
}

pub(crate) fn xy(o: &DetectedObject) -> [f64; 2] {
    [
        o.world_from_object.translation_m[0],
        o.world_from_object.translation_m[1],
    ]
}

fn radius(o: &DetectedObject) -> f64 {
    o.size_m
        .map(|s| 0.5 * (s[0] * s[0] + s[1] * s[1]).sqrt())
        .unwrap_or(0.04)
}

pub(crate) fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

const ROBOT_BASE_XY: [f64; 2] = [-0.45, 0.0];

/// An object's footprint and top as the finger stroke's check reads them:
/// round when the catalog says so, otherwise its box (a top of 10 cm and a
/// box of 8 cm when the size is unknown).
fn footprint(o: &DetectedObject) -> Footprint {
    let t = o.world_from_object.translation_m;
    let half = o
        .size_m
        .map(|s| [0.5 * s[0], 0.5 * s[1]])
        .unwrap_or([0.04, 0.04]);
    let round = cleartrace_sim::catalog::lookup(&o.object_id)
        .or_else(|| cleartrace_sim::catalog::lookup(&o.name))
        .is_some_and(|spec| spec.rolling_damping > 0.0);
    Footprint {
        xy: [t[0], t[1]],
        yaw: crate::replay::planar_pose(&o.world_from_object).yaw_rad,
        half,
        round,
        top_z: o.size_m.map(|s| t[2] + 0.5 * s[2]).unwrap_or(0.1),
    }
}

fn lerp(a: [f64; 2], b: [f64; 2], s: f64) -> [f64; 2] {
    [a[0] + (b[0] - a[0]) * s, a[1] + (b[1] - a[1]) * s]
}

fn unit_toward(from: [f64; 2], to: [f64; 2]) -> [f64; 2] {
    let d = dist(from, to).max(1e-9);
    [(to[0] - from[0]) / d, (to[1] - from[1]) / d]
}

/// Reach of the fingers and thumb along the hand's closing axis (m).
const SWEEP_REACH_M: f64 = 0.13;

/// The largest, over 12 closing directions, of the smallest gap between the
/// fingers' sweep segment through the target and an obstacle's footprint.
pub(crate) fn best_sweep_clearance(
    t: &DetectedObject,
    obstacles: &[(&DetectedObject, f64)],
) -> f64 {
    let c = xy(t);
    (0..12)
        .map(|k| {
            let yaw = f64::from(k) * std::f64::consts::PI / 12.0;
            let (s, co) = (libm::sin(yaw), libm::cos(yaw));
            obstacles
                .iter()
                .map(|(o, _)| {
                    let p = xy(o);
                    let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
                    let along = (dx * co + dy * s).abs();
                    let across = (-dx * s + dy * co).abs();
                    let beyond = (along - SWEEP_REACH_M).max(0.0);
                    (beyond * beyond + across * across).sqrt() - radius(o) - 0.02
                })
                .fold(f64::INFINITY, f64::min)
        })
        .fold(f64::NEG_INFINITY, f64::max)
}

impl Heuristic {
    /// The action for the current scene and history, with its reason.
    pub fn decide(
        &self,
        target: &str,
        objects: &[DetectedObject],
        history: &[(Option<Action>, Feedback)],
    ) -> (Action, String) {
        let p = &self.params;
        let Some(t) = objects
            .iter()
            .find(|o| o.role == ObjectRole::Target || o.name == target)
        else {
            return (
                Action::Grasp {},
                "the target is not among the detected objects; trying the grasp".into(),
            );
        };
        let tp = xy(t);
        let mut obstacles: Vec<(&DetectedObject, f64)> = objects
            .iter()
            .filter(|o| o.name != t.name)
            .map(|o| (o, dist(xy(o), tp)))
            .collect();
        obstacles.sort_by(|a, b| a.1.total_cmp(&b.1).then_with(|| a.0.name.cmp(&b.0.name)));
        if let Some(reset) = recovery(history) {
            return reset;
        }
        let last = history.last();

        // The hand can grasp when some closing direction leaves the fingers'
        // sweep clear of every obstacle (the grasp picks that direction).
        let sweep_clear = best_sweep_clearance(t, &obstacles) >= p.sweep_clearance_m;
        let grasp_failed_here = matches!(last, Some((Some(Action::Grasp {}), f)) if !f.success);
        let nearest_inside = obstacles
            .iter()
            .find(|(_, d)| *d < p.clear_radius_m)
            .filter(|_| !sweep_clear || grasp_failed_here);
        let Some(&(o, d)) = nearest_inside else {
            let why = match obstacles.first() {
                Some((o, d)) => format!("the nearest obstacle, {}, is {:.0} mm from the {}: the hand has room; grasping", o.name, d * 1e3, t.name),
                None => format!("nothing around the {}; grasping", t.name),
            };
            return (Action::Grasp {}, why);
        };
        let needed = (p.clear_radius_m + p.margin_m - d).clamp(p.min_dist_m, DIST_M_MAX);
        let dist_m = if grasp_failed_here {
            (needed + 0.04).min(DIST_M_MAX)
        } else {
            needed
        };
        let clearing = Clearing {
            t,
            tp,
            o,
            op: xy(o),
            d,
            ro: radius(o),
            dist_m,
            obstacles: &obstacles,
            // The target first, then the obstacles: what the finger stroke's check sees.
            footprints: std::iter::once(t)
                .chain(obstacles.iter().map(|(k, _)| *k))
                .map(footprint)
                .collect(),
            pushed: 1 + obstacles
                .iter()
                .position(|(k, _)| k.name == o.name)
                .unwrap_or(0),
        };
        let tried = tried_strokes(history);
        let (kind, side, feasible) = match clearing.best_stroke(p, &tried) {
            Some((k, s)) => (k, s, true),
            // No stroke has room: a blind push would shove the clutter into the
            // target, so grasp first; only after a failed grasp try them anyway.
            None if !grasp_failed_here => {
                return (Action::Grasp {}, format!("{} is {:.0} mm from the {}, but no push or pull has room for the hand; grasping directly", o.name, d * 1e3, t.name));
            }
            None => match [
                (ActionKind::Push, Side::Left),
                (ActionKind::Push, Side::Right),
                (ActionKind::Pull, Side::Center),
            ]
            .into_iter()
            .find(|c| !tried.contains(c))
            {
                Some((k, s)) => (k, s, false),
                None => {
                    return (
                        Action::Grasp {},
                        format!(
                        "no push or pull of {} looks feasible and all were tried; grasping anyway",
                        o.name
                    ),
                    )
                }
            },
        };
        let action = if kind == ActionKind::Pull {
            Action::Pull { side, dist_m }
        } else {
            Action::Push { side, dist_m }
        };
        let why = clearing.explain(p, kind, side, feasible, history);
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
            if let (Action::Push { dist_m, .. } | Action::Pull { dist_m, .. }, Some(t)) = (
                &a,
                objs.iter().find(|o| o.role == ObjectRole::Target).cloned(),
            ) {
                let tp = xy(&t);
                if let Some(o) = objs
                    .iter_mut()
                    .filter(|o| o.name != t.name)
                    .min_by(|a, b| dist(xy(a), tp).total_cmp(&dist(xy(b), tp)))
                {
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

/// After two failed grasps in a row, reset the arm (unless it was reset
/// lately); after an arm reset, open the hand.
fn recovery(history: &[(Option<Action>, Feedback)]) -> Option<(Action, String)> {
    let failed_grasps = history
        .iter()
        .rev()
        .take_while(|(a, f)| matches!(a, Some(Action::Grasp {})) && !f.success)
        .count();
    let recently_reset = history
        .iter()
        .rev()
        .take(3)
        .any(|(a, _)| matches!(a, Some(Action::InitArm {})));
    if failed_grasps >= 2 && !recently_reset {
        return Some((
            Action::InitArm {},
            format!(
                "{failed_grasps} grasps failed in a row; resetting the arm before trying again"
            ),
        ));
    }
    if let Some((Some(Action::InitArm {}), _)) = history.last() {
        return Some((
            Action::InitHand {},
            "arm reset; opening the hand too".into(),
        ));
    }
    None
}

/// The strokes not to try again: those that failed in a row up to now, and
/// every stroke the skill refused outright (`precondition_failed`: it did
/// not move, so the scene it refused is still there) since the last stroke
/// that moved something. A failed grasp in between does not make a refused
/// stroke feasible.
fn tried_strokes(history: &[(Option<Action>, Feedback)]) -> Vec<(ActionKind, Side)> {
    let stroke = |a: &Option<Action>| match a {
        Some(Action::Push { side, .. }) => Some((ActionKind::Push, *side)),
        Some(Action::Pull { side, .. }) => Some((ActionKind::Pull, *side)),
        _ => None,
    };
    let mut tried: Vec<(ActionKind, Side)> = history
        .iter()
        .rev()
        .take_while(|(a, f)| !f.success && stroke(a).is_some())
        .filter_map(|(a, _)| stroke(a))
        .collect();
    let refused = history
        .iter()
        .rev()
        .take_while(|(a, f)| {
            stroke(a).is_none() || (!f.success && f.error == Some(ErrorCode::PreconditionFailed))
        })
        .filter(|(_, f)| f.error == Some(ErrorCode::PreconditionFailed))
        .filter_map(|(a, _)| stroke(a));
    for s in refused {
        if !tried.contains(&s) {
            tried.push(s);
        }
    }
    tried
}

/// The obstacle to clear from around the target, and the scene as the
/// strokes' checks see it.
struct Clearing<'a> {
    t: &'a DetectedObject,
    tp: [f64; 2],
    o: &'a DetectedObject,
    op: [f64; 2],
    /// The obstacle's distance from the target (m).
    d: f64,
    /// The obstacle's radius (m).
    ro: f64,
    dist_m: f64,
    obstacles: &'a [(&'a DetectedObject, f64)],
    footprints: Vec<Footprint>,
    /// The obstacle's index in `footprints`.
    pushed: usize,
}

impl Clearing<'_> {
    /// The untried stroke that leaves the obstacle farthest from the target
    /// among those that are feasible, in a fixed order of preference.
    fn best_stroke(
        &self,
        p: &HeuristicParams,
        tried: &[(ActionKind, Side)],
    ) -> Option<(ActionKind, Side)> {
        let skill = SkillParams::default();
        let mut best: Option<(f64, ActionKind, Side)> = None;
        for (kind, side) in [
            (ActionKind::Push, Side::Center),
            (ActionKind::Push, Side::Left),
            (ActionKind::Push, Side::Right),
            (ActionKind::Pull, Side::Center),
            (ActionKind::Pull, Side::Left),
            (ActionKind::Pull, Side::Right),
        ] {
            if tried.contains(&(kind, side)) {
                continue;
            }
            let Some(score) = self.score(p, &skill, kind, side) else {
                continue;
            };
            if best.is_none_or(|(b, _, _)| score > b + 0.005) {
                best = Some((score, kind, side));
            }
        }
        best.map(|(_, k, s)| (k, s))
    }

    /// How far from the target the stroke leaves the obstacle, when it is
    /// feasible: the obstacle lands in the workspace clear of everything,
    /// is not driven toward the target, and the closed hand (or else one
    /// finger) has room.
    fn score(
        &self,
        p: &HeuristicParams,
        skill: &SkillParams,
        kind: ActionKind,
        side: Side,
    ) -> Option<f64> {
        let (t, tp, o, op, ro) = (self.t, self.tp, self.o, self.op, self.ro);
        let obstacles = self.obstacles;
        let path = clearing_path(
            kind == ActionKind::Pull,
            side,
            self.dist_m,
            tp,
            op,
            ro,
            ROBOT_BASE_XY,
            skill,
        );
        let room = |at: [f64; 2]| {
            dist(at, tp) >= radius(t) + HAND_RADIUS_M
                && obstacles.iter().all(|(k, _)| {
                    k.name == o.name || dist(xy(k), at) >= radius(k) + HAND_RADIUS_M - 0.01
                })
        };
        let end = path.obstacle_end;
        // Where the target rolls, the obstacle must land clear of it and of
        // everything else, or the clutter it is driven into rolls the target
        // away. A target that does not roll takes the lookahead's lesson: its
        // first clearing moves at level 3 all landed the obstacle against
        // another object and won 14 times in 20 (docs/VALIDATION.md).
        let lands = end[0].abs() < p.workspace_half_m
            && end[1].abs() < p.workspace_half_m
            && (!self.footprints[0].round
                || (dist(end, tp) > radius(t) + ro
                    && obstacles
                        .iter()
                        .all(|(k, _)| k.name == o.name || dist(xy(k), end) > radius(k) + ro)));
        // The stroke must not drive the obstacle through the target.
        let toward_target =
            (path.dir[0] * (tp[0] - op[0]) + path.dir[1] * (tp[1] - op[1])) / self.d.max(1e-6);
        // The closed hand where it has room, else one finger where
        // the finger has room and neither it nor the obstacle it drives
        // runs into anything else on the way.
        let footprints = &self.footprints;
        let pushed = self.pushed;
        let finger_clear = || match plan_finger_stroke(&path, self.dist_m, footprints, pushed) {
            Err(_) => false,
            // A finger on a ball sends it rolling sideways.
            Ok(_) if footprints[pushed].round => false,
            Ok(stroke) => {
                let moving = &footprints[pushed];
                !footprints.iter().enumerate().skip(1).any(|(i, k)| {
                    i != pushed
                        && (0..=8).any(|j| {
                            let s = f64::from(j) / 8.0;
                            let finger = lerp(stroke.start, stroke.end, s);
                            let carried = lerp(op, end, s);
                            k.gap(finger) < FINGER_RADIUS_M
                                || k.gap(carried) < moving.reach(unit_toward(carried, k.xy))
                        })
                })
            }
        };
        if !lands || toward_target > 0.3 || !(room(path.start) || finger_clear()) {
            return None;
        }
        Some(dist(end, tp))
    }

    /// The reason given for a stroke.
    fn explain(
        &self,
        p: &HeuristicParams,
        kind: ActionKind,
        side: Side,
        feasible: bool,
        history: &[(Option<Action>, Feedback)],
    ) -> String {
        let note = match history.last() {
            Some((Some(prev @ (Action::Push { .. } | Action::Pull { .. })), f)) if !f.success => {
                format!(
                    " The last {} failed ({}), so trying {} from the {} side.",
                    prev.kind(),
                    f.message,
                    kind,
                    side.as_str()
                )
            }
            _ => String::new(),
        };
        format!(
            "{} is {:.0} mm from the {}, inside the {:.0} mm the hand needs; {} it {:.0} mm {} from the {} side{}.{}",
            self.o.name,
            self.d * 1e3,
            self.t.name,
            p.clear_radius_m * 1e3,
            if kind == ActionKind::Pull { "pulling" } else { "pushing" },
            self.dist_m * 1e3,
            if kind == ActionKind::Pull { "toward the robot" } else { "away from the target" },
            side.as_str(),
            if feasible { "" } else { " (no stroke looks clear; trying anyway)" },
            note
        )
    }
}

impl Planner for Heuristic {
    fn kind(&self) -> PlannerKind {
        PlannerKind::Heuristic
    }
    /// It reads the detected objects' poses, never the pixels.
    fn reads_image(&self) -> bool {
        false
    }
    fn request(&self) -> VlmRequest {
        VlmRequest {
            model: Some(format!(
                "heuristic-v1 clear_radius_m={}",
                self.params.clear_radius_m
            )),
            ..Default::default()
        }
    }
    fn respond(&mut self, req: &PlanRequest<'_>) -> Reply {
        let raw = if req.whole_plan {
            plan_reply(&self.plan(req.target, req.objects))
        } else {
            let (a, why) = self.decide(req.target, req.objects, req.history);
            action_reply(&a, &why).to_string()
        };
        Reply::text(ResponseSource::Heuristic, raw)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cleartrace_sim::{SimParams, SimWorld};

    fn observed(scene: &str) -> Vec<DetectedObject> {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../fixtures/clutter-bench")
            .join(scene);
        let scene = cleartrace_sim::bench::read_scene(&path).unwrap();
        crate::engine::detected(&SimWorld::new(&scene, &SimParams::default()).unwrap())
    }

    /// Where the stroke leaves the obstacle nearest the target, and the
    /// other objects it lands against.
    fn landing(objects: &[DetectedObject], action: &Action) -> ([f64; 2], Vec<String>) {
        let (pull, side, dist_m) = match *action {
            Action::Push { side, dist_m } => (false, side, dist_m),
            Action::Pull { side, dist_m } => (true, side, dist_m),
            ref a => panic!("not a stroke: {a:?}"),
        };
        let t = objects
            .iter()
            .find(|o| o.role == ObjectRole::Target)
            .unwrap();
        let o = objects
            .iter()
            .filter(|o| o.role != ObjectRole::Target)
            .min_by(|a, b| dist(xy(a), xy(t)).total_cmp(&dist(xy(b), xy(t))))
            .unwrap();
        let path = clearing_path(
            pull,
            side,
            dist_m,
            xy(t),
            xy(o),
            radius(o),
            ROBOT_BASE_XY,
            &SkillParams::default(),
        );
        let end = path.obstacle_end;
        let against = objects
            .iter()
            .filter(|k| k.name != o.name && dist(xy(k), end) <= radius(k) + radius(o))
            .map(|k| k.name.clone())
            .collect();
        (end, against)
    }

    #[test]
    fn a_target_that_does_not_roll_is_cleared_into_the_clutter_and_a_rolling_one_is_not() {
        // Level 3: every stroke would drive the orange against another
        // object. Beside the potted meat can, which does not roll, that is
        // what the lookahead found to work; the heuristic clears first.
        let objects = observed("potted_meat_can-l3-02.json");
        let (action, why) = Heuristic::new().decide("potted_meat_can", &objects, &[]);
        assert!(
            matches!(action, Action::Push { .. } | Action::Pull { .. }),
            "{action:?}: {why}"
        );
        let (end, against) = landing(&objects, &action);
        assert!(end[0].abs() < 0.18 && end[1].abs() < 0.18, "{end:?}");
        assert!(!against.is_empty(), "{action:?} lands clear: {why}");

        // The same layout with a target that rolls: no stroke may land the
        // obstacle against anything, so it grasps first here.
        let mut rolling = objects.clone();
        let t = rolling
            .iter_mut()
            .find(|o| o.role == ObjectRole::Target)
            .unwrap();
        t.name = "apple".into();
        t.object_id = "013_apple".into();
        let (action, why) = Heuristic::new().decide("apple", &rolling, &[]);
        match action {
            Action::Grasp {} => {}
            ref stroke => {
                let (_, against) = landing(&rolling, stroke);
                assert!(
                    against.is_empty(),
                    "{stroke:?} lands against {against:?}: {why}"
                );
            }
        }
    }

    #[test]
    fn a_stroke_the_skill_refused_is_not_tried_again_after_a_failed_grasp() {
        let objects = observed("potted_meat_can-l3-03.json");
        let failed = |action: Action, error: ErrorCode| {
            (
                Some(action),
                Feedback {
                    action: String::new(),
                    success: false,
                    error: Some(error),
                    message: "refused".into(),
                    code: None,
                },
            )
        };
        let push_left = Action::Push {
            side: Side::Left,
            dist_m: 0.1,
        };
        let history = vec![
            failed(Action::Grasp {}, ErrorCode::GraspFailed),
            failed(push_left.clone(), ErrorCode::PreconditionFailed),
            failed(Action::Grasp {}, ErrorCode::GraspFailed),
        ];
        let h = Heuristic::new();
        let (action, why) = h.decide("potted_meat_can", &objects, &history);
        assert!(
            !matches!(
                action,
                Action::Push {
                    side: Side::Left,
                    ..
                }
            ),
            "{action:?}: {why}"
        );
        // A stroke that moved something in between lifts the ban.
        let mut moved = history.clone();
        moved.insert(
            2,
            (
                Some(Action::Pull {
                    side: Side::Center,
                    dist_m: 0.1,
                }),
                Feedback {
                    action: String::new(),
                    success: true,
                    error: None,
                    message: "pulled".into(),
                    code: None,
                },
            ),
        );
        assert!(!tried_strokes(&moved).contains(&(ActionKind::Push, Side::Left)));
        assert!(tried_strokes(&history).contains(&(ActionKind::Push, Side::Left)));
    }
}
