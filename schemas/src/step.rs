use std::collections::BTreeMap;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::action::{Action, ActionKind};
use crate::hash::{sha256_hex, Digest};
use crate::{non_finite_in, CheckFinite};

/// A rigid transform: translation in metres and a unit quaternion (x, y, z, w).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Pose3 {
    pub translation_m: [f64; 3],
    pub rotation_xyzw: [f64; 4],
}

impl Pose3 {
    pub const IDENTITY: Pose3 = Pose3 {
        translation_m: [0.0; 3],
        rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
    };

    pub fn from_translation(x: f64, y: f64, z: f64) -> Pose3 {
        Pose3 {
            translation_m: [x, y, z],
            rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
        }
    }
}

impl CheckFinite for Pose3 {
    fn first_non_finite(&self) -> Option<String> {
        non_finite_in(&self.translation_m, "translation_m")
            .or_else(|| non_finite_in(&self.rotation_xyzw, "rotation_xyzw"))
    }
}

/// Whether a detected object is the grasp target.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ObjectRole {
    Target,
    Obstacle,
}

/// One detected object with its 6D pose in the world frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct DetectedObject {
    pub name: String,
    /// YCB model id.
    pub object_id: String,
    pub role: ObjectRole,
    pub world_from_object: Pose3,
    /// Axis-aligned size of the object in its own frame, if known (drawn in `/scene`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub size_m: Option<[f64; 3]>,
}

/// Pinhole intrinsics and the camera's pose (optical frame: +z forward, +x right, +y down).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct CameraInfo {
    pub frame_id: String,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub world_from_camera: Pose3,
}

/// Encoding of an image's bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ImageFormat {
    /// PNG, RGB8 or RGBA8.
    Png,
    /// JPEG.
    Jpeg,
    /// Depth in metres, little-endian f32, row-major (`foxglove.RawImage` `32FC1`).
    #[serde(rename = "32fc1")]
    Depth32F,
}

impl ImageFormat {
    pub fn media_type(self) -> &'static str {
        match self {
            ImageFormat::Png => "image/png",
            ImageFormat::Jpeg => "image/jpeg",
            ImageFormat::Depth32F => "application/octet-stream",
        }
    }
}

/// A reference, by content hash, to an image published on an image topic.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct ImageRef {
    /// SHA-256 of the image bytes as published (the PNG file, or the raw depth buffer).
    pub sha256: String,
    pub format: ImageFormat,
    pub width: u32,
    pub height: u32,
    /// Topic the bytes are published on, for example `/camera/rgb`.
    pub topic: String,
}

/// Image bytes with their reference.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    pub format: ImageFormat,
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl Image {
    /// The reference that an observation stores for these bytes.
    pub fn reference(&self, topic: &str) -> ImageRef {
        ImageRef {
            sha256: sha256_hex(&self.data),
            format: self.format,
            width: self.width,
            height: self.height,
            topic: topic.to_string(),
        }
    }
}

/// A part of a recording that its recorder could not see, for example at
/// the MCP boundary (docs/FORMAT.md, "Absent parts"). An absent part is
/// listed here and holds an empty placeholder; it is never a measured zero.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum AbsentPart {
    /// The scene the episode started from (header only): it cannot be simulated.
    Scene,
    /// `objects` is empty because no poses were observed.
    ObjectPoses,
    /// `camera` is a placeholder (zero size and intrinsics).
    Camera,
    /// No image: `image` references zero bytes and `/camera/rgb` has no message for the step.
    Image,
    /// `prompt.messages` is empty: no prompt was seen.
    Prompt,
    /// No VLM exchange: `vlm` holds only the call as the client sent it.
    Vlm,
    /// `trajectory.samples` is empty: no control-rate data was seen.
    Trajectory,
    /// `outcome.target_lift_m` (and the episode's lift and hold figures) were not measured.
    TargetLift,
    /// No rule tells whether the episode succeeded: the episode outcome's
    /// `success` is null (header only; unknown, never a failure).
    EpisodeSuccess,
}

