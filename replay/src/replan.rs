//! Re-planning a recorded episode under another planner or prompt: ask the
//! new planner at each step with that step's recorded observation, and
//! while its action is the recorded one, the recorded step stands (nothing
//! is simulated). At the first step whose action differs, branch: the
//! recording is replayed up to that step, bit for bit, and the new planner
//! carries the episode to its end under the recording's budgets, recorded
//! with lineage. docs/REPLAN.md.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use cleartrace_record::{read_episode, Episode};
use cleartrace_schemas::reply::{answer_text, parse_plan, parse_reply_with, ParseOptions, Parsed};
use cleartrace_schemas::{Action, Feedback, Lineage, Method, Source, StepError, Termination};
use serde::Serialize;

use crate::engine::{run_episode, EngineError};
use crate::prompt::{PromptTemplate, StepInput};
use crate::replay::{config_of, not_simulable, scene_at, scene_of};
use crate::source::{cache_key, PlanRequest, Planner, Reply};

/// What to re-plan with.
pub struct Replan {
    /// The new planner, built once per episode.
    pub planner: crate::planners::PlannerSpec,
    /// How the lineage names it (`heuristic`, `vlm model=qwen2.5-vl`).
    pub planner_name: String,
    pub prompt: Arc<PromptTemplate>,
    /// Where branched episodes are written.
    pub out_dir: PathBuf,
}

/// How a re-planned episode compares with its recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// The new planner chose the recorded action at every step.
    Kept,
    /// Some action changed, the outcome did not.
    ChangedSameOutcome,
    /// A failure became a success.
    Fixed,
    /// A success became a failure.
    Broken,
}

impl Verdict {
    /// A changed episode's verdict from the recorded and the new outcome.
    fn of(recorded_success: bool, success: bool) -> Verdict {
        match (recorded_success, success) {
            (false, true) => Verdict::Fixed,
            (true, false) => Verdict::Broken,
            _ => Verdict::ChangedSameOutcome,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Verdict::Kept => "kept",
            Verdict::ChangedSameOutcome => "changed, same outcome",
            Verdict::Fixed => "fixed",
            Verdict::Broken => "broken",
        }
    }
}

/// One re-planned episode.
#[derive(Debug, Clone, Serialize)]
pub struct ReplanReport {
    pub source: PathBuf,
    pub episode_id: String,
    pub method: Method,
    pub scene: String,
    pub level: u8,
    pub verdict: Verdict,
    pub recorded_success: bool,
    pub success: bool,
    pub termination: Termination,
    /// The first step whose action differs, with both actions as shown
    /// (`invalid` for a rejected reply).
    pub changed_step: Option<u32>,
    pub recorded_action: Option<String>,
    pub new_action: Option<String>,
    /// The branched episode (none when every action was kept).
    pub path: Option<PathBuf>,
    /// Planner calls made for this episode, and steps simulated.
    pub planner_calls: u32,
    pub steps_simulated: u32,
    /// Steps a full new run would have simulated: the recording's for a
    /// kept episode, the branch's otherwise.
    pub steps_full_run: u32,
    /// For an episode recorded outside the simulation: the recorded step
    /// from whose observation the simulation carried it on (the robot at
    /// home, each object where that step saw it). Its `success` is then the
    /// simulation's, beside a real recorded outcome.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub simulated_from_step: Option<u32>,
}

fn shown(a: &Result<Parsed, StepError>) -> String {
    match a {
        Ok(p) => p.action.display(),
        Err(e) => format!("invalid ({})", e.code.as_str()),
    }
}

fn recorded_shown(ep: &Episode, k: usize) -> String {
    let s = &ep.steps[k].action;
    match (&s.action, &s.error) {
        (Some(a), _) => a.display(),
        (None, Some(e)) => format!("invalid ({})", e.code.as_str()),
        (None, None) => s.display(),
    }
}

/// Whether a new parse chooses what the recording's step `k` did: the same
/// action and arguments, or a rejection with the same code.
fn same(ep: &Episode, k: usize, new: &Result<Parsed, StepError>) -> bool {
    let s = &ep.steps[k].action;
    match (new, &s.action, &s.error) {
        (Ok(p), Some(a), _) => p.action == *a,
        (Err(e), None, Some(r)) => e.code == r.code,
        _ => false,
    }
}

