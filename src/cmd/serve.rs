//! `cleartrace serve mcp`: the skill library as Model Context Protocol tools
//! over stdio (the official Rust SDK), every call recorded as a planning step.
//! stdout carries protocol messages only; logs go to stderr.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use base64::Engine as _;
use cleartrace_replay::engine::{EngineConfig, Session};
use cleartrace_replay::source::{PlanRequest, Planner, Reply};
use cleartrace_schemas::reply::Parsed;
use cleartrace_schemas::{
    Action, ErrorCode, Method, PlannerKind, SceneConfig, Side, Source, StepError, VlmRequest,
};
use rmcp::handler::server::router::tool::ToolRouter;
use rmcp::handler::server::wrapper::Parameters;
use rmcp::model::{CallToolResult, ContentBlock, ServerCapabilities, ServerConfig};
use rmcp::{tool, tool_handler, tool_router, ErrorData, ServerHandler, ServiceExt};
use serde::Deserialize;

use crate::exit;

#[derive(Debug, clap::Args)]
pub struct McpArgs {
    /// The scene to start with (Clutter-Bench JSON).
    #[arg(long, default_value = "fixtures/clutter-bench/mug-l2-00.json")]
    pub scene: PathBuf,
    /// Record the episode here; later episodes (after `reset` or success) get `-1`, `-2`, ... suffixes.
    #[arg(long, conflicts_with = "record_dir")]
    pub record: Option<PathBuf>,
    /// Record each episode as `episode-NNN.mcap` in this directory.
    #[arg(long)]
    pub record_dir: Option<PathBuf>,
    /// Directory of bundled scenes that `reset` picks from.
    #[arg(long, default_value = "fixtures/clutter-bench")]
    pub scenes: PathBuf,
}

/// The planner an MCP episode records: the client, outside cleartrace.
struct McpClient;

impl Planner for McpClient {
    fn kind(&self) -> PlannerKind {
        PlannerKind::External
    }
    fn request(&self) -> VlmRequest {
        VlmRequest {
            model: Some("mcp-client".into()),
            ..Default::default()
        }
    }
    fn respond(&mut self, _req: &PlanRequest<'_>) -> Reply {
        Reply::failed(
            cleartrace_schemas::ResponseSource::Mcp,
            "the MCP client drives this episode".into(),
        )
    }
}

struct State {
    session: Option<Session>,
    scene: SceneConfig,
    episode: u32,
    record: Option<PathBuf>,
    record_dir: Option<PathBuf>,
    scenes: PathBuf,
}

impl State {
    fn path(&self) -> PathBuf {
        match (&self.record, &self.record_dir) {
            (Some(p), _) if self.episode == 0 => p.clone(),
            (Some(p), _) => {
                let stem = p
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_else(|| "episode".into());
                p.with_file_name(format!("{stem}-{}.mcap", self.episode))
            }
            (None, Some(d)) => d.join(format!("episode-{:03}.mcap", self.episode)),
            (None, None) => std::env::temp_dir().join(format!(
                "cleartrace-mcp-{}-{}.mcap",
                std::process::id(),
                self.episode
            )),
        }
    }

    fn start(&mut self) -> Result<(), String> {
        let mut cfg = EngineConfig::new(
            Method::Full,
            format!("mcp/{}-{}", self.scene.scene_id, self.episode),
        );
        cfg.source = Source::Sim;
        cfg.created_unix_ns = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
        let path = self.path();
        let s = Session::start(&self.scene, &McpClient, &cfg, &path).map_err(|e| e.to_string())?;
        eprintln!(
            "cleartrace mcp: recording {} to {}",
            self.scene.scene_id,
            path.display()
        );
        self.session = Some(s);
        Ok(())
    }

    fn finish(&mut self, why: &str) {
        if let Some(s) = self.session.take() {
            match s.finish(why) {
                Ok(Some(summary)) => eprintln!(
                    "cleartrace mcp: {} closed ({} steps): {why}",
                    summary.path.display(),
                    summary.steps
                ),
                Ok(None) => {}
                Err(e) => eprintln!("cleartrace mcp: error closing the episode: {e}"),
            }
            self.episode += 1;
        }
    }
}

#[derive(Clone)]
pub struct SkillServer {
    state: Arc<Mutex<State>>,
    #[allow(dead_code)] // read by the tool_handler macro
    tool_router: ToolRouter<Self>,
}

#[derive(Debug, Deserialize, schemars::JsonSchema)]
pub struct StrokeArgs {
    /// Side of the obstacle's centroid to approach from.
    pub side: Side,
    /// Stroke length in metres, 0 < dist_m <= 0.2.
    pub dist_m: f64,
    /// Why (recorded with the step).
    #[serde(default)]
    pub reason: Option<String>,
}

