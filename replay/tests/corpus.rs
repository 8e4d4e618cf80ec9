//! Every reply of `fixtures/replies/corpus.jsonl` gets its expected code.

use cleartrace_schemas::reply::{answer_text, parse_reply};
use cleartrace_schemas::ToolCall;

#[test]
fn the_malformed_reply_corpus_gets_its_expected_codes() {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/replies/corpus.jsonl");
    let text = std::fs::read_to_string(path).unwrap();
    let objects: Vec<String> = ["apple", "orange", "mug", "foam_brick"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let mut wrong = Vec::new();
    let mut n = 0;
    for line in text.lines() {
        let case: serde_json::Value = serde_json::from_str(line).unwrap();
        let reply = case["reply"].as_str().unwrap();
        let expected = case["code"].as_str().unwrap();
        let calls: Vec<ToolCall> = case
            .get("tool_calls")
            .map(|c| serde_json::from_value(c.clone()).unwrap())
            .unwrap_or_default();
        let text = answer_text(Some(reply), &calls);
        let got = match parse_reply(text.as_deref(), &objects) {
            Ok(p) => match case.get("action").and_then(|a| a.as_str()) {
                Some(a) if p.action.kind().as_str() != a => {
                    format!("ok but the action {:?}", p.action.kind().as_str())
                }
                _ => "ok".to_string(),
            },
            Err(e) => {
                assert!(!e.message.is_empty());
                assert!(
                    e.message.len() < 400,
                    "message too long for feedback: {}",
                    e.message.len()
                );
                e.code.as_str().to_string()
            }
        };
        if got != expected {
            wrong.push(format!(
                "#{} {}: expected {expected}, got {got}",
                case["id"], case["note"]
            ));
        }
        n += 1;
    }
    assert!(n >= 100, "only {n} cases");
    assert!(
        wrong.is_empty(),
        "{} of {n} cases wrong:\n{}",
        wrong.len(),
        wrong.join("\n")
    );
}

#[test]
fn rejections_read_as_the_papers_feedback() {
    let objects = vec!["apple".to_string()];
    let e = parse_reply(
        Some(r#"{"action": "push", "args": {"side": "left", "dist_m": 3.0}, "reason": "x"}"#),
        &objects,
    )
    .unwrap_err();
    assert_eq!(e.message, "invalid args: dist_m 3 outside (0, 0.2]");
    let ok = parse_reply(
        Some("```json\n{\"action\": \"pick\", \"args\": {}, \"reason\": \"clear\"}\n```"),
        &objects,
    )
    .unwrap();
    let codes: Vec<&str> = ok.warnings.iter().map(|w| w.code.as_str()).collect();
    assert_eq!(codes, vec!["code_fence", "alias"]);
    assert_eq!(ok.action, cleartrace_schemas::Action::Grasp {});
}
