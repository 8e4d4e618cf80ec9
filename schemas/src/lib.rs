//! The cleartrace episode data model.
//!
//! One episode is one MCAP file. It holds an [`EpisodeHeader`], one
//! [`StepRecord`] per planning step (six parts: observation + image, prompt,
//! VLM exchange, action, trajectory, outcome) and one [`EpisodeOutcome`].
//! This crate holds the serde types, the topic names, the format version,
//! the JSON Schemas generated from the types and the grammar of a planner's
//! reply ([`reply`]). It does no I/O.
//!
//! ```
//! use cleartrace_schemas::{Action, Side, StepAction};
//!
//! let action = StepAction::valid(0, Action::Push { side: Side::Left, dist_m: 0.05 }, "clear the mug");
//! let json = serde_json::to_string(&action).unwrap();
//! assert!(json.contains(r#""action":"push""#));
//! let back: StepAction = serde_json::from_str(&json).unwrap();
//! assert_eq!(back, action);
//! ```

mod action;
mod episode;
pub mod fields;
pub mod foxglove;
mod hash;
mod index;
pub mod ingest;
mod names;
pub mod reply;
mod robot;
mod scene;
pub mod schema;
mod shard;
mod stats;
mod step;
pub mod topics;
pub mod trajectory_pb;
mod version;

pub use action::{Action, ActionKind, BoundsError, Side, DIST_M_MAX, HEIGHT_M_MAX};
pub use episode::{
    EpisodeHeader, EpisodeOutcome, Lineage, Method, PlannerConfig, PlannerKind, RootCause,
    SoftwareInfo, Source, Termination,
};
pub use hash::{sha256_hex, Digest};
pub use index::{EpisodeIndex, StepSummary};
pub use names::{check_file_name, FileNameError, FILE_NAME_MAX_BYTES};
pub use robot::{RobotDescription, ARM_JOINTS, HAND_JOINTS, NUM_JOINTS};
pub use scene::{
    GeometryPart, ObjectGeometry, PlanarPose, SceneConfig, SceneObject, GEOMETRY_MAX_HULL_POINTS,
    GEOMETRY_MAX_PARTS,
};
pub use shard::Shard;
pub use stats::wilson;
pub use step::{
    longest_hold_s, AbsentPart, CacheStatus, CameraInfo, ChatMessage, ChatRole, ContentPart,
    DetectedObject, ErrorCode, Feedback, Image, ImageFormat, ImageRef, LinkContact, McpCall,
    ObjectPose, ObjectRole, Observation, ParseWarning, Pose3, Prompt, ResponseSource, StepAction,
    StepError, StepOutcome, StepRecord, TokenUsage, ToolCall, Trajectory, TrajectorySample,
    VlmExchange, VlmRequest,
};
pub use version::{FormatVersion, VersionError, FORMAT_VERSION, SIMULATION_CHANGED};

/// Checks that a value holds only finite numbers. JSON cannot carry NaN or
/// infinity (serde_json writes them as `null`, which no reader accepts), so
/// the recorder refuses them before anything is written.
pub trait CheckFinite {
    /// Returns the dotted path of the first non-finite number.
    fn first_non_finite(&self) -> Option<String>;
}

pub(crate) fn non_finite_in(values: &[f64], name: &str) -> Option<String> {
    values
        .iter()
        .position(|v| !v.is_finite())
        .map(|i| format!("{name}[{i}]"))
}
