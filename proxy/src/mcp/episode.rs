//! The episodes of a proxy run: file naming, the header of a recording
//! made at the MCP boundary, one step per answered `tools/call`, and the
//! episode outcome.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use cleartrace_record::{RecordOptions, RecordSummary, Recorder};
use cleartrace_schemas::{
    topics, AbsentPart, CacheStatus, CameraInfo, DetectedObject, Digest, EpisodeHeader,
    EpisodeOutcome, Feedback, Image, Method, Observation, ParseWarning, PlanarPose, PlannerConfig,
    PlannerKind, Prompt, ResponseSource, RobotDescription, SceneConfig, SceneObject, SoftwareInfo,
    Source, StepOutcome, StepRecord, Termination, Trajectory, VlmExchange, VlmRequest,
    FORMAT_VERSION,
};
use serde_json::Value;

use crate::mcp::call;
use crate::mcp::observe::{self, Evidence, ObserveMap, Seen};
use crate::mcp::vlm_cache::{self, Join, VlmCache};
use crate::mcp::SuccessRule;

/// What no step recorded at the MCP boundary has.
const ALWAYS_ABSENT: [AbsentPart; 2] = [AbsentPart::Camera, AbsentPart::Trajectory];

/// Template version of a prompt that came from a VLM cache.
const EXTERNAL_TEMPLATE: &str = "external";

/// The file of episode `k` of a run recorded to `base`: `base` itself for
/// the first, then `STEM-0001.mcap`, `STEM-0002.mcap`, ... beside it.
pub fn episode_path(base: &Path, k: u32) -> PathBuf {
    if k == 0 {
        return base.to_path_buf();
    }
    let stem = base
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "episode".into());
    base.with_file_name(format!("{stem}-{k:04}.mcap"))
}

pub(crate) fn now_unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

fn sorted(mut parts: Vec<AbsentPart>) -> Vec<AbsentPart> {
    parts.sort();
    parts.dedup();
    parts
}

/// A `tools/call` waiting for its result.
#[derive(Debug, Clone)]
pub(crate) struct Pending {
    pub name: String,
    pub arguments: Value,
    pub t_unix_ns: u64,
}

/// The rules of a proxy run that decide what is recorded.
#[derive(Debug, Clone)]
pub(crate) struct Rules {
    pub boundary: Option<String>,
    /// This agent's session id (`X-Cleartrace-Session`).
    pub session: String,
    pub success: SuccessRule,
    pub observe_map: Option<ObserveMap>,
    /// The scene the user stated (`--scene`); unknown otherwise.
    pub scene: Option<SceneConfig>,
}

/// What the open episode has learnt so far, for its outcome.
#[derive(Debug, Default)]
struct Known {
    /// The feedback of the last call of the `--success-tool`.
    success_tool: Option<bool>,
    /// The boundary call's verdict under `--success-pointer`.
    boundary: Option<bool>,
}

struct Open {
    recorder: Recorder,
    created_unix_ns: u64,
    last_end_ns: u64,
    /// The target's lift at the end of the last step, and the highest.
    last_lift_m: f64,
    max_lift_m: f64,
    wall: std::time::Instant,
}

/// The recording side of the proxy: pending calls and the open episode.
pub(crate) struct Session {
    base: PathBuf,
    rules: Rules,
    server_program: String,
    vlm: Option<VlmCache>,
    next_episode: u32,
    open: Option<Open>,
    pending: BTreeMap<String, Pending>,
    /// Ids of `tools/list` requests waiting for their result.
    listing: std::collections::BTreeSet<String>,
    /// The server's tools (`tools/list`): name to input schema.
    tools: BTreeMap<String, Value>,
    /// The model of the requests joined so far.
    model: Option<String>,
    /// What every tool result of this connection showed, in order.
    evidence: Vec<Evidence>,
    /// When the exchange of the last joined step was answered.
    last_join_unix_ns: u64,
    /// When the proxy started.
    started_unix_ns: u64,
    /// The last object poses a tool returned.
    last_objects: Option<Vec<DetectedObject>>,
    known: Known,
    pub(crate) summaries: Vec<RecordSummary>,
    pub(crate) steps: u32,
}

