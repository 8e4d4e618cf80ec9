//! Identifiers that become file names.
//!
//! Scene ids, episode ids and run names come from input data (scene files,
//! ingest logs, MCP clients) and end up in output paths. They are checked
//! here, without I/O, so that no id can name a path outside its output
//! directory.

/// Longest id accepted as (part of) a file name, in bytes. Most file systems
/// allow 255 bytes per name; the rest is room for suffixes (`-full.mcap`).
pub const FILE_NAME_MAX_BYTES: usize = 200;

/// Checks that `id` can be used as one file name inside an output
/// directory: not empty, not `.` or `..`, no leading dot (hidden files and
/// relative components), no path separator, no NUL or other control
/// character, at most [`FILE_NAME_MAX_BYTES`] bytes. Returns what is wrong.
pub fn check_file_name(id: &str) -> Result<(), FileNameError> {
    let id_ = || id.to_string();
    if id.is_empty() {
        return Err(FileNameError::Empty);
    }
    if id.len() > FILE_NAME_MAX_BYTES {
        return Err(FileNameError::TooLong(id.len()));
    }
    if id.starts_with('.') {
        return Err(FileNameError::LeadingDot(id_()));
    }
    if id.contains(['/', '\\']) {
        return Err(FileNameError::Separator(id_()));
    }
    if id.chars().any(char::is_control) {
        return Err(FileNameError::Control(id_()));
    }
    if id.len() >= 2 && id.as_bytes()[1] == b':' {
        return Err(FileNameError::DrivePath(id_()));
    }
    Ok(())
}

/// Why an id cannot be one file name (the message follows the id: "scene_id
/// is empty").
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FileNameError {
    #[error("is empty")]
    Empty,
    #[error("is {0} bytes long, over the {FILE_NAME_MAX_BYTES} byte limit for a file name")]
    TooLong(usize),
    #[error("{0:?} starts with `.` (a relative or hidden path), not a file name")]
    LeadingDot(String),
    #[error("{0:?} holds a path separator; it must be a plain file name")]
    Separator(String),
    #[error("{0:?} holds a NUL or control character; it must be a plain file name")]
    Control(String),
    #[error("{0:?} looks like a drive path, not a file name")]
    DrivePath(String),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_names_pass_and_escapes_fail() {
        for ok in ["apple-l2-03", "mug_1", "scène 4", "a.b"] {
            assert_eq!(check_file_name(ok), Ok(()), "{ok}");
        }
        let long = "x".repeat(FILE_NAME_MAX_BYTES + 1);
        for bad in [
            "",
            ".",
            "..",
            "../escaped",
            "/tmp/abs",
            "a/b",
            "a\\b",
            "a\0b",
            "C:evil",
            ".hidden",
            long.as_str(),
        ] {
            assert!(check_file_name(bad).is_err(), "{bad:?} accepted");
        }
    }
}
