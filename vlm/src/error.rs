use std::path::{Path, PathBuf};

/// Errors of this crate. Transport failures of a request are not errors:
/// they are part of the [`Completion`](crate::Completion), to be recorded.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A client setting that cannot work (URL, CA file).
    #[error("{0}")]
    Config(String),
    #[error("{}: {message}", path.display())]
    Cache { path: PathBuf, message: String },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

impl Error {
    /// The message without the path it is about, for a list that names
    /// the path itself.
    pub fn reason(&self) -> String {
        match self {
            Error::Config(m) => m.clone(),
            Error::Cache { message, .. } => message.clone(),
            Error::Io { source, .. } => source.to_string(),
        }
    }

    pub(crate) fn io(path: &Path, source: std::io::Error) -> Error {
        Error::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}
