//! `cleartrace proxy mcp`: a recording proxy in front of a user's own MCP
//! server on the stdio transport (newline-delimited JSON-RPC 2.0).
//!
//! The proxy starts the server as a child process and copies bytes both
//! ways as they arrive, each direction on its own thread; the server's
//! stderr is inherited. A copy of every complete line goes to the recorder,
//! which pairs each `tools/call` request with its response by JSON-RPC id
//! and writes one planning step per call (docs/PROXY.md; absent parts in
//! docs/FORMAT.md). A tool result is forwarded to the client only once its
//! step is written, so whatever the client has seen survives a killed proxy.

mod call;
mod episode;
mod error;
mod lines;
mod observe;
mod vlm_cache;

use std::ffi::{OsStr, OsString};
use std::io::{Read, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, ChildStdout, Command, ExitStatus, Stdio};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::time::{Duration, Instant};

use cleartrace_record::RecordSummary;
use cleartrace_schemas::Termination;
use serde_json::Value;

pub use episode::episode_path;
pub use error::{McpError, Result};
pub use observe::ObserveMap;

use episode::{now_unix_ns, Rules, Session};
use lines::{Line, LineSplitter};
use vlm_cache::VlmCache;

/// How long the server may take to exit after the client has gone, or
/// after a stop, before it is asked (SIGTERM) and then made (SIGKILL) to.
const EXIT_GRACE: Duration = Duration::from_secs(3);
const CHUNK_BYTES: usize = 64 * 1024;

/// How to run the proxy: `McpProxyOptions::new(out).spawn(command, args)`.
#[derive(Debug, Clone)]
pub struct McpProxyOptions {
    record: PathBuf,
    vlm_cache: Option<PathBuf>,
    episode_boundary: Option<String>,
    max_line_bytes: usize,
    session: Option<String>,
    success: SuccessRule,
    observe_map: Option<ObserveMap>,
    scene: Option<cleartrace_schemas::SceneConfig>,
}

/// How an episode's success is known: never assumed.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum SuccessRule {
    /// No rule: the success is recorded as unknown (`episode_success` absent).
    #[default]
    Unknown,
    /// The episode's last call of this tool succeeded.
    LastCallOf(String),
    /// This JSON pointer into the boundary tool's result is `true`.
    BoundaryPointer(String),
}

impl McpProxyOptions {
    /// Record the first episode to `record`; later ones go beside it ([`episode_path`]).
    pub fn new(record: impl Into<PathBuf>) -> McpProxyOptions {
        McpProxyOptions {
            record: record.into(),
            vlm_cache: None,
            episode_boundary: None,
            max_line_bytes: 64 << 20,
            session: None,
            success: SuccessRule::Unknown,
            observe_map: None,
            scene: None,
        }
    }

    /// The agent's session id, as its VLM requests carry it in the
    /// `X-Cleartrace-Session` header.
    pub fn session(mut self, id: impl Into<String>) -> Self {
        self.session = Some(id.into());
        self
    }

    /// The episode succeeded when its last call of `tool` succeeded.
    pub fn success_tool(mut self, tool: impl Into<String>) -> Self {
        self.success = SuccessRule::LastCallOf(tool.into());
        self
    }

    /// The episode succeeded when `pointer` (RFC 6901) into the boundary
    /// tool's result is `true`.
    pub fn success_pointer(mut self, pointer: impl Into<String>) -> Result<Self> {
        let pointer = pointer.into();
        if !(pointer.is_empty() || pointer.starts_with('/')) {
            return Err(McpError::SuccessRule {
                pointer,
                message: "a JSON pointer is empty or starts with /".into(),
            });
        }
        self.success = SuccessRule::BoundaryPointer(pointer);
        Ok(self)
    }

    /// Reads where object poses are in tool results of another shape.
    pub fn observe_map(mut self, path: impl AsRef<std::path::Path>) -> Result<Self> {
        self.observe_map = Some(ObserveMap::read(path.as_ref())?);
        Ok(self)
    }

