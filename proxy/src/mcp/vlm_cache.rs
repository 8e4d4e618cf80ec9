//! The VLM exchanges of a `cleartrace proxy vlm` cache directory, and the
//! join of a tool call with the exchange that produced it.
//!
//! Contract (docs/PROXY.md): `DIR/<key>.json` per exchange with `key`,
//! `step`, `raw_reply`, optional `usage`, `finish_reason`, `request`,
//! `messages` (images as `image_url` parts by SHA-256), `reasoning` and
//! `recorded_unix_ns`; the image bytes in `DIR/images/<sha256>`.

use std::collections::BTreeSet;
use std::ffi::OsString;
use std::io::Read;
use std::path::{Path, PathBuf};

use cleartrace_replay::parse::extract_json;
use cleartrace_schemas::{sha256_hex, Action, ChatMessage, ContentPart, Image, ImageFormat};
use cleartrace_vlm::{read_entry, CachedReply, MAX_IMAGE_BYTES};
use serde_json::{Map, Value};

use crate::mcp::call::skill_of;

/// An exchange of the cache, as `proxy vlm` and `record --cache` write it.
pub(crate) type Exchange = CachedReply;

struct Entry {
    exchange: Exchange,
    /// When the reply was received: `recorded_unix_ns`, else the file's modification time.
    t_unix_ns: u64,
    file: OsString,
}

/// The exchange that produced a call, with the image of its request.
#[derive(Debug, Clone)]
pub(crate) struct Joined {
    pub exchange: Exchange,
    /// The last image of the request, when its bytes are in `DIR/images`.
    pub image: Option<Image>,
    /// Why the request's image could not be attached, if it has one.
    pub image_problem: Option<String>,
}

/// The exchanges of a cache directory, read again for new files at every join.
pub(crate) struct VlmCache {
    dir: PathBuf,
    seen: BTreeSet<OsString>,
    entries: Vec<Entry>,
}

impl VlmCache {
    pub(crate) fn open(dir: &Path) -> Result<VlmCache, String> {
        if !dir.is_dir() {
            return Err("is not a directory".into());
        }
        let mut c = VlmCache {
            dir: dir.to_path_buf(),
            seen: BTreeSet::new(),
            entries: Vec::new(),
        };
        c.refresh();
        Ok(c)
    }

    pub(crate) fn len(&self) -> usize {
        self.entries.len()
    }

    /// Reads the `*.json` files not seen before; a file that does not parse
    /// is skipped with a warning (and not read again).
    fn refresh(&mut self) {
        let Ok(rd) = std::fs::read_dir(&self.dir) else {
            return;
        };
        let mut names: Vec<OsString> = rd
            .filter_map(|e| e.ok())
            .map(|e| e.file_name())
            .filter(|n| Path::new(n).extension().is_some_and(|x| x == "json"))
            .filter(|n| !self.seen.contains(n))
            .collect();
        names.sort();
        for name in names {
            let path = self.dir.join(&name);
            match read_exchange(&path) {
                Ok(Some((exchange, t_unix_ns))) => {
                    self.seen.insert(name.clone());
                    self.entries.push(Entry {
                        exchange,
                        t_unix_ns,
                        file: name,
                    });
                }
                // Still being written: try again at the next join.
                Ok(None) => {}
                Err(e) => {
                    self.seen.insert(name);
                    eprintln!(
                        "cleartrace proxy mcp: warning: {}: skipped: {e}",
                        path.display()
                    );
                }
            }
        }
    }

    /// The latest exchange received no later than `call_unix_ns` whose reply
    /// holds the call `name(arguments)`.
    pub(crate) fn join(
        &mut self,
        name: &str,
        arguments: &Value,
        call_unix_ns: u64,
    ) -> Option<Joined> {
        self.refresh();
        let skill = skill_of(name, arguments).ok().flatten().map(|(a, _)| a);
        let best = self
            .entries
            .iter()
            .filter(|e| e.t_unix_ns <= call_unix_ns)
            .filter(|e| {
                reply_holds(
                    e.exchange.raw_reply.as_deref(),
                    name,
                    arguments,
                    skill.as_ref(),
                ) || e.exchange.tool_calls.iter().any(|t| {
                    let args = serde_json::from_str(&t.arguments).unwrap_or(Value::Null);
                    call_matches(&t.name, &args, name, arguments, skill.as_ref())
                })
            })
            .max_by(|a, b| {
                a.t_unix_ns
                    .cmp(&b.t_unix_ns)
                    .then_with(|| a.file.cmp(&b.file))
            })?;
        let exchange = best.exchange.clone();
        let (image, image_problem) = match last_image(&exchange.messages) {
            None => (None, None),
            Some((sha, media_type)) => match load_image(&self.dir, &sha, &media_type) {
                Ok(img) => (Some(img), None),
                Err(e) => (None, Some(e)),
            },
        };
        Some(Joined {
            exchange,
            image,
            image_problem,
        })
    }
}

