//! Counterfactual branching: replay a recording up to step k exactly as
//! recorded, replace step k's action by another, and let a planner carry the
//! episode to its end. Every branch is an episode of its own, with lineage
//! that names its parent, the step and the action it replaced.

use std::path::{Path, PathBuf};

use cleartrace_record::Episode;
use cleartrace_schemas::{
    Action, Lineage, Method, PlannerKind, ResponseSource, Termination, VlmRequest,
};
use serde::Serialize;

use crate::engine::{run_episode, EngineError};
use crate::replay::{config_of, not_simulable, source_of, ReplayMode};
use crate::source::{action_reply, PlanRequest, Planner, Reply, Scripted};

/// The planner that carries a branch to its end.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Continuation {
    Heuristic,
    Lookahead,
}

impl Continuation {
    pub fn as_str(self) -> &'static str {
        match self {
            Continuation::Heuristic => "heuristic",
            Continuation::Lookahead => "lookahead",
        }
    }

    pub fn planner(self) -> Box<dyn Planner> {
        match self {
            Continuation::Heuristic => Box::new(crate::heuristic::Heuristic::new()),
            Continuation::Lookahead => Box::new(crate::lookahead::Lookahead::new()),
        }
    }
}

/// Steps `< k` from the recording, step `k` the replacement (or the
/// recording's own reply when the replacement is the recorded action), then
/// the continuation planner. Its request is the recording's marked with the
/// branch, so that the branch's replies have keys of their own.
struct BranchPlanner {
    prefix: Box<dyn Planner>,
    at: u32,
    replacement: Option<String>,
    then: Box<dyn Planner>,
    kind: PlannerKind,
    request: VlmRequest,
    settings: std::collections::BTreeMap<String, String>,
}

impl Planner for BranchPlanner {
    fn kind(&self) -> PlannerKind {
        self.kind
    }
    fn request(&self) -> VlmRequest {
        self.request.clone()
    }
    fn settings(&self) -> std::collections::BTreeMap<String, String> {
        self.settings.clone()
    }
    fn respond(&mut self, req: &PlanRequest<'_>) -> Reply {
        if req.step < self.at {
            return self.prefix.respond(req);
        }
        if req.step == self.at {
            return match &self.replacement {
                None => self.prefix.respond(req),
                Some(raw) => Reply::text(ResponseSource::Scripted, raw.clone()),
            };
        }
        self.then.respond(req)
    }
}

/// The parent's request, marked with the branch: every reply of a branch
/// is cached under a key of its own, so that no key holds the parent's
/// reply in one file and the branch's in another.
fn branch_request(parent: &VlmRequest, at: u32, action: &Action) -> VlmRequest {
    let mut r = parent.clone();
    r.extra.insert(
        "cleartrace_branch".into(),
        format!("step {at}: {}", action.display()).into(),
    );
    r
}

/// One branch and how it ended.
#[derive(Debug, Clone, Serialize)]
pub struct Branch {
    pub step: u32,
    /// The recorded action at the branch step (`None`: the reply was rejected).
    pub replaced: Option<Action>,
    pub action: Action,
    pub path: PathBuf,
    pub success: bool,
    pub termination: Termination,
    pub steps: u32,
}

/// The alternatives tried at a step: the lookahead planner's candidates,
/// without the recorded action, at most `limit` of them.
pub fn alternatives(recorded: Option<&Action>, limit: Option<usize>) -> Vec<Action> {
    let mut v: Vec<Action> =
        crate::lookahead::candidates(&crate::lookahead::LookaheadParams::default().distances_m)
            .into_iter()
            .filter(|a| Some(a) != recorded)
            .collect();
    if let Some(n) = limit {
        v.truncate(n);
    }
    v
}