impl Session {
    /// The first episode file is opened by the first result (its header
    /// then holds the server's tools and the model), or at the end if
    /// none came, so that a run without a single call still leaves a
    /// valid (empty) episode.
    pub(crate) fn start(
        base: PathBuf,
        rules: Rules,
        server_program: String,
        vlm: Option<VlmCache>,
    ) -> Session {
        Session {
            base,
            rules,
            server_program,
            vlm,
            next_episode: 0,
            open: None,
            pending: BTreeMap::new(),
            listing: Default::default(),
            tools: BTreeMap::new(),
            model: None,
            evidence: Vec::new(),
            last_join_unix_ns: 0,
            started_unix_ns: now_unix_ns(),
            last_objects: None,
            known: Known::default(),
            summaries: Vec::new(),
            steps: 0,
        }
    }

    fn header(&self, k: u32, created_unix_ns: u64) -> EpisodeHeader {
        let stem = self
            .base
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "episode".into());
        let mut absent = ALWAYS_ABSENT.to_vec();
        if self.rules.scene.is_none() {
            absent.push(AbsentPart::Scene);
        }
        if self.vlm.is_none() {
            // An image a tool returns is seen even without a join.
            absent.extend([AbsentPart::Prompt, AbsentPart::Vlm]);
        }
        if self.rules.success == SuccessRule::Unknown {
            absent.push(AbsentPart::EpisodeSuccess);
        }
        let success_rule = match &self.rules.success {
            SuccessRule::Unknown => "unknown".to_string(),
            SuccessRule::LastCallOf(t) => format!("last call of {t} succeeded"),
            SuccessRule::BoundaryPointer(p) => format!(
                "{p} of the {} result is true",
                self.rules.boundary.as_deref().unwrap_or("boundary")
            ),
        };
        let tools: Vec<Value> = self
            .tools
            .iter()
            .map(|(name, schema)| serde_json::json!({"name": name, "inputSchema": schema}))
            .collect();
        EpisodeHeader {
            format_version: FORMAT_VERSION,
            episode_id: format!("mcp/{stem}/{k:04}-{created_unix_ns}"),
            created_unix_ns,
            source: Source::External,
            robot: RobotDescription::default(),
            method: Method::Full,
            planner: PlannerConfig {
                kind: PlannerKind::External,
                request: VlmRequest {
                    model: self.model.clone(),
                    ..VlmRequest::default()
                },
                prompt_template_version: None,
                max_steps: 0,
                max_replans: 0,
                settings: BTreeMap::new(),
            },
            scene: self.rules.scene.clone().unwrap_or_else(|| SceneConfig {
                benchmark: "external".into(),
                scene_id: "external".into(),
                target: SceneObject {
                    name: String::new(),
                    object_id: String::new(),
                    pose: PlanarPose {
                        x_m: 0.0,
                        y_m: 0.0,
                        yaw_rad: 0.0,
                    },
                    settled: None,
                    geometry: None,
                },
                obstacles: Vec::new(),
                level: 0,
                scene_index: 0,
                seed: None,
            }),
            software: SoftwareInfo::default(),
            seed: 0,
            lineage: None,
            settings: BTreeMap::from([
                ("recorder".to_string(), "cleartrace proxy mcp".to_string()),
                ("mcp_server".to_string(), self.server_program.clone()),
                (
                    "episode_boundary".to_string(),
                    self.rules.boundary.clone().unwrap_or_default(),
                ),
                ("session".to_string(), self.rules.session.clone()),
                ("success_rule".to_string(), success_rule),
                (
                    "mcp_tools".to_string(),
                    if self.tools.is_empty() {
                        "unknown (no tools/list was seen)".to_string()
                    } else {
                        Value::Array(tools).to_string()
                    },
                ),
                (
                    "vlm_cache".to_string(),
                    if self.vlm.is_some() { "joined" } else { "none" }.to_string(),
                ),
            ]),
            absent: sorted(absent),
        }
    }

    fn open_episode(&mut self, created_unix_ns: u64) -> cleartrace_record::Result<()> {
        let k = self.next_episode;
        let path = episode_path(&self.base, k);
        let header = self.header(k, created_unix_ns);
        let recorder = RecordOptions::default().create(&path, &header)?;
        eprintln!("cleartrace proxy mcp: recording to {}", path.display());
        self.next_episode += 1;
        self.open = Some(Open {
            recorder,
            created_unix_ns,
            last_end_ns: 0,
            last_lift_m: 0.0,
            max_lift_m: 0.0,
            wall: std::time::Instant::now(),
        });
        self.known = Known::default();
        Ok(())
    }

    /// A request from the client.
    pub(crate) fn on_client(&mut self, msg: &Value, t_unix_ns: u64) {
        let method = msg.get("method").and_then(Value::as_str);
        let id = msg.get("id").map(Value::to_string);
        match (method, id) {
            (Some("tools/call"), Some(id)) => {
                let params = msg.get("params");
                let name = params
                    .and_then(|p| p.get("name"))
                    .and_then(Value::as_str)
                    .unwrap_or_default()
                    .to_string();
                let arguments = params
                    .and_then(|p| p.get("arguments"))
                    .cloned()
                    .unwrap_or(Value::Null);
                let call = Pending {
                    name,
                    arguments,
                    t_unix_ns,
                };
                if let Some(old) = self.pending.insert(id.clone(), call) {
                    eprintln!(
                        "cleartrace proxy mcp: warning: request id {id} reused while `{}` was pending; the earlier call is not recorded",
                        old.name
                    );
                }
            }
            (Some("tools/list"), Some(id)) => {
                self.listing.insert(id);
            }
            (Some("notifications/cancelled"), _) => {
                let id = msg
                    .get("params")
                    .and_then(|p| p.get("requestId"))
                    .map(Value::to_string);
                if let Some(call) = id.and_then(|id| self.pending.remove(&id)) {
                    let reason = msg
                        .get("params")
                        .and_then(|p| p.get("reason"))
                        .and_then(Value::as_str)
                        .unwrap_or("no reason given");
                    let fb =
                        call::no_result(&call.name, &format!("cancelled by the client ({reason})"));
                    self.record(&call, fb, Seen::default(), t_unix_ns);
                }
            }
            _ => {}
        }
    }

    /// A message from the server; a response to a pending `tools/call` is
    /// recorded (and written to disk) before this returns.
    pub(crate) fn on_server(&mut self, msg: &Value, t_unix_ns: u64) {
        if msg.get("method").is_some() {
            return;
        }
        let Some(id) = msg.get("id").map(Value::to_string) else {
            return;
        };
        if self.listing.remove(&id) {
            self.on_tools(msg);
            return;
        }
        let Some(call) = self.pending.remove(&id) else {
            return;
        };
        let known = (!self.tools.is_empty()).then(|| self.tools.contains_key(&call.name));
        let fb = call::feedback(&call.name, msg, known);
        let result = msg.get("result");
        let seen = result
            .map(|r| observe::seen_in(r, self.rules.observe_map.as_ref()))
            .unwrap_or_default();
        if self.rules.success == SuccessRule::LastCallOf(call.name.clone()) {
            self.known.success_tool = Some(fb.success);
        }
        let is_boundary = self.rules.boundary.as_deref() == Some(call.name.as_str());
        if let (true, SuccessRule::BoundaryPointer(p)) = (is_boundary, &self.rules.success) {
            let verdict = result
                .map(observe::json_values)
                .unwrap_or_default()
                .iter()
                .find_map(|v| v.pointer(p).and_then(Value::as_bool));
            self.known.boundary = Some(verdict == Some(true));
        }
        self.record(&call, fb, seen, t_unix_ns);
        if is_boundary {
            let why = format!("the boundary tool `{}` was called", call.name);
            self.finish_episode(Termination::Ended, &why);
        }
    }

    /// A `tools/list` result: the tools the agent could call.
    fn on_tools(&mut self, msg: &Value) {
        let list = msg
            .get("result")
            .and_then(|r| r.get("tools"))
            .and_then(Value::as_array);
        for t in list.into_iter().flatten() {
            if let Some(name) = t.get("name").and_then(Value::as_str) {
                let schema = t.get("inputSchema").cloned().unwrap_or(Value::Null);
                self.tools.insert(name.to_string(), schema);
            }
        }
    }

    fn record(&mut self, call: &Pending, feedback: Feedback, seen: Seen, t_end_unix_ns: u64) {
        let joined = match self.vlm.as_mut() {
            Some(c) => c.join(
                &call.name,
                &call.arguments,
                call.t_unix_ns,
                &vlm_cache::Session {
                    id: &self.rules.session,
                    seen: &self.evidence,
                    after_unix_ns: self.last_join_unix_ns,
                    started_unix_ns: self.started_unix_ns,
                },
            ),
            None => Join::None,
        };
        if let Join::Joined(j) = &joined {
            self.last_join_unix_ns = j.served.t_unix_ns;
            if self.model.is_none() {
                self.model = j.exchange.request.as_ref().and_then(|r| r.model.clone());
            }
        }
        if self.open.is_none() {
            if let Err(e) = self.open_episode(call.t_unix_ns) {
                eprintln!("cleartrace proxy mcp: error: cannot start the next episode: {e}; the call `{}` is not recorded", call.name);
                return;
            }
        }
        let before = self.last_objects.clone();
        let evidence = seen.evidence();
        if !evidence.is_empty() {
            self.evidence.push(evidence);
        }
        if let Some(o) = &seen.objects {
            self.last_objects = Some(o.clone());
        }
        let Some(open) = self.open.as_mut() else {
            return;
        };
        let step = open.recorder.steps_written();
        let t_ns = call
            .t_unix_ns
            .saturating_sub(open.created_unix_ns)
            .max(open.last_end_ns);
        let t_end_ns = t_end_unix_ns.saturating_sub(open.created_unix_ns).max(t_ns);
        let parts = StepParts {
            step,
            call,
            feedback,
            joined,
            seen,
            before,
            t_ns,
            t_end_ns,
        };
        let record = build_step(parts);
        match open.recorder.write_step(&record) {
            Ok(()) => {
                open.last_end_ns = t_end_ns;
                // Only a lift the server reported: a step without one
                // (observe, reset) says nothing about where the target is.
                if !record.observation.is_absent(AbsentPart::TargetLift) {
                    open.last_lift_m = record.outcome.target_lift_m;
                    open.max_lift_m = open.max_lift_m.max(record.outcome.target_lift_m);
                }
                self.steps += 1;
            }
            Err(e) => eprintln!(
                "cleartrace proxy mcp: error: step {step} (`{}`) not recorded: {e}",
                call.name
            ),
        }
    }

    /// Removes the open episode's file (nothing ran).
    pub(crate) fn discard(mut self) {
        if let Some(open) = self.open.take() {
            let path = open.recorder.path().to_path_buf();
            let _ = open.recorder.abandon();
            let _ = std::fs::remove_file(path);
        }
    }

    /// Closes the open episode with an outcome; calls still waiting for a
    /// result are recorded first, as steps without one.
    pub(crate) fn finish_episode(&mut self, termination: Termination, why: &str) {
        let now = now_unix_ns();
        let mut waiting: Vec<Pending> = std::mem::take(&mut self.pending).into_values().collect();
        waiting.sort_by_key(|c| c.t_unix_ns);
        for call in &waiting {
            let fb = call::no_result(&call.name, why);
            self.record(call, fb, Seen::default(), now);
        }
        if self.open.is_none() && self.next_episode == 0 {
            // Not a single result: the run still leaves its (empty) episode.
            if let Err(e) = self.open_episode(now) {
                eprintln!("cleartrace proxy mcp: error: cannot write the empty episode: {e}");
            }
        }
        let Some(open) = self.open.take() else {
            return;
        };
        let steps = open.recorder.steps_written();
        let (success, verdict) = match &self.rules.success {
            SuccessRule::Unknown => (None, "success unknown (no rule given)".to_string()),
            SuccessRule::LastCallOf(t) => match self.known.success_tool {
                Some(ok) => (
                    Some(ok),
                    format!(
                        "the last call of {t} {}",
                        if ok { "succeeded" } else { "failed" }
                    ),
                ),
                None => (Some(false), format!("{t} was not called: not a success")),
            },
            SuccessRule::BoundaryPointer(p) => match self.known.boundary {
                Some(ok) => (Some(ok), format!("{p} of the boundary result is {ok}")),
                None => (
                    Some(false),
                    "the boundary tool was not called: not a success".to_string(),
                ),
            },
        };
        let termination = if success == Some(true) && termination == Termination::Ended {
            Termination::Success
        } else {
            termination
        };
        // A rule's success counts only for an episode that ended; an
        // interrupted one did not succeed.
        let success = success.map(|s| s && termination == Termination::Success);
        let outcome = EpisodeOutcome {
            success,
            termination,
            root_cause: None,
            steps,
            replans: 0,
            final_target_lift_m: open.last_lift_m,
            max_target_lift_m: open.max_lift_m,
            hold_time_s: 0.0,
            episode_time_s: open.last_end_ns as f64 * 1e-9,
            wall_time_s: open.wall.elapsed().as_secs_f64(),
            message: format!("recorded at the MCP boundary; {verdict}; ended because {why}"),
        };
        match open.recorder.finish(&outcome) {
            Ok(summary) => {
                eprintln!(
                    "cleartrace proxy mcp: {} closed ({} steps): {why}",
                    summary.path.display(),
                    summary.steps
                );
                self.summaries.push(summary);
            }
            Err(e) => eprintln!("cleartrace proxy mcp: error: closing the episode: {e}"),
        }
    }
}

