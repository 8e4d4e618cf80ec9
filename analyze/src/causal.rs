//! Causes before effects (taxonomy version 3 and later): for a knocked-out object,
//! when it started moving, what moved it, which part of which skill was
//! running and what state the target was in at that moment; for a grasp
//! that touched the target and failed, what kind of lift failure it was.
//! Everything is read from one step's recording (the observation at its
//! start, the control-rate samples, the 10 Hz obstacle poses and the
//! hand-obstacle contacts of format 1.1). `docs/TAXONOMY.md` states each
//! definition and the reason for each threshold.

use cleartrace_schemas::{DetectedObject, ObjectRole, StepRecord, TrajectorySample};

use crate::taxonomy::TaxonomyConfig;

/// Parts of a grasp, and the other moments at which a knock-out can start.
pub const KNOCKOUT_PHASES: [&str; 6] = [
    "descent_and_closing",
    "lift",
    "carry_and_hold",
    "clearing_stroke",
    "between_skills",
    "other_skill",
];

/// The target's state when a knocked-out object started moving.
pub const TARGET_STATES: [&str; 5] = ["untouched", "touched", "lifted", "at_height", "held"];

/// Kinds of a grasp that touched the target and did not hold it.
pub const LIFT_KINDS: [&str; 4] = [
    "never_gripped",
    "carried_too_low",
    "slipped_in_hand",
    "dropped",
];

/// What set a knocked-out object moving, and when.
#[derive(Debug, Clone, PartialEq)]
pub struct KnockoutCause {
    pub object: String,
    /// Episode time (s) of the last pose at which the object was still where
    /// the step found it: the earliest moment its motion can have begun.
    pub onset_s: f64,
    pub phase: &'static str,
    /// `hand`, `object` or `unknown`.
    pub mover: &'static str,
    /// The hand link (`palm`, `index_distal`, ...) or the other object.
    pub mover_name: Option<String>,
    /// The largest contact force of that link on the object in the window (N).
    pub force_n: Option<f64>,
    pub target_state: &'static str,
}

/// How far back before the first moved pose a contact still counts as the
/// push that started the motion (s): the 10 Hz poses place the start within
/// 0.1 s, and a hand pressing slowly needs a little longer to move an object 1 cm.
const CONTACT_WINDOW_S: f64 = 0.25;
/// Two objects closer than the sum of their footprint radii plus this (m)
/// can have touched.
const TOUCH_GAP_M: f64 = 0.02;
/// The TCP counts as at its lowest or its highest within this height (m):
/// larger than the controller's tracking jitter, far smaller than the 20 cm lift.
const TCP_PLATEAU_M: f64 = 0.005;

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn footprint_m(o: &DetectedObject) -> f64 {
    o.size_m.map_or(0.0, |s| s[0].max(s[1]) / 2.0)
}

fn secs(t_ns: u64) -> f64 {
    t_ns as f64 * 1e-9
}

/// A hold of `held_s` is complete when it is at least `hold_s` less the
/// tolerance: the sample count over a recorded rate such as 59.99999687 Hz
/// must not decide the label.
pub fn hold_complete(held_s: f64, cfg: &TaxonomyConfig) -> bool {
    held_s >= cfg.hold_s - cfg.hold_tolerance_s
}

/// The longest run of consecutive samples at or above `height_m`, in seconds.
fn longest_hold_s(samples: &[&TrajectorySample], z0: f64, height_m: f64, rate_hz: f64) -> f64 {
    let (mut run, mut best) = (0u32, 0u32);
    for s in samples {
        if s.world_from_target.translation_m[2] - z0 >= height_m {
            run += 1;
            best = best.max(run);
        } else {
            run = 0;
        }
    }
    f64::from(best) / rate_hz
}

/// Where a grasp's lift begins and ends, as sample indices: the last sample
/// of the closing plateau (the TCP at its lowest) and the first sample at the
/// top of the lift. `None` without samples.
fn grasp_marks(samples: &[TrajectorySample]) -> Option<(usize, usize)> {
    let z = |i: usize| samples[i].world_from_tcp.translation_m[2];
    let (i_min, z_min) = (0..samples.len())
        .map(|i| (i, z(i)))
        .min_by(|a, b| a.1.total_cmp(&b.1))?;
    // The end of the closing plateau: the last low sample before the rise.
    let mut low_end = i_min;
    while low_end + 1 < samples.len() && z(low_end + 1) <= z_min + TCP_PLATEAU_M {
        low_end += 1;
    }
    let z_max = (low_end..samples.len()).map(z).fold(f64::MIN, f64::max);
    let top = (low_end..samples.len())
        .find(|&i| z(i) >= z_max - TCP_PLATEAU_M)
        .unwrap_or(samples.len() - 1);
    Some((low_end, top))
}

