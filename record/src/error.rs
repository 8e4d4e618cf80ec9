use std::path::PathBuf;

/// Errors of recording, reading and converting episodes. Every variant names
/// the file it concerns.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a readable MCAP file: {message}")]
    Mcap { path: PathBuf, message: String },
    #[error("{path}: not a cleartrace episode: {message}")]
    NotAnEpisode { path: PathBuf, message: String },
    #[error("{path}: {message}")]
    Version { path: PathBuf, message: String },
    #[error("{path}: step {step}: {message}")]
    InvalidStep {
        path: PathBuf,
        step: u32,
        message: String,
    },
    #[error("{path}: episode is incomplete: {message}")]
    Integrity { path: PathBuf, message: String },
    #[error("{path}: line {line}: {message}")]
    Ingest {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
}

pub type Result<T, E = RecordError> = std::result::Result<T, E>;

pub(crate) fn io_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> RecordError + '_ {
    move |source| RecordError::Io {
        path: path.to_path_buf(),
        source,
    }
}

pub(crate) fn mcap_err(path: &std::path::Path, e: mcap::McapError) -> RecordError {
    RecordError::Mcap {
        path: path.to_path_buf(),
        message: describe_mcap_error(&e),
    }
}

/// mcap's messages are terse; say what they mean for a user holding the file.
pub(crate) fn describe_mcap_error(e: &mcap::McapError) -> String {
    use mcap::McapError::*;
    match e {
        BadMagic => "bad magic bytes (not an MCAP file, or its start is damaged)".into(),
        UnexpectedEof => "file ends in the middle of a record (truncated)".into(),
        BadFooter => "no footer at the end of the file (truncated or still being written)".into(),
        BadChunkCrc { saved, calculated } => {
            format!("chunk CRC mismatch (stored {saved:08x}, computed {calculated:08x}): the data is corrupt")
        }
        other => other.to_string(),
    }
}
