//! The lookahead planner: at every planning step, build a model world from
//! what the step observed (the detected objects' poses, the robot at home),
//! run each candidate action of the bounded action space in its own copy of
//! that model, optionally followed by a grasp, and choose by a documented
//! score. It answers in the VLM's JSON, with a reason that names the
//! candidates it compared and their scores.
//!
//! The model is built from the observation, not from the simulator's hidden
//! state, so the planner is not an oracle: velocities, the hand's pose and
//! contacts are not observed, and a prediction can be wrong, which is what
//! the closed loop's feedback is for. The same observation always gives the
//! same choice, so its episodes replay like any other.
//!
//! Each candidate can run in several models: the observed scene and copies
//! with every object moved by a fixed offset of about 2 mm (see
//! [`LookaheadParams::models`]), so that an outcome that hangs on a
//! millimetre (the ball that rolls off or does not) is not trusted; the
//! default is the observed scene alone (three models cost 2.3 times as much
//! and chose no better on the level-3 apple scenes, docs/VALIDATION.md).
//! Score of a candidate (higher is better), its mean over the models, each
//! from the model world after the candidate and, at depth 2, after the grasp
//! that follows a clearing move:
//!
//! | term | value |
//! |---|---|
//! | the target held at success height long enough | +100 |
//! | the target's peak lift, as a fraction of the success height (at most 1) | +10 x fraction |
//! | each obstacle knocked out of the workspace | -50 |
//! | the target knocked out | -100 |
//! | clearance of the best closing direction of the hand, clamped to [-5, 5] cm | +2 per cm |
//! | each obstacle whose centre is within the clear radius of the target | -2 |
//! | each planning step the sequence takes | -1 |
//! | each time this very action already failed in this episode | -30 |
//!
//! Candidates: `grasp`, and `push` and `pull` from the left, centre and
//! right with each stroke length of [`LookaheadParams::distances_m`]. The
//! skills that move only the hand (`move_to`, `lift`, `lower`, `init_arm`,
//! `init_hand`) are not candidates: in a model that starts with the robot
//! at home they leave the scene as it was. A grasp that holds with nothing
//! knocked out in every model is chosen without trying the rest. When no
//! candidate holds the target in the model, the planner defers to the
//! heuristic planner's rules (and says so in its reason): choosing by
//! clearance alone, it pushed the clutter around for a dozen steps.

use std::collections::BTreeMap;

use cleartrace_schemas::{
    Action, DetectedObject, Feedback, ObjectRole, PlannerKind, ResponseSource, SceneConfig,
    SceneObject, Side, VlmRequest,
};
use cleartrace_sim::{RobotConfig, SimParams, SimWorld, SkillParams};

use crate::heuristic::{best_sweep_clearance, dist, xy, HeuristicParams};
use crate::source::{action_reply, plan_reply, PlanRequest, Planner, Reply};

/// Tunables of the lookahead planner.
#[derive(Debug, Clone, PartialEq)]
pub struct LookaheadParams {
    /// 1: score the state after each candidate; 2: follow each clearing move
    /// with a grasp and score the state after it.
    pub depth: u8,
    /// Stroke lengths tried for every push and pull (m).
    pub distances_m: Vec<f64>,
    /// Models each candidate is run in: the observed scene, and the rest with
    /// every object's position moved by a fixed pseudo-random offset of
    /// `model_noise_m` (standard deviation). A candidate's score is its mean
    /// over the models, and a grasp counts as holding only when it holds in
    /// all of them: an outcome that hangs on a millimetre is not trusted.
    pub models: u32,
    pub model_noise_m: f64,
    /// Threads that simulate candidates (default: all cores).
    pub jobs: usize,
}

impl Default for LookaheadParams {
    fn default() -> Self {
        LookaheadParams {
            depth: 2,
            distances_m: vec![0.06, 0.10, 0.15],
            models: 1,
            model_noise_m: 0.002,
            jobs: std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1),
        }
    }
}

/// The candidate actions of one planning step, in the order they are tried
/// (the order breaks ties).
pub fn candidates(distances_m: &[f64]) -> Vec<Action> {
    let mut out = vec![Action::Grasp {}];
    for pull in [false, true] {
        for side in [Side::Left, Side::Center, Side::Right] {
            for &dist_m in distances_m {
                out.push(if pull {
                    Action::Pull { side, dist_m }
                } else {
                    Action::Push { side, dist_m }
                });
            }
        }
    }
    out
}

