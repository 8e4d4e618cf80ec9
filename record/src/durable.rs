//! Files that survive what a user or a machine may do: exclusive run
//! directories, writes that reach the disk, renames that are atomic,
//! inputs read only up to a limit.
//!
//! ```no_run
//! use cleartrace_record::durable::{write_atomic, DirLock, Durability};
//! # fn demo() -> Result<(), cleartrace_record::RecordError> {
//! let dir = std::path::Path::new("runs/demo");
//! let _lock = DirLock::acquire(dir)?; // a second process gets `RecordError::Locked`
//! write_atomic(&dir.join("manifest.json"), b"{}\n", Durability::Step)?;
//! # Ok(()) }
//! ```

use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use crate::error::{io_err, RecordError, Result};

/// When written data is forced to the disk (`fsync`).
///
/// A killed process loses nothing that was written whatever the setting (the
/// kernel holds it); `fsync` is about power loss and kernel crashes. The
/// default is `Episode`: a sync per step cost about 1 to 4 ms on the
/// reference machine, over the 1 ms budget (docs/FORMAT.md, Durability).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Durability {
    /// Sync every step's chunk before the step counts as written, and every
    /// file and directory entry as it is finished. A power loss loses at most
    /// the step in progress.
    Step,
    /// Sync each file once, when it is finished (and its directory). A power
    /// loss may lose the episode in progress, never a finished one.
    #[default]
    Episode,
    /// Never sync; leave it to the kernel (tests, scratch runs).
    None,
}

impl Durability {
    pub fn as_str(self) -> &'static str {
        match self {
            Durability::Step => "step",
            Durability::Episode => "episode",
            Durability::None => "none",
        }
    }

    /// Whether finished files and renames are synced.
    pub fn syncs_files(self) -> bool {
        self != Durability::None
    }
}

/// Syncs a directory, so that the entries created or renamed in it survive a
/// power loss. A no-op where directories cannot be opened (Windows).
pub fn sync_dir(dir: &Path) -> Result<()> {
    let dir = if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        dir
    };
    #[cfg(unix)]
    {
        let d = File::open(dir).map_err(io_err(dir))?;
        d.sync_all().map_err(io_err(dir))?;
    }
    Ok(())
}

/// The directory holding `path` (`.` for a bare name).
pub fn parent_dir(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// `name.partial`, beside `path`.
pub fn partial_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".partial");
    PathBuf::from(s)
}

