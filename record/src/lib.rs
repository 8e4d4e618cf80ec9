//! MCAP recording and reading of cleartrace episodes.
//!
//! ```no_run
//! use cleartrace_record::{read_episode, RecordOptions};
//! # fn demo(header: cleartrace_schemas::EpisodeHeader, steps: Vec<cleartrace_schemas::StepRecord>,
//! #         outcome: cleartrace_schemas::EpisodeOutcome) -> Result<(), cleartrace_record::RecordError> {
//! let mut recorder = RecordOptions::default().create("episode.mcap", &header)?;
//! for step in &steps {
//!     recorder.write_step(step)?; // closes the chunk: a crash loses at most the next step
//! }
//! let summary = recorder.finish(&outcome)?;
//! println!("{} steps, {} bytes", summary.steps, summary.bytes);
//!
//! let episode = read_episode("episode.mcap")?;
//! assert_eq!(episode.steps.len(), steps.len());
//! # Ok(()) }
//! ```

mod error;
mod foxglove_view;
mod ingest;
pub mod parallel;
mod read;
mod recover;
pub mod rewrite;
pub mod synth;
mod validate;
mod write;

pub use error::{RecordError, Result};
pub use ingest::{ingest_jsonl, IngestOptions};
pub use read::{
    read_episode, read_episode_with, read_index, Episode, IndexRead, ReadOptions, ReadReport,
};
pub use recover::{recover, RecoverReport};
pub use synth::encode_png_rgb;
pub use validate::{validate_file, ValidationReport};
pub use write::{RecordOptions, RecordSummary, Recorder};