    /// The scene the episodes start from, as the user states it (a
    /// Clutter-Bench scene file): the header's target and level, so that
    /// the analysis knows them. Without it both are unknown.
    pub fn scene(mut self, scene: cleartrace_schemas::SceneConfig) -> Self {
        self.scene = Some(scene);
        self
    }

    /// Join each step with the VLM exchange that produced it, from a `proxy vlm` cache.
    pub fn vlm_cache(mut self, dir: impl Into<PathBuf>) -> Self {
        self.vlm_cache = Some(dir.into());
        self
    }

    /// A call of this tool ends the episode (it is its last step); the next call starts a new file.
    pub fn episode_boundary(mut self, tool: impl Into<String>) -> Self {
        self.episode_boundary = Some(tool.into());
        self
    }

    /// Longest message the recorder looks at (default 64 MiB); longer ones
    /// are forwarded but not recorded.
    pub fn max_line_bytes(mut self, bytes: usize) -> Self {
        self.max_line_bytes = bytes.max(1024);
        self
    }

    /// Opens the first episode file and starts the server.
    pub fn spawn(self, command: impl AsRef<OsStr>, args: &[OsString]) -> Result<McpProxy> {
        let command = command.as_ref();
        let vlm = match &self.vlm_cache {
            Some(dir) => {
                let c = VlmCache::open(dir).map_err(|message| McpError::VlmCache {
                    path: dir.clone(),
                    message,
                })?;
                eprintln!(
                    "cleartrace proxy mcp: {} VLM exchanges in {}",
                    c.len(),
                    dir.display()
                );
                Some(c)
            }
            None => None,
        };
        let program = std::path::Path::new(command)
            .file_name()
            .unwrap_or(command)
            .to_string_lossy()
            .into_owned();
        let session_id = self.session.clone().unwrap_or_else(|| {
            let id = format!("mcp-{}-{}", std::process::id(), now_unix_ns());
            eprintln!("cleartrace proxy mcp: session {id} (send it as the X-Cleartrace-Session header of the VLM requests, or pass --session ID)");
            id
        });
        let session = Session::start(
            self.record.clone(),
            Rules {
                boundary: self.episode_boundary.clone(),
                session: session_id,
                success: self.success.clone(),
                observe_map: self.observe_map.clone(),
                scene: self.scene.clone(),
            },
            program,
            vlm,
        );
        let spawned = Command::new(command)
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn();
        let mut child = match spawned {
            Ok(c) => c,
            Err(source) => {
                session.discard();
                return Err(McpError::Spawn {
                    command: command.to_string_lossy().into_owned(),
                    source,
                });
            }
        };
        let (tx, rx) = mpsc::channel();
        Ok(McpProxy {
            child_stdin: child.stdin.take(),
            child_stdout: child.stdout.take(),
            child,
            session,
            max_line_bytes: self.max_line_bytes,
            tx,
            rx,
        })
    }
}

/// Why a proxy run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EndReason {
    /// The client closed the proxy's stdin (or its stdout).
    ClientDisconnected,
    /// The server closed its stdout (it exited).
    ServerExited,
    /// [`Stopper::stop`] was called (Ctrl-C, SIGTERM).
    Stopped,
}

/// What a proxy run recorded.
#[derive(Debug)]
pub struct ProxySummary {
    /// Every episode file closed, in order.
    pub episodes: Vec<RecordSummary>,
    /// Steps recorded over all episodes.
    pub steps: u32,
    pub ended_by: EndReason,
    /// The server's exit status, when it exited.
    pub server_status: Option<ExitStatus>,
}

/// Stops a running proxy from another thread or a signal handler: the open
/// episode is closed (termination `interrupted`) and the server shut down.
#[derive(Debug, Clone)]
pub struct Stopper(Sender<Event>);

impl Stopper {
    pub fn stop(&self) {
        let _ = self.0.send(Event::Stop);
    }
}