/// The cause of a step's first knock-out: the object first seen outside
/// the workspace (the one that failed the trial; the recorder's
/// `knocked_out_t_ns`), ties and recordings without those times by the
/// earliest onset. `None` without a knock-out, or without the poses to time
/// it (format 1.0).
pub fn knockout_cause(
    s: &StepRecord,
    target_z0: Option<f64>,
    cfg: &TaxonomyConfig,
) -> Option<KnockoutCause> {
    let left_ns = |name: &str| {
        s.outcome
            .knocked_out
            .iter()
            .position(|n| n == name)
            .and_then(|i| s.outcome.knocked_out_t_ns.get(i).copied())
            .unwrap_or(u64::MAX)
    };
    s.outcome
        .knocked_out
        .iter()
        .filter_map(|name| one_knockout(s, name, target_z0, cfg))
        .min_by(|a, b| {
            left_ns(&a.object)
                .cmp(&left_ns(&b.object))
                .then(a.onset_s.total_cmp(&b.onset_s))
                .then_with(|| a.object.cmp(&b.object))
        })
}

/// The positions of one object over the step: the control-rate target pose
/// for the target, the 10 Hz poses for an obstacle.
fn track(s: &StepRecord, name: &str, is_target: bool) -> Vec<(u64, [f64; 3])> {
    s.trajectory
        .samples
        .iter()
        .filter_map(|t| {
            if is_target {
                Some((t.t_ns, t.world_from_target.translation_m))
            } else {
                t.obstacle_poses
                    .iter()
                    .find(|o| o.name == name)
                    .map(|o| (t.t_ns, o.world_from_object.translation_m))
            }
        })
        .collect()
}

/// The first sample of `track` farther than `move_m` from `start`, and the
/// time of the one before it (or of the step's start).
fn motion_start(
    track: &[(u64, [f64; 3])],
    start: [f64; 3],
    t0: u64,
    move_m: f64,
) -> Option<(usize, u64)> {
    let i = track.iter().position(|(_, p)| dist(*p, start) > move_m)?;
    let still = if i == 0 { t0 } else { track[i - 1].0 };
    Some((i, still))
}

