//! A `tools/call` and its result, as the parts of a planning step: the
//! action (a skill when the tool is one, the call as made in any case) and
//! the feedback.

use cleartrace_schemas::reply::parse_reply;
use cleartrace_schemas::{
    Action, ActionKind, ErrorCode, Feedback, McpCall, ParseWarning, StepAction,
};
use serde_json::{Map, Value};

/// The argument that carries the planner's reason, when a server has one.
const REASON: &str = "reason";

/// The skill a call names, if its tool is one and its arguments are the skill's.
pub(crate) fn skill_of(
    name: &str,
    arguments: &Value,
) -> Result<Option<(Action, Vec<ParseWarning>)>, String> {
    if ActionKind::from_name(name).is_none() {
        return Ok(None);
    }
    let mut args = match arguments {
        Value::Object(m) => m.clone(),
        _ => Map::new(),
    };
    let reason = args.remove(REASON);
    let mut reply = Map::new();
    reply.insert("action".into(), Value::String(name.into()));
    reply.insert("args".into(), Value::Object(args.clone()));
    if let Some(r @ Value::String(_)) = reason {
        reply.insert(REASON.into(), r);
    } else {
        reply.insert(REASON.into(), Value::String(String::new()));
    }
    // The server knows its scene; the proxy does not, so any name is one.
    let objects: Vec<String> = ["name", "target", "object"]
        .iter()
        .filter_map(|k| args.get(*k).and_then(Value::as_str))
        .map(|s| s.trim().to_string())
        .collect();
    match parse_reply(Some(&Value::Object(reply).to_string()), &objects) {
        Ok(p) => Ok(Some((p.action, p.warnings))),
        Err(e) => Err(e.message),
    }
}

/// The action part of a step for a call of `name` with `arguments`.
pub(crate) fn step_action(step: u32, name: &str, arguments: &Value) -> StepAction {
    let reason = arguments
        .get(REASON)
        .and_then(Value::as_str)
        .unwrap_or_default()
        .to_string();
    let tool_call = Some(McpCall {
        name: name.to_string(),
        arguments: arguments.clone(),
    });
    let (action, warnings) = match skill_of(name, arguments) {
        Ok(Some((a, w))) => (Some(a), w),
        Ok(None) => (None, Vec::new()),
        // The server, not the proxy, decides whether it accepts a call: a
        // call it ran is never recorded as a rejected reply.
        Err(message) => (
            None,
            vec![ParseWarning {
                code: "user_skill_arguments".into(),
                message: format!(
                    "the server's {name} takes other arguments than cleartrace's {name} skill ({message}); \
                     the call is recorded as made, without a canonical action"
                ),
            }],
        ),
    };
    StepAction {
        step,
        action,
        reason,
        error: None,
        warnings,
        tool_call,
    }
}

/// The text parts of a tool result, joined by newlines; other parts by type.
fn result_text(result: &Value) -> String {
    let mut parts = Vec::new();
    if let Some(content) = result.get("content").and_then(Value::as_array) {
        for c in content {
            match c.get("type").and_then(Value::as_str) {
                Some("text") => parts.push(
                    c.get("text")
                        .and_then(Value::as_str)
                        .unwrap_or_default()
                        .to_string(),
                ),
                Some(other) => parts.push(format!("[{other}]")),
                None => {}
            }
        }
    }
    if parts.is_empty() {
        if let Some(s) = result.get("structuredContent") {
            return s.to_string();
        }
    }
    parts.join("\n")
}

/// The feedback JSON of a result: structured content, or JSON in its text
/// (`{"action": "push", "success": false, "error": "stuck_detected", ...}`).
fn feedback_json(result: &Value) -> Option<Value> {
    crate::mcp::observe::json_values(result)
        .into_iter()
        .find(|v| v.get("success").is_some() || v.get("error").is_some())
}

/// The canonical code of a server's own: cleartrace's names, and the
/// names the paper's skill servers use for the same failures.
pub(crate) fn canonical_code(code: &str) -> Option<ErrorCode> {
    let code = code.trim().to_ascii_lowercase();
    if let Ok(c) = serde_json::from_value::<ErrorCode>(Value::String(code.clone())) {
        return Some(c);
    }
    Some(match code.as_str() {
        "collision_with_obstacle" | "collision" | "obstacle_collision" => {
            ErrorCode::CollisionDetected
        }
        "invalid_action" | "unknown_tool" | "unknown_skill" => ErrorCode::UnknownAction,
        "invalid_arguments" | "invalid_argument" | "bad_arguments" => ErrorCode::InvalidArgs,
        "object_not_found" | "unknown_object" | "no_object" => ErrorCode::NoSuchObject,
        "stuck" => ErrorCode::StuckDetected,
        "slip" | "object_slipped" | "grasp_slip" => ErrorCode::GripperSlip,
        "ik_failure" | "ik_error" | "unreachable" => ErrorCode::IkFailed,
        "knocked_out" | "object_knocked_out" | "target_knocked_out" => ErrorCode::KnockedOut,
        "grasp_failure" | "no_grasp" => ErrorCode::GraspFailed,
        "lift_failed" | "dropped" => ErrorCode::HoldFailed,
        _ => return None,
    })
}