impl AbsentPart {
    pub fn as_str(self) -> &'static str {
        match self {
            AbsentPart::Scene => "scene",
            AbsentPart::ObjectPoses => "object_poses",
            AbsentPart::Camera => "camera",
            AbsentPart::Image => "image",
            AbsentPart::Prompt => "prompt",
            AbsentPart::Vlm => "vlm",
            AbsentPart::Trajectory => "trajectory",
            AbsentPart::TargetLift => "target_lift",
            AbsentPart::EpisodeSuccess => "episode_success",
        }
    }
}

/// What the planner observed at the start of a step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Observation {
    pub step: u32,
    /// Episode time at the start of the step.
    pub t_ns: u64,
    pub objects: Vec<DetectedObject>,
    pub camera: CameraInfo,
    pub image: ImageRef,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth: Option<ImageRef>,
    /// Parts of this step that were not observed (sorted; empty for simulated steps).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub absent: Vec<AbsentPart>,
}

impl Observation {
    /// Whether `part` of this step was not observed.
    pub fn is_absent(&self, part: AbsentPart) -> bool {
        self.absent.contains(&part)
    }
}

impl CameraInfo {
    /// The camera of a step whose camera was not observed.
    pub fn absent() -> CameraInfo {
        CameraInfo {
            frame_id: "camera".into(),
            width: 0,
            height: 0,
            fx: 0.0,
            fy: 0.0,
            cx: 0.0,
            cy: 0.0,
            world_from_camera: Pose3::IDENTITY,
        }
    }
}

impl Image {
    /// The zero-byte image of a step whose image was not observed.
    pub fn absent() -> Image {
        Image {
            format: ImageFormat::Png,
            width: 0,
            height: 0,
            data: Vec::new(),
        }
    }
}

