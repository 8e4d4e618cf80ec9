//! The closed-loop engine: one episode of observe, prompt, reply, parse,
//! act, feed back, record. A live run and a replay are this same loop with
//! different response sources.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use cleartrace_record::durable::Durability;
use cleartrace_record::{encode_png_rgb, BackgroundRecorder, RecordOptions, RecordSummary};
use cleartrace_schemas::{
    topics, Action, CacheStatus, DetectedObject, EpisodeHeader, EpisodeOutcome, ErrorCode,
    Feedback, Image, ImageFormat, ImageRef, Lineage, Method, ObjectPose, Observation,
    PlannerConfig, PlannerKind, Prompt, ResponseSource, RobotDescription, SceneConfig,
    SoftwareInfo, Source, StepAction, StepOutcome, StepRecord, Termination, Trajectory,
    VlmExchange, VlmRequest, FORMAT_VERSION,
};
use cleartrace_sim::camera::{Camera, View};
use cleartrace_sim::{RobotConfig, SimParams, SimWorld, SkillParams};

use crate::prompt::{StepInput, TEMPLATE_VERSION};
use crate::source::{cache_key, PlanRequest, Planner, Reply};
use cleartrace_schemas::reply::{parse_plan, Parsed};

/// Errors that stop an episode before it could be recorded.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error(transparent)]
    Sim(#[from] cleartrace_sim::SimError),
    #[error(transparent)]
    Record(#[from] cleartrace_record::RecordError),
    /// The episode has no scene to simulate (recorded at an external boundary).
    #[error("{0}")]
    NotSimulable(String),
    /// The planner could not be built.
    #[error("planner: {0}")]
    Planner(String),
    /// A re-planned episode's replayed prefix is not the recording's.
    #[error("{0}")]
    PrefixDiverged(String),
    /// The prompt template failed to render.
    #[error(transparent)]
    Prompt(#[from] crate::prompt::PromptError),
}

/// How an episode is run.
#[derive(Debug, Clone)]
pub struct EngineConfig {
    pub method: Method,
    /// Planning-step budget (paper: 40).
    pub max_steps: u32,
    /// Replans after failures (paper: 5).
    pub max_replans: u32,
    /// Consecutive rejected replies that end the episode as a planner failure.
    pub max_invalid_in_a_row: u32,
    pub sim: SimParams,
    pub robot: RobotConfig,
    pub skills: SkillParams,
    pub episode_id: String,
    pub created_unix_ns: u64,
    pub seed: u64,
    pub source: Source,
    pub lineage: Option<Lineage>,
    /// An extra line for the system prompt: a changed prompt, as an experiment.
    pub prompt_note: Option<String>,
    /// The template the prompts are rendered from (default: the paper's,
    /// `adaclear-v1`; `--prompt FILE`).
    pub prompt: std::sync::Arc<crate::prompt::PromptTemplate>,
    pub parser: cleartrace_schemas::reply::ParseOptions,
    /// When the recording is synced to the disk (default: every step).
    pub durability: Durability,
    /// Steps taken before this episode's first one, when it continues
    /// another (the simulated continuation of a real episode re-planned):
    /// their actions and feedback are the history its prompts show, and
    /// its prompts number their steps after them. Empty for an episode of
    /// its own.
    pub prior_history: Vec<(Option<Action>, Feedback)>,
}

impl EngineConfig {
    pub fn new(method: Method, episode_id: impl Into<String>) -> EngineConfig {
        EngineConfig {
            method,
            max_steps: 40,
            max_replans: 5,
            max_invalid_in_a_row: 5,
            sim: SimParams::default(),
            robot: RobotConfig::default(),
            skills: SkillParams::default(),
            episode_id: episode_id.into(),
            created_unix_ns: 0,
            seed: 0,
            source: Source::Sim,
            lineage: None,
            prompt_note: None,
            prompt: crate::prompt::PromptTemplate::builtin(),
            parser: cleartrace_schemas::reply::ParseOptions::default(),
            durability: Durability::default(),
            prior_history: Vec::new(),
        }
    }
}

/// What a finished episode looked like.
#[derive(Debug, Clone)]
pub struct EpisodeReport {
    pub path: PathBuf,
    pub outcome: EpisodeOutcome,
    pub summary: RecordSummary,
    /// Wall time spent in the skills (physics and motion planning).
    pub skill_time_s: f64,
    /// Wall time spent waiting for the response source.
    pub planner_time_s: f64,
    /// Wall time of the observations (camera, PNG encoding, detections).
    pub observe_time_s: f64,
    /// Wall time the loop spent in the recorder (creating the file, checking
    /// and queueing steps); the writer thread's encoding is not in it.
    pub record_time_s: f64,
}

impl EpisodeReport {
    /// Engine overhead per planning step: everything but physics and the
    /// planner (camera, PNG, prompt, parsing, cache key, recording).
    pub fn overhead_per_step_s(&self) -> f64 {
        (self.outcome.wall_time_s - self.skill_time_s - self.planner_time_s).max(0.0)
            / f64::from(self.outcome.steps.max(1))
    }

    /// The part of the overhead that is the observation (camera, PNG).
    pub fn observe_per_step_s(&self) -> f64 {
        self.observe_time_s / f64::from(self.outcome.steps.max(1))
    }

    /// The part of the overhead that is recording, on the loop's thread.
    pub fn record_per_step_s(&self) -> f64 {
        self.record_time_s / f64::from(self.outcome.steps.max(1))
    }
}

pub(crate) fn detected(world: &SimWorld) -> Vec<DetectedObject> {
    world
        .objects()
        .iter()
        .map(|o| DetectedObject {
            name: o.name.clone(),
            object_id: o.spec.ycb_id.to_string(),
            role: o.role,
            world_from_object: world.object_pose(o),
            size_m: Some(o.spec.half_extents.map(|h| f64::from(h) * 2.0)),
        })
        .collect()
}

/// The header an episode of `scene` gets under `config` with `planner`.
pub fn header(scene: &SceneConfig, planner: &dyn Planner, config: &EngineConfig) -> EpisodeHeader {
    let mut settings: BTreeMap<String, String> = config.sim.settings().into_iter().collect();
    settings.insert(
        "robot.finger_max_torque".into(),
        config.robot.finger_max_torque.to_string(),
    );
    settings.insert(
        "skills.collision_force_n".into(),
        config.skills.collision_force_n.to_string(),
    );
    settings.insert(
        "skills.stuck_fraction".into(),
        config.skills.stuck_fraction.to_string(),
    );
    // The template travels with the recording, so that a replay renders
    // the same prompts whatever this build's built-in one is (recordings
    // of the bare `adaclear-v1` did not carry it).
    if config.prompt.version() != TEMPLATE_VERSION {
        settings.insert("prompt.template".into(), config.prompt.text().into());
    }
    let robot = RobotDescription {
        control_rate_hz: config.sim.control_rate_hz(),
        ..RobotDescription::default()
    };
    let (kind, request) = if config.method == Method::NoVlm {
        (PlannerKind::None, VlmRequest::default())
    } else {
        (planner.kind(), planner.request())
    };
    EpisodeHeader {
        format_version: FORMAT_VERSION,
        episode_id: config.episode_id.clone(),
        created_unix_ns: config.created_unix_ns,
        source: config.source,
        robot,
        method: config.method,
        planner: PlannerConfig {
            kind,
            request,
            prompt_template_version: Some(config.prompt.version().into()),
            max_steps: config.max_steps,
            max_replans: config.max_replans,
            settings: planner.settings(),
        },
        scene: scene.clone(),
        software: SoftwareInfo::default(),
        seed: config.seed,
        lineage: config.lineage.clone(),
        settings,
        absent: Vec::new(),
    }
}

fn exchange(step: u32, request: &VlmRequest, key: &str, r: &Reply) -> VlmExchange {
    VlmExchange {
        step,
        source: r.source,
        request: request.clone(),
        raw_reply: r.raw.clone(),
        reasoning: r.reasoning.clone(),
        tool_calls: r.tool_calls.clone(),
        latency_s: r.latency_s,
        usage: r.usage,
        cache_key: key.to_string(),
        cache: r.cache,
        http_status: r.http_status,
        transport_error: r.transport_error.clone(),
        attempts: r.attempts,
        finish_reason: r.finish_reason.clone(),
    }
}

/// What the parser reads of a reply: its text, or a skill's tool call when
/// the text is empty.
fn answer_text(r: &Reply) -> Option<std::borrow::Cow<'_, str>> {
    cleartrace_schemas::reply::answer_text(r.raw.as_deref(), &r.tool_calls)
}

/// The step's action from a parsed reply; a rejection becomes feedback.
fn step_action(step: u32, parsed: &Result<Parsed, cleartrace_schemas::StepError>) -> StepAction {
    match parsed {
        Ok(p) => StepAction {
            step,
            action: Some(p.action.clone()),
            reason: p.reason.clone(),
            error: None,
            warnings: p.warnings.clone(),
            tool_call: None,
        },
        Err(e) => StepAction {
            step,
            action: None,
            reason: String::new(),
            error: Some(e.clone()),
            warnings: Vec::new(),
            tool_call: None,
        },
    }
}

struct Episode {
    world: SimWorld,
    camera: Camera,
    config: EngineConfig,
    target: String,
    target_z0: f64,
    history: Vec<(Option<Action>, Feedback)>,
    max_lift: f64,
    hold_s: f64,
    success: bool,
    skill_time_s: f64,
}

impl Episode {
    /// The scene with the robot at home, nothing tried yet.
    fn start(scene: &SceneConfig, config: &EngineConfig) -> Result<Episode, EngineError> {
        let world = SimWorld::with_robot(scene, &config.sim, &config.robot)?;
        let target = world.target().name.clone();
        let target_z0 = f64::from(world.pose(world.target().body).translation.z);
        Ok(Episode {
            world,
            camera: Camera::front(),
            config: config.clone(),
            target,
            target_z0,
            history: config.prior_history.clone(),
            max_lift: 0.0,
            hold_s: 0.0,
            success: false,
            skill_time_s: 0.0,
        })
    }

    fn observe(&self, step: u32) -> (Observation, Image) {
        let image = camera_image(&self.camera, &View::of(&self.world));
        (
            self.observation(step, image.reference(topics::CAMERA_RGB)),
            image,
        )
    }

    /// The observation of the world as it is now, with its image rendered
    /// and encoded on a thread of its own: the image reference (and with it
    /// the prompt's image hash) is [`PENDING_IMAGE`] until the frame is
    /// collected with [`Frame::collect`].
    fn observe_beside(&self, step: u32) -> (Observation, Frame) {
        let view = View::of(&self.world);
        let frame = Frame::render(&self.camera, view);
        let pending = ImageRef {
            sha256: PENDING_IMAGE.into(),
            format: ImageFormat::Png,
            width: self.camera.width,
            height: self.camera.height,
            topic: topics::CAMERA_RGB.into(),
        };
        (self.observation(step, pending), frame)
    }

    fn observation(&self, step: u32, image: ImageRef) -> Observation {
        Observation {
            step,
            t_ns: self.world.time_ns(),
            objects: detected(&self.world),
            camera: self.camera.info("camera"),
            image,
            depth: None,
            absent: Vec::new(),
        }
    }

    /// Runs a parsed action (or turns the rejection into feedback).
    fn act(
        &mut self,
        step: u32,
        parsed: &Result<Parsed, cleartrace_schemas::StepError>,
    ) -> (Trajectory, StepOutcome) {
        let start_digest = cleartrace_schemas::Digest(self.world.digest());
        let out_before = self.world.knocked_out();
        let (feedback, samples, knocked_at) = match parsed {
            Ok(p) => {
                let t = Instant::now();
                let out = self
                    .world
                    .execute(&p.action, &self.config.skills, self.target_z0);
                self.skill_time_s += t.elapsed().as_secs_f64();
                self.max_lift = self.max_lift.max(out.max_target_lift_m);
                self.hold_s = self.hold_s.max(out.hold_time_s);
                self.success |= out.episode_success;
                (out.feedback, out.samples, out.knocked_out)
            }
            Err(e) => (
                Feedback {
                    action: "unknown".into(),
                    success: false,
                    error: Some(e.code),
                    message: e.message.clone(),
                    code: None,
                },
                Vec::new(),
                Vec::new(),
            ),
        };
        let final_digest = samples.last().map(|s| s.digest).unwrap_or(start_digest);
        let lift =
            f64::from(self.world.pose(self.world.target().body).translation.z) - self.target_z0;
        // Objects that left the workspace during this step (an episode that
        // goes on after a knock-out, at the MCP boundary, lists each once).
        let knocked_out: Vec<String> = self
            .world
            .knocked_out()
            .into_iter()
            .filter(|n| !out_before.contains(n))
            .collect();
        let t_end_ns = self.world.time_ns();
        let knocked_out_t_ns = knocked_out
            .iter()
            .map(|n| {
                knocked_at
                    .iter()
                    .find(|(k, _)| k == n)
                    .map_or(t_end_ns, |(_, t)| *t)
            })
            .collect();
        let objects_after = self
            .world
            .objects()
            .iter()
            .map(|o| ObjectPose {
                name: o.name.clone(),
                world_from_object: self.world.object_pose(o),
            })
            .collect();
        let trajectory = Trajectory {
            step,
            control_rate_hz: self.config.sim.control_rate_hz(),
            samples,
            final_digest,
        };
        let outcome = StepOutcome {
            step,
            feedback,
            t_end_ns,
            target_lift_m: lift,
            knocked_out,
            knocked_out_t_ns,
            objects_after,
        };
        (trajectory, outcome)
    }
}

/// The camera's PNG of a view.
fn camera_image(camera: &Camera, view: &View) -> Image {
    let frame = camera.render_view(view);
    Image {
        format: ImageFormat::Png,
        width: frame.width,
        height: frame.height,
        data: encode_png_rgb(&frame.rgb, frame.width, frame.height),
    }
}

/// The image hash a prompt carries while its frame is still being rendered
/// (never recorded: the step is completed with the real one first).
const PENDING_IMAGE: &str = "pending";

/// A step's camera image, rendered and encoded beside the loop.
enum Frame {
    Rendering(std::thread::JoinHandle<Image>),
    Ready(Image),
}

impl Frame {
    /// Starts rendering `view` on a thread of its own (or renders it now
    /// when no thread can be started).
    fn render(camera: &Camera, view: View) -> Frame {
        let (c, v) = (camera.clone(), view.clone());
        match std::thread::Builder::new()
            .name("cleartrace-camera".into())
            .spawn(move || {
                cleartrace_record::background_thread();
                camera_image(&c, &v)
            }) {
            Ok(worker) => Frame::Rendering(worker),
            Err(_) => Frame::Ready(camera_image(camera, &view)),
        }
    }

    /// The image, once rendered. A panic of the rendering thread goes on
    /// here, as it would have on the loop.
    fn collect(self) -> Image {
        match self {
            Frame::Ready(image) => image,
            Frame::Rendering(worker) => worker
                .join()
                .unwrap_or_else(|panic| std::panic::resume_unwind(panic)),
        }
    }
}

/// Puts the real image hash where a prompt carries [`PENDING_IMAGE`].
fn complete_prompt(prompt: &mut Prompt, image_sha256: &str) {
    let mut changed = false;
    for m in &mut prompt.messages {
        for part in &mut m.content {
            if let cleartrace_schemas::ContentPart::ImageUrl {
                image_sha256: s, ..
            } = part
            {
                if s == PENDING_IMAGE {
                    *s = image_sha256.to_string();
                    changed = true;
                }
            }
        }
    }
    if changed {
        prompt.sha256 = Prompt::hash_messages(&prompt.messages);
    }
}

/// One request to the planner.
struct Ask<'a> {
    step: u32,
    messages: &'a [cleartrace_schemas::ChatMessage],
    obs: &'a Observation,
    image: &'a Image,
    target: &'a str,
    history: &'a [(Option<Action>, Feedback)],
    whole_plan: bool,
}

