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
use crate::Error;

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
        }
    }
}

/// A cache directory.
#[derive(Debug, Clone)]
pub struct CacheDir {
    dir: PathBuf,
}

impl CacheDir {
    /// Opens `dir`, creating it if it does not exist.
    pub fn open(dir: &Path) -> Result<CacheDir, Error> {
        if dir.exists() && !dir.is_dir() {
            return Err(Error::Cache {
                path: dir.to_path_buf(),
                message: "is not a directory (a reply cache is a directory of JSON files)".into(),
            });
        }
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        Ok(CacheDir {
            dir: dir.to_path_buf(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.dir
    }

    /// Every entry, in file-name order. A file that is not a cached reply is
    /// an error naming it.
    pub fn load(&self) -> Result<Vec<CachedReply>, Error> {
        let mut paths: Vec<PathBuf> = std::fs::read_dir(&self.dir)
            .map_err(|e| Error::io(&self.dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "json") && p.is_file())
            .collect();
        paths.sort();
        paths.iter().map(|p| read_entry(p)).collect()
    }

    /// Stores an entry (atomically: a reader never sees half a file) and
    /// the images it names.
    pub fn store(&self, entry: &CachedReply, images: &[SentImage]) -> Result<(), Error> {
        if !is_hex_key(&entry.key) {
            return Err(Error::Cache {
                path: self.dir.clone(),
                message: format!("refusing to store a reply under the key {:?}", entry.key),
            });
        }
        if !images.is_empty() {
            let dir = self.dir.join("images");
            std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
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
        let mut text = serde_json::to_vec_pretty(entry).map_err(|e| Error::Cache {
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
        let len = std::fs::metadata(&p).ok()?.len();
        if len > MAX_IMAGE_BYTES {
            return None;
        }
        std::fs::read(p).ok()
    }
}

/// Reads one `<key>.json` file, size-checked.
pub fn read_entry(p: &Path) -> Result<CachedReply, Error> {
    let len = std::fs::metadata(p).map_err(|e| Error::io(p, e))?.len();
    if len > MAX_ENTRY_BYTES {
        return Err(Error::Cache {
            path: p.to_path_buf(),
            message: format!("{len} bytes, over the limit of {MAX_ENTRY_BYTES} for a cached reply"),
        });
    }
    let text = std::fs::read(p).map_err(|e| Error::io(p, e))?;
    serde_json::from_slice(&text).map_err(|e| Error::Cache {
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

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), Error> {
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
        Error::io(path, e)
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

    #[test]
    fn keys_that_are_not_hashes_are_refused() {
        let d = tempfile::tempdir().unwrap();
        let c = CacheDir::open(d.path()).unwrap();
        assert!(c.store(&CachedReply::new("../x", 0, None), &[]).is_err());
    }
}
