use std::path::PathBuf;

/// Errors of recording, reading and converting episodes. Every variant names
/// the file it concerns.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{path}: {}", describe_io(source))]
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
    #[error("{path}: in use by another cleartrace process{}; wait for it to end or choose another directory", pid.map(|p| format!(" (pid {p})")).unwrap_or_default())]
    Locked { path: PathBuf, pid: Option<u32> },
}

pub type Result<T, E = RecordError> = std::result::Result<T, E>;

pub(crate) fn io_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> RecordError + '_ {
    move |source| RecordError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// An I/O error in words a user can act on; the OS text is kept.
pub fn describe_io(e: &std::io::Error) -> String {
    use std::io::ErrorKind::*;
    let why = match e.kind() {
        StorageFull => "the disk is full",
        FileTooLarge => "the file size limit was reached",
        QuotaExceeded => "the disk quota is exhausted",
        IsADirectory => "a directory is where a file was expected",
        NotADirectory => "a file is where a directory was expected",
        ReadOnlyFilesystem => "the file system is read-only",
        _ => return e.to_string(),
    };
    format!("cannot write: {why} ({e})")
}

pub(crate) fn mcap_err(path: &std::path::Path, e: mcap::McapError) -> RecordError {
    if let mcap::McapError::Io(source) = e {
        return RecordError::Io {
            path: path.to_path_buf(),
            source,
        };
    }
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
        AttemptedWriteAfterFailure => {
            "cannot write: an earlier write to this file failed (is the disk full?)".into()
        }
        RecordTooLarge { opcode, len } if *len == u64::MAX => format!(
            "a record (opcode {opcode:#04x}) has a length that was never filled in (the writer stopped mid-record): the file is truncated there"
        ),
        ChunkTooLarge(u64::MAX) => "a chunk has a length that was never filled in (the writer stopped mid-chunk): the file is truncated there".into(),
        RecordTooLarge { opcode, len } => format!(
            "a record (opcode {opcode:#04x}) claims {len} bytes, over the reader's limit: the file is corrupt there"
        ),
        BadChunkCrc { saved, calculated } => {
            format!("chunk CRC mismatch (stored {saved:08x}, computed {calculated:08x}): the data is corrupt")
        }
        other => other.to_string(),
    }
}