/// Everything a step is built from.
struct StepParts<'a> {
    step: u32,
    call: &'a Pending,
    feedback: Feedback,
    joined: Join,
    /// What this call's own result showed.
    seen: Seen,
    /// The object poses last returned before this call.
    before: Option<Vec<DetectedObject>>,
    t_ns: u64,
    t_end_ns: u64,
}

fn build_step(p: StepParts<'_>) -> StepRecord {
    let StepParts {
        step,
        call,
        feedback,
        joined,
        seen,
        before,
        t_ns,
        t_end_ns,
    } = p;
    let mut absent = ALWAYS_ABSENT.to_vec();
    let mut action = call::step_action(step, &call.name, &call.arguments);
    // The image this call's result returned, if it returned one.
    let own_image = seen
        .images
        .iter()
        .rev()
        .find_map(|(_, i)| i.as_ref().ok().cloned());
    let (image, prompt, vlm) = match joined {
        Join::Joined(j) => {
            let j = *j;
            if let Some(p) = &j.image_problem {
                eprintln!("cleartrace proxy mcp: warning: step {step}: the request's image is not attached: {p}");
            }
            let image = j.image.or(own_image).unwrap_or_else(|| {
                absent.push(AbsentPart::Image);
                Image::absent()
            });
            let x = j.exchange;
            if x.messages.is_empty() {
                absent.push(AbsentPart::Prompt);
            }
            if action.reason.is_empty() {
                if let Ok(p) = cleartrace_schemas::reply::parse_reply(x.raw_reply.as_deref(), &[]) {
                    action.reason = p.reason;
                }
            }
            let prompt = Prompt::new(step, EXTERNAL_TEMPLATE, x.messages);
            // What this request took at the proxy; the upstream's own
            // measure when the proxy's log does not say.
            let latency_s = j.served.latency_s.or(x.latency_s);
            if latency_s.is_none() {
                action.warnings.push(ParseWarning {
                    code: "latency_not_measured".into(),
                    message: "the cache entry holds no latency (written by an earlier version): latency_s is a placeholder".into(),
                });
            }
            let vlm = VlmExchange {
                step,
                source: ResponseSource::External,
                request: x.request.unwrap_or_default(),
                raw_reply: x.raw_reply,
                reasoning: x.reasoning,
                tool_calls: x.tool_calls,
                latency_s: latency_s.unwrap_or(0.0),
                usage: x.usage,
                cache_key: x.key,
                cache: j.served.cache.unwrap_or(CacheStatus::Bypass),
                http_status: Some(200),
                transport_error: None,
                attempts: 1,
                finish_reason: x.finish_reason,
            };
            (image, prompt, vlm)
        }
        other => {
            if let Join::Ambiguous { keys, reason } = &other {
                action.warnings.push(ParseWarning {
                    code: "ambiguous_vlm_join".into(),
                    message: format!(
                        "{} exchanges fit this call, none is joined: {reason}; candidates: {}",
                        keys.len(),
                        keys.join(", ")
                    ),
                });
            }
            absent.extend([AbsentPart::Prompt, AbsentPart::Vlm]);
            let image = own_image.unwrap_or_else(|| {
                absent.push(AbsentPart::Image);
                Image::absent()
            });
            let vlm = VlmExchange {
                step,
                source: ResponseSource::Mcp,
                request: VlmRequest::default(),
                raw_reply: None,
                reasoning: None,
                tool_calls: Vec::new(),
                latency_s: 0.0,
                usage: None,
                cache_key: String::new(),
                cache: CacheStatus::Bypass,
                http_status: None,
                transport_error: None,
                attempts: 0,
                finish_reason: None,
            };
            (image, Prompt::new(step, "none", Vec::new()), vlm)
        }
    };
    // The poses the step started from: the last a tool returned before it,
    // or (for the call that returned the first) its own. A tool outside the
    // skills that returns poses (`observe`) observed them in this step: they
    // are its observation, not the older ones, so that the step before it
    // is followed by what the world looked like after it.
    let observes = cleartrace_schemas::ActionKind::from_name(&call.name).is_none();
    let objects = match (&seen.objects, observes) {
        (Some(own), true) => Some(own.clone()),
        _ => before.or_else(|| seen.objects.clone()),
    };
    if objects.is_none() {
        absent.push(AbsentPart::ObjectPoses);
    }
    if seen.target_lift_m.is_none() {
        absent.push(AbsentPart::TargetLift);
    }
    StepRecord {
        observation: Observation {
            step,
            t_ns,
            objects: objects.unwrap_or_default(),
            camera: CameraInfo::absent(),
            image: image.reference(topics::CAMERA_RGB),
            depth: None,
            absent: sorted(absent),
        },
        image,
        depth: None,
        prompt,
        vlm,
        action,
        trajectory: Trajectory {
            step,
            control_rate_hz: 0.0,
            samples: Vec::new(),
            final_digest: Digest::default(),
        },
        outcome: StepOutcome {
            step,
            feedback,
            t_end_ns,
            target_lift_m: seen.target_lift_m.unwrap_or(0.0),
            knocked_out: seen.knocked_out.clone(),
            knocked_out_t_ns: Vec::new(),
            objects_after: seen
                .objects
                .map(|o| {
                    o.into_iter()
                        .map(|d| cleartrace_schemas::ObjectPose {
                            name: d.name,
                            world_from_object: d.world_from_object,
                        })
                        .collect()
                })
                .unwrap_or_default(),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episodes_are_numbered_beside_the_first_file() {
        let base = Path::new("runs/robot.mcap");
        assert_eq!(episode_path(base, 0), Path::new("runs/robot.mcap"));
        assert_eq!(episode_path(base, 1), Path::new("runs/robot-0001.mcap"));
        assert_eq!(episode_path(base, 12), Path::new("runs/robot-0012.mcap"));
    }

    #[test]
    fn a_step_without_a_join_is_consistent_and_lists_its_absent_parts() {
        let call = Pending {
            name: "push".into(),
            arguments: serde_json::json!({"side": "left", "dist_m": 0.05}),
            t_unix_ns: 10,
        };
        let fb = call::no_result("push", "test");
        let s = build_step(StepParts {
            step: 3,
            call: &call,
            feedback: fb,
            joined: Join::None,
            seen: Seen::default(),
            before: None,
            t_ns: 5,
            t_end_ns: 9,
        });
        assert_eq!(
            s.problems(cleartrace_schemas::NUM_JOINTS),
            Vec::<String>::new()
        );
        assert_eq!(
            s.observation.absent,
            [
                AbsentPart::ObjectPoses,
                AbsentPart::Camera,
                AbsentPart::Image,
                AbsentPart::Prompt,
                AbsentPart::Vlm,
                AbsentPart::Trajectory,
                AbsentPart::TargetLift
            ]
        );
        assert_eq!((s.observation.t_ns, s.outcome.t_end_ns), (5, 9));
    }
}