#[derive(Debug)]
enum Event {
    Client(Line, u64),
    /// A server line, with the channel that releases its forwarding.
    Server(Line, u64, Sender<()>),
    ClientClosed,
    ServerClosed,
    Stop,
}

/// A started proxy: call [`McpProxy::run`].
pub struct McpProxy {
    child: Child,
    child_stdin: Option<ChildStdin>,
    child_stdout: Option<ChildStdout>,
    session: Session,
    max_line_bytes: usize,
    tx: Sender<Event>,
    rx: Receiver<Event>,
}

impl McpProxy {
    pub fn stopper(&self) -> Stopper {
        Stopper(self.tx.clone())
    }

    /// The server's process id.
    pub fn server_pid(&self) -> u32 {
        self.child.id()
    }

    /// Passes `client_in` to the server and the server's output to
    /// `client_out` until the client or the server goes away or the proxy
    /// is stopped, recording as it goes; then closes the episode.
    pub fn run(
        mut self,
        client_in: impl Read + Send + 'static,
        client_out: impl Write + Send + 'static,
    ) -> Result<ProxySummary> {
        let max = self.max_line_bytes;
        if let Some(stdin) = self.child_stdin.take() {
            let tx = self.tx.clone();
            std::thread::Builder::new()
                .name("mcp-client-to-server".into())
                .spawn(move || client_to_server(client_in, stdin, tx, max))
                .map_err(|source| McpError::Io {
                    what: "cannot start a thread",
                    source,
                })?;
        }
        if let Some(stdout) = self.child_stdout.take() {
            let tx = self.tx.clone();
            std::thread::Builder::new()
                .name("mcp-server-to-client".into())
                .spawn(move || server_to_client(stdout, client_out, tx, max))
                .map_err(|source| McpError::Io {
                    what: "cannot start a thread",
                    source,
                })?;
        }
        let mut client_gone: Option<Instant> = None;
        let ended_by = loop {
            let event = match client_gone {
                None => self.rx.recv().ok(),
                Some(since) => {
                    let left = EXIT_GRACE.saturating_sub(since.elapsed());
                    match self.rx.recv_timeout(left) {
                        Ok(e) => Some(e),
                        Err(RecvTimeoutError::Timeout) => break EndReason::ClientDisconnected,
                        Err(RecvTimeoutError::Disconnected) => None,
                    }
                }
            };
            let Some(event) = event else {
                break EndReason::ServerExited;
            };
            match event {
                Event::Client(line, t) => self.each_message(line, |s, m| s.on_client(m, t)),
                Event::Server(line, t, release) => {
                    self.each_message(line, |s, m| s.on_server(m, t));
                    let _ = release.send(());
                }
                Event::ClientClosed => {
                    client_gone.get_or_insert_with(Instant::now);
                }
                Event::ServerClosed if client_gone.is_some() => {
                    break EndReason::ClientDisconnected
                }
                Event::ServerClosed => break EndReason::ServerExited,
                Event::Stop => break EndReason::Stopped,
            }
        };
        let (termination, why) = match ended_by {
            EndReason::ClientDisconnected => (Termination::Ended, "the client disconnected"),
            EndReason::ServerExited => (Termination::Ended, "the server closed its output"),
            EndReason::Stopped => (Termination::Interrupted, "the proxy was stopped"),
        };
        // The file first: a second signal must not find it open.
        self.session.finish_episode(termination, why);
        let server_status = shut_down(&mut self.child, ended_by != EndReason::ServerExited);
        Ok(ProxySummary {
            episodes: std::mem::take(&mut self.session.summaries),
            steps: self.session.steps,
            ended_by,
            server_status,
        })
    }