impl CheckFinite for Observation {
    fn first_non_finite(&self) -> Option<String> {
        for o in &self.objects {
            if let Some(p) = o.world_from_object.first_non_finite() {
                return Some(format!("objects[{}].world_from_object.{p}", o.name));
            }
        }
        let c = &self.camera;
        non_finite_in(&[c.fx, c.fy, c.cx, c.cy], "camera.intrinsics").or_else(|| {
            c.world_from_camera
                .first_non_finite()
                .map(|p| format!("camera.world_from_camera.{p}"))
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ChatRole {
    System,
    User,
    Assistant,
    /// A tool result sent back to the model (OpenAI `role: "tool"`).
    Tool,
}

/// One part of a chat message. Images are stored by reference: the bytes sent
/// as a `data:image/png;base64,...` URL are the ones on the image's topic.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ContentPart {
    Text {
        text: String,
    },
    ImageUrl {
        image_sha256: String,
        media_type: String,
    },
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct ChatMessage {
    pub role: ChatRole,
    pub content: Vec<ContentPart>,
    /// Other fields of an OpenAI message as sent (`name`, `tool_calls`,
    /// `tool_call_id`); empty for the engine's own prompts.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    #[schemars(with = "BTreeMap<String, serde_json::Value>")]
    pub extra: BTreeMap<String, serde_json::Value>,
}

impl ChatMessage {
    /// A message of text and image parts with no other fields.
    pub fn new(role: ChatRole, content: Vec<ContentPart>) -> ChatMessage {
        ChatMessage {
            role,
            content,
            extra: BTreeMap::new(),
        }
    }
}

/// The prompt exactly as sent.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct Prompt {
    pub step: u32,
    /// Version of the template that produced the messages, for example `adaclear-v1`.
    pub template_version: String,
    pub messages: Vec<ChatMessage>,
    /// SHA-256 of the compact JSON of `messages` (see docs/FORMAT.md).
    pub sha256: String,
}

impl Prompt {
    /// Builds a prompt and computes its hash.
    pub fn new(
        step: u32,
        template_version: impl Into<String>,
        messages: Vec<ChatMessage>,
    ) -> Prompt {
        let sha256 = Prompt::hash_messages(&messages);
        Prompt {
            step,
            template_version: template_version.into(),
            messages,
            sha256,
        }
    }

    /// SHA-256 of `serde_json::to_vec(messages)`: keys in declaration order, no
    /// white space, non-ASCII characters unescaped.
    pub fn hash_messages(messages: &[ChatMessage]) -> String {
        // Serialising plain strings and enums cannot fail.
        let bytes = serde_json::to_vec(messages).unwrap_or_default();
        sha256_hex(&bytes)
    }
}

/// Where a step's reply came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ResponseSource {
    /// A live request to a VLM endpoint.
    Live,
    /// A cached VLM reply.
    Cache,
    /// A built-in planner: the heuristic or the lookahead planner.
    Heuristic,
    /// A fixed script of replies.
    Scripted,
    /// Recorded by another tool (ingest).
    External,
    /// The MCP client that called the tool.
    Mcp,
    /// No planner was consulted (the `no-vlm` ablation).
    None,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum CacheStatus {
    Hit,
    Miss,
    /// The source does not use the cache.
    Bypass,
}

/// Request parameters, without secrets: API keys never enter a recording.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
pub struct VlmRequest {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub endpoint: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temperature: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_tokens: Option<u32>,
    /// `json_object`, `json_schema`, or absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub response_format: Option<String>,
    /// Every other request parameter that can change the reply, as sent
    /// (`top_p`, `stop`, `tools`, a `json_schema` response format, ...).
    /// Empty for the engine's own requests. Part of the cache key.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    #[schemars(with = "BTreeMap<String, serde_json::Value>")]
    pub extra: BTreeMap<String, serde_json::Value>,
}

/// A tool call in a reply (OpenAI `message.tool_calls[]`): the function
/// name and its arguments as the JSON text the model wrote.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct ToolCall {
    pub name: String,
    pub arguments: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
pub struct TokenUsage {
    pub prompt_tokens: u32,
    pub completion_tokens: u32,
    pub total_tokens: u32,
}

/// One exchange with the planner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct VlmExchange {
    pub step: u32,
    pub source: ResponseSource,
    pub request: VlmRequest,
    /// The reply text exactly as received; absent when no reply arrived.
    pub raw_reply: Option<String>,
    /// Reasoning the server returned beside the answer
    /// (`reasoning_content`, `reasoning`); never parsed as the action.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reasoning: Option<String>,
    /// Tool calls of the reply; a skill call stands for the action when the
    /// reply has no text.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tool_calls: Vec<ToolCall>,
    pub latency_s: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub usage: Option<TokenUsage>,
    /// Content key of the request (model, decoding parameters, messages, image bytes).
    pub cache_key: String,
    pub cache: CacheStatus,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub http_status: Option<u16>,
    /// Connection refused, timeout, malformed HTTP: what went wrong before a reply.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transport_error: Option<String>,
    /// Requests made, retries included.
    pub attempts: u32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub finish_reason: Option<String>,
}

/// Step-error and feedback codes. Parse errors come from the planner's reply;
/// skill errors from execution; `transport_error` from the VLM connection.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize, JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    // The reply.
    EmptyReply,
    InvalidJson,
    NotAnObject,
    MultipleObjects,
    UnknownAction,
    MissingArgument,
    WrongType,
    OutOfRange,
    UnknownObject,
    UnexpectedArgument,
    TooLarge,
    TransportError,
    // Execution.
    CollisionDetected,
    StuckDetected,
    TargetNotReached,
    GripperSlip,
    IkFailed,
    InvalidArgs,
    NoSuchObject,
    KnockedOut,
    PreconditionFailed,
    GraspFailed,
    HoldFailed,
}

impl ErrorCode {
    /// Whether the code describes the planner's reply rather than execution.
    pub fn is_parse_error(self) -> bool {
        use ErrorCode::*;
        matches!(
            self,
            EmptyReply
                | InvalidJson
                | NotAnObject
                | MultipleObjects
                | UnknownAction
                | MissingArgument
                | WrongType
                | OutOfRange
                | UnknownObject
                | UnexpectedArgument
                | TooLarge
                | TransportError
        )
    }