/// Runs one branch of `ep` at step `at` with `action`, recorded to `out`.
pub fn run_branch(
    ep: &Episode,
    at: u32,
    action: &Action,
    continuation: Continuation,
    out: &Path,
) -> Result<Branch, EngineError> {
    if let Some(m) = not_simulable(&ep.header) {
        return Err(EngineError::NotSimulable(m));
    }
    let recorded = ep
        .steps
        .get(at as usize)
        .ok_or_else(|| {
            EngineError::NotSimulable(format!(
                "the episode has {} steps; there is no step {at} to branch at",
                ep.steps.len()
            ))
        })?
        .action
        .action
        .clone();
    let mut config = config_of(ep);
    let mut changes = vec![
        format!("branch_step={at}"),
        format!(
            "replaced={}",
            recorded
                .as_ref()
                .map(Action::display)
                .unwrap_or_else(|| "rejected reply".into())
        ),
        format!("action={}", action.display()),
        format!("continuation={}", continuation.as_str()),
    ];
    // The closed loop carries every branch on; an ablation's prefix is
    // served as its recorded actions. The branch's requests are keyed apart
    // from the parent's (below), so its prefix is served by step.
    let prefix: Box<dyn Planner> = if ep.header.method == Method::Full {
        source_of(ep, ReplayMode::Sequential)
    } else {
        changes.push("method=full".into());
        config.method = Method::Full;
        Box::new(Scripted::recorded_actions(ep))
    };
    let same = recorded.as_ref() == Some(action) && ep.header.method == Method::Full;
    let stem = out
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    config.episode_id = format!("{}/{stem}", ep.header.episode_id);
    config.lineage = Some(Lineage {
        source_episode_id: ep.header.episode_id.clone(),
        mode: "branch".into(),
        changes,
    });
    let mut settings = ep.header.planner.settings.clone();
    settings.insert("branch.step".into(), at.to_string());
    settings.insert("branch.continuation".into(), continuation.as_str().into());
    let mut planner = BranchPlanner {
        prefix,
        at,
        replacement: (!same).then(|| {
            action_reply(
                action,
                &format!(
                    "counterfactual branch at step {at}: {} instead of {}",
                    action.display(),
                    recorded
                        .as_ref()
                        .map(Action::display)
                        .unwrap_or_else(|| "the rejected reply".into())
                ),
            )
            .to_string()
        }),
        then: continuation.planner(),
        kind: ep.header.planner.kind,
        // A branch that repeats the recorded action is the recording: its
        // replies are the parent's, under the parent's keys.
        request: if same {
            ep.header.planner.request.clone()
        } else {
            branch_request(&ep.header.planner.request, at, action)
        },
        settings,
    };
    let r = run_episode(&ep.header.scene, &mut planner, &config, out)?;
    Ok(Branch {
        step: at,
        replaced: recorded,
        action: action.clone(),
        path: out.to_path_buf(),
        success: r.outcome.succeeded(),
        termination: r.outcome.termination,
        steps: r.outcome.steps,
    })
}

/// The file of the branch at step `at` of the recording at `source` that
/// runs alternative `n` of [`alternatives`] (the same number in `replay
/// --branch` and `analyze counterfactual`), or the recorded action itself
/// (`None`).
pub fn branch_path(dir: &Path, source: &Path, at: u32, n: Option<usize>) -> PathBuf {
    let stem = source
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "episode".into());
    match n {
        Some(n) => dir.join(format!("{stem}-branch-s{at}-{n:02}.mcap")),
        None => dir.join(format!("{stem}-branch-s{at}-recorded.mcap")),
    }
}

/// The decisive step of a failed episode: the latest step from which some
/// alternative still succeeds.
#[derive(Debug, Clone, Serialize)]
pub struct Decisive {
    /// `None`: no alternative at any step succeeded.
    pub step: Option<u32>,
    /// The best branch from the decisive step: the saving alternative that
    /// succeeded in the fewest steps (the first in candidate order on a tie).
    pub branch: Option<Branch>,
    /// Every alternative that succeeded from the decisive step, in
    /// candidate order.
    pub saving: Vec<Branch>,
    /// Alternatives tried at the decisive step.
    pub tried_at_step: u32,
    /// Branches run, across every step tried.
    pub branches: u32,
    /// Steps searched, latest first.
    pub steps_searched: u32,
}

/// Searches the steps of `ep` from the last to the first; at each, tries
/// every alternative; the first step (from the end) at which any succeeds
/// is the decisive one. Branch files are kept only for the successful
/// branches.
pub fn decisive_step(
    ep: &Episode,
    continuation: Continuation,
    limit: Option<usize>,
    dir: &Path,
) -> Result<Decisive, EngineError> {
    let mut d = Decisive {
        step: None,
        branch: None,
        saving: Vec::new(),
        tried_at_step: 0,
        branches: 0,
        steps_searched: 0,
    };
    for at in (0..ep.steps.len() as u32).rev() {
        d.steps_searched += 1;
        let recorded = ep.steps[at as usize].action.action.clone();
        let alts = alternatives(recorded.as_ref(), limit);
        for (n, a) in alts.iter().enumerate() {
            let out = branch_path(dir, &ep.path, at, Some(n));
            let b = run_branch(ep, at, a, continuation, &out)?;
            d.branches += 1;
            if b.success {
                d.saving.push(b);
            } else {
                let _ = std::fs::remove_file(&out);
            }
        }
        if !d.saving.is_empty() {
            d.step = Some(at);
            d.tried_at_step = alts.len() as u32;
            d.branch = d.saving.iter().min_by_key(|b| b.steps).cloned();
            return Ok(d);
        }
    }
    Ok(d)
}