/// Asks the planner, timing the wait (also as the latency when the source does not measure its own).
fn ask(
    planner: &mut dyn Planner,
    request: &VlmRequest,
    a: &Ask<'_>,
    planner_time_s: &mut f64,
) -> Reply {
    let key = cache_key(request, a.messages);
    let t = Instant::now();
    let req = PlanRequest {
        step: a.step,
        messages: a.messages,
        image_png: &a.image.data,
        objects: &a.obs.objects,
        target: a.target,
        history: a.history,
        whole_plan: a.whole_plan,
        cache_key: &key,
    };
    let mut r = planner.respond(&req);
    let waited = t.elapsed().as_secs_f64();
    *planner_time_s += waited;
    if r.latency_s == 0.0 {
        r.latency_s = waited;
    }
    r
}

/// What the planner decided at one step: the prompt as sent, its reply and
/// the action parsed from it (or why there is none).
type Decision = (Prompt, Reply, Result<Parsed, cleartrace_schemas::StepError>);

/// The rest of the plan of `no-replan`, asked for once at step 0.
type Plan = std::collections::VecDeque<Result<Parsed, cleartrace_schemas::StepError>>;

/// What a step's decision needs besides the planner: the observation, the
/// episode so far and the timers.
struct StepContext<'a> {
    step: u32,
    obs: &'a Observation,
    image: &'a Image,
    ep: &'a Episode,
    names: &'a [String],
    request: &'a VlmRequest,
    config: &'a EngineConfig,
}