    pub fn as_str(self) -> &'static str {
        use ErrorCode::*;
        match self {
            EmptyReply => "empty_reply",
            InvalidJson => "invalid_json",
            NotAnObject => "not_an_object",
            MultipleObjects => "multiple_objects",
            UnknownAction => "unknown_action",
            MissingArgument => "missing_argument",
            WrongType => "wrong_type",
            OutOfRange => "out_of_range",
            UnknownObject => "unknown_object",
            UnexpectedArgument => "unexpected_argument",
            TooLarge => "too_large",
            TransportError => "transport_error",
            CollisionDetected => "collision_detected",
            StuckDetected => "stuck_detected",
            TargetNotReached => "target_not_reached",
            GripperSlip => "gripper_slip",
            IkFailed => "ik_failed",
            InvalidArgs => "invalid_args",
            NoSuchObject => "no_such_object",
            KnockedOut => "knocked_out",
            PreconditionFailed => "precondition_failed",
            GraspFailed => "grasp_failed",
            HoldFailed => "hold_failed",
        }
    }
}

/// A rejected reply: a step error with its code.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct StepError {
    pub code: ErrorCode,
    pub message: String,
}

/// Something tolerated in a reply (code fences, prose around the JSON, `pick` for `grasp`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct ParseWarning {
    pub code: String,
    pub message: String,
}

/// A tool call exactly as an MCP client made it (`tools/call` `name` and
/// `arguments`), kept with steps recorded at the MCP boundary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct McpCall {
    /// The tool name.
    pub name: String,
    /// The arguments exactly as sent (a JSON object, or null when none were given).
    pub arguments: serde_json::Value,
}

impl McpCall {
    /// A short human form: `reset({"scene":"mug"})`.
    pub fn display(&self) -> String {
        let args = match &self.arguments {
            serde_json::Value::Null => String::new(),
            serde_json::Value::Object(m) if m.is_empty() => String::new(),
            other => other.to_string(),
        };
        let mut s = format!("{}({args})", self.name);
        if s.len() > 80 {
            let mut cut = 77;
            while !s.is_char_boundary(cut) {
                cut -= 1;
            }
            s.truncate(cut);
            s.push_str("...");
        }
        s
    }
}

/// The parsed, validated action, or the reason there is none.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct StepAction {
    pub step: u32,
    /// The action to run; absent when the reply was rejected.
    pub action: Option<Action>,
    /// The planner's stated reason (empty if it gave none).
    pub reason: String,
    /// Why the reply was rejected; absent when `action` is present.
    pub error: Option<StepError>,
    #[serde(default)]
    pub warnings: Vec<ParseWarning>,
    /// The tool call as made, for steps recorded at the MCP boundary. When
    /// `action` and `error` are both absent, the tool is not an atomic skill
    /// (or its arguments are not a skill's) and this call is the whole action.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tool_call: Option<McpCall>,
}

impl StepAction {
    pub fn valid(step: u32, action: Action, reason: impl Into<String>) -> StepAction {
        StepAction {
            step,
            action: Some(action),
            reason: reason.into(),
            error: None,
            warnings: Vec::new(),
            tool_call: None,
        }
    }

    /// What the step did, as the episode index shows it: `push(left, 0.050)`,
    /// `reset({"scene":"b"})` for a tool outside the skills, `invalid` for a
    /// rejected reply.
    pub fn display(&self) -> String {
        match (&self.action, &self.error, &self.tool_call) {
            (Some(a), _, _) => a.display(),
            (None, None, Some(c)) => c.display(),
            _ => "invalid".into(),
        }
    }

