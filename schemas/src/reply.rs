//! Parsing the planner's reply into a bounded action. Tolerated, with a
//! warning: code fences, prose around the JSON object, `pick` for `grasp`,
//! `dist`/`height`/`target` for `dist_m`/`height_m`/`name`, a missing reason
//! or lift height. Rejected, with a step-error code: everything else that is
//! not exactly one valid action inside the bounds.
//!
//! Pure (text in, action out), so that everything that reads a planner's
//! reply uses the same grammar: the closed loop (`cleartrace-replay`) and the
//! MCP proxy, which needs no simulation.

use std::borrow::Cow;

use crate::{
    Action, ActionKind, ErrorCode, ParseWarning, Side, StepError, ToolCall, DIST_M_MAX,
    HEIGHT_M_MAX,
};
use serde_json::{Map, Value};

/// Replies longer than this are refused unread.
pub const MAX_REPLY_BYTES: usize = 64 * 1024;
/// Height used for `lift()` without an argument (the paper's tool has it optional).
pub const DEFAULT_LIFT_M: f64 = 0.10;

/// A valid action with what the planner said about it.
#[derive(Debug, Clone, PartialEq)]
pub struct Parsed {
    pub action: Action,
    pub reason: String,
    pub warnings: Vec<ParseWarning>,
}

fn err(code: ErrorCode, message: impl Into<String>) -> StepError {
    StepError {
        code,
        message: message.into(),
    }
}

fn warn(code: &str, message: impl Into<String>) -> ParseWarning {
    ParseWarning {
        code: code.into(),
        message: message.into(),
    }
}

/// Top-level `{...}` spans of `text`, honouring JSON strings.
fn object_spans(text: &str) -> Vec<(usize, usize)> {
    let bytes = text.as_bytes();
    let (mut depth, mut start, mut in_str, mut escaped) = (0usize, 0usize, false, false);
    let mut out = Vec::new();
    for (i, &b) in bytes.iter().enumerate() {
        if in_str {
            if escaped {
                escaped = false;
            } else if b == b'\\' {
                escaped = true;
            } else if b == b'"' {
                in_str = false;
            }
            continue;
        }
        match b {
            b'"' if depth > 0 => in_str = true,
            b'{' => {
                if depth == 0 {
                    start = i;
                }
                depth += 1;
            }
            b'}' if depth > 0 => {
                depth -= 1;
                if depth == 0 {
                    out.push((start, i + 1));
                }
            }
            _ => {}
        }
    }
    out
}

fn serde_code(e: &serde_json::Error) -> ErrorCode {
    let m = e.to_string();
    if m.contains("number out of range") {
        ErrorCode::OutOfRange
    } else {
        ErrorCode::InvalidJson
    }
}

/// The skills a tool call may name (as the MCP server exposes them).
const SKILL_TOOLS: &[&str] = &[
    "push", "pull", "move_to", "lift", "lower", "grasp", "pick", "initarm", "inithand",
];

/// The text the parser reads: the reply, or, when the reply has no answer
/// text (empty, or only a reasoning block) and the model called a skill as a
/// tool, that call as `{"action": NAME, "args": ARGUMENTS}`. A tool call
/// that names no skill leaves the reply as it is (an `empty_reply`).
pub fn answer_text<'a>(raw: Option<&'a str>, tool_calls: &[ToolCall]) -> Option<Cow<'a, str>> {
    let answer_empty = raw.is_none_or(|r| strip_reasoning(r).0.trim().is_empty());
    if answer_empty {
        if let Some(call) = tool_calls
            .iter()
            .find(|c| SKILL_TOOLS.contains(&c.name.as_str()))
        {
            let args = if call.arguments.trim().is_empty() {
                Value::Object(Map::new())
            } else {
                serde_json::from_str(&call.arguments)
                    .unwrap_or_else(|_| Value::String(call.arguments.clone()))
            };
            let v = serde_json::json!({"action": call.name, "args": args, "reason": "tool call"});
            return Some(Cow::Owned(v.to_string()));
        }
    }
    raw.map(Cow::Borrowed)
}

/// The answer after a reasoning block, and whether there was one. Qwen3 and
/// other thinking models put `<think>...</think>` before the answer (some
/// templates open the block in the prompt, so only `</think>` is in the
/// reply); nothing inside it is the answer. A reply that opens `<think>`
/// and never closes it is all reasoning.
fn strip_reasoning(text: &str) -> (&str, bool) {
    const CLOSE: &str = "</think>";
    if let Some(i) = text.rfind(CLOSE) {
        return (&text[i + CLOSE.len()..], true);
    }
    if text.trim_start().starts_with("<think>") {
        ("", true)
    } else {
        (text, false)
    }
}

