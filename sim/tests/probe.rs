use cleartrace_schemas::{Action, PlanarPose, SceneConfig, SceneObject};
use cleartrace_sim::{catalog, RobotConfig, SimParams, SimWorld, SkillParams};

fn single(name: &str, x: f64, y: f64, yaw: f64) -> SceneConfig {
    let spec = catalog::lookup(name).unwrap();
    SceneConfig {
        benchmark: "probe".into(),
        scene_id: "probe".into(),
        target: SceneObject { name: name.into(), object_id: spec.ycb_id.into(), pose: PlanarPose { x_m: x, y_m: y, yaw_rad: yaw }, settled: None },
        obstacles: vec![],
        level: 1,
        scene_index: 0,
        seed: None,
    }
}

#[test]
#[ignore]
fn probe_isolated_grasps() {
    for name in ["rubiks_cube", "mug", "apple", "potted_meat_can", "pear", "mini_soccer_ball", "lego_duplo"] {
        let mut ok = 0;
        let mut msgs = Vec::new();
        for (i, (x, y, yaw)) in [(0.0, 0.0, 0.0), (0.05, -0.05, 0.7), (-0.08, 0.06, -1.2), (0.09, 0.09, 2.5)].iter().enumerate() {
            let scene = single(name, *x, *y, *yaw);
            let mut w = SimWorld::with_robot(&scene, &SimParams::default(), &RobotConfig::default()).unwrap();
            for _ in 0..20 { w.step(); }
            let z0 = w.pose(w.target().body).translation.z as f64;
            let t = std::time::Instant::now();
            let out = w.execute(&Action::Grasp {}, &SkillParams::default(), z0);
            if out.episode_success { ok += 1; }
            msgs.push(format!("{i}: {} {} ticks={} {:.2}s max_lift={:.3}", out.feedback.success, out.feedback.message, out.samples.len(), t.elapsed().as_secs_f64(), out.max_target_lift_m));
        }
        eprintln!("{name}: {ok}/4");
        for m in msgs { eprintln!("    {m}"); }
    }
}

#[test]
#[ignore]
fn probe_home() {
    let cfg = RobotConfig::default();
    let scene = single("apple", 0.0, 0.0, 0.0);
    let w = SimWorld::with_robot(&scene, &SimParams::default(), &cfg).unwrap();
    let r = w.robot().unwrap();
    let frames = r.arm.link_frames(&cfg.home_q);
    for (i, f) in frames.iter().enumerate() {
        eprintln!("link {i}: pos {:?} z-axis {:?}", cleartrace_sim::kinematics::position(f), [f[0][2], f[1][2], f[2][2]]);
    }
    let t = r.tcp();
    eprintln!("tcp {:?} approach {:?}", cleartrace_sim::kinematics::position(&t), [t[0][2], t[1][2], t[2][2]]);
    let kp = r.keypoints(w.physics());
    for k in kp.iter() { eprintln!("kp {k:?}"); }
}

#[test]
#[ignore]
fn probe_cube_trace() {
    let scene = single("rubiks_cube", 0.0, 0.0, 0.0);
    let mut w = SimWorld::with_robot(&scene, &SimParams::default(), &RobotConfig::default()).unwrap();
    for _ in 0..20 { w.step(); }
    let z0 = w.pose(w.target().body).translation.z as f64;
    let out = w.execute(&Action::Grasp {}, &SkillParams::default(), z0);
    for (i, s) in out.samples.iter().enumerate() {
        if i % 5 == 0 || i + 3 > out.samples.len() {
            eprintln!("{i}: tcp {:?} target {:?} rot {:?} arm {:?}", s.world_from_tcp.translation_m.map(|v| (v * 1000.0).round() / 1000.0), s.world_from_target.translation_m.map(|v| (v * 1000.0).round() / 1000.0), s.world_from_tcp.rotation_xyzw.map(|v| (v * 100.0).round() / 100.0), &s.q_rad[..7].iter().map(|v| (v * 100.0).round() / 100.0).collect::<Vec<_>>());
        }
    }
    eprintln!("{:?}", out.feedback);
}

#[test]
#[ignore]
fn probe_cube_contacts() {
    let scene = single("rubiks_cube", 0.0, 0.0, 0.0);
    let mut w = SimWorld::with_robot(&scene, &SimParams::default(), &RobotConfig::default()).unwrap();
    for _ in 0..20 { w.step(); }
    let z0 = w.pose(w.target().body).translation.z as f64;
    let mut p = SkillParams::default();
    p.collision_force_n = 1e9;
    let _ = w.execute(&Action::MoveTo { name: "rubiks_cube".into() }, &p, z0);
    let phys = w.physics();
    let cube = w.target().collider;
    for pair in phys.narrow_phase.contact_pairs_with(cube) {
        let other = if pair.collider1 == cube { pair.collider2 } else { pair.collider1 };
        let c = phys.colliders.get(other).unwrap();
        let imp: f32 = pair.manifolds().iter().flat_map(|m| m.points.iter()).map(|p| p.data.impulse).sum();
        eprintln!("contact with collider {:?} at {:?} shape {:?} impulse {imp} parent {:?}", other, c.position().translation, c.shape().shape_type(), c.parent());
    }
    eprintln!("cube at {:?}", w.pose(w.target().body).translation);
}

#[test]
#[ignore]
fn probe_hand_static() {
    let scene = single("rubiks_cube", 0.0, 0.0, 0.0);
    let mut w = SimWorld::with_robot(&scene, &SimParams::default(), &RobotConfig::default()).unwrap();
    for t in 0..120 {
        w.step();
        if t % 20 == 0 {
            let r = w.robot().unwrap();
            eprintln!("t{t}: q {:?}", r.hand_q(w.physics()).iter().map(|v| (v * 100.0).round() / 100.0).collect::<Vec<_>>());
        }
    }
    let r = w.robot().unwrap();
    eprintln!("targets {:?}", r.hand_targets());
}

#[test]
#[ignore]
fn probe_thumb() {
    let scene = single("rubiks_cube", 0.0, 0.0, 0.0);
    let mut w = SimWorld::with_robot(&scene, &SimParams::default(), &RobotConfig::default()).unwrap();
    for _ in 0..100 { w.step(); }
    let r = w.robot().unwrap();
    let kp = r.keypoints(w.physics());
    for k in kp.iter() { eprintln!("kp {k:?}"); }
}

#[test]
#[ignore]
fn probe_angles() {
    let scene = single("rubiks_cube", 0.0, 0.0, 0.0);
    let mut w = SimWorld::with_robot(&scene, &SimParams::default(), &RobotConfig::default()).unwrap();
    for t in 0..60 { w.step(); if t % 20 == 0 {
        let r = w.robot().unwrap();
        eprintln!("mine   {:?}", r.hand_q(w.physics()).iter().map(|v| (v * 100.0).round() / 100.0).collect::<Vec<_>>());
        eprintln!("rapier {:?}", r.hand_q_rapier(w.physics()).iter().map(|v| (v * 100.0).round() / 100.0).collect::<Vec<_>>());
    } }
}
