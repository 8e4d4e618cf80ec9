//! Each skill's effect, checked in the physics.

use cleartrace_schemas::{Action, ErrorCode, SceneObject, Side};
use cleartrace_sim::{RobotConfig, SimParams, SimWorld, SkillParams};

mod common;
use common::{obj, scene};

fn world(target: SceneObject, obstacles: Vec<SceneObject>) -> SimWorld {
    let scene = scene(target, obstacles);
    let mut w =
        SimWorld::with_robot(&scene, &SimParams::default(), &RobotConfig::default()).unwrap();
    for _ in 0..20 {
        w.step();
    }
    w
}

fn xy(w: &SimWorld, i: usize) -> [f64; 2] {
    let t = w.pose(w.objects()[i].body).translation;
    [f64::from(t.x), f64::from(t.y)]
}

#[test]
fn push_moves_the_nearest_obstacle_away_from_the_target() {
    let mut w = world(
        obj("rubiks_cube", -0.12, 0.0, 0.0),
        vec![
            obj("foam_brick", 0.07, 0.0, 0.0),
            obj("mug", -0.12, 0.21, 0.0),
        ],
    );
    let (t0, o0) = (xy(&w, 0), xy(&w, 1));
    let out = w.execute(
        &Action::Push {
            side: Side::Center,
            dist_m: 0.06,
        },
        &SkillParams::default(),
        0.0285,
    );
    assert!(out.feedback.success, "{:?}", out.feedback);
    let o1 = xy(&w, 1);
    let d0 = ((o0[0] - t0[0]).powi(2) + (o0[1] - t0[1]).powi(2)).sqrt();
    let d1 = ((o1[0] - t0[0]).powi(2) + (o1[1] - t0[1]).powi(2)).sqrt();
    assert!(
        d1 - d0 > 0.03 && d1 - d0 < 0.12,
        "moved away by {:.3} m for 0.06 asked",
        d1 - d0
    );
    assert!(!out.samples.is_empty());
    assert!(out.samples.iter().all(|s| s.q_rad.len() == 19));
}

#[test]
fn pull_brings_the_obstacle_toward_the_base() {
    let mut w = world(
        obj("rubiks_cube", -0.04, 0.0, 0.0),
        vec![obj("foam_brick", 0.05, 0.05, 0.0)],
    );
    let before = xy(&w, 1);
    let out = w.execute(
        &Action::Pull {
            side: Side::Center,
            dist_m: 0.06,
        },
        &SkillParams::default(),
        0.0285,
    );
    assert!(out.feedback.success, "{:?}", out.feedback);
    let after = xy(&w, 1);
    let base = RobotConfig::default().base_m;
    let dist = |p: [f64; 2]| ((p[0] - base[0]).powi(2) + (p[1] - base[1]).powi(2)).sqrt();
    assert!(dist(before) - dist(after) > 0.02, "{before:?} -> {after:?}");
}

#[test]
fn invalid_arguments_are_rejected_without_stepping_the_world() {
    let mut w = world(obj("apple", 0.0, 0.0, 0.0), vec![]);
    let (tick, digest) = (w.tick(), w.digest());
    for a in [
        Action::Push {
            side: Side::Left,
            dist_m: 3.0,
        },
        Action::Lift { height_m: -0.1 },
        Action::Lower { height_m: f64::NAN },
    ] {
        let out = w.execute(&a, &SkillParams::default(), 0.0375);
        assert_eq!(out.feedback.error, Some(ErrorCode::InvalidArgs), "{a:?}");
        assert!(
            out.feedback.message.starts_with("invalid args:"),
            "{}",
            out.feedback.message
        );
        assert!(out.samples.is_empty());
    }
    let out = w.execute(
        &Action::MoveTo {
            name: "unicorn".into(),
        },
        &SkillParams::default(),
        0.0375,
    );
    assert_eq!(out.feedback.error, Some(ErrorCode::NoSuchObject));
    assert_eq!((w.tick(), w.digest()), (tick, digest));
}

#[test]
fn an_isolated_cube_is_grasped_by_friction_and_held() {
    let mut w = world(obj("rubiks_cube", 0.02, -0.03, 0.4), vec![]);
    let z0 = f64::from(w.pose(w.target().body).translation.z);
    let out = w.execute(&Action::Grasp {}, &SkillParams::default(), z0);
    assert!(out.episode_success, "{:?}", out.feedback);
    assert!(out.hold_time_s >= 2.0);
    let last = out.samples.last().unwrap();
    assert!(
        last.finger_contacts >= 2,
        "held with {} finger contacts",
        last.finger_contacts
    );
    assert!(last.geograsp.as_ref().is_some_and(|g| g.len() == 59));
    // No joint to the object: the target is a free body the fingers squeeze.
    assert_eq!(
        w.physics()
            .impulse_joints
            .iter()
            .filter(|(_, j)| j.body1() == w.target().body || j.body2() == w.target().body)
            .count(),
        0
    );
}

