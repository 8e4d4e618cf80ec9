//! Response sources: where a planning step's reply comes from. A live run
//! and a replay are the same engine with different sources.

use std::collections::BTreeMap;
use std::path::Path;

use cleartrace_schemas::{
    Action, CacheStatus, ChatMessage, DetectedObject, Feedback, PlannerKind, ResponseSource,
    TokenUsage, ToolCall, VlmRequest,
};
pub use cleartrace_vlm::{cache_key, CachedReply};
use cleartrace_vlm::{CacheDir, SentImage};

/// A planner reply in the VLM's JSON: the action's fields and its reason.
pub fn action_reply(action: &Action, reason: &str) -> serde_json::Value {
    let mut v = serde_json::to_value(action).unwrap_or_default();
    if let Some(m) = v.as_object_mut() {
        m.insert("reason".into(), reason.into());
    }
    v
}

/// A whole plan (the `no-replan` ablation's one reply) as the JSON array a
/// planner answers with.
pub fn plan_reply(plan: &[(Action, String)]) -> String {
    let steps: Vec<serde_json::Value> = plan.iter().map(|(a, why)| action_reply(a, why)).collect();
    serde_json::Value::Array(steps).to_string()
}

/// Everything a source may look at to answer one step.
pub struct PlanRequest<'a> {
    pub step: u32,
    /// The messages as recorded (images by hash).
    pub messages: &'a [ChatMessage],
    /// The bytes of the step's camera image (PNG).
    pub image_png: &'a [u8],
    pub objects: &'a [DetectedObject],
    pub target: &'a str,
    /// Earlier steps: the action run (if the reply was valid) and its feedback.
    pub history: &'a [(Option<Action>, Feedback)],
    /// The `no-replan` request for a whole plan.
    pub whole_plan: bool,
    /// The cache key of this request.
    pub cache_key: &'a str,
}

/// One reply, with what the exchange looked like.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    pub raw: Option<String>,
    /// Reasoning returned beside the answer (never parsed).
    pub reasoning: Option<String>,
    /// Tool calls of the reply.
    pub tool_calls: Vec<ToolCall>,
    pub latency_s: f64,
    pub usage: Option<TokenUsage>,
    pub http_status: Option<u16>,
    pub transport_error: Option<String>,
    pub attempts: u32,
    pub finish_reason: Option<String>,
    pub source: ResponseSource,
    pub cache: CacheStatus,
}

impl Reply {
    pub fn text(source: ResponseSource, raw: String) -> Reply {
        Reply {
            raw: Some(raw),
            reasoning: None,
            tool_calls: Vec::new(),
            latency_s: 0.0,
            usage: None,
            http_status: None,
            transport_error: None,
            attempts: 1,
            finish_reason: None,
            source,
            cache: CacheStatus::Bypass,
        }
    }

    pub fn failed(source: ResponseSource, error: String) -> Reply {
        Reply {
            raw: None,
            transport_error: Some(error),
            attempts: 0,
            ..Reply::text(source, String::new())
        }
    }
}

/// A source of planner replies.
pub trait Planner: Send {
    fn kind(&self) -> PlannerKind;
    /// Model and decoding parameters (no secrets): recorded, and part of the cache key.
    fn request(&self) -> VlmRequest;
    /// Free-form settings recorded in the episode header.
    fn settings(&self) -> BTreeMap<String, String> {
        BTreeMap::new()
    }
    fn respond(&mut self, req: &PlanRequest<'_>) -> Reply;
    /// Whether the planner reads the camera image, or anything derived from
    /// it (the image's hash in the prompt, the cache key). A planner that
    /// does not is asked before the frame is rendered: the engine renders
    /// and encodes it beside the skill's physics instead of before the
    /// question, and records the same bytes.
    fn reads_image(&self) -> bool {
        true
    }
}

/// A fixed list of replies, for tests: step k gets reply k.
pub struct Scripted {
    replies: Vec<Option<String>>,
    next: usize,
}

impl Scripted {
    pub fn new(replies: Vec<String>) -> Scripted {
        Scripted {
            replies: replies.into_iter().map(Some).collect(),
            next: 0,
        }
    }