/// What one candidate did in the model.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    pub action: Action,
    pub score: f64,
    /// The target was held with nothing knocked out in every model.
    pub success: bool,
    /// Models in which it was.
    pub held: u32,
    pub models: u32,
    /// Objects the sequence knocked out.
    pub knocked_out: Vec<String>,
    /// The candidate's own feedback in the model.
    pub feedback: Feedback,
    /// Whether a grasp followed (depth 2).
    pub then_grasp: bool,
}

impl Evaluation {
    /// `push left 0.10 m -> grasp: held (score 97.0)`.
    pub fn describe(&self) -> String {
        let what = if self.held > 0 {
            format!("held in {}/{}", self.held, self.models)
        } else if !self.knocked_out.is_empty() {
            format!("{} knocked out", self.knocked_out.join(", "))
        } else if self.feedback.success {
            "not held".to_string()
        } else {
            self.feedback
                .error
                .map(|e| e.as_str().to_string())
                .unwrap_or_else(|| "failed".into())
        };
        format!(
            "{}{}: {what} ({:.1})",
            self.action.display(),
            if self.then_grasp { " then grasp" } else { "" },
            self.score
        )
    }
}

pub struct Lookahead {
    pub params: LookaheadParams,
    pub sim: SimParams,
    pub robot: RobotConfig,
    pub skills: SkillParams,
    /// The clear radius and sweep clearance of the score, shared with the heuristic.
    pub geometry: HeuristicParams,
}

impl Lookahead {
    pub fn new() -> Lookahead {
        Lookahead::with_params(LookaheadParams::default())
    }

    pub fn with_params(params: LookaheadParams) -> Lookahead {
        Lookahead {
            params,
            sim: SimParams::default(),
            robot: RobotConfig::default(),
            skills: SkillParams::default(),
            geometry: HeuristicParams::default(),
        }
    }
}

impl Lookahead {
    fn heuristic(&self) -> crate::heuristic::Heuristic {
        crate::heuristic::Heuristic {
            params: self.geometry.clone(),
        }
    }
}

impl Default for Lookahead {
    fn default() -> Self {
        Lookahead::new()
    }
}

/// A scene whose objects rest at the observed poses (target first).
pub fn observed_scene(target: &str, objects: &[DetectedObject]) -> Option<SceneConfig> {
    let as_scene = |d: &DetectedObject| SceneObject {
        name: d.name.clone(),
        object_id: d.object_id.clone(),
        pose: crate::replay::planar_pose(&d.world_from_object),
        settled: Some(d.world_from_object),
        geometry: None,
    };
    let t = objects
        .iter()
        .find(|o| o.role == ObjectRole::Target || o.name == target)?;
    Some(SceneConfig {
        benchmark: "observed".into(),
        scene_id: "observed".into(),
        target: as_scene(t),
        obstacles: objects
            .iter()
            .filter(|o| o.name != t.name)
            .map(as_scene)
            .collect(),
        level: 0,
        scene_index: 0,
        seed: None,
    })
}

/// The models of one observation: the observed scene first, then copies
/// with every object moved by a fixed pseudo-random offset (the same
/// offsets at every step, so the same observation gives the same models).
pub fn model_scenes(observed: &SceneConfig, models: u32, noise_m: f64) -> Vec<SceneConfig> {
    let mut rng = cleartrace_sim::SplitMix64::new(0x6c6f_6f6b_6168_6561);
    std::iter::once(observed.clone())
        .chain(
            (1..models.max(1))
                .map(|_| crate::replay::perturbed(observed, noise_m, 2.0 * noise_m, &mut rng)),
        )
        .collect()
}

/// One candidate over its models: the mean score, held only if held in all.
fn combine(models: &[Option<Evaluation>]) -> Option<Evaluation> {
    let ok: Vec<&Evaluation> = models.iter().flatten().collect();
    let first = (*ok.first()?).clone();
    let n = ok.len() as u32;
    let held = ok.iter().filter(|e| e.success).count() as u32;
    let mut knocked: Vec<String> = ok.iter().flat_map(|e| e.knocked_out.clone()).collect();
    knocked.sort();
    knocked.dedup();
    let mean = ok.iter().map(|e| e.score).sum::<f64>() / f64::from(n);
    Some(Evaluation {
        score: (mean * 1e3).round() / 1e3,
        success: held == n && n as usize == models.len(),
        held,
        models: n,
        knocked_out: knocked,
        ..first
    })
}