fn one_knockout(
    s: &StepRecord,
    name: &str,
    target_z0: Option<f64>,
    cfg: &TaxonomyConfig,
) -> Option<KnockoutCause> {
    let objects = &s.observation.objects;
    let obj = objects.iter().find(|o| o.name == name)?;
    let is_target = obj.role == ObjectRole::Target;
    let start = obj.world_from_object.translation_m;
    let poses = track(s, name, is_target);
    if poses.is_empty() {
        return None;
    }
    let t0 = s.observation.t_ns;
    let move_m = cfg.obstacle_touch_move_m;
    // Crossed the bound without moving 1 cm on a recorded pose (it left
    // between two poses): it started at the last pose.
    let (first, still_ns) = motion_start(&poses, start, t0, move_m)
        .unwrap_or((poses.len() - 1, poses[poses.len() - 1].0));
    let moving_from_start = first == 0 && poses.len() > 1;
    let moved_ns = poses[first].0;
    // The motion began between the last still pose and the first moved one.
    let onset_mid_ns = still_ns + (moved_ns.saturating_sub(still_ns)) / 2;
    let samples = &s.trajectory.samples;
    let action = s.action.kind().map(|k| k.as_str());
    // Already moving when the skill began: its first recorded pose is moved.
    let phase = if moving_from_start {
        "between_skills"
    } else {
        match action {
            Some("grasp") => match grasp_marks(samples) {
                Some((low_end, top)) => {
                    let i = samples
                        .iter()
                        .rposition(|t| t.t_ns <= onset_mid_ns)
                        .unwrap_or(0);
                    if i <= low_end {
                        "descent_and_closing"
                    } else if i < top {
                        "lift"
                    } else {
                        "carry_and_hold"
                    }
                }
                None => "descent_and_closing",
            },
            Some("push" | "pull") => "clearing_stroke",
            _ => "other_skill",
        }
    };
    // What moved it: a hand link touching it just before, else a moving
    // neighbour touching it, else unknown.
    let from_ns = still_ns.saturating_sub((CONTACT_WINDOW_S * 1e9) as u64);
    let window = || {
        samples
            .iter()
            .filter(move |t| t.t_ns >= from_ns && t.t_ns <= moved_ns)
    };
    let (mut mover, mut mover_name, mut force_n) = ("unknown", None, None);
    if is_target {
        if window().any(|t| t.finger_contacts > 0) {
            (mover, mover_name) = ("hand", Some("fingers".to_string()));
        }
    } else {
        let best = window()
            .flat_map(|t| t.obstacle_contacts.iter().filter(|c| c.object == name))
            .max_by(|a, b| {
                a.force_n
                    .total_cmp(&b.force_n)
                    .then_with(|| b.link.cmp(&a.link))
            });
        if let Some(c) = best {
            (mover, mover_name, force_n) = ("hand", Some(c.link.clone()), Some(c.force_n));
        }
    }
    if mover == "unknown" {
        let here = poses[first].1;
        let r = footprint_m(obj);
        let neighbour = objects
            .iter()
            .filter(|o| o.name != name)
            .filter_map(|o| {
                let other = track(s, &o.name, o.role == ObjectRole::Target);
                let (j, _) = motion_start(&other, o.world_from_object.translation_m, t0, move_m)?;
                // It moved first and was beside this object when this one moved.
                let near = other
                    .iter()
                    .rfind(|(t, _)| *t <= moved_ns)
                    .is_some_and(|(_, p)| {
                        let planar = ((p[0] - here[0]).powi(2) + (p[1] - here[1]).powi(2)).sqrt();
                        planar <= r + footprint_m(o) + TOUCH_GAP_M
                    });
                (other[j].0 < moved_ns && near).then_some((other[j].0, o.name.clone()))
            })
            .min();
        if let Some((_, n)) = neighbour {
            (mover, mover_name) = ("object", Some(n));
        }
    }
    // The target's state at the last still pose.
    let rate = s.trajectory.control_rate_hz;
    let before: Vec<&TrajectorySample> = samples.iter().filter(|t| t.t_ns <= still_ns).collect();
    let target_state = match target_z0 {
        Some(z0) if rate.is_finite() && rate > 0.0 => {
            let lift = before
                .last()
                .map_or(0.0, |t| t.world_from_target.translation_m[2] - z0);
            let held = longest_hold_s(&before, z0, cfg.success_height_m, rate);
            if hold_complete(held, cfg) {
                "held"
            } else if lift >= cfg.success_height_m {
                "at_height"
            } else if lift >= cfg.lift_min_m {
                "lifted"
            } else if before.iter().any(|t| t.finger_contacts > 0) {
                "touched"
            } else {
                "untouched"
            }
        }
        _ => "untouched",
    };
    Some(KnockoutCause {
        object: name.to_string(),
        onset_s: secs(still_ns),
        phase,
        mover,
        mover_name,
        force_n,
        target_state,
    })
}

/// The kind of a grasp that touched the target, from its samples; `None`
/// for a grasp without samples or without a finger on the target.
pub fn lift_kind(
    s: &StepRecord,
    target_z0: Option<f64>,
    cfg: &TaxonomyConfig,
) -> Option<&'static str> {
    let z0 = target_z0?;
    let samples = &s.trajectory.samples;
    let rate = s.trajectory.control_rate_hz;
    if !(rate.is_finite() && rate > 0.0 && samples.iter().any(|t| t.finger_contacts > 0)) {
        return None;
    }
    let lift = |t: &TrajectorySample| t.world_from_target.translation_m[2] - z0;
    let gripped = samples
        .iter()
        .filter(|t| t.finger_contacts > 0 && lift(t) >= cfg.lift_min_m)
        .count();
    if (gripped as f64) / rate < cfg.grip_min_s {
        return Some("never_gripped");
    }
    let (_, top) = grasp_marks(samples)?;
    let peak = samples.iter().map(lift).fold(f64::MIN, f64::max);
    if peak >= cfg.success_height_m {
        return Some(hold_end_kind(samples, z0, rate, cfg));
    }
    // A lift that never reached the height is judged at the top of the lift
    // (before the skill opens the hand).
    let peak_before = samples[..=top].iter().map(lift).fold(f64::MIN, f64::max);
    // In the hand: still above `lift_min_m`, whatever the finger-contact
    // count of that one sample says (it flickers on a target resting in the
    // palm at 0.5 N).
    let end = lift(&samples[top]);
    Some(if end < cfg.lift_min_m {
        "dropped"
    } else if peak_before - end > cfg.slip_min_m {
        "slipped_in_hand"
    } else {
        "carried_too_low"
    })
}

