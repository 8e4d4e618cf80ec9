//! Topic, schema and record names of the episode layout (docs/FORMAT.md).

pub const EPISODE: &str = "/cleartrace/episode";
pub const OBSERVATION: &str = "/cleartrace/step/observation";
pub const PROMPT: &str = "/cleartrace/step/prompt";
pub const VLM: &str = "/cleartrace/step/vlm";
pub const ACTION: &str = "/cleartrace/step/action";
pub const TRAJECTORY: &str = "/cleartrace/step/trajectory";
pub const OUTCOME: &str = "/cleartrace/step/outcome";
pub const EPISODE_OUTCOME: &str = "/cleartrace/episode/outcome";
pub const CAMERA_RGB: &str = "/camera/rgb";
pub const CAMERA_DEPTH: &str = "/camera/depth";
pub const TF: &str = "/tf";
pub const SCENE: &str = "/scene";
pub const LOG: &str = "/log";

/// MCAP profile written in the header.
pub const PROFILE: &str = "cleartrace";
/// Name of the metadata record holding the [`crate::EpisodeIndex`].
pub const INDEX_METADATA: &str = "cleartrace.index";
/// Name of the scene attachment.
pub const SCENE_ATTACHMENT: &str = "scene.json";

/// Every topic with its schema name, in the order a step writes them.
pub const TOPIC_SCHEMAS: [(&str, &str); 13] = [
    (EPISODE, "cleartrace.EpisodeHeader"),
    (OBSERVATION, "cleartrace.Observation"),
    (CAMERA_RGB, "foxglove.CompressedImage"),
    (CAMERA_DEPTH, "foxglove.RawImage"),
    (TF, "foxglove.FrameTransforms"),
    (SCENE, "foxglove.SceneUpdate"),
    (PROMPT, "cleartrace.Prompt"),
    (VLM, "cleartrace.VlmExchange"),
    (ACTION, "cleartrace.StepAction"),
    (LOG, "foxglove.Log"),
    (TRAJECTORY, "cleartrace.Trajectory"),
    (OUTCOME, "cleartrace.StepOutcome"),
    (EPISODE_OUTCOME, "cleartrace.EpisodeOutcome"),
];

/// The schema name expected on `topic`.
pub fn schema_for_topic(topic: &str) -> Option<&'static str> {
    TOPIC_SCHEMAS
        .iter()
        .find(|(t, _)| *t == topic)
        .map(|(_, s)| *s)
}

/// The six topics every planning step must have.
pub const REQUIRED_STEP_TOPICS: [&str; 7] = [
    OBSERVATION,
    CAMERA_RGB,
    PROMPT,
    VLM,
    ACTION,
    TRAJECTORY,
    OUTCOME,
];
