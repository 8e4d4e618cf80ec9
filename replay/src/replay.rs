//! Deterministic re-execution of a recorded episode against its own
//! replies, and the comparison ([`compare`]) that names the first step,
//! control tick, message and field where anything diverges.

use std::path::{Path, PathBuf};

use cleartrace_record::{read_episode, Episode};
use cleartrace_schemas::{Lineage, Pose3};
use serde::Serialize;

pub use crate::compare::{
    compare, CompareOptions, Divergence, Exemption, Stream, Tolerances, NOT_COMPARED,
};
use crate::engine::{run_episode, EngineConfig};
use crate::source::{Cache, MissPolicy, Planner, Scripted};

/// How replies are served during a replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ReplayMode {
    /// Each reply is looked up by its content key; a miss is a divergence of the decision stream.
    Strict,
    /// Replies by step index, whatever the prompt.
    Sequential,
    /// The recorded parsed actions run open loop.
    Actions,
}

impl ReplayMode {
    pub fn as_str(self) -> &'static str {
        match self {
            ReplayMode::Strict => "strict",
            ReplayMode::Sequential => "sequential",
            ReplayMode::Actions => "actions",
        }
    }
}

// One verdict per replayed file: its size does not matter, its shape does.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "verdict", rename_all = "snake_case")]
pub enum Verdict {
    Identical {
        steps: u32,
    },
    Diverged(Divergence),
    Error {
        message: String,
    },
    /// Recorded outside the simulation with parts absent (the scene, object
    /// poses): there is nothing to re-run it in.
    External {
        message: String,
    },
}

impl Verdict {
    /// 0 identical, 1 diverged, 2 error or an external episode that cannot be simulated.
    pub fn exit_code(&self) -> u8 {
        match self {
            Verdict::Identical { .. } => 0,
            Verdict::Diverged(_) => 1,
            Verdict::Error { .. } | Verdict::External { .. } => 2,
        }
    }
}

/// Why an episode cannot be re-run in the simulation, if it cannot.
pub fn not_simulable(header: &cleartrace_schemas::EpisodeHeader) -> Option<String> {
    if header.is_simulable() {
        return None;
    }
    let parts: Vec<&str> = header.absent.iter().map(|p| p.as_str()).collect();
    Some(format!(
        "cannot be simulated: an external episode recorded at a boundary that did not see its {} (replay compares only simulable episodes; inspect, validate and analyze read it)",
        parts.join(", ")
    ))
}

/// The front camera's frame at the end of step `k` of a simulated
/// recording: its actions re-run from its scene, as `replay --mode actions`
/// does, checked against the recorded state digest of every step on the way.
/// For the report's examples, whose last step has no recorded frame after it.
pub fn frame_after_step(ep: &Episode, k: u32) -> Result<cleartrace_schemas::Image, FrameError> {
    frame_after_step_text(ep, k).map_err(FrameError)
}

fn frame_after_step_text(ep: &Episode, k: u32) -> Result<cleartrace_schemas::Image, String> {
    if ep.header.source != cleartrace_schemas::Source::Sim {
        return Err("recorded outside the simulation".into());
    }
    let config = config_of(ep);
    let mut world =
        cleartrace_sim::SimWorld::with_robot(&ep.header.scene, &config.sim, &config.robot)
            .map_err(|e| e.to_string())?;
    let target_z0 = f64::from(world.pose(world.target().body).translation.z);
    for s in ep.steps.iter().take_while(|s| s.step() <= k) {
        if let Some(action) = &s.action.action {
            world.execute(action, &config.skills, target_z0);
        }
        if world.digest() != s.trajectory.final_digest.0 {
            return Err(format!(
                "the simulation no longer reproduces step {} (its state digest differs)",
                s.step()
            ));
        }
    }
    let frame = cleartrace_sim::camera::Camera::front().render(&world);
    Ok(cleartrace_schemas::Image {
        format: cleartrace_schemas::ImageFormat::Png,
        width: frame.width,
        height: frame.height,
        data: cleartrace_record::encode_png_rgb(&frame.rgb, frame.width, frame.height),
    })
}

