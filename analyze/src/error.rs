use std::path::{Path, PathBuf};

/// Errors of the analysis. Each names the file or directory it is about.
#[derive(Debug, thiserror::Error)]
pub enum AnalyzeError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: {message}", path.display())]
    Input { path: PathBuf, message: String },
    #[error("{}: writing Parquet: {message}", path.display())]
    Parquet { path: PathBuf, message: String },
    #[error("{}: query failed: {message}", path.display())]
    Query { path: PathBuf, message: String },
}

impl AnalyzeError {
    pub fn io(path: &Path, source: std::io::Error) -> AnalyzeError {
        AnalyzeError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
    pub fn parquet(path: &Path, e: impl std::fmt::Display) -> AnalyzeError {
        AnalyzeError::Parquet {
            path: path.to_path_buf(),
            message: e.to_string(),
        }
    }
    pub fn query(path: &Path, e: impl std::fmt::Display) -> AnalyzeError {
        AnalyzeError::Query {
            path: path.to_path_buf(),
            message: e.to_string(),
        }
    }
}

pub type Result<T> = std::result::Result<T, AnalyzeError>;

/// Reads a JSON file of at most `max_bytes` into `T`; `what` names the
/// kind of file in the error when it is not one (`counterfactual.json`).
pub(crate) fn read_json<T: serde::de::DeserializeOwned>(
    path: &Path,
    max_bytes: u64,
    what: &str,
) -> Result<T> {
    let meta = std::fs::metadata(path).map_err(|e| AnalyzeError::io(path, e))?;
    if meta.len() > max_bytes {
        return Err(AnalyzeError::Input {
            path: path.to_path_buf(),
            message: format!("{} bytes is more than the {max_bytes} read", meta.len()),
        });
    }
    let text = std::fs::read_to_string(path).map_err(|e| AnalyzeError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| AnalyzeError::Input {
        path: path.to_path_buf(),
        message: format!("not a {what}: {e}"),
    })
}

/// `message` without a leading `path: ` (for wrapping an error that already
/// names the path in an error that names it too).
pub(crate) fn without_path(message: &str, path: &Path) -> String {
    let prefix = format!("{}: ", path.display());
    message.strip_prefix(&prefix).unwrap_or(message).to_string()
}
