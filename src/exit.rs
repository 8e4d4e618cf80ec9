//! Exit codes, as documented in `--help`, and the code of a command that
//! failed.

pub const OK: u8 = 0;
pub const FAILURE: u8 = 1;
pub const USAGE: u8 = 2;
pub const DATA_LOSS: u8 = 3;
/// The machine failed under the command: a full disk or quota, a file
/// size limit, a read-only file system, an I/O error.
pub const ENVIRONMENT: u8 = 4;

/// The exit code of a command that failed: [`ENVIRONMENT`] when the
/// machine failed under it, [`USAGE`] (usage or input) otherwise.
pub fn exit_code_of(e: &anyhow::Error) -> u8 {
    use std::io::ErrorKind::*;
    let machine = |io: &std::io::Error| {
        matches!(
            io.kind(),
            StorageFull | QuotaExceeded | FileTooLarge | ReadOnlyFilesystem
        ) || io.raw_os_error() == Some(5)
    };
    if e.chain()
        .any(|c| c.downcast_ref::<std::io::Error>().is_some_and(machine))
    {
        return ENVIRONMENT;
    }
    // An error that crossed a thread as text keeps the OS error's number:
    // EIO, EFBIG, ENOSPC, EROFS, EDQUOT.
    let text = format!("{e:#}");
    if [5, 27, 28, 30, 122]
        .iter()
        .any(|n| text.contains(&format!("(os error {n})")))
    {
        return ENVIRONMENT;
    }
    USAGE
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A full disk, a quota, a size limit, a read-only file system or an I/O
    /// error is the machine's failure (4); a missing or malformed input is
    /// the caller's (2); so is an error that only says so in words.
    #[test]
    fn errors_carry_their_exit_code() {
        use std::io::{Error, ErrorKind};
        let wrapped = |io: Error| anyhow::Error::new(io).context("writing runs/a.mcap");
        for kind in [
            ErrorKind::StorageFull,
            ErrorKind::QuotaExceeded,
            ErrorKind::FileTooLarge,
            ErrorKind::ReadOnlyFilesystem,
        ] {
            assert_eq!(
                exit_code_of(&wrapped(Error::from(kind))),
                ENVIRONMENT,
                "{kind:?}"
            );
        }
        assert_eq!(
            exit_code_of(&wrapped(Error::from_raw_os_error(5))),
            ENVIRONMENT
        );
        // Crossed a thread as text.
        let text = anyhow::anyhow!("step 3: No space left on device (os error 28)");
        assert_eq!(exit_code_of(&text), ENVIRONMENT);
        assert_eq!(
            exit_code_of(&wrapped(Error::from(ErrorKind::NotFound))),
            USAGE
        );
        assert_eq!(
            exit_code_of(&anyhow::anyhow!("scene.json: not JSON")),
            USAGE
        );
    }
}
