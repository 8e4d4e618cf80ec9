//! The replay comparison covers every schema field: each field of the
//! generated JSON Schemas is either compared (a change to it is reported at
//! its path) or listed in `compare::NOT_COMPARED` with its reason, and every
//! listed field exists. A field added to a schema type later is compared
//! without anyone listing it; this test fails if it is not.

use std::collections::BTreeSet;

use cleartrace_replay::compare::{
    field_rule, CompareOptions, NOT_COMPARED, NOT_COMPARED_IN_ACTIONS_MODE, NO_REPLY_TEXTS, PARTS,
    PRESENCE_ONLY, SERVED_FROM_THE_RECORDING,
};
use cleartrace_schemas::fields::{first_difference, leaf_paths, push_key, Rule, Tree};
use serde_json::{json, Value};

/// The message schemas replay compares, by the root of their field paths.
const COMPARED: [(&str, &str); 8] = [
    ("cleartrace.EpisodeHeader", "header"),
    ("cleartrace.Observation", "observation"),
    ("cleartrace.Prompt", "prompt"),
    ("cleartrace.VlmExchange", "vlm"),
    ("cleartrace.StepAction", "action"),
    ("cleartrace.Trajectory", "trajectory"),
    ("cleartrace.StepOutcome", "outcome"),
    ("cleartrace.EpisodeOutcome", "episode_outcome"),
];

/// Schemas of messages replay does not compare, and why.
const NOT_REPLAYED: [(&str, &str); 7] = [
    (
        "cleartrace.EpisodeIndex",
        "a copy of the header, step summaries and outcome; validate checks it against them",
    ),
    ("cleartrace.IngestLine", "an input format, not a message"),
    (
        "foxglove.CompressedImage",
        "image bytes: compared as image.data (their SHA-256)",
    ),
    ("foxglove.RawImage", "depth bytes: compared as depth.data"),
    (
        "foxglove.FrameTransforms",
        "a view the writer derives from the observation and trajectory",
    ),
    (
        "foxglove.SceneUpdate",
        "a view the writer derives from the observation",
    ),
    (
        "foxglove.Log",
        "a view the writer derives from the action and outcomes",
    ),
];

struct Schema {
    root: &'static str,
    node: Value,
    defs: Value,
}

fn schemas() -> Vec<Schema> {
    let all: Vec<(&str, Value)> = cleartrace_schemas::schema::all()
        .into_iter()
        .map(|(n, s)| (n, serde_json::to_value(&s).unwrap()))
        .collect();
    let mut out = Vec::new();
    for (name, root) in COMPARED {
        let s = &all.iter().find(|(n, _)| *n == name).unwrap().1;
        out.push(Schema {
            root,
            node: s.clone(),
            defs: s.get("$defs").cloned().unwrap_or(json!({})),
        });
        if root == "header" {
            // The scene attachment is a `SceneConfig`, as in the header.
            out.push(Schema {
                root: "scene",
                node: json!({"$ref": "#/$defs/SceneConfig"}),
                defs: s["$defs"].clone(),
            });
        }
    }
    out
}

fn resolve<'a>(node: &'a Value, defs: &'a Value) -> &'a Value {
    match node.get("$ref").and_then(Value::as_str) {
        Some(r) => {
            let name = r.trim_start_matches("#/$defs/");
            resolve(&defs[name], defs)
        }
        None => node,
    }
}

fn types(node: &Value) -> Vec<&str> {
    match node.get("type") {
        Some(Value::String(t)) => vec![t.as_str()],
        Some(Value::Array(ts)) => ts.iter().filter_map(Value::as_str).collect(),
        _ => Vec::new(),
    }
}

fn branches(node: &Value) -> Vec<&Value> {
    ["oneOf", "anyOf", "allOf"]
        .iter()
        .filter_map(|k| node.get(*k).and_then(Value::as_array))
        .flatten()
        .filter(|b| types(b) != ["null"])
        .collect()
}

/// Every field path of a schema (`fields`) and the leaves among them.
fn walk(
    node: &Value,
    defs: &Value,
    path: &str,
    fields: &mut BTreeSet<String>,
    leaves: &mut BTreeSet<String>,
    depth: usize,
) {
    assert!(depth < 40, "schema too deep at {path}");
    let node = resolve(node, defs);
    fields.insert(path.to_string());
    let bs = branches(node);
    if !bs.is_empty() {
        for b in bs {
            walk(b, defs, path, fields, leaves, depth + 1);
        }
        return;
    }
    let ts = types(node);
    if let Some(props) = node.get("properties").and_then(Value::as_object) {
        for (k, v) in props {
            let mut p = path.to_string();
            push_key(&mut p, k);
            walk(v, defs, &p, fields, leaves, depth + 1);
        }
        if props.is_empty() {
            leaves.insert(path.to_string());
        }
    } else if ts.contains(&"array") {
        walk(
            &node["items"],
            defs,
            &format!("{path}[]"),
            fields,
            leaves,
            depth + 1,
        );
    } else {
        // Scalars, and maps (`additionalProperties`) whose keys are data.
        leaves.insert(path.to_string());
    }
}