/// Finds the one JSON value in a reply: the whole text, the inside of a code
/// fence, or the one `{...}` object in prose.
pub fn extract_json(
    raw: Option<&str>,
    warnings: &mut Vec<ParseWarning>,
) -> Result<Value, StepError> {
    let raw = raw.ok_or_else(|| err(ErrorCode::EmptyReply, "no reply"))?;
    if raw.len() > MAX_REPLY_BYTES {
        return Err(err(
            ErrorCode::TooLarge,
            format!(
                "reply is {} bytes, over the {MAX_REPLY_BYTES} byte limit",
                raw.len()
            ),
        ));
    }
    let (answer, reasoned) = strip_reasoning(raw);
    let mut text = answer.trim();
    if reasoned {
        if text.is_empty() {
            return Err(err(
                ErrorCode::EmptyReply,
                "the reply holds only reasoning (a <think> block) and no answer",
            ));
        }
        warnings.push(warn(
            "reasoning_block",
            "the <think> block before the answer was ignored",
        ));
    }
    if text.is_empty() {
        return Err(err(ErrorCode::EmptyReply, "the reply is empty"));
    }
    if let Some(start) = text.find("```") {
        let after = &text[start + 3..];
        let after = after
            .strip_prefix("json")
            .or_else(|| after.strip_prefix("JSON"))
            .unwrap_or(after);
        if let Some(end) = after.find("```") {
            warnings.push(warn("code_fence", "the JSON was inside a code fence"));
            text = after[..end].trim();
        }
    }
    match serde_json::from_str::<Value>(text) {
        Ok(v) => Ok(v),
        Err(e) => {
            // Objects in prose: the valid, non-empty `{...}` spans.
            let spans: Vec<(usize, usize)> = object_spans(text)
                .into_iter()
                .filter(|(a, b)| matches!(serde_json::from_str::<Value>(&text[*a..*b]), Ok(Value::Object(m)) if !m.is_empty()))
                .collect();
            if text.starts_with('[')
                || (text.starts_with('{') && spans.first().is_none_or(|s| s.0 != 0))
            {
                // A broken value, not prose around one.
                return Err(err(serde_code(&e), format!("reply is not valid JSON: {e}")));
            }
            match spans.len() {
                0 => Err(err(serde_code(&e), format!("reply is not valid JSON: {e}"))),
                1 => {
                    warnings.push(warn(
                        "prose_around_json",
                        "text around the JSON object was ignored",
                    ));
                    let (a, b) = spans[0];
                    serde_json::from_str(&text[a..b]).map_err(|e| {
                        err(
                            ErrorCode::InvalidJson,
                            format!("reply is not valid JSON: {e}"),
                        )
                    })
                }
                n => Err(err(
                    ErrorCode::MultipleObjects,
                    format!("the reply holds {n} JSON objects; send exactly one"),
                )),
            }
        }
    }
}

/// Parser settings; the defaults are the recorded behaviour.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ParseOptions {
    /// Accept `pick` for `grasp` and the argument aliases.
    pub accept_aliases: bool,
}

impl Default for ParseOptions {
    fn default() -> Self {
        ParseOptions {
            accept_aliases: true,
        }
    }
}

/// Parses one step reply. `objects` are the names `move_to` may use.
pub fn parse_reply(raw: Option<&str>, objects: &[String]) -> Result<Parsed, StepError> {
    parse_reply_with(raw, objects, &ParseOptions::default())
}

pub fn parse_reply_with(
    raw: Option<&str>,
    objects: &[String],
    opts: &ParseOptions,
) -> Result<Parsed, StepError> {
    let mut warnings = Vec::new();
    let v = extract_json(raw, &mut warnings)?;
    let Value::Object(map) = v else {
        return Err(err(
            ErrorCode::NotAnObject,
            format!(
                "expected a JSON object with action, args and reason, got {}",
                kind_of(&v)
            ),
        ));
    };
    let parsed = parse_object(&map, objects, warnings)?;
    if !opts.accept_aliases {
        if let Some(w) = parsed.warnings.iter().find(|w| w.code == "alias") {
            return Err(err(
                ErrorCode::UnknownAction,
                format!("aliases are not accepted: {}", w.message),
            ));
        }
    }
    Ok(parsed)
}