fn read_exchange(path: &Path) -> Result<Option<(Exchange, u64)>, String> {
    let meta = std::fs::metadata(path).map_err(|e| e.to_string())?;
    if meta.len() == 0 {
        // Being created: `proxy vlm` renames complete files into place, but
        // another writer may not.
        return Ok(None);
    }
    let exchange = read_entry(path).map_err(|e| e.to_string())?;
    let t = exchange.recorded_unix_ns.unwrap_or_else(|| {
        meta.modified()
            .ok()
            .and_then(|m| m.duration_since(std::time::UNIX_EPOCH).ok())
            .map_or(0, |d| d.as_nanos() as u64)
    });
    Ok(Some((exchange, t)))
}

/// Arguments without the `reason`, which a planner may put beside them.
fn without_reason(v: &Value) -> Map<String, Value> {
    let mut m = match v {
        Value::Object(m) => m.clone(),
        _ => Map::new(),
    };
    m.remove("reason");
    m
}

/// Whether a reply asks for the call: as the planner's action JSON (the same
/// skill, or the same tool and arguments), a tool call of the chat
/// completions API, or one item of a plan.
fn reply_holds(raw: Option<&str>, name: &str, arguments: &Value, skill: Option<&Action>) -> bool {
    let Ok(v) = extract_json(raw, &mut Vec::new()) else {
        return false;
    };
    let mut candidates: Vec<&Value> = vec![&v];
    if let Some(list) = v.as_array() {
        candidates.extend(list);
    }
    for key in ["plan", "tool_calls"] {
        if let Some(list) = v.get(key).and_then(Value::as_array) {
            candidates.extend(list);
        }
    }
    candidates.into_iter().any(|c| {
        let c = c.get("function").unwrap_or(c);
        let Some(obj) = c.as_object() else {
            return false;
        };
        let tool = obj
            .get("action")
            .or_else(|| obj.get("name"))
            .and_then(Value::as_str)
            .unwrap_or_default();
        let args = obj
            .get("args")
            .or_else(|| obj.get("arguments"))
            .or_else(|| obj.get("parameters"))
            .cloned()
            .unwrap_or(Value::Null);
        // The chat completions API sends arguments as a JSON string.
        let args = match args {
            Value::String(s) => serde_json::from_str(&s).unwrap_or(Value::Null),
            other => other,
        };
        call_matches(tool, &args, name, arguments, skill)
    })
}

/// Whether the call `tool(args)` of a reply is the call `name(arguments)`
/// made: the same skill, or the same tool with the same arguments (`reason` aside).
fn call_matches(
    tool: &str,
    args: &Value,
    name: &str,
    arguments: &Value,
    skill: Option<&Action>,
) -> bool {
    if let (Some(want), Some(Ok(Some((got, _))))) =
        (skill, (!tool.is_empty()).then(|| skill_of(tool, args)))
    {
        return *want == got;
    }
    tool == name && without_reason(args) == without_reason(arguments)
}

/// The last image part of the request: its hash and media type.
fn last_image(messages: &[ChatMessage]) -> Option<(String, String)> {
    messages
        .iter()
        .rev()
        .flat_map(|m| m.content.iter().rev())
        .find_map(|p| match p {
            ContentPart::ImageUrl {
                image_sha256,
                media_type,
            } => Some((image_sha256.clone(), media_type.clone())),
            ContentPart::Text { .. } => None,
        })
}