#[derive(Debug, Deserialize, schemars::JsonSchema)]
pub struct MoveToArgs {
    /// Name of an object in the scene.
    pub name: String,
    #[serde(default)]
    pub reason: Option<String>,
}

#[derive(Debug, Deserialize, schemars::JsonSchema)]
pub struct HeightArgs {
    /// Vertical distance in metres, 0 < height_m <= 0.3 (lift: 0.1 when omitted).
    #[serde(default)]
    pub height_m: Option<f64>,
    #[serde(default)]
    pub reason: Option<String>,
}

#[derive(Debug, Deserialize, schemars::JsonSchema)]
pub struct ReasonArgs {
    #[serde(default)]
    pub reason: Option<String>,
}

#[derive(Debug, Deserialize, schemars::JsonSchema)]
pub struct ResetArgs {
    /// A bundled Clutter-Bench scene by target (`mug`), level (1-3) and index (0-9)...
    #[serde(default)]
    pub target: Option<String>,
    #[serde(default)]
    pub level: Option<u8>,
    #[serde(default)]
    pub index: Option<u32>,
    /// ...or a scene file.
    #[serde(default)]
    pub file: Option<String>,
}

/// A `reset` file, which an agent chooses: a relative path that stays in
/// the `--scenes` directory (through links too), naming a regular file.
///
/// Every refusal reads the same, whether the path is malformed, names
/// nothing, or leads (through a link) to something outside that exists: an
/// agent learns nothing about the file system beyond the scenes directory.
fn scene_in(dir: &Path, file: &str) -> Result<PathBuf, String> {
    let refused = || {
        format!(
            "file {file:?} is not a scene file in the scenes directory {} (a relative path to a regular file inside it)",
            dir.display()
        )
    };
    let rel = Path::new(file);
    let plain = rel
        .components()
        .all(|c| matches!(c, std::path::Component::Normal(_)));
    if !plain || file.is_empty() {
        return Err(refused());
    }
    let (Ok(path), Ok(dir)) = (dir.join(rel).canonicalize(), dir.canonicalize()) else {
        return Err(refused());
    };
    // A FIFO or a device would block the server in `open`, or never end.
    if !path.starts_with(&dir) || !std::fs::metadata(&path).is_ok_and(|m| m.is_file()) {
        return Err(refused());
    }
    Ok(path)
}

fn text(s: impl Into<String>) -> ContentBlock {
    ContentBlock::text(s)
}

impl SkillServer {
    fn run(&self, action: Action, reason: Option<String>) -> Result<CallToolResult, ErrorData> {
        let mut st = self
            .state
            .lock()
            .map_err(|_| ErrorData::internal_error("state poisoned", None))?;
        if st.session.is_none() {
            st.start().map_err(|e| ErrorData::internal_error(e, None))?;
        }
        let reason = reason.unwrap_or_default();
        let mut raw = serde_json::to_value(&action).unwrap_or_default();
        raw["reason"] = reason.clone().into();
        let names = st
            .session
            .as_ref()
            .map(|s| s.object_names())
            .unwrap_or_default();
        let parsed = match (&action, action.check_bounds()) {
            (_, Err(e)) => Err(StepError {
                code: ErrorCode::OutOfRange,
                message: format!("invalid args: {e}"),
            }),
            (Action::MoveTo { name }, _) if !names.contains(name) => Err(StepError {
                code: ErrorCode::UnknownObject,
                message: format!(
                    "invalid args: name {name:?} is not in the scene ({})",
                    names.join(", ")
                ),
            }),
            _ => Ok(Parsed {
                action,
                reason,
                warnings: Vec::new(),
            }),
        };
        let session = st
            .session
            .as_mut()
            .ok_or_else(|| ErrorData::internal_error("no episode", None))?;
        let outcome = session
            .act(parsed, raw.to_string())
            .map_err(|e| ErrorData::internal_error(e.to_string(), None))?;
        let succeeded = session.succeeded();
        let f = &outcome.feedback;
        let feedback = serde_json::json!({"action": f.action, "success": f.success, "error": f.error, "message": f.message, "episode_success": succeeded});
        if succeeded {
            st.finish("target lifted and held");
        } else if !outcome.knocked_out.is_empty() {
            st.finish("an object left the workspace");
        }
        let content = vec![text(feedback.to_string())];
        Ok(if f.success {
            CallToolResult::success(content)
        } else {
            CallToolResult::error(content)
        })
    }
}