/// Steps `<= at` answered by the replies the new planner already gave in
/// the first pass, then the new planner itself.
struct Continue {
    given: Vec<Reply>,
    then: Box<dyn Planner>,
    calls: u32,
}

impl Planner for Continue {
    fn kind(&self) -> cleartrace_schemas::PlannerKind {
        self.then.kind()
    }
    fn request(&self) -> cleartrace_schemas::VlmRequest {
        self.then.request()
    }
    fn settings(&self) -> std::collections::BTreeMap<String, String> {
        self.then.settings()
    }
    fn reads_image(&self) -> bool {
        self.then.reads_image()
    }
    fn respond(&mut self, req: &PlanRequest<'_>) -> Reply {
        match self.given.get(req.step as usize) {
            Some(r) => r.clone(),
            None => {
                self.calls += 1;
                self.then.respond(req)
            }
        }
    }
}

/// Re-plans the episode at `path`.
pub fn replan(path: &Path, r: &Replan) -> Result<ReplanReport, EngineError> {
    let ep = read_episode(path)?;
    if let Some(m) = not_simulable(&ep.header) {
        return Err(EngineError::NotSimulable(m));
    }
    let recorded_success = ep.outcome.as_ref().is_some_and(|o| o.succeeded());
    let mut report = ReplanReport {
        source: path.to_path_buf(),
        episode_id: ep.header.episode_id.clone(),
        method: ep.header.method,
        scene: ep.header.scene.scene_id.clone(),
        level: ep.header.scene.level,
        verdict: Verdict::Kept,
        recorded_success,
        success: recorded_success,
        termination: ep
            .outcome
            .as_ref()
            .map_or(Termination::InfrastructureError, |o| o.termination),
        changed_step: None,
        recorded_action: None,
        new_action: None,
        path: None,
        planner_calls: 0,
        steps_simulated: 0,
        steps_full_run: ep.steps.len() as u32,
        simulated_from_step: None,
    };
    // `no-vlm` asks no planner: nothing can change.
    if ep.header.method == Method::NoVlm || ep.steps.is_empty() {
        return Ok(report);
    }
    let mut planner = r
        .planner
        .build()
        .map_err(|e| EngineError::Planner(e.to_string()))?;
    let request = planner.request();
    let target = ep.header.scene.target.name.clone();
    let mut replies: Vec<Reply> = Vec::new();
    let mut history: Vec<(Option<Action>, Feedback)> = Vec::new();
    let mut changed: Option<(usize, String)> = None;
    for (k, s) in ep.steps.iter().enumerate() {
        let objects = &s.observation.objects;
        let names: Vec<String> = objects.iter().map(|o| o.name.clone()).collect();
        let whole_plan = ep.header.method == Method::NoReplan;
        let messages = if whole_plan {
            r.prompt
                .plan_messages(&target, objects, &s.observation.image.sha256)?
        } else {
            let shown = crate::prompt::shown_history(&history);
            r.prompt.step_messages(&StepInput {
                step: k as u32,
                target: &target,
                objects,
                image_sha256: &s.observation.image.sha256,
                history: &shown,
            })?
        };
        let key = cache_key(&request, &messages);
        let reply = planner.respond(&PlanRequest {
            step: k as u32,
            messages: &messages,
            image_png: &s.image.data,
            objects,
            target: &target,
            history: &history,
            whole_plan,
            cache_key: &key,
        });
        report.planner_calls += 1;
        let text = answer_text(reply.raw.as_deref(), &reply.tool_calls);
        if whole_plan {
            // One plan for the whole episode: the first of its actions
            // that differs from the steps the recording ran.
            let plan = match parse_plan(text.as_deref(), &names) {
                Ok(list) => list,
                Err(e) => vec![Err(e)],
            };
            replies.push(reply);
            for (i, item) in plan.iter().enumerate().take(ep.steps.len()) {
                if !same(&ep, i, item) {
                    changed = Some((i, shown(item)));
                    break;
                }
            }
            if changed.is_none() && plan.len() < ep.steps.len() {
                changed = Some((plan.len(), "end of the plan".into()));
            }
            // The recording ran its plan to the end; a longer plan goes on.
            let exhausted = ep
                .outcome
                .as_ref()
                .is_some_and(|o| o.termination == Termination::PlanExhausted);
            if changed.is_none() && exhausted && plan.len() > ep.steps.len() {
                changed = Some((ep.steps.len(), shown(&plan[ep.steps.len()])));
            }
            break;
        }
        let parsed = if reply.raw.is_none() && reply.transport_error.is_some() {
            Err(StepError {
                code: cleartrace_schemas::ErrorCode::TransportError,
                message: "no reply".into(),
            })
        } else {
            parse_reply_with(text.as_deref(), &names, &ParseOptions::default())
        };
        replies.push(reply);
        if !same(&ep, k, &parsed) {
            changed = Some((k, shown(&parsed)));
            break;
        }
        history.push((s.action.action.clone(), s.outcome.feedback.clone()));
    }
    let Some((at, new_action)) = changed else {
        return Ok(report);
    };
    if ep.header.source != Source::Sim {
        let plan = if ep.header.method == Method::NoReplan {
            let text = answer_text(replies[0].raw.as_deref(), &replies[0].tool_calls);
            let names: Vec<String> = ep.steps[0]
                .observation
                .objects
                .iter()
                .map(|o| o.name.clone())
                .collect();
            parse_plan(text.as_deref(), &names).unwrap_or_default()
        } else {
            Vec::new()
        };
        let branch = Branch {
            at,
            new_action,
            replies,
            plan,
            planner,
        };
        return continue_in_simulation(&ep, path, r, branch, report);
    }
    // Branch: the recording's scene and budgets, the new planner's replies.
    let mut config = config_of(&ep);
    config.prompt = r.prompt.clone();
    let recorded_action = if at < ep.steps.len() {
        recorded_shown(&ep, at)
    } else {
        "end of the recording".into()
    };
    config.episode_id = format!("{}/replan", ep.header.episode_id);
    config.lineage = Some(Lineage {
        source_episode_id: ep.header.episode_id.clone(),
        mode: "replan".into(),
        changes: vec![
            format!("planner={}", r.planner_name),
            format!("prompt={}", r.prompt.version()),
            format!("replanned_from_step={at}"),
            format!("recorded_action={recorded_action}"),
            format!("new_action={new_action}"),
        ],
    });
    let out = branch_path(path, r)?;
    let mut cont = Continue {
        given: replies,
        then: planner,
        calls: 0,
    };
    let run = run_episode(&scene_of(&ep), &mut cont, &config, &out)?;
    // The prefix must be the recording's, digest for digest.
    let branch = read_episode(&out)?;
    for k in 0..at.min(ep.steps.len()).min(branch.steps.len()) {
        if branch.steps[k].trajectory.final_digest != ep.steps[k].trajectory.final_digest {
            return Err(EngineError::PrefixDiverged(format!(
                "{}: the replay of step {k} before the branch differs from the recording; the branch is not a continuation of it",
                path.display()
            )));
        }
    }
    report.planner_calls += cont.calls;
    report.steps_simulated = run.outcome.steps;
    report.steps_full_run = run.outcome.steps;
    report.success = run.outcome.succeeded();
    report.termination = run.outcome.termination;
    report.changed_step = Some(at as u32);
    report.recorded_action = Some(recorded_action);
    report.new_action = Some(new_action);
    report.path = Some(out);
    report.verdict = Verdict::of(recorded_success, report.success);
    Ok(report)
}