fn load_image(dir: &Path, sha: &str, media_type: &str) -> Result<Image, String> {
    if sha.len() != 64
        || !sha
            .bytes()
            .all(|b| b.is_ascii_hexdigit() && !b.is_ascii_uppercase())
    {
        return Err(format!("image_sha256 {sha:?} is not a lower-case SHA-256"));
    }
    let path = dir.join("images").join(sha);
    let f = std::fs::File::open(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut data = Vec::new();
    f.take(MAX_IMAGE_BYTES + 1)
        .read_to_end(&mut data)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    if data.len() as u64 > MAX_IMAGE_BYTES {
        return Err(format!(
            "{}: larger than {MAX_IMAGE_BYTES} bytes",
            path.display()
        ));
    }
    if sha256_hex(&data) != sha {
        return Err(format!(
            "{}: the bytes do not hash to their name",
            path.display()
        ));
    }
    let (format, (width, height)) = match media_type {
        "image/png" => (ImageFormat::Png, png_size(&data)?),
        "image/jpeg" | "image/jpg" => (ImageFormat::Jpeg, jpeg_size(&data)?),
        other => {
            return Err(format!(
                "media type {other:?} is neither image/png nor image/jpeg"
            ))
        }
    };
    Ok(Image {
        format,
        width,
        height,
        data,
    })
}

fn png_size(data: &[u8]) -> Result<(u32, u32), String> {
    let reader = png::Decoder::new(std::io::Cursor::new(data))
        .read_info()
        .map_err(|e| format!("not a PNG: {e}"))?;
    Ok((reader.info().width, reader.info().height))
}

/// Width and height from a JPEG's start-of-frame segment.
fn jpeg_size(data: &[u8]) -> Result<(u32, u32), String> {
    let bad = || "not a JPEG (no start-of-frame segment)".to_string();
    if !data.starts_with(&[0xff, 0xd8]) {
        return Err(bad());
    }
    let mut i = 2;
    while i + 4 <= data.len() {
        if data[i] != 0xff {
            return Err(bad());
        }
        let marker = data[i + 1];
        if marker == 0xff {
            i += 1;
            continue;
        }
        let len = usize::from(u16::from_be_bytes([data[i + 2], data[i + 3]]));
        let sof = matches!(marker, 0xc0..=0xcf) && !matches!(marker, 0xc4 | 0xc8 | 0xcc);
        if sof {
            let s = data.get(i + 5..i + 9).ok_or_else(bad)?;
            let h = u32::from(u16::from_be_bytes([s[0], s[1]]));
            let w = u32::from(u16::from_be_bytes([s[2], s[3]]));
            return Ok((w, h));
        }
        i += 2 + len;
    }
    Err(bad())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn replies_hold_calls_in_every_shape() {
        let args = json!({"side": "left", "dist_m": 0.05, "reason": "r"});
        let skill = skill_of("push", &args).unwrap().map(|(a, _)| a);
        let holds = |raw: &str| reply_holds(Some(raw), "push", &args, skill.as_ref());
        assert!(holds(
            r#"{"action": "push", "args": {"side": "left", "dist_m": 0.05}, "reason": "x"}"#
        ));
        assert!(holds(
            "```json\n{\"action\": \"push\", \"args\": {\"side\": \"left\", \"dist\": 0.05}}\n```"
        ));
        assert!(!holds(
            r#"{"action": "push", "args": {"side": "right", "dist_m": 0.05}}"#
        ));
        assert!(holds(
            r#"{"tool_calls": [{"function": {"name": "push", "arguments": "{\"side\":\"left\",\"dist_m\":0.05}"}}]}"#
        ));
        assert!(!holds("not json"));
        let other = json!({"scene": "b"});
        assert!(reply_holds(
            Some(r#"{"action": "reset", "args": {"scene": "b"}}"#),
            "reset",
            &other,
            None
        ));
        assert!(!reply_holds(
            Some(r#"{"action": "reset", "args": {}}"#),
            "reset",
            &other,
            None
        ));
    }

    #[test]
    fn jpeg_size_reads_the_frame_header() {
        // SOI, APP0 (length 4), SOF0 with height 2, width 3.
        let jpeg = [
            0xff, 0xd8, 0xff, 0xe0, 0x00, 0x04, 0x00, 0x00, 0xff, 0xc0, 0x00, 0x0b, 0x08, 0x00,
            0x02, 0x00, 0x03, 0x01, 0x01, 0x11, 0x00,
        ];
        assert_eq!(jpeg_size(&jpeg), Ok((3, 2)));
        assert!(jpeg_size(b"\xff\xd8").is_err());
        assert!(jpeg_size(b"GIF89a").is_err());
    }
}