/// Parses a `no-replan` plan: a JSON list of actions (or `{"plan": [...]}`).
pub fn parse_plan(
    raw: Option<&str>,
    objects: &[String],
) -> Result<Vec<Result<Parsed, StepError>>, StepError> {
    let mut warnings = Vec::new();
    let v = extract_json(raw, &mut warnings)?;
    let list = match v {
        Value::Array(a) => a,
        Value::Object(mut m) => match m.remove("plan") {
            Some(Value::Array(a)) => a,
            _ => vec![Value::Object(m)],
        },
        other => {
            return Err(err(
                ErrorCode::NotAnObject,
                format!("expected a JSON list of actions, got {}", kind_of(&other)),
            ))
        }
    };
    if list.is_empty() {
        return Err(err(ErrorCode::EmptyReply, "the plan is empty"));
    }
    Ok(list
        .into_iter()
        .take(40)
        .map(|item| match item {
            Value::Object(m) => parse_object(&m, objects, warnings.clone()),
            other => Err(err(
                ErrorCode::NotAnObject,
                format!("a plan step is {}, not an object", kind_of(&other)),
            )),
        })
        .collect())
}

fn kind_of(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "a list",
        Value::Object(_) => "an object",
    }
}

fn parse_object(
    map: &Map<String, Value>,
    objects: &[String],
    mut warnings: Vec<ParseWarning>,
) -> Result<Parsed, StepError> {
    check_fields(map)?;
    let (name, kind) = action_of(map)?;
    if name == "pick" {
        warnings.push(warn("alias", "pick is grasp"));
    }
    let reason = reason_of(map, &mut warnings)?;
    let empty = Map::new();
    let mut args = ArgReader {
        args: args_of(map)?.unwrap_or(&empty),
        used: Vec::new(),
        warnings,
    };
    let action = match kind {
        ActionKind::Push | ActionKind::Pull => {
            let side = args.side()?;
            let dist_m = args.number("dist_m", &["dist_m", "dist", "distance"], DIST_M_MAX)?;
            if kind == ActionKind::Push {
                Action::Push { side, dist_m }
            } else {
                Action::Pull { side, dist_m }
            }
        }
        ActionKind::MoveTo => {
            let name = args.string(&["name", "target", "object"])?;
            if !objects.contains(&name) {
                let shown: String = name.chars().take(60).collect();
                return Err(err(
                    ErrorCode::UnknownObject,
                    format!(
                        "unknown object {shown:?}; the scene has {}",
                        objects.join(", ")
                    ),
                ));
            }
            Action::MoveTo { name }
        }
        ActionKind::Lift | ActionKind::Lower => {
            let keys = ["height_m", "height", "dist_m"];
            let height_m = if kind == ActionKind::Lift && !args.has(&keys) {
                args.warnings.push(warn(
                    "default",
                    format!("lift without height: {DEFAULT_LIFT_M} m"),
                ));
                DEFAULT_LIFT_M
            } else {
                args.number("height_m", &keys, HEIGHT_M_MAX)?
            };
            if kind == ActionKind::Lift {
                Action::Lift { height_m }
            } else {
                Action::Lower { height_m }
            }
        }
        ActionKind::Grasp => Action::Grasp {},
        ActionKind::InitArm => Action::InitArm {},
        ActionKind::InitHand => Action::InitHand {},
    };
    args.no_other(kind)?;
    Ok(Parsed {
        action,
        reason,
        warnings: args.warnings,
    })
}

/// A reply object has an action, its args and a reason, and nothing else.
fn check_fields(map: &Map<String, Value>) -> Result<(), StepError> {
    for key in map.keys() {
        if !matches!(
            key.as_str(),
            "action" | "args" | "reason" | "arguments" | "parameters"
        ) {
            return Err(err(
                ErrorCode::UnexpectedArgument,
                format!("unexpected field {key:?} (expected action, args, reason)"),
            ));
        }
    }
    Ok(())
}

/// The action's name, lower case, and the skill it names.
fn action_of(map: &Map<String, Value>) -> Result<(String, ActionKind), StepError> {
    let name = match map.get("action") {
        Some(Value::String(s)) => s.trim().to_ascii_lowercase(),
        Some(other) => {
            return Err(err(
                ErrorCode::WrongType,
                format!("action must be a string, got {}", kind_of(other)),
            ))
        }
        None => return Err(err(ErrorCode::MissingArgument, "the reply has no action")),
    };
    let kind = ActionKind::from_name(&name).ok_or_else(|| {
        let shown: String = name.chars().take(40).collect();
        err(ErrorCode::UnknownAction, format!("unknown action {shown:?}; use one of push, pull, move_to, lift, lower, grasp, initarm, inithand"))
    })?;
    Ok((name, kind))
}