/// Where the new planner first chose otherwise, and what it has answered.
struct Branch {
    /// The first changed step (the recording's length: a plan that goes on
    /// past the recorded steps).
    at: usize,
    new_action: String,
    /// The new planner's replies of the first pass, by step (one, the
    /// plan, for `no-replan`).
    replies: Vec<Reply>,
    /// `no-replan`: the new plan, parsed.
    plan: Vec<Result<Parsed, StepError>>,
    planner: Box<dyn Planner>,
}

/// A recording outside the simulation cannot be replayed bit for bit, so
/// its re-planned continuation starts in the simulation from what the
/// recording observed at the changed step: each object where that step saw
/// it, the robot at home, the recorded steps before it as the history the
/// prompts show, the recording's budgets less what those steps spent. When
/// the change is past the recorded steps (a longer plan), the continuation
/// starts at the last recorded step and runs its recorded action first.
fn continue_in_simulation(
    ep: &Episode,
    path: &Path,
    r: &Replan,
    b: Branch,
    mut report: ReplanReport,
) -> Result<ReplanReport, EngineError> {
    let start = b.at.min(ep.steps.len().saturating_sub(1));
    let (scene, left_out) = scene_at(ep, start);
    let prior: Vec<(Option<Action>, Feedback)> = ep.steps[..start]
        .iter()
        .map(|s| (s.action.action.clone(), s.outcome.feedback.clone()))
        .collect();
    let failures = prior.iter().filter(|(_, f)| !f.success).count() as u32;
    let recorded_action = if b.at < ep.steps.len() {
        recorded_shown(ep, b.at)
    } else {
        "end of the recording".into()
    };
    let mut config = config_of(ep);
    config.source = Source::Sim;
    config.prompt = r.prompt.clone();
    config.max_steps = ep
        .header
        .planner
        .max_steps
        .saturating_sub(start as u32)
        .max(1);
    config.max_replans = ep.header.planner.max_replans.saturating_sub(failures);
    config.prior_history = prior;
    config.episode_id = format!("{}/replan", ep.header.episode_id);
    let mut changes = vec![
        format!("planner={}", r.planner_name),
        format!("prompt={}", r.prompt.version()),
        format!("replanned_from_step={}", b.at),
        format!("recorded_action={recorded_action}"),
        format!("new_action={}", b.new_action),
        format!(
            "simulated_continuation_from_step={start}: recorded outside the simulation ({:?}); the simulation starts from the objects step {start} observed, the robot at home",
            ep.header.source
        ),
    ];
    if !left_out.is_empty() {
        changes.push(format!(
            "not observed at step {start}, left out: {}",
            left_out.join(", ")
        ));
    }
    config.lineage = Some(Lineage {
        source_episode_id: ep.header.episode_id.clone(),
        mode: "replan".into(),
        changes,
    });
    // The continuation's first answer is the one that changed.
    let given = if ep.header.method == Method::NoReplan {
        let mut rest: Vec<(Action, String)> = Vec::new();
        if b.at >= ep.steps.len() {
            if let Some(a) = &ep.steps[start].action.action {
                rest.push((a.clone(), ep.steps[start].action.reason.clone()));
            }
        }
        for item in b.plan.iter().skip(b.at) {
            match item {
                Ok(p) => rest.push((p.action.clone(), p.reason.clone())),
                Err(_) => break,
            }
        }
        let mut reply = b.replies[0].clone();
        reply.raw = Some(crate::source::plan_reply(&rest));
        reply.tool_calls.clear();
        vec![reply]
    } else {
        vec![b.replies[b.at].clone()]
    };
    let out = branch_path(path, r)?;
    let mut cont = Continue {
        given,
        then: b.planner,
        calls: 0,
    };
    let run = run_episode(&scene, &mut cont, &config, &out)?;
    report.planner_calls += cont.calls;
    report.steps_simulated = run.outcome.steps;
    report.steps_full_run = start as u32 + run.outcome.steps;
    report.success = run.outcome.succeeded();
    report.termination = run.outcome.termination;
    report.changed_step = Some(b.at as u32);
    report.recorded_action = Some(recorded_action);
    report.new_action = Some(b.new_action);
    report.path = Some(out);
    report.simulated_from_step = Some(start as u32);
    report.verdict = Verdict::of(report.recorded_success, report.success);
    Ok(report)
}

/// Where the branch of the episode at `path` is written: its file name in
/// the output directory, which is created.
fn branch_path(path: &Path, r: &Replan) -> Result<PathBuf, EngineError> {
    std::fs::create_dir_all(&r.out_dir).map_err(|e| cleartrace_record::RecordError::Io {
        path: r.out_dir.clone(),
        source: e,
    })?;
    let name = path
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "episode.mcap".into());
    Ok(r.out_dir.join(name))
}
