//! JSON Schemas generated from the types, one per MCAP schema name and one
//! per ingest line. The committed copies live in `schemas/json/`; a test
//! fails when they drift from the types.

use schemars::{JsonSchema, Schema, SchemaGenerator};

use crate::{
    foxglove, ingest, EpisodeHeader, EpisodeIndex, EpisodeOutcome, Observation, Prompt, StepAction,
    StepOutcome, Trajectory, VlmExchange,
};

fn generate<T: JsonSchema>(title: &str) -> Schema {
    let mut schema = SchemaGenerator::default().into_root_schema_for::<T>();
    schema.insert("title".into(), title.into());
    schema
}

/// `(schema name, schema)` for every message schema and the ingest line, sorted by name.
pub fn all() -> Vec<(&'static str, Schema)> {
    let mut out = vec![
        (
            "cleartrace.EpisodeHeader",
            generate::<EpisodeHeader>("cleartrace.EpisodeHeader"),
        ),
        (
            "cleartrace.EpisodeIndex",
            generate::<EpisodeIndex>("cleartrace.EpisodeIndex"),
        ),
        (
            "cleartrace.EpisodeOutcome",
            generate::<EpisodeOutcome>("cleartrace.EpisodeOutcome"),
        ),
        (
            "cleartrace.IngestLine",
            generate::<ingest::IngestLine>("cleartrace.IngestLine"),
        ),
        (
            "cleartrace.Observation",
            generate::<Observation>("cleartrace.Observation"),
        ),
        ("cleartrace.Prompt", generate::<Prompt>("cleartrace.Prompt")),
        (
            "cleartrace.StepAction",
            generate::<StepAction>("cleartrace.StepAction"),
        ),
        (
            "cleartrace.StepOutcome",
            generate::<StepOutcome>("cleartrace.StepOutcome"),
        ),
        (
            "cleartrace.Trajectory",
            generate::<Trajectory>("cleartrace.Trajectory"),
        ),
        (
            "cleartrace.VlmExchange",
            generate::<VlmExchange>("cleartrace.VlmExchange"),
        ),
        (
            "foxglove.CompressedImage",
            generate::<foxglove::CompressedImage>("foxglove.CompressedImage"),
        ),
        (
            "foxglove.FrameTransforms",
            generate::<foxglove::FrameTransforms>("foxglove.FrameTransforms"),
        ),
        ("foxglove.Log", generate::<foxglove::Log>("foxglove.Log")),
        (
            "foxglove.RawImage",
            generate::<foxglove::RawImage>("foxglove.RawImage"),
        ),
        (
            "foxglove.SceneUpdate",
            generate::<foxglove::SceneUpdate>("foxglove.SceneUpdate"),
        ),
    ];
    out.sort_by_key(|(name, _)| *name);
    out
}

/// The schema text embedded in MCAP files for `name` (pretty JSON, trailing newline).
pub fn text(name: &str) -> Option<String> {
    all()
        .into_iter()
        .find(|(n, _)| *n == name)
        .map(|(_, s)| render(&s))
}

/// Pretty JSON with a trailing newline, as committed.
pub fn render(schema: &Schema) -> String {
    let mut s = serde_json::to_string_pretty(schema).unwrap_or_default();
    s.push('\n');
    s
}