#[tool_router]
impl SkillServer {
    fn new(state: State) -> SkillServer {
        SkillServer {
            state: Arc::new(Mutex::new(state)),
            tool_router: Self::tool_router(),
        }
    }

    #[tool(
        description = "The camera image (PNG) and the detected objects with their poses (world frame, metres)."
    )]
    fn observe(&self) -> Result<CallToolResult, ErrorData> {
        let mut st = self
            .state
            .lock()
            .map_err(|_| ErrorData::internal_error("state poisoned", None))?;
        if st.session.is_none() {
            st.start().map_err(|e| ErrorData::internal_error(e, None))?;
        }
        let session = st
            .session
            .as_ref()
            .ok_or_else(|| ErrorData::internal_error("no episode", None))?;
        let (obs, image) = session.observe();
        let objects = serde_json::json!({"target": st.scene.target.name, "step": session.steps(), "objects": obs.objects});
        Ok(CallToolResult::success(vec![
            ContentBlock::image(
                base64::engine::general_purpose::STANDARD.encode(&image.data),
                "image/png",
            ),
            text(objects.to_string()),
        ]))
    }

    #[tool(
        description = "Approach the obstacle nearest the target from `side` and push it away from the target by `dist_m` (0 < dist_m <= 0.2)."
    )]
    fn push(&self, Parameters(a): Parameters<StrokeArgs>) -> Result<CallToolResult, ErrorData> {
        self.run(
            Action::Push {
                side: a.side,
                dist_m: a.dist_m,
            },
            a.reason,
        )
    }

    #[tool(
        description = "Hook the obstacle nearest the target from `side` and pull it toward the robot base by `dist_m` (0 < dist_m <= 0.2)."
    )]
    fn pull(&self, Parameters(a): Parameters<StrokeArgs>) -> Result<CallToolResult, ErrorData> {
        self.run(
            Action::Pull {
                side: a.side,
                dist_m: a.dist_m,
            },
            a.reason,
        )
    }

    #[tool(description = "Hover the hand above the named object.")]
    fn move_to(&self, Parameters(a): Parameters<MoveToArgs>) -> Result<CallToolResult, ErrorData> {
        self.run(Action::MoveTo { name: a.name }, a.reason)
    }

    #[tool(description = "Raise the hand by `height_m` (0 < height_m <= 0.3, default 0.1).")]
    fn lift(&self, Parameters(a): Parameters<HeightArgs>) -> Result<CallToolResult, ErrorData> {
        self.run(
            Action::Lift {
                height_m: a.height_m.unwrap_or(0.1),
            },
            a.reason,
        )
    }

    #[tool(description = "Lower the hand by `height_m` (0 < height_m <= 0.3).")]
    fn lower(&self, Parameters(a): Parameters<HeightArgs>) -> Result<CallToolResult, ErrorData> {
        match a.height_m {
            Some(h) => self.run(Action::Lower { height_m: h }, a.reason),
            None => Ok(CallToolResult::error(vec![text(
                "invalid args: height_m is missing",
            )])),
        }
    }

    #[tool(
        description = "Grasp the target with the dexterous hand (GeoGrasp controller), lift it and hold it."
    )]
    fn grasp(&self, Parameters(a): Parameters<ReasonArgs>) -> Result<CallToolResult, ErrorData> {
        self.run(Action::Grasp {}, a.reason)
    }

    #[tool(description = "Return the arm to its home configuration.")]
    fn initarm(&self, Parameters(a): Parameters<ReasonArgs>) -> Result<CallToolResult, ErrorData> {
        self.run(Action::InitArm {}, a.reason)
    }

    #[tool(description = "Open the hand to its home configuration.")]
    fn inithand(&self, Parameters(a): Parameters<ReasonArgs>) -> Result<CallToolResult, ErrorData> {
        self.run(Action::InitHand {}, a.reason)
    }

    #[tool(
        description = "End the episode and start a new one: a bundled scene by target, level and index, or a scene file."
    )]
    fn reset(&self, Parameters(a): Parameters<ResetArgs>) -> Result<CallToolResult, ErrorData> {
        let mut st = self
            .state
            .lock()
            .map_err(|_| ErrorData::internal_error("state poisoned", None))?;
        let path = match (&a.file, &a.target) {
            (Some(f), _) => match scene_in(&st.scenes, f) {
                Ok(p) => p,
                Err(e) => {
                    return Ok(CallToolResult::error(vec![text(format!(
                        "invalid args: {e}"
                    ))]))
                }
            },
            (None, Some(t)) if cleartrace_schemas::check_file_name(t).is_err() => {
                return Ok(CallToolResult::error(vec![text(format!(
                    "invalid args: target {t:?} is not an object name"
                ))]))
            }
            (None, Some(t)) => {
                let file = format!(
                    "{t}-l{}-{:02}.json",
                    a.level.unwrap_or(1),
                    a.index.unwrap_or(0)
                );
                match scene_in(&st.scenes, &file) {
                    Ok(p) => p,
                    Err(e) => {
                        return Ok(CallToolResult::error(vec![text(format!(
                        "invalid args: no bundled scene for target {t:?}, level {}, index {}: {e}",
                        a.level.unwrap_or(1),
                        a.index.unwrap_or(0)
                    ))]))
                    }
                }
            }
            (None, None) => {
                return Ok(CallToolResult::error(vec![text(
                    "invalid args: give target (with level and index) or file",
                )]))
            }
        };
        let scene = match cleartrace_sim::bench::read_scene(&path) {
            Ok(s) => s,
            Err(e) => {
                return Ok(CallToolResult::error(vec![text(format!(
                    "invalid args: {e}"
                ))]))
            }
        };
        st.finish("reset");
        st.scene = scene;
        st.start().map_err(|e| ErrorData::internal_error(e, None))?;
        Ok(CallToolResult::success(vec![text(
            serde_json::json!({"scene": st.scene.scene_id, "target": st.scene.target.name})
                .to_string(),
        )]))
    }
}