/// An instance of a schema with every optional field present; `k` picks
/// the branch of every `oneOf`/`enum` (so that `k = 0, 1, ...` visits them all).
fn instance(node: &Value, defs: &Value, k: usize, depth: usize) -> Value {
    assert!(depth < 40, "schema too deep for an instance");
    let node = resolve(node, defs);
    if let Some(c) = node.get("const") {
        return c.clone();
    }
    if let Some(e) = node.get("enum").and_then(Value::as_array) {
        let e: Vec<&Value> = e.iter().filter(|v| !v.is_null()).collect();
        return e[k % e.len()].clone();
    }
    let bs = branches(node);
    if !bs.is_empty() {
        return instance(bs[k % bs.len()], defs, k, depth + 1);
    }
    let ts: Vec<&str> = types(node).into_iter().filter(|t| *t != "null").collect();
    match ts.first().copied() {
        Some("object") => {
            let mut m = serde_json::Map::new();
            if let Some(props) = node.get("properties").and_then(Value::as_object) {
                for (name, v) in props {
                    m.insert(name.clone(), instance(v, defs, k, depth + 1));
                }
            } else if let Some(v) = node.get("additionalProperties").filter(|v| v.is_object()) {
                m.insert("sim.key".into(), instance(v, defs, k, depth + 1));
            } else if node.get("additionalProperties") == Some(&Value::Bool(true)) {
                // A map of any JSON values (request parameters as sent).
                m.insert("sim.key".into(), json!("text"));
            }
            Value::Object(m)
        }
        Some("array") => {
            let n = node.get("minItems").and_then(Value::as_u64).unwrap_or(2) as usize;
            (0..n.max(1))
                .map(|_| instance(&node["items"], defs, k, depth + 1))
                .collect()
        }
        Some("string") => {
            let pattern = node.get("pattern").and_then(Value::as_str).unwrap_or("");
            if pattern.contains("{16}") {
                json!("0123456789abcdef")
            } else {
                json!("text")
            }
        }
        Some("integer") => json!(7),
        Some("number") => json!(0.5),
        Some("boolean") => json!(true),
        // A schema of any JSON value (tool-call arguments as sent).
        None if types(node).is_empty() => json!({"sim.key": "text"}),
        _ => Value::Null,
    }
}

fn field_of(path: &str) -> String {
    let mut out = String::new();
    let mut digits = false;
    for ch in path.chars() {
        match ch {
            '[' => {
                digits = true;
                out.push('[');
            }
            ']' if digits => out.push(']'),
            c if digits && c.is_ascii_digit() => {}
            c => {
                digits = false;
                out.push(c)
            }
        }
    }
    out
}

fn at<'t>(t: &'t mut Tree, path: &str, root: &str) -> &'t mut Tree {
    // Walk the same way leaf_paths names things.
    let mut rest = &path[root.len()..];
    let mut cur = t;
    while !rest.is_empty() {
        if let Some(r) = rest.strip_prefix("[\"") {
            let end = r.find("\"]").unwrap();
            cur = cur.get_mut(&r[..end]).unwrap();
            rest = &r[end + 2..];
        } else if let Some(r) = rest.strip_prefix('[') {
            let end = r.find(']').unwrap();
            let i: usize = r[..end].parse().unwrap();
            cur = match cur {
                Tree::Array(items) => &mut items[i],
                _ => panic!("{path}"),
            };
            rest = &r[end + 1..];
        } else {
            let r = rest.strip_prefix('.').unwrap();
            let end = r.find(['.', '[']).unwrap_or(r.len());
            cur = cur.get_mut(&r[..end]).unwrap();
            rest = &r[end..];
        }
    }
    cur
}

fn mutate(t: &Tree) -> Option<Tree> {
    Some(match t {
        Tree::Bool(b) => Tree::Bool(!b),
        Tree::Number(n) => match n.as_u64() {
            Some(u) => Tree::Number((u + 1).into()),
            None => Tree::Number(serde_json::Number::from_f64(n.as_f64()? + 1.0)?),
        },
        Tree::String(s) => Tree::String(format!("{s}~")),
        _ => return None,
    })
}

