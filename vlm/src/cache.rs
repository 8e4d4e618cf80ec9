//! The reply cache directory, shared by `cleartrace record --cache` and
//! `cleartrace proxy vlm --cache`: one `<key>.json` per exchange and the
//! request's images under `images/<sha256>`. Either tool reads what the
//! other wrote.

use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use cleartrace_schemas::{ChatMessage, TokenUsage, ToolCall, VlmRequest};
use serde::{Deserialize, Serialize};

use crate::key::SentImage;
use crate::VlmError;

/// The largest cached reply file read, in bytes.
pub const MAX_ENTRY_BYTES: u64 = 16 << 20;
/// The largest cached image read, in bytes.
pub const MAX_IMAGE_BYTES: u64 = 32 << 20;

/// One cached exchange. Only `key`, `step` and `raw_reply` are required:
/// files written by earlier versions hold just those and `usage`,
/// `finish_reason`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CachedReply {
    pub key: String,
    /// The step index of the engine, or the proxy's request number.
    pub step: u32,
    pub raw_reply: Option<String>,
    #[serde(default)]
    pub usage: Option<TokenUsage>,
    #[serde(default)]
    pub finish_reason: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reasoning: Option<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tool_calls: Vec<ToolCall>,
    /// The request as keyed (no endpoint, no secrets).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub request: Option<VlmRequest>,
    /// The messages as keyed (images by hash; the bytes are in `images/`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub messages: Vec<ChatMessage>,
    /// When the reply was received (Unix time, ns).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recorded_unix_ns: Option<u64>,
    /// How long the upstream took to answer, as measured by the writer
    /// (request sent to reply complete, retries included).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latency_s: Option<f64>,
    /// For a streamed reply: request sent to the first content or
    /// reasoning token.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_to_first_token_s: Option<f64>,
    /// The `X-Cleartrace-Session` header of the request that was forwarded
    /// upstream (the agent's session id), when it had one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub session: Option<String>,
}

impl CachedReply {
    /// A reply to a request with that key, with no other detail.
    pub fn new(key: impl Into<String>, step: u32, raw_reply: Option<String>) -> CachedReply {
        CachedReply {
            key: key.into(),
            step,
            raw_reply,
            usage: None,
            finish_reason: None,
            reasoning: None,
            tool_calls: Vec::new(),
            request: None,
            messages: Vec::new(),
            recorded_unix_ns: None,
            latency_s: None,
            time_to_first_token_s: None,
            session: None,
        }
    }
}

/// The folder of a cache directory that logs every request served.
pub const SERVED_DIR: &str = "served";

/// One request served by `proxy vlm`: a line of `DIR/served/*.jsonl`. A
/// cache entry says what a request got; these lines say who asked, when,
/// and whether it was answered from the cache or upstream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ServedRequest {
    /// When the answer was sent (Unix time, ns).
    pub t_unix_ns: u64,
    /// The cache key of the request (the entry `DIR/<key>.json`).
    pub key: String,
    /// `hit`, `live` (forwarded upstream and stored) or `sequential`.
    pub cache: String,
    /// The request's `X-Cleartrace-Session` header.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub session: Option<String>,
    /// Request received to answer sent, at the proxy.
    pub latency_s: f64,
}

/// An append-only log of served requests, one file per writer process.
#[derive(Debug)]
pub struct ServedLog {
    file: std::sync::Mutex<std::fs::File>,
}

impl ServedLog {
    /// Creates `DIR/served/<unix_ns>-<pid>.jsonl`.
    pub fn create(cache: &CacheDir) -> Result<ServedLog, VlmError> {
        let dir = cache.dir.join(SERVED_DIR);
        std::fs::create_dir_all(&dir).map_err(|e| VlmError::io(&dir, e))?;
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let path = dir.join(format!("{t}-{}.jsonl", std::process::id()));
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|e| VlmError::io(&path, e))?;
        Ok(ServedLog {
            file: std::sync::Mutex::new(file),
        })
    }

    /// Appends one line (a single write, so concurrent readers see whole lines).
    pub fn append(&self, served: &ServedRequest) -> std::io::Result<()> {
        let mut line = serde_json::to_vec(served).map_err(std::io::Error::other)?;
        line.push(b'\n');
        let mut f = self.file.lock().unwrap_or_else(|p| p.into_inner());
        f.write_all(&line)?;
        f.flush()
    }
}

