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

mod background;
pub mod durable;
mod error;
mod foxglove_view;
mod ingest;
pub mod parallel;
mod read;
mod recover;
#[cfg(feature = "test-support")]
pub mod rewrite;
pub mod synth;
mod validate;
mod write;

pub use background::{background_thread, BackgroundRecorder};
pub use error::{RecordError, Result};
pub use ingest::{image_from_bytes, ingest_jsonl, step_record, IngestOptions};
pub use read::{
    read_episode, read_episode_with, read_index, Episode, IndexRead, ReadOptions, ReadReport,
};
pub use recover::{recover, RecoverReport};
pub use synth::encode_png_rgb;
pub use validate::{validate_file, ValidationReport};
pub use write::{RecordOptions, RecordSummary, Recorder};

/// Test hook: when `CLEARTRACE_TEST_KILL_AT` names `point`, the process
/// exits there at once with status 137, running no destructors (what a
/// SIGKILL leaves on disk), so that tests can stop a program between two
/// steps that are otherwise never apart.
#[doc(hidden)]
pub fn test_hook(point: &str) {
    if std::env::var_os("CLEARTRACE_TEST_KILL_AT").is_some_and(|v| v == point) {
        eprintln!("test hook: stopping at {point}");
        std::process::exit(137);
    }
}

/// Test hook: when `CLEARTRACE_TEST_FAIL_AT` names `point`, returns an I/O
/// error there (what a full disk or a failing device gives), so that tests
/// can check that a failure at that point leaves nothing half-done.
#[doc(hidden)]
pub fn test_fail(point: &str) -> std::io::Result<()> {
    if std::env::var_os("CLEARTRACE_TEST_FAIL_AT").is_some_and(|v| v == point) {
        return Err(std::io::Error::other(format!(
            "injected failure at {point} (CLEARTRACE_TEST_FAIL_AT)"
        )));
    }
    Ok(())
}