/// The feedback of a call from the JSON-RPC response: the server's
/// feedback JSON when it has one (`success`, `error` kept verbatim), else
/// `isError` and the content text. `known` says whether the tool is in
/// the server's `tools/list`, when one was seen.
pub(crate) fn feedback(name: &str, response: &Value, known: Option<bool>) -> Feedback {
    if let Some(result) = response.get("result") {
        let is_error = result
            .get("isError")
            .and_then(Value::as_bool)
            .unwrap_or(false);
        let message = result_text(result);
        let json = feedback_json(result);
        let said = json
            .as_ref()
            .and_then(|v| v.get("success"))
            .and_then(Value::as_bool);
        let success = said.unwrap_or(!is_error) && !is_error;
        let code = (!success)
            .then(|| {
                let e = json.as_ref()?.get("error")?;
                match e {
                    Value::String(s) => Some(s.clone()),
                    Value::Null => None,
                    Value::Object(o) => o
                        .get("code")
                        .map(|c| c.as_str().map_or_else(|| c.to_string(), str::to_string)),
                    other => Some(other.to_string()),
                }
            })
            .flatten();
        let mut error = code.as_deref().and_then(canonical_code);
        if !success && error.is_none() && known == Some(false) {
            // The server refused a tool it does not list.
            error = Some(ErrorCode::UnknownAction);
        }
        return Feedback {
            action: name.to_string(),
            success,
            error,
            message,
            code,
        };
    }
    let e = response.get("error");
    let code = e
        .and_then(|e| e.get("code"))
        .map(Value::to_string)
        .unwrap_or_else(|| "?".into());
    let message = e
        .and_then(|e| e.get("message"))
        .and_then(Value::as_str)
        .unwrap_or("no message");
    let error = match (known, code.as_str()) {
        (Some(false), _) => Some(ErrorCode::UnknownAction),
        (_, "-32602") => Some(ErrorCode::InvalidArgs),
        _ => None,
    };
    Feedback {
        action: name.to_string(),
        success: false,
        error,
        message: format!("JSON-RPC error {code}: {message}"),
        code: Some(format!("jsonrpc:{code}")),
    }
}

/// The feedback of a call that got no result.
pub(crate) fn no_result(name: &str, why: &str) -> Feedback {
    Feedback {
        action: name.to_string(),
        success: false,
        error: None,
        message: format!("no result: {why}"),
        code: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cleartrace_schemas::Side;
    use serde_json::json;

    #[test]
    fn skills_become_actions_and_other_tools_stay_calls() {
        let a = step_action(
            0,
            "push",
            &json!({"side": "left", "dist_m": 0.05, "reason": "clear"}),
        );
        assert_eq!(
            a.action,
            Some(Action::Push {
                side: Side::Left,
                dist_m: 0.05
            })
        );
        assert_eq!(a.reason, "clear");
        assert_eq!(a.tool_call.as_ref().unwrap().name, "push");
        assert_eq!(a.display(), "push(left, 0.050)");

        let m = step_action(1, "move_to", &json!({"name": "mug"}));
        assert_eq!(m.action, Some(Action::MoveTo { name: "mug".into() }));
        let p = step_action(2, "pick", &json!({}));
        assert_eq!(p.action, Some(Action::Grasp {}));

        let o = step_action(3, "observe", &json!({}));
        assert_eq!((o.action.clone(), o.error.clone()), (None, None));
        assert_eq!(o.external_call().unwrap().name, "observe");
        assert_eq!(o.display(), "observe()");

        let bad = step_action(4, "push", &json!({"side": "up", "dist_m": 0.05}));
        assert!(bad.action.is_none() && bad.error.is_none());
        assert_eq!(bad.warnings[0].code, "user_skill_arguments");
        assert!(bad.display().starts_with("push({"), "{}", bad.display());
    }

    #[test]
    fn feedback_comes_from_is_error_and_the_text() {
        let ok = feedback(
            "push",
            &json!({"jsonrpc": "2.0", "id": 1, "result": {"content": [{"type": "text", "text": "done"}]}}),
            None,
        );
        assert!(ok.success);
        assert_eq!(ok.message, "done");
        let failed = feedback(
            "grasp",
            &json!({"id": 2, "result": {"isError": true, "content": [{"type": "text", "text": "Error executing tool grasp: {\"success\": false, \"error\": \"gripper_slip\"}"}, {"type": "image", "data": ""}]}}),
            None,
        );
        assert!(!failed.success);
        assert_eq!(failed.error, Some(ErrorCode::GripperSlip));
        assert!(failed.message.ends_with("\n[image]"));
        let rpc = feedback(
            "teleport",
            &json!({"id": 3, "error": {"code": -32602, "message": "Unknown tool: teleport"}}),
            Some(false),
        );
        assert!(!rpc.success);
        assert_eq!(rpc.error, Some(ErrorCode::UnknownAction));
        // The server's own code, verbatim and mapped; success from its JSON.
        let own = feedback(
            "push",
            &json!({"id": 4, "result": {"content": [{"type": "text", "text": "{\"success\": false, \"error\": \"collision_with_obstacle\"}"}]}}),
            Some(true),
        );
        assert!(!own.success);
        assert_eq!(own.code.as_deref(), Some("collision_with_obstacle"));
        assert_eq!(own.error, Some(ErrorCode::CollisionDetected));
        let odd = feedback(
            "push",
            &json!({"id": 5, "result": {"content": [{"type": "text", "text": "{\"success\": false, \"error\": \"wrist_overheated\"}"}]}}),
            Some(true),
        );
        assert_eq!(
            (odd.code.as_deref(), odd.error),
            (Some("wrist_overheated"), None)
        );
        assert_eq!(rpc.message, "JSON-RPC error -32602: Unknown tool: teleport");
    }
}