#[tool_handler]
impl ServerHandler for SkillServer {
    fn get_info(&self) -> ServerConfig {
        ServerConfig::new(ServerCapabilities::builder().enable_tools().build())
            .with_instructions("cleartrace: a simulated xArm7 with a dexterous hand at a cluttered table. Observe, clear obstacles with push and pull, then grasp the target. Every call is recorded.")
    }
}

pub fn mcp(args: McpArgs) -> Result<u8> {
    let scene = cleartrace_sim::bench::read_scene(&args.scene)?;
    // One server per recording directory: two would write the same episode files.
    let _lock = match &args.record_dir {
        Some(d) => {
            std::fs::create_dir_all(d)
                .with_context(|| format!("{}: cannot create", d.display()))?;
            Some(cleartrace_record::durable::DirLock::acquire(d)?)
        }
        None => None,
    };
    let state = State {
        session: None,
        scene,
        episode: 0,
        record: args.record.clone(),
        record_dir: args.record_dir.clone(),
        scenes: args.scenes.clone(),
    };
    let server = SkillServer::new(state);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let state = server.state.clone();
    rt.block_on(async move {
        let service = server
            .serve(rmcp::transport::stdio())
            .await
            .context("MCP handshake failed")?;
        let _ = service.waiting().await;
        anyhow::Ok(())
    })?;
    if let Ok(mut st) = state.lock() {
        st.finish("the client disconnected");
    }
    Ok(exit::OK)
}

#[cfg(test)]
mod tests {
    use super::scene_in;

    #[test]
    fn reset_files_stay_in_the_scenes_directory() {
        let dir = std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/fixtures/clutter-bench"
        ));
        assert!(scene_in(dir, "mug-l1-00.json").is_ok());
        for bad in [
            "../format/success.mcap",
            "/etc/passwd",
            "./mug-l1-00.json",
            "",
        ] {
            assert!(scene_in(dir, bad).is_err(), "{bad:?} accepted");
        }
    }

    /// Through a link inside the scenes directory, a file outside that
    /// exists and one that does not get the same refusal; a FIFO is refused
    /// without being opened (opening it would block).
    #[cfg(unix)]
    #[test]
    fn refusals_say_nothing_of_what_exists_outside_and_never_block() {
        let outside = tempfile::tempdir().unwrap();
        std::fs::write(outside.path().join("secret"), "x").unwrap();
        let scenes = tempfile::tempdir().unwrap();
        std::os::unix::fs::symlink(outside.path(), scenes.path().join("rootlink")).unwrap();
        let msg = |f: &str| scene_in(scenes.path(), f).unwrap_err().replace(f, "FILE");
        let exists = msg("rootlink/secret");
        assert_eq!(exists, msg("rootlink/no-such-file"));
        assert_eq!(exists, msg("no-such-file"));
        assert_eq!(exists, msg("../x"));
        std::fs::create_dir(scenes.path().join("sub")).unwrap();
        assert_eq!(exists, msg("sub"));
        let fifo = scenes.path().join("pipe.json");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        assert_eq!(exists, msg("pipe.json"));
    }
}
