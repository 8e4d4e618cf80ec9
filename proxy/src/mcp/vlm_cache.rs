//! The VLM exchanges of a `cleartrace proxy vlm` cache directory, and the
//! join of a tool call with the exchange that produced it.
//!
//! Contract (docs/PROXY.md): `DIR/<key>.json` per exchange with `key`,
//! `step`, `raw_reply`, optional `usage`, `finish_reason`, `request`,
//! `messages` (images as `image_url` parts by SHA-256), `reasoning` and
//! `recorded_unix_ns`; the image bytes in `DIR/images/<sha256>`.

use std::collections::{BTreeMap, BTreeSet};
use std::ffi::OsString;
use std::io::Read;
use std::path::{Path, PathBuf};

use cleartrace_schemas::reply::extract_json;
use cleartrace_schemas::{sha256_hex, Action, CacheStatus, ChatMessage, ContentPart, Image};
use cleartrace_vlm::{read_entry, read_served, CachedReply, MAX_IMAGE_BYTES};
use serde_json::{Map, Value};

use crate::mcp::call::skill_of;
use crate::mcp::observe::{image_of, Evidence};

/// An exchange of the cache, as `proxy vlm` and `record --cache` write it.
pub(crate) type Exchange = CachedReply;

struct Entry {
    exchange: Exchange,
    /// When the reply was received: `recorded_unix_ns`, else the file's modification time.
    t_unix_ns: u64,
    /// The request's image hashes and text, for the evidence of a join.
    images: BTreeSet<String>,
    text: String,
}

/// One time an exchange was answered: a line of `served/`, or (for caches
/// without that log) the entry itself when it was received.
#[derive(Debug, Clone)]
pub(crate) struct Served {
    pub t_unix_ns: u64,
    pub key: String,
    /// Hit or miss at the proxy; `None` when only the entry is known.
    pub cache: Option<CacheStatus>,
    pub session: Option<String>,
    /// Request received to answer sent, measured by `proxy vlm`.
    pub latency_s: Option<f64>,
}

/// The exchange that produced a call, with the image of its request.
#[derive(Debug, Clone)]
pub(crate) struct Joined {
    pub exchange: Exchange,
    pub served: Served,
    /// The last image of the request, when its bytes are in `DIR/images`.
    pub image: Option<Image>,
    /// Why the request's image could not be attached, if it has one.
    pub image_problem: Option<String>,
}

/// The outcome of a join.
#[derive(Debug, Clone)]
pub(crate) enum Join {
    /// No exchange holds the call.
    None,
    Joined(Box<Joined>),
    /// More than one exchange fits: none is taken.
    Ambiguous {
        keys: Vec<String>,
        reason: String,
    },
}

/// What the join of one call knows of its session.
pub(crate) struct Session<'a> {
    /// This agent's session id (`X-Cleartrace-Session`).
    pub id: &'a str,
    /// What each earlier tool result of this session showed, in order.
    pub seen: &'a [Evidence],
    /// When the exchange joined with the previous step was answered: an
    /// exchange answered then or before belongs to an earlier step.
    pub after_unix_ns: u64,
    /// When this connection started: a logged answer from before it was
    /// given to another run (a live run, when this one is offline).
    pub started_unix_ns: u64,
}

/// The exchanges of a cache directory, read again for new files at every join.
pub(crate) struct VlmCache {
    dir: PathBuf,
    seen: BTreeSet<OsString>,
    entries: BTreeMap<String, Entry>,
}