/// The objects of an episode that the simulation's catalog does not hold,
/// as `validate` warnings: such an episode is valid but cannot be replayed.
pub fn catalog_warnings(header: &cleartrace_schemas::EpisodeHeader) -> Vec<String> {
    header
        .scene
        .objects()
        .filter_map(|o| cleartrace_sim::catalog::resolve(o).err().map(|why| (o, why)))
        .map(|(o, why)| {
            format!(
                "[objects] object {:?} cannot be simulated, so the episode cannot be replayed: {why}",
                o.name
            )
        })
        .collect()
}

/// What to replay with, and what to change.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    pub mode: ReplayMode,
    /// Lengths (positions, lifts) within this distance count as equal (m).
    pub pose_tolerance_m: f64,
    /// Angles (rotations, joint angles) within this angle count as equal (rad).
    pub angle_tolerance_rad: f64,
    /// Where the replayed episode is written (a temporary file if `None`).
    pub out: Option<PathBuf>,
    /// Changes to the engine, applied after the recording's own settings.
    pub configure: Option<fn(&mut EngineConfig)>,
    /// Words for the lineage: what was changed.
    pub changes: Vec<String>,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        ReplayOptions {
            mode: ReplayMode::Strict,
            pose_tolerance_m: Tolerances::default().length_m,
            angle_tolerance_rad: Tolerances::default().angle_rad,
            out: None,
            configure: None,
            changes: Vec::new(),
        }
    }
}

/// The result of one replay.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    pub source: PathBuf,
    pub episode_id: String,
    pub mode: ReplayMode,
    pub verdict: Verdict,
    pub replayed: Option<PathBuf>,
    pub steps_recorded: u32,
    pub steps_replayed: u32,
    /// Simulated seconds per wall second of the replay.
    pub real_time_factor: f64,
    /// Why a divergence may be expected (a recording of an older simulation).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// The engine configuration a recording was made with.
pub fn config_of(ep: &Episode) -> EngineConfig {
    let h = &ep.header;
    let mut c = EngineConfig::new(h.method, format!("{}/replay", h.episode_id));
    c.max_steps = h.planner.max_steps;
    c.max_replans = h.planner.max_replans;
    c.created_unix_ns = h.created_unix_ns;
    c.seed = h.seed;
    c.source = h.source;
    // The simulation parameters the episode was recorded with (an unreadable
    // value keeps the default, and the replay then says where it diverges).
    let _ = c.sim.apply_settings(&h.settings);
    // The prompt template it was recorded with (an unreadable one keeps the
    // built-in template, and the replay says where the prompts diverge).
    // Recordings of earlier builds name the built-in one `adaclear-v1`
    // without its text (format 1.0: not at all).
    match (
        h.settings.get("prompt.template"),
        h.planner.prompt_template_version.as_deref(),
    ) {
        (_, None | Some(crate::prompt::TEMPLATE_VERSION)) => {
            c.prompt = crate::prompt::PromptTemplate::builtin_unhashed();
        }
        (Some(text), Some(version)) => {
            if let Ok(t) = crate::prompt::PromptTemplate::from_recorded(version, text) {
                c.prompt = std::sync::Arc::new(t);
            }
        }
        (None, Some(_)) => {}
    }
    c
}