    fn each_message(&mut self, line: Line, mut f: impl FnMut(&mut Session, &Value)) {
        let bytes = match line {
            Line::Complete(b) => b,
            Line::TooLong { bytes } => {
                eprintln!("cleartrace proxy mcp: warning: a {bytes}-byte message was passed on but not recorded (over the line limit)");
                return;
            }
        };
        if bytes.iter().all(u8::is_ascii_whitespace) {
            return;
        }
        match serde_json::from_slice::<Value>(&bytes) {
            Ok(Value::Array(batch)) => batch.iter().for_each(|m| f(&mut self.session, m)),
            Ok(m) => f(&mut self.session, &m),
            Err(e) => eprintln!("cleartrace proxy mcp: warning: a message that is not JSON was passed on but not recorded: {e}"),
        }
    }
}

/// Client to server: bytes are forwarded as read; the recorder's copy is
/// queued first, so it always sees a request before its response.
fn client_to_server(
    mut input: impl Read,
    stdin: ChildStdin,
    tx: Sender<Event>,
    max_line_bytes: usize,
) {
    let mut server = Some(stdin);
    let mut split = LineSplitter::new(max_line_bytes);
    let mut buf = vec![0u8; CHUNK_BYTES];
    loop {
        let n = match input.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(_) => break,
        };
        let t = now_unix_ns();
        for line in split.push(&buf[..n]) {
            let _ = tx.send(Event::Client(line, t));
        }
        if let Some(w) = server.as_mut() {
            if w.write_all(&buf[..n]).and_then(|()| w.flush()).is_err() {
                // The server stopped reading; its exit ends the run.
                server = None;
            }
        }
    }
    if let Some(line) = split.finish() {
        let _ = tx.send(Event::Client(line, now_unix_ns()));
    }
    // Closing the server's stdin is how an MCP client asks it to exit.
    drop(server);
    let _ = tx.send(Event::ClientClosed);
}

/// Server to client: a chunk is forwarded once the recorder has taken the
/// lines it completes (a tool result is on disk before the client sees it).
fn server_to_client(
    mut stdout: ChildStdout,
    mut output: impl Write,
    tx: Sender<Event>,
    max_line_bytes: usize,
) {
    let mut split = LineSplitter::new(max_line_bytes);
    let mut buf = vec![0u8; CHUNK_BYTES];
    let mut client_open = true;
    loop {
        let n = match stdout.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(_) => break,
        };
        let t = now_unix_ns();
        for line in split.push(&buf[..n]) {
            let (release, released) = mpsc::channel();
            if tx.send(Event::Server(line, t, release)).is_ok() {
                // An error means the recorder has stopped: forward anyway.
                let _ = released.recv();
            }
        }
        if client_open
            && output
                .write_all(&buf[..n])
                .and_then(|()| output.flush())
                .is_err()
        {
            client_open = false;
            let _ = tx.send(Event::ClientClosed);
        }
    }
    if let Some(line) = split.finish() {
        let (release, _released) = mpsc::channel();
        let _ = tx.send(Event::Server(line, now_unix_ns(), release));
    }
    let _ = tx.send(Event::ServerClosed);
}

/// Waits for the server to exit; when `ask` is set and it does not, sends
/// SIGTERM and then SIGKILL, each after [`EXIT_GRACE`].
fn shut_down(child: &mut Child, ask: bool) -> Option<ExitStatus> {
    let wait = |child: &mut Child, d: Duration| -> Option<ExitStatus> {
        let until = Instant::now() + d;
        loop {
            match child.try_wait() {
                Ok(Some(s)) => return Some(s),
                Ok(None) if Instant::now() < until => std::thread::sleep(Duration::from_millis(20)),
                _ => return None,
            }
        }
    };
    if !ask {
        return child.wait().ok();
    }
    if let Some(s) = wait(child, EXIT_GRACE) {
        return Some(s);
    }
    #[cfg(unix)]
    {
        let _ = Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .stderr(Stdio::null())
            .status();
        if let Some(s) = wait(child, EXIT_GRACE) {
            return Some(s);
        }
    }
    let _ = child.kill();
    child.wait().ok()
}