/// How long a target that leaves the hand takes to fall from the success
/// height to the table, with margin (s): 15 cm of free fall takes 0.17 s. A
/// target still above `lift_min_m` this long after it sank below the height
/// was sinking in the fingers, not falling.
const FALL_S: f64 = 0.3;

/// What ended the hold of a target that reached the success height: the
/// end of its longest stretch at or above it. It fell to the table within
/// [`FALL_S`] (`dropped`), sank below the height in the fingers
/// (`slipped_in_hand`), or stayed up until the samples ended
/// (`carried_too_low`: the skill ended the hold early).
fn hold_end_kind(
    samples: &[TrajectorySample],
    z0: f64,
    rate_hz: f64,
    cfg: &TaxonomyConfig,
) -> &'static str {
    let lift = |t: &TrajectorySample| t.world_from_target.translation_m[2] - z0;
    let (mut run, mut best, mut best_end) = (0usize, 0usize, 0usize);
    for (i, t) in samples.iter().enumerate() {
        if lift(t) >= cfg.success_height_m {
            run += 1;
            if run > best {
                best = run;
                best_end = i;
            }
        } else {
            run = 0;
        }
    }
    let after = best_end + 1;
    if after >= samples.len() {
        return "carried_too_low";
    }
    let window = (FALL_S * rate_hz).ceil() as usize;
    let fell = samples[after..(after + window).min(samples.len())]
        .iter()
        .any(|t| lift(t) < cfg.lift_min_m);
    if fell {
        "dropped"
    } else {
        "slipped_in_hand"
    }
}

#[cfg(test)]
mod tests {
    //! The causal quantities on a hand-built grasp: the TCP comes down,
    //! closes, lifts and holds; an obstacle is pushed by the palm at a
    //! chosen moment.
    use cleartrace_record::synth::{self, SynthSpec};
    use cleartrace_schemas::{Action, LinkContact, ObjectPose, StepAction};

    use super::*;

    const RATE_HZ: f64 = 60.0;

    /// A grasp step of 600 samples (10 s): descent 0..100, closing plateau
    /// 100..200, lift 200..320 (20 cm), hold after; the target rides the
    /// hand from `grip_at` at `lift_of(i)`; the obstacle moves from
    /// `push_at` on, with the palm on it at that sample.
    fn grasp_step(push_at: usize, lift_of: impl Fn(usize, f64) -> f64) -> (StepRecord, f64) {
        let spec = SynthSpec {
            episode_id: "causal".into(),
            steps: 1,
            objects: 2,
            success: false,
            ..Default::default()
        };
        let (_, mut steps, _) = synth::episode(&spec);
        let mut s = steps.remove(0);
        s.action = StepAction::valid(0, Action::Grasp {}, "test");
        let target = s.observation.objects[0].world_from_object.translation_m;
        let obstacle = s.observation.objects[1].clone();
        let template = s.trajectory.samples[0].clone();
        s.trajectory.control_rate_hz = RATE_HZ;
        s.trajectory.samples = (0..600)
            .map(|i| {
                let mut t = template.clone();
                t.t_ns = (i as f64 / RATE_HZ * 1e9) as u64;
                let tcp_z = match i {
                    0..100 => 0.3 - 0.25 * i as f64 / 100.0,
                    100..200 => 0.05,
                    200..320 => 0.05 + 0.2 * (i - 200) as f64 / 120.0,
                    _ => 0.25,
                };
                t.world_from_tcp.translation_m = [target[0], target[1], tcp_z];
                let z = lift_of(i, tcp_z);
                t.world_from_target.translation_m = [target[0], target[1], target[2] + z];
                t.finger_contacts = if (100..).contains(&i) { 3 } else { 0 };
                t.obstacle_contacts = if i == push_at {
                    vec![LinkContact {
                        object: obstacle.name.clone(),
                        link: "palm".into(),
                        force_n: 12.5,
                    }]
                } else {
                    Vec::new()
                };
                // 10 Hz poses: every sixth sample.
                t.obstacle_poses = if i % 6 == 0 {
                    let mut p = obstacle.world_from_object;
                    if i > push_at {
                        p.translation_m[0] += 0.01 * (i - push_at) as f64;
                    }
                    vec![ObjectPose {
                        name: obstacle.name.clone(),
                        world_from_object: p,
                    }]
                } else {
                    Vec::new()
                };
                t
            })
            .collect();
        s.outcome.knocked_out = vec![obstacle.name.clone()];
        s.outcome.knocked_out_t_ns = vec![s.trajectory.samples[599].t_ns];
        s.outcome.feedback.success = false;
        (s, target[2])
    }