    /// Replies where `None` is a step at which no reply arrives.
    pub fn with_gaps(replies: Vec<Option<String>>) -> Scripted {
        Scripted { replies, next: 0 }
    }

    /// The recorded actions of an episode as replies, step by step (a
    /// rejected reply is a step without one): the recording open loop.
    pub fn recorded_actions(ep: &cleartrace_record::Episode) -> Scripted {
        Scripted::with_gaps(
            ep.steps
                .iter()
                .map(|s| {
                    s.action
                        .action
                        .as_ref()
                        .map(|a| action_reply(a, &s.action.reason).to_string())
                })
                .collect(),
        )
    }

    /// One reply per non-blank line of a file (a JSON string, or the raw
    /// line); at most [`crate::planners::SCRIPT_MAX_BYTES`], at least one reply.
    pub fn from_file(path: &Path) -> Result<Scripted, ScriptError> {
        let text = cleartrace_record::durable::read_bounded_text(
            path,
            crate::planners::SCRIPT_MAX_BYTES,
            "script",
        )?;
        let replies: Vec<String> = text
            .lines()
            .filter(|l| !l.trim().is_empty())
            .map(|l| serde_json::from_str::<String>(l).unwrap_or_else(|_| l.to_string()))
            .collect();
        if replies.is_empty() {
            return Err(ScriptError::Empty(path.to_path_buf()));
        }
        Ok(Scripted::new(replies))
    }
}

impl Planner for Scripted {
    fn kind(&self) -> PlannerKind {
        PlannerKind::Scripted
    }
    fn reads_image(&self) -> bool {
        false
    }
    fn request(&self) -> VlmRequest {
        VlmRequest {
            model: Some("scripted".into()),
            ..Default::default()
        }
    }
    fn respond(&mut self, _req: &PlanRequest<'_>) -> Reply {
        let r = match self.replies.get(self.next) {
            Some(Some(r)) => Reply::text(ResponseSource::Scripted, r.clone()),
            Some(None) => Reply::failed(
                ResponseSource::Scripted,
                format!("no reply at step {}", self.next),
            ),
            None => Reply::failed(
                ResponseSource::Scripted,
                format!("script exhausted after {} replies", self.replies.len()),
            ),
        };
        self.next += 1;
        r
    }
}

/// Why a script of replies could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ScriptError {
    #[error(transparent)]
    Read(#[from] cleartrace_record::RecordError),
    #[error("{}: the script is empty; give one reply per line", .0.display())]
    Empty(std::path::PathBuf),
}

/// Why a reply cache directory could not be used.
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error("{}: --cache is a file; it must be a directory of cached replies (or not exist yet)", .0.display())]
    NotADirectory(std::path::PathBuf),
    #[error("{}: cannot list the cache: {source}", path.display())]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("{}: cache entry is {len} bytes, over the {} byte limit", path.display(), crate::planners::CACHE_ENTRY_MAX_BYTES)]
    EntryTooLarge { path: std::path::PathBuf, len: u64 },
    #[error(transparent)]
    Load(#[from] cleartrace_vlm::VlmError),
}

/// What to do when the cache has no reply for a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MissPolicy {
    /// The step gets no reply (a transport error `cache miss`).
    Fail,
    /// Ask the inner source and store its reply.
    Live,
    /// Serve the reply recorded for the same step index, whatever the prompt.
    Sequential,
}

/// A content-addressed reply cache: a directory of `<key>.json` files, or
/// the replies of a recording.
pub struct Cache {
    by_key: BTreeMap<String, CachedReply>,
    by_step: BTreeMap<u32, CachedReply>,
    dir: Option<CacheDir>,
    policy: MissPolicy,
    inner: Option<Box<dyn Planner>>,
    request: VlmRequest,
}