/// Every complete line of `DIR/served/*.jsonl`, in file-name then line
/// order; lines that do not parse (a line being written) are skipped.
pub fn read_served(cache_dir: &Path) -> Vec<ServedRequest> {
    let dir = cache_dir.join(SERVED_DIR);
    let Ok(rd) = std::fs::read_dir(&dir) else {
        return Vec::new();
    };
    let mut paths: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "jsonl"))
        .collect();
    paths.sort();
    let mut out = Vec::new();
    for p in paths {
        let Ok(text) = std::fs::read(&p) else {
            continue;
        };
        for line in text.split(|b| *b == b'\n') {
            if let Ok(s) = serde_json::from_slice::<ServedRequest>(line) {
                out.push(s);
            }
        }
    }
    out
}

/// A cache directory.
#[derive(Debug, Clone)]
pub struct CacheDir {
    dir: PathBuf,
}

impl CacheDir {
    /// Opens `dir`, creating it if it does not exist.
    pub fn open(dir: &Path) -> Result<CacheDir, VlmError> {
        if dir.exists() && !dir.is_dir() {
            return Err(VlmError::Cache {
                path: dir.to_path_buf(),
                message: "is not a directory (a reply cache is a directory of JSON files)".into(),
            });
        }
        std::fs::create_dir_all(dir).map_err(|e| VlmError::io(dir, e))?;
        Ok(CacheDir {
            dir: dir.to_path_buf(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.dir
    }

    /// Every entry, in file-name order. A `*.json` name that is not a
    /// cached reply (a bad or oversized file, a directory, a FIFO, a
    /// device, a dangling link or a link loop) is an error naming it.
    pub fn load(&self) -> Result<Vec<CachedReply>, VlmError> {
        let (entries, skipped) = self.load_skipping()?;
        match skipped.into_iter().next() {
            Some(s) => Err(VlmError::Cache {
                path: s.path,
                message: s.reason,
            }),
            None => Ok(entries),
        }
    }

    /// Every entry that reads, in file-name order, and every `*.json` name
    /// that does not, with the reason: for a server that should start with
    /// what it has and say what it left out. Special files are never
    /// opened, so a FIFO cannot block the caller.
    pub fn load_skipping(&self) -> Result<(Vec<CachedReply>, Vec<SkippedEntry>), VlmError> {
        let mut paths: Vec<PathBuf> = std::fs::read_dir(&self.dir)
            .map_err(|e| VlmError::io(&self.dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "json"))
            .collect();
        paths.sort();
        let (mut entries, mut skipped) = (Vec::new(), Vec::new());
        for p in paths {
            match read_entry(&p) {
                Ok(e) => entries.push(e),
                Err(e) => skipped.push(SkippedEntry {
                    reason: e.reason(),
                    path: p,
                }),
            }
        }
        Ok((entries, skipped))
    }

    /// Stores an entry (atomically: a reader never sees half a file) and
    /// the images it names.
    pub fn store(&self, entry: &CachedReply, images: &[SentImage]) -> Result<(), VlmError> {
        if !is_hex_key(&entry.key) {
            return Err(VlmError::Cache {
                path: self.dir.clone(),
                message: format!("refusing to store a reply under the key {:?}", entry.key),
            });
        }
        if !images.is_empty() {
            let dir = self.dir.join("images");
            std::fs::create_dir_all(&dir).map_err(|e| VlmError::io(&dir, e))?;
            for i in images {
                if !is_hex_key(&i.sha256) {
                    continue;
                }
                let p = dir.join(&i.sha256);
                if !p.exists() {
                    write_atomic(&p, &i.data)?;
                }
            }
        }
        let mut text = serde_json::to_vec_pretty(entry).map_err(|e| VlmError::Cache {
            path: self.dir.clone(),
            message: e.to_string(),
        })?;
        text.push(b'\n');
        write_atomic(&self.dir.join(format!("{}.json", entry.key)), &text)
    }

    /// The bytes of an image stored with an entry.
    pub fn image(&self, sha256: &str) -> Option<Vec<u8>> {
        if !is_hex_key(sha256) {
            return None;
        }
        let p = self.dir.join("images").join(sha256);
        read_regular(&p, MAX_IMAGE_BYTES, "an image").ok()
    }
}

/// A cache file that was not read, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkippedEntry {
    pub path: PathBuf,
    pub reason: String,
}

/// Opens `p` for reading only if it is a regular file of at most `limit`
/// bytes (links followed). Checked before opening: opening a FIFO blocks
/// until a writer comes, and a device may never end.
fn read_regular(p: &Path, limit: u64, what: &str) -> Result<Vec<u8>, VlmError> {
    use std::io::Read as _;
    let bad = |message: String| VlmError::Cache {
        path: p.to_path_buf(),
        message,
    };
    let meta = match std::fs::metadata(p) {
        Ok(m) => m,
        Err(e) if std::fs::symlink_metadata(p).is_ok() => {
            return Err(bad(format!("a link that does not lead to a file ({e})")))
        }
        Err(e) => return Err(VlmError::io(p, e)),
    };
    if meta.is_dir() {
        return Err(bad(format!("a directory, not {what}")));
    }
    if !meta.is_file() {
        return Err(bad(format!(
            "not a regular file (a FIFO, socket or device), not {what}"
        )));
    }
    if meta.len() > limit {
        return Err(bad(format!(
            "{} bytes, over the limit of {limit} for {what}",
            meta.len()
        )));
    }
    let mut data = Vec::new();
    std::fs::File::open(p)
        .and_then(|f| f.take(limit + 1).read_to_end(&mut data))
        .map_err(|e| VlmError::io(p, e))?;
    if data.len() as u64 > limit {
        return Err(bad(format!("over the limit of {limit} bytes for {what}")));
    }
    Ok(data)
}

/// Reads one `<key>.json` file, size-checked.
pub fn read_entry(p: &Path) -> Result<CachedReply, VlmError> {
    let text = read_regular(p, MAX_ENTRY_BYTES, "a cached reply")?;
    serde_json::from_slice(&text).map_err(|e| VlmError::Cache {
        path: p.to_path_buf(),
        message: format!("not a cached reply: {e}"),
    })
}

/// Entries by key; with several under one key the last in `load` order wins.
pub fn by_key(entries: Vec<CachedReply>) -> BTreeMap<String, CachedReply> {
    entries.into_iter().map(|e| (e.key.clone(), e)).collect()
}

fn is_hex_key(k: &str) -> bool {
    k.len() == 64 && k.bytes().all(|b| b.is_ascii_hexdigit())
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), VlmError> {
    let file_name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    // Unique per process and per write: two threads may store the same image.
    static WRITES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = WRITES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = path.with_file_name(format!(".{file_name}.{}-{n}.partial", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_data()?;
        std::fs::rename(&tmp, path)
    })();
    result.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        VlmError::io(path, e)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entries_of_earlier_versions_are_read() {
        let d = tempfile::tempdir().unwrap();
        let key = "ab".repeat(32);
        std::fs::write(
            d.path().join(format!("{key}.json")),
            format!(r#"{{"key": "{key}", "step": 3, "raw_reply": "{{}}"}}"#),
        )
        .unwrap();
        let c = CacheDir::open(d.path()).unwrap();
        let all = c.load().unwrap();
        assert_eq!(all, vec![CachedReply::new(key, 3, Some("{}".into()))]);
    }

    #[test]
    fn a_stored_entry_and_its_image_read_back() {
        let d = tempfile::tempdir().unwrap();
        let c = CacheDir::open(d.path()).unwrap();
        let mut e = CachedReply::new("cd".repeat(32), 0, Some("x".into()));
        e.reasoning = Some("because".into());
        let img = SentImage {
            sha256: "ef".repeat(32),
            media_type: "image/png".into(),
            data: b"png".to_vec(),
        };
        c.store(&e, std::slice::from_ref(&img)).unwrap();
        assert_eq!(c.load().unwrap(), vec![e]);
        assert_eq!(c.image(&img.sha256).unwrap(), b"png");
        assert!(c.image("../../etc/passwd").is_none());
    }

    #[test]
    fn a_bad_file_or_a_file_for_a_directory_is_named() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("x.json"), "[1,2]").unwrap();
        let e = CacheDir::open(d.path()).unwrap().load().unwrap_err();
        assert!(e.to_string().contains("x.json: not a cached reply"), "{e}");
        let f = d.path().join("file");
        std::fs::write(&f, "").unwrap();
        let e = CacheDir::open(&f).unwrap_err();
        assert!(e.to_string().contains("is not a directory"), "{e}");
    }

    /// Every kind of bad `*.json` name is skipped with its reason, none
    /// blocks, and the good entries are all read.
    #[cfg(unix)]
    #[test]
    fn bad_entries_are_skipped_by_name_and_special_files_never_opened() {
        let d = tempfile::tempdir().unwrap();
        let c = CacheDir::open(d.path()).unwrap();
        let good = CachedReply::new("ab".repeat(32), 0, Some("{}".into()));
        c.store(&good, &[]).unwrap();
        let p = |n: &str| d.path().join(n);
        std::os::unix::fs::symlink(p("loop.json"), p("loop.json")).unwrap();
        std::os::unix::fs::symlink(p("gone"), p("dangling.json")).unwrap();
        std::fs::create_dir(p("dir.json")).unwrap();
        let made = std::process::Command::new("mkfifo")
            .arg(p("fifo.json"))
            .status()
            .unwrap();
        assert!(made.success());
        std::fs::write(p("truncated.json"), r#"{"key": "ab"#).unwrap();
        std::fs::File::create(p("huge.json"))
            .unwrap()
            .set_len(MAX_ENTRY_BYTES + 1)
            .unwrap();
        let (entries, skipped) = c.load_skipping().unwrap();
        assert_eq!(entries, vec![good]);
        let reasons: BTreeMap<String, String> = skipped
            .iter()
            .map(|s| {
                let name = s.path.file_name().unwrap().to_string_lossy().into_owned();
                (name, s.reason.clone())
            })
            .collect();
        let names: Vec<&str> = reasons.keys().map(String::as_str).collect();
        assert_eq!(
            names,
            [
                "dangling.json",
                "dir.json",
                "fifo.json",
                "huge.json",
                "loop.json",
                "truncated.json"
            ]
        );
        assert!(
            reasons["fifo.json"].contains("not a regular file"),
            "{reasons:?}"
        );
        assert!(reasons["dir.json"].contains("a directory"), "{reasons:?}");
        assert!(
            reasons["huge.json"].contains("over the limit"),
            "{reasons:?}"
        );
        assert!(
            reasons["truncated.json"].contains("not a cached reply"),
            "{reasons:?}"
        );
        assert!(reasons["loop.json"].contains("link"), "{reasons:?}");
        assert!(reasons["dangling.json"].contains("link"), "{reasons:?}");
        // The strict load names the first.
        let e = c.load().unwrap_err().to_string();
        assert!(e.contains("dangling.json"), "{e}");
    }

    #[test]
    fn keys_that_are_not_hashes_are_refused() {
        let d = tempfile::tempdir().unwrap();
        let c = CacheDir::open(d.path()).unwrap();
        assert!(c.store(&CachedReply::new("../x", 0, None), &[]).is_err());
    }
}
