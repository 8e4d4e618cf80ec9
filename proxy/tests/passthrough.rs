//! The proxy copies both directions byte for byte, records what it can
//! pair, and ignores what is not JSON-RPC. The server here is a shell
//! script that echoes its input and then answers one `tools/call`.

#![cfg(unix)]

use std::io::Write;
use std::sync::{Arc, Mutex};

use cleartrace_proxy::mcp::{EndReason, McpProxyOptions};

/// A `Write` the test can read afterwards.
#[derive(Clone, Default)]
struct Shared(Arc<Mutex<Vec<u8>>>);

impl Write for Shared {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

#[test]
fn both_directions_pass_unchanged_and_calls_are_paired_by_id() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("echo.mcap");
    let reply = r#"{"jsonrpc":"2.0","id":"a-1","result":{"content":[{"type":"text","text":"ok ✓"}],"isError":false}}"#;
    // Every byte the server reads goes to its stderr, so the test can compare them.
    let script = format!(
        "cat > {copy}; printf '%s\\n' 'not json at all' '{reply}'",
        copy = dir.path().join("server-saw").display()
    );
    let client = concat!(
        "{\"jsonrpc\":\"2.0\",\"id\":\"a-1\",\"method\":\"tools/call\",\"params\":{\"name\":\"lift\",\"arguments\":{\"height_m\":0.1}}}\n",
        "  {\"jsonrpc\": \"2.0\", \"method\": \"notifications/progress\"}\r\n",
        "\n",
        "garbage \u{00e9}\u{0000} without newline"
    );
    let proxy = McpProxyOptions::new(&out)
        .spawn("sh", &["-c".into(), script.into()])
        .unwrap();
    let seen = Shared::default();
    let summary = proxy
        .run(
            std::io::Cursor::new(client.as_bytes().to_vec()),
            seen.clone(),
        )
        .unwrap();
    assert_eq!(summary.ended_by, EndReason::ClientDisconnected);
    assert_eq!(summary.steps, 1);
    assert_eq!(summary.episodes.len(), 1);
    // Client to server: byte for byte.
    let server_saw = std::fs::read(dir.path().join("server-saw")).unwrap();
    assert_eq!(server_saw, client.as_bytes());
    // Server to client: byte for byte.
    let client_saw = seen.0.lock().unwrap().clone();
    assert_eq!(client_saw, format!("not json at all\n{reply}\n").as_bytes());

    let r = cleartrace_record::validate_file(&out);
    assert!(r.is_valid(), "{:?}", r.problems);
    let ep = cleartrace_record::read_episode(&out).unwrap();
    assert_eq!(ep.steps.len(), 1);
    assert_eq!(ep.steps[0].action.display(), "lift(0.100)");
    assert!(ep.steps[0].outcome.feedback.success);
    assert_eq!(ep.steps[0].outcome.feedback.message, "ok ✓");
}

#[test]
fn a_server_that_cannot_start_is_an_error_and_leaves_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("none.mcap");
    let e = McpProxyOptions::new(&out)
        .spawn("/nonexistent/mcp-server", &[])
        .err()
        .unwrap();
    assert!(e.to_string().contains("cannot start the MCP server"), "{e}");
    assert!(!out.exists());
}
