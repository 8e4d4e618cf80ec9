use cleartrace_sim::camera::{Camera, SEG_OBJECT0, SEG_TABLE};
use cleartrace_sim::{bench, SimParams, SimWorld};

#[test]
fn the_target_appears_where_its_pose_projects() {
    let scene = bench::example_scene();
    let mut w = SimWorld::new(&scene, &SimParams::default()).unwrap();
    for _ in 0..30 {
        w.step();
    }
    let cam = Camera::front();
    let frame = cam.render(&w);
    let target = w.target();
    let p = w.pose(target.body).translation;
    let (u, v) = cam.project(p).unwrap();
    let (u, v) = (u as usize, v as usize);
    assert!(u < 128 && v < 128);
    assert_eq!(
        frame.segmentation[v * 128 + u],
        SEG_OBJECT0,
        "target not at its projection ({u}, {v})"
    );
    // Depth at that pixel is about the distance to the apple's front surface.
    let center_depth = cam.world_from_camera.inverse_transform_point(p).z;
    let d = frame.depth_m[v * 128 + u];
    assert!(
        d > center_depth - 0.05 && d < center_depth,
        "depth {d} vs centre {center_depth}"
    );
    // The centroid of the target's pixels is near the projection.
    let (mut su, mut sv, mut n) = (0.0, 0.0, 0.0);
    for (i, s) in frame.segmentation.iter().enumerate() {
        if *s == SEG_OBJECT0 {
            su += (i % 128) as f32;
            sv += (i / 128) as f32;
            n += 1.0;
        }
    }
    assert!(n > 20.0);
    assert!((su / n - u as f32).abs() < 4.0 && (sv / n - v as f32).abs() < 4.0);
    assert!(frame.segmentation.contains(&SEG_TABLE));
    // Rendering is deterministic and does not change the world.
    let before = w.digest();
    assert_eq!(cam.render(&w), frame);
    assert_eq!(w.digest(), before);
    // The colour at the target is the apple's red, shaded.
    let px = &frame.rgb[(v * 128 + u) * 3..(v * 128 + u) * 3 + 3];
    assert!(px[0] > px[1] && px[0] > px[2], "{px:?}");
}