impl Lookahead {
    /// Runs `action` (and at depth 2 a grasp after a clearing move) in a
    /// fresh model of `scene`, and scores the result.
    fn evaluate(
        &self,
        scene: &SceneConfig,
        action: &Action,
        history: &[(Option<Action>, Feedback)],
    ) -> Option<Evaluation> {
        let mut world = SimWorld::with_robot(scene, &self.sim, &self.robot).ok()?;
        let target = world.target().name.clone();
        let z0 = f64::from(world.pose(world.target().body).translation.z);
        let first = world.execute(action, &self.skills, z0);
        let mut knocked: Vec<String> = world.knocked_out();
        let mut success = first.episode_success;
        let mut max_lift = first.max_target_lift_m;
        let mut steps = 1.0;
        let then_grasp = self.params.depth >= 2
            && !matches!(action, Action::Grasp {})
            && knocked.is_empty()
            && !success;
        if then_grasp {
            let g = world.execute(&Action::Grasp {}, &self.skills, z0);
            success = g.episode_success;
            max_lift = max_lift.max(g.max_target_lift_m);
            knocked = world.knocked_out();
            steps = 2.0;
        }
        let objects = crate::engine::detected(&world);
        let t = objects.iter().find(|o| o.name == target)?;
        let tp = xy(t);
        let obstacles: Vec<(&DetectedObject, f64)> = objects
            .iter()
            .filter(|o| o.name != target)
            .map(|o| (o, dist(xy(o), tp)))
            .collect();
        let clearance_cm = (best_sweep_clearance(t, &obstacles) * 100.0).clamp(-5.0, 5.0);
        let near = obstacles
            .iter()
            .filter(|(o, d)| *d < self.geometry.clear_radius_m && !knocked.contains(&o.name))
            .count() as f64;
        let failed_before = history
            .iter()
            .filter(|(a, f)| a.as_ref() == Some(action) && !f.success)
            .count() as f64;
        let success = success && knocked.is_empty();
        let lift_fraction = (max_lift / self.skills.success_lift_m).clamp(0.0, 1.0);
        let score = if success { 100.0 } else { 0.0 } + 10.0 * lift_fraction
            - 50.0 * knocked.iter().filter(|n| **n != target).count() as f64
            - if knocked.contains(&target) {
                100.0
            } else {
                0.0
            }
            + 2.0 * clearance_cm
            - 2.0 * near
            - steps
            - 30.0 * failed_before;
        Some(Evaluation {
            action: action.clone(),
            score,
            success,
            held: u32::from(success),
            models: 1,
            knocked_out: knocked,
            feedback: first.feedback,
            then_grasp,
        })
    }

    /// Every candidate's evaluation over `scenes` (the models), in
    /// candidate order, in parallel over `jobs` threads; the result does not
    /// depend on the thread count.
    pub fn evaluate_all(
        &self,
        scenes: &[SceneConfig],
        actions: &[Action],
        history: &[(Option<Action>, Feedback)],
    ) -> Vec<Option<Evaluation>> {
        let work: Vec<(usize, usize)> = (0..actions.len())
            .flat_map(|a| (0..scenes.len()).map(move |m| (a, m)))
            .collect();
        let per_model: Vec<Option<Evaluation>> =
            cleartrace_record::parallel::map(&work, self.params.jobs, |&(a, m)| {
                self.evaluate(&scenes[m], &actions[a], history)
            });
        per_model.chunks(scenes.len().max(1)).map(combine).collect()
    }