/// Writes `bytes` to `path` through `path.partial` and a rename, so that
/// `path` holds either the old or the new content, never a part. With
/// `durability` other than `None` the file is synced before the rename and
/// the directory after it. On failure the partial file is removed.
pub fn write_atomic(path: &Path, bytes: &[u8], durability: Durability) -> Result<()> {
    let tmp = partial_path(path);
    let result = (|| {
        let mut f = File::create(&tmp).map_err(io_err(&tmp))?;
        f.write_all(bytes).map_err(io_err(&tmp))?;
        if durability.syncs_files() {
            f.sync_all().map_err(io_err(&tmp))?;
        }
        drop(f);
        std::fs::rename(&tmp, path).map_err(io_err(path))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
        return result;
    }
    if durability.syncs_files() {
        sync_dir(parent_dir(path))?;
    }
    Ok(())
}

/// Moves a finished file into place (`from` -> `to`), syncing the file
/// before the rename and the directory after it. On failure `from` is removed.
pub fn commit_file(from: &Path, to: &Path, durability: Durability) -> Result<()> {
    let result = (|| {
        if durability.syncs_files() {
            let f = File::open(from).map_err(io_err(from))?;
            f.sync_all().map_err(io_err(from))?;
        }
        std::fs::rename(from, to).map_err(io_err(to))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(from);
        return result;
    }
    if durability.syncs_files() {
        sync_dir(parent_dir(to))?;
    }
    Ok(())
}

/// Removes the `*.partial` files directly in `dir` (left by a process that
/// was killed while writing one); returns how many. Call it only while
/// holding the directory's [`DirLock`].
pub fn remove_partials(dir: &Path) -> Result<usize> {
    let mut n = 0;
    let rd = match std::fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(io_err(dir)(e)),
    };
    for e in rd.flatten() {
        let is_file = e.file_type().is_ok_and(|t| t.is_file());
        if is_file && e.file_name().to_string_lossy().ends_with(".partial") {
            std::fs::remove_file(e.path()).map_err(io_err(&e.path()))?;
            n += 1;
        }
    }
    Ok(n)
}

/// Syncs every file and directory below `dir`, and `dir` itself (a freshly
/// written tree, before it is renamed into place).
pub fn sync_tree(dir: &Path) -> Result<()> {
    for e in std::fs::read_dir(dir).map_err(io_err(dir))? {
        let e = e.map_err(io_err(dir))?;
        let t = e.file_type().map_err(io_err(&e.path()))?;
        if t.is_dir() {
            sync_tree(&e.path())?;
        } else if t.is_file() {
            let p = e.path();
            File::open(&p)
                .and_then(|f| f.sync_all())
                .map_err(io_err(&p))?;
        }
    }
    sync_dir(dir)
}

/// Puts the complete directory `new` at `path` in one atomic step, and
/// returns where the previous content of `path` now is (for the caller to
/// remove), if there was any.
///
/// On Linux an existing `path` is swapped with `new` by
/// `renameat2(RENAME_EXCHANGE)`, so that `path` holds the old or the new
/// directory at every moment, a complete one either way. Where the file
/// system cannot exchange, the old directory is first renamed to
/// `NEW.old`: a crash between the two renames leaves `path` missing and the
/// old directory beside it (never deleted before the new one is in place).
pub fn replace_dir(new: &Path, path: &Path) -> Result<Option<PathBuf>> {
    if std::fs::symlink_metadata(path).is_err() {
        std::fs::rename(new, path).map_err(io_err(path))?;
        return Ok(None);
    }
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::ffi::OsStrExt;
        let c = |p: &Path| std::ffi::CString::new(p.as_os_str().as_bytes());
        let (Ok(from), Ok(to)) = (c(new), c(path)) else {
            return Err(RecordError::Invalid {
                path: path.to_path_buf(),
                message: "path holds a NUL byte".into(),
            });
        };
        // SAFETY: both are valid NUL-terminated paths; AT_FDCWD resolves
        // them like every other call here.
        let r = unsafe {
            libc::renameat2(
                libc::AT_FDCWD,
                from.as_ptr(),
                libc::AT_FDCWD,
                to.as_ptr(),
                libc::RENAME_EXCHANGE,
            )
        };
        if r == 0 {
            return Ok(Some(new.to_path_buf()));
        }
        let e = std::io::Error::last_os_error();
        if !matches!(e.raw_os_error(), Some(libc::EINVAL) | Some(libc::ENOSYS)) {
            return Err(io_err(path)(e));
        }
    }
    let mut aside = new.as_os_str().to_owned();
    aside.push(".old");
    let aside = PathBuf::from(aside);
    std::fs::rename(path, &aside).map_err(io_err(path))?;
    crate::test_hook("replace-dir-between-renames");
    if let Err(e) = std::fs::rename(new, path) {
        let _ = std::fs::rename(&aside, path);
        return Err(io_err(path)(e));
    }
    Ok(Some(aside))
}

/// Name of the lock file a [`DirLock`] holds inside its directory.
pub const LOCK_FILE: &str = ".cleartrace.lock";

/// An exclusive, advisory lock on an output directory, held until dropped.
///
/// The lock is an `flock` on a file that holds the owner's process id; the
/// operating system releases it when the process ends however it ends, so a
/// killed run never needs cleaning up by hand. The file itself stays.
#[derive(Debug)]
pub struct DirLock {
    path: PathBuf,
    _file: File,
}

impl DirLock {
    /// Locks `dir` (which must exist) through `dir/.cleartrace.lock`.
    pub fn acquire(dir: &Path) -> Result<DirLock> {
        Self::acquire_file(&dir.join(LOCK_FILE), dir)
    }

