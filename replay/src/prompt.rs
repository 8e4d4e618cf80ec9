//! Prompts rendered from templates (minijinja). The built-in template is the
//! paper's (appendix "VLM Prompt Structure", `replay/prompts/adaclear-v1.j2`):
//! a system prompt (role, tools with their bounded parameters, strict JSON
//! output), the initial task (target and available objects), and the
//! per-step input (the camera image, the detected objects with poses, the
//! previous step's feedback, the instruction). `--prompt FILE` renders
//! another; every recorded step names the template it came from
//! (`adaclear-v1`, or the file's name and SHA-256), and the exact messages
//! go into every recording.

use cleartrace_schemas::{
    Action, ChatMessage, ChatRole, ContentPart, DetectedObject, Feedback, ObjectRole, DIST_M_MAX,
    HEIGHT_M_MAX,
};

/// Version of the built-in template (`replay/prompts/adaclear-v1.j2`).
/// Change it whenever the text changes: a replay of a recording made with
/// another version diverges at step 0.
pub const TEMPLATE_VERSION: &str = "adaclear-v1";

/// The built-in template's text.
pub const BUILTIN_TEMPLATE: &str = include_str!("../prompts/adaclear-v1.j2");

/// How many earlier steps the step input lists.
const HISTORY: usize = 8;

/// Largest prompt template read (bytes).
pub const TEMPLATE_MAX_BYTES: u64 = 1 << 20;

/// The blocks every template defines.
pub const BLOCKS: [&str; 4] = ["system", "task", "step", "plan"];

/// A prompt template that cannot be read or rendered, naming its file.
#[derive(Debug, thiserror::Error)]
#[error("{name}: {message}")]
pub struct PromptError {
    pub name: String,
    pub message: String,
}

/// A prompt template: four minijinja blocks (`system`, `task`, `step`,
/// `plan`) rendered into the messages of each request. The built-in one is
/// the paper's; `--prompt FILE` reads another.
pub struct PromptTemplate {
    /// What goes into every recorded step's `template_version`: the
    /// template's name and the SHA-256 of its text (`adaclear-v1 sha256:HEX`
    /// for the built-in one).
    version: String,
    sha256: String,
    text: String,
    env: minijinja::Environment<'static>,
}

impl std::fmt::Debug for PromptTemplate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PromptTemplate")
            .field("version", &self.version)
            .field("sha256", &self.sha256)
            .finish()
    }
}

impl PromptTemplate {
    /// The paper's template, named `adaclear-v1 sha256:HEX` like a file.
    pub fn builtin() -> std::sync::Arc<PromptTemplate> {
        static BUILTIN: std::sync::OnceLock<std::sync::Arc<PromptTemplate>> =
            std::sync::OnceLock::new();
        BUILTIN
            .get_or_init(|| {
                let sha = cleartrace_schemas::sha256_hex(BUILTIN_TEMPLATE.as_bytes());
                std::sync::Arc::new(
                    PromptTemplate::new(
                        format!("{TEMPLATE_VERSION} sha256:{sha}"),
                        BUILTIN_TEMPLATE.into(),
                    )
                    .expect("the built-in prompt template renders"),
                )
            })
            .clone()
    }

    /// The paper's template under the bare name `adaclear-v1`, as
    /// recordings made before the name carried the SHA-256 call it: what
    /// their replays render, so that they stay identical.
    pub fn builtin_unhashed() -> std::sync::Arc<PromptTemplate> {
        static LEGACY: std::sync::OnceLock<std::sync::Arc<PromptTemplate>> =
            std::sync::OnceLock::new();
        LEGACY
            .get_or_init(|| {
                std::sync::Arc::new(
                    PromptTemplate::new(TEMPLATE_VERSION.into(), BUILTIN_TEMPLATE.into())
                        .expect("the built-in prompt template renders"),
                )
            })
            .clone()
    }

