//! Foxglove views of a step: what a person sees when opening a recording.

use base64::Engine as _;
use cleartrace_schemas::foxglove::{
    Color, CompressedImage, CubePrimitive, FrameTransform, FrameTransforms, Log, Pose, RawImage,
    SceneEntity, SceneEntityDeletion, SceneUpdate, TextPrimitive, Time, Vector3,
};
use cleartrace_schemas::{ImageFormat, ObjectRole, Pose3, StepRecord};

pub(crate) const WORLD_FRAME: &str = "world";
pub(crate) const TCP_FRAME: &str = "tcp";
/// Trajectory transforms are published at most this often (Hz), enough to
/// watch a skill play back without duplicating the full-rate trajectory.
const TF_RATE_HZ: f64 = 10.0;

fn transform(t: Time, child: &str, p: &Pose3) -> FrameTransform {
    let pose = Pose::from(*p);
    FrameTransform {
        timestamp: t,
        parent_frame_id: WORLD_FRAME.into(),
        child_frame_id: child.into(),
        translation: pose.position,
        rotation: pose.orientation,
    }
}

pub(crate) fn compressed_image(
    t: Time,
    frame_id: &str,
    format: ImageFormat,
    data: &[u8],
) -> CompressedImage {
    CompressedImage {
        timestamp: t,
        frame_id: frame_id.into(),
        data: base64::engine::general_purpose::STANDARD.encode(data),
        format: match format {
            ImageFormat::Jpeg => "jpeg".into(),
            _ => "png".into(),
        },
    }
}

pub(crate) fn raw_depth(t: Time, frame_id: &str, width: u32, height: u32, data: &[u8]) -> RawImage {
    RawImage {
        timestamp: t,
        frame_id: frame_id.into(),
        width,
        height,
        encoding: "32FC1".into(),
        step: width * 4,
        data: base64::engine::general_purpose::STANDARD.encode(data),
    }
}

/// Every object, the camera and the TCP at the start of the step.
pub(crate) fn step_transforms(t: Time, step: &StepRecord) -> FrameTransforms {
    let obs = &step.observation;
    let mut transforms: Vec<FrameTransform> = obs
        .objects
        .iter()
        .map(|o| transform(t, &o.name, &o.world_from_object))
        .collect();
    if !obs.is_absent(cleartrace_schemas::AbsentPart::Camera) {
        transforms.push(transform(
            t,
            &obs.camera.frame_id,
            &obs.camera.world_from_camera,
        ));
    }
    if let Some(first) = step.trajectory.samples.first() {
        transforms.push(transform(t, TCP_FRAME, &first.world_from_tcp));
    }
    FrameTransforms { transforms }
}

/// TCP and target transforms along the trajectory, decimated to
/// [`TF_RATE_HZ`], with the obstacles' transforms where the samples carry
/// them (format 1.1 samples at 10 Hz of episode time; 1.0 samples have none).
pub(crate) fn trajectory_transforms(
    step: &StepRecord,
    base_ns: u64,
) -> Vec<(u64, FrameTransforms)> {
    let samples = &step.trajectory.samples;
    let rate = step.trajectory.control_rate_hz;
    let every = if rate.is_finite() && rate > TF_RATE_HZ {
        (rate / TF_RATE_HZ).round() as usize
    } else {
        1
    };
    let with_poses = samples.iter().any(|s| !s.obstacle_poses.is_empty());
    let target = step
        .observation
        .objects
        .iter()
        .find(|o| o.role == ObjectRole::Target)
        .map(|o| o.name.as_str());
    let n = samples.len();
    samples
        .iter()
        .enumerate()
        .filter(|(i, s)| {
            let on_rate = if with_poses {
                !s.obstacle_poses.is_empty()
            } else {
                i % every == every - 1
            };
            on_rate || *i + 1 == n
        })
        .map(|(_, s)| {
            let log_ns = base_ns.saturating_add(s.t_ns);
            let t = Time::from_ns(log_ns);
            let mut transforms = vec![transform(t, TCP_FRAME, &s.world_from_tcp)];
            if let Some(name) = target {
                transforms.push(transform(t, name, &s.world_from_target));
            }
            transforms.extend(
                s.obstacle_poses
                    .iter()
                    .map(|o| transform(t, &o.name, &o.world_from_object)),
            );
            (log_ns, FrameTransforms { transforms })
        })
        .collect()
}

/// A box per object (its size if known, else 5 cm) with a label, in each object's own frame.
pub(crate) fn scene_update(t: Time, step: &StepRecord) -> SceneUpdate {
    let entities = step
        .observation
        .objects
        .iter()
        .map(|o| {
            let [sx, sy, sz] = o.size_m.unwrap_or([0.05, 0.05, 0.05]);
            let color = match o.role {
                ObjectRole::Target => Color {
                    r: 0.95,
                    g: 0.55,
                    b: 0.1,
                    a: 0.9,
                },
                ObjectRole::Obstacle => Color {
                    r: 0.3,
                    g: 0.55,
                    b: 0.9,
                    a: 0.8,
                },
            };
            let mut e = SceneEntity::new(t, &o.name, &o.name);
            e.frame_locked = true;
            e.cubes.push(CubePrimitive {
                pose: Pose::from(Pose3::IDENTITY),
                size: Vector3 {
                    x: sx,
                    y: sy,
                    z: sz,
                },
                color,
            });
            e.texts.push(TextPrimitive {
                pose: Pose::from(Pose3::from_translation(0.0, 0.0, sz / 2.0 + 0.02)),
                billboard: true,
                font_size: 12.0,
                scale_invariant: true,
                color: Color {
                    r: 1.0,
                    g: 1.0,
                    b: 1.0,
                    a: 1.0,
                },
                text: o.name.clone(),
            });
            e
        })
        .collect();
    SceneUpdate {
        deletions: vec![SceneEntityDeletion {
            timestamp: t,
            kind: 1,
            id: String::new(),
        }],
        entities,
    }
}

/// The planner's decision and reason, as a log line.
pub(crate) fn decision_log(t: Time, step: &StepRecord) -> Log {
    let a = &step.action;
    let (level, message) = match (&a.action, &a.error) {
        (Some(action), _) => (
            2,
            format!("step {}: {} | {}", a.step, action.display(), a.reason),
        ),
        (None, Some(e)) => (
            3,
            format!(
                "step {}: reply rejected ({}): {}",
                a.step,
                e.code.as_str(),
                e.message
            ),
        ),
        (None, None) => match a.external_call() {
            Some(call) => (
                2,
                format!("step {}: {} | {}", a.step, call.display(), a.reason),
            ),
            None => (3, format!("step {}: no action", a.step)),
        },
    };
    Log {
        timestamp: t,
        level,
        message,
        name: "planner".into(),
        file: String::new(),
        line: a.step,
    }
}

pub(crate) fn outcome_log(t: Time, outcome: &cleartrace_schemas::EpisodeOutcome) -> Log {
    Log {
        timestamp: t,
        level: if outcome.failed() { 3 } else { 2 },
        message: format!(
            "episode {}: {:?} after {} steps: {}",
            match outcome.success {
                Some(true) => "succeeded",
                Some(false) => "failed",
                None => "ended (success unknown)",
            },
            outcome.termination,
            outcome.steps,
            outcome.message
        ),
        name: "episode".into(),
        file: String::new(),
        line: outcome.steps,
    }
}