    /// The target rides the hand from the lift on.
    fn rides(i: usize, tcp_z: f64) -> f64 {
        if i >= 200 {
            tcp_z - 0.05
        } else {
            0.0
        }
    }

    #[test]
    fn a_knock_out_during_the_closing_is_no_secured_target() {
        let cfg = TaxonomyConfig::default();
        let (s, z0) = grasp_step(150, rides);
        let k = knockout_cause(&s, Some(z0), &cfg).unwrap();
        assert_eq!(k.phase, "descent_and_closing");
        assert_eq!((k.mover, k.mover_name.as_deref()), ("hand", Some("palm")));
        assert_eq!(k.force_n, Some(12.5));
        assert_eq!(k.target_state, "touched");
        // The onset is the last still pose, at or before the push.
        assert!(k.onset_s <= 150.0 / RATE_HZ + 1e-9, "{}", k.onset_s);
    }

    #[test]
    fn the_phase_and_target_state_follow_the_onset() {
        let cfg = TaxonomyConfig::default();
        let (s, z0) = grasp_step(260, rides);
        let k = knockout_cause(&s, Some(z0), &cfg).unwrap();
        assert_eq!((k.phase, k.target_state), ("lift", "lifted"));
        // Pushed after the target had been at 20 cm for 2 s and more.
        let (s, z0) = grasp_step(560, rides);
        let k = knockout_cause(&s, Some(z0), &cfg).unwrap();
        assert_eq!((k.phase, k.target_state), ("carry_and_hold", "held"));
    }

    #[test]
    fn lift_kinds_say_what_happened() {
        let cfg = TaxonomyConfig::default();
        // Jostled 3 cm for 0.2 s: never gripped.
        let (s, z0) = grasp_step(599, |i, _| if (200..212).contains(&i) { 0.03 } else { 0.0 });
        assert_eq!(lift_kind(&s, Some(z0), &cfg), Some("never_gripped"));
        // Caught late and carried at 12 cm.
        let (s, z0) = grasp_step(599, |i, z| if i >= 200 { (z - 0.13).max(0.0) } else { 0.0 });
        assert_eq!(lift_kind(&s, Some(z0), &cfg), Some("carried_too_low"));
        // Up to 16 cm, then back on the table.
        let (s, z0) = grasp_step(599, |i, z| match i {
            200..300 => z - 0.05,
            _ => 0.0,
        });
        assert_eq!(lift_kind(&s, Some(z0), &cfg), Some("dropped"));
        // Up to 16 cm, then sank to 6 cm in the hand.
        let (s, z0) = grasp_step(599, |i, z| match i {
            200..300 => z - 0.05,
            300.. => 0.06,
            _ => 0.0,
        });
        assert_eq!(lift_kind(&s, Some(z0), &cfg), Some("slipped_in_hand"));
    }

    /// Moves the obstacle's 10 Hz poses by `dx(i)` along x from where the
    /// step found it.
    fn move_obstacle(s: &mut StepRecord, name: &str, dx: impl Fn(usize) -> f64) {
        let start = s
            .observation
            .objects
            .iter()
            .find(|o| o.name == name)
            .unwrap()
            .world_from_object;
        for (i, t) in s.trajectory.samples.iter_mut().enumerate() {
            for p in t.obstacle_poses.iter_mut().filter(|p| p.name == name) {
                p.world_from_object = start;
                p.world_from_object.translation_m[0] += dx(i);
            }
        }
    }