    /// The tool call when it is the whole action (a tool outside the skills).
    pub fn external_call(&self) -> Option<&McpCall> {
        match (&self.action, &self.error) {
            (None, None) => self.tool_call.as_ref(),
            _ => None,
        }
    }

    pub fn invalid(step: u32, code: ErrorCode, message: impl Into<String>) -> StepAction {
        StepAction {
            step,
            action: None,
            reason: String::new(),
            error: Some(StepError {
                code,
                message: message.into(),
            }),
            warnings: Vec::new(),
            tool_call: None,
        }
    }

    /// The action name, or the name the reply tried to use.
    pub fn kind(&self) -> Option<ActionKind> {
        self.action.as_ref().map(Action::kind)
    }
}

/// One control-rate sample of a skill's execution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct TrajectorySample {
    /// Episode time of the sample.
    pub t_ns: u64,
    /// Joint positions in the order of `RobotDescription::joint_names` (19 values).
    pub q_rad: Vec<f64>,
    pub world_from_tcp: Pose3,
    pub world_from_target: Pose3,
    /// Hand links (palm, knuckles, phalanges) touching the target with more
    /// than the contact threshold at any physics step of the tick.
    pub finger_contacts: u32,
    /// Physics-state digest after this tick.
    pub digest: Digest,
    /// The 59-value GeoGrasp observation, when the grasp controller ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub geograsp: Option<Vec<f32>>,
    /// Robot links that touched an obstacle during this tick with more than
    /// the contact force threshold (format 1.1; empty when none did, and in
    /// 1.0 files).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub obstacle_contacts: Vec<LinkContact>,
    /// Every obstacle's pose, on the samples at 10 Hz of episode time
    /// (ticks that are a multiple of the control rate / 10; format 1.1).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub obstacle_poses: Vec<ObjectPose>,
}

/// A robot link in contact with an object during one control tick.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct LinkContact {
    /// The object's name, as in the observation.
    pub object: String,
    /// The robot link: `base`, `link1`..`link7`, `palm`, or a finger's
    /// `knuckle`, `proximal` or `distal` link (`index_distal`, `thumb_proximal`).
    pub link: String,
    /// The largest normal contact force of the tick's physics steps (N, 0.01 N resolution).
    pub force_n: f64,
}

/// An object's pose, by name.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ObjectPose {
    pub name: String,
    pub world_from_object: Pose3,
}

/// The longest run of consecutive samples with the target at least
/// `height_m` above `target_z0`, in seconds at `control_rate_hz`: the hold
/// time by its definition (docs/FORMAT.md), shared by the simulation's
/// success check and the analysis.
pub fn longest_hold_s(
    samples: &[TrajectorySample],
    target_z0: f64,
    height_m: f64,
    control_rate_hz: f64,
) -> f64 {
    let (mut run, mut best) = (0u32, 0u32);
    for s in samples {
        if s.world_from_target.translation_m[2] - target_z0 >= height_m {
            run += 1;
            best = best.max(run);
        } else {
            run = 0;
        }
    }
    f64::from(best) / control_rate_hz
}

/// The control-rate trajectory of one step's skill.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Trajectory {
    pub step: u32,
    pub control_rate_hz: f64,
    pub samples: Vec<TrajectorySample>,
    /// Digest after the last tick of the step (equal to the last sample's, or
    /// the state digest at the start of the step when nothing ran).
    pub final_digest: Digest,
}