impl StepContext<'_> {
    fn ask(
        &self,
        planner: &mut dyn Planner,
        messages: &[cleartrace_schemas::ChatMessage],
        whole_plan: bool,
        planner_time_s: &mut f64,
    ) -> Reply {
        let req = Ask {
            step: self.step,
            messages,
            obs: self.obs,
            image: self.image,
            target: &self.ep.target,
            history: &self.ep.history,
            whole_plan,
        };
        ask(planner, self.request, &req, planner_time_s)
    }
}

/// `no-vlm`: a direct grasp; no planner is asked.
fn direct_grasp(step: u32) -> Decision {
    let p = Prompt::new(step, format!("{TEMPLATE_VERSION}/no-vlm"), Vec::new());
    let r = Reply {
        attempts: 0,
        ..Reply::text(ResponseSource::None, String::new())
    };
    let parsed = Ok(Parsed {
        action: Action::Grasp {},
        reason: "no-vlm ablation: grasp directly, no clearing".into(),
        warnings: Vec::new(),
    });
    (p, Reply { raw: None, ..r }, parsed)
}

/// `no-replan` after step 0: the plan's next action, as if replied; `None`
/// when the plan has run out.
fn next_of_plan(step: u32, plan: &mut Plan, config: &EngineConfig) -> Option<Decision> {
    let parsed = plan.pop_front()?;
    let p = Prompt::new(
        step,
        format!("{}/plan-step", config.prompt.version()),
        Vec::new(),
    );
    let raw = parsed.as_ref().ok().map(|x| {
        let mut v = serde_json::to_value(&x.action).unwrap_or_default();
        v["reason"] = x.reason.clone().into();
        v.to_string()
    });
    let r = Reply {
        raw,
        attempts: 0,
        cache: CacheStatus::Bypass,
        ..Reply::text(ResponseSource::None, String::new())
    };
    Some((p, r, parsed))
}

