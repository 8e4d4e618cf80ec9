use cleartrace_sim::bench::{self, Protocol};
use cleartrace_sim::{SimParams, SimWorld};

fn digests(ticks: usize) -> Vec<u64> {
    digests_with(&SimParams::default(), ticks)
}

fn digests_with(params: &SimParams, ticks: usize) -> Vec<u64> {
    let scene = bench::example_scene();
    let mut w = SimWorld::new(&scene, params).unwrap();
    (0..ticks)
        .map(|_| {
            w.step();
            w.digest()
        })
        .collect()
}

#[test]
fn the_same_scene_gives_the_same_digest_at_every_tick() {
    let a = digests(120);
    let b = digests(120);
    assert_eq!(a, b);
    // The objects really move (they drop and settle), so the digests change.
    assert!(a.windows(2).any(|w| w[0] != w[1]));
}

#[test]
fn snapshot_restore_continue_equals_the_uninterrupted_run() {
    let scene = bench::example_scene();
    let params = SimParams::default();
    let uninterrupted = digests(90);
    let mut w = SimWorld::new(&scene, &params).unwrap();
    for _ in 0..30 {
        w.step();
    }
    let snap = w.snapshot();
    // Disturb the world, then go back.
    for _ in 0..17 {
        w.step();
    }
    w.restore(&snap);
    let mut rest = Vec::new();
    for _ in 30..90 {
        w.step();
        rest.push(w.digest());
    }
    assert_eq!(rest[..], uninterrupted[30..]);
}

#[test]
fn a_changed_physics_parameter_changes_the_digests() {
    let params = SimParams {
        clutter_friction: 0.7,
        ..SimParams::default()
    };
    assert_ne!(digests_with(&params, 120), digests(120));
}

#[test]
fn the_solver_passes_are_named_in_the_header_only_when_not_the_defaults_and_read_back() {
    let defaults = SimParams::default().settings();
    assert!(
        defaults
            .iter()
            .all(|(k, _)| k != "sim.pgs_iterations" && k != "sim.warmstart_joints"),
        "{defaults:?}"
    );
    let params = SimParams {
        solver_iterations: 4,
        pgs_iterations: 2,
        warmstart_joints: true,
        ..SimParams::default()
    };
    let settings: std::collections::BTreeMap<String, String> =
        params.settings().into_iter().collect();
    assert_eq!(settings["sim.pgs_iterations"], "2");
    assert_eq!(settings["sim.warmstart_joints"], "true");
    let mut read = SimParams::default();
    read.apply_settings(&settings).unwrap();
    assert_eq!(read, params);
    // The solver's passes change the physics: they are not a label.
    assert_ne!(digests_with(&params, 120), digests(120));
    let mut bad = settings.clone();
    bad.insert("sim.warmstart_joints".into(), "yes".into());
    let err = SimParams::default().apply_settings(&bad).unwrap_err();
    assert!(err.contains("sim.warmstart_joints"), "{err}");
}

#[test]
fn generated_scenes_repeat_and_are_stable() {
    let protocol = Protocol::default();
    let params = SimParams::default();
    for (target, level, index) in [
        ("apple", 1, 0),
        ("mini_soccer_ball", 3, 4),
        ("lego_duplo", 3, 9),
    ] {
        let (a, attempts) =
            bench::generate_scene(target, level, index, 7, &protocol, &params).unwrap();
        let (b, _) = bench::generate_scene(target, level, index, 7, &protocol, &params).unwrap();
        assert_eq!(
            serde_json::to_string(&a).unwrap(),
            serde_json::to_string(&b).unwrap()
        );
        assert!(attempts >= 1);
        assert_eq!(a.obstacles.len(), [2, 4, 6][level as usize - 1]);
        // The settled scene stays put when simulated again from its settled poses.
        let mut w = SimWorld::new(&a, &params).unwrap();
        let start: Vec<_> = w
            .objects()
            .iter()
            .map(|o| w.pose(o.body).translation)
            .collect();
        for _ in 0..60 {
            w.step();
        }
        for (o, s) in w.objects().iter().zip(&start) {
            let moved = (w.pose(o.body).translation - *s).length();
            assert!(
                moved < 0.01,
                "{target} l{level} {}: {} moved {moved} m",
                index,
                o.name
            );
        }
        for o in a.objects() {
            assert!(o.pose.x_m.abs() < 0.2 && o.pose.y_m.abs() < 0.2);
        }
    }
}
