//! Every catalog object behaves as a physical object: alone on the table it
//! comes to rest and stays there, and the hand can push it; an object
//! described by its geometry is built like a catalog one.

use cleartrace_schemas::{Action, GeometryPart, ObjectGeometry, PlanarPose, SceneObject, Side};
use cleartrace_sim::{catalog, RobotConfig, SimParams, SimWorld, SkillParams};

mod common;
use common::scene;

/// A catalog object, turned a little so that no face is aligned with the table's axes.
fn obj(name: &str, x: f64, y: f64) -> SceneObject {
    common::obj(name, x, y, 0.3)
}

fn position(w: &SimWorld, i: usize) -> [f64; 3] {
    let t = w.pose(w.objects()[i].body).translation;
    [f64::from(t.x), f64::from(t.y), f64::from(t.z)]
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[test]
fn every_catalog_object_comes_to_rest_alone_on_the_table_and_stays() {
    let rate = SimParams::default().control_rate_hz();
    let mut moving = Vec::new();
    for spec in catalog::CATALOG.iter() {
        let mut w = SimWorld::new(
            &scene(obj(&spec.name, 0.0, 0.0), vec![]),
            &SimParams::default(),
        )
        .unwrap();
        // Dropped from a few millimetres: one second to settle...
        for _ in 0..rate as usize {
            w.step();
        }
        let rest = position(&w, 0);
        // ...then two seconds in which it must not drift.
        for _ in 0..(2.0 * rate) as usize {
            w.step();
        }
        let drift = distance(rest, position(&w, 0));
        let z = position(&w, 0)[2];
        if drift > 0.002 || z < 0.0 || z > f64::from(spec.half_extents[2]) + 0.005 {
            moving.push(format!(
                "{}: drift {:.4} m, centre at z {z:.4}",
                spec.name, drift
            ));
        }
        assert!(w.knocked_out().is_empty(), "{} left the table", spec.name);
    }
    assert!(moving.is_empty(), "{moving:#?}");
}

#[test]
fn every_catalog_object_can_be_pushed() {
    let mut stuck = Vec::new();
    for spec in catalog::CATALOG.iter() {
        if spec.name == "rubiks_cube" {
            continue;
        }
        // The cube is the target; the object under test is the obstacle
        // beside it, pushed away from it.
        let r = f64::from(spec.footprint_radius_m());
        let target = obj("rubiks_cube", -0.12, 0.0);
        let mut w = SimWorld::with_robot(
            &scene(target, vec![obj(&spec.name, -0.12 + 0.16 + r, 0.0)]),
            &SimParams::default(),
            &RobotConfig::default(),
        )
        .unwrap();
        for _ in 0..20 {
            w.step();
        }
        let before = position(&w, 1);
        let out = w.execute(
            &Action::Push {
                side: Side::Center,
                dist_m: 0.06,
            },
            &SkillParams::default(),
            0.0285,
        );
        let moved = distance(before, position(&w, 1));
        if moved < 0.01 {
            stuck.push(format!(
                "{}: moved {:.3} m ({:?}: {})",
                spec.name, moved, out.feedback.error, out.feedback.message
            ));
        }
    }
    assert!(stuck.is_empty(), "{stuck:#?}");
}

fn described(name: &str, geometry: ObjectGeometry) -> SceneObject {
    SceneObject {
        name: name.into(),
        object_id: format!("lab/{name}"),
        pose: PlanarPose {
            x_m: 0.05,
            y_m: 0.1,
            yaw_rad: 0.0,
        },
        settled: None,
        geometry: Some(geometry),
    }
}

#[test]
fn an_object_described_by_its_geometry_is_simulated() {
    // A bottle: a box body, a cylinder neck, and a hull for the cap.
    let cap: Vec<[f64; 3]> = (0..8)
        .flat_map(|k| {
            let a = f64::from(k) * std::f64::consts::FRAC_PI_4;
            [
                [0.012 * a.cos(), 0.012 * a.sin(), 0.085],
                [0.01 * a.cos(), 0.01 * a.sin(), 0.1],
            ]
        })
        .collect();
    let bottle = ObjectGeometry {
        parts: vec![
            GeometryPart::Box {
                center_m: [0.0, 0.0, -0.03],
                half_extents_m: [0.03, 0.045, 0.07],
            },
            GeometryPart::Cylinder {
                center_m: [0.0, 0.0, 0.06],
                radius_m: 0.015,
                half_height_m: 0.025,
            },
            GeometryPart::Hull { points_m: cap },
        ],
        mass_kg: 0.6,
        friction: Some(0.8),
        rolling_damping: None,
        color_rgb: Some([200, 200, 40]),
    };
    let spec = catalog::ObjectSpec::from_geometry("bottle", "lab/bottle", &bottle).unwrap();
    assert_eq!(
        spec.half_extents.map(|h| (h * 1000.0).round()),
        [30.0, 45.0, 100.0]
    );
    assert_eq!(spec.surface_sample(256).len(), 256);
    let capsule = ObjectGeometry {
        parts: vec![GeometryPart::Capsule {
            center_m: [0.0; 3],
            radius_m: 0.02,
            half_height_m: 0.03,
        }],
        mass_kg: 0.05,
        friction: None,
        rolling_damping: None,
        color_rgb: None,
    };
    let mut w = SimWorld::new(
        &scene(
            described("bottle", bottle),
            vec![described("peg", capsule), obj("apple", -0.1, -0.1)],
        ),
        &SimParams::default(),
    )
    .unwrap();
    for _ in 0..180 {
        w.step();
    }
    // The bottle stands on its box: its centre is 0.07 + 0.03 = 0.1 m up.
    let z = position(&w, 0)[2];
    assert!((z - 0.1).abs() < 0.005, "bottle centre at {z}");
    assert!(w.knocked_out().is_empty());

    // A description that cannot be built is refused with the reason.
    let bad = ObjectGeometry {
        parts: vec![GeometryPart::Sphere {
            center_m: [0.0; 3],
            radius_m: -0.02,
        }],
        mass_kg: 0.1,
        friction: None,
        rolling_damping: None,
        color_rgb: None,
    };
    let err = SimWorld::new(
        &scene(described("ball", bad), vec![]),
        &SimParams::default(),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("radius_m must be in (0, 2]"), "{err}");
    // An unknown object without a description says how to describe it.
    let mut unknown = obj("apple", 0.0, 0.0);
    unknown.object_id = "003_cracker_box_v9".into();
    unknown.name = "box".into();
    let err = SimWorld::new(&scene(unknown, vec![]), &SimParams::default())
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("describe it by its geometry"), "{err}");
}