/// `no-replan` at step 0: asks for the whole plan; its first action is this
/// step's, the rest is returned.
fn ask_for_plan(
    cx: &StepContext,
    planner: &mut dyn Planner,
    planner_time_s: &mut f64,
) -> Result<(Decision, Plan), EngineError> {
    let messages =
        cx.config
            .prompt
            .plan_messages(&cx.ep.target, &cx.obs.objects, &cx.obs.image.sha256)?;
    let r = cx.ask(planner, &messages, true, planner_time_s);
    let mut items: Plan = match parse_plan(answer_text(&r).as_deref(), cx.names) {
        Ok(list) => list.into(),
        Err(e) => vec![Err(e)].into(),
    };
    let first = items.pop_front().unwrap_or_else(|| {
        Err(cleartrace_schemas::StepError {
            code: ErrorCode::EmptyReply,
            message: "the plan is empty".into(),
        })
    });
    Ok((
        (
            Prompt::new(cx.step, cx.config.prompt.version(), messages),
            r,
            first,
        ),
        items,
    ))
}

/// `full`: asks for the next action, with every earlier action and its
/// feedback in the prompt.
fn ask_for_step(
    cx: &StepContext,
    planner: &mut dyn Planner,
    planner_time_s: &mut f64,
) -> Result<Decision, EngineError> {
    let shown = crate::prompt::shown_history(&cx.ep.history);
    let mut messages = cx.config.prompt.step_messages(&StepInput {
        step: cx.step + cx.config.prior_history.len() as u32,
        target: &cx.ep.target,
        objects: &cx.obs.objects,
        image_sha256: &cx.obs.image.sha256,
        history: &shown,
    })?;
    if let Some(note) = &cx.config.prompt_note {
        messages[0]
            .content
            .push(cleartrace_schemas::ContentPart::Text { text: note.clone() });
    }
    let r = cx.ask(planner, &messages, false, planner_time_s);
    let parsed = cleartrace_schemas::reply::parse_reply_with(
        answer_text(&r).as_deref(),
        cx.names,
        &cx.config.parser,
    );
    Ok((
        Prompt::new(cx.step, cx.config.prompt.version(), messages),
        r,
        parsed,
    ))
}