/// The source that serves a recording's replies in `mode`.
pub fn source_of(ep: &Episode, mode: ReplayMode) -> Box<dyn Planner> {
    match mode {
        ReplayMode::Strict | ReplayMode::Sequential => {
            let policy = if mode == ReplayMode::Strict {
                MissPolicy::Fail
            } else {
                MissPolicy::Sequential
            };
            let mut cache = Cache::new(policy, None, ep.header.planner.request.clone());
            cache.add_episode(&ep.steps);
            Box::new(cache)
        }
        ReplayMode::Actions => {
            // A no-replan episode's actions are its plan: serve the plan itself.
            if ep.header.method == cleartrace_schemas::Method::NoReplan {
                return Box::new(Scripted::new(
                    ep.steps
                        .first()
                        .and_then(|s| s.vlm.raw_reply.clone())
                        .into_iter()
                        .collect(),
                ));
            }
            let replies = ep
                .steps
                .iter()
                .map(|s| match &s.action.action {
                    Some(a) => Some(crate::source::action_reply(a, &s.action.reason).to_string()),
                    None => s.vlm.raw_reply.clone(),
                })
                .collect();
            Box::new(Scripted::with_gaps(replies))
        }
    }
}

fn dist_mm(a: &Pose3, b: &Pose3) -> f64 {
    let d: f64 = (0..3)
        .map(|i| (a.translation_m[i] - b.translation_m[i]).powi(2))
        .sum();
    d.sqrt() * 1e3
}

/// Replays one recording and compares.
pub fn replay_file(path: &Path, opts: &ReplayOptions) -> ReplayReport {
    let mut report = ReplayReport {
        source: path.to_path_buf(),
        episode_id: String::new(),
        mode: opts.mode,
        verdict: Verdict::Error {
            message: String::new(),
        },
        replayed: None,
        steps_recorded: 0,
        steps_replayed: 0,
        real_time_factor: 0.0,
        note: None,
    };
    let ep = match read_episode(path) {
        Ok(ep) => ep,
        Err(e) => {
            report.verdict = Verdict::Error {
                message: e.to_string(),
            };
            return report;
        }
    };
    report.episode_id = ep.header.episode_id.clone();
    report.steps_recorded = ep.steps.len() as u32;
    let v = ep.header.format_version;
    let changed = cleartrace_schemas::SIMULATION_CHANGED;
    if ep.header.source == cleartrace_schemas::Source::Sim && v < changed {
        report.note = Some(format!(
            "recorded by a format {v} simulation; the skills changed with format {changed} (docs/FORMAT.md, Versions), so it is not expected to replay identically: re-record it to compare it with this build"
        ));
    }
    if let Some(message) = not_simulable(&ep.header) {
        report.verdict = Verdict::External { message };
        return report;
    }
    if ep.is_damaged() {
        report.verdict = Verdict::Error {
            message: format!(
                "{}: the recording is damaged; recover it first",
                path.display()
            ),
        };
        return report;
    }
    // A message that does not decode leaves its step out of the episode:
    // comparing would only report a missing step, not why it is missing.
    // (A message that decodes but disagrees is compared, field by field.)
    if let Some((step, missing)) = ep.report.incomplete_steps.first() {
        let problems = &ep.report.problems;
        let first = problems
            .iter()
            .find(|p| missing.iter().any(|t| p.contains(t)))
            .or(problems.first())
            .cloned()
            .unwrap_or_else(|| format!("step {step} lacks {}", missing.join(", ")));
        let more = problems.len().saturating_sub(1);
        report.verdict = Verdict::Error {
            message: format!(
                "{}: {first}{}; the recording cannot be replayed as it is (`cleartrace validate` lists every problem, `cleartrace recover` keeps the steps that decode)",
                path.display(),
                if more > 0 {
                    format!(" (and {more} more problem{})", if more == 1 { "" } else { "s" })
                } else {
                    String::new()
                }
            ),
        };
        return report;
    }
    let mut config = config_of(&ep);
    config.lineage = Some(Lineage {
        source_episode_id: ep.header.episode_id.clone(),
        mode: opts.mode.as_str().into(),
        changes: opts.changes.clone(),
    });
    if opts.mode == ReplayMode::Actions {
        // Open loop: exactly the recorded steps.
        config.max_steps = ep.steps.len() as u32;
        config.max_replans = u32::MAX / 2;
    }
    if let Some(f) = opts.configure {
        f(&mut config);
    }
    let mut source = source_of(&ep, opts.mode);
    let tmp = tempdir_path(path);
    let out = opts.out.clone().unwrap_or_else(|| tmp.clone());
    let t = std::time::Instant::now();
    let result = run_episode(&ep.header.scene, source.as_mut(), &config, &out);
    let wall = t.elapsed().as_secs_f64();
    match result.and_then(|r| read_episode(&r.path).map_err(Into::into)) {
        Ok(replayed) => {
            report.steps_replayed = replayed.steps.len() as u32;
            let sim_s = replayed
                .outcome
                .as_ref()
                .map(|o| o.episode_time_s)
                .unwrap_or(0.0);
            report.real_time_factor = sim_s / wall.max(1e-9);
            let copts = CompareOptions {
                tolerances: Tolerances {
                    length_m: opts.pose_tolerance_m,
                    angle_rad: opts.angle_tolerance_rad,
                },
                replies_replayed: opts.mode != ReplayMode::Actions,
            };
            report.verdict = match compare(&ep, &replayed, copts) {
                None => Verdict::Identical {
                    steps: report.steps_recorded,
                },
                Some(d) => Verdict::Diverged(d),
            };
            if opts.out.is_some() {
                report.replayed = Some(out.clone());
            }
        }
        Err(e) => {
            report.verdict = Verdict::Error {
                message: e.to_string(),
            }
        }
    }
    if opts.out.is_none() {
        let _ = std::fs::remove_file(&tmp);
    }
    report
}