impl VlmCache {
    pub(crate) fn open(dir: &Path) -> Result<VlmCache, String> {
        if !dir.is_dir() {
            return Err("is not a directory".into());
        }
        let mut c = VlmCache {
            dir: dir.to_path_buf(),
            seen: BTreeSet::new(),
            entries: BTreeMap::new(),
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
                    self.seen.insert(name);
                    let (images, text) = request_content(&exchange.messages);
                    let key = exchange.key.clone();
                    let e = Entry {
                        exchange,
                        t_unix_ns,
                        images,
                        text,
                    };
                    // Two files of one key: the later file name wins, as in `by_key`.
                    self.entries.insert(key, e);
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

    /// Every answer of an exchange in the cache: the `served/` log, and
    /// entries the log does not name, at the time they were received.
    fn served(&self) -> Vec<Served> {
        let mut out: Vec<Served> = read_served(&self.dir)
            .into_iter()
            .filter(|s| self.entries.contains_key(&s.key))
            .map(|s| Served {
                t_unix_ns: s.t_unix_ns,
                cache: Some(if s.cache == "hit" {
                    CacheStatus::Hit
                } else {
                    CacheStatus::Miss
                }),
                key: s.key,
                session: s.session,
                latency_s: Some(s.latency_s),
            })
            .collect();
        let logged: BTreeSet<&str> = out.iter().map(|s| s.key.as_str()).collect();
        let unlogged: Vec<Served> = self
            .entries
            .values()
            .filter(|e| !logged.contains(e.exchange.key.as_str()))
            .map(|e| Served {
                t_unix_ns: e.t_unix_ns,
                key: e.exchange.key.clone(),
                cache: None,
                session: e.exchange.session.clone(),
                latency_s: e.exchange.latency_s,
            })
            .collect();
        out.extend(unlogged);
        out.sort_by(|a, b| {
            a.t_unix_ns
                .cmp(&b.t_unix_ns)
                .then_with(|| a.key.cmp(&b.key))
        });
        out
    }

    /// The exchange that asked for the call `name(arguments)` made at
    /// `call_unix_ns` by this session (docs/PROXY.md, "Joining"): among the
    /// answers given by then, after the previous step's (and, when logged,
    /// since this connection started), whose reply
    /// holds the call, those of another session are left out; of the rest,
    /// those whose request carries the latest of this session's tool
    /// results; when exchanges of more than one key still fit, the join is
    /// ambiguous.
    pub(crate) fn join(
        &mut self,
        name: &str,
        arguments: &Value,
        call_unix_ns: u64,
        session: &Session<'_>,
    ) -> Join {
        self.refresh();
        let skill = skill_of(name, arguments).ok().flatten().map(|(a, _)| a);
        let holds: BTreeSet<&str> = self
            .entries
            .values()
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
            .map(|e| e.exchange.key.as_str())
            .collect();
        let served = self.served();
        let mut fits: Vec<&Served> = served
            .iter()
            .filter(|s| holds.contains(s.key.as_str()))
            .filter(|s| s.t_unix_ns <= call_unix_ns && s.t_unix_ns > session.after_unix_ns)
            .filter(|s| s.cache.is_none() || s.t_unix_ns >= session.started_unix_ns)
            .filter(|s| s.session.as_deref().is_none_or(|id| id == session.id))
            .collect();
        if fits.is_empty() {
            return Join::None;
        }
        let mut how = Vec::new();
        if fits
            .iter()
            .any(|s| s.session.as_deref() == Some(session.id))
        {
            fits.retain(|s| s.session.as_deref() == Some(session.id));
            how.push(format!("session {}", session.id));
        }
        // The latest tool result of this session that each request carries.
        let carried = |s: &Served| -> Option<usize> {
            let e = self.entries.get(&s.key)?;
            session.seen.iter().rposition(|ev| {
                ev.images.iter().any(|h| e.images.contains(h))
                    || ev.texts.iter().any(|t| e.text.contains(t.as_str()))
            })
        };
        if let Some(best) = fits.iter().filter_map(|s| carried(s)).max() {
            fits.retain(|s| carried(s) == Some(best));
            how.push(format!(
                "the request carries tool result {} of this session",
                best + 1
            ));
        }
        let keys: BTreeSet<&str> = fits.iter().map(|s| s.key.as_str()).collect();
        if keys.len() > 1 {
            let reason = if how.is_empty() {
                "their replies all hold the call and nothing ties one of them to this session (no session header, no tool result of this session in the request)".to_string()
            } else {
                format!(
                    "their replies all hold the call and each fits by {}",
                    how.join(" and ")
                )
            };
            return Join::Ambiguous {
                keys: keys.into_iter().map(str::to_string).collect(),
                reason,
            };
        }
        // One exchange: its latest answer (the one this call followed).
        let Some(s) = fits.iter().max_by_key(|s| s.t_unix_ns) else {
            return Join::None;
        };
        let Some(entry) = self.entries.get(&s.key) else {
            return Join::None;
        };
        let exchange = entry.exchange.clone();
        let (image, image_problem) = match last_image(&exchange.messages) {
            None => (None, None),
            Some((sha, media_type)) => match load_image(&self.dir, &sha, &media_type) {
                Ok(img) => (Some(img), None),
                Err(e) => (None, Some(e)),
            },
        };
        Join::Joined(Box::new(Joined {
            exchange,
            served: (*s).clone(),
            image,
            image_problem,
        }))
    }
}

/// The image hashes and the text of a request's messages.
fn request_content(messages: &[ChatMessage]) -> (BTreeSet<String>, String) {
    let mut images = BTreeSet::new();
    let mut text = String::new();
    for m in messages {
        for p in &m.content {
            match p {
                ContentPart::ImageUrl { image_sha256, .. } => {
                    images.insert(image_sha256.clone());
                }
                ContentPart::Text { text: t } => {
                    text.push_str(t);
                    text.push('\n');
                }
            }
        }
    }
    (images, text)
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
    image_of(data, media_type)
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

    /// A cache of three agents' exchanges that all reply the same grasp,
    /// with the `served/` log of the proxy that answered them.
    fn three_agents() -> (tempfile::TempDir, Vec<String>) {
        let d = tempfile::tempdir().unwrap();
        let grasp = r#"{"action": "grasp", "args": {"target": "mug"}}"#;
        let mut keys = Vec::new();
        let mut served = String::new();
        for (i, who) in ["a", "b", "c"].iter().enumerate() {
            let key = format!("{i}").repeat(64);
            let seen = format!("{{\"objects\": \"scene of agent {who}, seen\"}}");
            let x = json!({
                "key": key, "step": i, "raw_reply": grasp,
                "messages": [{"role": "user", "content": [{"type": "text", "text": format!("Observed: {seen}")}]}],
                "recorded_unix_ns": 100 + i, "latency_s": 0.5,
            });
            std::fs::write(d.path().join(format!("{key}.json")), x.to_string()).unwrap();
            let session = if *who == "c" {
                Value::Null
            } else {
                json!(format!("agent-{who}"))
            };
            served.push_str(&format!(
                "{}\n",
                json!({"t_unix_ns": 100 + i, "key": key, "cache": "live", "session": session, "latency_s": 0.25})
            ));
            keys.push(key);
        }
        std::fs::create_dir_all(d.path().join("served")).unwrap();
        std::fs::write(d.path().join("served/1-1.jsonl"), served).unwrap();
        (d, keys)
    }

    fn evidence(text: &str) -> Evidence {
        Evidence {
            images: BTreeSet::new(),
            texts: vec![text.to_string()],
        }
    }

    #[test]
    fn joins_take_the_session_and_the_evidence_and_never_guess() {
        let (d, keys) = three_agents();
        let mut c = VlmCache::open(d.path()).unwrap();
        let args = json!({"target": "mug"});
        let session = |id, seen| Session {
            id,
            seen,
            after_unix_ns: 0,
            started_unix_ns: 0,
        };
        // By the session header alone.
        match c.join("grasp", &args, 1_000, &session("agent-b", &[])) {
            Join::Joined(j) => {
                assert_eq!(j.exchange.key, keys[1]);
                assert_eq!(j.served.latency_s, Some(0.25));
                assert_eq!(j.served.cache, Some(CacheStatus::Miss));
            }
            other => panic!("{other:?}"),
        }
        // No header (agent c): by what its tools returned.
        let seen = [evidence(r#"{"objects": "scene of agent c, seen"}"#)];
        match c.join("grasp", &args, 1_000, &session("mcp-c", &seen)) {
            Join::Joined(j) => assert_eq!(j.exchange.key, keys[2]),
            other => panic!("{other:?}"),
        }
        // Neither: the one answer no other session claims, by ordering alone
        // (docs/PROXY.md: an agent without the header and without evidence).
        match c.join("grasp", &args, 1_000, &session("mcp-x", &[])) {
            Join::Joined(j) => assert_eq!(j.exchange.key, keys[2]),
            other => panic!("{other:?}"),
        }
        // An answer after the call, or not after the previous step's, is
        // not this step's.
        let early = Session {
            id: "agent-b",
            seen: &[],
            after_unix_ns: 102,
            started_unix_ns: 0,
        };
        assert!(matches!(c.join("grasp", &args, 1_000, &early), Join::None));
        assert!(matches!(
            c.join("grasp", &args, 50, &session("agent-b", &[])),
            Join::None
        ));
    }

    #[test]
    fn two_exchanges_that_fit_alike_are_ambiguous() {
        let (d, keys) = three_agents();
        // Drop the log and the sessions: only the entries, all alike.
        std::fs::remove_dir_all(d.path().join("served")).unwrap();
        let mut c = VlmCache::open(d.path()).unwrap();
        let s = Session {
            id: "mcp-z",
            seen: &[],
            after_unix_ns: 0,
            started_unix_ns: 0,
        };
        match c.join("grasp", &json!({"target": "mug"}), 1_000, &s) {
            Join::Ambiguous { keys: k, reason } => {
                assert_eq!(k, keys);
                assert!(reason.contains("nothing ties"), "{reason}");
            }
            other => panic!("{other:?}"),
        }
    }
}