/// The counts the budgets are checked against.
#[derive(Debug, Default)]
struct Budgets {
    failures: u32,
    invalid_in_a_row: u32,
}

/// Whether the episode ends after a step, and why, in the order the rules
/// are checked: success, a knock-out (the target first), an outside
/// failure, too many rejected replies in a row, the replan budget, the one
/// grasp of `no-vlm`.
fn termination_after(
    ep: &Episode,
    config: &EngineConfig,
    knocked: &[String],
    feedback: &Feedback,
    parsed_ok: bool,
    budgets: &mut Budgets,
) -> Option<(Termination, String)> {
    if ep.success {
        return Some((
            Termination::Success,
            format!("target lifted and held {:.1} s", ep.hold_s),
        ));
    }
    if knocked.contains(&ep.target) {
        return Some((
            Termination::TargetKnockedOut,
            format!("the {} left the workspace", ep.target),
        ));
    }
    if let Some(n) = knocked.first() {
        return Some((
            Termination::ObstacleKnockedOut,
            format!("{n} left the workspace"),
        ));
    }
    if feedback.error == Some(ErrorCode::TransportError) {
        return Some((Termination::InfrastructureError, feedback.message.clone()));
    }
    if parsed_ok {
        budgets.invalid_in_a_row = 0;
    } else {
        budgets.invalid_in_a_row += 1;
        if budgets.invalid_in_a_row >= config.max_invalid_in_a_row {
            return Some((
                Termination::PlannerFailure,
                format!(
                    "{} replies in a row were rejected",
                    budgets.invalid_in_a_row
                ),
            ));
        }
    }
    if !feedback.success {
        budgets.failures += 1;
        if config.method == Method::Full && budgets.failures > config.max_replans {
            return Some((
                Termination::ReplanBudget,
                format!(
                    "{} failures: the replan budget of {} is spent",
                    budgets.failures, config.max_replans
                ),
            ));
        }
    }
    if config.method == Method::NoVlm {
        return Some((
            Termination::PlanExhausted,
            format!("direct grasp failed: {}", feedback.message),
        ));
    }
    None
}