fn tempdir_path(path: &Path) -> PathBuf {
    static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "episode.mcap".into());
    std::env::temp_dir().join(format!(
        "cleartrace-replay-{}-{n}-{name}",
        std::process::id()
    ))
}

/// A what-if replay: the recorded scene under another method, planner or
/// perturbed initial poses, over several trials.
pub struct WhatIf {
    pub method: Option<cleartrace_schemas::Method>,
    /// Builds the planner for each trial (default: the heuristic planner).
    pub planner: Option<fn() -> Box<dyn Planner>>,
    /// Replay the recorded actions, open loop, instead of a planner (the
    /// robustness of a recorded fix: a branch's actions under noise).
    pub recorded_actions: bool,
    pub planner_name: String,
    /// Standard deviation of Gaussian noise on each object's x and y (m).
    pub pose_sigma_m: f64,
    pub trials: u32,
    pub seed: u64,
    /// Where each trial is recorded (with lineage).
    pub out_dir: PathBuf,
}

#[derive(Debug, Clone, Serialize)]
pub struct Trial {
    pub trial: u32,
    pub path: PathBuf,
    pub success: bool,
    pub termination: cleartrace_schemas::Termination,
    pub steps: u32,
}

#[derive(Debug, Clone, Serialize)]
pub struct WhatIfReport {
    pub source: PathBuf,
    pub recorded_success: Option<bool>,
    pub trials: Vec<Trial>,
    pub successes: u32,
    /// Wilson 95% interval of the success rate.
    pub interval: (f64, f64),
}

pub use cleartrace_schemas::wilson;

/// `scene` with Gaussian noise of `sigma` on every object's x and y, each
/// offset clamped to `limit`.
pub(crate) fn perturbed(
    scene: &cleartrace_schemas::SceneConfig,
    sigma: f64,
    limit: f64,
    rng: &mut cleartrace_sim::SplitMix64,
) -> cleartrace_schemas::SceneConfig {
    let mut s = scene.clone();
    for o in std::iter::once(&mut s.target).chain(s.obstacles.iter_mut()) {
        let dx = (sigma * rng.gaussian()).clamp(-limit, limit);
        let dy = (sigma * rng.gaussian()).clamp(-limit, limit);
        o.pose.x_m += dx;
        o.pose.y_m += dy;
        if let Some(p) = o.settled.as_mut() {
            p.translation_m[0] += dx;
            p.translation_m[1] += dy;
        }
    }
    s
}

