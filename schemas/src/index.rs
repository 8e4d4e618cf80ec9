use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::episode::{EpisodeHeader, EpisodeOutcome};
use crate::step::ErrorCode;

/// One line of the episode index: what `inspect` prints per step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct StepSummary {
    pub step: u32,
    /// `push(left, 0.050)`, or `invalid` when the reply was rejected.
    pub action: String,
    pub success: bool,
    pub error: Option<ErrorCode>,
    pub t_end_ns: u64,
}

/// A compact copy of an episode, written as the MCAP metadata record
/// `cleartrace.index` when the episode is finished. Readers that only need
/// the overview (`inspect`) seek to it through the summary's metadata index
/// instead of reading every message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct EpisodeIndex {
    pub header: EpisodeHeader,
    pub steps: Vec<StepSummary>,
    pub outcome: Option<EpisodeOutcome>,
}