/// Runs one episode of `scene` and records it to `path`.
pub fn run_episode(
    scene: &SceneConfig,
    planner: &mut dyn Planner,
    config: &EngineConfig,
    path: &Path,
) -> Result<EpisodeReport, EngineError> {
    let wall = Instant::now();
    let mut ep = Episode::start(scene, config)?;
    let header = header(scene, planner, config);
    // The recorder runs on its own thread: the loop pays for a check and a
    // move per step, not for encoding and compression.
    let t = Instant::now();
    let mut rec = BackgroundRecorder::create(
        RecordOptions::default().durability(config.durability),
        path,
        &header,
    )?;
    let mut record_time_s = t.elapsed().as_secs_f64();
    let mut observe_time_s = 0.0;
    let request = header.planner.request.clone();
    let mut planner_time_s = 0.0;
    let names: Vec<String> = ep.world.objects().iter().map(|o| o.name.clone()).collect();

    let mut steps = 0u32;
    let mut budgets = Budgets::default();
    let mut ended: Option<(Termination, String)> = None;
    let mut plan: Option<Plan> = None;

    // A planner that does not look at the image is asked before the frame
    // is rendered: the camera and the PNG run beside the skill's physics.
    let beside = !planner.reads_image();
    let no_image = Image {
        format: ImageFormat::Png,
        width: 0,
        height: 0,
        data: Vec::new(),
    };

    while steps < config.max_steps {
        let step = steps;
        let t = Instant::now();
        let (mut obs, frame) = if beside {
            ep.observe_beside(step)
        } else {
            let (obs, image) = ep.observe(step);
            (obs, Frame::Ready(image))
        };
        let image = match &frame {
            Frame::Ready(image) => image,
            Frame::Rendering(_) => &no_image,
        };
        observe_time_s += t.elapsed().as_secs_f64();
        let cx = StepContext {
            step,
            obs: &obs,
            image,
            ep: &ep,
            names: &names,
            request: &request,
            config,
        };
        let (mut prompt, reply, parsed) = match (config.method, plan.as_mut()) {
            (Method::NoVlm, _) => direct_grasp(step),
            (Method::NoReplan, Some(rest)) => match next_of_plan(step, rest, config) {
                Some(d) => d,
                None => {
                    ended = Some((
                        Termination::PlanExhausted,
                        "the plan ran to its end without success".into(),
                    ));
                    break;
                }
            },
            (Method::NoReplan, None) => {
                let (d, rest) = ask_for_plan(&cx, planner, &mut planner_time_s)?;
                plan = Some(rest);
                d
            }
            (Method::Full, _) => ask_for_step(&cx, planner, &mut planner_time_s)?,
        };
        // A transport failure is not the planner's answer: no reply arrived.
        let parsed = match (&reply.raw, &reply.transport_error, parsed) {
            (None, Some(e), _) if config.method != Method::NoVlm => {
                Err(cleartrace_schemas::StepError {
                    code: ErrorCode::TransportError,
                    message: format!("no reply: {e}"),
                })
            }
            (_, _, p) => p,
        };
        let action = step_action(step, &parsed);
        let (trajectory, outcome) = ep.act(step, &parsed);
        let t = Instant::now();
        let image = frame.collect();
        if beside {
            obs.image = image.reference(topics::CAMERA_RGB);
            complete_prompt(&mut prompt, &obs.image.sha256);
        }
        observe_time_s += t.elapsed().as_secs_f64();
        let key = cache_key(&request, &prompt.messages);
        let feedback = outcome.feedback.clone();
        let knocked = outcome.knocked_out.clone();
        let vlm = exchange(step, &request, &key, &reply);
        let record = StepRecord {
            observation: obs,
            image,
            depth: None,
            prompt,
            vlm,
            action,
            trajectory,
            outcome,
        };
        let t = Instant::now();
        rec.write_step(record)?;
        record_time_s += t.elapsed().as_secs_f64();
        steps += 1;
        ep.history.push((
            parsed.as_ref().ok().map(|p| p.action.clone()),
            feedback.clone(),
        ));
        ended = termination_after(
            &ep,
            config,
            &knocked,
            &feedback,
            parsed.is_ok(),
            &mut budgets,
        );
        if ended.is_some() {
            break;
        }
    }
    let (termination, message) = ended.unwrap_or_else(|| {
        (
            Termination::StepBudget,
            format!("{} planning steps without success", config.max_steps),
        )
    });
    let final_lift = f64::from(ep.world.pose(ep.world.target().body).translation.z) - ep.target_z0;
    let outcome = EpisodeOutcome {
        success: Some(termination == Termination::Success),
        termination,
        root_cause: None,
        steps,
        replans: if config.method == Method::Full {
            budgets.failures.min(config.max_replans + 1)
        } else {
            0
        },
        final_target_lift_m: final_lift,
        max_target_lift_m: ep.max_lift,
        hold_time_s: ep.hold_s,
        episode_time_s: ep.world.time_ns() as f64 * 1e-9,
        wall_time_s: wall.elapsed().as_secs_f64(),
        message,
    };
    let summary = rec.finish(&outcome)?;
    Ok(EpisodeReport {
        path: path.to_path_buf(),
        outcome,
        summary,
        skill_time_s: ep.skill_time_s,
        planner_time_s,
        observe_time_s,
        record_time_s,
    })
}

