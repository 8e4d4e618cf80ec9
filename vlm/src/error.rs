use std::path::{Path, PathBuf};

/// Errors of this crate. Transport failures of a request are not errors:
/// they are part of the [`Completion`](crate::Completion), to be recorded.
#[derive(Debug, thiserror::Error)]
pub enum VlmError {
    /// A client setting that cannot work (URL, CA file).
    #[error("{0}")]
    Config(String),
    #[error("{}: {message}", path.display())]
    Cache { path: PathBuf, message: String },
    /// The endpoint did not answer a request this client makes itself
    /// (`GET /models`), with the reason, API key redacted.
    #[error("{0}")]
    Unavailable(String),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

impl VlmError {
    /// The message without the path it is about, for a list that names
    /// the path itself.
    pub fn reason(&self) -> String {
        match self {
            VlmError::Config(m) | VlmError::Unavailable(m) => m.clone(),
            VlmError::Cache { message, .. } => message.clone(),
            VlmError::Io { source, .. } => source.to_string(),
        }
    }

    pub(crate) fn io(path: &Path, source: std::io::Error) -> VlmError {
        VlmError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}