fn expected_path(path: &str) -> String {
    for whole in [".translation_m[", ".rotation_xyzw["] {
        if let Some(i) = path.rfind(whole) {
            if path[i..].matches('[').count() == 1 {
                return path[..i + whole.len() - 1].to_string();
            }
        }
    }
    path.to_string()
}

/// Whether `field`, or a member on its way, is left out (or compared by presence only).
fn exempt(field: &str) -> bool {
    let opts = CompareOptions::default();
    let mut cuts: Vec<usize> = field
        .char_indices()
        .filter(|(i, c)| *i > 0 && (*c == '.' || *c == '['))
        .map(|(i, _)| i)
        .collect();
    cuts.push(field.len());
    cuts.into_iter().any(|i| {
        matches!(
            field_rule(&field[..i], opts, false),
            Rule::Skip | Rule::Presence
        )
    })
}

fn under(field: &str, leaf: &str) -> bool {
    field == leaf
        || field
            .strip_prefix(leaf)
            .is_some_and(|r| r.starts_with('.') || r.starts_with('['))
}

#[test]
fn every_schema_field_is_compared_or_listed_with_a_reason() {
    let mut all_fields = BTreeSet::new();
    let mut schema_leaves = BTreeSet::new();
    let mut compared = BTreeSet::new();
    let mut exempted = BTreeSet::new();
    let mut missed = Vec::new();
    let opts = CompareOptions::default();
    let rules = |f: &str| field_rule(f, opts, false);
    for s in schemas() {
        walk(
            &s.node,
            &s.defs,
            s.root,
            &mut all_fields,
            &mut schema_leaves,
            0,
        );
        for k in 0..32 {
            let value = instance(&s.node, &s.defs, k, 0);
            let tree = Tree::of(&value).unwrap();
            for path in leaf_paths(s.root, &tree) {
                let mut changed = tree.clone();
                let leaf = at(&mut changed, &path, s.root);
                let Some(new) = mutate(leaf) else { continue };
                *leaf = new;
                let field = field_of(&path);
                let d = first_difference(s.root, &tree, &changed, &rules);
                if exempt(&field) {
                    if d.is_some() {
                        missed.push(format!("{path}: listed as not compared, yet compared"));
                    }
                    exempted.insert(field);
                } else {
                    match d {
                        Some(d) if d.path == expected_path(&path) => {
                            compared.insert(field);
                        }
                        other => missed.push(format!("{path}: not reported ({other:?})")),
                    }
                }
            }
        }
    }
    assert!(missed.is_empty(), "{}", missed.join("\n"));
    let uncovered: Vec<&String> = schema_leaves
        .iter()
        .filter(|leaf| !compared.iter().chain(&exempted).any(|f| under(f, leaf)))
        .collect();
    assert!(
        uncovered.is_empty(),
        "schema fields neither compared nor listed in NOT_COMPARED: {uncovered:?}"
    );
    let listed = NOT_COMPARED
        .iter()
        .map(|(f, _)| *f)
        .chain(PRESENCE_ONLY.iter().copied())
        .chain(NO_REPLY_TEXTS.iter().copied())
        .chain(NOT_COMPARED_IN_ACTIONS_MODE.iter().copied())
        .chain(SERVED_FROM_THE_RECORDING.iter().copied());
    let stale: Vec<&str> = listed.filter(|f| !all_fields.contains(*f)).collect();
    assert!(
        stale.is_empty(),
        "listed fields that no schema has: {stale:?}"
    );
    // The fields the verdicts of the issue name are among the compared ones.
    for f in [
        "trajectory.samples[].q_rad[]",
        "trajectory.samples[].world_from_target.translation_m[]",
        "trajectory.samples[].geograsp[]",
        "trajectory.samples[].finger_contacts",
        "observation.objects[].world_from_object.rotation_xyzw[]",
        "outcome.target_lift_m",
        "episode_outcome.success",
        "scene.obstacles[].pose.yaw_rad",
        "header.settings",
    ] {
        assert!(compared.iter().any(|c| under(c, f)), "{f} is not compared");
    }
}

#[test]
fn every_message_schema_is_compared_or_excused() {
    let roots: BTreeSet<&str> = PARTS.iter().map(|p| p.root).collect();
    for (name, _) in cleartrace_schemas::schema::all() {
        let compared = COMPARED.iter().find(|(n, _)| *n == name);
        let excused = NOT_REPLAYED.iter().any(|(n, _)| *n == name);
        match compared {
            Some((_, root)) => assert!(roots.contains(root), "{name}: no part {root}"),
            None => assert!(
                excused,
                "{name} is a new message schema: compare it in replay or say why not"
            ),
        }
    }
    for root in ["scene", "image", "depth"] {
        assert!(roots.contains(root));
    }
}
