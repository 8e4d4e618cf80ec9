use std::path::PathBuf;

/// Errors of the MCP proxy. Once the server runs, recording problems are
/// reported on stderr and never stop the traffic; these errors are for
/// what prevents the proxy from starting or from closing its files.
#[derive(Debug, thiserror::Error)]
pub enum McpError {
    #[error("cannot start the MCP server {command:?}: {source}")]
    Spawn {
        command: String,
        source: std::io::Error,
    },
    #[error(transparent)]
    Record(#[from] cleartrace_record::RecordError),
    #[error("{path}: {message}")]
    VlmCache { path: PathBuf, message: String },
    #[error("{path}: not an observe map: {message}")]
    ObserveMap { path: PathBuf, message: String },
    #[error("--success-pointer {pointer:?}: {message}")]
    SuccessRule { pointer: String, message: String },
    #[error("{what}: {source}")]
    Io {
        what: &'static str,
        source: std::io::Error,
    },
}

pub type Result<T, E = McpError> = std::result::Result<T, E>;