/// An episode driven from outside, one action at a time (the MCP server):
/// each call is observed, executed and recorded as a planning step.
pub struct Session {
    ep: Episode,
    rec: Option<cleartrace_record::Recorder>,
    request: VlmRequest,
    steps: u32,
    failures: u32,
    wall: Instant,
    finished: bool,
}

impl Session {
    pub fn start(
        scene: &SceneConfig,
        planner: &dyn Planner,
        config: &EngineConfig,
        path: &Path,
    ) -> Result<Session, EngineError> {
        let ep = Episode::start(scene, config)?;
        let header = header(scene, planner, config);
        let rec = RecordOptions::default()
            .durability(config.durability)
            .create(path, &header)?;
        Ok(Session {
            ep,
            rec: Some(rec),
            request: header.planner.request,
            steps: 0,
            failures: 0,
            wall: Instant::now(),
            finished: false,
        })
    }

    /// The camera image (PNG) and the detected objects, as the planner would see them.
    pub fn observe(&self) -> (Observation, Image) {
        self.ep.observe(self.steps)
    }

    pub fn object_names(&self) -> Vec<String> {
        self.ep
            .world
            .objects()
            .iter()
            .map(|o| o.name.clone())
            .collect()
    }

    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// The target was lifted and held: the episode succeeded.
    pub fn succeeded(&self) -> bool {
        self.ep.success
    }