/// Runs the what-if trials of one recording.
pub fn what_if(path: &Path, w: &WhatIf) -> Result<WhatIfReport, crate::engine::EngineError> {
    let ep = read_episode(path)?;
    if let Some(m) = not_simulable(&ep.header) {
        return Err(crate::engine::EngineError::NotSimulable(m));
    }
    std::fs::create_dir_all(&w.out_dir).map_err(|e| cleartrace_record::RecordError::Io {
        path: w.out_dir.clone(),
        source: e,
    })?;
    let scene = scene_of(&ep);
    let mut rng = cleartrace_sim::SplitMix64::new(w.seed);
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "episode".into());
    let mut trials = Vec::new();
    for trial in 0..w.trials.max(1) {
        let s = if w.pose_sigma_m > 0.0 {
            perturbed(&scene, w.pose_sigma_m, f64::INFINITY, &mut rng)
        } else {
            scene.clone()
        };
        let mut config = config_of(&ep);
        if let Some(m) = w.method {
            config.method = m;
        }
        let mut changes = Vec::new();
        if let Some(m) = w.method {
            changes.push(format!("method={}", m.as_str()));
        }
        changes.push(format!("planner={}", w.planner_name));
        if w.pose_sigma_m > 0.0 {
            changes.push(format!(
                "poses:sigma={} seed={} trial={trial}",
                w.pose_sigma_m, w.seed
            ));
        }
        config.episode_id = format!("{}/what-if-{trial}", ep.header.episode_id);
        config.lineage = Some(Lineage {
            source_episode_id: ep.header.episode_id.clone(),
            mode: "what-if".into(),
            changes,
        });
        let mut planner: Box<dyn Planner> = match w.planner {
            _ if w.recorded_actions => Box::new(crate::source::Scripted::recorded_actions(&ep)),
            Some(make) => make(),
            None => Box::new(crate::heuristic::Heuristic::new()),
        };
        let out = w.out_dir.join(format!("{stem}-what-if-{trial:03}.mcap"));
        let r = run_episode(&s, planner.as_mut(), &config, &out)?;
        trials.push(Trial {
            trial,
            path: out,
            success: r.outcome.succeeded(),
            termination: r.outcome.termination,
            steps: r.outcome.steps,
        });
    }
    let k = trials.iter().filter(|t| t.success).count() as u32;
    Ok(WhatIfReport {
        source: path.to_path_buf(),
        recorded_success: ep.outcome.as_ref().and_then(|o| o.success),
        interval: wilson(k, trials.len() as u32),
        successes: k,
        trials,
    })
}

/// The planar pose (x, y, yaw about +z) of a full pose.
pub(crate) fn planar_pose(p: &Pose3) -> cleartrace_schemas::PlanarPose {
    let [x, y, _] = p.translation_m;
    let [qx, qy, qz, qw] = p.rotation_xyzw;
    cleartrace_schemas::PlanarPose {
        x_m: x,
        y_m: y,
        yaw_rad: libm::atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz)),
    }
}

/// The scene to simulate: the recorded scene, or for real and external
/// episodes the poses of the first observation (what the robot saw).
pub fn scene_of(ep: &Episode) -> cleartrace_schemas::SceneConfig {
    if ep.header.source == cleartrace_schemas::Source::Sim {
        return ep.header.scene.clone();
    }
    let mut scene = ep.header.scene.clone();
    let Some(first) = ep.steps.first() else {
        return scene;
    };
    for o in std::iter::once(&mut scene.target).chain(scene.obstacles.iter_mut()) {
        if let Some(d) = first.observation.objects.iter().find(|d| d.name == o.name) {
            o.pose = planar_pose(&d.world_from_object);
            o.settled = Some(d.world_from_object);
        }
    }
    scene
}