    #[test]
    fn the_phase_is_read_in_the_middle_of_the_onset_interval() {
        let cfg = TaxonomyConfig::default();
        let (mut s, z0) = grasp_step(599, rides);
        let name = s.outcome.knocked_out[0].clone();
        // Still on the pose at sample 198 (the closing plateau, the TCP
        // within 5 mm of its lowest, ends at 203), the pose at 204 missing,
        // 5 cm away on the one at 210: it started moving between 198 and
        // 210, and the middle of that interval (204) is the lift.
        move_obstacle(&mut s, &name, |i| {
            if i > 198 {
                0.05 + 0.01 * (i - 198) as f64
            } else {
                0.0
            }
        });
        s.trajectory.samples[204].obstacle_poses.clear();
        let k = knockout_cause(&s, Some(z0), &cfg).unwrap();
        assert_eq!(k.phase, "lift", "{k:?}");
        assert!((k.onset_s - 198.0 / RATE_HZ).abs() < 1e-9, "{}", k.onset_s);
        // Shoved during the closing itself: the closing.
        move_obstacle(&mut s, &name, |i| match i {
            0..150 => 0.0,
            _ => 0.01 * (i - 150) as f64,
        });
        let k = knockout_cause(&s, Some(z0), &cfg).unwrap();
        assert_eq!(k.phase, "descent_and_closing", "{k:?}");
    }

    #[test]
    fn the_first_object_out_is_the_one_described() {
        let cfg = TaxonomyConfig::default();
        let (mut s, z0) = grasp_step(260, rides);
        let first = s.outcome.knocked_out[0].clone();
        // A second obstacle set moving during the closing, slower, out later.
        let mut other = s
            .observation
            .objects
            .iter()
            .find(|o| o.name == first)
            .unwrap()
            .clone();
        other.name = "slow_ball".into();
        other.world_from_object.translation_m[1] += 0.3;
        s.observation.objects.push(other.clone());
        for (i, t) in s.trajectory.samples.iter_mut().enumerate() {
            if !t.obstacle_poses.is_empty() {
                let mut p = other.world_from_object;
                if i > 120 {
                    p.translation_m[1] += 0.004 * (i - 120) as f64;
                }
                t.obstacle_poses.push(ObjectPose {
                    name: other.name.clone(),
                    world_from_object: p,
                });
            }
        }
        let out_first = s.outcome.knocked_out_t_ns[0];
        s.outcome.knocked_out_t_ns[0] = s.trajectory.samples[300].t_ns;
        s.outcome.knocked_out.push(other.name.clone());
        s.outcome.knocked_out_t_ns.push(out_first);
        let k = knockout_cause(&s, Some(z0), &cfg).unwrap();
        assert_eq!(
            (k.object.as_str(), k.phase),
            (first.as_str(), "lift"),
            "{k:?}"
        );
        // Without the times, the earliest onset.
        s.outcome.knocked_out_t_ns.clear();
        let k = knockout_cause(&s, Some(z0), &cfg).unwrap();
        assert_eq!(k.object, "slow_ball", "{k:?}");
    }

    #[test]
    fn a_hold_is_ended_by_a_drop_or_a_slip_in_the_fingers() {
        let cfg = TaxonomyConfig::default();
        // Up to 16.5 cm, then sinking 1 mm a sample in the fingers: below
        // 15 cm and still 8 cm up 0.3 s later, on the table only later.
        let (s, z0) = grasp_step(599, |i, z| match i {
            200..300 => z - 0.05,
            300..400 => (0.165 - 0.001 * (i - 300) as f64).max(0.0),
            _ => 0.0,
        });
        assert_eq!(lift_kind(&s, Some(z0), &cfg), Some("slipped_in_hand"));
        // Falling out: on the table 0.1 s after it left the height.
        let (s, z0) = grasp_step(599, |i, z| match i {
            200..300 => z - 0.05,
            300..306 => 0.14 - 0.02 * (i - 300) as f64,
            _ => 0.0,
        });
        assert_eq!(lift_kind(&s, Some(z0), &cfg), Some("dropped"));
    }
}