impl Cache {
    pub fn new(policy: MissPolicy, inner: Option<Box<dyn Planner>>, request: VlmRequest) -> Cache {
        Cache {
            by_key: BTreeMap::new(),
            by_step: BTreeMap::new(),
            dir: None,
            policy,
            inner,
            request,
        }
    }

    /// Loads every `*.json` reply of `dir` (created if missing); live replies
    /// are stored there, with their request and image, in the format
    /// `cleartrace proxy vlm` reads and writes.
    pub fn with_dir(mut self, dir: &Path) -> Result<Cache, CacheError> {
        let d = CacheDir::open(dir)?;
        for r in d.load()? {
            self.insert(r);
        }
        self.dir = Some(d);
        Ok(self)
    }

    /// The replies recorded in an episode: every recording is a cache.
    pub fn add_episode(&mut self, steps: &[cleartrace_schemas::StepRecord]) {
        for st in steps {
            // Steps without a request, or whose request got no reply, are not cached.
            if st.vlm.source == ResponseSource::None
                || st.prompt.messages.is_empty()
                || st.vlm.raw_reply.is_none()
            {
                continue;
            }
            self.insert(CachedReply {
                usage: st.vlm.usage,
                finish_reason: st.vlm.finish_reason.clone(),
                reasoning: st.vlm.reasoning.clone(),
                tool_calls: st.vlm.tool_calls.clone(),
                ..CachedReply::new(
                    st.vlm.cache_key.clone(),
                    st.vlm.step,
                    st.vlm.raw_reply.clone(),
                )
            });
        }
    }

    pub fn insert(&mut self, r: CachedReply) {
        self.by_step.entry(r.step).or_insert_with(|| r.clone());
        self.by_key.insert(r.key.clone(), r);
    }

    pub fn len(&self) -> usize {
        self.by_key.len()
    }

    pub fn is_empty(&self) -> bool {
        self.by_key.is_empty()
    }
}

impl Planner for Cache {
    fn kind(&self) -> PlannerKind {
        self.inner
            .as_ref()
            .map(|i| i.kind())
            .unwrap_or(PlannerKind::Vlm)
    }
    fn request(&self) -> VlmRequest {
        self.request.clone()
    }
    fn settings(&self) -> BTreeMap<String, String> {
        self.inner
            .as_ref()
            .map(|i| i.settings())
            .unwrap_or_default()
    }
    fn respond(&mut self, req: &PlanRequest<'_>) -> Reply {
        let hit = |c: &CachedReply, status| Reply {
            raw: c.raw_reply.clone(),
            reasoning: c.reasoning.clone(),
            tool_calls: c.tool_calls.clone(),
            usage: c.usage,
            finish_reason: c.finish_reason.clone(),
            cache: status,
            attempts: 0,
            ..Reply::text(ResponseSource::Cache, String::new())
        };
        if let Some(c) = self.by_key.get(req.cache_key) {
            return hit(c, CacheStatus::Hit);
        }
        match self.policy {
            MissPolicy::Fail => Reply {
                cache: CacheStatus::Miss,
                ..Reply::failed(
                    ResponseSource::Cache,
                    format!("cache miss for key {}", req.cache_key),
                )
            },
            MissPolicy::Sequential => match self.by_step.get(&req.step) {
                Some(c) => hit(c, CacheStatus::Miss),
                None => Reply {
                    cache: CacheStatus::Miss,
                    ..Reply::failed(
                        ResponseSource::Cache,
                        format!("no cached reply for step {}", req.step),
                    )
                },
            },
            MissPolicy::Live => {
                let Some(inner) = self.inner.as_mut() else {
                    return Reply {
                        cache: CacheStatus::Miss,
                        ..Reply::failed(
                            ResponseSource::Cache,
                            "cache miss and no live source".into(),
                        )
                    };
                };
                let mut r = inner.respond(req);
                r.cache = CacheStatus::Miss;
                if r.raw.is_some() {
                    let c = CachedReply {
                        usage: r.usage,
                        finish_reason: r.finish_reason.clone(),
                        reasoning: r.reasoning.clone(),
                        tool_calls: r.tool_calls.clone(),
                        request: Some(VlmRequest {
                            endpoint: None,
                            ..self.request.clone()
                        }),
                        messages: req.messages.to_vec(),
                        recorded_unix_ns: Some(unix_ns()),
                        latency_s: Some(r.latency_s),
                        ..CachedReply::new(req.cache_key, req.step, r.raw.clone())
                    };
                    if let Some(dir) = &self.dir {
                        let images = image_of(req);
                        if let Err(e) = dir.store(&c, &images) {
                            // The step still gets its reply; the next run asks again.
                            eprintln!("warning: reply not cached: {e}");
                        }
                    }
                    self.insert(c);
                }
                r
            }
        }
    }
}

fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos().min(u128::from(u64::MAX)) as u64)
        .unwrap_or(0)
}

/// The step's camera image under the hash its messages name.
fn image_of(req: &PlanRequest<'_>) -> Vec<SentImage> {
    req.messages
        .iter()
        .flat_map(|m| &m.content)
        .find_map(|p| match p {
            cleartrace_schemas::ContentPart::ImageUrl {
                image_sha256,
                media_type,
            } => Some(SentImage {
                sha256: image_sha256.clone(),
                media_type: media_type.clone(),
                data: req.image_png.to_vec(),
            }),
            _ => None,
        })
        .into_iter()
        .collect()
}

/// Corrupts a fraction of another source's replies, deterministically from
/// a seed: malformed JSON, the wrong side, an unknown object, an argument
/// out of range. Exercises recovery and the failure taxonomy.
pub struct FaultInjection {
    inner: Box<dyn Planner>,
    rate: f64,
    rng: cleartrace_sim::SplitMix64,
    seed: u64,
}

impl FaultInjection {
    pub fn new(inner: Box<dyn Planner>, rate: f64, seed: u64) -> FaultInjection {
        FaultInjection {
            inner,
            rate: rate.clamp(0.0, 1.0),
            rng: cleartrace_sim::SplitMix64::new(seed ^ 0xfa17),
            seed,
        }
    }
}

impl Planner for FaultInjection {
    fn kind(&self) -> PlannerKind {
        PlannerKind::FaultInjected
    }
    fn reads_image(&self) -> bool {
        self.inner.reads_image()
    }
    fn request(&self) -> VlmRequest {
        self.inner.request()
    }
    fn settings(&self) -> BTreeMap<String, String> {
        let mut s = self.inner.settings();
        s.insert("fault.rate".into(), self.rate.to_string());
        s.insert("fault.seed".into(), self.seed.to_string());
        s.insert(
            "fault.inner".into(),
            format!("{:?}", self.inner.kind()).to_lowercase(),
        );
        s
    }
    fn respond(&mut self, req: &PlanRequest<'_>) -> Reply {
        let mut r = self.inner.respond(req);
        let roll = self.rng.unit_f64();
        let which = self.rng.next_u64() % 4;
        if roll >= self.rate {
            return r;
        }
        let Some(raw) = r.raw.clone() else { return r };
        let mutated = match which {
            0 => raw.chars().take(raw.chars().count() / 2).collect::<String>(),
            1 => {
                if raw.contains("\"left\"") {
                    raw.replace("\"left\"", "\"right\"")
                } else if raw.contains("\"right\"") {
                    raw.replace("\"right\"", "\"left\"")
                } else {
                    raw.replace("\"center\"", "\"left\"")
                }
            }
            2 => serde_json::json!({"action": "move_to", "args": {"name": "banana"}, "reason": "injected fault: an object that is not there"}).to_string(),
            _ => serde_json::json!({"action": "push", "args": {"side": "center", "dist_m": 3.0}, "reason": "injected fault: out of range"}).to_string(),
        };
        r.raw = Some(mutated);
        r
    }
}