    /// Locks `what` through the lock file `lock_file` (for a directory that
    /// is replaced as a whole, whose lock must live beside it).
    pub fn acquire_file(lock_file: &Path, what: &Path) -> Result<DirLock> {
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(lock_file)
            .map_err(io_err(lock_file))?;
        match fs4::FileExt::try_lock(&file) {
            Ok(()) => {}
            Err(fs4::TryLockError::WouldBlock) => {
                let mut text = String::new();
                let _ = (&file).take(64).read_to_string(&mut text);
                return Err(RecordError::Locked {
                    path: what.to_path_buf(),
                    pid: text.trim().parse().ok(),
                });
            }
            Err(fs4::TryLockError::Error(e)) => return Err(io_err(lock_file)(e)),
        }
        file.set_len(0).map_err(io_err(lock_file))?;
        writeln!(file, "{}", std::process::id()).map_err(io_err(lock_file))?;
        Ok(DirLock {
            path: lock_file.to_path_buf(),
            _file: file,
        })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Reads a whole file of at most `limit_bytes`, refusing a larger one before
/// reading anything (so that a huge or sparse file cannot exhaust memory).
/// `what` names the file's role in the messages (`script`, `taxonomy config`).
pub fn read_bounded(path: &Path, limit_bytes: u64, what: &str) -> Result<Vec<u8>> {
    let file = File::open(path).map_err(io_err(path))?;
    let meta = file.metadata().map_err(io_err(path))?;
    if meta.is_dir() {
        return Err(RecordError::Invalid {
            path: path.to_path_buf(),
            message: format!("is a directory, expected a {what} file"),
        });
    }
    let too_big = |n: u64| RecordError::Invalid {
        path: path.to_path_buf(),
        message: format!(
            "{what} is {n} bytes, over the {limit_bytes} byte limit (see docs/FORMAT.md, Limits)"
        ),
    };
    if meta.len() > limit_bytes {
        return Err(too_big(meta.len()));
    }
    // The size may change while reading (or lie, for a pipe): read one byte
    // more than the limit at most.
    let mut buf = Vec::with_capacity(meta.len() as usize);
    file.take(limit_bytes + 1)
        .read_to_end(&mut buf)
        .map_err(io_err(path))?;
    if buf.len() as u64 > limit_bytes {
        return Err(too_big(buf.len() as u64));
    }
    Ok(buf)
}

/// [`read_bounded`], as UTF-8 text.
pub fn read_bounded_text(path: &Path, limit_bytes: u64, what: &str) -> Result<String> {
    let bytes = read_bounded(path, limit_bytes, what)?;
    String::from_utf8(bytes).map_err(|e| RecordError::Invalid {
        path: path.to_path_buf(),
        message: format!(
            "{what} is not UTF-8 text (invalid byte at offset {})",
            e.utf8_error().valid_up_to()
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_names_the_holder() {
        let dir = tempfile::tempdir().unwrap();
        let first = DirLock::acquire(dir.path()).unwrap();
        let second = DirLock::acquire(dir.path()).unwrap_err();
        match &second {
            RecordError::Locked { pid, .. } => assert_eq!(*pid, Some(std::process::id())),
            other => panic!("unexpected {other}"),
        }
        assert!(second.to_string().contains(&std::process::id().to_string()));
        drop(first);
        DirLock::acquire(dir.path()).unwrap();
    }

    #[test]
    fn atomic_write_leaves_no_partial() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.json");
        write_atomic(&p, b"one", Durability::Step).unwrap();
        write_atomic(&p, b"two", Durability::None).unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        // A directory in the way: the write fails and leaves nothing behind.
        let blocked = dir.path().join("d");
        std::fs::create_dir(&blocked).unwrap();
        std::fs::create_dir(blocked.join("x")).unwrap();
        assert!(write_atomic(&blocked, b"x", Durability::Step).is_err());
        assert!(!partial_path(&blocked).exists());
    }

    #[test]
    fn replace_dir_swaps_whole_directories() {
        let dir = tempfile::tempdir().unwrap();
        let (new, path) = (dir.path().join("new"), dir.path().join("ds"));
        std::fs::create_dir(&new).unwrap();
        std::fs::write(new.join("v"), "1").unwrap();
        assert_eq!(replace_dir(&new, &path).unwrap(), None);
        std::fs::create_dir(&new).unwrap();
        std::fs::write(new.join("v"), "2").unwrap();
        let old = replace_dir(&new, &path).unwrap().unwrap();
        assert_eq!(std::fs::read_to_string(path.join("v")).unwrap(), "2");
        assert_eq!(std::fs::read_to_string(old.join("v")).unwrap(), "1");
    }

    #[test]
    fn bounded_reads_refuse_large_files_before_reading() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("big");
        let f = File::create(&p).unwrap();
        f.set_len(1 << 40).unwrap(); // sparse: a terabyte of nothing
        let e = read_bounded(&p, 1 << 20, "script").unwrap_err().to_string();
        assert!(e.contains("over the 1048576 byte limit"), "{e}");
        let e = read_bounded(dir.path(), 10, "script")
            .unwrap_err()
            .to_string();
        assert!(e.contains("is a directory"), "{e}");
    }
}
