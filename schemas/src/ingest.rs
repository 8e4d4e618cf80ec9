//! The JSON Lines episode format accepted by `cleartrace record ingest`
//! (docs/FORMAT.md, "JSON Lines ingest"). One header line, one line per
//! planning step, one outcome line. It is the recorded data model with the
//! fields that cleartrace can derive left out: image references and hashes
//! and prompt hashes are computed during ingest.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::episode::{EpisodeHeader, EpisodeOutcome};
use crate::step::{
    CameraInfo, ChatMessage, DetectedObject, Feedback, ImageFormat, ParseWarning, StepError,
    TrajectorySample, VlmExchange,
};
use crate::Action;

/// Image bytes, either a file below `--images` or inline base64.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct IngestImage {
    pub format: ImageFormat,
    /// Path relative to the `--images` directory.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub path: Option<String>,
    /// Standard base64 of the bytes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base64: Option<String>,
    /// Required for raw depth buffers; read from the PNG header otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub width: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub height: Option<u32>,
}

/// The planner exchange of an ingested step (`step` is filled in).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct IngestPrompt {
    pub template_version: String,
    pub messages: Vec<ChatMessage>,
}

/// One planning step of an external log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct IngestStep {
    pub step: u32,
    pub t_ns: u64,
    pub t_end_ns: u64,
    /// The camera frame; left out by a robot or tool that has none, and
    /// then recorded as absent (`observation.absent` lists `image`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image: Option<IngestImage>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth: Option<IngestImage>,
    /// The camera's intrinsics and pose; left out, recorded as absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<CameraInfo>,
    /// The detected objects; left out when no poses were observed, recorded
    /// as absent (an empty list says that none were detected).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub objects: Option<Vec<DetectedObject>>,
    pub prompt: IngestPrompt,
    /// The planner exchange; its `step` must equal the line's.
    pub vlm: VlmExchange,
    #[serde(default)]
    pub action: Option<Action>,
    #[serde(default)]
    pub reason: String,
    #[serde(default)]
    pub error: Option<StepError>,
    #[serde(default)]
    pub warnings: Vec<ParseWarning>,
    pub control_rate_hz: f64,
    pub samples: Vec<TrajectorySample>,
    pub feedback: Feedback,
    pub target_lift_m: f64,
    #[serde(default)]
    pub knocked_out: Vec<String>,
    /// Every object's pose at the end of the step, if measured (format 1.1).
    #[serde(default)]
    pub objects_after: Vec<crate::ObjectPose>,
}

/// One line of an ingest file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum IngestLine {
    Header(Box<EpisodeHeader>),
    Step(Box<IngestStep>),
    Outcome(Box<EpisodeOutcome>),
}