    /// A template file, checked by rendering every block once.
    pub fn from_file(path: &std::path::Path) -> Result<PromptTemplate, PromptError> {
        let name = path.display().to_string();
        let err = |message: String| PromptError {
            name: name.clone(),
            message,
        };
        let meta = std::fs::metadata(path).map_err(|e| err(e.to_string()))?;
        if !meta.is_file() {
            return Err(err("not a regular file".into()));
        }
        if meta.len() > TEMPLATE_MAX_BYTES {
            return Err(err(format!(
                "{} bytes, more than the {TEMPLATE_MAX_BYTES} a prompt template may have",
                meta.len()
            )));
        }
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let stem = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "prompt".into());
        let sha = cleartrace_schemas::sha256_hex(text.as_bytes());
        PromptTemplate::new(format!("{stem} sha256:{sha}"), text).map_err(|e| PromptError {
            name,
            message: e.message,
        })
    }

    fn new(version: String, text: String) -> Result<PromptTemplate, PromptError> {
        let sha256 = cleartrace_schemas::sha256_hex(text.as_bytes());
        let mut env = minijinja::Environment::new();
        env.set_auto_escape_callback(|_| minijinja::AutoEscape::None);
        env.set_undefined_behavior(minijinja::UndefinedBehavior::Strict);
        env.add_template_owned("prompt", text.clone())
            .map_err(|e| PromptError {
                name: version.clone(),
                message: describe(&e),
            })?;
        let t = PromptTemplate {
            version,
            sha256,
            text,
            env,
        };
        // Every block must exist and render on a sample step.
        let sample = sample_context();
        for b in BLOCKS {
            t.render(b, &sample)?;
        }
        Ok(t)
    }

    /// A template a recording carries (its header's `prompt.template`),
    /// refused unless its text hashes to the version it names.
    pub fn from_recorded(version: &str, text: &str) -> Result<PromptTemplate, PromptError> {
        let sha = cleartrace_schemas::sha256_hex(text.as_bytes());
        if !version.ends_with(&format!(" sha256:{sha}")) {
            return Err(PromptError {
                name: version.into(),
                message: "the recorded template does not hash to its version".into(),
            });
        }
        PromptTemplate::new(version.into(), text.into())
    }

    /// The template's text.
    pub fn text(&self) -> &str {
        &self.text
    }

    /// `NAME sha256:HEX` (`adaclear-v1 sha256:HEX` for the built-in one;
    /// a bare `adaclear-v1` in recordings of earlier builds).
    pub fn version(&self) -> &str {
        &self.version
    }

    /// SHA-256 of the template's text.
    pub fn sha256(&self) -> &str {
        &self.sha256
    }

    fn render(&self, block: &str, ctx: &minijinja::Value) -> Result<String, PromptError> {
        let e = |e: minijinja::Error| PromptError {
            name: self.version.clone(),
            message: format!("block {block:?}: {}", describe(&e)),
        };
        let t = self.env.get_template("prompt").map_err(e)?;
        let mut captured = t.render_captured(ctx).map_err(e)?;
        captured
            .with_state_mut(|state| state.render_block(block))
            .map_err(e)
    }
}

/// A minijinja error with its line, when it has one.
fn describe(e: &minijinja::Error) -> String {
    match e.line() {
        Some(l) => format!("line {l}: {e}"),
        None => e.to_string(),
    }
}

fn yaw(q: &[f64; 4]) -> f64 {
    let [x, y, z, w] = *q;
    libm::atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
}

/// The objects as the template sees them: positions in metres (3 decimals)
/// and yaw in radians (2 decimals) as text, and as numbers.
fn objects_value(objects: &[DetectedObject]) -> Vec<minijinja::Value> {
    objects
        .iter()
        .map(|o| {
            let [x, y, z] = o.world_from_object.translation_m;
            let w = yaw(&o.world_from_object.rotation_xyzw);
            minijinja::context! {
                name => o.name.clone(),
                role => if o.role == ObjectRole::Target { "target" } else { "obstacle" },
                x => format!("{x:.3}"), y => format!("{y:.3}"), z => format!("{z:.3}"),
                yaw => format!("{w:.2}"),
                x_m => x, y_m => y, z_m => z, yaw_rad => w,
            }
        })
        .collect()
}

fn base_context(target: &str, objects: &[DetectedObject]) -> minijinja::Value {
    minijinja::context! {
        dist_m_max => DIST_M_MAX.to_string(),
        height_m_max => HEIGHT_M_MAX.to_string(),
        target => target,
        objects => objects_value(objects),
    }
}