impl CheckFinite for Trajectory {
    fn first_non_finite(&self) -> Option<String> {
        if !self.control_rate_hz.is_finite() {
            return Some("control_rate_hz".into());
        }
        for (i, s) in self.samples.iter().enumerate() {
            let found = non_finite_in(&s.q_rad, "q_rad")
                .or_else(|| {
                    s.world_from_tcp
                        .first_non_finite()
                        .map(|p| format!("world_from_tcp.{p}"))
                })
                .or_else(|| {
                    s.world_from_target
                        .first_non_finite()
                        .map(|p| format!("world_from_target.{p}"))
                })
                .or_else(|| {
                    s.obstacle_poses.iter().enumerate().find_map(|(j, o)| {
                        o.world_from_object
                            .first_non_finite()
                            .map(|p| format!("obstacle_poses[{j}].world_from_object.{p}"))
                    })
                })
                .or_else(|| {
                    s.obstacle_contacts
                        .iter()
                        .position(|c| !c.force_n.is_finite())
                        .map(|j| format!("obstacle_contacts[{j}].force_n"))
                })
                .or_else(|| {
                    s.geograsp.as_ref().and_then(|g| {
                        g.iter()
                            .position(|v| !v.is_finite())
                            .map(|j| format!("geograsp[{j}]"))
                    })
                });
            if let Some(p) = found {
                return Some(format!("samples[{i}].{p}"));
            }
        }
        None
    }
}

/// The structured feedback the planner sees next step, as in the paper:
/// `{"action": "push", "success": false, "error": "stuck_detected", "message": "stuck detected"}`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct Feedback {
    pub action: String,
    pub success: bool,
    /// The feedback code, canonical: the server's own code mapped when it
    /// is one of these or the paper's name for one.
    pub error: Option<ErrorCode>,
    pub message: String,
    /// The error code exactly as a server at a boundary wrote it (steps
    /// recorded by `proxy mcp`), whether or not `error` could name it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub code: Option<String>,
}

/// How a step ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct StepOutcome {
    pub step: u32,
    pub feedback: Feedback,
    /// Episode time at the end of the step.
    pub t_end_ns: u64,
    /// Height of the target above its initial height at the end of the step.
    pub target_lift_m: f64,
    /// Objects whose centre left the workspace during this step.
    #[serde(default)]
    pub knocked_out: Vec<String>,
    /// Episode time at which each object of `knocked_out` was first seen
    /// outside the workspace, in the same order (format 1.1).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub knocked_out_t_ns: Vec<u64>,
    /// Every object's pose at the end of the step: after the last step this
    /// is the episode's final observation of the poses (format 1.1; empty
    /// in 1.0 files and when the poses were not observed).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub objects_after: Vec<ObjectPose>,
}

/// The six parts of one planning step, and the image bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    pub observation: Observation,
    pub image: Image,
    pub depth: Option<Image>,
    pub prompt: Prompt,
    pub vlm: VlmExchange,
    pub action: StepAction,
    pub trajectory: Trajectory,
    pub outcome: StepOutcome,
}

impl StepRecord {
    pub fn step(&self) -> u32 {
        self.observation.step
    }

