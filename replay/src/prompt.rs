//! The prompt template of the paper (appendix "VLM Prompt Structure"): a
//! system prompt (role, tools with their bounded parameters, strict JSON
//! output), the initial task (target and available objects), and the
//! per-step input (the camera image, the detected objects with poses, the
//! previous step's feedback, the instruction). Versioned; the exact
//! messages go into every recording.

use cleartrace_schemas::{
    ChatMessage, ChatRole, ContentPart, DetectedObject, Feedback, ObjectRole, DIST_M_MAX,
    HEIGHT_M_MAX,
};

/// Version of the template below. Change it whenever the text changes: a
/// replay of a recording made with another version diverges at step 0.
pub const TEMPLATE_VERSION: &str = "adaclear-v1";

/// How many earlier steps the step input lists.
const HISTORY: usize = 8;

pub fn system_prompt() -> String {
    format!(
        "You are a careful and disciplined robot manipulation planner. Your goal is to clear obstacles and grasp the target object.\n\
         Available Tools:\n\
         - move_to(name): move the hand to hover above the named object.\n\
         - push(side, dist_m): approach the obstacle nearest the target from side (left, center or right of its centroid) and push it away from the target by dist_m metres, 0 < dist_m <= {DIST_M_MAX}.\n\
         - pull(side, dist_m): hook the obstacle nearest the target from side and pull it toward the robot base by dist_m metres, 0 < dist_m <= {DIST_M_MAX}.\n\
         - lift(height_m) / lower(height_m): move the hand vertically, 0 < height_m <= {HEIGHT_M_MAX}.\n\
         - grasp(): grasp the target with the dexterous hand and lift it.\n\
         - initarm() / inithand(): return the arm or the hand to its home configuration.\n\
         Output Format: Return a strictly valid JSON object: {{\"action\": \"...\", \"args\": {{...}}, \"reason\": \"...\"}}"
    )
}

pub fn task_prompt(target: &str, objects: &[DetectedObject]) -> String {
    let names: Vec<&str> = objects.iter().map(|o| o.name.as_str()).collect();
    format!(
        "Objective: Clear clutter around the target object to enable a successful grasp.\n\
         Scene Context: The target object is a {target}.\n\
         Available Objects: [{}]",
        names.join(", ")
    )
}

fn yaw(q: &[f64; 4]) -> f64 {
    let [x, y, z, w] = *q;
    libm::atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
}

/// The detected objects, one per line, with positions in metres and yaw in radians.
pub fn objects_text(objects: &[DetectedObject]) -> String {
    objects
        .iter()
        .map(|o| {
            let [x, y, z] = o.world_from_object.translation_m;
            let role = if o.role == ObjectRole::Target {
                " (target)"
            } else {
                ""
            };
            format!(
                "- {}{role}: x={x:.3} y={y:.3} z={z:.3} yaw={:.2}",
                o.name,
                yaw(&o.world_from_object.rotation_xyzw)
            )
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn feedback_json(f: &Feedback) -> String {
    serde_json::json!({"action": f.action, "success": f.success, "message": f.message}).to_string()
}

/// What the step input is built from.
pub struct StepInput<'a> {
    pub step: u32,
    pub target: &'a str,
    pub objects: &'a [DetectedObject],
    pub image_sha256: &'a str,
    /// Earlier steps: the action as shown and its feedback, oldest first.
    pub history: &'a [(String, Feedback)],
}

/// The messages of one planning step.
pub fn step_messages(input: &StepInput<'_>) -> Vec<ChatMessage> {
    let feedback = match input.history.last() {
        Some((_, f)) => feedback_json(f),
        None => "none (this is the first step)".into(),
    };
    let start = input.history.len().saturating_sub(HISTORY);
    let earlier: Vec<String> = input.history[start..]
        .iter()
        .enumerate()
        .map(|(i, (a, f))| {
            format!(
                "  {}. {a} -> {}",
                start + i,
                if f.success {
                    "ok".to_string()
                } else {
                    f.message.clone()
                }
            )
        })
        .collect();
    let text = format!(
        "Step {}.\nDetected Objects (world frame, metres):\n{}\nPrevious Actions:\n{}\nExecution Feedback (from Step {}): {feedback}\n\
         Instruction: Analyze the image and feedback. If the previous action failed, propose an alternative strategy. Output the next action in JSON.",
        input.step,
        objects_text(input.objects),
        if earlier.is_empty() { "  none".to_string() } else { earlier.join("\n") },
        input.step as i64 - 1,
    );
    vec![
        ChatMessage {
            role: ChatRole::System,
            extra: Default::default(),
            content: vec![ContentPart::Text {
                text: system_prompt(),
            }],
        },
        ChatMessage {
            role: ChatRole::User,
            extra: Default::default(),
            content: vec![ContentPart::Text {
                text: task_prompt(input.target, input.objects),
            }],
        },
        ChatMessage {
            role: ChatRole::User,
            extra: Default::default(),
            content: vec![
                ContentPart::ImageUrl {
                    image_sha256: input.image_sha256.to_string(),
                    media_type: "image/png".into(),
                },
                ContentPart::Text { text },
            ],
        },
    ]
}

/// The messages of the `no-replan` ablation: one request for the whole plan.
pub fn plan_messages(
    target: &str,
    objects: &[DetectedObject],
    image_sha256: &str,
) -> Vec<ChatMessage> {
    let text = format!(
        "Detected Objects (world frame, metres):\n{}\nInstruction: Analyze the image and plan the whole task now; you will get no feedback. \
         Output a JSON list of actions, each {{\"action\": \"...\", \"args\": {{...}}, \"reason\": \"...\"}}, ending with grasp().",
        objects_text(objects)
    );
    vec![
        ChatMessage {
            role: ChatRole::System,
            extra: Default::default(),
            content: vec![ContentPart::Text {
                text: system_prompt(),
            }],
        },
        ChatMessage {
            role: ChatRole::User,
            extra: Default::default(),
            content: vec![ContentPart::Text {
                text: task_prompt(target, objects),
            }],
        },
        ChatMessage {
            role: ChatRole::User,
            extra: Default::default(),
            content: vec![
                ContentPart::ImageUrl {
                    image_sha256: image_sha256.to_string(),
                    media_type: "image/png".into(),
                },
                ContentPart::Text { text },
            ],
        },
    ]
}