    /// The chosen action, the evaluations it was chosen from (best first),
    /// and the reason.
    pub fn decide(
        &self,
        target: &str,
        objects: &[DetectedObject],
        history: &[(Option<Action>, Feedback)],
    ) -> (Action, Vec<Evaluation>, String) {
        let Some(scene) = observed_scene(target, objects) else {
            return (
                Action::Grasp {},
                Vec::new(),
                "the target is not among the detected objects; trying the grasp".into(),
            );
        };
        let all = candidates(&self.params.distances_m);
        let models = model_scenes(&scene, self.params.models, self.params.model_noise_m);
        // The grasp first: when it holds in every model, nothing else is tried.
        let grasp = self
            .evaluate_all(&models, &all[..1], history)
            .into_iter()
            .next()
            .flatten();
        if let Some(g) = grasp.as_ref().filter(|g| g.success) {
            let why = format!(
                "lookahead: a grasp now holds the {target} with nothing knocked out in {} of the observed scene ({:.1}); grasping",
                if g.models == 1 {
                    "a model".to_string()
                } else {
                    format!("all {} models", g.models)
                },
                g.score
            );
            return (g.action.clone(), vec![g.clone()], why);
        }
        let mut evals: Vec<Evaluation> = grasp
            .into_iter()
            .chain(
                self.evaluate_all(&models, &all[1..], history)
                    .into_iter()
                    .flatten(),
            )
            .collect();
        // Stable: equal scores keep the candidate order.
        evals.sort_by(|a, b| b.score.total_cmp(&a.score));
        let Some(best) = evals.first().cloned() else {
            return (
                Action::Grasp {},
                evals,
                "lookahead: the model could not be built from the observation; trying the grasp"
                    .into(),
            );
        };
        let shown: Vec<String> = evals.iter().take(4).map(Evaluation::describe).collect();
        if !best.success {
            // Nothing holds in the model: pushing on for clearance alone
            // goes round in circles, so the heuristic's rules decide.
            let (a, because) = self.heuristic().decide(target, objects, history);
            let why = format!(
                "lookahead (depth {}): none of {} candidates holds the {target} in the model (best: {}); deferring to the heuristic: {because}",
                self.params.depth,
                evals.len(),
                shown.join("; ")
            );
            return (a, evals, why);
        }
        let why = format!(
            "lookahead (depth {}) compared {} candidates in {} of the observed scene; best: {}; chose {}",
            self.params.depth,
            evals.len(),
            if models.len() == 1 {
                "a model".to_string()
            } else {
                format!("{} models", models.len())
            },
            shown.join("; "),
            best.action.display()
        );
        (best.action.clone(), evals, why)
    }

    /// A whole plan for `no-replan`: the best candidate of the first step,
    /// then the grasp (the plan the depth-2 evaluation checked).
    pub fn plan(&self, target: &str, objects: &[DetectedObject]) -> Vec<(Action, String)> {
        let (a, evals, why) = self.decide(target, objects, &[]);
        if !evals.iter().any(|e| e.success) {
            // Nothing holds in the model: the heuristic's plan.
            return self.heuristic().plan(target, objects);
        }
        if matches!(a, Action::Grasp {}) {
            return vec![(a, why)];
        }
        vec![
            (a, why),
            (
                Action::Grasp {},
                "the plan's clearing move is done; grasping".into(),
            ),
        ]
    }
}

impl Planner for Lookahead {
    fn kind(&self) -> PlannerKind {
        PlannerKind::Lookahead
    }
    /// It simulates from the detected objects' poses, never the pixels.
    fn reads_image(&self) -> bool {
        false
    }
    fn request(&self) -> VlmRequest {
        let d: Vec<String> = self
            .params
            .distances_m
            .iter()
            .map(|d| d.to_string())
            .collect();
        VlmRequest {
            model: Some(format!(
                "lookahead-v1 depth={} distances_m={} models={} noise_m={}",
                self.params.depth,
                d.join(","),
                self.params.models,
                self.params.model_noise_m
            )),
            ..Default::default()
        }
    }
    fn settings(&self) -> BTreeMap<String, String> {
        // The thread count is not a setting: it does not change a choice.
        BTreeMap::from([
            ("lookahead.depth".into(), self.params.depth.to_string()),
            ("lookahead.models".into(), self.params.models.to_string()),
            (
                "lookahead.model_noise_m".into(),
                self.params.model_noise_m.to_string(),
            ),
            (
                "lookahead.candidates".into(),
                candidates(&self.params.distances_m).len().to_string(),
            ),
        ])
    }
    fn respond(&mut self, req: &PlanRequest<'_>) -> Reply {
        let raw = if req.whole_plan {
            plan_reply(&self.plan(req.target, req.objects))
        } else {
            let (a, _, why) = self.decide(req.target, req.objects, req.history);
            action_reply(&a, &why).to_string()
        };
        Reply::text(ResponseSource::Heuristic, raw)
    }
}