    /// Runs one call (already parsed, or rejected) and records it as a step.
    pub fn act(
        &mut self,
        parsed: Result<Parsed, cleartrace_schemas::StepError>,
        raw: String,
    ) -> Result<StepOutcome, EngineError> {
        let step = self.steps;
        let (obs, image) = self.ep.observe(step);
        let prompt = Prompt::new(step, format!("{TEMPLATE_VERSION}/mcp"), Vec::new());
        let key = cache_key(&self.request, &prompt.messages);
        let reply = Reply {
            attempts: 1,
            ..Reply::text(ResponseSource::Mcp, raw)
        };
        let action = step_action(step, &parsed);
        let (trajectory, outcome) = self.ep.act(step, &parsed);
        let vlm = exchange(step, &self.request, &key, &reply);
        let record = StepRecord {
            observation: obs,
            image,
            depth: None,
            prompt,
            vlm,
            action,
            trajectory,
            outcome: outcome.clone(),
        };
        if let Some(rec) = self.rec.as_mut() {
            rec.write_step(&record)?;
        }
        self.steps += 1;
        if !outcome.feedback.success {
            self.failures += 1;
        }
        self.ep
            .history
            .push((parsed.ok().map(|p| p.action), outcome.feedback.clone()));
        Ok(outcome)
    }

    /// Writes the episode outcome and closes the file.
    pub fn finish(mut self, reason: &str) -> Result<Option<RecordSummary>, EngineError> {
        self.finished = true;
        let Some(rec) = self.rec.take() else {
            return Ok(None);
        };
        let knocked = self.ep.world.knocked_out();
        let termination = if self.ep.success {
            Termination::Success
        } else if knocked.contains(&self.ep.target) {
            Termination::TargetKnockedOut
        } else if !knocked.is_empty() {
            Termination::ObstacleKnockedOut
        } else {
            Termination::Interrupted
        };
        let outcome = EpisodeOutcome {
            success: Some(self.ep.success),
            termination,
            root_cause: None,
            steps: self.steps,
            replans: self.failures,
            final_target_lift_m: f64::from(
                self.ep
                    .world
                    .pose(self.ep.world.target().body)
                    .translation
                    .z,
            ) - self.ep.target_z0,
            max_target_lift_m: self.ep.max_lift,
            hold_time_s: self.ep.hold_s,
            episode_time_s: self.ep.world.time_ns() as f64 * 1e-9,
            wall_time_s: self.wall.elapsed().as_secs_f64(),
            message: reason.to_string(),
        };
        Ok(Some(rec.finish(&outcome)?))
    }
}