/// The scene as step `k` of a recording observed it: each object where it
/// was detected then, settled there. An obstacle not detected at step `k`
/// is left out (it was knocked out of view, or hidden); the target stays
/// where the scene puts it when it was not detected. Returns the names
/// left out with the scene.
pub fn scene_at(ep: &Episode, k: usize) -> (cleartrace_schemas::SceneConfig, Vec<String>) {
    let mut scene = ep.header.scene.clone();
    let Some(step) = ep.steps.get(k) else {
        return (scene, Vec::new());
    };
    let seen = &step.observation.objects;
    let place = |o: &mut cleartrace_schemas::SceneObject| {
        let d = seen.iter().find(|d| d.name == o.name)?;
        o.pose = planar_pose(&d.world_from_object);
        o.settled = Some(d.world_from_object);
        Some(())
    };
    place(&mut scene.target);
    let mut left_out = Vec::new();
    scene.obstacles.retain_mut(|o| {
        let kept = place(o).is_some();
        if !kept {
            left_out.push(o.name.clone());
        }
        kept
    });
    (scene, left_out)
}

/// One step of a sim-to-real comparison.
#[derive(Debug, Clone, Serialize)]
pub struct GapStep {
    pub step: u32,
    pub action: String,
    pub real_success: bool,
    pub real_error: Option<cleartrace_schemas::ErrorCode>,
    pub sim_success: bool,
    pub sim_error: Option<cleartrace_schemas::ErrorCode>,
    /// Target position, simulated against recorded, at the end of the step (mm).
    pub target_gap_mm: Option<f64>,
    pub agree: bool,
}

/// Re-runs a real or external episode's actions in the simulation from its
/// first observed poses and reports, step by step, where the outcomes differ.
pub fn sim_to_real(path: &Path, out: &Path) -> Result<Vec<GapStep>, crate::engine::EngineError> {
    let ep = read_episode(path)?;
    if let Some(m) = not_simulable(&ep.header) {
        return Err(crate::engine::EngineError::NotSimulable(m));
    }
    let scene = scene_of(&ep);
    let mut config = config_of(&ep);
    config.source = cleartrace_schemas::Source::Sim;
    config.max_replans = u32::MAX / 2;
    config.max_steps = ep.steps.len() as u32;
    config.lineage = Some(Lineage {
        source_episode_id: ep.header.episode_id.clone(),
        mode: "sim-to-real".into(),
        changes: vec![],
    });
    config.method = cleartrace_schemas::Method::Full;
    let mut source = source_of(&ep, ReplayMode::Actions);
    let r = run_episode(&scene, source.as_mut(), &config, out)?;
    let sim = read_episode(&r.path)?;
    Ok(ep
        .steps
        .iter()
        .enumerate()
        .map(|(k, real)| {
            let s = sim.steps.get(k);
            let fr = &real.outcome.feedback;
            let (ss, se) = s
                .map(|s| (s.outcome.feedback.success, s.outcome.feedback.error))
                .unwrap_or((false, None));
            let gap = match (
                real.trajectory.samples.last(),
                s.and_then(|s| s.trajectory.samples.last()),
            ) {
                (Some(a), Some(b)) => Some(dist_mm(&a.world_from_target, &b.world_from_target)),
                _ => None,
            };
            GapStep {
                step: k as u32,
                action: real
                    .action
                    .action
                    .as_ref()
                    .map(|a| a.display())
                    .unwrap_or_else(|| "rejected".into()),
                real_success: fr.success,
                real_error: fr.error,
                sim_success: ss,
                sim_error: se,
                target_gap_mm: gap,
                agree: fr.success == ss && fr.error == se,
            }
        })
        .collect())
}

/// Why the frame after a step could not be rendered again.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct FrameError(pub String);