#[test]
fn an_object_that_falls_off_the_table_is_caught_on_the_floor_and_stays() {
    use cleartrace_sim::{FLOOR_Z_M, TABLE_HALF_M};
    let rate = SimParams::default().control_rate_hz() as usize;
    // The apple just beyond the table's edge: nothing under it.
    let x = f64::from(TABLE_HALF_M[0]) + 0.1;
    let mut w = SimWorld::new(
        &scene(obj("apple", x, 0.0), vec![obj("rubiks_cube", 0.0, 0.0)]),
        &SimParams::default(),
    )
    .unwrap();
    let cube = position(&w, 1);
    // A fall of 0.75 m takes 0.4 s.
    for _ in 0..rate {
        w.step();
    }
    let caught = position(&w, 0);
    assert!(
        caught[2] <= f64::from(FLOOR_Z_M) && caught[2] > f64::from(FLOOR_Z_M) - 0.1,
        "the apple is at z {:.3}, not on the floor",
        caught[2]
    );
    for _ in 0..2 * rate {
        w.step();
    }
    assert_eq!(position(&w, 0), caught, "the caught apple moved");
    assert_eq!(w.knocked_out(), vec!["apple".to_string()]);
    assert!(distance(position(&w, 1), cube) < 0.005, "the cube moved");
}