#[test]
fn a_target_lower_than_the_fingers_reach_is_pinched_at_the_table_and_lifted() {
    // The duplo brick is 24 mm tall. Closed from above it without the pinch,
    // the fingertips stall on the table and snap shut once the lift frees
    // them, flicking the brick a centimetre or two up and out of the hand.
    for (x, y, yaw) in [(0.02, -0.03, 0.4), (-0.05, 0.04, 2.3), (0.08, 0.01, -2.5)] {
        let pinched = {
            let mut w = world(obj("lego_duplo", x, y, yaw), vec![]);
            let z0 = f64::from(w.pose(w.target().body).translation.z);
            w.execute(&Action::Grasp {}, &SkillParams::default(), z0)
        };
        assert!(
            pinched.episode_success,
            "pose ({x}, {y}, {yaw}): {:?}",
            pinched.feedback
        );
        let not_pinched = {
            let mut w = world(obj("lego_duplo", x, y, yaw), vec![]);
            let z0 = f64::from(w.pose(w.target().body).translation.z);
            let params = SkillParams {
                pinch_below_m: 0.0,
                ..SkillParams::default()
            };
            w.execute(&Action::Grasp {}, &params, z0)
        };
        assert!(!not_pinched.episode_success, "pose ({x}, {y}, {yaw})");
        assert!(
            not_pinched.max_target_lift_m < 0.05,
            "pose ({x}, {y}, {yaw}): rose {:.3} m",
            not_pinched.max_target_lift_m
        );
        // In the pinch the palm rose with the closing fingertips, the brick
        // still on the table: from where the descent stopped to the first
        // sample with the brick a centimetre up, the TCP rose several cm.
        let z = |s: &cleartrace_schemas::TrajectorySample| s.world_from_tcp.translation_m[2];
        let (low_i, low) = pinched
            .samples
            .iter()
            .enumerate()
            .map(|(i, s)| (i, z(s)))
            .fold((0, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a });
        let z0 = pinched.samples[0].world_from_target.translation_m[2];
        let risen = pinched.samples[low_i..]
            .iter()
            .find(|s| s.world_from_target.translation_m[2] > z0 + 0.01)
            .map(z)
            .unwrap();
        assert!(
            low < 0.05 && risen - low > 0.03,
            "pose ({x}, {y}, {yaw}): the TCP came down to {low:.3} m and was at {risen:.3} m when the brick rose"
        );
    }
}

#[test]
fn the_same_skill_sequence_gives_identical_digests_at_every_tick() {
    let run = || {
        let mut w = world(
            obj("apple", -0.03, 0.0, 0.0),
            vec![obj("foam_brick", 0.045, 0.0, 0.3)],
        );
        let mut digests = Vec::new();
        for a in [
            Action::Push {
                side: Side::Left,
                dist_m: 0.05,
            },
            Action::MoveTo {
                name: "apple".into(),
            },
            Action::Grasp {},
        ] {
            let out = w.execute(&a, &SkillParams::default(), 0.0375);
            digests.extend(out.samples.iter().map(|s| s.digest));
        }
        digests
    };
    let a = run();
    assert!(a.len() > 300);
    assert_eq!(a, run());
}

#[test]
fn snapshot_restore_continue_with_the_robot_equals_the_uninterrupted_run() {
    let params = SkillParams::default();
    let mut a = world(
        obj("apple", 0.0, 0.0, 0.0),
        vec![obj("foam_brick", 0.07, 0.02, 0.0)],
    );
    let mut b = world(
        obj("apple", 0.0, 0.0, 0.0),
        vec![obj("foam_brick", 0.07, 0.02, 0.0)],
    );
    a.execute(
        &Action::MoveTo {
            name: "apple".into(),
        },
        &params,
        0.0375,
    );
    b.execute(
        &Action::MoveTo {
            name: "apple".into(),
        },
        &params,
        0.0375,
    );
    let snap = b.snapshot();
    b.execute(
        &Action::Push {
            side: Side::Right,
            dist_m: 0.05,
        },
        &params,
        0.0375,
    );
    b.restore(&snap);
    let da: Vec<_> = a
        .execute(&Action::Grasp {}, &params, 0.0375)
        .samples
        .iter()
        .map(|s| s.digest)
        .collect();
    let db: Vec<_> = b
        .execute(&Action::Grasp {}, &params, 0.0375)
        .samples
        .iter()
        .map(|s| s.digest)
        .collect();
    assert_eq!(da, db);
}

#[test]
fn the_mlp_runner_can_drive_the_grasp() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../fixtures/policy/geograsp-random.safetensors");
    let policy = cleartrace_sim::geograsp::Policy::load(&path).unwrap();
    let params = SkillParams {
        policy: Some(std::sync::Arc::new(policy)),
        policy_ticks: 30,
        ..SkillParams::default()
    };
    let mut w = world(obj("rubiks_cube", 0.0, 0.0, 0.0), vec![]);
    let out = w.execute(&Action::Grasp {}, &params, 0.0285);
    // Random weights do not grasp; the point is that the loop runs on the real observation.
    assert!(!out.episode_success);
    assert!(
        out.samples
            .iter()
            .filter(|s| s.geograsp.as_ref().is_some_and(|g| g.len() == 59))
            .count()
            >= 30
    );
}