    /// Checks that the parts agree with each other: one step index, image
    /// hashes that match the bytes, a prompt hash that matches the messages,
    /// an action or an error (not both), 19-joint samples in time order,
    /// finite numbers. Returns every problem found.
    pub fn problems(&self, num_joints: usize) -> Vec<String> {
        let mut out = Vec::new();
        let step = self.observation.step;
        for (part, s) in [
            ("prompt", self.prompt.step),
            ("vlm", self.vlm.step),
            ("action", self.action.step),
            ("trajectory", self.trajectory.step),
            ("outcome", self.outcome.step),
        ] {
            if s != step {
                out.push(format!(
                    "{part} is numbered step {s} but the observation is step {step}"
                ));
            }
        }
        if self.image.reference(&self.observation.image.topic) != self.observation.image {
            out.push(
                "observation.image does not match the image bytes (hash, format or size)".into(),
            );
        }
        match (&self.depth, &self.observation.depth) {
            (Some(d), Some(r)) if d.reference(&r.topic) != *r => {
                out.push("observation.depth does not match the depth bytes".into())
            }
            (Some(_), None) => out.push("depth bytes given but observation.depth is absent".into()),
            (None, Some(_)) => {
                out.push("observation.depth is set but no depth bytes were given".into())
            }
            _ => {}
        }
        if Prompt::hash_messages(&self.prompt.messages) != self.prompt.sha256 {
            out.push("prompt.sha256 does not match the prompt messages".into());
        }
        match (
            &self.action.action,
            &self.action.error,
            &self.action.tool_call,
        ) {
            (Some(_), Some(_), _) => out.push("action has both an action and an error".into()),
            (None, None, None) => {
                out.push("action has neither an action nor an error nor a tool call".into())
            }
            _ => {}
        }
        let absent = &self.observation.absent;
        if absent.windows(2).any(|w| w[0] >= w[1]) {
            out.push("observation.absent is not sorted without repeats".into());
        }
        if absent.contains(&AbsentPart::Scene) {
            out.push("observation.absent lists scene, which only the header may list".into());
        }
        if absent.contains(&AbsentPart::Image) && !self.image.data.is_empty() {
            out.push("observation.absent lists image but the step has image bytes".into());
        }
        if absent.contains(&AbsentPart::ObjectPoses) && !self.observation.objects.is_empty() {
            out.push("observation.absent lists object_poses but objects are given".into());
        }
        if absent.contains(&AbsentPart::Trajectory) && !self.trajectory.samples.is_empty() {
            out.push("observation.absent lists trajectory but samples are given".into());
        }
        if let Some(a) = &self.action.action {
            if let Err(e) = a.check_bounds() {
                out.push(format!("action out of bounds: {e}"));
            }
        }
        if self.trajectory.control_rate_hz.is_sign_negative() {
            out.push(format!(
                "trajectory.control_rate_hz is {}, it must not be negative",
                self.trajectory.control_rate_hz
            ));
        }
        let mut last_t = self.observation.t_ns;
        for (i, s) in self.trajectory.samples.iter().enumerate() {
            if s.q_rad.len() != num_joints {
                out.push(format!(
                    "trajectory sample {i} has {} joint values, expected {num_joints}",
                    s.q_rad.len()
                ));
                break;
            }
            if s.t_ns < last_t {
                out.push(format!(
                    "trajectory sample {i} at {} ns goes back in time",
                    s.t_ns
                ));
                break;
            }
            last_t = s.t_ns;
        }
        if let Some(last) = self.trajectory.samples.last() {
            if last.digest != self.trajectory.final_digest {
                out.push("trajectory.final_digest differs from the last sample's digest".into());
            }
        }
        if self.outcome.t_end_ns < last_t {
            out.push("outcome.t_end_ns is before the last trajectory sample".into());
        }
        let (ko, ko_t) = (&self.outcome.knocked_out, &self.outcome.knocked_out_t_ns);
        if !ko_t.is_empty() && ko_t.len() != ko.len() {
            out.push(format!(
                "outcome.knocked_out_t_ns has {} times for {} knocked-out objects",
                ko_t.len(),
                ko.len()
            ));
        }
        if !self.outcome.target_lift_m.is_finite() || !self.vlm.latency_s.is_finite() {
            out.push("outcome.target_lift_m or vlm.latency_s is not finite".into());
        }
        if let Some(p) = self.observation.first_non_finite() {
            out.push(format!("observation.{p} is not finite"));
        }
        if let Some(p) = self.trajectory.first_non_finite() {
            out.push(format!("trajectory.{p} is not finite"));
        }
        for (i, o) in self.outcome.objects_after.iter().enumerate() {
            if let Some(p) = o.world_from_object.first_non_finite() {
                out.push(format!(
                    "outcome.objects_after[{i}].world_from_object.{p} is not finite"
                ));
            }
        }
        out
    }
}