/// The reason, or an empty one with a warning.
fn reason_of(
    map: &Map<String, Value>,
    warnings: &mut Vec<ParseWarning>,
) -> Result<String, StepError> {
    match map.get("reason") {
        Some(Value::String(s)) => Ok(s.clone()),
        None | Some(Value::Null) => {
            warnings.push(warn("no_reason", "the reply gives no reason"));
            Ok(String::new())
        }
        Some(other) => Err(err(
            ErrorCode::WrongType,
            format!("reason must be a string, got {}", kind_of(other)),
        )),
    }
}

/// The arguments object under `args` (or `arguments`, `parameters`), if any.
fn args_of(map: &Map<String, Value>) -> Result<Option<&Map<String, Value>>, StepError> {
    let value = map
        .get("args")
        .or_else(|| map.get("arguments"))
        .or_else(|| map.get("parameters"));
    match value {
        Some(Value::Object(a)) => Ok(Some(a)),
        None | Some(Value::Null) => Ok(None),
        Some(other) => Err(err(
            ErrorCode::WrongType,
            format!("args must be an object, got {}", kind_of(other)),
        )),
    }
}

/// Reads an action's arguments by name or alias, remembering which it
/// used (so that any other is an error) and warning on aliases.
struct ArgReader<'a> {
    args: &'a Map<String, Value>,
    used: Vec<&'static str>,
    warnings: Vec<ParseWarning>,
}

impl<'a> ArgReader<'a> {
    fn has(&self, keys: &[&str]) -> bool {
        keys.iter().any(|k| self.args.contains_key(*k))
    }

    /// The first of `keys` present; `keys[0]` is the name, the rest aliases.
    fn get(&mut self, keys: &[&'static str]) -> Option<&'a Value> {
        for (i, k) in keys.iter().enumerate() {
            if let Some(v) = self.args.get(*k) {
                self.used.push(k);
                if i > 0 {
                    self.warnings
                        .push(warn("alias", format!("{k} is {}", keys[0])));
                }
                return Some(v);
            }
        }
        None
    }

    /// A number in (0, max], required.
    fn number(&mut self, key: &str, keys: &[&'static str], max: f64) -> Result<f64, StepError> {
        let v = self.get(keys).ok_or_else(|| {
            err(
                ErrorCode::MissingArgument,
                format!("invalid args: {key} is missing"),
            )
        })?;
        let x = match v {
            Value::Number(n) => n.as_f64().ok_or_else(|| {
                err(
                    ErrorCode::OutOfRange,
                    format!("invalid args: {key} {n} is not a number we can use"),
                )
            })?,
            other => {
                return Err(err(
                    ErrorCode::WrongType,
                    format!(
                        "invalid args: {key} must be a number, got {}",
                        kind_of(other)
                    ),
                ))
            }
        };
        if !(x.is_finite() && x > 0.0 && x <= max) {
            return Err(err(
                ErrorCode::OutOfRange,
                format!("invalid args: {key} {x} outside (0, {max}]"),
            ));
        }
        Ok(x)
    }

    /// A string, required, trimmed; named `keys[0]` in errors.
    fn string(&mut self, keys: &[&'static str]) -> Result<String, StepError> {
        match self.get(keys) {
            Some(Value::String(s)) => Ok(s.trim().to_string()),
            Some(other) => Err(err(
                ErrorCode::WrongType,
                format!(
                    "invalid args: {} must be a string, got {}",
                    keys[0],
                    kind_of(other)
                ),
            )),
            None => Err(err(
                ErrorCode::MissingArgument,
                format!("invalid args: {} is missing", keys[0]),
            )),
        }
    }

    /// `side`: left, center (centre, middle) or right.
    fn side(&mut self) -> Result<Side, StepError> {
        match self.string(&["side"])?.to_ascii_lowercase().as_str() {
            "left" => Ok(Side::Left),
            "center" | "centre" | "middle" => Ok(Side::Center),
            "right" => Ok(Side::Right),
            other => {
                let shown: String = other.chars().take(40).collect();
                Err(err(
                    ErrorCode::OutOfRange,
                    format!("invalid args: side {shown:?} is not left, center or right"),
                ))
            }
        }
    }

    /// No argument beyond those read.
    fn no_other(&self, kind: ActionKind) -> Result<(), StepError> {
        match self.args.keys().find(|k| !self.used.contains(&k.as_str())) {
            Some(extra) => {
                let shown: String = extra.chars().take(40).collect();
                Err(err(
                    ErrorCode::UnexpectedArgument,
                    format!(
                        "invalid args: {} takes no argument {shown:?}",
                        kind.as_str()
                    ),
                ))
            }
            None => Ok(()),
        }
    }
}