/// A step with two objects and one earlier action, to check a template.
fn sample_context() -> minijinja::Value {
    use cleartrace_schemas::Pose3;
    let o = |name: &str, role| DetectedObject {
        name: name.into(),
        object_id: name.into(),
        role,
        world_from_object: Pose3::IDENTITY,
        size_m: None,
    };
    let objects = [
        o("mug", ObjectRole::Target),
        o("apple", ObjectRole::Obstacle),
    ];
    let f = Feedback {
        action: "push".into(),
        success: false,
        error: None,
        message: "collision detected".into(),
        code: None,
    };
    step_context(&StepInput {
        step: 1,
        target: "mug",
        objects: &objects,
        image_sha256: "0",
        history: &[("push(left, 0.05)".into(), f)],
    })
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

/// Earlier steps as the step prompt shows them: each action in its short
/// form ("invalid reply" for a reply that held none) with its feedback.
/// The engine and the re-planner both build their history with it, so that
/// the same steps give the same prompt.
pub fn shown_history(history: &[(Option<Action>, Feedback)]) -> Vec<(String, Feedback)> {
    history
        .iter()
        .map(|(a, f)| {
            (
                a.as_ref()
                    .map(|a| a.display())
                    .unwrap_or_else(|| "invalid reply".into()),
                f.clone(),
            )
        })
        .collect()
}

fn step_context(input: &StepInput<'_>) -> minijinja::Value {
    let start = input.history.len().saturating_sub(HISTORY);
    let history: Vec<minijinja::Value> = input.history[start..]
        .iter()
        .enumerate()
        .map(|(i, (a, f))| {
            minijinja::context! {
                index => start + i,
                action => a.clone(),
                result => if f.success { "ok".to_string() } else { f.message.clone() },
                success => f.success,
            }
        })
        .collect();
    minijinja::context! {
        step => input.step,
        previous_step => i64::from(input.step) - 1,
        feedback => input.history.last().map(|(_, f)| feedback_json(f)),
        history => history,
        ..base_context(input.target, input.objects)
    }
}

fn messages(system: String, task: String, image_sha256: &str, text: String) -> Vec<ChatMessage> {
    vec![
        ChatMessage {
            role: ChatRole::System,
            extra: Default::default(),
            content: vec![ContentPart::Text { text: system }],
        },
        ChatMessage {
            role: ChatRole::User,
            extra: Default::default(),
            content: vec![ContentPart::Text { text: task }],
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

impl PromptTemplate {
    /// The messages of one closed-loop planning step.
    pub fn step_messages(&self, input: &StepInput<'_>) -> Result<Vec<ChatMessage>, PromptError> {
        let ctx = step_context(input);
        Ok(messages(
            self.render("system", &ctx)?,
            self.render("task", &ctx)?,
            input.image_sha256,
            self.render("step", &ctx)?,
        ))
    }

    /// The messages of the `no-replan` ablation: one request for the whole plan.
    pub fn plan_messages(
        &self,
        target: &str,
        objects: &[DetectedObject],
        image_sha256: &str,
    ) -> Result<Vec<ChatMessage>, PromptError> {
        // Every variable is defined in every render (the whole template is
        // evaluated before a block is): the plan is asked at step 0.
        let ctx = step_context(&StepInput {
            step: 0,
            target,
            objects,
            image_sha256,
            history: &[],
        });
        Ok(messages(
            self.render("system", &ctx)?,
            self.render("task", &ctx)?,
            image_sha256,
            self.render("plan", &ctx)?,
        ))
    }
}

/// The messages of one planning step, from the built-in template.
pub fn step_messages(input: &StepInput<'_>) -> Vec<ChatMessage> {
    PromptTemplate::builtin()
        .step_messages(input)
        .expect("the built-in prompt template renders")
}

/// The messages of the `no-replan` ablation, from the built-in template.
pub fn plan_messages(
    target: &str,
    objects: &[DetectedObject],
    image_sha256: &str,
) -> Vec<ChatMessage> {
    PromptTemplate::builtin()
        .plan_messages(target, objects, image_sha256)
        .expect("the built-in prompt template renders")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn text_of(m: &[ChatMessage], i: usize) -> String {
        m[i].content
            .iter()
            .filter_map(|c| match c {
                ContentPart::Text { text } => Some(text.clone()),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn the_builtin_template_renders_the_papers_prompt() {
        use cleartrace_schemas::Pose3;
        let mut mug = Pose3::IDENTITY;
        mug.translation_m = [0.0123, -0.05, 0.041];
        let objects = [
            DetectedObject {
                name: "mug".into(),
                object_id: "025_mug".into(),
                role: ObjectRole::Target,
                world_from_object: mug,
                size_m: None,
            },
            DetectedObject {
                name: "apple".into(),
                object_id: "013_apple".into(),
                role: ObjectRole::Obstacle,
                world_from_object: Pose3::IDENTITY,
                size_m: None,
            },
        ];
        let first = step_messages(&StepInput {
            step: 0,
            target: "mug",
            objects: &objects,
            image_sha256: "ab",
            history: &[],
        });
        assert_eq!(
            text_of(&first, 2),
            "Step 0.\nDetected Objects (world frame, metres):\n- mug (target): x=0.012 y=-0.050 z=0.041 yaw=0.00\n- apple: x=0.000 y=0.000 z=0.000 yaw=0.00\nPrevious Actions:\n  none\nExecution Feedback (from Step -1): none (this is the first step)\nInstruction: Analyze the image and feedback. If the previous action failed, propose an alternative strategy. Output the next action in JSON."
        );
        assert_eq!(
            text_of(&first, 1),
            "Objective: Clear clutter around the target object to enable a successful grasp.\nScene Context: The target object is a mug.\nAvailable Objects: [mug, apple]"
        );
        assert!(text_of(&first, 0).starts_with("You are a careful"));
        assert!(
            text_of(&first, 0).contains("0 < dist_m <= 0.2."),
            "{}",
            text_of(&first, 0)
        );
        assert!(text_of(&first, 0).ends_with("\"reason\": \"...\"}"));
        let f = Feedback {
            action: "push".into(),
            success: false,
            error: None,
            message: "collision detected".into(),
            code: None,
        };
        let later = step_messages(&StepInput {
            step: 1,
            target: "mug",
            objects: &objects,
            image_sha256: "ab",
            history: &[("push(left, 0.05)".into(), f)],
        });
        assert!(text_of(&later, 2).contains(
            "Previous Actions:\n  0. push(left, 0.05) -> collision detected\nExecution Feedback (from Step 0): {\"action\":\"push\",\"message\":\"collision detected\",\"success\":false}\n"
        ), "{}", text_of(&later, 2));
        let plan = plan_messages("mug", &objects, "ab");
        assert!(text_of(&plan, 2)
            .starts_with("Detected Objects (world frame, metres):\n- mug (target)"));
        assert!(text_of(&plan, 2).ends_with("ending with grasp()."));
    }

    #[test]
    fn a_template_file_is_checked_before_use_and_named_in_its_errors() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, text: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, text).unwrap();
            p
        };
        let ok = write(
            "short.j2",
            "{% block system %}Plan for {{ target }}.{% endblock %}{% block task %}{{ objects | length }} objects{% endblock %}{% block step %}Step {{ step }}{% endblock %}{% block plan %}Plan{% endblock %}",
        );
        let t = PromptTemplate::from_file(&ok).unwrap();
        assert!(t.version().starts_with("short sha256:"), "{}", t.version());
        assert_eq!(t.version(), format!("short sha256:{}", t.sha256()));
        let again = PromptTemplate::from_recorded(t.version(), t.text()).unwrap();
        assert_eq!(again.sha256(), t.sha256());
        assert!(
            PromptTemplate::from_recorded(t.version(), "{% block system %}x{% endblock %}")
                .is_err()
        );
        for (name, text, says) in [
            ("noblock.j2", "{% block system %}x{% endblock %}", "task"),
            ("syntax.j2", "{% block system %}{{ target {% endblock %}", "line 1"),
            ("typo.j2", "{% block system %}{{ targt }}{% endblock %}{% block task %}{% endblock %}{% block step %}{% endblock %}{% block plan %}{% endblock %}", "system"),
        ] {
            let e = PromptTemplate::from_file(&write(name, text)).unwrap_err().to_string();
            assert!(e.contains(name) && e.contains(says), "{name}: {e}");
        }
        let e = PromptTemplate::from_file(&dir.path().join("absent.j2"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("absent.j2"), "{e}");
    }
}
